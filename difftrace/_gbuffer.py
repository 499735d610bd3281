"""The geometry pass: rays, nearest hits, normals, light and eye directions, visibility.

Its output, a `GBuffer`, holds everything the shading pass needs per sample and nothing
that depends on materials, light intensities or the ambient light: materials never change
geometry, so a fit traces once and shades every solver step from the kept G-buffer.
Values are differentiable w.r.t. light positions and directions (the smooth part: N.L and
R.E at the traced hits). The rest is held: which object a sample hits and whether a light
is visible are discrete, and the hit points and normals carry no derivative w.r.t. the
camera or the objects' shapes (`_inputs`).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _vec
from ._camera import corner_grid, pixel_grid, primary_rays
from ._effects import Effects, effects as decide_effects, for_any_materials
from ._ops import SELECT_CHAIN_MAX, fold_any, fold_nearest, materialise, padding, select_row, select_rows
from ._prepare import checked_effects
from ._program import flatten, scene_program
from ._safe import safe_normalise
from ._scene import OBJECT_KINDS, PointLight, Scene, kind_error
from ._shading import log_rdote

__all__ = ["GBuffer", "trace"]


class GBuffer(eqx.Module):
    """Per-sample geometry of a rendered scene (structure-of-arrays: samples last).

    - `object_id`: index into `scene.objects` of the object hit; `n_objects` where none.
    - `position`, `normal`: hit point and unit shading normal (turned towards the eye).
    - `ndotl`: N.L for each light, already 0 where the light is shadowed or behind.
    - `log_rdote`: for each light, ``log R.E`` (R = 2N(N.L) - L) where its specular term
      counts (N.L > 0 as above, R.E > 0), ``-inf`` elsewhere (`difftrace.log_rdote`);
      ``-inf`` everywhere where the effects have no specular term. The logarithm is
      taken here, once, so that shading takes one exponential for ``max(0, R.E)**Es``.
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
    log_rdote: Float[Array, "k n"]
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

    def take(self, rows, *, object_id=None, surface: bool = True) -> "GBuffer":
        """The samples `rows` (integers, numpy or JAX) as a G-buffer of one row of
        ``len(rows)`` samples, one a pixel: what shading a chosen set of samples needs
        (fitting's compacted, blocked layout is built with it).

        A negative entry of `rows` is padding: lit by nothing (N.L 0, no highlight,
        visible) and hitting no object, unless `object_id` (one object index per row)
        says which object each row counts for. `surface=False` leaves the hit points,
        normals and visibility empty (shading reads only the objects, N.L and log R.E;
        visibility is folded into N.L already).
        """
        rows = np.asarray(rows)
        valid = rows >= 0
        idx = jnp.asarray(np.where(valid, rows, 0))
        keep = jnp.asarray(valid)

        def pick(x, fill):
            return jnp.where(keep, x[..., idx], jnp.asarray(fill, x.dtype))

        ids = pick(self.object_id, self.n_objects) if object_id is None else jnp.asarray(object_id, jnp.int32)
        m = len(rows)
        if surface:
            position, normal, visible = pick(self.position, 0), pick(self.normal, 0), pick(self.visible, True)
        else:
            dtype, k = self.position.dtype, self.ndotl.shape[0]
            position, normal = jnp.zeros((3, 0), dtype), jnp.zeros((3, 0), dtype)
            visible = jnp.zeros((k, 0), bool)
        fields = (ids, position, normal, pick(self.ndotl, 0), pick(self.log_rdote, -jnp.inf), visible)
        static = dict(height=1, width=m, samples=1, n_objects=self.n_objects, effects=self.effects)
        if surface:
            return _gbuffer(fields, _no_edge_pixels(), adaptive=False, **static)
        # Empty surface fields do not match the samples' count that `__init__` checks:
        # the structure comes from an empty G-buffer of the same static layout.
        empty = [jnp.zeros(x.shape[:-1] + (0,), x.dtype) for x in fields]
        structure = jax.tree.structure(GBuffer(*empty, _no_edge_pixels(), adaptive=False, **static))
        return jax.tree.unflatten(structure, [*fields, _no_edge_pixels()])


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
    for i in which:
        if type(objs[i]) not in OBJECT_KINDS.values():  # a traced scene is unchecked
            raise TypeError(kind_error(f"objects[{i}]", objs[i], OBJECT_KINDS.values()))
    kinds = sorted({type(objs[i]) for i in which}, key=lambda k: k.trace_order)
    groups = [[i for i in which if type(objs[i]) is kind] for kind in kinds]
    return _Packed(
        tuple(kind.pack([objs[i] for i in group]) for kind, group in zip(kinds, groups)),
        tuple(kinds),
        tuple(len(g) for g in groups),
        tuple(i for g in groups for i in g),
    )


