"""The plane: one object kind (see `AbstractObject` for what a kind answers)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _vec
from ._errors import named
from ._safe import safe_divide, safe_normalise
from ._scene import AbstractObject, ArrayLike, Material, PointLight, _vec3, register
from ._validate import _finite, _nonzero_vec, is_concrete, is_placed

__all__ = ["Plane", "plane_blocks", "ray_plane"]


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


def plane_blocks(
    origin: _vec.Vec3, delta: _vec.Vec3, point: Float[Array, "3"], normal: Float[Array, "3"], bounded: bool
) -> Bool[Array, "..."]:
    """`sphere_blocks` for a plane: the crossing ``s = num/denom`` lies in ``(0, 1)``
    (``s > 0`` where not `bounded`), tested on the signs without dividing."""
    n = _vec.split(normal)
    denom = _vec.dot(delta, n)
    num = _vec.dot(_vec.sub(_vec.split(point), _vec.split(origin)), n)
    if not bounded:
        return ((num > 0) & (denom > 0)) | ((num < 0) & (denom < 0))
    return ((num > 0) & (denom > num)) | ((num < 0) & (denom < num))


_normal = named(_vec3, "Plane.normal")  # the field's converter; the default axes need it first


@register
class Plane(AbstractObject):
    """The infinite plane through `point` with normal `normal` (any length but 0).

    Planes are two-sided: the shading normal is turned towards the eye.

    `u_axis`, `v_axis`: where a `Texture` lies on the plane: the texture coordinates of
    a point ``p`` are ``u = (p - point).u_axis``, ``v = (p - point).v_axis``, so the
    texture's corner is at `point`, and an axis of length ``1/s`` makes one tile ``s``
    long (the texture repeats). Default: unit axes in the plane with
    ``u_axis x v_axis`` along the normal, `u_axis` horizontal unless the normal is
    near the z axis (a floor of normal +y: ``u`` along +x, ``v`` along -z; a wall of
    normal -z: ``u`` along +x, ``v`` along -y), computed from the normal given here.
    """

    point: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Plane.point"))
    normal: Float[Array, "3"] = eqx.field(converter=_normal)
    material: Material
    u_axis: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Plane.u_axis"))
    v_axis: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Plane.v_axis"))
    kind: ClassVar[str] = "plane"
    json_fields: ClassVar[dict[str, str]] = {
        "point": "vector",
        "normal": "vector",
        "u_axis": "vector",
        "v_axis": "vector",
    }
    json_optional: ClassVar[tuple[str, ...]] = ("u_axis", "v_axis")
    trace_order: ClassVar[int] = 1

    def __init__(
        self,
        point: ArrayLike,
        normal: ArrayLike,
        material: Material | None = None,
        u_axis: ArrayLike | None = None,
        v_axis: ArrayLike | None = None,
    ):
        self.point = point
        self.normal = normal
        self.material = Material() if material is None else material
        if u_axis is None or v_axis is None:
            du, dv = default_axes(_normal(normal))
            u_axis = du if u_axis is None else u_axis
            v_axis = dv if v_axis is None else v_axis
        self.u_axis = u_axis
        self.v_axis = v_axis

    @classmethod
    def from_json(cls, fields: list, extra: dict, path: str, material: Material, *, base: str, dtype):
        point, normal, u_axis, v_axis = fields
        return cls(point, normal, material, u_axis, v_axis)

    def check(self, path: str) -> None:
        _finite(f"{path}.point", self.point)
        _nonzero_vec(f"{path}.normal", self.normal)
        _finite(f"{path}.u_axis", self.u_axis)
        _finite(f"{path}.v_axis", self.v_axis)

    def _offset(self, x) -> float:
        """Signed distance of point `x` from the plane, along its unit normal."""
        n = np.asarray(self.normal, np.float64)
        return float(
            np.dot(np.asarray(x, np.float64) - np.asarray(self.point, np.float64), n / np.linalg.norm(n))
        )

    def _side_of_light(self, light) -> float:
        """Signed side of the plane on which `light` lies (0: in the plane)."""
        if isinstance(light, PointLight):
            return self._offset(light.position)
        n = np.asarray(self.normal, np.float64)
        return float(-np.dot(np.asarray(light.direction, np.float64), n / np.linalg.norm(n)))

    def may_shadow_itself(self, eye) -> bool:
        return False

    def hides_what_it_could_shadow(self, light, eye) -> bool:
        """The eye and the light strictly on one side: a visible point is on the eye's
        side (a point beyond the plane is hidden by it: every camera ray starts at the
        eye), and the segment from there to a light on that side stays on it."""
        if not is_placed(self, light, eye):
            return False
        return self._side_of_light(light) * self._offset(eye) > 0

    def cannot_occlude(self, receiver: AbstractObject, light) -> bool:
        """A receiver wholly on the light's side: every segment from it to the light stays
        on that side of the plane."""
        if not is_placed(self, receiver, light):
            return False
        bounds = receiver.bounding_sphere()
        if bounds is None:
            return False
        centre, r = bounds
        side, offset = self._side_of_light(light), self._offset(centre)
        return (side > 0 and offset >= r) or (side < 0 and -offset >= r)

    def bounding_sphere(self):
        return None

    @staticmethod
    def pack(objects) -> tuple:
        """The point, the unit normal, and the texture axes."""
        return (
            jnp.stack([o.point for o in objects], axis=-1),
            jnp.stack([safe_normalise(o.normal)[0] for o in objects], axis=-1),
            jnp.stack([jnp.concatenate([o.u_axis, o.v_axis]) for o in objects], axis=-1),
        )

    @staticmethod
    def distance(params, origin, direction):
        return ray_plane(origin, direction, params[0], params[1])

    @staticmethod
    def blocks(params, origin, delta, bounded: bool):
        return plane_blocks(origin, delta, params[0], params[1], bounded)

    @staticmethod
    def normal_table(params, eye):
        """The unit normal, turned to the eye's side (planes are two-sided)."""
        point, normal = params[:2]
        behind = _vec.dot(_vec.sub(_vec.split(eye), _vec.split(point)), _vec.split(normal)) < 0
        return normal * jnp.where(behind, -1, 1).astype(normal.dtype)

    @staticmethod
    def shading_normal(rows, position):
        return rows

    #: The texture repeats along both axes.
    texture_wrap: ClassVar[tuple[bool, bool]] = (True, True)

    @staticmethod
    def texture_table(params):
        return jnp.concatenate([params[0], params[2]])

    @staticmethod
    def texture_map(rows, position):
        rel = _vec.sub(position, rows[:3])
        return _vec.dot(rel, rows[3:6]), _vec.dot(rel, rows[6:9])


