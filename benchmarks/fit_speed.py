"""Fit speed and accuracy (prints markdown tables).

    python benchmarks/fit_speed.py [--size 256] [--draws 400] [--noise-size 128] [--only speed|noise|blas]

1. Speed: three spheres on a plane, two lights, 20 free parameters, float64, from
   ci = 0.5, cs = 0.2, es = 10 as it is ("scene"), or with its ci, cs solved exactly
   for its es ("project"), or from the variable-projection start, which needs no
   guess ("varpro"), for each solver; first call (compile) apart from the steady state (median
   of repeated fits). "stock" rows are optimistix's own least-squares solvers, which
   materialise J through forward-mode products in every damped trial.
2. The cost of one step's pieces: residual, coloured J^T J, dense J.
3. Accuracy: noise-free max relative parameter error, float64 and float32.
4. Noise: over repeated draws (sigma = 0.01, 400 at 128x128 by default, fitted with
   `fitting.fit_batch`), the spread of each fitted parameter against the Cramer-Rao
   bound sqrt(diag(sigma^2 (J^T J)^-1)) at the truth, and the reported standard errors
   against the observed spread (medians over parameters, and the worst three); then
   the same with noise correlated between neighbours (a 3x3 box blur), against the
   report's estimate of how much too narrow its error bars are, and with noise that
   grows with the brightness (photon noise), against the robust standard errors.
"""

import argparse
import os
import platform
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _timing import ms, timeit  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402
from fitting import _jacobian, _residual  # noqa: E402


def poor(scene):
    return scene.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(scene.objects))


def speed(size, repeat):
    truth = dt.example_scene("three_spheres", size=size)
    target = dt.render(truth)
    print(f"## Fit speed: three_spheres {size}x{size}, 20 parameters, float64\n")
    print("| solver | start | steps | max rel. error | first call s | steady ms | ms/step |")
    print("|---|---|---:|---:|---:|---:|---:|")
    rows = [
        ("gn", "scene", True),
        ("lm", "scene", True),
        ("dogleg", "scene", True),
        ("gn", "project", True),
        ("lm", "project", True),
        ("dogleg", "project", True),
        ("gn", "varpro", True),
        ("lm", "varpro", True),
        ("varpro", "varpro", True),
        ("bfgs", "varpro", True),
        ("gn", "scene", False),
        ("lm", "scene", False),
        ("lm", "varpro", False),
    ]
    for solver, start, structured in rows:
        first = fitting.fit(
            poor(truth), target, solver=solver, start=start, truth=truth, structured=structured
        )
        runs = [
            fitting.fit(poor(truth), target, solver=solver, start=start, truth=truth, structured=structured)
            for _ in range(repeat)
        ]
        t = float(np.median([r.run_s for r in runs]))
        r = runs[0]
        name = solver + ("" if structured or solver not in ("lm", "gn", "dogleg") else " (stock)")
        print(
            f"| {name} | {start} | {r.steps} | {r.max_relative_error():.1e} | {first.compile_s + first.run_s:6.2f} "
            f"| {ms(t)} | {1e3 * t / max(r.steps, 1):6.2f} |"
        )
    pb = fitting.make_problem(poor(truth), target)
    th = pb.layout.from_physical(pb.layout.read(poor(truth)))
    t_r = timeit(jax.jit(_residual.residual), th, pb)[1]
    t_c = timeit(jax.jit(_jacobian.grad_and_matrix), th, pb)[1]
    t_d = timeit(jax.jit(jax.jacfwd(_residual.residual)), th, pb)[1]
    print("\n| piece (one evaluation) | ms | / residual |\n|---|---:|---:|")
    print(f"| residual | {ms(t_r)} | 1.00 |")
    print(f"| residual + J^T r + J^T J, coloured (one solver step's pass) | {ms(t_c)} | {t_c / t_r:.2f} |")
    print(f"| dense J (jacfwd, 20 columns) | {ms(t_d)} | {t_d / t_r:.2f} |")


def accuracy(size):
    print(f"\n## Noise-free accuracy: three_spheres {size}x{size}, lm from the variable-projection start\n")
    print("| dtype | max relative error | steps |\n|---|---:|---:|")
    for dtype in (jnp.float64, jnp.float32):
        truth = dt.example_scene("three_spheres", size=size, dtype=dtype)
        r = fitting.fit(poor(truth), dt.render(truth), truth=truth)
        print(f"| {jnp.dtype(dtype).name} | {r.max_relative_error():.2e} | {r.steps} |")