def _per_object(packed: _Packed, fn) -> list | Array:
    """``fn(kind, params, index)`` of every stacked object, in stacked order (`params`:
    the object's slice of its kind's packed arrays; `index`: its index into
    `scene.objects`): a list of per-object arrays for up to `SELECT_CHAIN_MAX` objects
    (unrolled: each fuses into the fold that consumes it; `index` a Python int), one
    ``(objects, ...)`` array, vectorised over each kind, beyond (`index` traced)."""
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
    return parts if unrolled else jnp.concatenate(parts, axis=0)


def _distances(packed: _Packed, o: _vec.Vec3, d: _vec.Vec3) -> list | Float[Array, "o ..."]:
    """Distance to every object along every ray (`_per_object`)."""
    return _per_object(packed, lambda kind, params, _: kind.distance(params, o, d))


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
    stacked object index, and the rays' unit directions (a 3-vector field)."""
    u, v = _coords(scene, where, samples, edge_pixels)
    extra = padding(u.shape[0])
    if extra:  # see `ALIGN`; the padding repeats the last sample and is cut off at the end
        u, v = jnp.pad(u, (0, extra), mode="edge"), jnp.pad(v, (0, extra), mode="edge")
    o, d = primary_rays(scene.camera, u, v)
    t, which = fold_nearest(_distances(_pack(scene), o, d))
    return t, which, d


def _surface(scene: Scene, t, which, direction):
    """Object hit, hit point and unit normal (turned towards the eye) of the primary
    rays with nearest hits `t`, `which` and directions `direction`.

    Every primary ray starts at the eye, so which way an object's normals must turn is
    one sign per object, not a test per sample: a sphere's outward normal faces the eye
    at the first crossing ahead of it unless the eye is inside (then every hit is an
    exit), a plane's faces the eye's side. The signs are folded into the per-object
    tables: no dot product and select per sample."""
    n_obj = len(scene.objects)
    d = _vec.split(direction)
    packed = _pack(scene)
    hit = jnp.isfinite(t)
    ids = jnp.asarray(packed.object_id, jnp.int32)
    object_id = jnp.where(hit, select_row(which, ids), n_obj)
    cam = _vec.split(scene.camera.eye)
    position = _vec.add(cam, _vec.scale(d, jnp.where(hit, t, 0)))
    dtype = t.dtype
    total = len(packed.object_id)
    # Per kind, its rows for every stacked object (zero for the other kinds' entries),
    # selected by the object hit; the normal of the kind hit is kept.
    normals, start = [], 0
    for kind, params, count in zip(packed.kinds, packed.params, packed.counts):
        table = kind.normal_table(params, scene.camera.eye)
        full = jnp.concatenate(
            [
                jnp.zeros((table.shape[0], start), dtype),
                table,
                jnp.zeros((table.shape[0], total - start - count), dtype),
            ],
            axis=1,
        )
        normals.append(kind.shading_normal(select_rows(which, full), position))
        start += count
    normal = normals[-1]
    if len(normals) > 1:
        kind_of = select_row(which, jnp.asarray(np.repeat(np.arange(len(normals)), packed.counts), jnp.int32))
        for k in range(len(normals) - 2, -1, -1):
            normal = _vec.where(kind_of == k, normals[k], normal)
    return object_id, _vec.stack(position), _vec.stack(normal)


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
    blocked = []
    for k, light in enumerate(scene.lights):
        if fx.shadows[k]:
            packed = _pack(scene, fx.occluders_of(k, len(scene.objects)))  # see `difftrace.effects`
            delta, bounded = _to_light(light, position)
            blocked.append(_blocked(packed, position, delta, bounded, object_id, lift))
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
_surface_program = scene_program(_surface)


