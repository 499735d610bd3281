"""Inputs that must be refused: one line naming the input and the value, exit status 2
from the command lines, and no output written or overwritten."""

import os
import re

import numpy as np
import pytest
from jaxtyping import TypeCheckError

import difftrace as dt
import fitting
from difftrace._cli import main as render_main
from difftrace._scene import _pixels
from difftrace._trace import check_samples
from fitting._cli import main as fit_main

HERE = os.path.join(os.path.dirname(__file__), "..", "data_synthetic")
SCENE = os.path.join(HERE, "one_sphere.json")
TARGET = os.path.join(HERE, "one_sphere.npy")


def one_line_error(capsys, prefix):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(prefix), err
    return err[0]


@pytest.fixture(scope="module")
def scene():
    return dt.load_scene(SCENE)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"noise": float("inf")}, "noise must be a finite number > 0"),
        ({"noise": float("nan")}, "noise must be a finite number > 0"),
        ({"noise": -1.0}, "noise must be a finite number > 0"),
        ({"max_steps": 0}, "max_steps must be an integer >= 1, got 0"),
        ({"max_steps": -3}, "max_steps must be an integer >= 1, got -3"),
        ({"rtol": -1e-3}, "rtol must be a finite number >= 0"),
        ({"atol": float("nan")}, "atol must be a finite number >= 0"),
        ({"rtol": 0.0, "atol": 0.0}, "both 0"),
    ],
)
def test_fit_options_are_checked_before_any_work(scene, kw, match):
    with pytest.raises(ValueError, match=match):
        fitting.fit(scene, TARGET, **kw)
    with pytest.raises(ValueError, match=match):
        fitting.fit_batch([scene], [TARGET], **kw)


def test_a_noise_map_is_refused_in_one_line_with_what_to_do():
    # (the tests' type checker refuses an array before `fit` reaches the check; a user's
    # call gets there) the message printed the whole array over many lines
    from fitting._options import check_options, per_member_noise

    noise = np.full((16, 16, 3), 0.01)
    match = r"got an array of shape \(16, 16, 3\): for noise that varies over the image, weight each value by 1 / sigma\^2"
    with pytest.raises(ValueError, match=match) as e:
        check_options(noise=noise)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="fit_batch: noise must be one number > 0 .*" + match[4:]):
        per_member_noise(noise, 1, "fit_batch", "target")
    with pytest.raises(ValueError, match=r"fit_batch: noise\[1\] must be one number"):
        per_member_noise([0.01, noise], 2, "fit_batch", "target")
    assert per_member_noise(np.array([0.01, 0.02]), 2, "fit_batch", "target") == [0.01, 0.02]


def test_all_negative_target_and_truth_of_another_structure(scene):
    with pytest.raises(fitting.TargetError, match="no value > 0"):
        fitting.fit(scene, -np.ones((64, 64, 3)))
    other = dt.example_scene("three_spheres")
    with pytest.raises(ValueError, match="truth has objects"):
        fitting.fit(scene, TARGET, truth=other)


def test_an_array_of_integer_codes_is_refused_as_a_target(scene):
    # what imageio.imread of a PNG gives: sRGB codes, which a fit must not take as brightness
    codes = (np.clip(np.load(TARGET), 0, 1) * 255).astype(np.uint8)
    with pytest.raises(fitting.TargetError, match=r"array of uint8 codes \(values 0 to \d+\).*read_image"):
        fitting.fit(scene, codes)
    with pytest.raises(fitting.TargetError, match="array of int64 codes"):
        fitting.make_target(codes.astype(np.int64), scene)
    # ... and converted to float (imageio.imread(path).astype(float)): whole numbers
    for c, bits in ((codes, 8), (codes.astype(np.uint16) * 257, 16)):
        with pytest.raises(fitting.TargetError, match=rf"holds whole numbers from 0 to \d+ \(float32\): an image's {bits}-bit codes"):
            fitting.fit(scene, c.astype(np.float32))
    # A linear target may hold whole numbers (an integer light on white, 0 elsewhere),
    # but not only whole numbers over many values
    fitting.make_target(np.where(codes > 100, 2.0, 0.0), scene)
    fitting.make_target(codes.astype(np.float64) / 255, scene)


@pytest.mark.parametrize("samples", [2.5, True, "4", 0, -1])
def test_samples_that_are_not_a_count_are_refused(scene, samples):
    # a float was rounded down into another sampling, True taken as 1
    message = r"samples must be an integer >= 1 .*got " + re.escape(repr(samples))
    with pytest.raises(ValueError, match=message):
        check_samples(samples)
    # The tests' run-time type checker refuses what the annotation `int` excludes first.
    refused = (ValueError, TypeCheckError)
    with pytest.raises(refused, match=message + "|Type-check error"):
        dt.render(scene, samples=samples)
    with pytest.raises(refused, match=message + "|Type-check error"):
        dt.trace(scene, samples=samples)
    with pytest.raises(refused, match=message + "|Type-check error"):
        fitting.fit(scene, TARGET, samples=samples)


