"""Gradient-safe primitives (the double-where idiom).

Each function picks a harmless input where the unsafe branch would fire, computes, and
then selects the output, so that neither the value nor the derivative is NaN or inf:
``jnp.where(ok, f(jnp.where(ok, x, safe)), fallback)``.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _vec


def safe_pow(x: Float[Array, "..."], e: Float[Array, "..."]) -> Float[Array, "..."]:
    """``x**e`` for ``x >= 0`` and ``e > 0``, with 0 (and zero derivatives) at ``x <= 0``.

    ``d/de x**e = x**e log x`` is NaN at ``x = 0`` with a plain power; here the log is
    taken of a safe value and the result selected, so every derivative is finite.
    """
    ok = x > 0
    xs = jnp.where(ok, x, jnp.ones_like(x))
    return jnp.where(ok, jnp.exp(e * jnp.log(xs)), jnp.zeros_like(x))


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """``sqrt(max(x, 0))`` with a zero (not infinite) derivative at ``x <= 0``."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, jnp.ones_like(x))), jnp.zeros_like(x))


def safe_normalise(v: Float[Array, "3 ..."]) -> tuple[Float[Array, "3 ..."], Float[Array, "..."]]:
    """Unit vector along ``v`` (component axis first) and its length (`_vec.normalise`).

    A zero vector gives the zero vector and length 0, with finite derivatives.
    """
    unit, length = _vec.normalise(_vec.split(v))
    return jnp.stack(unit), length


def safe_divide(a: Float[Array, "..."], b: Float[Array, "..."], fallback) -> Float[Array, "..."]:
    """``a / b`` where ``b != 0``, ``fallback`` elsewhere, with finite derivatives."""
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, jnp.ones_like(b)), fallback)