@functools.partial(scene_program, static_argnames=("fx",))
def _occlusion_program(scene: Scene, object_id, position, normal, *, fx: Effects):
    return _occlusion(scene, fx, object_id, _vec.split(position), _vec.split(normal))


@functools.partial(scene_program, static_argnames=("fx", "n"))
def _lighting_program(scene: Scene, object_id, position, normal, direction, blocked, *, fx: Effects, n: int):
    """`_lighting`; with padding (more than `n` samples), also the surface cut to `n`."""
    eye = _vec.neg(direction)
    ndotl, logs, visible = _lighting(
        scene, fx, object_id, _vec.split(position), _vec.split(normal), eye, blocked
    )
    lit = ndotl[:, :n], logs[:, :n], visible[:, :n]
    # Without padding the surface arrays are the G-buffer's as they are (not copied).
    return lit if object_id.shape[0] == n else (object_id[:n], position[:, :n], normal[:, :n]) + lit


@functools.partial(scene_program, static_argnames=("where", "samples"))
def _no_objects(scene: Scene, edge_pixels, *, where: str, samples: int):
    u, _ = _coords(scene, where, samples, edge_pixels)
    k = len(scene.lights)
    zero3, zk = jnp.zeros((3,) + u.shape, u.dtype), jnp.zeros((k,) + u.shape, u.dtype)
    no_highlight = jnp.full((k,) + u.shape, -jnp.inf, u.dtype)
    return jnp.zeros(u.shape, jnp.int32), zero3, zero3, zk, no_highlight, jnp.ones((k,) + u.shape, bool)


