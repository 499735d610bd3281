"""Which effects a scene calls for, and why.

The decision is static: it chooses which work the compiled program contains. It is made
from the scene's structure and, where the numbers are concrete (not traced under `jit`),
from their values. Every rule is exact: an effect is pruned only where it cannot change
the image, so pruning changes the image by float rounding at most.
"""

import dataclasses

import jax
import numpy as np

from ._scene import Scene, unknown_kind
from ._texture import Texture
from ._validate import check_leaves

__all__ = ["Effects", "effects", "for_any_materials", "missing_for"]


@dataclasses.dataclass(frozen=True)
class Effects:
    """The effects compiled into a render (hashable: usable as a static argument).

    - `shadows`: one flag per light, in `scene.lights` order: trace shadow rays to it.
    - `occluders`: per light, the indices into `scene.objects` its shadow rays are tested
      against (``()`` where `shadows` is off); an empty `occluders` (the default) means
      every object for every light with shadows.
    - `specular`: evaluate the specular term.
    - `ambient`: add the ambient term.
    - `channels`: 3, or 1 where every colour in the scene is grey (computed once, copied).
    - `textures`: compute texture coordinates (some material has a `difftrace.Texture`).
    - `reasons`: why each choice was made, in words (not part of equality).
    """

    shadows: tuple[bool, ...]
    specular: bool
    ambient: bool
    channels: int
    reasons: tuple[str, ...] = dataclasses.field(default=(), compare=False)
    occluders: tuple[tuple[int, ...], ...] = ()
    textures: bool = False

    def __post_init__(self):
        if self.channels not in (1, 3):
            raise ValueError(f"Effects.channels must be 1 or 3, got {self.channels}")
        if self.occluders:
            if len(self.occluders) != len(self.shadows):
                raise ValueError(
                    f"Effects.occluders needs one entry per light ({len(self.shadows)}), got {len(self.occluders)}"
                )
            for k, (on, occ) in enumerate(zip(self.shadows, self.occluders)):
                if on != bool(occ):
                    raise ValueError(
                        f"Effects.occluders[{k}] = {occ} disagrees with shadows[{k}] = {on} "
                        "(a light has shadow rays exactly where it has occluders)"
                    )

    def occluders_of(self, k: int, n_objects: int) -> tuple[int, ...]:
        """The objects light `k`'s shadow rays are tested against."""
        if not self.shadows[k]:
            return ()
        return self.occluders[k] if self.occluders else tuple(range(n_objects))

    def __str__(self) -> str:
        return "\n".join(self.reasons)


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(xs))


def _occluders(scene: Scene, k: int) -> tuple[tuple[int, ...], str]:
    """The objects that may stand between a visible point and light `k`, and why.

    Each kind says what may be assumed of it (`AbstractObject`): whether it may shadow
    itself (a convex object only with the eye inside it), whether it hides everything it
    could shadow from this light (a plane with the eye and the light on one side), and
    whether it can stand between another object and the light. An object that hides
    what it could shadow, or none of whose pairs with another receiver may occlude, is
    left out of light `k`'s shadow rays.
    """
    light = scene.lights[k]
    objs = scene.objects
    eye = scene.camera.eye
    if not objs:
        return (), "no objects"
    occluders, first = [], None
    for j, occluder in enumerate(objs):
        if occluder.hides_what_it_could_shadow(light, eye):
            continue
        if occluder.may_shadow_itself(eye):
            occluders.append(j)
            first = first or f"objects[{j}] ({occluder.kind}) {occluder.self_shadow_why}"
            continue
        for i, receiver in enumerate(objs):
            if i != j and not occluder.cannot_occlude(receiver, light):
                occluders.append(j)
                first = first or f"objects[{j}] ({occluder.kind}) may shadow objects[{i}] ({receiver.kind})"
                break
    if not occluders:
        if len(objs) == 1:
            return (), "one convex object seen from outside cannot shadow itself"
        return (), "no object can stand between a visible point and this light"
    left_out = [j for j in range(len(objs)) if j not in occluders]
    why = first + f"; shadow rays test objects {occluders}"
    if left_out:
        why += f" (not {left_out}: cannot stand between a visible point and this light)"
    return tuple(occluders), why


