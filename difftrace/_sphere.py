"""The sphere: one object kind (see `AbstractObject` for what a kind answers)."""

from typing import ClassVar

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._scene import AbstractObject, ArrayLike, Material, _scalar, _vec3, register
from ._validate import _finite, _positive, is_concrete

__all__ = ["Sphere"]


@register
class Sphere(AbstractObject):
    """A sphere of `radius` around `center`."""

    center: Float[Array, "3"] = eqx.field(converter=_vec3)
    radius: Float[Array, ""] = eqx.field(converter=_scalar)
    material: Material
    kind: ClassVar[str] = "sphere"
    json_fields: ClassVar[dict[str, str]] = {"center": "vector", "radius": "number"}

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
        if not is_concrete((self, eye)):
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
