"""The gradient of a loss through `render`, against the forward render (prints a markdown table).

    python benchmarks/grad_speed.py [--size 256] [--dtype float32] [--rounds 7]

The loss is ``sum(w * render(scene))`` with fixed random weights `w`, as research code
writes it. Rows, per scene:

- `render`: the forward render, `difftrace.render(scene)`.
- `jit(render)`: the same inside `jax.jit`, the scene an argument; `..., effects given`
  with `effects=difftrace.effects(scene)` decided outside (what `render` prunes to).
- `grad, materials`: `jax.grad` of the loss w.r.t. every object's material (the scene
  rebuilt with `eqx.tree_at`), called eagerly.
- `grad, whole scene`: `jax.grad` of the loss w.r.t. the scene itself (geometry, lights
  and all), eagerly.
- `jit(grad), materials, scene closed over` and `..., scene an argument`: the jitted
  gradient, with the rest of the scene a constant of the function or an argument.
- `jit(grad) on a kept G-buffer`: `jax.grad` through `difftrace.shade` of a G-buffer
  traced once, jitted (what a fitting step costs).
- `grad of the loss alone`: the same eager `jax.grad` on a fixed image, the material
  rebuilt with `eqx.tree_at` and entering as one factor: JAX's own cost for an eager
  gradient of this loss, which no renderer can go below.
- `grad, materials, beyond the loss alone`: the median over rounds of `grad, materials`
  less `grad of the loss alone` in the same round: what rendering adds to the eager
  gradient (the geometry pass, and the shading pass's forward and reverse programs).

Each entry is the median over `--rounds` rounds of the median of repeated calls; the
rounds interleave the rows, so a change in the machine's load reaches all of them.
`ratio` is the row's time over `render`'s, both from this run. Compile time is excluded
(first calls are made before the rounds).
"""

import argparse
import os
import platform
import statistics
import sys

import jax

sys.path.insert(0, os.path.dirname(__file__))
from _timing import ms, timeit  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import jax.numpy as jnp

    import difftrace as dt

    print(
        f"# grad_speed: {args.size}x{args.size}, {args.dtype}, jax {jax.__version__}, "
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} cores, {platform.processor() or platform.machine()}"
    )
    print()
    print("| scene | work | ms | ratio |")
    print("|---|---|---:|---:|")
    for name in ("one_sphere", "three_spheres"):
        scene = dt.example_scene(name, size=args.size, dtype=args.dtype)
        w = jax.random.uniform(jax.random.key(0), (args.size, args.size, 3), scene.dtype)
        mats = [o.material for o in scene.objects]

        def with_materials(m, s):
            return eqx.tree_at(lambda t: [o.material for o in t.objects], s, m)

        def loss_of_materials(m, s=scene):
            return jnp.sum(w * dt.render(with_materials(m, s)))

        def loss_of_scene(s):
            return jnp.sum(w * dt.render(s))

        gb = dt.trace(scene)
        image = dt.render(scene)

        def loss_alone(m):
            return jnp.sum(w * image * with_materials(m, scene).objects[0].material.cs)

        fx = dt.effects(scene)
        jit_render = jax.jit(dt.render)
        jit_render_fx = jax.jit(lambda s: dt.render(s, effects=fx))
        jit_closed = jax.jit(jax.grad(loss_of_materials))
        jit_argument = jax.jit(jax.grad(loss_of_materials))
        jit_kept = jax.jit(jax.grad(lambda m, g: jnp.sum(w * dt.shade(g, with_materials(m, scene)))))
        rows = {
            "render": lambda: dt.render(scene),
            "jit(render)": lambda: jit_render(scene),
            "jit(render), effects given": lambda: jit_render_fx(scene),
            "grad, materials": lambda: jax.grad(loss_of_materials)(mats),
            "grad, whole scene": lambda: jax.grad(loss_of_scene)(scene),
            "jit(grad), materials, scene closed over": lambda: jit_closed(mats),
            "jit(grad), materials, scene an argument": lambda: jit_argument(mats, scene),
            "jit(grad) on a kept G-buffer": lambda: jit_kept(mats, gb),
            "grad of the loss alone": lambda: jax.grad(loss_alone)(mats),
        }
        for f in rows.values():
            jax.block_until_ready(f())  # compile first
        times = {k: [] for k in rows}
        for _ in range(args.rounds):
            for k, f in rows.items():
                times[k].append(timeit(f, repeat=10, min_time=0.05)[1])
        base = statistics.median(times["render"])
        for k, ts in times.items():
            t = statistics.median(ts)
            print(f"| {name} | {k} | {ms(t)} | {t / base:5.2f} |", flush=True)
        beyond = statistics.median(a - b for a, b in zip(times["grad, materials"], times["grad of the loss alone"]))
        print(f"| {name} | grad, materials, beyond the loss alone (per round) | {ms(beyond)} | {beyond / base:5.2f} |")


if __name__ == "__main__":
    main()