def _checked_occluders(occluders, n_lights: int, n_objects: int) -> tuple[tuple[int, ...], ...]:
    """`occluders` as given to `effects`, checked: one tuple of object indices a light.
    (Not annotated: a wrong value gets these messages, not a type checker's.)"""
    occluders = tuple(occluders)
    for k, occ in enumerate(occluders):
        if not isinstance(occ, (tuple, list)) or not all(
            isinstance(j, (int, np.integer)) and not isinstance(j, bool) for j in occ
        ):
            raise ValueError(f"occluders[{k}] must be a tuple of object indices (integers), got {occ!r}")
    if len(occluders) != n_lights:
        raise ValueError(f"occluders needs {n_lights} entries (one per light), got {len(occluders)}")
    for k, occ in enumerate(occluders):
        bad = [int(j) for j in occ if not 0 <= j < n_objects]
        if bad:
            raise ValueError(f"occluders[{k}] names objects {bad}; the scene has {n_objects}")
    return tuple(tuple(int(j) for j in occ) for occ in occluders)


def _values(x):
    """A material coefficient's numbers: a `Texture`'s texels, or the value."""
    return x.values if isinstance(x, Texture) else x


def textured(scene: Scene) -> list[str]:
    """The field paths of the scene's textured coefficients (`difftrace.Texture`)."""
    return [f"objects[{i}].material.{k}" for i, o in enumerate(scene.objects) for k in o.material.textures]


def _colours(scene: Scene) -> list[tuple[str, object]]:
    """Every RGB value of the scene, with its field path: what one channel must fit."""
    named = [("ambient", scene.ambient), ("background", scene.background)]
    named += [(f"objects[{i}].material.ci", _values(o.material.ci)) for i, o in enumerate(scene.objects)]
    named += [(f"lights[{k}].intensity", light.intensity) for k, light in enumerate(scene.lights)]
    return named


def _is_grey(x) -> bool:
    x = np.asarray(x)
    return bool(np.all(x[..., 0] == x[..., 1]) and np.all(x[..., 1] == x[..., 2]))


def effects(
    scene: Scene,
    *,
    shadows: bool | tuple[bool, ...] | None = None,
    occluders: tuple[tuple[int, ...], ...] | None = None,
    specular: bool | None = None,
    ambient: bool | None = None,
    channels: int | None = None,
) -> Effects:
    """Decide which effects `scene` calls for; a keyword given forces that choice.

    `shadows` forces shadow rays on or off per light (on: tested against every object);
    `occluders` gives each light's tested objects (indices into `scene.objects`; ``()``
    for no shadow rays), instead of `shadows`.

    `print(difftrace.effects(scene))` explains each decision. Forcing an effect on is
    always exact; forcing one off that the scene needs changes the image (on purpose).
    """
    why = unknown_kind(scene.objects, scene.lights)  # a traced scene is unchecked: never guess a kind
    if why is not None:
        raise TypeError(why)
    check_leaves(scene)
    reasons = []
    n_lights = len(scene.lights)
    if _concrete(scene):
        scene = jax.device_get(scene)  # one transfer of every leaf, then plain numpy
    n_objects = len(scene.objects)
    if shadows is not None and occluders is not None:
        raise ValueError("give shadows or occluders, not both")
    if occluders is not None:
        occluders = _checked_occluders(occluders, n_lights, n_objects)
        reasons.append(f"occluders: {occluders}: forced")
    elif shadows is None:
        found = []
        for k in range(n_lights):
            occ, why = _occluders(scene, k)
            found.append(occ)
            reasons.append(f"shadows[{k}]: {'on' if occ else 'off'}: {why}")
        occluders = tuple(found)
    else:
        flags = (bool(shadows),) * n_lights if isinstance(shadows, bool) else tuple(shadows)
        if len(flags) != n_lights:
            raise ValueError(f"shadows needs {n_lights} flags (one per light), got {len(flags)}")
        occluders = tuple(tuple(range(n_objects)) if on else () for on in flags)
        reasons.append(f"shadows: {flags}: forced (every object an occluder)")
    shadow_flags = tuple(bool(occ) for occ in occluders)

    css = [_values(o.material.cs) for o in scene.objects]
    if specular is None:
        if n_lights == 0 or not scene.objects:
            specular, why = False, "no lights or no objects"
        elif not _concrete(css):
            specular, why = True, "cs is traced, so it may be > 0"
        else:
            specular = any(bool(np.any(np.asarray(c) != 0)) for c in css)
            why = "some material has cs != 0" if specular else "every material has cs = 0"
        reasons.append(f"specular: {'on' if specular else 'off'}: {why}")
    else:
        reasons.append(f"specular: {'on' if specular else 'off'}: forced")

    if ambient is None:
        if not scene.objects:
            ambient, why = False, "no objects"
        elif not _concrete(scene.ambient):
            ambient, why = True, "ambient is traced"
        else:
            ambient = bool(np.any(np.asarray(scene.ambient) != 0))
            why = "A != 0" if ambient else "A = 0"
        reasons.append(f"ambient: {'on' if ambient else 'off'}: {why}")
    else:
        reasons.append(f"ambient: {'on' if ambient else 'off'}: forced")

    if channels is None:
        colours = [c for _, c in _colours(scene)]
        if not _concrete(colours):
            channels, why = 3, "colours are traced"
        elif all(_is_grey(c) for c in colours):
            channels, why = 1, "every colour in the scene is grey"
        else:
            channels, why = 3, "some colour is not grey"
        reasons.append(f"channels: {channels}: {why}")
    else:
        reasons.append(f"channels: {channels}: forced")

    maps = textured(scene)
    reasons.append(
        f"textures: on: {maps[0]} is a texture" if maps else "textures: off: no material has a texture"
    )
    return Effects(
        shadow_flags, bool(specular), bool(ambient), int(channels), tuple(reasons), occluders, bool(maps)
    )


