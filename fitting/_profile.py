"""The exponents' profile likelihood: where a standard error from ``J^T J`` is too narrow.

A standard error is the curvature of the sum of squares at the solution: it describes
the fit only as far as the sum of squares stays quadratic over the error bar. An
object's es enters the image through ``cs * max(0, R.E)**es``; where the image shows
only the tail of a highlight (a few pixels, or no pixel near its peak), a broad faint
highlight and a sharp bright one leave almost the same image, and the sum of squares
flattens out a few standard errors from the solution: the truth can lie tens of
standard errors away with no worse a fit.

With es held, brightness is linear in (ci, cs), so the profile of the sum of squares
over es, the best (ci, cs) at each es, is exact and cheap (`fitting._varpro.profile`).
It is evaluated first at the solution plus and minus 1.5 and 3 standard errors of es
(`check`); where it has not reached chi^2 + 1 and + 4 there (about 68% and 95% for one
parameter), on a grid: more multiples of the standard error and a log grid over the
usual range of es. Where the profile reaches those levels more than 1.5 times farther
from the solution than one and two standard errors, or never, a warning gives the
ranges it allows; a grid point that fits better than the solution says the fit ended
off that object's best exponent. Every checked object's ranges are in
`FitResult.intervals`.

A cs that ended on its bound 0 has no standard error; `upper_limits` gives the largest
cs within chi^2 + 1 and + 4 (at each cs the exact best ci, at the best es of the grid,
from `fitting._varpro.profile` with cs held).

It needs one sample per pixel (the fit's own compacted problem) and materials only
(with free lights, objects share parameters and the profile over one object's es
is not separable); elsewhere nothing is checked and `intervals` is empty.
"""

import equinox as eqx
import numpy as np

import difftrace as dt

from . import _varpro
from ._params import Layout
from ._result import FitResult

#: Stage one: the profile at these multiples of the standard error either side. An es
#: whose profile reaches chi^2 + 1 within 1.5 and chi^2 + 4 within 3 standard errors on
#: both sides is as well determined as its error bar says (up to `WIDER`).
FIRST = (1.5, 3.0)
#: Stage two, for the others: these multiples either side, and a global grid of es
#: from 0.1 to 1e4, 4 points a decade.
STEPS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
GLOBAL = np.geomspace(0.1, 1e4, 21)
#: Exponents a `profile_program` call evaluates: both stages' grids (1 + 2 x 2 rows, and
#: 1 + 2 x 7 + 21) are run in blocks of this many (the last row repeated), so one
#: compiled program serves both.
BLOCK = 6
#: A side of a profile interval this many times wider than the error bar is flagged.
WIDER = 1.5
#: chi^2 levels of the intervals (one parameter: about 68% and 95%), and their names.
LEVELS = (1.0, 4.0)
LABELS = ("68%", "95%")
#: A grid point that fits better than the solution by this much in chi^2 is reported.
BETTER = 1.0
#: The values of a cs that ended on 0 at which its upper limit is sought: 0, then 1e-4
#: to 1, 6 a decade (each at the es of `GLOBAL` and the fitted es that fits it best).
CS_VALUES = np.concatenate([[0.0], np.geomspace(1e-4, 1.0, 25)])


def _applies(problem, sigma: float) -> bool:
    """Whether the profile applies to a problem at all: one sample per pixel, materials
    only, and a noise `sigma` (in the units of the costs) above what rounding alone
    leaves in any profile (`resolved` at its smallest: one value of the target's size)."""
    if problem.compact is None or problem.layout.has_lighting or not np.isfinite(sigma):
        return False
    return resolved(0.0, 1.0, sigma, np.dtype(problem.compact.image.dtype))


def checked(problem, result: FitResult, sigma: float) -> np.ndarray:
    """The objects whose es the profile checks (where it `_applies`): free, with a
    standard error that the arithmetic resolves (a noise-free fit's is within rounding
    of its value)."""
    n = len(result.scene.objects)
    out = np.zeros(n, bool)
    if not _applies(problem, sigma):
        return out
    eps = np.finfo(np.dtype(problem.compact.image.dtype)).eps
    for o in range(n):
        name = f"objects[{o}].es"
        if name in result.names:
            i = result.names.index(name)
            se, v = result.stderr[i], result.values[i]
            out[o] = np.isfinite(se) and 0.5 * se > 1e3 * eps * abs(v)
    return out


