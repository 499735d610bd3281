"""Variable projection: brightness is linear in (ci, cs) once es is fixed.

    B_c = ci_c * D_c + cs * S_c(es),   D = A + sum_k I_k max(0, N.L_k),
                                       S(es) = sum_k I_k max(0, R_k.E)**es  (lit lights)

For a given es, each object's best (ci, cs) within the box [0, 1]^4 is a tiny bounded
linear least-squares problem, solved *exactly* here: every active set (each unknown free,
at 0 or at 1: 3^4 = 81 of them) is solved as a 4 x 4 system, and the best feasible one
wins (by the KKT conditions the optimum is among them). What remains is a search over es
alone, one number per object: a grid for a start that needs no guess, then optimistix's
Levenberg-Marquardt on the projected residual (Golub-Pereyra).

This needs one sample per pixel (each pixel sees one object), in the compacted form of
`fitting._residual.compact`; `fit` builds such a problem for it when the fit itself uses
antialiasing.
"""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import difftrace as dt

from ._params import Layout, lighting_tables, scene_tables
from ._residual import Compact

_COMBOS = np.array(list(itertools.product((0, 1, 2), repeat=4)), np.int32)  # 0 free, 1 at 0, 2 at 1


def box_lsq(G, b, pinned, pinned_value):
    """argmin over x in [0, 1]^4 of ``x.G.x - 2 b.x``, with `pinned` entries held fixed,
    for the normal equations of (ci_r, ci_g, ci_b, cs): ``G (…, 4, 4)`` with a diagonal
    ci block (each channel of ci sees only its own rows; the block's off-diagonal
    entries are not read). Batched over leading axes.

    Exact: every active set (each unknown free, at 0 or at 1: 3^4 = 81 of them) is
    solved in closed form, cs through the Schur complement of the diagonal block, and
    the best feasible one wins (by the KKT conditions the optimum is among them). Where
    the minimiser is not unique (G singular), one of the minimisers.
    """
    dtype = G.dtype
    eps, tiny = jnp.finfo(dtype).eps, jnp.finfo(dtype).tiny
    d0 = jnp.diagonal(G, axis1=-2, axis2=-1)  # (…, 4)
    reg = 1e-13 * jnp.sum(d0, axis=-1, keepdims=True) / 4 + tiny  # keeps singular cases solvable
    d, ss = d0[..., None, :3] + reg[..., None, :], d0[..., None, 3] + reg  # (…, 1, 3), (…, 1)
    s, bc, b3 = G[..., None, :3, 3], b[..., None, :3], b[..., None, 3]
    combos = jnp.asarray(_COMBOS)
    fixed = (combos != 0) | pinned[..., None, :]  # (…, 81, 4)
    value = jnp.where(
        pinned[..., None, :], pinned_value[..., None, :], jnp.where(combos == 2, 1.0, 0.0)
    ).astype(dtype)
    free_c, value_c = ~fixed[..., :3], value[..., :3]
    # cs free: fixed channels of ci move to the right-hand side, free ones are
    # eliminated (ci_c = (b_c - s_c cs) / d_c).
    num = b3 - jnp.sum(jnp.where(free_c, s * bc / d, s * value_c), axis=-1)
    den = ss - jnp.sum(jnp.where(free_c, s * s / d, 0), axis=-1)
    cs = jnp.where(fixed[..., 3], value[..., 3], num / jnp.maximum(den, eps * ss))
    ci = jnp.where(free_c, (bc - s * cs[..., None]) / d, value_c)
    tol = max(1e-9, 100 * float(eps))  # rounding of a solution on a bound: float32's is 1e-7
    ok = jnp.all(fixed[..., :3] | ((ci >= -tol) & (ci <= 1 + tol)), axis=-1)
    ok = ok & (fixed[..., 3] | ((cs >= -tol) & (cs <= 1 + tol)))
    x = jnp.concatenate([ci, cs[..., None]], axis=-1)  # (…, 81, 4)
    # Each active set's objective less its value at a reference point r, the first set's
    # solution (every unknown free but the pinned: the unconstrained optimum):
    # (x - r).G.(x - r) + 2 (x - r).(G r - b). The expansion x.G.x - 2 b.x cancels: on
    # an object of thousands of values it is thousands of times what tells two sets
    # apart (cs at 0 or at 1 with ci free), which float32 then cannot resolve.
    ref = jnp.clip(x[..., :1, :], -1e6, 1e6)  # (…, 1, 4)
    d0c, d03 = d0[..., None, :3], d0[..., None, 3]
    g = jnp.concatenate(
        [d0c * ref[..., :3] + s * ref[..., 3:] - bc,
         jnp.sum(s * ref[..., :3], axis=-1, keepdims=True) + d03[..., None] * ref[..., 3:] - b3[..., None]],
        axis=-1,
    )
    dx = x - ref
    f = (
        jnp.sum(d0c * dx[..., :3] ** 2 + 2 * s * dx[..., :3] * dx[..., 3:], axis=-1)
        + d03 * dx[..., 3] ** 2
        + 2 * jnp.sum(dx * g, axis=-1)
    )
    best = jnp.argmin(jnp.where(ok, f, jnp.inf), axis=-1)
    pick = jnp.arange(combos.shape[0]) == best[..., None]  # (…, 81)
    return jnp.clip(jnp.sum(jnp.where(pick[..., None], x, 0), axis=-2), 0, 1)


