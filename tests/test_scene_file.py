"""The JSON scene format: exact round trip, and one clear error per kind of bad file."""

import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from helpers import sphere_on_plane

GOOD = dt.scene_to_dict(sphere_on_plane(size=8))


def test_round_trip_is_exact(tmp_path):
    scene = sphere_on_plane(size=8)
    # Awkward floats: ones that need all 17 digits.
    scene = scene.with_materials([dt.Material(jnp.asarray([0.1, 1 / 3, 2 / 3]), 0.1 + 0.2, 1e4 / 7)] * 3)
    p = tmp_path / "s.json"
    dt.save_scene(scene, p)
    back = dt.load_scene(p)
    for a, b in zip(jax.tree.leaves(scene), jax.tree.leaves(back)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree.structure(scene) == jax.tree.structure(back)
    dt.save_scene(back, tmp_path / "t.json")
    assert (tmp_path / "s.json").read_text() == (tmp_path / "t.json").read_text()


def test_shipped_scenes_load():
    for name in dt.EXAMPLE_SCENES:
        s = dt.example_scene(name)
        assert s.camera.width == 256
    assert dt.example_scene(size=32).camera.height == 32


def _bad(edit):
    d = copy.deepcopy(GOOD)
    edit(d)
    return d


def _set(path, value):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value

    return edit


def _del(path):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]

    return edit


CASES = [
    ("missing key", _del(["objects", 0, "radius"]), "objects[0].radius: missing key"),
    ("missing camera", _del(["camera"]), "camera: missing key"),
    (
        "colour length",
        _set(["objects", 0, "material", "ci"], [0.1, 0.2]),
        "objects[0].material.ci must have 3 numbers, got 2",
    ),
    ("negative radius", _set(["objects", 0, "radius"], -1.0), "objects[0].radius must be > 0, got -1.0"),
    ("es zero", _set(["objects", 2, "material", "es"], 0.0), "objects[2].material.es must be > 0, got 0.0"),
    (
        "es negative",
        _set(["objects", 2, "material", "es"], -3),
        "objects[2].material.es must be > 0, got -3.0",
    ),
    (
        "ci above 1",
        _set(["objects", 1, "material", "ci"], [0.5, 1.5, 0.5]),
        "objects[1].material.ci must lie in [0, 1], got [0.5, 1.5, 0.5]",
    ),
    (
        "cs negative",
        _set(["objects", 1, "material", "cs"], -0.1),
        "objects[1].material.cs must lie in [0, 1], got -0.1",
    ),
    (
        "unknown type",
        _set(["objects", 1, "type"], "cube"),
        "objects[1].type must be 'mesh', 'plane' or 'sphere', got 'cube'",
    ),
    (
        "unknown light",
        _set(["lights", 0, "type"], "spot"),
        "lights[0].type must be 'point' or 'directional', got 'spot'",
    ),
    (
        "zero direction",
        _set(["lights", 1, "direction"], [0, 0, 0]),
        "lights[1].direction must not be the zero vector",
    ),
    (
        "zero normal",
        _set(["objects", 1, "normal"], [0, 0, 0]),
        "objects[1].normal must not be the zero vector",
    ),
    ("nan", _set(["objects", 0, "center"], [0.0, float("nan"), 0.0]), "objects[0].center must be finite"),
    ("inf", _set(["ambient"], float("inf")), "scene.ambient must be finite"),
    ("wrong type", _set(["objects", 0, "radius"], "big"), "objects[0].radius must be a number, got 'big'"),
    ("bool", _set(["objects", 0, "radius"], True), "objects[0].radius must be a number, got True"),
    ("typo key", _set(["objects", 0, "radious"], 1.0), "objects[0]: unknown key 'radious'"),
    ("zero fov", _set(["camera", "fov"], 0.0), "camera.fov must lie in (0, 180) degrees, got 0.0"),
    ("zero width", _set(["camera", "width"], 0), "camera.width must be >= 1, got 0"),
    ("fractional height", _set(["camera", "height"], 2.5), "camera.height must be an integer, got 2.5"),
    (
        "eye at look_at",
        _set(["camera", "look_at"], GOOD["camera"]["eye"]),
        "camera.look_at must differ from camera.eye",
    ),
    ("negative intensity", _set(["lights", 0, "intensity"], -1.0), "lights[0].intensity must be >= 0"),
    ("objects not a list", _set(["objects"], {}), "objects must be a list"),
    ("object not a dict", _set(["objects", 0], 3), "objects[0] must be an object"),
    ("bad format", _set(["format"], 7), "format must be 1, got 7"),
]


