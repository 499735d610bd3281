"""The brightness equation (Ed Falk, comp.graphics, 4 February 1987), and nothing else.

    Brightness = A*Ci + sum over lights k of [ I_k*Ci*(N.L_k) + I_k*Cs*(R_k.E)**Es ]
    R_k = 2 N (N.L_k) - L_k

N is the unit surface normal, L_k the unit vector towards light k, E the unit vector
towards the eye; A the ambient light, I_k light k's RGB intensity; Ci (RGB) and Cs the
coefficients of incident and specular reflection, Es the specular exponent.

The 1987 note prints the specular term as ``(R.L)**Es``. Its own prose says the opposite:
"If you and the light source are close to the same angle from the surface, the specular
reflection is bright", i.e. the viewer's angle matters, and R.L = 2(N.L)^2 - 1 does not
depend on the eye at all. So R.E is meant, and R.E is what is computed here.

Negative dot products contribute nothing: max(0, N.L_k) (the light is behind the
surface), max(0, R_k.E) (the highlight points away). The specular term of light k counts
only where N.L_k > 0, so there are no highlights on the dark side. Shadowed lights arrive
here with N.L_k = 0. The ambient term is added once, never per light, never shadowed.

The specular term takes R.E as its logarithm (`log_rdote`, computed once by the geometry
pass): ``max(0, R.E)**Es = exp(Es * log R.E)``, so a shading step, which runs every
solver step, takes one exponential per light and sample instead of a logarithm and an
exponential (the shading pass's time: `benchmarks/render_speed.py`).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._safe import safe_exp_times, safe_log

__all__ = ["brightness", "diffuse_light", "log_rdote", "specular_light"]


def _column(x: Float[Array, " c"], ndim: int) -> Float[Array, "c ..."]:
    return x.reshape(x.shape + (1,) * ndim)


def _per_channel(x: Float[Array, "..."], c: int, copies: bool) -> Float[Array, "c ..."]:
    """A per-sample factor `x` for each of `c` channels: broadcast (``x[None]``), or, with
    `copies`, stacked as `c` rows. The values are the same. In reverse mode the copies
    are summed element-wise, where a broadcast becomes a reduction over the short
    leading channel axis, which XLA's CPU backend ran about ten times slower than the
    rest of the shading gradient; in forward mode (the fits' Jacobians) the broadcast is
    the faster (`benchmarks/grad_speed.py`, `benchmarks/fit_speed.py`)."""
    return jnp.stack([x] * c) if copies else x[None]


def diffuse_light(
    ambient: Float[Array, " c"] | None,
    intensity: Float[Array, "c k"],
    ndotl: Float[Array, "k ..."],
    *,
    copies: bool = False,
) -> Float[Array, "c ..."]:
    """``A + sum_k I_k*max(0, N.L_k)``: the light that Ci multiplies (samples may have
    several trailing axes). `copies`: see `brightness`."""
    shape = (intensity.shape[0],) + ndotl.shape[1:]
    ndim = ndotl.ndim - 1
    out = (
        jnp.zeros(shape, ndotl.dtype) if ambient is None else jnp.broadcast_to(_column(ambient, ndim), shape)
    )
    # Sums over lights are written out: a (c, k) @ (k, n) product with k of 1 to 8 is
    # slower on the CPU than k fused multiply-adds.
    c = intensity.shape[0]
    for j in range(ndotl.shape[0]):
        out = out + _column(intensity[:, j], ndim) * _per_channel(jnp.maximum(ndotl[j], 0), c, copies)
    return out


def log_rdote(ndotl: Float[Array, "k ..."], rdote: Float[Array, "k ..."]) -> Float[Array, "k ..."]:
    """``log max(0, R.E)`` where the specular term of a light counts (N.L > 0), ``-inf``
    (log 0) elsewhere: what `specular_light` and `brightness` take for R.E."""
    return jnp.where(ndotl > 0, safe_log(rdote), -jnp.inf)


def specular_light(
    intensity: Float[Array, "c k"],
    log_rdote: Float[Array, "k ..."],
    es: Float[Array, "..."],
    *,
    copies: bool = False,
) -> Float[Array, "c ..."]:
    """``sum_k I_k*max(0, R_k.E)**Es`` over the lights with N.L_k > 0: what Cs multiplies,
    from `log_rdote`. `es` broadcasts against the sample axes (one per sample, or per
    block of samples). `copies`: see `brightness`."""
    ndim = log_rdote.ndim - 1
    out = jnp.zeros((intensity.shape[0],) + log_rdote.shape[1:], log_rdote.dtype)
    shape = jnp.broadcast_shapes(log_rdote.shape[1:], jnp.shape(es))
    for j in range(log_rdote.shape[0]):
        power = jnp.broadcast_to(safe_exp_times(es, log_rdote[j]), shape)
        out = out + _column(intensity[:, j], ndim) * _per_channel(power, intensity.shape[0], copies)
    return out


def brightness(
    ci: Float[Array, "c ..."],
    cs: Float[Array, "..."],
    es: Float[Array, "..."],
    ambient: Float[Array, " c"] | None,
    intensity: Float[Array, "c k"],
    ndotl: Float[Array, "k ..."],
    log_rdote: Float[Array, "k ..."] | None,
    *,
    copies: bool = False,
) -> Float[Array, "c ..."]:
    """Brightness of n surface samples in c colour channels (1 or 3), lit by k lights.

    The sample axes ``*n`` may be several (a blocked layout); the materials broadcast
    against them (one per sample, or one per block).

    ``B = Ci * diffuse_light + Cs * specular_light``: linear in (Ci, Cs) for a fixed Es.
    `log_rdote` is `log_rdote(ndotl, rdote)` (the G-buffer keeps it). `ambient=None`
    leaves out the ambient term and `log_rdote=None` the specular term (the effects a
    scene does not call for); otherwise this is the equation above, exactly. The power
    is gradient-safe: ``max(0, R.E)**Es`` and its Es-derivative are 0 where R.E <= 0 or
    N.L <= 0, and finite for Es from 1 to 1e4.

    `copies=True` gives the per-sample factors (N.L, the powers, Cs) to the colour
    channels as copies instead of broadcasts: the same values, a reverse-mode gradient
    several times faster on the CPU, a forward-mode one slower (`render` and `shade` use
    it; the fits' Jacobians, in forward mode, do not).
    """
    out = ci * diffuse_light(ambient, intensity, ndotl, copies=copies)  # A*Ci + sum_k I_k*Ci*(N.L_k)
    if log_rdote is not None and ndotl.shape[0]:
        spec = specular_light(intensity, log_rdote, es, copies=copies)  # sum_k I_k*(R_k.E)**Es
        out = out + _per_channel(jnp.broadcast_to(cs, spec.shape[1:]), spec.shape[0], copies) * spec
    return out