class Features(eqx.Module):
    """Per-sample quantities of a compacted problem (the blocked layout of
    `fitting._residual.compact`: each chunk of rows belongs to one object)."""

    compact: Compact
    intensity: jnp.ndarray
    diffuse: jnp.ndarray  # (3, m): what ci multiplies
    t: jnp.ndarray  # (3, m) target
    w: jnp.ndarray  # (3, m) weight (0 on censored channels)

    def __init__(self, scene: dt.Scene, compact, scale=1.0):
        if compact is None:
            raise ValueError("variable projection needs a 1-sample-per-pixel G-buffer")
        self.compact = compact
        # Everything in units of `scale` (the target's rms): (ci, cs) are unchanged by it.
        self.intensity = lighting_tables(scene)[0] / scale
        self.diffuse = dt.diffuse_light(scene.ambient / scale, self.intensity, compact.gbuffer.ndotl)
        self.t = compact.image / scale
        self.w = jnp.where(compact.clipped, 0, compact.weight)

    def specular(self, es_per_object):
        c = self.compact
        gb = c.gbuffer
        spec = dt.specular_light(self.intensity, c.blocked(gb.log_rdote), c.per_chunk(es_per_object))
        return c.unblocked(spec)

    def model(self, x, spec):
        """The brightness ``(3, m)`` for per-object ``x (o, 4)`` = (ci, cs) and `spec`."""
        c = self.compact
        ci = c.per_chunk(x[:, :3].T)
        cs = c.per_chunk(x[:, 3])
        out = ci * c.blocked(self.diffuse) + cs[None] * c.blocked(spec)
        return c.unblocked(out)

    def normal_equations(self, spec):
        """Per object: the 4 x 4 Gram matrix and right-hand side of (ci_r, ci_g, ci_b, cs),
        and the constant sum of w t^2. Objects with no sample get zeros."""
        sums = self.compact.object_sums
        D, S, t, w = self.diffuse, spec, self.t, self.w
        wD, wS = w * D, w * S
        dd = sums(wD * D)  # (3, o)
        ds = sums(wD * S)
        ss = jnp.sum(sums(wS * S), axis=0)  # (o,)
        dt_ = sums(wD * t)
        st = jnp.sum(sums(wS * t), axis=0)
        o = dd.shape[-1]
        eye3 = jnp.eye(3, dtype=spec.dtype)
        G = jnp.zeros((o, 4, 4), spec.dtype)
        G = G.at[:, :3, :3].set(dd.T[:, :, None] * eye3)
        G = G.at[:, :3, 3].set(ds.T).at[:, 3, :3].set(ds.T).at[:, 3, 3].set(ss)
        b = jnp.concatenate([dt_.T, st[:, None]], axis=1)
        const = jnp.sum(sums(w * t * t), axis=0)
        return G, b, const


