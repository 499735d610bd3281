"""Candidate ray engines for triangle meshes: rays per second at 10^3 to 10^6 triangles.

    python benchmarks/mesh_engines.py [--size 256] [--max-faces 1400000]

The work of one 1-sample render of a mesh: a primary ray per pixel (nearest hit, face
index) and, for every pixel that hits, a shadow ray to each of two point lights. The
mesh is an icosphere of radius 1 filling about half of the image. Engines:

- `difftrace brute force`: the `difftrace.Mesh` kind's intersection in JAX, brute force
  over the triangles, jitted (up to `--brute-max` faces): small meshes take it.
- `JAX BVH`: a bounding volume hierarchy traversed in JAX (`jax_bvh_engine`), the
  in-graph alternative measured and not taken (up to `--bvh-max` faces).
- `difftrace host (Embree + watertight)`: what `difftrace.Mesh` does with larger
  meshes where embreex is installed (`difftrace._embree`): Embree proposes, the
  watertight test decides; shadow rays as segment tests, as in a render.
- `Embree alone`: Intel Embree through `embreex` (if installed), one ray at a time from
  its Cython loop, float32; shadow rays as nearest-hit queries.
- `Warp alone`: NVIDIA Warp (`warp-lang`, if installed), `mesh_query_ray` in a CPU kernel.

Each row gives the one-time BVH build (or compile) and the median steady-state time of
the whole ray set; rays/s counts primary and shadow rays together. `through edges`: of
rays aimed exactly at the mesh's vertices and at points of its shared edges, each from
outside through the surface there (as in tests/test_mesh.py), how many do not stop at
their target (a crack between triangles; 0 for a watertight test).
"""

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _timing import timeit  # noqa: E402


def icosphere(faces_wanted: int):
    import trimesh

    level = 0
    while 20 * 4**level < faces_wanted:
        level += 1
    m = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def rays(size: int):
    """Primary rays of a camera at (0, 0, -3.5), 40 degree field of view."""
    eye = np.array([0.0, 0.0, -3.5])
    f = np.tan(np.radians(20.0))
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    x = (2 * (j + 0.5) / size - 1) * f
    y = (1 - 2 * (i + 0.5) / size) * f
    d = np.stack([x.ravel(), y.ravel(), np.ones(size * size)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).copy(), d


LIGHTS = np.array([[3.0, 4.0, -4.0], [-4.0, 2.0, -2.0]])


def shadow_rays(o, d, t, normal_lift=1e-4):
    hit = np.isfinite(t)
    p = o[hit] + d[hit] * t[hit, None]
    outs = []
    for light in LIGHTS:
        delta = light - p
        length = np.linalg.norm(delta, axis=1)
        dd = delta / length[:, None]
        outs.append((p + dd * normal_lift, dd, length))
    return outs


def edge_rays(v, faces, seed=1, repeat=4):
    """Rays at every vertex and at a random point of every edge, from outside."""
    rng = np.random.default_rng(seed)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    s = rng.uniform(0, 1, (len(edges), 1))
    targets = np.concatenate([v, v[edges[:, 0]] + s * (v[edges[:, 1]] - v[edges[:, 0]])]).astype(np.float32)
    targets = targets.astype(np.float64)
    radial = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    os_, ds, dists = [], [], []
    for _ in range(repeat):
        out = radial + 0.4 * rng.normal(size=targets.shape)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        keep = np.sum(out * radial, 1) > 0.3
        o = (targets + 4 * out)[keep].astype(np.float32).astype(np.float64)
        d = targets[keep] - o
        dist = np.linalg.norm(d, axis=1)
        os_.append(o)
        ds.append(d / dist[:, None])
        dists.append(dist)
    return np.concatenate(os_), np.concatenate(ds), np.concatenate(dists)


def embree_engine(v, faces):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    t0 = time.perf_counter()
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, v[faces].astype(np.float32))
    o0 = np.zeros((1, 3), np.float32)
    scene.run(o0, np.array([[0, 0, 1]], np.float32), output=1)  # the BVH is built on first use
    build = time.perf_counter() - t0

    def cast(o, d):
        r = scene.run(o.astype(np.float32), d.astype(np.float32), output=1)
        t = np.where(r["geomID"] >= 0, r["tfar"], np.inf)
        return t, r["primID"]

    return build, cast, None


