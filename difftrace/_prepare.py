"""What `render` does with a concrete scene before tracing: check it and decide its effects.

Both read the scene's numbers on the host. Fetched leaf by leaf (`jax.device_get` of the
pytree), three spheres and two lights took 0.7 ms, and the checks and the decision
another 1.5 ms: more than shading the image. Here the leaves come over in one transfer
(one compiled concatenation), and the outcome is remembered for the last few distinct
scenes, keyed by the scene's structure and a digest of the exact bytes of its numbers (a
256-bit BLAKE2b: a key is a few hundred bytes whatever the scene holds, where the bytes
themselves would keep a copy of every mesh's corners per remembered scene): rendering an
unchanged scene again (a sweep over sample counts, a benchmark, an animation of the
camera's image size) repeats neither. A changed number is a new key, checked afresh.

The very same scene again (the same leaf objects, all of them immutable JAX arrays) is
known without the transfer: the outcome is also remembered by the leaves' identities
(three spheres: a few us against 0.2 ms), with weak references that confirm them: an id
is only its leaf's while the leaf lives, and the memory keeps no leaf alive (a deforming
mesh rendered frame by frame would otherwise keep every frame's corners).
A leaf that is a numpy array (mutable: `eqx.tree_at` can put one in) always takes the
byte path.
"""

import collections
import hashlib
import math
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ._effects import Effects, effects as decide_effects
from ._scene import Scene
from ._validate import check_leaves, check_scene, is_concrete
from ._xla import quick_jit

__all__ = ["checked_effects", "prepare"]

_REMEMBERED = 32
_seen: collections.OrderedDict = collections.OrderedDict()  # by structure and bytes
_same: collections.OrderedDict = collections.OrderedDict()  # by leaf identity: (weak refs, effects)


@quick_jit
def _ravel(leaves):
    dtype = jnp.result_type(*leaves)
    return jnp.concatenate([jnp.ravel(x).astype(dtype) for x in leaves])


def _host_scene(scene: Scene, flat=None) -> tuple[tuple, Scene]:
    """(a key naming the scene's structure and values, the scene with numpy leaves)."""
    leaves, treedef = jax.tree.flatten(scene) if flat is None else flat
    if not leaves:
        return (treedef,), scene
    flat = np.asarray(_ravel(leaves))
    shapes = tuple(np.shape(x) for x in leaves)
    dtypes = tuple(np.dtype(x.dtype) for x in leaves)  # a scene's leaves are arrays
    key = (treedef, shapes, dtypes, hashlib.blake2b(np.ascontiguousarray(flat).data, digest_size=32).digest())
    parts, start = [], 0
    for shape, dtype in zip(shapes, dtypes):
        size = math.prod(shape)
        parts.append(flat[start : start + size].reshape(shape).astype(dtype, copy=False))
        start += size
    return key, jax.tree.unflatten(treedef, parts)


def prepare(scene: Scene, flat=None) -> Effects:
    """Check a concrete `scene` (raise `SceneError` naming a bad field) and return
    `difftrace.effects(scene)`; both remembered for the last few distinct scenes.
    `flat`: the scene already flattened (`jax.tree.flatten`), if at hand."""
    leaves, treedef = jax.tree.flatten(scene) if flat is None else flat
    same = (treedef, tuple(map(id, leaves))) if all(isinstance(x, jax.Array) for x in leaves) else None
    if same is not None:
        fx = _alive(_same, same, leaves)
        if fx is not None:
            return fx
    check_leaves(scene, (leaves, treedef))  # arrays of the fields' shapes, before they are read
    key, host = _host_scene(scene, (leaves, treedef))
    fx = _seen.get(key)
    if fx is None:
        check_scene(host)
        fx = decide_effects(host)
        _remember(_seen, key, fx)
    else:
        _seen.move_to_end(key)
    if same is not None:
        _remember(_same, same, (_refs(leaves), fx))
    return fx


def _refs(leaves) -> tuple:
    return tuple(weakref.ref(x) for x in leaves)


def _alive(memo: collections.OrderedDict, key, leaves):
    """The effects remembered under `key` (which holds the ids of `leaves`) if every
    weak reference still names its leaf (else the entry is stale: a leaf died and its id
    went to another object), or None."""
    got = memo.get(key)
    if got is None:
        return None
    refs, fx = got
    if len(refs) != len(leaves) or any(r() is not x for r, x in zip(refs, leaves)):
        del memo[key]
        return None
    memo.move_to_end(key)
    return fx


def _remember(memo: collections.OrderedDict, key, value) -> None:
    memo[key] = value
    if len(memo) > _REMEMBERED:
        memo.popitem(last=False)


def checked_effects(scene: Scene, flat, effects: Effects | None) -> Effects:
    """What `render` and `trace` do first: a concrete scene is checked (`prepare`) and,
    unless `effects` is given, its effects decided; a traced scene passes unchecked, its
    effects decided (`traced_effects`) unless given."""
    if not is_concrete(flat[0]):
        return traced_effects(scene, flat) if effects is None else effects
    decided = prepare(scene, flat)
    return decided if effects is None else effects


_traced: collections.OrderedDict = collections.OrderedDict()  # (key, (weak refs to the concrete leaves, effects))


def traced_effects(scene: Scene, flat) -> Effects:
    """`difftrace.effects` of a scene with traced leaves (under `jax.grad` of a material,
    `jax.vmap`, `jax.jit`), remembered for the last few.

    The decision reads only the concrete leaves (a traced one is taken as anything it
    could be), so it is a function of the tree's structure, the traced leaves' shapes
    and types, and the concrete leaves themselves: the key, with concrete JAX arrays
    (immutable) by identity, confirmed by weak references (as `prepare`). Under an eager
    `jax.grad` of the materials the geometry is the same arrays at every call, so the
    decision (0.7 ms for three spheres and two lights) is made once. A scene with a
    concrete numpy leaf is decided afresh each time."""
    leaves, treedef = flat
    parts = []
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            parts.append((np.shape(x), np.dtype(x.dtype)))
        elif isinstance(x, jax.Array):
            parts.append(id(x))
        else:
            return decide_effects(scene)  # which checks the leaves first
    key = (treedef, tuple(parts))
    concrete = [x for x in leaves if not isinstance(x, jax.core.Tracer)]
    fx = _alive(_traced, key, concrete)
    if fx is None:
        fx = decide_effects(scene)
        _remember(_traced, key, (_refs(concrete), fx))
    return fx
