"""Keep freed memory in the process (glibc), so XLA's CPU outputs skip page faults.

glibc's malloc serves large blocks (above 128 KiB, adaptively up to 32 MiB) with fresh
``mmap`` pages and returns them to the kernel on ``free``. XLA on the CPU allocates its
output buffers anew on every call, so every call of a compiled function whose outputs
are megabytes pays a page fault per 4 KiB it writes. Measured here: a program writing
four 65536 x 3 float32 arrays took 0.98 ms by default and 0.29 ms with freed memory kept;
the primary rays of a 256 x 256 image 1.13 ms against 0.41 ms.

`keep_freed_memory()` raises glibc's mmap and trim thresholds (``mallopt``) for the
whole process. The cost is that memory freed by the process stays reserved for its
later allocations instead of going back to the kernel. The difftrace and fitting
commands and the benchmarks call it; library users opt in.
"""

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Serve allocations below `threshold_bytes` from the heap and keep freed memory:
    an opt-in for scripts that render or fit repeatedly on the CPU.

    It changes the allocator of the whole process (glibc's ``mallopt``), not only
    difftrace's: every later allocation below the threshold comes from the heap, and
    memory the process frees stays reserved for it instead of going back to the system
    (the resident size stays at its peak). In exchange, XLA's CPU programs skip the page
    faults of fresh output buffers (a 256 x 256 render's primary rays: 1.13 ms against
    0.41 ms). difftrace never calls it on import; its command lines and benchmarks do.
    Returns True where applied (Linux with glibc), False elsewhere (a no-op).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, min(int(threshold_bytes), 2**31 - 1)) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    return bool(ok)
