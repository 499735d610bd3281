"""Timing helpers shared by the benchmark scripts (never used by tests)."""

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


def ms(x):
    return f"{1e3 * x:8.2f}"
