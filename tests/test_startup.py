"""The command lines' start: the compilation cache (on by default, off on request) and
the progress line (phases; steps on request; nothing with --quiet)."""

import io
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from fitting import _progress
from helpers import sphere_on_plane


def _render_cli(tmp_path, *extra, env=None):
    path = tmp_path / "scene.json"
    dt.save_scene(sphere_on_plane(16), str(path))
    code = "import sys; from difftrace._cli import main; sys.exit(main(sys.argv[1:]))"
    full_env = {k: v for k, v in os.environ.items() if not k.startswith(("DIFFTRACE_", "JAX_"))}
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-c", code, "render", str(path), "-o", str(tmp_path / "x.png"), *extra],
        env=full_env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_command_lines_keep_compiled_programs_unless_told_not_to(tmp_path):
    cache = tmp_path / "cache"
    r = _render_cli(tmp_path, env={"DIFFTRACE_CACHE_DIR": str(cache)})
    assert r.returncode == 0, r.stderr
    assert cache.is_dir() and len(os.listdir(cache)) > 0
    off = tmp_path / "off"
    for extra, env in (((), {"DIFFTRACE_NO_CACHE": "1"}), (("--no-cache",), {})):
        r = _render_cli(tmp_path, *extra, env={"DIFFTRACE_CACHE_DIR": str(off), **env})
        assert r.returncode == 0, r.stderr
        assert not off.exists() or not os.listdir(off)


def test_an_unwritable_cache_folder_changes_nothing(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("DIFFTRACE_CACHE_DIR", str(blocker / "cache"))
    monkeypatch.delenv("DIFFTRACE_NO_CACHE", raising=False)
    assert dt.use_compilation_cache() is None
    monkeypatch.setenv("DIFFTRACE_NO_CACHE", "1")
    assert dt.use_compilation_cache(str(tmp_path / "c")) is None and not (tmp_path / "c").exists()


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_the_progress_line_rewrites_itself_on_a_terminal_and_prints_lines_elsewhere():
    term = _Terminal()
    with _progress.showing(_progress.Display(term)):
        _progress.phase("tracing the scene")
        _progress.phase("compiling (lm)")
    text = term.getvalue()
    assert text.count("\r\033[K") == 3 and "compiling (lm)" in text and text.endswith("\r\033[K")
    log = io.StringIO()
    with _progress.showing(_progress.Display(log, after=0)):
        _progress.phase("solving (lm)")
    assert log.getvalue().startswith("solving (lm) (") and log.getvalue().endswith("s)\n")
    quiet = io.StringIO()
    with _progress.showing(_progress.Display(quiet, after=60)):
        _progress.phase("solving (lm)")  # a log line only once a fit has run a second
    assert quiet.getvalue() == ""


def test_fit_shows_its_phases_and_on_request_its_steps(monkeypatch):
    s = sphere_on_plane(24).astype(jnp.float64)
    target = np.asarray(dt.render(s))
    shown = []
    real = _progress.Display

    def display():
        d = real(io.StringIO(), after=0)
        shown.append(d)
        return d

    monkeypatch.setattr(_progress, "Display", display)
    fitting.fit(s, target, progress=True)
    phases = shown[-1].stream.getvalue()
    assert "tracing the scene" in phases and "solving (lm)" in phases and "reporting" in phases
    assert "step" not in phases
    r = fitting.fit(s, target, progress="steps")
    steps = shown[-1].stream.getvalue()
    assert "solving: step 1, 0.5*|r|^2 = " in steps and r.success
    fitting.fit(s, target)
    assert len(shown) == 2  # progress=False shows nothing


def test_quiet_means_nothing_on_stderr(tmp_path, capsys):
    from fitting._cli import main

    s = sphere_on_plane(16)
    dt.save_scene(s, str(tmp_path / "s.json"))
    np.save(tmp_path / "t.npy", np.asarray(dt.render(s.astype(jnp.float64))))
    assert main(["fit", str(tmp_path / "s.json"), str(tmp_path / "t.npy"), "--quiet", "--no-cache"]) == 0
    assert capsys.readouterr().err == ""


def test_a_first_fit_compiles_few_programs_and_none_twice(tmp_path):
    # Each device operation run eagerly on a fit's host side compiles a program of its
    # own (tens of ms each on 2 cores). A fit compiles its work as a few programs (the
    # geometry pass, the start, the solve), each once; the report's arrays come from the
    # solve's last step (no program of their own where the solve converged).
    s = sphere_on_plane(16)
    dt.save_scene(s, str(tmp_path / "s.json"))
    np.save(tmp_path / "t.npy", np.asarray(dt.render(s.astype(jnp.float64))))
    # benchmarks/startup.py's counting mode: a fresh process, cache off, JAX's events.
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "startup.py")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DIFFTRACE_", "JAX_"))}
    r = subprocess.run(
        [sys.executable, script, "--count-child", str(tmp_path / "s.json"), str(tmp_path / "t.npy")],
        env=env, capture_output=True, text=True, timeout=300,
    )
    line = [x for x in r.stdout.splitlines() if x.startswith("COUNT ")]
    assert r.returncode == 0 and line, r.stderr[-2000:]
    got = json.loads(line[0][len("COUNT "):])
    names = [name for name, _ in got["named"]]
    assert got["code"] == 0 and got["programs"] <= 18, got  # this fit compiles 16
    big = [x for x in names if x in ("jit(_run)", "jit(_start)", "jit(_nearest)", "jit(_shade_program)")]
    assert sorted(big) == sorted(set(big)) and len(big) == 4 and "jit(stats)" not in names, names


