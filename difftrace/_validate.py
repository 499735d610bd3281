"""Checks of a scene's values, with messages that name the field path and the value.

Run at the boundary (loading a file, `render` on concrete values), never inside `jit`;
`check_leaves` reads only types and shapes, and runs on traced scenes too.
"""

import dataclasses

import equinox as eqx
import jax
import numpy as np

from ._errors import SceneError, _is_array, shape_of as _shape, shown as _shown
from ._scene import (
    OBJECT_KINDS,
    SHADING_FIELDS,
    DirectionalLight,
    PointLight,
    Scene,
    _rgb,
    _rgb_or_texture,
    _scalar,
    _scalar_or_texture,
    _vec3,
    unknown_kind,
)
from ._texture import Texture, _values

__all__ = ["SceneError", "check_leaves", "check_scene"]


def _fmt(x) -> str:
    x = np.asarray(x)
    if x.ndim == 0:
        return repr(float(x)) if np.issubdtype(x.dtype, np.floating) else repr(x.item())
    return "[" + ", ".join(_fmt(v) for v in x) + "]"


def _finite(path, x):
    if not np.all(np.isfinite(np.asarray(x, np.float64))):
        raise SceneError(f"{path} must be finite, got {_fmt(x)}")


def _range(path, x, lo, hi):
    _finite(path, x)
    a = np.asarray(x, np.float64)
    if np.any(a < lo) or np.any(a > hi):
        raise SceneError(f"{path} must lie in [{lo}, {hi}], got {_fmt(x)}")


def _positive(path, x):
    _finite(path, x)
    if np.any(np.asarray(x, np.float64) <= 0):
        raise SceneError(f"{path} must be > 0, got {_fmt(x)}")


def _nonneg(path, x):
    _finite(path, x)
    if np.any(np.asarray(x, np.float64) < 0):
        raise SceneError(f"{path} must be >= 0, got {_fmt(x)}")


def _nonzero_vec(path, x):
    _finite(path, x)
    if not np.any(np.asarray(x, np.float64) != 0):
        raise SceneError(f"{path} must not be the zero vector, got {_fmt(x)}")


def _coefficient(path, x, check, *bounds):
    """`check` of a material coefficient; for a `Texture`, of each texel, the first bad
    one named by its row and column."""
    if not isinstance(x, Texture):
        return check(path, x, *bounds)
    values = np.asarray(x.values, np.float64)
    ok = np.isfinite(values)
    if check is _range:
        ok &= (values >= bounds[0]) & (values <= bounds[1])
    elif check is _positive:
        ok &= values > 0
    bad = np.argwhere(~(ok if ok.ndim == 2 else ok.all(axis=-1)))
    if bad.size:
        i, j = bad[0]
        check(f"{path}.values[{i}, {j}]", values[i, j], *bounds)


# What each converting field holds once its constructor has run: (shapes, in words).
_HOLDS = {
    _scalar: ({()}, "a scalar array, shape ()"),
    _scalar_or_texture: ({()}, "a scalar array, shape (), or a Texture"),
    _vec3: ({(3,)}, "an array of 3 components, shape (3,)"),
    _rgb: ({(3,)}, "an RGB array, shape (3,)"),
    _rgb_or_texture: ({(3,)}, "an RGB array, shape (3,), or a Texture"),
}


_checked: dict = {}  # (structure, leaf shapes) of scenes that passed, the first seen first out


def check_leaves(scene: Scene, flat=None) -> None:
    """Raise `SceneError` where a field holds what its constructor would not have made:
    a Python number or list, or an array of another shape. Values put in with
    `eqx.tree_at` skip the constructors' conversions (a number to an array, a grey
    scalar to an RGB triple); this names the field, the value and what to write
    instead. Reads only types and shapes, so it also runs on traced scenes; a structure
    and shapes that passed are remembered (`flat`: the scene flattened, if at hand)."""
    leaves, treedef = jax.tree.flatten(scene) if flat is None else flat
    key = (treedef, tuple(getattr(x, "shape", None) for x in leaves))
    if key in _checked:
        return
    _check_module(scene, "")
    _checked[key] = None
    if len(_checked) > 64:
        del _checked[next(iter(_checked))]


