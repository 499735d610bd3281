"""A fit's report never claims more than the image supports: standard errors of
undetermined parameters, ambiguities with parameters on a bound, goodness of fit."""

import json
import os
import re
import sys
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from fitting._goodness import _chi2_sf, estimate_noise
from fitting._report import _covariance, _uneven_noise

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data_synthetic"))
from random_scenes import spheres_on_a_plane  # noqa: E402

SIZE = 48


def sphere(ci=(0.8, 0.5, 0.3), cs=0.5, es=20.0, center=(0.0, 0.0, 0.0), size=SIZE):
    return dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=size, height=size),
        [dt.Sphere(center, 1.0, dt.Material(ci, cs, es))],
        [dt.PointLight((-2.0, 3.0, 5.0), 1.0)],
        ambient=0.1,
    ).astype(jnp.float64)


def noisy(scene, sigma, seed, **kw):
    img = np.asarray(dt.render(scene, **kw))
    return img + sigma * np.random.default_rng(seed).normal(size=img.shape)


def no_number_words(result):
    for w in result.warnings:
        assert not re.search(r"\b(nan|inf)\b", w, re.IGNORECASE), w


def test_a_barely_visible_highlight_gets_no_tiny_error_bar():
    # cs = 1e-6 under noise 0.01: the image says next to nothing of es (the Cramer-Rao
    # bound is about +-5e4). Its error bar is either absent, with a warning naming it, or
    # honestly huge; never the 1e-11 a pseudo-inverse of the unscaled J^T J gave.
    truth = sphere(cs=1e-6, es=20.0)
    r = fitting.fit(truth, noisy(truth, 0.01, 0), noise=0.01)
    i = r.names.index("objects[0].es")
    se = r.stderr[i]
    if np.isfinite(se):
        assert se > 0.3 * r.values[i], r.summary()
        said = ("objects[0].es is weakly determined", "objects[0].es = ")  # or its profile's range
        assert any(w.startswith(said) for w in r.warnings), r.summary()
    else:
        assert any("objects[0].es" in w for w in r.warnings), r.summary()
    no_number_words(r)


def test_a_far_start_on_an_undetermined_exponent_is_not_reported_precise():
    truth = sphere(cs=1e-6, es=7.0)
    far = eqx.tree_at(lambda s: s.objects[0].material.es, truth, jnp.asarray(500.0))
    r = fitting.fit(far, noisy(truth, 0.01, 1), noise=0.01, solver="bfgs", start="scene")
    i = r.names.index("objects[0].es")
    assert not (np.isfinite(r.stderr[i]) and r.stderr[i] < 0.3 * r.values[i]), r.summary()
    assert any("objects[0].es" in w for w in r.warnings), r.summary()
    no_number_words(r)


@pytest.mark.parametrize("start_scale", [1.0, 1.3])
def test_the_brightness_scale_is_found_with_a_coefficient_on_its_bound(start_scale):
    # ci[0] = 1 sits on its bound; every scale >= 1 of the lights (coefficients / s)
    # fits exactly: a one-sided direction the bound allows is still an ambiguity.
    truth = sphere(ci=(1.0, 0.5, 0.2))
    start = eqx.tree_at(lambda s: s.lights[0].intensity, truth, start_scale * truth.lights[0].intensity)
    r = fitting.fit(start, dt.render(truth), free=("ci", "cs", "es", "intensity", "ambient"), start="scene")
    assert any("brightness scale" in w for w in r.warnings), r.summary()
    for k in range(3):
        assert np.isnan(r.stderr[r.names.index(f"lights[0].intensity[{k}]")]), r.summary()
    no_number_words(r)


def test_a_fit_consistent_with_its_noise_says_so():
    truth = sphere()
    target = noisy(truth, 0.01, 2)
    given = fitting.fit(truth, target, noise=0.01)
    assert given.goodness.verdict == "consistent", given.summary()
    assert 0.9 < given.goodness.chi2 / given.goodness.dof < 1.1
    assert given.goodness.p_value > 1e-3
    estimated = fitting.fit(truth, target)
    assert estimated.goodness.verdict == "consistent", estimated.summary()
    assert estimated.goodness.noise_source == "estimated from the target"
    assert 0.008 < estimated.goodness.noise < 0.012  # noise estimated independently of the model
    exact = fitting.fit(truth, dt.render(truth))
    assert exact.goodness.verdict == "consistent", exact.summary()
    for r in (given, estimated, exact):
        assert not any("does not explain" in w for w in r.warnings)
    d = given.to_dict()["goodness"]
    assert d["verdict"] == "consistent" and d["dof"] == given.goodness.dof


def test_a_misplaced_sphere_is_a_misfit_at_its_silhouette():
    truth = sphere()
    pixel = 2 * 5 * np.tan(np.radians(15)) / SIZE
    target = noisy(sphere(center=(2 * pixel, 0.0, 0.0)), 0.01, 3)
    for noise in (0.01, None):
        r = fitting.fit(truth, target, noise=noise)
        g = r.goodness
        assert g.verdict == "misfit", r.summary()
        assert g.ratio > 3
        assert g.edge_share > max(0.5, 2 * g.edge_fraction)
        assert any("does not explain the target" in w and "silhouettes" in w for w in r.warnings), r.summary()
        assert "MISFIT" in r.summary()
        no_number_words(r)


def test_a_noise_given_far_from_the_targets_own_says_which_way():
    truth = sphere()
    target = noisy(truth, 0.01, 2)
    over = fitting.fit(truth, target, noise=0.1)  # 10x the target's noise
    g = over.goodness
    assert g.verdict == "consistent" and g.overstated() and not g.understated(), over.summary()
    assert 0.009 < g.estimated_noise < 0.011
    (w,) = [w for w in over.warnings if "less noisy" in w]
    assert "wider than this residual supports" in w and "about 10" in w, w
    under = fitting.fit(truth, target, noise=0.001, start="scene")  # a tenth of it
    g = under.goodness
    assert g.verdict == "misfit" and g.understated() and not g.overstated(), under.summary()
    (w,) = [w for w in under.warnings if "noise given is too small" in w]
    assert "narrower than this residual supports" in w, w
    assert not any("does not explain" in w or "restarted" in w for w in under.warnings), under.summary()
    assert "MISFIT" not in under.summary()
    right = fitting.fit(truth, target, noise=0.01)
    assert not right.goodness.overstated() and not right.goodness.understated()
    assert not any("noise given" in w for w in right.warnings), right.summary()
    # A misfit is not taken for a small noise: the target's own noise is the given one.
    pixel = 2 * 5 * np.tan(np.radians(15)) / SIZE
    off = fitting.fit(truth, noisy(sphere(center=(2 * pixel, 0.0, 0.0)), 0.01, 3), noise=0.01)
    assert off.goodness.verdict == "misfit" and not off.goodness.understated()


