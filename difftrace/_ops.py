"""Array formulations that XLA on the CPU runs fast (measured; see benchmarks/).

XLA's CPU backend runs reductions over a short *leading* axis (``jnp.sum(v, 0)`` over
x, y, z; ``jnp.min(t, 0)`` over objects) and gathers by a per-sample index (``table[:, id]``)
several to tens of times slower than the same computation written as element-wise
operations, which fuse into one loop over the samples. These helpers are those
element-wise forms.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Shaped

from ._xla import quick_jit

#: Per-sample programs run on a multiple of this many samples (padded, then cut): XLA's
#: CPU loops over an odd count ran 3 to 7 times slower (the 257 x 257 pixel corners of
#: adaptive sampling, three spheres: the nearest hit 5.3 ms, 0.75 ms for one sample more;
#: shading 255 x 255 pixels 2.0 ms, padded 0.87 ms).
ALIGN = 64


def padding(n: int) -> int:
    """How many samples to add to `n` for a multiple of `ALIGN`."""
    return -n % ALIGN


#: Up to this many columns `select` is a chain of selects; beyond, a gather.
SELECT_CHAIN_MAX = 8


def select_row(which: Int[Array, "..."], values: Shaped[Array, " m"]) -> Shaped[Array, "..."]:
    """``values[which]`` as a chain of selects (fuses; a gather does not) for up to
    `SELECT_CHAIN_MAX` values, as a gather beyond (64 objects, 65536 samples: the
    chain's consumers recomputed its input inside each fusion, 64 ms for the primary
    hits against 1.6 ms with gathers, and 4 s to compile against 0.7 s).

    Entries of `which` outside ``[0, m)`` get ``values[0]``.
    """
    (m,) = values.shape
    if m > SELECT_CHAIN_MAX:
        return jnp.take(values, jnp.where((which >= 0) & (which < m), which, 0))
    out = jnp.broadcast_to(values[0], which.shape)
    for i in range(1, m):
        out = jnp.where(which == i, values[i], out)
    return out


def select_rows(which: Int[Array, "..."], table: Shaped[Array, "c m"]) -> tuple[Shaped[Array, "..."], ...]:
    """`select_row` of each row of `table`: the tuple of ``table[r, which]`` (a 3-vector
    field for a ``(3, m)`` table; see `_vec` on why not a ``(3, ...)`` array)."""
    return tuple(select_row(which, row) for row in table)


def select(which: Int[Array, "..."], table: Shaped[Array, "c m"]) -> Shaped[Array, "c ..."]:
    """``table[:, which]`` as one ``(c, ...)`` array (`select_row` on every row at once),
    for consumers that are element-wise over the rows (shading's colour channels)."""
    c, m = table.shape
    if m > SELECT_CHAIN_MAX:
        return jnp.take(table, jnp.where((which >= 0) & (which < m), which, 0), axis=1)
    out = jnp.broadcast_to(table[:, :1].reshape((c,) + (1,) * which.ndim), (c,) + which.shape)
    for i in range(1, m):
        out = jnp.where(which == i, table[:, i].reshape((c,) + (1,) * which.ndim), out)
    return out


def fold_nearest(
    ts: Float[Array, "m ..."] | list, payload: Shaped[Array, "m ..."] | list | None = None
) -> tuple:
    """``(min, argmin)`` over the leading axis (or a list) as a fold (ties keep the first);
    with `payload`, ``(min, argmin, payload[argmin])`` (a mesh's triangle).

    65536 rays: 0.46 ms against 1.2 ms for 4 objects, 2.4 against 30 ms for 64.
    """
    best, which = ts[0], jnp.zeros(ts[0].shape, jnp.int32)
    carried = None if payload is None else payload[0]
    for i in range(1, len(ts)):
        closer = ts[i] < best
        best = jnp.where(closer, ts[i], best)
        which = jnp.where(closer, i, which)
        if payload is not None:
            carried = jnp.where(closer, payload[i], carried)
    return (best, which) if payload is None else (best, which, carried)


def device_array(x, dtype=None):
    """`x` as a JAX array of `dtype`. A host value (numpy, a list, a number) is copied to
    the device as it is: `jnp.asarray` of one compiles a small program per shape and
    dtype in this JAX (tens of ms each on a first call). JAX arrays and tracers go
    through `jnp.asarray`."""
    if isinstance(x, jax.Array):
        return jnp.asarray(x, dtype)
    return jax.device_put(np.asarray(x, dtype))


def take_columns(arrays, rows, fills, *, images: bool = False) -> tuple:
    """``x[..., rows]`` of each of `arrays`, its fill (one per array) where a row is
    negative (padding). `rows`: concrete integers. `images=True`: each array is an image
    ``(height, width, c)``, read as its pixels' columns ``(c, height * width)``.

    One compiled program for all of them: called eagerly, the gather and the select of
    each array would compile one apiece."""
    rows = np.asarray(rows)
    valid = rows >= 0
    return _take_columns(tuple(arrays), np.where(valid, rows, 0), valid, tuple(fills), images)


@quick_jit(static_argnums=(3, 4))
def _take_columns(arrays, idx, keep, fills, images):
    if images:
        arrays = [x.reshape(-1, x.shape[-1]).T for x in arrays]
    return tuple(jnp.where(keep, x[..., idx], jnp.asarray(f, x.dtype)) for x, f in zip(arrays, fills))


def fold_any(bs: Bool[Array, "m ..."] | list) -> Bool[Array, "..."]:
    """``jnp.any(bs, 0)`` as a fold (over the leading axis or a list)."""
    out = bs[0]
    for i in range(1, len(bs)):
        out = out | bs[i]
    return out


def _stored(x: Shaped[Array, "..."], neutral) -> Shaped[Array, "..."]:
    """`x` through a reduction with a neutral partner (x itself, bit for bit)."""
    pair = jnp.stack([x, jnp.full_like(x, neutral)], axis=-1)
    if x.dtype == bool:
        return jnp.any(pair, axis=-1)
    return jnp.sum(pair, axis=-1) if neutral == 0 else jnp.max(pair, axis=-1)


@jax.custom_jvp
def materialise(x: Shaped[Array, "..."]) -> Shaped[Array, "..."]:
    """`x`, computed once and stored, inside a larger program.

    Under an outer `jax.jit` the geometry pass's programs are inlined into one, and
    XLA's CPU fusion then pulls every element-wise producer into the consumers that
    read it, recomputing the whole chain per use (hundreds of times slower for three
    spheres on a plane; `benchmarks/grad_speed.py`, the `jit(render)` rows). XLA never fuses a reduction into its consumers, so a
    maximum of `x` and the lowest value of its type stores `x` (the same bits: NaN, -0
    and -inf included). Derivatives pass through unchanged.
    """
    if x.dtype == bool:
        return _stored(x, False)
    if jnp.issubdtype(x.dtype, jnp.integer):
        return _stored(x, jnp.iinfo(x.dtype).min)
    return _stored(x, -jnp.inf)


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        return materialise(x), dx
    return materialise(x), _stored(dx, 0)  # linear: a sum with zeros, transposable
