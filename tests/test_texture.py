"""Textures: a material coefficient that varies over a sphere or a plane."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from helpers import central_difference, numpy_shading

jax.config.update("jax_enable_x64", True)


def textured_scene(size=24, seed=0, *, ci=True, cs=False, es=False, axes=None):
    """A textured sphere over a textured plane, two lights (shadows), ambient light."""
    rng = np.random.default_rng(seed)

    def mat(h, w, base):
        return dt.Material(
            ci=dt.Texture(rng.uniform(0.05, 0.95, (h, w, 3))) if ci else base[0],
            cs=dt.Texture(rng.uniform(0.0, 0.8, (h, w))) if cs else base[1],
            es=dt.Texture(rng.uniform(5.0, 40.0, (h, w))) if es else base[2],
        )

    plane_axes = {} if axes is None else dict(u_axis=axes[0], v_axis=axes[1])
    return dt.Scene(
        dt.Camera(eye=(0.3, 1.2, -4.5), look_at=(0, -0.2, 0), fov=45.0, width=size, height=size),
        [
            dt.Sphere((0.0, 0.0, 0.0), 1.0, mat(8, 16, ((0.8, 0.3, 0.2), 0.4, 15.0))),
            dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), mat(5, 7, ((0.5, 0.6, 0.5), 0.1, 4.0)), **plane_axes),
        ],
        [dt.PointLight((2.0, 4.0, -3.0), (0.9, 0.8, 0.7)), dt.DirectionalLight((0.3, -1.0, 0.2), 0.3)],
        ambient=(0.1, 0.1, 0.12),
        background=0.02,
    )


def constant_of(scene):
    """The scene with each texture replaced by its first texel's value."""
    objs = []
    for o in scene.objects:
        m = o.material
        vals = [getattr(m, k) for k in ("ci", "cs", "es")]
        vals = [v.values[0, 0] if isinstance(v, dt.Texture) else v for v in vals]
        objs.append(eqx.tree_at(lambda x: x.material, o, dt.Material(*vals)))
    return dt.Scene(scene.camera, objs, scene.lights, scene.ambient, scene.background)


@pytest.mark.parametrize(
    "which", [dict(ci=True), dict(ci=False, cs=True), dict(ci=False, es=True), dict(cs=True, es=True)]
)
def test_textured_shading_matches_an_independent_numpy_lookup(which):
    # Texture coordinates found here from the hit points (longitude and latitude, the
    # plane's axes), the four texels read one by one; sheared, scaled plane axes.
    scene = textured_scene(**which, axes=((0.7, 0.0, 0.2), (-0.1, 0.0, 1.3)))
    gb = dt.trace(scene)
    np.testing.assert_allclose(
        np.asarray(dt.shade_samples(gb, scene)), numpy_shading(scene, gb), rtol=1e-10, atol=1e-12
    )


def test_a_constant_texture_renders_as_the_constant_material():
    rng = np.random.default_rng(3)
    scene = textured_scene(cs=True, es=True)
    flat = []
    for o in scene.objects:
        m = o.material
        c = (rng.uniform(0.2, 0.8, 3), rng.uniform(0.1, 0.6), rng.uniform(5, 30))
        textures = (
            dt.Texture(np.broadcast_to(c[0], m.ci.values.shape)),
            dt.Texture(np.full(m.cs.values.shape, c[1])),
            dt.Texture(np.full(m.es.values.shape, c[2])),
        )
        flat.append((o, dt.Material(*textures), dt.Material(*c)))
    textured = scene.with_materials([t for _, t, _ in flat])
    plain = scene.with_materials([p for _, _, p in flat])
    for kw in (dict(), dict(samples=3), dict(samples=3, adaptive=True)):
        np.testing.assert_allclose(dt.render(textured, **kw), dt.render(plain, **kw), rtol=1e-14, atol=1e-15)


