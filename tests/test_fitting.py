"""Fitting: recovery of the truth, bounds, starts, warnings, errors, derivatives."""

import os
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from helpers import one_sphere


def scene3(size=24):
    """Two spheres on a plane, two coloured point lights (four objects' worth of cases)."""
    return dt.Scene(
        dt.Camera(eye=(0.0, 1.5, 5.0), look_at=(0.0, -0.3, 0.0), fov=45.0, width=size, height=size),
        [
            dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), dt.Material((0.5, 0.55, 0.5), 0.2, 5.0)),
            dt.Sphere((-0.7, -0.2, 0.0), 0.8, dt.Material((0.8, 0.3, 0.2), 0.5, 20.0)),
            dt.Sphere((0.9, -0.5, 0.6), 0.5, dt.Material((0.2, 0.3, 0.9), 0.6, 12.0)),
        ],
        [dt.PointLight((-2.0, 4.0, 4.0), (0.8, 0.75, 0.7)), dt.PointLight((3.0, 2.0, 3.0), (0.3, 0.35, 0.5))],
        ambient=0.1,
    ).astype(jnp.float64)


def poor_start(scene, ci=0.5, cs=0.2, es=10.0):
    return scene.with_materials([dt.Material(ci, cs, es)] * len(scene.objects))


@pytest.fixture(scope="module")
def truth():
    return scene3()


@pytest.fixture(scope="module")
def target(truth):
    return dt.render(truth)


@pytest.mark.parametrize(
    "solver,start",
    [
        ("lm", "varpro"),
        ("gn", "varpro"),
        ("dogleg", "varpro"),
        ("varpro", "varpro"),
        ("lm", "scene"),
        ("gn", "scene"),  # unit Gauss-Newton steps diverged from here: the Armijo search fixes it
        ("gn", "project"),
        ("dogleg", "project"),
    ],
)
@pytest.mark.library_options  # every solver, compiled as a library fit compiles it
def test_noise_free_fit_recovers_truth(truth, target, solver, start):
    r = fitting.fit(poor_start(truth), target, solver=solver, start=start, truth=truth)
    assert r.success, r.summary()
    assert r.max_relative_error() <= 1e-8, r.summary()


def test_project_start_is_the_exact_linear_optimum_at_the_guessed_es(truth, target):
    # The "project" start keeps the guess's es and solves (ci, cs) exactly: at the true
    # es that is the truth itself, and from the poor guess it saves most of the steps.
    at_true_es = truth.with_materials([dt.Material(0.5, 0.2, o.material.es) for o in truth.objects])
    r = fitting.fit(at_true_es, target, start="project", truth=truth, max_steps=256)
    assert np.max(np.abs(r.start - r.truth) / r.truth) < 1e-7, r.summary()  # cs-es correlated: 0.98
    raw = fitting.fit(poor_start(truth), target, start="scene", truth=truth)
    projected = fitting.fit(poor_start(truth), target, start="project", truth=truth)
    assert projected.success and projected.max_relative_error() <= 1e-8, projected.summary()
    assert projected.steps < raw.steps, (projected.steps, raw.steps)


def test_box_lsq_meets_the_optimality_conditions():
    # Convex QP over a box: x is optimal iff (KKT) the gradient 2 (G x - b) vanishes on
    # the free coordinates inside the box, is >= 0 at 0 and <= 0 at 1. G is the normal
    # matrix of (ci, cs) as variable projection builds it: per channel c, rows D_c (what
    # ci_c multiplies) and S_c (what cs multiplies), so its ci block is diagonal. Random
    # ones, singular ones included (no highlight, highlight proportional to the diffuse
    # term, a channel without light), and random pinned entries.
    from fitting._varpro import box_lsq

    rng = np.random.default_rng(7)
    o, m = 64, 12
    D = rng.uniform(0, 1, (o, 3, m)) * rng.choice([1.0, 1e-2, 1e2], size=(o, 3, 1))
    S = rng.uniform(0, 1, (o, 3, m)) ** 8
    S[::5] = 0
    S[1::7] = 0.5 * D[1::7]
    D[2::9, 1] = 0
    truth = rng.uniform(-0.5, 1.5, (o, 4))
    t = truth[:, :3, None] * D + truth[:, 3, None, None] * S + 0.01 * rng.normal(size=(o, 3, m))
    G = np.zeros((o, 4, 4))
    G[:, [0, 1, 2], [0, 1, 2]] = np.sum(D * D, -1)
    G[:, :3, 3] = G[:, 3, :3] = np.sum(D * S, -1)
    G[:, 3, 3] = np.sum(S * S, (-2, -1))
    b = np.concatenate([np.sum(D * t, -1), np.sum(S * t, (-2, -1))[:, None]], axis=1)
    pinned, value = rng.random((o, 4)) < 0.2, rng.random((o, 4))

    def solve(dtype):
        args = (jnp.asarray(G, dtype), jnp.asarray(b, dtype), jnp.asarray(pinned), jnp.asarray(value, dtype))
        x = np.asarray(box_lsq(*args), np.float64)
        assert np.all(np.isfinite(x)) and np.all((x >= 0) & (x <= 1))
        assert np.array_equal(x[pinned], value[pinned].astype(dtype))
        return x

    x = solve(np.float64)
    grad = 2 * (np.einsum("oij,oj->oi", G, x) - b)
    # box_lsq solves with G + 1e-13 trace(G) / 4 on the diagonal (singular G): its
    # gradient with the plain G is off by up to twice that.
    tol = 2e-9 * (np.abs(G) @ np.ones(4) + np.abs(b)) + 4e-13 * np.trace(G, axis1=1, axis2=2)[:, None] / 4
    free = ~pinned
    inside, low, high = free & (x > 1e-6) & (x < 1 - 1e-6), free & (x <= 1e-6), free & (x >= 1 - 1e-6)
    assert np.all(np.abs(grad[inside]) <= tol[inside])
    assert np.all(grad[low] >= -tol[low]) and np.all(grad[high] <= tol[high])
    # float32 (G's condition numbers reach 1e8 here): the same cost to float32 rounding.
    def cost(x):
        return np.einsum("oi,oij,oj->o", x, G, x) - 2 * np.einsum("oi,oi->o", x, b)

    assert np.all(cost(solve(np.float32)) - cost(x) <= 1e-6 * np.abs(cost(x)))