def test_cli_bad_steps_leave_an_existing_output_untouched(tmp_path, capsys):
    out = tmp_path / "r.json"
    out.write_text("keep me")
    assert fit_main(["fit", SCENE, TARGET, "--max-steps", "0", "--out", str(out)]) == 2
    assert "max_steps must be an integer >= 1, got 0" in one_line_error(capsys, "fitting: error:")
    assert out.read_text() == "keep me"
    truth = os.path.join(HERE, "..", "difftrace", "scenes", "three_spheres.json")
    assert fit_main(["fit", SCENE, TARGET, "--truth", truth, "--out", str(out)]) == 2
    assert "truth has objects" in one_line_error(capsys, "fitting: error:")
    assert out.read_text() == "keep me"


def test_cli_output_paths_are_checked_first(tmp_path, capsys):
    before = set(os.listdir(tmp_path))
    assert fit_main(["fit", SCENE, TARGET, "--out", str(tmp_path)]) == 2
    assert "is a folder" in one_line_error(capsys, "fitting: error:")
    assert render_main(["render", SCENE, "-o", str(tmp_path)]) == 2
    assert "is a folder" in one_line_error(capsys, "difftrace: error:")
    assert render_main(["render", SCENE, "-o", "/proc/x.png"]) == 2
    assert "cannot be written" in one_line_error(capsys, "difftrace: error:")
    assert render_main(["render", SCENE, "-o", str(tmp_path / "missing" / "x.png")]) == 2
    assert "does not exist" in one_line_error(capsys, "difftrace: error:")
    assert set(os.listdir(tmp_path)) == before  # no stray temp file
    assert not any(n.startswith(".difftrace-check-") or n.endswith(".json") for n in os.listdir("."))


def test_unreadable_targets_and_scenes_get_one_line(tmp_path, capsys):
    import imageio.v3 as iio

    png = tmp_path / "image.png"
    dt.write_image(str(png), np.full((4, 4, 3), 0.5))
    assert fit_main(["fit", str(png), TARGET]) == 2
    assert "is not a text file" in one_line_error(capsys, "fitting: error: scene file")

    empty = tmp_path / "empty.tif"
    empty.write_bytes(b"")
    assert fit_main(["fit", SCENE, str(empty)]) == 2
    one_line_error(capsys, "fitting: error:")

    text = tmp_path / "text.npy"
    text.write_text("not an array\n")
    assert fit_main(["fit", SCENE, str(text)]) == 2
    msg = one_line_error(capsys, "fitting: error:")
    assert "not a NumPy array file" in msg and "allow_pickle" not in msg

    four = tmp_path / "four.npy"
    np.save(four, np.ones((64, 64, 4)))
    assert fit_main(["fit", SCENE, str(four)]) == 2
    assert "must have 1 or 3 channels, got 4" in one_line_error(capsys, "fitting: error:")

    counts = tmp_path / "counts.tif"
    iio.imwrite(counts, np.full((64, 64, 3), 30000, np.uint16))
    assert fit_main(["fit", SCENE, str(counts)]) == 2
    assert "holds integers (uint16, 0..65535)" in one_line_error(capsys, "fitting: error:")


def test_result_names_are_names():
    import jax.numpy as jnp
    import optimistix as optx

    from fitting._report import result_name

    for name in (
        "successful",
        "nonfinite",
        "singular",
        "nonlinear_max_steps_reached",
        "nonlinear_divergence",
    ):
        code = optx.RESULTS.where(jnp.asarray(True), getattr(optx.RESULTS, name), optx.RESULTS.successful)
        assert result_name(code) == name


def test_an_object_or_light_of_no_known_kind_is_refused_never_taken_for_a_plane():
    import equinox as eqx
    import jax

    scene = dt.example_scene("three_spheres", size=8)

    class Dome(dt.Sphere):  # a kind of its own: difftrace's kinds are final
        pass

    with pytest.raises(TypeError, match=r"objects\[1\] must be a Mesh, Plane or Sphere, got Dome"):
        dt.Scene(scene.camera, [scene.objects[0], Dome((0.0, 0.0, 0.0), 1.0)], scene.lights)
    with pytest.raises(TypeError, match=r"lights\[0\] must be a DirectionalLight or PointLight, got Material"):
        dt.Scene(scene.camera, scene.objects, [dt.Material()])
    # Put in past the constructor: the checks say so in one line; a traced render too.
    odd = eqx.tree_at(lambda s: s.objects[3], scene, dt.Material())
    with pytest.raises(dt.SceneError, match=r"objects\[3\] must be a Mesh, Plane or Sphere, got Material"):
        dt.render(odd)
    with pytest.raises(TypeError, match=r"objects\[3\] must be a Mesh, Plane or Sphere, got Material"):
        jax.jit(lambda s: dt.render(s))(odd)
    with pytest.raises(dt.SceneError, match=r"objects\[3\]"):
        dt.scene_to_dict(odd)


