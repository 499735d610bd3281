"""Triangle meshes: watertight intersection, normals, effects, files, gradients, fitting."""

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import difftrace as dt
from difftrace import _mesh, _passes
from helpers import central_difference

CENTRE = np.array([0.3, -0.2, 0.7])


def icosphere(level=2, radius=1.3, centre=CENTRE):
    m = trimesh.creation.icosphere(subdivisions=level)
    return np.asarray(m.vertices) * radius + centre, np.asarray(m.faces)


def cube(half=1.0, centre=(0.0, 0.0, 0.0)):
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half + centre
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1]]
    f += [[2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


def torus(major=1.0, minor=0.35, n=10, m=5):
    """A closed, non-convex mesh (it shadows itself)."""
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    x = (major + minor * np.cos(v)) * np.cos(u)
    z = (major + minor * np.cos(v)) * np.sin(u)
    y = minor * np.sin(v)
    verts = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(n * m).reshape(n, m)
    a, b = idx, np.roll(idx, -1, 0)
    c, d = np.roll(b, -1, 1), np.roll(a, -1, 1)
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces


def _cast(mesh):
    params = tuple(p[..., 0] for p in dt.Mesh.pack([mesh]))
    return jax.jit(lambda o, d: _mesh.ray_mesh(params, tuple(o.T), tuple(d.T)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_rays_at_shared_edges_and_vertices_never_slip_through(dtype):
    # Rays aimed exactly at the vertices, and at points of the shared edges, of a closed
    # mesh, each from outside through the surface there: every one must stop at its
    # target. A crack lets a ray through to the far side (a test whose edge functions
    # are not computed alike for both triangles of an edge lets 41 to 54 of these
    # 22,000 rays through).
    rng = np.random.default_rng(1)
    v, f = icosphere()
    v = v.astype(dtype)
    cast = _cast(dt.Mesh(v, f))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    s = rng.uniform(0, 1, (len(edges), 1)).astype(dtype)
    targets = np.concatenate([v, v[edges[:, 0]] + s * (v[edges[:, 1]] - v[edges[:, 0]])]).astype(dtype)
    radial = targets - CENTRE
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    through = 0
    for _ in range(20):
        out = radial + 0.4 * rng.normal(size=targets.shape)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        enters = np.sum(out * radial, 1) > 0.3  # not grazing: the ray passes through the surface
        o = (targets + 4 * out).astype(dtype)
        d = targets - o
        dist = np.linalg.norm(d, axis=1)
        d = (d / dist[:, None]).astype(dtype)
        t, _ = cast(o, d)
        stopped = np.abs(np.asarray(t, np.float64) - dist) < 1e-3 * dist
        through += int(np.sum(enters & ~stopped))
        assert enters.sum() > 500
    assert through == 0


def test_shadow_segments_through_shared_edges_are_blocked():
    rng = np.random.default_rng(2)
    v, f = icosphere()
    mesh = dt.Mesh(v, f)
    params = tuple(p[..., 0] for p in dt.Mesh.pack([mesh]))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    targets = np.concatenate([v, (v[edges[:, 0]] + v[edges[:, 1]]) / 2])
    out = (targets - CENTRE) / np.linalg.norm(targets - CENTRE, axis=1, keepdims=True)
    out += 0.3 * rng.normal(size=out.shape)
    o = targets + 3 * out
    delta = 2 * (targets - o)  # ends inside the mesh, past the surface
    o, delta = tuple(jnp.asarray(o.T)), jnp.asarray(delta.T)
    segment = _mesh.mesh_blocks(params, o, tuple(delta), bounded=True)
    ray = _mesh.mesh_blocks(params, o, tuple(delta), bounded=False)
    short = _mesh.mesh_blocks(params, o, tuple(0.4 * delta), bounded=True)
    assert np.all(segment) and np.all(ray) and not np.any(short)


def test_degenerate_faces_are_left_out_and_never_nan():
    v, f = cube()
    v = np.concatenate([v, [[0.0, 0.0, -1.0], [0.5, 0.0, -1.0], [1.0, 0.0, -1.0]]])
    degenerate = [[0, 0, 1], [8, 9, 10], [3, 3, 3]]  # repeated vertex, collinear, a point
    mesh = dt.Mesh(v, np.concatenate([f, degenerate]))
    assert mesh.triangles.shape == (12, 3, 3)
    scene = dt.Scene(
        dt.Camera(eye=(2.0, 1.5, -4.0), width=16, height=16), [mesh], [dt.PointLight((3, 4, -3))]
    )
    assert np.isfinite(np.asarray(dt.render(scene))).all()
    with pytest.raises(dt.SceneError, match=r"faces: every one of the 3 faces has zero area"):
        dt.Mesh(v, degenerate)


@pytest.mark.parametrize(
    "vertices,faces,message",
    [
        (
            [[0, 0, 0], [1, 0, 0], [float("nan"), 1, 0]],
            [[0, 1, 2]],
            r"vertices\[2\] must be finite, got \[0.0, 1.0, nan\]|vertices\[2\] must be finite, got \[nan, 1.0, 0.0\]",
        ),
        (
            [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            [[0, 1, 3]],
            r"faces\[0\] = \[0, 1, 3\] names a vertex outside 0..2",
        ),
        (
            [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]],
            [[0, 1, 3, 2]],
            r"faces must be .*shape \(1, 4\) \(triangles only",
        ),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [], r"faces must be .*got empty"),
        ([], [[0, 1, 2]], r"vertices must be .*got empty"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2]], r"vertices must be an \(n, 3\) array.*shape \(3, 2\)"),
        (
            [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            [[0, 1, 1.5]],
            r"faces\[0\] must be integers, got \[0.0, 1.0, 1.5\]",
        ),
    ],
)
def test_bad_meshes_name_the_field_and_value(vertices, faces, message):
    with pytest.raises(dt.SceneError, match=message):
        dt.Mesh(vertices, faces)


def _scene_dict(mesh_entry):
    return {
        "camera": {"eye": [2.0, 1.5, -4.0], "look_at": [0, 0, 0], "fov": 40, "width": 8, "height": 8},
        "objects": [dict(mesh_entry, type="mesh", material={"ci": 0.7, "cs": 0.2, "es": 10})],
        "lights": [{"type": "point", "position": [3, 4, -3], "intensity": 1}],
    }


def test_scene_file_meshes_inline_and_from_files(tmp_path):
    v, f = cube()
    inline = _scene_dict({"vertices": v.tolist(), "faces": f.tolist(), "smooth": False})
    scene = dt.scene_from_dict(inline)
    again = dt.scene_from_dict(dt.scene_to_dict(scene))
    assert eqx.tree_equal(scene, again)
    smooth = dt.scene_from_dict(_scene_dict({"vertices": v.tolist(), "faces": f.tolist()}))
    assert eqx.tree_equal(dt.scene_from_dict(json.loads(json.dumps(dt.scene_to_dict(smooth)))), smooth)
    # A file beside the scene file, in each of the formats trimesh writes.
    folder = tmp_path / "scenes"
    folder.mkdir()
    for ext in ("obj", "ply", "stl", "glb"):
        trimesh.Trimesh(v, f, process=False).export(folder / f"cube.{ext}")
        (folder / f"scene_{ext}.json").write_text(
            json.dumps(_scene_dict({"file": f"cube.{ext}", "smooth": False}))
        )
        loaded = dt.load_scene(folder / f"scene_{ext}.json")
        np.testing.assert_allclose(
            np.asarray(dt.render(loaded)), np.asarray(dt.render(scene)), rtol=1e-6, atol=1e-6, err_msg=ext
        )


@pytest.mark.parametrize(
    "entry,content,message",
    [
        (
            {"file": "missing.obj"},
            None,
            r"objects\[0\].file: mesh file '.*missing.obj' could not be read: no such file",
        ),
        ({"file": "bad.obj"}, "this is not a mesh\n", r"objects\[0\].file: mesh file '.*bad.obj'"),
        ({"file": "empty.obj"}, "", r"objects\[0\].file: mesh file '.*empty.obj'"),
        (
            {"file": "nan.obj"},
            "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n",
            r"objects\[0\].file: mesh file '.*nan.obj': vertices\[2\] must be finite",
        ),
        ({"file": 3}, None, r"objects\[0\].file must be a file name, got 3"),
        (
            {"file": "a.obj", "faces": [[0, 1, 2]]},
            None,
            r"objects\[0\]: give file or vertices and faces, not both",
        ),
        ({"faces": [[0, 1, 2]]}, None, r"objects\[0\].vertices: missing key"),
        (
            {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 5]]},
            None,
            r"objects\[0\].faces\[0\] = \[0, 1, 5\] names a vertex outside",
        ),
        (
            {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]], "smooth": 1},
            None,
            r"objects\[0\].smooth must be true or false, got 1",
        ),
        ({"vertices": "abc", "faces": [[0, 1, 2]]}, None, r"objects\[0\].vertices must be a list of rows"),
    ],
)
def test_bad_mesh_entries_name_the_file_and_field(entry, content, message, tmp_path):
    if content is not None:
        (tmp_path / entry["file"]).write_text(content)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_scene_dict(entry)))
    with pytest.raises(dt.SceneError, match=message):
        dt.load_scene(path)


