"""Solver names -> optimistix solver objects with the right options."""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

__all__ = ["SOLVERS", "make_solver", "StructuredGaussNewton"]


def _quiet(**kwargs):
    pass


class _Progress:
    """Host-side progress printer: quiet for the first second, then a line every half
    second with the step count and the loss."""

    def __init__(self):
        import time

        self.time = time.perf_counter
        self.t0 = None
        self.last = 0.0
        self.step = 0

    def __call__(self, loss):
        now = self.time()
        if self.t0 is None:
            self.t0 = now
        self.step += 1
        if now - self.t0 > 1.0 and now - self.last > 0.5:
            self.last = now
            print(f"  step {self.step}: 0.5*|r|^2 = {float(loss):.6g}", flush=True)


def progress_verbose(**kwargs):
    """An optimistix `verbose` callable that reports progress from inside the solve."""
    import jax

    printer = _PRINTER[0]
    if printer is not None and "loss_this_step" in kwargs:
        jax.debug.callback(printer, kwargs["loss_this_step"][1])


_PRINTER: list = [None]


class StructuredGaussNewton(optx.AbstractQuasiNewton):
    """Optimistix's Gauss-Newton-type solvers, fed the exact Gauss-Newton matrix.

    A quasi-Newton minimiser of ``0.5 * |r|^2`` whose "Hessian update" is ``J^T J``
    computed by `hessian_fn` (coloured, block-diagonal: see `fitting._jacobian`) at
    each accepted point. The descent and the search are optimistix's own: Levenberg-
    Marquardt is `DampedNewtonDescent` with `ClassicalTrustRegion`, Gauss-Newton is
    `NewtonDescent` with a unit step, Dogleg is `DoglegDescent` with the trust region.
    Each damped trial then solves an n x n system instead of re-materialising J.
    """

    rtol: float
    atol: float
    norm: Callable
    use_inverse: bool
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable
    hessian_fn: Callable

    def __init__(self, hessian_fn, *, kind: str, rtol: float, atol: float, progress: bool = False):
        self.rtol, self.atol, self.norm = rtol, atol, optx.max_norm
        self.use_inverse = False
        self.verbose = progress_verbose if progress else _quiet
        self.hessian_fn = hessian_fn
        if kind == "lm":
            self.descent, self.search = optx.DampedNewtonDescent(), optx.ClassicalTrustRegion()
        elif kind == "gn":
            self.descent, self.search = (
                optx.NewtonDescent(linear_solver=lx.Cholesky()),
                optx.LearningRate(1.0),
            )
        elif kind == "dogleg":
            self.descent, self.search = (
                optx.DoglegDescent(linear_solver=lx.Cholesky()),
                optx.ClassicalTrustRegion(),
            )
        else:
            raise ValueError(f"unknown Gauss-Newton kind {kind!r}")

    def init_hessian(self, y, f, grad):
        n = y.shape[0]
        eye = lx.MatrixLinearOperator(jnp.eye(n, dtype=y.dtype), lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessian(f, grad, eye), None

    def update_hessian(self, y, y_eval, f_info, f_eval_info, hessian_update_state):
        H = self.hessian_fn(y_eval)
        op = lx.MatrixLinearOperator(H, lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessian(f_eval_info.f, f_eval_info.grad, op), None


class HessianOf(eqx.Module):
    """``z -> J^T J`` (w.r.t. z, θ = z * scale) for a fixed problem (a pytree, so the
    solver carries it)."""

    problem: eqx.Module
    scale: jnp.ndarray

    def __call__(self, z):
        from ._jacobian import gauss_newton_matrix

        return gauss_newton_matrix(z * self.scale, self.problem, self.scale)


#: Least-squares solvers (use the residual vector) and minimisers (use its sum of squares).
SOLVERS = ("varpro", "lm", "gn", "dogleg", "bfgs", "adam")


def make_solver(
    name: str,
    *,
    rtol: float,
    atol: float,
    learning_rate: float = 0.02,
    problem=None,
    scale=None,
    progress: bool = False,
):
    """The optimistix solver for `name` (see `SOLVERS`; "varpro" runs LM on log es).

    With a fitting `problem`, "lm", "gn" and "dogleg" are `StructuredGaussNewton`
    (optimistix's descents and searches fed the structured J^T J). Without one they are
    optimistix's own least-squares solvers, with a Cholesky solve of the normal
    equations: with few parameters and many pixels it costs less than QR of J.
    """
    normal = lx.Normal(lx.Cholesky())
    if problem is not None and name in ("lm", "gn", "dogleg"):
        return StructuredGaussNewton(
            HessianOf(problem, scale), kind=name, rtol=rtol, atol=atol, progress=progress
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