def test_box_lsq_in_float32_on_objects_of_thousands_of_values():
    # Planes of 10,000 values a channel with a faint, narrow highlight: x.G.x - 2 b.x is
    # thousands of times what tells cs at 0 from cs at 1 (or inside) apart, and compared
    # so, float32 took cs to 0 for 4 of these 16 objects (float64: 1 or inside). Each
    # active set is compared by its objective above the unconstrained optimum.
    from fitting._varpro import box_lsq

    rng = np.random.default_rng(3)
    o, m = 16, 10_000
    D = 10 * rng.uniform(0.3, 1.0, (o, 3, m))
    S = np.broadcast_to(1e-2 * rng.uniform(0, 1, (o, 1, m)) ** rng.uniform(20, 80, (o, 1, 1)), (o, 3, m))
    t = rng.uniform(0.2, 0.9, (o, 3, 1)) * D + rng.uniform(0.3, 3.0, (o, 1, 1)) * S + 1e-3 * rng.normal(size=(o, 3, m))
    G = np.zeros((o, 4, 4))
    G[:, [0, 1, 2], [0, 1, 2]] = np.sum(D * D, -1)
    G[:, :3, 3] = G[:, 3, :3] = np.sum(D * S, -1)
    G[:, 3, 3] = np.sum(S * S, (-2, -1))
    b = np.concatenate([np.sum(D * t, -1), np.sum(S * t, (-2, -1))[:, None]], axis=1)
    free = jnp.zeros((o, 4), bool)
    x64, x32 = (
        np.asarray(box_lsq(jnp.asarray(G, d), jnp.asarray(b, d), free, jnp.zeros((o, 4), d)), np.float64)
        for d in (jnp.float64, jnp.float32)
    )
    assert np.sum(x64[:, 3] == 1) >= 8 and np.sum((x64[:, 3] > 0) & (x64[:, 3] < 1)) >= 4, x64[:, 3]
    np.testing.assert_allclose(x32, x64, rtol=0, atol=1e-4)


