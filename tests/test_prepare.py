"""`render`'s checks and effects decision on concrete scenes, remembered per distinct scene."""

import pickle

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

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


def test_a_remembered_scene_keeps_no_copy_of_its_numbers():
    # A mesh's corners are most of a scene's bytes: the remembered keys hold a digest of
    # them, so rendering many variants of a large scene does not keep a copy of each.
    ball = trimesh.creation.icosphere(subdivisions=4)
    mesh = dt.Mesh(np.asarray(ball.vertices), np.asarray(ball.faces))
    base = dt.Scene(dt.Camera(eye=(0, 0, -4), width=4, height=4), [mesh], [dt.PointLight((2, 2, -3))])
    _prepare._seen.clear()
    for i in range(3):
        _prepare.prepare(eqx.tree_at(lambda t: t.ambient, base, jnp.full(3, 0.1 * i)))
    assert len(_prepare._seen) == 3
    held = [len(pickle.dumps(key[1:])) for key in _prepare._seen]
    assert max(held) < 2000, held  # the corners alone are 5120 x 18 numbers


def test_the_same_scene_object_again_skips_the_transfer(monkeypatch):
    s = sphere_on_plane(size=8)
    fx = _prepare.prepare(s)
    calls = []
    real = _prepare._host_scene
    monkeypatch.setattr(_prepare, "_host_scene", lambda *a: calls.append(1) or real(*a))
    assert _prepare.prepare(s) == fx and not calls  # known by its leaves' identities
    # An equal scene of other leaf objects takes the byte path (and finds the outcome).
    twin = jax.tree.map(lambda x: jnp.array(x, copy=True), s)
    assert _prepare.prepare(twin) == fx and len(calls) == 1


def test_a_mutable_numpy_leaf_is_checked_again_after_a_change():
    # eqx.tree_at can put a numpy array in a scene; it may change in place, so a scene
    # holding one is never known by identity.
    radius = np.array(1.0)
    s = eqx.tree_at(lambda t: t.objects[0].radius, one_sphere(size=8), radius)
    dt.render(s)
    radius[...] = -1.0
    with pytest.raises(dt.SceneError, match=r"objects\[0\].radius must be > 0, got -1.0"):
        dt.render(s)


def test_trace_checks_a_concrete_scene_too():
    bad = eqx.tree_at(lambda t: t.objects[0].material.es, one_sphere(size=8), jnp.asarray(0.0))
    with pytest.raises(dt.SceneError, match=r"objects\[0\].material.es must be > 0, got 0.0"):
        dt.trace(bad)


def test_g_buffers_of_one_layout_share_a_structure_and_equal_a_constructed_one():
    s = sphere_on_plane(size=8)
    first, again = dt.trace(s, samples=2), dt.trace(s, samples=2)
    assert jax.tree.structure(first) == jax.tree.structure(again)
    fields = [again.object_id, again.position, again.normal, again.ndotl, again.log_rdote, again.visible, again.texcoord]
    static = dict(height=8, width=8, samples=2, adaptive=False, n_objects=3, effects=again.effects)
    built = dt.GBuffer(*fields, again.edge_pixels, **static)
    assert jax.tree.structure(built) == jax.tree.structure(again)
    for a, b in zip(jax.tree.leaves(built), jax.tree.leaves(first)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_traced_scene_is_decided_once_per_geometry(monkeypatch):
    # Under an eager jax.grad of the materials the geometry is the same arrays at every
    # call: its effects are decided once. Other geometry (a light moved under the plane)
    # is decided afresh, and each gets the shadow rays its own geometry calls for.
    a = sphere_on_plane(size=8)
    b = eqx.tree_at(lambda t: t.lights[0].position, a, jnp.asarray([2.0, -4.0, 3.0]))
    assert dt.effects(a).occluders != dt.effects(b).occluders
    calls = []
    real = _prepare.decide_effects
    monkeypatch.setattr(_prepare, "decide_effects", lambda s: calls.append(1) or real(s))
    _prepare._traced.clear()
    seen = []

    def loss(mats, s):
        traced = s.with_materials(mats)
        seen.append(_prepare.checked_effects(traced, jax.tree.flatten(traced), None))
        return jnp.sum(dt.render(traced) ** 2)

    for s in (a, b, a, b, a):
        mats = [o.material for o in s.objects]
        g = jax.grad(loss)(mats, s)
        forced = jax.grad(lambda m: jnp.sum(dt.render(s.with_materials(m), effects=dt.effects(s, shadows=True)) ** 2))(mats)
        for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(forced)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-14)
    assert len(calls) == 2  # a's and b's geometry, once each
    for s, fx in zip((a, b, a, b, a), seen):
        assert fx.occluders == dt.effects(s).occluders and fx.specular and fx.ambient


def test_the_memory_of_recent_scenes_keeps_no_leaf_alive(monkeypatch):
    # Known by their leaves' identities, the last scenes are remembered with weak
    # references: a deforming mesh rendered frame by frame does not keep every frame's
    # corners (20 frames of 327,680 faces held 224 MB of them).
    import gc
    import weakref

    base = sphere_on_plane(size=8)
    refs = []
    for i in range(3):
        s = eqx.tree_at(lambda t: t.objects[0].center, base, base.objects[0].center + jnp.asarray([0.01 * i, 0, 0]))
        refs.append(weakref.ref(s.objects[0].center))
        dt.render(s)
        jax.grad(lambda m, s=s: jnp.sum(dt.render(s.with_materials(m))))([o.material for o in s.objects])
        del s
    gc.collect()
    assert all(r() is None for r in refs)
    # A remembered scene is still known by identity while it lives.
    calls = []
    real = _prepare._host_scene
    monkeypatch.setattr(_prepare, "_host_scene", lambda *a: calls.append(1) or real(*a))
    _prepare.prepare(base)
    _prepare.prepare(base)
    assert len(calls) <= 1
