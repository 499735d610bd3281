"""Scenes nobody designed: three spheres on a plane under two point lights, everything
drawn at random from a seed, with a noisy target rendered by the same code.

    from random_scenes import spheres_on_a_plane   (with this folder on sys.path)
    scene, target = spheres_on_a_plane(8)

The tests (`tests/test_report.py`) and `benchmarks/coverage.py` fit them: some objects
show only the tail of a highlight, or a few pixels, where error bars from J^T J alone
are too narrow.
"""

import jax.numpy as jnp
import numpy as np

import difftrace as dt


def spheres_on_a_plane(seed: int, size: int = 64, noise: float = 0.01, dtype=jnp.float64):
    """``(scene, target)``: seed `seed`'s scene (its materials are the truth) and its
    render with Gaussian noise of standard deviation `noise` added (same generator)."""
    rng = np.random.default_rng(seed)

    def material():
        ci = tuple(rng.uniform(0.05, 0.95, 3))
        return dt.Material(ci, float(rng.uniform(0.05, 0.8)), float(rng.uniform(5, 60)))

    objects = []
    for _ in range(3):
        c = rng.uniform(-1.5, 1.5, 3)
        c[1] = rng.uniform(-0.3, 1.0)
        objects.append(dt.Sphere(tuple(c), float(rng.uniform(0.3, 0.8)), material()))
    objects.append(dt.Plane((0, -1, 0), (0, 1, 0), material()))
    lights = [
        dt.PointLight(tuple(rng.uniform([-5, 1, -3], [5, 6, 6])), tuple(rng.uniform(0.3, 1.2, 3)))
        for _ in range(2)
    ]
    th, ph = rng.uniform(-0.8, 0.8), rng.uniform(0.1, 0.7)
    eye = (6 * np.cos(ph) * np.sin(th), 6 * np.sin(ph), 6 * np.cos(ph) * np.cos(th))
    camera = dt.Camera(eye=eye, look_at=(0, 0, 0), fov=50, width=size, height=size)
    scene = dt.Scene(camera, objects, lights, ambient=float(rng.uniform(0, 0.2))).astype(dtype)
    image = np.asarray(dt.render(scene))
    return scene, image + noise * rng.normal(size=image.shape)
