"""The geometry pass's programs: rays, nearest hits, the surface there, shadow rays, lighting.

Values are differentiable w.r.t. light positions and directions (the smooth part: N.L and
R.E at the traced hits). The rest is held: which object a sample hits and whether a light
is visible are discrete, and the hit points and normals carry no derivative w.r.t. the
camera or the objects' shapes (`_transformed._inputs`). Each object kind supplies its
geometry (`AbstractObject`); this module names none.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _vec
from ._camera import corner_grid, pixel_grid, primary_rays
from ._effects import Effects
from ._ops import SELECT_CHAIN_MAX, fold_any, fold_nearest, padding, select_row
from ._program import flatten, scene_program
from ._safe import safe_normalise
from ._scene import PointLight, Scene, unknown_kind
from ._shading import log_rdote
from ._transformed import _inputs, _run

__all__: list[str] = []


class _Packed(eqx.Module):
    """The scene's geometry stacked by kind (in `AbstractObject.trace_order`), the object
    axis last: ``params[k]`` is `kinds[k].pack` of that kind's objects.

    Intersections are vectorised over each kind beyond `SELECT_CHAIN_MAX` objects
    (`_per_object`); `object_id` gives each stacked entry's object index.
    """

    params: tuple
    kinds: tuple[type, ...] = eqx.field(static=True)
    counts: tuple[int, ...] = eqx.field(static=True)
    object_id: tuple[int, ...] = eqx.field(static=True)


def _pack(scene: Scene, which: tuple[int, ...] | None = None) -> _Packed:
    """`_Packed` of the scene's objects (or of the objects `which` only)."""
    objs = scene.objects
    which = range(len(objs)) if which is None else which
    why = unknown_kind(objs)  # a traced scene is unchecked
    if why is not None:
        raise TypeError(why)
    kinds = sorted({type(objs[i]) for i in which}, key=lambda k: k.trace_order)
    groups = [[i for i in which if type(objs[i]) is kind] for kind in kinds]
    return _Packed(
        tuple(kind.pack([objs[i] for i in group]) for kind, group in zip(kinds, groups)),
        tuple(kinds),
        tuple(len(g) for g in groups),
        tuple(i for g in groups for i in g),
    )


def _per_object(packed: _Packed, fn) -> list | Array | tuple:
    """``fn(kind, params, index)`` of every stacked object, in stacked order (`params`:
    the object's slice of its kind's packed arrays; `index`: its index into
    `scene.objects`): a list of per-object arrays for up to `SELECT_CHAIN_MAX` objects
    (unrolled: each fuses into the fold that consumes it; `index` a Python int), one
    ``(objects, ...)`` array (or a tuple of them, where `fn` gives a tuple), vectorised
    over each kind, beyond (`index` traced)."""
    ids, start = packed.object_id, 0
    unrolled = len(ids) <= SELECT_CHAIN_MAX
    parts = []
    for kind, params, count in zip(packed.kinds, packed.params, packed.counts):
        if unrolled:
            for i in range(count):
                parts.append(fn(kind, tuple(p[..., i] for p in params), ids[start + i]))
        else:
            index = jnp.asarray(ids[start : start + count], jnp.int32)
            axes = tuple(p.ndim - 1 for p in params)
            parts.append(
                jax.vmap(lambda prm, i, kind=kind: fn(kind, prm, i), in_axes=(axes, 0))(params, index)
            )
        start += count
    return parts if unrolled else jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)


def _distances(packed: _Packed, o: _vec.Vec3, d: _vec.Vec3) -> list | Float[Array, "o ..."]:
    """Distance to every object along every ray (`_per_object`)."""
    return _per_object(packed, lambda kind, params, _: kind.distance(params, o, d))


def _has_primitives(packed: _Packed) -> bool:
    return any(kind.primitives for kind in packed.kinds)


def _to_light(light, position: _vec.Vec3) -> tuple[_vec.Vec3, bool]:
    """The vector from each sample towards `light`, not normalised, and whether it ends
    there: ``(light.position - position, True)`` for a point light, ``(-unit direction,
    False)`` for a directional one. Shadow rays are the segments themselves; lighting
    scales its dot products by the reciprocal length (one array a light, where three
    normalised components would be three materialised arrays; the lighting program's
    kernel time: `benchmarks/profile_render.py`)."""
    if isinstance(light, PointLight):
        return _vec.sub(_vec.split(light.position), position), True
    return _vec.split(safe_normalise(-light.direction)[0]), False


