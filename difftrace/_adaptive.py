"""Edge-adaptive sampling: which pixels' corners and centre disagree, and their list."""

import functools

import jax.numpy as jnp

from ._xla import quick_jit

__all__: list[str] = []


def _keys(object_id, visible):
    """One integer per sample naming its object and which lights it sees."""
    key = object_id
    for k in range(visible.shape[0]):
        key = key * 2 + visible[k].astype(key.dtype)
    return key


def facets(scene) -> tuple[bool, ...] | None:
    """Per object, whether its shading normal jumps across edges inside it (a flat
    mesh's creases: `AbstractObject.facetted`); None where no object's does."""
    flags = tuple(bool(o.facetted) for o in scene.objects)
    return flags if any(flags) else None


@quick_jit(static_argnames=("height", "width", "facetted"))
def _edges(height: int, width: int, centres, corners, facetted: tuple[bool, ...] | None = None):
    """Pixels whose corners disagree with their centre on object or shadow state, or,
    on an object with `facetted` normals (`facets`), on the normal (a crease).

    A straight edge that crosses a pixel separates at least one of its corners from
    another, so comparing corners (shared by neighbours) and centre finds every such
    pixel; features smaller than a pixel can still slip between the corners.
    """
    ck = _keys(corners[0], corners[5]).reshape(height + 1, width + 1)
    mid = _keys(centres[0], centres[5]).reshape(height, width)
    quads = (slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None))
    quads += (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None))
    edge = functools.reduce(jnp.logical_or, [ck[q] != mid for q in quads])
    if facetted is not None:
        table = jnp.asarray(facetted + (False,))  # the last entry: no object hit
        on_facets = table[jnp.minimum(centres[0], len(facetted))].reshape(height, width)
        cn = corners[2].reshape(3, height + 1, width + 1)
        mn = centres[2].reshape(3, height, width)
        for q in quads:
            turned = jnp.any(cn[(slice(None),) + q] != mn, axis=0)
            edge = edge | (on_facets & turned)
    return edge.reshape(-1)


@quick_jit(static_argnames=("capacity",))
def _edge_list(edge, capacity: int):
    """The flat indices of the edge pixels, padded with ``edge.size`` to `capacity`."""
    (pixels,) = jnp.nonzero(edge, size=capacity, fill_value=edge.shape[0])
    return pixels.astype(jnp.int32)


@quick_jit
def _join(centres, refined):
    """The adaptive G-buffer's fields: the centres' samples, then the refined ones."""
    return [jnp.concatenate([a, b], axis=-1) for a, b in zip(centres, refined)]


def _capacity(count: int, total: int) -> int:
    """Room for `count` edge pixels, rounded up to a power of two (fewer recompiles)."""
    cap = 64
    while cap < count:
        cap *= 2
    return min(cap, total)
