"""The ``fitting`` command: fit materials to a target image, or run the demo."""

import argparse
import sys
import warnings

DESCRIPTION = """\
Recover the material coefficients (ci, cs, es per object) of a scene from a target image
with optimistix. The geometry (camera, objects, lights) comes from the scene file; the
scene's materials are the start when --start scene is given.
"""


def _free(specs):
    """--free ci,cs,es (every object) or --free 1:ci,cs (one object), repeatable; the
    lighting kinds intensity (every light) and ambient combine with either."""
    if not specs:
        return ("ci", "cs", "es")
    per, every = {}, None
    for spec in specs:
        if ":" in spec:
            o, kinds = spec.split(":", 1)
            try:
                per[int(o)] = tuple(k.strip() for k in kinds.split(",") if k.strip())
            except ValueError:
                raise ValueError(f"--free {spec!r}: the object index must be an integer") from None
        else:
            every = (every or ()) + tuple(k.strip() for k in spec.split(",") if k.strip())
    if per and every is not None:
        lighting = ("intensity", "ambient")
        if any(k not in lighting for k in every):
            raise ValueError(
                "--free: give either material kinds for every object or per-object specs, not both "
                "(intensity and ambient combine with either)"
            )
        per.update({k: True for k in every})
    return per or every


def _parser():
    from ._fit import STARTS
    from ._solvers import SOLVERS

    p = argparse.ArgumentParser(
        prog="fitting", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser(
        "fit",
        help="fit materials to a target image",
        description="Fit the free material parameters of SCENE to TARGET and print a table "
        "(true value where --truth is given, start, fitted, standard error).",
    )
    f.add_argument(
        "scene", metavar="SCENE.json", help="scene file: geometry, lights, and the start materials"
    )
    f.add_argument(
        "target",
        metavar="TARGET",
        help="target image: .npy or .tif/.tiff (linear, exact), .png (sRGB; saturated channels "
        "are treated as censored)",
    )
    f.add_argument(
        "--free",
        action="append",
        metavar="SPEC",
        help="free parameters: 'ci,cs,es' for every object (default), or 'INDEX:KINDS' for one "
        "object (repeat for several), e.g. --free 0:ci --free 2:ci,cs,es; 'intensity' frees every "
        "light's RGB intensity and 'ambient' the ambient light (e.g. --free ci,cs,es,intensity); "
        "freeing both with every ci and cs leaves the brightness scale undetermined, which the "
        "result reports",
    )
    f.add_argument(
        "--solver",
        choices=SOLVERS,
        default="lm",
        help="lm (default), gn, dogleg: optimistix least squares on the structured Jacobian; "
        "bfgs, adam: minimisers of the sum of squares; varpro: exact (ci, cs) inside LM on log es",
    )
    f.add_argument(
        "--start",
        choices=STARTS,
        default="varpro",
        help="varpro (default): no guess needed, best exact (ci, cs) over a grid of es; "
        "project: the scene file's es, with ci and cs solved exactly for it; "
        "scene: start from the scene file's materials as they are",
    )
    f.add_argument(
        "--samples",
        type=int,
        default=1,
        metavar="N",
        help="model antialiasing, N x N box filter (match how the target was made; default 1)",
    )
    f.add_argument(
        "--noise",
        type=float,
        metavar="SIGMA",
        help="noise standard deviation of the target for the standard errors "
        "(default: estimated from the residual)",
    )
    f.add_argument("--truth", metavar="TRUE.json", help="a scene file with the true materials, to compare")
    f.add_argument("--max-steps", type=int, default=256, metavar="N", help="solver step limit (default 256)")
    f.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    f.add_argument("--out", metavar="RESULT.json", help="write the result as JSON (whole or not at all)")
    t = sub.add_parser(
        "texture",
        help="fit an object's texture texel by texel, and write it with its standard-error map",
        description="Fit every texel of one object's texture(s) (its coefficients given as a texture in "
        "SCENE, whose texels are the start) and its free scalar coefficients to "
        "TARGET, the rest of the scene held. Writes into --out-dir, per fitted texture K (ci, cs, es): "
        "K.npy (the fitted texels), K_stderr.npy (their standard errors, NaN where the target does not "
        "determine the texel), K.png and K_stderr.png (the same as images, the errors scaled to their "
        "largest), and residual.png (|model - target|, scaled to its largest).",
    )
    t.add_argument(
        "scene", metavar="SCENE.json", help="scene file: geometry, lights, the start (with textures)"
    )
    t.add_argument("target", metavar="TARGET", help="target image (as for fit)")
    t.add_argument(
        "--object",
        type=int,
        nargs="+",
        metavar="I",
        help="the objects whose textures are fitted, together (default: every textured one)",
    )
    t.add_argument(
        "--free", metavar="KINDS", help="its coefficients to fit, e.g. ci,cs,es (default: its textured ones)"
    )
    t.add_argument("--noise", type=float, metavar="SIGMA", help="noise standard deviation of the target")
    t.add_argument(
        "--smoothness",
        type=float,
        default=0.0,
        metavar="W",
        help="weight of a prior W * sum (t_a - t_b)^2 over neighbouring texels (default 0: texels the "
        "target does not determine keep their start)",
    )
    t.add_argument(
        "--samples", type=int, default=1, metavar="N", help="model antialiasing, N x N (default 1)"
    )
    t.add_argument(
        "--out-dir", default="texture_fit", metavar="DIR", help="output folder (default texture_fit)"
    )
    d = sub.add_parser(
        "demo",
        help="fit the embedded default scene and print recovered vs true values",
        description="Render the embedded three-spheres scene (three spheres on a plane, two "
        "coloured point lights, shadows) as the target, then recover all 20 material "
        "parameters with no starting guess and print recovered vs true.",
    )
    d.add_argument("--size", type=int, default=256, help="image width and height (default 256)")
    d.add_argument("--solver", choices=SOLVERS, default="lm", help="solver (default lm)")
    d.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="add Gaussian noise of this standard deviation to the target (default 0)",
    )
    t.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    for sp in (f, d):
        sp.add_argument("--quiet", action="store_true", help="no progress line on stderr")
        sp.add_argument(
            "--steps",
            action="store_true",
            help="show each solver step's loss (the solve is then not kept in the compilation cache)",
        )
    for sp in (f, d, t):
        sp.add_argument(
            "--no-cache",
            action="store_true",
            help="do not use the compilation cache (default: compiled programs are kept in "
            "$DIFFTRACE_CACHE_DIR or ~/.cache/difftrace/jax, so a later run of the same shapes "
            "compiles little; DIFFTRACE_NO_CACHE=1 also turns it off)",
        )
    return p