def _inverse_length(v: _vec.Vec3) -> Float[Array, "..."]:
    """``1/|v|``, 0 (with finite derivatives) for the zero vector (a light on the sample)."""
    n2 = _vec.dot(v, v)
    ok = n2 > 0
    return jnp.where(ok, 1 / jnp.sqrt(jnp.where(ok, n2, jnp.ones_like(n2))), jnp.zeros_like(n2))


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


def _nearest(scene: Scene, edge_pixels, *, where: str, samples: int):
    """Primary rays (see `_coords`): distance to the nearest hit (inf: none), its
    stacked object index, and the rays' unit directions (a 3-vector field); where a
    kind's hits name a primitive (a mesh's triangle: `AbstractObject.hit`), also the
    primitive hit."""
    u, v = _coords(scene, where, samples, edge_pixels)
    extra = padding(u.shape[0])
    if extra:  # see `ALIGN`; the padding repeats the last sample and is cut off at the end
        u, v = jnp.pad(u, (0, extra), mode="edge"), jnp.pad(v, (0, extra), mode="edge")
    o, d = primary_rays(scene.camera, u, v)
    packed = _pack(scene)
    if not _has_primitives(packed):
        t, which = fold_nearest(_distances(packed, o, d))
        return t, which, d
    hits = _per_object(packed, lambda kind, params, _: kind.hit(params, o, d))
    ts, faces = ([h[0] for h in hits], [h[1] for h in hits]) if isinstance(hits, list) else hits
    t, which, primitive = fold_nearest(ts, faces)
    return t, which, d, primitive


def _surface(scene: Scene, t, which, direction, primitive=None, *, textures: bool = False):
    """Object hit, hit point, unit normal (turned towards the eye) and, where `textures`,
    texture coordinates (``(2, n)``; ``(2, 0)`` otherwise) of the primary rays with
    nearest hits `t`, `which` (and `primitive`, see `_nearest`) and directions
    `direction`.

    Every primary ray starts at the eye, so which way a sphere's or a plane's normals
    must turn is one sign per object, not a test per sample: a sphere's outward normal
    faces the eye at the first crossing ahead of it unless the eye is inside (then every
    hit is an exit), a plane's faces the eye's side. The signs are folded into the
    per-object tables (`AbstractObject.normal_table`): no dot product and select per
    sample."""
    n_obj = len(scene.objects)
    d = _vec.split(direction)
    packed = _pack(scene)
    hit = jnp.isfinite(t)
    ids = jnp.asarray(packed.object_id, jnp.int32)
    object_id = jnp.where(hit, select_row(which, ids), n_obj)
    cam = _vec.split(scene.camera.eye)
    position = _vec.add(cam, _vec.scale(d, jnp.where(hit, t, 0)))
    if primitive is None:
        primitive = jnp.zeros(which.shape, jnp.int32)
    # Per kind, the normal of the samples that hit one of its objects; the normal of
    # the kind hit is kept.
    normals, start = [], 0
    for kind, params, count in zip(packed.kinds, packed.params, packed.counts):
        normals.append(kind.surface_normal(params, which - start, primitive, position, d, scene.camera.eye))
        start += count
    normal = normals[-1]
    if len(normals) > 1:
        kind_of = select_row(which, jnp.asarray(np.repeat(np.arange(len(normals)), packed.counts), jnp.int32))
        for k in range(len(normals) - 2, -1, -1):
            normal = _vec.where(kind_of == k, normals[k], normal)
    if not textures:
        return object_id, _vec.stack(position), _vec.stack(normal), jnp.zeros((2, 0), t.dtype)
    # Per kind that maps texture coordinates, those of its hits (0 elsewhere: a kind that
    # maps none carries no texture, `check_scene`).
    coords, start = [], 0
    zero = jnp.zeros(t.shape, t.dtype)
    for kind, params, count in zip(packed.kinds, packed.params, packed.counts):
        mapped = kind.texture_wrap is not None
        coords.append(kind.texcoords(params, which - start, primitive, position) if mapped else (zero, zero))
        start += count
    uv = coords[-1]
    if len(coords) > 1:
        for k in range(len(coords) - 2, -1, -1):
            uv = tuple(jnp.where(kind_of == k, a, b) for a, b in zip(coords[k], uv))
    uv = tuple(jnp.where(hit, x, 0) for x in uv)
    return object_id, _vec.stack(position), _vec.stack(normal), jnp.stack(uv)


def _blocked(
    packed: _Packed, origin, delta: _vec.Vec3, bounded: bool, object_id, lift: _vec.Vec3
) -> Bool[Array, "..."]:
    """Whether any object meets the shadow rays ``origin + s*delta`` (``0 < s < 1``, or
    ``s > 0`` where not `bounded`; see `Sphere.blocks`). Each ray starts
    `lift` off its surface in the test against the object it lies on, and on the
    surface itself in the tests against the others (see `_occlusion`)."""

    def start(index):
        on_it = (object_id == index).astype(lift[0].dtype)
        return _vec.add(origin, _vec.scale(lift, on_it))

    return fold_any(
        _per_object(packed, lambda kind, params, i: kind.blocks(params, start(i), delta, bounded))
    )