def _check_module(module, path: str) -> None:
    for f in dataclasses.fields(module):
        if f.metadata.get("static"):
            continue
        name, value = f.name, getattr(module, f.name)
        conv = getattr(f.metadata.get("converter"), "base", f.metadata.get("converter"))  # see `named`
        if conv in _HOLDS:
            if _is_array(value) and value.shape in _HOLDS[conv][0]:
                continue
            if isinstance(value, Texture) and conv in (_rgb_or_texture, _scalar_or_texture):
                _check_module(value, f"{path}{name}.")
                continue
            _refuse(f"{path}{name}", value, conv)
        elif conv is _values:
            if not _is_array(value) or len(_shape(value)) not in (2, 3):
                raise SceneError(f"{path}{name} must be an array of shape (height, width[, 3]), got {_shown(value)}")
        elif isinstance(value, eqx.Module):
            _check_module(value, f"{path}{name}.")
        elif isinstance(value, (list, tuple)) and name in ("objects", "lights"):
            for i, v in enumerate(value):
                if isinstance(v, eqx.Module):
                    _check_module(v, f"{path}{name}[{i}].")


def _refuse(where: str, value, conv) -> None:
    shapes, words = _HOLDS[conv]
    shape = _shape(value)
    hint = ""
    if shape in shapes:
        hint = f": give jnp.asarray({value!r})"
    elif shape == () and (3,) in shapes:
        hint = ": a grey value is jnp.full(3, value)"
    raise SceneError(
        f"{where} must be {words}, got {_shown(value)} (eqx.tree_at puts values in as given, "
        f"without the constructor's conversion{hint})"
    )


def is_concrete(tree) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def is_placed(*things) -> bool:
    """Whether what places `things` (objects, lights, points) is concrete: every leaf but
    an object's material and a light's intensity. The effects decision's geometric rules
    ask this, so that a traced material (under `jax.grad`) keeps the pruning its
    concrete geometry allows."""
    kept = [
        [getattr(t, f.name) for f in dataclasses.fields(t) if f.name not in SHADING_FIELDS]
        if dataclasses.is_dataclass(t)
        else t
        for t in things
    ]
    return is_concrete(kept)


def check_scene(scene: Scene) -> Scene:
    """Raise `SceneError` for the first bad value in `scene`; return it unchanged if fine."""
    check_leaves(scene)
    original = scene
    scene = jax.device_get(scene)  # one transfer of every leaf, then plain numpy
    cam = scene.camera
    for name in ("width", "height"):
        v = getattr(cam, name)
        if v < 1:
            raise SceneError(f"camera.{name} must be >= 1, got {v}")
    _finite("camera.eye", cam.eye)
    _finite("camera.look_at", cam.look_at)
    _nonzero_vec("camera.up", cam.up)
    _finite("camera.fov", cam.fov)
    fov = float(cam.fov)
    if not 0 < fov < 180:
        raise SceneError(f"camera.fov must lie in (0, 180) degrees, got {fov!r}")
    forward = np.asarray(cam.look_at, np.float64) - np.asarray(cam.eye, np.float64)
    if not np.any(forward != 0):
        raise SceneError(f"camera.look_at must differ from camera.eye, got {_fmt(cam.look_at)}")
    if np.linalg.norm(np.cross(forward, np.asarray(cam.up, np.float64))) == 0:
        raise SceneError(f"camera.up must not be parallel to the view direction, got {_fmt(cam.up)}")
    why = unknown_kind(scene.objects, scene.lights)  # put in past the constructor (`eqx.tree_at`)
    if why is not None:
        raise SceneError(why)
    for i, o in enumerate(scene.objects):
        p = f"objects[{i}]"
        o.check(p)  # the kind's own fields
        m = o.material
        if m.textures and o.texture_wrap is None:
            raise SceneError(
                f"{p}.material.{m.textures[0]} is a Texture, but a {o.kind} maps no texture coordinates "
                f"(the kinds that do: {', '.join(sorted(k for k, c in OBJECT_KINDS.items() if c.texture_wrap))})"
            )
        _coefficient(f"{p}.material.ci", m.ci, _range, 0, 1)
        _coefficient(f"{p}.material.cs", m.cs, _range, 0, 1)
        _coefficient(f"{p}.material.es", m.es, _positive)
    for k, light in enumerate(scene.lights):
        p = f"lights[{k}]"
        if isinstance(light, PointLight):
            _finite(f"{p}.position", light.position)
        elif isinstance(light, DirectionalLight):
            _nonzero_vec(f"{p}.direction", light.direction)
        _nonneg(f"{p}.intensity", light.intensity)
    _nonneg("ambient", scene.ambient)
    _finite("background", scene.background)
    return original
