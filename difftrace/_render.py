"""`render(scene) = box_filter(shade(trace(scene)))`: the geometry pass, then shading."""

import functools

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._effects import Effects, missing_for, textured
from ._filter import box_filter
from ._gbuffer import GBuffer
from ._ops import padding, select
from ._prepare import checked_effects
from ._program import flatten, scene_program
from ._scene import Scene
from ._shading import brightness
from ._texture import Texture, sample
from ._tiles import MAX_SAMPLES, check_size, render_tiled
from ._trace import check_samples, trace_flat
from ._validate import check_leaves, is_concrete

__all__ = ["render", "shade", "shade_samples"]


def shade_samples(gbuffer: GBuffer, scene: Scene) -> Float[Array, "c n"]:
    """Linear brightness of every sample of `gbuffer` (before the box filter).

    Reads only the scene's materials, light intensities, ambient light and background;
    the geometry comes from the G-buffer. ``c`` is `gbuffer.effects.channels`.
    """
    fx = gbuffer.effects
    c = fx.channels
    dtype = gbuffer.position.dtype
    mats = [o.material for o in scene.objects]
    if not mats:
        return jnp.broadcast_to(scene.background[:c, None], (c,) + gbuffer.object_id.shape)
    ids, ndotl, logs = gbuffer.object_id, gbuffer.ndotl, gbuffer.log_rdote
    texcoord = gbuffer.texcoord
    n, extra = ids.shape[0], padding(ids.shape[0])
    if any(m.textures for m in mats) and texcoord.shape[1] != n:
        raise ValueError(
            f"shade: {textured(scene)[0]} is a texture, and the G-buffer has no texture coordinates"
        )
    if extra:  # see `ALIGN`: padded with misses, cut off below
        ids = jnp.pad(ids, (0, extra), constant_values=len(mats))
        ndotl = jnp.pad(ndotl, ((0, 0), (0, extra)))
        logs = jnp.pad(logs, ((0, 0), (0, extra)), constant_values=-jnp.inf)
        texcoord = jnp.pad(texcoord, ((0, 0), (0, extra))) if texcoord.shape[1] else texcoord
    k = len(scene.lights)
    intensity = (
        jnp.stack([light.intensity[:c] for light in scene.lights], axis=-1) if k else jnp.zeros((c, 0), dtype)
    )
    ci, cs, es = (
        per_sample(scene, name, ids, texcoord, rows) for name, rows in (("ci", c), ("cs", 1), ("es", 1))
    )
    values = brightness(
        ci,  # misses take object 0's material; masked below
        cs[0],
        es[0],
        scene.ambient[:c] if fx.ambient else None,
        intensity,
        ndotl,
        logs if fx.specular else None,
        copies=True,  # reverse mode through `render` and `shade`: see `brightness`
    )
    return jnp.where((ids < len(mats))[None], values, scene.background[:c, None])[:, :n]


def per_sample(scene: Scene, name: str, ids, texcoord, rows: int) -> Float[Array, "r n"]:
    """Material coefficient `name` ("ci", "cs" or "es"; its first `rows` rows) at every
    sample: the hit object's value, or its `Texture` sampled at the sample's texture
    coordinates (samples that hit nothing take object 0's, to be masked)."""
    objs = scene.objects
    given = [getattr(o.material, name) for o in objs]
    maps = [i for i, x in enumerate(given) if isinstance(x, Texture)]
    if len(maps) == len(objs) == 1:
        return sample(given[0], texcoord[0], texcoord[1], type(objs[0]).texture_wrap)[:rows]
    table = jnp.stack(
        [
            jnp.zeros(rows, texcoord.dtype) if i in maps else jnp.atleast_1d(x)[:rows]
            for i, x in enumerate(given)
        ],
        axis=-1,
    )
    out = select(ids, table)
    for i in maps:
        mapped = sample(given[i], texcoord[0], texcoord[1], type(objs[i]).texture_wrap)[:rows]
        out = jnp.where((ids == i)[None], mapped, out)
    return out


