"""The geometry pass: rays, nearest hits, normals, light and eye directions, visibility.

Its output, a `GBuffer`, holds everything the shading pass needs per sample and nothing
that depends on materials, light intensities or the ambient light: materials never change
geometry, so a fit traces once and shades every solver step from the kept G-buffer.
Values are differentiable w.r.t. light positions (the smooth part); which object a sample
hits and whether a light is visible are discrete and carry no gradient.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _intersect
from ._camera import corner_grid, pixel_grid, primary_rays
from ._effects import Effects, effects as decide_effects
from ._safe import safe_normalise
from ._scene import PointLight, Scene, Sphere

__all__ = ["GBuffer", "trace"]


class GBuffer(eqx.Module):
    """Per-sample geometry of a rendered scene (structure-of-arrays: samples last).

    - `object_id`: index into `scene.objects` of the object hit; `n_objects` where none.
    - `position`, `normal`: hit point and unit shading normal (turned towards the eye).
    - `ndotl`: N.L for each light, already 0 where the light is shadowed or behind.
    - `rdote`: R.E for each light, with R = 2N(N.L) - L (not clamped).
    - `visible`: False where light k is in front of the surface (N.L > 0) but occluded;
      True elsewhere, and wherever no shadow rays were traced for that light.
    - `edge_pixels`: for edge-adaptive sampling, the flat indices of the pixels that got
      n x n samples (padding entries equal ``height * width``); empty otherwise.

    Sample order: one sample per pixel (row-major) for `samples == 1`; pixel-major n x n
    blocks for plain supersampling; for adaptive, the pixel centres first, then an n x n
    block for each entry of `edge_pixels`.
    """

    object_id: Int[Array, " n"]
    position: Float[Array, "3 n"]
    normal: Float[Array, "3 n"]
    ndotl: Float[Array, "k n"]
    rdote: Float[Array, "k n"]
    visible: Bool[Array, "k n"]
    edge_pixels: Int[Array, " m"]
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    samples: int = eqx.field(static=True)
    adaptive: bool = eqx.field(static=True)
    n_objects: int = eqx.field(static=True)
    effects: Effects = eqx.field(static=True)

    @property
    def hit(self) -> Bool[Array, " n"]:
        return self.object_id < self.n_objects


class _Packed(eqx.Module):
    """The scene's geometry stacked by kind, object axis last (vectorised, not unrolled)."""

    sphere_center: Float[Array, "3 s"]
    sphere_radius: Float[Array, " s"]
    plane_point: Float[Array, "3 p"]
    plane_normal: Float[Array, "3 p"]
    # Per object id (plus one "miss" entry), for normals:
    center: Float[Array, "3 o1"]
    inv_radius: Float[Array, " o1"]
    flat_normal: Float[Array, "3 o1"]
    order: tuple[int, ...] = eqx.field(static=True)  # object id of each stacked entry
    is_sphere: tuple[bool, ...] = eqx.field(static=True)


def _pack(scene: Scene) -> _Packed:
    dtype = scene.dtype
    objs = scene.objects
    sph = [i for i, o in enumerate(objs) if isinstance(o, Sphere)]
    pln = [i for i, o in enumerate(objs) if not isinstance(o, Sphere)]
    zero3 = jnp.zeros((3, 0), dtype)

    def stack(xs, empty):
        return jnp.stack(xs, axis=-1) if xs else empty

    s_c = stack([objs[i].center for i in sph], zero3)
    s_r = stack([objs[i].radius for i in sph], jnp.zeros((0,), dtype))
    p_p = stack([objs[i].point for i in pln], zero3)
    p_n = stack([safe_normalise(objs[i].normal)[0] for i in pln], zero3)
    n = len(objs)
    center = jnp.zeros((3, n + 1), dtype)
    inv_r = jnp.ones((n + 1,), dtype)
    flat = jnp.zeros((3, n + 1), dtype)
    if sph:
        center = center.at[:, np.array(sph)].set(s_c)
        inv_r = inv_r.at[np.array(sph)].set(1 / s_r)
    if pln:
        flat = flat.at[:, np.array(pln)].set(p_n)
    is_sphere = tuple(i in sph for i in range(n + 1))
    return _Packed(s_c, s_r, p_p, p_n, center, inv_r, flat, tuple(sph + pln), is_sphere)


