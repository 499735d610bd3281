"""Goodness of fit: does the fitted model explain the target down to its noise?

A fit's standard errors say how precisely the *model's* parameters are pinned down; they
say nothing of whether the model explains the image at all. A misplaced sphere, a target
rendered with antialiasing that the fit does not model, or a local minimum all leave a
residual far above the noise, and their "converged" values are then wrong by far more
than their error bars. This module compares the residual with the noise:

- with the noise given: chi^2 over every used channel of the image (background pixels
  included: a model that sees background where the target shows an object is wrong
  there too) against its distribution with ``used - free`` degrees of freedom;
- without it: a noise level estimated from the target alone, independent of the model:
  the median absolute response of the 3 x 3 mask ``[[1,-2,1],[-2,4,-2],[1,-2,1]]``
  (Immerkaer, "Fast noise variance estimation", 1996), which cancels locally linear
  shading, taken only inside objects (never across a silhouette or shadow border).

A given noise is checked against that estimate too: a misfit whose residual is at the
target's own noise is the noise given being too small, and a residual well below the
noise given (chi^2 improbably small) means the standard errors, which scale with it,
are too wide.

The standard errors assume independent pixels. A target whose noise is correlated
between neighbours (a blurred, resampled, interpolated or compressed image, a denoised
render) breaks that: the residual's correlation between pixels up to two apart, on the
objects' smooth surfaces, is measured, and where it is well above what independent
pixels give, a warning says how much too narrow the error bars are, about: the square
root of the summed correlation (exact for parameters whose derivative image is smooth
over those two pixels, an upper estimate for a sharp highlight's).

Where the residual concentrates says why: on silhouettes and shadow borders (geometry
or antialiasing of the model differs from the target's; inside the silhouettes rather
than on them, the shading at grazing angles may), in a few pixels (outliers, or
highlights the equation cannot make: brighter, of another shape or colour), on pixels
the model sees as background, or spread over the objects (a local minimum, or light the
equation cannot produce).
"""

import dataclasses
import math

import numpy as np

import difftrace as dt

from ._target import GAMMA, gamma_decode, rms_scale, srgb_decoded

__all__ = ["Goodness", "assess", "estimate_noise", "rounding", "target_noise", "view_levels"]

# The mask's L2 norm is 6; the median of |N(0, 1)| is 0.6745.
_MASK_GAIN = 6.0 * 0.6744897501960817
# Without a given noise, a residual rms above this multiple of the estimated noise is a
# misfit (the estimate is biased up by the shading's curvature, never down).
_RATIO = 1.5
# ... but where the estimate measures one noise level over every pixel, the limit is
# this many spreads of a correct fit's ratio above 1 (the estimate's relative spread is
# about this over the root of its responses: 1.66 to 1.79 over 400 draws of white noise
# from 16x16 to 128x128), and at least this ratio (`_without_noise_limit`).
_EVEN_SPREADS = 5.0
_ESTIMATE_SPREAD = 1.8
_RATIO_EVEN = 1.1
# With a given noise, chi^2 this improbable (upper tail) is a misfit; this improbable in
# the lower tail, with the residual under 1 / _RATIO of the noise, the noise is overstated.
_P_MISFIT = 1e-4
# Where the squared residual near edges is this many times their share of pixels (or
# 90% of it), and at least half of it, the residual is "at the edges".
_EDGE_FACTOR = 2.0
# ... and on the silhouette and shadow-border pixels themselves, this many times their
# share of pixels (or 90% of it): a geometry or antialiasing that differs puts its
# residual there (3.7 to 16 times, in random scenes of 40x40 to 96x96), light the model
# lacks in narrow shadows only near them (at most 2.8 times), which the band of `_BAND`
# pixels, most of a small image, does not tell apart.
_EDGE_ITSELF = 3.0
# At least this many channels at exactly the target's largest value, where the model is
# brighter, are a clipped target (`_flat_top`).
_FLAT_TOP = 3
# Pixels within this distance of a silhouette or shadow border count as "at the edges".
_BAND = 2
# Residual near silhouettes with under this share on the edge pixels themselves may
# come from shading (`_inside_silhouettes`): in random scenes of 64x64, 0.37 to 0.67 of
# it with Blinn-Phong highlights in the target (6 of 8; 0.84 and 0.97 in the others),
# 0.87 to 1 with the target rendered with 4x4 samples, its spheres moved by a third of a
# pixel or smaller by as much (8 scenes each), 0.48 to 0.74 with them moved by a pixel.
_ON_EDGES = 0.8
# At least this many used pixels of the model's background, away from silhouettes, for
# `_background_differs` to compare the target's background with the scene's.
_BACKGROUND_PIXELS = 16
_BACKGROUND_SHARE = 0.8
# Target values below zero by more than this many times the noise: brightness the model
# cannot make (`_below_zero`).
_Z_NEGATIVE = 4.0
# At least this share of a misfit beyond the noise where the target is the brighter:
# light the model cannot make (`_brighter`).
_BRIGHTER = 0.9
# The residual's correlation is measured at row and column offsets up to this.
_LAG = 2
# Neighbours' correlation this many times its spread under independence (1/sqrt(pairs)),
# with error bars this many times too narrow, is a correlated residual.
_Z_CORRELATED = 5.0
_NARROWER = 1.2
# Rounding (a quantised target's) of at least this share of the variance of the noise
# estimated from the target: its second differences may miss it, and the limit on a fit
# without a noise given is the loose one (`_without_noise_limit`). A float16 target's
# rounding is about 1e-4 of noise of 0.01, an 8-bit target's about 1%.
_ROUNDED = 0.01

# The residual's means over blocks of `_BLOCK` x `_BLOCK` pixels of the objects' smooth
# surfaces (channels with at least `_BLOCK_MIN` values) this many spreads beyond what noise
# of each block's own level, correlated between neighbours as the residual is, gives: it
# varies smoothly over the surfaces, a misfit (`residual_structure`). Noise-free targets
# whose rounding is `_ROUNDED_STRUCTURE` or more of the noise's variance are left out:
# rounding is not random where the shading changes by less than one step over a block.
_BLOCK = 8
_BLOCK_MIN = 32
_Z_STRUCTURED = 5.0
_ROUNDED_STRUCTURE = 0.1

# The squared residual's correlation with brightness this many times its spread under one
# noise level is noise that grows with the brightness.
_Z_UNEVEN = 5.0


