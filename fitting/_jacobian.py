"""The Gauss-Newton matrix J^T J of a fit, using its structure.

Two sparsities of J, both exact (Curtis, Powell and Reid's compression):
- each object's parameters touch only its own pixels (one sample per pixel), so columns
  of different objects have disjoint rows;
- each channel of ci touches only that channel's rows (B_c = ci_c * D_c + cs * S_c).
So one "colour" per kind of parameter (ci, cs, es) holds a column of every object, and
its three channels at once: all of J comes from 3 forward-mode products instead of one
per parameter (20 for four objects), and J^T J is block diagonal, one small block per
object, assembled from per-channel sums. Antialiased G-buffers, whose edge pixels mix
objects, use the plain dense J^T J instead.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._residual import Problem, residual, residual_physical


def _colours(problem: Problem):
    """Each θ element's object, colour (its kind's index among its object's free kinds)
    and channel mask ``(n, 3)``: the channels of the residual it touches."""
    layout = problem.layout
    n = layout.size
    objs = layout.objects()
    colour = np.zeros(n, int)
    mask = np.ones((n, 3), bool)
    seen: dict[int, int] = {}
    for o, kind, off in layout.entries:
        c = seen.get(o, 0)
        seen[o] = c + 1
        if kind == "ci":
            colour[off : off + 3] = c
            mask[off : off + 3] = np.eye(3, dtype=bool)
        else:
            colour[off] = c
    return objs, colour, mask, max(seen.values())


def structured(problem: Problem) -> bool:
    """Whether the coloured computation is exact for this problem: compacted (1 spp),
    and only materials free (a light's intensity or the ambient light touches every
    object's pixels, so its column shares rows with all the others)."""
    return problem.compact is not None and not problem.layout.has_lighting


def _seeds(problem: Problem, n: int, dtype):
    _, colour, _, n_colours = _colours(problem)
    seeds = np.zeros((n_colours, n), dtype)
    seeds[colour, np.arange(n)] = 1
    return jnp.asarray(seeds)


def coloured_jacobian(fn, z, problem: Problem):
    """``(r, Jc)`` of the compacted residual function `fn` at z: Jc ``(colours, 3, m)``
    holds, for each colour, the sum of the columns of J of that colour (on disjoint rows:
    other objects, other channels). One forward pass: the primal once, every colour's
    tangent batched, laid out (colour, channel, sample) so that each object's rows are
    contiguous slices.
    """
    seeds = _seeds(problem, z.shape[0], z.dtype)
    k = seeds.shape[0]

    def along(c):  # the residual along the colour directions: J_c = d r / d c at 0
        return fn(z + seeds.T @ c)

    # (Tangents through a k-vector of colour coefficients compiled to a faster program
    # than a vmap of jvp over the n-dimensional seeds: 3.5 ms against 7.7 ms here.)
    c0 = jnp.zeros((k,), z.dtype)
    r, Jc = jax.vmap(lambda e: jax.jvp(along, (c0,), (e,)), out_axes=(None, 0))(jnp.eye(k, dtype=z.dtype))
    return r, Jc.reshape(k, 3, -1)


def assemble(problem: Problem, blocks, matrix: bool):
    """θ's dense ``(n, n)`` matrix from per-object, per-channel blocks ``(k, k, 3, o)``
    (sums over each object's rows of one channel), or its n-vector from ``(k, 3, o)``
    blocks: element (i, j) sums the channels both touch of its object's block at their
    colours; elements of different objects are 0."""
    objs, colour, mask, _ = _colours(problem)
    m = jnp.asarray(mask, blocks.dtype)
    if not matrix:
        return jnp.einsum("ic,ic->i", blocks[colour, :, objs], m)
    both = m[:, None, :] * m[None, :, :]  # (n, n, 3)
    vals = jnp.einsum("ijc,ijc->ij", blocks[colour[:, None], colour[None, :], :, objs[:, None]], both)
    return jnp.where(objs[:, None] == objs[None, :], vals, 0)


def blocks(problem: Problem, Jc, r=None):
    """Per-object blocks of J^T J ``(k, k, 3, o)`` and, given r, of J^T r ``(k, 3, o)``,
    from the coloured Jacobian ``Jc (k, 3, m)``: chunk reductions, no loop over objects."""
    c = problem.compact
    # Two reductions, each with its products fused in (one reduction of the products
    # concatenated would write them all out first: it ran slower).
    H = c.object_sums(Jc[:, None] * Jc[None])
    if r is None:
        return H
    return H, c.object_sums(Jc * r.reshape(3, -1))


def physical(p, problem: Problem):
    """``(r, J^T r, J^T J, J)`` with respect to the physical parameters `p`: J is the
    coloured ``Jc (colours, 3, m)`` where `structured` (J^T J block-diagonal), else the
    dense ``(rows, n)`` J of forward mode."""
    fn = lambda q: residual_physical(q, problem)  # noqa: E731
    if not structured(problem):
        J, r = jax.jacfwd(lambda q: (fn(q), fn(q)), has_aux=True)(p)
        return r, J.T @ r, J.T @ J, J
    r, Jc = coloured_jacobian(fn, p, problem)
    blocks_h, blocks_g = blocks(problem, Jc, r)
    return r, assemble(problem, blocks_g, matrix=False), assemble(problem, blocks_h, matrix=True), Jc


def derivatives(theta, problem: Problem):
    """``(0.5 |r|^2, J^T r, J^T J, physical)`` at θ: the derivatives with respect to the
    physical values (`physical`, whose outputs are the fourth item) through the chain
    rule of `Layout.to_physical`, which maps each entry of θ on its own."""
    p, slope = jax.jvp(problem.layout.to_physical, (theta,), (jnp.ones_like(theta),))
    out = physical(p, problem)
    r, g, H, _ = out
    return 0.5 * jnp.sum(r * r), slope * g, H * slope[:, None] * slope[None, :], out


def grad_and_matrix(theta, problem: Problem):
    """``(0.5 |r|^2, J^T r, J^T J)`` at θ (`derivatives`)."""
    return derivatives(theta, problem)[:3]


def _plain_loss(theta, problem: Problem):
    r = residual(theta, problem)
    return 0.5 * jnp.sum(r * r)


@jax.custom_jvp
def loss(theta, problem: Problem):
    """``0.5 |r(θ)|^2``; its derivative w.r.t. θ comes from the coloured forward pass
    (``J^T r``) instead of a reverse pass."""
    return _plain_loss(theta, problem)


def _loss_jvp(primals, tangents):
    theta, problem = primals
    dtheta, dproblem = tangents
    f, g, _ = grad_and_matrix(theta, problem)
    zero = jax.custom_derivatives.SymbolicZero
    df = jnp.zeros_like(f) if isinstance(dtheta, zero) else g @ dtheta
    live = [
        t for t in jax.tree.leaves(dproblem, is_leaf=lambda t: isinstance(t, zero)) if not isinstance(t, zero)
    ]
    if live:  # the target (say) is being differentiated: add its part of the derivative
        dproblem = jax.tree.map(
            lambda p, t: jnp.zeros_like(p) if isinstance(t, zero) else t,
            problem,
            dproblem,
            is_leaf=lambda t: isinstance(t, zero),
        )
        df = df + jax.jvp(lambda a: _plain_loss(theta, a), (problem,), (dproblem,))[1]
    return f, df


loss.defjvp(_loss_jvp, symbolic_zeros=True)