def _distances(packed: _Packed, o, d) -> Float[Array, "o ..."]:
    """Distance to every object along every ray, stacked in `packed.order`."""
    ts = []
    if packed.sphere_radius.shape[0]:
        ts.append(_intersect.spheres(o, d, packed.sphere_center, packed.sphere_radius))
    if packed.plane_point.shape[1]:
        ts.append(_intersect.planes(o, d, packed.plane_point, packed.plane_normal))
    return jnp.concatenate(ts, axis=0)


def _light_vectors(scene: Scene, position):
    """Unit vectors towards each light and the distance to it (inf for directional)."""
    dtype = scene.dtype
    is_point = np.array([isinstance(light, PointLight) for light in scene.lights])
    anchor = jnp.stack(
        [light.position if isinstance(light, PointLight) else -light.direction for light in scene.lights],
        axis=-1,
    )  # (3, k)
    v = anchor[:, :, None] - jnp.where(is_point[None, :, None], position[:, None, :], 0)
    to_light, dist = safe_normalise(v)
    dist = jnp.where(is_point[:, None], dist, jnp.asarray(jnp.inf, dtype))
    return to_light, dist


def _trace_samples(scene: Scene, packed: _Packed, fx: Effects, u, v):
    """The geometry pass for the samples at image coordinates (u, v)."""
    dtype = scene.dtype
    n_obj = len(scene.objects)
    o, d = primary_rays(scene.camera, u, v)
    m = u.shape[0]
    k = len(scene.lights)
    if n_obj == 0:
        object_id = jnp.full((m,), n_obj, jnp.int32)
        zeros3 = jnp.zeros((3, m), dtype)
        zk = jnp.zeros((k, m), dtype)
        return object_id, zeros3, zeros3, zk, zk, jnp.ones((k, m), bool)

    t_all = _distances(packed, o, d)
    nearest = jnp.argmin(t_all, axis=0)
    t = jnp.min(t_all, axis=0)
    hit = jnp.isfinite(t)
    object_id = jnp.where(hit, jnp.asarray(packed.order, jnp.int32)[nearest], n_obj)
    t = jnp.where(hit, t, 0)
    position = o + t[None] * d
    eye = -d

    sphere_n = (position - packed.center[:, object_id]) * packed.inv_radius[object_id]
    normal = jnp.where(jnp.asarray(packed.is_sphere)[object_id], sphere_n, packed.flat_normal[:, object_id])
    facing = jnp.sum(normal * eye, axis=0)
    normal = jnp.where(facing < 0, -normal, normal)

    if k == 0:
        zk = jnp.zeros((0, m), dtype)
        return object_id, position, normal, zk, zk, jnp.ones((0, m), bool)

    to_light, dist = _light_vectors(scene, position)
    ndotl = jnp.sum(normal[:, None, :] * to_light, axis=0)
    ndote = jnp.sum(normal * eye, axis=0)
    ldote = jnp.sum(to_light * eye[:, None, :], axis=0)
    rdote = 2 * ndotl * ndote[None] - ldote

    visible = jnp.ones((k, m), bool)
    shadowed_lights = [i for i, on in enumerate(fx.shadows) if on]
    if shadowed_lights:
        idx = np.array(shadowed_lights)
        pos_ng = jax.lax.stop_gradient(position)
        scale = 1 + jnp.max(jnp.abs(pos_ng), axis=0)
        origin = pos_ng + (1e-4 * scale)[None] * jax.lax.stop_gradient(normal)
        dirs = jax.lax.stop_gradient(to_light[:, idx, :])
        maxd = jax.lax.stop_gradient(dist[idx])
        o_s = jnp.broadcast_to(origin[:, None, :], dirs.shape)
        blocked = jnp.any(_distances(packed, o_s, dirs) < maxd[None], axis=0)
        # Only a light in front of the surface can be shadowed (behind, N.L <= 0 already).
        visible = visible.at[idx].set(~(blocked & (ndotl[idx] > 0)))
    lit = visible & hit[None]
    ndotl = jnp.where(lit, ndotl, 0)
    rdote = jnp.where(hit[None], rdote, 0)
    return object_id, position, normal, ndotl, rdote, visible