@pytest.mark.parametrize("free", [("ci", "cs", "es"), {0: ("es",), 2: ("ci", "cs", "es")}, {1: ("cs", "ci")}])
def test_structured_jacobian_equals_dense(truth, free):
    # The coloured pass (one tangent per kind: objects' rows and ci's channels disjoint)
    # against jax.jacfwd of the same residual: value, J^T r, J^T J, and the report's
    # physical J^T J and per-column counts; with weights, a mask and censored channels.
    from fitting import _jacobian, _report, _residual

    rng = np.random.default_rng(0)
    img = np.asarray(dt.render(truth)) * 1.05 + 0.01 * rng.normal(size=(24, 24, 3))
    clipped = img > 0.6
    tgt = fitting.make_target(img, truth, weights=rng.uniform(0.5, 2.0, (24, 24)), clipped=clipped)
    pb = fitting.make_problem(poor_start(truth), tgt, free=free)
    assert pb.compact is not None
    p = pb.layout.read(truth) * 0.9
    th = pb.layout.from_physical(p)
    f, g, H = jax.jit(_jacobian.grad_and_matrix)(th, pb)
    J = jax.jit(jax.jacfwd(_residual.residual))(th, pb)
    r = jax.jit(_residual.residual)(th, pb)
    np.testing.assert_allclose(f, 0.5 * r @ r, rtol=1e-12)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-10)
    st = jax.jit(_report.stats)(pb, p)
    Jp = np.asarray(jax.jit(jax.jacfwd(_residual.residual_physical))(p, pb))
    np.testing.assert_allclose(st.H, Jp.T @ Jp, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(st.nonzero, (Jp != 0).sum(0))


@pytest.mark.parametrize(
    "free,solver", [(("ci", "cs", "es"), "lm"), ({0: ("es",), 2: ("ci", "cs")}, "gn"), ({"intensity": [0]}, "dogleg")]
)
def test_the_solve_keeps_the_reports_arrays_of_its_solution(truth, free, solver):
    # A fit's report reads J^T J, J^T r and the counts of J's nonzero entries at the
    # solution from the solve's last step (the coloured pass, and the dense one where a
    # light is free): they equal a separate evaluation there. Stopped by max_steps, the
    # solve keeps none, and the fit computes them apart (checked once, for lm).
    from fitting import _fit, _report

    rng = np.random.default_rng(1)
    img = np.asarray(dt.render(truth)) + 0.01 * rng.normal(size=(24, 24, 3))
    pb = fitting.make_problem(poor_start(truth), img, free=free)
    theta0 = pb.layout.from_physical(pb.layout.read(poor_start(truth)))

    def run(max_steps):
        return jax.jit(
            lambda t, pb: _fit._solve(
                pb, t, solver=solver, max_steps=max_steps, rtol=1e-10, atol=1e-10, adjoint=None,
                structured_solver=True, progress=False, report=True,
            )
        )(theta0, pb)

    sol = run(256)
    assert bool(sol.state.reported)
    p = pb.layout.to_physical(sol.value)
    want = jax.jit(_report.stats)(pb, p)
    for name in ("ssq", "H", "g"):
        np.testing.assert_allclose(getattr(sol.state.report, name), getattr(want, name), rtol=1e-12, atol=1e-13)
    for name in ("used", "nonzero", "rows", "visible"):
        np.testing.assert_array_equal(getattr(sol.state.report, name), getattr(want, name), err_msg=name)
    assert not bool(run(1).state.reported)
    if solver != "lm":
        return
    short = fitting.fit(poor_start(truth), img, free=free, solver=solver, start="scene", max_steps=1, restart=False)
    st = jax.jit(_report.stats)(pb, jnp.asarray(short.values))
    assert short.cost == pytest.approx(0.5 * float(st.ssq) * float(pb.scale) ** 2, rel=1e-12)


def test_minimisers_reduce_the_error(truth, target):
    # BFGS (and Adam, for comparison with Adam-based renderers) on the sum of squares.
    for solver, tol in (("bfgs", 1e-4), ("adam", 0.2)):
        r = fitting.fit(poor_start(truth), target, solver=solver, start="varpro", truth=truth, max_steps=400)
        start_err = np.max(np.abs(r.start - r.truth) / r.truth)
        assert r.max_relative_error() < min(tol, start_err), (solver, r.summary())


def test_float32_fit(truth):
    t32 = truth.astype(jnp.float32)
    r = fitting.fit(poor_start(t32), dt.render(t32), truth=t32)
    assert r.max_relative_error() <= 1e-4, r.summary()


def test_truth_on_bounds_is_reached_and_reported():
    s = scene3()
    mats = [o.material for o in s.objects]
    mats[1] = dt.Material((1.0, 0.0, 0.0), 0.0, 20.0)
    truth = s.with_materials(mats)
    free = {0: ("ci", "cs", "es"), 1: ("ci", "cs"), 2: ("ci", "cs", "es")}
    for solver in ("lm", "varpro"):
        r = fitting.fit(poor_start(truth), dt.render(truth), free=free, solver=solver, truth=truth)
        assert r.max_relative_error() < 1e-8 or np.max(np.abs(r.values - r.truth)) < 1e-9, r.summary()
        for name in ("objects[1].ci[0]", "objects[1].ci[1]", "objects[1].ci[2]", "objects[1].cs"):
            assert name in r.at_bound, (solver, r.at_bound)
        assert any("objects[1].cs ended on its bound" in w for w in r.warnings)


def _box_reference(M, b):
    """The minimum of |M x - b|^2 over the box [0, 1]^n, by enumeration: each coordinate
    on 0, on 1 or free (the free ones by least squares), the best feasible one."""
    import itertools

    best, arg = np.inf, None
    for sides in itertools.product((0.0, 1.0, None), repeat=M.shape[1]):
        free = np.array([side is None for side in sides])
        x = np.array([0.0 if side is None else side for side in sides])
        if free.any():
            x[free] = np.linalg.lstsq(M[:, free], b - M[:, ~free] @ x[~free], rcond=None)[0]
        cost = np.sum((M @ x - b) ** 2)
        if np.all((x >= 0) & (x <= 1)) and cost < best:
            best, arg = cost, x
    return arg


@pytest.mark.parametrize("kind", ["lm", "gn", "dogleg"])
def test_a_bounded_solve_ends_on_the_box_minimum(kind):
    # Linear least squares in four coefficients through the fit's reflection onto [0, 1],
    # their minimum beyond the box in some coordinates, starts on the bounds and inside.
    # The solve keeps to the box (a step beyond it is clamped, a coefficient pushed out
    # is held on its bound and let go when the gradient turns inward) and ends on the
    # minimum over the box, which enumeration finds. Folded back by the reflection
    # instead, solves ran to max_steps or stopped up to 0.49 away from it.
    import optimistix as optx

    from fitting._params import reflect
    from fitting._solvers import StructuredGaussNewton

    # One program for the eight problems: M, b and the start are its arguments.
    def residual(y, args):
        M, b = args
        return M @ reflect(y) - b

    def derivatives(y, args):
        r, J = residual(y, args), jax.jacfwd(residual)(y, args)
        return 0.5 * r @ r, J.T @ r, J.T @ J

    solver = StructuredGaussNewton(
        derivatives, kind=kind, rtol=1e-12, atol=1e-12, box=lambda args: (np.zeros(4), np.ones(4))
    )
    solve = jax.jit(
        lambda y0, args: optx.minimise(
            lambda y, args: 0.5 * jnp.sum(residual(y, args) ** 2), solver, y0, args, max_steps=100, throw=False
        )
    )
    rng = np.random.default_rng(0)
    for _ in range(8):
        M = rng.normal(size=(10, 4))
        b = M @ rng.uniform(-0.6, 1.6, 4) + 0.05 * rng.normal(size=10)
        y0 = jnp.asarray(rng.choice([0.0, 0.3, 0.5, 1.0], size=4))
        sol = solve(y0, (jnp.asarray(M), jnp.asarray(b)))
        x = np.asarray(sol.value)
        assert sol.result == optx.RESULTS.successful and np.all((x >= 0) & (x <= 1)), (sol.result, x)
        np.testing.assert_allclose(x, _box_reference(M, b), rtol=0, atol=1e-8)


def test_a_trial_whose_model_predicts_no_decrease_is_rejected():
    # A step clamped onto the box can leave the quadratic model predicting an increase;
    # optimistix's trust region, whose test presumes a predicted decrease, accepts a loss
    # that rose by less than 1% of it. Here: predicted +1.5, actual +0.01. A trial where
    # the loss stays as it was (the clamp left the solve where it is) is accepted.
    import lineax as lx
    import optimistix as optx

    from fitting._solvers import BoxTrustRegion

    search = BoxTrustRegion()
    y, trial = jnp.zeros(2), jnp.array([1.0, 0.0])
    info = optx.FunctionInfo.EvalGradHessian(
        jnp.array(0.0), jnp.array([1.0, 0.0]), lx.MatrixLinearOperator(jnp.eye(2), lx.positive_semidefinite_tag)
    )
    state = search.init(y, info)
    size, accept, _, after = search.step(jnp.array(False), y, trial, info, optx.FunctionInfo.Eval(jnp.array(0.01)), state)
    assert not accept and float(size) == float(after.step_size) == 0.25 * float(state.step_size)
    for point, f in ((y, 0.0), (-trial, -0.4)):
        _, accept, _, _ = search.step(jnp.array(False), y, point, info, optx.FunctionInfo.Eval(jnp.array(f)), state)
        assert accept


def test_a_solve_from_a_good_start_never_ends_above_it():
    # Random scene 23's plane: from es 31.6 with (ci, cs) solved exactly for it, LM's next
    # step takes es to 183 and cs beyond 1, clamped onto 1, where the model predicted an
    # increase and the loss rose by chi^2 1.5; the solve then stayed there. Rejected,
    # the solve goes on to es 33.8 (true 32.4) at a lower loss than its start.
    from fitting._residual import residual_physical

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "data_synthetic"))
    from random_scenes import spheres_on_a_plane

    scene, target = spheres_on_a_plane(23, size=64, noise=0.01)
    start = eqx.tree_at(lambda s: (s.objects[3].material.cs, s.objects[3].material.es), scene,
                        (jnp.asarray(0.7), jnp.asarray(31.6)))
    r = fitting.fit(start, target, noise=0.01, start="project", restart=False)
    problem = fitting.make_problem(scene, target)

    def loss(p):
        return 0.5 * float(jnp.sum(residual_physical(jnp.asarray(p), problem) ** 2))

    assert loss(r.values) <= loss(r.start), r.summary()
    assert abs(r.value("objects[3].es") - 33.8) < 0.5, r.summary()


