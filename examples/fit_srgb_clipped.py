"""Fit an 8-bit sRGB PNG whose highlights saturate: clipped channels are censored.

    python examples/fit_srgb_clipped.py [OUT_FOLDER]     (default: out/)

Writes the target it fits, target.png, into OUT_FOLDER.
"""

import os
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

truth = dt.Scene(
    dt.Camera(eye=(0.0, 0.0, 5.0), fov=30.0, width=64, height=64),
    [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.7, 0.45, 0.3), 0.6, 20.0))],
    [dt.PointLight((-3.0, 3.0, 4.0), 1.4)],
    ambient=0.1,
)
out = sys.argv[1] if len(sys.argv) > 1 else "out"
os.makedirs(out, exist_ok=True)
path = os.path.join(out, "target.png")
dt.write_image(path, dt.render(truth))  # 8-bit sRGB, values above 1 clip to 255

target = fitting.load_target(path, truth)  # decodes sRGB, marks 255 as censored
print(f"{int(np.sum(np.asarray(target.clipped)))} clipped channels are censored")
censored = fitting.fit(truth, target, truth=truth)
naive = fitting.fit(truth, fitting.make_target(np.asarray(target.image), truth), truth=truth)
print(censored.summary())
print(
    f"\nmax relative error: censored {censored.max_relative_error():.2g}, "
    f"fitted as if unclipped {naive.max_relative_error():.2g}"
)
