"""The sphere: one object kind (see `AbstractObject` for what a kind answers)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _vec
from ._errors import named
from ._safe import safe_sqrt
from ._scene import AbstractObject, ArrayLike, Material, _scalar, _vec3, register
from ._validate import _finite, _positive, is_placed

__all__ = ["Sphere", "ray_sphere", "sphere_blocks"]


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
    # The discriminant b^2 - (oc.oc - r^2) as r^2 minus the squared distance from the
    # centre to the ray (the same number): the textbook form loses what the sphere's
    # size is of its distance squared to cancellation.
    f = _vec.sub(oc, _vec.scale(d, b))
    disc = radius * radius - _vec.dot(f, f)
    s = safe_sqrt(disc)
    t0 = -b - s
    t1 = -b + s
    inf = jnp.full_like(t0, jnp.inf)
    t = jnp.where(t0 > 0, t0, jnp.where(t1 > 0, t1, inf))
    return jnp.where(disc >= 0, t, inf)


def sphere_blocks(
    origin: _vec.Vec3, delta: _vec.Vec3, center: Float[Array, "3"], radius: Float[Array, ""], bounded: bool
) -> Bool[Array, "..."]:
    """Whether the sphere meets ``origin + s*delta`` for ``0 < s < 1`` (a shadow ray to a
    point light, `delta` not normalised), or for ``s > 0`` where not `bounded` (towards a
    directional light). The test of `ray_sphere` (crossings ``s0 <= s1``; the first
    ahead counts) on the unnormalised ray, with the distances kept multiplied by
    ``delta.delta``: no division and no normalisation. Not differentiable (visibility
    is discrete)."""
    oc = _vec.sub(_vec.split(origin), _vec.split(center))
    a = _vec.dot(delta, delta)
    b = _vec.dot(delta, oc)
    disc = b * b - a * (_vec.dot(oc, oc) - radius * radius)
    s = jnp.sqrt(jnp.maximum(disc, 0))
    s0, s1 = -b - s, -b + s  # a times the crossings' s
    first = jnp.where(s0 > 0, s0, s1)
    ahead = first > 0
    return (disc >= 0) & (ahead & (first < a) if bounded else ahead)


@register
class Sphere(AbstractObject):
    """A sphere of `radius` around `center`."""

    center: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Sphere.center"))
    radius: Float[Array, ""] = eqx.field(converter=named(_scalar, "Sphere.radius"))
    material: Material
    kind: ClassVar[str] = "sphere"
    json_fields: ClassVar[dict[str, str]] = {"center": "vector", "radius": "number"}
    trace_order: ClassVar[int] = 0

    def __init__(self, center: ArrayLike, radius: ArrayLike, material: Material | None = None):
        self.center = center
        self.radius = radius
        self.material = Material() if material is None else material

    def check(self, path: str) -> None:
        _finite(f"{path}.center", self.center)
        _positive(f"{path}.radius", self.radius)

    def may_shadow_itself(self, eye) -> bool:
        """Convex: seen from outside, a lit point's segment to the light leaves it; with
        the eye inside, it shadows its own inside from every light outside it."""
        if not is_placed(self, eye):
            return True
        oc = np.asarray(eye, np.float64) - np.asarray(self.center, np.float64)
        r = float(self.radius)
        return float(np.dot(oc, oc)) <= r * r * (1 + 1e-6)

    def hides_what_it_could_shadow(self, light, eye) -> bool:
        return False

    def cannot_occlude(self, receiver: AbstractObject, light) -> bool:
        return False

    def bounding_sphere(self):
        return np.asarray(self.center, np.float64), float(self.radius)

    @staticmethod
    def pack(objects) -> tuple:
        return jnp.stack([o.center for o in objects], axis=-1), jnp.stack([o.radius for o in objects])

    @staticmethod
    def distance(params, origin, direction):
        return ray_sphere(origin, direction, *params)

    @staticmethod
    def blocks(params, origin, delta, bounded: bool):
        return sphere_blocks(origin, delta, *params, bounded)

    @staticmethod
    def normal_table(params, eye):
        """The centre and a signed 1/radius: the outward normal faces the eye at the first
        crossing ahead of it unless the eye is inside (then every hit is an exit)."""
        center, radius = params
        from_centre = _vec.sub(_vec.split(eye), _vec.split(center))
        inside = _vec.dot(from_centre, from_centre) < radius * radius
        inv_radius = jnp.where(inside, -1, 1).astype(radius.dtype) * (1 / radius)
        return jnp.concatenate([center, inv_radius[None]])

    @staticmethod
    def shading_normal(rows, position):
        return _vec.scale(_vec.sub(position, rows[:3]), rows[3])

    #: Longitude wraps around; latitude stops at the poles.
    texture_wrap: ClassVar[tuple[bool, bool]] = (True, False)

    @staticmethod
    def texture_table(params):
        center, radius = params
        return jnp.concatenate([center, (1 / radius)[None]])

    @staticmethod
    def texture_map(rows, position):
        """Longitude and latitude of the hit seen from the centre: ``u = 1/2 +
        atan2(x, -z) / 2 pi`` (0.5 where the sphere faces -z, increasing towards +x),
        ``v = acos(y) / pi`` (0 at the pole at +y)."""
        x, y, z = _vec.scale(_vec.sub(position, rows[:3]), rows[3])
        u = 0.5 + jnp.arctan2(x, -z) * (0.5 / np.pi)
        v = jnp.arccos(jnp.clip(y, -1, 1)) * (1 / np.pi)
        return u, v
