"""Solver names -> optimistix solver objects with the right options."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import ScalarLike

__all__ = ["SOLVERS", "make_solver", "StructuredGaussNewton", "marquardt_scale", "near_minimum", "newton_ratio"]


def _quiet(**kwargs):
    pass


def progress_verbose(**kwargs):
    """An optimistix `verbose` callable that reports each step's loss to the display
    being shown (`fitting._progress`) from inside the solve."""
    if "loss_this_step" in kwargs:
        from . import _progress

        jax.debug.callback(_progress.step, kwargs["loss_this_step"][1])


class _State(eqx.Module):
    first_step: jnp.ndarray
    y_eval: jnp.ndarray
    scale: jnp.ndarray
    search_state: eqx.Module
    f_info: optx.FunctionInfo.EvalGradHessian
    descent_state: eqx.Module
    terminate: jnp.ndarray
    result: optx.RESULTS
    num_accepted_steps: jnp.ndarray
    held: jnp.ndarray  # parameters held on their bound at the accepted point (see `box`)
    report: object  # `StructuredGaussNewton.report` at the accepted point that ended the solve

    @property
    def reported(self):
        """Whether `report` holds the solution's: the solve ended on its own criterion."""
        return self.terminate


def _select(pred, a, b):
    """`a` where `pred` else `b`, leaf by leaf (both branches are cheap n x n work)."""
    da, sa = eqx.partition(a, eqx.is_array)
    db, _ = eqx.partition(b, eqx.is_array)
    return eqx.combine(jax.tree.map(lambda x, y: jnp.where(pred, x, y), da, db), sa)


def _converged(rtol, atol, y, y_diff, f, f_diff):
    """Optimistix's Cauchy criterion: small change in both y and f."""
    y_ok = jnp.max(jnp.abs(y_diff) / (atol + rtol * jnp.abs(y))) < 1
    f_ok = jnp.abs(f_diff) / (atol + rtol * jnp.abs(f)) < 1
    return y_ok & f_ok


def marquardt_scale(H0):
    """Marquardt's scaling from J^T J at the start: the variables z = y / scale have
    diag(J^T J) = 1e3, so optimistix's damping starts at lambda = 1, i.e. Marquardt's
    classical 1e-3 of the curvature, for every parameter alike. A parameter the start's
    image does not depend on (a zero column) gets the largest scale of the others, or 1
    if all are zero (a 1/0 there made the whole solve NaN)."""
    d = jnp.sqrt(jnp.diag(H0) / 1e3)
    top = jnp.max(d)
    d = jnp.where(d > 1e-12 * top, d, jnp.where(top > 0, top, 1.0))
    return jax.lax.stop_gradient(1 / d)


def newton_ratio(g, H, ssq, dof):
    """Each parameter's Gauss-Newton step ``-H^+ g`` in units of its standard error
    ``sqrt(s^2 (H^+)_ii)``, ``s^2 = ssq / dof``: how far the least-squares minimum the
    derivatives point to lies, measured by how well the data determine each parameter.
    The pseudo-inverse is taken in the column-scaled form, directions below sqrt(eps)
    of the largest eigenvalue left out (they do not change the loss). Invariant to a
    rescaling of the parameters. Parameters the data do not touch give 0."""
    d = jnp.sqrt(jnp.diag(H))
    ok = d > 0
    d = jnp.where(ok, d, 1)
    Hs = jnp.where(ok[:, None] & ok[None, :], H / (d[:, None] * d[None, :]), 0)
    # LAPACK reads one triangle (J^T J is symmetric): symmetrising it first, as
    # jnp.linalg.eigh does, would double this function's compile time.
    u, lam = jax.lax.linalg.eigh(Hs, symmetrize_input=False)
    tiny = jnp.sqrt(jnp.finfo(H.dtype).eps) * lam[-1]
    inv = jnp.where(lam > tiny, 1 / jnp.where(lam > tiny, lam, 1), 0)
    step = u @ (inv * (u.T @ (g / d)))
    var = ssq / jnp.maximum(dof, 1) * ((u * u) @ inv)
    return jnp.where(var > 0, jnp.abs(step) / jnp.sqrt(jnp.where(var > 0, var, 1)), 0)


