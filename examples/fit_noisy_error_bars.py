"""Fit noisy targets and plot the recovered values with error bars against the truth.

    python examples/fit_noisy_error_bars.py [OUT_FOLDER]     (default: out/)

Writes fit_noisy_error_bars.png into OUT_FOLDER. Needs matplotlib: pip install
'difftrace-jax[plots]' (or '.[plots]' in a checkout).
"""

import os
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

try:
    import matplotlib  # noqa: E402
except ImportError:
    sys.exit("fit_noisy_error_bars.py needs matplotlib: pip install 'difftrace-jax[plots]'")

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

out = sys.argv[1] if len(sys.argv) > 1 else "out"
os.makedirs(out, exist_ok=True)
figure = os.path.join(out, "fit_noisy_error_bars.png")
dt.check_writable(figure, "figure")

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
fig.savefig(figure, dpi=120)
print(f"wrote {figure}")
