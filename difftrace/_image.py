"""Reading and writing images through imageio, with exact sRGB encode/decode.

Rendered values are linear brightness. 8- and 16-bit PNGs store sRGB-encoded values
(IEC 61966-2-1, the piecewise curve: linear below 0.0031308, a 1/2.4 power above; not a
plain gamma of 2.2), clipped to [0, 1]. TIFF (float32) and .npy keep exact linear values,
unclipped.

imageio (with tifffile) writes 8-bit PNGs and TIFFs. 16-bit RGB PNGs go through pypng,
for reading and writing: Pillow, behind imageio's PNG plugin, has no 16-bit RGB mode and
silently truncates such files to 8 bits when reading them.
"""

import os
import tempfile

import imageio.v3 as iio
import numpy as np
import png

__all__ = ["srgb_encode", "srgb_decode", "write_image", "read_image", "ImageError"]


class ImageError(ValueError):
    """An image that cannot be read, or one of the wrong shape or content."""


def srgb_encode(linear):
    """Linear [0, 1] to sRGB-encoded [0, 1] (values outside are clipped first)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded):
    """sRGB-encoded [0, 1] to linear [0, 1]; the exact inverse of `srgb_encode` (values
    below 0, noise around a black level, stay on its linear segment)."""
    y = np.asarray(encoded, np.float64)
    return np.where(y <= 0.04045, y / 12.92, np.power((np.maximum(y, 0.04045) + 0.055) / 1.055, 2.4))


def _kind(path: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext == ".png":
        return "png"
    if ext in (".tif", ".tiff"):
        return "tiff"
    if ext == ".npy":
        return "npy"
    raise ImageError(f"image path {path!r}: unknown extension {ext!r} (use .png, .tif, .tiff or .npy)")


def write_image(path: str, image, *, bits: int = 8) -> None:
    """Write a linear ``(height, width, 3)`` image to `path`, chosen by extension.

    `.png`: sRGB-encoded, `bits` 8 or 16. `.tif`/`.tiff`: float32 linear. `.npy`: the
    array as given (linear). The file appears whole or not at all (written to a temporary
    file beside it, then renamed), so a failed run never leaves half an image.
    """
    kind = _kind(path)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ImageError(f"image must have shape (height, width, 3), got {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ImageError("image has NaN or inf values; refusing to write it")
    if kind == "png":
        if bits not in (8, 16):
            raise ImageError(f"bits must be 8 or 16, got {bits}")
        top = 2**bits - 1
        data = np.round(srgb_encode(img) * top).astype(np.uint8 if bits == 8 else np.uint16)
    elif kind == "tiff":
        data = img.astype(np.float32)
    else:
        data = img
    check_writable(path, "output image", error=ImageError)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=os.path.splitext(path)[1])
    os.close(fd)
    try:
        if kind == "npy":
            np.save(tmp, data)
        elif kind == "png" and bits == 16:
            h, w, _ = data.shape
            with open(tmp, "wb") as f:
                png.Writer(w, h, greyscale=False, bitdepth=16).write_array(f, data.reshape(-1))
        else:
            iio.imwrite(tmp, data, extension=os.path.splitext(path)[1].lower())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def check_writable(path, what: str = "output", *, error=ValueError) -> None:
    """Raise `error` naming `path` unless a file can be written there: not a folder, its
    folder exists, and a file can be created in that folder (tried, then removed). Run
    before the work, so that a bad output path fails in a second, not after a fit."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise error(f"{what} {path!r} is a folder; give a file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise error(f"{what} {path!r}: folder {folder!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".difftrace-check-")
    except OSError as e:
        raise error(f"{what} {path!r} cannot be written: {e.strerror or _first_line(e)}") from None
    os.close(fd)
    os.remove(tmp)
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise error(f"{what} {path!r} exists and cannot be overwritten (no write permission)")


def _read_png(path: str) -> np.ndarray:
    w, h, rows, info = png.Reader(filename=path).asDirect()
    dtype = np.uint16 if info["bitdepth"] > 8 else np.uint8
    data = np.vstack([np.asarray(r, dtype) for r in rows]).reshape(h, w, info["planes"])
    if info["bitdepth"] not in (8, 16):  # 1, 2, 4-bit greys: scale to 8 bits
        data = (data.astype(np.uint32) * 255 // (2 ** info["bitdepth"] - 1)).astype(np.uint8)
    return data


def float_steps(values) -> np.ndarray | None:
    """The width of the float step each of `values` was rounded to, where they are
    float16 or float32 (a half-float or single-precision image: each value the nearest
    of numbers 2^-10 or 2^-23 of its power of two apart, an error uniform over that
    step), as float64; None for other dtypes."""
    values = np.asarray(values)
    if values.dtype not in (np.float16, np.float32):
        return None
    with np.errstate(invalid="ignore"):  # a NaN's step is NaN; the caller refuses the value
        return np.spacing(np.abs(values)).astype(np.float64)


def read_image(path: str, *, steps: bool = False, alpha: bool = False) -> tuple[np.ndarray, ...]:
    """Read `path` as a linear float64 ``(height, width, 3)`` image.

    Returns ``(linear, clipped)``: `clipped` is True where a PNG channel sat at its
    maximum code (255 or 65535), i.e. the true value may have been higher (censored).
    PNGs are sRGB-decoded; TIFF and .npy are taken as linear. Grey images are
    broadcast to three channels; a PNG's alpha channel is not part of the image. With
    ``steps=True``, `step` follows: the linear width of the code each value was rounded
    to (a PNG's quantisation: its rounding error is uniform over one step; a float16
    or float32 file's, `float_steps`), 0 for float64 files. With ``alpha=True``, `opacity` comes last: ``(height, width)``,
    a PNG's alpha channel over its top code (1 where the file has none).
    """
    kind = _kind(path)
    if not os.path.exists(path):
        raise ImageError(f"image {path!r} does not exist")
    if os.path.isdir(path):
        raise ImageError(f"image {path!r} is a folder, not an image file")
    try:
        if kind == "npy":
            data = np.load(path, allow_pickle=False)
        elif kind == "png":
            data = _read_png(path)
        else:
            data = iio.imread(path)
    except ValueError as e:
        if kind == "npy":
            raise ImageError(f"image {path!r} is not a NumPy array file (.npy written by numpy.save)") from None
        raise ImageError(f"image {path!r} could not be read: {_first_line(e)}") from None
    except Exception as e:  # imageio raises many types; the message's first line is what matters
        raise ImageError(f"image {path!r} could not be read: {_first_line(e)}") from None
    data = np.asarray(data)
    if data.dtype.kind not in "fiub" or data.dtype.kind == "b":
        raise ImageError(f"image {path!r} holds {data.dtype} values, not numbers of an image")
    if kind != "png" and data.dtype.kind in "iu":
        raise ImageError(
            f"image {path!r} holds integers ({data.dtype}, 0..{np.iinfo(data.dtype).max}): {kind.upper()} "
            "targets are read as linear brightness in floating point; save it as float (divided by "
            f"{np.iinfo(data.dtype).max} if its codes are linear), or as a PNG if they are sRGB"
        )
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3:
        raise ImageError(f"image {path!r} must be 2-D with channels, got shape {data.shape}")
    opacity = np.ones(data.shape[:2])
    if kind == "png" and data.shape[-1] in (2, 4):  # grey or RGB, and alpha
        opacity = data[..., -1] / np.iinfo(data.dtype).max
        data = data[..., :-1]
    if data.shape[-1] == 1:
        data = np.repeat(data, 3, axis=-1)
    if data.shape[-1] != 3:
        allowed = "1 to 4 (grey, grey and alpha, RGB, RGBA)" if kind == "png" else "1 or 3"
        raise ImageError(f"image {path!r} must have {allowed} channels, got {data.shape[-1]}")
    if kind == "png":
        if data.dtype == np.uint8:
            top = 255
        elif data.dtype == np.uint16:
            top = 65535
        else:
            raise ImageError(f"image {path!r}: unsupported PNG dtype {data.dtype}")
        clipped = data == top
        codes = data.astype(np.float64)
        linear = srgb_decode(codes / top)
        if not steps:
            return (linear, clipped, opacity)[: 2 + alpha]
        step = srgb_decode(np.minimum(codes + 0.5, top) / top) - srgb_decode(np.maximum(codes - 0.5, 0) / top)
        return (linear, clipped, step, opacity)[: 3 + alpha]
    linear = data.astype(np.float64)
    if not np.all(np.isfinite(linear)):
        bad = np.argwhere(~np.isfinite(linear))[0]
        raise ImageError(
            f"image {path!r} has a non-finite value at pixel (row {bad[0]}, column {bad[1]}): "
            f"{linear[tuple(bad)]}"
        )
    rounded = float_steps(data)
    step = np.zeros(linear.shape) if rounded is None else rounded
    out = (linear, np.zeros(linear.shape, bool)) + ((step,) if steps else ())
    return out + ((opacity,) if alpha else ())