@dataclasses.dataclass(frozen=True)
class Goodness:
    """How well the fitted model explains the target.

    - `verdict`: "consistent" (residual at the noise level), "misfit" (well above it:
      the values are the best fit of a model that does not explain the image), or
      "unknown" (no noise given and too few smooth pixels to estimate it).
    - `rms`: root mean square of the weighted residual over every used channel of the
      image (linear brightness), background pixels included.
    - `noise`, `noise_source`: the noise level compared against, and where it came from
      ("given", "estimated from the target", "unavailable").
    - `rounding`: the rms rounding error of a quantised target (an 8-bit PNG: one code
      step over sqrt(12), in linear units), added to the noise in quadrature; 0 for
      exact targets.
      `rounded_to`: what it rounded to, "codes" (an image's integer codes),
      "float16" (a half-float image) or "float32" (a single-precision image fitted in
      float64); "" for exact targets.
    - `ratio`: ``rms / sqrt(noise^2 + rounding^2)``.
    - `chi2`, `dof`, `p_value`: with the noise given, ``sum(r^2) / noise^2``, its
      degrees of freedom (used channels minus free parameters) and the probability of
      a chi^2 at least this large if the model were right (NaN without a given noise),
      allowing for a residual correlated between pixels (`chi2_scale`).
    - `estimated_noise`: the noise level estimated from the target alone (the same as
      `noise` when none is given; NaN where too few smooth pixels allow it).
    - `floor`: the residual rms that the arithmetic's rounding alone can leave (a
      residual below it is an exact fit, whatever the noise).
    - `edge_fraction`, `edge_share`: the share of used pixels within two pixels of a
      silhouette or shadow border of the model, and the share of the squared residual
      there (in a misfit with a noise level, given or estimated, of the squared
      residual beyond what that noise gives, which spreads evenly over the image).
    - `background_share`: the share of the squared residual (in a misfit, as for
      `edge_share`) on pixels the model shows as background, away from the silhouettes.
    - `cause`: in words, where the residual concentrates and what that points at.
    - `neighbour_correlation`: the correlation of the residual between 4-neighbour
      pixels on the objects' smooth surfaces (0 up to rounding for independent noise;
      NaN where fewer than 64 pairs), over `pairs` pairs; `narrower`: how many times
      too narrow independent-pixel error bars are for it, about (the square root of the
      residual's summed correlation over offsets up to two pixels; 1 where not above 1);
      `chi2_scale`: the summed squared correlation over those offsets, c (1 for
      independent pixels), by which correlated noise widens chi^2's spread: `p_value`
      is that of ``chi2 / c`` on ``dof / c`` degrees of freedom (Satterthwaite's).
    - `flat_top`, `top`: how many used channels (not censored) hold exactly the
      target's largest value, `top`, where the model is brighter by more than twice the
      noise: a clipped (saturated) target, where there are `_FLAT_TOP` or more.
    - `brightness_trend`: the correlation of the squared residual with the model's
      brightness over the used channels, and `trend_z` it over its spread under one
      noise level (1/sqrt(channels)): photon noise, whose variance grows with the
      brightness, gives a clear positive one (`uneven`).
    - `structure`, `structure_z`, `blocks`: the residual's squared means over `blocks`
      blocks of 8x8 pixels of the objects' smooth surfaces (each channel apart), over
      what noise of each block's own level gives (allowing for the residual's
      correlation between neighbours): about 1 for noise; `structure_z` its excess in
      spreads. Above 5 (`structured`) the residual varies smoothly over the surfaces,
      which noise does not: a misfit (light the model does not produce, or a local
      minimum). NaN where too few blocks, for an exact fit, or where the target's
      rounding is most of its noise.
    """

    verdict: str
    rms: float
    noise: float
    noise_source: str
    ratio: float
    chi2: float
    dof: int
    p_value: float
    edge_fraction: float
    edge_share: float
    background_share: float
    cause: str
    rounding: float = 0.0
    estimated_noise: float = float("nan")
    floor: float = 0.0
    neighbour_correlation: float = float("nan")
    pairs: int = 0
    narrower: float = 1.0
    chi2_scale: float = 1.0
    brightness_trend: float = float("nan")
    trend_z: float = float("nan")
    flat_top: int = 0
    top: float = float("nan")
    rounded_to: str = ""
    structure: float = float("nan")
    structure_z: float = float("nan")
    blocks: int = 0

    def to_dict(self) -> dict:
        """The fields as JSON values (None for a number that is not finite)."""
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = None
        return out

    def __str__(self) -> str:
        noise = f"{self.noise:.3g} ({self.noise_source})" if math.isfinite(self.noise) else "unavailable"
        line = f"goodness of fit: {self.verdict}: image residual rms {self.rms:.3g}, noise {noise}"
        if self.rounding > 0:
            line += f", the target's rounding {self.rounding:.3g}"
        if math.isfinite(self.ratio):
            line += f", ratio {self.ratio:.3g}"
        if math.isfinite(self.p_value):
            line += f", chi^2/dof {self.chi2 / max(self.dof, 1):.4g} (p = {self.p_value:.2g})"
        return line

    def overstated(self) -> bool:
        """Whether the residual is well below the noise given (chi^2 improbably small,
        the residual under 1 / 1.5 of the noise): the target is less noisy than that."""
        return (
            self.noise_source == "given"
            and math.isfinite(self.p_value)
            and _chi2_sf(self.chi2 / self.chi2_scale, self.dof / self.chi2_scale, lower=True) < _P_MISFIT
            and self.ratio < 1 / _RATIO
        )

    def understated(self) -> bool:
        """Whether a misfit against the noise given is a residual at the noise estimated
        from the target alone, that noise 1.5x or more the noise given: the model
        explains the target, and the noise given is too small for it."""
        if self.verdict != "misfit" or self.noise_source != "given" or not math.isfinite(self.estimated_noise):
            return False
        given = math.hypot(self.noise, self.rounding)
        own = math.hypot(self.estimated_noise, self.rounding)
        return own >= _RATIO * given and self.rms <= _RATIO * own

    def unexplained(self) -> bool:
        """A misfit that a noise given too small does not explain (`understated`): the
        model, its start or the target is wrong."""
        return self.verdict == "misfit" and not self.understated()

    def structured(self) -> bool:
        """Whether the residual varies smoothly over the objects' surfaces beyond what
        noise gives (`structure_z` above `_Z_STRUCTURED`): a misfit."""
        return math.isfinite(self.structure_z) and self.structure_z > _Z_STRUCTURED

    def uneven(self) -> bool:
        """Whether the model explains the target ("consistent", its residual the noise)
        and its squared residual grows with the brightness beyond what one noise level gives (`trend_z` above
        `_Z_UNEVEN`): the noise is not one level, so the fit's standard errors, which
        assume it is, are off (`FitResult.robust_stderr` are not)."""
        # ... nor well below a noise given (the target is less noisy than that).
        noise_like = self._residual_is_noise() and not self.overstated()
        return noise_like and math.isfinite(self.trend_z) and self.trend_z > _Z_UNEVEN

    def uneven_finding(self) -> str:
        """What `uneven` found, in words: the start of the warnings that name it."""
        return (
            f"the residual's level grows with the image's brightness (the squared residual's correlation with "
            f"it is {self.brightness_trend:.2f}, {self.trend_z:.0f} times what one noise level gives): the noise "
            "is not one level (photon noise, a Monte Carlo render)"
        )

    def _residual_is_noise(self) -> bool:
        """The model explains the target, and its residual is not an exact fit's
        rounding, nor an 8-bit target's (which grows with the brightness and is not
        independent between pixels, and has a warning of its own: `rounding_is_most`)."""
        return self.verdict == "consistent" and self.rms > self.floor and not self.rounding_is_most()

    def rounding_is_most(self) -> bool:
        """Whether the target's rounding to its codes is most of its noise (an 8-bit
        target's, on smooth shading: not independent from pixel to pixel), or most of
        the residual (half its square or more: where the noise estimated from the
        target's second differences holds the shading's own curvature between pixels)."""
        return self.rounding > 0 and (not self.rounding < self.noise or 2 * self.rounding**2 >= self.rms**2)

    def correlated(self) -> bool:
        """Whether the residual is correlated between neighbouring pixels well beyond
        what independent pixels give (`_Z_CORRELATED` times 1/sqrt(pairs)), so much that
        independent-pixel error bars are `_NARROWER` times too narrow or more."""
        return _is_correlated(self.neighbour_correlation, self.pairs, self.narrower)

    def warnings(self) -> list[str]:
        """Every warning of the goodness of fit: `warning`'s, and the correlated
        residual's where the model explains the target (`correlation_warning`)."""
        found = (self.warning(), self.correlation_warning(), self.clipped_warning())
        return [w for w in found if w is not None]

    def clipped_warning(self) -> str | None:
        """Where the target looks clipped (`flat_top`) and the verdict does not already
        say so: the fit takes those channels as measured, which pulls the highlights'
        parameters down, whatever the verdict (None otherwise)."""
        if self.flat_top < _FLAT_TOP or (self.verdict == "misfit" and "is clipped" in self.cause):
            return None
        return (
            f"{self.flat_top} channels of the target share its largest value, {self.top:.6g}, exactly, and the "
            "model is brighter than that on them (by more than twice the noise): the target looks clipped (saturated) "
            "there. The fit takes them as measured brightness, which pulls the parameters of the highlights "
            "there (cs, es) away from the truth, by more than their error bars; mark them censored "
            f"(`fitting.make_target(image, scene, clipped=image >= {self.top:.6g})`)"
        )

    def correlation_warning(self) -> str | None:
        """Where the verdict is "consistent" but the residual is `correlated`: the
        error bars are too narrow, and by about how much (None otherwise)."""
        if not (self._residual_is_noise() and self.correlated()):
            return None
        return (
            f"the residual is correlated between neighbouring pixels (r = {self.neighbour_correlation:.2f} over "
            f"{self.pairs} pairs on the objects' surfaces, where independent pixels give 0 +- "
            f"{1 / math.sqrt(self.pairs):.2g}): the target's pixels are not independent measurements (a "
            "blurred, resampled, interpolated or compressed image, or a denoised render), and the standard "
            f"errors, which assume they are, are too narrow: by about {self.narrower:.2g}x where a parameter's "
            "effect on the image is smooth over a few pixels (ci), by less for a sharp highlight's cs and es "
            f"(the square root of the residual's summed correlation within {_LAG} pixels)"
        )

    def warning(self) -> str | None:
        """The warning a misfit, or a noise given far from the residual, gives (None
        otherwise)."""
        chi2 = f"chi^2/dof = {self.chi2 / max(self.dof, 1):.3g}"
        if self.understated():
            return (
                f"the residual (rms {self.rms:.3g}) is {self.ratio:.3g}x the noise given ({self.noise:.3g}; "
                f"{chi2}) but at the noise estimated from the target alone ({self.estimated_noise:.3g}): the "
                "model explains the target, the noise given is too small for it, and the standard errors, which "
                f"scale with the noise given, are about {self.ratio:.3g}x narrower than this residual supports "
                "(without `noise` the fit uses the target's own estimate)"
            )
        if self.verdict == "misfit":
            how = f"; {chi2}, p = {self.p_value:.2g}" if math.isfinite(self.p_value) else ""
            return (
                f"the fitted model does not explain the target: the residual (rms {self.rms:.3g}) is "
                f"{self.ratio:.3g}x the noise ({self.noise:.3g}, {self.noise_source}"
                + (f", with the target's rounding {self.rounding:.3g}" if self.rounding > 0 else "")
                + f"{how}); {self.cause}. "
                "The values and standard errors describe the best fit of a model that is wrong here"
                + (
                    f" (the residual is correlated between neighbouring pixels, r = {self.neighbour_correlation:.2f}: "
                    "a smooth misfit gives that, and so does a blurred or resampled target, whose noise the "
                    "estimate from pixel differences misses; for such a target, give its noise as `noise`)"
                    if self.noise_source != "given" and self.correlated() and not self.structured()
                    else ""
                )
            )
        if not self.overstated():
            return None
        if self.rms <= self.floor:
            return (
                f"the target is fitted exactly, to the arithmetic's rounding (residual rms under "
                f"{self.floor:.1g}), far below the noise given ({self.noise:.3g}): the standard errors are "
                "those that noise would give, not this target's"
            )
        own = f" (estimated from the target alone: {self.estimated_noise:.3g})" if math.isfinite(self.estimated_noise) else ""
        wider = 1 / self.ratio
        return (
            f"the residual (rms {self.rms:.3g}) is {self.ratio:.3g}x the noise given ({self.noise:.3g}; {chi2}): "
            f"the target is less noisy than that{own}, and the standard errors, which scale with the noise "
            "given, are " + ("more than 100x" if wider > 100 else f"about {wider:.3g}x") + " wider than this "
            "residual supports"
        )


