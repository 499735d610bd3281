"""A float32 fit's report (JAX's default precision) checks what a float64 one checks,
and says where its arithmetic cannot: bounds at float32's rounding, the exponents'
profile of objects of thousands of pixels, cs's range where the image may not show a
highlight."""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
from fitting._params import bound_sides

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "data_synthetic"))
from random_scenes import spheres_on_a_plane  # noqa: E402


def fit32(seed, noise):
    scene, target = spheres_on_a_plane(seed, size=64, noise=noise)
    scene = scene.astype(jnp.float32)
    return fitting.fit(scene, target.astype(np.float32), noise=noise, truth=scene)


def test_a_value_within_float32s_rounding_of_a_bound_is_on_it():
    # `reflect` reaches values near 0 through 1 + u: in float32 in steps of 6e-8, and a
    # float32 solve ended a cs meant for 0 at 1.19e-7.
    kinds = ["cs", "cs", "ci", "ci"]
    p = np.array([1.1920929e-07, 5e-7, 1 - 2**-24, 1 - 1e-6])
    lower, upper = bound_sides(jnp.asarray(p, jnp.float32), kinds)
    assert lower.tolist() == [True, False, False, False] and upper.tolist() == [False, False, True, False]
    lower, upper = bound_sides(p, kinds)  # float64: only what is within 1e-7
    assert lower.tolist() == [False, False, False, False] and upper.tolist() == [False, False, True, False]
    lower, _ = bound_sides(p, kinds, np.float32)  # a float64 copy of a float32 solve's values
    assert lower.tolist() == [True, False, False, False]


@pytest.mark.parametrize("seed, o, open68", [(48, 1, True), (16, 3, False)])
def test_where_the_image_may_not_show_a_highlight_cs_gets_its_range_over_every_es(seed, o, open68):
    # The fits end on a faint broad highlight (es 1.44, 2.5) of a true es 22, 13 and cs
    # 0.60, 0.65, as the float64 fits do: the image allows any cs at some es. The profile of the plane (seed 16,
    # 7,155 values) is resolved in float32.
    r = fit32(seed, 0.01)
    es, cs = f"objects[{o}].es", f"objects[{o}].cs"
    assert r.intervals[es]["95%"] == (None, None)
    assert r.intervals[cs]["95%"] == (0.0, 1.0)
    true_cs = r.truth[r.names.index(cs)]
    assert r.intervals[cs]["95%"][0] <= true_cs <= r.intervals[cs]["95%"][1]
    (said,) = [w for w in r.warnings if w.startswith(f"{es} = ")]
    assert "over every es, no cs up to 1 is ruled out" in said
    i = r.names.index(cs)
    if open68:  # its 68% range too: cs's error bar, at the fitted es, is dropped
        assert r.intervals[cs]["68%"] == (0.0, 1.0)
        assert np.isnan(r.stderr[i]) and "cs gets no standard error" in said
        assert not any(w.startswith(f"{cs} is weakly determined") for w in r.warnings)
    else:
        assert np.isfinite(r.stderr[i]) and r.intervals[cs]["68%"][1] < 0.5


def test_a_profile_float32_cannot_resolve_is_named_and_float64_checks_it():
    # Seed 3's plane (10,632 values) at noise 2e-4: float32 rounds its sum of squares
    # by more than a tenth of chi^2's unit.
    r = fit32(3, 2e-4)
    es = "objects[3].es"
    assert es not in r.intervals
    (said,) = [w for w in r.warnings if w.startswith(f"{es}'s error bar")]
    assert said.startswith(f"{es}'s error bar is the curvature's alone, unchecked") and "float32" in said
    assert "10632 values" in said and "jax_enable_x64" in said
    scene, target = spheres_on_a_plane(3, size=64, noise=2e-4)
    r64 = fitting.fit(scene, target, noise=2e-4, truth=scene)
    assert es in r64.intervals and not any("unchecked" in w for w in r64.warnings)


def test_an_es_on_its_bound_is_tested_for_a_highlight_and_cs_gets_its_range():
    # Seed 12's plane (true es 12.4, cs 0.20): the solve took es to its lower bound 1e-30,
    # where the highlight is a step, and cs to 1.5e-4, whose ± 4.5e-4 held es there. No
    # profile bounds an es on its bound; the highlight test still says whether the image
    # needs a highlight, and cs's range is then over every es.
    r = fit32(12, 0.01)
    es, cs = "objects[3].es", "objects[3].cs"
    assert es in r.at_bound and cs not in r.at_bound
    assert r.intervals[cs]["95%"] == (0.0, 1.0) and r.intervals[es]["95%"] == (None, None)
    assert np.isnan(r.stderr[r.names.index(cs)])
    (said,) = [w for w in r.warnings if w.startswith(f"{es} = ")]
    assert "rests on a highlight the image may not show" in said and "holds es near 1e-30" in said
    assert not any(w.startswith((f"{cs} is weakly determined", f"the standard errors of {cs}")) for w in r.warnings)


def test_the_profiles_baseline_is_the_fit_where_float32s_normal_equations_miss_it():
    # Seed 23's plane (true es 32.4, cs 0.69; 10,000 values): the float32 fit ends at es
    # 0.34, cs 2.8e-4, chi^2 0.38 above the float64 fit's minimum (es 33.8, cs 1; both
    # costs summed in float64). The profile's (ci, cs) at the fitted es, from the box
    # solve of float32 normal equations, had fitted worse than the solution itself, and
    # every es of the grid was said to fit better (es 31.6 by chi^2 1.5). Either mend
    # keeps it from saying so: the box solve's comparison of its active sets
    # (tests/test_fitting.py), and the profile taking the fit's own (ci, cs) where they
    # fit better (below).
    r = fit32(23, 0.01)
    es, cs = "objects[3].es", "objects[3].cs"
    assert not r.better and not any("best value" in w for w in r.warnings), r.summary()
    assert r.intervals[es]["95%"] == (None, None) and r.intervals[cs]["95%"] == (0.0, 1.0), r.intervals
    assert any(w.startswith(f"{es} = ") and "may not show" in w for w in r.warnings)


def test_where_the_box_solve_misses_its_optimum_the_profile_keeps_the_fits_own_values(monkeypatch):
    # A box solve that misses its optimum (float32's normal equations can) would put the
    # profile's row at the fitted es above the fit itself, and every es elsewhere would
    # seem to fit better: the profile takes the fit's own (ci, cs) where they fit better.
    from fitting import _varpro

    scene, target = spheres_on_a_plane(5, size=32, noise=0.01)
    r = fitting.fit(scene, target, noise=0.01)
    pb = fitting.make_problem(r.scene, target)
    feat = _varpro.features(r.scene, pb.compact, pb.scale)
    at_fit = np.array([[float(o.material.es) for o in r.scene.objects]])
    x, cost, _ = _varpro.profile(feat, pb.layout, r.scene, at_fit)
    monkeypatch.setattr(_varpro, "box_lsq", lambda G, b, pinned, value: jnp.zeros_like(b))
    x_missed, cost_missed, _ = _varpro.profile(feat, pb.layout, r.scene, at_fit)
    np.testing.assert_allclose(np.asarray(cost_missed), np.asarray(cost), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(x_missed), np.asarray(x), atol=1e-6)
