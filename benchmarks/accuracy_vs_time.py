"""What accuracy costs in time: the knobs a user controls, swept (table + plot).

    python benchmarks/accuracy_vs_time.py [--out docs]

Writes OUT/accuracy_vs_time.md (the tables) and OUT/accuracy_vs_time.png (error
against time, log axes, one series per knob, the Pareto front marked), and prints
the tables.

- Render: antialiasing (1, 2x2, 4x4, 8x8, plain and edge-adaptive) against a 32x32
  reference, at 64x64 (the reference has 4.2 M samples per image): image RMSE, max
  error, steady-state time (compile apart).
- Fit (three spheres on a plane, 20 parameters, from ci = 0.5, cs = 0.2, es = 10 with
  the variable-projection start unless said): resolution, precision, solver, tolerance,
  noise; max relative parameter error and steady-state time (the first call, which
  compiles, apart). For noisy targets the error is set beside the Cramer-Rao bound.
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

sys.path.insert(0, os.path.dirname(__file__))
from _timing import timeit  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from fitting import _residual  # noqa: E402


def render_study(rows):
    scene = dt.example_scene("three_spheres", size=64, dtype=jnp.float32)
    fx = dt.effects(scene)
    ref = np.asarray(dt.render(scene, samples=32, effects=fx), np.float64)
    for n in (1, 2, 4, 8):
        for adaptive in (False, True):
            if adaptive and n == 1:
                continue
            first, t = timeit(
                lambda s, n=n, a=adaptive: dt.render(s, samples=n, adaptive=a, effects=fx), scene
            )
            img = np.asarray(dt.render(scene, samples=n, adaptive=adaptive, effects=fx), np.float64)
            err = img - ref
            label = f"{n}x{n}" + (" adaptive" if adaptive else "")
            rows.append(
                (
                    "render: antialiasing",
                    label,
                    float(np.sqrt(np.mean(err**2))),
                    float(np.abs(err).max()),
                    t,
                    first,
                )
            )


def poor(scene):
    return scene.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(scene.objects))


def fit_row(rows, knob, label, truth, target, repeat=3, crb=None, **kw):
    first = fitting.fit(poor(truth), target, truth=truth, **kw)
    runs = [fitting.fit(poor(truth), target, truth=truth, **kw) for _ in range(repeat)]
    t = float(np.median([r.run_s for r in runs]))
    r = runs[0]
    err = r.max_relative_error()
    extra = ""
    if crb is not None:
        z = np.abs(r.values - r.truth) / crb
        extra = f"max |error| / CRB = {np.max(z):.2f}"
    rows.append((knob, label, err, None, t, first.compile_s + first.run_s, r.steps, extra))


def fit_study(rows, sizes):
    base = 128
    for size in sizes:
        truth = dt.example_scene("three_spheres", size=size)
        fit_row(rows, "fit: resolution", f"{size}x{size}", truth, dt.render(truth))
    for dtype in (jnp.float32, jnp.float64):
        truth = dt.example_scene("three_spheres", size=base, dtype=dtype)
        fit_row(rows, "fit: precision", jnp.dtype(dtype).name, truth, dt.render(truth))
    truth = dt.example_scene("three_spheres", size=base)
    target = dt.render(truth)
    for solver in ("lm", "gn", "dogleg", "varpro", "bfgs", "adam"):
        fit_row(
            rows,
            "fit: solver",
            solver,
            truth,
            target,
            solver=solver,
            max_steps=1000 if solver == "adam" else 256,
        )
    fit_row(rows, "fit: solver", "lm, start from the guess", truth, target, start="scene")
    fit_row(rows, "fit: solver", "lm stock optimistix", truth, target, structured=False)
    for tol in (1e-3, 1e-6, 1e-10):
        fit_row(rows, "fit: tolerance", f"rtol = atol = {tol:g}", truth, target, rtol=tol, atol=tol)
    clean = np.asarray(target)
    pb = fitting.make_problem(truth, clean)
    J = np.asarray(jax.jacfwd(_residual.residual_physical)(pb.layout.read(truth), pb)) * float(pb.scale)
    rng = np.random.default_rng(0)
    for sigma in (0.003, 0.01, 0.03):
        crb = sigma * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
        noisy = clean + sigma * rng.normal(size=clean.shape)
        fit_row(rows, "fit: noise", f"sigma = {sigma}", truth, noisy, crb=crb)


def write(rows, out):
    lines = [
        "# Accuracy against time\n",
        f"`python benchmarks/accuracy_vs_time.py` on {platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} ({jax.devices()[0].device_kind}), {time.strftime('%Y-%m-%d')}.\n",
        "## Render (64x64, float32, three spheres, against a 32x32 box-filter reference)\n",
        "| setting | RMSE | max error | ms | first call s |",
        "|---|---:|---:|---:|---:|",
    ]
    for knob, label, rmse, mx, t, first in [r for r in rows if r[0].startswith("render")]:
        lines.append(f"| {label} | {rmse:.2e} | {mx:.2e} | {1e3 * t:.2f} | {first:.2f} |")
    lines += [
        "",
        "## Fit (three spheres on a plane, 20 parameters; 128x128 float64 unless the knob says)\n",
        "| knob | setting | max relative error | ms | first call s | steps | |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for knob, label, err, _, t, first, steps, extra in [r for r in rows if r[0].startswith("fit")]:
        lines.append(
            f"| {knob[5:]} | {label} | {err:.2e} | {1e3 * t:.1f} | {first:.2f} | {steps} | {extra} |"
        )
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "accuracy_vs_time.md"), "w") as f:
        f.write(text)
    print(text)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, prefix, title, xlabel in (
        (axes[0], "render", "render: RMSE vs time", "ms per render"),
        (axes[1], "fit", "fit: max relative parameter error vs time", "ms per fit"),
    ):
        sel = [r for r in rows if r[0].startswith(prefix)]
        for knob in dict.fromkeys(r[0] for r in sel):
            pts = [(1e3 * r[4], max(r[2], 1e-17), r[1]) for r in sel if r[0] == knob]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-" if prefix == "render" else "o", label=knob)
            for x, y, lab in pts:
                ax.annotate(lab, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        pts = sorted((1e3 * r[4], max(r[2], 1e-17)) for r in sel)
        front, best = [], np.inf
        for x, y in pts:
            if y < best:
                front.append((x, y))
                best = y
        ax.step([p[0] for p in front], [p[1] for p in front], "k--", where="post", lw=1, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "accuracy_vs_time.png"), dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "docs"))
    ap.add_argument("--sizes", default="64,128,256,512", help="fit resolutions (comma-separated)")
    args = ap.parse_args()
    try:  # before the sweep, not after it: a folder that cannot be written fails in one line
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "accuracy_vs_time.md"), "a"):
            pass
    except OSError as e:
        sys.exit(f"accuracy_vs_time: --out {args.out!r} cannot be written: {e.strerror}")
    dt.keep_freed_memory()
    rows = []
    render_study(rows)
    fit_study(rows, [int(s) for s in args.sizes.split(",")])
    write(rows, args.out)


if __name__ == "__main__":
    main()
