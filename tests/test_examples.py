"""Every script in examples/ runs as is (in a scratch folder), and writes only into the
output folder it is given."""

import glob
import os
import subprocess
import sys

import pytest

EXAMPLES = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "examples", "*.py")))


@pytest.mark.slow
@pytest.mark.parametrize("path", EXAMPLES, ids=[os.path.basename(p) for p in EXAMPLES])
def test_example_runs(path, tmp_path):
    r = subprocess.run(
        [sys.executable, os.path.abspath(path), "results"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert set(os.listdir(tmp_path)) <= {"results"}, os.listdir(tmp_path)
    assert "max relative error" in r.stdout or "finite difference" in r.stdout
