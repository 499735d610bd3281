"""`fitting.fit_texture`: every texel fitted, with standard errors that hold."""

import time

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from fitting import _stencil, _texture

jax.config.update("jax_enable_x64", True)


def wall(size=32, texels=8, *, seed=0, cs=0.3, es=20.0):
    """A textured wall seen obliquely, lit by a point light: the true scene."""
    true = np.random.default_rng(seed).uniform(0.1, 0.9, (texels, texels, 3))
    plane = dt.Plane(
        (-1.0, 1.0, 0.0),
        (0, 0, -1),
        dt.Material(dt.Texture(true), cs, es),
        u_axis=(1 / 2, 0, 0),
        v_axis=(0, -1 / 2, 0),
    )
    cam = dt.Camera(eye=(0.3, 0.2, -2.2), look_at=(0, 0, 0), fov=52.0, width=size, height=size)
    return dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5), 1.0)], ambient=0.15), true


def ball_views(true, angles, size):
    """A ball with the ci texture `true`, seen from each angle about the vertical axis,
    each view lit from beside its camera."""
    ball = dt.Sphere((0, 0, 0), 1.0, dt.Material(dt.Texture(true), 0.0, 10.0))
    out = []
    for angle in angles:
        eye = (3.2 * np.sin(angle), 0.4, -3.2 * np.cos(angle))
        cam = dt.Camera(eye=eye, look_at=(0, 0, 0), fov=42, width=size, height=size)
        lights = [dt.PointLight((2 * eye[0], 3.0, 2 * eye[2]))]
        out.append(dt.Scene(cam, [ball], lights, ambient=0.3).astype(jnp.float64))
    return out


def start_of(scene, ci=0.5, cs=None, es=None):
    m = scene.objects[0].material
    shape = m.ci.values.shape
    mat = dt.Material(dt.Texture(np.full(shape, ci)), m.cs if cs is None else cs, m.es if es is None else es)
    return eqx.tree_at(lambda s: s.objects[0].material, scene, mat)


def test_a_noise_free_wall_is_recovered_texel_by_texel_with_the_scalars():
    scene, true = wall()
    target = dt.render(scene)
    r = fitting.fit_texture(start_of(scene, cs=0.6, es=12.0), target, free=("ci", "cs", "es"), errors=False)
    assert r.converged, r
    det = r.determined["ci"]
    assert det.sum() > 0.9 * det.size
    np.testing.assert_allclose(r.textures["ci"][det], true[det], atol=1e-9)
    assert abs(r.values["cs"] - 0.3) < 1e-9 and abs(r.values["es"] - 20.0) < 1e-7
    assert r.goodness.verdict == "consistent"


def _spy_stencil(monkeypatch):
    """What each texture fit's standard errors assembled J^T J from (`_texture._assembled`)."""
    seen = []
    assembled = _texture._assembled

    def spy(problem, y, blocks, entries):
        stencil = assembled(problem, y, blocks, entries)
        seen.append({"problem": problem, "y": y, "blocks": blocks, "entries": entries, "stencil": stencil})
        return stencil

    monkeypatch.setattr(_texture, "_assembled", spy)
    return seen


@pytest.mark.parametrize("route", ["stencil", "products"])
def test_probed_standard_errors_match_the_dense_inverse_within_their_stated_error(route, monkeypatch):
    # The probes' solves run on J^T J assembled as a stencil where it reproduces J^T J,
    # else on J^T J's own products (forced here by trying no reach): both as exact.
    if route == "products":
        monkeypatch.setattr(_texture, "_STENCIL_REACHES", ())
    seen = _spy_stencil(monkeypatch)
    scene, _ = wall(size=24, texels=12)
    rng = np.random.default_rng(1)
    noise = 0.01
    target = np.asarray(dt.render(scene)) + noise * rng.normal(size=(24, 24, 3))
    r = fitting.fit_texture(start_of(scene), target, free=("ci", "cs", "es"), noise=noise, spacing=8)
    assert [x["stencil"] is not None for x in seen] == [route == "stencil"]
    # The exact covariance: J of the image w.r.t. (ci texels, cs, log es) at the fit, dense.
    fitted = r.scene
    used = r.determined["ci"].reshape(-1)

    def image(ci, cs, log_es):
        m = dt.Material(dt.Texture(ci), cs, jnp.exp(log_es))
        return dt.render(eqx.tree_at(lambda s: s.objects[0].material, fitted, m)).reshape(-1)

    m = fitted.objects[0].material
    args = (m.ci.values, m.cs, jnp.log(m.es))
    jac = jax.jacfwd(image, argnums=(0, 1, 2))(*args)
    J = np.concatenate(
        [
            np.asarray(jac[0]).reshape(jac[0].shape[0], -1),
            np.asarray(jac[1])[:, None],
            np.asarray(jac[2])[:, None],
        ],
        1,
    )
    keep = np.concatenate([used, [True, True]])
    rows = np.abs(J[:, ~keep]).sum(1) == 0  # pixels that see no unfitted texel
    J = J[rows][:, keep]
    cov = noise**2 * np.linalg.inv(J.T @ J)
    exact = np.sqrt(np.diag(cov))
    probed = np.concatenate(
        [r.standard_errors["ci"].reshape(-1)[used], [r.errors["cs"], r.errors["es"] / float(m.es)]]
    )
    err = np.abs(probed / exact - 1)
    assert err.max() <= max(r.probing_error, 1e-6), (err.max(), r.probing_error)
    assert r.probing_error < 0.05 and np.median(err) < 0.01


def _dense(products, n, unravel):
    """A linear map of the free values (dicts) as a dense matrix, column by column."""
    units = jax.vmap(unravel)(jnp.eye(n))
    return np.asarray(jax.vmap(lambda d: jax.flatten_util.ravel_pytree(d)[0])(products(units))).T


