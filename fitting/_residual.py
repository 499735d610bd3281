"""The residual of a fit: shade the kept G-buffer with the current materials, compare.

Only the shading pass runs here (deferred shading): the geometry was traced once.
With one sample per pixel the problem is *compacted* once into a blocked layout: the
pixels that hit an object and carry weight, sorted by object, each object's run padded
with weight-0 rows to a whole number of chunks of `CHUNK` rows, and the chunks padded to
one of a few counts (`padded_chunks`, so that similar problems share their compiled
programs). Every chunk then
belongs to one object (`Compact.chunk_object`, an array: the compiled program depends
on the number of chunks, not on how they divide among the objects), so

- a sample's material is its chunk's, broadcast over the chunk (no per-sample lookup
  through a chain of selects over the objects);
- a per-object sum (J^T J blocks, the normal equations of variable projection, the
  report's counts) is a reduction over each chunk and a small segment sum over chunks.

Neither unrolls a loop over objects, so compile time does not grow with their number.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

import difftrace as dt
from difftrace._ops import device_array, take_columns

from ._params import Layout
from ._target import Target

#: Rows per chunk of the blocked layout (padding per object: at most CHUNK - 1 rows).
CHUNK = 128


class Compact(eqx.Module):
    """Hit, weighted samples in the blocked layout: G-buffer, target, weight, censoring.

    Rows ``[j * chunk, (j + 1) * chunk)`` belong to object ``chunk_object[j]``; padding
    rows have weight 0 (and zero N.L, R.E and target), so they add nothing to any sum.
    """

    gbuffer: dt.GBuffer
    image: ArrayLike  # (3, m); numpy in a stacked problem on the host
    weight: ArrayLike  # (3, m)
    clipped: ArrayLike  # (3, m)
    chunk_object: ArrayLike  # (m // chunk,) int32
    chunk: int = eqx.field(static=True)

    @property
    def n_objects(self) -> int:
        return self.gbuffer.n_objects

    def per_chunk(self, x):
        """``x (..., m)`` -> ``(..., chunks, 1)``: broadcastable against `blocked` rows."""
        return x[..., self.chunk_object, None]

    def blocked(self, x):
        """``x (..., m)`` -> ``(..., chunks, chunk)``."""
        return x.reshape(x.shape[:-1] + (self.chunk_object.shape[0], self.chunk))

    def unblocked(self, x):
        """``x (..., chunks, chunk)`` -> ``(..., m)``: the inverse of `blocked`."""
        return x.reshape(x.shape[:-2] + (-1,))

    def object_sums(self, x):
        """Sums of ``x (..., m)`` over each object's rows: ``(..., n_objects)`` (0 for an
        object with no rows)."""
        per = jnp.sum(self.blocked(x), axis=-1)
        # The chunks' sums times a 0/1 matrix, not a segment sum: XLA's CPU backend
        # expands each scatter into a loop of its own, which costs compile time (and ran
        # slower, as did a masked sum).
        mine = (self.chunk_object[:, None] == jnp.arange(self.n_objects)).astype(per.dtype)
        return per @ mine


def blocked_rows(ids: np.ndarray, n_objects: int, chunk: int = CHUNK):
    """The blocked layout of samples with object ids `ids` (numpy, any order):
    ``(rows, chunk_object)``, where ``rows[i]`` is the index into `ids` of row i (-1 for
    padding) and ``chunk_object[j]`` the object of chunk j (at least one chunk)."""
    counts = np.bincount(ids, minlength=n_objects)
    chunks = -(-counts // chunk)
    chunk_object = np.repeat(np.arange(n_objects, dtype=np.int32), chunks)
    if not len(chunk_object):
        chunk_object = np.zeros(1, np.int32)
    order = np.argsort(ids, kind="stable")
    first_row = np.concatenate([[0], np.cumsum(chunks)[:-1]]) * chunk  # each object's first row
    first_sorted = np.concatenate([[0], np.cumsum(counts)[:-1]])
    s = ids[order]
    rows = np.full(len(chunk_object) * chunk, -1, np.int64)
    rows[first_row[s] + np.arange(len(ids)) - first_sorted[s]] = order
    return rows, chunk_object


def take_rows(x: np.ndarray, rows: np.ndarray, fill=0) -> np.ndarray:
    """``x[..., rows]`` with `fill` where ``rows == -1`` (numpy)."""
    valid = rows >= 0
    return np.where(valid, x[..., np.where(valid, rows, 0)], np.asarray(fill, x.dtype))


def padded_chunks(n: int) -> int:
    """The number of chunks a problem of `n` chunks is compiled for: at least 8, and `n`
    rounded up to a multiple of ``2**(bits(n) - 4)`` (at most 1/8 more rows). Problems
    of nearly the same size (another target, a mask, a moved object) then have the
    same shapes and share their compiled programs."""
    n = max(int(n), 8)
    step = 1 << max(n.bit_length() - 4, 0)
    return -(-n // step) * step


def compact_rows(gb: dt.GBuffer, target: Target, chunk: int = CHUNK):
    """``(rows, chunk_object)`` of `blocked_rows` for the samples of a 1-sample-per-pixel
    G-buffer that hit an object and carry weight, padded with empty chunks (weight 0,
    owned by the last object that has rows) to `padded_chunks`; `rows` index the
    G-buffer's samples (-1: padding)."""
    ids = np.asarray(gb.object_id)
    w = np.asarray(target.weight).reshape(-1, 3)
    keep = np.flatnonzero((ids < gb.n_objects) & (w.sum(-1) > 0))
    local, chunk_object = blocked_rows(ids[keep], gb.n_objects, chunk)
    extra = padded_chunks(len(chunk_object)) - len(chunk_object)
    chunk_object = np.concatenate([chunk_object, np.full(extra, chunk_object[-1], chunk_object.dtype)])
    local = np.concatenate([local, np.full(extra * chunk, -1, local.dtype)])
    if not len(keep):  # no used pixel sees an object: padding only
        return np.full(len(local), -1, np.int64), chunk_object
    return np.where(local >= 0, keep[np.maximum(local, 0)], -1), chunk_object


