"""Large meshes traced on the host: Intel Embree proposes triangles, difftrace's own
watertight test decides.

Embree (through `embreex`, pip-installable) finds the nearest triangle along a ray in a
bounding volume hierarchy, some 100 times faster on this CPU than the traversal in JAX
measured in `benchmarks/mesh_engines.py`, but its float32 test lets 1 to 3 in 1,000
rays aimed at shared edges slip through. So Embree only proposes: it traces a copy of the
mesh in which every triangle is grown within its plane by a margin far above Embree's
rounding error (no ray that meets a triangle can miss its grown copy), and the
proposed triangle is then tested exactly by `_mesh._crossing`, the watertight test of
the brute-force path, in the mesh's own dtype. A proposal the ray does not meet (it
passed through the margin) has the triangles around it tested; if none is met close to
the proposal, Embree is asked again from just beyond it. The result is the brute force's
nearest hit, except that two surfaces that share no vertex and cross a ray within
`STEP` of each other may be ordered either way (``docs/meshes.md``).

Used by `Mesh` through `jax.pure_callback` for meshes of at least `MIN_FACES`
triangles when `embreex` is installed (``DIFFTRACE_MESH_ENGINE=jax`` keeps every mesh
in the brute-force JAX path); inside `jax.jit` and `jax.vmap` alike. The geometry pass
is held under differentiation, so the callback never carries a derivative.
"""

import collections
import os
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _mesh, _vec

__all__: list[str] = []

#: Meshes with at least this many triangles are traced by Embree where it is installed
#: (below, the brute force in JAX costs less than a host round trip:
#: `benchmarks/mesh_engines.py`).
MIN_FACES = 256

#: The margin each triangle is grown by, relative to its longest edge, and its floor
#: relative to the mesh's coordinate scale (64 float32 rounding steps of the largest
#: coordinate; Embree's rays start at the mesh's box, where its errors are a few).
GROW, GROW_FLOOR = 2.0**-16, 2.0**-18

#: How far beyond a proposal the next query starts, relative to the coordinate scale.
STEP = 2.0**-16

_MAX_ROUNDS = 32  # then the rays left are decided by the exact test on every triangle


#: Rays a query thread takes at least (embreex traces one ray at a time without holding
#: Python's lock: a query split over the cores runs in parallel).
_MIN_RAYS_A_THREAD = 8192
_THREADS = max(1, min(os.cpu_count() or 1, 16))
_POOL: list = []  # [(pid, executor)]


def _pool():
    """The threads that share Embree's queries, one a core (made at first use, and anew
    in a forked child, which has none of its parent's threads)."""
    if not _POOL or _POOL[0][0] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        _POOL[:] = [(os.getpid(), ThreadPoolExecutor(max_workers=_THREADS, thread_name_prefix="difftrace-embree"))]
    return _POOL[0][1]


