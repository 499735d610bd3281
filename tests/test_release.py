"""Compiled programs are released before the process runs out of memory mappings
(`difftrace._release`): past ``vm.max_map_count`` mappings the next compile crashes
the process inside XLA, which a long test worker did."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from difftrace import _release
from fitting import _fit
from fitting._compile import CompileCache

pytestmark = pytest.mark.skipif(_release.mappings() is None, reason="no /proc/self/maps to count")


def _scene(size: int, spheres: int = 1):
    objects = [
        dt.Sphere((0.6 * k - 0.3, 0, 0), 0.5, dt.Material((0.8, 0.4, 0.2), 0.5, 20.0)) for k in range(spheres)
    ]
    return dt.Scene(
        dt.Camera(eye=(0, 0, 4), look_at=(0, 0, 0), fov=40, width=size, height=size),
        objects + [dt.Plane((0, -0.6, 0), (0, 1, 0), dt.Material(0.5, 0.1, 8.0))],
        [dt.PointLight((2, 3, 4), 1.0)],
        ambient=0.1,
    ).astype(jnp.float64)


def test_clear_caches_releases_every_kept_program_and_changes_no_result():
    scenes = [_scene(10, 1), _scene(11, 2)]  # programs of their own shapes
    before = [np.asarray(dt.render(s)) for s in scenes]
    kept = CompileCache()  # as the fitting drivers keep theirs
    kept.get("program", lambda: jax.jit(lambda x: 2 * x).lower(1.0).compile())
    held = _release.mappings()
    dt.clear_caches()
    assert len(kept) == 0 and len(_fit._COMPILED) == 0
    assert _release.mappings() < held
    for s, image in zip(scenes, before):
        np.testing.assert_array_equal(np.asarray(dt.render(s)), image)


def _near_the_limit(monkeypatch, headroom: int):
    """A limit that the process's mappings pass after `headroom` more; counted after
    every compile."""
    limit = 2 * (_release.mappings() + headroom)  # FRACTION 0.5 of it
    monkeypatch.setattr(_release, "map_limit", lambda: limit)
    monkeypatch.setattr(_release, "CHECK_EVERY", 1)
    monkeypatch.setitem(_release._state, "left", 0)
    return limit


def test_a_process_past_the_threshold_releases_its_programs_with_a_warning(monkeypatch):
    limit = _near_the_limit(monkeypatch, headroom=20)
    images = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for size in range(20, 24):  # each size compiles programs of its own
            images[size] = np.asarray(dt.render(_scene(size)))
    released = [
        w for w in caught if issubclass(w.category, RuntimeWarning) and "vm.max_map_count" in str(w.message)
    ]
    assert released, [str(w.message) for w in caught]
    message = str(released[0].message)
    assert f"vm.max_map_count = {limit}" in message and "difftrace.clear_caches()" in message
    assert _release.mappings() < limit  # released, not grown past the limit
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (they may release again)
        for size in (20, 23):  # compiled again after the release: the same images
            np.testing.assert_array_equal(np.asarray(dt.render(_scene(size))), images[size])


def test_nothing_is_released_while_a_program_is_traced(monkeypatch):
    _near_the_limit(monkeypatch, headroom=0)
    monkeypatch.setattr(_release, "map_limit", lambda: _release.mappings())  # past its half already
    monkeypatch.setitem(_release._state, "checked", _release._state["compiles"] - 1)

    @jax.jit
    def traced(x):
        assert not _release.maybe_release()  # under a trace: never
        return x + 1

    traced(1.0)

    @jax.jit
    def folded(x):
        with jax.ensure_compile_time_eval():  # concrete work inside a trace: still a trace
            assert not _release.maybe_release()
        return x + 1

    folded(1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        monkeypatch.setitem(_release._state, "checked", _release._state["compiles"] - 1)
        assert _release.maybe_release()  # outside: released
