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


def coloured_jacobian(fn, z, problem: Problem):
    """``(r, Jc)`` of the compacted residual function `fn` at z: Jc ``(colours, 3, m)``
    holds, for each colour, the sum of the columns of J of that colour (one per object,
    on disjoint rows). One forward pass: the primal once, every colour's tangent batched,
    laid out (colour, channel, sample) so that each object's rows are contiguous slices.
    """
    objs, colour, seeds = _seeds(problem, z.shape[0], z.dtype)
    k = seeds.shape[0]

    def along(c):  # the residual along the colour directions: J_c = d r / d c at 0
        return fn(z + seeds.T @ c)

    # (Tangents through a k-vector of colour coefficients compiled to a faster program
    # than a vmap of jvp over the n-dimensional seeds: 3.5 ms against 7.7 ms here.)
    c0 = jnp.zeros((k,), z.dtype)
    r, Jc = jax.vmap(lambda e: jax.jvp(along, (c0,), (e,)), out_axes=(None, 0))(jnp.eye(k, dtype=z.dtype))
    return r, Jc.reshape(k, 3, -1)


def assemble(problem: Problem, blocks, dtype):
    """The dense ``(n, n)`` matrix (or, for ``(k,)`` blocks, the n-vector) of θ from one
    block per present object (`problem.compact.bounds` order), by static gathers:
    element i of θ reads its object's block at its colour; absent objects give 0."""
    objs, colour, n_colours = _colours(problem)
    present = {o: i for i, (o, _, _) in enumerate(problem.compact.bounds)}
    has = np.array([o in present for o in objs])
    bi = np.array([present.get(o, 0) for o in objs])
    matrix = blocks[0].ndim == 2 if blocks else False
    if not blocks:
        return jnp.zeros((len(objs),) * (1 + matrix), dtype)
    B = jnp.stack(blocks)
    if not matrix:
        return jnp.where(has, B[bi, colour], 0)
    same = (objs[:, None] == objs[None, :]) & has[:, None] & has[None, :]
    return jnp.where(same, B[bi[:, None], colour[:, None], colour[None, :]], 0)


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
    r, Jc = coloured_jacobian(fn, z, problem)
    r3 = r.reshape(3, -1)
    blocks_g, blocks_h = [], []
    for _, lo, hi in problem.compact.bounds:
        Jo = Jc[:, :, lo:hi]
        blocks_g.append(jnp.einsum("kcm,cm->k", Jo, r3[:, lo:hi]))
        blocks_h.append(jnp.einsum("kcm,lcm->kl", Jo, Jo))
    g = assemble(problem, blocks_g, theta.dtype)
    H = assemble(problem, blocks_h, theta.dtype)
    return 0.5 * jnp.sum(r * r), g, H


def gauss_newton_matrix(theta, problem: Problem, scale=None):
    """``J^T J`` of the weighted residual at θ (dense ``(n, n)``)."""
    return grad_and_matrix(theta, problem, scale)[2]


def _plain_loss(z, args):
    problem, scale = args
    r = residual(z * scale, problem)
    return 0.5 * jnp.sum(r * r)


@jax.custom_jvp
def loss(z, args):
    """``0.5 |r(z * scale)|^2`` for ``args = (problem, scale)``; its derivative w.r.t. z
    comes from the coloured forward pass (``J^T r``) instead of a reverse pass."""
    return _plain_loss(z, args)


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
