"""Candidate ray engines for triangle meshes: rays per second at 10^3 to 10^6 triangles.

    python benchmarks/mesh_engines.py [--size 256] [--max-faces 1400000]

The work of one 1-sample render of a mesh: a primary ray per pixel (nearest hit, face
index) and, for every pixel that hits, a shadow ray to each of two point lights. The
mesh is an icosphere of radius 1 filling about half of the image. Engines:

- `difftrace`: the `difftrace.Mesh` kind's own intersection in JAX (brute force over
  the triangles, jitted; run only up to `--brute-max` faces).
- `embree`: Intel Embree through `embreex` (if installed), one ray at a time from its
  Cython loop, float32.
- `warp`: NVIDIA Warp (`warp-lang`, if installed), `mesh_query_ray` in a CPU kernel.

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

    return build, cast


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
    return build + (time.perf_counter() - t1), cast


def difftrace_engine(v, faces):
    import jax
    import jax.numpy as jnp

    import difftrace as dt

    mesh = dt.Mesh(jnp.asarray(v, jnp.float32), jnp.asarray(faces), smooth=False)
    params = tuple(p[..., 0] for p in dt.Mesh.pack([mesh]))

    @jax.jit
    def nearest(o, d):
        return dt.Mesh.hit(params, tuple(o.T), tuple(d.T))

    def cast(o, d):
        t, f = nearest(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32))
        return np.asarray(t), np.asarray(f)

    t0 = time.perf_counter()
    cast(*rays(8))
    return time.perf_counter() - t0, cast


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--max-faces", type=int, default=1_400_000)
    ap.add_argument("--brute-max", type=int, default=5200)
    args = ap.parse_args()
    engines = {"difftrace": difftrace_engine}
    for name, module, engine in (("embree", "embreex", embree_engine), ("warp", "warp", warp_engine)):
        try:
            __import__(module)
            engines[name] = engine
        except ImportError:
            print(f"({name}: {module} is not installed; skipped)")
    print(
        f"# mesh_engines: {args.size}x{args.size} primary rays + shadow rays to 2 lights, "
        f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}"
    )
    print()
    print("| faces | engine | build s | rays | trace ms | rays/s | hits agree | through edges |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    o, d = rays(args.size)
    for wanted in (1_000, 5_000, 20_000, 80_000, 320_000, 1_300_000):
        if wanted > args.max_faces:
            break
        v, faces = icosphere(wanted)
        reference = None
        for name, engine in engines.items():
            if name == "difftrace" and len(faces) > args.brute_max:
                continue
            build, cast = engine(v, faces)
            t, _ = cast(o, d)
            shadows = shadow_rays(o, d, t)
            n_rays = len(o) + sum(len(s[0]) for s in shadows)

            def work(cast=cast, shadows=shadows):
                cast(o, d)
                for so, sd, _ in shadows:
                    cast(so, sd)

            dt_s = timeit(work, repeat=5, min_time=0.0)[1]
            eo, ed, edist = edge_rays(v, faces)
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


if __name__ == "__main__":
    main()
