"""Whole-process start-up: the command lines with a cold and a warm compilation cache.

    python benchmarks/startup.py [--repeat 3]

Each row is a fresh process, timed from outside (wall seconds, median of `--repeat`):
importing difftrace and fitting; `difftrace render` of the three-spheres scene file;
`fitting fit` of data_synthetic/three_spheres (20 parameters, float64), its solve time
as the fit reports it beside. "cold": a new, empty cache folder (the first run on a
machine); "warm": the same folder again (a later run of the same shapes); "off":
`--no-cache`. The cache keeps XLA's compiled programs; what a warm run still spends is
the import, Python's tracing and lowering of each program, and the work itself.

A second table counts what a cold `fitting fit` compiles (a fresh process with the
cache off, JAX's own compile events): the programs, the seconds XLA spent compiling
them, the seconds spent tracing and lowering them, and the largest programs by name.
"""

import argparse
import collections
import importlib.metadata
import json
import logging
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


def _count_child(argv):
    """In this process: run `fitting fit argv` with the cache off and print, as JSON, the
    compile events JAX reports (seconds per kind of event, and per program name)."""
    import jax
    from jax import monitoring

    seconds = collections.defaultdict(float)
    counts = collections.Counter()
    named = []

    def listen(event, duration, **_):
        seconds[event] += duration
        counts[event] += 1

    class Names(logging.Handler):
        def emit(self, record):
            m = re.search(r"Finished XLA compilation of (.+) in ([0-9.e-]+) s", record.getMessage())
            if m:
                named.append((m.group(1), float(m.group(2))))

    monitoring.register_event_duration_secs_listener(listen)
    jax.config.update("jax_log_compiles", True)
    handler = Names()
    logging.getLogger("jax").addHandler(handler)
    from fitting._cli import main as fitting_main

    code = fitting_main(["fit", *argv, "--quiet", "--no-cache"])
    out = {
        "code": code,
        "programs": counts["/jax/core/compile/backend_compile_duration"],
        "compile_s": seconds["/jax/core/compile/backend_compile_duration"],
        "trace_s": seconds["/jax/core/compile/jaxpr_trace_duration"],
        "lower_s": seconds["/jax/core/compile/jaxpr_to_mlir_module_duration"],
        "named": sorted(named, key=lambda kv: -kv[1]),
    }
    print("COUNT " + json.dumps(out))


def count_programs(py):
    """What a cold `fitting fit` of the three-sphere scene compiles (see `_count_child`)."""
    r = subprocess.run(
        [py, os.path.abspath(__file__), "--count-child", SCENE, TARGET],
        capture_output=True, text=True, cwd=ROOT, env={k: v for k, v in os.environ.items() if k != "JAX_LOG_COMPILES"},
    )
    line = [x for x in r.stdout.splitlines() if x.startswith("COUNT ")]
    if r.returncode != 0 or not line:
        raise SystemExit(f"counting failed: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(line[0][6:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--count-child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.count_child:
        _count_child(args.count_child)
        return
    with tempfile.TemporaryDirectory(prefix="difftrace-startup-") as scratch:
        _measure(args, scratch)


def _measure(args, scratch):
    """The tables; every cache folder and the rendered image live in `scratch`, removed afterwards."""
    py = sys.executable
    render_out = os.path.join(scratch, "x.png")
    commands = {
        "import difftrace, fitting": [py, "-c", "import difftrace, fitting"],
        "difftrace render (256x256)": [py, "-m", "difftrace", "render", os.path.join(ROOT, "difftrace", "scenes",
                                                                              "three_spheres.json"), "-o", render_out],
        "fitting fit (three_spheres)": [py, "-m", "fitting", "fit", SCENE, TARGET, "--quiet"],
    }
    versions = ", ".join(f"{m} {importlib.metadata.version(m)}" for m in ("jax", "jaxlib", "ml_dtypes", "numpy"))
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; {versions}; wall seconds, "
          f"median of {args.repeat} fresh processes\n")
    print("| command | cache | wall s | solve s |")
    print("|---|---|---:|---:|")
    out = {}
    for name, cmd in commands.items():
        modes = ("off",) if name.startswith("import") else ("cold", "warm", "off")
        for mode in modes:
            walls, solves = [], []
            for _ in range(args.repeat):
                cache = tempfile.mkdtemp(prefix="cache-", dir=scratch)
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
    c = count_programs(py)
    print("\nWhat a cold `fitting fit` (three_spheres) compiles:\n")
    print("| programs | XLA compile s | tracing s | lowering s |")
    print("|---:|---:|---:|---:|")
    print(f"| {c['programs']} | {c['compile_s']:.2f} | {c['trace_s']:.2f} | {c['lower_s']:.2f} |")
    print("\n| largest programs | compile s |")
    print("|---|---:|")
    for name, sec in c["named"][:8]:
        print(f"| {name} | {sec:.2f} |")


if __name__ == "__main__":
    main()
