"""The README and docs as a user meets them: every code block runs as printed, in order,
in an empty folder, in a fresh process; the picture under the title is what its caption
command renders; the README stays short and free of development history."""

import json
import os
import re
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

import difftrace as dt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = ["README.md"] + sorted(
    os.path.join("docs", f) for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md")
)
FENCE = re.compile(r"^( *)```([^\n`]*)\n(.*?)^\1```", re.S | re.M)


def blocks(path):
    """``(info string, code)`` of every fenced block, the code dedented to its fence."""
    text = open(os.path.join(ROOT, path), encoding="utf-8").read()
    out = []
    for indent, info, code in FENCE.findall(text):
        lines = [line[len(indent) :] if line.startswith(indent) else line for line in code.splitlines()]
        out.append((info.strip(), "\n".join(lines) + "\n"))
    return out


def python_of(path):
    return [code for info, code in blocks(path) if info == "python"]


def run_in_empty_folder(code, tmp_path, timeout=600):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout
    )


def test_every_block_is_run_or_says_why_not():
    kinds = set()
    for path in FILES:
        for info, code in blocks(path):
            kinds.add(info)
            if info == "python no-run":
                assert code.lstrip().startswith("# (not run by the docs test:"), (path, code[:80])
    assert kinds <= {"python", "python no-run", "json", ""}, kinds


def test_readme_python_runs_as_printed_and_gets_the_answer(tmp_path):
    code = "".join(python_of("README.md"))
    assert "target.png" in code
    # After the README's own blocks: what a reader should see, as facts to check.
    check = (
        "\nimport json, numpy as np\n"
        "rel = np.abs(result.values - result.truth) / np.maximum(np.abs(result.truth), 1e-12)\n"
        "print('FACTS', json.dumps(dict(names=result.names, rel=rel.tolist(), values=result.values.tolist(), summary=result.summary(),"
        " verdict=result.goodness.verdict,"
        " success=result.success, warnings=result.warnings)))\n"
    )
    r = run_in_empty_folder(code + check, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    facts = json.loads(r.stdout.split("FACTS ", 1)[1])
    assert facts["success"] and facts["verdict"] == "consistent", facts
    for name, rel in zip(facts["names"], facts["rel"]):
        if name not in ("objects[1].cs", "objects[1].es"):  # cs true 0, es without a highlight
            assert rel < 2e-3, (name, rel)
    i = facts["names"].index("objects[1].cs")
    assert abs(facts["values"][i]) < 1e-6, facts["values"][i]  # true 0
    # cs ends within rounding of 0: just above it (es weakly determined) or on it (es
    # has no effect), as the rounding of the solve's sums goes; either is said.
    undetermined = ("objects[1].es is weakly determined", "objects[1].es is not identifiable")
    assert any(w.startswith(undetermined) for w in facts["warnings"]), facts["warnings"]
    # The summary's line against the truth: relative errors where the truth is not 0,
    # a difference where it is (a relative error of 3.6e-7 against 0 read as 3.6e5).
    (line,) = [x for x in facts["summary"].splitlines() if x.startswith("max relative error against the truth")]
    rel = float(line.split(": ")[1].split(";")[0])
    assert rel < 3e-3 and "where the truth is 0, the largest difference" in line and "(objects[1].cs)" in line, line
    assert any("rounding to its codes" in w for w in facts["warnings"]), facts["warnings"]
    assert sorted(os.listdir(tmp_path)) == ["result.json", "scene.json", "target.png"]


@pytest.mark.parametrize("path", [p for p in FILES if p != "README.md" and python_of(p)])
def test_docs_python_runs_as_printed(path, tmp_path):
    r = run_in_empty_folder("".join(python_of(path)), tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]


def test_json_blocks_are_valid_scenes():
    n = 0
    for path in FILES:
        for info, code in blocks(path):
            if info == "json":
                data = json.loads(code)
                if "format" in data:
                    dt.scene_from_dict(data)
                    n += 1
    assert n >= 1


def test_the_picture_under_the_title_is_what_its_caption_renders(tmp_path):
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    picture = re.search(r"!\[[^\]]*\]\((docs/[^)]+\.png)\)\n\n\*`(difftrace render [^`]+)`\*", text)
    assert picture, "no picture with its caption command under the title"
    image, command = picture.groups()
    args = command.split()[1:]
    out = str(tmp_path / "caption.png")
    args[args.index("-o") + 1] = out
    code = f"import sys; from difftrace._cli import main; sys.exit(main({args!r}))"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    want = iio.imread(os.path.join(ROOT, image)).astype(int)
    got = iio.imread(out).astype(int)
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= 1, np.abs(got - want).max()  # 8-bit codes; rounding may differ by one


def test_readme_is_short_and_has_no_development_history():
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    assert len(text.splitlines()) <= 180
    history = re.compile(
        r"this session|previous session|before/after|\bissue \d|prototype|the seed|no GPU was lent"
        r"|\b[0-9a-f]{7}\b \(|on a faster machine",
        re.I,
    )
    for path in FILES + ["fitting", "difftrace"]:
        full = os.path.join(ROOT, path)
        names = [full] if os.path.isfile(full) else [os.path.join(full, f) for f in os.listdir(full) if f.endswith(".py")]
        for name in names:
            for i, line in enumerate(open(name, encoding="utf-8"), 1):
                assert not history.search(line), f"{name}:{i}: {line.strip()}"


def test_the_scene_format_reference_is_installed_with_the_command(capsys):
    from difftrace._cli import main

    assert main(["format"]) == 0
    assert capsys.readouterr().out == open(os.path.join(ROOT, "docs", "scene_format.md"), encoding="utf-8").read()


def test_an_example_without_its_extra_names_it(tmp_path):
    script = os.path.join(ROOT, "examples", "fit_noisy_error_bars.py")
    code = f"import runpy, sys; sys.modules['matplotlib'] = None; sys.argv = ['x', 'out']; runpy.run_path({script!r})"
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "pip install 'difftrace-jax[plots]'" in r.stderr, r.stderr[-1000:]
    assert os.listdir(tmp_path) == []
