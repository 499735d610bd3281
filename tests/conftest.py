import faulthandler
import functools
import os
import re
import shutil
import tempfile

# numpy's BLAS (OpenBLAS) keeps its threads spinning after a product; on 2 cores they
# take the CPU from the next XLA program (a fit's solve ran 1.7x slower after one np.dot
# of 200,000 values). The workers, which import numpy after this runs in pytest's main
# process, and the tests' subprocesses use one BLAS thread.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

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


@pytest.fixture(autouse=True)
def _quick_solves(request, monkeypatch):
    """The fits' programs compiled quickly: as the command lines compile them
    (`fitting._compile.quick_solves`: XLA's older loop emitter), and with LLVM's
    optimisation off (`_UNOPTIMISED`), for every program the fitting drivers compile
    (`fitting._compile.CompileCache` and `solve_jit`: starts, solves, the report's
    statistics and profiles, and the texture fits' programs). Most of the suite's time is compiling, and a fit's solve is its largest
    program: a first fit of a random 64x64 scene compiles in 1.5 s so, 3.2 s as the
    command lines compile it; its results are the same to rounding (7e-15 relative), its
    steps about 3x slower, which the suite's small images do not feel. Rendering and
    shading programs keep the library's options (their images are compared bit for bit).
    The library's own options are what every subprocess of the suite compiles (the
    README's and the docs' code, the examples, the fresh-process tests) and what a test
    marked `library_options` compiles."""
    if request.node.get_closest_marker("library_options"):
        yield
        return
    from fitting import _compile

    monkeypatch.setattr(_compile, "quick_options", _suite_options)
    with _compile.quick_solves():
        yield


_UNOPTIMISED = {"xla_backend_optimization_level": 0}


@functools.cache
def _suite_options() -> dict:
    """The options of the fitting drivers' programs in the suite (see `_quick_solves`):
    `_UNOPTIMISED` where this XLA knows it."""
    from difftrace import _xla

    return {**_xla.quick_options(), **_xla._known(_UNOPTIMISED)}


_checked = [0]  # JAX's compile count at the last count of the mappings (`_room_for_programs`)


@pytest.fixture(autouse=True)
def _room_for_programs():
    """Compiled programs released between tests where a worker's memory mappings have
    passed 40% of the kernel's limit. difftrace releases them itself past 50%
    (`difftrace._release`), with a warning, inside whichever test's compile crosses it:
    in a test that compares a command line's output line by line, that warning is a line
    the test did not expect. Counted once every `CHECK_EVERY` compiles, as the library
    counts them."""
    from difftrace import _release

    if _release._state["compiles"] - _checked[0] >= _release.CHECK_EVERY:
        _checked[0] = _release._state["compiles"]
        held, limit = _release.mappings(), _release.map_limit()
        if held and limit and held > 0.4 * limit:
            _release.clear_caches()
    yield


# A worker killed by a fatal signal (a crash in native code) is reported by pytest-xdist
# as "worker crashed" and nothing else in the report; its fatal-error dump (every thread's
# Python stack) goes to a file of its own in this folder, and the report of the test it
# was running shows it (`pytest_handlecrashitem`), the crashing thread's frames last.
_faults = None
if "DIFFTRACE_TEST_FAULTS" not in os.environ:
    _faults = os.environ["DIFFTRACE_TEST_FAULTS"] = tempfile.mkdtemp(prefix="difftrace-tests-faults-")
_dump = []  # the open dump file (faulthandler writes to its descriptor)


@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    worker = getattr(config, "workerinput", {}).get("workerid")
    if worker:
        _dump.append(open(os.path.join(os.environ["DIFFTRACE_TEST_FAULTS"], f"{worker}.txt"), "w"))
        faulthandler.enable(file=_dump[-1], all_threads=True)


_HARNESS = r"/(_pytest|pluggy|xdist|execnet)/"


def fatal_summary(text: str) -> str:
    """A fatal-error dump with the thread that crashed last, its frames in traceback
    order (most recent call last, the test harness's left out), and each other thread's
    innermost frame."""
    head, *blocks = re.split(r"\n(?=(?:Current thread|Thread) 0x)", text.strip())
    others, current = [], []
    for block in blocks:
        title, *frames = block.strip().splitlines()
        frames = [f for f in frames if f.startswith("  File") and not re.search(_HARNESS, f)]
        if title.startswith("Current thread"):
            current = [title.replace("most recent call first", "most recent call last")] + frames[::-1]
        elif not title.startswith("Extension modules"):
            others.append(f"{title.split(' (')[0]}: {frames[0].strip() if frames else '<no Python frame>'}")
    return "\n".join([head.splitlines()[0], *others, *(current or ["(no Python frame in the crashing thread)"])])


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    path = os.path.join(os.environ["DIFFTRACE_TEST_FAULTS"], f"{report.node.gateway.id}.txt")
    if os.path.exists(path) and os.path.getsize(path):
        with open(path) as f:
            report.longrepr = f"{report.longrepr}\n{fatal_summary(f.read())}"


def pytest_unconfigure(config):
    """The process that made the run's folders removes them at the end."""
    if not hasattr(config, "workerinput"):
        for folder in (_made, _faults):
            if folder is not None:
                shutil.rmtree(folder, ignore_errors=True)