def compact(gb: dt.GBuffer, target: Target, chunk: int = CHUNK) -> Compact | None:
    """The compacted problem for a 1-sample-per-pixel G-buffer (None otherwise)."""
    if gb.samples != 1 or gb.adaptive:
        return None
    rows, chunk_object = compact_rows(gb, target, chunk)
    cgb = gb.take(rows, object_id=np.repeat(chunk_object, chunk))  # padding: no light, no highlight

    image, weight, clipped = take_columns(
        (target.image, target.weight, target.clipped), rows, (0, 0, False), images=True
    )
    return Compact(cgb, image, weight, clipped, device_array(chunk_object), chunk)


def shade_compact(c: Compact, ci, cs, es, intensity, ambient):
    """Linear brightness ``(3, m)`` of the compacted samples for per-object material
    tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)``, light intensities ``(3, k)`` and the
    ambient light ``(3,)``."""
    gb = c.gbuffer
    fx = gb.effects
    values = dt.brightness(
        c.per_chunk(ci),
        c.per_chunk(cs),
        c.per_chunk(es),
        ambient if fx.ambient else None,
        intensity,
        c.blocked(gb.ndotl),
        c.blocked(gb.log_rdote) if fx.specular else None,
    )
    return c.unblocked(values)


class Problem(eqx.Module):
    """Everything a residual evaluation needs besides θ (a pytree: pass as `args`).

    `scale` is the root-mean-square target value over the used pixels: residuals are
    divided by it, so a target of brightness 1e-30 (a very dim light) is fitted as
    well as one of brightness 1 (the solvers' absolute tolerances see a unit scale).
    """

    scene: dt.Scene
    gbuffer: dt.GBuffer | None  # None in a stacked problem (only `compact` is kept)
    target: Target | None
    compact: Compact | None
    scale: ArrayLike
    layout: Layout = eqx.field(static=True)


def _censor(diff, clipped):
    return jnp.where(clipped, jnp.minimum(diff, 0), diff)


def residual_physical(p, problem: Problem):
    """Weighted residuals (flat, in units of `problem.scale`) at physical parameters `p`;
    censored channels one-sided.

    Compacted problems give per-sample rows ``(channel, sample)``; others the image's
    ``(row, column, channel)``.
    """
    c = problem.compact
    if c is not None:
        diff = (shade_compact(c, *problem.layout.tables(p, problem.scene)) - c.image) / problem.scale
        return (jnp.sqrt(c.weight) * _censor(diff, c.clipped)).reshape(-1)
    t = problem.target
    diff = (dt.shade(problem.gbuffer, problem.layout.apply(p, problem.scene)) - t.image) / problem.scale
    return (jnp.sqrt(t.weight) * _censor(diff, t.clipped)).reshape(-1)


def row_weights(problem: Problem):
    """The weight of every residual row, in the residual's order."""
    c = problem.compact
    return (c.weight if c is not None else problem.target.weight).reshape(-1)


def residual(theta, problem: Problem):
    """Weighted residuals (flat) at the solver's unconstrained vector θ."""
    return residual_physical(problem.layout.to_physical(theta), problem)
