"""`fit`: trace once, solve the shading-only least squares with optimistix, report.

`make_problem` and `solve` are the pure core (jit/vmap/grad them in research code);
`fit` wraps them with a start, timings, the covariance and the warnings.
"""

import contextlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import difftrace as dt
from difftrace._ops import device_array

from . import _detect, _jacobian, _profile, _progress, _report, _varpro
from ._compile import CompileCache
from ._goodness import Goodness, assess, encoded_warning
from ._options import check_options
from ._params import ES_RANGE, Layout, make_layout
from ._residual import Problem, compact, residual
from ._result import SHORT, FitResult
from ._solvers import SOLVERS, make_solver
from ._target import Target, load_target, make_target, rms_scale

__all__ = ["fit", "make_problem", "solve", "Problem"]

#: Where a fit starts: see `fit`.
STARTS = ("varpro", "project", "scene")
_POLISH = 3  # most Gauss-Newton steps after a solve that stopped short of its minimum


def make_problem(scene: dt.Scene, target, *, free=("ci", "cs", "es"), samples=1, adaptive=False) -> Problem:
    """Trace `scene` once and bundle it with the target and the free-parameter layout.

    `target`: a `Target`, an image array (linear, ``(height, width, 3)``) or a path.
    The G-buffer keeps the specular term and three channels whatever the scene's start
    values are (a start with cs = 0 must not prune the highlight it is fitting).

    The scene must be concrete: its geometry decides which pixels are fitted and how
    they are laid out. The target may be traced (`jax.grad`, `jax.jit` or `jax.vmap` of
    a fit with respect to its image): inside `jax.jit` the geometry pass, the layout and
    the target's mask are still computed while tracing, from the concrete scene.
    """
    leaves = jax.tree.leaves(scene)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError(
            "make_problem needs a concrete scene (its geometry decides which pixels are fitted): under "
            "jax.jit, jax.vmap or jax.grad, close over the scene and trace the target, or fit each scene "
            "with fitting.fit_batch"
        )
    traced = isinstance(target, jax.core.Tracer) or isinstance(getattr(target, "image", None), jax.core.Tracer)
    # Under `jax.jit` everything but the target is known while tracing; computed so (only
    # then: inside this context JAX compiles each program again).
    with jax.ensure_compile_time_eval() if traced else contextlib.nullcontext():
        dt.check_scene(scene)
        layout = make_layout(scene, free)
        if not isinstance(target, Target):
            if isinstance(target, (str, bytes)) or hasattr(target, "__fspath__"):
                target = load_target(target, scene)
            else:
                target = make_target(target, scene)
        # Where the ambient light is free, its term stays in the program even if it starts at 0.
        fx = dt.effects(scene, specular=True, channels=3, ambient=True if layout.ambient else None)
        gb = dt.trace(scene, samples=samples, adaptive=adaptive, effects=fx)
        scale = device_array(rms_scale(target), target.image.dtype)
        return Problem(scene, gb, target, compact(gb, target), scale, layout)


def check_truth(truth, scene: dt.Scene) -> None:
    """A `truth` scene must have the structure of `scene` (its objects and lights, in
    order): its values are read by the same layout."""
    if truth is None or isinstance(truth, np.ndarray):
        return
    if not isinstance(truth, dt.Scene):
        raise ValueError(f"truth must be a difftrace.Scene, got {type(truth).__name__}")
    kinds = [type(o).__name__ for o in scene.objects]
    true_kinds = [type(o).__name__ for o in truth.objects]
    if kinds != true_kinds or len(truth.lights) != len(scene.lights):
        raise ValueError(
            f"truth has objects {true_kinds} and {len(truth.lights)} lights; the scene has {kinds} and "
            f"{len(scene.lights)}: the true values must describe the same objects, in the same order"
        )


def _is_least_squares(name):
    return name in ("lm", "gn", "dogleg")