def _grid(result: FitResult, which, steps, spread=()) -> np.ndarray:
    """Per-object exponents ``(g, o)``: the solution, then the solution plus and minus
    each of `steps` standard errors (where that passes half the value, the same number
    of error bars in log es), then each of `spread`; within ``[GLOBAL[0] / 10,
    GLOBAL[-1] * 10]``. Objects not in `which` keep their value in every row."""
    es = np.array([float(o.material.es) for o in result.scene.objects])
    se = np.zeros_like(es)
    for o in np.flatnonzero(which):
        name = f"objects[{o}].es"
        se[o] = result.stderr[result.names.index(name)] if name in result.names else 0.0
    rows = [es]
    for k in steps:
        down = np.where(k * se < 0.5 * es, es - k * se, es * np.exp(-k * se / np.where(es > 0, es, 1)))
        rows += [es + k * se, down]
    rows += [np.full_like(es, g) for g in spread]
    out = np.where(which, np.stack(rows), es)
    return np.where(which, np.clip(out, GLOBAL[0] / 10, GLOBAL[-1] * 10), out)


class profile_program(eqx.Module):
    """`fitting._varpro.profile` of the fitted scene as a program: ``(cs (g, o), cost (g,
    o), t.t (o,))``."""

    layout: Layout = eqx.field(static=True)

    def __call__(self, feat, scene: dt.Scene, es_grid):
        x, cost, tt = _varpro.profile(feat, self.layout, scene, es_grid)
        return x[..., 3], cost, tt[0]


def resolved(cost, tt, sigma, dtype, n: float = 1.0) -> bool:
    """Whether the arithmetic resolves a chi^2 difference of 1 in an object's profile
    over its `n` values: its costs are sums of rounded residuals, each rounded by at most
    eps of its model value, whose products with the residuals add up as the residuals'
    signs do, the noise's (about ``2 eps sqrt(cost t.t / n)``, taken twice over, where
    Cauchy-Schwarz's worst case, every rounding aligned with the residual, has no
    ``/ n``), at (ci, cs) solved from rounded normal equations
    (about ``(eps cond)^2 t.t``, taken as ``(100 eps)^2 t.t``). A noise-free target's
    sigma is its rounding: nothing to resolve."""
    eps = float(np.finfo(dtype).eps)
    floor = 4 * eps * np.sqrt(max(cost, 0.0) * tt / max(n, 1.0)) + (100 * eps) ** 2 * tt
    return bool(sigma**2 > 10 * floor)


def unresolved_warning(o: int, n: float, dtype) -> str:
    """The warning for an object whose profile the arithmetic does not resolve
    (`resolved`): its es keeps the curvature's error bar, unchecked."""
    name = f"objects[{o}].es"
    remedy = (
        "fit in float64 (jax.config.update('jax_enable_x64', True) and scene.astype(jnp.float64)) "
        "to have them"
        if np.dtype(dtype).itemsize < 8
        else "the noise given is that far below the image's brightness"
    )
    return (
        f"{name}'s error bar is the curvature's alone, unchecked: in {np.dtype(dtype).name} the sum of "
        f"squares of objects[{o}]'s {n:.0f} values does not resolve a change of chi^2 by 1, which its "
        f"profile and the test of whether the image shows its highlight need; {remedy}"
    )


def on_zero(problem, result: FitResult, sigma: float) -> np.ndarray:
    """The objects whose free cs ended on its bound 0 (where the profile `_applies`):
    their upper limits are sought (`upper_limits`)."""
    n = len(result.scene.objects)
    out = np.zeros(n, bool)
    if not _applies(problem, sigma):
        return out
    for o in range(n):
        name = f"objects[{o}].cs"
        out[o] = name in result.at_bound and result.value(name) <= 0.5
    return out


def es_on_bound(problem, result: FitResult, sigma: float) -> np.ndarray:
    """The objects whose free es ended on a bound of `ES_RANGE` while their free cs did
    not (where the profile `_applies`): no profile bounds their es, and cs's error bar
    holds es there; the highlight test says whether the image needs the highlight
    (`fitting._detect.check`)."""
    n = len(result.scene.objects)
    out = np.zeros(n, bool)
    if not _applies(problem, sigma):
        return out
    for o in range(n):
        es, cs = f"objects[{o}].es", f"objects[{o}].cs"
        out[o] = es in result.at_bound and cs in result.names and cs not in result.at_bound
    return out


