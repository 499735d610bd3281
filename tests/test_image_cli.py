"""Image I/O (exact sRGB), and the `difftrace` command line."""

import os
import subprocess
import sys

import numpy as np
import pytest

import difftrace as dt
from difftrace._cli import main
from helpers import sphere_on_plane


def test_srgb_curve_known_values():
    # The piecewise curve: linear toe, 1/2.4 power; not gamma 2.2.
    np.testing.assert_allclose(
        dt.srgb_encode([0.0, 0.0031308, 0.5, 1.0]), [0.0, 0.040449936, 0.735356983, 1.0], rtol=1e-8
    )
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(dt.srgb_decode(dt.srgb_encode(x)), x, atol=1e-12)
    assert abs(dt.srgb_encode(0.5) - 0.5 ** (1 / 2.2)) > 1e-3


@pytest.mark.parametrize(
    "ext,bits,tol", [(".npy", 8, 0), (".tif", 8, 1e-7), (".png", 16, 2e-5), (".png", 8, 6e-3)]
)
def test_write_read_round_trip(tmp_path, ext, bits, tol):
    img = np.random.default_rng(0).uniform(0, 0.95, (5, 7, 3))
    p = str(tmp_path / f"x{ext}")
    dt.write_image(p, img, bits=bits)
    back, clipped = dt.read_image(p)
    assert back.shape == (5, 7, 3)
    np.testing.assert_allclose(back, img, atol=tol, rtol=0)
    assert not clipped.any()


def test_png_marks_clipped_pixels(tmp_path):
    img = np.full((2, 2, 3), 0.5)
    img[0, 0] = 3.0
    p = str(tmp_path / "c.png")
    dt.write_image(p, img)
    back, clipped = dt.read_image(p)
    assert clipped[0, 0].all() and not clipped[1, 1].any()


def test_a_png_alpha_channel_is_read_apart_grey_and_alpha_too(tmp_path):
    # RGBA and grey-and-alpha PNGs (imageio writes both): the colour as an RGB or grey
    # PNG's, the alpha as opacity over the top code, 1 where the file has none.
    import imageio.v3 as iio

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (4, 5, 3), dtype=np.uint8)
    alpha = np.array([0, 128, 255, 255, 255], np.uint8)[None, :].repeat(4, 0)
    iio.imwrite(tmp_path / "rgb.png", rgb)
    iio.imwrite(tmp_path / "rgba.png", np.concatenate([rgb, alpha[..., None]], -1))
    iio.imwrite(tmp_path / "la.png", np.stack([rgb[..., 0], alpha], -1))
    iio.imwrite(tmp_path / "l.png", rgb[..., 0])
    plain, plain_clipped, plain_opacity = dt.read_image(str(tmp_path / "rgb.png"), alpha=True)
    assert np.all(plain_opacity == 1)
    back, clipped, step, opacity = dt.read_image(str(tmp_path / "rgba.png"), steps=True, alpha=True)
    np.testing.assert_array_equal(back, plain)
    np.testing.assert_array_equal(clipped, plain_clipped)
    np.testing.assert_allclose(opacity, alpha / 255, rtol=0, atol=0)
    assert step.shape == back.shape and np.all(step > 0)
    assert len(dt.read_image(str(tmp_path / "rgba.png"))) == 2
    grey, _, grey_opacity = dt.read_image(str(tmp_path / "la.png"), alpha=True)
    np.testing.assert_array_equal(grey, dt.read_image(str(tmp_path / "l.png"))[0])
    np.testing.assert_array_equal(grey_opacity, opacity)
    np.save(tmp_path / "f.npy", plain)
    assert np.all(dt.read_image(str(tmp_path / "f.npy"), steps=True, alpha=True)[3] == 1)


def test_image_errors(tmp_path):
    with pytest.raises(dt.ImageError, match="unknown extension '.bmp'"):
        dt.write_image(str(tmp_path / "x.bmp"), np.zeros((2, 2, 3)))
    with pytest.raises(dt.ImageError, match="NaN"):
        dt.write_image(str(tmp_path / "x.npy"), np.full((2, 2, 3), np.nan))
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(dt.ImageError, match="could not be read"):
        dt.read_image(str(tmp_path / "junk.png"))
    np.save(tmp_path / "nan.npy", np.full((2, 2, 3), np.nan))
    with pytest.raises(dt.ImageError, match=r"non-finite value at pixel \(row 0, column 0\)"):
        dt.read_image(str(tmp_path / "nan.npy"))


def test_cli_renders_png_and_exact_float(tmp_path):
    scene = sphere_on_plane(size=12)
    sp = tmp_path / "s.json"
    dt.save_scene(scene, sp)
    assert main(["render", str(sp), "-o", str(tmp_path / "a.npy"), "--samples", "2", "--float64"]) == 0
    got = np.load(tmp_path / "a.npy")
    np.testing.assert_allclose(got, np.asarray(dt.render(dt.load_scene(sp), samples=2)), rtol=1e-12)
    assert main(["render", str(sp), "-o", str(tmp_path / "a.png"), "--samples", "2", "--adaptive"]) == 0
    assert main(["render", str(sp), "-o", str(tmp_path / "a16.png"), "--bits", "16"]) == 0
    back, _ = dt.read_image(str(tmp_path / "a16.png"))
    assert back.shape == (12, 12, 3)


def test_cli_error_is_one_line_exit_2_and_keeps_existing_output(tmp_path, capsys):
    out = tmp_path / "keep.png"
    out.write_bytes(b"old")
    bad = tmp_path / "bad.json"
    d = dt.scene_to_dict(sphere_on_plane(size=4))
    d["objects"][0]["radius"] = -2
    import json

    bad.write_text(json.dumps(d))
    assert main(["render", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["difftrace: error: objects[0].radius must be > 0, got -2.0"]
    assert out.read_bytes() == b"old"


def test_cli_help_explains_options():
    r = subprocess.run(
        [sys.executable, "-m", "difftrace", "render", "--help"], capture_output=True, text=True
    )
    assert r.returncode == 0
    for opt in ("--samples", "--adaptive", "--bits", "--float64", "-o"):
        assert opt in r.stdout
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "difftrace",
            "effects",
            os.path.join(os.path.dirname(dt.__file__), "scenes", "one_sphere.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and "shadows[0]: off" in r.stdout
