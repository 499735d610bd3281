"""The XLA options a program is compiled with where its speed does not depend on them.

On the CPU, XLA's older loop emitter compiles a fused loop in about half the time of
its newer one and runs the geometry pass's loops as fast, but shading's exponentials
about four times slower at 1024x1024 and a fit's steps (shading derivatives) about
1.3x slower (`benchmarks/startup.py` counts a fit's compile time,
`benchmarks/profile_render.py` times each program, `benchmarks/fit_speed.py` the
steps). The geometry pass, a fit report's statistics and small host-side helpers are
compiled with `quick_options`; a fit's start and solve keep XLA's defaults outside the
command lines (`fitting._compile.quick_solves`).

Shading programs are compiled with `shading_options`: no library fusions (XLA hands an
antialiased render's box filter to YNNPACK as a reduction of its own, over per-sample
values it must first store; without, the filter is one loop with the equation), and
on a CPU with AVX-512, 512-bit vectors where XLA prefers 256-bit ones by default. The
images are the same to rounding (bit for bit with one sample a pixel); the shading
pass ran faster (`benchmarks/render_speed.py`: `XLA options` against its own), while
the geometry pass's loops and a fit's steps (whose products YNNPACK runs) measured no
faster with them, so they keep XLA's choices. On a GPU the options do nothing.
"""

import functools

import jax
import numpy as np

__all__ = ["quick_jit", "quick_options", "shading_jit", "shading_options"]

_QUICK = {"xla_cpu_use_fusion_emitters": False}
_NO_LIBRARY_FUSIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
_WIDE = {"xla_cpu_prefer_vector_width": 512}

try:
    from jax._src.config import eager_constant_folding as _folding
    from jax._src.core import EvalTrace as _EvalTrace, trace_ctx as _trace_ctx
except ImportError:  # a JAX without them: XLA's defaults everywhere
    _EvalTrace = None


def outside_transformations() -> bool:
    """No transformation is under way: not even the concrete work that
    `jax.ensure_compile_time_eval` runs inside another program's trace."""
    return _EvalTrace is not None and isinstance(_trace_ctx.trace, _EvalTrace) and not _folding.value


def _compiled_alone(args) -> bool:
    """Whether a program called now on `args` is compiled as a program of its own:
    outside every transformation, or on concrete arguments inside
    `jax.ensure_compile_time_eval` (the geometry pass of a concrete scene under
    `jax.grad` or `jax.vmap`)."""
    if _EvalTrace is None:
        return False
    if isinstance(_trace_ctx.trace, _EvalTrace):
        return True
    return bool(_folding.value) and not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args))


def _probe(x):
    return x


def _known(options: dict) -> dict:
    """`options` where this XLA knows them (a release that has dropped one rejects the
    compile: then XLA's defaults, ``{}``)."""
    try:
        jax.jit(_probe, compiler_options=options).lower(np.float32(0)).compile()
    except jax.errors.JaxRuntimeError:
        return {}
    return dict(options)


def _each_known(options: dict) -> dict:
    """Those of `options` that this XLA knows: all of them, asked at once, or else each
    asked on its own."""
    whole = _known(options)
    if whole or len(options) < 2:
        return whole
    return {k: v for k, v in options.items() if _known({k: v})}


def _cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux's ``/proc/cpuinfo``; empty elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@functools.cache
def quick_options() -> dict:
    """`_QUICK` where this XLA knows those options. Asked once, on first use (not at
    import: the backend is not started before a program is)."""
    return _known(_QUICK)


@functools.cache
def shading_options() -> dict:
    """`_NO_LIBRARY_FUSIONS`, and `_WIDE` on a CPU with AVX-512 (``avx512f``; on one
    without 512-bit registers wider vectors are split in two), each where this XLA
    knows it. Asked once, on first use."""
    wide = _WIDE if "avx512f" in _cpu_flags() else {}
    return _each_known({**_NO_LIBRARY_FUSIONS, **wide})


def _options_jit(options, fn, jit_kwargs):
    """`jax.jit` of `fn`, with ``options()`` where the call compiles a program of its
    own (`_compiled_alone`); inside another program's trace it is inlined there,
    compiled with that one's options (JAX refuses options on a nested jit)."""
    plain, made = jax.jit(fn, **jit_kwargs), []

    @functools.wraps(fn)
    def program(*args, **kwargs):
        if not _compiled_alone((args, kwargs)):
            return plain(*args, **kwargs)
        if not made:
            made.append(jax.jit(fn, compiler_options=options(), **jit_kwargs))
        return made[0](*args, **kwargs)

    return program


def quick_jit(fn=None, **jit_kwargs):
    """`jax.jit`, with `quick_options` where the call compiles a program of its own."""
    if fn is None:
        return functools.partial(quick_jit, **jit_kwargs)
    return _options_jit(quick_options, fn, jit_kwargs)


def shading_jit(fn=None, **jit_kwargs):
    """`jax.jit`, with `shading_options` where the call compiles a program of its own."""
    if fn is None:
        return functools.partial(shading_jit, **jit_kwargs)
    return _options_jit(shading_options, fn, jit_kwargs)
