"""The `fitting` command line."""

import json
import os
import subprocess
import sys

import pytest

from fitting._cli import main

HERE = os.path.join(os.path.dirname(__file__), "..", "data_synthetic")


def test_fit_prints_table_and_writes_json(tmp_path, capsys):
    scene = os.path.join(HERE, "one_sphere.json")
    out = tmp_path / "r.json"
    rc = main(["fit", scene, os.path.join(HERE, "one_sphere.npy"), "--truth", scene, "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "objects[0].es" in text and "true" in text and "fitted" in text
    d = json.loads(out.read_text())
    assert abs(d["parameters"]["objects[0].es"]["value"] - 25.0) < 1e-8


def test_a_transparent_png_target_warns_in_one_line(tmp_path, capsys):
    import imageio.v3 as iio
    import numpy as np

    import difftrace as dt

    scene = os.path.join(HERE, "one_sphere.json")
    image = np.load(os.path.join(HERE, "one_sphere.npy"))
    codes = np.round(dt.srgb_encode(np.clip(image, 0, 1)) * 255).astype(np.uint8)
    alpha = np.full(image.shape[:2] + (1,), 255, np.uint8)
    alpha[:4] = 0
    iio.imwrite(tmp_path / "t.png", np.concatenate([codes, alpha], -1))
    assert main(["fit", scene, str(tmp_path / "t.png"), "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    n = 4 * image.shape[1]
    assert err == [line for line in err if line.startswith("fitting: warning:")] and len(err) == 1, err
    assert f"{n} pixels" in err[0] and "left out of the fit" in err[0], err


def test_fit_errors_are_one_line_exit_2(tmp_path, capsys):
    scene = os.path.join(HERE, "one_sphere.json")
    assert main(["fit", scene, os.path.join(HERE, "sharp_highlight.npy")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fitting: error: target") and "64x64" in err[0]
    assert main(["fit", scene, str(tmp_path / "missing.npy")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["fit", scene, os.path.join(HERE, "one_sphere.npy"), "--free", "0:ks"]) == 2
    assert "unknown parameter kind 'ks'" in capsys.readouterr().err


def test_help_explains_every_option():
    r = subprocess.run([sys.executable, "-m", "fitting", "fit", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    for opt in ("--free", "--solver", "--start", "--samples", "--noise", "--truth", "--max-steps", "--out"):
        assert opt in r.stdout


def test_free_option_parses_lighting():
    from fitting._cli import _free

    assert _free(["ci,cs", "intensity"]) == ("ci", "cs", "intensity")
    assert _free(["0:ci", "intensity,ambient"]) == {0: ("ci",), "intensity": True, "ambient": True}
    with pytest.raises(ValueError, match="not both"):
        _free(["0:ci", "ci,intensity"])