@functools.cache
def _roles(treedef) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """Per leaf of a scene with structure `treedef`: whether only shading reads it (a
    material, a light's intensity, the ambient light, the background), and whether it
    places a light (a position or a direction); the other leaves are the geometry
    (the camera, the objects' shapes)."""
    names = [
        [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        for path, _ in jax.tree_util.tree_flatten_with_path(
            jax.tree.unflatten(treedef, range(treedef.num_leaves))
        )[0]
    ]
    shading = tuple(
        "material" in p or p[0] in ("ambient", "background") or p[-1] == "intensity" for p in names
    )
    placing = tuple(p[0] == "lights" and p[-1] in ("position", "direction") for p in names)
    return shading, placing


_stand_ins: dict = {}  # concrete zeros per (shape, dtype), see `_inputs`


def _stand_in(x):
    key = (x.shape, x.dtype)  # a scene's leaves are never weakly typed (`_scene`)
    if key not in _stand_ins:
        with jax.ensure_compile_time_eval():  # concrete even while tracing
            _stand_ins[key] = jnp.zeros(x.shape, x.dtype)
    return _stand_ins[key]


@jax.jit
def _hold(leaves):
    return [jax.lax.stop_gradient(x) for x in leaves]


def _inputs(flat):
    """The scene's leaves as the geometry programs take them: (for the nearest hit, the
    surface and the shadow rays; for the lighting).

    The geometry pass is held: hit points, normals and visibility carry no derivative,
    so a traced camera or object shape is taken by value (`stop_gradient`, one call for
    all of them). Only the lighting takes the lights' placement as given (its smooth
    part: N.L and R.E). A traced leaf that only shading reads is replaced by a stand-in
    of its type: these programs never read it, and given a tracer a transformation
    would take them in all the same (under `jax.grad` of a material: a linearisation
    of each, where the geometry pass itself runs in about 1 ms).
    """
    leaves, treedef = flat
    traced = [isinstance(x, jax.core.Tracer) for x in leaves]
    if not any(traced):
        return flat, flat
    shading, placing = _roles(treedef)
    hold = [i for i, t in enumerate(traced) if t and not shading[i]]
    held = dict(zip(hold, _hold([leaves[i] for i in hold])))
    geometry, lighting = list(leaves), list(leaves)
    for i, t in enumerate(traced):
        if t:
            geometry[i] = _stand_in(leaves[i]) if shading[i] else held[i]
            lighting[i] = leaves[i] if placing[i] else geometry[i]
    return (geometry, treedef), (lighting, treedef)


def _staging() -> bool:
    """Whether a `jax.jit` (or another staging transformation) is tracing now: under one,
    even a computation of constants becomes part of the traced program."""
    return isinstance(jax.lax.convert_element_type(0, jnp.int32), jax.core.Tracer)


def _run(program, flat, *args, store: bool = False, **static):
    """``program(flat, *args, **static)``.

    With concrete inputs inside a transformation of something else (`jax.grad` of a
    material), as a plain call: otherwise JAX takes every program call through its
    Python path, 0.2 to 0.5 ms each. While a `jax.jit` traces it, with its outputs
    stored where `store` (`_ops.materialise`): inlined into one program, the geometry
    pass would otherwise be fused into its consumers and recomputed per use. Storing
    the nearest hits and the lighting was fastest of the combinations measured (three
    spheres on a plane, 256 x 256, float32: 2.7 ms, against 3.1 storing every
    program's outputs, 8.0 the lighting's alone and 1.1 s none; one sphere 1.3 ms).
    """
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((flat[0], args)))
    if concrete and _eval is not None:
        with _eval():
            return program(flat, *args, **static)
    out = program(flat, *args, **static)
    if store and not concrete and _staging():
        out = jax.tree.map(materialise, out)
    return out


def _eval_context():
    """A context in which JAX evaluates eagerly, whatever transformation is active (JAX's
    own `set_current_trace`; None where this JAX has none: then programs are called as
    they are, with the same results)."""
    try:
        from jax._src import core
    except ImportError:  # pragma: no cover
        return None
    set_trace, trace = getattr(core, "set_current_trace", None), getattr(core, "eval_trace", None)
    if set_trace is None or trace is None:  # pragma: no cover
        return None
    return lambda: set_trace(trace)


_eval = _eval_context()