def solve(
    problem: Problem,
    theta0,
    *,
    solver="lm",
    max_steps=256,
    rtol=1e-10,
    atol=1e-10,
    adjoint=None,
    structured_solver=True,
    progress=False,
):
    """The pure solve: optimistix from unconstrained θ0; returns an `optx.Solution`
    (its `value` is θ).

    Safe under `jax.jit`, `jax.vmap` and `jax.grad` (implicit adjoint by default).
    "lm", "gn" and "dogleg" run as `StructuredGaussNewton`, which steps in variables
    scaled by the square root of the diagonal of J^T J at the start (Marquardt's
    scaling: the damping then acts alike on ci, cs and log es). `structured_solver=False`
    uses optimistix's stock least-squares solvers (which materialise J through
    forward-mode products in every damped trial) for comparison.
    """
    return _solve(
        problem, theta0, solver=solver, max_steps=max_steps, rtol=rtol, atol=atol, adjoint=adjoint,
        structured_solver=structured_solver, progress=progress, report=False,
    )


def _solve(problem, theta0, *, solver, max_steps, rtol, atol, adjoint, structured_solver, progress, report):
    """`solve`; `report=True`: a structured solver keeps the report's `Stats` at the
    solution (`fitting._solvers.make_solver`; not under `jax.vmap`)."""
    kw = {} if adjoint is None else {"adjoint": adjoint}
    if _is_least_squares(solver) and not structured_solver:
        s = make_solver(solver, rtol=rtol, atol=atol)
        return optx.least_squares(
            residual, s, theta0, args=problem, options={"jac": "fwd"}, max_steps=max_steps, throw=False, **kw
        )
    if _is_least_squares(solver):
        s = make_solver(solver, rtol=rtol, atol=atol, structured=True, progress=progress, report=report)
        return optx.minimise(
            _jacobian.loss,
            s,
            theta0,
            args=problem,
            options={"autodiff_mode": "fwd"},
            max_steps=max_steps,
            throw=False,
            **kw,
        )
    s = make_solver(solver, rtol=rtol, atol=atol)
    return optx.least_squares(residual, s, theta0, args=problem, max_steps=max_steps, throw=False, **kw)


_COMPILED = CompileCache()


def _timed(key, f, *args, quick: bool = False, run: bool = True):
    """Run `f(*args)` compiled: ``(output, compile seconds, run seconds)``; where not
    `run`, only compiled (output None).

    Compiled programs are kept per (`key`, structure and shapes of the arguments), so a
    second fit of the same kind of problem (other numbers, same sizes) compiles nothing
    (its compile time is then the look-up's, milliseconds). `quick`: compiled with
    `difftrace._xla.quick_options` (the report's statistics: as fast with them);
    otherwise with `_compile.solve_options` (`CompileCache.compiled`).
    """
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    s_leaves, s_treedef = jax.tree.flatten(static)
    cache_key = (key, treedef, tuple((x.shape, x.dtype) for x in leaves), s_treedef, tuple(s_leaves))
    t0 = time.perf_counter()

    def lower():
        _progress.phase(f"compiling ({key[0]})")
        return eqx.filter_jit(f).lower(*args)

    compiled = _COMPILED.compiled(cache_key, lower, quick=quick)
    t1 = time.perf_counter()
    if not run:
        return None, t1 - t0, 0.0
    out = jax.block_until_ready(compiled(*args))
    return out, t1 - t0, time.perf_counter() - t1


def _interior(layout: Layout, p):
    """Start values nudged off the bounds (corners of the reflection and of |u|, which
    the solvers that step through them, BFGS, Adam and optimistix's own least squares,
    see as kinks): ci, cs into (0, 1), es inside `ES_RANGE`, a zero
    light intensity or ambient channel to 1e-6 of the largest free one."""
    kinds = np.array(layout.kinds())
    is_unit = (kinds == "ci") | (kinds == "cs")
    is_light = (kinds == "intensity") | (kinds == "ambient")
    lo, hi = ES_RANGE
    top = jnp.max(jnp.where(is_light, p, 0), initial=0.0)
    light = jnp.where(p > 0, p, 1e-6 * jnp.where(top > 0, top, 1.0))
    es = jnp.clip(p, lo * (1 + 1e-6), hi * (1 - 1e-6))
    return jnp.where(is_unit, jnp.clip(p, 1e-6, 1 - 1e-6), jnp.where(is_light, light, es))