def warp_engine(v, faces):
    import warp as wp

    wp.config.quiet = True
    wp.init()

    @wp.kernel
    def cast_kernel(
        mesh: wp.uint64,
        o: wp.array(dtype=wp.vec3),
        d: wp.array(dtype=wp.vec3),
        t: wp.array(dtype=float),
        f: wp.array(dtype=int),
    ):
        i = wp.tid()
        q = wp.mesh_query_ray(mesh, o[i], d[i], 1.0e6)
        if q.result:
            t[i] = q.t
            f[i] = q.face
        else:
            t[i] = 1.0e30
            f[i] = -1

    t0 = time.perf_counter()
    mesh = wp.Mesh(
        points=wp.array(v.astype(np.float32), dtype=wp.vec3, device="cpu"),
        indices=wp.array(faces.astype(np.int32).ravel(), dtype=wp.int32, device="cpu"),
    )
    build = time.perf_counter() - t0

    def cast(o, d):
        n = o.shape[0]
        oa = wp.array(o.astype(np.float32), dtype=wp.vec3, device="cpu")
        da = wp.array(d.astype(np.float32), dtype=wp.vec3, device="cpu")
        ta = wp.zeros(n, dtype=float, device="cpu")
        fa = wp.zeros(n, dtype=int, device="cpu")
        wp.launch(cast_kernel, dim=n, inputs=[mesh.id, oa, da, ta, fa], device="cpu")
        t = ta.numpy()
        return np.where(t < 1e29, t, np.inf), fa.numpy()

    t1 = time.perf_counter()
    cast(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # compiles the kernel once
    return build + (time.perf_counter() - t1), cast, None


def difftrace_engine(v, faces, host=False):
    """difftrace's own intersection: the JAX brute force, or (`host`) the large-mesh
    path that `dt.Mesh` takes where embreex is installed (Embree proposes, the
    watertight test decides: `difftrace._embree`). Shadow rays are segment tests, as
    in a render."""
    import jax
    import jax.numpy as jnp

    import difftrace as dt
    from difftrace import _embree, _mesh

    mesh = dt.Mesh(jnp.asarray(v, jnp.float32), jnp.asarray(faces), smooth=False)
    params = tuple(p[..., 0] for p in dt.Mesh.pack([mesh]))
    hit, blocks = (_embree.nearest, _embree.blocks) if host else (_mesh.ray_mesh, _mesh.mesh_blocks)
    nearest = jax.jit(lambda o, d: hit(params, tuple(o.T), tuple(d.T)))
    blocked = jax.jit(lambda o, d: blocks(params, tuple(o.T), tuple(d.T), True))

    def cast(o, d):
        t, f = nearest(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32))
        return np.asarray(t), np.asarray(f)

    def block(o, delta):
        return np.asarray(blocked(jnp.asarray(o, jnp.float32), jnp.asarray(delta, jnp.float32)))

    t0 = time.perf_counter()
    o, d = rays(8)
    cast(o, d)
    block(o, d)
    return time.perf_counter() - t0, cast, block


