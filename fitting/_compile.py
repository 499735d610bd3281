"""The drivers' compiled programs, kept per (what, argument structure and shapes): a
second fit of the same kind of problem compiles nothing. Bounded: the least recently
used program goes once `MAX_PROGRAMS` are kept (a long session fitting many sizes
would otherwise hold every executable it ever built).

The start and the solve are compiled with XLA's defaults: with `quick_options` their
shading derivatives run about 1.3x slower (`benchmarks/fit_speed.py`), for about 0.5 s
less compiling. Inside `quick_solves` (the command lines: one fit a process, where
compiling is most of the time) they are compiled quickly too."""

import collections
import contextlib
import functools

import equinox as eqx

from difftrace._release import maybe_release, register
from difftrace._xla import _compiled_alone, quick_options

__all__ = ["CompileCache", "MAX_PROGRAMS", "quick_solves", "once_jit", "solve_jit", "solve_options"]

MAX_PROGRAMS = 64


class CompileCache:
    """A least-recently-used map from a key to a compiled program."""

    def __init__(self, size: int = MAX_PROGRAMS):
        self.size = size
        self._programs: collections.OrderedDict = collections.OrderedDict()
        register(self)  # emptied by `difftrace.clear_caches`

    def get(self, key, build):
        """The program for `key`, built by ``build()`` where it is not kept."""
        program = self._programs.get(key)
        if program is None:
            maybe_release()
            program = build()
            self._programs[key] = program
            if len(self._programs) > self.size:
                self._programs.popitem(last=False)
        else:
            self._programs.move_to_end(key)
        return program

    def compiled(self, key, lower, *, quick: bool = False):
        """The program for `key`: ``lower()`` (a `jax.stages.Lowered`) compiled where it
        is not kept, with `quick_options` where `quick` (programs as fast with them),
        else with `solve_options()`; the options are part of the key."""
        options = quick_options() if quick else solve_options()
        return self.get(key + (bool(options),), lambda: lower().compile(compiler_options=options))

    def clear(self) -> None:
        self._programs.clear()

    def __len__(self) -> int:
        return len(self._programs)


_quick = [False]


@contextlib.contextmanager
def quick_solves():
    """Inside: the drivers' start and solve programs are compiled with `quick_options`."""
    before = _quick[0]
    _quick[0] = True
    try:
        yield
    finally:
        _quick[0] = before


def solve_options() -> dict | None:
    """The compile options of a start or solve program now (see `quick_solves`)."""
    return quick_options() if _quick[0] else None


def solve_jit(fn):
    """`eqx.filter_jit` of `fn`, compiled with `solve_options()` as they are at the call
    (XLA's defaults outside `quick_solves`) where the call compiles a program of its own;
    inside another program's trace it is inlined there. For drivers that keep their
    programs in `filter_jit`'s cache rather than a `CompileCache` (`fit_texture`'s)."""
    return _filter_jit_with(solve_options, fn)


def once_jit(fn):
    """`solve_jit` with `quick_options` always: for the programs a fit runs once, one
    pass each (a texture fit's columns of J, its pixels that see a texel, a gradient,
    the check of its es error bars), whose compile is most of their time
    (`benchmarks/texture_fit.py --quick --only fits`: a first call 5.0 s against 6.9 s
    with XLA's defaults, its error map's first call 1.28 s against 1.56 s, steady
    times the same). The conjugate-gradient solves of the standard errors keep
    `solve_jit`: with these options a 64x64 fit's error map ran 1.5x slower."""
    return _filter_jit_with(lambda: quick_options(), fn)  # (looked up at the call: the suite replaces it)


def _filter_jit_with(options_now, fn):
    plain, made = eqx.filter_jit(fn), {}

    @functools.wraps(fn)
    def program(*args, **kwargs):
        options = options_now()
        if not options or not _compiled_alone((args, kwargs)):
            return plain(*args, **kwargs)
        key = tuple(sorted(options.items()))
        if key not in made:
            made[key] = eqx.filter_jit(fn, compiler_options=options)
        return made[key](*args, **kwargs)

    return program
