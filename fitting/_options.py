"""The options every fitting driver takes, checked once: a bad one is a `ValueError`
naming it and its value, before any tracing or compiling."""

import math
import numbers

__all__ = ["check_options", "per_member_noise"]


def check_options(
    *, solver=None, solvers=None, start=None, starts=None, noise=None, max_steps=256, rtol=1e-10, atol=1e-10
):
    """Raise `ValueError` for a bad option; `solver` and `start` are checked against
    `solvers` and `starts` where the driver has a choice of them (those given)."""
    if solvers is not None and solver not in solvers:
        raise ValueError(f"solver must be one of {', '.join(solvers)}, got {solver!r}")
    if starts is not None and start not in starts:
        raise ValueError(f"start must be one of {', '.join(starts)}, got {start!r}")
    if noise is not None and not (
        isinstance(noise, numbers.Real) and math.isfinite(float(noise)) and float(noise) > 0
    ):
        if getattr(noise, "shape", None):
            raise ValueError(_an_array("noise", noise))
        raise ValueError(f"noise must be a finite number > 0 (a standard deviation), got {noise!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if (
            isinstance(tol, bool)
            or not isinstance(tol, numbers.Real)
            or not (math.isfinite(tol) and tol >= 0)
        ):
            raise ValueError(f"{name} must be a finite number >= 0, got {tol!r}")
    if rtol == 0 and atol == 0:
        raise ValueError("rtol and atol are both 0: the solver could never stop on its tolerance")


def _an_array(name: str, noise) -> str:
    return (
        f"{name} must be one number > 0 (the standard deviation of every value), got an array of "
        f"shape {tuple(noise.shape)}: for noise that varies over the image, weight each value by "
        "1 / sigma^2 (`weights=` of fitting.make_target) and give noise=1"
    )


def per_member_noise(noise, n: int, what: str, member: str) -> list:
    """`noise` (None, one standard deviation, or one a member: a view or a target) as a
    list of `n`, each entry checked as `check_options` checks one."""
    if noise is None or isinstance(noise, numbers.Real):
        out = [noise] * n
    else:
        if getattr(noise, "ndim", 0) >= 2:  # a noise map, not one a member
            raise ValueError(f"{what}: {_an_array('noise', noise)}")
        out = list(noise)
        if len(out) != n:
            raise ValueError(
                f"{what}: noise has {len(out)} value{'s' * (len(out) != 1)} for {n} {member}{'s' * (n != 1)}: "
                f"give one, or one a {member}"
            )
        for i, x in enumerate(out):
            if getattr(x, "shape", None):
                raise ValueError(f"{what}: {_an_array(f'noise[{i}]', x)}")
            if isinstance(x, bool) or not isinstance(x, numbers.Real):
                raise ValueError(f"{what}: noise[{i}] must be a number (a standard deviation), got {x!r}")
        out = [float(x) for x in out]
    for x in set(out):
        try:
            check_options(noise=x)
        except ValueError as e:
            raise ValueError(f"{what}: {e}") from None
    return out