def jax_bvh_engine(v, faces, width=8, chunk=4096):
    """A bounding volume hierarchy traversed in JAX, the in-graph alternative: triangles
    in Morton order, blocks of `width` under an implicit `width`-ary tree of boxes; per
    ray a stack of nodes in a `lax.while_loop` (vectorised over `chunk` rays), nearest
    children first, the watertight test at the leaves."""
    import math

    import jax
    import jax.numpy as jnp

    from difftrace import _mesh

    t0 = time.perf_counter()
    tri = v[faces]
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    q = np.clip(((tri.mean(1) - lo) / (hi - lo) * 1023).astype(np.uint64), 0, 1023)

    def spread(x):
        for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        return x

    order = np.argsort((spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2]))
    tri = tri[order]
    leaves = math.ceil(len(tri) / width)
    depth = max(1, math.ceil(math.log(leaves, width) - 1e-9))
    pad = leaves * width - len(tri)
    blo = np.concatenate([tri.min(1), np.full((pad, 3), np.inf)]).reshape(leaves, width, 3).min(1)
    bhi = np.concatenate([tri.max(1), np.full((pad, 3), -np.inf)]).reshape(leaves, width, 3).max(1)
    blo = np.concatenate([blo, np.full((width**depth - leaves, 3), np.inf)])
    bhi = np.concatenate([bhi, np.full((width**depth - leaves, 3), -np.inf)])
    levels = []
    for level in range(depth - 1, -1, -1):
        n = width**level
        levels.append(np.concatenate([blo.reshape(n, width, 3), bhi.reshape(n, width, 3)], -1))
        blo, bhi = blo.reshape(n, width, 3).min(1), bhi.reshape(n, width, 3).max(1)
    boxes = np.concatenate(levels[::-1])  # the children's boxes of each inner node, heap order
    margin = 1e-5 * (np.abs(tri).max() + 1)
    boxes[..., :3] = np.where(np.isfinite(boxes[..., :3]), boxes[..., :3] - margin, 3e38)
    boxes[..., 3:] = np.where(np.isfinite(boxes[..., 3:]), boxes[..., 3:] + margin, -3e38)
    inner = boxes.shape[0]
    corner = jnp.asarray(np.concatenate([tri, np.full((pad, 3, 3), np.nan)]), jnp.float32)
    a, b, c = (tuple(corner[:, i, k] for k in range(3)) for i in range(3))
    swaps = jnp.stack([~_mesh._lexless(c, b), ~_mesh._lexless(a, c), ~_mesh._lexless(b, a)], -1)
    corner, swaps = corner.reshape(-1, width, 9), swaps.reshape(-1, width, 3)
    boxes = jnp.asarray(boxes, jnp.float32)
    size = (width - 1) * depth + 2

    def one(o, d):
        inv = 1 / d
        frame = tuple(tuple(x[0] for x in row) for row in _mesh._frame(tuple(d[k : k + 1] for k in range(3))))

        def body(s):
            best, face, sp, stack, entry = s
            sp = sp - 1
            node, live = stack[sp], entry[sp] < best
            leaf = node >= inner
            box = boxes[jnp.clip(node, 0, inner - 1)]
            near = (jnp.where(inv >= 0, box[:, :3], box[:, 3:]) - o) * inv
            far = (jnp.where(inv >= 0, box[:, 3:], box[:, :3]) - o) * inv
            tn, tf = jnp.maximum(jnp.max(near, -1), 0), jnp.min(far, -1)
            met = (tn <= tf) & (tn < best) & live & ~leaf
            key, kids = jax.lax.sort((jnp.where(met, -tn, jnp.inf), width * node + 1 + jnp.arange(width)), num_keys=1)
            stack = jax.lax.dynamic_update_slice(stack, kids, (sp,))
            entry = jax.lax.dynamic_update_slice(entry, -key, (sp,))
            j = jnp.clip(node - inner, 0, corner.shape[0] - 1)
            for k in range(width):
                t, det, inside = _mesh._crossing(frame, tuple(o), tuple(corner[j, k]), tuple(swaps[j, k]))
                dist = t / jnp.where(inside, det, 1)
                closer = inside & (dist > 0) & (dist < best) & leaf & live
                best, face = jnp.where(closer, dist, best), jnp.where(closer, j * width + k, face)
            return best, face, sp + jnp.sum(met), stack, entry

        init = (jnp.float32(jnp.inf), jnp.int32(0), jnp.int32(1), jnp.zeros(size + width, jnp.int32),
                jnp.full(size + width, jnp.inf, jnp.float32).at[0].set(0))
        best, face, *_ = jax.lax.while_loop(lambda s: s[2] > 0, body, init)
        return best, face

    @jax.jit
    def traverse(o, d):
        n = o.shape[0]
        m = -(-n // chunk) * chunk
        o = jnp.pad(o, ((0, m - n), (0, 0)))
        d = jnp.pad(d, ((0, m - n), (0, 0)), constant_values=1)
        t, f = jax.lax.map(lambda x: jax.vmap(one)(*x), (o.reshape(-1, chunk, 3), d.reshape(-1, chunk, 3)))
        return t.reshape(-1)[:n], f.reshape(-1)[:n]

    def cast(o, d):
        t, f = traverse(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32))
        return np.asarray(t), order[np.minimum(np.asarray(f), len(order) - 1)]

    cast(*rays(8))
    return time.perf_counter() - t0, cast, None


