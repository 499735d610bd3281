"""A smooth icosphere against the analytic sphere it approximates, and a fit's step on each.

    python benchmarks/mesh_accuracy.py [--size 128] [--max-level 4]

Accuracy: for icospheres of radius 1 with 80 to 20,480 faces (levels 1 to 5), rendered
in float64 (one point light, specular), against `difftrace.Sphere` of radius 1: over the
interior pixels (both hit, and the pixel's ray passes inside the faces' inscribed
sphere: away from the silhouette's faceted ring) the largest angle between the two
shading normals, and the largest and median brightness difference. The faceting error
expected from the level: the edge angle (between neighbouring vertex normals) and the
sagitta (1 minus the inscribed radius: how far the faces lie inside the sphere).

Fitting: the 10-parameter fit (a ball on a plane, every ci, cs, es free, float64) with
the ball a sphere or a level-3 icosphere (1,280 faces) at the same image size; the
median over 5 fits of the solve's time per step (the G-buffer is traced once, before).
"""

import argparse
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
EYE = np.array([0.0, 0.6, 4.0])


def scene_with(ball, size):
    return dt.Scene(
        dt.Camera(eye=tuple(EYE), look_at=(0, -0.2, 0), fov=40, width=size, height=size),
        [ball, dt.Plane((0, -1, 0), (0, 1, 0), dt.Material((0.5, 0.55, 0.5), 0.2, 5.0))],
        [dt.PointLight((-2.0, 3.0, 3.0), 1.0), dt.PointLight((2.0, 1.0, 3.0), 0.3)],
        ambient=0.1,
    ).astype(jnp.float64)


def accuracy(size, max_level):
    material = dt.Material((0.8, 0.4, 0.2), 0.5, 20.0)
    cam = dt.Camera(eye=tuple(EYE), look_at=(0, 0, 0), fov=35, width=size, height=size)
    light = [dt.PointLight((-2.0, 3.0, 3.0), 1.0)]
    sphere = dt.Scene(cam, [dt.Sphere((0, 0, 0), 1.0, material)], light, ambient=0.1).astype(jnp.float64)
    gs, img_s = dt.trace(sphere), np.asarray(dt.render(sphere))
    print(
        "| faces | edge angle deg | sagitta | interior px | normal angle max deg | brightness diff max | median | trace ms |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for level in range(1, max_level + 1):
        m = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        a, b, c = (v[f[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        inscribed = np.min(np.abs(np.sum(n * a, 1)) / np.linalg.norm(n, axis=1))
        edge = np.degrees(np.arccos(np.min(np.sum(a * b, 1))))
        scene = dt.Scene(cam, [dt.Mesh(v, f, material)], light, ambient=0.1).astype(jnp.float64)
        gm = dt.trace(scene)
        t0 = time.perf_counter()
        gm = jax.block_until_ready(dt.trace(scene))
        ms = 1e3 * (time.perf_counter() - t0)
        img_m = np.asarray(dt.render(scene))
        d = np.asarray(gs.position) - EYE[:, None]  # along each pixel's ray (0 where the sphere is missed)
        d /= np.maximum(np.linalg.norm(d, axis=0), 1e-300)
        closest = np.linalg.norm(-EYE[:, None] - d * np.sum(-EYE[:, None] * d, 0), axis=0)
        interior = np.asarray(gs.hit) & np.asarray(gm.hit) & (closest < inscribed)
        cos = np.sum(np.asarray(gm.normal) * np.asarray(gs.normal), 0)[interior]
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1))).max()
        diff = np.abs(img_m - img_s).max(-1).reshape(-1)[interior]
        print(
            f"| {len(f)} | {edge:.2f} | {1 - inscribed:.2e} | {interior.sum()} | {angle:.3f} | "
            f"{diff.max():.2e} | {np.median(diff):.2e} | {ms:.0f} |",
            flush=True,
        )


def step_times(size, repeat=5):
    material = dt.Material((0.8, 0.4, 0.2), 0.5, 20.0)
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    balls = {
        "sphere": dt.Sphere((0, 0, 0), 1.0, material),
        "icosphere, 1280 faces": dt.Mesh(m.vertices, m.faces, material),
    }
    print()
    print("| ball | pixels of the ball | steps | ms per step (median of 5 fits) | max relative error |")
    print("|---|---:|---:|---:|---:|")
    for name, ball in balls.items():
        truth = scene_with(ball, size)
        target = dt.render(truth)
        start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * 2)
        per_step, r = [], None
        for _ in range(repeat + 1):
            r = fitting.fit(start, target, truth=truth)
            per_step.append(r.run_s / max(r.steps, 1))
        per_step = sorted(per_step[1:])  # the first includes compiling
        pixels = int(np.sum(np.asarray(dt.trace(truth).object_id) == 0))
        print(
            f"| {name} | {pixels} | {r.steps} | {1e3 * per_step[len(per_step) // 2]:.2f} | "
            f"{r.max_relative_error():.1e} |",
            flush=True,
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--max-level", type=int, default=4)
    args = ap.parse_args()
    print(
        f"# mesh_accuracy: {args.size}x{args.size}, float64, jax {jax.__version__}, "
        f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}"
    )
    print()
    accuracy(args.size, args.max_level)
    step_times(args.size)


if __name__ == "__main__":
    main()