def _chi2_sf(x: float, k: float | int, lower: bool = False) -> float:
    """P(chi^2_k >= x) (`lower`: P(chi^2_k <= x)), Wilson and Hilferty's normal
    approximation (relative error of the tail well under 1% for k >= 30, the sizes of an
    image's residual)."""
    if k <= 0:
        return float("nan")
    z = ((x / k) ** (1 / 3) - (1 - 2 / (9 * k))) / math.sqrt(2 / (9 * k))
    return 0.5 * math.erfc((-z if lower else z) / math.sqrt(2))


def estimate_noise(image, usable) -> float:
    """The noise standard deviation of `image` ``(h, w, 3)``, linear, from its own
    pixel-to-pixel variation: the median absolute 3 x 3 second-difference response over
    the pixels whose whole neighbourhood is `usable` ``(h, w, 3)`` (inside one object's
    smooth shading), divided by the mask's gain. NaN with fewer than 64 such values."""
    return _noise_estimate(image, usable)[0]


def _noise_estimate(image, usable) -> tuple[float, int]:
    """`estimate_noise` and how many responses it is the median of."""
    img = np.asarray(image, np.float64)
    ok = np.asarray(usable, bool)
    h, w = img.shape[:2]
    if h < 3 or w < 3:
        return float("nan"), 0
    mask = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
    resp = np.zeros((h - 2, w - 2, img.shape[2]))
    good = np.ones((h - 2, w - 2, img.shape[2]), bool)
    for dy in range(3):
        for dx in range(3):
            resp += mask[dy, dx] * img[dy : dy + h - 2, dx : dx + w - 2]
            good &= ok[dy : dy + h - 2, dx : dx + w - 2]
    vals = np.abs(resp[good])
    if vals.size < 64:
        return float("nan"), int(vals.size)
    return float(np.median(vals) / _MASK_GAIN), int(vals.size)