def test_noisy_fits_of_zero_coefficients_end_on_the_bound():
    # Pure red and green objects (ci channels of 0, a cs of 0 with es held) under noise:
    # their least-squares values lie below 0. The solve holds ci (and a cs whose es is
    # not free) on 0 where the gradient points below: LM and Dogleg end in 8 steps and
    # GN in 32 (folded back by the reflection instead: 26, 29, and GN out of steps at
    # 257), those values exactly 0. (The plane's es, its highlight out of view, ends
    # where each solver leaves it.)
    s = scene3()
    mats = [o.material for o in s.objects]
    mats[1] = dt.Material((1.0, 0.0, 0.0), 0.0, 20.0)
    mats[2] = dt.Material((0.0, 0.6, 0.0), 0.4, 20.0)
    truth = s.with_materials(mats)
    image = np.asarray(dt.render(truth))
    noisy = image + 0.01 * np.random.default_rng(0).normal(size=image.shape)
    free = {0: ("ci", "cs", "es"), 1: ("ci", "cs"), 2: ("ci", "cs", "es")}
    fits = {
        solver: fitting.fit(poor_start(truth), noisy, free=free, solver=solver, noise=0.01, restart=False)
        for solver in ("lm", "gn", "dogleg")
    }
    assert all(r.success for r in fits.values()), {k: r.result for k, r in fits.items()}
    assert fits["lm"].steps <= 16 and fits["dogleg"].steps <= 16 and fits["gn"].steps <= 40, {
        k: r.steps for k, r in fits.items()
    }
    for name in ("objects[1].ci[1]", "objects[1].ci[2]", "objects[1].cs", "objects[2].ci[0]"):
        assert all(name in r.at_bound and r.value(name) == 0.0 for r in fits.values()), name


