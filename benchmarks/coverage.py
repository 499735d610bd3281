"""How often the report's ranges hold the truth, over scenes nobody designed (prints
markdown tables).

    python benchmarks/coverage.py [--seeds 60] [--size 64]

Each seed is `data_synthetic/random_scenes.py`'s three spheres on a plane under two
point lights (everything random), its target rendered with noise 0.01 added; the fit
is `fitting.fit` with that noise given (20 parameters, float64). For each free es
with a standard error: whether the truth lies within 1 and 2 standard errors of the
fit, and within the profile's 68% and 95% ranges (`FitResult.intervals`); and for
the es whose error bar the report calls too narrow (or resting on a highlight the image
may not show), the same apart. Every other free parameter with a standard error counts
in the next table (ci and cs: within 1 and 2 standard errors).

The last table: the same scenes made matte (every cs 0, so no image holds a highlight),
fitted with ci, cs and es free: how often the report still gives an es a bounded range
(68%, 95%: below 32% and 5% of the es it reports on, where the ranges are honest), and
how many of those es get no standard error.
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data_synthetic"))
from random_scenes import spheres_on_a_plane  # noqa: E402


def inside(t, lo, hi):
    return (lo is None or lo <= t) and (hi is None or t <= hi)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=60)
    ap.add_argument("--size", type=int, default=64)
    a = ap.parse_args()
    rows = {"all": [], "flagged": []}
    others = []
    t0 = time.perf_counter()
    for seed in range(a.seeds):
        scene, target = spheres_on_a_plane(seed, size=a.size)
        r = fitting.fit(scene, target, noise=0.01, truth=scene)
        flagged = {
            w.split(" = ")[0] for w in r.warnings if "too narrow an error bar" in w or "rests on a highlight" in w
        }
        for i, name in enumerate(r.names):
            t, v, se = r.truth[i], r.values[i], r.stderr[i]
            if not np.isfinite(se):
                continue
            if name.endswith(".es") and name in r.intervals:
                iv = r.intervals[name]
                row = (abs(t - v) <= se, abs(t - v) <= 2 * se, inside(t, *iv["68%"]), inside(t, *iv["95%"]))
                rows["all"].append(row)
                if name in flagged:
                    rows["flagged"].append(row)
            elif not name.endswith(".es"):
                others.append((abs(t - v) <= se, abs(t - v) <= 2 * se))
    took = time.perf_counter() - t0
    print(f"### Coverage: {a.seeds} random scenes, {a.size}x{a.size}, noise 0.01 given ({took:.0f} s)\n")
    print("| exponents | count | within 1 s.e. | within 2 s.e. | in profile 68% | in profile 95% |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, key in (("every es checked", "all"), ("es called too narrow, or resting on a highlight", "flagged")):
        x = np.array(rows[key], float).reshape(-1, 4)
        cells = " | ".join(f"{100 * m:.0f}%" for m in x.mean(0)) if len(x) else " | | | "
        print(f"| {label} | {len(x)} | {cells} |")
    y = np.array(others, float).reshape(-1, 2)
    print("\n| other parameters (ci, cs) | count | within 1 s.e. | within 2 s.e. |\n|---|---:|---:|---:|")
    print(f"| with a standard error | {len(y)} | {100 * y[:, 0].mean():.0f}% | {100 * y[:, 1].mean():.0f}% |")
    print("\nNominal: 68% and 95%.")
    bounded, no_se, t0 = [], 0, time.perf_counter()
    for seed in range(a.seeds):
        scene, _ = spheres_on_a_plane(seed, size=a.size)
        matte = scene.with_materials([dt.Material(o.material.ci, 0.0, o.material.es) for o in scene.objects])
        image = np.asarray(dt.render(matte))
        target = image + 0.01 * np.random.default_rng(10_000 + seed).normal(size=image.shape)
        r = fitting.fit(matte, target, noise=0.01)
        for name, iv in r.intervals.items():
            if name.endswith(".es"):
                bounded.append([None not in iv["68%"], None not in iv["95%"]])
                no_se += not np.isfinite(r.stderr[r.names.index(name)])
    b = np.array(bounded, float).reshape(-1, 2)
    took = time.perf_counter() - t0
    print(f"\n### No highlight: the {a.seeds} scenes matte (every cs 0), noise 0.01 given ({took:.0f} s)\n")
    print("| es with ranges | bounded 68% range | bounded 95% range | no standard error |\n|---:|---:|---:|---:|")
    cells = f"{100 * b[:, 0].mean():.0f}% | {100 * b[:, 1].mean():.0f}%" if len(b) else " | "
    print(f"| {len(b)} | {cells} | {no_se} |")
    print("\nHonest: at most 32% and 5% (no highlight, and with it any es, is a fit the image allows).")


if __name__ == "__main__":
    main()
