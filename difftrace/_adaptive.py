"""Edge-adaptive sampling: which pixels' corners and centre disagree, and their list."""

import functools

import jax
import jax.numpy as jnp

__all__: list[str] = []


def _keys(object_id, visible):
    """One integer per sample naming its object and which lights it sees."""
    key = object_id
    for k in range(visible.shape[0]):
        key = key * 2 + visible[k].astype(key.dtype)
    return key


@functools.partial(jax.jit, static_argnames=("height", "width"))
def _edges(height: int, width: int, centres, corners):
    """Pixels whose corners disagree with their centre on object or shadow state.

    A straight edge that crosses a pixel separates at least one of its corners from
    another, so comparing corners (shared by neighbours) and centre finds every such
    pixel; features smaller than a pixel can still slip between the corners.
    """
    ck = _keys(corners[0], corners[5]).reshape(height + 1, width + 1)
    mid = _keys(centres[0], centres[5]).reshape(height, width)
    edge = (ck[:-1, :-1] != mid) | (ck[:-1, 1:] != mid) | (ck[1:, :-1] != mid) | (ck[1:, 1:] != mid)
    return edge.reshape(-1)


@functools.partial(jax.jit, static_argnames=("capacity",))
def _edge_list(edge, capacity: int):
    """The flat indices of the edge pixels, padded with ``edge.size`` to `capacity`."""
    (pixels,) = jnp.nonzero(edge, size=capacity, fill_value=edge.shape[0])
    return pixels.astype(jnp.int32)


@jax.jit
def _join(centres, refined):
    """The adaptive G-buffer's fields: the centres' samples, then the refined ones."""
    return [jnp.concatenate([a, b], axis=-1) for a, b in zip(centres, refined)]


def _capacity(count: int, total: int) -> int:
    """Room for `count` edge pixels, rounded up to a power of two (fewer recompiles)."""
    cap = 64
    while cap < count:
        cap *= 2
    return min(cap, total)