@pytest.mark.parametrize("solver", ["gn", "dogleg"])
@pytest.mark.parametrize("start", ["project", "scene"])
def test_a_guess_with_cs_near_zero_is_not_held_there(solver, start):
    # From ci = 0.5, cs = 0.2, es = 10 the plane's cs heads for 0 while its es is far off
    # (its highlight in the wrong place makes every cs > 0 worse). Held on 0, the image
    # would not depend on es, and Gauss-Newton ended there (cost 4e-4 against 1e-29 at
    # this size, max relative error 1): the solve leaves the lower bounds to the
    # reflection, and reaches the truth without a restart.
    truth = dt.example_scene("three_spheres", size=48, dtype=jnp.float64)
    r = fitting.fit(poor_start(truth), dt.render(truth), solver=solver, start=start, truth=truth, restart=False)
    assert r.max_relative_error() <= 1e-8, r.summary()


def test_the_reflection_has_a_slope_at_its_corners():
    # +1 on [0, 1], ends included, -1 on (1, 2): a coefficient on 0 or 1 has a gradient
    # (JAX's own |x| has slope 0 at 0, where a solve could never move it again).
    from fitting._params import _magnitude, reflect

    u = jnp.array([0.0, 0.5, 1.0, 1.5, 2.0, -0.5])
    p, slope = jax.jvp(reflect, (u,), (jnp.ones_like(u),))
    np.testing.assert_array_equal(np.asarray(p), [0.0, 0.5, 1.0, 0.5, 0.0, 0.5])
    np.testing.assert_array_equal(np.asarray(slope), [1.0, 1.0, 1.0, -1.0, 1.0, -1.0])
    np.testing.assert_array_equal(np.asarray(jax.grad(_magnitude)(0.0)), 1.0)
    np.testing.assert_array_equal(np.asarray(jax.vmap(jax.grad(reflect))(u)), [1.0, 1.0, 1.0, -1.0, 1.0, -1.0])


def test_plain_lm_from_cs_zero_cannot_move_es_and_the_varpro_start_fixes_it(truth, target):
    # At cs = 0 the image does not depend on es: its gradient is exactly 0, so plain LM
    # never moves es off its start.
    bad = poor_start(truth, cs=0.0, es=3.0)
    plain = fitting.fit(bad, target, start="scene", truth=truth, max_steps=60, restart=False)
    es_names = [n for n in plain.names if n.endswith(".es")]
    moved = [abs(plain.value(n) - 3.0) for n in es_names]
    assert plain.max_relative_error() > 1e-3 or max(moved) < 1e-2
    # Left there, the result says it is a misfit; by default the fit restarts itself.
    assert plain.goodness.verdict == "misfit" and any("does not explain" in w for w in plain.warnings)
    restarted = fitting.fit(bad, target, start="scene", truth=truth, max_steps=60)
    assert restarted.max_relative_error() <= 1e-8 and "restarted from start='varpro'" in restarted.warnings[0]
    fixed = fitting.fit(bad, target, start="varpro", truth=truth)
    assert fixed.max_relative_error() <= 1e-8, fixed.summary()


def test_es_stays_finite_where_the_image_does_not_bound_it():
    # A noisy target whose highlight is lost in the noise once drove es = exp(v) to inf
    # (and the next step to NaN). The exponent is clipped to fitting.ES_RANGE: finite in
    # float32 and float64, with finite derivatives, and a fit ending there says so.
    for dtype in (jnp.float32, jnp.float64):
        s = scene3().astype(dtype)
        layout = fitting.make_layout(s, ("es",))
        theta = jnp.array([-1e4, 5.0, 1e4], dtype)
        p = layout.to_physical(theta)
        assert np.all(np.isfinite(p)) and float(p[0]) > 0, p
        np.testing.assert_allclose(np.asarray(p)[[0, 2]], fitting.ES_RANGE, rtol=1e-5)
        img = jax.jacfwd(lambda t: dt.shade(dt.trace(s), layout.apply(layout.to_physical(t), s)))(theta)
        assert np.all(np.isfinite(np.asarray(img)))
    s = scene3()
    mats = [o.material for o in s.objects]
    mats[1] = dt.Material(mats[1].ci, mats[1].cs, 1e30)
    s = s.with_materials(mats)
    r = fitting.fit(s, dt.render(s), free={1: ("es",)}, start="scene", max_steps=3)
    assert "objects[1].es" in r.at_bound and np.isfinite(r.values).all(), r.summary()


def test_identifiability_warnings():
    s = scene3()
    # A sphere hidden behind the camera covers no pixel; a light behind everything
    # gives no highlight.
    hidden = dt.Sphere((0.0, 0.0, 9.0), 0.2, dt.Material(0.5, 0.5, 10.0))
    s2 = dt.Scene(s.camera, list(s.objects) + [hidden], s.lights, ambient=s.ambient).astype(jnp.float64)
    r = fitting.fit(s2, dt.render(s2), free={1: ("ci",), 3: ("ci", "cs", "es")})
    assert any("objects[3] covers no used pixel" in w for w in r.warnings), r.warnings
    assert np.isnan(r.stderr[r.names.index("objects[3].es")])

    behind = dt.Scene(s.camera, [s.objects[1]], [dt.PointLight((0.0, 0.0, -20.0), 1.0)], ambient=0.2)
    behind = behind.astype(jnp.float64)
    r = fitting.fit(behind, dt.render(behind))
    assert any("es is not identifiable" in w or "not identifiable" in w for w in r.warnings), r.warnings


