"""The JSON scene format: `load_scene`, `save_scene`, and the dict forms behind them.

The format is documented in ``docs/scene_format.md`` (``difftrace format`` prints it). Loading checks every field and
raises `SceneError` naming the field path and the bad value; saving writes floats in
their shortest exact form, so ``load_scene(save_scene(scene))`` gives the same numbers.
"""

import json
import math
import os
import tempfile

import jax.numpy as jnp
import numpy as np

from ._image import ImageError, check_writable, read_image
from ._ops import device_array
from ._scene import OBJECT_KINDS, Camera, DirectionalLight, Material, PointLight, Scene, one_of, unknown_kind
from ._texture import Texture
from ._validate import SceneError, check_scene

__all__ = ["load_scene", "save_scene", "scene_from_dict", "scene_to_dict"]

FORMAT_VERSION = 1


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _number(d: dict, key: str, path: str, *, default=None):
    if key not in d:
        if default is not None:
            return default
        raise SceneError(f"{path}.{key}: missing key")
    x = d[key]
    if not _is_number(x):
        raise SceneError(f"{path}.{key} must be a number, got {x!r}")
    if not math.isfinite(x):
        raise SceneError(f"{path}.{key} must be finite, got {x!r}")
    return float(x)


def _integer(d: dict, key: str, path: str) -> int:
    if key not in d:
        raise SceneError(f"{path}.{key}: missing key")
    x = d[key]
    if isinstance(x, bool) or not (isinstance(x, int) or (isinstance(x, float) and x.is_integer())):
        raise SceneError(f"{path}.{key} must be an integer, got {x!r}")
    return int(x)


def _triple(d: dict, key: str, path: str, *, grey_ok: bool = False, default=None):
    if key not in d:
        if default is not None:
            return default
        raise SceneError(f"{path}.{key}: missing key")
    x = d[key]
    if grey_ok and _is_number(x):
        x = [x, x, x]
    what = "a list of 3 numbers" + (" or a number" if grey_ok else "")
    if not isinstance(x, list):
        raise SceneError(f"{path}.{key} must be {what}, got {x!r}")
    if len(x) != 3:
        raise SceneError(f"{path}.{key} must have 3 numbers, got {len(x)}: {x!r}")
    for c in x:
        if not _is_number(c):
            raise SceneError(f"{path}.{key} must be {what}, got {x!r}")
        if not math.isfinite(c):
            raise SceneError(f"{path}.{key} must be finite, got {x!r}")
    return [float(c) for c in x]


def _mapping(x, path: str, allowed: set[str]) -> dict:
    if not isinstance(x, dict):
        raise SceneError(f"{path} must be an object ({{...}}), got {x!r}")
    unknown = sorted(set(x) - allowed)
    if unknown:
        raise SceneError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    return x


def _list(d: dict, key: str, path: str) -> list:
    x = d.get(key, [])
    if not isinstance(x, list):
        raise SceneError(f"{path}{key} must be a list, got {x!r}")
    return x


def _vals(x) -> list[float]:
    return [float(v) for v in np.asarray(x).reshape(-1)]


def _is_texture(m: dict, key: str) -> bool:
    return isinstance(m.get(key), dict)


