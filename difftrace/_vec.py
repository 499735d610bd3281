"""3-vectors of the geometry pass as tuples of component arrays ``(x, y, z)``.

Why not one array with a leading axis of 3: XLA's CPU fusion, given a ``(3, n)``
intermediate whose consumers slice out its components, fuses the producer into each
consumer and so recomputes the chain behind it. Through a geometry pass (the nearest
hit, then the hit point, the normal, and N.L, R.E and a shadow ray per light, each
slicing the last) this compounds: a throwaway one-program geometry pass of three
spheres on a plane with two lights, 256 x 256, ran in 54 ms with ``(3, n)``
intermediates and in 2.8 ms with component tuples (same arithmetic, same machine).
Arrays of shape ``(3, ...)`` cross program boundaries (`split` in, `stack` out), where
they are inputs and outputs and slicing them costs nothing.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = ["Vec3", "split", "stack", "add", "sub", "scale", "neg", "dot", "cross", "where", "normalise"]

#: A 3-vector field: three arrays of one shape (or broadcastable, scalars included; numpy
#: arrays on the host, `_embree`).
Vec3 = tuple[Float[ArrayLike, "..."], Float[ArrayLike, "..."], Float[ArrayLike, "..."]]


def split(a: Float[ArrayLike, "3 ..."] | Vec3) -> Vec3:
    """Components of a ``(3, ...)`` array (or of a tuple, unchanged)."""
    if isinstance(a, tuple):
        return a
    a = jnp.asarray(a)
    return a[0], a[1], a[2]


def stack(v: Vec3) -> Float[Array, "3 ..."]:
    """The ``(3, ...)`` array of a 3-vector field (components broadcast to one shape)."""
    return jnp.stack(jnp.broadcast_arrays(*v))


def add(a: Vec3, b: Vec3) -> Vec3:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def sub(a: Vec3, b: Vec3) -> Vec3:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def scale(a: Vec3, s) -> Vec3:
    return a[0] * s, a[1] * s, a[2] * s


def neg(a: Vec3) -> Vec3:
    return -a[0], -a[1], -a[2]


def dot(a: Vec3, b: Vec3) -> Float[ArrayLike, "..."]:
    """Written out (65536 rays: 60x faster than ``jnp.sum(a * b, 0)`` on a ``(3, n)``
    array here)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Vec3, b: Vec3) -> Vec3:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def where(cond: Bool[Array, "..."], a: Vec3, b: Vec3) -> Vec3:
    return tuple(jnp.where(cond, x, y) for x, y in zip(a, b))


def normalise(v: Vec3) -> tuple[Vec3, Float[Array, "..."]]:
    """Unit vector along `v` and its length; the zero vector gives the zero vector and
    length 0, with finite derivatives (the double-where idiom)."""
    n2 = dot(v, v)
    ok = n2 > 0
    n = jnp.sqrt(jnp.where(ok, n2, jnp.ones_like(n2)))
    unit = tuple(jnp.where(ok, x / n, jnp.zeros_like(n)) for x in v)
    return unit, jnp.where(ok, n, jnp.zeros_like(n))