def _keys(object_id, visible):
    """One integer per sample naming its object and which lights it sees."""
    bits = jnp.sum(
        visible.astype(jnp.int32) << jnp.arange(visible.shape[0], dtype=jnp.int32)[:, None], axis=0
    )
    return object_id * (1 << visible.shape[0]) + bits


def _edges(scene, packed, fx, centres):
    """Pixels whose corners disagree with their centre on object or shadow state.

    A straight edge that crosses a pixel separates at least one of its corners from
    another, so comparing corners (shared by neighbours) and centre finds every such
    pixel; features smaller than a pixel can still slip between the corners.
    """
    h, w = scene.camera.height, scene.camera.width
    cu, cv = corner_grid(h, w, scene.dtype)
    cid, _, _, _, _, cvis = _trace_samples(scene, packed, fx, cu, cv)
    ck = _keys(cid, cvis).reshape(h + 1, w + 1)
    mid = _keys(centres[0], centres[5]).reshape(h, w)
    edge = (ck[:-1, :-1] != mid) | (ck[:-1, 1:] != mid) | (ck[1:, :-1] != mid) | (ck[1:, 1:] != mid)
    return edge.reshape(-1)


@eqx.filter_jit
def _trace_uniform(scene: Scene, samples: int, fx: Effects):
    packed = _pack(scene)
    u, v = pixel_grid(scene.camera.height, scene.camera.width, samples, scene.dtype)
    return _trace_samples(scene, packed, fx, u, v)


@eqx.filter_jit
def _trace_centres_and_edges(scene: Scene, fx: Effects):
    packed = _pack(scene)
    u, v = pixel_grid(scene.camera.height, scene.camera.width, 1, scene.dtype)
    centres = _trace_samples(scene, packed, fx, u, v)
    return centres, _edges(scene, packed, fx, centres)


@eqx.filter_jit
def _trace_refined(scene: Scene, samples: int, fx: Effects, edge_pixels):
    packed = _pack(scene)
    h, w = scene.camera.height, scene.camera.width
    pix = jnp.minimum(edge_pixels, h * w - 1)
    su, sv = pixel_grid(1, 1, samples, scene.dtype)
    u = ((pix % w).astype(scene.dtype)[:, None] + su[None]).reshape(-1)
    v = ((pix // w).astype(scene.dtype)[:, None] + sv[None]).reshape(-1)
    return _trace_samples(scene, packed, fx, u, v)


def _capacity(count: int, total: int) -> int:
    """Room for `count` edge pixels, rounded up to a power of two (fewer recompiles)."""
    cap = 64
    while cap < count:
        cap *= 2
    return min(cap, total)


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
      centre disagree on the object hit or on shadow state (requires `samples >= 2`).
    - `effects`: which effects to compile (default: `difftrace.effects(scene)`).
    - `capacity`: for adaptive sampling under `jit`, where the number of edge pixels is
      not known while tracing: the most edge pixels refined (default: every pixel).
    """
    samples = int(samples)
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if adaptive and samples < 2:
        raise ValueError(f"adaptive sampling needs samples >= 2, got {samples}")
    fx = decide_effects(scene) if effects is None else effects
    if len(fx.shadows) != len(scene.lights):
        raise ValueError(f"effects.shadows has {len(fx.shadows)} flags for {len(scene.lights)} lights")
    h, w = scene.camera.height, scene.camera.width
    common = dict(height=h, width=w, samples=samples, n_objects=len(scene.objects), effects=fx)
    if not adaptive:
        fields = _trace_uniform(scene, samples, fx)
        return GBuffer(*fields, jnp.zeros((0,), jnp.int32), adaptive=False, **common)

    centres, edge = _trace_centres_and_edges(scene, fx)
    if capacity is None:
        if isinstance(edge, jax.core.Tracer):
            capacity = h * w
        else:
            capacity = _capacity(int(jnp.sum(edge)), h * w)
    (edge_pixels,) = jnp.nonzero(edge, size=capacity, fill_value=h * w)
    edge_pixels = edge_pixels.astype(jnp.int32)
    refined = _trace_refined(scene, samples, fx, edge_pixels)
    fields = [jnp.concatenate([a, b], axis=-1) for a, b in zip(centres, refined)]
    return GBuffer(*fields, edge_pixels, adaptive=True, **common)
