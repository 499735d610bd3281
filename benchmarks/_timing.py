"""Timing helpers shared by the benchmark scripts (never used by tests)."""

import statistics
import time

import jax


def block(x):
    return jax.block_until_ready(x)


def timeit(f, *args, repeat=20, min_time=0.2):
    """(first-call seconds, median steady-state seconds) of `f(*args)`."""
    t0 = time.perf_counter()
    block(f(*args))
    first = time.perf_counter() - t0
    times = []
    start = time.perf_counter()
    while len(times) < repeat or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        block(f(*args))
        times.append(time.perf_counter() - t0)
        if len(times) > 2000:
            break
    times.sort()
    return first, times[len(times) // 2]


def alternating(fns, rounds=5, repeat=10, min_time=0.05):
    """Median steady-state seconds of each of `fns`, over `rounds` rounds that time them
    in turn (a change in the machine's load reaches all of them); compile first."""
    for f in fns:
        block(f())
    times = [[timeit(f, repeat=repeat, min_time=min_time)[1] for f in fns] for _ in range(rounds)]
    return [statistics.median(r[i] for r in times) for i in range(len(fns))]


def ms(x):
    return f"{1e3 * x:8.2f}"