def fit(
    scene: dt.Scene,
    target,
    *,
    free=("ci", "cs", "es"),
    solver: str = "lm",
    start: str = "varpro",
    samples: int = 1,
    adaptive: bool = False,
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    noise: float | None = None,
    truth=None,
    progress: bool | str = False,
    structured: bool = True,
    restart: bool = True,
) -> FitResult:
    """Recover the free material coefficients of `scene` from `target`.

    - `free`: kinds free for every object (``("ci", "cs", "es")``), or
      ``{object index: kinds}``; the rest stay at the scene's values. "intensity" (every
      light's RGB intensity; in a dict, ``"intensity": True`` or a list of light
      indices) and "ambient" free the lighting too: their columns touch every object's
      pixels, so J is then dense (forward mode over every parameter), and a brightness
      scale left free (see `FitResult.warnings`) is reported, not fitted.
    - `solver`: one of ``fitting.SOLVERS``: "lm" (default), "gn", "dogleg" (optimistix
      least squares), "bfgs", "adam" (minimisers of the sum of squares), or "varpro"
      (exact bounded linear solve of ci, cs inside LM on log es).
    - `start`: "varpro" (no guess needed: best exact (ci, cs) over an es grid),
      "project" (the scene's es, with ci and cs solved exactly for it: a guess of es
      is all it uses) or "scene" (the scene's materials as they are).
    - `samples`, `adaptive`: antialiasing of the model (match how the target was made).
    - `noise`: the noise standard deviation for the standard errors (default: estimated
      from the residual).
    - `truth`: a scene with the true materials, to report errors against.
    - `progress`: True: show what the fit is doing (tracing, compiling, solving) on
      one updating line of stderr (on a terminal; elsewhere, lines once it has run a
      second); "steps": also each solver step's loss, from inside the compiled solve
      (a program with a host callback, which JAX's persistent compilation cache does
      not keep); False (default): nothing.
    - `structured=False`: optimistix's stock least-squares solvers instead of the
      structured Jacobian (for comparison; see `solve`).
    - `restart`: where a fit from the scene's or a projected start ends in a misfit
      (`FitResult.goodness`), fit again from the "varpro" start and keep the lower cost;
      where the exponents' profile finds an es that fits better than the solution
      (`FitResult.better`), fit again from there (the result's warnings say so).

    The result's `goodness` says whether the fitted model explains the target down to
    its noise; a misfit adds a warning naming where the residual lies.
    """
    check_options(
        solver=solver, solvers=SOLVERS, start=start, starts=STARTS, noise=noise, max_steps=max_steps,
        rtol=rtol, atol=atol,
    )
    check_truth(truth, scene)
    if progress not in (False, True, "steps"):
        raise ValueError(f"progress must be False, True or 'steps', got {progress!r}")
    display = _progress.Display() if progress else None
    with _progress.showing(display):
        _progress.phase("tracing the scene")
        return _fit(scene, target, free, solver, start, samples, adaptive, max_steps, rtol, atol, noise,
                    truth, progress, structured, restart)


def _fit(scene, target, free, solver, start, samples, adaptive, max_steps, rtol, atol, noise, truth,
         progress, structured, restart) -> FitResult:
    """`fit`'s body, inside its progress display."""
    problem = make_problem(scene, target, free=free, samples=samples, adaptive=adaptive)
    layout = problem.layout
    if solver == "varpro" and layout.has_lighting:
        raise ValueError(
            "solver 'varpro' fits materials only; free light intensities or ambient need lm, gn or dogleg"
        )
    features = _features_of(problem, scene, free)
    options = dict(
        solver=solver, max_steps=max_steps, rtol=rtol, atol=atol, noise=noise, truth=truth,
        progress=progress, structured=structured,
    )
    result = _fit_problem(problem, scene, features, start=start, **options)
    result = _restarted(result, problem, scene, features, start, restart, options)
    result = _from_better(result, problem, features, restart, options)
    return _unless_encoded(result, problem.target, scene, free, samples, adaptive, options)


def _features_of(problem: Problem, scene, free):
    """``features()``: `problem`'s variable-projection features, computed on the first
    call only (a start and a restart share them)."""
    found = {}

    def features():
        if "feat" not in found:
            one = problem if problem.compact is not None else make_problem(scene, problem.target, free=free)
            found["feat"] = _varpro.features(scene, one.compact, one.scale)
        return found["feat"]

    return features


