"""Regenerate the synthetic targets from the committed scene files (deterministic).

    python data_synthetic/make.py [--out FOLDER]

Every ``*.json`` here is a scene whose materials are the truth (``meshes.json`` reads
``torus.obj``, which `torus_obj` writes; ``textured.json`` reads its sphere's ci texture,
the true texture, from ``textured_ci.npy``, which `textured_ci` makes). Each is rendered in float64 at one sample per
pixel and written beside it:
- ``NAME.npy``: exact linear values (all cases but the two below);
- ``srgb8_clipped.png``: 8-bit sRGB with saturated highlights (censored when fitted);
- ``noisy.npy``: Gaussian noise of sigma = 0.01 added (numpy seed 0).
"""

import argparse
import glob
import os

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import difftrace as dt  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
NOISE_SIGMA = 0.01


def torus_obj(major=0.9, minor=0.35, n=24, m=12) -> str:
    """The text of ``torus.obj``: a torus around the y axis, n x m quads as triangles."""
    u = 2 * np.pi * np.arange(n) / n
    v = 2 * np.pi * np.arange(m) / m
    lines = ["# a torus, made by data_synthetic/make.py"]
    for a in u:
        for b in v:
            r = major + minor * np.cos(b)
            lines.append(f"v {float(r * np.cos(a))!r} {float(minor * np.sin(b))!r} {float(r * np.sin(a))!r}")
    for i in range(n):
        for j in range(m):
            p, q = i * m + j + 1, ((i + 1) % n) * m + j + 1
            pn, qn = i * m + (j + 1) % m + 1, ((i + 1) % n) * m + (j + 1) % m + 1
            lines += [f"f {p} {q} {qn}", f"f {p} {qn} {pn}"]
    return "\n".join(lines) + "\n"


def textured_ci(rows=16, columns=32) -> np.ndarray:
    """The true ci texture of ``textured.json``'s sphere: smooth colour waves in
    longitude and latitude (every texel in [0.15, 0.85])."""
    v = (np.arange(rows) + 0.5) / rows
    u = (np.arange(columns) + 0.5) / columns
    uu, vv = np.meshgrid(u, v)
    waves = [np.sin(2 * np.pi * (2 * uu + phase)) * np.cos(np.pi * (3 * vv - phase)) for phase in (0.0, 0.3, 0.6)]
    return 0.5 + 0.35 * np.stack(waves, axis=-1)


def target_path(name: str, folder: str) -> str:
    return os.path.join(folder, f"{name}.png" if name == "srgb8_clipped" else f"{name}.npy")


def make(name: str, folder: str) -> str:
    scene = dt.load_scene(os.path.join(HERE, f"{name}.json"))
    img = np.asarray(dt.render(scene), np.float64)
    path = target_path(name, folder)
    if name == "srgb8_clipped":
        dt.write_image(path, img, bits=8)
    else:
        if name == "noisy":
            img = img + NOISE_SIGMA * np.random.default_rng(0).normal(size=img.shape)
        np.save(path, img)
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=HERE, help="folder for the targets (default: beside the scenes)")
    args = ap.parse_args()
    with open(os.path.join(HERE, "torus.obj"), "w", encoding="utf-8") as f:
        f.write(torus_obj())
    np.save(os.path.join(HERE, "textured_ci.npy"), textured_ci())
    for scene in sorted(glob.glob(os.path.join(HERE, "*.json"))):
        print(make(os.path.splitext(os.path.basename(scene))[0], args.out))


if __name__ == "__main__":
    main()
