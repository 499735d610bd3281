"""What the honest report costs: a whole `fitting.fit` call against two of its checks
alone, in the same run (prints a markdown table): the goodness of fit, and the profile
check of the exponents' error bars (`fitting._profile`: its first stage, 5 shadings,
which every checked fit runs; and the grid of 36 it adds for an es whose error bar
it finds too narrow), and the highlight test (`fitting._detect`: the 21 exponents'
highlight images and 4,000 draws per object), which runs where a cs is within 6 of
its standard errors of 0.

    python benchmarks/report_cost.py [--size 256] [--repeats 7]

The scene is the shipped three spheres on a plane (20 free parameters, float64), its
target rendered with noise 0.01 added (given to the fit), fitted from ci = 0.5, cs =
0.2, es = 10 with the default start; times are medians of repeated calls after a first
(compiling) one.
"""

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from fitting import _detect, _profile, _varpro  # noqa: E402
from fitting._fit import _timed, goodness_of, highlight_sums, make_problem, profiled  # noqa: E402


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
    image = np.asarray(dt.render(truth))
    target = image + 0.01 * np.random.default_rng(0).normal(size=image.shape)
    start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(truth.objects))
    pb = make_problem(truth, target)
    whole = median_ms(lambda: fitting.fit(start, target, noise=0.01), a.repeats)
    check = median_ms(lambda: goodness_of(pb.gbuffer, pb.target, truth, 0.01, pb.layout.size), a.repeats)
    result = fitting.fit(start, target, noise=0.01)
    feat = _varpro.features(truth, pb.compact, pb.scale)
    which = _profile.checked(pb, result, result.sigma / float(pb.scale))

    def first():
        out = dataclasses.replace(result, warnings=list(result.warnings), intervals={})
        return profiled(out, pb, lambda: feat)

    grid = _profile._grid(result, which, _profile.STEPS, _profile.GLOBAL)
    fn = _profile.profile_program(pb.layout)
    profile = median_ms(first, a.repeats)
    second = median_ms(lambda: _timed(("profile", pb.layout), fn, feat, result.scene, grid, quick=True), a.repeats)
    free, ci = _detect.ci_of(pb.layout, result.scene)
    objects = list(range(len(result.scene.objects)))

    def highlight_test():
        sums = highlight_sums(feat, pb.layout, result.scene)[0](objects)
        sigma = result.sigma / float(pb.scale)
        for o in objects:
            T, C = _detect.statistic(*sums[o], free[o], ci[o], sigma)
            _detect.p_value(min(T, 4.0), C)  # (a gain of 4: the draws are made)

    detect = median_ms(highlight_test, a.repeats)
    print(
        "| size | fit() ms | goodness check ms | share | es profile check ms | share | its grid, where it "
        "flags an es, ms | highlight test, where a cs is within 6 s.e. of 0, ms |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|"
    )
    print(
        f"| {a.size}x{a.size} | {whole:.1f} | {check:.1f} | {100 * check / whole:.0f}% | {profile:.1f} | "
        f"{100 * profile / whole:.0f}% | {second:.1f} | {detect:.1f} |"
    )
    print(f"\nes checked: {int(which.sum())} of {len(which)} objects; grid rows {grid.shape[0]}")

if __name__ == "__main__":
    main()
