"""Whole-process start-up: the command lines with a cold and a warm compilation cache.

    python benchmarks/startup.py [--repeat 3]

Each row is a fresh process, timed from outside (wall seconds, median of `--repeat`):
importing difftrace and fitting; `difftrace render` of the three-spheres scene file;
`fitting fit` of data_synthetic/three_spheres (20 parameters, float64), its solve time
as the fit reports it beside. "cold": a new, empty cache folder (the first run on a
machine); "warm": the same folder again (a later run of the same shapes); "off":
`--no-cache`. The cache keeps XLA's compiled programs; what a warm run still spends is
the import, Python's tracing and lowering of each program, and the work itself.
"""

import argparse
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "data_synthetic", "three_spheres.json")
TARGET = os.path.join(ROOT, "data_synthetic", "three_spheres.npy")


def timed(args, cache):
    env = dict(os.environ, DIFFTRACE_CACHE_DIR=cache)
    env.pop("DIFFTRACE_NO_CACHE", None)
    t0 = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed: {r.stderr.strip().splitlines()[-1:]}")
    run = re.search(r"run ([0-9.]+) ms", r.stdout)
    return wall, (float(run.group(1)) / 1e3 if run else float("nan"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    render_out = os.path.join(tempfile.mkdtemp(), "x.png")
    commands = {
        "import difftrace, fitting": [py, "-c", "import difftrace, fitting"],
        "difftrace render (256x256)": [py, "-m", "difftrace", "render", os.path.join(ROOT, "difftrace", "scenes",
                                                                              "three_spheres.json"), "-o", render_out],
        "fitting fit (three_spheres)": [py, "-m", "fitting", "fit", SCENE, TARGET, "--quiet"],
    }
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; wall seconds, median of "
          f"{args.repeat} fresh processes\n")
    print("| command | cache | wall s | solve s |")
    print("|---|---|---:|---:|")
    out = {}
    for name, cmd in commands.items():
        modes = ("off",) if name.startswith("import") else ("cold", "warm", "off")
        for mode in modes:
            walls, solves = [], []
            for _ in range(args.repeat):
                cache = tempfile.mkdtemp(prefix="difftrace-cache-")
                full = cmd + (["--no-cache"] if mode == "off" and not name.startswith("import") else [])
                if mode == "warm":
                    timed(full, cache)  # fill it
                w, s = timed(full, cache)
                walls.append(w)
                solves.append(s)
            out[(name, mode)] = statistics.median(walls), statistics.median(solves)
            w, s = out[(name, mode)]
            print(f"| {name} | {mode if not name.startswith('import') else '-'} | {w:.2f} | "
                  f"{'' if s != s else f'{s:.3f}'} |")
    imp = out[("import difftrace, fitting", "off")][0]
    warm, solve = out[("fitting fit (three_spheres)", "warm")]
    print(f"\nwarm `fitting fit`: {warm:.2f} s = {warm / (imp + solve):.2f} x (import {imp:.2f} s + solve "
          f"{solve:.3f} s)")


if __name__ == "__main__":
    main()