def _trace_samples(scene: Scene, fx: Effects, where: str, samples: int = 1, edge_pixels=None, flat=None):
    """The geometry pass for the samples named by `where` (see `_coords`).

    Four compiled programs, on purpose: the nearest hit (and the ray directions), the
    surface there (object, point, normal), the shadow rays (where `fx` has any), and the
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
    t, which, direction = _run(
        _nearest_program, geometry, edge_pixels, where=where, samples=samples, store=True
    )
    object_id, position, normal = _run(_surface_program, geometry, t, which, direction)
    blocked = (
        _run(_occlusion_program, geometry, object_id, position, normal, fx=fx) if any(fx.shadows) else None
    )
    out = _run(
        _lighting_program, lighting, object_id, position, normal, direction, blocked, fx=fx, n=n, store=True
    )
    return (object_id, position, normal) + out if object_id.shape[0] == n else out


def _keys(object_id, visible):
    """One integer per sample naming its object and which lights it sees."""
    key = object_id
    for k in range(visible.shape[0]):
        key = key * 2 + visible[k].astype(key.dtype)
    return key


@functools.partial(jax.jit, static_argnames=("height", "width"))
def _edges(height: int, width: int, centres, corners):
    """Pixels whose corners disagree with their centre on object or shadow state.

    A straight edge that crosses a pixel separates at least one of its corners from
    another, so comparing corners (shared by neighbours) and centre finds every such
    pixel; features smaller than a pixel can still slip between the corners.
    """
    ck = _keys(corners[0], corners[5]).reshape(height + 1, width + 1)
    mid = _keys(centres[0], centres[5]).reshape(height, width)
    edge = (ck[:-1, :-1] != mid) | (ck[:-1, 1:] != mid) | (ck[1:, :-1] != mid) | (ck[1:, 1:] != mid)
    return edge.reshape(-1)


@functools.cache
def _no_edge_pixels() -> Int[Array, " 0"]:
    """The empty `edge_pixels` of a plain G-buffer, made once. Made concrete even when the
    first call comes while tracing under `jax.jit`: a cached tracer would leak into every
    later trace."""
    with jax.ensure_compile_time_eval():
        return jnp.zeros((0,), jnp.int32)


@functools.partial(jax.jit, static_argnames=("capacity",))
def _edge_list(edge, capacity: int):
    """The flat indices of the edge pixels, padded with ``edge.size`` to `capacity`."""
    (pixels,) = jnp.nonzero(edge, size=capacity, fill_value=edge.shape[0])
    return pixels.astype(jnp.int32)


@jax.jit
def _join(centres, refined):
    """The adaptive G-buffer's fields: the centres' samples, then the refined ones."""
    return [jnp.concatenate([a, b], axis=-1) for a, b in zip(centres, refined)]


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
        effects = for_any_materials(decide_effects(scene) if effects is None else effects, scene)
    return trace_flat(scene, flat, samples=samples, adaptive=adaptive, effects=effects, capacity=capacity)


_layouts: dict = {}  # G-buffer tree structure per static layout (see `_gbuffer`)


def _gbuffer(fields, edge_pixels, **static) -> GBuffer:
    """`GBuffer(*fields, edge_pixels, **static)`: constructed once per static layout (its
    checks run then), unflattened from that structure after (5 us a call against 0.11 ms
    through equinox's `__init__`, which is Python work per field)."""
    key = tuple(sorted(static.items(), key=lambda kv: kv[0]))
    treedef = _layouts.get(key)
    if treedef is None:
        gb = GBuffer(*fields, edge_pixels, **static)
        if len(_layouts) >= 64:
            _layouts.clear()
        _layouts[key] = jax.tree.structure(gb)
        return gb
    return jax.tree.unflatten(treedef, [*fields, edge_pixels])


def trace_flat(scene: Scene, flat, *, samples=1, adaptive=False, effects=None, capacity=None) -> GBuffer:
    """`trace`, given also the scene flattened (`_program.flatten`), as `render` has it."""
    samples = int(samples)
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if adaptive and samples < 2:
        raise ValueError(f"adaptive sampling needs samples >= 2, got {samples}")
    if capacity is not None and (
        isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1
    ):
        raise ValueError(f"capacity must be an integer >= 1 (edge pixels refined), got {capacity!r}")
    fx = decide_effects(scene) if effects is None else effects
    if len(fx.shadows) != len(scene.lights):
        raise ValueError(f"effects.shadows has {len(fx.shadows)} flags for {len(scene.lights)} lights")
    h, w = scene.camera.height, scene.camera.width
    common = dict(height=h, width=w, samples=samples, n_objects=len(scene.objects), effects=fx)
    if not adaptive:
        fields = _trace_samples(scene, fx, "grid", samples, flat=flat)
        return _gbuffer(fields, _no_edge_pixels(), adaptive=False, **common)

    centres = _trace_samples(scene, fx, "grid", 1, flat=flat)
    corners = _trace_samples(scene, fx, "corners", flat=flat)
    edge = _edges(h, w, centres, corners)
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
