"""Use the fit inside jax.grad: how the recovered es of a sphere depends on the target.

`fitting.solve` is a pure optimistix solve, so jax.grad goes through it with
optimistix's implicit adjoint (the implicit function theorem at the optimum; no
unrolling of the solver's steps). Here: d(recovered es)/d(target pixel values), shown as
the pixels that matter most, checked against a finite difference.
"""

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

truth = dt.Scene(
    dt.Camera(eye=(0.0, 0.0, 5.0), fov=30.0, width=32, height=32),
    [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.9, 0.5, 0.2), 0.4, 25.0))],
    [dt.PointLight((-3.0, 3.0, 4.0), 1.0)],
    ambient=0.05,
)
problem = fitting.make_problem(truth, dt.render(truth))
theta0 = problem.layout.from_physical(problem.layout.read(truth))
i_es = problem.layout.names().index("objects[0].es")


def recovered_es(image):
    p = fitting.make_problem(truth, image)  # a traced target under jax.grad
    return jnp.exp(fitting.solve(p, theta0).value[i_es])


image = problem.target.image
g = jax.grad(recovered_es)(image)
r, c = np.unravel_index(np.argmax(np.abs(np.asarray(g)).sum(-1)), g.shape[:2])
print(f"recovered es = {float(recovered_es(image)):.6f}; most influential pixel (row {r}, column {c})")
h = 1e-6
bump = jnp.zeros_like(image).at[r, c, 0].set(h)
fd = (recovered_es(image + bump) - recovered_es(image - bump)) / (2 * h)
print(
    f"d es / d target[{r}, {c}, red]: implicit adjoint {float(g[r, c, 0]):.6g}, finite difference {float(fd):.6g}"
)
