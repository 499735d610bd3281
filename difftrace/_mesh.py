"""The triangle mesh: one object kind (see `AbstractObject` for what a kind answers).

A mesh is kept as a triangle soup: its triangles' corners (`corners`, ``(9, faces)``:
rows A, B, C, the layout the geometry pass reads; `Mesh.triangles` gives ``(faces, 3,
3)``) and, when smooth, a normal per corner, every leaf a float array, so `jax.grad` and
`jax.jit` take a scene with meshes as they take any other. The intersection is the
watertight test of Woop, Benthin and Wald (2013, "Watertight ray/triangle
intersection", JCGT 2(1)): a ray through an edge or a vertex shared by triangles never
slips between them. Brute force over the triangles here; large meshes are traced with
Embree's proposals, decided by the same test (`_embree`, ``docs/meshes.md``).
"""

import collections
import hashlib
import math
import os
import warnings
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _embree, _vec
from ._scene import AbstractObject, ArrayLike, Material, cast_floats, float_dtype, register
from ._validate import SceneError, _fmt, is_placed

__all__ = ["Mesh", "CHUNK"]

#: Triangles a ray is tested against in one step of the loop over a mesh's triangles
#: (unrolled inside the step: one fused loop over the rays).
CHUNK = 8

#: A mesh this large traced by brute force gets a warning (seconds a render).
_BRUTE_WARN = 20_000


# The intersection. A ray's frame turns the world so that the ray runs along z from the
# origin: the sheared coordinates of a point q are ``(Px.(q-o), Py.(q-o), Pz.(q-o))``
# with z the ray's largest component (WBW's permutation and shear, as three rows).


def _frame(direction, xp=jnp):
    """Per ray, the rows ``Px, Py, Pz`` of its frame (3-vector fields). `xp`: the array
    namespace (`jax.numpy`, or `numpy` for the host engine, `_embree`)."""
    dx, dy, dz = direction
    ax, ay, az = xp.abs(dx), xp.abs(dy), xp.abs(dz)
    kz = xp.where((ax >= ay) & (ax >= az), 0, xp.where(ay >= az, 1, 2))
    kx = xp.where(kz == 2, 0, kz + 1)
    ky = xp.where(kx == 2, 0, kx + 1)

    def pick(k):
        return xp.where(k == 0, dx, xp.where(k == 1, dy, dz))

    sz = 1 / pick(kz)
    sx, sy = pick(kx) * sz, pick(ky) * sz
    one, zero = xp.ones_like(sz), xp.zeros_like(sz)

    def unit(k):
        return tuple(xp.where(k == c, one, zero) for c in range(3))

    ez = unit(kz)
    px = _vec.sub(unit(kx), _vec.scale(ez, sx))
    py = _vec.sub(unit(ky), _vec.scale(ez, sy))
    return px, py, _vec.scale(ez, sz)


def _sheared(frame, origin, point):
    rel = _vec.sub(tuple(point), origin)
    return tuple(_vec.dot(row, rel) for row in frame)


def _edge(p, q, swap, xp=jnp):
    """The 2D edge function ``p.x*q.y - p.y*q.x`` with its endpoints in one canonical
    order (`swap`: the pair is the other way round), negated back. Two triangles that
    share an edge thus compute the same products and the same (possibly fused)
    subtraction for it and get exactly opposite values: no ray passes between them."""
    a = tuple(xp.where(swap, y, x) for x, y in zip(p[:2], q[:2]))
    b = tuple(xp.where(swap, x, y) for x, y in zip(p[:2], q[:2]))
    e = a[0] * b[1] - a[1] * b[0]
    return xp.where(swap, -e, e)


def _crossing(frame, origin, corners, swaps, xp=jnp):
    """``(T, det, inside)`` of one triangle for every ray: the ray meets its plane at
    ``T / det`` (in units of the direction), inside the triangle or on its border
    where `inside` (and ``det != 0``: a degenerate triangle has none)."""
    a, b, c = (_sheared(frame, origin, corners[3 * i : 3 * i + 3]) for i in range(3))
    u = _edge(c, b, swaps[0], xp)
    v = _edge(a, c, swaps[1], xp)
    w = _edge(b, a, swaps[2], xp)
    det = u + v + w
    t = u * a[2] + v * b[2] + w * c[2]
    inside = ((u >= 0) & (v >= 0) & (w >= 0)) | ((u <= 0) & (v <= 0) & (w <= 0))
    return t, det, inside & (det != 0)


def _lexless(p, q):
    """``p < q`` in the lexicographic order of their coordinates (a triangle constant)."""
    return (p[0] < q[0]) | ((p[0] == q[0]) & ((p[1] < q[1]) | ((p[1] == q[1]) & (p[2] < q[2]))))


