"""What the honest report costs: a whole `fitting.fit` call against its goodness-of-fit
check alone, in the same run (prints a markdown table).

    python benchmarks/report_cost.py [--size 256] [--repeats 7]

The scene is the shipped three spheres on a plane (20 free parameters, float64), fitted
from ci = 0.5, cs = 0.2, es = 10 with the default start; times are medians of repeated
calls after a first (compiling) one.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from fitting._fit import goodness_of, make_problem  # noqa: E402


def median_ms(f, repeats):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    truth = dt.example_scene("three_spheres", size=a.size).astype("float64")
    target = np.asarray(dt.render(truth))
    start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(truth.objects))
    pb = make_problem(truth, target)
    whole = median_ms(lambda: fitting.fit(start, target), a.repeats)
    check = median_ms(lambda: goodness_of(pb.gbuffer, pb.target, truth, None, pb.layout.size), a.repeats)
    print("| size | fit() ms | goodness check ms | share |\n|---|---:|---:|---:|")
    print(f"| {a.size}x{a.size} | {whole:.1f} | {check:.1f} | {100 * check / whole:.0f}% |")


if __name__ == "__main__":
    main()