def _parts(n: int) -> list[slice]:
    """`n` rays in contiguous parts, one a query thread (one part for few rays)."""
    k = max(1, min(_THREADS, n // _MIN_RAYS_A_THREAD))
    edges = np.linspace(0, n, k + 1).astype(int)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def installed() -> bool:
    try:
        import embreex.rtcore_scene  # noqa: F401
    except ImportError:
        return False
    return True


_SETTING = os.environ.get("DIFFTRACE_MESH_ENGINE", "auto")
if _SETTING.lower() not in ("auto", "jax"):
    warnings.warn(f"DIFFTRACE_MESH_ENGINE must be 'auto' or 'jax', got {_SETTING!r}: using 'auto'", stacklevel=2)
_ENABLED = _SETTING.lower() != "jax" and installed()


def wanted(faces: int) -> bool:
    """Whether a mesh padded to `faces` triangles is traced here (a trace-time choice)."""
    return _ENABLED and faces >= MIN_FACES


def _grown(rows: np.ndarray, scale: float) -> np.ndarray:
    """Each triangle of the corners `rows` ``(9, f)`` (float64) grown within its plane,
    as Embree's float32 triangles ``(f, 3, 3)``: every edge moved outward by at least its
    margin (each corner along its angle's bisector by margin/sin(half angle), the sine
    floored at 1/8 for slivers, which only grows them more). Worked per coordinate, on
    contiguous rows of the faces."""

    def norm(x):
        return np.sqrt(_vec.dot(tuple(x), tuple(x)))  # x*x + y*y + z*z in that order, as np.linalg.norm adds

    corner = [rows[3 * k : 3 * k + 3] for k in range(3)]
    longest = np.maximum(np.maximum(norm(corner[0] - corner[2]), norm(corner[1] - corner[0])), norm(corner[2] - corner[1]))
    margin = GROW * longest + GROW_FLOOR * scale
    out = np.empty((rows.shape[1], 3, 3), np.float32)
    for k in range(3):
        v, a, b = corner[k], corner[(k + 1) % 3], corner[(k + 2) % 3]
        ea, eb = a - v, b - v
        ea /= np.maximum(norm(ea), 1e-300)
        eb /= np.maximum(norm(eb), 1e-300)
        inward = ea + eb
        inward /= np.maximum(norm(inward), 1e-300)
        half_sine = np.sqrt(np.clip((1 - _vec.dot(tuple(ea), tuple(eb))) / 2, 0, 1))
        step = margin / np.maximum(half_sine, 1 / 8)
        for c in range(3):
            out[:, k, c] = v[c] - inward[c] * step
    return out


class _Engine:
    """One mesh on the host: its Embree scene of grown triangles, its exact triangles
    (`pack`'s corners and edge orders, unchanged), and the triangles around each
    vertex position (built when first needed)."""

    def __init__(self, corners: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        swaps = _mesh.edge_swaps(corners)  # as `Mesh.pack` has them
        self.corners = corners  # (9, f)
        self.edge_bits = (swaps[0] | (swaps[1] << 1) | (swaps[2] << 2)).astype(np.int8)  # (f,)
        self.rows = np.ascontiguousarray(corners.T)  # (f, 9): a triangle's corners in one row
        exact = corners.astype(np.float64)  # (9, f)
        self.lo = np.array([exact[c::3].min() for c in range(3)])  # rows c, c+3, c+6: coordinate c
        self.hi = np.array([exact[c::3].max() for c in range(3)])
        self.scale = float(np.max(np.abs(np.concatenate([self.lo, self.hi]))) + np.max(self.hi - self.lo))
        pad = 2 * GROW_FLOOR * self.scale + GROW * float(np.max(self.hi - self.lo))
        self.lo, self.hi = self.lo - pad, self.hi + pad
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, _grown(exact, self.scale))
        # embreex builds the hierarchy at a scene's first query; made here, once, so that
        # later queries only read the scene and may run side by side.
        self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), output=1)
        self._rings = None

    def rings(self):
        """``(corner_vertex (f, 3), start (v+1,), faces)``: each triangle's vertex ids (by
        position) and, per vertex, the triangles around it (``faces[start[v]:start[v+1]]``)."""
        if self._rings is None:
            vid = _mesh.corner_ids(self.corners).reshape(-1)
            order = np.argsort(vid, kind="stable")
            start = np.searchsorted(vid[order], np.arange(vid.max() + 2))
            self._rings = vid.reshape(-1, 3), start, (order // 3).astype(np.int64)
        return self._rings

    def _box(self, o, d):
        """Entry and exit of each ray into the mesh's padded box (in units of `d`; NaN
        from a zero component along an axis is ignored, as `fmin`/`fmax` do). Written
        per axis: a reduction over the rows' three columns is several times slower."""
        near, far = np.full(len(o), np.nan), np.full(len(o), np.nan)  # fmax(nan, x) is x
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):
                inv = 1 / d[:, k]
                a, b = (self.lo[k] - o[:, k]) * inv, (self.hi[k] - o[:, k]) * inv
                np.fmax(near, np.fmin(a, b), out=near)
                np.fmin(far, np.fmax(a, b), out=far)
        return np.fmax(near, 0), far

    def _propose(self, o, d, lo, hi):
        """Embree's nearest grown triangle along ``o + t*d`` for ``lo <= t <= hi``:
        ``(t, face)``, face -1 where there is none."""
        start = (o + d * lo[:, None]).astype(np.float32)
        span = np.minimum(hi - lo, 3e38).astype(np.float32)
        d = np.ascontiguousarray(d, np.float32)
        parts = _parts(len(start))

        def query(part):
            r = self.scene.run(start[part], d[part], dists=span[part], output=1)
            return r["tfar"], np.where(r["geomID"] >= 0, r["primID"], -1)

        found = list(_pool().map(query, parts)) if len(parts) > 1 else [query(parts[0])]
        t, face = (np.concatenate(x) for x in zip(*found))
        return lo + t.astype(np.float64), face

    def _exact(self, o, d, faces):
        """`_mesh._crossing` of rays ``(o, d)`` (rows) and triangles `faces`: (T, det, inside)."""
        dtype = self.corners.dtype
        corners, swaps = tuple(self.rows[faces].T), _edge_orders(self.edge_bits[faces])
        origin = tuple(o[:, k].astype(dtype) for k in range(3))
        direction = tuple(d[:, k].astype(dtype) for k in range(3))
        with np.errstate(all="ignore"):
            frame = _mesh._frame(direction, np)
            return _mesh._crossing(frame, origin, corners, swaps, np)

    def _around(self, rays, faces):
        """Pairs ``(ray, triangle)``: every triangle sharing a vertex with each ray's
        proposal `faces`."""
        vid, start, ring = self.rings()
        v = vid[faces]  # (n, 3)
        count = start[v + 1] - start[v]
        total = count.sum(axis=1)
        ray = np.repeat(rays, total)
        first = np.repeat(start[v].ravel(), count.ravel())
        offset = np.arange(first.size) - np.repeat(np.cumsum(count.ravel()) - count.ravel(), count.ravel())
        return ray, ring[first + offset]

    def first(self, o, d, bounded: bool = False):
        """Each ray's first proposal: ``(t, face)``, Embree's nearest grown triangle
        beyond the ray's entry into the mesh's box (up to ``t = 1`` where `bounded`;
        face -1: none)."""
        lo, hi = self._box(o, d)
        if bounded:
            hi = np.minimum(hi, 1.0)
        t, face = np.full(len(o), np.inf), np.full(len(o), -1, np.int64)
        live = np.flatnonzero(lo <= hi)
        t[live], face[live] = self._propose(o[live], d[live], lo[live], hi[live])
        return t, face

    def nearest(self, o, d, tp, face):
        """Nearest exact crossing ahead of rays whose first proposals `tp`, `face` they
        do not cross (they passed through its margin): t in units of `d` (inf: none)
        and the triangle (0 where none)."""
        n = o.shape[0]
        best, which = np.full(n, np.inf), np.zeros(n, np.int64)
        _, hi = self._box(o, d)
        step = STEP * self.scale / np.maximum(np.linalg.norm(d, axis=1), 1e-300)
        live = np.arange(n)
        for _ in range(_MAX_ROUNDS):
            # Passed through the margin of its proposal: the triangles around it.
            ray, tri = self._around(np.arange(live.size), face)
            rows = live[ray]
            t, det, inside = self._exact(o[rows], d[rows], tri)
            with np.errstate(all="ignore"):
                dist = _mesh._distance(t, det, inside, np)
            sel = np.flatnonzero(inside & (dist > 0))
            if sel.size:  # each ray's nearest crossing among its pairs
                order = sel[np.lexsort((dist[sel], rows[sel]))]
                first = order[np.unique(rows[order], return_index=True)[1]]
                r, closer = rows[first], dist[first] < best[rows[first]]
                best[r[closer]], which[r[closer]] = dist[first][closer], tri[first][closer]
            # Met close to the proposal: no other triangle can be nearer. Else Embree
            # again, from just beyond the proposal.
            lo = tp + step[live]
            go = (best[live] > lo) & (lo <= np.minimum(hi[live], best[live]))
            live, lo = live[go], lo[go]
            if live.size == 0:
                return best, which
            tp, face = self._propose(o[live], d[live], lo, np.minimum(hi[live], best[live]))
            met = face >= 0
            live, tp, face = live[met], tp[met], face[met]
            t, det, inside = self._exact(o[live], d[live], face)
            with np.errstate(all="ignore"):
                dist = _mesh._distance(t, det, inside, np)
            ok = inside & (dist > 0) & (dist < best[live])
            best[live[ok]], which[live[ok]] = dist[ok], face[ok]
            done = inside & (dist > 0)
            live, tp, face = live[~done], tp[~done], face[~done]
            if live.size == 0:
                return best, which
        self._brute_nearest(o, d, live, best, which)
        return best, which

    def _every(self, o, d):
        """`_exact` of one ray (rows ``(1, 3)``) against every triangle."""
        f = self.corners.shape[1]
        return self._exact(np.repeat(o, f, 0), np.repeat(d, f, 0), np.arange(f))

    def _brute_nearest(self, o, d, live, best, which):
        for r in live:
            t, det, inside = self._every(o[r : r + 1], d[r : r + 1])
            with np.errstate(all="ignore"):
                dist = _mesh._distance(t, det, inside, np)
            dist = np.where(inside & (dist > 0), dist, np.inf)
            k = int(np.argmin(dist))
            if dist[k] < best[r]:
                best[r], which[r] = dist[k], k

    def blocked(self, o, delta, bounded: bool, tp, face):
        """Whether the mesh meets ``o + s*delta`` for ``0 < s < 1`` (``s > 0`` where not
        `bounded`), for segments that do not cross their first proposals `tp`, `face`:
        `_mesh.mesh_blocks`'s exact test, around the proposals and beyond them."""
        n = o.shape[0]
        out = np.zeros(n, bool)
        _, hi = self._box(o, delta)
        if bounded:
            hi = np.minimum(hi, 1.0)
        step = STEP * self.scale / np.maximum(np.linalg.norm(delta, axis=1), 1e-300)
        live = np.arange(n)
        for _ in range(_MAX_ROUNDS):
            ray, tri = self._around(np.arange(live.size), face)
            t, det, inside = self._exact(o[live[ray]], delta[live[ray]], tri)
            hit = np.zeros(live.size, bool)
            hit[np.unique(ray[inside & _mesh._ahead(t, det, bounded, np)])] = True
            out[live[hit]] = True
            lo = tp + step[live]
            go = ~hit & (lo <= hi[live])
            live, lo = live[go], lo[go]
            if live.size == 0:
                return out
            tp, face = self._propose(o[live], delta[live], lo, hi[live])
            met = face >= 0
            live, tp, face = live[met], tp[met], face[met]
            t, det, inside = self._exact(o[live], delta[live], face)
            hit = inside & _mesh._ahead(t, det, bounded, np)
            out[live[hit]] = True
            live, tp, face = live[~hit], tp[~hit], face[~hit]
            if live.size == 0:
                return out
        for r in live:
            t, det, inside = self._every(o[r : r + 1], delta[r : r + 1])
            out[r] = bool(np.any(inside & _mesh._ahead(t, det, bounded, np)))
        return out