def test_texel_gradients_match_finite_differences_under_jit():
    scene = textured_scene(size=16, ci=True, cs=True, es=True)
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(16, 16, 3)))

    def loss(s):
        return jnp.sum(weights * dt.render(s, samples=2))

    grad = jax.jit(jax.grad(loss))(scene)
    for i, name in ((0, "ci"), (0, "cs"), (1, "es"), (1, "ci")):
        g = getattr(grad.objects[i].material, name).values
        assert np.any(np.asarray(g) != 0)
        # The texels with the largest derivative, and one no pixel sees (derivative 0).
        flat = np.asarray(g).reshape(-1)
        for k in list(np.argsort(-np.abs(flat))[:2]) + [int(np.argmin(np.abs(flat)))]:

            def f(x, k=k, i=i, name=name):
                def where(s):
                    return getattr(s.objects[i].material, name).values

                values = where(scene).reshape(-1).at[k].set(x).reshape(where(scene).shape)
                return loss(eqx.tree_at(where, scene, values))

            x0 = float(getattr(scene.objects[i].material, name).values.reshape(-1)[k])
            # A step relative to the texel (es is about 20): an absolute 1e-6 there is
            # below the loss's rounding.
            step = 1e-6 * max(1.0, abs(x0))
            np.testing.assert_allclose(flat[k], central_difference(f, x0, step), rtol=1e-6, atol=1e-9)


def test_an_untextured_scene_computes_no_texture_coordinates():
    scene = constant_of(textured_scene())
    fx = dt.effects(scene)
    assert not fx.textures and "textures: off" in str(fx)
    assert dt.trace(scene).texcoord.shape == (2, 0)
    gb = dt.trace(textured_scene())
    assert gb.effects.textures and gb.texcoord.shape == (2, 24 * 24)
    with pytest.raises(ValueError, match=r"objects\[0\].material.ci is a texture"):
        dt.shade(dt.trace(scene), textured_scene())