def edge_swaps(corners) -> tuple:
    """Which way round `_edge` takes each edge's endpoints (edges CB, AC, BA) of triangles
    with corner rows `corners` (9 rows, A B C; arrays of JAX or numpy, or tuples of them):
    a function of each triangle's corners alone (`Mesh.pack`, and the host engine's copy)."""
    a, b, c = (tuple(corners[3 * i + k] for k in range(3)) for i in range(3))
    return ~_lexless(c, b), ~_lexless(a, c), ~_lexless(b, a)


def _loop(params, origin, direction, step, init):
    """Fold ``step(carry, T, det, inside, face)`` over every triangle of one mesh
    (`pack`'s slice), `CHUNK` triangles a step of a `jax.lax.scan`."""
    corners, swaps = params[0], params[1]
    f = corners.shape[-1]
    steps = f // CHUNK
    frame = _frame(tuple(direction))
    origin = tuple(origin)
    xs = (
        corners.reshape(9, steps, CHUNK).transpose(1, 0, 2),
        swaps.reshape(3, steps, CHUNK).transpose(1, 0, 2),
        jnp.arange(steps, dtype=jnp.int32) * CHUNK,
    )

    def body(carry, x):
        corner, swap, first = x
        for j in range(CHUNK):
            t, det, inside = _crossing(frame, origin, corner[:, j], swap[:, j])
            carry = step(carry, t, det, inside, first + j)
        return carry, None

    return jax.lax.scan(body, init, xs)[0]


def ray_mesh(params, origin: _vec.Vec3, direction: _vec.Vec3):
    """Distance along each ray to its nearest crossing of the mesh ahead of `origin`
    (``inf``: none) and the triangle crossed (int32, 0 where none is)."""
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (*origin, *direction)))
    dtype = params[0].dtype

    def step(carry, t, det, inside, face):
        best, which = carry
        dist = _distance(t, det, inside)
        closer = inside & (dist > 0) & (dist < best)
        return jnp.where(closer, dist, best), jnp.where(closer, face, which)

    init = (jnp.full(shape, jnp.inf, dtype), jnp.zeros(shape, jnp.int32))
    return _loop(params, origin, direction, step, init)


def mesh_blocks(params, origin: _vec.Vec3, delta: _vec.Vec3, bounded: bool) -> Bool[Array, "..."]:
    """Whether the mesh meets ``origin + s*delta`` for ``0 < s < 1`` (``s > 0`` where
    not `bounded`): `ray_mesh`'s test on the signs, without dividing."""
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (*origin, *delta)))

    def step(blocked, t, det, inside, face):
        return blocked | (inside & _ahead(t, det, bounded))

    return _loop(params, origin, delta, step, jnp.zeros(shape, bool))


def _distance(t, det, inside, xp=jnp):
    """``T / det`` (`_crossing`) where the ray meets the triangle (no division by zero)."""
    return t / xp.where(inside, det, 1)


def _ahead(t, det, bounded: bool, xp=jnp):
    """Whether a crossing ``T / det`` (`_crossing`) lies at ``s > 0`` (and ``s < 1`` where
    `bounded`), from the signs, without dividing."""
    a = xp.where(det > 0, t > 0, t < 0)
    return a & xp.where(det > 0, t < det, t > det) if bounded else a


# Construction (concrete numbers, numpy, float64).


def _gathered(values: np.ndarray, faces: list[np.ndarray]) -> list[tuple[np.ndarray, ...]]:
    """Per face corner k (index arrays `faces`) and per column c of `values` ``(n, c)``:
    the corners' values, each a contiguous 1-D array (the column-first layout of the
    geometry pass; gathering whole rows and transposing is several times slower)."""
    cols = [np.ascontiguousarray(values[:, c]) for c in range(values.shape[1])]
    return [tuple(col[fk] for col in cols) for fk in faces]


def _vertex_normals(vertices: np.ndarray, faces: list[np.ndarray], cross: _vec.Vec3) -> list[tuple[np.ndarray, ...]]:
    """Area-weighted unit normals at each face corner (`_gathered`'s layout), of
    vertices merged by position (zero where a vertex has no face with area): the sum of
    the faces' cross products `cross` at each vertex, added in face order, corner by
    corner."""
    merged = merged_positions(vertices)
    ids = [merged[fk] for fk in faces]
    n = int(merged.max()) + 1
    every = np.concatenate(ids)
    sums = tuple(np.bincount(every, weights=np.tile(c, 3), minlength=n) for c in cross)
    length = np.sqrt(_vec.dot(sums, sums))  # x*x + y*y + z*z in that order, as np.linalg.norm adds
    ok = length > 0
    safe = np.where(ok, length, 1.0)
    unit = [np.where(ok, c / safe, 0.0) for c in sums]
    return [tuple(u[i] for u in unit) for i in ids]


def _rows_first(per_corner: list[tuple[np.ndarray, ...]], dtype) -> Array:
    """`_gathered`'s corner values as the ``(corners * columns, faces)`` array the
    geometry pass reads (A's columns, then B's, then C's), in `dtype`."""
    rows = [c for corner in per_corner for c in corner]
    out = np.empty((len(rows), len(rows[0])), dtype)
    for r, x in enumerate(rows):
        out[r] = x
    return jnp.asarray(out)