@pytest.mark.parametrize("case", ["wall", "ball, antialiased", "two objects, antialiased"])
def test_the_stencil_of_jtj_is_jtj_or_is_not_used(case, monkeypatch):
    # A stencil assembled on an assumed reach is kept only where it reproduces J^T J:
    # compared here entry by entry with the dense J^T J of the same problem, and a reach
    # too short (0: texels one apart share pixels) is refused.
    seen = _spy_stencil(monkeypatch)
    if case == "wall":
        scene, _ = wall(size=24, texels=12)
        start, free, samples = start_of(scene), ("ci", "cs", "es"), 1
    else:
        v, u = np.meshgrid(np.linspace(0.2, 0.8, 4), np.linspace(0.2, 0.8, 8), indexing="ij")
        true = np.stack([u, v, 0.5 + 0 * u], -1)
        (scene,) = ball_views(true, [0.3], 20)
        if case.startswith("two"):
            wall_scene, _ = wall(size=20, texels=4)
            back = eqx.tree_at(lambda p: p.point, wall_scene.objects[0], jnp.asarray([-1.0, 1.0, 1.5]))
            scene = dt.Scene(scene.camera, [scene.objects[0], back], scene.lights, ambient=scene.ambient)
            start = scene.with_materials([dt.Material(dt.Texture(np.full(true.shape, 0.5)), 0.0, 10.0)] * 2)
        else:
            start = scene.with_materials([dt.Material(dt.Texture(np.full(true.shape, 0.5)), 0.0, 10.0)])
        free, samples = ("ci",), 2
    target = dt.render(scene, samples=samples)
    fitting.fit_texture(start, target, free=free, noise=0.01, samples=samples, max_steps=4)  # any point will do
    (x,) = seen
    flat, unravel = jax.flatten_util.ravel_pytree(x["y"])
    exact = _dense(lambda units: _texture._products(x["problem"], x["y"], units), flat.size, unravel)
    assert np.abs(exact - exact.T).max() <= 1e-12 * np.abs(exact).max()
    stencil = x["stencil"]
    if case == "wall":
        assert stencil is not None and stencil.reach == 1
    if stencil is not None:
        got = _dense(jax.vmap(stencil), flat.size, unravel)
        assert np.abs(got - exact).max() <= 1e-12 * np.abs(exact).max(), np.abs(got - exact).max()
    else:
        # Refused: at each reach tried, J^T J couples two textures or texels further
        # apart, or an axis that wraps has no period of classes that far apart.
        maps, wrap = x["problem"].maps, dict(x["problem"].wrap)
        (h, w), label = np.shape(x["y"][maps[0]])[:2], {}
        for n, k in enumerate(maps):
            shape = np.shape(x["y"][k])
            i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
            label[k] = np.stack([np.broadcast_to(a[..., None], shape) for a in (i, j, np.full(i.shape, n))])
        rows, cols, keys = (
            np.asarray(jax.flatten_util.ravel_pytree({k: v[m] for k, v in label.items()})[0]) for m in range(3)
        )
        a, b = np.nonzero(np.abs(exact) > 1e-12 * np.abs(exact).max())
        wrap_u, wrap_v = (any(wrap[k[0]][m] for k in maps) for m in (0, 1))
        di, dj = np.abs(rows[a] - rows[b]), np.abs(cols[a] - cols[b])
        di, dj = (np.minimum(di, h - di) if wrap_v else di), (np.minimum(dj, w - dj) if wrap_u else dj)
        for reach in _texture._STENCIL_REACHES:
            no_period = _stencil._period(w, reach, wrap_u) is None or _stencil._period(h, reach, wrap_v) is None
            assert no_period or np.any((keys[a] != keys[b]) | (np.maximum(di, dj) > reach)), (case, reach)

    def products(stacked):
        return {k: np.asarray(v) for k, v in _texture._products(x["problem"], x["y"], stacked).items()}

    wrap = {k: dict(x["problem"].wrap)[k[0]] for k in x["problem"].maps}
    assert _stencil.assemble(products, x["y"], x["blocks"], x["entries"], wrap, reach=0) is None


class _Stop(Exception):
    pass


def _start_problem(monkeypatch, *args, **kwargs):
    """The problem and start a texture fit's search (`_texture._projected_start`) gets
    (the fit stopped there)."""
    seen = []

    def spy(problem, y0):
        seen.append((problem, y0))
        raise _Stop

    monkeypatch.setattr(_texture, "_projected_start", spy)
    with pytest.raises(_Stop):
        fitting.fit_texture(*args, errors=False, **kwargs)
    monkeypatch.undo()
    return seen[0]


@pytest.mark.parametrize("case", ["wall and ball", "unseen texels, prior"])
def test_the_linear_part_solved_from_the_stencil_is_the_linear_part(case, monkeypatch):
    # The search's linear solves start from the solution on J^T J's stencil, assembled
    # once, with only the scalar cs's columns made again at each es: at es values far
    # from the one it was assembled at, the same minimiser, |r|^2 and derivatives as the
    # solve on J^T J's own products, in one of their iterations (about 50 without).
    scene, _ = wall(size=32, texels=8)
    free, kw = ("ci", "cs", "es"), {}
    if case == "wall and ball":
        ball = dt.Sphere((0.2, 0.0, -0.6), 0.3, dt.Material((0.7, 0.3, 0.2), 0.5, 25.0))
        scene = dt.Scene(scene.camera, [scene.objects[0], ball], scene.lights, ambient=0.15).astype(jnp.float64)
        free = {0: ("ci", "cs", "es"), 1: ("ci", "cs", "es")}
    elif case.startswith("unseen"):
        (scene,) = ball_views(np.random.default_rng(2).uniform(0.2, 0.8, (8, 16, 3)), [0.0], 32)
        scene = eqx.tree_at(lambda s: s.objects[0].material.cs, scene, jnp.asarray(0.3))
        kw = {"smoothness": 1e-3}
    target = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(0).normal(size=(32, 32, 3))
    start = scene.with_materials(
        [dt.Material(dt.Texture(np.full(np.shape(scene.objects[0].material.ci.values), 0.5)), 0.5, 10.0)]
        + [dt.Material(0.5, 0.5, 10.0)] * (len(scene.objects) - 1)
    )
    problem, y0 = _start_problem(monkeypatch, start, target, free=free, noise=0.01, **kw)
    linear = tuple(k for k in problem.free if k[1] != "es")
    stencil = _texture._linear_stencil(problem, y0, linear)
    assert stencil is not None and sum(k[1] == "cs" for k, _ in stencil.entries) == len(problem.free) // 3
    for es in (10.0, 2.0, 400.0):
        y = {k: (jnp.log(es) * problem.scale[k] if k[1] == "es" else v) for k, v in y0.items()}
        a = _texture._linear_part(problem, y, linear, _texture._FINAL_RTOL)
        b = _texture._linear_part(problem, y, linear, _texture._FINAL_RTOL, stencil)
        assert bool(a[3]) and bool(b[3]) and int(b[4]) == 1 and int(a[4]) > 20, (es, int(a[4]), int(b[4]))
        for k in linear:
            np.testing.assert_allclose(b[0][k], a[0][k], rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(a[0][k]))))
        assert abs(float(b[1]) / float(a[1]) - 1) < 1e-12
        for k in a[2]:
            assert abs(float(b[2][k]) - float(a[2][k])) <= 1e-7 * abs(float(a[2][k])) + 1e-10, (es, k)


def test_a_cs_texture_is_solved_on_jtjs_own_products(monkeypatch):
    # Its block of J^T J changes with es: no stencil is assembled for the search.
    scene, _ = wall(size=24, texels=6)
    scene = eqx.tree_at(lambda s: s.objects[0].material.cs, scene, dt.Texture(np.full((6, 6), 0.3)))
    seen, original = [], _texture._linear_stencil

    def spy(problem, y0, linear):
        seen.append(original(problem, y0, linear))
        return seen[-1]

    monkeypatch.setattr(_texture, "_linear_stencil", spy)
    r = fitting.fit_texture(scene, np.asarray(dt.render(scene)), free=("ci", "cs", "es"), errors=False)
    assert seen == [None] and r.converged, r.warnings


def test_a_float32_fit_gets_float64s_standard_errors_or_none_and_says_so(monkeypatch):
    # float32's rounding leaves each entry of a probe's residual about eps |J^T J| |x|:
    # with a weakly determined es, above an absolute tolerance of 1e-6, where the solves
    # ran to their limit and broke down (errors of 0, NaN or 144 for 0.005, reported
    # as if exact). Now as float64's; a solve that does not converge gives no errors.
    rng = np.random.default_rng(0)
    true = rng.uniform(0.1, 0.9, (12, 12, 3))
    plane = dt.Plane(
        (-1, 1, 0), (0, 0, -1), dt.Material(dt.Texture(true), 0.3, 20.0), u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0)
    )
    cam = dt.Camera(eye=(0, 0, -1.75), look_at=(0, 0, 0), fov=60, width=48, height=48)
    scene = dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5))], ambient=0.15)
    target = (np.asarray(dt.render(scene)) + 0.01 * rng.normal(size=(48, 48, 3))).astype(np.float32)
    start = scene.with_materials([dt.Material(dt.Texture(np.full((12, 12, 3), 0.5)), 0.5, 10.0)])
    a = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    with jax.enable_x64(False):  # as a user's float32 session is
        b = fitting.fit_texture(start.astype(jnp.float32), target, free=("ci", "cs", "es"), noise=0.01)
    # A float32 scene in a float64 session (optimistix's damping was float64 there, and
    # the solve raised "Vector and operator structures do not match").
    c = fitting.fit_texture(start.astype(jnp.float32), target, free=("ci", "cs", "es"), noise=0.01)
    for f in (b, c):
        assert f.textures["ci"].dtype == np.float32 and f.converged, f
        assert f.cg_steps < 100 and not any("conjugate-gradient" in w for w in f.warnings), f
        for k in ("cs", "es"):
            assert abs(f.errors[k] / a.errors[k] - 1) < 0.01, (k, f.errors[k], a.errors[k])
        ratio = f.standard_errors["ci"] / a.standard_errors["ci"]
        assert np.nanmax(np.abs(ratio - 1)) < 0.01 and np.isfinite(ratio).sum() == 432
    monkeypatch.setattr(_texture, "_CG_STEPS", 3)
    with jax.enable_x64(False):
        short = fitting.fit_texture(start.astype(jnp.float32), target, free=("ci", "cs", "es"), noise=0.01)
    assert np.isnan(short.errors["es"]) and np.isnan(short.standard_errors["ci"]).all()
    (said,) = [w for w in short.warnings if "conjugate-gradient" in w]
    assert said.startswith("no standard errors: ") and "did not converge in 3 iterations (float32" in said, said


