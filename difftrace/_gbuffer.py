"""The geometry pass: rays, nearest hits, normals, light and eye directions, visibility.

Its output, a `GBuffer`, holds everything the shading pass needs per sample and nothing
that depends on materials, light intensities or the ambient light: materials never change
geometry, so a fit traces once and shades every solver step from the kept G-buffer.
Values are differentiable w.r.t. light positions (the smooth part); which object a sample
hits and whether a light is visible are discrete and carry no gradient.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import _intersect
from ._camera import corner_grid, pixel_grid, primary_rays
from ._effects import Effects, effects as decide_effects
from ._ops import SELECT_CHAIN_MAX, dot3, fold_any_below, fold_nearest, select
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
    """The scene's geometry stacked by kind (spheres, then planes), object axis last.

    Intersections are vectorised over each kind (not unrolled per object); per-entry
    tables give each stacked entry's object id and what its normal needs.
    """

    sphere_center: Float[Array, "3 s"]
    sphere_radius: Float[Array, " s"]
    plane_point: Float[Array, "3 p"]
    plane_normal: Float[Array, "3 p"]
    center: Float[Array, "3 o"]  # spheres' centres (0 for planes)
    inv_radius: Float[Array, " o"]  # 1/radius (1 for planes)
    flat_normal: Float[Array, "3 o"]  # planes' unit normals (0 for spheres)
    object_id: tuple[int, ...] = eqx.field(static=True)
    is_sphere: tuple[bool, ...] = eqx.field(static=True)


def _pack(scene: Scene) -> _Packed:
    dtype = scene.dtype
    objs = scene.objects
    sph = [i for i, o in enumerate(objs) if isinstance(o, Sphere)]
    pln = [i for i, o in enumerate(objs) if not isinstance(o, Sphere)]

    def stack(xs, shape):
        return jnp.stack(xs, axis=-1) if xs else jnp.zeros(shape, dtype)

    s_c = stack([objs[i].center for i in sph], (3, 0))
    s_r = stack([objs[i].radius for i in sph], (0,))
    p_p = stack([objs[i].point for i in pln], (3, 0))
    p_n = stack([safe_normalise(objs[i].normal)[0] for i in pln], (3, 0))
    ns, npl = len(sph), len(pln)
    center = jnp.concatenate([s_c, jnp.zeros((3, npl), dtype)], axis=1)
    inv_r = jnp.concatenate([1 / s_r, jnp.ones((npl,), dtype)])
    flat = jnp.concatenate([jnp.zeros((3, ns), dtype), p_n], axis=1)
    return _Packed(s_c, s_r, p_p, p_n, center, inv_r, flat, tuple(sph + pln), (True,) * ns + (False,) * npl)


def _distances(packed: _Packed, o, d) -> Float[Array, "o ..."]:
    """Distance to every object along every ray, in stacked order."""
    ts = []
    if packed.sphere_radius.shape[0]:
        ts.append(_intersect.spheres(o, d, packed.sphere_center, packed.sphere_radius))
    if packed.plane_point.shape[1]:
        ts.append(_intersect.planes(o, d, packed.plane_point, packed.plane_normal))
    return jnp.concatenate(ts, axis=0)


def _towards(light, position) -> tuple[Float[Array, "3 n"], Float[Array, " n"]]:
    """Unit vectors from each sample towards `light`, and the distance (inf: directional)."""
    if isinstance(light, PointLight):
        return safe_normalise(light.position[:, None] - position)
    unit, _ = safe_normalise(-light.direction)
    n = position.shape[1]
    return jnp.broadcast_to(unit[:, None], (3, n)), jnp.full((n,), jnp.inf, position.dtype)


def _coords(scene: Scene, where: str, samples: int, edge_pixels):
    """Image coordinates of the samples: every pixel's n x n grid ("grid"), the pixel
    corners ("corners"), or the n x n grids of the pixels in `edge_pixels` ("refined")."""
    h, w = scene.camera.height, scene.camera.width
    if where == "grid":
        return pixel_grid(h, w, samples, scene.dtype)
    if where == "corners":
        return corner_grid(h, w, scene.dtype)
    pix = jnp.minimum(edge_pixels, h * w - 1)
    su, sv = pixel_grid(1, 1, samples, scene.dtype)
    u = ((pix % w).astype(scene.dtype)[:, None] + su[None]).reshape(-1)
    v = ((pix // w).astype(scene.dtype)[:, None] + sv[None]).reshape(-1)
    return u, v


def _nearest(scene: Scene, where: str, samples: int, edge_pixels):
    """Primary rays (see `_coords`): distance to the nearest hit (inf: none) and its
    stacked object index."""
    u, v = _coords(scene, where, samples, edge_pixels)
    o, d = primary_rays(scene.camera, u, v)
    return fold_nearest(_distances(_pack(scene), o, d))


def _surface(scene: Scene, where: str, samples: int, edge_pixels, t, which):
    """Object hit, hit point, normal and eye direction of the primary rays."""
    dtype = scene.dtype
    n_obj = len(scene.objects)
    u, v = _coords(scene, where, samples, edge_pixels)
    o, d = primary_rays(scene.camera, u, v)
    eye = -d
    packed = _pack(scene)
    hit = jnp.isfinite(t)
    ids = jnp.asarray(packed.object_id, jnp.int32)[None]
    object_id = jnp.where(hit, select(which, ids)[0], n_obj)
    position = o + jnp.where(hit, t, 0)[None] * d
    sphere_n = (position - select(which, packed.center)) * select(which, packed.inv_radius[None])
    is_sphere = select(which, jnp.asarray(packed.is_sphere)[None])
    normal = jnp.where(is_sphere, sphere_n, select(which, packed.flat_normal))
    normal = jnp.where(dot3(normal, eye) < 0, -normal, normal)
    return object_id, position, normal.astype(dtype), eye


@functools.partial(jax.jit, static_argnames=("where", "samples"))
def _hits_fused(scene: Scene, where: str, samples: int, edge_pixels):
    if not scene.objects:
        u, v = _coords(scene, where, samples, edge_pixels)
        o, d = primary_rays(scene.camera, u, v)
        return jnp.zeros(u.shape, jnp.int32), jnp.zeros_like(o), jnp.zeros_like(o), -d
    t, which = _nearest(scene, where, samples, edge_pixels)
    return _surface(scene, where, samples, edge_pixels, t, which)


_nearest_jit = jax.jit(_nearest, static_argnames=("where", "samples"))
_surface_jit = jax.jit(_surface, static_argnames=("where", "samples"))


def _hits(scene: Scene, where: str, samples: int, edge_pixels):
    """Primary rays (see `_coords`): object hit, hit point, normal, eye direction.

    One program for up to `SELECT_CHAIN_MAX` objects; beyond, the nearest hit is its own
    program: in one, XLA's CPU fusion recomputed the fold over every object inside each
    consumer of the hit (64 spheres, 128 x 128: 50 ms against 4.9 ms split; 4 spheres:
    1.07 ms in one program against 1.28 split).
    """
    if len(scene.objects) <= SELECT_CHAIN_MAX:
        return _hits_fused(scene, where, samples, edge_pixels)
    t, which = _nearest_jit(scene, where, samples, edge_pixels)
    return _surface_jit(scene, where, samples, edge_pixels, t, which)


@functools.partial(jax.jit, static_argnames=("fx",))
def _lighting(scene: Scene, fx: Effects, object_id, position, normal, eye):
    """Per light: N.L (0 where shadowed or missed), R.E, and visibility."""
    m = object_id.shape[0]
    k = len(scene.lights)
    if k == 0 or not scene.objects:
        zk = jnp.zeros((k, m), position.dtype)
        return zk, zk, jnp.ones((k, m), bool)
    hit = object_id < len(scene.objects)
    packed = _pack(scene)
    # Lights are unrolled (a handful, each a few fused element-wise loops): XLA on the
    # CPU ran the (3, k, n) layout of all lights at once about twice as slowly.
    ndote = dot3(normal, eye)
    if any(fx.shadows):
        pos_ng = jax.lax.stop_gradient(position)
        scale = 1 + jnp.maximum(jnp.maximum(jnp.abs(pos_ng[0]), jnp.abs(pos_ng[1])), jnp.abs(pos_ng[2]))
        origin = pos_ng + (1e-4 * scale)[None] * jax.lax.stop_gradient(normal)
    ndotls, rdotes, visibles = [], [], []
    for light, shadowed in zip(scene.lights, fx.shadows):
        to_light, dist = _towards(light, position)
        ndotl = dot3(normal, to_light)
        rdote = 2 * ndotl * ndote - dot3(to_light, eye)  # R.E with R = 2N(N.L) - L
        visible = jnp.ones((m,), bool)
        if shadowed:
            ts = _distances(packed, origin, jax.lax.stop_gradient(to_light))
            blocked = fold_any_below(ts, jax.lax.stop_gradient(dist))
            # Only a light in front of the surface can be shadowed (behind, N.L <= 0).
            visible = ~(blocked & (ndotl > 0))
        ndotls.append(jnp.where(visible & hit, ndotl, 0))
        rdotes.append(jnp.where(hit, rdote, 0))
        visibles.append(visible)
    return jnp.stack(ndotls), jnp.stack(rdotes), jnp.stack(visibles)


def _trace_samples(scene: Scene, fx: Effects, where: str, samples: int = 1, edge_pixels=None):
    """The geometry pass for the samples named by `where` (see `_coords`).

    Two compiled programs, on purpose: in one, XLA's CPU fusion recomputes the whole
    nearest-hit chain inside every consumer (each light's N.L, R.E and shadow ray) and
    the pass ran about 3x slower; optimisation barriers do not survive its pipeline.
    Under an outer `jit` the two are inlined (correct, slower): keep the G-buffer.
    """
    object_id, position, normal, eye = _hits(scene, where, samples, edge_pixels)
    ndotl, rdote, visible = _lighting(scene, fx, object_id, position, normal, eye)
    return object_id, position, normal, ndotl, rdote, visible


@jax.jit
def _keys(object_id, visible):
    """One integer per sample naming its object and which lights it sees."""
    key = object_id
    for k in range(visible.shape[0]):
        key = key * 2 + visible[k].astype(key.dtype)
    return key


@functools.partial(jax.jit, static_argnames=("height", "width"))
def _edges(height: int, width: int, centre_keys, corner_keys):
    """Pixels whose corners disagree with their centre on object or shadow state.

    A straight edge that crosses a pixel separates at least one of its corners from
    another, so comparing corners (shared by neighbours) and centre finds every such
    pixel; features smaller than a pixel can still slip between the corners.
    """
    ck = corner_keys.reshape(height + 1, width + 1)
    mid = centre_keys.reshape(height, width)
    edge = (ck[:-1, :-1] != mid) | (ck[:-1, 1:] != mid) | (ck[1:, :-1] != mid) | (ck[1:, 1:] != mid)
    return edge.reshape(-1), jnp.sum(edge)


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
        fields = _trace_samples(scene, fx, "grid", samples)
        return GBuffer(*fields, jnp.zeros((0,), jnp.int32), adaptive=False, **common)

    centres = _trace_samples(scene, fx, "grid", 1)
    corners = _trace_samples(scene, fx, "corners")
    edge, count = _edges(h, w, _keys(centres[0], centres[5]), _keys(corners[0], corners[5]))
    if capacity is None:
        capacity = h * w if isinstance(count, jax.core.Tracer) else _capacity(int(count), h * w)
    (edge_pixels,) = jnp.nonzero(edge, size=capacity, fill_value=h * w)
    edge_pixels = edge_pixels.astype(jnp.int32)
    refined = _trace_samples(scene, fx, "refined", samples, edge_pixels)
    fields = [jnp.concatenate([a, b], axis=-1) for a, b in zip(centres, refined)]
    return GBuffer(*fields, edge_pixels, adaptive=True, **common)
