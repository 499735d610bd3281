"""Texture fits: time, accuracy and memory against texture and image size, Adam on the
same problem, and the standard errors against the spread over noisy draws.

    python benchmarks/texture_fit.py [--quick] [--only fits,route,solve,adam,spread]

The problem: a wall (a plane) seen face on, lit by a point light and an ambient light,
its ci a texture of random texels in [0.1, 0.9]; the target is rendered by the same
code (noise-free), the fit starts from a texture of 0.5 everywhere, float64. "first s"
is the first call of `fitting.fit_texture` with `errors=False` (tracing, compiling,
solving), "solve s" the steady solve (the minimum over the linear values, then
Levenberg-Marquardt); "CG / step" the conjugate-gradient iterations of the normal
equations at the start (solved apart, to tolerance 1e-6); "errors s" the standard-error map by probing (spacing 8: 64 solves),
"CG / probe" the most iterations one took, "probing" the estimate of its relative error
the fit reports. "RSS MB" is the process's peak resident memory after the row. "route":
the standard-error map's time with its conjugate-gradient solves on J^T J's own
products (a linearised shading pass and its transpose), 4 probes side by side
(vmapped) or 1 at a time, and on J^T J assembled as a stencil (`fitting._stencil`), as
the fit solves them; interleaved, noise given; the speed-up is over the first.
"solve": a noisy target (noise 0.01) fitted for ci, cs and es from cs 0.5 and es 10, by
Levenberg-Marquardt alone from there and as the fit solves it (the minimum over ci and
cs for the best es, then Levenberg-Marquardt); interleaved, steady.

Adam (optax) minimises the same sum of squares over the texels (clipped to [0, 1]
after each step), from the same start, at the learning rates listed; "to 1e-3" is the
time until the largest texel error is below 1e-3 (the first-order route other
renderers take), and until below 1e-6, against the second-order fit's time to its
error (its trace and solve).
"""

import argparse
import os
import platform
import resource
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from fitting import _texture  # noqa: E402


def wall(size, texels, seed=0):
    true = np.random.default_rng(seed).uniform(0.1, 0.9, (texels, texels, 3))
    plane = dt.Plane(
        (-1.0, 1.0, 0.0),
        (0, 0, -1),
        dt.Material(dt.Texture(true), 0.3, 20.0),
        u_axis=(0.5, 0, 0),
        v_axis=(0, -0.5, 0),
    )
    cam = dt.Camera(eye=(0.0, 0.0, -1.75), look_at=(0, 0, 0), fov=60.0, width=size, height=size)
    scene = dt.Scene(cam, [plane], [dt.PointLight((0.5, 0.6, -1.5), 1.0)], ambient=0.15)
    start = eqx.tree_at(lambda s: s.objects[0].material.ci, scene, dt.Texture(np.full(true.shape, 0.5)))
    return scene, start, true


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def first_step_cg(start, target) -> int:
    """CG iterations of the normal equations at the start (the first solve of the fit's
    linear part; Levenberg-Marquardt's first step's, to its tolerance 1e-6)."""
    captured = {}
    original = _texture._projected_start

    def spy(problem, y0):
        captured["problem"], captured["y0"] = problem, y0
        return original(problem, y0)

    _texture._projected_start = spy
    try:
        fitting.fit_texture(start, target, errors=False, max_steps=1)
    finally:
        _texture._projected_start = original
    problem, y0 = captured["problem"], captured["y0"]

    @jax.jit
    def solve(y0):
        r, lin = jax.linearize(problem.residual, y0)
        op = lx.FunctionLinearOperator(lin, jax.eval_shape(lambda: y0))
        sol = lx.linear_solve(
            op, -r, lx.Normal(lx.CG(rtol=1e-6, atol=_texture._tiny(y0), max_steps=1000)), throw=False
        )
        return sol.stats["num_steps"]

    return int(solve(y0))


def row(size, texels, errors=True):
    scene, start, true = wall(size, texels)
    target = dt.render(scene)
    t = time.perf_counter()
    r = fitting.fit_texture(start, target, errors=False)
    first = time.perf_counter() - t
    r = fitting.fit_texture(start, target, errors=errors)
    det = r.determined["ci"]
    err = float(np.max(np.abs(r.textures["ci"] - true)[det]))
    cg = first_step_cg(start, target)
    e = f"{r.timings['errors']:.2f} | {r.cg_steps} | {100 * r.probing_error:.1f}%" if errors else "| |"
    print(
        f"| {size}x{size} | {texels}x{texels} | {int(det.sum())} | {first:.2f} | {r.timings['solve']:.2f} | {r.steps} | "
        f"{cg} | {err:.1e} | {e} | {rss_mb():.0f} |",
        flush=True,
    )
    return r