def _array(x, name: str, cols: int, what: str) -> np.ndarray:
    if isinstance(x, jax.core.Tracer):
        raise SceneError(f"{name} is traced: build a Mesh outside jax.jit (from concrete numbers)")
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        raise SceneError(f"{name} must be {what}, got {type(x).__name__}") from None
    if a.ndim != 2 or a.shape[1] != cols or a.shape[0] == 0:
        extra = ""
        if name == "faces" and a.ndim == 2 and a.shape[1] > 3:
            extra = " (triangles only: triangulate the mesh, or load its file with Mesh.from_file)"
        shape = "empty" if a.size == 0 else f"shape {a.shape}"
        raise SceneError(f"{name} must be {what}, got {shape}{extra}")
    return a


def _faces(faces, n_vertices: int) -> np.ndarray:
    f = _array(faces, "faces", 3, "an (n, 3) array of vertex indices (one row a triangle)")
    if f.dtype == bool or not (np.issubdtype(f.dtype, np.integer) or np.issubdtype(f.dtype, np.floating)):
        raise SceneError(f"faces must hold vertex indices (integers), got dtype {f.dtype}")
    if np.issubdtype(f.dtype, np.floating):
        bad = np.flatnonzero(~np.all(np.isfinite(f) & (f == np.round(f)), axis=1))
        if bad.size:
            raise SceneError(f"faces[{bad[0]}] must be integers, got {_fmt(f[bad[0]])}")
    f = f.astype(np.int64)
    bad = np.flatnonzero(np.any((f < 0) | (f >= n_vertices), axis=1))
    if bad.size:
        i = bad[0]
        raise SceneError(
            f"faces[{i}] = {f[i].tolist()} names a vertex outside 0..{n_vertices - 1} "
            f"(the mesh has {n_vertices} vertices)"
        )
    return f