def near_minimum(g, H, f, count, free):
    """Whether every `free` parameter (those not on a bound, where the loss has a
    corner) lies within ``100 sqrt(eps)`` standard errors of the Gauss-Newton minimum
    with the others held (1.5e-6 in float64, 0.035 in float32): a further step would
    change nothing the data resolve. Decided by the derivatives at one point, not by the
    rounding-level change between two steps, so a fit stops at the same step whichever
    program (alone, vmapped in a batch) sums its residuals. `count`: residual entries."""
    tol = 100 * jnp.sqrt(jnp.finfo(H.dtype).eps)
    both = free[:, None] & free[None, :]
    dof = count - jnp.sum(free)
    ratio = newton_ratio(jnp.where(free, g, 0), jnp.where(both, H, 0), 2 * f, dof)
    return jnp.max(ratio, initial=0.0) <= tol


class BoxTrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust region for steps clamped onto a box: a trial point
    where the loss rose is rejected, and the region shrinks. Its acceptance test (the
    loss falls by at least a fraction of the predicted reduction) presumes that
    reduction negative, which holds for the descent's own step but not for one clamped
    onto the box: a predicted increase then accepts a smaller actual one (a fit's es
    went from 31.6 to 183, cs onto 1, and its loss up by chi^2 1.5). A trial the clamp
    leaves where the solve is (no change of the loss) is accepted, so that a solve on
    the box's minimum can stop there."""

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        rising = ~first_step & (f_eval_info.as_min() > f_info.as_min())
        step_size = jnp.where(rising, self.low_constant * state.step_size, step_size)
        return step_size, accept & ~rising, result, eqx.tree_at(lambda s: s.step_size, new_state, step_size)