def residual_correlation(e, usable) -> tuple[float, int, float, float]:
    """``(neighbour correlation, pairs, narrower, chi2_scale)`` of the residual `e`
    ``(h, w, c)`` over the channels `usable` (see `Goodness`): each offset's
    correlation is ``sum(e_p e_q) / sqrt(sum(e_p^2) sum(e_q^2))`` over the pairs
    ``(p, q)`` at that offset with both usable, in the same channel; `narrower` is the
    square root of their sum over offsets up to `_LAG` (each offset and its opposite,
    and 1 at 0), `chi2_scale` the sum of their squares (the variance of a sum of
    squares of correlated Gaussian values is that many times an independent one's)."""
    ok = np.asarray(usable, bool)
    e = np.where(ok, e, 0.0).astype(np.float32)  # 0 off the usable channels: drops the pair
    e2, okf = e * e, ok.astype(np.float32)
    h, w = e.shape[:2]

    def at(a, b):  # offset (a rows, b columns), a >= 0
        here = (slice(0, h - a), slice(max(0, -b), w - max(0, b)))
        there = (slice(a, h), slice(max(0, b), w + min(0, b)))
        cross, sa, sb = (float(np.einsum("ijk,ijk->", x[here], y[there])) for x, y in ((e, e), (e2, okf), (okf, e2)))
        return cross / math.sqrt(sa * sb) if sa * sb > 0 else 0.0

    along_rows = int(np.count_nonzero(ok[:, :-1] & ok[:, 1:]))  # pairs of 4-neighbours
    along_columns = int(np.count_nonzero(ok[:-1] & ok[1:]))
    pairs = along_rows + along_columns
    if pairs < 64:
        return float("nan"), pairs, 1.0, 1.0
    offsets = [(0, b) for b in range(1, _LAG + 1)] + [(a, b) for a in range(1, _LAG + 1) for b in range(-_LAG, _LAG + 1)]
    rho = dict(zip(offsets, (at(a, b) for a, b in offsets)))
    near = (along_rows * rho[0, 1] + along_columns * rho[1, 0]) / pairs
    total = 1.0 + 2.0 * sum(rho.values())
    return near, pairs, math.sqrt(max(total, 1.0)), 1.0 + 2.0 * sum(r * r for r in rho.values())