def _normal_equations(feat: Features, es):
    """Per-object normal equations at `es`; for stacked views (a leading axis on the
    features: several images of one set of materials) they add up."""
    if feat.t.ndim == 3:
        G, b, c = jax.vmap(lambda f: f.normal_equations(f.specular(es)))(feat)
        return G.sum(0), b.sum(0), c.sum(0)
    return feat.normal_equations(feat.specular(es))


def held(layout: Layout, n: int) -> np.ndarray:
    """Which of each of `n` objects' (ci_r, ci_g, ci_b, cs) `layout` holds fixed: ``(n,
    4)`` booleans (numpy)."""
    pinned = np.ones((n, 4), bool)
    for o, k, _ in layout.entries:
        if k == "ci":
            pinned[o, :3] = False
        elif k == "cs":
            pinned[o, 3] = False
    return pinned


def _pins(layout: Layout, scene: dt.Scene):
    """Which of each object's (ci_r, ci_g, ci_b, cs) are held fixed, and at what."""
    ci, cs, _ = scene_tables(scene)
    return jnp.asarray(held(layout, len(scene.objects))), jnp.concatenate([ci.T, cs[:, None]], axis=1)


def _es_free(layout: Layout, n: int) -> np.ndarray:
    out = np.zeros(n, bool)
    for o, k, _ in layout.entries:
        if k == "es":
            out[o] = True
    return out


def _exponents(layout: Layout, scene: dt.Scene):
    """Every object's es in `scene`, and which of them the layout frees."""
    return jnp.stack([o.material.es for o in scene.objects]), jnp.asarray(_es_free(layout, len(scene.objects)))


def grid_start(feat: Features, layout: Layout, scene: dt.Scene, grid=None):
    """Best (ci, cs) for each es on a log grid, best es per object: ``(x (o, 4), es (o,))``."""
    dtype = feat.t.dtype
    grid = jnp.geomspace(1.0, 1e4, 25, dtype=dtype) if grid is None else jnp.asarray(grid, dtype)
    pinned, value = _pins(layout, scene)
    es_now, free_es = _exponents(layout, scene)

    def at(g):
        es = jnp.where(free_es, g, es_now)
        G, b, c = _normal_equations(feat, es)
        x = box_lsq(G, b, pinned, value)
        cost = jnp.einsum("oi,oij,oj->o", x, G, x) - 2 * jnp.einsum("oi,oi->o", x, b) + c
        return x, cost

    xs, costs = jax.lax.map(at, grid)  # (g, o, 4), (g, o)
    best = jnp.argmin(costs, axis=0)
    x = xs[best, jnp.arange(xs.shape[1])]
    es = jnp.where(free_es, grid[best], es_now)
    return x, es