class StructuredGaussNewton(optx.AbstractMinimiser):
    """Optimistix's Gauss-Newton-type solvers on ``0.5 * |r|^2``, fed the exact
    Gauss-Newton matrix from one structured pass per step.

    `derivatives(y, args) -> (f, J^T r, J^T J)` (in `fitting`: the coloured,
    block-diagonal forward pass of `fitting._jacobian`) is called once per step, at
    the trial point; the value decides acceptance, the gradient and matrix feed the
    next descent. `judge(y, args)`, where given, is ``(number of residual entries,
    which parameters are off their bounds)``: the solve then also stops at an accepted
    point within rounding of the minimum in standard errors (`near_minimum`), besides
    optimistix's criterion (a small change of y and f over `rtol`, `atol`), which at
    rounding level ends noisy fits at a step that depends on the order of the sums.

    `box(args)`, where given, is ``(lo, hi)``, bounds of y (`Layout.box`) that the
    solve keeps to: a trial point beyond them is clamped onto them (a projected step),
    and a parameter on a bound whose gradient points out of the box is *held* there
    (its gradient, and its row and column of the matrix, left out of the next descent)
    until the gradient turns inward. Without it a parameter whose minimum lies beyond
    its bound is folded back by the reflection of `Layout.to_physical` at every step
    that crosses it: the trust region shrinks for every parameter, and the solve crawls
    (30 to 40 steps where 5 to 10 do, or `max_steps`). With it, `near_minimum` counts
    a parameter on a bound of the box as free unless it is held.

    The descent, the search and that criterion work in Marquardt's scaled variables
    ``y / scale`` (`marquardt_scale`), the scale taken from the first step's matrix:
    the same derivatives that start the solve, so a solve evaluates them once per step
    and nowhere else. The solver's `y` and its result stay unscaled. The descent and the
    search are optimistix's own: Levenberg-Marquardt is `DampedNewtonDescent` with
    `ClassicalTrustRegion`, Gauss-Newton is `NewtonDescent` with a backtracking Armijo
    search (a full Newton step where it decreases the loss enough, halved where not:
    plain unit steps diverge from poor starts), Dogleg is `DoglegDescent` with the trust
    region. The step is optimistix's quasi-Newton step, except that it evaluates the
    loss, gradient and matrix together (optimistix's would linearise the loss and then
    rebuild the matrix: two passes).

    Given `report` (``report(intermediates, args)``, and ``report.empty(y, args)``:
    zeros of its structure), `derivatives` returns a fourth item, its intermediates,
    and the step that accepts the point where the solve terminates makes ``report`` of
    them, once (in a `jax.lax.cond`, which under `jax.vmap` would run at every step:
    batches leave `report` out). The solution's ``state.report`` is it where
    ``state.reported`` (not where the solve stopped at `max_steps`): a report of the
    solution needs no second pass.
    """

    rtol: ScalarLike
    atol: ScalarLike
    norm: Callable
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable
    derivatives: Callable
    judge: Callable | None
    report: Callable | None
    box: Callable | None
    ridge: bool = eqx.field(static=True)

    def __init__(
        self,
        derivatives,
        *,
        kind: str,
        rtol: ScalarLike,
        atol: ScalarLike,
        progress: bool = False,
        judge=None,
        report=None,
        box=None,
    ):
        self.rtol, self.atol, self.norm = rtol, atol, optx.max_norm
        self.verbose = progress_verbose if progress else _quiet
        self.derivatives = derivatives
        self.judge = judge
        self.report = report
        self.box = box
        self.ridge = kind != "lm"
        if kind == "lm":
            self.descent, self.search = optx.DampedNewtonDescent(), BoxTrustRegion()
        elif kind == "gn":
            self.descent = optx.NewtonDescent(linear_solver=lx.Cholesky())
            self.search = optx.BacktrackingArmijo()
        elif kind == "dogleg":
            self.descent, self.search = (
                optx.DoglegDescent(linear_solver=lx.Cholesky()),
                BoxTrustRegion(),
            )
        else:
            raise ValueError(f"unknown Gauss-Newton kind {kind!r}")

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if aux_struct is not None:
            raise ValueError("StructuredGaussNewton does not support has_aux=True")
        n = y.shape[0]
        eye = lx.MatrixLinearOperator(jnp.eye(n, dtype=y.dtype), lx.positive_semidefinite_tag)
        f_info = optx.FunctionInfo.EvalGradHessian(
            jnp.zeros(f_struct.shape, f_struct.dtype), jnp.zeros_like(y), eye
        )
        f_info_struct = eqx.filter_eval_shape(lambda: f_info)
        report = None if self.report is None else self.report.empty(y, args)
        # The state as `query` returns it: some descents' `init` makes Python-float (so,
        # under x64, float64) scalars that their `query` makes in y's dtype.
        descent_state = self.descent.query(y, f_info, self.descent.init(y, f_info_struct))
        return _State(
            first_step=jnp.array(True),
            y_eval=y,
            scale=jnp.ones_like(y),
            search_state=self.search.init(y, f_info_struct),
            f_info=f_info,
            descent_state=descent_state,
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0),
            held=jnp.zeros(y.shape, bool),
            report=report,
        )

    def step(self, fn, y, args, options, state, tags):
        f_eval, grad, H, *intermediates = self.derivatives(state.y_eval, args)
        # The steps run in y's dtype (a scene's materials may be of a wider one than y).
        grad, H = grad.astype(y.dtype), H.astype(y.dtype)
        scale = jnp.where(state.first_step, marquardt_scale(H), state.scale)
        y_z, y_eval_z = y / scale, state.y_eval / scale  # Marquardt's variables
        if self.box is None:
            held = jnp.zeros(y.shape, bool)
        else:
            lo, hi = (jnp.asarray(b, y.dtype) for b in self.box(args))
            held = ((state.y_eval <= lo) & (grad > 0)) | ((state.y_eval >= hi) & (grad < 0))
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step,
            y_z,
            y_eval_z,
            state.f_info,
            optx.FunctionInfo.Eval(f_eval),
            state.search_state,
        )
        # The descent at this point leaves the held parameters where they are: no
        # gradient, a unit row and column of the scaled matrix.
        H_z = jnp.where(held[:, None] | held[None, :], 0, H * scale[:, None] * scale[None, :])
        H_z = H_z + jnp.diag(jnp.where(held, 1, 0).astype(H.dtype))
        if self.ridge:
            # GN's and Dogleg's Cholesky, undamped, fails on a near-zero pivot (an es
            # with no highlight in view, its cs held on 1): eps^(2/3) of the largest
            # diagonal on the diagonal, far below any direction the image determines.
            H_z = H_z + jnp.finfo(H.dtype).eps ** (2 / 3) * jnp.max(jnp.diagonal(H_z)) * jnp.eye(H_z.shape[0], dtype=H.dtype)
        info = optx.FunctionInfo.EvalGradHessian(
            f_eval,
            jnp.where(held, 0, grad * scale),
            lx.MatrixLinearOperator(H_z, lx.positive_semidefinite_tag),
        )
        queried = self.descent.query(y_eval_z, info, state.descent_state)
        done = _converged(
            self.rtol, self.atol, y_eval_z, y_eval_z - y_z, f_eval, f_eval - state.f_info.f
        ) & ~state.first_step
        if self.judge is not None:
            count, free = self.judge(state.y_eval, args)
            if self.box is not None:  # on a bound the box keeps: free unless held
                free = (free | (state.y_eval <= lo) | (state.y_eval >= hi)) & ~held
            done = done | near_minimum(grad, H, f_eval, count, free)
        y, f_info, descent_state, terminate, held = _select(
            accept,
            (state.y_eval, info, queried, done, held),
            (y, state.f_info, state.descent_state, jnp.array(False), state.held),
        )
        report = state.report
        if self.report is not None:  # `terminate` is `accept & done`: this point ends the solve
            report = jax.lax.cond(terminate, lambda: self.report(intermediates[0], args), lambda: state.report)
        self.verbose(loss_this_step=("Loss on this step", f_eval))
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        # The search's step size is a Python float (float64 under x64): keep y's dtype.
        # Added in the scaled variables, then scaled back: ``y + step * scale`` is a
        # multiply-add that XLA fuses into an FMA in one program and not in another,
        # and a batch member would no longer take its own fit's steps.
        y_next = ((y / scale + y_descent) * scale).astype(y.dtype)
        if self.box is not None:
            y_next = jnp.where(held, y, jnp.clip(y_next, lo, hi))
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful, descent_result, search_result)
        state = _State(
            first_step=jnp.array(False),
            y_eval=y_next,
            scale=scale,
            search_state=search_state,
            f_info=f_info,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
            num_accepted_steps=state.num_accepted_steps + jnp.where(accept, 1, 0),
            held=held,
            report=report,
        )
        return y, state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def structured_derivatives(theta, problem):
    """``(0.5 |r|^2, J^T r, J^T J)`` w.r.t. θ of `problem`'s residual."""
    from ._jacobian import grad_and_matrix

    return grad_and_matrix(theta, problem)


