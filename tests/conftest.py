import os
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
# The command lines, called in-process by tests, would turn on JAX's persistent
# compilation cache in the user's home for the whole test process; tests of the cache
# run the commands in subprocesses with their own folder.
os.environ["DIFFTRACE_NO_CACHE"] = "1"

# Much of the suite's time is XLA compiling, and the two workers and the scripts run as
# subprocesses compile many of the same programs. They share one JAX compilation cache,
# made for this run (the first import of this file, in pytest's main process, names it;
# the workers and the subprocesses inherit it). Tests of compiling and of the cache run
# their subprocesses without any JAX_ variable.
_made = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _made = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="difftrace-tests-jax-")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    """The process that made the run's cache folder removes it at the end."""
    if _made is not None and not hasattr(config, "workerinput"):
        shutil.rmtree(_made, ignore_errors=True)