ROUTES = (
    ("J^T J's products, 4 side by side", (), 4),
    ("J^T J's products, 1 at a time", (), 1),
    ("J^T J's stencil, 1 at a time (the fit's)", _texture._STENCIL_REACHES, 1),
)


def routes_header():
    print("\n| image | texture | route | errors s | speed-up | largest change of a standard error |")
    print("|---|---|---|---:|---:|---:|")


def routes(size, texels, rounds=2):
    """The standard-error map's time by each of `ROUTES`, in interleaved rounds (the
    median a route; the speed-up over the first); noise given."""
    scene, start, _ = wall(size, texels)
    target = dt.render(scene)
    times, maps = {n: [] for n, _, _ in ROUTES}, {}
    before = _texture._STENCIL_REACHES, _texture._PROBES_AT_ONCE
    try:
        for _ in range(rounds + 1):  # the first round compiles
            for name, reaches, at_once in ROUTES:
                _texture._STENCIL_REACHES, _texture._PROBES_AT_ONCE = reaches, at_once
                r = fitting.fit_texture(start, target, noise=0.01)
                times[name].append(r.timings["errors"])
                maps[name] = r.standard_errors["ci"]
    finally:
        _texture._STENCIL_REACHES, _texture._PROBES_AT_ONCE = before
    first = ROUTES[0][0]
    base = float(np.median(times[first][1:]))
    for name, _, _ in ROUTES:
        t = float(np.median(times[name][1:]))
        diff = float(np.nanmax(np.abs(maps[name] / maps[first] - 1)))
        print(f"| {size}x{size} | {texels}x{texels} | {name} | {t:.2f} | {base / t:.1f} | {diff:.1e} |", flush=True)


def starts_header():
    print("\n| image | texture | solve | solve s | LM steps | converged | es | cs |")
    print("|---|---|---|---:|---:|---|---:|---:|")


def starts(size, texels, rounds=2):
    """A noisy target (noise 0.01) fitted for ci, cs and es from cs 0.5, es 10: by
    Levenberg-Marquardt alone from that start (at most 64 steps, the default), and as the
    fit solves it (`_texture._projected_start`, then Levenberg-Marquardt); the steady
    solve's median over interleaved rounds."""
    scene, start, _ = wall(size, texels)
    start = eqx.tree_at(
        lambda s: (s.objects[0].material.cs, s.objects[0].material.es), start, (jnp.asarray(0.5), jnp.asarray(10.0))
    )
    clean = np.asarray(dt.render(scene))
    target = clean + 0.01 * np.random.default_rng(0).normal(size=clean.shape)
    projected = _texture._projected_start
    ways = (("Levenberg-Marquardt alone", lambda problem, y0: (y0, ())), ("projected start, then LM (the fit's)", projected))
    times, last = {n: [] for n, _ in ways}, {}
    try:
        for _ in range(rounds + 1):  # the first round compiles
            for name, way in ways:
                _texture._projected_start = way
                r = fitting.fit_texture(start, target, free=("ci", "cs", "es"), noise=0.01, errors=False)
                times[name].append(r.timings["solve"])
                last[name] = r
    finally:
        _texture._projected_start = projected
    for name, _ in ways:
        r = last[name]
        print(
            f"| {size}x{size} | {texels}x{texels} | {name} | {float(np.median(times[name][1:])):.2f} | {r.steps} | "
            f"{'yes' if r.converged else 'no'} | {r.values['es']:.6f} | {r.values['cs']:.6f} |",
            flush=True,
        )


