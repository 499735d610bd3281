"""Textures: a material coefficient that varies over an object's surface.

A `Texture` is a grid of texel values, sampled bilinearly at each hit's texture
coordinates ``(u, v)``. The coordinates are geometry (each object kind maps them:
`AbstractObject.texcoords`), computed once by the geometry pass and kept in the G-buffer;
the lookup is shading, differentiable w.r.t. every texel.

Conventions: ``u`` runs along the columns and ``v`` along the rows, one tile per unit;
row 0 is ``v = 0`` (the top of an image), column 0 is ``u = 0``. Texel ``(i, j)``'s centre
is at ``u = (j + 1/2) / width``, ``v = (i + 1/2) / height``. Between centres the value is
interpolated bilinearly; across a tile's border it wraps (the texture repeats) where the
kind says its coordinate is periodic, and is clamped to the border texels otherwise (a
sphere's poles).
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._errors import named

__all__ = ["Texture", "bilinear_taps", "sample"]


def _values(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact) or getattr(x, "weak_type", False):
        x = x.astype(jnp.result_type(float))
    if x.ndim not in (2, 3) or x.shape[0] < 1 or x.shape[1] < 1 or (x.ndim == 3 and x.shape[2] != 3):
        raise ValueError(
            "Texture values must have shape (height, width) for cs or es, or (height, width, 3) "
            f"for ci, got {x.shape}"
        )
    return x


class Texture(eqx.Module):
    """A map of a material coefficient over an object's surface, sampled bilinearly.

    `values`: ``(height, width, 3)`` for `Material.ci` (RGB texels), ``(height, width)``
    for `Material.cs` or `Material.es`. Every texel is a leaf value: differentiable, and a
    new value never recompiles (a new texture size does).

    Where the texture lies on the surface is the object's: a sphere maps latitude and
    longitude (``u`` once around from the back, 0.5 where the sphere faces -z, increasing
    towards +x; ``v`` from the pole at +y, 0, to the pole at -y, 1), a plane its two
    texture axes (`Plane.u_axis`, `Plane.v_axis`: ``u = (p - point).u_axis``). Texel
    ``(i, j)``'s centre is at ``((j + 1/2)/width, (i + 1/2)/height)``; the texture repeats
    across the tile's borders, except at a sphere's poles.
    """

    values: Float[Array, "height width *channels"] = eqx.field(converter=named(_values, "Texture.values"))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` in texels."""
        return self.values.shape[:2]

    @property
    def channels(self) -> int:
        """3 for an RGB texture (ci), 1 for a scalar map (cs, es)."""
        return self.values.shape[2] if self.values.ndim == 3 else 1


def _wrap(i, n: int, periodic: bool):
    return jnp.mod(i, n) if periodic else jnp.clip(i, 0, n - 1)


def bilinear_taps(
    u: Float[Array, " n"], v: Float[Array, " n"], shape: tuple[int, int], wrap: tuple[bool, bool]
) -> tuple[Int[Array, "4 n"], Float[Array, "4 n"]]:
    """The four texels (flat indices ``i*width + j``) a bilinear lookup at ``(u, v)`` reads,
    and their weights (non-negative, summing to 1). `wrap`: whether ``u`` and ``v`` are
    periodic (else clamped to the border texels). Geometry only: a fit computes them once."""
    h, w = shape
    x = u * w - 0.5
    y = v * h - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    j0, i0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    j = (_wrap(j0, w, wrap[0]), _wrap(j0 + 1, w, wrap[0]))
    i = (_wrap(i0, h, wrap[1]), _wrap(i0 + 1, h, wrap[1]))
    index = jnp.stack([i[0] * w + j[0], i[0] * w + j[1], i[1] * w + j[0], i[1] * w + j[1]])
    weight = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    return index, weight


def sample(
    texture: Texture, u: Float[Array, " n"], v: Float[Array, " n"], wrap: tuple[bool, bool]
) -> Float[Array, "c n"]:
    """The texture's bilinear value at ``(u, v)``: ``(3, n)`` for an RGB texture, ``(1, n)``
    for a scalar map."""
    index, weight = bilinear_taps(u, v, texture.shape, wrap)
    flat = texture.values.reshape(texture.shape[0] * texture.shape[1], texture.channels).T  # (c, texels)
    return sum(flat[:, index[k]] * weight[k] for k in range(4))