def _occlusion(scene: Scene, fx: Effects, object_id, position: _vec.Vec3, normal: _vec.Vec3):
    """Per light with shadow rays (``fx.shadows``): whether one of its occluders
    (``fx.occluders``) lies between each sample and the light (a tuple of ``(n,)``
    arrays; no gradient: visibility is discrete).

    `delta` is the unnormalised vector from the sample to the light: the segment tests
    need no normalisation and no division. Against the object a sample lies on, the
    segment starts a little off the surface along the normal (its own surface at s = 0
    is not a crossing); against every other object it starts on the surface, so that it
    never steps through a plane it is near (where two planes meet at an acute angle,
    an offset along one normal crossed the other, and the pruned and unpruned programs
    disagreed). One output a light, not stacked: the lighting program reads them as
    they are."""
    position = tuple(jax.lax.stop_gradient(x) for x in position)
    normal = tuple(jax.lax.stop_gradient(x) for x in normal)
    scale = 1 + jnp.maximum(jnp.maximum(jnp.abs(position[0]), jnp.abs(position[1])), jnp.abs(position[2]))
    lift = _vec.scale(normal, 1e-4 * scale)
    hit = object_id < len(scene.objects)
    blocked = []
    for k, light in enumerate(scene.lights):
        if fx.shadows[k]:
            packed = _pack(scene, fx.occluders_of(k, len(scene.objects)))  # see `difftrace.effects`
            delta, bounded = _to_light(light, position)
            if not any(kind.culls_idle_rays for kind in packed.kinds):
                blocked.append(_blocked(packed, position, delta, bounded, object_id, lift))
                continue
            # Only a light in front of the surface can be shadowed (`_lighting`): a sample
            # that hits nothing, or whose normal faces clearly away from the light (N.L
            # below -1e-4, far beyond the rounding by which the lighting program's N.L may
            # differ), casts no shadow ray. Its segment starts at infinity, which a kind
            # that `culls_idle_rays` skips, and its answer is False whatever a kind's
            # test makes of it.
            facing = _vec.dot(normal, delta)
            cast = hit & ~((facing < 0) & (facing * facing > 1e-8 * _vec.dot(delta, delta)))
            origin = tuple(jnp.where(cast, x, jnp.inf) for x in position)
            blocked.append(_blocked(packed, origin, delta, bounded, object_id, lift) & cast)
    return tuple(blocked)


def _lighting(
    scene: Scene, fx: Effects, object_id, position: _vec.Vec3, normal: _vec.Vec3, eye: _vec.Vec3, blocked
):
    """Per light: N.L (0 where shadowed or missed), log R.E where the specular term counts
    (`log_rdote`; not computed without the specular effect), and visibility, given the
    occlusion of the shadowed lights (`_occlusion`)."""
    m = object_id.shape
    if not scene.lights:
        zk = jnp.zeros((0,) + m, position[0].dtype)
        return zk, zk, jnp.ones((0,) + m, bool)
    hit = object_id < len(scene.objects)
    # Lights are unrolled (a handful, each a few fused element-wise loops): XLA on the
    # CPU ran the (3, k, n) layout of all lights at once about twice as slowly.
    ndote = _vec.dot(normal, eye) if fx.specular else None
    ndotls, logs, visibles = [], [], []
    rows = iter(range(len(scene.lights)))  # `blocked` has an entry per shadowed light, in order
    for light, has_shadow in zip(scene.lights, fx.shadows):
        delta, is_point = _to_light(light, position)
        inv = _inverse_length(delta) if is_point else 1  # directional: already a unit vector
        ndotl = _vec.dot(normal, delta) * inv
        # Only a light in front of the surface can be shadowed (behind, N.L <= 0).
        visible = ~(blocked[next(rows)] & (ndotl > 0)) if has_shadow else jnp.ones(m, bool)
        ndotl = jnp.where(visible & hit, ndotl, 0)
        if fx.specular:
            rdote = 2 * ndotl * ndote - _vec.dot(delta, eye) * inv  # R.E with R = 2N(N.L) - L
            logs.append(log_rdote(ndotl, rdote))  # -inf where N.L is 0: shadowed or missed
        else:
            logs.append(jnp.full(m, -jnp.inf, ndotl.dtype))
        ndotls.append(ndotl)
        visibles.append(visible)
    return jnp.stack(ndotls), jnp.stack(logs), jnp.stack(visibles)


