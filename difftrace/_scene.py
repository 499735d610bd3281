"""The scene: camera, objects with materials, lights, ambient light, background.

Every number is an array leaf of the pytree (differentiable, never recompiles); counts,
image size and object kinds are structure (a different value compiles a new program).
Directions and positions are world-space; colours and intensities are linear RGB.
"""

import abc
import math
import numbers
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike as _ArrayLike, Float

from ._errors import SceneError, named, shown
from ._ops import select_rows
from ._texture import Texture

__all__ = [
    "Material",
    "AbstractObject",
    "OBJECT_KINDS",
    "register",
    "AbstractLight",
    "PointLight",
    "DirectionalLight",
    "Camera",
    "Scene",
]


#: What the constructors accept for a number or a vector: arrays, scalars, and sequences.
ArrayLike = _ArrayLike | Sequence[float] | Sequence[int]


#: The fields of an object or a light that only shading reads (what shades an object, how
#: bright a light is); the others place them.
SHADING_FIELDS = ("material", "intensity")


def float_dtype(x) -> np.dtype:
    """The dtype `_float` gives `x`: its own where it is a float array (not weakly
    typed), else the default float dtype; read without converting `x`."""
    dtype = getattr(x, "dtype", None)
    if dtype is None or not jnp.issubdtype(dtype, jnp.inexact) or getattr(x, "weak_type", False):
        return np.dtype(jnp.result_type(float))
    return np.dtype(jax.dtypes.canonicalize_dtype(dtype))


def _float(x: ArrayLike) -> Array:
    """An inexact array: keeps a float dtype given, else the default float dtype."""
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise ValueError(f"expected real numbers, got complex values ({x.dtype})")
    dtype = float_dtype(x)
    return x.astype(dtype) if x.dtype != dtype or getattr(x, "weak_type", False) else x


def _scalar(x: ArrayLike) -> Float[Array, ""]:
    x = _float(x)
    if x.shape != ():
        raise ValueError(f"expected a scalar, got shape {x.shape}")
    return x


def _vec3(x: ArrayLike) -> Float[Array, "3"]:
    x = _float(x)
    if x.shape != (3,):
        raise ValueError(f"expected 3 components, got shape {x.shape}")
    return x


def _rgb(x: ArrayLike) -> Float[Array, "3"]:
    """An RGB triple; a scalar means grey (the same value in every channel)."""
    x = _float(x)
    if x.shape == ():
        x = jnp.broadcast_to(x, (3,))
    if x.shape != (3,):
        raise ValueError(f"expected an RGB triple or a scalar, got shape {x.shape}")
    return x


def _rgb_or_texture(x) -> Float[Array, "3"] | Texture:
    if isinstance(x, Texture):
        if x.channels != 3:
            raise ValueError(f"a ci texture needs RGB texels, shape (height, width, 3), got {x.values.shape}")
        return x
    return _rgb(x)


def _scalar_or_texture(x) -> Float[Array, ""] | Texture:
    if isinstance(x, Texture):
        if x.channels != 1:
            raise ValueError(
                f"a cs or es texture needs one value a texel, shape (height, width), got {x.values.shape}"
            )
        return x
    return _scalar(x)


class Material(eqx.Module):
    """The surface coefficients of the brightness equation.

    - `ci`: coefficient of incident (diffuse) reflection, RGB, each in [0, 1].
    - `cs`: coefficient of specular reflection, a scalar in [0, 1].
    - `es`: specular exponent, > 0 (typically 8 to 50).

    Each may be a `Texture` instead (RGB texels for `ci`, one value a texel for `cs` and
    `es`), which varies it over the object's surface.
    """

    ci: Float[Array, "3"] | Texture = eqx.field(converter=named(_rgb_or_texture, "Material.ci"))
    cs: Float[Array, ""] | Texture = eqx.field(converter=named(_scalar_or_texture, "Material.cs"))
    es: Float[Array, ""] | Texture = eqx.field(converter=named(_scalar_or_texture, "Material.es"))

    @property
    def textures(self) -> tuple[str, ...]:
        """The names of the coefficients given as a `Texture`."""
        return tuple(k for k in ("ci", "cs", "es") if isinstance(getattr(self, k), Texture))

    def __init__(
        self, ci: ArrayLike | Texture = 0.8, cs: ArrayLike | Texture = 0.0, es: ArrayLike | Texture = 16.0
    ):
        self.ci = ci
        self.cs = cs
        self.es = es