def _rows(x, name: str) -> np.ndarray:
    a = _array(x, name, 3, "an (n, 3) array (one row a vertex)")
    try:
        a = a.astype(np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{name} must hold numbers, got dtype {a.dtype}") from None
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    if bad.size:
        raise SceneError(f"{name}[{bad[0]}] must be finite, got {_fmt(a[bad[0]])}")
    return a


def _soup_to_indexed(triangles: np.ndarray, normals: np.ndarray | None, uv: np.ndarray | None = None):
    """Shared vertices of a triangle soup (merged where position, and normal and texture
    coordinates where given, are the same): ``(vertices, faces, normals, uv)``."""
    parts = [triangles.reshape(-1, 3)]
    parts += [] if normals is None else [normals.reshape(-1, 3)]
    parts += [] if uv is None else [uv.reshape(-1, 2)]
    unique, inverse = np.unique(np.concatenate(parts, axis=1), axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    vn = None if normals is None else unique[:, 3:6]
    vt = None if uv is None else unique[:, -2:]
    return unique[:, :3], faces, vn, vt


# The convexity decision (for the effects), once per triangles array.
_convex_cache: dict[int, tuple[object, bool, np.ndarray, np.ndarray]] = {}


def merged_positions(points: np.ndarray) -> np.ndarray:
    """An id per row of `points` ``(n, 3)``, equal for bit-identical rows (a lexical sort
    of the rows' bit patterns; ``np.unique(axis=0)`` is several times slower at 10^6
    rows). 32-bit rows sort on two keys (x and y packed into one), others on three."""
    rows = np.ascontiguousarray(points + 0.0)  # -0.0 becomes 0.0: one position
    bits = rows.view(np.dtype(f"u{rows.dtype.itemsize}")).reshape(len(rows), -1)
    if rows.dtype.itemsize == 4:
        keys = [(bits[:, 0].astype(np.uint64) << np.uint64(32)) | bits[:, 1], bits[:, 2]]
    else:
        keys = [bits[:, 0], bits[:, 1], bits[:, 2]]
    order = np.lexsort(keys[::-1])
    new = np.zeros(len(rows), bool)
    new[0] = True
    for k in keys:
        s = k[order]
        new[1:] |= s[1:] != s[:-1]
    ids = np.empty(len(rows), np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


_MERGED: collections.OrderedDict = collections.OrderedDict()  # digest of corners -> ids
_MERGED_KEEP = 4


def corner_ids(corners: np.ndarray) -> np.ndarray:
    """`merged_positions` of a mesh's corners ``(9, f)`` (A, B, C) as one id per face
    corner ``(f, 3)``, remembered for the last few meshes by a digest of their bytes:
    the effects decision and the host engine ask it of the same mesh, and at 10^6 faces
    the sort costs seconds where the digest costs tens of milliseconds."""
    c = np.ascontiguousarray(corners)
    key = (c.shape, c.dtype.str, hashlib.blake2b(c.data, digest_size=32).digest())
    ids = _MERGED.get(key)
    if ids is None:
        ids = merged_positions(c.T.reshape(-1, 3)).reshape(-1, 3)
        _MERGED[key] = ids
        while len(_MERGED) > _MERGED_KEEP:
            _MERGED.popitem(last=False)
    else:
        _MERGED.move_to_end(key)
    return ids


def _closed_convex(triangles: np.ndarray, faces: np.ndarray):
    """Whether the soup ``(f, 3, 3)`` is one closed, consistently wound, convex surface;
    with its outward unit face normals and a point of each face (for the eye-inside
    test). `faces`: its corners' merged ids ``(f, 3)`` (`corner_ids`)."""
    nf = len(faces)
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    vertices = np.zeros((int(faces.max()) + 1, 3))
    vertices[faces.reshape(-1)] = triangles.reshape(-1, 3)
    cross = np.cross(b - a, c - a)
    normal = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    no = (False, normal, a)
    # Closed and consistently wound: each directed edge once, and its reverse once.
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(nf), 3)
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    n_v = len(vertices)
    code = directed[:, 0] * n_v + directed[:, 1]
    order = np.argsort(code)
    if np.any(np.diff(code[order]) == 0):
        return no
    reverse = directed[:, 1] * n_v + directed[:, 0]
    pos = np.searchsorted(code[order], reverse)
    pos = np.minimum(pos, len(code) - 1)
    if not np.all(code[order][pos] == reverse):
        return no
    neighbour = owner[order][pos].reshape(3, nf)  # the face across each directed edge
    # One piece: a breadth-first search over the faces' neighbours from face 0.
    seen = np.zeros(nf, bool)
    seen[0] = True
    front, stamp = np.zeros(1, np.int64), np.zeros(nf, np.int64)
    while front.size:
        nxt = neighbour[:, front].reshape(-1)
        nxt = nxt[~seen[nxt]]
        stamp[nxt] = np.arange(nxt.size)
        nxt = nxt[stamp[nxt] == np.arange(nxt.size)]  # each face once
        seen[nxt] = True
        front = nxt
    if not np.all(seen):
        return no
    # Convex at every edge: the neighbour's far corner on or behind this face's plane,
    # on one side for all (outward or inward winding).
    scale = max(float(np.max(np.abs(vertices))), 1e-300)
    side = np.einsum("ij,ij->i", vertices[opposite[order][pos]] - a[owner], normal[owner])
    tol = 1e-9 * scale
    if np.all(side <= tol):
        return True, normal, a
    if np.all(side >= -tol):
        return True, -normal, a
    return no


def _convexity(corners) -> tuple[bool, np.ndarray, np.ndarray]:
    """`_closed_convex` of a mesh's `corners` ``(9, f)``, remembered per array."""
    key = id(corners)
    hit = _convex_cache.get(key)
    if hit is not None and hit[0] is corners:
        return hit[1:]
    host = np.asarray(corners)
    out = _closed_convex(host.astype(np.float64).T.reshape(-1, 3, 3), corner_ids(host))
    if len(_convex_cache) >= 8:  # each holds its corners and two (f, 3) float64 arrays
        _convex_cache.clear()
    _convex_cache[key] = (corners, *out)
    return out


@register
class Mesh(AbstractObject):
    """A triangle mesh: `vertices` ``(n, 3)``, `faces` ``(m, 3)`` vertex indices.

    Two-sided, like a plane: the shading normal is turned towards the eye. `smooth`
    interpolates normals across each triangle from per-vertex `normals` (default:
    area-weighted normals of the faces around each vertex position); ``smooth=False``
    shades each triangle with its own normal. Faces of zero area are left out. The
    numbers must be concrete (build a mesh outside `jax.jit`); the mesh then goes
    through `jax.jit`, `jax.grad` and `jax.vmap` as any object does (its triangles
    are held: no derivative w.r.t. vertex positions).
    """

    corners: Float[Array, "9 f"]
    corner_normals: Float[Array, "9 f"] | None
    material: Material
    smooth: bool = eqx.field(static=True)
    corner_uv: Float[Array, "6 f"] | None = None
    kind: ClassVar[str] = "mesh"
    json_fields: ClassVar[dict[str, str]] = {}
    json_keys: ClassVar[tuple[str, ...]] = ("file", "vertices", "faces", "normals", "uv", "smooth")
    #: A mesh's texture coordinates are its own (`uv`), repeating beyond [0, 1].
    texture_wrap: ClassVar[tuple[bool, bool]] = (True, True)
    trace_order: ClassVar[int] = 2
    primitives: ClassVar[bool] = True
    culls_idle_rays: ClassVar[bool] = True  # the host engine skips them before tracing
    calls_the_host: ClassVar[bool] = True  # from `MIN_FACES` triangles, where embreex is installed
    self_shadow_why: ClassVar[str] = (
        "may shadow itself (only a flat, closed, convex mesh seen from outside cannot)"
    )

    def __init__(
        self,
        vertices: ArrayLike | Sequence,
        faces: ArrayLike | Sequence,
        material: Material | None = None,
        smooth: bool = True,
        normals: ArrayLike | Sequence | None = None,
        uv: ArrayLike | Sequence | None = None,
    ):
        if not isinstance(smooth, (bool, np.bool_)):
            raise SceneError(f"smooth must be True or False, got {smooth!r}")
        v = _rows(vertices, "vertices")
        f = _faces(faces, len(v))
        fk = [np.ascontiguousarray(f[:, k]) for k in range(3)]
        corner = _gathered(v, fk)
        cross = _vec.cross(_vec.sub(corner[1], corner[0]), _vec.sub(corner[2], corner[0]))  # np.cross's bits
        keep = _vec.dot(cross, cross) > 0
        if not np.any(keep):
            raise SceneError(f"faces: every one of the {len(f)} faces has zero area")
        if not np.all(keep):
            fk = [x[keep] for x in fk]
            corner = [tuple(x[keep] for x in c) for c in corner]
            cross = tuple(x[keep] for x in cross)
        dtype = np.dtype(float_dtype(vertices))
        self.corners = _rows_first(corner, dtype)
        faces_kept = len(fk[0])
        if faces_kept >= _BRUTE_WARN and not _embree.wanted(faces_kept):
            warnings.warn(
                f"a mesh of {faces_kept} triangles is traced by brute force in JAX (embreex is "
                f"{'turned off by DIFFTRACE_MESH_ENGINE' if _embree.installed() else 'not installed'}): "
                "its trace time grows with its triangles (docs/meshes.md, 'What a trace costs')",
                stacklevel=2,
            )
        self.material = Material() if material is None else material
        self.smooth = bool(smooth)
        if uv is None:
            self.corner_uv = None
        else:
            t = _array(uv, "uv", 2, "[u, v] pairs")
            if len(t) != len(v):
                raise SceneError(f"uv must have one row a vertex ({len(v)}), got {len(t)}")
            if not np.all(np.isfinite(t)):
                raise SceneError(f"uv[{int(np.argwhere(~np.isfinite(t))[0][0])}] must be finite")
            self.corner_uv = _rows_first(_gathered(t, fk), dtype)
        if not self.smooth:
            if normals is not None:
                raise SceneError("normals: given, but smooth is False (flat shading uses face normals)")
            self.corner_normals = None
            return
        if normals is None:
            per_corner = _vertex_normals(v, fk, cross)
        else:
            n = _rows(normals, "normals")
            if len(n) != len(v):
                raise SceneError(f"normals must have one row a vertex ({len(v)}), got {len(n)}")
            per_corner = _gathered(n, fk)
        self.corner_normals = _rows_first(per_corner, dtype)

    @property
    def triangles(self) -> Float[Array, "f 3 3"]:
        """The triangles' corners ``(faces, 3, 3)`` (stored as `corners`, ``(9, faces)``:
        rows A, B, C, the layout the geometry pass reads)."""
        return self.corners.T.reshape(-1, 3, 3)

    @property
    def normals(self) -> Float[Array, "f 3 3"] | None:
        """The corner normals ``(faces, 3, 3)`` of a smooth mesh (stored as
        `corner_normals`, ``(9, faces)``), None where flat."""
        return None if self.corner_normals is None else self.corner_normals.T.reshape(-1, 3, 3)

    @property
    def uv(self) -> Float[Array, "f 3 2"] | None:
        """The corners' texture coordinates ``(faces, 3, 2)`` (stored as `corner_uv`,
        ``(6, faces)``), None where the mesh has none."""
        return None if self.corner_uv is None else self.corner_uv.T.reshape(-1, 3, 2)

    @classmethod
    def from_file(cls, path, material: Material | None = None, smooth: bool = True) -> "Mesh":
        """The mesh in the file `path` (OBJ, PLY, STL, glTF/GLB, and the other formats
        trimesh reads; several meshes in one file are joined, polygons triangulated).
        Smooth: the file's own vertex normals where it stores one mesh (OBJ, PLY) or
        every mesh (glTF/GLB) with a normal per vertex, else normals computed from the
        geometry (`Mesh`). Texture coordinates: the file's, where trimesh reads one per
        vertex (OBJ ``vt``, glTF ``TEXCOORD_0``, PLY ``s t``), with ``v`` turned so that
        the texture's row 0 is the top of its image (``v = 1 - v_file``: files put
        ``v = 0`` at the bottom). Raises `SceneError` naming the file."""
        path = os.fspath(path)
        try:
            import trimesh
        except ImportError:  # pragma: no cover - a dependency
            raise SceneError(
                f"mesh file {path!r}: reading mesh files needs trimesh (pip install trimesh)"
            ) from None
        if not os.path.isfile(path):
            raise SceneError(f"mesh file {path!r} could not be read: no such file")
        stored = _stored_normals(path) if smooth else None
        mesh = None
        if stored is None:
            try:
                mesh = trimesh.load(path, force="mesh", process=False)
            except Exception as e:  # trimesh raises many kinds for files it cannot parse
                why = " ".join(str(e).split())  # one line
                raise SceneError(f"mesh file {path!r} is not a mesh file trimesh can read: {why}") from None
            faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))))
            if faces.size == 0:
                raise SceneError(f"mesh file {path!r} holds no triangles")
            stored = np.asarray(mesh.vertices, np.float64), faces, None
        uv = _file_uv(path, stored[0], stored[1], mesh)
        try:
            return cls(stored[0], stored[1], material, smooth=smooth, normals=stored[2], uv=uv)
        except SceneError as e:
            raise SceneError(f"mesh file {path!r}: {e}") from None

    @classmethod
    def from_json(cls, fields, extra, path, material, *, base, dtype):
        smooth = extra.get("smooth", True)
        if not isinstance(smooth, bool):
            raise SceneError(f"{path}.smooth must be true or false, got {smooth!r}")
        if "file" in extra:
            given = sorted(set(extra) & {"vertices", "faces", "normals", "uv"})
            if given:
                raise SceneError(
                    f"{path}: give file or vertices and faces, not both (got file and {given[0]})"
                )
            name = extra["file"]
            if not isinstance(name, str) or not name:
                raise SceneError(f"{path}.file must be a file name, got {name!r}")
            try:
                mesh = cls.from_file(os.path.join(base, name), material, smooth=smooth)
            except SceneError as e:
                raise SceneError(f"{path}.file: {e}") from None
            return cast_floats(mesh, dtype)
        for key in ("vertices", "faces"):
            if key not in extra:
                raise SceneError(f"{path}.{key}: missing key (or give file)")
        try:
            mesh = cls(
                np.asarray(_nested(extra["vertices"], f"{path}.vertices"), np.float64),
                _nested(extra["faces"], f"{path}.faces"),
                material,
                smooth=smooth,
                normals=None if "normals" not in extra else _nested(extra["normals"], f"{path}.normals"),
                uv=None if "uv" not in extra else _nested(extra["uv"], f"{path}.uv"),
            )
            return cast_floats(mesh, dtype)
        except SceneError as e:
            raise SceneError(f"{path}.{e}") from None

    def extra_json(self) -> dict:
        tri = np.asarray(self.triangles, np.float64)
        normals = None if self.normals is None else np.asarray(self.normals, np.float64)
        uv = None if self.uv is None else np.asarray(self.uv, np.float64)
        vertices, faces, vn, vt = _soup_to_indexed(tri, normals, uv)
        out = {"vertices": vertices.tolist(), "faces": faces.tolist(), "smooth": self.smooth}
        if vn is not None:
            out["normals"] = vn.tolist()
        if vt is not None:
            out["uv"] = vt.tolist()
        return out

    @property
    def facetted(self) -> bool:
        """A flat mesh's normal jumps at the edges between its triangles."""
        return not self.smooth

    def check(self, path: str) -> None:
        if self.material.textures and self.corner_uv is None:
            raise SceneError(
                f"{path}.material.{self.material.textures[0]} is a Texture, but the mesh has no texture "
                "coordinates (uv: one [u, v] a vertex, or a mesh file that stores them)"
            )
        for name in ("corners", "corner_normals"):
            x = getattr(self, name)
            if x is None:
                continue
            a = np.asarray(x)
            bad = np.flatnonzero(~np.all(np.isfinite(a), axis=0))
            if bad.size:
                shown = "triangles" if name == "corners" else "normals"
                raise SceneError(
                    f"{path}.{shown}[{bad[0]}] must be finite, got {_fmt(a[:, bad[0]].reshape(3, 3).astype(np.float64))}"
                )

    def may_shadow_itself(self, eye) -> bool:
        """Only a flat-shaded, closed, convex mesh seen from outside cannot (a lit
        point's segment to the light leaves it); a smooth one can, where its shading
        normal faces a light that its triangle faces away from."""
        if self.smooth or not is_placed(self, eye):
            return True
        convex, outward, point = _convexity(self.corners)
        if not convex:
            return True
        e = np.asarray(eye, np.float64)
        return not bool(np.any(np.einsum("ij,ij->i", e - point, outward) > 0))

    def hides_what_it_could_shadow(self, light, eye) -> bool:
        return False

    def cannot_occlude(self, receiver: AbstractObject, light) -> bool:
        return False

    def bounding_sphere(self):
        v = np.asarray(self.corners, np.float64).reshape(3, 3, -1).transpose(0, 2, 1).reshape(-1, 3)
        centre = (v.min(axis=0) + v.max(axis=0)) / 2
        return centre, float(np.sqrt(np.max(np.sum((v - centre) ** 2, axis=1))))

    @staticmethod
    def pack(objects) -> tuple:
        """Per mesh, padded to one length (a multiple of `CHUNK`) with triangles whose
        corners are NaN (never inside: every comparison with NaN is false; a triangle
        of zeros is not safe, as its edge functions can come out as rounding errors of
        one sign where products are fused): the corners ``(9, f)`` (A, B, C), which way round each edge's
        endpoints are taken ``(3, f)`` (edges CB, AC, BA; see `_edge`), the corner
        normals ``(9, f)`` (zero where flat), whether the mesh is smooth ``()`` and the
        corners' texture coordinates ``(6, f)``; the object axis last. (No face normals:
        a hit triangle's is computed from its corners where it is hit, not for every
        triangle in each program.)"""
        f = max(o.corners.shape[1] for o in objects)
        f = CHUNK * math.ceil(f / CHUNK)
        corners, swaps, normals, smooth, uvs = [], [], [], [], []
        for o in objects:
            tri = o.corners
            if tri.shape[1] < f:
                tri = jnp.pad(tri, ((0, 0), (0, f - tri.shape[1])), constant_values=jnp.nan)
            corners.append(tri)
            swaps.append(jnp.stack(edge_swaps(tri)))
            if o.corner_normals is None:
                normals.append(jnp.zeros((9, f), tri.dtype))
            else:
                n = o.corner_normals
                normals.append(n if n.shape[1] == f else jnp.pad(n, ((0, 0), (0, f - n.shape[1]))))
            smooth.append(jnp.asarray(o.smooth))
            uv = jnp.zeros((6, f), tri.dtype) if o.corner_uv is None else o.corner_uv
            uvs.append(uv if uv.shape[1] == f else jnp.pad(uv, ((0, 0), (0, f - uv.shape[1]))))
        parts = (corners, swaps, normals, smooth, uvs)
        if len(objects) == 1:  # no copy into a stacked array
            return tuple(x[0][..., None] for x in parts)
        return tuple(jnp.stack(x, axis=-1) for x in parts)

    @classmethod
    def distance(cls, params, origin, direction):
        return cls.hit(params, origin, direction)[0]

    @classmethod
    def hit(cls, params, origin, direction):
        """Brute force in JAX, or, for a large mesh where Embree is installed, the same
        answer found on the host (`_embree`)."""
        if _embree.wanted(params[0].shape[-1]):
            return _embree.nearest(params, origin, direction)
        return ray_mesh(params, origin, direction)

    @staticmethod
    def blocks(params, origin, delta, bounded: bool):
        if _embree.wanted(params[0].shape[-1]):
            return _embree.blocks(params, origin, delta, bounded)
        return mesh_blocks(params, origin, delta, bounded)

    @classmethod
    def surface_normal(cls, params, which, primitive, position, direction, eye):
        """The hit triangle's normal (smooth: its corner normals interpolated at the hit
        point's barycentric coordinates), turned towards the eye by the side of the
        triangle the ray arrives at."""
        corners, _, normals, smooth, _ = params
        rows, (b0, b1, b2), (a, b, c) = _at_hit(params, which, primitive, position)
        m = corners.shape[-1]
        geometric, _ = _vec.normalise(_vec.cross(_vec.sub(b, a), _vec.sub(c, a)))
        towards = jnp.where(_vec.dot(geometric, direction) > 0, -1, 1).astype(position[0].dtype)
        flat = _vec.scale(geometric, towards)
        n = rows(normals)
        interp = _vec.add(_vec.add(_vec.scale(n[0:3], b0), _vec.scale(n[3:6], b1)), _vec.scale(n[6:9], b2))
        interp = _vec.scale(interp, jnp.where(_vec.dot(interp, geometric) < 0, -1, 1).astype(b0.dtype))
        unit, length = _vec.normalise(interp)
        use = (jnp.take(smooth, jnp.clip(which, 0, m - 1)) & (length > 0),) * 3
        return tuple(jnp.where(u, x * towards, g) for u, x, g in zip(use, unit, flat))


    @classmethod
    def texcoords(cls, params, which, primitive, position):
        """The hit triangle's corner texture coordinates, interpolated at the hit point's
        barycentric coordinates."""
        rows, (b0, b1, b2), _ = _at_hit(params, which, primitive, position)
        t = rows(params[4])
        return b0 * t[0] + b1 * t[2] + b2 * t[4], b0 * t[1] + b1 * t[3] + b2 * t[5]


