"""Targets: the image to fit, with a per-channel weight and the censored (clipped) pixels.

A target is linear brightness. PNG targets are sRGB-decoded; a channel at the PNG's top
code (255 or 65535) is *censored*: the true value was at least that, so the residual
there is one-sided (``min(model - 1, 0)``): a model brighter than the clip is not
penalised, a darker one is.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

import difftrace as dt
from difftrace._image import float_steps
from difftrace._ops import device_array

__all__ = ["Target", "make_target", "load_target", "TargetError"]


class TargetError(ValueError):
    """A target image that does not fit the scene or cannot be used."""


class Target(eqx.Module):
    """- `image`: linear brightness ``(height, width, 3)``.
    - `weight`: per-channel least-squares weight (0 masks a channel out).
    - `clipped`: True where the value is censored from above (a saturated PNG code).
    - `step`: the linear width of the code each value was rounded to (an 8-bit PNG's
      quantisation, a float16 image's rounding, a float32 image's in a float64 fit,
      which the goodness of fit counts as noise of variance step^2/12), or None for
      exact values.
    - `rounded`: what the values were rounded to, for the report's words: "float16"
      (a half-float image), "float32" (a single-precision image, fitted in float64),
      "codes" (an image's integer codes, or steps given), "" (none)."""

    image: Float[Array, "height width 3"]
    weight: Float[Array, "height width 3"]
    clipped: Bool[Array, "height width 3"]
    step: Float[Array, "height width 3"] | None = None
    rounded: str = eqx.field(static=True, default="")


#: The float dtypes whose rounding a target's step can be (`Target.rounded`).
_FLOATS = ("float16", "float32")

#: How far beyond [0, 1] a target's values may lie (its noise) for `srgb_decoded`.
_MARGIN = 0.1


def srgb_decoded(target: Target, decode=dt.srgb_decode) -> Target | None:
    """`target` with its values sRGB-decoded (`difftrace.srgb_decode`, or `decode`, a
    gamma's inverse: `gamma_decode`; values of 1 censored, as a PNG's top code is: the
    encoding clipped what was brighter, and an encoded 1 may have come out a rounding
    below 1), where its values could be codes taken for linear brightness (a PNG read as
    codes / 255, an sRGB render saved as an array): within [0, 1] to `_MARGIN`, some
    above 0, and no codes' rounding step of their own (a PNG path is decoded already; a
    float16 or float32 image's step is decoded with its values). None otherwise."""
    if target.step is not None and target.rounded not in _FLOATS:
        return None
    values = np.asarray(target.image)[np.asarray(target.weight) > 0]
    if not values.size or values.min() < -_MARGIN or values.max() > 1 + _MARGIN or values.max() <= 0:
        return None
    top = 1 - 8 * jnp.finfo(target.image.dtype).eps
    image, clipped = decode(target.image), target.clipped | (target.image >= top)
    if target.step is None:
        return eqx.tree_at(lambda t: (t.image, t.clipped), target, (image, clipped))
    half = target.step / 2  # the step's ends, decoded
    step = jnp.abs(decode(target.image + half) - decode(target.image - half))
    return eqx.tree_at(lambda t: (t.image, t.clipped, t.step), target, (image, clipped, step))


#: The plain power law many programs encode with (``value ** (1 / GAMMA)``).
GAMMA = 2.2


def gamma_decode(codes):
    """Values encoded as ``value ** (1 / GAMMA)`` back to linear (odd about 0, so that
    noise below 0 stays below)."""
    return jnp.sign(codes) * jnp.abs(codes) ** GAMMA


def _codes_as_floats(img) -> bool:
    """Whether a float image holds an 8- or 16-bit image's codes (an integer image
    converted to float): whole numbers only, up to 65535, above 1, and more than 16
    distinct values (no render of linear brightness is whole numbers throughout)."""
    some = img.ravel()[:: max(1, img.size // 4096)]  # most images fail on a few values
    if not np.array_equal(some, np.round(some)):
        return False
    top = float(img.max())
    if not 1 < top <= 65535 or img.min() < 0 or not np.array_equal(img, np.round(img)):
        return False
    return len(np.unique(img)) > 16


def make_target(
    image, scene: dt.Scene, *, mask=None, weights=None, clipped=None, step=None, name="target"
) -> Target:
    """Check `image` against `scene` and build a `Target` (arrays in the scene's dtype).

    `mask`: boolean ``(height, width)`` or ``(height, width, 3)``, True where used.
    `weights`: non-negative, same shapes as `mask`. `clipped`: censored channels.
    `step`: the linear width of each value's code where the image was quantised (for
    a float16 image, default: the float16 step at each value, `difftrace._image.float_steps`;
    for a float32 image, its float32 step where the scene is float64: in a float32 scene
    that rounding is the arithmetic's own, which the goodness of fit allows for already).
    """
    h, w = scene.camera.height, scene.camera.width
    if isinstance(image, jax.core.Tracer):
        return _traced_target(image, scene, mask=mask, weights=weights, clipped=clipped, name=name)
    if image is None:
        raise TargetError(f"{name} is None: give an image (an array of linear brightness) or an image file's path")
    try:
        raw = np.asarray(image)
        if raw.dtype.kind in "OSUV":
            raw = np.asarray(raw, np.float64)
    except (TypeError, ValueError) as e:
        raise TargetError(f"{name} is not an array of numbers ({e})") from None
    if raw.dtype.kind == "c":
        raise TargetError(f"{name} is complex ({raw.dtype}): brightness is real; pass its real part, or its magnitude")
    if raw.dtype.kind == "b":
        raise TargetError(
            f"{name} is an array of booleans (a mask?), not linear brightness: a mask goes in `mask=` of "
            "fitting.make_target(image, scene, mask=...)"
        )
    if raw.dtype.kind in "iu":
        span = f" (values {raw.min()} to {raw.max()})" if raw.size else ""
        raise TargetError(
            f"{name} is an array of {raw.dtype} codes{span}, not linear "
            "brightness: pass the image file's path, or difftrace.read_image(path)[0], which decode "
            "a PNG's sRGB codes (and count their rounding as noise), or float linear brightness"
        )
    if step is None:
        step = float_steps(raw)  # a float16 or float32 image's rounding (None for others)
    img = np.asarray(raw, np.float64)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise TargetError(f"{name} must have shape (height, width, 3) or (height, width), got {raw.shape}")
    if img.shape[:2] != (h, w):
        raise TargetError(
            f"{name} is {img.shape[1]}x{img.shape[0]} (width x height) but the scene's camera is {w}x{h}"
        )

    def per_channel(x, what):
        x = np.asarray(x)
        if x.shape == (h, w):
            x = np.repeat(x[..., None], 3, axis=-1)
        if x.shape != (h, w, 3):
            raise TargetError(f"{what} must have shape ({h}, {w}) or ({h}, {w}, 3), got {x.shape}")
        return x

    wt = np.ones_like(img)
    if weights is not None:
        wt = per_channel(weights, "weights").astype(np.float64)
        if not np.all(np.isfinite(wt)) or np.any(wt < 0):
            raise TargetError("weights must be finite and >= 0")
    if mask is not None:
        wt = wt * per_channel(mask, "mask").astype(bool)
    if not np.any(wt > 0):
        raise TargetError("mask/weights leave no pixel to fit")
    if not np.all(np.isfinite(img[wt > 0])):
        r, c, _ = np.argwhere(~np.isfinite(img) & (wt > 0))[0]
        raise TargetError(
            f"{name} has a non-finite value at pixel (row {r}, column {c}): {img[r, c].tolist()} (where "
            "values are missing, leave them out: `mask=` of fitting.make_target, False there)"
        )
    img = np.where(wt > 0, img, np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0))  # left out: any value
    if not np.any(img != 0):
        raise TargetError(f"{name} is all black (every value 0): there is nothing to fit")
    if _codes_as_floats(img):
        top = 255 if img.max() <= 255 else 65535
        raise TargetError(
            f"{name} holds whole numbers from {img.min():g} to {img.max():g} ({raw.dtype}): an image's "
            f"{8 if top == 255 else 16}-bit codes, not linear brightness: pass the image file's path, or "
            f"difftrace.read_image(path)[0], which decode a PNG's sRGB codes, or "
            f"difftrace.srgb_decode(codes / {top}) for sRGB codes"
        )
    if not np.any(img > 0):
        raise TargetError(
            f"{name} has no value > 0 (largest {img.max():.3g}): brightness is never negative, "
            "so there is nothing to fit (a target with an offset subtracted?)"
        )
    cl = np.zeros(img.shape, bool) if clipped is None else per_channel(clipped, "clipped").astype(bool)
    dtype = scene.dtype
    q, rounded = None, ""
    if step is not None and np.any(np.asarray(step) > 0):
        q = per_channel(step, "step").astype(np.float64)
        rounded = _float_rounded(img, q) or "codes"
        if rounded == "float32" and jnp.finfo(dtype).bits <= 32:  # the fit's own precision
            q, rounded = None, ""
        else:
            q = device_array(q, dtype)
    return Target(device_array(img, dtype), device_array(wt, dtype), device_array(cl), q, rounded)


def _float_rounded(img, step) -> str:
    """The float dtype ("float16" or "float32") of which every value of `img` is a
    number and `step` its step (`float_steps`): a half-float or single-precision
    image, as an array or read from a file; "" where none is."""
    for name in _FLOATS:
        rounded = img.astype(name)
        if np.array_equal(rounded.astype(np.float64), img) and np.array_equal(float_steps(rounded), step):
            return name
    return ""


def _traced_target(image, scene: dt.Scene, *, mask, weights, clipped, name) -> Target:
    """`make_target` of an image traced under a JAX transformation (`jax.grad` of a fit
    with respect to its target): the shape is checked, the values cannot be; the
    weights, mask and censoring stay concrete (they decide which pixels are fitted)."""
    h, w = scene.camera.height, scene.camera.width
    img = image if image.ndim == 3 else jnp.repeat(image[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape != (h, w, 3):
        raise TargetError(f"{name} must have shape ({h}, {w}, 3) for this scene's camera, got {image.shape}")
    ones = np.ones((h, w), np.float64)
    shape = make_target(ones, scene, mask=mask, weights=weights, clipped=clipped, name=name)
    return Target(img.astype(scene.dtype), shape.weight, shape.clipped)


def rms_scale(target: Target):
    """The root-mean-square target value over the used (weight > 0) channels, or 1
    where that is 0: the unit in which a fit measures residuals (a traced value for a
    traced target)."""
    if isinstance(target.image, jax.core.Tracer):
        used = np.asarray(target.weight) > 0
        s = jnp.sqrt(jnp.sum(jnp.where(used, target.image**2, 0)) / max(int(used.sum()), 1))
        return jnp.where(s > 0, s, 1.0)
    img = np.asarray(target.image, np.float64)
    used = np.asarray(target.weight) > 0
    s = float(np.sqrt(np.sum(img[used] ** 2) / max(int(used.sum()), 1)))
    return s if s > 0 else 1.0


def load_target(path, scene: dt.Scene, *, mask=None, weights=None) -> Target:
    """Read a target image (.npy, .tif/.tiff: exact linear; .png: sRGB, clipped censored).

    A PNG's transparent and partly transparent pixels (alpha below its top code) are left
    out, with a warning: their colour is not the scene's light alone (a transparent
    background's reads 0 or anything; an edge's mixes the object with what lay behind).
    Composite the image over the scene's background first to fit them.
    """
    name = f"target {str(path)!r}"
    try:
        img, clipped, step, opacity = dt.read_image(str(path), steps=True, alpha=True)
    except dt.ImageError as e:
        raise TargetError(str(e)) from None
    seen = opacity >= 1
    if not seen.all():
        if img.shape[:2] != (scene.camera.height, scene.camera.width):
            return make_target(img, scene, name=name)  # refused: its size
        if not seen.any():
            raise TargetError(f"{name} is transparent everywhere (alpha below its top code): nothing to fit")
        given = None if mask is None else np.asarray(mask)
        if given is None or given.shape in (seen.shape, seen.shape + (3,)):
            mask = seen if given is None else given.astype(bool) & (seen if given.ndim == 2 else seen[..., None])
        n = int((~seen).sum())
        warnings.warn(
            f"{name}: {n} pixels ({100 * n / seen.size:.3g}%) are transparent or partly transparent (alpha "
            "below its top code) and are left out of the fit: their colour is not the scene's light alone; "
            "composite the image over the scene's background first to fit them",
            stacklevel=2,
        )
    return make_target(img, scene, mask=mask, weights=weights, clipped=clipped, step=step, name=name)
