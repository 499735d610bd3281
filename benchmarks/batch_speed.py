"""Batched fits: throughput of `fitting.fit_batch` against a Python loop of `fitting.fit`.

    python benchmarks/batch_speed.py [--sizes 64 256] [--batches 1 8 64 512] [--devices 2]

Each member is the three-spheres scene (plane, three spheres, two lights, shadows; 20
free parameters, float64) with its own light positions (so its own G-buffer) and its
own materials, fitted from ci = 0.5, cs = 0.2, es = 10 with the default start (variable
projection) and solver (LM), to a target with Gaussian noise sigma = 0.01.

- loop: `fitting.fit` one target after another (compiled once; per-fit wall time of
  min(batch, 8) fits, everything included: tracing, the solve, the report);
- batch: `fitting.fit_batch` of the whole batch (mode "auto": vmap at 64x64, map at
  256x256 on a CPU); the second call's wall time per fit (steady state), and the first
  call's extra time (compilation) apart.
Then the same batch over 1 and over N host devices (`--devices`, a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=N): fits per second each way.
"""

import argparse
import os
import platform
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402


def family(n, size, seed=0):
    rng = np.random.default_rng(seed)
    base = dt.example_scene("three_spheres", size=size, dtype=jnp.float64)
    scenes = []
    for _ in range(n):
        lights = [
            dt.PointLight(light.position + jnp.asarray(rng.uniform(-0.3, 0.3, 3)), light.intensity)
            for light in base.lights
        ]
        mats = [dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.1, 0.3), rng.uniform(4.0, 8.0))] + [
            dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.3, 0.6), rng.uniform(8.0, 40.0))
            for _ in base.objects[1:]
        ]
        scenes.append(dt.Scene(base.camera, base.objects, lights, ambient=base.ambient).with_materials(mats))
    targets = [np.asarray(dt.render(s)) + 0.01 * rng.normal(size=(size, size, 3)) for s in scenes]
    starts = [s.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(s.objects)) for s in scenes]
    return starts, targets, scenes


def loop_per_fit(starts, targets):
    fitting.fit(starts[0], targets[0])  # compile
    n = min(len(starts), 8)
    t0 = time.perf_counter()
    steps = [fitting.fit(starts[i], targets[i]).steps for i in range(n)]
    return (time.perf_counter() - t0) / n, float(np.mean(steps))


def batch_run(starts, targets, truths, repeat=True, **kw):
    t0 = time.perf_counter()
    b = fitting.fit_batch(starts, targets, truths=truths, **kw)
    first = time.perf_counter() - t0
    if not repeat:
        return b, first, first
    t0 = time.perf_counter()
    b = fitting.fit_batch(starts, targets, truths=truths, **kw)
    return b, first, time.perf_counter() - t0


def speed(sizes, batches):
    print("## fit_batch against a loop of fit (1 device)\n")
    print(
        "| size | batch | mode | loop ms/fit | batch ms/fit | speedup | fits/s (batch) | compile s | mean steps "
        "| converged |"
    )
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for size in sizes:
        big = max(batches)
        starts, targets, truths = family(big, size)
        loop, _ = loop_per_fit(starts, targets)
        for B in batches:
            # The largest batch reuses the program compiled for 64 (chunks of 64): one call.
            b, first, steady = batch_run(starts[:B], targets[:B], truths[:B], repeat=B <= 64)
            per = steady / B
            steps = np.mean([r.steps for r in b])
            ok = sum(r.success for r in b)
            compile_s = f"{first - steady:.1f}" if B <= 64 else "(reused)"
            print(
                f"| {size} | {B} | {b.mode} | {1e3 * loop:.1f} | {1e3 * per:.1f} | {loop / per:.2f} | {1 / per:.1f} "
                f"| {compile_s} | {steps:.1f} | {ok}/{B} |",
                flush=True,
            )


_DEVICES = """
import os, sys, time
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=" + sys.argv[1]
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jax.sharding import Mesh
sys.path.insert(0, sys.argv[2])
from batch_speed import family, batch_run
for size, B in ((64, 64), (256, 16)):
    starts, targets, truths = family(B, size)
    for n in (1, len(jax.devices())):
        mesh = Mesh(np.array(jax.devices()[:n]), ("batch",))
        b, first, steady = batch_run(starts, targets, truths, mesh=mesh)
        print(f"| {size} | {B} | {b.mode} | {n} | {B / steady:.1f} | {1e3 * steady / B:.1f} |", flush=True)
"""


def devices(n):
    print(f"\n## The same batch over 1 and {n} host devices (XLA_FLAGS forced host devices)\n")
    print("| size | batch | mode | devices | fits/s | ms/fit |\n|---:|---:|---|---:|---:|---:|")
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(
        [sys.executable, "-c", _DEVICES, str(n), os.path.dirname(os.path.abspath(__file__))],
        env=env,
        capture_output=True,
        text=True,
    )
    print(out.stdout.strip() or out.stderr[-2000:])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 512])
    ap.add_argument("--devices", type=int, default=2)
    args = ap.parse_args()
    kept = dt.keep_freed_memory()
    print(
        f"# batch_speed: jax {jax.__version__}, {jax.devices()[0].device_kind}, {os.cpu_count()} cores, "
        f"{platform.machine()}, keep_freed_memory={kept}\n"
    )
    speed(args.sizes, args.batches)
    if args.devices > 1:
        devices(args.devices)


if __name__ == "__main__":
    main()