def test_a_probe_that_did_not_converge_withholds_only_the_errors_it_probes(monkeypatch):
    # A texel's error is read from its own class's conjugate-gradient solve and the free
    # scalars' (their columns of the inverse enter every error): where one class's solve
    # does not converge, its texels get no error and the rest keep theirs; where a
    # scalar's does not, no value gets one.
    scene, true = wall()
    target = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(3).normal(size=(32, 32, 3))
    start = start_of(scene, cs=0.5, es=10.0)
    full = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    n_probes = 8 * 8 + 2  # spacing 8: one class a texel of 8 x 8 (ci's channels together), then cs and es
    inverse = _texture._inverse

    def failing(*which):
        def made(*args):
            solve = inverse(*args)

            def solved(stacked):
                values, counts, ok = solve(stacked)
                if jax.tree.leaves(stacked)[0].shape[0] == n_probes:
                    ok = np.array(ok)
                    ok[list(which)] = False
                return values, counts, ok

            return solved

        return made

    assert full.determined["ci"][0, 5].all() and not any("conjugate-gradient" in w for w in full.warnings)
    monkeypatch.setattr(_texture, "_inverse", failing(5))  # the class of texel (0, 5)
    part = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    lost = np.zeros((8, 8, 3), bool)
    lost[0, 5] = True
    assert np.isnan(part.standard_errors["ci"][lost]).all()
    np.testing.assert_array_equal(part.standard_errors["ci"][~lost], full.standard_errors["ci"][~lost])
    assert part.errors == full.errors and part.probing_error <= full.probing_error
    (said,) = [w for w in part.warnings if "conjugate-gradient" in w]
    assert said.startswith(f"3 texel values have no standard error: 1 of the {n_probes} conjugate-gradient"), said
    monkeypatch.setattr(_texture, "_inverse", failing(n_probes - 1))  # es's
    none = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    assert np.isnan(none.standard_errors["ci"]).all() and np.isnan([none.errors["cs"], none.errors["es"]]).all()
    (said,) = [w for w in none.warnings if "conjugate-gradient" in w]
    assert said.startswith(f"no standard errors: 1 of the {n_probes} conjugate-gradient"), said


def test_black_and_white_texels_end_on_their_bounds_at_the_bounded_minimum():
    # A texel of 0 or 1 with noise has its best value beyond its bound about half the
    # time. Reflected into [0, 1], |r|^2 had a kink there that Levenberg-Marquardt's
    # steps crossed back and forth: this checkerboard stalled after 10 steps, reported
    # 9 to 320 standard errors from its minimum. Brightness is affine in the texels, so
    # the minimum within the bounds over them (at the fitted cs and es) is a bounded
    # linear least-squares problem: scipy's BVLS on J (jax.jacfwd of shading) is the
    # reference.
    from scipy.optimize import lsq_linear

    i, j = np.indices((12, 12))
    true = np.repeat((((i // 3) + (j // 3)) % 2).astype(float)[..., None], 3, -1)
    plane = dt.Plane(
        (-1, 1, 0), (0, 0, -1), dt.Material(dt.Texture(true), 0.3, 20.0), u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0)
    )
    cam = dt.Camera(eye=(0, 0, -1.75), look_at=(0, 0, 0), fov=60, width=48, height=48)
    scene = dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5))], ambient=0.15)
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(0).normal(size=clean.shape)
    gb = dt.trace(scene)

    def bvls(fitted):  # the texels' minimum within [0, 1] at `fitted`'s cs and es
        def image(t):
            return dt.shade(gb, eqx.tree_at(lambda s: s.objects[0].material.ci.values, fitted, t)).reshape(-1)

        zero = jnp.zeros(true.shape)
        a = np.asarray(jax.jacfwd(image)(zero)).reshape(target.size, -1)
        b = target.reshape(-1) - np.asarray(image(zero))
        return lsq_linear(a, b, bounds=(0, 1), method="bvls", tol=1e-15).x.reshape(true.shape)

    start = start_of(scene, cs=0.5, es=10.0)
    r = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    assert r.converged and r.steps <= 8 and r.goodness.verdict == "consistent", r
    held = r.on_bound["ci"]
    assert r.determined["ci"].all() and 0.3 * held.size < held.sum() < 0.7 * held.size, held.sum()
    np.testing.assert_array_equal(r.textures["ci"][held], true[held])
    assert np.isfinite(r.standard_errors["ci"]).all()  # on a bound: one-sided
    (said,) = [w for w in r.warnings if "bound" in w]
    assert said.startswith(f"{held.sum()} texel values ended on a bound of [0, 1]"), said
    np.testing.assert_allclose(r.textures["ci"], bvls(r.scene), atol=1e-8)
    z = ((r.textures["ci"] - true) / r.standard_errors["ci"])[~held]
    assert 0.5 < np.sqrt(np.mean(z**2)) < 1.2
    # A solve that runs out of steps is the last: max_steps bounds them all.
    short = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01, max_steps=1, errors=False)
    assert short.steps == 1 and not short.converged


def test_a_scalar_colour_on_its_bound_is_held_there_and_named():
    # A ball of ci (0, 0.6, 1) before a textured wall: its red and blue end on their
    # bounds (held, named, one-sided errors). Its search's linear solve broke down at
    # es = 2154 (cs's column vanishes there), which dropped the whole start: 42 steps to
    # a stall. Now that point is left out of the search (5 to 10 steps).
    tex = np.random.default_rng(1).uniform(0.1, 0.9, (8, 8, 3))

    def scene(tex, ci, cs, es):
        wall = dt.Plane(
            (-1.5, 1.5, 1.0), (0, 0, -1), dt.Material(dt.Texture(tex), 0.0, 1.0), u_axis=(1 / 3, 0, 0),
            v_axis=(0, -1 / 3, 0),
        )
        ball = dt.Sphere((0.2, -0.2, 0.0), 0.6, dt.Material(ci, cs, es))
        cam = dt.Camera(eye=(0, 0, -3), look_at=(0, 0, 0), fov=60, width=64, height=64)
        return dt.Scene(cam, [wall, ball], [dt.PointLight((0.5, 0.8, -2.0))], ambient=0.1)

    clean = np.asarray(dt.render(scene(tex, (0.0, 0.6, 1.0), 0.4, 20.0)))
    target = clean + 0.01 * np.random.default_rng(0).normal(size=clean.shape)
    start = scene(np.full((8, 8, 3), 0.5), (0.5, 0.5, 0.5), 0.2, 10.0)
    r = fitting.fit_texture(start, target, free={0: ("ci",), 1: ("ci", "cs", "es")}, noise=0.01)
    assert r.converged and r.steps <= 12 and r.goodness.verdict == "consistent", r
    np.testing.assert_array_equal(r.on_bound["objects[1].ci"], [True, False, True])
    np.testing.assert_array_equal(r.values["objects[1].ci"][[0, 2]], [0.0, 1.0])
    assert not r.on_bound["objects[1].cs"] and not r.on_bound["objects[0].ci"].any()
    assert np.isfinite(r.errors["objects[1].ci"]).all()
    assert any(w.startswith("objects[1].ci[0] and objects[1].ci[2] ended on a bound") for w in r.warnings), r.warnings
    assert str(r).count("(on a bound)") == 2
    assert abs(r.values["objects[1].es"] - 20) < 3 * r.errors["objects[1].es"]


