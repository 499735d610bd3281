"""How often the report's ranges hold the truth, over scenes nobody designed (prints
markdown tables).

    python benchmarks/coverage.py [--seeds 60] [--size 64]

Each seed is `data_synthetic/random_scenes.py`'s three spheres on a plane under two
point lights (everything random), its target rendered with noise 0.01 added; the fit
is `fitting.fit` with that noise given (20 parameters, float64). For each free es
with a standard error: whether the truth lies within 1 and 2 standard errors of the
fit, and within the profile's 68% and 95% ranges (`FitResult.intervals`); and for
the es whose error bar the report calls too narrow, the same apart. Every other free
parameter with a standard error counts in the last table (ci and cs: within 1 and 2
standard errors).
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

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
        flagged = {w.split(" = ")[0] for w in r.warnings if "too narrow an error bar" in w}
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
    for label, key in (("every es checked", "all"), ("es called too narrow", "flagged")):
        x = np.array(rows[key], float).reshape(-1, 4)
        cells = " | ".join(f"{100 * m:.0f}%" for m in x.mean(0)) if len(x) else " | | | "
        print(f"| {label} | {len(x)} | {cells} |")
    y = np.array(others, float).reshape(-1, 2)
    print("\n| other parameters (ci, cs) | count | within 1 s.e. | within 2 s.e. |\n|---|---:|---:|---:|")
    print(f"| with a standard error | {len(y)} | {100 * y[:, 0].mean():.0f}% | {100 * y[:, 1].mean():.0f}% |")
    print("\nNominal: 68% and 95%.")


if __name__ == "__main__":
    main()