class AbstractObject(eqx.Module):
    """A surface with a material: what every object kind answers.

    A kind is one module (`_sphere.py`, `_plane.py`, `_mesh.py`) with a final subclass, added to
    `OBJECT_KINDS` by `register`. Validation, the scene file, the effects decision and
    the geometry pass ask the kind (the methods below, `json_fields`); none of them
    names one.
    """

    material: eqx.AbstractVar[Material]
    #: The object's type name in scene files.
    kind: ClassVar[str]
    #: Its fields in scene files besides the material: name -> "vector" or "number", in
    #: the order of the constructor's arguments.
    json_fields: ClassVar[dict[str, str]]
    #: Those of `json_fields` a scene file may leave out (read as None: the constructor's
    #: default).
    json_optional: ClassVar[tuple[str, ...]] = ()
    #: Further keys of its scene-file entry, which `from_json` reads and `extra_json`
    #: writes (a mesh's vertices, faces or file).
    json_keys: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def from_json(cls, fields: list, extra: dict, path: str, material: Material, *, base: str, dtype):
        """The object of a scene-file entry at `path`: `fields` are its `json_fields`
        read (arrays of `dtype`, in order), `extra` the entry's `json_keys` present,
        `base` the folder file names are relative to."""
        return cls(*fields, material)

    def extra_json(self) -> dict:
        """The `json_keys` entries of the object's scene-file entry."""
        return {}

    @abc.abstractmethod
    def check(self, path: str) -> None:
        """Raise `SceneError` naming ``path.field`` and the value for a bad value of the
        kind's own fields (the material is checked for every kind alike)."""

    @abc.abstractmethod
    def may_shadow_itself(self, eye) -> bool:
        """Whether the object may stand between a visible point of its own and a light,
        seen from `eye` (True where its numbers are traced and it could)."""

    #: Whether the shading normal jumps across edges inside the object (a flat mesh's
    #: creases): edge-adaptive sampling then refines the pixels where it does.
    facetted: ClassVar[bool] = False

    #: Why `may_shadow_itself` said it may, in words (for `difftrace.effects`).
    self_shadow_why: ClassVar[str] = "may shadow its own inside (the eye may be in it)"

    @abc.abstractmethod
    def hides_what_it_could_shadow(self, light, eye) -> bool:
        """True where every point the object could shadow from `light` is hidden from
        `eye` (so its shadow rays can be left out)."""

    @abc.abstractmethod
    def cannot_occlude(self, receiver: "AbstractObject", light) -> bool:
        """True where the object provably never stands between `receiver` and `light`."""

    @abc.abstractmethod
    def bounding_sphere(self):
        """``(centre, radius)`` (numpy) of a sphere containing the object, or None where it
        is unbounded; only called with concrete numbers."""

    # The geometry pass. Rays are structure-of-arrays (3-vector fields, see `_vec`); a
    # kind's objects are stacked (`pack`: arrays with the object axis last), and the
    # functions below take one object's slice of them (``params``), so the same code
    # serves one object or, under `jax.vmap`, all of a kind. "No hit" is ``inf``.

    #: Where the kind's objects come in the geometry pass's stacked order (of two
    #: equally near hits, the earlier counts).
    trace_order: ClassVar[int]

    @staticmethod
    @abc.abstractmethod
    def pack(objects) -> tuple:
        """The geometry of `objects` (all of this kind) as arrays, the object axis last."""

    @staticmethod
    @abc.abstractmethod
    def distance(params, origin, direction):
        """Distance along each ray (unit `direction`) to its first crossing of the object
        ahead of `origin`, ``inf`` where there is none."""

    @staticmethod
    @abc.abstractmethod
    def blocks(params, origin, delta, bounded: bool):
        """Whether the object meets ``origin + s*delta`` for ``0 < s < 1`` (``s > 0`` where
        not `bounded`): a shadow segment, `delta` not normalised."""

    #: Whether a hit names a primitive of the object (a mesh's triangle): such a kind
    #: implements `hit`, and its normals are found from the primitive hit.
    primitives: ClassVar[bool] = False

    #: Whether `blocks` costs less for segments that start at infinity (it culls them:
    #: a large mesh's host engine does): the geometry pass then starts there the shadow
    #: rays that cannot matter (from samples that miss, or face away from the light),
    #: for every kind it tests them against; their answers are masked, whatever they are.
    culls_idle_rays: ClassVar[bool] = False

    #: Whether the kind's geometry programs may call back into Python (a large mesh's
    #: host engine, through `jax.pure_callback`): a trace computed with such a kind waits
    #: for its programs before it returns, since a callback that starts while the
    #: interpreter finalises aborts the process.
    calls_the_host: ClassVar[bool] = False

    @classmethod
    def hit(cls, params, origin, direction):
        """``(distance, primitive)``: `distance` and, per ray, the index of the primitive
        hit (int32; 0 where none is, and for kinds without primitives)."""
        t = cls.distance(params, origin, direction)
        return t, jnp.zeros(t.shape, jnp.int32)

    @classmethod
    def surface_normal(cls, params, which, primitive, position, direction, eye):
        """The unit shading normal, turned towards `eye` (every primary ray starts there),
        at hit points `position` of rays `direction` (3-vector fields) that hit this
        kind's stacked object `which` (an index into the stacked objects; samples with
        another are ignored), primitive `primitive` (see `hit`). By default: the hit
        object's rows of `normal_table`, then `shading_normal`."""
        return cls.shading_normal(select_rows(which, cls.normal_table(params, eye)), position)

    @staticmethod
    def normal_table(params, eye):
        """Per stacked object, the rows (``(r, objects)``) its shading normal is computed
        from at a hit (`shading_normal`), turned towards `eye`: for kinds whose normal is
        a function of the hit point and a few numbers per object."""
        raise NotImplementedError

    @staticmethod
    def shading_normal(rows, position):
        """The unit shading normal at hit points `position` from the hit object's rows of
        `normal_table` (a tuple of per-sample arrays)."""
        raise NotImplementedError

    #: Whether the kind maps texture coordinates onto its surface, and how they wrap:
    #: ``(u periodic, v periodic)`` (see `difftrace.Texture`); None where it maps none
    #: (a `Texture` on it is refused where the scene is checked).
    texture_wrap: ClassVar[tuple[bool, bool] | None] = None

    @classmethod
    def texcoords(cls, params, which, primitive, position):
        """``(u, v)``: the texture coordinates at hit points `position` (a 3-vector field)
        of the samples that hit this kind's stacked object `which`, primitive
        `primitive` (as for `surface_normal`; samples with another object are ignored).
        By default: the hit object's rows of `texture_table`, then `texture_map`."""
        return cls.texture_map(select_rows(which, cls.texture_table(params)), position)

    @staticmethod
    def texture_table(params):
        """Per stacked object, the rows (``(r, objects)``) its texture coordinates are
        computed from at a hit (`texture_map`)."""
        raise NotImplementedError

    @staticmethod
    def texture_map(rows, position):
        """``(u, v)`` at hit points `position` from the hit object's rows of
        `texture_table`."""
        raise NotImplementedError