def test_a_float32_fit_stops_at_its_rounding_within_a_bound_on_the_distance_to_the_minimum():
    # At float32's rounding no step lowers |r|^2 and the tolerances are never met:
    # Levenberg-Marquardt took steps that left |r|^2 as it was, to max_steps in 2 of 8
    # draws. Its trust region now shrinks at each: its steps then meet the tolerances,
    # or (none given) it stops once the region is below 4^-8 and the bound on the
    # distance to the minimum decides.
    true = np.random.default_rng(0).uniform(0.1, 0.9, (12, 12, 3))
    plane = dt.Plane(
        (-1, 1, 0), (0, 0, -1), dt.Material(dt.Texture(true), 0.3, 20.0), u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0)
    )
    cam = dt.Camera(eye=(0, 0, -1.75), look_at=(0, 0, 0), fov=60, width=48, height=48)
    scene = dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5))], ambient=0.15)
    start = scene.with_materials([dt.Material(dt.Texture(np.full((12, 12, 3), 0.5)), 0.5, 10.0)])
    clean = np.asarray(dt.render(scene))
    for seed in (1, 6):  # the two draws that ran to max_steps
        rng = np.random.default_rng(seed)
        target = (clean + 0.01 * rng.normal(size=clean.shape)).astype(np.float32)
        with jax.enable_x64(False):
            f = fitting.fit_texture(start.astype(jnp.float32), target, free=("ci", "cs", "es"), noise=0.01, spacing=6)
        assert f.converged and f.steps <= 8 and not f.warnings, (seed, f.steps, f.warnings)
        exact = fitting.fit_texture(start, target.astype(np.float64), free=("ci", "cs", "es"), noise=0.01, errors=False)
        assert exact.converged, exact.warnings
        assert abs(f.values["es"] - exact.values["es"]) < 0.01 * f.errors["es"]
        np.testing.assert_array_less(np.abs(f.textures["ci"] - exact.textures["ci"]), 0.01 * f.standard_errors["ci"])


def test_levenberg_marquardt_stops_where_its_steps_no_longer_lower_the_residual():
    # Without tolerances (0: never met) it stops once its trust region has shrunk
    # below 4^-8, at the least-squares solution to float32's rounding, long before
    # max_steps; optimistix's own ran to max_steps.
    import lineax as lx
    import optimistix as optx

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 6)), rng.normal(size=40)
    exact = np.linalg.lstsq(a, b, rcond=None)[0]

    def residual(y, _):
        return jnp.asarray(a, jnp.float32) @ y - jnp.asarray(b, jnp.float32)

    linear = lx.Normal(lx.CG(rtol=1e-6, atol=1e-6, max_steps=100))
    with jax.enable_x64(False):  # float32 throughout (under x64 optimistix's damping is float64)
        y0 = jnp.zeros(6, jnp.float32)
        sol = optx.least_squares(residual, _texture._StallingLM(0.0, 0.0, linear), y0, max_steps=500, throw=False)
        plain = optx.least_squares(
            residual, optx.LevenbergMarquardt(0.0, 0.0, linear_solver=linear), y0, max_steps=500, throw=False
        )
        assert sol.result == optx.RESULTS.successful and bool(_texture._stalled(sol.state.search_state.step_size))
    assert int(sol.stats["num_steps"]) < 60, int(sol.stats["num_steps"])
    np.testing.assert_allclose(np.asarray(sol.value), exact, atol=1e-5)
    assert int(plain.stats["num_steps"]) == 500


def test_a_fit_out_of_steps_bounds_its_distance_to_the_minimum(monkeypatch):
    # ci alone is linear: the Gauss-Newton minimum is the minimum. One damped step from
    # the start stops short; every texel's distance to the fit run to its end, in its
    # standard errors, is within the bound reported (and the worst near it).
    scene, _ = wall(size=32, texels=8, cs=0.0)
    target = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(3).normal(size=(32, 32, 3))
    monkeypatch.setattr(_texture, "_projected_start", lambda problem, y0: (y0, ()))
    short = fitting.fit_texture(start_of(scene, ci=0.1), target, free=("ci",), noise=0.01, errors=False, max_steps=1)
    full = fitting.fit_texture(start_of(scene, ci=0.1), target, free=("ci",), noise=0.01)
    assert full.converged and not short.converged and short.remaining > fitting.SHORT
    (said,) = [w for w in short.warnings if "did not converge in 1 steps" in w]
    assert f"at most {short.remaining:.2g} standard errors from the minimum" in said, said
    det = full.determined["ci"]
    z = np.abs(short.textures["ci"] - full.textures["ci"])[det] / full.standard_errors["ci"][det]
    assert z.max() <= short.remaining * (1 + 1e-6) and z.max() > 0.02 * short.remaining, (z.max(), short.remaining)


def test_a_wrong_ambient_is_absorbed_by_the_texels_as_the_docs_say():
    # docs/textures.md, Limits: the lighting is held, and a ci texture absorbs much of an
    # error in it; no verdict can see it.
    rng = np.random.default_rng(0)
    true = rng.uniform(0.1, 0.9, (12, 12, 3))

    def scene_with(ambient):
        plane = dt.Plane(
            (-1, 1, 0), (0, 0, -1), dt.Material(dt.Texture(true), 0.3, 20.0), u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0)
        )
        cam = dt.Camera(eye=(0, 0, -1.75), look_at=(0, 0, 0), fov=60, width=48, height=48)
        return dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5))], ambient=ambient)

    target = np.asarray(dt.render(scene_with(0.25))) + 0.01 * np.random.default_rng(1).normal(size=(48, 48, 3))
    start = scene_with(0.15).with_materials([dt.Material(dt.Texture(np.full((12, 12, 3), 0.5)), 0.5, 10.0)])
    r = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01)
    z = (r.textures["ci"] - true) / r.standard_errors["ci"]
    assert r.goodness.verdict == "consistent" and r.goodness.p_value > 0.01, r
    assert np.sqrt(np.nanmean(z**2)) > 8, np.sqrt(np.nanmean(z**2))


def test_standard_errors_agree_with_the_spread_over_noisy_draws():
    scene, true = wall(size=32, texels=8)
    clean = np.asarray(dt.render(scene))
    noise = 0.02
    start = start_of(scene)
    first = fitting.fit_texture(
        start, clean + noise * np.random.default_rng(0).normal(size=clean.shape), noise=noise
    )
    det = first.determined["ci"]
    # chi^2 over the fitted values' degrees of freedom (a ci texel counts three).
    assert first.goodness.verdict == "consistent" and 0.9 < first.goodness.chi2 / first.goodness.dof < 1.1
    draws = []
    for seed in range(1, 25):
        target = clean + noise * np.random.default_rng(seed).normal(size=clean.shape)
        draws.append(fitting.fit_texture(start, target, noise=noise, errors=False).textures["ci"][det])
    spread = np.std(np.asarray(draws), axis=0, ddof=1)
    ratio = spread / first.standard_errors["ci"][det]
    assert 0.85 < np.median(ratio) < 1.15, np.median(ratio)
    # Each texel's spread from 24 draws is itself uncertain by about 15%.
    assert np.quantile(ratio, 0.9) < 1.5 and np.quantile(ratio, 0.1) > 0.6


