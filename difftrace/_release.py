"""Compiled programs released before the process runs out of memory mappings.

Every program XLA compiles for the CPU (or loads from the persistent cache) lives in
memory mappings of its own (16 to 96 a program in `benchmarks/mappings.py`; a fit of a
new size, some 500) for as long as a cache holds it: JAX keeps the programs of every
jitted function it has run, difftrace and fitting keep theirs
(`fitting._compile.CompileCache`). Linux allows a process ``vm.max_map_count`` mappings
(65530 by default); past it, the next compile cannot map its code and the process dies
of a segmentation fault inside XLA. A sweep gets there: three_spheres fitted at 100
sizes in one process (`benchmarks/mappings.py --sweep`), a long property search, a long
test run (a worker of this project's suite held 32,000 mappings after two of its
modules).

`maybe_release` is called where difftrace runs a program outside any trace (and where
fitting compiles one). After every `CHECK_EVERY` compiles it counts the process's
mappings; past `FRACTION` of the limit it releases every compiled program JAX and
difftrace hold (`clear_caches`), with a warning: they compile again when next used.
Where a release frees little (the caller's own references keep programs alive), the
next one waits until the mappings have grown by `AGAIN` of the limit. Elsewhere than
Linux (no ``/proc``) nothing is counted.
"""

import gc
import threading
import warnings
import weakref

import jax

from ._xla import outside_transformations

__all__ = ["clear_caches", "maybe_release", "register"]

#: Programs compiled between two counts of the process's memory mappings.
CHECK_EVERY = 64
#: A release when the mappings exceed this fraction of ``vm.max_map_count``.
FRACTION = 0.5
#: After a release that left many mappings, the growth (a fraction of the limit) that
#: calls for the next.
AGAIN = 0.1

_EVENT = "/jax/core/compile/backend_compile_duration"  # JAX's event after each compile or cache load
_caches: "weakref.WeakSet" = weakref.WeakSet()
_lock = threading.Lock()
_state = {"compiles": 0, "checked": 0, "left": 0}


def register(cache):
    """Have `clear_caches` empty `cache` (anything with a ``clear()`` method, held weakly)."""
    _caches.add(cache)
    return cache


def clear_caches() -> None:
    """Release every compiled program JAX, difftrace and fitting hold in this process
    (`jax.clear_caches` and the fitting drivers' caches); each compiles again when next
    used. The results of renders and fits are unchanged."""
    for cache in list(_caches):
        cache.clear()
    jax.clear_caches()
    gc.collect()


def _count(event: str, duration: float, **kwargs) -> None:
    if event == _EVENT:
        _state["compiles"] += 1


def mappings() -> int | None:
    """The process's memory mappings (None where ``/proc/self/maps`` cannot be read)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return None


def map_limit() -> int | None:
    """The kernel's limit on a process's memory mappings, ``vm.max_map_count`` (None
    where it cannot be read)."""
    try:
        with open("/proc/sys/vm/max_map_count", "rb") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def maybe_release() -> bool:
    """`clear_caches`, with a warning, where the mappings counted now are past the
    limits above (counted once every `CHECK_EVERY` compiles, and only outside every
    transformation (`difftrace._xla.outside_transformations`): the caches emptied inside
    a trace would include the entry JAX is about to fill for it). Whether it released."""
    if _state["compiles"] - _state["checked"] < CHECK_EVERY or not outside_transformations():
        return False
    with _lock:
        _state["checked"] = _state["compiles"]
        held, limit = mappings(), map_limit()
        if held is None or not limit or held <= max(FRACTION * limit, _state["left"] + AGAIN * limit):
            return False
        clear_caches()
        left = mappings() or 0
        _state["left"] = left
    warnings.warn(
        f"this process held {held} memory mappings, {held / limit:.0%} of the kernel's limit "
        f"(vm.max_map_count = {limit}), most of them compiled programs; difftrace released the "
        f"programs JAX and difftrace keep ({left} mappings now) before a compile past the limit "
        "could crash the process. They compile again when next used; results are unchanged. "
        "`difftrace.clear_caches()` does this by hand.",
        RuntimeWarning,
        stacklevel=3,
    )
    return True


jax.monitoring.register_event_duration_secs_listener(_count)
