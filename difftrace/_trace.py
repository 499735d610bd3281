"""`trace`: the geometry pass of a scene, as a `GBuffer` (plain or edge-adaptive sampling)."""

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ._adaptive import _capacity, _edge_list, _edges, _join, facets
from ._effects import Effects, for_any_materials
from ._gbuffer import GBuffer, _gbuffer, _no_edge_pixels
from ._passes import _trace_samples
from ._prepare import checked_effects
from ._program import flatten
from ._scene import Scene

__all__ = ["trace", "trace_flat", "check_samples"]


def trace(
    scene: Scene,
    *,
    samples: int = 1,
    adaptive: bool = False,
    effects: Effects | None = None,
    capacity: int | None = None,
) -> GBuffer:
    """Run the geometry pass of `scene`.

    - `samples`: n for an n x n box filter per pixel (1: one ray through each centre).
    - `adaptive`: trace one ray per pixel, and n x n only where a pixel's corners and
      centre disagree on the object hit, on shadow state or, on a flat mesh, on the
      normal (requires `samples >= 2`).
    - `effects`: which effects to compile. Default: `difftrace.effects(scene)` for the
      shadow rays (pure geometry), with the specular term, the ambient term and three
      channels kept whatever this scene's values are, so that `shade(gbuffer, other)`
      is exact, and differentiable, for any materials, intensities and ambient light.
      Pass `difftrace.effects(scene)` to prune those too (then `shade` refuses a scene
      whose values need a pruned effect).
    - `capacity`: for adaptive sampling under `jit`, where the number of edge pixels is
      not known while tracing: the most edge pixels refined (default: every pixel).

    A concrete scene is checked first, as by `render` (a bad value raises
    `difftrace.SceneError` naming the field); the checks and the effects decision are
    remembered per distinct scene (`_prepare`).
    """
    flat = flatten(scene)
    given = effects
    effects = checked_effects(scene, flat, effects)
    if given is None:
        effects = for_any_materials(effects, scene)
    return trace_flat(scene, flat, samples=samples, adaptive=adaptive, effects=effects, capacity=capacity)


def check_samples(samples) -> int:
    """`samples` as an int, or `ValueError` naming it: an integer >= 1 (a float such as
    2.5, or True, is refused rather than rounded into another sampling)."""
    if isinstance(samples, bool) or not isinstance(samples, numbers.Integral) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1 (n for n x n samples a pixel), got {samples!r}")
    return int(samples)


def trace_flat(scene: Scene, flat, *, samples=1, adaptive=False, effects: Effects, capacity=None) -> GBuffer:
    """`trace`, given also the scene flattened (`_program.flatten`), as `render` has it,
    and the effects decided (`_prepare.checked_effects`)."""
    samples = check_samples(samples)
    if adaptive and samples < 2:
        raise ValueError(f"adaptive sampling needs samples >= 2, got {samples}")
    if capacity is not None and (
        isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1
    ):
        raise ValueError(f"capacity must be an integer >= 1 (edge pixels refined), got {capacity!r}")
    fx = effects
    if len(fx.shadows) != len(scene.lights):
        raise ValueError(f"effects.shadows has {len(fx.shadows)} flags for {len(scene.lights)} lights")
    h, w = scene.camera.height, scene.camera.width
    common = dict(height=h, width=w, samples=samples, n_objects=len(scene.objects), effects=fx)
    if not adaptive:
        fields = _trace_samples(scene, fx, "grid", samples, flat=flat)
        return _gbuffer(fields, _no_edge_pixels(), adaptive=False, **common)

    centres = _trace_samples(scene, fx, "grid", 1, flat=flat)
    corners = _trace_samples(scene, fx, "corners", flat=flat)
    edge = _edges(h, w, centres, corners, facets(scene))
    if isinstance(edge, jax.core.Tracer):
        edge_pixels = _edge_list(edge, h * w if capacity is None else capacity)
    else:  # on the host: 0.14 ms, where a compiled jnp.nonzero (cumulative sum, scatter) took 0.9
        found = np.flatnonzero(np.asarray(edge)).astype(np.int32)
        size = _capacity(found.size, h * w) if capacity is None else capacity
        padded = np.full(size, h * w, np.int32)
        padded[: min(size, found.size)] = found[:size]
        edge_pixels = jnp.asarray(padded)
    refined = _trace_samples(scene, fx, "refined", samples, edge_pixels, flat)
    return _gbuffer(_join(centres, refined), edge_pixels, adaptive=True, **common)