#: The object kinds difftrace renders, by their type names in scene files (see `register`).
OBJECT_KINDS: dict[str, type] = {}


def register(kind: type) -> type:
    """Add an `AbstractObject` subclass to `OBJECT_KINDS` (its module does, on import)."""
    if not (isinstance(kind, type) and issubclass(kind, AbstractObject)):
        raise TypeError(f"an object kind must subclass AbstractObject, got {kind!r}")
    OBJECT_KINDS[kind.kind] = kind
    return kind


class AbstractLight(eqx.Module):
    """A light source with an RGB `intensity`. Concrete: `PointLight`, `DirectionalLight`."""

    intensity: eqx.AbstractVar[Float[Array, "3"]]

    @property
    @abc.abstractmethod
    def kind(self) -> str:
        """The light's type name in scene files."""


class PointLight(AbstractLight):
    """A point light at `position` with RGB `intensity` (no distance falloff: the 1987 equation has none)."""

    position: Float[Array, "3"] = eqx.field(converter=named(_vec3, "PointLight.position"))
    intensity: Float[Array, "3"] = eqx.field(converter=named(_rgb, "PointLight.intensity"))

    def __init__(self, position: ArrayLike, intensity: ArrayLike = 1.0):
        self.position = position
        self.intensity = intensity

    @property
    def kind(self) -> str:
        return "point"


class DirectionalLight(AbstractLight):
    """A light at infinity. `direction` is the way the light *travels* (from the light
    into the scene, e.g. ``(0, -1, 0)`` for light falling straight down), as in Mitsuba;
    the unit vector towards the light is ``L = -direction / |direction|``.
    """

    direction: Float[Array, "3"] = eqx.field(converter=named(_vec3, "DirectionalLight.direction"))
    intensity: Float[Array, "3"] = eqx.field(converter=named(_rgb, "DirectionalLight.intensity"))

    def __init__(self, direction: ArrayLike, intensity: ArrayLike = 1.0):
        self.direction = direction
        self.intensity = intensity

    @property
    def kind(self) -> str:
        return "directional"


