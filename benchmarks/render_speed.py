"""Render and shading times of the standard scenes (prints markdown tables).

    python benchmarks/render_speed.py [--size 256] [--only render|shading] [--sync-dispatch]

`render` is a call of `difftrace.render` (geometry pass, then shading and filter, each
compiled); `shade` is the shading pass alone on a kept G-buffer (what a fitting step
costs). `stream` is a jitted program that reads every G-buffer array shading reads
(object id, N.L and R.E per light) once and writes an image of the output's size: the
memory traffic of shading with no arithmetic; `shade / stream` says how far shading is
from that bandwidth limit. `XLA options ms` is the shading program compiled with XLA's
default options instead of `difftrace._xla.shading_options`, and `options gain` that
time over the program's own (both called on the flattened scene, without `shade`'s
checks, in 5 rounds that alternate them). Times are medians of repeated steady-state
calls; compile time (first call) is reported apart.

The second table is the shading program alone at 128x128 to 1024x1024 (float32, one
sample a pixel), per call and per pixel, with its options and with XLA's (alternating
rounds); `add 1` is a jitted program that adds 1 to as many float32 values (the least
an XLA program touching them costs), `numpy add 1` the same in numpy; under each scene,
a least-squares line through each shading column: time = fixed + slope x pixels.

`--sync-dispatch` turns JAX's asynchronous CPU dispatch off for the whole run
(``jax_cpu_enable_async_dispatch``, a process-wide JAX setting that difftrace leaves
alone): each program then runs on the calling thread, without the hand-off to XLA's
worker thread and back that most of a small program's fixed time is on this machine.
"""

import argparse
import os
import platform
import sys

import equinox as eqx
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _reference import reference  # noqa: E402
from _timing import alternating, ms, timeit  # noqa: E402

import difftrace as dt  # noqa: E402
from difftrace._program import flatten  # noqa: E402
from difftrace._render import _shade_program  # noqa: E402
from difftrace._xla import shading_options  # noqa: E402

xla_defaults = jax.jit(_shade_program.__wrapped__)  # the shading program with XLA's default options


@jax.jit
def add_one(x):
    return x + 1


@jax.jit
def stream(gb):
    total = jnp.sum(gb.object_id) + jnp.sum(gb.ndotl) + jnp.max(gb.log_rdote)
    return jnp.broadcast_to(total.astype(gb.ndotl.dtype), (gb.height, gb.width, 3))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--only", choices=("render", "shading"))
    ap.add_argument("--sync-dispatch", action="store_true", help="jax_cpu_enable_async_dispatch = False")
    args = ap.parse_args()
    if args.sync_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    kept = dt.keep_freed_memory()
    print(
        f"# render_speed: {args.size}x{args.size} (shading by size: 128 to 1024), jax {jax.__version__}, "
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
        f"keep_freed_memory={kept}, async dispatch={jax.config.values['jax_cpu_enable_async_dispatch']}"
    )
    print()
    print(f"shading_options: {shading_options()}")
    print()
    if args.only != "shading":
        render_table(args.size)
    if args.only != "render":
        shading_by_size()