def default_axes(normal: Float[Array, "3"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Unit texture axes in the plane of `normal`, ``u x v`` along it: ``u = a x n``
    normalised, ``v = n x u``, with ``a = -z`` unless the normal is near the z axis
    (then ``a = -y``). A concrete normal's axes are computed on the host, in float64
    (a plane is made before any program runs: no device work for it)."""
    if is_concrete(normal):
        n = np.asarray(normal, np.float64)
        length = np.linalg.norm(n)
        n = n / length if length > 0 else n
        a = np.array([0.0, -1.0, 0.0]) if abs(n[2]) >= 0.9 else np.array([0.0, 0.0, -1.0])
        u = np.cross(a, n)
        length = np.linalg.norm(u)
        u = u / length if length > 0 else u
        dtype = jnp.asarray(normal).dtype
        return jnp.asarray(u, dtype), jnp.asarray(np.cross(n, u), dtype)
    n = safe_normalise(normal)[0]
    near_z = jnp.abs(n[2]) >= 0.9
    a = jnp.where(near_z, jnp.asarray([0.0, -1.0, 0.0], n.dtype), jnp.asarray([0.0, 0.0, -1.0], n.dtype))
    u = safe_normalise(jnp.cross(a, n))[0]
    return u, jnp.cross(n, u)
