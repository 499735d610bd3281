"""Large renders: tiles beyond a pass's sample budget give the one-pass image, and what
cannot be represented is refused in one line before any work or output."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from difftrace import _tiles
from difftrace._cli import main
from helpers import sphere_on_plane


def scene(size=23):
    # Three spheres on a plane, two lights, shadows; an odd size so that no tile size
    # divides the image.
    return dt.example_scene("three_spheres", size=size, dtype=jnp.float64)


@pytest.mark.parametrize(
    "kw, budget",
    [
        (dict(), 999),
        (dict(samples=3), 16),
        (dict(samples=3), 4096),
        (dict(samples=4, adaptive=True), 999),
        (dict(samples=2, adaptive=True), 16),
    ],
)
def test_tiles_give_the_one_pass_image(kw, budget):
    s = scene()
    one = np.asarray(dt.render(s, **kw))
    tiled = np.asarray(dt.render(s, max_samples=budget, **kw))
    np.testing.assert_allclose(tiled, one, rtol=0, atol=1e-13)


def test_under_jit_a_render_is_one_pass_and_equal():
    s = scene()
    one = np.asarray(dt.render(s, samples=3))
    jitted = jax.jit(lambda sc: dt.render(sc, samples=3, max_samples=100))(s)
    np.testing.assert_allclose(np.asarray(jitted), one, rtol=0, atol=1e-13)
    # and its gradient still flows (the tiled path is host work; jit traces the one pass)
    g = jax.grad(lambda sc: jnp.sum(dt.render(sc, samples=2, max_samples=100)))(s)
    assert np.isfinite(np.asarray(g.objects[1].material.cs))


def test_what_cannot_be_represented_is_one_line(monkeypatch):
    s = scene()
    with pytest.raises(dt.SceneError, match=r"^samples = 100000 means 1e\+10 samples in one pixel") as e:
        dt.render(s, samples=100000)
    assert "\n" not in str(e.value)
    huge = dt.Scene(dt.Camera(width=100000, height=100000), s.objects, s.lights)
    with pytest.raises(dt.SceneError, match=r"^camera.width x camera.height = 100000 x 100000 = 1e\+10 pixels"):
        dt.render(huge)
    monkeypatch.setattr(_tiles, "_memory_bytes", lambda: 2**10)  # a machine with 1 KiB
    with pytest.raises(dt.SceneError, match=r"23 x 23: the image alone needs .* more than this machine's"):
        dt.render(s)
    for bad in (0, -3):
        with pytest.raises(ValueError, match="max_samples must be an integer >= 1"):
            dt.render(s, max_samples=bad)


def test_cli_refuses_before_touching_the_output(tmp_path, capsys):
    path = tmp_path / "scene.json"
    dt.save_scene(sphere_on_plane(16), str(path))
    out = tmp_path / "out.png"
    out.write_bytes(b"keep")
    assert main(["render", str(path), "-o", str(out), "--samples", "100000"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "samples = 100000" in err, err
    assert out.read_bytes() == b"keep"