class cs_program(eqx.Module):
    """`fitting._varpro.profile` of the fitted scene with cs held at each of
    `cs_values` as a program: ``(cost (g, o), excess (g, k, o))``."""

    layout: Layout = eqx.field(static=True)

    def __call__(self, feat, scene: dt.Scene, es_grid, cs_values):
        _, cost, _, excess = _varpro.profile(feat, self.layout, scene, es_grid, cs_values)
        return cost, excess


def upper_limits(result: FitResult, which, evaluate, sigma) -> FitResult:
    """`result` with, for each object of `which` (its cs ended on 0), the largest cs the
    image allows within chi^2 + 1 and + 4 of the best fit at any es (the profile over
    cs: at each cs the best es of the grid and the exact best ci), in
    ``result.intervals`` as ``(0, limit)`` (None: no cs up to 1 is ruled out) and in
    its bound warning. `evaluate(es_grid, cs_values)` runs `cs_program`."""
    es_grid = _grid(result, which, (), GLOBAL)
    cost, excess = (np.asarray(a, np.float64) for a in evaluate(es_grid, CS_VALUES))
    for o in np.flatnonzero(which):
        name = f"objects[{o}].cs"
        total = cost[:, None, o] + excess[:, :, o]  # (es, cs)
        best = total.min(axis=0)
        q = (best - min(best.min(), cost[0, o])) / sigma**2
        if not np.all(np.isfinite(q)):
            continue
        limits = [_crossing(CS_VALUES, q, CS_VALUES, 0, level, +1)[0] for level in LEVELS]
        result.intervals[name] = {label: (0.0, u) for label, u in zip(LABELS, limits, strict=True)}
        u = limits[1]
        es_name = f"objects[{o}].es"
        at = "at the es that fits it best" if es_name in result.names else f"es held at {es_grid[0, o]:.3g}"
        said = (
            f"; the image allows cs up to {u:.3g} (chi^2 + 4, about 95%, {at})"
            if u is not None
            else "; no cs up to 1 is ruled out (chi^2 + 4, about 95%): the image shows no highlight it needs"
        )
        result.warnings[:] = [w + said if w.startswith(f"{name} ended on its bound") else w for w in result.warnings]
    return result


def _crossing(es, q, c, start, level, step):
    """Walking from index `start` in direction `step` over points sorted by es, where
    the profile `q` first reaches `level` (linear in sqrt(q) between grid points: exact
    where the profile is quadratic; None where it never does), and the cs values on
    the way: ``(es, [cs, ...])``."""
    j, seen = start, [float(c[start])]
    while 0 <= j + step < len(es):
        k = j + step
        if q[k] >= level:
            a, b = np.sqrt(max(q[j], 0.0)), np.sqrt(q[k])
            t = float(np.clip((np.sqrt(level) - a) / (b - a), 0, 1)) if b > a else 1.0
            return float(es[j] + t * (es[k] - es[j])), seen + [float(c[j] + t * (c[k] - c[j]))]
        j = k
        seen.append(float(c[j]))
    return None, seen


def _fmt(x, end):
    return f"{x:.3g}" if x is not None else end


def _in_blocks(evaluate, es_grid: np.ndarray):
    """``evaluate(es_grid)`` (cs, cost: ``(g, o)``; t.t: ``(o,)``), as calls on blocks of
    `BLOCK` rows."""
    g = es_grid.shape[0]
    padded = np.concatenate([es_grid, np.repeat(es_grid[-1:], -g % BLOCK, axis=0)])
    parts = [evaluate(padded[i : i + BLOCK]) for i in range(0, len(padded), BLOCK)]
    cs, cost = (np.concatenate([np.asarray(p[k], np.float64) for p in parts])[:g] for k in (0, 1))
    return cs, cost, np.asarray(parts[0][2], np.float64)