def test_vmap_over_textures_and_a_fresh_process_jit_first():
    scene = textured_scene(size=12)
    batch = jnp.stack([scene.objects[0].material.ci.values * s for s in (0.5, 1.0)])
    imgs = jax.vmap(lambda v: dt.render(eqx.tree_at(lambda s: s.objects[0].material.ci.values, scene, v)))(
        batch
    )
    np.testing.assert_allclose(imgs[1], dt.render(scene), rtol=1e-13, atol=1e-15)
    code = """
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import difftrace as dt
rng = np.random.default_rng(0)
s = dt.Scene(dt.Camera(width=16, height=16), [dt.Sphere((0, 0, 0), 1.5, dt.Material(dt.Texture(rng.uniform(0, 1, (4, 8, 3))), 0.3, 20))],
             [dt.PointLight((3, 4, -5))], ambient=0.1)
a = jax.jit(dt.render)(s)
b = dt.render(s)
print(float(abs(a - b).max()))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout.strip()) < 1e-14


def test_scene_files_hold_textures_inline_and_as_files(tmp_path):
    scene = textured_scene(size=8, cs=True)
    dt.save_scene(scene, tmp_path / "s.json")
    back = dt.load_scene(tmp_path / "s.json")
    np.testing.assert_array_equal(back.objects[0].material.ci.values, scene.objects[0].material.ci.values)
    np.testing.assert_array_equal(back.objects[1].u_axis, scene.objects[1].u_axis)
    np.testing.assert_array_equal(dt.render(back), dt.render(scene))
    # A file: .npy exactly, a PNG sRGB-decoded, paths relative to the scene file.
    d = json.loads((tmp_path / "s.json").read_text())
    values = np.asarray(scene.objects[0].material.ci.values)
    np.save(tmp_path / "albedo.npy", values)
    d["objects"][0]["material"]["ci"] = {"texture": "albedo.npy"}
    dt.write_image(str(tmp_path / "spec.png"), np.full((3, 5, 3), 0.5))
    d["objects"][1]["material"]["cs"] = {"texture": "spec.png"}
    del d["objects"][1]["u_axis"], d["objects"][1]["v_axis"]
    os.makedirs(tmp_path / "other")
    (tmp_path / "s2.json").write_text(json.dumps(d))
    os.chdir(tmp_path / "other")
    s2 = dt.load_scene(tmp_path / "s2.json")
    np.testing.assert_array_equal(s2.objects[0].material.ci.values, values)
    cs = np.asarray(s2.objects[1].material.cs.values)
    assert cs.shape == (3, 5) and abs(cs[0, 0] - 0.5) < 3e-3
    np.testing.assert_allclose(s2.objects[1].u_axis, [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(s2.objects[1].v_axis, [0, 0, -1], atol=1e-15)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda m: m.update(ci={"texture": [[[0.1, 0.2, 0.3], [0.1, 1.5, 0.3]]]}),
            r"objects\[0\].material.ci.values\[0, 1\] must lie in \[0, 1\], got \[0.1, 1.5, 0.3\]",
        ),
        (
            lambda m: m.update(es={"texture": [[10.0, -2.0]]}),
            r"objects\[0\].material.es.values\[0, 1\] must be > 0, got -2.0",
        ),
        (
            lambda m: m.update(ci={"texture": [[0.1, 0.2]]}),
            r"objects\[0\].material.ci.texture must have shape \(rows, columns, 3\), got \(1, 2\)",
        ),
        (
            lambda m: m.update(cs={"texture": "missing.png"}),
            r"objects\[0\].material.cs.texture: image .*missing.png.* does not exist",
        ),
        (
            lambda m: m.update(cs={"texture": 3}),
            r"objects\[0\].material.cs.texture must be a file name or nested lists",
        ),
        (lambda m: m.update(cs={"file": "a.png"}), r"objects\[0\].material.cs: unknown key 'file'"),
    ],
)
def test_bad_textures_in_a_scene_file_get_one_line_naming_the_texel(tmp_path, change, message):
    d = dt.scene_to_dict(constant_of(textured_scene(size=8)))
    change(d["objects"][0]["material"])
    with pytest.raises(dt.SceneError, match=message):
        dt.scene_from_dict(d, base=str(tmp_path))


def test_a_mesh_maps_its_uv_as_a_plane_maps_its_axes(tmp_path):
    import trimesh

    tex = dt.Texture(np.random.default_rng(5).uniform(0.1, 0.9, (6, 8, 3)))
    material = dt.Material(tex, 0.3, 20.0)
    corners = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
    faces = [[0, 1, 2], [0, 2, 3]]
    quad = dt.Mesh(corners, faces, material, smooth=False, uv=[[0, 1], [1, 1], [1, 0], [0, 0]])
    plane = dt.Plane((-1, 1, 0), (0, 0, -1), material, u_axis=(0.5, 0, 0), v_axis=(0, -0.5, 0))
    cam = dt.Camera(eye=(0.2, 0.1, -2.0), look_at=(0, 0, 0), fov=40, width=24, height=24)
    lights = [dt.PointLight((0.5, 0.6, -1.5))]
    want = dt.render(dt.Scene(cam, [plane], lights, ambient=0.1))
    np.testing.assert_allclose(
        dt.render(dt.Scene(cam, [quad], lights, ambient=0.1)), want, rtol=1e-12, atol=1e-13
    )
    # An OBJ file's vt (v = 0 at the image's bottom) is turned so that row 0 is the top.
    vt = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    obj = trimesh.Trimesh(
        np.array(corners, float), np.array(faces), visual=trimesh.visual.TextureVisuals(uv=vt), process=False
    )
    obj.export(tmp_path / "quad.obj")
    read = dt.Mesh.from_file(tmp_path / "quad.obj", material, smooth=False)
    np.testing.assert_array_equal(np.asarray(read.uv), np.asarray(quad.uv))
    for kind in ("glb", "ply"):  # the same coordinates, whatever the format's own convention
        obj.export(tmp_path / f"quad.{kind}")
        other = dt.Mesh.from_file(tmp_path / f"quad.{kind}", material, smooth=True)
        np.testing.assert_allclose(np.asarray(other.uv), np.asarray(quad.uv), atol=1e-7)
    scene = dt.Scene(cam, [read], lights, ambient=0.1)
    np.testing.assert_allclose(dt.render(scene), want, rtol=1e-12, atol=1e-13)
    dt.save_scene(scene, tmp_path / "s.json")  # written inline with its uv: loads back bit for bit
    np.testing.assert_array_equal(dt.render(dt.load_scene(tmp_path / "s.json")), dt.render(scene))


def test_a_texture_on_a_mesh_without_coordinates_is_refused():
    mesh = dt.Mesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], dt.Material(ci=dt.Texture(np.full((2, 2, 3), 0.5)))
    )
    scene = dt.Scene(dt.Camera(), [mesh], [dt.PointLight((0, 0, -5))])
    with pytest.raises(
        dt.SceneError, match=r"objects\[0\].material.ci is a Texture, but the mesh has no texture coordinates"
    ):
        dt.render(scene)
    with pytest.raises(dt.SceneError, match=r"uv must have one row a vertex \(3\), got 2"):
        dt.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], uv=[[0, 0], [1, 0]])
    with pytest.raises(ValueError, match=r"shape \(height, width, 3\)"):
        dt.Material(ci=dt.Texture(np.zeros((2, 2))))
    with pytest.raises(ValueError, match=r"shape \(height, width\)"):
        dt.Material(cs=dt.Texture(np.zeros((2, 2, 3))))