def test_the_cli_renders_a_mesh_scene(tmp_path):
    from difftrace._cli import main

    v, f = icosphere(1, 1.0, (0.0, 0.0, 0.0))
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "ball.obj")
    (tmp_path / "scene.json").write_text(json.dumps(_scene_dict({"file": "ball.obj"})))
    assert main(["render", str(tmp_path / "scene.json"), "-o", str(tmp_path / "out.png"), "--no-cache"]) == 0
    assert dt.read_image(str(tmp_path / "out.png"))[0].shape == (8, 8, 3)


def test_a_smooth_icosphere_approaches_the_sphere():
    # Against the analytic sphere, ray by ray: a ray that hits one and not the other
    # passes between the inscribed sphere of the faces' planes and the sphere (the
    # faceting of the subdivision level), and the shading normals differ by less than
    # the angle an edge subtends, shrinking with the level.
    cam = dt.Camera(eye=(0.0, 0.0, -4.0), fov=35.0, width=32, height=32)
    eye = np.array([0.0, 0.0, -4.0])
    sphere = dt.trace(dt.Scene(cam, [dt.Sphere((0.0, 0.0, 0.0), 1.0)]).astype(jnp.float64))
    errors = []
    for level in (1, 2, 3):
        v, f = icosphere(level, 1.0, (0.0, 0.0, 0.0))
        gb = dt.trace(dt.Scene(cam, [dt.Mesh(v, f)]).astype(jnp.float64))
        a, b, c = (v[f[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        inscribed = np.min(np.abs(np.sum(n * a, 1)) / np.linalg.norm(n, axis=1))
        differ = np.asarray(gb.hit) != np.asarray(sphere.hit)
        d = np.asarray(sphere.position) - eye[:, None]  # along each pixel's ray (the sphere's hits)
        p = np.asarray(gb.position) - eye[:, None]
        ray = np.where(np.asarray(sphere.hit), d, p)[:, differ]
        ray /= np.linalg.norm(ray, axis=0)
        closest = np.linalg.norm(-eye[:, None] - ray * np.sum(-eye[:, None] * ray, 0), axis=0)
        assert np.all((closest >= inscribed - 1e-12) & (closest <= 1 + 1e-12)), level
        both = np.asarray(gb.hit) & np.asarray(sphere.hit)
        cos = np.sum(np.asarray(gb.normal) * np.asarray(sphere.normal), 0)[both]
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        edge = np.degrees(np.arccos(np.min(np.sum(a * b, 1))))  # unit vertices
        assert angle.max() < edge, (level, angle.max(), edge)
        errors.append(angle.max())
    assert errors[0] > errors[1] > errors[2]


def test_flat_meshes_shade_each_triangle_with_its_normal_turned_to_the_eye():
    v, f = cube()
    for eye in ((2.0, 1.5, -4.0), (0.3, 0.2, 0.1)):  # outside, and inside (two-sided)
        gb = dt.trace(dt.Scene(dt.Camera(eye=eye, width=16, height=16), [dt.Mesh(v, f, smooth=False)]))
        n = np.asarray(gb.normal)[:, np.asarray(gb.hit)]
        d = np.asarray(gb.position)[:, np.asarray(gb.hit)] - np.asarray(eye)[:, None]
        assert np.all(np.isclose(np.abs(n).max(0), 1.0, atol=1e-6))  # axis-aligned faces
        assert np.all(np.sum(n * d, 0) < 0)


def test_effects_of_meshes():
    v, f = cube()
    light = [dt.PointLight((3.0, 4.0, -3.0))]
    flat = dt.Mesh(v, f, smooth=False)
    outside = dt.Scene(dt.Camera(eye=(2.0, 1.5, -4.0)), [flat], light)
    assert dt.effects(outside).shadows == (False,)
    inside = dt.Scene(dt.Camera(eye=(0.2, 0.1, 0.3)), [flat], light)
    assert dt.effects(inside).shadows == (True,)
    assert dt.effects(dt.Scene(outside.camera, [dt.Mesh(v, f)], light)).shadows == (True,)  # smooth
    tv, tf = torus()
    assert dt.effects(dt.Scene(outside.camera, [dt.Mesh(tv, tf, smooth=False)], light)).shadows == (True,)
    open_box = dt.Mesh(v, f[:10], smooth=False)  # not closed
    assert dt.effects(dt.Scene(outside.camera, [open_box], light)).shadows == (True,)
    two = dt.Mesh(np.concatenate([v, v + 3]), np.concatenate([f, f + 8]), smooth=False)  # two pieces
    assert dt.effects(dt.Scene(outside.camera, [two], light)).shadows == (True,)
    # A plane below the mesh, the light above: the mesh shadows the plane, not the reverse.
    floor = dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0))
    fx = dt.effects(dt.Scene(outside.camera, [flat, floor], light))
    assert fx.occluders == ((0,),)


def _random_mesh_scene(seed):
    rng = np.random.default_rng(seed)
    kinds = [cube(), icosphere(1, 1.0, (0.0, 0.0, 0.0)), torus()]
    objects = []
    for _ in range(rng.integers(1, 3)):
        v, f = kinds[rng.integers(len(kinds))]
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        v = v @ q.T * rng.uniform(0.4, 1.0) + rng.uniform(-1.2, 1.2, 3)
        material = dt.Material(rng.uniform(0, 1, 3), rng.uniform(0, 1), 10 ** rng.uniform(0, 2))
        objects.append(dt.Mesh(v, f, material, smooth=bool(rng.integers(2))))
    if rng.integers(2):
        objects.append(dt.Sphere(rng.uniform(-1, 1, 3), rng.uniform(0.2, 0.8), dt.Material(0.6, 0.3, 20.0)))
    if rng.integers(2):
        objects.append(dt.Plane((0.0, -1.5, 0.0), rng.normal(size=3) * 0.2 + (0, 1, 0), dt.Material(0.5)))
    lights = [dt.PointLight(rng.uniform(-5, 5, 3) + (0, 4, 0), rng.uniform(0.2, 1, 3))]
    if rng.integers(2):
        lights.append(dt.DirectionalLight(rng.normal(size=3) - (0, 1, 0), rng.uniform(0.2, 1, 3)))
    theta, phi = rng.uniform(0, 2 * np.pi), rng.uniform(-1.0, 1.0)
    eye = 6 * np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
    camera = dt.Camera(eye=eye, fov=rng.uniform(30, 60), width=10, height=10)
    return dt.Scene(camera, objects, lights, ambient=rng.uniform(0, 0.3)).astype(jnp.float64)


# Two random scenes in CI; HYPOTHESIS_PROFILE=many (as for tests/test_properties.py) runs 200.
SEEDS = 200 if os.environ.get("HYPOTHESIS_PROFILE") == "many" else 2


@pytest.mark.parametrize("seed", range(SEEDS))
def test_random_mesh_scenes_pruned_equals_forced_equals_jit(seed):
    scene = _random_mesh_scene(seed)
    forced = np.asarray(
        dt.render(scene, effects=dt.effects(scene, shadows=True, specular=True, ambient=True))
    )
    pruned = np.asarray(dt.render(scene))
    jitted = np.asarray(jax.jit(dt.render)(scene))
    assert np.isfinite(forced).all()
    np.testing.assert_allclose(pruned, forced, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jitted, forced, rtol=1e-12, atol=1e-12)


def test_many_objects_vectorised_equal_unrolled(monkeypatch):
    # Beyond SELECT_CHAIN_MAX objects the intersections are vectorised over each kind.
    v, f = cube(0.3)
    objects = [
        dt.Mesh(v + (x, 0.0, 0.0), f, dt.Material(0.2 + 0.07 * i))
        for i, x in enumerate(np.linspace(-2, 2, 5))
    ]
    objects += [dt.Sphere((x, 0.8, 0.0), 0.3) for x in np.linspace(-2, 2, 5)]
    objects.append(dt.Plane((0.0, -0.5, 0.0), (0.0, 1.0, 0.0)))
    scene = dt.Scene(
        dt.Camera(eye=(0.5, 2.0, -5.0), width=24, height=16), objects, [dt.PointLight((1, 4, -2))], 0.1
    )
    vectorised = dt.trace(scene)
    monkeypatch.setattr(_passes, "SELECT_CHAIN_MAX", 100)
    unrolled = dt.trace(scene)
    assert eqx.tree_equal(vectorised, unrolled, rtol=1e-6, atol=1e-6)
    assert set(range(5)) <= set(np.unique(np.asarray(vectorised.object_id)).tolist())  # every mesh seen


def _mesh_scene(size=16):
    tv, tf = torus()
    iv, if_ = icosphere(0, 0.5, (1.1, -0.2, -0.6))
    return dt.Scene(
        dt.Camera(eye=(0.0, 2.5, -4.5), look_at=(0.0, -0.2, 0.0), fov=45.0, width=size, height=size),
        [
            dt.Mesh(tv, tf, dt.Material((0.8, 0.3, 0.2), 0.5, 20.0)),
            dt.Mesh(iv, if_, dt.Material((0.2, 0.4, 0.8), 0.4, 12.0), smooth=False),
            dt.Plane((0.0, -0.7, 0.0), (0.0, 1.0, 0.0), dt.Material((0.5, 0.55, 0.5), 0.1, 5.0)),
        ],
        [
            dt.PointLight((-2.0, 4.0, -3.0), (0.8, 0.75, 0.7)),
            dt.PointLight((0.5, 1.5, 4.0), (0.3, 0.35, 0.5)),
        ],
        ambient=0.1,
    ).astype(jnp.float64)


def test_gradients_through_a_mesh_scene_match_finite_differences():
    # (A fit on a mesh scene: tests/test_data_synthetic.py, case "meshes".)
    jax.config.update("jax_enable_x64", True)
    scene = _mesh_scene(8)
    weights = jnp.asarray(np.random.default_rng(0).uniform(size=(8, 8, 3)))
    paths = {
        "ci": lambda t: t.objects[0].material.ci,
        "light": lambda t: t.lights[0].position,
    }
    for name, get in paths.items():

        def f(x, get=get):
            return jnp.sum(weights * dt.render(eqx.tree_at(get, scene, x)))

        g = np.asarray(jax.grad(f)(get(scene)))
        fd = central_difference(f, get(scene), eps=1e-6)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8, err_msg=name)
        assert np.any(g != 0), name
    # Vertex positions are held (no derivative through visibility or the hit points).
    grads = eqx.filter_grad(lambda s: jnp.sum(weights * dt.render(s)))(scene)
    assert not np.any(np.asarray(grads.objects[0].triangles))
    assert np.any(np.asarray(grads.objects[0].material.ci))