def check(result: FitResult, which, evaluate, sigma, dtype, counts) -> FitResult:
    """`result` with its profile intervals and warnings (in place; also returned).

    `evaluate(es_grid)` runs `profile_program` on a grid; `sigma` is the noise in the units of
    its costs (the result's sigma over the target's scale); `dtype` the arithmetic's;
    `counts`: each object's number of weighted values (`resolved`). An object whose
    profile the arithmetic does not resolve gets a warning instead."""
    if not np.isfinite(sigma) or sigma <= 0 or not np.any(which):
        return result
    first = _grid(result, which, FIRST)
    cs, cost, tt = _in_blocks(evaluate, first)
    kept = np.array([w and resolved(cost[0, o], tt[o], sigma, dtype, counts[o]) for o, w in enumerate(which)])
    for o in np.flatnonzero(np.asarray(which, bool) & ~kept):
        result.warnings.append(unresolved_warning(int(o), counts[o], dtype))
    which = kept
    q = (cost - cost[0]) / sigma**2
    # Rows 1, 3 are +1.5 and +3 standard errors, rows 2, 4 the same below.
    fine = which & (q[1] >= LEVELS[0]) & (q[2] >= LEVELS[0]) & (q[3] >= LEVELS[1]) & (q[4] >= LEVELS[1])
    fine &= np.all(q > -BETTER, axis=0)
    report(result, fine, first, cs, q, warn=False)
    rest = which & ~fine
    if rest.any():
        second = _grid(result, rest, STEPS, GLOBAL)
        cs, cost, _ = _in_blocks(evaluate, second)
        report(result, rest, second, cs, (cost - cost[0]) / sigma**2, warn=True)
    return result


def report(result: FitResult, which, es_grid, cs, q, *, warn: bool) -> None:
    """Each object of `which`: its intervals into ``result.intervals`` from the profile
    ``q`` (chi^2 above the solution, row 0) on `es_grid`, and with `warn` its warning."""
    for o in np.flatnonzero(which):
        name, cs_name = f"objects[{o}].es", f"objects[{o}].cs"
        i = result.names.index(name)
        es0, se = result.values[i], result.stderr[i]
        order = np.argsort(es_grid[:, o], kind="stable")
        es, qo, c = es_grid[order, o], q[order, o], cs[order, o]
        if not np.all(np.isfinite(qo)):
            continue
        at = int(np.flatnonzero(order == 0)[0])
        best = int(np.argmin(qo))
        if qo[best] < -BETTER:
            result.better[int(o)] = (float(es[best]), float(c[best]))
            result.warnings.append(
                f"the fit did not end at {name}'s best value: es = {es[best]:.3g} (cs {c[best]:.3g}) fits this "
                f"image better than the fitted {es0:.3g} (chi^2 lower by {-qo[best]:.2g}); its error bars "
                "describe a local minimum (start='scene' from there, or more pixels of its highlight)"
            )
            continue
        sides = [[_crossing(es, qo, c, at, level, step) for step in (-1, 1)] for level in LEVELS]
        result.intervals[name] = {label: (lo, hi) for label, ((lo, _), (hi, _)) in zip(LABELS, sides, strict=True)}
        if cs_name in result.names:
            result.intervals[cs_name] = {
                label: (min(a + b), max(a + b))
                for label, ((_, a), (_, b)) in zip(LABELS, sides, strict=True)
            }
        if not warn:
            continue
        (lo1, _), (hi1, _) = sides[0]
        wide = any(
            x is None or abs(x - es0) > WIDER * np.sqrt(level) * se
            for level, side in zip(LEVELS, sides, strict=True)
            for x, _ in side
        )
        if wide:
            (lo2, _), (hi2, _) = sides[1]
            low, high = f"below {GLOBAL[0]:.3g}", f"beyond {GLOBAL[-1]:.3g}"
            along = ""
            if cs_name in result.names:
                a, b = result.intervals[cs_name]["68%"]
                along = f"; cs from {a:.3g} to {b:.3g} over the 68% range"
            why = (
                "the image does not bound it: a broad faint highlight and a sharp bright one fit about "
                "equally well"
                if None in (lo2, hi2)
                else "the sum of squares is not quadratic over the error bar"
            )
            # This supersedes a "weakly determined" warning of the same es: it gives the range.
            result.warnings[:] = [w for w in result.warnings if not w.startswith(f"{name} is weakly determined")]
            result.warnings.append(
                f"{name} = {es0:.3g} ± {se:.2g} is too narrow an error bar ({why}): its profile (the best "
                f"fit at each es) allows es from {_fmt(lo1, low)} to {_fmt(hi1, high)} within chi^2 + 1 "
                f"(about 68%), from {_fmt(lo2, low)} to {_fmt(hi2, high)} within chi^2 + 4 (about 95%){along}"
            )
