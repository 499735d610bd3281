"""AD through render against central finite differences (float64), and the transforms."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from helpers import central_difference, one_sphere, sphere_on_plane

PARAMS = {
    "ci0": lambda s: s.objects[0].material.ci,
    "cs0": lambda s: s.objects[0].material.cs,
    "es0": lambda s: s.objects[0].material.es,
    "ci1": lambda s: s.objects[1].material.ci,
    "es2": lambda s: s.objects[2].material.es,
    "intensity0": lambda s: s.lights[0].intensity,
    "intensity1": lambda s: s.lights[1].intensity,
    "ambient": lambda s: s.ambient,
    "background": lambda s: s.background,
    "position0": lambda s: s.lights[0].position,
    "direction1": lambda s: s.lights[1].direction,
}


def _loss_factory(scene, get, **kw):
    w = jax.random.uniform(jax.random.key(1), (scene.camera.height, scene.camera.width, 3), jnp.float64)
    fx = dt.effects(scene, shadows=True, specular=True, ambient=True)

    def loss(x):
        s = eqx.tree_at(get, scene, x)
        return jnp.sum(w * dt.render(s, effects=fx, **kw))

    return loss


@pytest.mark.parametrize("name", list(PARAMS))
def test_grad_matches_central_differences(name):
    scene = sphere_on_plane(size=16)
    get = PARAMS[name]
    loss = _loss_factory(scene, get)
    x0 = get(scene)
    g = np.asarray(jax.grad(loss)(x0))
    fd = central_difference(loss, x0, eps=1e-6)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("name", ["es0", "ci0", "position0"])
def test_grad_with_antialiasing(name):
    scene = sphere_on_plane(size=12)
    get = PARAMS[name]
    for kw in ({"samples": 2}, {"samples": 3, "adaptive": True}):
        loss = _loss_factory(scene, get, **kw)
        g = np.asarray(jax.grad(loss)(get(scene)))
        fd = central_difference(loss, get(scene), eps=1e-6)
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(fd).max()))


def test_jacfwd_equals_jacrev():
    scene = one_sphere(size=8)

    def f(es):
        return dt.render(eqx.tree_at(lambda s: s.objects[0].material.es, scene, es))

    jf = jax.jacfwd(f)(scene.objects[0].material.es)
    jr = jax.jacrev(f)(scene.objects[0].material.es)
    np.testing.assert_allclose(np.asarray(jf), np.asarray(jr), rtol=1e-12, atol=1e-14)


def test_jit_and_vmap_through_render():
    scene = one_sphere(size=8)
    fx = dt.effects(scene)
    f = jax.jit(lambda s: dt.render(s, effects=fx))
    np.testing.assert_allclose(np.asarray(f(scene)), np.asarray(dt.render(scene)), rtol=1e-14)

    def by_cs(cs):
        return dt.render(eqx.tree_at(lambda s: s.objects[0].material.cs, scene, cs), effects=fx)

    css = jnp.asarray([0.0, 0.3, 0.9])
    batch = jax.vmap(by_cs)(css)
    for i, cs in enumerate(css):
        np.testing.assert_allclose(np.asarray(batch[i]), np.asarray(by_cs(cs)), rtol=1e-14)


def test_new_numbers_do_not_recompile():
    scene = one_sphere(size=8)
    fx = dt.effects(scene)

    @eqx.debug.assert_max_traces(max_traces=1)
    def f(s):
        return dt.render(s, effects=fx)

    jf = eqx.filter_jit(f)
    jf(scene)
    for es in (2.0, 30.0, 500.0):
        jf(eqx.tree_at(lambda s: s.objects[0].material.es, scene, jnp.asarray(es, jnp.float64)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_float32_and_float64_gradients_agree(dtype):
    s64 = sphere_on_plane(size=12)
    s = s64.astype(dtype)
    fx = dt.effects(s, shadows=True, specular=True, ambient=True)
    g = jax.grad(
        lambda es: jnp.mean(dt.render(eqx.tree_at(lambda t: t.objects[0].material.es, s, es), effects=fx))
    )(s.objects[0].material.es)
    g64 = jax.grad(
        lambda es: jnp.mean(dt.render(eqx.tree_at(lambda t: t.objects[0].material.es, s64, es), effects=fx))
    )(s64.objects[0].material.es)
    assert g.dtype == dtype
    np.testing.assert_allclose(float(g), float(g64), rtol=1e-4 if dtype == jnp.float32 else 1e-12)


HARD = {
    "es=1": dict(es=1.0),
    "es=1e4": dict(es=1e4),
    "cs=0": dict(cs=0.0),
    "light at the eye": dict(light=(0.0, 0.0, 5.0)),
    "light on the surface": dict(light=(0.0, 0.0, 1.0)),
    "light inside": dict(light=(0.0, 0.2, 0.1)),
    "grazing light": dict(light=(100.0, 0.0, 0.0)),
    "nothing hit": dict(eye=(0.0, 50.0, 5.0)),
}


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("case", list(HARD))
def test_hard_cases_are_finite(case, dtype):
    scene = one_sphere(size=12, dtype=dtype, **HARD[case])
    fx = dt.effects(scene, specular=True, ambient=True, shadows=True)

    def loss(s):
        return jnp.sum(dt.render(s, effects=fx, samples=2) ** 2)

    img = dt.render(scene, effects=fx)
    g = jax.grad(loss)(scene)
    assert np.isfinite(np.asarray(img)).all()
    for leaf in jax.tree.leaves(g):
        assert np.isfinite(np.asarray(leaf)).all(), case


def test_tangent_ray_is_finite():
    # A sphere placed so that the centre ray of the image grazes it exactly.
    scene = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=9, height=9),
        [dt.Sphere((1.0, 0.0, 0.0), 1.0, dt.Material(0.5, 0.5, 10.0))],
        [dt.PointLight((0.0, 5.0, 5.0), 1.0)],
    ).astype(jnp.float64)
    g = jax.grad(lambda s: jnp.sum(dt.render(s)))(scene)
    for leaf in jax.tree.leaves(g):
        assert np.isfinite(np.asarray(leaf)).all()


def _weights(scene):
    return jax.random.uniform(jax.random.key(2), (scene.camera.height, scene.camera.width, 3), scene.dtype)


def test_geometry_is_held_and_the_lighting_is_not():
    # The whole scene differentiated at once, eagerly and jitted: the camera and the
    # objects' shapes get exactly zero, every other leaf what it gets alone.
    scene = sphere_on_plane(size=12)
    w = _weights(scene)
    fx = dt.effects(scene, shadows=True, specular=True, ambient=True)

    def loss(s):
        return jnp.sum(w * dt.render(s, effects=fx))

    for g in (jax.grad(loss)(scene), jax.jit(jax.grad(loss))(scene)):
        shapes = [g.camera] + [eqx.tree_at(lambda o: o.material, o, None) for o in g.objects]
        for leaf in jax.tree.leaves(shapes):
            assert np.all(np.asarray(leaf) == 0)
        for name in ("ci0", "es2", "intensity1", "ambient", "background", "position0", "direction1"):
            get = PARAMS[name]
            alone = jax.grad(lambda x, get=get: loss(eqx.tree_at(get, scene, x)))(get(scene))
            np.testing.assert_allclose(np.asarray(get(g)), np.asarray(alone), rtol=1e-12, atol=1e-14)
        assert np.any(np.asarray(g.lights[0].position) != 0)


@pytest.mark.parametrize("kw", [{}, {"samples": 2}, {"samples": 3, "adaptive": True, "capacity": 144}])
def test_jit_render_is_the_render_bit_for_bit(kw):
    # Under an outer jit the geometry pass is one program with its nearest hits and its
    # lighting stored (`_ops.materialise`): the same bits as the separate programs.
    scene = dt.example_scene("three_spheres", size=12)
    fx = dt.effects(scene)
    img = np.asarray(dt.render(scene, effects=fx, **kw))
    jitted = np.asarray(jax.jit(lambda s: dt.render(s, effects=fx, **kw))(scene))
    np.testing.assert_array_equal(jitted, img)
    jaxpr = str(jax.make_jaxpr(lambda s: dt.render(s, effects=fx, **kw))(scene))
    assert "reduce_max" in jaxpr  # the stored outputs


def test_gradient_of_materials_runs_the_geometry_pass_untransformed():
    # Eagerly, a material's gradient calls the geometry programs with concrete numbers
    # only (no tracer reaches them), and jitted with the scene closed over, the geometry
    # is computed once while tracing: the jaxpr has no ray-sphere square root.
    from difftrace import _passes

    scene = dt.example_scene("three_spheres", size=12)
    w = _weights(scene)
    seen = []
    original = _passes._nearest_program

    def spy(flat, *args, **kw):
        seen.append(any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((flat[0], args))))
        return original(flat, *args, **kw)

    def loss(es):
        return jnp.sum(w * dt.render(eqx.tree_at(lambda s: s.objects[0].material.es, scene, es)))

    es = scene.objects[0].material.es
    try:
        _passes._nearest_program = spy
        g = jax.grad(loss)(es)
        jaxpr = str(jax.make_jaxpr(jax.grad(loss))(es))
    finally:
        _passes._nearest_program = original
    assert seen and not any(seen)
    assert "sqrt" not in jaxpr
    np.testing.assert_allclose(float(g), float(jax.jit(jax.grad(loss))(es)), rtol=1e-12)
    fd = central_difference(loss, es, eps=1e-6)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-6)
