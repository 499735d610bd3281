"""`scene_program`: `jax.jit` for functions of a scene, called with the scene flattened.

A `Scene` is a tree of equinox modules, flattened in Python: 0.04 ms for three spheres
and two lights, and `jax.jit` flattens its arguments on every call (0.07 ms a call with
the scene against 0.025 ms with its leaves). A render calls four programs with the
scene; flattening it once and passing the leaves (the tree's structure a static
argument) saves that per program. Under an outer transformation the leaves are tracers
and everything works as with `jax.jit`.

Programs are compiled with `quick_options` (`_xla`), shading programs with
`shading_options` (``quick=False``).
"""

import functools

import jax

from ._release import maybe_release
from ._scene import Scene
from ._xla import quick_jit, shading_jit

__all__ = ["Flat", "flatten", "scene_program"]

#: A flattened scene: (leaves, tree structure).
Flat = tuple[list, jax.tree_util.PyTreeDef]


def flatten(scene: Scene) -> Flat:
    return tuple(jax.tree.flatten(scene))


def scene_program(fn=None, *, static_argnames: tuple[str, ...] = (), quick: bool = True):
    """``program(flat, *args, **static)`` runs ``fn(scene, *args, **static)`` compiled,
    `flat` being `flatten(scene)`; arguments named in `static_argnames` must be passed
    by keyword. `quick`: compiled with `quick_options` (False for shading: with
    `shading_options`)."""
    if fn is None:
        return functools.partial(scene_program, static_argnames=static_argnames, quick=quick)

    def compiled(leaves, *args, treedef, **kwargs):
        return fn(jax.tree.unflatten(treedef, leaves), *args, **kwargs)

    compiled.__name__ = compiled.__qualname__ = fn.__name__  # the program's name in jaxprs
    static = ("treedef",) + tuple(static_argnames)
    compiled = (quick_jit if quick else shading_jit)(compiled, static_argnames=static)

    @functools.wraps(fn)
    def program(flat: Flat, *args, **kwargs):
        leaves, treedef = flat
        maybe_release()
        return compiled(leaves, *args, treedef=treedef, **kwargs)

    return program
