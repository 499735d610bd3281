"""`render`'s checks and effects decision on concrete scenes, remembered per distinct scene."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from difftrace import _prepare
from helpers import one_sphere, sphere_on_plane


def test_prepare_returns_the_effects_and_remembers_by_value():
    s = sphere_on_plane(size=8)
    assert _prepare.prepare(s) == dt.effects(s)
    key, host = _prepare._host_scene(s)
    assert key in _prepare._seen
    # The host copy is the scene, number for number, in its own dtypes.
    for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(s)):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Equal values in another dtype, or one changed number, are other scenes.
    assert _prepare._host_scene(s.astype(jnp.float32))[0] != key
    moved = eqx.tree_at(lambda t: t.ambient, s, s.ambient + 1e-12)
    assert _prepare._host_scene(moved)[0] != key


def test_a_remembered_good_scene_does_not_let_a_bad_one_through():
    good = one_sphere(size=8)
    dt.render(good)
    bad = eqx.tree_at(lambda t: t.objects[0].material.es, good, jnp.asarray(-2.0))
    with pytest.raises(dt.SceneError, match=r"objects\[0\].material.es must be > 0, got -2.0"):
        dt.render(bad)
    nan = eqx.tree_at(lambda t: t.lights[0].position, good, jnp.asarray([0.0, np.nan, 1.0]))
    with pytest.raises(dt.SceneError, match=r"lights\[0\].position must be finite"):
        dt.render(nan)
    np.testing.assert_array_equal(np.asarray(dt.render(good)), np.asarray(dt.render(good)))


def test_remembered_effects_follow_the_values():
    # The same structure with cs = 0 prunes the specular term, with cs > 0 keeps it:
    # each render gets its own scene's decision, in either order, however often.
    on = one_sphere(size=12, cs=0.5)
    off = one_sphere(size=12, cs=0.0)
    assert _prepare.prepare(on).specular and not _prepare.prepare(off).specular
    everything = dt.effects(on, specular=True)
    for s in (on, off, on, off):
        np.testing.assert_allclose(
            np.asarray(dt.render(s)), np.asarray(dt.render(s, effects=everything)), rtol=1e-14, atol=1e-15
        )
    assert not np.allclose(np.asarray(dt.render(on)), np.asarray(dt.render(off)))


def test_memory_is_bounded():
    base = one_sphere(size=4)
    for i in range(_prepare._REMEMBERED + 5):
        _prepare.prepare(eqx.tree_at(lambda t: t.ambient, base, base.ambient * (1 + 0.01 * i)))
    assert len(_prepare._seen) == _prepare._REMEMBERED