def test_texels_no_pixel_sees_are_named_and_a_prior_fills_them():
    rng = np.random.default_rng(2)
    true = rng.uniform(0.2, 0.8, (8, 16, 3))
    cam = dt.Camera(eye=(0, 0, -3.5), look_at=(0, 0, 0), fov=40, width=48, height=48)
    scene = dt.Scene(
        cam,
        [dt.Sphere((0, 0, 0), 1.0, dt.Material(dt.Texture(true), 0.0, 10.0))],
        [dt.PointLight((1, 2, -4))],
        ambient=0.2,
    )
    target = dt.render(scene)
    start = start_of(scene)
    r = fitting.fit_texture(start, target, errors=False)
    det = r.determined["ci"]
    assert 0 < det.sum() < det.size
    assert not det[:, 0].any()  # the far side (u near 0, facing +z) is not seen
    np.testing.assert_array_equal(r.textures["ci"][~det], 0.5)
    np.testing.assert_allclose(r.textures["ci"][det], true[det], atol=1e-9)
    assert any("not determined by the target" in w and "keep their start" in w for w in r.warnings)
    full = fitting.fit_texture(start, target, smoothness=1e-3)
    assert full.determined["ci"].all() and np.isfinite(full.standard_errors["ci"]).all()
    assert any("smoothness prior alone (weight 0.001)" in w for w in full.warnings)


def smooth_wall(size=40, texels=16, *, vary=0.0):
    """A wall whose ci texture is smooth (a constant colour, plus `vary` times a ripple
    four texels long) and its flat start."""
    scene, _ = wall(size=size, texels=texels)
    i, j = np.mgrid[0:texels, 0:texels]
    ripple = np.sin(np.pi * i / 2)[..., None] * np.sin(np.pi * j / 2)[..., None]
    true = np.array([0.6, 0.5, 0.4]) + vary * ripple * np.ones(3)
    scene = eqx.tree_at(lambda s: s.objects[0].material.ci, scene, dt.Texture(true))
    return scene, true


def test_with_a_smoothness_prior_the_residual_is_charged_only_the_values_it_determines():
    """A texel the prior ties to its neighbours takes less than one of the data's degrees
    of freedom: the goodness of fit and the estimated noise count what each takes
    (`n_effective`, against the dense Jacobian's P - tr((C A)^2)), so a smooth texture
    in noise is 'consistent' under a strong prior, and the noise is estimated right."""
    scene, _ = smooth_wall()
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(1).normal(size=clean.shape)
    start = start_of(scene)
    captured = {}
    solve = _texture._solve

    def spy(problem, y0, *args):
        sol = solve(problem, y0, *args)
        captured["problem"], captured["y"] = problem, sol.value
        return sol

    with pytest.MonkeyPatch.context() as m:
        m.setattr(_texture, "_solve", spy)
        given = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01, smoothness=10.0, errors=False)
    problem, y = captured["problem"], captured["y"]
    flat, unravel = jax.flatten_util.ravel_pytree(y)
    jac = np.asarray(jax.jacfwd(lambda f: problem.residual(unravel(f)))(flat))
    rows = problem.data_residual(problem.unscale(y)).shape[0]
    data, prior = jac[:rows], jac[rows:]
    ca = np.linalg.solve(data.T @ data + prior.T @ prior, prior.T @ prior)
    exact = flat.size - np.trace(ca @ ca)
    nu = given.goodness.dof
    assert exact < 0.5 * flat.size  # the prior sets most of it
    assert abs(given.n_effective - exact) < 0.1 * np.sqrt(2 * nu), (given.n_effective, exact)
    assert given.goodness.verdict == "consistent", given
    assert 0.05 < given.goodness.p_value
    assert "worth" in str(given) and "under the smoothness prior" in str(given)
    estimated = fitting.fit_texture(start, target, free=("ci", "cs", "es"), smoothness=10.0, errors=False)
    assert abs(estimated.noise / 0.01 - 1) < 0.03, estimated.noise
    assert estimated.goodness.verdict == "consistent"


def test_a_prior_too_strong_for_the_texture_is_a_misfit_that_names_the_prior():
    scene, _ = smooth_wall(vary=0.25)
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(2).normal(size=clean.shape)
    r = fitting.fit_texture(start_of(scene), target, noise=0.01, smoothness=10.0, errors=False)
    assert r.goodness.verdict == "misfit"
    assert any("smoothness prior (weight 10) may cause the misfit" in w for w in r.warnings), r.warnings
    weak = fitting.fit_texture(start_of(scene), target, noise=0.01, smoothness=1e-4, errors=False)
    assert weak.goodness.verdict == "consistent", weak


def test_a_noisy_fit_of_the_texture_with_cs_and_es_reaches_its_minimum_in_a_few_steps(monkeypatch):
    """With noise, |r|^2 falls along a long shallow valley (es against cs and the texels),
    which Levenberg-Marquardt from the start follows in linear steps. The fit starts it
    at the minimum over ci and cs for the best es (a grid, then a bracket), so it
    converges in a few steps, to the minimum Levenberg-Marquardt alone reaches in far
    more, from a start in another basin too."""
    scene, _ = wall(size=64, texels=16)
    face_on = dt.Camera(eye=(0.0, 0.0, -1.75), look_at=(0, 0, 0), fov=60.0, width=64, height=64)
    scene = dt.Scene(face_on, scene.objects, scene.lights, ambient=0.15)
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(1).normal(size=clean.shape)
    fits = {
        es: fitting.fit_texture(start_of(scene, cs=0.5, es=es), target, free=("ci", "cs", "es"), noise=0.01, errors=False)
        for es in (10.0, 2.0, 300.0)
    }
    for r in fits.values():
        assert r.converged and r.steps <= 4, (r.steps, r.warnings)
    monkeypatch.setattr(_texture, "_projected_start", lambda problem, y0: (y0, ()))
    alone = fitting.fit_texture(
        start_of(scene, cs=0.5, es=10.0), target, free=("ci", "cs", "es"), noise=0.01, errors=False, max_steps=2000
    )
    assert alone.converged and alone.steps > 64, alone.steps
    for r in fits.values():
        assert abs(r.values["es"] / alone.values["es"] - 1) < 1e-6, (r.values, alone.values)
        assert abs(r.values["cs"] - alone.values["cs"]) < 1e-6
        np.testing.assert_allclose(r.textures["ci"], alone.textures["ci"], atol=1e-6)


def test_a_matte_texture_fitted_with_cs_and_es_holds_cs_at_0_and_names_es_undetermined():
    """A scalar cs whose best value is below 0 is 0, where es does nothing: both are held,
    the texels fitted with errors that hold (Levenberg-Marquardt from the start took 63
    steps to cs = 1e-15 and gave no standard errors). A draw of the noise whose best cs
    is below 0 (in others it is a little above, with its error)."""
    scene, true = wall(size=48, texels=12, cs=0.0)
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(8).normal(size=clean.shape)
    began = time.perf_counter()
    r = fitting.fit_texture(start_of(scene, cs=0.5, es=10.0), target, free=("ci", "cs", "es"), noise=0.01)
    took = time.perf_counter() - began
    assert r.converged, r.warnings
    # The fit again without cs and es is timed once (its solve was counted twice).
    assert sum(r.timings.values()) <= took, (r.timings, took)
    assert r.values["cs"] == 0.0 and r.values["es"] == 10.0
    assert np.isnan(r.errors["cs"]) and np.isnan(r.errors["es"])
    assert any("cs is 0, its lower bound" in w and "es is not determined" in w for w in r.warnings), r.warnings
    assert r.goodness.verdict == "consistent"
    det = r.determined["ci"]
    z = ((r.textures["ci"] - true) / r.standard_errors["ci"])[det]
    assert 0.8 < np.sqrt(np.mean(z**2)) < 1.2
    # An es texture held so is reported as the start's, no texel determined (it was missing).
    held = np.full((4, 4), 10.0)
    t = fitting.fit_texture(
        start_of(scene, cs=0.5, es=dt.Texture(held)), target, free=("ci", "cs", "es"), noise=0.01, errors=False
    )
    assert t.values["cs"] == 0.0 and "es" not in t.values
    np.testing.assert_array_equal(t.textures["es"], held)
    assert not t.determined["es"].any() and np.isnan(t.standard_errors["es"]).all()
    assert "es: texture (4, 4), no standard errors" in str(t)
    np.testing.assert_allclose(t.textures["ci"], r.textures["ci"], atol=1e-9)


