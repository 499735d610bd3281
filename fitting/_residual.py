"""The residual of a fit: shade the kept G-buffer with the current materials, compare.

Only the shading pass runs here (deferred shading): the geometry was traced once.
With one sample per pixel the problem is *compacted* once: the pixels that hit an object
and carry weight, sorted by object. The residual is then per sample (no image, no
background rows), and each object's rows are contiguous, which `fitting._jacobian`
uses to build J^T J block by block.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import difftrace as dt

from ._params import Layout
from ._target import Target


class Compact(eqx.Module):
    """Hit, weighted samples sorted by object: G-buffer, target, weight, censoring."""

    gbuffer: dt.GBuffer
    image: jnp.ndarray  # (3, m)
    weight: jnp.ndarray  # (3, m)
    clipped: jnp.ndarray  # (3, m)
    bounds: tuple[tuple[int, int, int], ...] = eqx.field(static=True)  # (object, lo, hi)


def compact(gb: dt.GBuffer, target: Target) -> Compact | None:
    """The compacted problem for a 1-sample-per-pixel G-buffer (None otherwise)."""
    if gb.samples != 1 or gb.adaptive:
        return None
    ids = np.asarray(gb.object_id)
    w = np.asarray(target.weight).reshape(-1, 3)
    keep = np.flatnonzero((ids < gb.n_objects) & (w.sum(-1) > 0))
    perm = keep[np.argsort(ids[keep], kind="stable")]
    sorted_ids = ids[perm]
    bounds = []
    for o in np.unique(sorted_ids):
        lo, hi = np.searchsorted(sorted_ids, o), np.searchsorted(sorted_ids, o, side="right")
        bounds.append((int(o), int(lo), int(hi)))
    p = jnp.asarray(perm)
    cgb = dt.GBuffer(
        gb.object_id[p],
        gb.position[:, p],
        gb.normal[:, p],
        gb.ndotl[:, p],
        gb.rdote[:, p],
        gb.visible[:, p],
        gb.edge_pixels,
        height=1,
        width=len(perm),
        samples=1,
        adaptive=False,
        n_objects=gb.n_objects,
        effects=gb.effects,
    )

    def col(x):
        return x.reshape(-1, 3)[p].T

    return Compact(cgb, col(target.image), col(target.weight), col(target.clipped), tuple(bounds))


class Problem(eqx.Module):
    """Everything a residual evaluation needs besides θ (a pytree: pass as `args`).

    `scale` is the root-mean-square target value over the used pixels: residuals are
    divided by it, so a target of brightness 1e-30 (a very dim light) is fitted as
    well as one of brightness 1 (the solvers' absolute tolerances see a unit scale).
    """

    scene: dt.Scene
    gbuffer: dt.GBuffer
    target: Target
    compact: Compact | None
    scale: jnp.ndarray
    layout: Layout = eqx.field(static=True)


def model_image(p, problem: Problem):
    """The rendered image for the physical parameter vector `p`."""
    return dt.shade(problem.gbuffer, problem.layout.apply(p, problem.scene))


def _censor(diff, clipped):
    return jnp.where(clipped, jnp.minimum(diff, 0), diff)


def residual_physical(p, problem: Problem):
    """Weighted residuals (flat, in units of `problem.scale`) at physical parameters `p`;
    censored channels one-sided.

    Compacted problems give per-sample rows ``(channel, sample)``; others the image's
    ``(row, column, channel)``.
    """
    scene = problem.layout.apply(p, problem.scene)
    c = problem.compact
    if c is not None:
        diff = (dt.shade_samples(c.gbuffer, scene) - c.image) / problem.scale
        return (jnp.sqrt(c.weight) * _censor(diff, c.clipped)).reshape(-1)
    t = problem.target
    diff = (dt.shade(problem.gbuffer, scene) - t.image) / problem.scale
    return (jnp.sqrt(t.weight) * _censor(diff, t.clipped)).reshape(-1)


def row_weights(problem: Problem):
    """The weight of every residual row, in the residual's order."""
    c = problem.compact
    return (c.weight if c is not None else problem.target.weight).reshape(-1)


def residual(theta, problem: Problem):
    """Weighted residuals (flat) at the solver's unconstrained vector θ."""
    return residual_physical(problem.layout.to_physical(theta), problem)