def test_the_documented_mesh_entry_loads():
    import pathlib
    import re

    doc = (pathlib.Path(__file__).parents[1] / "docs" / "scene_format.md").read_text()
    entry = json.loads(re.findall(r"```json\n(.*?)```", doc, re.S)[-1])
    scene = dt.scene_from_dict(dict(_scene_dict({}), objects=[entry]))
    assert scene.objects[0].triangles.shape == (4, 3, 3) and not scene.objects[0].smooth


def test_jit_first_in_a_fresh_process_then_eager():
    # jit before anything else has run (no cache holds a concrete value yet), then the
    # eager render, the effects decision and a vmapped shade of a kept G-buffer.
    import subprocess
    import sys

    code = """
import jax, jax.numpy as jnp, numpy as np, trimesh
jax.config.update("jax_enable_x64", True)
import difftrace as dt
m = trimesh.creation.icosphere(subdivisions=1)
v, f = np.asarray(m.vertices), np.asarray(m.faces)
scene = dt.Scene(
    dt.Camera(eye=(0.5, 1.0, -4.0), width=12, height=12),
    [dt.Mesh(v, f, dt.Material((0.8, 0.3, 0.2), 0.5, 20.0), smooth=False),
     dt.Mesh(v * 0.4 + (1.2, 0.0, -0.8), f, dt.Material(0.6, 0.3, 10.0)),
     dt.Plane((0, -1, 0), (0, 1, 0))],
    [dt.PointLight((2.0, 4.0, -3.0))], ambient=0.1).astype(jnp.float64)
jitted = np.asarray(jax.jit(dt.render)(scene))
eager = np.asarray(dt.render(scene))
np.testing.assert_allclose(jitted, eager, rtol=1e-12, atol=1e-12)
assert dt.effects(scene).shadows == (True,)
gb = dt.trace(scene)
es = jnp.asarray([5.0, 20.0, 80.0])
def shade_es(e):
    return dt.shade(gb, scene.with_materials([dt.Material((0.8, 0.3, 0.2), 0.5, e)] + [o.material for o in scene.objects[1:]]))
batch = np.asarray(jax.vmap(shade_es)(es))
for k, e in enumerate(es):
    np.testing.assert_allclose(batch[k], np.asarray(shade_es(e)), rtol=1e-12, atol=1e-14)
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]


def test_adaptive_sampling_refines_the_creases_of_flat_meshes():
    # Inside one object, a flat mesh's normal jumps at its edges: those pixels are refined
    # as silhouettes are, so the adaptive image matches full supersampling there too
    # (without: 47 pixels of a 64x64 cube off by up to 0.15).
    v, f = cube()
    scene = dt.Scene(
        dt.Camera(eye=(3.0, 2.5, -4.0), width=24, height=24),
        [dt.Mesh(v, f, dt.Material((0.8, 0.3, 0.2), 0.3, 20.0), smooth=False)],
        [dt.PointLight((3, 5, -3))],
        0.1,
    ).astype(jnp.float64)
    full = np.asarray(dt.render(scene, samples=3))
    adaptive = np.asarray(dt.render(scene, samples=3, adaptive=True))
    np.testing.assert_allclose(adaptive, full, atol=1e-3)
    assert np.abs(np.asarray(dt.render(scene)) - full).max() > 0.05  # the creases matter
    tiled = np.asarray(dt.render(scene, samples=3, adaptive=True, max_samples=700))
    np.testing.assert_allclose(tiled, adaptive, rtol=1e-12, atol=1e-12)


def test_normals_stored_in_obj_and_ply_files_are_used(tmp_path):
    # A tilted square whose file normals all point along +z: smooth shading uses them
    # (not the geometric normal); flat shading and a file without normals do not.
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.3], [1.0, 1.0, 0.3], [0.0, 1.0, 0.0]]) - (0.5, 0.5, 0.15)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    obj = "".join(f"v {x} {y} {z}\nvn 0 0 1\n" for x, y, z in v) + "f 1//1 2//2 3//3\nf 1//1 3//3 4//4\n"
    (tmp_path / "square.obj").write_text(obj)
    trimesh.Trimesh(v, f, vertex_normals=np.tile([0.0, 0.0, 1.0], (4, 1)), process=False).export(
        tmp_path / "square.ply", vertex_normal=True
    )
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "plain.stl")
    camera = dt.Camera(eye=(0.0, 0.0, 3.0), width=8, height=8, fov=20.0)

    def normals(mesh):
        gb = dt.trace(dt.Scene(camera, [mesh]).astype(jnp.float64))
        return np.asarray(gb.normal)[:, np.asarray(gb.hit)]

    for name in ("square.obj", "square.ply"):
        n = normals(dt.Mesh.from_file(tmp_path / name))
        np.testing.assert_allclose(
            n, np.tile([[0.0], [0.0], [1.0]], (1, n.shape[1])), atol=1e-12, err_msg=name
        )
    tilted = np.array([-0.3, 0.0, 1.0]) / np.linalg.norm([-0.3, 0.0, 1.0])
    for mesh in (
        dt.Mesh.from_file(tmp_path / "square.obj", smooth=False),
        dt.Mesh.from_file(tmp_path / "plain.stl"),
    ):
        n = normals(mesh)
        np.testing.assert_allclose(n, np.tile(tilted[:, None], (1, n.shape[1])), atol=1e-6)


def test_normals_stored_in_gltf_files_are_placed_by_the_node_transforms(tmp_path):
    # One mesh with its own (not geometric) vertex normals, placed twice in a GLB's node
    # graph: once scaled, rotated and moved, once mirrored. Each instance's points move
    # by its matrix and its normals by the inverse transpose; a mirrored one keeps its
    # faces' orientation. A file without stored normals gets computed ones.
    ball = trimesh.creation.icosphere(1)
    own = ball.vertex_normals + (0.3, 0.0, 0.0)
    own /= np.linalg.norm(own, axis=1, keepdims=True)
    placed = trimesh.transformations.compose_matrix(scale=[2, 1, 1], angles=[0.3, 0.2, 0.1], translate=[1, 2, 3])
    mirrored = np.diag([-1.0, 1.0, 1.0, 1.0])
    scene = trimesh.Scene()
    mesh = trimesh.Trimesh(ball.vertices, ball.faces, vertex_normals=own, process=False)
    scene.add_geometry(mesh, node_name="a", geom_name="ball", transform=placed)
    scene.add_geometry(mesh, node_name="b", geom_name="ball", transform=mirrored)
    (tmp_path / "two.glb").write_bytes(scene.export(file_type="glb", include_normals=True))
    got = dt.Mesh.from_file(tmp_path / "two.glb")
    tri, nrm = np.asarray(got.triangles), np.asarray(got.normals)
    assert tri.shape == (2 * len(ball.faces), 3, 3)
    for m in (placed, mirrored):
        v = trimesh.transform_points(ball.vertices, m)
        n = own @ np.linalg.inv(m[:3, :3])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        f = ball.faces[:, ::-1] if np.linalg.det(m[:3, :3]) < 0 else ball.faces
        # the same triangle (corners in order) is somewhere in the joined mesh
        i = np.argmin(np.abs(tri - v[f][:1]).reshape(len(tri), -1).sum(-1))
        np.testing.assert_allclose(tri[i : i + len(f)], v[f], atol=1e-6)
        np.testing.assert_allclose(nrm[i : i + len(f)], n[f], atol=1e-6)
        # mirrored or not, the faces' winding still puts the normals outwards
        area = np.cross(v[f][:, 1] - v[f][:, 0], v[f][:, 2] - v[f][:, 0])
        assert np.all(np.sum(area * (v[f].mean(1) - v.mean(0)), -1) > 0)
    trimesh.Trimesh(ball.vertices, ball.faces, process=False).export(tmp_path / "plain.glb")
    plain = np.asarray(dt.Mesh.from_file(tmp_path / "plain.glb").normals)
    corners = np.asarray(dt.Mesh.from_file(tmp_path / "plain.glb").triangles)
    radial = corners / np.linalg.norm(corners, axis=-1, keepdims=True)
    assert np.all(np.sum(plain * radial, -1) > 0.95)


def test_a_mesh_is_built_from_concrete_numbers():
    v, f = cube()

    @jax.jit
    def build(vertices):
        return dt.Mesh(vertices, f).triangles

    with pytest.raises(dt.SceneError, match=r"vertices is traced: build a Mesh outside jax.jit"):
        build(jnp.asarray(v))
    with pytest.raises(dt.SceneError, match=r"normals must have one row a vertex \(8\), got 3"):
        dt.Mesh(v, f, normals=np.ones((3, 3)))
    # Built outside, a mesh goes through jit as an argument like any object.
    scene = dt.Scene(
        dt.Camera(eye=(2.0, 1.5, -4.0), width=8, height=8), [dt.Mesh(v, f)], [dt.PointLight((3, 4, -3))]
    )
    np.testing.assert_allclose(np.asarray(jax.jit(dt.render)(scene)), np.asarray(dt.render(scene)), atol=1e-6)