def reporting_derivatives(theta, problem):
    """`structured_derivatives` and the physical pass behind them (for `stats_at_end`)."""
    from ._jacobian import derivatives

    return derivatives(theta, problem)


class _StatsAtEnd(eqx.Module):
    """The report's `Stats` from the physical pass of the step that ended the solve."""

    def __call__(self, physical_pass, problem):
        from ._report import stats_from

        return stats_from(physical_pass, problem)

    def empty(self, theta, problem):
        from ._report import empty_stats

        return empty_stats(problem, problem.layout.to_physical(theta))


def judge(theta, problem):
    """``(residual entries that count, parameters off their bounds)`` at θ (see
    `near_minimum`)."""
    from ._params import bound_sides
    from ._residual import row_weights

    lower, upper = bound_sides(problem.layout.to_physical(theta), problem.layout.kinds())
    return jnp.sum(row_weights(problem) > 0), ~(lower | upper)


def box(problem):
    """The bounds of θ a structured solve keeps to (`Layout.box`)."""
    return problem.layout.box()


#: Least-squares solvers (use the residual vector) and minimisers (use its sum of squares).
SOLVERS = ("varpro", "lm", "gn", "dogleg", "bfgs", "adam")


def make_solver(
    name: str,
    *,
    rtol: ScalarLike,
    atol: ScalarLike,
    learning_rate: float = 0.02,
    structured: bool = False,
    progress: bool = False,
    report: bool = False,
):
    """The optimistix solver for `name` (see `SOLVERS`; "varpro" runs LM on log es).

    `structured=True`: "lm", "gn" and "dogleg" are `StructuredGaussNewton` minimisers
    of `fitting._jacobian.loss`, with ``args = problem``. Otherwise they are
    optimistix's own least-squares solvers, with a Cholesky solve of the normal
    equations: with few parameters and many pixels it costs less than QR of J.
    `report=True` (structured only): the solution's ``state.report`` holds the report's
    `Stats` where ``state.reported`` (see `StructuredGaussNewton`; not under `jax.vmap`).
    """
    normal = lx.Normal(lx.Cholesky())
    if structured and name in ("lm", "gn", "dogleg"):
        if report:
            return StructuredGaussNewton(
                reporting_derivatives, kind=name, rtol=rtol, atol=atol, progress=progress, judge=judge,
                report=_StatsAtEnd(), box=box,
            )
        return StructuredGaussNewton(
            structured_derivatives, kind=name, rtol=rtol, atol=atol, progress=progress, judge=judge, box=box
        )
    if name in ("lm", "varpro"):
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=normal)
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=normal)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=normal)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":
        try:
            import optax
        except ImportError:
            raise ValueError("solver 'adam' needs optax: pip install optax") from None
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=rtol, atol=atol)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {name!r}")
