"""Rendering in tiles: an image whose samples exceed one pass's budget, in bounded memory.

A render holds its whole G-buffer: per sample a position, a normal, and per light N.L,
log R.E and visibility, with the geometry pass's temporaries beside them (tens of bytes
a sample, so 4096 x 4096 pixels at 4 x 4 samples would be over 10 GB). Beyond
`MAX_SAMPLES` samples a concrete render runs as tiles of whole pixels instead: each
tile's n x n samples are traced, shaded and box-filtered, and only the filtered pixels
are kept. Every tile has one size (the last is padded), so one set of programs serves
them all. The samples and their arithmetic are those of the one-pass render.

Edge-adaptive renders trace their centre and corner passes whole (one sample per pixel
and per corner) and refine the edge pixels in tiles. Under `jax.jit`, `jax.grad` and
friends the scene is traced and the one-pass render runs (a program cannot loop on the
host); a G-buffer (`trace`) is never tiled.
"""

import functools
import math
import os

import jax.numpy as jnp
import numpy as np

from ._filter import box_filter
from ._program import scene_program
from ._validate import SceneError

__all__ = ["MAX_SAMPLES", "check_size", "render_tiled"]

#: Most samples one pass of `render` traces (2^22: about 0.3 GB of G-buffer and
#: temporaries in float32 with two lights); beyond, concrete renders are tiled.
MAX_SAMPLES = 1 << 22

_INT32 = 2**31 - 1


def _memory_bytes() -> int | None:
    """This machine's physical memory, where the OS says."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _gb(n: int | float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_size(height: int, width: int, samples: int, itemsize: int, max_samples: int) -> None:
    """Refuse, in one line naming the field and its value, what no tiling represents:
    more pixels than an int32 index holds, more samples in one pixel than a pass may
    trace, or an image that alone exceeds this machine's memory."""
    pixels = height * width
    if pixels > _INT32:
        raise SceneError(
            f"camera.width x camera.height = {width} x {height} = {pixels:.3g} pixels: at most "
            f"{_INT32} (2^31 - 1) pixels can be indexed"
        )
    per = samples * samples
    if per > max_samples:
        raise SceneError(
            f"samples = {samples} means {per:.3g} samples in one pixel, more than one pass traces "
            f"({max_samples}); use samples <= {math.isqrt(max_samples)}"
        )
    need = 3 * pixels * itemsize * 2  # the image, and one copy of it on its way out
    have = _memory_bytes()
    if have is not None and need > have:
        raise SceneError(
            f"camera.width x camera.height = {width} x {height}: the image alone needs {_gb(need)} "
            f"(with one copy), more than this machine's {_gb(have)} of memory"
        )


@functools.partial(scene_program, static_argnames=("samples",), quick=False)
def _filtered(scene, gbuffer, *, samples: int):
    """The tile's samples shaded and box-filtered as `render`'s one pass does it:
    ``(pixels, 3)``."""
    from ._render import shade_samples

    values = shade_samples(gbuffer, scene)
    c, m = values.shape
    pixels = m // (samples * samples)
    img = box_filter(
        values, height=1, width=pixels, samples=samples, adaptive=False, edge_pixels=gbuffer.edge_pixels
    )
    return jnp.broadcast_to(img, (3,) + img.shape[1:])[:, 0].T


def _shade_pixels(scene, flat, fx, samples: int, pixels):
    """The box-filtered ``(len(pixels), 3)`` values of the pixels `pixels` (int32 flat
    indices), their n x n samples traced and shaded as one pass."""
    from ._gbuffer import _gbuffer, _no_edge_pixels
    from ._passes import _trace_samples

    fields = _trace_samples(scene, fx, "refined", samples, pixels, flat)
    m = pixels.shape[0] * samples * samples
    gb = _gbuffer(
        fields,
        _no_edge_pixels(),
        height=1,
        width=m,
        samples=1,
        adaptive=False,
        n_objects=len(scene.objects),
        effects=fx,
    )
    return np.asarray(_filtered(flat, gb, samples=samples))


def _tiles(pixels: np.ndarray, per: int, max_samples: int):
    """`pixels` in tiles of one size (whole pixels, at most `max_samples` samples), the
    last padded with its last pixel: ``(tile, how many of it are real)``."""
    size = max(1, min(max_samples // per, len(pixels)))
    for lo in range(0, len(pixels), size):
        part = pixels[lo : lo + size]
        pad = np.full(size, part[-1], np.int32)
        pad[: len(part)] = part
        yield jnp.asarray(pad), len(part)


def render_tiled(scene, flat, *, samples: int, adaptive: bool, effects, max_samples: int):
    """`render` of a concrete scene in tiles of at most `max_samples` samples: a
    ``(height, width, 3)`` image equal to the one-pass render's."""
    from ._adaptive import _edges, facets
    from ._gbuffer import _gbuffer, _no_edge_pixels
    from ._passes import _trace_samples
    from ._render import _shade_program

    h, w = scene.camera.height, scene.camera.width
    fx = effects
    per = samples * samples
    dtype = np.dtype(scene.dtype)
    if not adaptive:
        out = np.empty((h * w, 3), dtype)
        pixels = np.arange(h * w, dtype=np.int32)
        lo = 0
        for tile, real in _tiles(pixels, per, max_samples):
            out[lo : lo + real] = _shade_pixels(scene, flat, fx, samples, tile)[:real]
            lo += real
        return jnp.asarray(out.reshape(h, w, 3))
    centres = _trace_samples(scene, fx, "grid", 1, flat=flat)
    corners = _trace_samples(scene, fx, "corners", flat=flat)
    edge = np.flatnonzero(np.asarray(_edges(h, w, centres, corners, facets(scene)))).astype(np.int32)
    common = dict(height=h, width=w, samples=1, n_objects=len(scene.objects), effects=fx)
    base = np.array(_shade_program(flat, _gbuffer(centres, _no_edge_pixels(), adaptive=False, **common)))
    out = base.reshape(h * w, 3)
    lo = 0
    for tile, real in _tiles(edge, per, max_samples):
        out[edge[lo : lo + real]] = _shade_pixels(scene, flat, fx, samples, tile)[:real]
        lo += real
    return jnp.asarray(out.reshape(h, w, 3))
