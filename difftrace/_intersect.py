"""Branch-free ray–sphere and ray–plane intersection; "no hit" is ``inf``.

Rays are structure-of-arrays: origins and unit directions as 3-vector fields (a tuple of
component arrays, see `_vec`, or an array with the component axis first, ``(3, ...)``).
An object's parameters are ``(3,)`` arrays and scalars, so the same function serves one
object or, under `jax.vmap`, a stack of them.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _vec
from ._safe import safe_divide, safe_sqrt


def ray_sphere(
    origin: Float[Array, "3 ..."] | _vec.Vec3,
    direction: Float[Array, "3 ..."] | _vec.Vec3,
    center: Float[Array, "3"],
    radius: Float[Array, ""],
) -> Float[Array, "..."]:
    """Distance along each ray to its first crossing of the sphere ahead of the origin.

    ``inf`` where the ray misses or the sphere lies behind; a ray from inside gets the
    exit point. A tangent ray (discriminant 0) has a finite distance and finite gradients.
    """
    d = _vec.split(direction)
    oc = _vec.sub(_vec.split(origin), _vec.split(center))
    b = _vec.dot(d, oc)
    c = _vec.dot(oc, oc) - radius * radius
    disc = b * b - c
    s = safe_sqrt(disc)
    t0 = -b - s
    t1 = -b + s
    inf = jnp.full_like(t0, jnp.inf)
    t = jnp.where(t0 > 0, t0, jnp.where(t1 > 0, t1, inf))
    return jnp.where(disc >= 0, t, inf)


def ray_plane(
    origin: Float[Array, "3 ..."] | _vec.Vec3,
    direction: Float[Array, "3 ..."] | _vec.Vec3,
    point: Float[Array, "3"],
    normal: Float[Array, "3"],
) -> Float[Array, "..."]:
    """Distance along each ray to the plane; ``inf`` if parallel or behind the origin."""
    n = _vec.split(normal)
    denom = _vec.dot(_vec.split(direction), n)
    num = _vec.dot(_vec.sub(_vec.split(point), _vec.split(origin)), n)
    num, denom = jnp.broadcast_arrays(num, denom)
    inf = jnp.full_like(denom, jnp.inf)
    t = safe_divide(num, denom, inf)
    return jnp.where(t > 0, t, inf)


#: The same functions over a stack of objects (parameters with the object axis last).
spheres = jax.vmap(ray_sphere, in_axes=(None, None, 1, 0))
planes = jax.vmap(ray_plane, in_axes=(None, None, 1, 1))