def _restarted(result, problem, scene, features, start, restart, options) -> FitResult:
    """`result`, or where it is a misfit from a start of the user's, the better of it
    and a fit from the "varpro" start (see `fit`'s `restart`)."""
    # A misfit from a start of the user's may be a local minimum (not where the noise given is too small).
    stuck = result.goodness.unexplained() and start != "varpro"
    if stuck and restart:
        # A start of the user's that ends in a misfit may be a local minimum: try the
        # start that needs no guess (same problem, same trace), and keep the better.
        again = _fit_problem(problem, scene, features, start="varpro", **options)
        return _the_lower(
            result, again,
            f"start={start!r} ended in a misfit (cost {result.cost:.3g}); restarted from "
            f"start='varpro', which reached cost {again.cost:.3g}",
            f"a restart from start='varpro' reached no lower cost ({again.cost:.3g} against {result.cost:.3g})",
        )
    if stuck:
        result.warnings.append(
            f"start={start!r} ended in a misfit: it may be a local minimum; start='varpro' needs no guess "
            "(restart=True tries it)"
        )
    return result


def _from_better(result, problem, features, restart, options) -> FitResult:
    """`result`, or where its exponents' profile found values that fit better than the
    solve's (`FitResult.better`) and `restart`, the fit from the solution with those
    objects' (es, cs) set to them, where it reaches a lower cost."""
    if not (restart and result.better):
        return result
    scene = result.scene
    for o, (es, cs) in result.better.items():
        m = scene.objects[o].material
        scene = eqx.tree_at(
            lambda s, o=o: (s.objects[o].material.cs, s.objects[o].material.es),
            scene, (jnp.asarray(cs, m.cs.dtype), jnp.asarray(es, m.es.dtype)),
        )
    again = _fit_problem(problem, scene, features, start="project", **options)
    where = ", ".join(f"objects[{o}].es = {es:.3g}" for o, (es, _) in result.better.items())
    return _the_lower(
        result, again,
        f"the solve ended in a local minimum (cost {result.cost:.3g}); the exponents' profile found "
        f"{where} fitting better, and the fit from there reached cost {again.cost:.3g}",
        f"a fit from {where} (the profile's better values) reached no lower cost "
        f"({again.cost:.3g} against {result.cost:.3g})",
    )


def _the_lower(result: FitResult, again: FitResult, lower: str, not_lower: str) -> FitResult:
    """A second fit `again` of `result`'s problem, with `lower` as its first warning and
    both fits' times, where its cost is lower; else `result` with `not_lower` added."""
    if again.cost < result.cost:
        again.warnings.insert(0, lower)
        again.compile_s += result.compile_s
        again.run_s += result.run_s
        return again
    result.warnings.append(not_lower)
    return result


def _unless_encoded(result, target, scene, free, samples, adaptive, options) -> FitResult:
    """`result` (a fit of `scene` to `target`), with `fitting._goodness.encoded_warning`
    first where it applies: the same fit to the decoded target, the noise estimated,
    without profiles. The result itself is the target's as given; its `compile_s` and
    `run_s` include the refits'. `options`: `_fit_problem`'s."""

    def refit(decoded):
        again = make_problem(scene, decoded[0], free=free, samples=samples, adaptive=adaptive)
        other = _fit_problem(
            again, scene, _features_of(again, scene, free), start="varpro", profiles=False,
            **dict(options, noise=None, truth=None),
        )
        result.compile_s += other.compile_s
        result.run_s += other.run_s
        return other.goodness

    warning = encoded_warning(result.goodness, [target], refit)
    if warning is not None:
        result.warnings.insert(0, warning)
    return result