def _at_hit(params, which, primitive, position):
    """``(rows, barycentrics, corners)``: a function that reads a packed ``(r, f,
    objects)`` array at each sample's hit triangle (a tuple of r per-sample arrays), the
    hit point's barycentric coordinates in it, and its corners A, B, C (3-vectors)."""
    corners = params[0]
    f, m = corners.shape[-2], corners.shape[-1]
    index = jnp.clip(primitive, 0, f - 1) * m + jnp.clip(which, 0, m - 1)

    def rows(x):
        flat = x.reshape(x.shape[0], -1)
        return tuple(jnp.take(flat[r], index) for r in range(x.shape[0]))

    corner = rows(corners)
    a, b, c = corner[0:3], corner[3:6], corner[6:9]
    e1, e2, w = _vec.sub(b, a), _vec.sub(c, a), _vec.sub(position, a)
    d00, d01, d11 = _vec.dot(e1, e1), _vec.dot(e1, e2), _vec.dot(e2, e2)
    d20, d21 = _vec.dot(w, e1), _vec.dot(w, e2)
    denom = d00 * d11 - d01 * d01
    inv = 1 / jnp.where(denom > 0, denom, 1)
    b1 = (d11 * d20 - d01 * d21) * inv
    b2 = (d00 * d21 - d01 * d20) * inv
    return rows, (1 - b1 - b2, b1, b2), (a, b, c)


