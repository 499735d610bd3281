"""A torus and a ball, both triangle meshes made in code, on a plane: fit their materials.

    python examples/fit_mesh.py [OUT_FOLDER]     (default: out/)

Writes the scene (meshes inline) as scene.json and the target as target.png into
OUT_FOLDER, then fits the 15 material parameters from target.png (8 bits, so to its
rounding: the report's error bars say how far).
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

out = sys.argv[1] if len(sys.argv) > 1 else "out"
os.makedirs(out, exist_ok=True)

torus = trimesh.creation.torus(major_radius=0.8, minor_radius=0.3, major_sections=24, minor_sections=12)
ball = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
truth = dt.Scene(
    dt.Camera(eye=(0.0, 2.4, 4.2), look_at=(0.3, -0.2, 0.0), fov=40.0, width=48, height=48),
    [
        # trimesh's torus lies in the xy plane: turned to lie on the floor.
        dt.Mesh(
            np.asarray(torus.vertices)[:, [0, 2, 1]], torus.faces, dt.Material((0.8, 0.35, 0.2), 0.5, 20.0)
        ),
        dt.Mesh(
            np.asarray(ball.vertices) + (1.3, -0.05, 0.9),
            ball.faces,
            dt.Material((0.2, 0.45, 0.8), 0.4, 12.0),
        ),
        dt.Plane((0.0, -0.5, 0.0), (0.0, 1.0, 0.0), dt.Material((0.5, 0.55, 0.5), 0.15, 6.0)),
    ],
    [dt.PointLight((-2.0, 4.0, 3.0), (0.8, 0.75, 0.7)), dt.PointLight((0.5, 1.5, -3.5), (0.3, 0.35, 0.5))],
    ambient=0.1,
).astype(jnp.float64)
print(f"{len(torus.faces)} + {len(ball.faces)} triangles")
print(dt.effects(truth))

scene_path, target_path = os.path.join(out, "scene.json"), os.path.join(out, "target.png")
dt.save_scene(truth, scene_path)
dt.write_image(target_path, dt.render(truth))

start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * 3)
result = fitting.fit(start, target_path, truth=truth)
print(result.summary())
z = np.abs(result.values - result.truth) / result.stderr
print(f"largest error in standard errors: {np.nanmax(z):.2f}")
