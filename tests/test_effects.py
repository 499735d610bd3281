"""Simulate only what the scene calls for: the decisions, their exactness, and proof
that the pruned program lacks the work (counted in the jaxpr)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from difftrace import _passes
from helpers import _equations, count_primitives, one_sphere, primitive_elements, sphere_on_plane


def test_single_sphere_needs_no_shadows():
    fx = dt.effects(one_sphere())
    assert fx.shadows == (False,)
    assert "cannot shadow itself" in str(fx)


def test_sphere_on_plane_below_light_needs_shadows():
    fx = dt.effects(sphere_on_plane(directional=False))
    assert fx.shadows == (True,)
    assert "may shadow" in str(fx)


def test_plane_cannot_shadow_a_sphere_on_the_lights_side_but_the_sphere_can_shadow_it():
    s = dt.Scene(
        dt.Camera(eye=(0.0, 2.0, 5.0), width=8, height=8),
        [dt.Sphere((0.0, 1.0, 0.0), 0.5), dt.Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))],
        [dt.PointLight((0.0, 5.0, 0.0))],
    )
    assert s.objects[1].cannot_occlude(s.objects[0], s.lights[0])
    assert not s.objects[0].cannot_occlude(s.objects[1], s.lights[0])
    assert dt.effects(s).shadows == (True,)


def test_sphere_on_the_far_side_of_a_plane_from_the_light():
    # Plane at y=0 facing up, light above, sphere below the plane: the plane may shadow
    # the sphere, so shadows stay on.
    s = dt.Scene(
        dt.Camera(eye=(0.0, 2.0, 5.0), width=8, height=8),
        [dt.Sphere((0.0, -2.0, 0.0), 0.5), dt.Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))],
        [dt.PointLight((0.0, 5.0, 0.0))],
    )
    assert not s.objects[1].cannot_occlude(s.objects[0], s.lights[0])


def test_two_spheres_above_a_plane_light_above_still_need_shadows():
    s = sphere_on_plane(directional=False)
    assert dt.effects(s).shadows == (True,)


def _plane_over_sphere(eye_y):
    # Plane y = 0 facing up, light above, a sphere below the plane; the eye above it
    # (the sphere is hidden behind the plane) or below it.
    return dt.Scene(
        dt.Camera(eye=(0.0, eye_y, 5.0), look_at=(0.0, -2.0, 0.0), width=12, height=12),
        [
            dt.Sphere((0.0, -2.0, 0.0), 0.5),
            dt.Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
            dt.Sphere((1.0, 1.0, 0.0), 0.4),
        ],
        [dt.PointLight((0.0, 5.0, 0.0))],
    ).astype(jnp.float64)


def test_a_plane_with_the_eye_and_the_light_on_one_side_is_no_occluder():
    # Every point it could shadow lies beyond it, hidden from the eye; with the eye
    # beyond it too, the points under the plane are seen and the plane shadows them.
    above, below = _plane_over_sphere(2.0), _plane_over_sphere(-1.0)
    assert dt.effects(above).occluders == ((0, 2),)
    assert "not [1]" in str(dt.effects(above))
    assert dt.effects(below).occluders == ((0, 1, 2),)
    for s in (above, below):
        pruned = np.asarray(dt.render(s, samples=2))
        full = np.asarray(dt.render(s, samples=2, effects=dt.effects(s, shadows=True)))
        np.testing.assert_array_equal(pruned, full)
    # The scene below does show the plane's shadow: the light is blocked somewhere.
    gb = dt.trace(below)
    assert not np.asarray(gb.visible).all()


def test_left_out_occluders_are_not_traced():
    # Two spheres above a plane, a point light above: the plane is no occluder, and the
    # shadow pass lacks exactly its segment test (two `and`, one `or` in the test and
    # one in the fold over occluders, per sample).
    s = sphere_on_plane(directional=False)
    pruned, forced = dt.effects(s), dt.effects(s, shadows=True)
    assert pruned.occluders == ((0, 2),) and forced.occluders == ((0, 1, 2),)
    n_pix = 16 * 16
    jp, jf = _trace_jaxpr(s, pruned), _trace_jaxpr(s, forced)
    assert primitive_elements(jf, "and") - primitive_elements(jp, "and") == 2 * n_pix
    assert primitive_elements(jf, "or") - primitive_elements(jp, "or") == 2 * n_pix
    assert primitive_elements(jf, "sqrt") - primitive_elements(jp, "sqrt") < n_pix  # spheres: all kept
    np.testing.assert_array_equal(
        np.asarray(dt.render(s, samples=3, adaptive=True)),
        np.asarray(dt.render(s, samples=3, adaptive=True, effects=forced)),
    )


def test_occluders_override_and_bad_values():
    s = sphere_on_plane(directional=False)
    fx = dt.effects(s, occluders=((2,),))
    assert fx.shadows == (True,) and fx.occluders == ((2,),)
    assert dt.effects(s, occluders=((),)).shadows == (False,)
    with pytest.raises(ValueError, match="occluders needs 1 entries"):
        dt.effects(s, occluders=((0,), (1,)))
    with pytest.raises(ValueError, match=r"occluders\[0\] names objects \[3\]; the scene has 3"):
        dt.effects(s, occluders=((0, 3),))
    # Entries that are not tuples of integers (the tests' type-checking hook refuses
    # them at `effects`' annotation first; without it, this is the message).
    from difftrace._effects import _checked_occluders

    message = r"occluders\[0\] must be a tuple of object indices \(integers\), got "
    for bad, shown in (((0,), "0"), (((1.5,),), r"\(1.5,\)"), ((("a",),), r"\('a',\)")):
        with pytest.raises(ValueError, match=message + shown + "$"):
            _checked_occluders(bad, 1, 3)
    with pytest.raises(ValueError, match="not both"):
        dt.effects(s, shadows=True, occluders=((0,),))
    with pytest.raises(ValueError, match=r"occluders\[0\] = \(\) disagrees with shadows\[0\] = True"):
        dt.Effects((True,), True, True, 3, (), ((),))


def test_specular_ambient_channels_decisions():
    s = one_sphere(cs=0.0, ambient=0.0, ci=0.5, intensity=1.0)
    s = eqx.tree_at(lambda t: t.background, s, jnp.full(3, 0.2))
    fx = dt.effects(s)
    assert (fx.specular, fx.ambient, fx.channels) == (False, False, 1)
    fx = dt.effects(one_sphere())
    assert (fx.specular, fx.ambient, fx.channels) == (True, True, 3)


def test_overrides():
    s = one_sphere()
    fx = dt.effects(s, shadows=True, specular=False, ambient=False, channels=3)
    assert fx.shadows == (True,) and not fx.specular and not fx.ambient
    assert "forced" in str(fx)
    with pytest.raises(ValueError, match="shadows needs 1 flags"):
        dt.effects(s, shadows=(True, False))


def test_traced_values_decide_conservatively():
    s = one_sphere(cs=0.0)
    seen = {}

    def f(scene):
        seen["fx"] = dt.effects(scene)
        return 0.0

    jax.jit(f)(s)
    assert seen["fx"].specular and seen["fx"].ambient and seen["fx"].channels == 3


SCENES = {
    "one sphere, cs=0, grey": lambda: one_sphere(cs=0.0, ci=0.6, intensity=0.9, ambient=0.0),
    "one sphere": lambda: one_sphere(),
    "sphere on plane": lambda: sphere_on_plane(),
}


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("kw", [{}, {"samples": 3}, {"samples": 3, "adaptive": True}])
def test_pruning_is_exact(name, kw):
    s = SCENES[name]()
    everything = dt.effects(s, shadows=True, specular=True, ambient=True, channels=3)
    pruned = dt.render(s, **kw)
    full = dt.render(s, effects=everything, **kw)
    np.testing.assert_allclose(np.asarray(pruned), np.asarray(full), rtol=1e-14, atol=1e-15)


def _trace_jaxpr(scene, fx):
    return jax.make_jaxpr(lambda sc: _passes._trace_samples(sc, fx, "grid", 1))(scene)


def _shade_jaxpr(scene, fx):
    gb = dt.trace(scene, effects=fx)
    return jax.make_jaxpr(dt.shade)(gb, scene)


def _programs(jaxpr):
    return {e.params.get("name") for e in _equations(jaxpr)} - {None}


def test_pruned_program_traces_no_shadow_rays():
    s = one_sphere()
    off = dt.effects(s)
    on = dt.effects(s, shadows=True)
    # Shadow rays are a program of their own, compiled only where some light needs them.
    assert "_occlusion_program" in _programs(_trace_jaxpr(s, on))
    assert "_occlusion_program" not in _programs(_trace_jaxpr(s, off))
    # One sqrt per sphere intersection call site: the shadow pass adds the segment test
    # against the sphere, one sqrt per sample, and nothing else (the segment to the
    # point light is not normalised: no sqrt and no division for its direction).
    n_pix = 16 * 16
    jon, joff = _trace_jaxpr(s, on), _trace_jaxpr(s, off)
    assert count_primitives(jon, "sqrt") == count_primitives(joff, "sqrt") + 1
    assert primitive_elements(jon, "sqrt") - primitive_elements(joff, "sqrt") == n_pix
    # No division per sample (one scalar: the packed geometry's 1/radius, unused there).
    assert primitive_elements(jon, "div") - primitive_elements(joff, "div") < n_pix
    # The same with the shadow of one of two lights pruned: the directional light's
    # shadow rays (its direction is one vector, no per-sample sqrt) cost one
    # intersection per sphere and sample, and pruning them saves exactly that.
    s2 = sphere_on_plane()
    both = dt.effects(s2)
    one = dt.effects(s2, occluders=(both.occluders[0], ()))  # the point light's as decided
    assert both.shadows == (True, True) and one.shadows == (True, False)
    n_spheres = 2
    saved = primitive_elements(_trace_jaxpr(s2, both), "sqrt") - primitive_elements(
        _trace_jaxpr(s2, one), "sqrt"
    )
    assert saved == n_spheres * n_pix + 1  # + 1: normalising the light's direction


def test_pruned_program_has_no_specular_or_ambient_work():
    s = one_sphere(cs=0.0, ambient=0.0)
    fx = dt.effects(s)
    on = dt.effects(s, specular=True, ambient=True)
    assert count_primitives(_shade_jaxpr(s, fx), "exp") == 0
    assert count_primitives(_shade_jaxpr(s, on), "exp") == 1  # one light: one power
    # The power's logarithm is geometry (taken once, by the trace), and only with the
    # specular effect; shading takes none.
    assert count_primitives(_shade_jaxpr(s, on), "log") == 0
    assert count_primitives(_trace_jaxpr(s, on), "log") == 1
    assert count_primitives(_trace_jaxpr(s, fx), "log") == 0
    assert count_primitives(_shade_jaxpr(s, on), "add") > count_primitives(_shade_jaxpr(s, fx), "add")


def test_grey_scene_shades_one_channel():
    s = one_sphere(ci=0.6, intensity=0.9)
    s_bg = eqx.tree_at(lambda t: t.background, s, jnp.full(3, 0.1))
    fx = dt.effects(s_bg)
    assert fx.channels == 1
    gb = dt.trace(s_bg, effects=fx)
    jaxpr = jax.make_jaxpr(dt.shade_samples)(gb, s_bg)
    out = jaxpr.jaxpr.outvars[0].aval.shape
    assert out[0] == 1


def _eye_inside_sphere():
    return dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 0.2), look_at=(0.0, 0.0, -1.0), fov=60.0, width=16, height=16),
        [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.8, 0.5, 0.3), 0.3, 10.0))],
        [dt.PointLight((0.0, 0.0, 5.0), 1.0)],
        ambient=0.1,
    ).astype(jnp.float64)


def _planes_at_an_acute_crease():
    # A wall leaning over a floor (59 degrees between them on the visible side), the eye
    # and the light on the visible side of both, the camera zoomed onto the crease: an
    # offset along the floor's normal stepped through the wall.
    return dt.Scene(
        dt.Camera(eye=(3.0, 1.0, 4.0), look_at=(0.0, 0.0, 0.0), fov=0.01, width=32, height=32),
        [
            dt.Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), dt.Material(0.7, 0.0, 1.0)),
            dt.Plane((0.0, 0.0, 0.0), (1.0, -0.6, 0.0), dt.Material(0.5, 0.0, 1.0)),
        ],
        [dt.PointLight((4.0, 3.0, 2.0), 1.0)],
        ambient=0.05,
    ).astype(jnp.float64)


def _agree(s, **kw):
    """pruned == every effect forced == under jax.jit, to rounding."""
    forced = np.asarray(dt.render(s, effects=dt.effects(s, shadows=True, specular=True, ambient=True, channels=3), **kw))
    pruned = np.asarray(dt.render(s, **kw))
    jitted = np.asarray(jax.jit(lambda sc: dt.render(sc, **kw))(s))
    np.testing.assert_allclose(pruned, forced, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jitted, forced, rtol=1e-12, atol=1e-12)
    return forced


def test_a_sphere_shadows_its_own_inside_seen_from_within():
    s = _eye_inside_sphere()
    fx = dt.effects(s)
    assert fx.shadows == (True,) and fx.occluders == ((0,),)
    assert "its own inside" in str(fx)
    img = _agree(s)
    # Inside a closed sphere with the light outside, every visible point is dark but for
    # the ambient term: A * Ci.
    np.testing.assert_allclose(img, np.broadcast_to(0.1 * np.array([0.8, 0.5, 0.3]), img.shape), atol=1e-12)


def test_pruning_agrees_with_shadow_rays_at_an_acute_crease_of_two_planes():
    s = _planes_at_an_acute_crease()
    assert dt.effects(s).shadows == (False,)
    img = _agree(s)
    # Both planes lit everywhere: no pixel is at the ambient level alone.
    assert img.min() > 0.05 * 0.7 + 1e-3


def test_trace_keeps_what_shading_any_materials_needs():
    # Traced at cs = 0, A = 0 and grey colours: shading other values is exact, and the
    # derivatives for cs, A and each channel of ci are those of render.
    s = one_sphere(ci=0.5, cs=0.0, ambient=0.0, intensity=1.0)
    gb = dt.trace(s)
    assert gb.effects.specular and gb.effects.ambient and gb.effects.channels == 3
    other = eqx.tree_at(lambda t: (t.objects[0].material.cs, t.ambient), s, (jnp.asarray(0.4), jnp.full(3, 0.2)))
    other = eqx.tree_at(lambda t: t.objects[0].material.ci, other, jnp.asarray([0.9, 0.1, 0.5]))
    np.testing.assert_allclose(np.asarray(dt.shade(gb, other)), np.asarray(dt.render(other)), rtol=1e-13, atol=1e-14)
    w = jnp.asarray(np.random.default_rng(0).random((16, 16, 3)))
    g_shade = jax.grad(lambda sc: jnp.sum(w * dt.shade(gb, sc)))(s)
    g_render = jax.grad(lambda sc: jnp.sum(w * dt.render(sc)))(s)
    m_s, m_r = g_shade.objects[0].material, g_render.objects[0].material
    assert float(m_r.cs) != 0 and abs(float(m_s.cs) - float(m_r.cs)) < 1e-9 * abs(float(m_r.cs))
    np.testing.assert_allclose(np.asarray(g_shade.ambient), np.asarray(g_render.ambient), rtol=1e-10)
    assert np.all(np.asarray(g_shade.ambient) != 0)
    np.testing.assert_allclose(np.asarray(m_s.ci), np.asarray(m_r.ci), rtol=1e-10)
    assert len(set(np.asarray(m_s.ci).round(6).tolist())) == 3  # not all in channel 0


def test_shade_refuses_a_scene_that_needs_a_pruned_effect():
    s = one_sphere(ci=0.5, cs=0.0, ambient=0.0, intensity=1.0)
    s = eqx.tree_at(lambda t: t.background, s, jnp.full(3, 0.1))
    gb = dt.trace(s, effects=dt.effects(s))
    assert not gb.effects.specular and not gb.effects.ambient and gb.effects.channels == 1
    dt.shade(gb, s)  # the scene it was pruned for is fine
    cases = {
        "cs = 0.3 needs the specular term": eqx.tree_at(lambda t: t.objects[0].material.cs, s, jnp.asarray(0.3)),
        "ambient = .* needs the ambient term": eqx.tree_at(lambda t: t.ambient, s, jnp.full(3, 0.1)),
        r"ci = \[0.5, 0.2, 0.5\] is not grey": eqx.tree_at(
            lambda t: t.objects[0].material.ci, s, jnp.asarray([0.5, 0.2, 0.5])
        ),
    }
    for msg, bad in cases.items():
        with pytest.raises(ValueError, match=msg):
            dt.shade(gb, bad)


def test_jit_first_in_a_fresh_process():
    # A process whose first render runs under jax.jit (a cached tracer broke every later
    # render of that process).
    import subprocess
    import sys

    code = (
        "import jax, numpy as np, difftrace as dt\n"
        "s = dt.example_scene('one_sphere')\n"
        "a = jax.jit(dt.render)(s)\n"
        "b = dt.render(s)\n"
        "c = dt.render(s, samples=2, adaptive=True)\n"
        "d = jax.jit(lambda t: dt.shade(dt.trace(t), t))(s)\n"
        "assert np.allclose(a, b) and np.allclose(b, d) and np.isfinite(c).all()\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
