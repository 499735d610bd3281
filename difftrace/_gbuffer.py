"""The G-buffer: the geometry pass's output, per sample, and its operations.

A `GBuffer` holds everything the shading pass needs per sample and nothing that depends
on materials, light intensities or the ambient light: materials never change geometry,
so a fit traces once (`difftrace.trace`) and shades every solver step from the kept
G-buffer.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._effects import Effects
from ._ops import device_array, take_columns

__all__ = ["GBuffer"]


class GBuffer(eqx.Module):
    """Per-sample geometry of a rendered scene (structure-of-arrays: samples last).

    - `object_id`: index into `scene.objects` of the object hit; `n_objects` where none.
    - `position`, `normal`: hit point and unit shading normal (turned towards the eye).
    - `ndotl`: N.L for each light, already 0 where the light is shadowed or behind.
    - `log_rdote`: for each light, ``log R.E`` (R = 2N(N.L) - L) where its specular term
      counts (N.L > 0 as above, R.E > 0), ``-inf`` elsewhere (`difftrace.log_rdote`);
      ``-inf`` everywhere where the effects have no specular term. The logarithm is
      taken here, once, so that shading takes one exponential for ``max(0, R.E)**Es``.
    - `visible`: False where light k is in front of the surface (N.L > 0) but occluded;
      True elsewhere, and wherever no shadow rays were traced for that light.
    - `texcoord`: texture coordinates ``(u, v)`` of the hit (`difftrace.Texture`; 0
      where none is hit), where the effects have textures (``effects.textures``); empty,
      ``(2, 0)``, otherwise.
    - `edge_pixels`: for edge-adaptive sampling, the flat indices of the pixels that got
      n x n samples (padding entries equal ``height * width``); empty otherwise.

    Sample order: one sample per pixel (row-major) for `samples == 1`; pixel-major n x n
    blocks for plain supersampling; for adaptive, the pixel centres first, then an n x n
    block for each entry of `edge_pixels`.
    """

    object_id: Int[Array, " n"]
    position: Float[Array, "3 n"]
    normal: Float[Array, "3 n"]
    ndotl: Float[Array, "k n"]
    log_rdote: Float[Array, "k n"]
    visible: Bool[Array, "k n"]
    texcoord: Float[Array, "2 t"]
    edge_pixels: Int[Array, " m"]
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    samples: int = eqx.field(static=True)
    adaptive: bool = eqx.field(static=True)
    n_objects: int = eqx.field(static=True)
    effects: Effects = eqx.field(static=True)

    @property
    def hit(self) -> Bool[Array, " n"]:
        return self.object_id < self.n_objects

    def take(self, rows, *, object_id=None, surface: bool = True) -> "GBuffer":
        """The samples `rows` (integers, numpy or JAX) as a G-buffer of one row of
        ``len(rows)`` samples, one a pixel: what shading a chosen set of samples needs
        (fitting's compacted, blocked layout is built with it).

        A negative entry of `rows` is padding: lit by nothing (N.L 0, no highlight,
        visible) and hitting no object, unless `object_id` (one object index per row)
        says which object each row counts for. `surface=False` leaves the hit points,
        normals and visibility empty (shading reads only the objects, N.L, log R.E and
        the texture coordinates; visibility is folded into N.L already).
        """
        rows = np.asarray(rows)
        m = len(rows)
        textured = self.texcoord.shape[1] > 0
        if surface:
            arrays = (self.position, self.normal, self.visible, self.ndotl, self.log_rdote)
            fills = (0, 0, True, 0, -np.inf)
        else:
            arrays, fills = (self.ndotl, self.log_rdote), (0, -np.inf)
        if textured:
            arrays, fills = arrays + (self.texcoord,), fills + (0,)
        if object_id is None:
            arrays, fills = (self.object_id, *arrays), (self.n_objects, *fills)
        picked = list(take_columns(arrays, rows, fills))
        ids = picked.pop(0) if object_id is None else jnp.asarray(object_id, jnp.int32)
        texcoord = picked.pop() if textured else self.texcoord
        if surface:
            position, normal, visible, ndotl, log_rdote = picked
        else:
            dtype, k = self.position.dtype, self.ndotl.shape[0]
            position = normal = device_array(np.zeros((3, 0), dtype))
            visible = device_array(np.zeros((k, 0), bool))
            ndotl, log_rdote = picked
        fields = (ids, position, normal, ndotl, log_rdote, visible, texcoord)
        static = dict(height=1, width=m, samples=1, n_objects=self.n_objects, effects=self.effects)
        if surface:
            return _gbuffer(fields, _no_edge_pixels(), adaptive=False, **static)
        # Empty surface fields do not match the samples' count that `__init__` checks:
        # the structure comes from an empty G-buffer of the same static layout.
        empty = [device_array(np.zeros(x.shape[:-1] + (0,), x.dtype)) for x in fields]
        structure = jax.tree.structure(GBuffer(*empty, _no_edge_pixels(), adaptive=False, **static))
        return jax.tree.unflatten(structure, [*fields, _no_edge_pixels()])


@functools.cache
def _no_edge_pixels() -> Int[Array, " 0"]:
    """The empty `edge_pixels` of a plain G-buffer, made once. Made concrete even when the
    first call comes while tracing under `jax.jit`: a cached tracer would leak into every
    later trace."""
    with jax.ensure_compile_time_eval():
        return device_array(np.zeros((0,), np.int32))


_layouts: dict = {}  # G-buffer tree structure per static layout (see `_gbuffer`)


def _gbuffer(fields, edge_pixels, **static) -> GBuffer:
    """`GBuffer(*fields, edge_pixels, **static)`: constructed once per static layout (its
    checks run then), unflattened from that structure after (5 us a call against 0.11 ms
    through equinox's `__init__`, which is Python work per field)."""
    key = tuple(sorted(static.items(), key=lambda kv: kv[0]))
    treedef = _layouts.get(key)
    if treedef is None:
        gb = GBuffer(*fields, edge_pixels, **static)
        if len(_layouts) >= 64:
            _layouts.clear()
        _layouts[key] = jax.tree.structure(gb)
        return gb
    return jax.tree.unflatten(treedef, [*fields, edge_pixels])