def test_correlated_cs_es_warning_and_summary_and_json(truth, target, tmp_path):
    r = fitting.fit(poor_start(truth), target, truth=truth)
    text = r.summary()
    assert "objects[1].es" in text and "max relative error" in text
    import json

    d = json.loads(r.to_json(tmp_path / "r.json"))
    assert d["parameters"]["objects[1].cs"]["true"] == pytest.approx(0.5)
    assert (tmp_path / "r.json").exists()
    assert d["success"] is True


def test_antialiased_fit_uses_the_dense_path(truth):
    target = dt.render(truth, samples=2)
    r = fitting.fit(poor_start(truth), target, samples=2, truth=truth)
    assert r.max_relative_error() <= 1e-8, r.summary()


def test_clipped_srgb_target_is_censored(tmp_path):
    s = scene3()
    bright = dt.Scene(s.camera, s.objects, [dt.PointLight((-2.0, 4.0, 4.0), 1.6)], ambient=0.1).astype(
        jnp.float64
    )
    img = dt.render(bright)
    assert float(jnp.max(img)) > 1.2  # the highlights saturate
    p = tmp_path / "t.png"
    dt.write_image(str(p), img)
    tgt = fitting.load_target(p, bright)
    assert bool(jnp.any(tgt.clipped))
    cens = fitting.fit(poor_start(bright), tgt, truth=bright)
    naive = fitting.fit(poor_start(bright), fitting.make_target(np.asarray(tgt.image), bright), truth=bright)
    # 8-bit quantisation leaves the plane's faint highlight weakly determined (its cs
    # and es are flagged as strongly correlated); judge each parameter by its own error.
    z = np.abs(cens.values - cens.truth) / cens.stderr
    assert np.all(z < 6), cens.summary()
    spheres = [i for i, n in enumerate(cens.names) if not n.startswith("objects[0]")]
    err = lambda r: np.max(np.abs(r.values - r.truth)[spheres] / r.truth[spheres])  # noqa: E731
    assert err(cens) < 0.02, cens.summary()
    assert err(naive) > 2 * err(cens), naive.summary()


def test_standard_errors_match_the_spread_over_noise_draws():
    s = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 5.0), fov=30.0, width=20, height=20),
        [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.7, 0.5, 0.3), 0.4, 15.0))],
        [dt.PointLight((-2.0, 2.0, 4.0), 1.0)],
        ambient=0.1,
    ).astype(jnp.float64)
    clean = np.asarray(dt.render(s))
    sigma = 0.01
    rng = np.random.default_rng(0)
    fits, ses = [], []
    for _ in range(48):
        r = fitting.fit(s, clean + sigma * rng.normal(size=clean.shape), start="scene")
        fits.append(r.values)
        ses.append(r.stderr)
    spread = np.std(np.array(fits), axis=0, ddof=1)
    reported = np.median(np.array(ses), axis=0)
    # With 48 draws the sample spread itself is uncertain by about 10%.
    np.testing.assert_allclose(reported / spread, 1.0, atol=0.3)


def test_fit_inside_grad_implicit_adjoint(truth, target):
    # Sensitivity of the recovered es of one sphere to the target image, through
    # optimistix's implicit adjoint, against central differences along one direction.
    pb = fitting.make_problem(truth, target)
    theta0 = pb.layout.from_physical(pb.layout.read(truth))
    i = pb.layout.names().index("objects[1].es")
    direction = jnp.asarray(np.random.default_rng(1).normal(size=target.shape))

    def es_of(eps):
        t = eqx.tree_at(lambda p: p.target.image, pb, pb.target.image + eps * direction)
        from fitting._residual import compact

        t = eqx.tree_at(lambda p: p.compact, t, compact(t.gbuffer, t.target))
        sol = fitting.solve(t, theta0, solver="lm")
        return jnp.exp(sol.value[i])

    g = jax.grad(es_of)(0.0)
    h = 1e-5
    fd = (es_of(h) - es_of(-h)) / (2 * h)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-4)