def _texture(x: dict, path: str, channels: int, base: str, arr) -> Texture:
    """A coefficient's ``{"texture": ...}``: nested lists of texels (rows of columns, each
    an RGB triple for ci, a number for cs and es), or a file name relative to `base`: an
    image (a PNG is sRGB-decoded, TIFF and .npy are linear) or a .npy array."""
    _mapping(x, path, {"texture"})
    if "texture" not in x:
        raise SceneError(f"{path}.texture: missing key")
    t, where = x["texture"], f"{path}.texture"
    shape = "(rows, columns, 3)" if channels == 3 else "(rows, columns)"
    if isinstance(t, str):
        file = os.path.join(base, t)
        try:
            values = np.load(file, allow_pickle=False) if t.lower().endswith(".npy") else read_image(file)[0]
        except ImageError as e:
            raise SceneError(f"{where}: {e}") from None
        except (OSError, ValueError) as e:
            raise SceneError(f"{where}: {t!r} could not be read as a .npy array: {e}") from None
        values = np.asarray(values)
        if channels == 1 and values.ndim == 3 and values.shape[-1] == 3:
            if not np.array_equal(values[..., 0], values[..., 1]) or not np.array_equal(
                values[..., 1], values[..., 2]
            ):
                raise SceneError(f"{where}: {t!r} is not grey, and a cs or es texture has one value a texel")
            values = values[..., 0]
        if channels == 3 and values.ndim == 2:
            values = np.repeat(values[..., None], 3, axis=-1)
    elif isinstance(t, list):
        try:
            values = np.asarray(t, np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{where} must be nested lists of numbers of shape {shape}") from None
    else:
        raise SceneError(f"{where} must be a file name or nested lists of numbers, got {type(t).__name__}")
    want = 3 if channels == 3 else 2
    if (
        values.ndim != want
        or values.shape[0] < 1
        or values.shape[1] < 1
        or (channels == 3 and values.shape[2] != 3)
    ):
        raise SceneError(f"{where} must have shape {shape}, got {values.shape}")
    if values.dtype.kind not in "fiu":
        raise SceneError(f"{where} must hold numbers, got {values.dtype}")
    if not np.all(np.isfinite(values)):
        i, j = np.argwhere(~np.isfinite(values))[0][:2]
        raise SceneError(f"{where}: texel [{i}, {j}] must be finite, got {values[i, j].tolist()}")
    return Texture(arr(values))


def _coefficient_json(x):
    if isinstance(x, Texture):
        return {"texture": np.asarray(x.values, np.float64).tolist()}
    return _vals(x) if np.ndim(x) else float(x)


# How a kind's `json_fields` are read and written.
_READ = {"vector": _triple, "number": _number}
_WRITE = {"vector": _vals, "number": float}


def scene_from_dict(d, *, dtype=None, base=".") -> Scene:
    """Build and check a `Scene` from the JSON structure (see ``docs/scene_format.md``);
    file names in it (a mesh's ``"file"``) are relative to the folder `base`."""
    d = _mapping(d, "scene", {"format", "camera", "objects", "lights", "ambient", "background"})
    if "format" in d and d["format"] != FORMAT_VERSION:
        raise SceneError(f"format must be {FORMAT_VERSION}, got {d['format']!r}")
    dtype = jnp.result_type(float) if dtype is None else dtype

    def arr(x):
        return device_array(np.asarray(x, np.float64), dtype)

    if "camera" not in d:
        raise SceneError("camera: missing key")
    c = _mapping(d["camera"], "camera", {"eye", "look_at", "up", "fov", "width", "height"})
    camera = Camera(
        eye=arr(_triple(c, "eye", "camera")),
        look_at=arr(_triple(c, "look_at", "camera")),
        up=arr(_triple(c, "up", "camera", default=[0.0, 1.0, 0.0])),
        fov=arr(_number(c, "fov", "camera")),
        width=_integer(c, "width", "camera"),
        height=_integer(c, "height", "camera"),
    )
    objects = []
    for i, o in enumerate(_list(d, "objects", "")):
        p = f"objects[{i}]"
        if not isinstance(o, dict):
            raise SceneError(f"{p} must be an object ({{...}}), got {o!r}")
        kind = o.get("type")
        if kind not in OBJECT_KINDS:
            names = one_of(repr(k) for k in OBJECT_KINDS)
            raise SceneError(f"{p}.type must be {names}, got {kind!r}")
        cls = OBJECT_KINDS[kind]
        _mapping(o, p, {"type", "material"} | set(cls.json_fields) | set(cls.json_keys))
        if "material" not in o:
            raise SceneError(f"{p}.material: missing key")
        m = _mapping(o["material"], f"{p}.material", {"ci", "cs", "es"})
        mp = f"{p}.material"
        material = Material(
            ci=_texture(m["ci"], f"{mp}.ci", 3, base, arr)
            if _is_texture(m, "ci")
            else arr(_triple(m, "ci", mp, grey_ok=True)),
            cs=_texture(m["cs"], f"{mp}.cs", 1, base, arr)
            if _is_texture(m, "cs")
            else arr(_number(m, "cs", mp)),
            es=_texture(m["es"], f"{mp}.es", 1, base, arr)
            if _is_texture(m, "es")
            else arr(_number(m, "es", mp)),
        )
        fields = [
            None if name in cls.json_optional and name not in o else arr(_READ[how](o, name, p))
            for name, how in cls.json_fields.items()
        ]
        extra = {k: o[k] for k in cls.json_keys if k in o}
        objects.append(cls.from_json(fields, extra, p, material, base=base, dtype=dtype))
    lights = []
    for k, light in enumerate(_list(d, "lights", "")):
        p = f"lights[{k}]"
        if not isinstance(light, dict):
            raise SceneError(f"{p} must be an object ({{...}}), got {light!r}")
        kind = light.get("type")
        if kind not in ("point", "directional"):
            raise SceneError(f"{p}.type must be 'point' or 'directional', got {kind!r}")
        where = "position" if kind == "point" else "direction"
        _mapping(light, p, {"type", "intensity", where})
        intensity = arr(_triple(light, "intensity", p, grey_ok=True))
        vec = arr(_triple(light, where, p))
        lights.append(PointLight(vec, intensity) if kind == "point" else DirectionalLight(vec, intensity))
    scene = Scene(
        camera,
        objects,
        lights,
        ambient=arr(_triple(d, "ambient", "scene", grey_ok=True, default=[0.0] * 3)),
        background=arr(_triple(d, "background", "scene", grey_ok=True, default=[0.0] * 3)),
    )
    return check_scene(scene)


def scene_to_dict(scene: Scene) -> dict:
    """The JSON structure of `scene` (floats kept exactly)."""
    c = scene.camera
    out = {
        "format": FORMAT_VERSION,
        "camera": {
            "eye": _vals(c.eye),
            "look_at": _vals(c.look_at),
            "up": _vals(c.up),
            "fov": float(c.fov),
            "width": c.width,
            "height": c.height,
        },
        "ambient": _vals(scene.ambient),
        "background": _vals(scene.background),
        "objects": [],
        "lights": [],
    }
    why = unknown_kind(scene.objects, scene.lights)
    if why is not None:
        raise SceneError(why)
    for o in scene.objects:
        m = {k: _coefficient_json(getattr(o.material, k)) for k in ("ci", "cs", "es")}
        fields = {name: _WRITE[how](getattr(o, name)) for name, how in o.json_fields.items()}
        out["objects"].append({"type": o.kind, **fields, **o.extra_json(), "material": m})
    for light in scene.lights:
        if isinstance(light, PointLight):
            out["lights"].append(
                {"type": "point", "position": _vals(light.position), "intensity": _vals(light.intensity)}
            )
        else:
            out["lights"].append(
                {
                    "type": "directional",
                    "direction": _vals(light.direction),
                    "intensity": _vals(light.intensity),
                }
            )
    return out


def load_scene(path, *, dtype=None) -> Scene:
    """Read a scene file; raise `SceneError` naming the field and value if it is bad.

    `dtype`: float32 or float64 for the scene's numbers (default: JAX's default float).
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise SceneError(f"scene file {path!r} could not be read: {e.strerror}") from None
    except UnicodeDecodeError:
        raise SceneError(
            f"scene file {path!r} is not a text file (not UTF-8; an image given as the scene?)"
        ) from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(
            f"scene file {path!r} is not valid JSON: line {e.lineno} column {e.colno}: {e.msg}"
        ) from None
    return scene_from_dict(d, dtype=dtype, base=os.path.dirname(os.path.abspath(path)))


def save_scene(scene: Scene, path) -> None:
    """Write `scene` to a JSON file (whole or not at all)."""
    path = os.fspath(path)
    text = json.dumps(scene_to_dict(scene), indent=2) + "\n"
    check_writable(path, "scene file", error=SceneError)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".json")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)
