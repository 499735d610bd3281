"""The box filter: average each pixel's sub-samples with equal weights.

Plain n x n supersampling averages every pixel's n*n samples. Edge-adaptive sampling
keeps the centre sample where a pixel is uniform and, for each refined pixel, replaces
it by the mean of that pixel's n*n samples (the same samples, in the same order, as the
plain n x n filter takes, so a refined pixel equals the plain result).
"""

from jaxtyping import Array, Float, Int


def box_filter(
    values: Float[Array, "c n"],
    *,
    height: int,
    width: int,
    samples: int,
    adaptive: bool,
    edge_pixels: Int[Array, " m"],
) -> Float[Array, "c height width"]:
    """Filter per-sample values laid out as in `difftrace.GBuffer` into an image."""
    c = values.shape[0]
    npix = height * width
    per = samples * samples
    if not adaptive:
        if per == 1:
            return values.reshape(c, height, width)
        return values.reshape(c, npix, per).mean(axis=-1).reshape(c, height, width)
    base = values[:, :npix]
    refined = values[:, npix:].reshape(c, -1, per).mean(axis=-1)
    out = base.at[:, edge_pixels].set(refined, mode="drop")
    return out.reshape(c, height, width)