#: The light kinds difftrace renders (final classes). Anything else in a scene, object or
#: light, is refused where the scene is built, checked, decided or traced.
LIGHT_KINDS: tuple[type, ...] = (PointLight, DirectionalLight)


def one_of(names) -> str:
    """``"a, b or c"``: `names` (strings) sorted, in words."""
    names = sorted(names)
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def kind_error(where: str, x, kinds) -> str:
    """``where`` is a ``type(x)``, which is not one of `kinds` (classes): the message."""
    names = one_of(k.__name__ for k in kinds)
    return f"{where} must be a {names}, got {type(x).__name__} (difftrace renders no other kind)"


def unknown_kind(objects, lights=()) -> str | None:
    """The message for the first object or light of no known kind, None if there is none
    (each caller raises it as its own error type)."""
    for group, xs, kinds in (("objects", objects, OBJECT_KINDS.values()), ("lights", lights, LIGHT_KINDS)):
        for i, x in enumerate(xs):
            if type(x) not in kinds:
                return kind_error(f"{group}[{i}]", x, kinds)
    return None


def cast_floats(tree, dtype):
    """`tree` with every floating array leaf cast to `dtype`."""
    return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def _pixels(x, where: str) -> int:
    """An image size: an integer (a float with no fraction, 64.0, too); `SceneError` otherwise."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real) or not math.isfinite(x) or x != int(x):
        raise SceneError(f"{where} must be a whole number of pixels, got {shown(x)}")
    return int(x)


class Camera(eqx.Module):
    """A pinhole camera at `eye` looking at `look_at`, `up` giving the image's up side.

    `fov` is the vertical field of view in degrees; `width` and `height` are the image size
    in pixels (static: a new size compiles a new program). Pixel (row 0, column 0) is the
    top-left corner of the image.
    """

    eye: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Camera.eye"))
    look_at: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Camera.look_at"))
    up: Float[Array, "3"] = eqx.field(converter=named(_vec3, "Camera.up"))
    fov: Float[Array, ""] = eqx.field(converter=named(_scalar, "Camera.fov"))
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(
        self,
        eye: ArrayLike = (0.0, 0.0, -5.0),
        look_at: ArrayLike = (0.0, 0.0, 0.0),
        up: ArrayLike = (0.0, 1.0, 0.0),
        fov: ArrayLike = 40.0,
        width: int = 64,
        height: int = 64,
    ):
        self.eye = eye
        self.look_at = look_at
        self.up = up
        self.fov = fov
        self.width = _pixels(width, "Camera.width")
        self.height = _pixels(height, "Camera.height")


class Scene(eqx.Module):
    """Everything `difftrace.render` needs.

    - `camera`: a `Camera`.
    - `objects`: a tuple of objects (`Sphere`, `Plane`, `Mesh`: `OBJECT_KINDS`); an object's id is
      its index here.
    - `lights`: a tuple of `PointLight` and `DirectionalLight`.
    - `ambient`: the ambient light A (RGB, or a scalar for grey). Never shadowed.
    - `background`: the value of pixels whose ray hits nothing (linear RGB).
    """

    camera: Camera
    objects: tuple[AbstractObject, ...]
    lights: tuple[AbstractLight, ...]
    ambient: Float[Array, "3"] = eqx.field(converter=named(_rgb, "Scene.ambient"))
    background: Float[Array, "3"] = eqx.field(converter=named(_rgb, "Scene.background"))

    def __init__(
        self,
        camera: Camera,
        objects=(),
        lights=(),
        ambient: ArrayLike = 0.0,
        background: ArrayLike = 0.0,
    ):
        self.camera = camera
        self.objects = tuple(objects)
        self.lights = tuple(lights)
        self.ambient = ambient
        self.background = background
        why = unknown_kind(self.objects, self.lights)
        if why is not None:
            raise TypeError(why)

    @property
    def dtype(self):
        """The floating dtype of the scene's numbers (that of the camera's eye)."""
        return self.camera.eye.dtype

    def astype(self, dtype) -> "Scene":
        """This scene with every floating leaf cast to `dtype` (float32 or float64)."""
        return cast_floats(self, dtype)

    def with_materials(self, materials) -> "Scene":
        """This scene with `materials` (one `Material` per object, in order)."""
        materials = tuple(materials)
        if len(materials) != len(self.objects):
            raise ValueError(f"with_materials needs {len(self.objects)} materials, got {len(materials)}")
        return eqx.tree_at(lambda s: [o.material for o in s.objects], self, list(materials))
