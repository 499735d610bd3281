"""How a bad value is reported: `SceneError`, and converters whose errors name their field."""

import jax
import numpy as np

__all__ = ["SceneError", "named", "shown"]


class SceneError(ValueError):
    """A scene (file or object) with a bad value; the message names the field and value."""


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def shape_of(x):
    """The shape of an array, a number (``()``) or a flat list of numbers; else None."""
    if _is_array(x):
        return tuple(np.shape(x))
    if isinstance(x, (int, float)):
        return ()
    if isinstance(x, (list, tuple)) and all(isinstance(v, (int, float)) for v in x):
        return (len(x),)
    return None


def shown(x) -> str:
    """`x` in a message: an array by its shape, a number or a short list as written."""
    if _is_array(x):
        return f"an array of shape {tuple(np.shape(x))}"
    name = type(x).__name__
    article = "an" if name[0] in "aeiou" else "a"
    if shape_of(x) is not None or isinstance(x, str):
        return f"{x!r} ({article} {name})"
    if isinstance(x, (list, tuple)):
        return f"{article} {name} of {len(x)} values"
    return f"{article} {name}"


class named:
    """A field's converter (`base`) whose refusal is a `SceneError` naming the field
    (`where`, e.g. ``"Camera.up"``) and the value given. `base` stays the converter's
    identity for the checks that read it (`_validate.check_leaves`)."""

    def __init__(self, base, where: str):
        self.base, self.where = base, where

    def __call__(self, x):
        try:
            return self.base(x)
        except (ValueError, TypeError) as e:
            raise SceneError(f"{self.where}: {e}; given {shown(x)}") from None