def test_noise_correlated_between_neighbours_says_the_error_bars_are_too_narrow():
    # A 3x3 box blur of white noise (a resampled or demosaiced image's), sd 0.01 a
    # pixel: independent-pixel error bars are too narrow by 2.5 to 3.3x for ci, 1.8 to
    # 2.9x for cs and es (100 draws at 128x128), the report's estimate 2.99
    # (`python benchmarks/fit_speed.py --only noise --draws 100`). Theory: neighbours'
    # correlation 2/3, the square root of the summed correlation 3.
    truth = sphere()
    rng = np.random.default_rng(4)
    clean = np.asarray(dt.render(truth))
    white = rng.normal(size=clean.shape)
    blurred = sum(np.roll(white, (i, j), axis=(0, 1)) for i in range(3) for j in range(3)) / 3
    r = fitting.fit(truth, clean + 0.01 * blurred, noise=0.01)
    g = r.goodness
    assert g.verdict == "consistent" and g.correlated(), r.summary()
    assert 0.6 < g.neighbour_correlation < 0.73 and 2.5 < g.narrower < 3.4, str(g.to_dict())
    # chi^2's spread widens by the summed squared correlation (theory 19^2 / 9^2 = 4.46):
    # at 128x128 4 draws in 100 were misfits (p down to 5e-8) at chi^2/dof = 1.01.
    assert 3.5 < g.chi2_scale < 5.5 and g.p_value > 1e-3, str(g.to_dict())
    (w,) = [w for w in r.warnings if "correlated between neighbouring pixels" in w]
    assert f"too narrow: by about {g.narrower:.2g}x" in w and "not independent" in w, w
    assert r.to_dict()["goodness"]["narrower"] == g.narrower
    # Without the noise given, its estimate from pixel differences misses correlated
    # noise: a misfit, which says that this is one of its possible causes.
    est = fitting.fit(truth, clean + 0.01 * blurred)
    assert est.goodness.verdict == "misfit", est.summary()
    assert any("does not explain" in w and "give its noise as `noise`" in w for w in est.warnings), est.warnings
    # Independent noise, and an exact fit (its residual is rounding): no such warning.
    independent = fitting.fit(truth, clean + 0.01 * white, noise=0.01)
    exact = fitting.fit(truth, clean)
    for r in (independent, exact):
        assert not any("correlated between" in w for w in r.warnings), r.summary()
    g = independent.goodness
    assert abs(g.neighbour_correlation) < 4 / np.sqrt(g.pairs) and g.narrower < 1.2 and not g.correlated()


def test_noise_that_grows_with_brightness_gets_robust_error_bars_and_a_warning():
    # Photon noise (sd 0.02 sqrt(B)): error bars of one noise level were 0.65 to 1.9x
    # off over 60 draws of three spheres at 96x96; the sandwich ones 0.85 to 1.13x (the
    # plane's weak cs apart, 1.5x, as under white noise; `python benchmarks/fit_speed.py
    # --only noise`). Here: both against 40 draws of one sphere (over 100 draws the
    # robust errors' chi^2 was 0.92 to 1.30 a parameter, the plain ones' 0.98 to 2.35).
    truth = sphere(cs=0.3, es=10.0)
    clean = np.asarray(dt.render(truth))
    rng = np.random.default_rng(5)
    sd = 0.03 * np.sqrt(clean)
    targets = np.stack([clean + sd * rng.normal(size=clean.shape) for _ in range(40)])
    batch = fitting.fit_batch(truth, targets, start="scene", truths=truth)
    g = batch[0].goodness
    assert g.verdict == "consistent" and g.uneven() and g.trend_z > 10, str(g.to_dict())
    (w,) = [w for w in batch[0].warnings if "grows with the image's brightness" in w]
    assert "robust_stderr" in w and ("too narrow for" in w or "too wide for" in w), w
    values = np.stack([r.values for r in batch])
    robust = np.stack([r.robust_stderr for r in batch])
    plain = np.stack([r.stderr for r in batch])
    errors_robust = (values - np.asarray(batch[0].truth)) / robust
    errors_plain = (values - np.asarray(batch[0].truth)) / plain
    # The mean squared error in standard errors: near 1 for the right error bars.
    robust_chi2, plain_chi2 = np.mean(errors_robust**2), np.mean(errors_plain**2)
    assert 0.7 < robust_chi2 < 1.4 and plain_chi2 > 1.25 * robust_chi2, (robust_chi2, plain_chi2)
    assert batch[0].to_dict()["parameters"]["objects[0].cs"]["robust_stderr"] == robust[0, 3]
    # One noise level: no warning, and robust errors within the sandwich's own spread.
    white = fitting.fit(truth, clean + 0.01 * rng.normal(size=clean.shape), noise=0.01)
    assert not white.goodness.uneven() and abs(white.goodness.trend_z) < 4, str(white.goodness.to_dict())
    assert not any("brightness" in w for w in white.warnings)
    np.testing.assert_allclose(white.robust_stderr, white.stderr, rtol=0.25)


def test_a_numerically_singular_direction_gets_no_robust_error_bar_either():
    # Two parameters whose columns of J agree to 1e-12 (J^T J singular to float64
    # precision along their difference) get NaN standard errors; the sandwich, built on
    # the same pseudo-inverse, must not give them finite ones (the pseudo-inverse
    # leaves that direction out, which says nothing about it), while the third keeps its own.
    rng = np.random.default_rng(0)
    J = rng.normal(size=(200, 3))
    J[:, 1] = J[:, 0] * (1 + 1e-12)
    r = 0.01 * rng.normal(size=200)
    H, M, keep = J.T @ J, J.T @ (r[:, None] ** 2 * J), np.ones(3, bool)
    cov, undetermined, inv = _covariance(H, keep, 0.01, np.float64)
    assert sorted(undetermined) == [0, 1]
    robust, warning = _uneven_noise(cov, inv, M, keep, ["a", "b", "c"], float(r @ r), 197, None)
    assert np.isnan(robust[:2]).all() and warning is None
    assert np.isfinite(robust[2]) and 0.5 < robust[2] / np.sqrt(cov[2, 2]) < 2


def test_a_target_of_srgb_codes_taken_for_linear_brightness_is_named(monkeypatch):
    # A PNG read as codes / 255, or an sRGB render saved as an array: the model cannot
    # explain it (over 8x the noise), and the warning names the encoding, which a fit of
    # the decoded values explains (here 1.04x their noise). With and without noise given;
    # the highlight clipped at 1 (censored in the decoded values).
    truth = sphere(cs=0.6)
    linear = np.asarray(dt.render(truth))
    assert linear.max() > 1
    codes = np.asarray(dt.srgb_encode(np.clip(linear, 0, 1)))
    noisy = np.clip(codes + 0.01 * np.random.default_rng(0).normal(size=codes.shape), 0, 1)
    fits = []
    one_fit = fitting._fit._fit_problem

    def recorded(*args, **kw):  # each fit's own times, as it returned them
        f = one_fit(*args, **kw)
        fits.append((f.compile_s, f.run_s))
        return f

    monkeypatch.setattr(fitting._fit, "_fit_problem", recorded)
    for target, noise in ((codes, None), (noisy, 0.01)):
        fits.clear()
        r = fitting.fit(truth, target, noise=noise)
        assert r.goodness.verdict == "misfit", r.goodness
        (w,) = [w for w in r.warnings if "looks sRGB-encoded" in w]
        assert "decode it first" in w and "(consistent)" in w, w
        # Noise-free, only sRGB explains the values; with sd 0.01 a power of 2.2 may too.
        assert noise is not None or "gamma" not in w, w
        no_number_words(r)
        # The result's times include the fits of the decoded values (sRGB and gamma).
        assert len(fits) == 3 and r.run_s == sum(run for _, run in fits), (r.run_s, fits)
        assert r.compile_s == sum(c for c, _ in fits)
    # A plain power law (value ** (1 / 2.2)) is named as such, not as sRGB.
    gamma = np.clip(np.clip(linear, 0, 1) ** (1 / 2.2) + 0.01 * np.random.default_rng(2).normal(size=codes.shape), 0, 1)
    for target, noise in ((np.clip(linear, 0, 1) ** (1 / 2.2), None), (gamma, 0.01)):
        r = fitting.fit(truth, target, noise=noise)
        (w,) = [w for w in r.warnings if "looks" in w and "encoded" in w]
        assert "gamma-encoded" in w and "target ** 2.2" in w, w
        assert noise is not None or w.startswith("the target looks gamma-encoded (values to the power 1/2.2): "), w
    decoded = fitting.fit(truth, fitting.make_target(dt.srgb_decode(noisy), truth, clipped=noisy >= 1))
    assert decoded.goodness.verdict == "consistent", decoded.goodness
    # Misfits of linear targets for other reasons get no such warning.
    lit = dt.Scene(truth.camera, truth.objects, [*truth.lights, dt.PointLight((2.0, 2.0, 4.0), 0.3)], ambient=0.1)
    for wrong in (lit, eqx.tree_at(lambda s: s.ambient, truth, truth.ambient * 3)):
        target = np.asarray(dt.render(wrong)) + 0.01 * np.random.default_rng(1).normal(size=linear.shape)
        r = fitting.fit(truth, np.clip(target, 0, 1), noise=0.01)
        assert r.goodness.verdict == "misfit" and not any("sRGB" in w for w in r.warnings), r.warnings


