"""The highlight test (`fitting._detect`): whether an image shows an object's highlight at
all, against closed forms, independent fits, and targets with no highlight."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from fitting import _detect, _profile, _varpro
from fitting._fit import highlight_sums, make_problem

jax.config.update("jax_enable_x64", True)


def sphere(cs=0.0, es=20.0, size=32):
    return dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), fov=30.0, width=size, height=size),
        [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.8, 0.5, 0.3), cs, es))],
        [dt.PointLight((-2.0, 3.0, 5.0), 1.0)],
        ambient=0.1,
    ).astype(jnp.float64)


def noisy(scene, seed, sigma=0.01):
    img = np.asarray(dt.render(scene))
    return img + sigma * np.random.default_rng(seed).normal(size=img.shape)


def one_sided(T):
    return 0.5 * math.erfc(math.sqrt(T / 2))  # P(z >= sqrt(T)), z ~ N(0, 1)


@pytest.mark.parametrize("T", [0.5, 2.0, 4.0, 9.0])
def test_p_values_match_closed_forms(T):
    # One grid point, or several perfectly correlated: P(max(0, z)^2 >= T) is one tail.
    # Independent points: 1 - (1 - tail)^g. Draws: 4000, so within 4 of their errors.
    tol = 4 * math.sqrt(0.25 / _detect.DRAWS)
    assert abs(_detect.p_value(T, np.ones((1, 1))) - one_sided(T)) < tol
    assert abs(_detect.p_value(T, np.ones((5, 5))) - one_sided(T)) < tol
    assert abs(_detect.p_value(T, np.eye(8)) - (1 - (1 - one_sided(T)) ** 8)) < tol
    assert _detect.p_value(0.0, np.eye(3)) == 1.0 and _detect.p_value(T, np.zeros((0, 0))) == 1.0


def test_a_strong_highlight_gets_its_union_bound_without_draws():
    p = _detect.p_value(200.0, np.eye(21))
    assert 0 < p == pytest.approx(21 * one_sided(200.0)) and p < 1e-40


def object_sums(scene, target, block=None):
    """`_detect.sums` for every object of a fit of `target`, `block` chunks at a time
    (default: all); and the problem."""
    pb = make_problem(scene, target)
    feat = _varpro.features(scene, pb.compact, pb.scale)
    block = pb.compact.chunk_object.shape[0] if block is None else block
    sums, _ = highlight_sums(feat, pb.layout, scene, block)
    return sums(list(range(len(scene.objects)))), pb


def grams(scene, target):
    per_object, pb = object_sums(scene, target)
    return (*per_object[0], np.ones(3, bool), np.zeros(3), 0.01 / float(pb.scale)), pb


def test_the_sums_in_blocks_of_rows_are_the_sums_in_one():
    # Two objects over 11 chunks of rows, in blocks of 3 (the last one clamped back over
    # chunks already summed) and in one: the same sums.
    scene = dt.Scene(
        dt.Camera(eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), fov=40.0, width=48, height=48),
        [
            dt.Sphere((-0.8, 0.0, 0.0), 0.7, dt.Material((0.8, 0.5, 0.3), 0.3, 20.0)),
            dt.Sphere((0.9, 0.0, 0.0), 0.8, dt.Material((0.2, 0.6, 0.4), 0.0, 20.0)),
        ],
        [dt.PointLight((-2.0, 3.0, 5.0), 1.0), dt.PointLight((3.0, 1.0, 4.0), (0.5, 0.4, 0.3))],
        ambient=0.1,
    ).astype(jnp.float64)
    target = noisy(scene, 0)
    one, pb = object_sums(scene, target)
    blocks, _ = object_sums(scene, target, block=3)
    assert pb.compact.chunk_object.shape[0] % 3 != 0 and len(set(np.asarray(pb.compact.chunk_object))) == 2
    for o in (0, 1):
        for a, b in zip(one[o], blocks[o], strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())
        assert one[o][0].shape == (len(_profile.GLOBAL),) * 2 and one[o][0][10, 10] > 0


def test_the_statistic_is_the_chi2_a_highlight_gains_at_the_grid_es_fitted_independently():
    # A faint highlight (cs 0.004) under noise 0.01. T is the largest chi^2 that adding a
    # highlight of one of the grid's es gains over ci alone: fits with es held there,
    # (ci, cs) free against ci alone, give the same number.
    truth = sphere(cs=0.004, es=20.0)
    target = noisy(truth, 3)
    args, _ = grams(truth, target)
    T, _ = _detect.statistic(*args)
    hh, hd, ht, dd, dt_, *_ = args
    gains = []
    for g in (8, 12, 16):  # es 1, 10, 100
        held = truth.with_materials([dt.Material((0.8, 0.5, 0.3), 0.004, float(_profile.GLOBAL[g]))])
        with_cs = fitting.fit(held, target, noise=0.01, free=("ci", "cs"), start="scene")
        without = fitting.fit(
            held.with_materials([dt.Material((0.8, 0.5, 0.3), 0.0, 20.0)]), target, noise=0.01, free=("ci",)
        )
        gains.append(2 * (without.cost - with_cs.cost) / 0.01**2)
        one, _ = _detect.statistic(hh[g : g + 1, g : g + 1], hd[g : g + 1], ht[g : g + 1], dd, dt_, *args[5:])
        assert one == pytest.approx(gains[-1], rel=1e-6, abs=1e-9), (g, one, gains[-1])
    assert T >= max(gains) > 1, (T, gains)


def test_without_a_highlight_p_values_are_uniform_where_chi2_plus_4_is_not():
    # 150 targets of a matte sphere (cs = 0) with noise: the p-values fall below 5% and
    # 32% about as often. The chi^2 a highlight gains exceeds 4 (the 95% level of one
    # parameter, which the profile alone uses) more than 3 times as often as it would
    # with one es (one-sided: 2.3%): the best of the grid's es is the noise's.
    truth = sphere()
    ps, Ts = [], []
    for seed in range(150):
        args, _ = grams(truth, noisy(truth, seed))
        T, C = _detect.statistic(*args)
        Ts.append(T)
        ps.append(_detect.p_value(T, C, draws=2000))
    ps, Ts = np.array(ps), np.array(Ts)
    assert 0.02 <= np.mean(ps <= 0.05) <= 0.10, np.mean(ps <= 0.05)
    assert 0.24 <= np.mean(ps <= 0.32) <= 0.42, np.mean(ps <= 0.32)
    assert np.mean(Ts >= 4) > 3 * one_sided(4.0), np.mean(Ts >= 4)


def test_a_fit_to_a_target_without_a_highlight_says_its_exponent_is_not_determined():
    truth = sphere()
    # Noise alone fits a faint highlight as well in 74% of images: no highlight is
    # within both levels, es gets no standard error and no range.
    r = fitting.fit(truth, noisy(truth, 2), noise=0.01)
    i = r.names.index("objects[0].es")
    assert np.isnan(r.stderr[i]) and np.isnan(r.correlation[i]).all(), r.summary()
    assert r.intervals["objects[0].es"] == {"68%": (None, None), "95%": (None, None)}, r.intervals
    assert all(lo == 0.0 for lo, _ in r.intervals["objects[0].cs"].values()), r.intervals
    (w,) = [w for w in r.warnings if w.startswith("objects[0].es = ")]
    assert "rests on a highlight the image may not show" in w and "(p = 0.74)" in w, w
    assert not re.match(r"objects\[0\]\.es = \S+ ±", w) and "the curvature's ± " in w, w  # no error bar claimed
    assert (
        "within chi^2 + 1 (about 68%) and chi^2 + 4 (about 95%)" in w and "es gets no standard error" in w
    ), w
    assert not any(
        w.startswith("objects[0].es is weakly") or "strongly correlated" in w for w in r.warnings
    ), r.warnings
    # In float32 arithmetic es gets no error bar either: the solve ends on the faint
    # highlight (p = 0.74) or, along the flat valley, at cs 8e-7 and es 3e4, where cs and
    # es are not identifiable one by one.
    r32 = fitting.fit(truth.astype(jnp.float32), noisy(truth, 2).astype(np.float32), noise=0.01)
    assert np.isnan(r32.stderr[r32.names.index("objects[0].es")]), r32.summary()
    assert any(
        "(p = 0.74)" in w or w.startswith("objects[0].cs, objects[0].es are not identifiable") for w in r32.warnings
    ), r32.summary()
    assert not any(re.search(r"\b(nan|inf)\b", w, re.IGNORECASE) for w in r.warnings), r.warnings
    assert "objects[0].es" in r.summary()
    # In 6% of images: the 68% range stands, the 95% one is open.
    r = fitting.fit(truth, noisy(truth, 6), noise=0.01)
    lo, hi = r.intervals["objects[0].es"]["68%"]
    assert lo is not None and hi is not None and r.intervals["objects[0].es"]["95%"] == (None, None)
    assert np.isfinite(r.stderr[r.names.index("objects[0].es")]), r.summary()
    (w,) = [w for w in r.warnings if w.startswith("objects[0].es = ")]
    assert "(p = 0.062)" in w and f"its profile allows es from {lo:.3g} to {hi:.3g}" in w, w


def test_a_joint_fit_of_matte_views_tests_them_together():
    # Two views of the matte sphere (the two noise draws above): the statistics add up,
    # and the warning speaks of the images.
    truth = sphere()
    r = fitting.fit_joint([truth, truth], [noisy(truth, 2), noisy(truth, 6)], noise=0.01)
    (w,) = [w for w in r.warnings if w.startswith("objects[0].es = ")]
    assert "rests on a highlight the images may not show" in w, w
    assert r.intervals["objects[0].es"]["95%"] == (None, None), r.intervals


def test_a_highlight_the_image_shows_is_left_as_the_profile_has_it():
    truth = sphere(cs=0.5)
    r = fitting.fit(truth, noisy(truth, 1), noise=0.01)
    assert not any("rests on a highlight" in w for w in r.warnings), r.summary()
    assert np.isfinite(r.stderr).all() and None not in r.intervals["objects[0].es"]["95%"]
