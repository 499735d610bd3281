"""The Gauss-Newton matrix J^T J of a fit, using its structure.

Each object's parameters touch only its own pixels (with one sample per pixel), so
columns of J that belong to different objects have disjoint rows. Grouping one column
of every object into a "colour" (Curtis, Powell and Reid's compression) gives all of J
from as many forward-mode products as the largest number of free parameters of one
object (5: ci r, g, b, cs, es) instead of one per parameter (20 for four objects), and
J^T J is block diagonal, one small block per object. Antialiased G-buffers, whose edge
pixels mix objects, use the plain dense J^T J instead.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._residual import Problem, residual


def _colours(problem: Problem):
    """Each θ element's object and colour (its index among that object's free values)."""
    objs = problem.layout.objects()
    colour = np.zeros(len(objs), int)
    seen: dict[int, int] = {}
    for i, o in enumerate(objs):
        colour[i] = seen.get(int(o), 0)
        seen[int(o)] = colour[i] + 1
    return objs, colour, max(seen.values())


def structured(problem: Problem) -> bool:
    """Whether the coloured computation is exact for this problem (compacted: 1 spp)."""
    return problem.compact is not None


def _seeds(problem: Problem, n: int, dtype):
    objs, colour, n_colours = _colours(problem)
    seeds = np.zeros((n_colours, n), dtype)
    seeds[colour, np.arange(n)] = 1
    return objs, colour, jnp.asarray(seeds)


def grad_and_matrix(theta, problem: Problem, scale=None):
    """``(0.5 |r|^2, J^T r, J^T J)`` at θ, with θ = z * scale if `scale` is given (then
    derivatives are w.r.t. z). Coloured and block-diagonal where `structured`."""
    n = theta.shape[0]
    s = jnp.ones((n,), theta.dtype) if scale is None else scale
    fn = lambda z: residual(z * s, problem)  # noqa: E731
    z = theta / s
    if not structured(problem):
        J, r = jax.jacfwd(lambda z_: (fn(z_), fn(z_)), has_aux=True)(z)
        return 0.5 * jnp.sum(r * r), J.T @ r, J.T @ J
    objs, colour, seeds = _seeds(problem, n, theta.dtype)
    k = seeds.shape[0]

    def along(c):  # the residual along the colour directions: J_c = d r / d c at 0
        out = fn(z + seeds.T @ c)
        return out, out

    # One forward pass: the primal once, every colour's tangent batched. (This form
    # measured 3.5 ms against 7.7 ms for a vmap of jvp over the seeds.)
    Jc, r = jax.jacfwd(along, has_aux=True)(jnp.zeros((k,), theta.dtype))
    Jc = Jc.reshape(3, -1, k)
    r3 = r.reshape(3, -1)
    g = jnp.zeros((n,), theta.dtype)
    H = jnp.zeros((n, n), theta.dtype)
    for o, lo, hi in problem.compact.bounds:
        idx = np.flatnonzero(objs == o)
        if not len(idx):
            continue
        Jo = Jc[:, lo:hi].reshape(-1, k)  # this object's rows are contiguous
        ro = r3[:, lo:hi].reshape(-1)
        g = g.at[idx].set((Jo.T @ ro)[colour[idx]])
        H = H.at[np.ix_(idx, idx)].set((Jo.T @ Jo)[np.ix_(colour[idx], colour[idx])])
    return 0.5 * jnp.sum(r * r), g, H


def gauss_newton_matrix(theta, problem: Problem, scale=None):
    """``J^T J`` of the weighted residual at θ (dense ``(n, n)``)."""
    return grad_and_matrix(theta, problem, scale)[2]


@jax.custom_jvp
def loss(z, args):
    """``0.5 |r(z * scale)|^2`` for ``args = (problem, scale)``; its derivative w.r.t. z
    comes from the coloured forward pass (``J^T r``) instead of a reverse pass."""
    problem, scale = args
    r = residual(z * scale, problem)
    return 0.5 * jnp.sum(r * r)


def _plain_loss(z, args):
    problem, scale = args
    r = residual(z * scale, problem)
    return 0.5 * jnp.sum(r * r)


def _loss_jvp(primals, tangents):
    z, args = primals
    dz, dargs = tangents
    problem, scale = args
    f, g, _ = grad_and_matrix(z * scale, problem, scale)
    zero = jax.custom_derivatives.SymbolicZero
    df = jnp.zeros_like(f) if isinstance(dz, zero) else g @ dz
    live = [
        t for t in jax.tree.leaves(dargs, is_leaf=lambda t: isinstance(t, zero)) if not isinstance(t, zero)
    ]
    if live:  # the target (say) is being differentiated: add its part of the derivative
        dargs = jax.tree.map(
            lambda p, t: jnp.zeros_like(p) if isinstance(t, zero) else t,
            args,
            dargs,
            is_leaf=lambda t: isinstance(t, zero),
        )
        df = df + jax.jvp(lambda a: _plain_loss(z, a), (args,), (dargs,))[1]
    return f, df


loss.defjvp(_loss_jvp, symbolic_zeros=True)
