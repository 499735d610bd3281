"""A named catalogue of hard cases: finite images, finite gradients and Jacobians,
gradients equal to central differences where the function is smooth, and fits that
recover the truth or say why they cannot. Float32 and float64."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from helpers import central_difference

SIZE = 13  # odd: the centre column sees N.x = 0 exactly


def sphere(ci=(0.7, 0.5, 0.3), cs=0.5, es=20.0, center=(0.0, 0.0, 0.0), radius=1.0):
    return dt.Sphere(center, radius, dt.Material(ci, cs, es))


def make(objects=None, lights=None, eye=(0.0, 0.0, 5.0), ambient=0.1):
    return dt.Scene(
        dt.Camera(eye=eye, look_at=(0.0, 0.0, 0.0), fov=35.0, width=SIZE, height=SIZE),
        [sphere()] if objects is None else objects,
        [dt.PointLight((-2.0, 2.0, 4.0), 1.0)] if lights is None else lights,
        ambient=ambient,
    )


# name: (scene, parameters whose gradient is smooth enough to compare with differences)
CASES = {
    "es = 1": (make([sphere(es=1.0)]), "all"),
    "es = 2": (make([sphere(es=2.0)]), "all"),
    "es = 1000": (make([sphere(es=1000.0)]), "all"),
    "es = 1e4": (make([sphere(es=1e4)]), "all"),
    "cs = 0": (make([sphere(cs=0.0)]), "all"),
    "ci = 0, cs = 1": (make([sphere(ci=0.0, cs=1.0)]), "all"),
    "ci = 1, cs = 0": (make([sphere(ci=1.0, cs=0.0)]), "all"),
    "terminator N.L = 0 exactly": (make(lights=[dt.DirectionalLight((-1.0, 0.0, 0.0), 1.0)]), "materials"),
    "grazing light": (make(lights=[dt.PointLight((100.0, 0.0, 0.3), 1.0)]), "materials"),
    "R.E <= 0 on lit pixels": (make(lights=[dt.DirectionalLight((-1.0, 0.0, 0.3), 1.0)]), "materials"),
    "tangent ray": (make([sphere(center=(1.0, 0.0, 0.0))]), "materials"),
    "light on the surface": (make(lights=[dt.PointLight((0.0, 0.0, 1.0), 1.0)]), "materials"),
    "light inside the sphere": (make(lights=[dt.PointLight((0.1, 0.2, 0.0), 1.0)]), "all"),
    "light at the eye": (make(lights=[dt.PointLight((0.0, 0.0, 5.0), 1.0)]), "materials"),
    "eye inside the sphere": (make([sphere(radius=8.0)]), "all"),
    "coincident spheres": (make([sphere(), sphere(ci=0.2)]), "materials"),
    "sphere behind the camera": (make([sphere(center=(0.0, 0.0, 9.0))]), "none"),
    "nothing hit": (make(eye=(0.0, 40.0, 5.0)), "none"),
    "very bright light": (make(lights=[dt.PointLight((-2.0, 2.0, 4.0), 1e6)]), "all"),
    "very dim light": (make(lights=[dt.PointLight((-2.0, 2.0, 4.0), 1e-30)], ambient=0.0), "none"),
    "one-pixel object": (make([sphere(radius=0.03)]), "materials"),
}

GETTERS = {
    "ci": lambda s: s.objects[0].material.ci,
    "cs": lambda s: s.objects[0].material.cs,
    "es": lambda s: s.objects[0].material.es,
    "intensity": lambda s: s.lights[0].intensity,
    "ambient": lambda s: s.ambient,
}
POSITION = {"position": lambda s: s.lights[0].position}


def _everything(scene):
    return dt.effects(scene, shadows=True, specular=True, ambient=True, channels=3)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("name", list(CASES))
def test_finite_image_gradient_and_jacobian(name, dtype):
    scene = CASES[name][0].astype(dtype)
    fx = _everything(scene)
    img = dt.render(scene, effects=fx)
    assert np.isfinite(np.asarray(img)).all()
    g = jax.grad(lambda s: jnp.sum(dt.render(s, effects=fx) ** 2))(scene)
    for leaf in jax.tree.leaves(g):
        assert np.isfinite(np.asarray(leaf)).all(), name
    J = jax.jacfwd(lambda e: dt.render(eqx.tree_at(GETTERS["es"], scene, e), effects=fx))(
        GETTERS["es"](scene)
    )
    assert np.isfinite(np.asarray(J)).all()


@functools.partial(jax.jit, static_argnums=2)
def _weighted(scene, w, fx):
    return jnp.sum(w * dt.render(scene, effects=fx))


@pytest.mark.parametrize("name", [n for n, (_, which) in CASES.items() if which != "none"])
def test_gradient_equals_central_differences(name):
    scene, which = CASES[name]
    scene = scene.astype(jnp.float64)
    fx = _everything(scene)
    w = jax.random.uniform(jax.random.key(3), (SIZE, SIZE, 3), jnp.float64)
    getters = dict(GETTERS)
    if which == "all" and isinstance(scene.lights[0], dt.PointLight):
        getters.update(POSITION)
    # Each parameter's gradient is taken on its own: an exactly tangent ray can hit in
    # one compiled program and miss in another (the discriminant is 0 up to rounding,
    # and the program that also differentiates the camera rounds differently).
    # The differences step just outside [0, 1] at the bounds, where the equation is
    # still defined; the jitted loss (one compile per scene structure) skips the checks
    # that reject such a concrete scene.
    for pname, get in getters.items():
        x0 = get(scene)
        scale = max(1.0, float(jnp.max(jnp.abs(x0))))
        # The very bright light's loss is about 1e8: its rounding (1e-8) over a step of
        # 1e-6 would swamp the small gradients (ambient: 17); a larger step keeps the
        # central differences' truncation error below 1e-6 relative here.
        step = 1e-3 if name == "very bright light" else 1e-6
        fd = central_difference(
            lambda x, get=get: _weighted(eqx.tree_at(get, scene, x), w, fx), x0, eps=step * scale
        )
        g = np.asarray(jax.grad(lambda x, get=get: _weighted(eqx.tree_at(get, scene, x), w, fx))(x0))
        np.testing.assert_allclose(
            g, fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(fd).max()), err_msg=f"{name}: {pname}"
        )


FIT_CASES = [
    "es = 2",
    "es = 1000",
    "cs = 0",
    "ci = 1, cs = 0",
    "grazing light",
    "eye inside the sphere",
    "one-pixel object",
    "sphere behind the camera",
    "very dim light",
]


@pytest.mark.parametrize("name", FIT_CASES)
def test_fit_recovers_or_says_why(name):
    truth = CASES[name][0].astype(jnp.float64)
    target = np.asarray(dt.render(truth))
    if not np.any(target != 0):
        with pytest.raises(fitting.TargetError, match="all black"):
            fitting.fit(truth, target)
        return
    r = fitting.fit(
        truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(truth.objects)), target, truth=truth
    )
    ok = r.success and r.max_relative_error() <= 1e-6
    explained = [
        w
        for w in r.warnings
        if "not identifiable" in w
        or "ended on its bound" in w
        or "covers no" in w
        or "strongly correlated" in w
    ]
    assert ok or explained, r.summary()
    if not ok:  # whatever is wrong must be among the flagged parameters
        flagged = set(r.at_bound) | {
            n for n in r.names if any(n in w or n.rsplit(".", 1)[0] + " " in w for w in explained)
        }
        bad = [
            n
            for i, n in enumerate(r.names)
            if abs(r.values[i] - r.truth[i]) > 1e-6 * max(1.0, abs(r.truth[i])) and n not in flagged
        ]
        assert not bad, (bad, r.summary())


def test_a_far_sphere_renders_in_float32_as_in_float64_to_its_rounding():
    # A sphere 30 radii from the eye: its discriminant b^2 - (oc.oc - r^2) in the
    # textbook form loses 900x the sphere's size squared to cancellation, and a float32
    # render's highlight (es 40) was 2.6e-3 from float64's. As r^2 minus the squared
    # distance from the centre to the ray: 1.4e-4, what the hit point's own rounding
    # (30 times float32's, through the highlight's power) gives.
    d = 30.0
    ball = sphere(ci=(0.6, 0.5, 0.4), cs=0.5, es=40.0)
    camera = dt.Camera(eye=(0.0, 0.0, -d), look_at=(0.0, 0.0, 0.0), fov=float(2 * np.degrees(np.arctan(1.3 / d))),
                       width=48, height=48)
    scene = dt.Scene(camera, [ball], [dt.PointLight((-2 * d, 2 * d, -2 * d), 1.0)], ambient=0.1).astype(jnp.float64)
    exact = np.asarray(dt.render(scene))
    single = np.asarray(dt.render(scene.astype(jnp.float32)), np.float64)
    assert np.max(np.abs(single - exact)) < 4e-4, np.max(np.abs(single - exact))