def shading_by_size():
    print()
    print("| scene | size | shade ms | ns / pixel | XLA options ms | ns / pixel | add 1 ms | numpy add 1 ms |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in ("one_sphere", "three_spheres"):
        pixels, ours, theirs = [], [], []
        for size in (128, 256, 512, 1024):
            scene = dt.example_scene(name, size=size, dtype=jnp.float32)
            gb = dt.trace(scene, effects=dt.effects(scene))
            flat = flatten(scene)
            n = size * size
            ones = jnp.ones(n, jnp.float32)
            a, b, c = alternating(
                (lambda: _shade_program(flat, gb), lambda: xla_defaults(scene, gb), lambda: add_one(ones))
            )
            ones_np = np.ones(n, np.float32)
            _, d = timeit(lambda: ones_np + 1)
            pixels.append(n)
            ours.append(a)
            theirs.append(b)
            print(
                f"| {name} | {size} | {ms(a)} | {1e9 * a / n:6.2f} | {ms(b)} | {1e9 * b / n:6.2f} | {1e3 * c:8.3f} "
                f"| {1e3 * d:8.3f} |",
                flush=True,
            )
        for label, t in (("shade", ours), ("XLA options", theirs)):
            slope, fixed = np.polyfit(np.asarray(pixels, float), np.asarray(t), 1)
            print(f"| {name} | {label}: fixed + slope | {1e3 * fixed:.3f} ms + {1e9 * slope:.2f} ns/pixel | | | | | |")


def render_table(size):
    cols = "render ms | new scene ms | shade ms | stream ms | shade / stream | ref render ms | ref shade ms"
    print(f"| scene | dtype | samples | {cols} | render / ref | shade / ref | XLA options ms | options gain | trace compile s |")
    print("|---|---|---|" + "---:|" * 12)
    diffs, relative = [], []
    for name in ("one_sphere", "three_spheres"):
        for dtype in (jnp.float32, jnp.float64):
            scene = dt.example_scene(name, size=size, dtype=dtype)
            fx = dt.effects(scene)
            others = [
                eqx.tree_at(lambda s: s.ambient, scene, scene.ambient * (1 + 1e-3 * (i + 1)))
                for i in range(64)
            ]
            geometry, ref_shade, geo_args, mat_args = reference(scene, fx.shadows)
            _, t_ref_geo = timeit(lambda g=geometry, a=geo_args: g(*a))
            ref_gb = geometry(*geo_args)
            _, t_ref_shade = timeit(lambda f=ref_shade, g=ref_gb, m=mat_args: f(*g, *m))
            ref_img = np.asarray(ref_shade(*ref_gb, *mat_args))
            for label, kw in (
                ("1", dict(samples=1)),
                ("4x4", dict(samples=4)),
                ("4x4 adaptive", dict(samples=4, adaptive=True)),
            ):

                def run(s, kw=kw):
                    return dt.render(s, effects=fx, **kw)

                first, t_render = timeit(run, scene)
                turn = iter(range(10**9))
                _, t_new = timeit(lambda kw=kw: dt.render(others[next(turn) % 64], **kw))
                gb = dt.trace(scene, effects=fx, **kw)
                _, t_shade = timeit(dt.shade, gb, scene)
                _, t_stream = timeit(stream, gb)
                flat = flatten(scene)
                t_program, t_xla = alternating(
                    (lambda g=gb: _shade_program(flat, g), lambda g=gb: xla_defaults(scene, g))
                )
                ours, theirs = np.asarray(_shade_program(flat, gb)), np.asarray(xla_defaults(scene, gb))
                relative.append(float(np.max(np.abs(ours - theirs) / np.maximum(np.abs(theirs), 1e-30))))
                if label == "1":
                    ref = f"{ms(t_ref_geo + t_ref_shade)} | {ms(t_ref_shade)}"
                    ratios = f"{t_render / (t_ref_geo + t_ref_shade):5.2f} | {t_shade / t_ref_shade:5.2f}"
                else:
                    ref, ratios = "  | ", "  | "
                print(
                    f"| {name} | {jnp.dtype(dtype).name} | {label} | {ms(t_render)} | {ms(t_new)} | {ms(t_shade)} "
                    f"| {ms(t_stream)} | {t_shade / t_stream:5.2f} | {ref} | {ratios} | {ms(t_xla)} "
                    f"| {t_xla / t_program:5.2f} | {first:6.2f} |",
                    flush=True,
                )
            ref_diff = np.abs(ref_img - np.asarray(dt.render(scene))).max()
            diffs.append(f"{name} {jnp.dtype(dtype).name} {ref_diff:.1e}")
    print()
    print("Reference image against `render`, largest difference:", "; ".join(diffs))
    print(
        "The shading program's images with its options against XLA's: largest relative difference "
        f"{max(relative):.1e}"
    )


if __name__ == "__main__":
    main()
