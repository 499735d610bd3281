"""Fit noisy targets and plot the recovered values with error bars against the truth.

Writes fit_noisy_error_bars.png (matplotlib) in the current folder.
"""

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

truth = dt.example_scene("three_spheres", size=64)
clean = np.asarray(dt.render(truth))
sigma = 0.01
rng = np.random.default_rng(0)
result = fitting.fit(truth, clean + sigma * rng.normal(size=clean.shape), truth=truth)
print(result.summary())

z = (result.values - result.truth) / result.stderr
fig, ax = plt.subplots(figsize=(9, 3.5))
x = np.arange(len(result.names))
rel = (result.values - result.truth) / result.truth
ax.errorbar(
    x, rel, yerr=result.stderr / result.truth, fmt="o", capsize=3, label="(fitted - true) / true ± 1 s.e."
)
ax.axhline(0, color="k", lw=0.8)
ax.set_yscale("symlog", linthresh=1e-3)
ax.set_xticks(x, result.names, rotation=70, fontsize=7)
ax.set_ylabel("relative error")
ax.set_title(f"noise sigma = {sigma}: |error| / s.e. has median {np.median(np.abs(z)):.2f} (0.67 expected)")
ax.legend()
fig.tight_layout()
fig.savefig("fit_noisy_error_bars.png", dpi=120)
print("wrote fit_noisy_error_bars.png")