def test_bad_inputs(truth, target):
    with pytest.raises(fitting.TargetError, match="is 12x12 .* but the scene's camera is 24x24"):
        fitting.fit(truth, np.zeros((12, 12, 3)) + 0.5)
    bad = np.asarray(target).copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(fitting.TargetError, match=r"non-finite value at pixel \(row 3, column 4\)"):
        fitting.fit(truth, bad)
    # a missing value (NaN) that the mask leaves out is no error: the fit is the one
    # without that pixel, whatever value it held
    keep = np.ones((24, 24), bool)
    keep[3, 4] = False
    held = np.asarray(target).copy()
    held[3, 4] = 7.0
    a = fitting.fit(truth, fitting.make_target(bad, truth, mask=keep))
    b = fitting.fit(truth, fitting.make_target(held, truth, mask=keep))
    np.testing.assert_allclose(a.values, b.values, rtol=1e-12)
    np.testing.assert_allclose(a.stderr, b.stderr, rtol=1e-9)
    assert np.isfinite(a.values).all() and a.goodness.verdict == b.goodness.verdict
    with pytest.raises(fitting.TargetError, match="all black"):
        fitting.fit(truth, np.zeros((24, 24, 3)))
    # arrays that are not brightness: a mask passed as the target, complex values (their
    # imaginary part was dropped with only numpy's warning), ragged lists, None
    with pytest.raises(fitting.TargetError, match=r"is an array of booleans \(a mask\?\).*`mask=`"):
        fitting.fit(truth, np.asarray(target) > 0.3)
    with pytest.raises(fitting.TargetError, match=r"is complex \(complex128\)"):
        fitting.fit(truth, np.asarray(target) + 0j)
    with pytest.raises(fitting.TargetError, match="is not an array of numbers"):
        fitting.fit(truth, [[1.0, 2.0], [3.0]])
    with pytest.raises(fitting.TargetError, match="is not an array of numbers"):
        fitting.fit(truth, np.full((24, 24, 3), "x"))
    with pytest.raises(fitting.TargetError, match="target is None"):
        fitting.fit(truth, None)
    with pytest.raises(fitting.TargetError, match="must have shape"):
        fitting.fit(truth, np.zeros((24, 24, 2)))
    with pytest.raises(ValueError, match="solver must be one of"):
        fitting.fit(truth, target, solver="newton")
    with pytest.raises(ValueError, match="unknown parameter kind 'ks'"):
        fitting.fit(truth, target, free=("ci", "ks"))
    with pytest.raises(ValueError, match=r"object index must be in \[0, 3\)"):
        fitting.fit(truth, target, free={7: ("ci",)})
    with pytest.raises(dt.SceneError, match=r"objects\[0\].material.es must be > 0"):
        fitting.fit(truth.with_materials([dt.Material(0.5, 0.5, -1.0)] * 3), target)


def test_a_fit_that_runs_out_of_steps_says_so(truth, target):
    r = fitting.fit(poor_start(truth), target, start="scene", max_steps=2, truth=truth)
    assert not r.success
    assert r.result != "successful"
    assert any("did not converge" in w for w in r.warnings), r.warnings
    assert "NOT converged" in r.summary()


def lit_differently(scene, intensities, ambient):
    lights = [
        type(light)(light.position if isinstance(light, dt.PointLight) else light.direction, i)
        for light, i in zip(scene.lights, intensities, strict=True)
    ]
    return dt.Scene(scene.camera, scene.objects, lights, ambient=ambient, background=scene.background).astype(
        scene.dtype
    )


def test_free_light_intensities_and_ambient_are_recovered(truth, target):
    # Materials known: the image is linear in the intensities and the ambient light,
    # recovered exactly, from a start whose ambient is 0 (its term must stay compiled).
    guess = lit_differently(truth, [0.5, 0.5], 0.0)
    r = fitting.fit(guess, target, free=("intensity", "ambient"), start="scene", truth=truth)
    assert r.success and r.max_relative_error() < 1e-10, r.summary()
    assert "lights[1].intensity[2]" in r.names and "ambient[0]" in r.names
    assert np.all(np.isfinite(r.stderr))
    # Materials and intensities together, the ambient light held: the ambient term fixes
    # the brightness scale, so everything is identifiable. This needs a start near the
    # lights (here 80% of them; from 60%, or from grey 0.5 lights, LM ended in another
    # minimum with a plane of es = 1e-30).
    near = [0.8 * np.asarray(light.intensity) for light in truth.lights]
    both = fitting.fit(
        poor_start(lit_differently(truth, near, truth.ambient)),
        target,
        free=("ci", "cs", "es", "intensity"),
        truth=truth,
    )
    assert both.success and both.max_relative_error() < 1e-8, both.summary()
    assert not any("not identifiable from this image one by one" in w for w in both.warnings), both.warnings


def test_brightness_scale_ambiguity_is_reported(truth, target):
    # Every ci, cs, intensity and the ambient free: scaling the light up and the
    # coefficients down leaves the image unchanged. The fit matches the image, and says
    # that those parameters are one of many fits (no standard errors), not the truth.
    r = fitting.fit(
        poor_start(lit_differently(truth, [0.5, 0.5], 0.2)),
        target,
        free=("ci", "cs", "es", "intensity", "ambient"),
        truth=truth,
    )
    assert r.success and r.rms < 1e-10 * float(jnp.max(target)), r.summary()
    [w] = [w for w in r.warnings if "not identifiable from this image one by one" in w]
    assert "brightness scale" in w and "lights[1].intensity" in w and "objects[2].cs" in w
    names = np.array(r.names)
    scaled = np.array([not n.endswith(".es") for n in r.names])
    assert np.all(np.isnan(r.stderr[scaled])), dict(zip(names[scaled], r.stderr[scaled]))
    assert np.all(np.isfinite(r.stderr[~scaled]))
    # A fit along the ambiguity: the image is reproduced, the coefficients are not.
    assert r.max_relative_error() > 1e-6


def test_free_lighting_bad_inputs(truth, target):
    with pytest.raises(ValueError, match=r"light index must be in \[0, 2\), got 5"):
        fitting.fit(truth, target, free={"intensity": [5]})
    with pytest.raises(ValueError, match="'varpro' fits materials only"):
        fitting.fit(truth, target, free=("ci", "intensity"), solver="varpro")
    with pytest.raises(ValueError, match="fit_joint fits materials only"):
        fitting.fit_joint([truth], [target], free=("ci", "intensity"))


