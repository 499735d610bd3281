"""How the geometry pass's programs run under JAX's transformations.

Under `jax.grad` (or `vmap`, `jacfwd`) of something the geometry pass does not read, its
programs run as plain calls on concrete numbers; the geometry itself is held (no
derivative through hits, normals or visibility); under an outer `jax.jit` the inlined
programs' key outputs are stored so that XLA keeps them apart.
"""

import functools

import jax
import jax.numpy as jnp

from ._ops import materialise
from ._scene import SHADING_FIELDS
from ._xla import quick_jit

__all__: list[str] = []


@functools.cache
def _roles(treedef) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """Per leaf of a scene with structure `treedef`: whether only shading reads it (a
    material, a light's intensity, the ambient light, the background), and whether it
    places a light (a position or a direction); the other leaves are the geometry
    (the camera, the objects' shapes)."""
    names = [
        [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        for path, _ in jax.tree_util.tree_flatten_with_path(
            jax.tree.unflatten(treedef, range(treedef.num_leaves))
        )[0]
    ]
    shading = tuple(any(f in p for f in SHADING_FIELDS) or p[0] in ("ambient", "background") for p in names)
    placing = tuple(p[0] == "lights" and p[-1] in ("position", "direction") for p in names)
    return shading, placing


_stand_ins: dict = {}  # concrete zeros per (shape, dtype), see `_inputs`


def _stand_in(x):
    key = (x.shape, x.dtype)  # a scene's leaves are never weakly typed (`_scene`)
    if key not in _stand_ins:
        with jax.ensure_compile_time_eval():  # concrete even while tracing
            _stand_ins[key] = jnp.zeros(x.shape, x.dtype)
    return _stand_ins[key]


@quick_jit
def _hold(leaves):
    return [jax.lax.stop_gradient(x) for x in leaves]


def _inputs(flat):
    """The scene's leaves as the geometry programs take them: (for the nearest hit, the
    surface and the shadow rays; for the lighting).

    The geometry pass is held: hit points, normals and visibility carry no derivative,
    so a traced camera or object shape is taken by value (`stop_gradient`, one call for
    all of them). Only the lighting takes the lights' placement as given (its smooth
    part: N.L and R.E). A traced leaf that only shading reads is replaced by a stand-in
    of its type: these programs never read it, and given a tracer a transformation
    would take them in all the same (under `jax.grad` of a material: a linearisation
    of each, where the geometry pass itself runs in about 1 ms).
    """
    leaves, treedef = flat
    traced = [isinstance(x, jax.core.Tracer) for x in leaves]
    if not any(traced):
        return flat, flat
    shading, placing = _roles(treedef)
    hold = [i for i, t in enumerate(traced) if t and not shading[i]]
    held = dict(zip(hold, _hold([leaves[i] for i in hold])))
    geometry, lighting = list(leaves), list(leaves)
    for i, t in enumerate(traced):
        if t:
            geometry[i] = _stand_in(leaves[i]) if shading[i] else held[i]
            lighting[i] = leaves[i] if placing[i] else geometry[i]
    return (geometry, treedef), (lighting, treedef)


def _staging() -> bool:
    """Whether a `jax.jit` (or another staging transformation) is tracing now: under one,
    even a computation of constants becomes part of the traced program."""
    return isinstance(jax.lax.convert_element_type(0, jnp.int32), jax.core.Tracer)


def _run(program, flat, *args, store: bool = False, **static):
    """``program(flat, *args, **static)``.

    With concrete inputs inside a transformation of something else (`jax.grad` of a
    material), as a plain call: otherwise JAX takes every program call through its
    Python path, 0.2 to 0.5 ms each. Under `jax.jit` that also holds for a scene the
    traced function closes over: its geometry pass runs while tracing, and its outputs
    are constants of the compiled program (as a kept G-buffer would be). While a `jax.jit` traces it, with its outputs
    stored where `store` (`_ops.materialise`): inlined into one program, the geometry
    pass would otherwise be fused into its consumers and recomputed per use, hundreds of
    times slower. Storing the lighting, and the nearest hits where they fold over more
    than one object, was the fastest of the combinations measured
    (`benchmarks/grad_speed.py`, the `jit(render)` rows).
    """
    concrete = not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((flat[0], args)))
    if concrete and _eval is not None:
        with _eval():
            return program(flat, *args, **static)
    out = program(flat, *args, **static)
    if store and not concrete and _staging():
        out = jax.tree.map(materialise, out)
    return out


def _eval_context():
    """A context in which JAX evaluates eagerly, whatever transformation is active (JAX's
    own `set_current_trace`; None where this JAX has none: then programs are called as
    they are, with the same results)."""
    try:
        from jax._src import core
    except ImportError:  # pragma: no cover
        return None
    set_trace, trace = getattr(core, "set_current_trace", None), getattr(core, "eval_trace", None)
    if set_trace is None or trace is None:  # pragma: no cover
        return None
    return lambda: set_trace(trace)


_eval = _eval_context()
