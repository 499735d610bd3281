"""Property-based search (hypothesis) over random valid scenes: the image and the
gradients are finite, and the renderer agrees with an independent plain-numpy
evaluation of the equation on the pixels' G-buffer.

CI runs a modest number of examples. To run many more locally:

    HYPOTHESIS_PROFILE=many python -m pytest tests/test_properties.py -q

(`many` is 10,000 examples per test; `HYPOTHESIS_EXAMPLES=N` sets another count.)
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

import difftrace as dt
from helpers import numpy_shading

settings.register_profile(
    "ci",
    max_examples=int(os.environ.get("HYPOTHESIS_EXAMPLES", 25)),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
settings.register_profile(
    "many",
    max_examples=int(os.environ.get("HYPOTHESIS_EXAMPLES", 10_000)),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def at_most(n: int) -> int:
    """The profile's number of examples, at most `n` in CI (a test whose examples are
    slow); the full number under another profile."""
    ci = os.environ.get("HYPOTHESIS_PROFILE", "ci") == "ci"
    return min(settings().max_examples, n) if ci else settings().max_examples

SIZE = 8
unit = st.floats(0.0, 1.0)
coord = st.floats(-3.0, 3.0)
vec = st.tuples(coord, coord, coord)
direction = vec.filter(lambda v: np.linalg.norm(v) > 1e-3)


@st.composite
def materials(draw):
    es = 10 ** draw(st.floats(0.0, 4.0))  # 1 to 1e4, log-uniform
    return dt.Material(tuple(draw(unit) for _ in range(3)), draw(unit), es)


@st.composite
def scenes(draw):
    objects = [
        dt.Sphere(draw(vec), draw(st.floats(0.05, 2.0)), draw(materials()))
        for _ in range(draw(st.integers(1, 2)))
    ]
    if draw(st.booleans()):
        objects.append(dt.Plane(draw(vec), draw(direction), draw(materials())))
    lights = []
    for _ in range(draw(st.integers(1, 2))):
        intensity = tuple(10 ** draw(st.floats(-3.0, 3.0)) for _ in range(3))
        if draw(st.booleans()):
            lights.append(dt.PointLight(tuple(2 * c for c in draw(vec)), intensity))
        else:
            lights.append(dt.DirectionalLight(draw(direction), intensity))
    theta, phi = draw(st.floats(0.0, 2 * np.pi)), draw(st.floats(-1.2, 1.2))
    r = draw(st.floats(4.0, 9.0))
    eye = (r * np.cos(phi) * np.sin(theta), r * np.sin(phi), r * np.cos(phi) * np.cos(theta))
    camera = dt.Camera(
        eye=eye, look_at=(0.0, 0.0, 0.0), fov=draw(st.floats(20.0, 90.0)), width=SIZE, height=SIZE
    )
    return dt.Scene(camera, objects, lights, ambient=draw(unit), background=draw(unit)).astype(jnp.float64)


def _everything(scene):
    return dt.effects(scene, shadows=True, specular=True, ambient=True, channels=3)


@jax.jit
def _loss_and_grad(scene, gb):
    return jax.value_and_grad(lambda s: jnp.sum(dt.shade(gb, s) ** 2))(scene)


def test_light_exactly_in_a_plane_is_flagged_ambiguous_not_wrong():
    s = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 4.0), fov=20.0, width=SIZE, height=SIZE),
        [dt.Plane((0.0, 0.0, 0.0), (0.0, 1.0, 1.0), dt.Material(0.0, 1.0, 1.0))],
        [dt.PointLight((0.0, 0.0, 0.0), 1.0)],
    ).astype(jnp.float64)
    gb = dt.trace(s, effects=_everything(s))
    got = np.asarray(dt.shade_samples(gb, s))
    ref, ambiguous = numpy_shading(s, gb, with_ambiguous=True)
    hit = np.asarray(gb.hit)
    assert ambiguous[hit].all()  # every plane sample: the light lies in the plane
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got[:, ~ambiguous], ref[:, ~ambiguous], rtol=1e-9, atol=1e-12)


def test_eye_a_hair_from_a_plane_matches_numpy():
    # Found by the property search: the eye 3e-253 below a plane, so half the rays hit it
    # at that distance. The renderer was right (E is the unit ray direction); the numpy
    # oracle's |eye - P| underflowed.
    s = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 4.0), fov=20.0, width=SIZE, height=SIZE),
        [
            dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material(0.0, 0.0, 1.0)),
            dt.Plane((0.0, 3.26638377e-253, 0.0), (0.0, 1.0, 0.0), dt.Material(0.0, 1.0, 1.0)),
        ],
        [dt.DirectionalLight((0.0, 1.0, 0.0), 1.0)],
    ).astype(jnp.float64)
    gb = dt.trace(s, effects=_everything(s))
    np.testing.assert_allclose(
        np.asarray(dt.shade_samples(gb, s)), numpy_shading(s, gb), rtol=1e-9, atol=1e-12
    )


@given(scenes())
def test_random_scenes_match_numpy_and_stay_finite(scene):
    gb = dt.trace(scene, effects=_everything(scene))
    got = np.asarray(dt.shade_samples(gb, scene))
    assert np.isfinite(got).all()
    ref, ambiguous = numpy_shading(scene, gb, with_ambiguous=True)
    # Where N.L is 0 to rounding the highlight's on/off switch is rounding (found by the
    # search: a point light exactly in a plane); compare everywhere else.
    np.testing.assert_allclose(got[:, ~ambiguous], ref[:, ~ambiguous], rtol=1e-9, atol=1e-12)
    value, grad = _loss_and_grad(scene, gb)
    assert np.isfinite(float(value))
    for leaf in jax.tree.leaves(grad):
        assert np.isfinite(np.asarray(leaf)).all()


@settings(max_examples=at_most(10))
@given(scenes())
def test_random_scenes_gradient_through_geometry_is_finite(scene):
    # Light positions and directions are differentiated through the whole render.
    fx = _everything(scene)
    g = jax.grad(lambda s: jnp.sum(dt.render(s, effects=fx)))(scene)
    for light in g.lights:
        for leaf in jax.tree.leaves(light):
            assert np.isfinite(np.asarray(leaf)).all()


@st.composite
def scenes_with_eye_anywhere(draw):
    """`scenes`, and sometimes the eye moved inside the first sphere or near a plane."""
    scene = draw(scenes())
    where = draw(st.sampled_from(["as drawn", "inside a sphere", "near a plane"]))
    obj = scene.objects[0] if where == "inside a sphere" else scene.objects[-1]
    if where == "inside a sphere":
        eye = np.asarray(obj.center) + draw(st.floats(0.0, 0.9)) * float(obj.radius) * np.array([0.0, 0.0, 1.0])
    elif where == "near a plane" and isinstance(obj, dt.Plane):
        n = np.asarray(obj.normal) / np.linalg.norm(np.asarray(obj.normal))
        eye = np.asarray(obj.point) + draw(st.floats(-1.0, 1.0)) * n + np.array([0.3, 0.2, 0.1])
    else:
        return scene
    look = eye + np.array([draw(coord), draw(coord), draw(coord)]) + np.array([0.0, 0.0, -1e-2])
    cam = dt.Camera(eye=tuple(eye), look_at=tuple(look), fov=60.0, width=SIZE, height=SIZE)
    return dt.Scene(cam, scene.objects, scene.lights, ambient=scene.ambient, background=scene.background).astype(
        jnp.float64
    )


_jit_render = jax.jit(dt.render)


@settings(max_examples=at_most(15))
@given(scenes_with_eye_anywhere())
def test_random_scenes_pruned_equals_forced_equals_jit(scene):
    # Pruning is exact: the image the effects decision gives equals the image with every
    # effect forced on and the image under jax.jit (where values are unknown), to rounding.
    forced = np.asarray(dt.render(scene, effects=_everything(scene)))
    pruned = np.asarray(dt.render(scene))
    jitted = np.asarray(_jit_render(scene))
    np.testing.assert_allclose(pruned, forced, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(jitted, forced, rtol=1e-9, atol=1e-9)


@settings(max_examples=at_most(6))
@given(scenes())
def test_random_scenes_fit_to_a_report_in_words_and_ordered_ranges(scene):
    # Any valid scene, a noisy target: the fit returns a report (no traceback, also where
    # no object covers a pixel), its summary and warnings have no NaN or inf in words,
    # and every profile range is ordered.
    import re

    import fitting

    image = np.asarray(dt.render(scene))
    target = image + 0.01 * np.random.default_rng(0).normal(size=image.shape)
    r = fitting.fit(scene, target, noise=0.01, truth=scene)
    for line in r.warnings + r.summary().splitlines():
        assert not re.search(r"\b(nan|inf)\b", line, re.IGNORECASE), line
    for ranges in r.intervals.values():
        for lo, hi in ranges.values():
            assert lo is None or hi is None or lo <= hi, ranges