def _fit_problem(
    problem: Problem, scene, features, *, start, solver, max_steps, rtol, atol, noise, truth, progress, structured,
    profiles: bool = True,
) -> FitResult:
    """One fit of a made problem from one start: the start, the solve, the report
    (without the exponents' profiles where not `profiles`)."""
    layout = problem.layout
    feat = None if start == "scene" else features()
    (p0, es), t_compile0, t_start = _timed(("start", layout, start), _start(layout, start), feat, scene)
    tol = tolerances(rtol, atol)
    if solver == "varpro":
        config = ("varpro", layout, max_steps)
        (p, code, steps, st), t_compile, t_run = _timed(
            config, _run_varpro(layout, max_steps), features(), scene, es, tol
        )
    else:
        steps_shown = progress == "steps"
        config = (solver, max_steps, steps_shown, structured)
        _progress.phase(f"solving ({solver})")
        (p, code, steps, (st, reported)), t_compile, t_run = _timed(
            config, _run(solver, max_steps, steps_shown, structured), p0, problem, tol
        )
        st = st if bool(reported) else None
    _progress.phase("reporting")
    if st is None:  # (where the solver kept none: `_run`)
        st, _, _ = _timed(("stats",), _report.stats, problem, p, quick=True)

    def result(p, st, steps):
        fitted = layout.apply(jnp.asarray(p), scene)
        good = goodness_of(problem.gbuffer, problem.target, fitted, noise, layout.size)
        return _report.build_result(
            st, problem, p, p0, code, int(steps), solver, t_compile0 + t_compile, t_start + t_run, noise,
            truth, fitted=fitted, goodness=good,
        )

    out = polish(problem, p, st, result(p, st, steps), lambda p, st, n: result(p, st, int(steps) + n))
    return profiled(out, problem, features) if profiles else out


def _values_per_object(feat, n_objects: int) -> np.ndarray:
    """Each object's number of weighted values in the features `feat` (stacked views'
    added up; numpy, no program)."""
    owner = np.asarray(feat.compact.chunk_object)  # (chunks,), stacked (views, chunks)
    w = np.asarray(feat.w) > 0  # (3, m), stacked (views, 3, m); m = chunks x chunk
    per_chunk = w.reshape(w.shape[:-1] + (owner.shape[-1], -1)).sum(axis=(-1, -3))
    return np.bincount(owner.reshape(-1), per_chunk.reshape(-1), minlength=n_objects)[:n_objects]


def profiled(out: FitResult, problem: Problem, features, scale=None) -> FitResult:
    """`out` with the profile check of its exponents (`fitting._profile`), where it
    applies; `features()` gives the problem's variable-projection features, `scale` the
    unit of its costs (default: the problem's; stacked views: the first view's)."""
    sigma = out.sigma / float(problem.scale if scale is None else scale)
    which = _profile.checked(problem, out, sigma)
    zero = _profile.on_zero(problem, out, sigma)
    es_bound = _profile.es_on_bound(problem, out, sigma)
    if not (which.any() or zero.any() or es_bound.any()):
        return out
    feat = features()
    layout = problem.layout

    def runner(name, program):
        return lambda *grids: _timed((name, layout), program(layout), feat, out.scene, *grids, quick=True)[0]

    if which.any():
        counts = _values_per_object(feat, len(out.scene.objects))
        out = _profile.check(
            out, which, runner("profile", _profile.profile_program), sigma, np.dtype(feat.t.dtype), counts
        )
    if which.any() or es_bound.any():
        out = _highlights_tested(out, _detect.applies(out, which, es_bound), feat, layout, sigma)
    if zero.any():
        out = _profile.upper_limits(out, zero, runner("cs limits", _profile.cs_program), sigma)
    return out


def highlight_sums(feat, layout: Layout, scene: dt.Scene, block: int | None = None):
    """``(sums, compile)``: ``sums(objects)``, `fitting._detect.sums` of those objects of
    the variable-projection features `feat` (`_detect.rows_program` on `block` chunks a
    call, default `_detect.BLOCK` or all), and ``compile()``, which compiles that program
    without running it."""
    chunks = feat.compact.chunk_object.shape[-1]
    block = min(_detect.BLOCK if block is None else block, chunks)
    program = _detect.rows_program(layout, block)

    def rows(start, run=True):
        return _timed(("highlight test", layout, block), program, feat, scene, start, quick=True, run=run)[0]

    def sums(objects):
        return _detect.sums(rows, chunks, feat.compact.chunk, block, objects)

    return sums, lambda: rows(np.array(0, np.int32), run=False)