def profile(feat: Features, layout: Layout, scene: dt.Scene, grid, cs_values=None):
    """Each object's exact best (ci, cs) at each row of per-object exponents ``grid (g,
    o)`` (or the scene's own, where they fit better: see below; the exponents of objects
    whose es is held are the scene's), the sum of its
    weighted squared residuals there, and the sum of its weighted squared target
    values: ``(x (g, o, 4), cost (g, o), t.t (g, o))``, in the units of the features.
    The cost is summed from the residuals themselves, not from the normal equations
    (whose expansion ``x.G.x - 2 b.x + t.t`` cancels to rounding where the fit is
    close): the profile over es of each object's sum of squares.

    With ``cs_values (k,)``, a fourth output ``excess (g, k, o)``: how much the sum of
    squares with cs held at each value (ci the exact best for it) exceeds the best's,
    from the same row's normal equations as ``d.G.d + 2 d.(G x - b)`` (``d`` the change
    of (ci, cs) from the best ``x``): no cancellation against the target's sum of squares."""
    pinned, value = _pins(layout, scene)
    es_now, free_es = _exponents(layout, scene)
    held = pinned.at[:, 3].set(True)

    def sums(f, es):
        spec = f.specular(es)
        return spec, f.normal_equations(spec)

    def cost(f, x, spec):
        return f.compact.object_sums(f.w * (f.model(x, spec) - f.t) ** 2).sum(0)

    def excess(G, b, x):
        slope = jnp.einsum("oij,oj->oi", G, x) - b

        def one(v):
            d = box_lsq(G, b, held, value.at[:, 3].set(v)) - x
            return jnp.einsum("oi,oij,oj->o", d, G, d) + 2 * jnp.einsum("oi,oi->o", d, slope)

        return jax.vmap(one)(jnp.asarray(cs_values, x.dtype))

    def at(row):
        es = jnp.where(free_es, row, es_now)
        if feat.t.ndim == 3:  # stacked views: the normal equations and the costs add up
            spec, (G, b, tt) = jax.vmap(sums, (0, None))(feat, es)
            G, b, tt = G.sum(0), b.sum(0), tt.sum(0)
            x = box_lsq(G, b, pinned, value)
            c, c_scene = (jax.vmap(cost, (0, None, 0))(feat, y, spec).sum(0) for y in (x, value))
        else:
            spec, (G, b, tt) = sums(feat, es)
            x = box_lsq(G, b, pinned, value)
            c, c_scene = cost(feat, x, spec), cost(feat, value, spec)
        # The scene's own (ci, cs) where they fit better: rounding of the normal
        # equations (float32, an object of thousands of values) can leave the solve far
        # from its optimum, and at the fitted es the profile's baseline above the fit's.
        scene_better = c_scene < c
        x, c = jnp.where(scene_better[:, None], value, x), jnp.where(scene_better, c_scene, c)
        return (x, c, tt) if cs_values is None else (x, c, tt, excess(G, b, x))

    return jax.lax.map(at, jnp.asarray(grid, feat.t.dtype))


def project_start(feat: Features, layout: Layout, scene: dt.Scene):
    """The exact best (ci, cs) at the scene's own es: ``(x (o, 4), es (o,))``.

    One step of variable projection from a guess: its ci and cs are replaced by the
    optimum for its es (the guess for them can only be worse, for that es).
    """
    pinned, value = _pins(layout, scene)
    es = jnp.stack([o.material.es for o in scene.objects])
    G, b, _ = _normal_equations(feat, es)
    return box_lsq(G, b, pinned, value), es


def projected(feat: Features, layout: Layout, scene: dt.Scene):
    """The projected residual r(log es of the objects whose es is free) and a map back."""
    pinned, value = _pins(layout, scene)
    es_now = jnp.stack([o.material.es for o in scene.objects])
    free_es = _es_free(layout, len(scene.objects))
    idx = np.flatnonzero(free_es)

    def solve_x(v):
        es = es_now.at[idx].set(jnp.exp(v))
        spec = feat.specular(es)
        G, b, _ = feat.normal_equations(spec)
        return box_lsq(G, b, pinned, value), es, spec

    def residual(v, _args):
        x, es, spec = solve_x(v)
        return (jnp.sqrt(feat.w) * (feat.model(x, spec) - feat.t)).reshape(-1)

    return residual, solve_x, idx


def to_vector(layout: Layout, x, es, scene: dt.Scene):
    """The physical parameter vector (layout order) from per-object (ci, cs) and es, and
    the lighting of `scene` (where the layout frees it)."""
    return layout.vector(x[:, :3].T, x[:, 3], es, *lighting_tables(scene))


def start_vector(feat: Features | None, layout: Layout, scene: dt.Scene, start: str):
    """A fit's start: the physical parameter vector and every object's es, for
    ``start`` "varpro" (`grid_start`), "project" (`project_start`) or "scene" (the
    scene's values; `feat` unused, may be None)."""
    if start == "scene":
        return layout.read(scene), scene_tables(scene)[2]
    x, es = grid_start(feat, layout, scene) if start == "varpro" else project_start(feat, layout, scene)
    return to_vector(layout, x, es, scene), es


@eqx.filter_jit
def features(scene: dt.Scene, compact: Compact, scale) -> Features:
    """`Features(scene, compact, scale)`, one compiled program (eagerly, each of its
    operations would compile a program of its own)."""
    return Features(scene, compact, scale)