_nearest_program = scene_program(_nearest, static_argnames=("where", "samples"))


_surface_program = scene_program(_surface, static_argnames=("textures",))


@functools.partial(scene_program, static_argnames=("fx",))
def _occlusion_program(scene: Scene, object_id, position, normal, *, fx: Effects):
    return _occlusion(scene, fx, object_id, _vec.split(position), _vec.split(normal))


@functools.partial(scene_program, static_argnames=("fx", "n"))
def _lighting_program(
    scene: Scene, object_id, position, normal, texcoord, direction, blocked, *, fx: Effects, n: int
):
    """`_lighting`; with padding (more than `n` samples), also the surface cut to `n`."""
    eye = _vec.neg(direction)
    ndotl, logs, visible = _lighting(
        scene, fx, object_id, _vec.split(position), _vec.split(normal), eye, blocked
    )
    lit = ndotl[:, :n], logs[:, :n], visible[:, :n]
    # Without padding the surface arrays are the G-buffer's as they are (not copied).
    if object_id.shape[0] == n:
        return lit
    return (object_id[:n], position[:, :n], normal[:, :n]) + lit + (texcoord[:, :n],)


@functools.partial(scene_program, static_argnames=("where", "samples"))
def _no_objects(scene: Scene, edge_pixels, *, where: str, samples: int):
    u, _ = _coords(scene, where, samples, edge_pixels)
    k = len(scene.lights)
    zero3, zk = jnp.zeros((3,) + u.shape, u.dtype), jnp.zeros((k,) + u.shape, u.dtype)
    no_highlight = jnp.full((k,) + u.shape, -jnp.inf, u.dtype)
    fields = (jnp.zeros(u.shape, jnp.int32), zero3, zero3, zk, no_highlight, jnp.ones((k,) + u.shape, bool))
    return fields + (jnp.zeros((2, 0), u.dtype),)


def _trace_samples(scene: Scene, fx: Effects, where: str, samples: int = 1, edge_pixels=None, flat=None):
    """The geometry pass for the samples named by `where` (see `_coords`): the
    G-buffer's fields.

    Four compiled programs, on purpose: the nearest hit (and the ray directions), the
    surface there (object, point, normal, texture coordinates), the shadow rays (where `fx` has any), and the
    lighting (N.L, R.E, visibility). In fewer, XLA's CPU fusion recomputes producers'
    chains inside every consumer, or materialises every per-object distance (three
    spheres on a plane, two lights, 256 x 256: 4.2 ms as three programs with the shadow
    rays in the lighting, 16 ms with the first two as one, 88 ms with the last two, and
    the shadow rays in the lighting 4.9 ms against 3.9 ms apart; 64 spheres, 128 x 128:
    the nearest hit in the surface's program took 50 ms against 4.9 ms). Optimisation
    barriers do not survive its pipeline. Under an outer `jit` they are inlined into
    one, and `_run` stores the nearest hits and the lighting there (`_ops.materialise`)
    so that XLA keeps them apart (`benchmarks/grad_speed.py`, `jit(render)` rows).
    `flat`: the scene flattened, if at hand.
    """
    geometry, lighting = _inputs(flatten(scene) if flat is None else flat)
    if not scene.objects:
        return _no_objects(geometry, edge_pixels, where=where, samples=samples)
    h, w = scene.camera.height, scene.camera.width
    n = {"grid": h * w * samples**2, "corners": (h + 1) * (w + 1)}.get(where)
    n = edge_pixels.shape[0] * samples**2 if n is None else n
    nearest = _run(
        _nearest_program, geometry, edge_pixels, where=where, samples=samples, store=len(scene.objects) > 1
    )
    object_id, position, normal, texcoord = _run(_surface_program, geometry, *nearest, textures=fx.textures)
    direction = nearest[2]
    blocked = (
        _run(_occlusion_program, geometry, object_id, position, normal, fx=fx) if any(fx.shadows) else None
    )
    surface = (object_id, position, normal, texcoord)
    out = _run(_lighting_program, lighting, *surface, direction, blocked, fx=fx, n=n, store=True)
    if any(type(o).calls_the_host for o in scene.objects):
        _finished(nearest, blocked)
    return (object_id, position, normal) + out + (texcoord,) if object_id.shape[0] == n else out


def _finished(*outputs) -> None:
    """Wait for the programs that gave `outputs` (those computed here, not traced; see
    `AbstractObject.calls_the_host`): a program whose outputs were all dropped cannot be
    waited for at exit."""
    jax.block_until_ready([x for x in jax.tree.leaves(outputs) if not isinstance(x, jax.core.Tracer)])
