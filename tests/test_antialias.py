"""Box-filter antialiasing: plain n x n and edge-adaptive."""

import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
from difftrace._camera import pixel_grid, primary_rays
from helpers import sphere_on_plane


def test_plain_supersampling_is_the_mean_of_the_subsamples():
    s = sphere_on_plane(size=8)
    img = np.asarray(dt.render(s, samples=3))
    values = np.asarray(dt.shade_samples(dt.trace(s, samples=3), s))
    np.testing.assert_allclose(img, values.reshape(3, 8, 8, 9).mean(-1).transpose(1, 2, 0), rtol=1e-14)


def test_subsample_positions_are_cell_centres():
    u, v = pixel_grid(2, 3, 2, jnp.float64)
    u, v = np.asarray(u).reshape(2, 3, 4), np.asarray(v).reshape(2, 3, 4)
    np.testing.assert_array_equal(u[1, 2], [2.25, 2.75, 2.25, 2.75])
    np.testing.assert_array_equal(v[1, 2], [1.25, 1.25, 1.75, 1.75])


def test_centre_ray_of_odd_image_points_at_look_at():
    s = sphere_on_plane(size=9)
    o, d = primary_rays(s.camera, jnp.asarray([4.5]), jnp.asarray([4.5]))
    want = np.asarray(s.camera.look_at) - np.asarray(s.camera.eye)
    np.testing.assert_allclose(np.asarray(d)[:, 0], want / np.linalg.norm(want), rtol=1e-12)


@pytest.mark.parametrize("n", [2, 4])
def test_adaptive_equals_plain_on_refined_pixels_and_centre_elsewhere(n):
    s = sphere_on_plane(size=24)
    full = np.asarray(dt.render(s, samples=n)).reshape(-1, 3)
    single = np.asarray(dt.render(s)).reshape(-1, 3)
    gb = dt.trace(s, samples=n, adaptive=True)
    ada = np.asarray(dt.shade(gb, s)).reshape(-1, 3)
    edges = np.asarray(gb.edge_pixels)
    edges = edges[edges < 24 * 24]
    assert 0 < len(edges) < 24 * 24 / 2
    # Same samples, same order; the ray directions are computed along another path, so
    # they agree to rounding.
    np.testing.assert_allclose(ada[edges], full[edges], rtol=1e-11, atol=1e-14)
    rest = np.setdiff1d(np.arange(24 * 24), edges)
    np.testing.assert_array_equal(ada[rest], single[rest])


def test_adaptive_finds_every_pixel_whose_subsamples_disagree():
    n = 4
    s = sphere_on_plane(size=24)
    gb_full = dt.trace(s, samples=n)
    ids = np.asarray(gb_full.object_id).reshape(24 * 24, n * n)
    vis = np.asarray(gb_full.visible).reshape(-1, 24 * 24, n * n)
    mixed = (ids != ids[:, :1]).any(1) | (vis != vis[:, :, :1]).any(2).any(0)
    gb = dt.trace(s, samples=n, adaptive=True)
    found = set(np.asarray(gb.edge_pixels).tolist())
    missing = [p for p in np.flatnonzero(mixed) if p not in found]
    assert not missing


def test_adaptive_under_jit_uses_full_capacity():
    import jax

    s = sphere_on_plane(size=12)
    fx = dt.effects(s)
    img = jax.jit(lambda sc: dt.render(sc, samples=2, adaptive=True, effects=fx))(s)
    np.testing.assert_allclose(
        np.asarray(img), np.asarray(dt.render(s, samples=2, adaptive=True)), rtol=1e-13
    )


def test_bad_sample_counts():
    s = sphere_on_plane(size=4)
    with pytest.raises(ValueError, match="samples must be an integer >= 1 .*, got 0"):
        dt.render(s, samples=0)
    with pytest.raises(ValueError, match="adaptive sampling needs samples >= 2"):
        dt.render(s, samples=1, adaptive=True)
    for bad in (0, -3):  # (a non-integer is refused by the annotation checks tests run with)
        with pytest.raises(ValueError, match=f"capacity must be an integer >= 1 .*, got {bad}"):
            dt.render(s, samples=2, adaptive=True, capacity=bad)


def test_given_capacity_keeps_the_first_edge_pixels():
    # A concrete capacity below the number of edge pixels refines the first ones in
    # raster order (as jnp.nonzero with a size would); a larger one pads with h * w.
    s = sphere_on_plane(size=12)
    every = np.asarray(dt.trace(s, samples=2, adaptive=True).edge_pixels)
    every = every[every < 144]
    few = dt.trace(s, samples=2, adaptive=True, capacity=5)
    np.testing.assert_array_equal(np.asarray(few.edge_pixels), every[:5])
    room = dt.trace(s, samples=2, adaptive=True, capacity=len(every) + 3)
    np.testing.assert_array_equal(np.asarray(room.edge_pixels), np.r_[every, [144] * 3])
    full = np.asarray(dt.render(s, samples=2)).reshape(-1, 3)
    ada = np.asarray(dt.shade(few, s)).reshape(-1, 3)
    np.testing.assert_allclose(ada[every[:5]], full[every[:5]], rtol=1e-11, atol=1e-14)