def test_a_target_saved_upside_down_or_transposed_is_named():
    # Rows counted from the bottom (OpenGL, many file formats) or a transposed array: the
    # target's objects coincide with the model's 96% turned back, 80% as given.
    scene = dt.example_scene("three_spheres", size=48, dtype=jnp.float64)
    image = np.asarray(dt.render(scene)) + 0.01 * np.random.default_rng(0).normal(size=(48, 48, 3))
    for turned, undo in ((image[::-1], "np.flipud(target)"), (np.swapaxes(image, 0, 1), "np.swapaxes(target, 0, 1)")):
        r = fitting.fit(scene, np.ascontiguousarray(turned), noise=0.01)
        assert r.goodness.verdict == "misfit" and f"fit {undo}" in r.goodness.cause, r.goodness.cause
        assert any(f"fit {undo}" in w for w in r.warnings)
    r = fitting.fit(scene, image, noise=0.01)
    assert r.goodness.verdict == "consistent" and "coincide" not in r.goodness.cause
    # A misfit for another reason (a light the model lacks) names no orientation.
    lit = dt.Scene(scene.camera, scene.objects, [*scene.lights, dt.PointLight((0.0, 5.0, 2.0), 0.6)],
                   ambient=scene.ambient)
    r = fitting.fit(scene, np.asarray(dt.render(lit)) + 0.01 * np.random.default_rng(1).normal(size=(48, 48, 3)),
                    noise=0.01)
    assert r.goodness.verdict == "misfit" and "coincide" not in r.goodness.cause, r.goodness.cause


def test_a_target_with_another_background_is_named_and_a_transparent_one_left_out(tmp_path):
    # A render saved with a transparent background (alpha 0 and colour 0 where nothing is
    # hit) and read as colour alone was a misfit "spread over the objects' surfaces":
    # 93% of the residual lay on the model's background, half of it within 2 pixels of
    # silhouettes (three spheres, background (0.02, 0.02, 0.05)). Another background is
    # named with both colours; the transparent PNG's pixels are left out, with a warning.
    import imageio.v3 as iio

    scene = dt.example_scene("three_spheres", size=48, dtype=jnp.float64)
    image = noisy(scene, 0.01, 3)
    gb = dt.trace(scene)
    seen = np.asarray(gb.hit).reshape(48, 48)
    for other, reads in ((0.0, "(0, 0, 0)"), (0.3, "(0.3")):
        r = fitting.fit(scene, np.where(seen[..., None], image, other), noise=0.01)
        g = r.goodness
        assert g.verdict == "misfit" and f"the target reads {reads}" in g.cause, g.cause
        assert "the scene's background is (0.02, 0.02, 0.05)" in g.cause and "coincide" not in g.cause, g.cause
    # the same scene turned upside down: its objects on the model's background, no other background
    r = fitting.fit(scene, np.ascontiguousarray(image[::-1]), noise=0.01)
    assert "target reads" not in r.goodness.cause and "coincide" in r.goodness.cause, r.goodness.cause

    clean = np.asarray(dt.render(scene))
    codes = np.round(dt.srgb_encode(np.clip(clean, 0, 1)) * 255).astype(np.uint8)
    alpha = np.where(seen, 255, 0).astype(np.uint8)
    alpha[seen & (np.arange(48)[:, None] == 30)] = 200  # a partly transparent row
    path = tmp_path / "transparent.png"
    iio.imwrite(path, np.concatenate([codes * seen[..., None], alpha[..., None]], -1))
    with pytest.warns(UserWarning, match=rf"{int((alpha < 255).sum())} pixels .* transparent or partly"):
        target = fitting.load_target(path, scene)
    assert np.all(np.asarray(target.weight)[alpha < 255] == 0) and np.all(np.asarray(target.weight)[alpha == 255] == 1)
    r = fitting.fit(scene, target)
    assert r.goodness.verdict == "consistent", str(r.goodness)
    mask = np.ones((48, 48, 3), bool)
    mask[:, :5] = False
    with pytest.warns(UserWarning):
        both = np.asarray(fitting.load_target(path, scene, mask=mask).weight)
    np.testing.assert_array_equal(both > 0, mask & (alpha == 255)[..., None])
    iio.imwrite(path, np.concatenate([codes, alpha[..., None] * 0], -1))
    with pytest.raises(fitting.TargetError, match="transparent everywhere"):
        fitting.load_target(path, scene)
    iio.imwrite(path, np.concatenate([codes, alpha[..., None] * 0 + 255], -1))  # opaque: as RGB
    iio.imwrite(tmp_path / "rgb.png", codes)
    np.testing.assert_array_equal(fitting.load_target(path, scene).image, fitting.load_target(tmp_path / "rgb.png", scene).image)


def test_an_offset_target_a_brighter_one_and_brighter_highlights_are_named():
    # A target with an offset subtracted (values below zero, which no model makes) was a
    # misfit "spread over the objects' surfaces", and one brighter than coefficients up to
    # 1 allow (a float image of 0..255 values, another exposure) the same; decoding the
    # negative values for the sRGB check warned "invalid value encountered in power".
    scene = dt.example_scene("three_spheres", size=48, dtype=jnp.float64)
    image = noisy(scene, 0.01, 4)
    g = fitting.fit(scene, image - 0.1, noise=0.01).goodness
    assert g.verdict == "misfit" and "below zero by more than 4 times the noise" in g.cause, g.cause
    assert "offset subtracted" in g.cause and "brighter" not in g.cause, g.cause
    r = fitting.fit(scene, image * 255, noise=0.01)
    assert r.goodness.verdict == "misfit" and "The target is brighter than the model where it misfits" in r.goodness.cause
    assert "below zero" not in r.goodness.cause
    # neither where the model explains the target, nor for a misfit of both signs (a
    # sphere moved), where the target is the brighter in only part of it
    assert "below zero" not in fitting.fit(scene, image, noise=0.01).goodness.cause
    k = next(i for i, o in enumerate(scene.objects) if isinstance(o, dt.Sphere))
    moved = eqx.tree_at(lambda s: s.objects[k].center, scene, np.asarray(scene.objects[k].center) + 0.05)
    g = fitting.fit(moved, image, noise=0.01).goodness
    assert g.verdict == "misfit" and "brighter" not in g.cause and "below zero" not in g.cause, g.cause
    # a highlight 5x as bright as the scene's (cs would have to be about 3): its few
    # pixels are named as highlights, not as hot pixels
    one = dt.example_scene("one_sphere", size=64, dtype=jnp.float64)
    mat = one.objects[0].material
    spec = np.asarray(dt.render(one)) - np.asarray(dt.render(one.with_materials([dt.Material(mat.ci, 0.0, mat.es)])))
    g = fitting.fit(one, noisy(one, 0.01, 1) + 4 * spec, noise=0.01).goodness
    assert g.verdict == "misfit" and "most of them on the model's highlights" in g.cause, g.cause
    assert "hot pixels" not in g.cause and "The target is brighter than the model" in g.cause, g.cause
    assert "another colour" not in g.cause, g.cause
    # highlights tinted (a metal's), red up and blue down, or the other way: a colour no
    # cs makes (the equation's highlight is cs times the light's colour in every channel)
    for tint in ([1.0, 0.6, 0.3], [0.5, 0.8, 1.0]):
        g = fitting.fit(one, noisy(one, 0.01, 1) + spec * (np.array(tint) - 1), noise=0.01).goodness
        assert g.verdict == "misfit" and "most of them on the model's highlights" in g.cause, g.cause
        assert "of another colour than the lights'" in g.cause and "hot pixels" not in g.cause, g.cause
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        low = dt.srgb_decode(np.array([-0.2, 0.0, 0.04045]))
    np.testing.assert_allclose(low, [-0.2 / 12.92, 0.0, 0.04045 / 12.92])