def test_weakly_determined_parameters_are_flagged():
    # The plane of three_spheres at 64x64, noise 0.01: its cs has a standard error larger
    # than its value, where the Gaussian error bar is not to be trusted (the noise study
    # in benchmarks/fit_speed.py measured such a parameter's spread at 1.8x its bound).
    truth = dt.example_scene("three_spheres", size=64).astype(jnp.float64)
    noisy = np.asarray(dt.render(truth)) + 0.01 * np.random.default_rng(0).normal(size=(64, 64, 3))
    r = fitting.fit(truth, noisy, noise=0.01)
    weak = [w for w in r.warnings if "weakly determined" in w]
    assert any(w.startswith("objects[0].cs is weakly determined") for w in weak), r.warnings
    assert not any(w.startswith("objects[1]") for w in weak), weak


def test_make_problem_under_grad_of_the_target():
    # The documented path: make_problem with a traced target inside jax.grad, public
    # names only; d(fitted ci) / d(target pixel) against finite differences of the fit.
    truth = one_sphere(16, ci=(0.9, 0.5, 0.2), cs=0.4, es=25.0, ambient=0.05, light=(-3.0, 3.0, 4.0))
    image = dt.render(truth)
    layout = fitting.make_layout(truth, ("ci", "cs", "es"))
    theta0 = layout.from_physical(layout.read(truth))
    i = layout.names().index("objects[0].ci[0]")

    def fitted_ci(img):
        return layout.to_physical(fitting.solve(fitting.make_problem(truth, img), theta0).value)[i]

    g = jax.grad(fitted_ci)(image)
    r, c = 8, 6
    h = 1e-5
    bump = jnp.zeros_like(image).at[r, c, 0].set(h)
    fd = (fitted_ci(image + bump) - fitted_ci(image - bump)) / (2 * h)
    assert float(g[r, c, 0]) != 0
    np.testing.assert_allclose(float(g[r, c, 0]), float(fd), rtol=1e-5)
    with pytest.raises(fitting.TargetError, match="must have shape"):
        jax.grad(lambda img: fitted_ci(img[:8]))(image)


def test_make_problem_under_jit_and_vmap_of_the_target():
    # jax.jit first (a fresh trace, no eager call before): the geometry, layout and mask
    # come from the concrete scene while tracing; only the image is traced.
    truth = one_sphere(16, ci=(0.9, 0.5, 0.2), cs=0.4, es=25.0, ambient=0.05, light=(-3.0, 3.0, 4.0))
    image = dt.render(truth)
    layout = fitting.make_layout(truth, ("ci", "cs", "es"))
    theta0 = layout.from_physical(layout.read(truth.with_materials([dt.Material(0.5, 0.2, 10.0)])))

    def fitted(img):
        return layout.to_physical(fitting.solve(fitting.make_problem(truth, img), theta0).value)

    np.testing.assert_allclose(jax.jit(fitted)(image), layout.read(truth), atol=1e-8)
    bright = jnp.stack([image, 1.1 * image])
    both = jax.jit(jax.vmap(fitted))(bright)
    np.testing.assert_allclose(both[0], layout.read(truth), atol=1e-8)
    np.testing.assert_allclose(both[1], fitted(1.1 * image), atol=1e-8)
    g = jax.jit(jax.grad(lambda img: fitted(img)[0]))(image)
    np.testing.assert_allclose(g, jax.grad(lambda img: fitted(img)[0])(image), rtol=1e-6, atol=1e-12)
    with pytest.raises(ValueError, match="make_problem needs a concrete scene"):
        jax.jit(lambda s: fitting.make_problem(s, image).scale)(truth)


def test_compiled_programs_are_kept_least_recently_used_and_bounded():
    from fitting._compile import CompileCache

    built = []
    cache = CompileCache(size=2)
    for key in ("a", "b", "a", "c", "b"):
        cache.get(key, lambda k=key: built.append(k) or k)
    # "a" was used again before "c" came, so "b" went first and was built again.
    assert built == ["a", "b", "c", "b"] and len(cache) == 2


@pytest.mark.parametrize("dtype", ["float64", "float32", "mixed"])
def test_a_layout_applied_on_the_host_equals_its_compiled_form(dtype):
    # A fit's fitted scene is made on the host from concrete numbers (no compiled
    # program); under a trace the compiled form is used. Both give the same leaves,
    # dtypes and structure, for materials, light intensities and the ambient light.
    from fitting._params import _apply

    s = scene3(8) if dtype == "float64" else scene3(8).astype(jnp.float32)
    if dtype == "mixed":
        s = eqx.tree_at(lambda t: t.objects[1].material.es, s, jnp.asarray(20.0, jnp.float64))
    rng = np.random.default_rng(0)
    for free in (("ci", "cs", "es"), {0: ("es",), 2: ("ci", "cs"), "intensity": [1], "ambient": True}):
        layout = fitting.make_layout(s, free)
        p = jnp.asarray(rng.uniform(0.1, 0.9, layout.size))
        host, compiled = layout.apply(p, s), _apply(layout, p, s)
        assert jax.tree.structure(host) == jax.tree.structure(compiled)
        for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(compiled)):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b)
        traced = jax.jit(lambda q: layout.apply(q, s))(p)
        for a, b in zip(jax.tree.leaves(traced), jax.tree.leaves(host)):
            np.testing.assert_array_equal(a, b)