@pytest.mark.parametrize(
    "where, value, field, hint",
    [
        (lambda s: s.objects[0].radius, 1.02, "objects[0].radius", "jnp.asarray(1.02)"),
        (lambda s: s.objects[0].material.es, 20, "objects[0].material.es", "jnp.asarray(20)"),
        (lambda s: s.ambient, 0.1, "ambient", "jnp.full(3, value)"),
        (lambda s: s.objects[0].material.ci, np.float64(0.5), "objects[0].material.ci", "jnp.full(3, value)"),
        (lambda s: s.lights[0].position, [0.0, 4.0, 4.0], "lights[0].position", "jnp.asarray"),
        (lambda s: s.camera.eye, np.zeros(2), "camera.eye", "shape (2,)"),
    ],
)
def test_a_value_put_in_past_the_constructor_is_named_not_a_traceback(where, value, field, hint):
    """`eqx.tree_at` skips the constructors' conversions: every entry point, eager,
    under `jax.jit` and under `jax.grad`, names the field (no IndexError or
    AttributeError from inside a program)."""
    import equinox as eqx
    import jax

    scene = dt.example_scene("one_sphere", size=16)
    gb = dt.trace(scene)
    bad = eqx.tree_at(where, scene, value)
    calls = {
        "render": lambda: dt.render(bad),
        "trace": lambda: dt.trace(bad),
        "shade": lambda: dt.shade(gb, bad),
        "effects": lambda: dt.effects(bad),
        "check_scene": lambda: dt.check_scene(bad),
        "fit": lambda: fitting.fit(bad, np.asarray(dt.render(scene))),
    }
    if not isinstance(value, (int, float, np.floating)) or field in ("ambient", "objects[0].material.ci"):
        # A traced Python number is a scalar array: only a wrong shape is wrong under a transformation.
        calls["jit(render)"] = lambda: jax.jit(dt.render)(bad)
    for name, call in calls.items():
        with pytest.raises(dt.SceneError) as e:
            call()
        assert field + " must be" in str(e.value) and (hint in str(e.value) or name == "jit(render)"), (name, e.value)
    assert dt.render(scene).shape == (16, 16, 3)  # the good scene still renders


@pytest.mark.parametrize(
    "make,message",
    [
        # the fov given where `up` goes: Camera(eye, look_at, up, fov, width, height)
        (lambda: dt.Camera((0.0, 0, 5), (0.0, 0, 0), 40, 64, 64), r"Camera.up: expected 3 components.*given 40 \(an int\)"),
        # (the tests' type checker refuses a non-int size before the constructor's check)
        (lambda: _pixels(64.5, "Camera.width"), r"Camera.width must be a whole number of pixels, got 64.5"),
        (lambda: _pixels("64", "Camera.height"), r"Camera.height must be a whole number of pixels, got '64'"),
        (lambda: _pixels(True, "Camera.height"), r"Camera.height must be a whole number of pixels, got True"),
        (lambda: _pixels(float("inf"), "Camera.width"), r"Camera.width must be a whole number of pixels, got inf"),
        (lambda: _pixels(float("nan"), "Camera.width"), r"Camera.width must be a whole number of pixels, got nan"),
        (lambda: dt.Sphere((0, 0), 1.0), r"Sphere.center: expected 3 components.*given \(0, 0\)"),
        (lambda: dt.Sphere((0, 0, 0), (1, 2, 3)), r"Sphere.radius: expected a scalar.*given \(1, 2, 3\)"),
        (lambda: dt.Plane((0, 0, 0), np.ones((3, 3))), r"Plane.normal: expected 3 components.*shape \(3, 3\)"),
        (lambda: dt.Material(ci=(1, 2)), r"Material.ci: expected an RGB triple or a scalar.*given \(1, 2\)"),
        (lambda: dt.Material(cs=(0.1, 0.2)), r"Material.cs: expected a scalar.*given \(0.1, 0.2\)"),
        (lambda: dt.PointLight((1, 2, 3), intensity=[1, 2]), r"PointLight.intensity: .*given \[1, 2\]"),
        (lambda: dt.DirectionalLight((0, -1)), r"DirectionalLight.direction: expected 3 components"),
        (lambda: dt.Texture(np.ones(3)), r"Texture.values: .*given an array of shape \(3,\)"),
        (lambda: dt.Scene(dt.Camera(), ambient=(1, 2)), r"Scene.ambient: expected an RGB triple"),
        # complex values were kept, then their imaginary part dropped with numpy's warning
        (lambda: dt.Material(ci=np.array([0.5 + 1j, 0.5, 0.5])), r"Material.ci: expected real numbers, got complex values"),
        (lambda: dt.Sphere((0, 0, 0), 1 + 0j), r"Sphere.radius: expected real numbers"),
    ],
)
def test_a_constructor_refusing_a_value_names_the_field_and_the_value(make, message):
    with pytest.raises(dt.SceneError, match=message):
        make()


def test_a_whole_float_is_an_image_size():
    assert _pixels(np.float64(64.0), "Camera.width") == 64 and type(_pixels(32.0, "Camera.height")) is int