def test_a_few_hot_pixels_are_named_and_masking_them_is_consistent():
    truth = sphere()
    target = noisy(truth, 0.01, 7)
    rows, cols = np.array([20, 24, 30, 12, 40]), np.array([22, 25, 18, 30, 9])
    target[rows, cols] += 1.0  # five hot pixels, 0.2% of the image
    r = fitting.fit(truth, target)
    g = r.goodness
    assert g.verdict == "misfit", r.summary()
    assert "half of it beyond the noise lies in" in g.cause and "outliers" in g.cause, g.cause
    worst = re.search(r"largest at row (\d+), column (\d+)", g.cause).groups()
    assert (int(worst[0]), int(worst[1])) in set(zip(rows.tolist(), cols.tolist())), g.cause
    mask = np.ones((SIZE, SIZE), bool)
    mask[rows, cols] = False
    masked = fitting.fit(truth, fitting.make_target(target, truth, mask=mask), truth=truth)
    assert masked.goodness.verdict == "consistent", masked.summary()
    assert np.all(np.abs(masked.values - masked.truth) < 5 * masked.stderr), masked.summary()


def test_an_antialiased_target_fitted_without_antialiasing_is_a_misfit():
    truth = sphere()
    target = dt.render(truth, samples=4, adaptive=True)
    r = fitting.fit(truth, target)
    assert r.goodness.verdict == "misfit", r.summary()
    assert any("antialiasing" in w for w in r.warnings)
    matched = fitting.fit(truth, target, samples=4, adaptive=True)
    assert matched.goodness.verdict == "consistent", matched.summary()
    assert abs(matched.value("objects[0].es") - 20.0) < 1e-8


def test_a_noisy_antialiased_target_fitted_without_antialiasing_is_a_misfit_at_the_silhouettes():
    # The most common slip: a target rendered with 4x4 samples, fitted with one. Its noise
    # spreads evenly over the image, so where the misfit lies is read from the residual
    # beyond the noise; and with no noise given, a residual 1.4x an estimate that is good
    # to 1% here is a misfit, not "consistent" (the fit's values are far off).
    scene = dt.example_scene("three_spheres", size=64).astype(jnp.float64)
    rng = np.random.default_rng(0)
    target = np.asarray(dt.render(scene, samples=4)) + 0.01 * rng.normal(size=(64, 64, 3))
    r = fitting.fit(scene, target, noise=0.01, truth=scene)
    g = r.goodness
    assert g.verdict == "misfit" and g.edge_share > 0.9, str(g.to_dict())
    assert "beyond the noise lies within 2 pixels of silhouettes" in g.cause, g.cause
    assert "grazing angles" not in g.cause, g.cause  # (on the edge pixels: the filter)
    scene = dt.example_scene("three_spheres", size=128).astype(jnp.float64)
    target = np.asarray(dt.render(scene, samples=4)) + 0.01 * rng.normal(size=(128, 128, 3))
    r = fitting.fit(scene, target, truth=scene)
    g = r.goodness
    assert abs(g.estimated_noise / 0.01 - 1) < 0.05 and 1.2 < g.ratio < 1.5, str(g.to_dict())
    assert g.verdict == "misfit" and "silhouettes" in g.cause, r.summary()
    assert r.max_relative_error() > 0.1


def test_on_a_small_image_light_in_narrow_shadows_is_not_called_an_edge_misfit():
    # At 40x40 the 2-pixel bands around silhouettes and shadow borders cover 40-61% of the
    # pixels, and more ambient light in the target (a misfit in the shadows, which are
    # narrow) put 81-91% of the residual there: it was named "within 2 pixels of
    # silhouettes ... check the camera". The silhouette pixels themselves tell them apart.
    for seed in (0, 2, 5):
        scene, _ = spheres_on_a_plane(seed, size=40, noise=0.0)
        brighter = eqx.tree_at(lambda s: s.ambient, scene, scene.ambient + 0.03)
        g = fitting.fit(scene, np.asarray(dt.render(brighter))).goodness
        assert g.verdict == "misfit" and "silhouettes" not in g.cause and g.edge_share > 0.75, (seed, g.cause)
        moved = eqx.tree_at(lambda s: s.camera.eye, scene, np.asarray(scene.camera.eye) * 1.01)
        g = fitting.fit(scene, np.asarray(dt.render(moved))).goodness
        assert g.verdict == "misfit" and "lies within 2 pixels of silhouettes" in g.cause, (seed, g.cause)


def blinn_phong(scene):
    """`scene` shaded in numpy with Blinn-Phong highlights, (N.H)^(4 es) (H the unit
    half vector of L and E), on difftrace's geometry (hits, normals, N.L, shadows): a
    target whose shading the equation cannot make, at grazing angles most."""
    gb = dt.trace(scene)
    P, N, ids = np.asarray(gb.position), np.asarray(gb.normal), np.asarray(gb.object_id)
    E = np.asarray(scene.camera.eye)[:, None] - P
    E /= np.maximum(np.linalg.norm(E, axis=0), 1e-300)
    mats = [o.material for o in scene.objects]
    ci = np.stack([np.broadcast_to(np.asarray(m.ci), (3,)) for m in mats] + [np.zeros(3)])[ids].T
    cs = np.array([float(m.cs) for m in mats] + [0.0])[ids]
    es = np.array([float(m.es) for m in mats] + [1.0])[ids]
    out = np.broadcast_to(np.asarray(scene.ambient), (3,))[:, None] * ci
    for light, nl in zip(scene.lights, np.asarray(gb.ndotl)):
        L = np.asarray(light.position)[:, None] - P
        H = L / np.linalg.norm(L, axis=0) + E
        nh = np.maximum((N * H).sum(0) / np.linalg.norm(H, axis=0), 0.0)
        out = out + np.asarray(light.intensity)[:, None] * (ci * nl + np.where(nl > 0, cs * nh ** (4 * es), 0.0))
    out = np.where(ids < len(mats), out, np.asarray(scene.background)[:, None])
    return out.T.reshape(scene.camera.height, scene.camera.width, 3)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_misfit_inside_the_silhouettes_names_the_shading_at_grazing_angles_too(seed):
    # Targets with Blinn-Phong highlights (random scenes, 64x64, noise 0.01): most of the
    # misfit lies within 2 pixels of silhouettes, where (N.H)^n and (R.E)^n differ most,
    # and about half of it inside them rather than on the edge pixels: the shading at
    # grazing angles is named beside the geometry. A target antialiased, or its spheres
    # moved by a third of a pixel, puts over 90% on the edge pixels: geometry alone.
    scene, _ = spheres_on_a_plane(seed, size=64, noise=0.0)
    rng = np.random.default_rng(seed)

    def cause(image):
        g = fitting.fit(scene, image + 0.01 * rng.normal(size=image.shape), noise=0.01).goodness
        assert g.verdict == "misfit" and "lies within 2 pixels of silhouettes" in g.cause, g.cause
        assert "the model's geometry or antialiasing differs" in g.cause, g.cause
        return g.cause

    assert "the target's shading differs from the equation's at grazing angles" in cause(blinn_phong(scene))
    assert "grazing" not in cause(np.asarray(dt.render(scene, samples=4)))
    moved = [dt.Sphere(o.center + 0.03, o.radius, o.material) if isinstance(o, dt.Sphere) else o for o in scene.objects]
    assert "grazing" not in cause(np.asarray(dt.render(dt.Scene(scene.camera, moved, scene.lights, ambient=scene.ambient))))


