"""What a fit's solution says: standard errors, correlations, identifiability warnings.

`stats` is the array part (residual, physical J^T J, which columns and rows of J are
informative): pure, jit- and vmap-able, computed by the same coloured forward pass as
the solver's steps. `build_result` turns it into a `FitResult` on the host (a few
n x n numpy operations and the warnings, in words).
"""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._jacobian import assemble, physical, structured
from ._params import ES_RANGE, bound_sides, bound_tol
from ._residual import Problem, residual_physical, row_weights
from ._result import SHORT, FitResult

# A standard error above this fraction of its value is flagged: the linearisation behind
# it does not hold (three_spheres' plane cs, s.e. 70% of 0.15 at 128x128: over 400 noise
# draws the spread was 1.8x the Cramer-Rao bound, 20 draws beyond 5 bounds; at 256x256,
# s.e. 35%, 1.13x and 2 draws).
_WEAK = 0.3


class Stats(eqx.Module):
    """The arrays a report needs, at physical parameters p (batchable)."""

    ssq: jnp.ndarray  # sum of squared weighted residuals, in units of the problem's scale
    used: jnp.ndarray  # how many residual rows have weight > 0
    H: jnp.ndarray  # (n, n) J^T J with respect to the physical parameters
    g: jnp.ndarray  # (n,) J^T r with respect to the physical parameters
    nonzero: jnp.ndarray  # (n,) rows where each column of J is nonzero
    rows: jnp.ndarray  # (objects,) rows where any of the object's columns is nonzero
    visible: jnp.ndarray  # (objects,) the object covers a used pixel
    M: jnp.ndarray  # (n, n) J^T diag(r^2) J, the sandwich covariance's middle (`robust_covariance`)


def stats(problem: Problem, p) -> Stats:
    """The `Stats` at physical `p`."""
    return stats_from(physical(p, problem), problem)


def empty_stats(problem: Problem, p) -> Stats:
    """`Stats` of zeros, shaped as `stats` gives them at `p` (its float arrays in the
    residual's dtype)."""
    n, o = problem.layout.size, problem.layout.n_objects
    dtype = jax.eval_shape(lambda q: residual_physical(q, problem), p).dtype
    i = jnp.zeros((), jnp.int32)
    return Stats(
        jnp.zeros((), dtype), i, jnp.zeros((n, n), dtype), jnp.zeros((n,), dtype), jnp.zeros((n,), jnp.int32),
        jnp.zeros((o,), jnp.int32), jnp.zeros((o,), bool), jnp.zeros((n, n), dtype),
    )


def _meat(physical_pass, problem: Problem):
    """``J^T diag(r^2) J`` from `fitting._jacobian.physical`'s outputs (`Stats.M`)."""
    r, _, _, J = physical_pass
    if structured(problem):
        Jr = J * r.reshape(3, -1)
        return assemble(problem, problem.compact.object_sums(Jr[:, None] * Jr[None]), matrix=True)
    Jr = J * r[:, None]
    return Jr.T @ Jr


def stats_from(physical_pass, problem: Problem) -> Stats:
    """The `Stats` from `fitting._jacobian.physical`'s outputs ``(r, J^T r, J^T J, J)``
    (the solver keeps them from its last step: `fitting._solvers.StructuredGaussNewton`)."""
    r, g, H, J = physical_pass
    pattern = J != 0
    n_obj = problem.layout.n_objects
    used = row_weights(problem) > 0
    c = problem.compact
    if structured(problem):
        # The counts in one reduction: per colour, any colour, and the used samples (a
        # (3, m) layer with the count in its first channel).
        seen = jnp.any(c.weight > 0, axis=0)
        layers = jnp.concatenate(
            [
                pattern,
                jnp.any(pattern, axis=0)[None],
                jnp.stack([seen, jnp.zeros_like(seen), jnp.zeros_like(seen)])[None],
            ]
        )
        counts = c.object_sums(layers.astype(jnp.int32))  # (colours + 2, 3, objects)
        nonzero = assemble(problem, counts[:-2], matrix=False)
        rows = jnp.sum(counts[-2], axis=0)
        visible = counts[-1, 0] > 0
    else:
        nonzero = jnp.sum(pattern, axis=0, dtype=jnp.int32)
        owner = jnp.asarray(problem.layout.objects()[:, None] == np.arange(n_obj))  # (n, objects)
        rows = jnp.sum((pattern.astype(jnp.int32) @ owner.astype(jnp.int32)) > 0, axis=0, dtype=jnp.int32)
        if c is None:
            visible = jnp.zeros((n_obj + 1,), bool).at[problem.gbuffer.object_id].set(True)[:n_obj]
        else:
            visible = c.object_sums(jnp.any(c.weight > 0, axis=0).astype(jnp.int32)) > 0
    i32 = jnp.int32
    M = _meat(physical_pass, problem)
    return Stats(jnp.sum(r * r), jnp.sum(used, dtype=i32), H, g, nonzero.astype(i32), rows.astype(i32), visible, M)


