"""Fit one sphere's ci, cs and es from a rendered target, with no starting guess."""

import jax

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

truth = dt.Scene(
    dt.Camera(eye=(0.0, 0.0, 5.0), fov=30.0, width=64, height=64),
    [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.9, 0.5, 0.2), 0.4, 25.0))],
    [dt.PointLight((-3.0, 3.0, 4.0), 1.0)],
    ambient=0.05,
)
target = dt.render(truth)

# The scene's materials are only a placeholder here: start="varpro" needs no guess.
guess = truth.with_materials([dt.Material(0.5, 0.5, 10.0)])
result = fitting.fit(guess, target, truth=truth)
print(result.summary())