def test_a_target_clipped_at_its_top_is_named_whatever_the_verdict():
    # Highlights clipped at 1 (a float image saved clipped, a saturated photo). Noise-free:
    # a misfit whose cause is the clipping, not "outliers". With sd 0.01 the verdict may be
    # consistent (one sphere, 128x128: cs 73 standard errors low) or a misfit (here): either
    # way the clipping is named. Marked censored, both fit the truth.
    truth = sphere(cs=0.6, size=64)
    clean = np.asarray(dt.render(truth))
    assert (clean > 1).sum() > 10
    noisy = clean + 0.01 * np.random.default_rng(3).normal(size=clean.shape)
    for target, noise in ((np.clip(clean, 0, 1), None), (np.clip(noisy, 0, 1), 0.01)):
        r = fitting.fit(truth, target, noise=noise, truth=truth)
        (w,) = [w for w in r.warnings if "clipped" in w]
        assert "fitting.make_target(image, scene, clipped=image >= 1)" in w, w
        assert r.goodness.flat_top >= 3 and r.goodness.top == 1.0
        if r.goodness.verdict == "misfit":
            assert "the target is clipped (saturated) there" in w, w
        else:
            assert "looks clipped" in w, w
        assert noise is None or np.max(np.abs(r.values - r.truth) / r.stderr) > 5, r.summary()
        censored = fitting.fit(truth, fitting.make_target(target, truth, clipped=target >= 1), noise=noise, truth=truth)
        assert censored.goodness.verdict == "consistent" and censored.goodness.flat_top == 0, censored.summary()
        assert not any("clipped" in w and "censored" in w and "mark" in w for w in censored.warnings)
        assert np.max(np.abs(censored.values - censored.truth) / censored.stderr) < 5 or noise is None
    # The false precision: a consistent verdict, cs 73 standard errors off, and a warning.
    scene = dt.example_scene("one_sphere", size=128).astype(jnp.float64)
    clean = np.asarray(dt.render(scene))
    target = np.clip(clean + 0.01 * np.random.default_rng(0).normal(size=clean.shape), 0, 1)
    r = fitting.fit(scene, target, noise=0.01, truth=scene)
    assert r.goodness.verdict == "consistent" and np.max(np.abs(r.values - r.truth) / r.stderr) > 20
    assert any("the target looks clipped (saturated) there" in w for w in r.warnings), r.warnings


def test_fits_that_explain_the_target_stay_consistent_without_a_noise_given():
    # The tighter limit for one noise level (1.1x, or 5 spreads of the estimate) against
    # random scenes fitted from the truth: 90 scenes at 32x32 to 128x128, sd 0.01 and
    # 0.001, gave no misfit; under photon noise (the estimate measures its median level)
    # the limit stays 1.5x, where correct fits reached 1.36x.
    for seed in range(4):
        scene, target = spheres_on_a_plane(seed, size=32, noise=0.01)
        g = fitting.fit(scene, target, start="scene").goodness
        assert g.verdict == "consistent" and g.flat_top == 0, str(g.to_dict())
    scene, _ = spheres_on_a_plane(7, size=128, noise=0.0)
    clean = np.asarray(dt.render(scene))
    rng = np.random.default_rng(7)
    photon = clean + 0.02 * np.sqrt(np.maximum(clean, 0)) * rng.normal(size=clean.shape)
    g = fitting.fit(scene, photon, start="scene").goodness
    assert g.verdict == "consistent" and g.ratio > 1.1 and g.trend_z > 10, str(g.to_dict())


def test_a_local_minimum_from_a_far_start_restarts_from_varpro():
    truth = dt.example_scene("three_spheres", size=64).astype(jnp.float64)
    target = dt.render(truth)
    far = truth.with_materials([dt.Material((0.2, 0.9, 0.1), 0.02, 300.0)] * len(truth.objects))
    stuck = fitting.fit(far, target, start="scene", truth=truth, restart=False)
    assert stuck.goodness.verdict == "misfit", stuck.summary()
    assert any("local minimum" in w for w in stuck.warnings)
    assert any("start='varpro' needs no guess" in w for w in stuck.warnings), stuck.summary()
    assert stuck.max_relative_error() > 0.1
    no_number_words(stuck)
    fixed = fitting.fit(far, target, start="scene", truth=truth)
    assert fixed.goodness.verdict == "consistent", fixed.summary()
    assert fixed.max_relative_error() < 1e-8
    assert any("restarted from start='varpro'" in w for w in fixed.warnings)


def test_a_solve_that_ends_where_the_profile_finds_a_better_es_is_fitted_again_from_there():
    # Random scene 23's plane (true es 32.4, cs 0.69): the solve from the grid start ends
    # in a local minimum, and the global profile of its es finds es = 31.6 fitting
    # better by chi^2 1.5. `fit` fits again from there and keeps the lower cost.
    scene, target = spheres_on_a_plane(23, size=64, noise=0.01)
    stuck = fitting.fit(scene, target, noise=0.01, truth=scene, restart=False)
    assert set(stuck.better) == {3} and abs(stuck.better[3][0] - 31.6) < 0.1, stuck.summary()
    assert any("did not end at objects[3].es's best value" in w for w in stuck.warnings)
    assert stuck.to_dict()["better"]["objects[3]"]["es"] == stuck.better[3][0]
    r = fitting.fit(scene, target, noise=0.01, truth=scene)
    assert r.cost < stuck.cost and not r.better, r.summary()
    assert r.warnings[0].startswith("the solve ended in a local minimum") and "objects[3].es = 31.6" in r.warnings[0]
    assert abs(r.value("objects[3].es") - 32.4) < 2 and r.value("objects[3].cs") == 1.0, r.summary()
    assert r.goodness.verdict == "consistent"


def test_noise_estimate_and_chi2_tail():
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    smooth = np.stack([0.3 + 0.2 * xx + 0.1 * yy, 0.5 - 0.1 * xx * yy, 0.2 + 0.05 * yy], -1)
    usable = np.ones(smooth.shape, bool)
    assert estimate_noise(smooth, usable) < 1e-3  # shading alone: next to no response
    est = estimate_noise(smooth + 0.02 * rng.normal(size=smooth.shape), usable)
    assert 0.018 < est < 0.022
    assert np.isnan(estimate_noise(smooth, np.zeros_like(usable)))  # nothing usable
    # Wilson-Hilferty against known quantiles of chi^2 with 100 dof.
    assert abs(_chi2_sf(100.0, 100) - 0.4812) < 2e-3
    assert abs(_chi2_sf(135.807, 100) - 0.01) < 1e-3


def test_batch_members_and_joint_views_get_their_own_verdict():
    truth = sphere()
    pixel = 2 * 5 * np.tan(np.radians(15)) / SIZE
    good = noisy(truth, 0.01, 5)
    bad = noisy(sphere(center=(2 * pixel, 0.0, 0.0)), 0.01, 6)
    batch = fitting.fit_batch(truth, [good, bad], noise=0.01)
    verdicts = [r.goodness.verdict for r in batch.results]
    assert verdicts == ["consistent", "misfit"], [r.summary() for r in batch.results]
    alone = fitting.fit(truth, good, noise=0.01)
    assert abs(batch.results[0].goodness.chi2 - alone.goodness.chi2) < 1e-6 * alone.goodness.chi2
    joint = fitting.fit_joint([truth, truth], [good, bad], noise=0.01)
    assert joint.goodness.verdict == "misfit" and "in view 1" in joint.goodness.cause
    assert any("does not explain" in w for w in joint.warnings)