def for_any_materials(fx: Effects, scene: Scene) -> Effects:
    """`fx` with every effect that shading some materials, light intensities or ambient
    light may need kept on: the specular term (where the scene has lights and objects),
    the ambient term (where it has objects) and three channels. Only the geometry's
    choices (the shadow rays) stay pruned: a G-buffer traced with these shades and
    differentiates exactly for any values of what shading reads."""
    has = bool(scene.objects)
    specular = fx.specular or (has and bool(scene.lights))
    ambient = fx.ambient or has
    if (specular, ambient, fx.channels) == (fx.specular, fx.ambient, 3):
        return fx
    reasons = tuple(r for r in fx.reasons if r.startswith(("shadows", "occluders", "textures")))
    reasons += (
        f"specular: {'on' if specular else 'off'}: kept for any materials (a G-buffer for shading)",
        f"ambient: {'on' if ambient else 'off'}: kept for any ambient light (a G-buffer for shading)",
        "channels: 3: kept for any colours (a G-buffer for shading)",
    )
    return dataclasses.replace(fx, specular=specular, ambient=ambient, channels=3, reasons=reasons)


def missing_for(fx: Effects, scene: Scene) -> str | None:
    """Why shading concrete `scene` needs an effect that `fx` pruned (None if it needs
    none): a material with cs != 0 without the specular term, a nonzero ambient light
    without the ambient term, a colour that is not grey with one channel, a texture
    without texture coordinates (whatever the values)."""
    maps = textured(scene)
    if maps and not fx.textures:
        return f"{maps[0]} is a texture, which needs texture coordinates"
    if fx.specular and fx.ambient and fx.channels == 3:
        return None
    if not _concrete(scene):
        return None
    scene = jax.device_get(scene)
    if not fx.specular and scene.lights:
        for i, o in enumerate(scene.objects):
            cs = np.asarray(_values(o.material.cs))
            if np.any(cs != 0):
                return f"objects[{i}].material.cs = {float(cs.max()):g} needs the specular term"
    if not fx.ambient and scene.objects and np.any(np.asarray(scene.ambient) != 0):
        return f"ambient = {np.asarray(scene.ambient).tolist()} needs the ambient term"
    if fx.channels == 1:
        for name, c in _colours(scene):
            if not _is_grey(c):
                return f"{name} = {np.asarray(c).tolist()} is not grey, and the G-buffer has one channel"
    return None