def _file_uv(path: str, vertices: np.ndarray, faces: np.ndarray, mesh=None) -> np.ndarray | None:
    """The texture coordinates a mesh file stores, one a vertex of `vertices` and
    `faces` as read (``v`` turned: ``1 - v``), where trimesh reads the same vertices and
    faces with them; None otherwise. `mesh`: the file as trimesh loaded it, if it was
    (else it is loaded here)."""
    try:
        import trimesh

        if mesh is None:
            mesh = trimesh.load(path, force="mesh", process=False)
        uv = getattr(getattr(mesh, "visual", None), "uv", None)
        if uv is None:
            return None
        uv = np.asarray(uv, np.float64)
        same = (
            uv.shape == (len(vertices), 2)
            and np.array_equal(np.asarray(mesh.faces), np.asarray(faces))
            and np.allclose(np.asarray(mesh.vertices, np.float64), vertices)
        )
        return np.stack([uv[:, 0], 1 - uv[:, 1]], axis=1) if same else None
    except Exception:  # no coordinates where trimesh reads none
        return None


def _stored_normals(path: str):
    """``(vertices, faces, normals)`` as trimesh's own loader reads them from an OBJ or
    PLY file that stores one triangle mesh with a normal per vertex, or from a glTF/GLB
    file whose every mesh stores them (`_gltf_normals`); None otherwise
    (`trimesh.load(force="mesh")` itself drops stored normals)."""
    kind = os.path.splitext(path)[1].lower().lstrip(".")
    if kind in ("gltf", "glb"):
        return _gltf_normals(path)
    if kind not in ("obj", "ply"):
        return None
    try:
        from trimesh.exchange.load import mesh_loaders

        with open(path, "rb") as f:
            loaded = mesh_loaders[kind](f, file_type=kind)
        parts = list(loaded["geometry"].values()) if "geometry" in loaded else [loaded]
        if len(parts) != 1:
            return None
        v, faces, n = (parts[0].get(k) for k in ("vertices", "faces", "vertex_normals"))
        if v is None or faces is None or n is None:
            return None
        v, faces, n = np.asarray(v), np.asarray(faces), np.asarray(n)
        if faces.ndim != 2 or faces.shape[1] != 3 or n.shape != v.shape:
            return None
        return v, faces, n
    except Exception:  # an unreadable file is reported by the general path
        return None