def _scaled_eigh(H, idx):
    """Eigen-decomposition of J^T J over parameters `idx`, its columns scaled to a unit
    diagonal (``D^-1 H D^-1``, D = sqrt(diag H)): ``(eigenvalues, eigenvectors, D)``.
    Scaling first makes a relative threshold on the eigenvalues mean "this direction is
    determined to a relative precision", whatever the parameters' units."""
    Hk = H[np.ix_(idx, idx)]
    d = np.sqrt(np.diag(Hk))
    lam, vec = np.linalg.eigh(Hk / np.outer(d, d))
    return lam, vec, d


def _tolerance(dtype) -> float:
    """Eigenvalues of the scaled J^T J below this fraction of the largest are numerically
    zero: the image does not determine that direction (in `dtype`'s precision)."""
    return float(np.sqrt(np.finfo(dtype).eps))


def _feasible(v, lower, upper) -> bool:
    """Whether moving along `v` or along `-v` keeps parameters at a lower bound from
    going down and those at an upper bound from going up (a one-sided direction the
    bounds allow is still one the image does not determine)."""
    small = 1e-3 * np.max(np.abs(v))
    for sign in (1.0, -1.0):
        w = sign * v
        if np.all(w[lower] >= -small) and np.all(w[upper] <= small):
            return True
    return False


def _ambiguities(H, cand, lower, upper, dtype):
    """Groups of parameters (indices) along which J^T J is singular and which the bounds
    do not pin: each eigenvector of the column-scaled J^T J over the candidate
    parameters `cand` (bounded ones included) with an eigenvalue below `_tolerance` of
    the largest, as the parameters it involves (|component| > 1e-3 of the largest)."""
    idx = np.flatnonzero(cand)
    if len(idx) < 2:
        return []
    lam, vec, _ = _scaled_eigh(H, idx)
    groups = []
    for j in np.flatnonzero(lam < _tolerance(dtype) * lam[-1]):
        v = vec[:, j] / np.max(np.abs(vec[:, j]))
        if _feasible(v, lower[idx], upper[idx]):
            groups.append(idx[np.abs(v) > 1e-3])
    return groups


def _covariance(H, keep, sigma, dtype):
    """``sigma^2 (J^T J)^-1`` over the `keep` parameters, inverted in the column-scaled
    form; the kept parameters in a direction still below `_tolerance` (NaN variance
    for them, not the 0 a pseudo-inverse would give); and the pseudo-inverse itself
    (unmasked, in the parameters' units: `robust_covariance` takes it)."""
    idx = np.flatnonzero(keep)
    lam, vec, d = _scaled_eigh(H, idx)
    ok = lam >= _tolerance(dtype) * lam[-1]
    weak = np.zeros(len(idx), bool)
    for j in np.flatnonzero(~ok):
        v = np.abs(vec[:, j]) / np.max(np.abs(vec[:, j]))
        weak |= v > 1e-3
    inv = (vec[:, ok] / lam[ok]) @ vec[:, ok].T
    cov = sigma**2 * inv / np.outer(d, d)
    cov[weak, :] = np.nan
    cov[:, weak] = np.nan
    return cov, idx[weak], inv / np.outer(d, d)


def robust_covariance(inv, M, keep):
    """White's heteroscedasticity-consistent ("sandwich") covariance over the `keep`
    parameters, ``(J^T J)^-1 (J^T diag(r^2) J) (J^T J)^-1``, from `_covariance`'s
    pseudo-inverse `inv` over them. It needs no noise level and holds where the noise
    varies from pixel to pixel (photon noise, a Monte Carlo render), where
    ``sigma^2 (J^T J)^-1`` assumes one level; it is itself noisy for a parameter that
    few pixels inform (a small highlight's es)."""
    idx = np.flatnonzero(keep)
    return inv @ np.asarray(M, np.float64)[np.ix_(idx, idx)] @ inv