def test_quick_programs_fall_back_where_xla_lacks_the_option_and_nest_under_jit(monkeypatch):
    # `quick_options` asks XLA once whether it knows the options; a release that has
    # dropped them gets XLA's defaults, not a failed compile. Inside another program a
    # quick program is inlined (JAX refuses options on a nested jit).
    import jax

    from difftrace import _xla

    monkeypatch.setattr(_xla, "_QUICK", {"xla_cpu_no_such_option_in_any_release": False})
    _xla.quick_options.cache_clear()
    try:
        assert _xla.quick_options() == {}
        double = _xla.quick_jit(lambda x: 2 * x)
        assert float(double(jnp.asarray(1.5))) == 3.0
    finally:
        monkeypatch.undo()
        _xla.quick_options.cache_clear()
    assert _xla.quick_options() == _xla._QUICK
    add = _xla.quick_jit(lambda x, y: x + y)
    assert float(add(1.0, 2.0)) == 3.0
    assert float(jax.jit(lambda x: add(x, 1.0) * 2)(1.0)) == 4.0
    assert float(jax.grad(lambda x: add(x, x) ** 2)(1.0)) == 8.0
    assert np.allclose(jax.vmap(lambda x: add(x, 1.0))(jnp.arange(3.0)), [1.0, 2.0, 3.0])

    def held(x):  # concrete work inside a transformation is compiled on its own, quickly
        with jax.ensure_compile_time_eval():
            assert _xla._compiled_alone((jnp.asarray(1.0),))
            y = add(jnp.asarray(1.0), jnp.asarray(2.0))
        assert not _xla._compiled_alone((x,))
        return x * y

    assert float(jax.grad(held)(1.0)) == 3.0 and float(jax.jit(held)(1.0)) == 3.0
    assert np.allclose(jax.vmap(held)(jnp.ones(2)), 3.0)


