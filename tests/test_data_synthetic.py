"""Every data_synthetic case: the committed target is what the script makes, and a fit
recovers the truth (or reports why it cannot)."""

import importlib.util
import os

import numpy as np
import pytest

import difftrace as dt
import fitting

HERE = os.path.join(os.path.dirname(__file__), "..", "data_synthetic")
spec = importlib.util.spec_from_file_location("make", os.path.join(HERE, "make.py"))
make = importlib.util.module_from_spec(spec)
spec.loader.exec_module(make)

CASES = [
    "one_sphere",
    "three_spheres",
    "grazing",
    "no_highlight",
    "sharp_highlight",
    "srgb8_clipped",
    "noisy",
    "meshes",
    "textured",
]


def _fit(name):
    truth = dt.load_scene(os.path.join(HERE, f"{name}.json"))
    return fitting.fit(truth, make.target_path(name, HERE), truth=truth)


@pytest.mark.parametrize("name", CASES)
def test_committed_target_is_reproducible(name, tmp_path):
    path = make.make(name, str(tmp_path))
    new, _ = dt.read_image(path)
    old, _ = dt.read_image(make.target_path(name, HERE))
    # Float targets agree to rounding, not bit for bit: XLA's exp and log differ in the
    # last bits between CPUs, and a highlight of es = 1000 multiplies that by 1000 (a
    # fresh CI machine differed by 9e-12 relative on 12 pixels of `sharp_highlight`).
    # 8-bit PNGs must match exactly.
    tol = dict(rtol=1e-10, atol=1e-12) if path.endswith(".npy") else dict(rtol=0, atol=0)
    np.testing.assert_allclose(new, old, **tol)


@pytest.mark.parametrize("name", ["one_sphere", "three_spheres", "grazing", "sharp_highlight", "meshes"])
def test_exact_cases_recover_the_truth(name):
    r = _fit(name)
    assert r.success and r.max_relative_error() <= 1e-8, r.summary()


def test_highlight_absent_reports_es_unidentifiable():
    r = _fit("no_highlight")
    assert any("objects[0].es is not identifiable" in w for w in r.warnings), r.warnings
    assert "objects[0].cs" in r.at_bound
    for name in ("objects[0].ci[0]", "objects[0].ci[1]", "objects[0].ci[2]"):
        assert abs(r.value(name) - r.truth[r.names.index(name)]) < 1e-9


@pytest.mark.parametrize("name", ["srgb8_clipped", "noisy"])
def test_quantised_and_noisy_cases_within_their_standard_errors(name):
    r = _fit(name)
    z = np.abs(r.values - r.truth) / r.stderr
    assert np.all(z < 5), r.summary()
    assert r.max_relative_error() < 0.02, r.summary()


def test_the_committed_mesh_file_is_what_the_script_writes():
    with open(os.path.join(HERE, "torus.obj"), encoding="utf-8") as f:
        assert f.read() == make.torus_obj()


def test_the_textured_target_gives_back_its_true_texture():
    truth = dt.load_scene(os.path.join(HERE, "textured.json"))
    true = np.load(os.path.join(HERE, "textured_ci.npy"))
    np.testing.assert_array_equal(truth.objects[0].material.ci.values, true)
    np.testing.assert_array_equal(make.textured_ci(), true)
    start = truth.with_materials(
        [dt.Material(dt.Texture(np.full(true.shape, 0.5)), 0.3, 18.0), truth.objects[1].material]
    )
    r = fitting.fit_texture(start, make.target_path("textured", HERE), errors=False)
    det = r.determined["ci"]
    assert r.converged and det.sum() > 0.15 * det.size, r  # the lit, well-seen part of the front
    np.testing.assert_allclose(r.textures["ci"][det], true[det], atol=1e-8)