#: A robust standard error this many times the one-noise-level one (or this many times
#: smaller), where the residual's level grows with brightness, is named in a warning.
_UNEVEN = 1.2

#: Per float dtype a target's values were rounded to (`Goodness.rounded_to`): how near
#: each value is to its own size, the share of values of noise-free targets of random
#: scenes rounded so within 2 standard errors of the truth and within 2 robust ones
#: (`benchmarks/goodness_probe.py`), and the dtype that avoids the rounding.
_FLOAT_ROUNDING = {"float16": ("2^-11", 79, 90, "float32"), "float32": ("2^-24", 79, 89, "float64")}

def _uneven_noise(cov, inv, M, keep, names, ssq, dof, goodness):
    """``(robust standard errors of the kept parameters, a warning or None)``: the
    warning where the goodness of fit found the squared residual growing with the
    model's brightness (`Goodness.uneven`) and the sandwich standard errors differ by
    more than `_UNEVEN` from those of one noise level (the residual's own, so that a
    noise given wrongly, which has its own warning, is not counted twice); `cov`, `inv`:
    `_covariance`'s covariance and pseudo-inverse over the kept parameters, `M`:
    `Stats.M`. A parameter along a numerically singular direction (NaN in `cov`) gets
    NaN here too: the pseudo-inverse leaves that direction out, and a finite robust
    error there would claim a precision the image does not give."""
    robust = np.sqrt(np.maximum(np.diag(robust_covariance(inv, M, keep)), 0))
    robust[np.isnan(np.diag(cov))] = np.nan
    if goodness is None or not goodness.uneven() or dof <= 0:
        return robust, None
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = robust / np.sqrt(ssq / dof * np.diag(inv))
    ki = np.flatnonzero(keep)
    narrow = [(names[ki[j]], ratio[j]) for j in np.argsort(-ratio) if ratio[j] > _UNEVEN]
    wide = [(names[ki[j]], ratio[j]) for j in np.argsort(ratio) if ratio[j] < 1 / _UNEVEN]
    if not narrow and not wide:
        return robust, None

    def listed(items):
        shown = ", ".join(f"{n} ({r:.2g}x)" for n, r in items[:4])
        return shown + (f" and {len(items) - 4} more" if len(items) > 4 else "")

    parts = []
    if narrow:
        parts.append(f"too narrow for {listed(narrow)}")
    if wide:
        parts.append(f"too wide for {listed(wide)}")
    return robust, (
        f"{goodness.uneven_finding()}, and the standard errors, which "
        f"assume it is, are {' and '.join(parts)} (the robust, heteroscedasticity-consistent standard error "
        "over this one; `robust_stderr` holds them all)"
    )


#: Standard errors that allowing for the parameters on their bounds widens by more than
#: this factor are named in a warning.
_WIDER = 1.1


def _allowing_for_bounds(H, keep, unident, at_bound, names, sigma, dtype, held):
    """The covariance of the `keep` parameters with those on their bounds free as well
    (``sigma^2 (J^T J)^-1`` over both, the kept block), and a warning naming the
    standard errors that this widens, or None.

    Held at its bound, a parameter passes none of its uncertainty to the others; but a
    bound reached by a fit is not known to be the truth (a faint highlight: cs at 1 with
    a sharper es can fit as well as a smaller true cs with a broader one), and a correlated
    parameter's error bar held that way can exclude its true value by several standard
    errors. Marginal over the bounded ones, the error bars cover it. Where the bounded
    parameters make J^T J numerically singular, the held covariance `held` stays."""
    bounded = [i for i in (names.index(nme) for nme in at_bound) if i not in unident]
    if not bounded:
        return held, None
    wide = keep.copy()
    wide[bounded] = True
    cov_w, undetermined, _ = _covariance(H, wide, sigma, dtype)
    if len(undetermined):
        return held, None
    inner = np.flatnonzero(keep[np.flatnonzero(wide)])  # the kept parameters' rows in cov_w
    cov = cov_w[np.ix_(inner, inner)]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.diag(cov) / np.diag(held))
    grown = [names[i] for i, r in zip(np.flatnonzero(keep), ratio) if np.isfinite(r) and r > _WIDER]
    if not grown:
        return cov, None
    free = [names[i] for i in bounded]
    return cov, (
        f"the standard errors of {', '.join(grown)} allow for {', '.join(free)}, which ended on "
        f"{_bounds_word(free)} and may belong inside (the image "
        f"barely tells them apart): held there, they would be up to {float(np.nanmax(ratio)):.3g} "
        "times smaller"
    )


