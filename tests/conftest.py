import os

import jax

jax.config.update("jax_enable_x64", True)
# The command lines, called in-process by tests, would turn on JAX's persistent
# compilation cache in the user's home for the whole test process; tests of the cache
# run the commands in subprocesses with their own folder.
os.environ["DIFFTRACE_NO_CACHE"] = "1"
