"""A texture fit's J^T J assembled from a few of its products, as a stencil.

A texel's column of J is non-zero only on the pixels that see it, so J^T J couples each
texel only to the texels within a few rows and columns of it (its `reach`): through a
pixel's bilinear taps, texels one apart. Such a matrix is known from
``(2 reach + 1)^2`` products a block (a texture, or one channel of it) with the
indicator of one colour class, texels `period` apart in rows and columns: at most one
of them lies within `reach` of any texel, so each entry of a product is one entry of
the matrix (Curtis, Powell and Reid's estimation of a sparse Jacobian from columns
that share no row). The free scalars' columns take one product each. Applied to a
vector, the stencil is a few multiply-adds a texel, where J^T J's own product is a
linearised shading pass and its transpose; the standard errors' conjugate-gradient
solves run on it.

The stencil is assembled for an assumed reach, and one more product, of a random
vector, checks it: where they differ beyond rounding (pixels see texels further apart,
as antialiased pixels can at texels smaller than a pixel, a mesh's texture seams or a
silhouette between two textured objects), `assemble` returns None and the solves use
J^T J's own products.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import solve_jit

__all__ = ["Stencil", "assemble"]

#: Products asked for at a time (at least a class of every block).
_AT_ONCE = 8


def _period(n: int, reach: int, periodic: bool) -> int | None:
    """The colour classes' period along an axis of `n` texels: at least ``2 reach + 1``
    (one class member within reach of any texel), and along a periodic axis a divisor
    of `n` (the classes continue across the seam); None where there is none."""
    for p in range(2 * reach + 1, n + 1):
        if not periodic or n % p == 0:
            return p
    return None if periodic else 2 * reach + 1


def _shift(x, di: int, dj: int, wrap):
    """``x[i + di, j + dj]``: periodic along an axis that wraps (`wrap`: columns, rows),
    else 0 beyond the border."""
    for axis, d, periodic in ((0, di, wrap[1]), (1, dj, wrap[0])):
        if d == 0:
            continue
        x = jnp.roll(x, -d, axis=axis)
        if not periodic:
            n = x.shape[axis]
            inside = (np.arange(n) + d >= 0) & (np.arange(n) + d < n)
            x = jnp.where(jnp.asarray(inside).reshape((n,) + (1,) * (x.ndim - axis - 1)), x, 0)
    return x


def _block(v, key, channel):
    """A block's values: the whole texture (`channel` None, or a map of one value a
    texel), or one channel of an RGB one."""
    x = v[key]
    return x if channel is None or x.ndim == 2 else x[..., channel]


class Stencil(eqx.Module):
    """J^T J as a stencil on the texels (`coef`: per coupled pair of blocks, the entries
    ``(2 reach + 1, 2 reach + 1, height, width, ...)`` at each offset) and dense
    columns for the free scalars' entries (`columns`: their texel parts; `corner`:
    their block)."""

    coef: tuple
    columns: dict
    corner: jax.Array
    pairs: tuple = eqx.field(static=True)
    blocks: tuple = eqx.field(static=True)
    wrap: tuple = eqx.field(static=True)
    entries: tuple = eqx.field(static=True)
    shapes: tuple = eqx.field(static=True)
    reach: int = eqx.field(static=True)

    def __call__(self, v: dict) -> dict:
        r, shapes = self.reach, dict(self.shapes)
        grids = [_block(v, k, c) for k, c in self.blocks]
        out = [jnp.zeros_like(g) for g in grids]
        for (j, i), c in zip(self.pairs, self.coef):
            for di in range(-r, r + 1):
                for dj in range(-r, r + 1):
                    out[j] = out[j] + c[di + r, dj + r] * _shift(grids[i], di, dj, self.wrap[i])
        result = {}
        for b, (k, c) in enumerate(self.blocks):
            if c is None or len(shapes[k]) == 2:
                result[k] = out[b]
            else:
                result.setdefault(k, []).append(out[b])
        result = {k: jnp.stack(x, -1) if isinstance(x, list) else x for k, x in result.items()}
        if self.entries:
            vs = jnp.stack([v[k][idx] for k, idx in self.entries])
            for k in result:
                result[k] = result[k] + jnp.tensordot(vs, self.columns[k], axes=1)
            at_scalars = self.corner @ vs + sum(
                jnp.tensordot(self.columns[k], v[k], axes=v[k].ndim) for k in self.columns
            )
            for s, (k, idx) in enumerate(self.entries):
                result.setdefault(k, jnp.zeros(shapes[k], vs.dtype))
                result[k] = result[k].at[idx].set(at_scalars[s])
        return result

    def replaced(self, slots: tuple, got: dict) -> "Stencil":
        """The stencil with the columns of the scalars' entries `slots` (indices into
        `entries`) replaced by `got` (J^T J applied to each one's unit vector, stacked
        in that order): for a matrix whose other entries are unchanged."""
        columns, corner = dict(self.columns), self.corner
        for n, s in enumerate(slots):
            for k in columns:
                columns[k] = columns[k].at[s].set(got[k][n])
            column = jnp.stack([got[k][n][idx] for k, idx in self.entries])
            corner = corner.at[:, s].set(column).at[s, :].set(column)
        return eqx.tree_at(lambda t: (t.columns, t.corner), self, (columns, corner))


def assemble(products, y: dict, blocks: list, entries: list, wrap: dict, reach: int) -> Stencil | None:
    """J^T J as a `Stencil` of the given `reach`, from ``products(stacked)`` (J^T J
    applied to each of a stack of vectors, dicts of `y`'s structure; NumPy arrays
    back), or None where `y`'s textures differ in size, an axis that wraps has no
    period, or the stencil does not reproduce J^T J's product with a random vector.
    `blocks`: ``(key, channel)`` (channel None: the whole texture, whose channels J^T J
    does not couple); `entries`: ``(key, index)`` of the free scalars; `wrap`: per
    texture key, whether its columns and rows are periodic. The products are asked for
    in stacks of one size (one compiled program)."""
    keys = list(dict.fromkeys(k for k, _ in blocks))
    grid = {tuple(y[k].shape[:2]) for k in keys}
    if len(grid) != 1:
        return None
    (h, w), r = grid.pop(), reach
    periodic_u = any(wrap[k][0] for k in keys)
    periodic_v = any(wrap[k][1] for k in keys)
    pu, pv = _period(w, r, periodic_u), _period(h, r, periodic_v)
    if pu is None or pv is None:
        return None
    dtype = np.dtype(y[keys[0]].dtype)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    classes = [(a, e) for a in range(pv) for e in range(pu) if ((rows % pv == a) & (cols % pu == e)).any()]
    rng = np.random.default_rng(0)
    probe = {k: rng.normal(size=np.shape(y[k])).astype(dtype) for k in y}
    # What each product is of: a class of a block, a scalar's entry, the random vector.
    asked = [("class", b, cl) for cl in classes for b in range(len(blocks))]
    asked += [("entry", s, None) for s in range(len(entries))] + [("probe", None, None)]

    def vector(what):
        kind, n, cl = what
        v = {k: np.zeros(np.shape(y[k]), dtype) for k in y}
        if kind == "probe":
            return probe
        if kind == "entry":
            k, idx = entries[n]
            v[k][idx] = 1.0
            return v
        k, c = blocks[n]
        cls = (rows % pv == cl[0]) & (cols % pu == cl[1])
        if c is None or v[k].ndim == 2:
            v[k][cls] = 1.0
        else:
            v[k][cls, c] = 1.0
        return v

    coef, columns, corner, expected = {}, {k: [] for k in keys}, [], None
    size = max(len(blocks), _AT_ONCE)
    for first in range(0, len(asked), size):
        part = asked[first : first + size]
        vectors = [vector(x) for x in part]
        vectors += [vectors[-1]] * (size - len(part))  # the last stack filled up
        out = products(jax.device_put({k: np.stack([v[k] for v in vectors]) for k in y}))
        for n, (kind, b, cl) in enumerate(part):
            got = {k: out[k][n] for k in out}
            if kind == "probe":
                expected = got
            elif kind == "entry":
                for k in keys:
                    columns[k].append(got[k])
                corner.append([got[k][idx] for k, idx in entries])
            else:
                _decode(coef, got, blocks, b, cl, (pv, pu), (periodic_v, periodic_u), r, dtype)
    pairs = tuple(sorted(coef))
    stencil = Stencil(
        jax.device_put(tuple(coef[p] for p in pairs)),
        jax.device_put({k: np.stack(v) for k, v in columns.items()}) if entries else {},
        # Row s: column s's entries at the scalars (J^T J is symmetric).
        jax.device_put(np.asarray(corner, dtype).reshape(len(entries), len(entries)).T),
        pairs,
        tuple(blocks),
        tuple(tuple(wrap[k]) for k, _ in blocks),
        tuple(entries),
        tuple((k, tuple(np.shape(y[k]))) for k in y),
        r,
    )
    got = _apply(stencil, jax.device_put(dict(probe)))
    scale = max(float(np.max(np.abs(v))) for v in expected.values())
    worst = max(float(np.max(np.abs(np.asarray(got[k]) - expected[k]))) for k in expected)
    return stencil if worst <= math.sqrt(float(np.finfo(dtype).eps)) * scale else None


def _decode(coef, got, blocks, i, cl, period, periodic, r, dtype):
    """Into `coef`, the entries of J^T J that `got` (its product with block `i`'s class
    `cl`) holds: at each texel of each block, its coupling with the one member of the
    class within `r` of it."""
    grids = [np.asarray(_block(got, k, c)) for k, c in blocks]
    h, w = grids[0].shape[:2]
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    near, d_axes = True, []
    for axis, (at, here, n) in enumerate(((cl[0], rows, h), (cl[1], cols, w))):
        d = (at - here) % period[axis]
        d = np.where(d > r, d - period[axis], d)
        near = near & (np.abs(d) <= r)
        if not periodic[axis]:
            near = near & (here + d >= 0) & (here + d < n)
        d_axes.append(d)
    di, dj = d_axes
    for j, value in enumerate(grids):
        if not value.any():
            continue
        table = coef.setdefault((j, i), np.zeros((2 * r + 1, 2 * r + 1) + value.shape, dtype))
        for p in range(-r, r + 1):
            for q in range(-r, r + 1):
                at = near & (di == p) & (dj == q)
                table[p + r, q + r][at] = value[at]


@solve_jit
def _apply(stencil: Stencil, v: dict) -> dict:
    return stencil(v)