def _three_spheres_noisy(size=48, dtype=jnp.float64):
    s = dt.example_scene("three_spheres", size=size, dtype=jnp.float64)
    t = np.asarray(dt.render(s)) + 0.01 * np.random.default_rng(0).normal(size=(size, size, 3))
    start = s.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(s.objects))
    return start.astype(dtype), t.astype(dtype)


def test_a_solve_stopped_short_of_its_minimum_says_how_far():
    # Loose tolerances or too few steps end the solve early: the values are then not the
    # least-squares fit their error bars describe. The report measures the distance by
    # the Gauss-Newton step at the end, in standard errors, and it matches the distance
    # to the fully converged fit (to a factor of 2: the step is a linear prediction).
    # `fit_joint` of one view reports without polishing; `fit` then takes up to three
    # Gauss-Newton steps and gets within the flag.
    start, t = _three_spheres_noisy()
    best = fitting.fit(start, t)
    assert best.remaining < 1e-3 and not any("short of" in w for w in best.warnings)
    for kw in (dict(rtol=1e-2, atol=1e-2), dict(max_steps=1)):
        r = fitting.fit_joint([start], [t], **kw)
        actual = np.max(np.abs(r.values - best.values) / best.stderr)
        assert actual > 0.2, (kw, actual)
        assert 0.5 * actual <= r.remaining <= 2 * actual, (kw, r.remaining, actual)
        assert any("standard errors short of the least-squares minimum" in w for w in r.warnings), r.warnings
        assert "SHORT of the minimum" in r.summary()
        assert r.to_dict()["remaining"] == pytest.approx(r.remaining)
        no_number_words(r)
        polished = fitting.fit(start, t, restart=False, **kw)
        assert polished.remaining < fitting.SHORT and not any("short of" in w for w in polished.warnings)
        assert np.max(np.abs(polished.values - best.values) / best.stderr) < 0.2
        assert r.steps < polished.steps <= r.steps + 3


@pytest.mark.parametrize("solver", ["lm", "gn", "dogleg"])
def test_float32_fits_under_x64_end_within_their_error_bars(solver):
    # A float32 scene in a process with x64 on (the solver's trust-region scalars are
    # float64 there) fits; it ends within a tenth of its error bars of the float64 fit
    # (its own geometry pass is float32 too) and reports a distance from its minimum
    # (float32's stopping rule: 0.035 standard errors) that is below the flag.
    start, t = _three_spheres_noisy(dtype=jnp.float32)
    r = fitting.fit(start, t, solver=solver)
    r64 = fitting.fit(start.astype(jnp.float64), t.astype(np.float64), solver=solver)
    assert r.success and r.values.dtype == np.float64
    assert np.max(np.abs(r.values - r64.values) / r64.stderr) < 0.1
    assert 0 < r.remaining < 0.1 and not any("short of" in w for w in r.warnings), r.remaining


def _sphere_on_plane(size=64):
    return dt.Scene(
        dt.Camera(eye=(0, 0, 5), look_at=(0, 0, 0), fov=30, width=size, height=size),
        [
            dt.Sphere((0, 0, 0), 1.0, dt.Material((0.9, 0.5, 0.2), 0.4, 25.0)),
            dt.Plane((0, -1, 0), (0, 1, 0), dt.Material(0.6, 0.0, 1.0)),
        ],
        [dt.PointLight((-3, 3, 4), 1.0), dt.DirectionalLight((0, -1, 0), 0.2)],
        ambient=0.05,
    ).astype(jnp.float64)


def test_an_8bit_target_of_the_right_model_is_consistent(tmp_path):
    # An 8-bit PNG rounds every value to its code: on smooth shading that error is
    # structured, and the noise estimated from the target's second differences misses
    # it (6.6e-5 against a residual of 1.1e-3: "misfit", ratio 17). Counted as the
    # target's rounding (one code step over sqrt(12)), the right model is consistent,
    # a plane's cs = 0 reached on its bound is no "stopped short", and a model without
    # the target's antialiasing is still a misfit at the silhouettes.
    s = _sphere_on_plane()
    path = str(tmp_path / "target.png")
    dt.write_image(path, dt.render(s, samples=4, adaptive=True))
    r = fitting.fit(s, path, samples=4, adaptive=True)
    g = r.goodness
    assert g.verdict == "consistent" and 0.5 < g.ratio < 1.5 and g.rounding > 1e-4, str(g)
    assert "rounding" in str(g)
    assert not any("short of" in w for w in r.warnings), r.warnings
    truth = fitting.make_layout(s, ("ci", "cs", "es")).read(s)
    sphere = slice(0, 5)
    assert np.all(np.abs(r.values[sphere] - np.asarray(truth)[sphere]) <= 5 * r.stderr[sphere]), r.summary()
    given = fitting.fit(s, path, samples=4, adaptive=True, noise=1e-6)
    assert given.goodness.verdict == "consistent", str(given.goodness)
    off = fitting.fit(s, path)
    assert off.goodness.verdict == "misfit" and off.goodness.edge_share > 0.9, str(off.goodness)


def test_a_residual_smooth_over_the_surfaces_is_a_misfit_at_the_noise_level():
    # Random scene 2 (64x64, noise 0.01) with the left half of the target 2% brighter: the
    # residual is 1.17x the noise estimated from the target, under the 1.5x allowed where
    # the squared residual grows with the brightness and neighbours correlate (photon or
    # blurred noise), and it was "consistent" with the truth up to 23 standard errors
    # off. Its means over 8x8 blocks of the surfaces are 3.6 times (squared) what noise of
    # its own level gives: a misfit. Noise gives about 1 (64 fits of 16 scenes at 48x48
    # and 96x96 with white, photon and 3x3 blurred noise: at most 1.7 spreads).
    scene, clean = spheres_on_a_plane(2, size=64, noise=0.0)
    clean = np.asarray(clean)
    rng = np.random.default_rng(102)
    white = clean + 0.01 * rng.normal(size=clean.shape)
    brighter = white.copy()
    brighter[:, :32] *= 1.02
    r = fitting.fit(scene, brighter, truth=scene)
    g = r.goodness
    assert g.verdict == "misfit" and g.structured() and g.ratio < 1.5 and g.structure > 2, str(g.to_dict())
    assert g.cause.startswith("it varies smoothly over the objects' surfaces"), g.cause
    (w,) = [w for w in r.warnings if "does not explain the target" in w]
    assert "varies smoothly" in w and "give its noise as `noise`" not in w, w  # (a blurred target's advice)
    photon = clean + 0.03 * np.sqrt(np.maximum(clean, 0)) * rng.normal(size=clean.shape)
    for target in (white, photon):
        g = fitting.fit(scene, target).goodness
        assert g.verdict == "consistent" and abs(g.structure_z) < 3 and g.blocks > 50, str(g.to_dict())


def _fitted_rounded(dtype, size, tmp_path, within):
    """Random scene 3's noise-free render rounded to `dtype` and fitted in float64:
    consistent, the rounding counted (its rms that of the actual rounding error, to
    `within`), a warning naming `dtype` and none photon noise; a `.npy` file of that
    dtype gets the same step. ``(scene, clean render, rounded image, result)``."""
    scene, _ = spheres_on_a_plane(3, size=size, noise=0.0)
    clean = np.asarray(dt.render(scene))
    rounded = clean.astype(dtype)
    r = fitting.fit(scene, rounded)
    g = r.goodness
    actual = np.sqrt(np.mean((rounded.astype(np.float64) - clean) ** 2))
    assert g.verdict == "consistent" and g.rounded_to == np.dtype(dtype).name, str(g)
    assert abs(g.rounding / actual - 1) < within, (g.rounding, actual)
    assert any(w.startswith(f"the target's rounding to {np.dtype(dtype).name}") for w in r.warnings), r.warnings
    assert not any("photon noise" in w or "8-bit" in w for w in r.warnings), r.warnings
    path = tmp_path / "rounded.npy"
    np.save(path, rounded)
    target = fitting.load_target(path, scene)
    assert target.rounded == np.dtype(dtype).name
    np.testing.assert_array_equal(np.asarray(target.step), np.spacing(np.abs(rounded)).astype(np.float64))
    return scene, clean, rounded, r