def main():
    import functools

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--max-faces", type=int, default=1_400_000)
    ap.add_argument("--brute-max", type=int, default=5200)
    ap.add_argument("--bvh-max", type=int, default=82_000)
    ap.add_argument("--edge-rays", type=int, default=300_000, help="at most this many edge rays a mesh")
    args = ap.parse_args()
    engines = {"difftrace brute force": (difftrace_engine, args.brute_max)}
    engines["JAX BVH"] = (jax_bvh_engine, args.bvh_max)
    found = {}
    for name, module in (("embree", "embreex"), ("warp", "warp")):
        try:
            __import__(module)
            found[name] = True
        except ImportError:
            print(f"({name}: {module} is not installed; skipped)")
    if "embree" in found:
        engines["difftrace host (Embree + watertight)"] = (functools.partial(difftrace_engine, host=True), None)
        engines["Embree alone"] = (embree_engine, None)
    if "warp" in found:
        engines["Warp alone"] = (warp_engine, None)
    print(
        f"# mesh_engines: {args.size}x{args.size} primary rays + shadow rays to 2 lights, "
        f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}"
    )
    print()
    print("| faces | engine | build s | rays | trace ms | rays/s | hits agree | through edges |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    o, d = rays(args.size)
    rng = np.random.default_rng(0)
    for wanted in (1_000, 5_000, 20_000, 80_000, 320_000, 1_300_000):
        if wanted > args.max_faces:
            break
        v, faces = icosphere(wanted)
        eo, ed, edist = edge_rays(v, faces)
        if len(eo) > args.edge_rays:
            keep = rng.choice(len(eo), args.edge_rays, replace=False)
            eo, ed, edist = eo[keep], ed[keep], edist[keep]
        reference = None
        for name, (engine, limit) in engines.items():
            if limit is not None and len(faces) > limit:
                continue
            build, cast, block = engine(v, faces)
            t, _ = cast(o, d)
            shadows = shadow_rays(o, d, t)
            n_rays = len(o) + sum(len(s[0]) for s in shadows)

            def work(cast=cast, block=block, shadows=shadows):
                cast(o, d)
                for so, sd, length in shadows:
                    cast(so, sd) if block is None else block(so, sd * length[:, None])

            dt_s = timeit(work, repeat=5, min_time=0.0)[1]
            et, _ = cast(eo, ed)
            through = int(np.sum(~(np.abs(np.asarray(et, np.float64) - edist) < 1e-3 * edist)))
            hits = np.isfinite(t)
            agree = "" if reference is None else f"{np.mean(hits == reference):.5f}"
            reference = hits if reference is None else reference
            print(
                f"| {len(faces)} | {name} | {build:.3f} | {n_rays} | {1e3 * dt_s:.1f} | "
                f"{n_rays / dt_s:.3g} | {agree} | {through} of {len(eo)} |",
                flush=True,
            )
    print()
    print("`difftrace.trace` of the same mesh (flat, Material defaults) and two point lights,")
    print("shadows on, one sample: what a render or a fit's geometry pass costs.")
    print()
    print("| faces | engine | first trace s | trace ms |")
    print("|---:|---|---:|---:|")
    for wanted in (1_000, 5_000, 20_000, 80_000, 320_000, 1_300_000):
        if wanted > args.max_faces:
            break
        v, faces = icosphere(wanted)
        first, steady, engine = trace_time(v, faces, args.size)
        if engine == "brute force" and len(faces) > args.brute_max:
            break
        print(f"| {len(faces)} | {engine} | {first:.2f} | {1e3 * steady:.1f} |", flush=True)


def trace_time(v, faces, size):
    import jax

    import difftrace as dt
    from difftrace import _embree

    mesh = dt.Mesh(v.astype(np.float32), faces, smooth=False)
    scene = dt.Scene(
        dt.Camera(eye=(0, 0, -3.5), look_at=(0, 0, 0), up=(0, 1, 0), fov=40, width=size, height=size),
        [mesh],
        [dt.PointLight(tuple(x), 0.5) for x in LIGHTS],
        ambient=0.1,
    )
    fx = dt.effects(scene, shadows=True)
    engine = "host (Embree + watertight)" if _embree.wanted(mesh.triangles.shape[0]) else "brute force"
    first, steady = timeit(lambda: jax.tree.leaves(dt.trace(scene, effects=fx)), repeat=5, min_time=0.0)
    return first, steady, engine


if __name__ == "__main__":
    main()
