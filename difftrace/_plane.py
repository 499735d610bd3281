"""The plane: one object kind (see `AbstractObject` for what a kind answers)."""

from typing import ClassVar

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._scene import AbstractObject, ArrayLike, Material, PointLight, _vec3, register
from ._validate import _finite, _nonzero_vec, is_concrete

__all__ = ["Plane"]


@register
class Plane(AbstractObject):
    """The infinite plane through `point` with normal `normal` (any length but 0).

    Planes are two-sided: the shading normal is turned towards the eye.
    """

    point: Float[Array, "3"] = eqx.field(converter=_vec3)
    normal: Float[Array, "3"] = eqx.field(converter=_vec3)
    material: Material
    kind: ClassVar[str] = "plane"
    json_fields: ClassVar[dict[str, str]] = {"point": "vector", "normal": "vector"}

    def __init__(self, point: ArrayLike, normal: ArrayLike, material: Material | None = None):
        self.point = point
        self.normal = normal
        self.material = Material() if material is None else material

    def check(self, path: str) -> None:
        _finite(f"{path}.point", self.point)
        _nonzero_vec(f"{path}.normal", self.normal)

    def _offset(self, x) -> float:
        """Signed distance of point `x` from the plane, along its unit normal."""
        n = np.asarray(self.normal, np.float64)
        return float(np.dot(np.asarray(x, np.float64) - np.asarray(self.point, np.float64), n / np.linalg.norm(n)))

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
        if not is_concrete((self, light, eye)):
            return False
        return self._side_of_light(light) * self._offset(eye) > 0

    def cannot_occlude(self, receiver: AbstractObject, light) -> bool:
        """A receiver wholly on the light's side: every segment from it to the light stays
        on that side of the plane."""
        if not is_concrete((self, receiver, light)):
            return False
        bounds = receiver.bounding_sphere()
        if bounds is None:
            return False
        centre, r = bounds
        side, offset = self._side_of_light(light), self._offset(centre)
        return (side > 0 and offset >= r) or (side < 0 and -offset >= r)

    def bounding_sphere(self):
        return None