def test_a_float16_target_counts_its_rounding_as_noise(tmp_path):
    # A half-float image rounds each value to within 2^-11 of its size: an error that
    # grows with the brightness and that the noise estimated from the target's second
    # differences misses (random scene 3, noise-free: 6.0e-5 against a residual of
    # 1.26e-4, "misfit", ratio 2.1). Counted as the target's rounding (each value's
    # float16 step over sqrt(12)), the right model is consistent, and the warning names
    # float16, not photon noise. Read from a float16 .npy file, the same.
    scene, clean, half, _ = _fitted_rounded(np.float16, 64, tmp_path, 0.02)
    bad = half.copy()
    bad[2, 3, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the one error below, no numpy warning before it
        with pytest.raises(fitting.TargetError, match=r"non-finite value at pixel \(row 2, column 3\)"):
            fitting.make_target(bad, scene)
    # With noise of 0.01 the rounding is a small part of it: no word of it.
    rng = np.random.default_rng(3)
    noisy = clean + 0.01 * rng.normal(size=clean.shape)
    r = fitting.fit(scene, noisy.astype(np.float16))
    assert r.goodness.verdict == "consistent" and not any("float16" in w for w in r.warnings), r.warnings
    # ... and the noise estimated from the target measures that noise: 20 hot pixels
    # (+0.1, residual 1.16x) are a misfit as in float64, not within a rounded target's
    # looser 1.5x.
    noisy.reshape(-1, 3)[rng.choice(64 * 64, 20, replace=False)] += 0.1
    for target in (noisy, noisy.astype(np.float16)):
        g = fitting.fit(scene, target).goodness
        assert g.verdict == "misfit" and g.ratio < 1.5 and "pixels" in g.cause, str(g.to_dict())
    # A float16 array of sRGB codes is named as one of float64 is (its step decoded too).
    codes = np.asarray(dt.srgb_encode(np.clip(clean, 0, 1))).astype(np.float16)
    r = fitting.fit(scene, codes)
    (w,) = [w for w in r.warnings if "looks sRGB-encoded" in w]
    assert "(consistent)" in w and "decode it first" in w, w
    # A small render, where the target's second differences hold the shading's own
    # curvature (noise estimated 1.8e-4, residual 5.1e-5, its rounding 5.0e-5): the
    # rounding is still named as most of the residual, and the level that grows with
    # the brightness is not called photon noise.
    small = dt.example_scene("one_sphere", size=32).astype(jnp.float64)
    r = fitting.fit(small, np.asarray(dt.render(small)).astype(np.float16))
    assert r.goodness.rounding_is_most(), str(r.goodness)
    assert not any("photon noise" in w for w in r.warnings), r.warnings


def test_a_float32_target_of_a_float64_fit_counts_its_rounding_as_noise(tmp_path):
    # A float32 image rounds each value to within 2^-24 of its size. Fitted in float64
    # with no noise, that rounding is the whole residual, and it grows with the
    # brightness: it was taken for photon noise (noise-free float32 targets of 8 random
    # scenes: every report blamed "photon noise, a Monte Carlo render"). Counted as the
    # target's rounding, the warning names float32. In a float32 fit that rounding is
    # the arithmetic's own: no step.
    scene, clean, single, _ = _fitted_rounded(np.float32, 48, tmp_path, 0.05)
    single32 = scene.astype(jnp.float32)
    for target in (fitting.make_target(single, single32), fitting.load_target(tmp_path / "rounded.npy", single32)):
        assert target.step is None and target.rounded == "", target
    rng = np.random.default_rng(3)
    r = fitting.fit(scene, (clean + 0.01 * rng.normal(size=clean.shape)).astype(np.float32))
    assert r.goodness.verdict == "consistent" and not any("float32" in w for w in r.warnings), r.warnings


def test_error_bars_allow_for_a_parameter_that_ended_on_its_bound():
    # The true cs = 1 sits on its bound; in this noise draw the fit ends there. Held at
    # 1, cs would pass none of its uncertainty to the es it trades off against; a bound
    # reached by a fit is not known to be the truth, so es's error bar is marginal over
    # cs: sigma * sqrt((J^T J)^-1) over (ci, cs, es), with J by forward mode through
    # `render` here (independent of the fit's coloured Jacobian).
    import jax

    sigma = 0.05
    truth = sphere(cs=1.0, es=20.0)
    r = fitting.fit(truth, noisy(truth, sigma, 0), noise=sigma, truth=truth)
    assert r.at_bound == ["objects[0].cs"], r.summary()
    v = r.values
    i = r.names.index("objects[0].es")

    def image(q):
        return dt.render(truth.with_materials([dt.Material(q[:3], q[3], q[4])])).ravel()

    J = np.asarray(jax.jacfwd(image)(jnp.asarray(v)))
    marginal = sigma * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    held = sigma * np.sqrt(np.diag(np.linalg.inv(np.delete(np.delete(J.T @ J, 3, 0), 3, 1))))
    kept = [0, 1, 2, 4]
    np.testing.assert_allclose(r.stderr[kept], marginal[kept], rtol=1e-6)
    assert np.isnan(r.stderr[3])
    assert r.stderr[i] > 1.2 * held[3], (r.stderr[i], held[3])  # 1.35x here
    assert abs(r.values[i] - 20.0) < 3 * r.stderr[i]
    ratio = float(np.max(marginal[kept] / held))
    assert any(
        w.startswith("the standard errors of objects[0].es allow for objects[0].cs, which ended on its bound")
        and f"up to {ratio:.3g} times smaller" in w
        for w in r.warnings
    ), r.summary()
    no_number_words(r)


def test_a_solver_out_of_steps_at_the_minimum_says_so():
    # Out of steps is not always short of the minimum: where the last Gauss-Newton step
    # is within fitting.SHORT standard errors, the warning says the values are the
    # minimum to that precision; where it is not, it says nothing of the kind.
    truth = sphere()
    start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)])
    target = noisy(truth, 0.01, 1)
    near = fitting.fit(start, target, noise=0.01, max_steps=1, start="scene", restart=False)
    far = fitting.fit(start, target, noise=0.01, max_steps=2, start="scene", restart=False)
    (w,) = [w for w in near.warnings if w.startswith("the solver did not converge")]
    assert not near.success and near.remaining <= fitting.SHORT, near.summary()
    assert f"the Gauss-Newton step from the values is {near.remaining:.2g} standard errors" in w, w
    assert "least-squares minimum to that precision" in w
    (w,) = [w for w in far.warnings if w.startswith("the solver did not converge")]
    assert far.remaining > fitting.SHORT and w == "the solver did not converge: nonlinear_max_steps_reached", w
    no_number_words(near)


def es_off(r, o):
    """How far objects[o].es ended from the truth, in its standard errors."""
    i = r.names.index(f"objects[{o}].es")
    return abs(r.values[i] - r.truth[i]) / r.stderr[i]


def test_batch_and_joint_fits_check_their_exponents_too():
    scene, target = spheres_on_a_plane(8)
    (member,) = fitting.fit_batch([scene], [target], noise=0.01).results
    assert any(w.startswith("objects[1].es = ") and "rests on a highlight" in w for w in member.warnings), member.summary()
    second = target + 0.01 * np.random.default_rng(1).normal(size=target.shape)
    joint = fitting.fit_joint([scene, scene], [target, second], noise=0.01, truth=scene)
    assert set(joint.intervals) == set(member.intervals), (joint.intervals, member.intervals)
    for o in (0, 2, 3):  # two views: error bars about 1/sqrt(2) of one view's
        a, b = joint.intervals[f"objects[{o}].es"]["68%"]
        se = joint.stderr[joint.names.index(f"objects[{o}].es")]
        assert abs((b - a) / (2 * se) - 1) < 0.25, (a, b, se)


