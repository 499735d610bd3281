"""The XLA options a program is compiled with where its speed does not depend on them.

On the CPU, XLA's older loop emitter compiles a fused loop in about half the time of
its newer one and runs the geometry pass's loops as fast, but shading's exponentials
about four times slower at 1024x1024 and a fit's steps (shading derivatives) about
1.3x slower (`benchmarks/startup.py` counts a fit's compile time,
`benchmarks/profile_render.py` times each program, `benchmarks/fit_speed.py` the
steps). The geometry pass, a fit report's statistics and small host-side helpers are
compiled with `quick_options`; shading keeps XLA's defaults, and so do a fit's start and
solve outside the command lines (`fitting._compile.quick_solves`). On a GPU the option
does nothing.
"""

import functools

import jax
import numpy as np

__all__ = ["quick_jit", "quick_options"]

_QUICK = {"xla_cpu_use_fusion_emitters": False}

try:
    from jax._src.config import eager_constant_folding as _folding
    from jax._src.core import EvalTrace as _EvalTrace, trace_ctx as _trace_ctx
except ImportError:  # a JAX without them: XLA's defaults everywhere
    _EvalTrace = None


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


@functools.cache
def quick_options() -> dict:
    """`_QUICK` where this XLA knows those options (a release that has dropped one
    rejects the compile: then XLA's defaults, ``{}``). Asked once, on first use (not at
    import: the backend is not started before a program is)."""
    try:
        jax.jit(_probe, compiler_options=_QUICK).lower(np.float32(0)).compile()
    except jax.errors.JaxRuntimeError:
        return {}
    return dict(_QUICK)


def quick_jit(fn=None, **jit_kwargs):
    """`jax.jit`, with `quick_options` where the call compiles a program of its own
    (`_compiled_alone`); inside another program's trace it is inlined there, compiled
    with that one's options (JAX refuses options on a nested jit)."""
    if fn is None:
        return functools.partial(quick_jit, **jit_kwargs)
    plain, made = jax.jit(fn, **jit_kwargs), []

    @functools.wraps(fn)
    def program(*args, **kwargs):
        if not _compiled_alone((args, kwargs)):
            return plain(*args, **kwargs)
        if not made:
            made.append(jax.jit(fn, compiler_options=quick_options(), **jit_kwargs))
        return made[0](*args, **kwargs)

    return program