@pytest.mark.parametrize("name,edit,message", CASES, ids=[c[0] for c in CASES])
def test_bad_scene_names_field_and_value(name, edit, message, tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(_bad(edit)))
    with pytest.raises(dt.SceneError) as err:
        dt.load_scene(p)
    assert message in str(err.value)
    assert isinstance(err.value, ValueError)


def test_not_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{ this is not json")
    with pytest.raises(dt.SceneError, match="is not valid JSON: line 1 column 3"):
        dt.load_scene(p)


def test_missing_file(tmp_path):
    with pytest.raises(dt.SceneError, match="could not be read"):
        dt.load_scene(tmp_path / "nope.json")


def test_render_checks_concrete_scenes():
    s = sphere_on_plane(size=4)
    bad = s.with_materials([dt.Material(0.5, 0.5, -1.0)] * 3)
    with pytest.raises(dt.SceneError, match=r"objects\[0\].material.es must be > 0, got -1.0"):
        dt.render(bad)


def test_documented_example_is_the_shipped_scene_and_loads():
    import pathlib
    import re

    doc = (pathlib.Path(__file__).parents[1] / "docs" / "scene_format.md").read_text()
    block = re.search(r"```json\n(.*?)```", doc, re.S).group(1)
    shipped = pathlib.Path(dt.__file__).parent / "scenes" / "three_spheres.json"
    assert json.loads(block) == json.loads(shipped.read_text())
    dt.scene_from_dict(json.loads(block))


def test_a_new_kind_is_one_class_and_its_registration():
    import ast
    import pathlib

    import jax.numpy as jnp
    from jaxtyping import Array, Float

    from difftrace import _scene
    from difftrace._sphere import Sphere
    from difftrace._validate import _finite

    root = pathlib.Path(dt.__file__).parent
    for module in ("_validate.py", "_scene_file.py", "_effects.py", "_passes.py", "_trace.py"):
        names = {n.id for n in ast.walk(ast.parse((root / module).read_text())) if isinstance(n, ast.Name)}
        assert not names & {"Sphere", "Plane", "Mesh"}, module

    class Dot(_scene.AbstractObject):
        """A kind of its own: a ball of radius 0.5 (its geometry borrowed from spheres)."""

        center: Float[Array, "3"]
        material: dt.Material
        kind = "dot"
        json_fields = {"center": "vector"}
        trace_order = 2

        def __init__(self, center, material):
            self.center, self.material = jnp.asarray(center, jnp.float64), material

        def check(self, path):
            _finite(f"{path}.center", self.center)

        def may_shadow_itself(self, eye):
            return Sphere(self.center, 0.5).may_shadow_itself(eye)

        def hides_what_it_could_shadow(self, light, eye):
            return False

        def cannot_occlude(self, receiver, light):
            return False

        def bounding_sphere(self):
            return np.asarray(self.center, np.float64), 0.5

        @staticmethod
        def pack(objects):
            return Sphere.pack([Sphere(o.center, 0.5) for o in objects])

        distance = staticmethod(Sphere.distance)
        blocks = staticmethod(Sphere.blocks)
        normal_table = staticmethod(Sphere.normal_table)
        shading_normal = staticmethod(Sphere.shading_normal)

    _scene.register(Dot)
    try:
        base = dt.example_scene("three_spheres", size=16)
        material = dt.Material((0.9, 0.2, 0.1), 0.5, 20.0)
        with_dot = dt.Scene(base.camera, base.objects + (Dot((0.3, 0.5, 1.0), material),), base.lights, 0.1)
        with_ball = dt.Scene(
            base.camera, base.objects + (dt.Sphere((0.3, 0.5, 1.0), 0.5, material),), base.lights, 0.1
        )
        d = dt.scene_to_dict(with_dot)
        assert d["objects"][4] == {
            "type": "dot",
            "center": [0.3, 0.5, 1.0],
            "material": d["objects"][4]["material"],
        }
        assert type(dt.scene_from_dict(d).objects[4]) is Dot
        bad = dict(d, objects=d["objects"][:4] + [dict(d["objects"][4], center=[0.0, 1e400, 0.0])])
        with pytest.raises(dt.SceneError, match=r"objects\[4\].center must be finite"):
            dt.scene_from_dict(bad)
        assert dt.effects(with_dot).shadows == dt.effects(with_ball).shadows
        np.testing.assert_array_equal(np.asarray(dt.render(with_dot)), np.asarray(dt.render(with_ball)))
    finally:
        _scene.OBJECT_KINDS.pop("dot")