def noise(draws, size):
    sigma = 0.01
    print(
        f"\n## Noise: sigma = {sigma}, {draws} draws, {size}x{size} (fitting.fit_batch, start at the truth)\n"
    )
    print("| scene | median spread / CRB | min | max | median reported s.e. / spread | min | max |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    worst = []
    for name in ("one_sphere", "three_spheres"):
        truth = dt.example_scene(name, size=size)
        clean = np.asarray(dt.render(truth))
        pb = fitting.make_problem(truth, clean)
        p_true = pb.layout.read(truth)
        # Residuals are in units of the target's rms (pb.scale): back to image units.
        J = np.asarray(jax.jacfwd(_residual.residual_physical)(p_true, pb)) * float(pb.scale)
        crb = sigma * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
        noisy = np.stack([clean + sigma * rng.normal(size=clean.shape) for _ in range(draws)])
        batch = fitting.fit_batch(truth, noisy, start="scene")
        spread = np.std(batch.values, axis=0, ddof=1)
        a = spread / crb
        b = np.nanmedian(batch.stderr, axis=0) / spread  # NaN only in draws where a value sat on a bound
        print(
            f"| {name} | {np.median(a):.3f} | {a.min():.3f} | {a.max():.3f} | {np.nanmedian(b):.3f} "
            f"| {np.nanmin(b):.3f} | {np.nanmax(b):.3f} |"
        )
        names = pb.layout.names()
        v, t = batch.values, np.asarray(p_true)
        robust = 1.4826 * np.median(np.abs(v - np.median(v, axis=0)), axis=0) / crb  # MAD: tails apart
        tail = np.sum(np.abs(v - t) > 5 * crb, axis=0)
        for i in np.argsort(-np.abs(a - 1))[:3]:
            worst.append(
                f"| {name} | {names[i]} | {crb[i] / abs(t[i]):.1%} | {a[i]:.3f} | {robust[i]:.3f} | {tail[i]} "
                f"| {b[i]:.3f} |"
            )
    print("\nThe parameters farthest from the bound (CRB / |truth|: how weakly determined; robust")
    print("spread: 1.4826 x median absolute deviation; tail: draws farther than 5 CRB from the truth):\n")
    print(
        "| scene | parameter | CRB / truth | spread / CRB | robust spread / CRB | tail | reported s.e. / spread |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    print("\n".join(worst))
    correlated(draws, size, sigma)
    uneven(draws, size)


def box_blurred(rng, shape, k):
    """White noise averaged over k x k pixels (wrapping around), scaled back to unit
    standard deviation per pixel: noise correlated between neighbours, as in a
    resampled or demosaiced image."""
    n = rng.normal(size=shape)
    out = sum(np.roll(n, (i, j), axis=(0, 1)) for i in range(k) for j in range(k))
    return out / k


def _by_kind(draws, size, seed, noise_of, fit_kw, ratios, warning):
    """For each example scene: `draws` targets (the render plus ``noise_of(rng, clean)``)
    fitted with `fitting.fit_batch` from the truth, and a row per kind of parameter
    (ci, cs, es): the median, min and max over that kind of each per-parameter array of
    ``ratios(batch)`` (a number there is printed as it is), and how many draws warned
    with `warning`."""
    rng = np.random.default_rng(seed)
    for name in ("one_sphere", "three_spheres"):
        truth = dt.example_scene(name, size=size)
        clean = np.asarray(dt.render(truth))
        noisy = np.stack([clean + noise_of(rng, clean) for _ in range(draws)])
        batch = fitting.fit_batch(truth, noisy, start="scene", **fit_kw)
        kinds = np.array(fitting.make_layout(truth, ("ci", "cs", "es")).kinds())
        warned = sum(any(warning in w for w in r.warnings) for r in batch)
        columns = ratios(batch)
        for kind in ("ci", "cs", "es"):
            cells = []
            for x in columns:  # an array per parameter (median, min, max over the kind), or one number
                if np.ndim(x):
                    x = x[kinds == kind]
                    cells += [f"{np.median(x):.2f}", f"{x.min():.2f}", f"{x.max():.2f}"]
                else:
                    cells.append(f"{x:.2f}")
            print(f"| {name} | {kind} | " + " | ".join(cells) + f" | {warned}/{draws} |")


def correlated(draws, size, sigma):
    """The same fits where the noise is a 3 x 3 box blur of white noise (sd `sigma` a
    pixel, given as `noise`): how far independent-pixel error bars are off, by kind of
    parameter, against the report's own estimate (`Goodness.narrower`)."""
    print(
        f"\n## Noise correlated between neighbours: a 3x3 box blur of white noise, sd {sigma} a pixel "
        f"(given), {draws} draws, {size}x{size}\n"
    )
    print("| scene | kind | spread / reported s.e.: median | min | max | report's `narrower`: median | draws warned |")
    print("|---|---|---:|---:|---:|---:|---:|")

    def ratios(batch):
        off = np.std(batch.values, axis=0, ddof=1) / np.nanmedian(batch.stderr, axis=0)
        return [off, float(np.median([r.goodness.narrower for r in batch]))]

    noise_of = lambda rng, clean: sigma * box_blurred(rng, clean.shape, 3)  # noqa: E731
    _by_kind(draws, size, 1, noise_of, dict(noise=sigma), ratios, "correlated between neighbouring pixels")


def uneven(draws, size, gain=0.02):
    """The same fits where the noise grows with the brightness B (sd ``gain *
    sqrt(B)``, photon noise; no `noise` given): the spread over the reported standard
    errors, and over the robust ones (`FitResult.robust_stderr`), by kind."""
    print(
        f"\n## Noise that grows with the brightness: sd {gain} sqrt(B), {draws} draws, {size}x{size} "
        "(no noise given)\n"
    )
    print("| scene | kind | spread / s.e.: median | min | max | spread / robust s.e.: median | min | max | draws warned |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")

    def ratios(batch):
        spread = np.std(batch.values, axis=0, ddof=1)
        robust = np.stack([r.robust_stderr for r in batch])
        return [spread / np.nanmedian(batch.stderr, axis=0), spread / np.nanmedian(robust, axis=0)]

    noise_of = lambda rng, clean: gain * np.sqrt(np.maximum(clean, 0)) * rng.normal(size=clean.shape)  # noqa: E731
    _by_kind(draws, size, 2, noise_of, {}, ratios, "grows with the image's brightness")


def blas(size, repeat=7):
    """A fit's solve time (`FitResult.run_s`) alone, and after a numpy dot product of
    200,000 values before each fit (OpenBLAS's threads keep spinning after it; run
    under OPENBLAS_NUM_THREADS=1 to compare)."""
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    print(f"\n## numpy's BLAS between fits: three_spheres {size}x{size}, OPENBLAS_NUM_THREADS={threads}\n")
    print("| before each fit | solve ms (median) |")
    print("|---|---:|")
    truth = dt.example_scene("three_spheres", size=size, dtype=jnp.float64)
    target, guess = dt.render(truth), poor(truth)
    x = np.random.default_rng(0).normal(size=200_000)
    fitting.fit(guess, target, start="project")
    for what, before in (("nothing", lambda: None), ("np.dot of 200,000 values", lambda: np.dot(x, x))):
        runs = []
        for _ in range(repeat):
            before()
            runs.append(fitting.fit(guess, target, start="project").run_s)
        print(f"| {what} | {1e3 * np.median(runs):.1f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--draws", type=int, default=400)
    ap.add_argument("--noise-size", type=int, default=128)
    ap.add_argument(
        "--only", choices=("speed", "noise", "blas"),
        help="run only the speed and accuracy parts, the noise study, or numpy's BLAS between fits",
    )
    args = ap.parse_args()
    kept = dt.keep_freed_memory()
    print(
        f"# fit_speed: jax {jax.__version__}, {jax.devices()[0].device_kind}, {os.cpu_count()} cores, "
        f"{platform.machine()}, keep_freed_memory={kept}\n"
    )
    if args.only == "blas":
        blas(args.size)
        return
    if args.only != "noise":
        speed(args.size, args.repeat)
        accuracy(args.size)
    if args.only != "speed":
        noise(args.draws, args.noise_size)


if __name__ == "__main__":
    main()
