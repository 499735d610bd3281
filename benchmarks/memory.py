"""Peak memory and time of large renders: one pass against tiles (prints a markdown table).

    python benchmarks/memory.py [--sizes 1024 4096] [--samples 4]

Each row runs in a fresh process (its peak resident memory, `ru_maxrss`, is that
render's alone): the three-spheres scene (plane, three spheres, two lights, shadows),
float32, rendered with n x n samples either in one pass (`max_samples` above the
sample count: the whole G-buffer at once) or in tiles of `difftrace.MAX_SAMPLES`
samples (the default for concrete scenes beyond it). "first s" includes compilation;
"second s" is a second render of the same scene in the same process. The baseline
row is a 64 x 64 one-pass render: the process's own footprint (JAX, XLA, Python).
"""

import argparse
import json
import os
import platform
import subprocess
import sys

_CHILD = r"""
import json, resource, sys, time
import numpy as np
import difftrace as dt
size, samples, max_samples = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
scene = dt.example_scene("three_spheres", size=size)
t0 = time.perf_counter()
img = np.asarray(dt.render(scene, samples=samples, max_samples=max_samples))
t1 = time.perf_counter()
img = np.asarray(dt.render(scene, samples=samples, max_samples=max_samples))
t2 = time.perf_counter()
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
print(json.dumps(dict(first=t1 - t0, second=t2 - t1, peak=peak, mean=float(img.mean()))))
"""


def run(size, samples, max_samples):
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(size), str(samples), str(max_samples)],
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["?"])[-1]
        return None, f"failed (exit {out.returncode}: {tail[:80]})"
    return json.loads(out.stdout.strip().splitlines()[-1]), None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096])
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--one-pass-up-to", type=int, default=1024, help="largest size also rendered in one pass")
    args = ap.parse_args()
    import difftrace as dt

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, float32\n")
    print("| size | samples | samples traced | mode | peak memory | first s | second s |")
    print("|---:|---:|---:|---|---:|---:|---:|")
    rows = [(64, 1, "one pass", 2**31 - 1)]
    for size in args.sizes:
        if size <= args.one_pass_up_to:
            rows.append((size, args.samples, "one pass", 2**31 - 1))
        rows.append((size, args.samples, "tiles", dt.MAX_SAMPLES))
    for size, samples, mode, budget in rows:
        res, err = run(size, samples, budget)
        n = size * size * samples * samples
        if err:
            print(f"| {size} | {samples}x{samples} | {n:.3g} | {mode} | {err} | | |")
            continue
        print(
            f"| {size} | {samples}x{samples} | {n:.3g} | {mode} | {res['peak'] / 2**30:.2f} GiB "
            f"| {res['first']:.2f} | {res['second']:.2f} |"
        )


if __name__ == "__main__":
    main()
