"""The ``difftrace`` command: render a scene file to an image, or explain its effects."""

import argparse
import sys

from ._allocator import keep_freed_memory
from ._cache import use_compilation_cache
from ._effects import effects
from ._image import ImageError, _kind, check_writable, write_image
from ._render import render
from ._scene_file import load_scene
from ._validate import SceneError

DESCRIPTION = """\
Render scenes of the 1987 brightness equation
  B = A*Ci + sum_k [ I_k*Ci*max(0,N.L_k) + I_k*Cs*max(0,R_k.E)**Es ]
with a differentiable JAX ray tracer. Scene files are JSON: `difftrace format` prints
their description.
"""


def format_text() -> str:
    """The scene-file description (docs/scene_format.md): shipped inside the package by
    the wheel, read from the source tree in a checkout."""
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    for path in (os.path.join(here, "scene_format.md"), os.path.join(here, "..", "docs", "scene_format.md")):
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                return f.read()
    return "The scene-file description is not installed; see docs/scene_format.md in the source.\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="difftrace", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser(
        "render",
        help="render a scene file to an image",
        description="Render SCENE to IMAGE. The extension picks the format: .png (sRGB, 8- or "
        "16-bit, clipped to [0, 1]), .tif/.tiff (float32 linear, exact) or .npy (linear, exact). "
        "The output appears whole or not at all.",
    )
    r.add_argument("scene", metavar="SCENE.json", help="the scene file")
    r.add_argument(
        "-o", "--output", required=True, metavar="IMAGE", help="output image (.png, .tif, .tiff, .npy)"
    )
    r.add_argument(
        "--samples",
        type=int,
        default=1,
        metavar="N",
        help="antialias with an N x N box filter per pixel (default 1: no antialiasing)",
    )
    r.add_argument(
        "--adaptive",
        action="store_true",
        help="spend the N x N samples only on pixels where the object or shadow changes",
    )
    r.add_argument("--bits", type=int, choices=(8, 16), default=8, help="PNG bit depth (default 8)")
    r.add_argument("--float64", action="store_true", help="render in float64 (default float32)")
    r.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the compilation cache (default: compiled programs are kept in "
        "$DIFFTRACE_CACHE_DIR or ~/.cache/difftrace/jax for later runs; DIFFTRACE_NO_CACHE=1 "
        "also turns it off)",
    )
    e = sub.add_parser(
        "effects",
        help="print which effects the scene calls for, and why",
        description="Print which effects (shadows per light, specular, ambient, "
        "colour channels) the compiled program for SCENE contains, and why.",
    )
    e.add_argument("scene", metavar="SCENE.json", help="the scene file")
    sub.add_parser("format", help="print the description of the scene-file format")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "format":
        sys.stdout.write(format_text())
        return 0
    keep_freed_memory()
    if not getattr(args, "no_cache", False):
        use_compilation_cache()
    try:
        if getattr(args, "float64", False):
            import jax

            jax.config.update("jax_enable_x64", True)
        scene = load_scene(args.scene)
        if args.command == "effects":
            print(effects(scene))
            return 0
        if args.samples < 1:
            raise SceneError(f"--samples must be >= 1, got {args.samples}")
        if args.adaptive and args.samples < 2:
            raise SceneError(f"--adaptive needs --samples >= 2, got {args.samples}")
        check_writable(args.output, "output image", error=ImageError)
        _kind(args.output)  # a known extension, before the work
        image = render(scene, samples=args.samples, adaptive=args.adaptive)
        write_image(args.output, image, bits=args.bits)
    except (SceneError, ImageError) as err:
        print(f"difftrace: error: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.output} ({scene.camera.width}x{scene.camera.height}, samples {args.samples}"
        f"{', adaptive' if args.adaptive else ''})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