def adam(size, texels, rates, budget_s):
    import optax

    scene, start, true = wall(size, texels)
    target = dt.render(scene)
    t = time.perf_counter()
    fitting.fit_texture(start, target, errors=False)
    r = fitting.fit_texture(start, target, errors=False)
    ours = r.timings["solve"] + r.timings["trace"]
    ours_err = float(np.max(np.abs(r.textures["ci"] - true)[r.determined["ci"]]))
    det = r.determined["ci"]
    gb = dt.trace(scene, effects=dt.effects(scene, specular=True, ambient=True, channels=3))
    image = jnp.asarray(target)
    del t

    def loss(values):
        s = eqx.tree_at(lambda s: s.objects[0].material.ci, scene, dt.Texture(values))
        return jnp.sum((dt.shade(gb, s) - image) ** 2)

    print(f"| second-order (fit_texture) | {ours:.2f} s | {ours:.2f} s | {ours_err:.1e} | {r.steps} steps |")
    for lr in rates:
        opt = optax.adam(lr)
        values = jnp.full(true.shape, 0.5)
        state = opt.init(values)

        @jax.jit
        def step(values, state):
            g = jax.grad(loss)(values)
            upd, state = opt.update(g, state)
            return jnp.clip(optax.apply_updates(values, upd), 0, 1), state

        values, state = step(values, state)  # compile
        values, state = jnp.full(true.shape, 0.5), opt.init(values)
        t0, n, reached = time.perf_counter(), 0, {}
        while time.perf_counter() - t0 < budget_s:
            for _ in range(20):
                values, state = step(values, state)
            n += 20
            err = float(np.max(np.abs(np.asarray(values) - true)[det]))
            for goal in (1e-3, 1e-6):
                if goal not in reached and err < goal:
                    reached[goal] = (time.perf_counter() - t0, n)
            if 1e-6 in reached:
                break
        err = float(np.max(np.abs(np.asarray(values) - true)[det]))
        when = [
            f"{reached[g][0]:.2f} s ({reached[g][1]} steps)" if g in reached else f"not in {budget_s:.0f} s"
            for g in (1e-3, 1e-6)
        ]
        print(f"| Adam, lr {lr:g} | {when[0]} | {when[1]} | {err:.1e} | {n} steps |")


def spread(size, texels, draws, noise):
    scene, start, true = wall(size, texels)
    clean = np.asarray(dt.render(scene))
    first = fitting.fit_texture(
        start, clean + noise * np.random.default_rng(0).normal(size=clean.shape), noise=noise
    )
    det = first.determined["ci"]
    fits = []
    for seed in range(1, draws + 1):
        target = clean + noise * np.random.default_rng(seed).normal(size=clean.shape)
        fits.append(fitting.fit_texture(start, target, noise=noise, errors=False).textures["ci"][det])
    ratio = np.std(np.asarray(fits), axis=0, ddof=1) / first.standard_errors["ci"][det]
    print(
        f"| {size}x{size} | {texels}x{texels} | {draws} | {noise:g} | {np.median(ratio):.3f} | "
        f"{np.quantile(ratio, 0.1):.3f} .. {np.quantile(ratio, 0.9):.3f} | {np.sqrt(1 / (2 * (draws - 1))):.3f} |"
    )


TABLES = ("fits", "route", "solve", "adam", "spread")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--only", default=",".join(TABLES), help=f"the tables to print, of {','.join(TABLES)}")
    args = ap.parse_args()
    only = [t.strip() for t in args.only.split(",") if t.strip()]
    if unknown := [t for t in only if t not in TABLES]:
        ap.error(f"--only {unknown[0]!r}: not a table (the tables: {', '.join(TABLES)})")
    print(
        f"# texture_fit: jax {jax.__version__}, {jax.devices()[0].device_kind}, {os.cpu_count()} cores, "
        f"{platform.processor() or platform.machine()}, float64\n"
    )
    if "fits" in only:
        print(
            "| image | texture | values fitted | first s | solve s | LM steps | CG / step | max error | errors s | CG / probe | probing | RSS MB |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        if args.quick:
            row(64, 16)
        else:
            for texels in (32, 64, 128):
                row(256, texels)
            row(512, 256)
            for size in (128, 512):
                row(size, 64)
    if "route" in only:
        routes_header()
        for size, texels in ((64, 16),) if args.quick else ((64, 16), (128, 32), (256, 64), (512, 256)):
            routes(size, texels, rounds=1 if args.quick or size > 256 else 2)
    if "solve" in only:
        starts_header()
        for size, texels in ((64, 16),) if args.quick else ((64, 16), (128, 32), (256, 64)):
            starts(size, texels, rounds=1 if args.quick else 2)
    if "adam" in only and not args.quick:
        print(
            "\n| route (256x256, 64x64 texture) | time to max error 1e-3 | to 1e-6 | max error at the end | steps |"
        )
        print("|---|---:|---:|---:|---:|")
        adam(256, 64, (0.01, 0.03, 0.1), budget_s=30)
    if "spread" in only and not args.quick:
        print(
            "\n| image | texture | draws | noise | spread / standard error (median) | 10%..90% of texels | sampling spread of the ratio |"
        )
        print("|---|---|---:|---:|---:|---:|---:|")
        spread(128, 32, 30, 0.02)


if __name__ == "__main__":
    main()