def test_a_target_the_model_cannot_explain_says_so():
    scene, _ = wall(size=32, texels=8)
    shifted = eqx.tree_at(lambda s: s.lights[0].position, scene, jnp.asarray([-0.8, -0.5, -1.0]))
    target = np.asarray(dt.render(shifted)) + 0.005 * np.random.default_rng(3).normal(size=(32, 32, 3))
    r = fitting.fit_texture(start_of(scene), target, noise=0.005, errors=False)
    assert r.goodness.verdict == "misfit"
    assert any("does not explain the target" in w for w in r.warnings)
    assert not any("sRGB" in w for w in r.warnings), r.warnings


def test_a_target_of_srgb_codes_is_named_in_a_texture_fit_too():
    # The wall's sRGB codes (highlight clipped at 1, sd 0.01): a misfit at 3.3x the
    # noise, whose decoded values the same fit explains.
    scene, _ = wall(size=32, texels=8)
    codes = np.asarray(dt.srgb_encode(np.clip(np.asarray(dt.render(scene)), 0, 1)))
    codes = np.clip(codes + 0.01 * np.random.default_rng(6).normal(size=codes.shape), 0, 1)
    r = fitting.fit_texture(start_of(scene), codes, noise=0.01, errors=False)
    assert r.goodness.verdict == "misfit" and r.warnings[0].startswith("the target looks sRGB-encoded"), r.warnings
    assert r.timings["srgb_check"] > 0 and r.to_dict()["timings"]["srgb_check"] == r.timings["srgb_check"]


def test_noise_correlated_between_neighbours_is_named_in_a_texture_fit_too():
    # A 3x3 box blur of the noise (sd 0.01 a pixel, given): at 64x64 neighbours'
    # correlation came out 0.63 and the error bars' factor 2.66; white noise: -0.01.
    scene, _ = wall(size=48, texels=8)
    clean = np.asarray(dt.render(scene))
    white = np.random.default_rng(6).normal(size=clean.shape)
    blurred = sum(np.roll(white, (i, j), axis=(0, 1)) for i in range(3) for j in range(3)) / 3
    r = fitting.fit_texture(start_of(scene), clean + 0.01 * blurred, noise=0.01, errors=False)
    assert r.goodness.verdict == "consistent" and r.goodness.correlated(), str(r.goodness.to_dict())
    assert 2.0 < r.goodness.narrower < 3.4
    assert any("correlated between neighbouring pixels" in w for w in r.warnings), r.warnings
    r = fitting.fit_texture(start_of(scene), clean + 0.01 * white, noise=0.01, errors=False)
    assert not r.goodness.correlated() and not any("correlated between" in w for w in r.warnings)
    assert not r.goodness.uneven() and not any("brightness" in w for w in r.warnings), r.warnings


def test_noise_that_grows_with_brightness_is_named_in_a_texture_fit_too():
    # Photon noise, sd 0.02 sqrt(B) on a wall of brightness 0.09 to 1.13: the squared
    # residual's trend with brightness came out 17.6 times what one noise level gives.
    scene, _ = wall(size=48, texels=8)
    clean = np.asarray(dt.render(scene))
    photon = 0.02 * np.sqrt(clean) * np.random.default_rng(6).normal(size=clean.shape)
    r = fitting.fit_texture(start_of(scene), clean + photon, errors=False)
    assert r.goodness.verdict == "consistent" and r.goodness.uneven(), str(r.goodness.to_dict())
    (w,) = [w for w in r.warnings if "grows with the image's brightness" in w]
    assert "too narrow where the image is brighter" in w, w


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(object=3), r"object must be an index into scene.objects \(0..0\), got 3"),
        (dict(free=()), r"nothing of objects\[0\] is free"),
        (dict(object=0, free={3: ("ci",)}), r"free names objects \[3\] that are not fitted"),
        (dict(noise=[0.01, 0.02]), r"noise has 2 values for 1 view: give one, or one a view"),
        (dict(free=("ks",)), r"free entries must be 'ci', 'cs' or 'es', got 'ks'"),
        (dict(noise=-1.0), r"noise must be a finite number > 0 \(a standard deviation\), got -1.0"),
        (dict(spacing=5), r"spacing must be an even integer >= 2, got 5"),
        (dict(smoothness=float("nan")), r"smoothness must be a finite number >= 0, got nan"),
    ],
)
def test_bad_arguments_get_one_line(kw, message):
    scene, _ = wall(size=8, texels=4)
    with pytest.raises(ValueError, match=message):
        fitting.fit_texture(scene, np.zeros((8, 8, 3)), **kw)


def test_the_other_drivers_refuse_a_textured_scene_and_name_fit_texture():
    scene, _ = wall(size=8, texels=4)
    with pytest.raises(
        ValueError, match=r"objects\[0\].material.ci is a texture: fit textures, .* with fitting.fit_texture"
    ):
        fitting.fit(scene, np.zeros((8, 8, 3)))
    with pytest.raises(fitting.TargetError, match="8x8"):
        fitting.fit_texture(scene, np.zeros((9, 8, 3)))


