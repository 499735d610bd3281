"""The brightness equation: closed forms, the clamps, R.E (not R.L), a numpy oracle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from helpers import numpy_shading, one_sphere, sphere_on_plane


def _single(ci, cs, es, ambient, intensity, ndotl, rdote):
    a = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    nl, re = a([[ndotl]]), a([[rdote]])
    return np.asarray(
        dt.brightness(
            a(ci)[:, None], a([cs]), a([es]), a(ambient), a(intensity)[:, None], nl, dt.log_rdote(nl, re)
        )[:, 0]
    )


def test_closed_form_n_l_e_coincide():
    # N = L = E: N.L = 1 and R = N, so R.E = 1: B = A*Ci + I*Ci + I*Cs exactly.
    A, ci, I, cs = np.array([0.1, 0.2, 0.3]), np.array([0.8, 0.5, 0.25]), np.array([1.0, 0.5, 2.0]), 0.375
    got = _single(ci, cs, 17.0, A, I, 1.0, 1.0)
    np.testing.assert_array_equal(got, A * ci + I * ci + I * cs)


def test_closed_form_half_angle_highlight():
    # N.L = 0.5 with R = E: B = A*Ci + I*Ci/2 + I*Cs.
    A, ci, I, cs = np.array([0.1, 0.1, 0.1]), np.array([0.5, 0.25, 1.0]), np.array([2.0, 1.0, 0.5]), 0.5
    got = _single(ci, cs, 33.0, A, I, 0.5, 1.0)
    np.testing.assert_allclose(got, A * ci + I * ci / 2 + I * cs, rtol=0, atol=1e-15)


def test_closed_form_on_a_rendered_pixel():
    # Eye and light on the same ray through the sphere's nearest point: the centre pixel
    # of an odd-sized image sees N = L = E.
    scene = one_sphere(
        size=15,
        light=(0.0, 0.0, 5.0),
        ci=(0.8, 0.5, 0.25),
        cs=0.375,
        es=12.0,
        ambient=(0.1, 0.2, 0.3),
        intensity=(1.0, 0.5, 2.0),
    )
    img = np.asarray(dt.render(scene))
    A, ci, I = np.array([0.1, 0.2, 0.3]), np.array([0.8, 0.5, 0.25]), np.array([1.0, 0.5, 2.0])
    np.testing.assert_allclose(img[7, 7], A * ci + I * ci + I * 0.375, rtol=1e-12)


def test_negative_dot_products_contribute_nothing():
    # Light behind the surface: only ambient; and no highlight on the dark side even if
    # R.E > 0 there.
    got = _single([0.5, 0.5, 0.5], 1.0, 2.0, [0.1, 0.1, 0.1], [1.0, 1.0, 1.0], -0.3, 0.9)
    np.testing.assert_array_equal(got, [0.05, 0.05, 0.05])
    # Highlight pointing away (R.E < 0): diffuse only.
    got = _single([0.5, 0.5, 0.5], 1.0, 2.0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.4, -0.9)
    np.testing.assert_array_equal(got, [0.2, 0.2, 0.2])


def test_specular_uses_r_dot_e_not_r_dot_l():
    # R.L does not depend on the eye; R.E does. Moving the eye around a sphere with a fixed
    # light must move the highlight, and the highlight sits where R = E.
    a = one_sphere(size=31, eye=(0.0, 0.0, 5.0), light=(0.0, 0.0, 5.0), ci=0.0, cs=1.0, es=50.0, ambient=0.0)
    img = np.asarray(dt.render(a))[..., 0]
    assert np.unravel_index(np.argmax(img), img.shape) == (15, 15)
    b = one_sphere(size=31, eye=(0.0, 0.0, 5.0), light=(5.0, 0.0, 0.0), ci=0.0, cs=1.0, es=50.0, ambient=0.0)
    img_b = np.asarray(dt.render(b))[..., 0]
    # The highlight is at the half vector between eye and light: to the right of centre
    # in the image (x grows to the right for a camera looking down -z).
    r, c = np.unravel_index(np.argmax(img_b), img_b.shape)
    assert r == 15 and c > 18


@pytest.mark.parametrize("size", [24, 23])
def test_matches_numpy_reference_pixel_by_pixel(size):
    # 23 x 23 = 529 samples: the passes pad to a multiple of 64 and cut the padding off.
    scene = sphere_on_plane(size=size)
    gb = dt.trace(scene)
    assert gb.object_id.shape == (size * size,)
    got = np.asarray(dt.shade_samples(gb, scene))
    ref = numpy_shading(scene, gb)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    img = np.asarray(dt.render(scene))
    np.testing.assert_allclose(img, ref.T.reshape(size, size, 3), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_is_kept(dtype):
    scene = sphere_on_plane(size=8, dtype=dtype)
    img = dt.render(scene)
    assert img.dtype == dtype
    assert img.shape == (8, 8, 3)


def test_ambient_is_added_once_and_never_shadowed():
    scene = sphere_on_plane(size=16)
    lit = np.asarray(dt.render(scene))
    dark = scene
    import equinox as eqx

    dark = eqx.tree_at(
        lambda s: s.lights,
        scene,
        tuple(eqx.tree_at(lambda light: light.intensity, light, jnp.zeros(3)) for light in scene.lights),
    )
    amb_only = np.asarray(dt.render(dark))
    gb = dt.trace(scene)
    ids = np.asarray(gb.object_id).reshape(16, 16)
    for i, o in enumerate(scene.objects):
        mask = ids == i
        expect = np.asarray(scene.ambient) * np.asarray(o.material.ci)
        np.testing.assert_allclose(amb_only[mask], np.broadcast_to(expect, amb_only[mask].shape), rtol=1e-14)
    assert (lit >= amb_only - 1e-15).all()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("rdote", ["subnormal", "tiny", 0.0, -0.5, 1.0])
@pytest.mark.parametrize("es", [1.0, 17.0, 1e4])
def test_power_derivatives_finite_down_to_subnormal_r_e(dtype, rdote, es):
    # max(0, R.E)**Es through log R.E (taken by the geometry pass) and one exponential:
    # value and derivatives w.r.t. N.L, R.E, Es and Cs stay finite where R.E is 0,
    # negative, or subnormal (1/R.E overflows there), and the value is the power.
    tiny = float(jnp.finfo(dtype).tiny)
    r = {"subnormal": tiny / 4, "tiny": tiny}.get(rdote, rdote)

    def b(params):
        ndotl, rdote, es, cs = (p.reshape(1, 1) for p in params)
        out = dt.brightness(
            jnp.full((3, 1), 0.5, dtype),
            cs[0],
            es[0],
            None,
            jnp.ones((3, 1), dtype),
            ndotl,
            dt.log_rdote(ndotl, rdote),
        )
        return jnp.sum(out)

    params = tuple(jnp.asarray(x, dtype) for x in (0.6, r, es, 0.5))
    value, grads = jax.value_and_grad(b)(params)
    assert np.isfinite(float(value)) and all(np.isfinite(float(g)) for g in grads)
    specular = float(value) - 3 * 0.5 * 0.6
    expected = 3 * 0.5 * max(r, 0.0) ** es
    np.testing.assert_allclose(specular, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layout", [(5,), (4, 6)])
def test_copies_give_the_same_values_and_derivatives(layout):
    # `copies=True` (what render's shading uses) only changes how the per-sample factors
    # reach the channels: the same bits, and the same derivatives in both modes.
    key = jax.random.split(jax.random.key(4), 6)
    k = 2
    ci = jax.random.uniform(key[0], (3,) + layout, jnp.float64)
    cs = jax.random.uniform(key[1], layout, jnp.float64)
    es = 1 + 30 * jax.random.uniform(key[2], layout, jnp.float64)
    ndotl = jax.random.uniform(key[3], (k,) + layout, jnp.float64, -0.5, 1.0)
    logs = jnp.where(ndotl > 0, jnp.log(jax.random.uniform(key[4], (k,) + layout, jnp.float64)), -jnp.inf)
    intensity = jax.random.uniform(key[5], (3, k), jnp.float64)
    ambient = jnp.asarray([0.1, 0.2, 0.05])

    def b(x, copies):
        ci, cs, es, intensity = x
        return dt.brightness(ci, cs, es, ambient, intensity, ndotl, logs, copies=copies)

    x = (ci, cs, es, intensity)
    np.testing.assert_array_equal(np.asarray(b(x, True)), np.asarray(b(x, False)))
    w = jax.random.uniform(jax.random.key(9), (3,) + layout, jnp.float64)
    g = [jax.grad(lambda x, c=c: jnp.sum(w * b(x, c)))(x) for c in (True, False)]
    for a, c in zip(*g):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-13)
    t = jax.tree.map(jnp.ones_like, x)
    jv = [jax.jvp(lambda x, c=c: b(x, c), (x,), (t,))[1] for c in (True, False)]
    np.testing.assert_allclose(np.asarray(jv[0]), np.asarray(jv[1]), rtol=1e-13)