def _one_line(message, category, filename, lineno, file=None, line=None):
    """A Python warning (a target's transparent pixels left out, say) as one line."""
    print(f"fitting: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    import numpy as np

    import difftrace as dt

    from ._compile import quick_solves
    from ._fit import fit
    from ._target import TargetError

    dt.keep_freed_memory()
    if not args.no_cache:
        dt.use_compilation_cache()
    progress = False if getattr(args, "quiet", True) else ("steps" if args.steps else True)
    with quick_solves(), warnings.catch_warnings():  # one fit a process: compiling is most of its time
        warnings.showwarning = _one_line
        warnings.simplefilter("ignore", DeprecationWarning)  # a library's, not the user's
        try:
            if args.command == "demo":
                truth = dt.example_scene("three_spheres", size=args.size)
                target = np.asarray(dt.render(truth))
                if args.noise:
                    target = target + args.noise * np.random.default_rng(0).normal(size=target.shape)
                start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(truth.objects))
                print(
                    f"difftrace demo: three spheres on a plane, two lights, {args.size}x{args.size}, float64; "
                    "fitting ci, cs, es of all 4 objects (20 parameters) with no starting guess"
                )
                r = fit(start, target, solver=args.solver, truth=truth, progress=progress)
                print(r.summary())
                return 0
            if args.samples < 1:
                raise ValueError(f"--samples must be >= 1, got {args.samples}")
            if args.command == "texture":
                return _texture(args, dt, np)
            if args.out:
                dt.check_writable(args.out, "--out")
            scene = dt.load_scene(args.scene)
            truth = dt.load_scene(args.truth) if args.truth else None
            r = fit(
                scene,
                args.target,
                free=_free(args.free),
                solver=args.solver,
                start=args.start,
                samples=args.samples,
                noise=args.noise,
                truth=truth,
                max_steps=args.max_steps,
                progress=progress,
            )
            print(r.summary())
            if args.out:
                r.to_json(args.out)
                print(f"wrote {args.out}")
            return 0 if r.success else 1
        except (dt.SceneError, dt.ImageError, TargetError, ValueError) as err:
            print(f"fitting: error: {err}", file=sys.stderr)
            return 2


def _texture(args, dt, np) -> int:
    """`fitting texture`: the fit, then its files (every path tried first)."""
    import os

    from ._texture import fit_texture

    scene = dt.load_scene(args.scene)
    free = None if args.free is None else tuple(k.strip() for k in args.free.split(",") if k.strip())
    try:
        os.makedirs(args.out_dir, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out-dir {args.out_dir!r} could not be made: {e.strerror}") from None
    probe = os.path.join(args.out_dir, "residual.png")
    dt.check_writable(probe, "--out-dir")
    r = fit_texture(
        scene,
        args.target,
        object=None if args.object is None else (args.object[0] if len(args.object) == 1 else args.object),
        free=free,
        noise=args.noise,
        smoothness=args.smoothness,
        samples=args.samples,
    )
    print(r)
    written = r.save(args.out_dir)
    print(f"wrote {', '.join(written)} into {args.out_dir}")
    return 0 if r.converged else 1


if __name__ == "__main__":
    sys.exit(main())