def test_the_command_line_writes_the_texture_its_error_map_and_the_residual(tmp_path, capsys):
    from fitting._cli import main

    scene, true = wall(size=24, texels=6)
    dt.save_scene(start_of(scene), tmp_path / "start.json")
    rng = np.random.default_rng(4)
    np.save(tmp_path / "target.npy", np.asarray(dt.render(scene)) + 0.01 * rng.normal(size=(24, 24, 3)))
    out = tmp_path / "fit"
    code = main(
        [
            "texture",
            str(tmp_path / "start.json"),
            str(tmp_path / "target.npy"),
            "--noise",
            "0.01",
            "--out-dir",
            str(out),
        ]
    )
    assert code == 0, capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == [
        "ci.npy",
        "ci.png",
        "ci_stderr.npy",
        "ci_stderr.png",
        "residual.png",
        "result.json",
    ]
    import json

    saved = json.loads((out / "result.json").read_text())
    assert saved["converged"] and saved["goodness"]["verdict"] == "consistent" and saved["textures"]["ci"] == [6, 6, 3]
    se = np.load(out / "ci_stderr.npy")
    fitted = np.load(out / "ci.npy")
    z = (fitted - true) / se
    assert se.shape == (6, 6, 3) and 0.5 < np.sqrt(np.nanmean(z**2)) < 1.6
    (tmp_path / "afile").write_text("x")
    code = main(
        [
            "texture",
            str(tmp_path / "start.json"),
            str(tmp_path / "target.npy"),
            "--out-dir",
            str(tmp_path / "afile"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--out-dir" in err, err


def test_a_textured_mesh_fits_as_the_plane_does():
    scene, true = wall(size=24, texels=6)
    plane = scene.objects[0]
    corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
    quad = dt.Mesh(
        corners, [[0, 1, 2], [0, 2, 3]], plane.material, smooth=False, uv=[[0, 1], [1, 1], [1, 0], [0, 0]]
    )
    meshed = dt.Scene(scene.camera, [quad], scene.lights, ambient=scene.ambient)
    target = dt.render(meshed)  # the quad is the plane's first tile (the plane goes on beyond it)
    r = fitting.fit_texture(start_of(meshed), target, errors=False)
    det = r.determined["ci"]
    assert det.sum() > 0.5 * det.size
    np.testing.assert_allclose(r.textures["ci"][det], true[det], atol=1e-9)


def test_views_together_determine_more_texels_and_shrink_the_errors_where_they_overlap():
    # A ball seen from two sides, 70 degrees apart: each view alone determines its side;
    # together they determine both, and where both see a texel its error is smaller.
    rng = np.random.default_rng(6)
    true = rng.uniform(0.2, 0.8, (8, 16, 3))
    views = ball_views(true, (-0.6, 0.6), size=40)
    noise = 0.01
    targets = [np.asarray(dt.render(v)) + noise * rng.normal(size=(40, 40, 3)) for v in views]
    starts = [start_of(v) for v in views]
    alone = [fitting.fit_texture(s, t, noise=noise) for s, t in zip(starts, targets)]
    both = fitting.fit_texture(starts, targets, noise=noise)
    d0, d1, d = alone[0].determined["ci"], alone[1].determined["ci"], both.determined["ci"]
    assert np.all(d[d0 | d1]) and d.sum() > max(d0.sum(), d1.sum())
    overlap = d0 & d1
    assert overlap.sum() > 12
    for single in alone:
        ratio = both.standard_errors["ci"][overlap] / single.standard_errors["ci"][overlap]
        # Below 1 at every overlapping texel, and by much where both views see it well.
        assert np.all(ratio < 1) and np.median(ratio) < 0.85, (ratio.max(), np.median(ratio))
    z = (both.textures["ci"] - true)[d] / both.standard_errors["ci"][d]
    assert np.sqrt(np.mean(z**2)) < 1.5 and all(g.verdict == "consistent" for g in both.views)
    assert isinstance(both.scene, list) and len(both.residual) == 2


_PROCESS = """
import sys
pid, port, tests, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2, process_id=pid)
import numpy as np
from jax.sharding import Mesh
sys.path.insert(0, tests)
import difftrace as dt
import fitting
from test_texture_fit import start_of, wall

from fitting import _texture

assert len(jax.devices()) == 2 and len(jax.local_devices()) == 1
solve, placed = _texture._solve, []


def spy(problem, *args):
    placed.append(problem.gbuffers[0].ndotl.sharding)
    return solve(problem, *args)


_texture._solve = spy
scene, true = wall(size=32, texels=8)
target = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(0).normal(size=(32, 32, 3))
r = fitting.fit_texture(start_of(scene), target, noise=0.01, mesh=Mesh(np.array(jax.devices()), ("pixels",)))
assert len(placed[0].device_set) == 2 and not placed[0].is_fully_replicated  # the samples split
np.save(out, np.stack([r.textures["ci"], r.standard_errors["ci"]]))
print("ok", pid, r.devices, flush=True)
"""


def test_two_processes_under_jax_distributed_give_the_one_process_answer(tmp_path):
    # Two OS processes on localhost, one CPU device each, the pixels spread over both
    # (jax.distributed, gloo collectives; the G-buffer reaches the solve split): each
    # gets the texels and errors of one process.
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    here = os.path.dirname(__file__)
    outs = [tmp_path / f"p{i}.npy" for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _PROCESS, str(i), port, here, str(outs[i])],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    try:
        logs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, (p, (out, err)) in enumerate(zip(procs, logs)):
        assert p.returncode == 0 and f"ok {i} 2" in out, out + err[-3000:]
    scene, _ = wall(size=32, texels=8)
    target = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(0).normal(size=(32, 32, 3))
    one = fitting.fit_texture(start_of(scene), target, noise=0.01)
    d = one.determined["ci"]
    for path in outs:
        got = np.load(path)
        assert np.max(np.abs(got[0] - one.textures["ci"])[d]) < 1e-9
        assert np.max(np.abs(got[1] / one.standard_errors["ci"] - 1)[d]) < 1e-6


def test_two_textured_objects_are_fitted_together():
    # A wall and a floor, each with its own ci texture: fitted together (the default:
    # every textured object), each texel recovered, the standard errors those of the
    # joint fit. One alone, the other held at a wrong start, is a misfit.
    rng = np.random.default_rng(3)
    wall_ci, floor_ci = rng.uniform(0.1, 0.9, (6, 6, 3)), rng.uniform(0.1, 0.9, (6, 6, 3))
    cam = dt.Camera(eye=(0.0, 0.0, -1.75), look_at=(0, -0.3, 0), fov=60.0, width=40, height=40)

    def scene_of(a, b, cs=0.3):
        return dt.Scene(
            cam,
            [
                dt.Plane((-1.0, 1.0, 0.0), (0, 0, -1), dt.Material(dt.Texture(a), cs, 20.0),
                         u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0)),
                dt.Plane((-1.0, -1.0, -2.0), (0, 1, 0), dt.Material(dt.Texture(b), 0.2, 10.0),
                         u_axis=(0.5, 0, 0), v_axis=(0, 0, 0.5)),
            ],
            [dt.PointLight((0.5, 0.6, -1.5), 1.0)],
            ambient=0.15,
        ).astype(jnp.float64)

    truth = scene_of(wall_ci, floor_ci)
    start = scene_of(np.full((6, 6, 3), 0.5), np.full((6, 6, 3), 0.5), cs=0.5)
    clean = dt.render(truth)
    both = fitting.fit_texture(start, clean, free={0: ("ci", "cs"), 1: ("ci",)}, errors=False)
    assert both.converged and both.goodness.verdict == "consistent", both
    assert set(both.textures) == {"objects[0].ci", "objects[1].ci"} and set(both.values) == {"objects[0].cs"}
    for name, true in (("objects[0].ci", wall_ci), ("objects[1].ci", floor_ci)):
        fitted = both.determined[name]
        assert fitted.sum() > 30, name
        assert np.max(np.abs(both.textures[name] - true)[fitted]) < 1e-8, name
    assert abs(both.values["objects[0].cs"] - 0.3) < 1e-8
    alone = fitting.fit_texture(start, clean, object=0, errors=False)
    assert alone.goodness.verdict == "misfit", alone
    noisy = np.asarray(clean) + 0.01 * rng.normal(size=clean.shape)
    r = fitting.fit_texture(start, noisy, free={0: ("ci", "cs"), 1: ("ci",)}, noise=0.01, spacing=4)
    assert r.goodness.verdict == "consistent", r
    z = np.concatenate([
        ((r.textures[k] - t) / r.standard_errors[k])[r.determined[k]]
        for k, t in (("objects[0].ci", wall_ci), ("objects[1].ci", floor_ci))
    ])
    assert 0.75 < np.sqrt(np.mean(z**2)) < 1.3, np.sqrt(np.mean(z**2))


def test_an_object_before_a_held_textured_wall_is_fitted_with_exact_errors():
    # fit refuses textured scenes; fit_texture fits the ball's (RGB ci, cs, es) with the
    # wall's texture held. Its standard errors equal sigma sqrt(diag((J^T J)^-1)), J from
    # jacfwd through render (each channel of ci its own column).
    scene, _ = wall(size=40)
    ball = dt.Sphere((0.2, 0.0, -0.6), 0.3, dt.Material((0.7, 0.3, 0.2), 0.5, 25.0))
    truth = dt.Scene(scene.camera, [scene.objects[0], ball], scene.lights, ambient=0.15).astype(jnp.float64)
    start = truth.with_materials([truth.objects[0].material, dt.Material(0.5, 0.2, 10.0)])
    clean = np.asarray(dt.render(truth))
    with pytest.raises(ValueError, match="with fitting.fit_texture"):
        fitting.fit(start, clean, free={1: ("ci", "cs", "es")})
    exact = fitting.fit_texture(start, clean, object=1, free=("ci", "cs", "es"), errors=False)
    np.testing.assert_allclose(exact.values["ci"], [0.7, 0.3, 0.2], atol=1e-9)
    assert abs(exact.values["cs"] - 0.5) < 1e-9 and abs(exact.values["es"] - 25.0) < 1e-7
    noisy = clean + 0.01 * np.random.default_rng(4).normal(size=clean.shape)
    r = fitting.fit_texture(start, noisy, object=1, free=("ci", "cs", "es"), noise=0.01)
    assert r.goodness.verdict == "consistent" and r.n_determined == 0, r

    def image(q):
        m = dt.Material(q[:3], q[3], q[4])
        return dt.render(eqx.tree_at(lambda s: s.objects[1].material, r.scene, m)).reshape(-1)

    q = jnp.concatenate([jnp.asarray(r.values["ci"]), jnp.asarray([r.values["cs"], r.values["es"]])])
    J = jax.jacfwd(image)(q)
    crb = 0.01 * np.sqrt(np.diag(np.linalg.inv(np.asarray(J.T @ J))))
    got = np.concatenate([r.errors["ci"], [r.errors["cs"], r.errors["es"]]])
    np.testing.assert_allclose(got, crb, rtol=1e-6)
    assert "ci = (0.69" in str(r) and "+- 0.001" in str(r)


def test_views_of_unequal_noise_are_weighted_by_it(tmp_path):
    # The ball from two sides, one view 10x noisier: each view counts by 1/sigma^2, and
    # the probed errors match the dense weighted inverse sqrt(diag((sum J^T J / s^2)^-1))
    # within their stated error (noise given per view, or estimated from each target).
    rng = np.random.default_rng(8)
    true = rng.uniform(0.2, 0.8, (4, 8, 3))
    views, sigmas = ball_views(true, (-0.5, 0.5), size=32), [0.003, 0.03]
    targets = [np.asarray(dt.render(v)) + s * rng.normal(size=(32, 32, 3)) for v, s in zip(views, sigmas)]
    starts = [start_of(v) for v in views]
    for noise in (sigmas, None):
        r = fitting.fit_texture(starts, targets, noise=noise, spacing=4)
        assert all(g.verdict == "consistent" for g in r.views), r
        used = r.determined["ci"].reshape(-1)
        info = 0
        for v, s, fitted in zip(views, sigmas, r.scene):
            J = jax.jacfwd(
                lambda ci, fitted=fitted: dt.render(
                    eqx.tree_at(lambda x: x.objects[0].material.ci, fitted, dt.Texture(ci))
                ).reshape(-1)
            )(fitted.objects[0].material.ci.values)
            J = np.asarray(J).reshape(J.shape[0], -1)
            J = J[np.abs(J[:, ~used]).sum(1) == 0][:, used]  # pixels that see no unfitted texel
            info = info + J.T @ J / s**2
        exact = np.sqrt(np.diag(np.linalg.inv(info)))
        probed = r.standard_errors["ci"].reshape(-1)[used]
        tol = 0.05 + 2 * r.probing_error + (0.15 if noise is None else 0.0)
        assert np.max(np.abs(probed / exact - 1)) < tol, (noise, np.max(np.abs(probed / exact - 1)), tol)
    names = r.save(tmp_path / "saved")  # several views: a residual each
    assert {"ci.npy", "ci_stderr.png", "residual_0.png", "residual_1.png", "result.json"} <= set(names)
    assert sorted(names) == sorted(p.name for p in (tmp_path / "saved").iterdir())


def test_an_es_texture_reaches_its_minimum_and_withholds_error_bars_the_image_does_not_support():
    # Two halves of es 10 and 40 under two lights: far from the highlights the image shows
    # their tails only. The start (the linear values solved at the best uniform es) leads
    # to the minimum, at or below the truth's chi^2, and consistent.
    n, size, noise = 6, 48, 0.01
    rng = np.random.default_rng(0)
    es_true = np.where(np.arange(n)[None, :] < n // 2, 10.0, 40.0) * np.ones((n, 1))
    ci = rng.uniform(0.2, 0.8, (n, n, 3))
    cam = dt.Camera((0, 0, 3.0), (0, 0, 0), (0, 1, 0), 45.0, size, size)
    lights = [dt.PointLight((0.3, 0.2, 2.0), 1.0), dt.PointLight((-0.6, -0.4, 1.5), 0.7)]
    wall = dt.Plane(
        (-1, 1, 0), (0, 0, 1), dt.Material(dt.Texture(ci), 0.5, dt.Texture(es_true)), u_axis=(0.5, 0, 0),
        v_axis=(0, -0.5, 0),
    )
    scene = dt.Scene(cam, [wall], lights, 0.1)
    clean = np.asarray(dt.render(scene))
    target = clean + noise * rng.standard_normal(clean.shape)
    guess = dt.Material(dt.Texture(np.full((n, n, 3), 0.5)), 0.3, dt.Texture(np.full((n, n), 20.0)))
    r = fitting.fit_texture(scene.with_materials([guess]), target, free=("ci", "cs", "es"), noise=noise, max_steps=32)
    assert r.goodness.verdict == "consistent", r
    assert r.converged or r.remaining <= fitting.SHORT, r
    gb = dt.trace(scene)

    def chi2(es):
        s = eqx.tree_at(lambda x: x.objects[0].material.es, r.scene, dt.Texture(es))
        return jnp.sum(((dt.shade(gb, s) - target) / noise) ** 2)

    assert float(chi2(r.textures["es"])) <= float(np.sum(((clean - target) / noise) ** 2))
    # The error bars kept pass the test texel by texel (here, one texel a render): moved
    # 3 and 6 standard errors either way in log es, the rest held, chi^2 rises by at
    # least 1/1.5^2 of what its curvature (the squared derivative of the residual) predicts.
    es, se, flagged = r.textures["es"], r.standard_errors["es"], r.unbounded["es"]
    assert np.isnan(se[flagged]).all() and 0 < flagged.sum() <= n * n // 4, flagged
    log_es = jnp.log(jnp.asarray(es))
    chi2_at = jax.jit(lambda t: chi2(jnp.exp(t)))
    slope = jax.jit(lambda u: jax.jvp(lambda t: dt.shade(gb, eqx.tree_at(
        lambda x: x.objects[0].material.es, r.scene, dt.Texture(jnp.exp(t)))) / noise, (log_es,), (u,))[1])
    base = float(chi2_at(log_es))
    for (i, j), s in np.ndenumerate(se):
        if np.isnan(s):
            continue
        one = jnp.zeros((n, n)).at[i, j].set(1.0)
        curvature = float(jnp.sum(slope(one) ** 2))
        for step in (3, -3, 6, -6):
            dx = step * s / es[i, j]
            assert float(chi2_at(log_es + dx * one)) - base >= dx**2 * curvature / 1.5**2, (i, j, step)
    z = (es - es_true)[~flagged] / se[~flagged]
    assert np.abs(z).max() < 4, z
    # Fitted again from its values, a start better than any uniform es: kept (one step
    # from a uniform es would leave the two halves far from 10 and 40).
    again = fitting.fit_texture(r.scene, target, free=("ci", "cs", "es"), noise=noise, max_steps=1, errors=False)
    assert np.all(np.abs(again.textures["es"] - es)[~flagged] < 0.1 * se[~flagged])