def _highlights_tested(out: FitResult, which, feat, layout: Layout, sigma: float) -> FitResult:
    """`out` with the highlight test (`fitting._detect`) of the objects of `which`; where
    there are none, its program is compiled all the same (not run), so that a similar
    fit that needs it compiles nothing."""
    sums, compile_only = highlight_sums(feat, layout, out.scene)
    if not which.any():
        compile_only()
        return out
    free, ci = _detect.ci_of(layout, out.scene)
    images = "the images" if feat.t.ndim == 3 else "the image"  # (stacked views: `_detect.rows_program`)
    return _detect.check(out, which, sums, sigma, free, ci, np.dtype(feat.t.dtype), images)


def polish(problem: Problem, p, st, out: FitResult, rebuild) -> FitResult:
    """`out` (the result at physical `p`, with its `Stats` `st`), or, where it stopped
    short of its minimum (`FitResult.remaining` above `SHORT`), the result after up to
    `_POLISH` Gauss-Newton steps in the parameters with a standard error, each kept
    only if it lowers the cost: where the solver stopped short (its steps mixing in a
    parameter the image barely sees, or one on its bound), that step in the others
    still gets there. ``rebuild(p, st, n)``
    makes the result after `n` such steps."""
    n = 0
    while out.remaining > SHORT and n < _POLISH:
        step = _report.gauss_newton_step(st, p, problem.layout.kinds(), np.isfinite(out.stderr))
        trial = jnp.asarray(np.asarray(p, np.float64) + step, jnp.asarray(p).dtype)
        st_trial, _, _ = _timed(("stats",), _report.stats, problem, trial, quick=True)
        if not float(st_trial.ssq) < float(st.ssq):
            break
        p, st, n = trial, st_trial, n + 1
        out = rebuild(p, st, n)
    return out


def goodness_of(gbuffer: dt.GBuffer, target: Target, fitted: dt.Scene, noise, n_free: int) -> Goodness:
    """`Goodness` of `fitted` against `target`: its image shaded from `gbuffer` (the
    fit's own geometry pass: every pixel, background included)."""
    return assess(
        target,
        dt.shade(gbuffer, fitted),
        gbuffer,
        noise=noise,
        n_free=n_free,
        n_objects=len(fitted.objects),
        dtype=np.dtype(target.image.dtype),
    )


class _start(eqx.Module):
    """`_varpro.start_vector` as a program: ``(p0, es)``."""

    layout: Layout = eqx.field(static=True)
    start: str = eqx.field(static=True)

    def __call__(self, feat, scene):
        return _varpro.start_vector(feat, self.layout, scene, self.start)


def tolerances(rtol: float, atol: float):
    """`rtol` and `atol` as arguments of a compiled solve (weakly typed 0-d arrays: the
    arithmetic of Python numbers), so that other tolerances run the same program."""
    return jnp.asarray(float(rtol)), jnp.asarray(float(atol))


class _run(eqx.Module):
    solver: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    progress: bool = eqx.field(static=True)
    structured: bool = eqx.field(static=True)

    def __call__(self, p0, problem, tol):
        theta0 = problem.layout.from_physical(_interior(problem.layout, p0))
        sol = _solve(
            problem,
            theta0,
            solver=self.solver,
            max_steps=self.max_steps,
            rtol=tol[0],
            atol=tol[1],
            adjoint=None,
            progress=self.progress,
            structured_solver=self.structured,
            report=True,
        )
        # The structured solvers keep the report's arrays at the solution where it ended
        # on their own criterion (`fitting._solvers.StructuredGaussNewton`).
        kept = self.structured and _is_least_squares(self.solver)
        st, reported = (sol.state.report, sol.state.reported) if kept else (None, jnp.array(False))
        return problem.layout.to_physical(sol.value), sol.result, sol.stats["num_steps"], (st, reported)


class _run_varpro(eqx.Module):
    layout: Layout = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    def __call__(self, feat, scene, es0, tol):
        res_v, solve_x, idx = _varpro.projected(feat, self.layout, scene)
        lm = make_solver("varpro", rtol=tol[0], atol=tol[1])
        sol = optx.least_squares(
            res_v, lm, jnp.log(es0[idx]), options={"jac": "fwd"}, max_steps=self.max_steps, throw=False
        )
        xv, esv, _ = solve_x(sol.value)
        return _varpro.to_vector(self.layout, xv, esv, scene), sol.result, sol.stats["num_steps"], None
