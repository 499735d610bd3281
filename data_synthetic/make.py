"""Regenerate the synthetic targets from the committed scene files (deterministic).

    python data_synthetic/make.py [--out FOLDER]

Every ``*.json`` here is a scene whose materials are the truth. Each is rendered in
float64 at one sample per pixel and written beside it:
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
    for scene in sorted(glob.glob(os.path.join(HERE, "*.json"))):
        print(make(os.path.splitext(os.path.basename(scene))[0], args.out))


if __name__ == "__main__":
    main()
