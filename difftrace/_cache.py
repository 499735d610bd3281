"""JAX's persistent compilation cache for difftrace's programs, as the command lines use it.

A fresh process compiles every program it runs (a fit: a dozen, seconds on a small
CPU). JAX can keep compiled programs on disk and read them back in a later process with
the same JAX, the same device and the same shapes. The `difftrace` and `fitting`
commands turn it on in a user cache folder; library code opts in with
`use_compilation_cache()` (or sets JAX's own options). What it cannot keep: the Python
tracing before compilation, and programs with host callbacks.
"""

import os

__all__ = ["use_compilation_cache", "cache_folder"]


def cache_folder() -> str:
    """Where the command lines keep compiled programs: ``$DIFFTRACE_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/difftrace/jax``, else ``~/.cache/difftrace/jax``."""
    given = os.environ.get("DIFFTRACE_CACHE_DIR")
    if given:
        return given
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "difftrace", "jax")


def use_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache in `path` (default `cache_folder()`),
    keeping every program whatever its compile time or size. Returns the folder, or
    None where it was not turned on: ``DIFFTRACE_NO_CACHE=1`` is set, or the folder
    cannot be made or written (then nothing changes). Call it before the first
    compilation; it holds for the whole process."""
    import jax

    if os.environ.get("DIFFTRACE_NO_CACHE", "") not in ("", "0"):
        return None
    path = cache_folder() if path is None else path
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
