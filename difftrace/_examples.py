"""Scenes shipped with the package (``difftrace/scenes/*.json``)."""

import importlib.resources

from ._scene import Scene
from ._scene_file import load_scene

__all__ = ["example_scene", "EXAMPLE_SCENES"]

EXAMPLE_SCENES = ("three_spheres", "one_sphere")


def example_scene(name: str = "three_spheres", *, dtype=None, size: int | None = None) -> Scene:
    """A shipped scene: ``"three_spheres"`` (three spheres on a plane, two coloured
    point lights, shadows; the default) or ``"one_sphere"``. `size` overrides the image
    width and height (a square image)."""
    if name not in EXAMPLE_SCENES:
        raise ValueError(f"example scene must be one of {EXAMPLE_SCENES}, got {name!r}")
    with importlib.resources.as_file(importlib.resources.files(__package__) / "scenes" / f"{name}.json") as p:
        scene = load_scene(p, dtype=dtype)
    if size is not None:
        import equinox as eqx

        cam = scene.camera
        cam = type(cam)(cam.eye, cam.look_at, cam.up, cam.fov, width=size, height=size)
        scene = eqx.tree_at(lambda s: s.camera, scene, cam)
    return scene
