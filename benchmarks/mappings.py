"""How many memory mappings compiled programs hold (prints a markdown table).

    python benchmarks/mappings.py [--size 128] [--sweep N [--no-release]]

Each program XLA compiles for the CPU lives in memory mappings of its own while a cache
keeps it, and Linux allows a process ``vm.max_map_count`` of them; past it a compile
crashes the process (`difftrace._release` releases the programs before that). In one
fresh process, per step: the programs compiled (JAX's compile events) and the mappings
the process gained, then what `difftrace.clear_caches()` gives back. Linux only.

`--sweep N`: then N fits of three_spheres, each at its own size (16x16, 17x17, ...), as
a sweep in research code would run them, printing the mappings every 10 fits and each
release. `--no-release` turns the release off, to show what it prevents: the process
dies of a segmentation fault inside XLA once the mappings reach the limit.
"""

import argparse
import platform
import warnings

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from difftrace import _release  # noqa: E402
from difftrace._release import map_limit, mappings  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--sweep", type=int, default=0, help="then this many fits, each at its own size")
    ap.add_argument("--no-release", action="store_true", help="the sweep without the release (crashes)")
    args = ap.parse_args()
    size = args.size
    if mappings() is None:
        raise SystemExit("mappings.py: no /proc/self/maps here (Linux only)")
    print(f"# mappings: jax {jax.__version__}, {platform.machine()}, vm.max_map_count = {map_limit()}\n")
    print("| step | programs compiled | mappings gained | mappings a program |")
    print("|---|---:|---:|---:|")
    start = mappings()

    def row(name, work):
        m, c = mappings(), _release._state["compiles"]
        work()
        dm, dc = mappings() - m, _release._state["compiles"] - c
        print(f"| {name} | {dc} | {dm} | {dm / dc if dc else float('nan'):.0f} |")

    one = dt.example_scene("one_sphere", size=size, dtype=jnp.float64)
    three = dt.example_scene("three_spheres", size=size, dtype=jnp.float64)
    row(f"first render, one_sphere {size}x{size}", lambda: dt.render(one).block_until_ready())
    row(f"first render, three_spheres {size}x{size}", lambda: dt.render(three).block_until_ready())
    target = np.asarray(dt.render(three))
    guess = three.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(three.objects))
    row("first fit of three_spheres (20 parameters)", lambda: fitting.fit(guess, target))
    row("the same fit again", lambda: fitting.fit(guess, target))
    other = dt.example_scene("three_spheres", size=size + 1, dtype=jnp.float64)
    other_target = np.asarray(dt.render(other))
    other_guess = other.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(other.objects))
    row(f"a fit at {size + 1}x{size + 1} (its own programs)", lambda: fitting.fit(other_guess, other_target))
    held = mappings() - start
    dt.clear_caches()
    print(
        f"\nheld after these steps: {held} mappings; after `difftrace.clear_caches()`: {mappings() - start}"
    )
    if args.sweep:
        sweep(args.sweep, release=not args.no_release)


def sweep(n: int, release: bool):
    """`n` fits of three_spheres at sizes 16, 17, ...: mappings every 10 fits, releases."""
    if not release:
        _release.FRACTION = float("inf")
    print(f"\n## {n} fits, each at its own size, the release {'on' if release else 'OFF'}\n")
    print("| fits | size | mappings | releases so far |")
    print("|---:|---:|---:|---:|")
    releases, peak = 0, 0
    for k in range(n):
        s = dt.example_scene("three_spheres", size=16 + k, dtype=jnp.float64)
        target = np.asarray(dt.render(s))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            fitting.fit(s.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(s.objects)), target)
        releases += sum("vm.max_map_count" in str(w.message) for w in caught)
        peak = max(peak, mappings())
        if (k + 1) % 10 == 0 or k + 1 == n:
            print(f"| {k + 1} | {16 + k} | {mappings()} | {releases} |", flush=True)
    print(f"\nmost mappings after a fit: {peak}")


if __name__ == "__main__":
    main()