def _bounds_word(names) -> str:
    return "its bound" if len(names) == 1 else "their bounds"


def gauss_newton_step(st: Stats, p, kinds, free) -> np.ndarray:
    """The Gauss-Newton step ``-(J^T J)^+ J^T r`` at physical `p` over the `free`
    parameters (those with a standard error: off their bounds and determined), the
    others held, cut at the bounds (numpy). A fit that stops short (a parameter on its
    bound, or one the image barely sees, whose steps the solver's full step mixes in)
    can still take this step in the others."""
    vals = np.asarray(p, np.float64)
    H = np.asarray(st.H, np.float64)
    g = np.asarray(st.g, np.float64)
    free = np.flatnonzero(np.asarray(free, bool))
    step = np.zeros(len(vals))
    if not len(free):
        return step
    lam, vec, d = _scaled_eigh(H, free)
    ok = lam >= _tolerance(np.asarray(st.H).dtype) * lam[-1]
    step[free] = -((vec[:, ok] / lam[ok]) @ (vec[:, ok].T @ (g[free] / d))) / d
    k = np.asarray(kinds)
    lo = np.where(k == "es", ES_RANGE[0], 0.0)
    hi = np.where((k == "ci") | (k == "cs"), 1.0, np.where(k == "es", ES_RANGE[1], np.inf))
    return np.clip(vals + step, lo, hi) - vals