def shade(gbuffer: GBuffer, scene: Scene) -> Float[Array, "height width 3"]:
    """The shading pass: the brightness equation on a kept G-buffer, box-filtered.

    Differentiable w.r.t. every material, light intensity, the ambient light and the
    background. Returns linear brightness, shape ``(height, width, 3)``. Compiled (one
    program per G-buffer layout and scene structure).

    A G-buffer from `trace`'s default keeps every effect shading may need. One traced
    with pruned effects (`trace(scene, effects=difftrace.effects(scene))`) shades only
    scenes that need no more: a concrete `scene` needing a pruned effect (cs != 0
    without the specular term, say) raises `ValueError`.
    """
    flat = flatten(scene)
    check_leaves(scene, flat)
    why = missing_for(gbuffer.effects, scene)
    if why is not None:
        raise ValueError(
            f"shade: {why}, which this G-buffer was traced without (its effects were pruned for "
            "other values); trace it with the default effects (difftrace.trace(scene))"
        )
    return _shade_program(flat, gbuffer)


@functools.partial(scene_program, quick=False)
def _shade_program(scene: Scene, gbuffer: GBuffer) -> Float[Array, "height width 3"]:
    values = shade_samples(gbuffer, scene)
    img = box_filter(
        values,
        height=gbuffer.height,
        width=gbuffer.width,
        samples=gbuffer.samples,
        adaptive=gbuffer.adaptive,
        edge_pixels=gbuffer.edge_pixels,
    )
    img = jnp.broadcast_to(img, (3,) + img.shape[1:])
    return jnp.moveaxis(img, 0, -1)


def render(
    scene: Scene,
    *,
    samples: int = 1,
    adaptive: bool = False,
    effects: Effects | None = None,
    capacity: int | None = None,
    max_samples: int | None = None,
) -> Float[Array, "height width 3"]:
    """Render `scene` to a ``(height, width, 3)`` image of linear brightness.

    - `samples`: n for an n x n box filter per pixel (1: one ray through each centre).
    - `adaptive`: n x n samples only on pixels where the object or shadow state changes
      (or a flat mesh's normal: its creases).
    - `effects`: which effects to compile (default: `difftrace.effects(scene)`, which
      keeps only what the scene calls for; pass `effects(scene, shadows=True, ...)` to
      force).
    - `capacity`: see `difftrace.trace`.
    - `max_samples`: most samples traced in one pass (default `difftrace.MAX_SAMPLES`,
      2^22). A concrete scene with more renders in tiles of whole pixels, in bounded
      memory (the same samples; values equal to rounding); under `jax.jit`/`grad`/`vmap` the render is one pass.
      What cannot be represented (more than 2^31 - 1 pixels, more samples in one pixel
      than `max_samples`, an image larger than the machine's memory) raises
      `difftrace.SceneError` in one line.

    Works under `jax.jit`, `jax.grad`, `jax.jacfwd` and `jax.vmap`. Differentiable w.r.t.
    materials, intensities, ambient, background and, through the smooth part (N.L and
    R.E at the traced hits), light positions and directions. The geometry pass is held:
    derivatives w.r.t. the camera and the objects' shapes are zero (hits, normals and
    visibility are discrete or held; visibility edges are not differentiated). Concrete
    scenes are checked first and a bad value raises `difftrace.SceneError` naming the
    field.
    """
    flat = flatten(scene)  # once, for the checks and every program (see `_program`)
    effects = checked_effects(scene, flat, effects)  # checks, once per distinct scene
    budget = MAX_SAMPLES if max_samples is None else max_samples
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
        raise ValueError(f"max_samples must be an integer >= 1, got {max_samples!r}")
    samples = check_samples(samples)
    h, w = scene.camera.height, scene.camera.width
    check_size(h, w, max(samples, 1), np.dtype(scene.dtype).itemsize, budget)
    if is_concrete(flat[0]) and scene.objects and h * w * samples * samples > min(budget, 2**31 - 1):
        # concrete: `checked_effects` has decided the effects
        return render_tiled(
            scene, flat, samples=samples, adaptive=adaptive, effects=effects, max_samples=budget
        )
    gb = trace_flat(scene, flat, samples=samples, adaptive=adaptive, effects=effects, capacity=capacity)
    return _shade_program(flat, gb)