def _gltf_normals(path: str):
    """``(vertices, faces, normals)`` of a glTF/GLB file whose every mesh stores a normal
    per vertex: each instance in the file's node graph placed by its world transform
    (points by the matrix, normals by its inverse transpose, renormalised; a mirroring
    transform also reverses the faces' winding), all joined. None otherwise."""
    try:
        import trimesh

        scene = trimesh.load(path, process=False)
        if not isinstance(scene, trimesh.Scene):
            scene = trimesh.Scene(scene)
        vs, fs, ns, count = [], [], [], 0
        for node in scene.graph.nodes_geometry:
            matrix, name = scene.graph[node]
            g = scene.geometry[name]
            if not isinstance(g, trimesh.Trimesh) or "vertex_normals" not in g._cache:
                return None  # a mesh without stored normals (trimesh would compute them)
            v, f, n = np.asarray(g.vertices, np.float64), np.asarray(g.faces), np.asarray(g.vertex_normals)
            m = np.asarray(matrix, np.float64)
            n = n @ np.linalg.inv(m[:3, :3])  # rows: (M^-T n)^T
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            vs.append(v @ m[:3, :3].T + m[:3, 3])
            fs.append((f[:, ::-1] if np.linalg.det(m[:3, :3]) < 0 else f) + count)
            ns.append(n)
            count += len(v)
        if not vs:
            return None
        v, f, n = np.concatenate(vs), np.concatenate(fs), np.concatenate(ns)
        return (v, f, n) if f.ndim == 2 and f.shape[1] == 3 and n.shape == v.shape else None
    except Exception:  # an unreadable file is reported by the general path
        return None


def _nested(x, path: str):
    """A JSON list of rows, checked to be a list (the row checks follow in `Mesh`)."""
    if not isinstance(x, list):
        raise SceneError(f"{path} must be a list of rows, got {type(x).__name__}")
    return x