_engines: collections.OrderedDict = collections.OrderedDict()  # fingerprint -> engine
_KEEP = 8
#: The engines kept hold at most this many triangles together (the most recently used
#: always stays): an engine of 1.3 million faces held 262 MB here (its copy of the mesh, the
#: grown copy, Embree's hierarchy, the triangles around each vertex).
KEEP_FACES = 4_000_000
_lock = threading.Lock()


#: Odd multipliers of the fingerprint's lanes (per row of bits, and per face: `_fingerprint`).
_LANES = ((0x9E3779B1, 0x85EBCA77), (0xC2B2AE3D, 0x27D4EB2F))


def _mix(x):
    """murmur3's 32-bit finaliser: each output bit depends on every input bit."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def _fingerprint(corners):
    """An exact checksum of the corners' bits, computed inside the program (handing the
    corners themselves to a callback copies them, some 20 ms at 10^6 faces): per lane,
    ``sum_i F(i) * sum_r R_r * bits[r, i]`` in wrapping 32-bit integers, with odd face
    weights ``F(i) = mix(i + seed) | 1`` and odd row weights ``R_r``, and the face count.
    Integer sums do not depend on their order, so every program computes the same
    value; a change of any single value always changes every lane (its weight is odd),
    and other changes collide with chance about 2^-32 a lane. A float sum of the
    corners could not be trusted here: its rounding (about 1e-4 of the sum, at 10^6
    faces) hid a vertex moved by 1% of the mesh's size in 2 of 20 tries, and the host
    then traced the old mesh."""
    bits = jax.lax.bitcast_convert_type(corners, jnp.uint32)  # (9, f), or (9, f, 2) for float64
    if bits.ndim == 3:
        bits = jnp.moveaxis(bits, -1, 1).reshape(-1, corners.shape[-1])
    rows, faces = bits.shape
    index = jnp.arange(faces, dtype=jnp.uint32)
    lanes = []
    for seed, step in _LANES:
        r = (jnp.arange(1, rows + 1, dtype=jnp.uint32) * jnp.uint32(step)) | jnp.uint32(1)
        f = _mix(index + jnp.uint32(seed)) | jnp.uint32(1)
        per_face = jnp.sum(bits * r[:, None], axis=0, dtype=jnp.uint32)
        lanes.append(jnp.sum(per_face * f, dtype=jnp.uint32))
    return jnp.stack([*lanes, jnp.uint32(faces)])


def _key(fp) -> tuple:
    return tuple(int(x) for x in np.asarray(fp))


def _known(fp):
    with _lock:
        return np.bool_(_key(fp) in _engines)


def _register(fp, corners):
    if _known(fp):  # under `jax.vmap` both branches of `_ready`'s cond run
        return np.int32(0)
    corners = np.asarray(corners)
    real = corners.shape[1] - int(np.count_nonzero(np.isnan(corners[0])))  # `pack` pads at the end
    # The key is exact (`_fingerprint`): the same corners are always under one key.
    engine = _Engine(np.ascontiguousarray(corners[:, :real]))
    with _lock:
        _engines[_key(fp)] = engine
        while len(_engines) > 1 and (
            len(_engines) > _KEEP or sum(e.corners.shape[1] for e in _engines.values()) > KEEP_FACES
        ):
            _engines.popitem(last=False)
    return np.int32(0)


def _get(fp) -> _Engine:
    key = _key(fp)
    with _lock:
        _engines.move_to_end(key)
        return _engines[key]


def _ready(corners):
    """The mesh's fingerprint, once its engine is on the host (built from the corners the
    first time they are seen: only then are they handed over)."""
    fp = _fingerprint(corners)
    known = jax.pure_callback(_known, jax.ShapeDtypeStruct((), jnp.bool_), fp, vmap_method="sequential")
    done = jax.lax.cond(
        known,
        lambda: jnp.int32(0),
        lambda: jax.pure_callback(
            _register, jax.ShapeDtypeStruct((), jnp.int32), fp, corners, vmap_method="sequential"
        ),
    )
    return fp + done.astype(fp.dtype)  # a data dependency: the engine exists before it is asked


def _edge_orders(bits):
    """`_mesh.edge_swaps` of triangles from their `_Engine.edge_bits` (numpy or JAX)."""
    return tuple((bits & (1 << r)) != 0 for r in range(3))


def _rays(origin, direction):
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (*origin, *direction)))
    o, d = (
        jax.lax.stop_gradient(jnp.stack([jnp.broadcast_to(x, shape).reshape(-1) for x in v], axis=1))
        for v in (origin, direction)
    )
    return shape, o, d


def _proposed(params, origin, direction, bounded: bool):
    """The rays, their fingerprinted mesh, and each ray's first proposal and its exact
    test: ``(shape, fp, o, d, tp, face, T, det, inside)``."""
    corners = jax.lax.stop_gradient(params[0])
    fp = _ready(corners)
    shape, o, d = _rays(origin, direction)
    n = o.shape[0]

    def host(fp, o, d):
        engine = _get(fp)
        t, face = engine.first(np.asarray(o, np.float64), np.asarray(d, np.float64), bounded)
        return t.astype(o.dtype), face.astype(np.int32), engine.edge_bits[np.maximum(face, 0)]

    # The proposed triangles' edge orders come from the host, which has them for every
    # triangle: `pack`'s, computed over the whole mesh in every program, go unused.
    tp, face, bits = jax.pure_callback(
        host,
        (
            jax.ShapeDtypeStruct((n,), o.dtype),
            jax.ShapeDtypeStruct((n,), jnp.int32),
            jax.ShapeDtypeStruct((n,), jnp.int8),
        ),
        fp,
        o,
        d,
        vmap_method="sequential",
    )
    k = jnp.clip(face, 0, corners.shape[-1] - 1)
    rows = tuple(jnp.take(corners[r], k) for r in range(9))
    edges = _edge_orders(bits)
    ot, dt = tuple(o.T), tuple(d.T)
    t, det, inside = _mesh._crossing(_mesh._frame(dt), ot, rows, edges)
    return shape, fp, o, d, tp, face, t, det, inside & (face >= 0)


def nearest(params, origin, direction):
    """`_mesh.ray_mesh`'s answer, found here (see the module's docstring)."""
    shape, fp, o, d, tp, face, t, det, inside = _proposed(params, origin, direction, False)
    dist = _mesh._distance(t, det, inside)
    ok = inside & (dist > 0)
    ghost = (face >= 0) & ~ok
    out = (jax.ShapeDtypeStruct(dist.shape, dist.dtype), jax.ShapeDtypeStruct(face.shape, jnp.int32))
    t2, f2 = _resolved(_Engine.nearest, out, fp, o, d, tp, face, ghost)
    t = jnp.where(ok, dist, jnp.where(ghost, t2, jnp.inf))
    which = jnp.where(ok, face, jnp.where(ghost, f2, 0))
    return t.reshape(shape), which.reshape(shape)


def blocks(params, origin, delta, bounded: bool):
    """`_mesh.mesh_blocks`'s answer, found here."""
    shape, fp, o, d, tp, face, t, det, inside = _proposed(params, origin, delta, bounded)
    hit = inside & _mesh._ahead(t, det, bounded)
    ghost = (face >= 0) & ~hit

    def resolve(engine, o, d, tp, face):
        return (engine.blocked(o, d, bounded, tp, face),)

    (more,) = _resolved(resolve, (jax.ShapeDtypeStruct(hit.shape, jnp.bool_),), fp, o, d, tp, face, ghost)
    return (hit | (ghost & more)).reshape(shape)


def _resolved(method, out, fp, o, d, tp, face, ghost):
    """``method(engine, o, d, tp, face)`` on the host for the rays where `ghost` (those
    that do not cross their first proposal); `out`: the results' shapes, filled with
    their defaults (inf, 0, False) for the other rays."""

    def host(fp, o, d, tp, face, ghost):
        rays = np.flatnonzero(np.asarray(ghost))
        results = [np.full(x.shape, np.inf if jnp.issubdtype(x.dtype, jnp.floating) else 0, x.dtype) for x in out]
        if rays.size:
            got = method(
                _get(fp),
                np.asarray(o, np.float64)[rays],
                np.asarray(d, np.float64)[rays],
                np.asarray(tp, np.float64)[rays],
                np.asarray(face)[rays],
            )
            for r, g in zip(results, got):
                r[rays] = g
        return tuple(results)

    return jax.pure_callback(host, out, fp, o, d, tp, face, ghost, vmap_method="sequential")