def test_shading_options_depend_on_the_cpu_and_change_no_image_beyond_rounding(monkeypatch):
    # 512-bit vectors are asked for only where the CPU has AVX-512, and an option this
    # XLA does not know is left out (not a failed compile). The options change speed,
    # not values: the shading program's images equal those of the same program
    # compiled with XLA's defaults, bit for bit at one sample a pixel, to rounding where
    # the box filter sums samples in another order.
    import jax

    from difftrace import _xla
    from difftrace._program import flatten
    from difftrace._render import _shade_program

    no_library = _xla._NO_LIBRARY_FUSIONS
    for flags, wide in (({"sse2", "avx2", "fma"}, False), ({"avx2", "avx512f", "avx512bw"}, True)):
        monkeypatch.setattr(_xla, "_cpu_flags", lambda flags=flags: flags)
        _xla.shading_options.cache_clear()
        assert _xla.shading_options() == ({**no_library, **_xla._WIDE} if wide else no_library)
    monkeypatch.setattr(_xla, "_NO_LIBRARY_FUSIONS", {"xla_cpu_no_such_option_in_any_release": ""})
    _xla.shading_options.cache_clear()
    assert _xla.shading_options() == (_xla._WIDE if "avx512f" in _xla._cpu_flags() else {})
    monkeypatch.undo()
    _xla.shading_options.cache_clear()
    wide = _xla._WIDE if "avx512f" in _xla._cpu_flags() else {}
    asked = {**no_library, **wide}
    assert _xla.shading_options() == {k: v for k, v in asked.items() if _xla._known({k: v})}
    plain = jax.jit(_shade_program.__wrapped__)
    for name, samples, adaptive in (("three_spheres", 1, False), ("one_sphere", 3, False), ("three_spheres", 3, True)):
        for dtype in (jnp.float32, jnp.float64):
            scene = dt.example_scene(name, size=24, dtype=dtype)
            gb = dt.trace(scene, samples=samples, adaptive=adaptive)
            ours = np.asarray(_shade_program(flatten(scene), gb))
            theirs = np.asarray(plain(scene, gb))
            if samples == 1:
                assert np.array_equal(ours, theirs), (name, dtype)
            else:
                np.testing.assert_allclose(ours, theirs, rtol=4 * np.finfo(dtype).eps, atol=0)
            assert np.array_equal(ours, np.asarray(dt.render(scene, samples=samples, adaptive=adaptive)))


@pytest.mark.library_options
def test_the_command_lines_compile_solves_quickly_and_leave_the_library_as_it_was(tmp_path):
    # A command runs one fit a process: its start and solve are compiled quickly. A
    # library user's solves keep XLA's defaults (their steps run faster), also after a
    # command line was run in the same process.
    from difftrace._xla import quick_options
    from fitting import _compile
    from fitting._cli import main

    assert _compile.solve_options() is None
    with _compile.quick_solves():
        assert _compile.solve_options() == quick_options()
    assert _compile.solve_options() is None
    assert main(["fit", str(tmp_path / "missing.json"), str(tmp_path / "t.npy"), "--quiet", "--no-cache"]) == 2
    assert _compile.solve_options() is None
    seen = []

    def fit(*args, **kwargs):
        seen.append(_compile.solve_options())
        raise ValueError("stopped here")

    import fitting._fit

    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(fitting._fit, "fit", fit)
    try:
        assert main(["demo", "--size", "16", "--quiet", "--no-cache"]) == 2
    finally:
        monkeypatch.undo()
    assert seen == [quick_options()] and _compile.solve_options() is None


@pytest.mark.library_options
def test_solve_jit_compiles_with_the_options_of_the_call_and_inlines_under_a_trace():
    # fit_texture's programs: compiled with XLA's defaults in a library fit, with the
    # command lines' options inside `quick_solves`, each once; inside another program's
    # trace inlined (JAX refuses options on a nested jit).
    import jax.monitoring

    from fitting import _compile

    lowered = []

    def listen(event, duration, **kw):
        lowered.append(event.endswith("jaxpr_to_mlir_module_duration"))

    program = _compile.solve_jit(lambda x, n: jnp.sin(x) * n)
    x = jnp.linspace(0.0, 1.0, 7)
    _compile.quick_options()  # asked of XLA once a process, by compiling a probe
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        plain = program(x, 2)
        with _compile.quick_solves():
            quick = program(x, 2)
            once = sum(lowered)
            again = program(x, 2)
            inlined = jax.jit(lambda x: program(x, 2))(x)
        twice = sum(lowered)
        program(x, 2)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert (once, twice, sum(lowered)) == (2, 3, 3)  # one program each, and the outer jit's
    for y in (quick, again, inlined):
        np.testing.assert_allclose(y, plain, rtol=1e-15)


def test_the_suite_compiles_the_drivers_programs_quickly_and_renders_as_the_library_does():
    # tests/conftest.py: every test not marked `library_options`.
    from conftest import _UNOPTIMISED

    from difftrace import _xla
    from fitting import _compile

    assert _compile.solve_options() == {**_xla.quick_options(), **_UNOPTIMISED}
    assert _xla.quick_options() == _xla._QUICK  # the geometry pass's, untouched
