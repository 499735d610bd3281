"""What the goodness of fit says about targets it should and should not call misfits
(prints markdown tables).

    python benchmarks/goodness_probe.py [--seeds 10] [--size 48]

Scenes are `data_synthetic/random_scenes.py`'s spheres on a plane, fitted with
`fitting.fit` from the truth (float64), no noise given unless a row says so.

- Noise the model explains: white noise 0.01 (given and not), photon noise
  (0.03 sqrt(brightness)) and 3x3 box-blurred white noise 0.01: the largest block-test
  spreads (`Goodness.structure_z`) and how many fits it calls structured.
- Targets it cannot explain (64x64, 5 scenes, noise 0.01): the left half 1%, 2%, 3%
  brighter; the ambient 0.03 higher; a third light of 0.15: how many are misfits.
- Noise-free float16 and float32 targets (64x64, 8 scenes): verdicts, how many values
  lie within 2 standard errors (plain and robust) of the truth, and what the warnings
  name as the residual's cause.
"""

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "data_synthetic"))
from random_scenes import spheres_on_a_plane  # noqa: E402


def noise_rows(seeds: int, size: int):
    kinds = {"white": [], "white, noise given": [], "photon": [], "blurred 3x3": []}
    for seed in range(seeds):
        scene, clean = spheres_on_a_plane(seed, size=size, noise=0.0)
        clean = np.asarray(clean)
        rng = np.random.default_rng(seed + 7)
        white = rng.normal(size=clean.shape)
        targets = {
            "white": clean + 0.01 * white,
            "white, noise given": clean + 0.01 * rng.normal(size=clean.shape),
            "photon": clean + 0.03 * np.sqrt(np.maximum(clean, 0)) * rng.normal(size=clean.shape),
            "blurred 3x3": clean + 0.01 * sum(np.roll(white, (i, j), axis=(0, 1)) for i in range(3) for j in range(3)) / 3,
        }
        for kind, target in targets.items():
            g = fitting.fit(scene, target, noise=0.01 if "given" in kind else None).goodness
            kinds[kind].append((g.structure_z, g.structured(), g.verdict))
    print(f"\n{seeds} scenes at {size}x{size}:\n")
    print("| noise | fits | largest block-test spreads | structured | verdicts |")
    print("|---|---:|---:|---:|---|")
    for kind, rows in kinds.items():
        z = np.array([r[0] for r in rows], float)
        verdicts = ", ".join(f"{v} {sum(r[2] == v for r in rows)}" for v in sorted({r[2] for r in rows}))
        print(f"| {kind} | {len(rows)} | {np.nanmax(z):.2f} | {sum(r[1] for r in rows)} | {verdicts} |")


def misfit_rows():
    cases = {"left half 1% brighter": [], "left half 2% brighter": [], "left half 3% brighter": [],
             "ambient 0.03 higher": [], "a third light of 0.15": []}
    for seed in range(5):
        scene, clean = spheres_on_a_plane(seed, size=64, noise=0.0)
        rng = np.random.default_rng(seed)
        brighter = dt.Scene(scene.camera, scene.objects, scene.lights, ambient=np.asarray(scene.ambient) + 0.03)
        lit = dt.Scene(scene.camera, scene.objects, [*scene.lights, dt.PointLight((3.0, 3.0, 3.0), 0.15)],
                       ambient=scene.ambient)
        for name in cases:
            if name.startswith("left half"):
                target = np.asarray(clean) + 0.01 * rng.normal(size=np.shape(clean))
                target[:, : target.shape[1] // 2] *= 1 + int(name.split()[2][0]) / 100
            else:
                image = np.asarray(dt.render(brighter if name.startswith("ambient") else lit))
                target = image + 0.01 * rng.normal(size=image.shape)
            g = fitting.fit(scene, target).goodness
            cases[name].append((g.verdict == "misfit", g.structured(), g.ratio, g.structure_z))
    print("\nTargets the model cannot explain (5 scenes, 64x64, noise 0.01, none given):\n")
    print("| target | misfits | by the block test | ratio | block-test spreads |")
    print("|---|---:|---:|---|---|")
    for name, rows in cases.items():
        ratio = [r[2] for r in rows]
        z = [r[3] for r in rows]
        print(f"| {name} | {sum(r[0] for r in rows)} | {sum(r[1] for r in rows)} | "
              f"{min(ratio):.2f} to {max(ratio):.2f} | {min(z):.1f} to {max(z):.1f} |")


def float_rows():
    print("\nNoise-free float16 and float32 targets of a float64 fit (8 scenes, 64x64):\n")
    print("| target | verdicts | values | within 2 standard errors | within 2 robust ones | warning names |")
    print("|---|---|---:|---:|---:|---|")
    for dtype in ("float16", "float32"):
        z, zr, verdicts, named = [], [], [], []
        for seed in range(8):
            scene, clean = spheres_on_a_plane(seed, size=64, noise=0.0)
            r = fitting.fit(scene, np.asarray(clean).astype(dtype), truth=scene)
            verdicts.append(r.goodness.verdict)
            for err, out in (((r.values - r.truth) / r.stderr, z), ((r.values - r.truth) / r.robust_stderr, zr)):
                out += err[np.isfinite(err)].tolist()
            text = " ".join(r.warnings)
            named += [w for w in (f"rounding to {dtype}", "photon noise") if w in text]
        z, zr = np.abs(z), np.abs(zr)
        counts = ", ".join(f"{v} {verdicts.count(v)}" for v in sorted(set(verdicts)))
        names = ", ".join(f"{w} {named.count(w)}" for w in sorted(set(named))) or "nothing"
        print(f"| {dtype} | {counts} | {len(z)} | {np.mean(z < 2):.0%} | {np.mean(zr < 2):.0%} | {names} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--size", type=int, default=48)
    args = parser.parse_args()
    noise_rows(args.seeds, args.size)
    misfit_rows()
    float_rows()


if __name__ == "__main__":
    main()