def _short_of_minimum(st: Stats, vals, kinds, stderr, dtype) -> np.ndarray:
    """Each parameter's `gauss_newton_step` (over those with a standard error) in units
    of its standard error; 0 where the step is within rounding of the value
    (``1e3 eps``) or the parameter has no error bar."""
    has = np.isfinite(stderr) & (stderr > 0)
    step = gauss_newton_step(st, vals, kinds, has)
    resolved = np.abs(step) > 1e3 * np.finfo(dtype).eps * np.maximum(np.abs(vals), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(has & resolved, np.abs(step) / np.where(has, stderr, 1), 0.0)


def _bound_sides(vals, kinds, dtype):
    """Which parameters sit on their lower and on their upper bound (numpy; `dtype`:
    the solve's)."""
    lower, upper = bound_sides(vals, kinds, dtype)
    return np.asarray(lower), np.asarray(upper)


def _percent(se, value) -> str:
    """``se`` as a percentage of ``|value|``, in words where that is not a number."""
    if value == 0:
        return "an unbounded share"
    return f"{100 * se / abs(value):.3g}%"


def code_value(code) -> int:
    """A result code's number, read on the host (comparing the items themselves runs an
    equality program on the device, compiled the first time)."""
    return int(np.asarray(getattr(code, "_value", code)))


def is_success(code) -> bool:
    """Whether an optimistix result code is "successful"."""
    return code_value(code) == code_value(optx.RESULTS.successful)


def result_name(code) -> str:
    """optimistix's name for a result code ("successful", "nonlinear_max_steps_reached",
    "nonfinite", ...: every code has one), never its whole multi-line message."""
    table = getattr(optx.RESULTS, "_name_to_item", {})
    for name, item in table.items():
        if code_value(code) == code_value(item):
            return name
    return (str(code).strip().splitlines() or ["unknown"])[0][:120]


def build_result(
    st: Stats,
    problem: Problem,
    p,
    p0,
    code,
    steps,
    solver,
    t_compile,
    t_run,
    noise,
    truth,
    fitted=None,
    goodness=None,
) -> FitResult:
    """The `FitResult` of one fit from its `Stats` (numpy; no device work but `apply`).

    `truth`: a scene, or already its parameter vector; `fitted`: the fitted scene where
    the caller has it (a batch builds them all in one program)."""
    layout = problem.layout
    scene = layout.apply(jnp.asarray(p), problem.scene) if fitted is None else fitted
    names, kinds, objs = layout.names(), layout.kinds(), layout.objects()
    ssq = float(st.ssq)
    H = np.asarray(st.H, np.float64)
    nonzero, rows, visible = np.asarray(st.nonzero), np.asarray(st.rows), np.asarray(st.visible)
    vals = np.asarray(p, np.float64)
    m = int(st.used)
    n = len(vals)
    warnings = []

    dtype = np.asarray(st.H).dtype
    lower, upper = _bound_sides(vals, kinds, dtype)
    at_bound = [names[i] for i in np.flatnonzero(lower | upper)]
    unident = set()
    for i in np.flatnonzero(objs < 0):
        if nonzero[i] == 0:
            unident.add(int(i))
            warnings.append(f"{names[i]} is not identifiable: no used pixel depends on it in this image")
    for o in sorted(set(objs[objs >= 0].tolist())):
        cols = np.flatnonzero(objs == o)
        if not visible[o]:
            warnings.append(
                f"objects[{o}] covers no used pixel of the target: its parameters are not identifiable"
            )
            unident.update(cols.tolist())
            continue
        if rows[o] < len(cols):
            warnings.append(
                f"objects[{o}] gives {rows[o]} informative values for {len(cols)} free parameters: "
                "its parameters are not identifiable (cover more pixels, or free fewer)"
            )
            unident.update(cols.tolist())
            continue
        cs_name = f"objects[{o}].cs"
        cs_val = vals[names.index(cs_name)] if cs_name in names else float(scene.objects[o].material.cs)
        for i in cols:
            if kinds[i] == "es" and cs_val <= bound_tol(dtype):
                unident.add(int(i))
                warnings.append(
                    f"objects[{o}].es is not identifiable from this image: cs = 0, so the exponent has no effect"
                )
            elif nonzero[i] == 0:
                unident.add(int(i))
                if kinds[i] == "es":
                    warnings.append(
                        f"objects[{o}].es is not identifiable from this image: no highlight is visible"
                    )
                elif kinds[i] == "cs":
                    warnings.append(
                        f"{names[i]} is not identifiable: no pixel of objects[{o}] shows a highlight"
                    )
                else:
                    warnings.append(
                        f"{names[i]} is not identifiable: objects[{o}] has no lit pixel in this channel"
                    )
    for nme in at_bound:
        warnings.append(f"{nme} ended on its bound ({vals[names.index(nme)]:.3g})")

    diag = np.diag(H)
    for i in range(n):
        if i not in unident and not (np.isfinite(diag[i]) and diag[i] > 0):
            unident.add(i)
            warnings.append(f"{names[i]} is not identifiable: the image does not depend on it numerically")
    cand = np.array([i not in unident for i in range(n)], bool)
    for group in _ambiguities(H, cand, lower, upper, dtype):
        involved = list(dict.fromkeys(re.sub(r"\[\d\]$", "", names[i]) for i in group))
        lighting = any(kinds[i] in ("intensity", "ambient") for i in group)
        warnings.append(
            f"{', '.join(involved)} are not identifiable from this image one by one: a combination of "
            "them leaves the image unchanged"
            + (
                " (the brightness scale: multiplying the free light intensities and ambient by s and "
                "ci, cs by 1/s gives the same image; fix the scale by keeping one of them fixed, "
                "e.g. one light's intensity or the ambient light)"
                if lighting
                else ""
            )
            + "; their values are one of many fits and get no standard error"
        )
        unident.update(int(i) for i in group)
    keep = np.array([i not in unident and names[i] not in at_bound for i in range(n)], bool)
    dof = m - int(keep.sum())
    scale = float(problem.scale)
    sigma = (
        float(noise) / scale
        if noise is not None
        else (float(np.sqrt(ssq / dof)) if dof > 0 else float("nan"))
    )
    stderr = np.full(n, np.nan)
    robust_stderr = np.full(n, np.nan)
    corr = np.full((n, n), np.nan)
    remaining = float("nan")
    if keep.any() and np.isfinite(sigma):
        cov, undetermined, inv = _covariance(H, keep, sigma, dtype)
        for i in undetermined:
            warnings.append(
                f"{names[i]} is not determined by this image to the precision of the arithmetic "
                "(J^T J is numerically singular along it): it gets no standard error"
            )
        se = np.sqrt(np.maximum(np.diag(cov), 0))
        stderr[keep] = se
        short = _short_of_minimum(st, vals, kinds, stderr, dtype)
        remaining = float(np.max(short, initial=0.0))
        if remaining > SHORT:
            far = [names[i] for i in np.flatnonzero(short > SHORT)]
            why = (
                "float32 rounding limits the solve: fit in float64 "
                "(jax.config.update('jax_enable_x64', True) and scene.astype(jnp.float64))"
                if np.dtype(dtype) == np.float32
                else "tighten rtol and atol, or raise max_steps"
            )
            warnings.append(
                f"the solve stopped {remaining:.2g} standard errors short of the least-squares minimum "
                f"its derivatives point to ({', '.join(far)}): these values are not the fit their error "
                f"bars describe; {why}"
            )
        robust, uneven = _uneven_noise(cov, inv, st.M, keep, names, ssq, dof, goodness)
        robust_stderr[keep] = robust
        if uneven:
            warnings.append(uneven)
        ki = np.flatnonzero(keep)
        cov_k, widened = _allowing_for_bounds(H, keep, unident, at_bound, names, sigma, dtype, cov)
        if widened:
            warnings.append(widened)
        se = np.sqrt(np.maximum(np.diag(cov_k), 0))
        stderr[keep] = se
        with np.errstate(invalid="ignore", divide="ignore"):
            c = cov_k / np.outer(se, se)
        corr[np.ix_(ki, ki)] = c
        for i in ki:
            if np.isfinite(stderr[i]) and stderr[i] > _WEAK * abs(vals[i]):
                warnings.append(
                    f"{names[i]} is weakly determined (± {stderr[i]:.2g}, {_percent(stderr[i], vals[i])} "
                    "of its value): its error bar is a linear approximation, and the spread over noise "
                    "draws can be wider (more pixels, or less noise, narrow it)"
                )
        for o in sorted(set(objs.tolist())):
            a, b = f"objects[{o}].cs", f"objects[{o}].es"
            if a in names and b in names:
                ia, ib = names.index(a), names.index(b)
                r = corr[ia, ib]
                if keep[ia] and keep[ib] and np.isfinite(r) and abs(r) > 0.95:
                    warnings.append(
                        f"objects[{o}].cs and objects[{o}].es are strongly correlated (r = {r:.3f}): "
                        "the image barely tells them apart"
                    )
    success = is_success(code)
    result = "successful" if success else result_name(code)
    if not success:
        why = f"the solver did not converge: {result}"
        if np.isfinite(remaining) and remaining <= SHORT:
            held = f", with {', '.join(at_bound)} held on {_bounds_word(at_bound)}" if at_bound else ""
            size = f"{remaining:.2g} standard errors" if remaining > 0 else "within rounding"
            why += (
                f"; the Gauss-Newton step from the values{held} is {size}: they are the least-squares "
                "minimum to that precision, though the solver's own tolerance was not met"
            )
        warnings.append(why)
    if goodness is not None:
        warnings += goodness.warnings()
    if goodness is not None and goodness.rounding_is_most() and goodness.rounded_to in _FLOAT_ROUNDING:
        within, plain, robust, wider = _FLOAT_ROUNDING[goodness.rounded_to]
        warnings.append(
            f"the target's rounding to {goodness.rounded_to} ({goodness.rounding:.3g} rms; each value is within "
            f"{within} of its own size) is most of its noise: that error is the same for every fit of this "
            "image and grows with the brightness, so the standard errors can understate the error "
            f"(noise-free {goodness.rounded_to} targets of random scenes: {plain}% of the values within 2 "
            f"standard errors of the truth, {robust}% within 2 robust ones, `robust_stderr`); a {wider} image "
            "avoids it"
        )
    elif goodness is not None and goodness.rounding_is_most():
        warnings.append(
            f"the target's rounding to its codes ({goodness.rounding:.3g} rms, an 8-bit image's) is most of "
            "its noise: on smooth shading that error is not independent from pixel to pixel, so the "
            "standard errors can understate the error (a noise-free 8-bit target was fitted 1 to 4 "
            "standard errors off); a float image (.npy, .tif) or a 16-bit PNG avoids it"
        )
    if truth is None or isinstance(truth, np.ndarray):
        truth_vec = truth
    else:
        truth_vec = np.asarray(layout.read(truth), np.float64)
    return FitResult(
        scene=scene,
        names=names,
        values=vals,
        stderr=stderr,
        correlation=corr,
        sigma=sigma * scale,
        at_bound=at_bound,
        warnings=warnings,
        result=result,
        success=success,
        steps=int(steps),
        cost=0.5 * ssq * scale**2,
        rms=float(np.sqrt(ssq / m)) * scale if m else float("nan"),
        compile_s=t_compile,
        run_s=t_run,
        solver=solver,
        start=np.asarray(p0, np.float64),
        truth=truth_vec,
        goodness=goodness,
        remaining=remaining,
        robust_stderr=robust_stderr,
    )
