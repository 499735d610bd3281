"""Fit the colour texture of a ball texel by texel from a noisy image, with error maps.

    python examples/fit_texture.py [OUT_FOLDER]     (default: out/)

The ball's ci is a 16 x 32 texture (longitude and latitude); the target is rendered from
the true texture with noise of sigma = 0.01. Writes into OUT_FOLDER the fitted texture and
its standard-error map (.npy and .png), the residual (.png) and result.json
(`TextureFit.save`), and, where matplotlib is installed
(pip install 'difftrace-jax[plots]'), fit_texture.png: truth, fit, error map and
(fit - truth) / standard error side by side.
"""

import os
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

out = sys.argv[1] if len(sys.argv) > 1 else "out"
os.makedirs(out, exist_ok=True)
figure = os.path.join(out, "fit_texture.png")
dt.check_writable(figure, "output")

# The truth: smooth colour waves around the ball.
v, u = np.meshgrid((np.arange(16) + 0.5) / 16, (np.arange(32) + 0.5) / 32, indexing="ij")
true = 0.5 + 0.35 * np.stack([np.sin(2 * np.pi * (2 * u + p)) * np.cos(np.pi * (3 * v - p)) for p in (0, 0.3, 0.6)], -1)
ball = dt.Sphere((0, 0, 0), 1.0, dt.Material(dt.Texture(true), cs=0.3, es=18.0))
floor = dt.Plane((0, -1, 0), (0, 1, 0), dt.Material((0.55, 0.55, 0.5), 0.0, 4.0))
camera = dt.Camera(eye=(0.0, 0.6, -3.0), look_at=(0, -0.1, 0), fov=42, width=128, height=128)
scene = dt.Scene(camera, [ball, floor], [dt.PointLight((-2, 3, -3), (1.0, 0.95, 0.9))], ambient=0.15)
sigma = 0.01
target = np.asarray(dt.render(scene)) + sigma * np.random.default_rng(0).normal(size=(128, 128, 3))

start = scene.with_materials([dt.Material(dt.Texture(np.full(true.shape, 0.5)), 0.3, 18.0), floor.material])
result = fitting.fit_texture(start, target, noise=sigma)
print(result)
det = result.determined["ci"]
fitted, se = result.textures["ci"], result.standard_errors["ci"]
z = (fitted - true)[det] / se[det]
print(f"{det.sum()} of {det.size} texel values determined; (fit - truth) / standard error: rms {np.sqrt(np.mean(z**2)):.2f}")
print(f"max relative error of the determined texels: {np.max(np.abs(fitted - true)[det] / true[det]):.3g}")
# The texture, its standard errors and the residual as .npy and .png, and result.json.
print(f"wrote {', '.join(result.save(out))} into {out}")

try:
    import matplotlib
except ImportError:
    print("matplotlib is not installed: no figure (pip install 'difftrace-jax[plots]')")
    sys.exit(0)
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, axes = plt.subplots(1, 4, figsize=(13, 2.6))


def rgb_mean(x):
    """The mean over the determined channels of each texel (NaN where none is)."""
    n = det.sum(-1)
    return np.where(n > 0, np.where(det, x, 0.0).sum(-1) / np.maximum(n, 1), np.nan)


panels = [
    (true, "true texture"),
    (np.where(det, fitted, 0.0), "fitted (black: not determined)"),
    (rgb_mean(se), "standard error (mean of RGB)"),
    (rgb_mean(np.where(det, (fitted - true) / np.where(det, se, 1.0), 0.0)), "(fit - truth) / s.e. (mean of RGB)"),
]
for ax, (img, title) in zip(axes, panels):
    im = ax.imshow(img if img.ndim == 3 else img, cmap=None if img.ndim == 3 else "viridis")
    if img.ndim == 2:
        fig.colorbar(im, ax=ax, fraction=0.03)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("u (longitude)")
    ax.set_yticks([])
fig.tight_layout()
fig.savefig(figure, dpi=110)
print(f"wrote {figure}")
