"""Whether the image shows an object's highlight at all, or only noise a highlight fits.

A fit with es free picks, among highlights of every sharpness, the one that fits the
target best. On an object whose image holds no highlight (or one fainter than the noise),
that is the highlight that best fits the noise: its chi^2 below none (cs = 0) is the
largest of many correlated chances, not one parameter's, and it exceeds 1 and 4 (the
profile's 68% and 95% levels, `fitting._profile`) far more often than 32% and 5% of the
time. The profile then gives es a bounded range although the image allows no highlight.

The test here: with es held, brightness is linear in (ci, cs), so the chi^2 that adding
the highlight of exponent es to the best fit without one (ci alone) gains is exactly
``max(0, z(es))^2``, z the target's component along that highlight's image with the ci
columns projected out, in standard deviations. Over the grid of es of
`fitting._profile.GLOBAL`, ``T = max z^2`` (z > 0) is the statistic; under "no highlight"
the z are Gaussian, with the correlations of the projected columns, so T's distribution
for this very image is drawn from them (`DRAWS` draws, a fixed seed). Its p-value: the
share of draws at or above the observed T. Where it exceeds 5%, no highlight is one of
the fits the image allows at about 95%, and with it every es: the es range at that
level is unbounded; above 32%, at 68% too, and es gets no standard error.

Weights are taken as inverse variances (as chi^2 takes them); censored channels have
none. Objects whose ci is held have the held ci's image subtracted instead of
projected out; ci on its bounds is not taken into account.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import difftrace as dt

from ._params import Layout
from ._profile import GLOBAL, LABELS, LEVELS, _fmt
from ._result import FitResult
from ._varpro import _exponents, held

#: Draws of the no-highlight distribution of T (its p-values to about +-0.004 at 5%).
DRAWS = 4000
#: p-values above these leave the 95% and the 68% ranges of es unbounded.
P95, P68 = 0.05, 0.32
#: A cs this many standard errors above 0 is a highlight the image shows (`applies`).
SURE = 6.0


#: Chunks of rows whose highlight images one `rows_program` call returns (32,768 rows:
#: 21 x 3 x 32,768 float64 values, 17 MB); the products are BLAS's, on the host.
BLOCK = 256


class rows_program(eqx.Module):
    """The weighted images, on `block` chunks of rows from chunk `start` (clamped to the
    last `block`): the highlight's at each es of `GLOBAL` ``h (g, 3, n)``, ci's ``d (3,
    n)`` and the target ``t (3, n)``, and the chunks' owners ``(block,)``; stacked
    views: each with a leading view axis."""

    layout: Layout = eqx.field(static=True)
    block: int = eqx.field(static=True)

    def __call__(self, feat, scene: dt.Scene, start):
        es_now, free = _exponents(self.layout, scene)

        def rows(f):
            c = f.compact
            j = jnp.minimum(start, c.chunk_object.shape[0] - self.block)

            def cut(x):  # (..., m) -> (..., block * chunk)
                part = jax.lax.dynamic_slice_in_dim(c.blocked(x), j, self.block, axis=-2)
                return c.unblocked(part)

            owner = jax.lax.dynamic_slice_in_dim(c.chunk_object, j, self.block)
            log_rdote = jax.lax.dynamic_slice_in_dim(c.blocked(c.gbuffer.log_rdote), j, self.block, axis=-2)
            sw = jnp.sqrt(cut(f.w))

            def image(g):
                es = jnp.where(free, g, es_now)[owner][:, None]
                return c.unblocked(dt.specular_light(f.intensity, log_rdote, es)) * sw

            h = jax.vmap(image)(jnp.asarray(GLOBAL, f.t.dtype))
            return h, cut(f.diffuse) * sw, cut(f.t) * sw, owner

        return jax.vmap(rows)(feat) if feat.t.ndim == 3 else rows(feat)


def sums(evaluate, chunks: int, chunk: int, block: int, which):
    """The sums that T and its distribution need, per object of `which`, from
    ``evaluate(start)`` (`rows_program` on the blocks of `chunks` chunks of `chunk`
    rows, `block` at a time): ``{o: (hh (g, g), hd (g, 3), ht (g,), dd (3,), dt (3,))}``:
    the highlight images' Gram matrix, their products with ci's images and with the
    target, and ci's images' with themselves and the target; stacked views add up."""
    g = len(GLOBAL)
    out = {o: [np.zeros((g, g)), np.zeros((g, 3)), np.zeros(g), np.zeros(3), np.zeros(3)] for o in which}
    done = 0
    while done < chunks:
        h, d, t, owner = evaluate(np.array(done, np.int32))
        (h, d, t), owner = (np.asarray(a, np.float64) for a in (h, d, t)), np.asarray(owner)
        if h.ndim == 3:  # one view: a view axis of one
            h, d, t, owner = h[None], d[None], t[None], owner[None]
        first = min(done, chunks - block)  # where the program's clamped block starts
        fresh = np.arange(first, first + block) >= done  # chunks not summed before
        for v in range(h.shape[0]):
            for o in which:
                mine = np.flatnonzero(fresh & (owner[v] == o))
                if not len(mine):
                    continue
                # An object's chunks are consecutive (`fitting._residual.blocked_rows`): a
                # slice, no copy; a stacked problem's padding chunks (object 0's, weight 0)
                # follow the others, and are picked out.
                rows = slice(mine[0] * chunk, (mine[-1] + 1) * chunk)
                if mine[-1] - mine[0] + 1 != len(mine):
                    rows = np.repeat(fresh & (owner[v] == o), chunk)
                X, D, T = h[v][:, :, rows], d[v][:, rows], t[v][:, rows]
                acc = out[o]
                for c in range(3):  # (each channel's rows are strided views: no copies)
                    acc[0] += X[:, c] @ X[:, c].T
                    acc[1][:, c] += X[:, c] @ D[c]
                    acc[2] += X[:, c] @ T[c]
                acc[3] += np.einsum("cn,cn->c", D, D)
                acc[4] += np.einsum("cn,cn->c", D, T)
        done = first + block
    return {o: tuple(acc) for o, acc in out.items()}


def statistic(hh, hd, ht, dd, dt_, free_ci, ci, sigma, eps=float(np.finfo(np.float64).eps)):
    """For one object: ``(T, C)``, the observed statistic and the correlation matrix of
    the z's of the grid points whose projected highlight is not empty. `free_ci` (3,)
    which channels of ci are free (projected out), `ci` (3,) the held values of the
    others; `sigma` the noise in the units of the sums; `eps` the sums' rounding: a
    grid point whose highlight image is ci's images to within ``1e4 eps`` of its
    squared norm is left out (what is left of it is rounding: in float32, such
    images within 0.1%)."""
    P, b, keep = _projected(hh, hd, ht, dd, dt_, free_ci, ci, eps)
    if not keep.any():
        return 0.0, np.zeros((0, 0))
    P, b = P[np.ix_(keep, keep)], b[keep]
    d = np.diagonal(P)
    z = b / np.sqrt(d) / sigma
    return float(np.max(np.maximum(z, 0.0)) ** 2), P / np.sqrt(np.outer(d, d))


def _projected(hh, hd, ht, dd, dt_, free_ci, ci, eps):
    """``(P (g, g), b (g,), keep (g,))``: the highlight images' Gram matrix and their
    products with the target, ci's images projected out (the held ci's image
    subtracted), and the grid points whose projected image is more than rounding."""
    hh, hd, ht, dd, dt_ = (np.asarray(a, np.float64) for a in (hh, hd, ht, dd, dt_))
    safe = np.where(dd > 0, dd, 1.0)
    proj = np.where(free_ci & (dd > 0), 1.0, 0.0)  # channels projected out
    held = np.where(free_ci, 0.0, ci)
    P = hh - np.einsum("gc,hc->gh", hd * proj, hd / safe)
    b = ht - hd @ held - (hd * proj) @ (dt_ / safe)
    d = np.diagonal(P)
    keep = d > 1e4 * eps * np.diagonal(hh)
    keep &= d > 1e-12 * max(float(np.max(np.diagonal(hh), initial=0.0)), np.finfo(float).tiny)
    return P, b, keep


def cs_limit(hh, hd, ht, dd, dt_, free_ci, ci, sigma, T, level, eps=float(np.finfo(np.float64).eps)):
    """For one object, the largest cs within chi^2 + `level` of the best fit at any es
    of the grid, or None (no cs up to 1 is ruled out), where the test found no
    highlight (`T` its statistic; no highlight counts as within the level even where
    T exceeds it, as the test's p-value says). With es held, chi^2 at cs is ``(d cs^2 -
    2 b cs) / sigma^2`` above no highlight (d, b the projected image's squared norm and
    product with the target: ci's bounds not taken into account, as in the test); at
    a grid point whose projected image is rounding alone, every cs fits as well."""
    P, b, keep = _projected(hh, hd, ht, dd, dt_, free_ci, ci, eps)
    if not keep.all():
        return None
    d = np.diagonal(P)
    room = sigma**2 * (max(level, T) - T)  # chi^2 above no highlight allowed, in the sums' units
    top = float(np.max((b + np.sqrt(b**2 + d * room)) / d))
    return None if top >= 1.0 else top


def p_value(T: float, C: np.ndarray, draws: int = DRAWS, seed: int = 0) -> float:
    """P(max over the grid of max(0, z)^2 >= T) for z ~ N(0, C) (`draws` draws)."""
    if C.shape[0] == 0 or T <= 0:
        return 1.0
    tail = 0.5 * math.erfc(math.sqrt(T / 2))  # P(z >= sqrt(T)) for one grid point
    if C.shape[0] * tail < 1e-3 * P95:  # below its union bound: no draw reaches it
        return C.shape[0] * tail
    w, V = np.linalg.eigh(C)
    L = V * np.sqrt(np.clip(w, 0.0, None))
    z = np.random.default_rng(seed).standard_normal((draws, C.shape[0])) @ L.T
    top = np.max(np.maximum(z, 0.0), axis=1) ** 2
    return float(np.mean(top >= T))


def applies(result: FitResult, which, on_bound) -> np.ndarray:
    """The objects of `which` (es checked by the profile) whose es got ranges from the
    profile (not where it found a better es, or resolves none: nothing to open), and
    those of `on_bound` (es ended on a bound, `fitting._profile.es_on_bound`), whose cs
    is free, not on 0, and less than `SURE` of its standard errors with es held from 0
    (``se sqrt(1 - r^2)``, r its correlation with es): a highlight that far from none is
    found on any grid of es (its neighbours' images correlate with its own above 0.9),
    where noise alone rarely reaches `SURE`^2 / 4."""
    bound = np.array(on_bound, bool)
    out = np.array(which, bool) | bound
    for o in np.flatnonzero(out):
        name = f"objects[{o}].cs"
        if f"objects[{o}].es" not in result.intervals and not bound[o]:
            out[o] = False
            continue
        if name not in result.names or (name in result.at_bound and result.value(name) <= 0.5):
            out[o] = False
            continue
        i, j = result.names.index(name), result.names.index(f"objects[{o}].es")
        r = result.correlation[i, j]
        held = result.stderr[i] * np.sqrt(max(1.0 - r**2, 0.0) if np.isfinite(r) else 1.0)
        out[o] = not result.values[i] > SURE * held  # (NaN, on the bound 1: tested)
    return out


def ci_of(layout: Layout, scene: dt.Scene):
    """``(free (o, 3), ci (o, 3))``: which channels of each object's ci `layout` frees,
    and the scene's ci (numpy, computed on the host: no program)."""
    free = ~held(layout, len(scene.objects))[:, :3]
    ci = np.stack([np.broadcast_to(np.asarray(o.material.ci, np.float64), (3,)) for o in scene.objects])
    return free, ci


def _correlated(warning: str, name: str) -> bool:
    """Whether `warning` says that `name` is strongly correlated with another parameter."""
    head, said, _ = warning.partition(" are strongly correlated")
    return bool(said) and name in head.split(" and ")


def check(result: FitResult, which, evaluate, sigma, free_ci, ci, dtype=np.float64, images="the image") -> FitResult:
    """`result` (in place; also returned) with, for each object of `which` (`applies`:
    its es has the profile's ranges) whose highlight the test does not find at 95% (or 68%), that range of es unbounded, cs's
    from 0 to the largest cs the image allows at any es (`cs_limit`), and a warning; not found at 68%, es's standard error NaN.
    ``evaluate(objects)`` gives `sums` for those objects; `free_ci (o, 3)`, `ci (o, 3)`: which of each
    object's ci are free, and the others' values; `dtype` the sums' arithmetic; `images`
    what the warning calls the target ("the images" of a joint fit)."""
    if not np.any(which):
        return result
    per_object = evaluate(list(np.flatnonzero(which)))
    eps = float(np.finfo(dtype).eps)
    for o in np.flatnonzero(which):
        T, C = statistic(*per_object[o], free_ci[o], ci[o], sigma, eps)
        name, cs_name = f"objects[{o}].es", f"objects[{o}].cs"
        p = p_value(T, C)
        if p <= P95:
            continue
        open_at = [label for label, limit in zip(LABELS, (P68, P95), strict=True) if p > limit]
        on_bound = name in result.at_bound  # (no profile: no ranges, no standard error)
        ranges = result.intervals.setdefault(name, {})
        cs_ranges = result.intervals.setdefault(cs_name, {})
        limits = {}
        for label, level in zip(LABELS, LEVELS, strict=True):
            if label in open_at:
                ranges[label] = (None, None)
                # Every es allowed: cs's range is not the one along the profile's stretch.
                limits[label] = cs_limit(*per_object[o], free_ci[o], ci[o], sigma, T, level, eps)
                cs_ranges[label] = (0.0, 1.0 if limits[label] is None else limits[label])
        i = result.names.index(name)
        es, se = result.values[i], result.stderr[i]
        if p > P68:  # (its correlations go with its standard error)
            result.stderr[i] = np.nan
            result.correlation[i, :] = result.correlation[:, i] = np.nan
        k = result.names.index(cs_name)
        cs_se = result.stderr[k]
        # cs's error bar holds es near its value: not cs's where its 68% range is open and wider.
        drop_cs = p > P68 and np.isfinite(cs_se) and cs_ranges[LABELS[0]][1] > result.values[k] + 2 * cs_se
        if drop_cs:
            result.stderr[k] = np.nan
            result.correlation[k, :] = result.correlation[:, k] = np.nan
        result.warnings[:] = [
            w
            for w in result.warnings
            if not (
                w.startswith((f"{name} is weakly determined", f"{name} = "))
                or (p > P68 and _correlated(w, name))
                or (
                    drop_cs
                    and (
                        w.startswith((f"{cs_name} is weakly determined", f"the standard errors of {cs_name} allow"))
                        or _correlated(w, cs_name)
                    )
                )
            )
        ]
        if all(u is None for u in limits.values()):
            allowed = "no cs up to 1 is ruled out"
        else:
            allowed = "the image allows " + " and ".join(
                f"{'any cs' if limits[label] is None else f'cs up to {limits[label]:.3g}'} within chi^2 + {level:g}"
                for label, level in zip(LABELS, LEVELS, strict=True)
                if label in limits
            )
        allowed = f" (over every es, {allowed})"
        if drop_cs:
            allowed += f"; cs gets no standard error (its ± {cs_se:.2g} holds es near {es:.3g})"
        levels = " and ".join(
            f"chi^2 + {level:g} (about {label})"
            for label, level in zip(LABELS, LEVELS, strict=True)
            if label in open_at
        )
        if on_bound:
            kept = ""
        elif LABELS[0] not in open_at:
            lo, hi = ranges[LABELS[0]]
            kept = (
                f"; within chi^2 + 1 (about 68%) its profile allows es from {_fmt(lo, f'below {GLOBAL[0]:.3g}')} "
                f"to {_fmt(hi, f'beyond {GLOBAL[-1]:.3g}')}"
            )
        else:
            kept = f"; es gets no standard error (the curvature's ± {se:.2g} describes the noise it fitted)"
        result.warnings.append(
            f"{name} = {es:.3g}{'' if p > P68 or on_bound else f' ± {se:.2g}'} rests on a highlight {images} may not show: "
            "adding one lowers "
            f"chi^2 by {T:.3g} from none (cs = 0; at the best es of a grid from {GLOBAL[0]:g} to "
            f"{GLOBAL[-1]:g}), as much as noise alone does in {100 * p:.0f}% of images (p = {p:.2g}). No "
            f"highlight, and with it any es, is within {levels}: es's range there is unbounded and cs's "
            f"reaches 0{allowed}{kept}. More pixels near the highlight, or less noise, can show it"
        )
    return result