def test_a_well_determined_exponent_gets_its_error_bar_as_its_profile_and_no_warning():
    truth = sphere()
    r = fitting.fit(truth, noisy(truth, 0.01, 2), noise=0.01, truth=truth)
    se = r.stderr[r.names.index("objects[0].es")]
    es = r.value("objects[0].es")
    for label, k in (("68%", 1), ("95%", 2)):
        lo, hi = r.intervals["objects[0].es"][label]
        np.testing.assert_allclose([lo, hi], [es - k * se, es + k * se], rtol=0.1 * k * se / es)
    assert not any("too narrow an error bar" in w or "best value" in w for w in r.warnings), r.summary()
    # A noise-free target: its sigma is rounding, which a profile cannot resolve.
    clean = fitting.fit(truth, dt.render(truth), truth=truth)
    assert clean.intervals == {}, clean.intervals


def seed_8_says_its_exponent_is_not_bounded(r):
    # objects[1] shows only the faint tail of its highlight: the fit ends at es = 3.5
    # +- 3.6, cs 0.014, against a true 40.6 and 0.50, more than 10 standard errors off
    # and no worse a fit. The highlight it fits lowers chi^2 by 3.1 from none, as noise
    # alone does in 13% of images: no highlight at all, and with it any es, is within
    # the 95% range, which holds the truth; a warning says so. The other objects'
    # exponents are within their error bars.
    assert es_off(r, 1) > 10, r.summary()
    assert r.intervals["objects[1].es"]["95%"] == (None, None), r.intervals
    (w,) = [w for w in r.warnings if w.startswith("objects[1].es = ")]
    assert "rests on a highlight the image may not show: adding one lowers chi^2 by 3.07 from none" in w, w
    assert "(p = 0.13)" in w and "within chi^2 + 4 (about 95%): es's range there is unbounded" in w, w
    cs_lo, cs_hi = r.intervals["objects[1].cs"]["95%"]
    assert cs_lo < r.value("objects[1].cs") < cs_hi and cs_lo < r.truth[r.names.index("objects[1].cs")] < cs_hi
    for o in (0, 2, 3):
        assert es_off(r, o) < 3, r.summary()
        assert not any(w.startswith(f"objects[{o}].es = ") for w in r.warnings), r.summary()
        a, b = r.intervals[f"objects[{o}].es"]["68%"]
        se = r.stderr[r.names.index(f"objects[{o}].es")]
        assert a is not None and b is not None and abs((b - a) / (2 * se) - 1) < 0.25, (a, b, se)
    no_number_words(r)
    assert json.loads(r.to_json())["intervals"]["objects[1].es"]["95%"][1] is None


def test_the_profile_ranges_hold_the_truth_as_often_as_they_say_in_scenes_nobody_designed():
    # 9 random scenes here (31 exponents: 68% and 94% in the profile's ranges;
    # benchmarks/coverage.py runs 60: 216 exponents, 69% and 96% in
    # the profile's 68% and 95% ranges). The exponents the report calls too narrow, or
    # resting on a highlight the image may not show, are the ones whose error bars miss
    # the truth: their ranges hold it.
    every, flagged = [], []
    for seed in range(9):
        scene, target = spheres_on_a_plane(seed)
        r = fitting.fit(scene, target, noise=0.01, truth=scene)
        if seed == 8:
            seed_8_says_its_exponent_is_not_bounded(r)
        narrow = {
            w.split(" = ")[0] for w in r.warnings if "too narrow an error bar" in w or "rests on a highlight" in w
        }
        for name, iv in r.intervals.items():
            if not name.endswith(".es"):
                continue
            i = r.names.index(name)
            t = r.truth[i]
            row = [abs(t - r.values[i]) <= 2 * r.stderr[i]]
            row += [(lo is None or lo <= t) and (hi is None or t <= hi) for lo, hi in (iv["68%"], iv["95%"])]
            every.append(row)
            if name in narrow:
                flagged.append(row)
    every, flagged = np.array(every), np.array(flagged)
    assert len(every) >= 30 and len(flagged) >= 3, (len(every), len(flagged))
    assert 0.55 <= every[:, 1].mean() <= 0.85 and every[:, 2].mean() >= 0.85, every.mean(0)
    assert flagged[:, 2].all() and flagged[:, 0].mean() < 0.9, flagged


@pytest.mark.parametrize("seed", [2, 3])
def test_a_cs_that_ended_on_zero_gets_the_upper_limit_the_image_allows(seed):
    # A matte sphere (true cs = 0, es held), noise 0.01: cs ends on its bound 0, with no
    # standard error. The report gives the largest cs within chi^2 + 1 and + 4 (its
    # profile: ci solved exactly at each cs). Independent check: cs held at that limit
    # and ci fitted again, the cost rises by 4 sigma^2 / 2.
    truth = sphere(cs=0.0, es=20.0)
    target = noisy(truth, 0.01, seed)
    r = fitting.fit(truth, target, noise=0.01, free=("ci", "cs"))
    assert r.at_bound == ["objects[0].cs"], r.summary()
    (_, u68), (_, u95) = r.intervals["objects[0].cs"]["68%"], r.intervals["objects[0].cs"]["95%"]
    assert 0 < u68 < u95 < 0.01, r.intervals
    (w,) = [w for w in r.warnings if w.startswith("objects[0].cs ended on its bound")]
    assert f"the image allows cs up to {u95:.3g} (chi^2 + 4, about 95%, es held at 20)" in w, w
    for limit, level in ((u68, 1.0), (u95, 4.0)):
        held = fitting.fit(truth.with_materials([dt.Material((0.8, 0.5, 0.3), limit, 20.0)]), target, noise=0.01, free=("ci",))
        rise = 2 * (held.cost - r.cost) / 0.01**2
        assert abs(rise - level) < 0.05 * level, (limit, rise)


def test_a_scene_whose_objects_cover_no_pixel_is_fitted_to_a_report():
    # A sphere too small to cover any of 8x8 pixels: nothing is fitted, the report says
    # so (it raised an IndexError while compacting the rows).
    scene = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 4.0), look_at=(0.0, 0.0, 0.0), fov=20.0, width=8, height=8),
        [dt.Sphere((0.0, 0.0, 0.0), 0.0625, dt.Material(0.5, 0.2, 10.0))],
        [dt.PointLight((0.0, 2.0, 4.0), 1.0)],
    ).astype(jnp.float64)
    r = fitting.fit(scene, noisy(scene, 0.01, 0), noise=0.01)
    assert "objects[0] covers no used pixel of the target: its parameters are not identifiable" in r.warnings
    assert np.isnan(r.stderr).all() and "rms residual n/a (no fitted pixel)" in r.summary()
    no_number_words(r)


def test_a_float32_fit_gets_its_profile_ranges_too():
    # float32 sums of squares resolve chi^2 differences of 1 at noise 0.01: the ranges
    # are computed (a rounding floor 25 times too cautious skipped them) and hold the truth.
    truth = sphere().astype(jnp.float32)
    target = noisy(truth, 0.01, 4).astype(np.float32)
    r = fitting.fit(truth, target, noise=0.01, truth=truth)
    lo, hi = r.intervals["objects[0].es"]["95%"]
    se = r.stderr[r.names.index("objects[0].es")]
    assert lo < 20.0 < hi and abs((hi - lo) / (4 * se) - 1) < 0.1, (lo, hi, se)