def residual_structure(e, usable, c: float, block: int = _BLOCK) -> tuple[float, float, int]:
    """``(structure, z, blocks)`` of the residual `e` ``(h, w, k)`` over the channels
    `usable` (see `Goodness`): in each block of `block` x `block` pixels and channel
    with n >= `_BLOCK_MIN` usable values, the squared mean over its own spread,
    ``t = n mean^2 / (s^2 c)`` (s^2 the values' sample variance, `c` the variance of a
    mean of correlated values over that of independent ones), which noise of any level
    gives as F(1, n - 1) (times about 1); `structure` is their sum over its expectation
    under noise, `z` its excess over its spread. NaN with fewer than 8 blocks."""
    h, w, k = e.shape
    H, W = -(-h // block) * block, -(-w // block) * block
    ok = np.zeros((H, W, k), bool)
    ok[:h, :w] = usable
    x = np.zeros((H, W, k))
    x[:h, :w] = np.where(usable, e, 0.0)
    shape = (H // block, block, W // block, block, k)
    ok, x = ok.reshape(shape), x.reshape(shape)
    n = ok.sum((1, 3)).astype(np.float64)
    total, squares = x.sum((1, 3)), (x * x).sum((1, 3))
    keep = n >= _BLOCK_MIN
    n, total, squares = n[keep], total[keep], squares[keep]
    mean = total / np.maximum(n, 1)
    var = (squares - n * mean * mean) / np.maximum(n - 1, 1)
    keep = var > 0
    n, mean, var = n[keep], mean[keep], var[keep]
    if n.size < 8:
        return float("nan"), float("nan"), int(n.size)
    t = n * mean * mean / (var * max(c, 1.0))
    nu = n - 1  # F(1, nu): mean nu / (nu - 2), variance 2 nu^2 (nu - 1) / ((nu - 2)^2 (nu - 4))
    expected = nu / (nu - 2)
    spread = 2 * nu**2 * (nu - 1) / ((nu - 2) ** 2 * (nu - 4))
    return float(t.sum() / expected.sum()), float((t.sum() - expected.sum()) / math.sqrt(spread.sum())), int(n.size)


def brightness_trend(model, r2, usable) -> tuple[float, float]:
    """``(correlation, z)`` of the squared residual `r2` with the model's brightness
    over the `usable` channels (Breusch and Pagan's test, on one regressor), z the
    correlation over its spread under one noise level, ``1/sqrt(channels)``; NaN with
    fewer than 64 channels or a constant brightness. (The dot products are numpy's own
    loops, not BLAS: OpenBLAS's threads, woken by `np.dot`, keep spinning after it and
    made the next fit's solve 1.7x slower on 2 cores.)"""
    u = np.asarray(usable, bool).ravel()
    n = int(np.count_nonzero(u))
    if n < 64:
        return float("nan"), float("nan")
    x = np.where(u, np.asarray(model, np.float64).ravel(), 0.0)
    y = np.where(u, np.asarray(r2, np.float64).ravel(), 0.0)
    sx, sy = float(x.sum()), float(y.sum())
    dot = lambda a, b: float(np.einsum("i,i->", a, b))  # noqa: E731  (not BLAS: see below)
    cxy = dot(x, y) - sx * sy / n
    cxx, cyy = dot(x, x) - sx * sx / n, dot(y, y) - sy * sy / n
    if not (cxx > 0 and cyy > 0):
        return float("nan"), float("nan")
    r = cxy / math.sqrt(cxx * cyy)
    return r, r * math.sqrt(n)


def _dilate(mask, r: int):
    """`mask` grown by `r` pixels (a square neighbourhood)."""
    out = mask.copy()
    h, w = mask.shape
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            src = mask[max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
            out[max(0, dy) : h - max(0, -dy), max(0, dx) : w - max(0, -dx)] |= src
    return out


def _edges(object_id, visible, within=None):
    """Pixels on a silhouette or shadow border: a 4-neighbour with another object or
    another light's visibility, or (supersampled) samples in the pixel that disagree."""
    key = object_id.astype(np.int64)
    for k in range(visible.shape[0]):
        key = key * 2 + visible[k]
    e = np.zeros(key.shape, bool)
    d = key[1:, :] != key[:-1, :]
    e[1:, :] |= d
    e[:-1, :] |= d
    d = key[:, 1:] != key[:, :-1]
    e[:, 1:] |= d
    e[:, :-1] |= d
    return e if within is None else e | within


def pixel_geometry(gbuffer):
    """``(object id (h, w), edge pixels (h, w))`` of a G-buffer (numpy): the pixel
    centres' object and visibility, edges between them, and for supersampling the
    pixels whose samples disagree."""
    h, w, s = gbuffer.height, gbuffer.width, gbuffer.samples
    ids = np.asarray(gbuffer.object_id)
    vis = np.asarray(gbuffer.visible)
    within = None
    if gbuffer.adaptive:
        centre_ids, centre_vis = ids[: h * w], vis[:, : h * w]
        within = np.zeros(h * w, bool)
        pix = np.asarray(gbuffer.edge_pixels)
        within[pix[pix < h * w]] = True
        within = within.reshape(h, w)
    elif s > 1:
        blocks = ids.reshape(h * w, s * s)
        vblocks = vis.reshape(vis.shape[0], h * w, s * s)
        centre_ids, centre_vis = blocks[:, 0], vblocks[:, :, 0]
        within = np.any(blocks != blocks[:, :1], axis=1) | np.any(vblocks != vblocks[:, :, :1], axis=(0, 2))
        within = within.reshape(h, w)
    else:
        centre_ids, centre_vis = ids, vis
    oid = centre_ids.reshape(h, w)
    edges = _edges(oid, centre_vis.reshape(-1, h, w), within)
    return oid, edges


def _inside_silhouettes(oid, edges, band, excess, used_px) -> bool:
    """Whether the residual near the edges lies at silhouettes, but inside them rather
    than on them: of the summed `excess` within the `band`, under half near shadow
    borders alone (away from silhouettes) and under `_ON_EDGES` on the edge pixels
    themselves. A model rendered without the target's antialiasing, or with a
    silhouette a fraction of a pixel off, puts its residual on those pixels; a target
    shaded otherwise at grazing angles (another highlight model) spreads it inwards, as
    does a silhouette off by a pixel or more."""
    in_band = band & used_px
    total = float(excess[in_band].sum())
    if total <= 0:
        return False
    outlines = _edges(oid, np.zeros((0, *oid.shape), bool))  # silhouettes alone
    shadows = _dilate(edges & ~outlines, _BAND) & ~_dilate(outlines, _BAND)
    return bool(
        float(excess[shadows & in_band].sum()) < 0.5 * total and float(excess[edges & in_band].sum()) < _ON_EDGES * total
    )


# Half of the squared residual in at most this share of the pixels is "in a few pixels"
# (under Gaussian noise half of it lies in about a quarter of them).
_FEW = 0.01


def _is_correlated(r: float, pairs: int, narrower: float) -> bool:
    """`Goodness.correlated` of a neighbour correlation `r` over `pairs` pairs."""
    return math.isfinite(r) and r * math.sqrt(pairs) > _Z_CORRELATED and narrower >= _NARROWER


def _without_noise_limit(
    rounded: bool, weight, used, trend_z, correlated: bool, responses: int, m: int
) -> float:
    """The residual rms over the noise estimated from the target above which a fit with
    no noise given is a misfit.

    Where that estimate measures the noise of every pixel (a float target of one noise
    level: no `rounded` values, rounding `_ROUNDED` or more of its variance; weights 0
    or 1; a squared residual neither growing with the brightness nor `correlated`
    between neighbours, which second differences miss), the
    ratio of a fit that explains the target lies within a few of its spreads of 1 (the
    estimate's, `_ESTIMATE_SPREAD` over the root of its `responses`, and the rms's own
    over `m` channels): the limit is `_EVEN_SPREADS` spreads above 1, and at least
    `_RATIO_EVEN`. Elsewhere (rounding the estimate misses, photon noise whose median
    level it measures, weighted pixels, correlated noise) it is `_RATIO`."""
    w = weight[used]
    even_noise = math.isfinite(trend_z) and trend_z <= _Z_UNEVEN and not correlated
    if rounded or not np.all(w == 1) or not even_noise or responses < 64 or m < 1:
        return _RATIO
    spread = math.sqrt(_ESTIMATE_SPREAD**2 / responses + 0.5 / m)
    return min(_RATIO, max(_RATIO_EVEN, 1 + _EVEN_SPREADS * spread))


def _at_top(img, model, used, clipped, above: float):
    """``(channels, value)``: the used channels (not censored) that hold exactly the
    target's largest value, where the model is brighter by more than `above`."""
    free = used & ~clipped
    if not free.any():
        return np.zeros_like(free), float("nan")
    top = float(img[free].max())
    return free & (img == top) & (model > img + above), top


def _flat_top(at_top, excess, total):
    """``(share, channels)`` where the target looks clipped: at least `_FLAT_TOP`
    channels `at_top` (`_at_top`), whose pixels hold half of `total`, the summed
    `excess` (see `_few_pixels`); else None."""
    n = int(at_top.sum())
    if total <= 0 or n < _FLAT_TOP:
        return None
    share = float(excess[at_top.any(-1)].sum()) / total
    return (min(share, 1.0), n) if share >= 0.5 else None


def _noise_part(weight, used, clipped, variance):
    """Per pixel, the squared weighted residual that the noise alone gives, expected: a
    censored channel (only a residual below the target counts) half of it."""
    per = np.where(used, weight * variance * np.where(clipped, 0.5, 1.0), 0.0)
    return per.sum(-1)


def _share(excess, used_px, region, total) -> float:
    """The share of `total`, the summed `excess` over the used pixels, on `region`,
    within [0, 1] (a part beyond the noise can sum below 0 where the misfit is not)."""
    return min(max(float(excess[region & used_px].sum()) / total, 0.0), 1.0) if total > 0 else 0.0


def _shares(excess, used_px, band, hit):
    """``(edge share, background share, total)`` of `excess` (a squared residual per
    pixel, or its part beyond the noise) over the used pixels: the shares on the
    silhouettes' band and on the model's background away from it, each within [0, 1]
    (a part beyond the noise can sum below 0 in a region where the misfit is not)."""
    total = float(excess[used_px].sum())
    return _share(excess, used_px, band, total), _share(excess, used_px, ~hit & ~band, total), total


def _rgb(values) -> str:
    return "(" + ", ".join(f"{float(x):.3g}" for x in values) + ")"


def _background_differs(img, model, used_px, hit, band, excess, total, ref):
    """``(share, the target's background, the model's)`` where the target shows another
    background than the scene's: on the used pixels the model shows as background away
    from silhouettes (`_BACKGROUND_PIXELS` at least), the target's median differs from the
    model's (constant) background by more than 3 times the noise `ref` and 3 times its
    own spread there (a flat colour, not objects the model lacks), and a share of `excess`
    (the squared residual, or its part beyond the noise) of `_BACKGROUND_SHARE` or more
    lies on the pixels the model shows as background, silhouettes' bands included (a
    target turned over, whose objects lie on the model's background, put 60-66% there
    in random scenes; another background, 100%). Else None."""
    pure = ~hit & ~band & used_px
    if total <= 0 or int(pure.sum()) < _BACKGROUND_PIXELS:
        return None
    theirs, ours = img[pure], model[pure]
    if np.ptp(ours, axis=0).max() > 1e-6 * max(float(np.abs(ours).max()), 1e-12):
        return None  # a background that varies (none of difftrace's): no reference
    seen, shown = np.median(theirs, axis=0), ours[0]
    spread = 1.4826 * np.median(np.abs(theirs - seen), axis=0)
    off = float(np.abs(seen - shown).max())
    if not off > 3 * max(ref, float(spread.max())):
        return None
    share = _share(excess, used_px, ~hit, total)
    return (share, seen, shown) if share >= _BACKGROUND_SHARE else None


def _below_zero(img, model, used, used_px, clipped, ref, excess, total):
    """``(count, lowest, share)`` where the target holds brightness no model makes: on
    the darkest tenth of the used values of the model, the target's median lies below
    zero by more than `_Z_NEGATIVE` times the noise `ref` (an offset; noise, even noise
    underestimated, leaves that median at the model's), and half of `excess` at least
    lies on the pixels with a value that far below zero (`count` values, the lowest
    `lowest`). Else None."""
    if not (math.isfinite(ref) and ref > 0) or total <= 0:
        return None
    free = used & ~clipped
    low = free & (img < -_Z_NEGATIVE * ref)
    if not low.any():
        return None
    dark = free & (model <= np.quantile(model[free], 0.1))
    if not np.median(img[dark]) < -_Z_NEGATIVE * ref:
        return None
    share = _share(excess, used_px, low.any(-1), total)
    return (int(low.sum()), float(img[low].min()), share) if share >= 0.5 else None


def _brighter(img, model, used, clipped, weight, noise2) -> float:
    """The share of the squared residual beyond the noise (`noise2`, each value's noise
    variance, half of it counted on each side) that lies on values where the target is
    brighter than the model: near 1 where the target holds more light than the model
    can make (coefficients capped at 1), near 0.5 for a misfit of either sign (a
    geometry off by a pixel). NaN where nothing lies beyond the noise."""
    free = used & ~clipped
    d = img - model
    r2 = np.where(free, weight * d * d, 0.0)
    half = float(np.sum(np.where(free, weight * noise2, 0.0))) / 2
    up = max(float(r2[d > 0].sum()) - half, 0.0)
    down = max(float(r2[d < 0].sum()) - half, 0.0)
    return up / (up + down) if up + down > 0 else float("nan")


def _few_pixels(per_px, excess, used_px, total):
    """``(m, (row, column) of the largest, their flat indices)`` where half of `total`,
    the summed `excess` (the squared residual, or its part beyond the noise), lies in
    the ``m`` pixels of the largest squared residual, at most `_FEW` of the used ones;
    else None."""
    n = int(used_px.sum())
    if total <= 0 or n == 0:
        return None
    flat = np.where(used_px, per_px, -np.inf).ravel()
    k = max(1, int(_FEW * n))
    top = np.argpartition(flat, -k)[-k:] if k < flat.size else np.arange(flat.size)
    top = top[np.argsort(flat[top])[::-1]]
    m = int(np.searchsorted(np.cumsum(excess.ravel()[top]), 0.5 * total) + 1)
    if m > k:
        return None
    r, c = np.unravel_index(int(top[0]), per_px.shape)
    return m, (int(r), int(c)), top[:m]


def _on_highlights(model, hit, pixels) -> bool:
    """Whether most of `pixels` (flat indices) are among the model's brightest 5% of the
    pixels that show an object: its highlights."""
    shown = model.sum(-1)
    if not hit.any():
        return False
    bright = shown >= np.quantile(shown[hit], 0.95)
    return float(np.mean((bright & hit).ravel()[pixels])) > 0.5


def _tinted(diff, sd, pixels, excess) -> bool:
    """Whether half of the `excess` on `pixels` (flat indices) lies on pixels whose
    weighted residual `diff` ``(h, w, 3)`` has one channel above and another below twice
    the noise `sd`: a colour that the equation's highlight (cs times the lights' colour,
    in every channel) cannot change to."""
    d = diff.reshape(-1, 3)[pixels]
    s = np.broadcast_to(sd, diff.shape).reshape(-1, 3)[pixels]
    mixed = np.any(d > 2 * s, axis=-1) & np.any(d < -2 * s, axis=-1)
    e = np.maximum(excess.ravel()[pixels], 0.0)
    return bool(e.sum() > 0 and e[mixed].sum() >= 0.5 * e.sum())


def _target_noise(img, used, clipped, hit, edges) -> float:
    return _target_noise_count(img, used, clipped, hit, edges)[0]


def _target_noise_count(img, used, clipped, hit, edges) -> tuple[float, int]:
    # Inside objects only: `edges` marks every pixel next to another object or shadow state.
    return _noise_estimate(img, used & ~clipped & (hit & ~edges)[..., None])


def rounding(target) -> float:
    """The rms rounding error of a quantised target (one code step over sqrt(12), over
    the used channels); 0 for an exact one."""
    if target.step is None:
        return 0.0
    used = np.asarray(target.weight) > 0
    q2 = np.asarray(target.step, np.float64) ** 2 / 12
    return math.sqrt(float(q2[used].mean())) if used.any() else 0.0


def target_noise(target, gbuffer, n_objects: int) -> float:
    """The noise standard deviation of `target` (a `fitting.Target`) estimated from the
    target alone, over the smooth pixels of the objects of `gbuffer` (its geometry
    pass); NaN where too few are smooth. The estimate `assess` compares with."""
    oid, edges = pixel_geometry(gbuffer)
    return _target_noise(
        np.asarray(target.image, np.float64),
        np.asarray(target.weight) > 0,
        np.asarray(target.clipped, bool),
        oid < n_objects,
        edges,
    )


# Estimated noise levels of views within this factor of each other are taken as one
# (the estimates' own spread).
_ALIKE = 1.2


def view_levels(noises, scenes, targets, gbuffers) -> list:
    """The noise level of each view of a joint fit, for weighting them: the given ones
    (`noises`, one a view, None where not given), else each target's own estimate with
    its rounding; all 1 where an estimate is missing or they lie within `_ALIKE` of
    each other."""
    if noises[0] is not None:
        return list(noises)
    levels = [
        math.hypot(target_noise(t, g, len(s.objects)), rounding(t)) for s, t, g in zip(scenes, targets, gbuffers)
    ]
    if not all(np.isfinite(levels)) or max(levels) <= _ALIKE * min(levels):
        return [1.0] * len(levels)
    return levels


#: A misfit whose target, sRGB-decoded, fits to a residual at most this many times its
#: noise (and this many times closer to it than the target as given) is named as
#: encoded (`encoded_warning`).
_DECODED = 4.0


#: Encodings a target of codes may have: (what it looks, how its values were decoded
#: for the refit, what decodes it).
_ENCODINGS = (
    ("sRGB-encoded", "difftrace.srgb_decode", dt.srgb_decode),
    (f"gamma-encoded (values to the power 1/{GAMMA})", f"target ** {GAMMA}", gamma_decode),
)


def encoded_warning(given: Goodness, targets, refit) -> str | None:
    """The warning that a fit's targets (a sequence: the views of one fit) look sRGB- or
    gamma-encoded (codes taken for linear brightness), or None: where the fit is
    `unexplained`, every target could be codes (`fitting._target.srgb_decoded`), and
    the same fit to the values decoded (`_ENCODINGS`, each), ``refit(decoded targets)``
    -> its `Goodness`, explains those:
    "consistent", or a residual within `_DECODED` times its noise and `_DECODED` times
    closer to it than `given`'s. Where both decodings are "consistent", the noise
    cannot tell them apart and both are named; else the one consistent, or the
    closest. `fit`, `fit_batch` (each member), `fit_joint` and `fit_texture` (one
    view) ask it."""
    if not given.unexplained() or any(srgb_decoded(t) is None for t in targets):
        return None
    found = []
    for looks, how, decode in _ENCODINGS:
        other = refit([srgb_decoded(t, decode) for t in targets])
        close = other.ratio <= _DECODED and other.ratio * _DECODED <= given.ratio
        if other.verdict == "consistent" or close:
            found.append((other.verdict != "consistent", other.ratio, looks, how, other))
    if not found:
        return None
    explained = [f for f in found if not f[0]]
    if len(explained) > 1:
        looks = " or ".join(f[2] for f in explained) + ", which the noise does not tell apart"
        fits = " and ".join(f"{f[1]:.3g}x with {f[3]}" for f in explained)
        decoded = f"its values, decoded to linear brightness, fit to a residual of {fits} their noise (consistent)"
    else:
        _, ratio, looks, how, other = min(found, key=lambda f: f[:2])
        decoded = (
            f"its values, decoded to linear brightness ({how}), fit to a residual {ratio:.3g}x their noise "
            f"({other.verdict})"
        )
    return (
        f"the target looks {looks}: {decoded}, against {given.ratio:.3g}x as given. A target array is taken as "
        "linear brightness: decode it first (fitting.load_target and difftrace.read_image decode a PNG file "
        "themselves)"
    )


#: Image orientations a target may have been saved in: (how it is turned, where that
#: comes from, how to undo it, the turn).
_ORIENTATIONS = (
    ("upside down", "its rows counted from the bottom (OpenGL, many file formats)", "np.flipud(target)",
     lambda a: a[::-1]),
    ("mirrored left to right", "its columns counted from the right", "np.fliplr(target)", lambda a: a[:, ::-1]),
    ("turned by 180 degrees", "both counted from the other end", "np.rot90(target, 2)", lambda a: a[::-1, ::-1]),
    ("transposed", "rows and columns swapped", "np.swapaxes(target, 0, 1)", lambda a: np.swapaxes(a, 0, 1)),
)


#: How much of the model's object pixels and the target's must coincide (intersection
#: over union) in another orientation to say the target is in it.
_SAME_OBJECTS = 0.85


def _orientation(img, model, used_px, hit, sigma, target) -> str | None:
    """Where the target's objects (its pixels unlike the model's background) match the
    model's objects (`hit`) far better in another orientation than as given: the
    sentence that says so, else None. Needs background in the model's view."""
    if hit.all() or not hit.any() or not used_px.all():
        return None
    background = model[~hit].mean(0)
    if np.ptp(model[~hit], axis=0).max() > 1e-6 * max(float(np.abs(background).max()), 1e-12):
        return None  # a background that varies (none of difftrace's): no reference
    level = 5 * sigma if math.isfinite(sigma) and sigma > 0 else 0.0
    shown = (np.abs(img - background) > max(level, 1e-3 * rms_scale(target))).any(-1)

    def agreement(a):
        return float((a & hit).sum()) / max(float((a | hit).sum()), 1.0)

    given = agreement(shown)
    turns = [(turn(shown), how, why, undo) for how, why, undo, turn in _ORIENTATIONS]
    turned = [(agreement(a), how, why, undo) for a, how, why, undo in turns if a.shape == hit.shape]
    best = max(turned, default=None, key=lambda t: t[0])
    if best is None or best[0] < _SAME_OBJECTS or best[0] - given < 0.1:
        return None
    share, how, why, undo = best
    return (
        f"The target's objects and the model's coincide {share:.0%} with the target {how} and {given:.0%} "
        f"as given: if the target has {why}, fit {undo}"
    )


def assess(target, model, gbuffer, *, noise, n_free, n_objects, dtype) -> Goodness:
    """The `Goodness` of a fit whose model image is `model` ``(h, w, 3)`` (linear) for
    `target` (a `fitting.Target`), with the geometry of `gbuffer`; `noise`: the noise
    standard deviation if known; `n_free`: the parameters fitted."""
    img = np.asarray(target.image, np.float64)
    weight = np.asarray(target.weight, np.float64)
    clipped = np.asarray(target.clipped, bool)
    model = np.asarray(model, np.float64)
    diff = model - img
    diff = np.where(clipped, np.minimum(diff, 0), diff)
    used = weight > 0
    r2 = np.where(used, weight * diff * diff, 0.0)
    m = int(used.sum())
    total = float(r2.sum())
    rms = math.sqrt(total / m) if m else float("nan")
    oid, edges = pixel_geometry(gbuffer)
    hit = oid < n_objects

    used_px = used.any(-1)
    per_px = r2.sum(-1)
    n_used = max(int(used_px.sum()), 1)
    band = _dilate(edges, _BAND)  # a silhouette off by a pixel or two, or blended by a filter
    edge_fraction = float((band & used_px).sum()) / n_used

    estimated, responses = _target_noise_count(img, used, clipped, hit, edges)
    smooth = used & ~clipped & (hit & ~band)[..., None]  # one object's surface, within a pixel pair too
    near, pairs, narrower, chi2_scale = residual_correlation(np.sqrt(weight) * diff, smooth)
    trend, trend_z = brightness_trend(model, r2, used & ~clipped)
    if noise is not None:
        sigma, source = float(noise), "given"
    else:
        sigma, source = estimated, "estimated from the target"
        if not math.isfinite(sigma):
            source = "unavailable"
    # A quantised target (an 8-bit PNG) carries rounding noise of variance step^2 / 12
    # per channel besides the noise: structured on smooth shading, so the estimate from
    # the target's second differences misses it.
    q2 = np.zeros_like(img) if target.step is None else np.asarray(target.step, np.float64) ** 2 / 12
    q2_mean = rounding(target) ** 2
    # Rounding: a residual at the arithmetic's precision is no misfit, whatever the noise.
    floor = 1e-2 * math.sqrt(float(np.finfo(dtype).eps)) * rms_scale(target)
    ref = max(math.sqrt(sigma**2 + q2_mean), floor) if math.isfinite(sigma) else float("nan")
    ratio = rms / ref if math.isfinite(ref) and ref > 0 else float("nan")

    # Smooth structure in the residual (not for an exact fit, nor a target whose
    # rounding, which is not random on slowly varying shading, is most of its noise).
    structure, structure_z, blocks = residual_structure(np.sqrt(weight) * diff, smooth, narrower**2)
    if not rms > floor or (q2_mean > 0 and not q2_mean < _ROUNDED_STRUCTURE * estimated**2):
        structure, structure_z = float("nan"), float("nan")
    structured = math.isfinite(structure_z) and structure_z > _Z_STRUCTURED

    dof = m - int(n_free)
    if noise is not None and dof > 0:
        chi2 = float(np.sum(np.where(used, r2 / (sigma**2 + q2), 0.0)))
        p = _chi2_sf(chi2 / chi2_scale, dof / chi2_scale)
        by_level = p < _P_MISFIT and rms > floor
    else:
        chi2, p = float("nan"), float("nan")
        correlated = _is_correlated(near, pairs, narrower)
        rounded = q2_mean > 0 and not q2_mean < _ROUNDED * estimated**2  # (NaN estimate: rounded)
        limit = _without_noise_limit(rounded, weight, used, trend_z, correlated, responses, m)
        by_level = math.isfinite(ratio) and ratio > limit
    misfit = by_level or structured
    verdict = "misfit" if misfit else ("consistent" if math.isfinite(ratio) else "unknown")

    # Where the residual lies: in a misfit with a noise level at hand, its part beyond
    # the noise (which spreads evenly and would hide where the misfit is).
    excess = per_px
    if misfit and math.isfinite(sigma):
        excess = per_px - _noise_part(weight, used, clipped, sigma**2 + q2)
    edge_share, background_share, total_excess = _shares(excess, used_px, band, hit)
    of_it = "of it" if excess is per_px else "of it beyond the noise"
    at_top, top = _at_top(img, model, used, clipped, 2 * ref if math.isfinite(ref) else 0.0)
    flip = _orientation(img, model, used_px, hit, sigma, target) if misfit else None
    noise2 = sigma**2 + q2 if math.isfinite(sigma) else np.zeros_like(img)  # each value's noise variance
    on_light = False  # a cause that light the model cannot make may explain
    if misfit and not by_level:  # a residual at the noise's level, but smooth over the surfaces
        cause = (
            f"it varies smoothly over the objects' surfaces, as noise does not (its means over {blocks} blocks "
            f"of {_BLOCK}x{_BLOCK} pixels are {structure:.3g} times as large, squared, as noise of the "
            f"residual's own level gives: {structure_z:.0f} spreads): light the model does not produce (a "
            "brightness or exposure that changes across the image, other lights, materials or effects in the "
            "target), or a local minimum; or noise correlated over many pixels (a denoised or heavily filtered "
            "render), for which independent-pixel error bars are too narrow"
        )
        on_light = True
    elif (flat := _flat_top(at_top, excess, total_excess)) is not None:
        share, n = flat
        cause = (
            f"{100 * share:.0f}% {of_it} lies on the {n} channels at the target's largest value, {top:.6g}, "
            "where the model is brighter: the target is clipped (saturated) there, and a clipped channel says "
            "only that the light reached its top; mark them censored (`fitting.make_target(image, scene, "
            f"clipped=image >= {top:.6g})`)"
        )
    elif (below := _below_zero(img, model, used, used_px, clipped, ref, excess, total_excess)) is not None:
        n, lowest, share = below
        cause = (
            f"{100 * share:.0f}% {of_it} lies on pixels with values below zero by more than "
            f"{_Z_NEGATIVE:g} times the noise ({n} values, the lowest {lowest:.3g}), and the target is below "
            "zero where the model is dark: brightness is never negative; the target has an offset "
            "subtracted (a black level, a background or a dark frame): add it back, or mask those pixels "
            "out (`mask=` of fitting.make_target)"
        )
    # a target turned over shows objects on the model's background: not another background
    elif flip is None and (other := _background_differs(img, model, used_px, hit, band, excess, total_excess, ref)):
        share, seen, shown = other
        cause = (
            f"{100 * share:.0f}% {of_it} lies on pixels the model shows as background, where the target reads "
            f"{_rgb(seen)} and the scene's background is {_rgb(shown)}: the target's background is another "
            "(a transparent PNG's reads 0); set the scene's `background` to the target's, or mask the "
            "background out (`mask=` of fitting.make_target)"
        )
    elif (
        edge_share >= 0.5
        and edge_share >= min(0.9, _EDGE_FACTOR * edge_fraction)
        and _share(excess, used_px, edges, total_excess) >= min(0.9, _EDGE_ITSELF * (edges & used_px).sum() / n_used)
    ):
        shading = (
            "; or, where the silhouettes match, the target's shading differs from the equation's at grazing "
            "angles (another highlight or reflectance model, a Fresnel or rim effect: most of the residual lies "
            "inside the silhouettes rather than on them)"
            if _inside_silhouettes(oid, edges, band, excess, used_px)
            else ""
        )
        cause = (
            f"{100 * edge_share:.0f}% {of_it} lies within {_BAND} pixels of silhouettes and shadow borders "
            f"({100 * edge_fraction:.0f}% of the pixels): the model's geometry or antialiasing differs from the "
            "target's (fit with the samples and adaptive setting the target was rendered with; check the "
            f"camera, object and light positions){shading}"
        )
    elif (few := _few_pixels(per_px, excess, used_px, total_excess)) is not None:
        m, (r, c), pixels = few
        where = f"{m} pixel{'s' if m > 1 else ''} ({100 * m / n_used:.2g}% of the pixels; the largest at row {r}, column {c})"
        if _on_highlights(model, hit, pixels):
            tinted = math.isfinite(sigma) and _tinted(np.sqrt(weight) * diff, np.sqrt(noise2), pixels, excess)
            cause = (
                f"half {of_it} lies in {where}, most of them on the model's highlights: highlights the "
                + (
                    "model cannot make, of another colour than the lights' (in most of it, some channels "
                    "brighter and others darker than the model's by over twice the noise: a tinted, metallic "
                    "highlight; cs is one number for the three channels)"
                    if tinted
                    else "model cannot make (brighter than a cs of at most 1 allows, of another shape, or "
                    "from another light)"
                )
            )
            on_light = True
        else:
            cause = (
                f"half {of_it} lies in {where}: outliers the model cannot produce (hot pixels, specks, a "
                "marker, or a small object missing from the scene); mask them (`mask=` of "
                "fitting.make_target) or add what is missing"
            )
    elif background_share >= 0.5:
        cause = (
            f"{100 * background_share:.0f}% {of_it} lies on pixels the model shows as background: the target "
            "has objects where the model has none (check the camera and the objects' positions and sizes)"
        )
    else:
        cause = (
            "it is spread over the objects' surfaces: light the model does not produce (other lights, "
            "materials or effects in the target), or a local minimum"
        )
        on_light = True
    if misfit and on_light and (up := _brighter(img, model, used, clipped, weight, noise2)) >= _BRIGHTER:
        cause = (
            f"{cause}. The target is brighter than the model where it misfits ({100 * up:.0f}% {of_it}): "
            "light the scene cannot make with coefficients of at most 1 (brighter or more lights, more "
            "ambient light, another exposure, or values of 0 to 255 in a float image); check the lights' "
            'intensity and the ambient, scale the target, or fit the intensity (`free=(..., "intensity")`)'
        )
    if flip is not None:
        cause = f"{cause}. {flip}"
    g = Goodness(
        verdict, rms, sigma, source, ratio, chi2, dof, p, edge_fraction, edge_share, background_share, cause,
        math.sqrt(q2_mean), estimated, floor, near, pairs, narrower, chi2_scale, trend, trend_z,
        int(at_top.sum()), top, target.rounded if q2_mean > 0 else "", structure, structure_z, blocks,
    )
    if g.understated():
        cause = f"the residual is at the noise estimated from the target alone ({estimated:.3g}): the noise given is too small"
        g = dataclasses.replace(g, cause=cause)
    return g
