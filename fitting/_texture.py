"""`fit_texture`: every texel of an object's texture, fitted by a second-order method, with
a standard-error map.

The problem: an object's free coefficients are textures (`difftrace.Texture`: ci, cs or
es per texel) and scalars (its cs, es); the rest of the scene is held. A texel touches
only the pixels that see it (through its bilinear weights), so J is sparse and J^T J
banded; nothing here forms it. The scene is traced once; every residual is the shading
pass on the kept G-buffer, and J and J^T are its forward- and reverse-mode derivatives.

- Variables: each texel and scalar of ci and cs clipped to [0, 1] (slope 0 beyond: a
  value a step takes past a bound is held there, `_solve_in_bounds`), es the ``exp``
  of a clipped log (as `fit`'s), each scaled by the norm of its
  column of J at the start (Marquardt's scaling: J^T J's diagonal is about 1, the
  Jacobi preconditioner folded into the variables).
- Solver: optimistix's Levenberg-Marquardt; each damped step's normal equations
  ``(J^T J + lambda I) d = -J^T r`` solved matrix-free by conjugate gradients (lineax,
  ``Normal(CG)``).
- Texels the target does not determine are not fitted: those no lit pixel sees (their
  column of J below `UNSEEN` of the largest) and those seen for less than
  `MIN_COVERAGE` pixels' worth of bilinear weight. They keep the start and get no
  standard error, and the pixels that see them are left out, unless a smoothness prior
  (`smoothness` > 0) ties every texel to its neighbours.
- Standard errors: the diagonal of ``sigma^2 (J^T J)^-1`` at the solution by probing:
  ``(J^T J)^-1`` applied to the indicator of every texel of one colour class (texels
  `spacing` apart in rows and columns), one conjugate-gradient solve a class. The
  inverse of a banded, diagonally dominant matrix decays away from its diagonal, so the
  entries of same-coloured texels, `spacing` apart, are small; the coupling through
  the free scalars, which does not decay, is removed exactly (their columns of the
  inverse, one solve each). The solves run on J^T J assembled as a stencil
  (`fitting._stencil`) where it reproduces J^T J, else on its products. The result
  states an estimate of its own error: the change
  from probing at half the spacing (the same solves, summed); against a dense inverse
  the actual error was below it in the tests.
- Views: several scenes and targets share the values; the residual joins theirs.
- Devices: the pixels may be spread over a mesh of devices, of one process or of
  several; the report is made on the host from whole arrays.
"""

import contextvars
import dataclasses
import functools
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

import difftrace as dt

from . import _stencil
from ._compile import once_jit, solve_jit
from ._goodness import Goodness, assess, encoded_warning, view_levels
from ._options import check_options, per_member_noise
from ._params import ES_RANGE, bound_sides, clip_unit
from ._report import is_success
from ._result import SHORT
from ._target import Target, load_target, make_target

__all__ = ["TextureFit", "fit_texture"]

#: A texel whose column of J has a squared norm below this fraction of the largest is
#: one the image does not see.
UNSEEN = 1e-10
#: A texel is fitted where the pixels that see it add up to at least this many pixels'
#: worth of its bilinear weight. At one pixel a texel, pixels halfway between texel
#: centres see neighbours alike, and alternating patterns leave no trace in the image.
MIN_COVERAGE = 2.0
#: A fitted value whose variance is over this many times the one its own column of J
#: gives it is weakly determined (a warning counts them).
WEAK = 1e6
_LOG_ES = (float(np.log(ES_RANGE[0])), float(np.log(ES_RANGE[1])))
_EDGE = 1e-9
_KINDS = ("ci", "cs", "es")


@dataclasses.dataclass
class TextureFit:
    """What `fit_texture` found.

    - `scene`: the scene with the fitted values.
    - `textures`, `standard_errors`: per free texture, the fitted texels and their
      standard errors (NaN where the image determines no value, and where the
      conjugate-gradient solve that probes a texel's did not converge: a warning
      says so), keyed by the
      coefficient's name ("ci") where one object is fitted, else by the object's too
      ("objects[2].ci"); `values`, `errors`, `determined` are keyed alike.
    - `values`, `errors`: the free coefficients that are not textures and their
      standard errors (a number for cs and es, an RGB array for ci).
    - `determined`: per free texture, of its texels' shape (``(height, width, 3)`` for
      ci), True where the image (or the smoothness prior) determines the value;
      `n_determined` counts them. `on_bound`, keyed as `textures` and `values` (every
      free ci and cs): True where the value (a texel's, a channel's) ended on a bound of
      [0, 1], the image's best value lying beyond it; its standard error is then
      one-sided (the value lies within about that much inside the bound). `unbounded`,
      keyed as `textures` (each free es texture; with `errors`): True where the image
      does not bound the texel's es as its error bar says (moved 3 or 6 standard
      errors either way in log es, the others held, chi^2 rises by less than 1/1.5^2
      of what its curvature at the value predicts): no standard error.
    - `noise`: the noise standard deviation the errors are scaled by (given, or
      estimated from the residual); `goodness`: the goodness of fit (`fitting.Goodness`).
    - `probing_error`: the largest relative change of a standard error between probing
      at `spacing` and at half of it (an estimate of the errors' own relative error,
      above the actual one in the tests).
    - `steps`, `converged`, `cg_steps` (the most iterations a conjugate-gradient solve
      for the errors took), `timings` (seconds: trace, solve, errors, `prior` with a
      smoothness prior, and `srgb_check` where a misfit's decoded values were fitted as
      well), `warnings`.
    - `residual`: ``model - target`` ``(height, width, 3)``, linear, on the pixels the
      fit used (0 elsewhere); a list of them, one a view, for several views.
    - `views`: each view's `fitting.Goodness` (`goodness` is the first misfit's, else the
      first view's). With several views `scene` is the list of the fitted views.
    - `devices`: how many devices the pixels were spread over (`mesh`).
    - `n_effective`: the fitted values' share of the data's degrees of freedom, which
      the goodness of fit and an estimated noise level allow for: each value's one
      without a smoothness prior; with one, fewer (a value the prior alone sets takes
      none), estimated from random probes of the fit's covariance.
    - `remaining`: where the solve met no tolerance (it stopped where steps no longer
      lowered the residual, or ran out of steps), a bound on how far every fitted
      value not on a bound, and any combination of them, lies from the Gauss-Newton
      minimum the derivatives at the end point to, in standard errors: ``sqrt(g^T
      (J^T J)^-1 g) / noise`` (0 where that step is below the values' rounding). Such
      a stop counts as converged where it is at most `fitting.SHORT` (0.1). NaN where
      the solve met its tolerances.
    """

    scene: dt.Scene | list
    textures: dict
    standard_errors: dict
    values: dict
    errors: dict
    determined: dict
    n_determined: int
    noise: float
    goodness: Goodness
    probing_error: float
    spacing: int
    steps: int
    converged: bool
    cg_steps: int
    timings: dict
    warnings: list
    residual: np.ndarray | list
    views: list
    devices: int = 1
    n_effective: float = float("nan")
    remaining: float = float("nan")
    on_bound: dict = dataclasses.field(default_factory=dict)
    unbounded: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """The fit's numbers as JSON values: scalar values and errors, the verdicts, the
        warnings and counts (the texels and their errors are arrays: `save` writes them)."""

        def plain(x):
            x = np.asarray(x, np.float64)
            out = x.tolist()
            if x.ndim == 0:
                return out if math.isfinite(out) else None
            return [v if math.isfinite(v) else None for v in out]

        return {
            "converged": bool(self.converged),
            "steps": int(self.steps),
            "values": {k: plain(v) for k, v in self.values.items()},
            "errors": {k: plain(v) for k, v in self.errors.items()},
            "textures": {k: list(np.shape(v)) for k, v in self.textures.items()},
            "n_determined": int(self.n_determined),
            "n_on_bound": int(sum(int(np.sum(v)) for v in self.on_bound.values())),
            "n_unbounded": int(sum(int(np.sum(v)) for v in self.unbounded.values())),
            "n_effective": plain(self.n_effective),
            "noise": plain(self.noise),
            "remaining": plain(self.remaining),
            "probing_error": plain(self.probing_error),
            "goodness": self.goodness.to_dict(),
            "views": [g.to_dict() for g in self.views],
            "warnings": list(self.warnings),
            "timings": {k: float(v) for k, v in self.timings.items()},
        }

    def save(self, folder) -> list:
        """Write the fit into `folder` (made if missing): per texture its texels and
        standard errors as ``.npy`` (exact) and ``.png`` (the errors and es scaled to
        their largest value), named ``ci``, ``ci_stderr`` (``object2_ci`` ... where
        several objects were fitted); the residual's magnitude as ``residual.png``
        (``residual_0.png`` ... for several views); `to_dict` as ``result.json``. Every
        path is tried before any is written; returns the names written."""
        import json
        import os

        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:
            raise ValueError(f"folder {str(folder)!r} could not be made: {e.strerror}") from None
        residuals = self.residual if isinstance(self.residual, list) else [self.residual]
        files = {}
        for k, tex in self.textures.items():
            stem = k.replace("objects[", "object").replace("].", "_")
            files[stem] = (tex, k.endswith("es"))
            files[f"{stem}_stderr"] = (self.standard_errors[k], True)
        names = [f"{n}{ext}" for n in files for ext in (".npy", ".png")]
        res_names = ["residual.png"] if len(residuals) == 1 else [f"residual_{v}.png" for v in range(len(residuals))]
        names += res_names + ["result.json"]
        for n in names:
            dt.check_writable(os.path.join(folder, n), "folder")

        def scaled(x):
            x = np.where(np.isfinite(x), np.abs(x), 0.0)
            top = float(x.max()) if x.size else 0.0
            return x / top if top > 0 else x

        def image(x):
            return np.repeat(x[..., None], 3, -1) if x.ndim == 2 else x

        for n, (values, scale) in files.items():
            np.save(os.path.join(folder, n + ".npy"), values)
            dt.write_image(os.path.join(folder, n + ".png"), image(scaled(values) if scale else values))
        for n, res in zip(res_names, residuals):
            dt.write_image(os.path.join(folder, n), image(scaled(res)))
        with open(os.path.join(folder, "result.json"), "w") as f:
            json.dump(self.to_dict(), f, indent=2)
        return names

    def __str__(self) -> str:
        lines = [
            f"texture fit: {'converged' if self.converged else 'did not converge'} in {self.steps} steps"
            + (
                f" (within {self.remaining:.2g} standard errors of the minimum)"
                if math.isfinite(self.remaining)
                else ""
            )
            + f"; {self.n_determined} texel values determined"
            + (
                f" (with the scalars, worth {self.n_effective:.0f} parameters under the smoothness prior)"
                if "prior" in self.timings and math.isfinite(self.n_effective)
                else ""
            ),
        ]
        for k, tex in self.textures.items():
            se = self.standard_errors[k]
            good = np.isfinite(se)
            med = f"median standard error {np.median(se[good]):.3g}" if good.any() else "no standard errors"
            lines.append(f"  {k}: texture {tex.shape[:2]}, {med}")
        for k, v in self.values.items():
            bound = np.ravel(self.on_bound.get(k, np.zeros(np.shape(v), bool)))
            shown = [
                f"{a:.6g} +- {e:.2g}" + (" (on a bound)" if b else "")
                for a, e, b in zip(np.ravel(v), np.ravel(self.errors[k]), bound)
            ]
            lines.append(f"  {k} = {shown[0]}" if np.ndim(v) == 0 else f"  {k} = ({', '.join(shown)})")
        lines.append("  " + str(self.goodness))
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _to_physical(kind: str, theta, xp=jnp):
    """A coefficient from its variable: es from log es, ci and cs clipped to [0, 1]
    (`clip_unit`, see `_solve_in_bounds`). With `xp` numpy, on the host."""
    if kind == "es":
        return xp.exp(xp.clip(theta, *_LOG_ES))
    return clip_unit(theta) if xp is jnp else np.clip(theta, 0.0, 1.0)


def _with(scene: dt.Scene, physical: dict) -> dt.Scene:
    """`scene` with the values of `physical` (keyed by (object index, coefficient))."""
    for index in sorted({i for i, _ in physical}):
        m = scene.objects[index].material
        parts = {}
        for k in _KINDS:
            v = getattr(m, k)
            if (index, k) in physical:
                value = physical[(index, k)]
                parts[k] = dt.Texture(value) if isinstance(v, dt.Texture) else value
            else:
                parts[k] = v
        scene = eqx.tree_at(lambda s, index=index: s.objects[index].material, scene, dt.Material(**parts))
    return scene


def _name(key, single: bool) -> str:
    """A free value's name in the result: its coefficient where one object is fitted,
    else ``objects[i].ci``."""
    return key[1] if single else f"objects[{key[0]}].{key[1]}"


def _neighbour_differences(values, wrap, xp=jnp):
    """Differences of each texel with its right and lower neighbours (periodic where
    `wrap` says so, else only inside), flattened: the smoothness prior's residual.
    With `xp` numpy, on the host."""
    du = xp.roll(values, -1, axis=1) - values
    if not wrap[0]:
        du = du[:, :-1]
    dv = xp.roll(values, -1, axis=0) - values
    if not wrap[1]:
        dv = dv[:-1]
    return xp.concatenate([du.reshape(-1), dv.reshape(-1)])


def _choose_objects(scene: dt.Scene, object) -> tuple:
    """The indices of the fitted objects: `object` (an index or a sequence of them), or
    every textured object."""
    if object is None:
        textured = tuple(i for i, o in enumerate(scene.objects) if o.material.textures)
        if not textured:
            raise ValueError("fit_texture: the scene has no textured object (give a coefficient a difftrace.Texture)")
        return textured
    many = object if isinstance(object, (list, tuple)) else [object]
    for x in many:
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or not 0 <= x < len(scene.objects):
            raise ValueError(
                f"fit_texture: object must be an index into scene.objects (0..{len(scene.objects) - 1}), got "
                f"{object!r} (or a sequence of indices)"
            )
    if not many or len(set(many)) != len(many):
        raise ValueError(f"fit_texture: object must name each fitted object once, got {object!r}")
    return tuple(int(x) for x in many)


def fit_texture(
    scene: dt.Scene | Sequence[dt.Scene],
    target,
    *,
    object: int | Sequence[int] | None = None,
    free=None,
    noise: float | Sequence | None = None,
    smoothness: float = 0.0,
    samples: int = 1,
    adaptive: bool = False,
    max_steps: int = 64,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    errors: bool = True,
    spacing: int = 8,
    mesh=None,
) -> TextureFit:
    """Fit every texel of the textures of one or several objects, and their free scalar
    coefficients, to `target`; the rest of the scene is held at `scene`'s values.

    - `scene`: the start; the fitted object's free textures are `difftrace.Texture`
      values (their size is the fitted resolution, their texels the start). Or a list of
      views (scenes with the fitted object at the same index, their own cameras, lights
      and other objects; the fitted values start from the first's) with a list of
      targets, one a view: one set of values explains them all, and each texel is
      determined by the pixels of every view that see it.
    - `target`: a `fitting.Target`, an image ``(height, width, 3)`` (linear) or a path.
    - `object`: the index of the fitted object, or a sequence of them (default: every
      textured object, or those `free` names). Their values are fitted together (one
      residual over every pixel); the rest of the scene is held.
    - `free`: the coefficients to fit, from "ci", "cs", "es", for every fitted object,
      or ``{object index: kinds}`` (default: each object's textured ones). A textured
      coefficient is fitted texel by texel, a scalar as one value.
    - `noise`: the target's noise standard deviation, if known (one a view, or one for
      all): the standard errors are scaled by it, and the goodness of fit is a chi^2
      test. Otherwise the errors are scaled by the residual's own rms (per degree of
      freedom). Several views are weighted by the inverse of their noise variances
      (given, or estimated from each target; levels within 20% taken as one).
    - `smoothness`: the weight w of a prior ``w * sum (t_a - t_b)^2`` over neighbouring
      texels of each free texture, added to the least-squares loss
      ``sum (model - target)^2`` (0: none, and texels no pixel sees are not fitted;
      > 0: every texel is determined, the unseen ones by their neighbours, and the
      standard errors include the prior).
    - `samples`, `adaptive`: the box filter of the target's render (as for `fit`).
    - `max_steps`, `rtol`, `atol`: Levenberg-Marquardt's steps and tolerances. Where
      texels on a bound of [0, 1] are let go after a solve, it solves again from there
      while fewer than `max_steps` steps have been taken in all.
    - `errors`: compute the standard-error maps (`spacing`^2 + 2 solves per free scalar
      of conjugate gradients at the solution; `spacing` even, at least 2).
    - `mesh`: a 1-D `jax.sharding.Mesh` to spread the pixels over (each view's samples
      and image rows split between its devices; the texels and scalars on every one);
      XLA partitions each program over it. Several processes (`jax.distributed`): each
      calls `fit_texture` with the same arguments and a mesh of `jax.devices()`, and
      gets the whole result. Default: one device.
    """
    t0 = time.perf_counter()
    scenes = [scene] if isinstance(scene, dt.Scene) else list(scene)
    targets = [target] if isinstance(scene, dt.Scene) else list(target)
    if not scenes or not all(isinstance(x, dt.Scene) for x in scenes):
        raise ValueError("fit_texture: scene must be a difftrace.Scene or a sequence of them (views)")
    if len(targets) != len(scenes):
        raise ValueError(f"fit_texture: {len(scenes)} views need as many targets, got {len(targets)}")
    for v, x in enumerate(scenes):
        try:
            dt.check_scene(x)
        except dt.SceneError as e:
            raise dt.SceneError(f"views[{v}]: {e}" if len(scenes) > 1 else str(e)) from None
    scene = scenes[0]
    indices = _choose_objects(scene, sorted(free) if isinstance(free, dict) and object is None else object)
    for index in indices:
        obj, mat = scene.objects[index], scene.objects[index].material
        for v, x in enumerate(scenes[1:], 1):
            other = x.objects[index] if index < len(x.objects) else None
            if (
                type(other) is not type(obj)
                or jax.tree.structure(other.material) != jax.tree.structure(mat)
                or any(
                    np.shape(a) != np.shape(b)
                    for a, b in zip(jax.tree.leaves(other.material), jax.tree.leaves(mat))
                )
            ):
                raise ValueError(
                    f"fit_texture: views[{v}].objects[{index}] must be the fitted object of views[0] (the same "
                    "kind, with textures of the same sizes); its values are taken from views[0]"
                )
    if isinstance(free, dict) and set(free) - set(indices):
        raise ValueError(f"fit_texture: free names objects {sorted(set(free) - set(indices))} that are not fitted")
    kinds = {}
    for index in indices:
        mat = scene.objects[index].material
        given = free.get(index, ()) if isinstance(free, dict) else free
        kinds[index] = tuple(mat.textures) if given is None else tuple(given)
        for k in kinds[index]:
            if k not in _KINDS:
                raise ValueError(f"fit_texture: free entries must be 'ci', 'cs' or 'es', got {k!r}")
        if not kinds[index]:
            raise ValueError(
                f"fit_texture: nothing of objects[{index}] is free (free = {kinds[index]}; its textured "
                f"coefficients: {list(mat.textures)}); give it free kinds, or a coefficient a difftrace.Texture "
                "as the start"
            )
    free = tuple((i, k) for i in indices for k in kinds[i])
    maps = [key for key in free if isinstance(getattr(scene.objects[key[0]].material, key[1]), dt.Texture)]
    single = len(indices) == 1
    noises = per_member_noise(noise, len(scenes), "fit_texture", "view")
    if not (math.isfinite(float(smoothness)) and float(smoothness) >= 0):
        raise ValueError(f"fit_texture: smoothness must be a finite number >= 0, got {smoothness!r}")
    if isinstance(spacing, bool) or not isinstance(spacing, (int, np.integer)) or spacing < 2 or spacing % 2:
        raise ValueError(f"fit_texture: spacing must be an even integer >= 2, got {spacing!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"fit_texture: max_steps must be an integer >= 1, got {max_steps!r}")
    try:  # the tolerances as every driver checks them
        check_options(rtol=rtol, atol=atol)
    except ValueError as e:
        raise ValueError(f"fit_texture: {e}") from None
    for v, (x, t) in enumerate(zip(scenes, targets)):
        if not isinstance(t, Target):
            name = "target" if len(scenes) == 1 else f"targets[{v}]"
            if isinstance(t, (str, bytes)) or hasattr(t, "__fspath__"):
                targets[v] = load_target(t, x)
            else:
                targets[v] = make_target(t, x, name=name)
    dtype = scene.dtype
    wrap = tuple((i, type(scene.objects[i]).texture_wrap) for i in indices)
    gbs = tuple(
        dt.trace(
            x,
            samples=samples,
            adaptive=adaptive,
            effects=dt.effects(x, specular=True, ambient=True, channels=3),
        )
        for x in scenes
    )
    # Each view weighted by the inverse of its noise variance, relative to the first's
    # (given, or estimated from each target; levels within 20% taken as one).
    levels = view_levels(noises, scenes, targets, gbs)
    factors = [(levels[0] / level) ** 2 for level in levels]
    # Censored channels are left out.
    weights = [(f * np.where(np.asarray(t.clipped), 0.0, np.asarray(t.weight))).astype(dtype) for f, t in zip(factors, targets)]
    lam = float(smoothness)
    t_trace = time.perf_counter() - t0

    start = {k: getattr(scene.objects[k[0]].material, k[1]) for k in free}
    start = {k: v.values if k in maps else v for k, v in start.items()}
    # A start on a bound of [0, 1] is moved just inside (beyond it, a value is held).
    # (The set-up is on the host, in numpy: each eager jax operation would compile a
    # program of its own for its shape.)
    theta0 = {
        k: np.log(np.asarray(v, dtype)) if k[1] == "es" else np.clip(np.asarray(v, dtype), _EDGE, 1 - _EDGE)
        for k, v in start.items()
    }
    ones = jax.device_put({k: np.ones_like(v) for k, v in theta0.items()})
    local_gbs = gbs  # whole, in this process: the report reads them
    gbs, place = _spread(mesh, gbs) if mesh is not None else (gbs, jax.device_put)
    base = _Problem(
        gbs,
        tuple(scenes),
        tuple(place(np.asarray(t.image, dtype)) for t in targets),
        tuple(place(np.sqrt(w)) for w in weights),
        jax.device_put(theta0),
        ones,
        ones,
        indices,
        tuple(free),
        tuple(maps),
        wrap,
        lam,
    )
    base, diag, seen, used, top = _determined(base, weights, lam, place)
    if maps and not any(v.any() for v in seen.values()):
        raise ValueError(
            f"fit_texture: no texel of objects{list(indices)}'s textures is determined by the target: no lit pixel sees "
            "one for two pixels' worth of its bilinear weight (check the camera, the lights, and the texture's size)"
        )
    weights = [np.where(u, w, 0.0) for u, w in zip(used, weights)]
    fitted = {k: (seen[k] if lam == 0 else np.ones(seen[k].shape, bool)) for k in maps}
    if unseen_scalars := [k for k in free if k not in maps and float(np.min(diag[k])) <= UNSEEN * top]:
        raise ValueError(
            f"fit_texture: the target does not depend on objects[{unseen_scalars[0][0]}].material."
            f"{unseen_scalars[0][1]} "
            "(no highlight or light reaches its pixels); leave it out of free"
        )
    scale = _variable_scale(base, diag, fitted)
    # (a scalar's the shape of its value: holding one channel of an RGB ci on a bound,
    # `_holding`, keeps the shapes and so the compiled programs)
    mask = {k: (fitted[k].astype(dtype) if k in maps else np.ones(np.shape(theta0[k]), dtype)) for k in free}
    problem = eqx.tree_at(lambda q: (q.scale, q.mask), base, jax.device_put((scale, mask)))
    y0 = jax.device_put({k: theta0[k] * scale[k] for k in free})
    t1 = time.perf_counter()
    y0, below = _projected_start(problem, y0)
    # A scalar cs best below 0 is 0, its object's es undetermined: both held there, and
    # the rest fitted again (each object keeping something free).
    pinned = {k[0] for k in below}
    kept = {i: tuple(x for x in kinds[i] if i not in pinned or x not in ("cs", "es")) for i in indices}
    if pinned and all(kept.values()):
        searched = time.perf_counter() - t1  # the search that found cs below 0, before the fit again
        held = [
            x.with_materials(
                [
                    dt.Material(o.material.ci, 0.0, o.material.es) if i in pinned else o.material
                    for i, o in enumerate(x.objects)
                ]
            ).astype(x.dtype)
            for x in scenes
        ]
        out = fit_texture(
            held[0] if len(scenes) == 1 else held, targets[0] if len(scenes) == 1 else targets,
            object=list(indices), free=kept, noise=noise, smoothness=smoothness, samples=samples, adaptive=adaptive,
            max_steps=max_steps, rtol=rtol, atol=atol, errors=errors, spacing=spacing, mesh=mesh,
        )
        for i in sorted(pinned):
            es_free = "es" in kinds[i]
            es_scalar = es_free and (i, "es") not in maps  # (a held es texture is the fitted scene's)
            for k in ("cs", "es") if es_scalar else ("cs",):
                out.values[_name((i, k), single)] = 0.0 if k == "cs" else float(scene.objects[i].material.es)
                out.errors[_name((i, k), single)] = float("nan")
            if es_free and not es_scalar:  # the held es texture, reported as not determined
                name, held_es = _name((i, "es"), single), np.asarray(scene.objects[i].material.es.values)
                out.textures[name], out.standard_errors[name] = held_es, np.full(held_es.shape, np.nan)
                out.determined[name] = np.zeros(held_es.shape, bool)
                if errors:
                    out.unbounded[name] = np.zeros(held_es.shape, bool)
            out.warnings.insert(
                0,
                f"objects[{i}].material.cs is 0, its lower bound: the target shows no highlight of it (its best "
                "value, the others fitted, is below 0)"
                + (", so its es is not determined (kept at its start value)" if es_free else "")
                + "; held there, with no standard error, the rest fitted and its errors computed without it",
            )
        out.timings["solve"] += searched
        return out
    es_texture = any(k[1] == "es" for k in maps)
    if es_texture:  # an es texture's columns, from the guess's to the start's
        problem, y0 = _rescaled(problem, y0)
    sol, at, settled, steps = _solve_in_bounds(problem, y0, max_steps, rtol, atol)
    if es_texture:  # and from the start's to the solution's, for the errors
        problem, y_end = _rescaled(problem, sol.value)
        sol = eqx.tree_at(lambda s: s.value, sol, y_end)
    theta = problem.host_unscale(sol.value)
    t_solve = time.perf_counter() - t1
    on_bound = {k: ~np.isnan(a) for k, a in at.items()}
    n_on_bound = sum(int(v.sum()) for v in on_bound.values())  # values: an RGB ci counts 3
    n_texels_on_bound = sum(int(v.sum()) for k, v in on_bound.items() if k in maps)
    scalars_on_bound = [
        _name(k, single) + (f"[{c}]" if np.ndim(v) else "")
        for k, v in on_bound.items()
        if k not in maps
        for c in (np.flatnonzero(v) if np.ndim(v) else ([0] if v else []))
    ]
    # Stopped by the tolerances, where steps no longer lowered |r|^2 (`_StallingLM`), or
    # out of steps: how far from the minimum is bounded below (`_remaining`).
    stopped = is_success(sol.result)
    stalled = stopped and bool(_stalled(_host(sol.state.search_state.step_size)))

    # The report is made on the host from whole arrays (the values, then each view's
    # model image shaded from its whole G-buffer).
    p = jax.device_put(problem.physical(theta, np))
    fitted_scenes = [_with(x, p) for x in scenes]
    models = [np.asarray(dt.shade(g, x)) for g, x in zip(local_gbs, fitted_scenes)]
    images = [np.asarray(t.image) for t in targets]
    r_data = np.concatenate([(np.sqrt(w) * (m - i)).reshape(-1) for w, m, i in zip(weights, models, images)])
    # Entries: a ci texel counts 3; one held on a bound takes none (it absorbs no noise).
    n_fitted = sum(int(np.sum(_host(fitted[k]))) for k in maps) - n_on_bound
    n_fitted += sum(int(np.size(p[k])) for k in free if k not in maps)
    n_used = sum(int(np.sum(w > 0)) for w in weights)
    # (J^T J)^-1's solves, for the standard errors and the prior's share of the fit.
    warnings = []
    t2 = time.perf_counter()
    layout = _layout(problem, sol.value) if errors or lam > 0 else None
    solve = _inverse(problem, sol.value, *layout[1:]) if layout is not None else None
    t_assembly = time.perf_counter() - t2
    returned = 0.0  # the degrees of freedom the prior gives back (`_prior_share`)
    if lam > 0:
        t3 = time.perf_counter()
        returned, solved = _prior_share(problem, sol.value, solve)
        timings_prior = time.perf_counter() - t3 + (0.0 if errors else t_assembly)
        if not solved:
            returned = 0.0
            warnings.append(
                "the goodness of fit counts every texel value as a whole parameter: the smoothness prior's "
                f"share could not be estimated (a conjugate-gradient solve did not converge in {_CG_STEPS} "
                "iterations); with the prior each takes less, so the residual is held to a lower level than it "
                "should be and a 'misfit' verdict may be wrong"
            )
    consumed = n_fitted - returned  # the fitted values' share of the data's degrees of freedom
    dof = n_used - consumed
    # Each view's verdict; the parameters are shared, so each view is charged its share of them.
    views = [
        assess(
            eqx.tree_at(lambda t: t.weight, t, jax.device_put(w / f)),
            model,
            g,
            noise=v_noise,
            n_free=round(consumed * int(np.sum(w > 0)) / max(n_used, 1)),
            n_objects=len(x.objects),
            dtype=dtype,
        )
        for t, w, f, v_noise, model, g, x in zip(targets, weights, factors, noises, models, local_gbs, scenes)
    ]
    goodness = next((g for g in views if g.verdict == "misfit"), views[0])
    if noises[0] is not None:  # the weighted residual's noise: the first view's
        sigma = noises[0]
    else:
        sigma = math.sqrt(float(np.sum(r_data**2)) / dof) if dof > 0 else float("nan")

    # Where the tolerances were not met (with them, as before: a noise-free fit's noise
    # level is the residual's rounding, against which the step they leave is large).
    (remaining, on_bounds), t5 = (float("nan"), 0), time.perf_counter()
    if stalled or not stopped:
        solve = solve or _inverse(problem, sol.value, *_layout(problem, sol.value)[1:])
        remaining, on_bounds = _remaining(problem, sol.value, sigma, solve)
    t_solve += time.perf_counter() - t5  # judging where the solve stopped is part of it
    short = remaining > SHORT or (stalled and not math.isfinite(remaining))
    converged = stopped and not short and settled
    t4 = time.perf_counter()
    se_tex, se_val, probing_error, cg_steps, weak, unsolved = {}, {}, float("nan"), 0, 0, (0, 0, 0)
    if errors:
        se_tex, se_val, probing_error, cg_steps, weak, unsolved = _standard_errors(
            problem, sol.value, theta, sigma, spacing, layout, solve
        )
    # es texels whose error bar the image does not support: none given (`_too_narrow`)
    unbounded = _too_narrow(problem, sol.value, sigma, se_tex) if errors else {}
    t_err = time.perf_counter() - t4 + t_assembly if errors else 0.0

    textures, standard_errors = {}, {}
    for k in maps:
        name = _name(k, single)
        textures[name] = _host(p[k])
        if errors:
            standard_errors[name] = np.where((_host(mask[k]) > 0) & ~unbounded.get(k, False), se_tex[k], np.nan)
        else:
            standard_errors[name] = np.full(textures[name].shape, np.nan)
    def number(v):
        v = np.asarray(v, np.float64)
        return float(v) if v.ndim == 0 else v

    values = {_name(k, single): number(_host(p[k])) for k in free if k not in maps}
    errs = {
        _name(k, single): number(se_val[k]) if k in se_val else number(np.full(np.shape(p[k]), np.nan))
        for k in free
        if k not in maps
    }
    determined = {_name(k, single): _host(fitted[k]) for k in maps}
    n_det = int(sum(int(v.sum()) for v in determined.values()))
    n_unseen = sum(int((~seen[k]).sum()) for k in maps)
    why = "(seen by no pixel, or by less than two pixels' worth)"
    if n_unseen and lam == 0:
        warnings.append(
            f"{n_unseen} texel values are not determined by the target {why}: they keep their start values and "
            "have no standard error (see `determined`; smoothness > 0 fills them from their neighbours)"
        )
    elif n_unseen:
        warnings.append(
            f"{n_unseen} texel values are not determined by the target {why}: their values and standard errors "
            f"come from the smoothness prior alone (weight {lam:g})"
        )
    if n_on_bound:
        which = [f"{n_texels_on_bound} texel values"] if n_texels_on_bound else []
        which += scalars_on_bound
        warnings.append(
            f"{' and '.join(which)} ended on a bound of [0, 1] (the image puts the best value beyond it: black "
            "or white texels and colours, values the image barely determines, or light the scene does not "
            "make): held there; their standard errors are one-sided (the value lies within about that much "
            "inside the bound), and the others' allow for them (see `on_bound`)"
        )
    if not settled:
        warnings.append(
            f"the values on a bound did not settle in {steps} steps (max_steps = {max_steps}): some held on "
            "a bound still have a derivative that points inside it, so the values are not the minimum within the "
            "bounds"
        )
    far = f"at most {remaining:.2g}" if math.isfinite(remaining) else "an unknown number of"
    held = f"; {on_bounds} value{'s' if on_bounds != 1 else ''} on a bound held there" if on_bounds else ""
    if stopped and not converged:
        warnings.append(
            f"the solver stopped where its steps no longer lowered the residual, {far} standard errors from the "
            f"minimum the derivatives there point to (above {SHORT}){held}"
        )
    elif not converged:
        warnings.append(
            f"the solver did not converge in {steps} steps (max_steps = {max_steps}); the values lie {far} "
            "standard errors from the minimum the derivatives there point to" + held
        )
    for v, g in enumerate(views):
        found = g.warnings()
        if g.uneven():
            found.append(
                f"{g.uneven_finding()}, and the standard errors, which assume it is, are too narrow where the "
                "image is brighter than average and too wide where it is darker (a texel's error is the noise "
                "level of the whole image over what its own pixels determine)"
            )
        warnings += [w if len(views) == 1 else f"view {v}: {w}" for w in found]
    if lam > 0 and any(g.verdict == "misfit" for g in views):
        prior_loss = float(np.sum(problem.prior(theta, np).astype(np.float64) ** 2))
        share = prior_loss / (prior_loss + float(np.sum(r_data**2)))
        warnings.append(
            f"the smoothness prior (weight {lam:g}) may cause the misfit: it holds the texture smoother than the "
            f"target shows wherever the texture varies faster, and its terms are {100 * share:.2g}% of the "
            "fitted loss; fit with a smaller smoothness (or 0) to tell"
        )
    if n_unbounded := sum(int(v.sum()) for v in unbounded.values()):
        warnings.append(
            f"{n_unbounded} es texel values have no standard error: the image does not bound them as their "
            f"error bars say (3 or 6 of them from the value, the rest held, chi^2 rises by less than 1/{NARROW:g}^2 "
            "of what its curvature at the value predicts: far from a highlight the image shows its tail, not how "
            "sharp it is; see `unbounded`)"
        )
    if weak:
        warnings.append(
            f"{weak} texel values are weakly determined: their standard errors are over "
            f"{math.sqrt(WEAK):.0f}x what the pixels that see each would give it alone (neighbouring texels trade "
            "off against each other: the texture is finer than the image there)"
        )
    if unsolved[0]:
        failed, probes, missing = unsolved
        everyone = not any(np.isfinite(np.asarray(v)).any() for v in [*se_tex.values(), *se_val.values()])
        warnings.append(
            ("no standard errors: " if everyone else f"{missing} texel values have no standard error: ")
            + f"{failed} of the {probes} conjugate-gradient solves that probe (J^T J)^-1 did not converge in "
            f"{_CG_STEPS} iterations ({np.dtype(dtype).name}: J^T J too ill-conditioned for its rounding, or a value "
            "the image barely determines)"
            + ("" if everyone else "; each texel's error is its own class's solve, the others' are computed")
        )
    if errors and probing_error > 0.05:
        warnings.append(
            f"the standard errors are estimated to within {100 * probing_error:.0f}% only (probing at spacing "
            f"{spacing}); a larger spacing makes them more exact"
        )
    n_clipped = sum(int(np.sum(np.asarray(t.clipped))) for t in targets)
    if n_clipped:
        warnings.append(f"{n_clipped} clipped (censored) channels of the target are left out of the fit")
    residuals = [np.where(w > 0, model - image, 0.0) for w, model, image in zip(weights, models, images)]
    timings = {"trace": t_trace, "solve": t_solve, "errors": t_err}
    if lam > 0:
        timings["prior"] = timings_prior
    if len(scenes) == 1 and not _decoding.get():  # a target of sRGB codes? (as `fit` checks)

        def refit(decoded):
            token, began = _decoding.set(True), time.perf_counter()
            try:
                return fit_texture(
                    scene, decoded[0], free={i: kinds[i] for i in indices}, smoothness=lam, samples=samples,
                    adaptive=adaptive, max_steps=max_steps, rtol=rtol, atol=atol, errors=False, spacing=spacing,
                    mesh=mesh,
                ).goodness
            finally:
                _decoding.reset(token)
                timings["srgb_check"] = timings.get("srgb_check", 0.0) + time.perf_counter() - began

        warning = encoded_warning(goodness, targets[:1], refit)
        if warning is not None:
            warnings.insert(0, warning)
    return TextureFit(
        scene=fitted_scenes[0] if len(scenes) == 1 else fitted_scenes,
        textures=textures,
        standard_errors=standard_errors,
        values=values,
        errors=errs,
        determined=determined,
        n_determined=n_det,
        on_bound={_name(k, single): v for k, v in on_bound.items()},
        unbounded={_name(k, single): v for k, v in unbounded.items()},
        noise=sigma,
        goodness=goodness,
        probing_error=probing_error,
        spacing=spacing,
        steps=steps,
        converged=converged,
        cg_steps=cg_steps,
        timings=timings,
        devices=1 if mesh is None else int(mesh.devices.size),
        warnings=warnings,
        residual=residuals[0] if len(scenes) == 1 else residuals,
        views=views,
        n_effective=consumed,
        remaining=remaining,
    )


#: Set while `fit_texture` fits a misfit's sRGB-decoded target (that fit checks no further).
_decoding = contextvars.ContextVar("decoding", default=False)


def _determined(base: "_Problem", weights, lam: float, place):
    """Which texels the target determines, and which pixels the fit uses: ``(problem
    with those pixels' weights, the columns' squared norms, the determined texels per
    texture, the used pixels per view, the largest norm)``, on the host. `weights`: per
    view its pixels' (numpy); `place` puts an image's array where the problem's are.

    A texel is fitted where the light reaches it and the pixels that see it (in every
    view) add up to two pixels' worth of its bilinear weight (`MIN_COVERAGE`): finer
    than that, neighbouring texels trade off against each other and the image does not
    determine them. Pixels that see a texel not fitted are left out (their value depends
    on it); that may leave a texel below the threshold, so the two are decided in turn
    until they agree. Both only shrink, so this ends; each round is two compiled
    passes. With a smoothness prior every texel is fitted and every pixel used."""
    maps = base.maps
    used = tuple(w > 0 for w in weights)
    while True:
        diag, coverage = (
            {k: _host(v) for k, v in d.items()} for d in _columns(base, tuple(place(u) for u in used))
        )
        top = max(float(np.max(diag[k])) for k in (maps or base.free))
        seen = {k: (diag[k] > UNSEEN * top) & (coverage[k] >= MIN_COVERAGE) for k in maps}
        if lam > 0:
            break
        touched = _touching(base, jax.device_put({k: ~seen[k] for k in maps}))
        keep = tuple(u & ~_host(t) for u, t in zip(used, touched))
        if all(np.array_equal(a, b) for a, b in zip(keep, used)):
            break
        used = keep
        base = eqx.tree_at(
            lambda q: q.sqrt_weights,
            base,
            tuple(place(np.sqrt(np.where(u, w, 0.0))) for u, w in zip(used, weights)),
        )
        if top == 0:
            break
    return base, diag, seen, used, top


def _host(x) -> np.ndarray:
    """`x` on the host, whole: an array spread over several processes' devices is
    gathered (a fully replicated one read from this process's copy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if x.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _spread(mesh, gbs):
    """The views' G-buffers (their per-sample arrays, split along the samples) placed
    over the devices of `mesh`, a 1-D `jax.sharding.Mesh` (of this process's devices,
    or, with several processes, of theirs), with a function that places an image's
    array (a target's, its weights: split along the rows); what does not split evenly,
    and everything else, on every device."""
    from jax.sharding import NamedSharding, PartitionSpec

    if not isinstance(mesh, jax.sharding.Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"fit_texture: mesh must be a 1-D jax.sharding.Mesh, got {mesh!r}")
    if jax.process_count() == 1 and not set(mesh.devices.flat) <= set(jax.local_devices()):
        raise ValueError("fit_texture: mesh must be made of this process's devices (jax.local_devices())")
    (axis,) = mesh.axis_names
    count = mesh.devices.size

    def put(x, along):
        if not eqx.is_array(x):
            return x
        spec = [None] * x.ndim
        if x.ndim and along is not None and x.shape[along] % count == 0 and x.shape[along] >= count:
            spec[along] = axis
        sharding = NamedSharding(mesh, PartitionSpec(*spec))
        # From the whole array, which every process holds (each traced every view).
        whole = np.asarray(x)
        return jax.make_array_from_callback(whole.shape, sharding, lambda index: whole[index])

    out = []
    for gb in gbs:
        n = gb.object_id.shape[0]
        out.append(jax.tree.map(lambda x, n=n: put(x, -1 if x.ndim and x.shape[-1] == n else None), gb))
    return tuple(out), lambda x: put(x, 0)


class _Problem(eqx.Module):
    """What every residual of a texture fit reads: per view the kept G-buffer, the scene
    and the target; the start, the variables' scale and which entries are fitted."""

    gbuffers: tuple
    scenes: tuple
    images: tuple
    sqrt_weights: tuple
    theta0: dict
    scale: dict
    mask: dict
    indices: tuple = eqx.field(static=True)
    free: tuple = eqx.field(static=True)
    maps: tuple = eqx.field(static=True)
    wrap: tuple = eqx.field(static=True)
    smoothness: float = eqx.field(static=True)

    def physical(self, theta, xp=jnp):
        return {k: _to_physical(k[1], v, xp) for k, v in theta.items()}

    def unscale(self, y):
        return {k: jnp.where(self.mask[k] > 0, y[k] / self.scale[k], self.theta0[k]) for k in self.free}

    def host_unscale(self, y) -> dict:
        """`unscale` on the host (numpy, the same values), of whole arrays."""
        return {
            k: np.where(_host(self.mask[k]) > 0, _host(y[k]) / _host(self.scale[k]), _host(self.theta0[k]))
            for k in self.free
        }

    def data_residual(self, theta):
        p = self.physical(theta)
        parts = []
        for gb, scene, image, sw in zip(self.gbuffers, self.scenes, self.images, self.sqrt_weights):
            model = dt.shade(gb, _with(scene, p))
            parts.append((sw * (model - image)).reshape(-1))
        return parts[0] if len(parts) == 1 else jnp.concatenate(parts)

    def prior(self, theta, xp=jnp):
        """The smoothness prior's residual: sqrt(w) times each free texture's
        neighbour differences (needs `smoothness` > 0). With `xp` numpy, on the host."""
        p = self.physical(theta, xp)
        wrap = dict(self.wrap)
        prior = [_neighbour_differences(p[k], wrap[k[0]], xp) for k in self.maps]
        return math.sqrt(self.smoothness) * xp.concatenate(prior)

    def residual(self, y):
        theta = self.unscale(y)
        r = self.data_residual(theta)
        return r if self.smoothness == 0 else jnp.concatenate([r, self.prior(theta)])


def _tiny(y) -> float:
    """The inner solves' absolute tolerance: lineax's tolerances are per entry, and an
    entry of J^T r near the solution is as small as rounding (the variables are scaled
    to unit columns, residuals are brightness)."""
    return 100 * float(jnp.finfo(jax.tree.leaves(y)[0].dtype).eps)


def _residual(y, problem: _Problem):
    return problem.residual(y)


@once_jit
def _column_norms(problem: _Problem, theta) -> dict:
    """Per free entry, the squared norm of its column of J at `theta` (for a texture,
    bounded from above by the row sums of its block of J^T J: its entries share one sign,
    since each texel's bilinear weights are >= 0, and so are the light it gets, the
    highlight and minus its derivative in es)."""
    _, jvp_fn = jax.linearize(problem.data_residual, theta)
    vjp_fn = jax.linear_transpose(jvp_fn, theta)
    zeros = jax.tree.map(jnp.zeros_like, theta)
    diag = {}
    for k in problem.free:
        if k in problem.maps:
            diag[k] = jnp.abs(vjp_fn(jvp_fn({**zeros, k: jnp.ones_like(theta[k])}))[0][k])
        else:  # a scalar coefficient (an RGB ci: each channel its own column)
            entries = [
                jnp.sum(jvp_fn({**zeros, k: jnp.zeros_like(theta[k]).at[idx].set(1.0)}) ** 2)
                for idx in np.ndindex(theta[k].shape)
            ]
            diag[k] = jnp.stack(entries).reshape(theta[k].shape)
    return diag


def _variable_scale(problem: _Problem, diag: dict, fitted: dict) -> dict:
    """Each free entry's scale, the square root of its column's squared norm `diag`
    (with a smoothness prior, plus its diagonal): unit columns of J, the Jacobi
    preconditioner folded into the variables (1 for texels not `fitted`). On the host."""
    lam = problem.smoothness
    return {
        k: np.where(fitted[k], np.sqrt(np.maximum(diag[k] + lam * 4.0, 1e-300)), 1.0)
        if k in problem.maps
        else np.sqrt(diag[k])
        for k in problem.free
    }


def _rescaled(problem: _Problem, y):
    """`problem` with its variables scaled to unit columns of J at `y` (`_variable_scale`),
    and `y` in those variables. An es texture's values move its texels' columns (by
    orders of magnitude, between a guess and the fit) and its object's cs's: scaled at
    the guess, its J^T J can be too ill-conditioned for the conjugate gradients of the
    steps and of the standard errors (a probe's 2000 iterations did not converge).
    Where a column is 0 at `y` the scale is kept."""
    theta = problem.host_unscale(y)
    diag = {k: _host(v) for k, v in _column_norms(problem, jax.device_put(theta)).items()}
    fitted = {k: _host(problem.mask[k]) > 0 for k in problem.maps}
    new = _variable_scale(problem, diag, fitted)
    scale = {k: np.where(diag[k] > 0, new[k], _host(problem.scale[k])) for k in problem.free}
    y = {k: theta[k] * scale[k] for k in problem.free}
    return eqx.tree_at(lambda q: q.scale, problem, jax.device_put(scale)), jax.device_put(y)


@once_jit
def _columns(problem: _Problem, used: tuple):
    """Per free entry at the start: the squared norm of its column of J
    (`_column_norms`), and for a texture the pixels' worth of bilinear weight that
    sees each texel (`used` pixels' channels only, per view)."""
    theta0 = problem.theta0
    diag = _column_norms(problem, theta0)
    # Coverage: the derivative of the image, lit by an ambient light of 1 alone, w.r.t. a
    # texture of ci on the object (nothing else reflecting).
    coverage = {}
    for k in problem.maps:
        shape = theta0[k].shape[:2]
        cov = 0
        for gb, scene, u in zip(problem.gbuffers, problem.scenes, used):

            def seen_by(t, gb=gb, scene=scene, u=u):
                return jnp.sum(jnp.where(u, _looked_up(gb, scene, k[0], t), 0.0))

            cov = cov + jax.grad(seen_by)(jnp.zeros(shape + (3,), scene.dtype))
        coverage[k] = cov if theta0[k].ndim == 3 else jnp.min(cov, axis=-1)
    return diag, coverage


def _ambient_only(scene: dt.Scene) -> dt.Scene:
    """The scene lit by an ambient light of 1 alone, every material black with ci 0."""
    lights = [
        eqx.tree_at(lambda light: light.intensity, light, jnp.zeros(3, scene.dtype)) for light in scene.lights
    ]
    return dt.Scene(
        scene.camera,
        [eqx.tree_at(lambda o: o.material, o, dt.Material(0.0, 0.0, 1.0)) for o in scene.objects],
        lights,
        ambient=1.0,
    ).astype(scene.dtype)


def _looked_up(gb, scene: dt.Scene, index: int, texels):
    """`scene`'s image on the G-buffer `gb` with `texels` (RGB) the ci of object
    `index`, lit by an ambient light of 1 alone, every other material black
    (`_ambient_only`): each pixel's texture lookup, its bilinear and box-filter
    weights applied to `texels`."""
    textured = eqx.tree_at(
        lambda s: s.objects[index].material, _ambient_only(scene), dt.Material(dt.Texture(texels), 0.0, 1.0)
    )
    return dt.shade(gb, textured)


@once_jit
def _touching(problem: _Problem, unfitted: dict) -> tuple:
    """Per view, per pixel and channel, whether it sees one of the `unfitted` texels (per
    free texture, boolean, its shape): their ci, with an ambient light of 1 alone."""
    out = []
    for gb, scene, image in zip(problem.gbuffers, problem.scenes, problem.images):
        touched = jnp.zeros(image.shape, bool)
        for k in problem.maps:
            t = unfitted[k].astype(image.dtype)
            t = t if t.ndim == 3 else jnp.broadcast_to(t[..., None], t.shape + (3,))
            seen = _looked_up(gb, scene, k[0], t) > 0
            touched = touched | (seen if unfitted[k].ndim == 3 else jnp.any(seen, axis=-1, keepdims=True))
        out.append(touched)
    return tuple(out)


#: An es texel's error bar is kept where |r|^2, the other values held, rises at 3 and
#: at 6 of its standard errors on each side of its log es by at least 1/1.5^2 of what
#: its curvature there predicts (the error bar at most 1.5x too narrow on that side).
RISES_AT = (3.0, 6.0)
NARROW = 1.5


@once_jit
def _texel_rises(problem: _Problem, theta, k, chosen, steps):
    """Per view: per pixel, the rise of its squared residual (channels summed) with
    the log es of the `chosen` texels of the es texture `k` (a boolean map) moved by
    each of `steps` (maps; stacked), its squared derivative w.r.t. the log es of the
    chosen texel it sees, and which that is (its flat index, -1 for none; one at most
    where the chosen lie `_stencil`'s reach 2 apart)."""
    index = jnp.arange(chosen.size, dtype=theta[k].dtype).reshape(chosen.shape) + 1
    marks = jnp.stack([chosen.astype(index.dtype), jnp.where(chosen, index, 0), jnp.zeros_like(index)], -1)
    out = []
    for gb, scene, image, sw in zip(problem.gbuffers, problem.scenes, problem.images, problem.sqrt_weights):

        def residual(t, gb=gb, scene=scene, image=image, sw=sw):
            return sw * (dt.shade(gb, _with(scene, problem.physical(t))) - image)

        def squares(t):
            return jnp.sum(residual(t) ** 2, axis=-1)

        base = squares(theta)
        tangent = {**jax.tree.map(jnp.zeros_like, theta), k: chosen.astype(theta[k].dtype)}
        slope = jnp.sum(jax.jvp(residual, (theta,), (tangent,))[1] ** 2, axis=-1)
        rises = jax.lax.map(lambda st: squares({**theta, k: jnp.where(chosen, theta[k] + st, theta[k])}) - base, steps)
        seen = _looked_up(gb, scene, k[0], marks)
        lit = seen[..., 0] > 0
        which = jnp.where(lit, jnp.round(seen[..., 1] / jnp.where(lit, seen[..., 0], 1)) - 1, -1)
        out.append((rises, slope, which.astype(jnp.int32)))
    return tuple(out)


def _too_narrow(problem: _Problem, y, sigma: float, se: dict) -> dict:
    """Per free es texture, its texels with a standard error (`se`, of es) whose
    error bar the image does not support: moved 3 or 6 of them either way in log es,
    the others held, chi^2 (noise `sigma`) rises by less than 1/`NARROW`^2 of what the
    curvature there (J^T J's diagonal entry) predicts. Far from a highlight |r|^2
    flattens in a texel's es: the image shows its highlight's tail, not how sharp it
    is, and the curvature at the fitted value (often below the truth, where the tail is
    broader) gives a narrow error bar over a range the image does not tell apart (a
    wall of 8 x 8 es texels of 10 and 40, two lights, noise 0.01: 4 of them 4 to 15
    standard errors from the truth, where chi^2, the rest held, is 2.8 to 9.8 above
    its value at the fit). Computed in classes of texels `_stencil`'s reach 2 apart
    (each pixel sees one of a class at most): a class's texels moved together, five
    shading passes, a derivative's and a lookup (`_looked_up`)."""
    theta = problem.host_unscale(y)
    on_device = jax.device_put(theta)
    wrap = dict(problem.wrap)
    out = {}
    for k in problem.maps:
        if k[1] != "es":
            continue
        rows, cols = np.shape(theta[k])
        unit = np.asarray(se[k], np.float64) / np.exp(_host(theta[k]).astype(np.float64))  # of log es
        ok = (_host(problem.mask[k]) > 0) & np.isfinite(unit)
        unit = np.where(ok, unit, 0.0)
        offsets = np.stack([sign * n * unit for n in RISES_AT for sign in (1, -1)])
        steps = jax.device_put(offsets.astype(theta[k].dtype))
        pr = _stencil._period(rows, 2, wrap[k[0]][1]) or rows
        pc = _stencil._period(cols, 2, wrap[k[0]][0]) or cols
        rises, curvature = np.zeros((len(steps), rows * cols)), np.zeros(rows * cols)
        for a in range(pr):
            for b in range(pc):
                chosen = np.zeros((rows, cols), bool)
                chosen[a::pr, b::pc] = True
                if not (chosen := chosen & ok).any():
                    continue
                for d, slope, which in _texel_rises(problem, on_device, k, jax.device_put(chosen), steps):
                    which, d, slope = _host(which).reshape(-1), _host(d).reshape(len(steps), -1), _host(slope).reshape(-1)
                    seen = which >= 0
                    curvature += np.bincount(which[seen], weights=slope[seen], minlength=rows * cols)
                    for n in range(len(steps)):
                        rises[n] += np.bincount(which[seen], weights=d[n][seen], minlength=rows * cols)
        predicted = offsets.reshape(len(offsets), -1) ** 2 * curvature
        out[k] = ok & np.any(rises < predicted / NARROW**2, axis=0).reshape(rows, cols)
    return out


#: The trust region's size (from 1) below which Levenberg-Marquardt stops
#: (`_StallingLM`): eight more steps that did not lower |r|^2 than steps that did well.
_SMALLEST_STEP = 0.25**8


class _Lowering(optx.ClassicalTrustRegion):
    """Optimistix's classical trust region, shrunk after a step that did not lower
    |r|^2 even where it accepts it (it kept its size after one that left |r|^2 as it
    was, rounding moving y and r)."""

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        level = ~first_step & (f_eval_info.as_min() >= f_info.as_min())
        step_size = jnp.where(level, self.low_constant * state.step_size, step_size)
        return step_size, accept, result, eqx.tree_at(lambda s: s.step_size, new_state, step_size)


class _StallingLM(optx.LevenbergMarquardt):
    """Optimistix's Levenberg-Marquardt whose trust region shrinks after every step
    that does not lower |r|^2 (`_Lowering`), and that also stops where it has shrunk
    below `_SMALLEST_STEP`. At the minimum within float32's rounding no step lowers
    |r|^2 and its tolerances (a small change of y and r over an accepted step) are not
    met: it took steps that left |r|^2 as it was, to `max_steps` (2 of 8 noisy draws)
    or to a chance stop. The fit then bounds how far the point lies from the minimum
    (`_remaining`)."""

    def __init__(self, rtol, atol, linear_solver):
        super().__init__(rtol, atol, linear_solver=linear_solver)
        self.search = _Lowering()

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        return done | _stalled(state.search_state.step_size), result


def _stalled(step_size):
    """Whether `_StallingLM`'s trust region (its `step_size`) has shrunk below `_SMALLEST_STEP`."""
    return step_size < _SMALLEST_STEP


@solve_jit
def _solve(problem: _Problem, y0, max_steps, rtol, atol):
    solver = _StallingLM(rtol, atol, lx.Normal(lx.CG(rtol=1e-6, atol=_tiny(y0), max_steps=1000)))
    dtypes = jax.tree.map(lambda v: v.dtype, y0)
    # Under x64 optimistix's damping is a float64 scalar, which would make the damped
    # system's variables float64 and refuse float32 ones: a float32 problem's variables
    # are then solved for in float64 (its residual, the shading, stays float32).
    wide = jax.config.jax_enable_x64 and any(d == jnp.float32 for d in jax.tree.leaves(dtypes))

    def residual(y, problem):
        return _residual(jax.tree.map(lambda v, d: v.astype(d), y, dtypes) if wide else y, problem)

    start = jax.tree.map(lambda v: v.astype(jnp.float64), y0) if wide else y0
    sol = optx.least_squares(
        residual, solver, start, args=problem, max_steps=max_steps, throw=False, options={"jac": "fwd"}
    )
    return eqx.tree_at(lambda s: s.value, sol, jax.tree.map(lambda v, d: v.astype(d), sol.value, dtypes))


#: Rounds of `_solve_in_bounds` (each a Levenberg-Marquardt solve) at most.
_BOUND_ROUNDS = 6


def _beyond(problem: _Problem, theta) -> dict:
    """Per free ci or cs (a texture's texels, a scalar, an RGB ci's channels): the
    bound (0.0 or 1.0) each fitted value's variable `theta` has reached or crossed,
    NaN for those inside."""
    out = {}
    for k in problem.free:
        if k[1] != "es":
            t, fitted = _host(theta[k]), _host(problem.mask[k]) > 0
            out[k] = np.where(fitted & (t <= 0), 0.0, np.where(fitted & (t >= 1), 1.0, np.nan))
    return out


def _placed(problem: _Problem, y, at: dict, step: float = 0.0) -> dict:
    """`y` with the values `at` names (as `_beyond`) on their bounds (`step` beyond)."""
    out = dict(y)
    for k, a in at.items():
        dtype = y[k].dtype
        value = np.where(a == 0, -step, 1 + step).astype(dtype) * _host(problem.scale[k]).astype(dtype)
        out[k] = jax.device_put(np.where(~np.isnan(a), value, _host(y[k])))
    return out


def _holding(problem: _Problem, at: dict) -> _Problem:
    """`problem` with the values `at` names (as `_beyond`) held on their bounds."""
    theta0, mask = dict(problem.theta0), dict(problem.mask)
    for k, a in at.items():
        held, t, m = ~np.isnan(a), _host(theta0[k]), _host(mask[k])
        theta0[k] = jax.device_put(np.where(held, np.nan_to_num(a).astype(t.dtype), t))
        mask[k] = jax.device_put(np.where(held, 0.0, m).astype(m.dtype))
    return eqx.tree_at(lambda q: (q.theta0, q.mask), problem, (theta0, mask))


def _let_go(problem: _Problem, y, at: dict) -> dict | None:
    """`at` without the values it holds on a bound (on it in `y`) where |r|^2 falls
    moving them inside by more than their rounding (each one's own Newton step there
    is -g, the diagonal of J^T J being 1 in these variables); None where there are
    none (or none is held): `y` is the minimum within the bounds."""
    if all(np.isnan(a).all() for a in at.values()):
        return None
    g = _gradient(problem, y)
    eps = float(np.finfo(np.dtype(jax.tree.leaves(y)[0].dtype)).eps)
    inward = {
        k: ~np.isnan(a) & (np.where(a == 0, -1, 1) * _host(g[k])[0] > 1e3 * eps * _host(problem.scale[k]))
        for k, a in at.items()
    }
    if not any(v.any() for v in inward.values()):
        return None
    return {k: np.where(inward[k], np.nan, a) for k, a in at.items()}


def _bounded_linear(problem: _Problem, y, linear: tuple, stencil, at: dict | None = None):
    """`y` with its `linear` entries moved to the minimiser of |r|^2 over them with
    every value of ci and cs within [0, 1], the exponents held (`_projected_start`): an
    active set of `_linear_part` solves. Each round holds on its bound every free value
    that the last solve put beyond one and solves for the others; where none goes
    beyond, those held whose derivative points inside are let go (`_let_go`). Returns
    ``(y, the held values as `_beyond`)``, those beyond their bounds in `y` (held,
    `_solve_in_bounds`); `y` itself where a solve did not converge. `at`: the
    values held at first (default none)."""
    if at is None:
        at = {k: np.full(np.shape(problem.theta0[k]), np.nan) for k in problem.free if k[1] != "es"}
    start, none = y, {k: np.full(a.shape, np.nan) for k, a in at.items()}
    for _ in range(4 * _BOUND_ROUNDS):
        held = _holding(problem, at)
        new, _, _, ok, _ = _linear_part(held, y, linear, _FINAL_RTOL, stencil)
        if not bool(ok):
            return start, none
        y = _placed(problem, new, at)
        joins = _beyond(held, held.host_unscale(new))
        if any((~np.isnan(a)).any() for a in joins.values()):
            at = {k: np.where(np.isnan(joins[k]), a, joins[k]) for k, a in at.items()}
            continue
        released = _let_go(problem, y, at)
        if released is None:
            break
        at = released
    return _placed(problem, y, at, step=1.0), at


def _solve_in_bounds(problem: _Problem, y0, max_steps, rtol, atol):
    """Levenberg-Marquardt (`_solve`) within the bounds [0, 1] of every value of ci
    and cs (texels and scalars). Each is its variable clipped (`clip_unit`): a step
    that takes one beyond a bound leaves it there, its derivative 0, so that the solve
    goes on with it held. (Reflected, as `fit`'s are, |r|^2 would kink at the bound
    where a value's minimum lies beyond it, and the steps cross the kink back and
    forth: a black and white checkerboard with noise 0.01 then stalls after 10 steps,
    short of its tolerances.) The solve's end, the values beyond a
    bound put on it, is the minimum within the bounds unless the derivative of one of
    those points inside: then the solve goes on with those on their bound (where their
    slope is 1) and the others beyond it (held; on the bound, every value's step would
    count in the decrease the solve predicts, and those it takes beyond it lower
    nothing), up to `_BOUND_ROUNDS` solves while fewer than `max_steps` steps were
    taken in all (else not settled). A solve that runs out of steps ends it: the fit
    is not converged, whatever the bounds. Returns ``(solution, its value with those
    values on their bounds; them per coefficient, as `_beyond`; settled; steps, every
    round's)``."""
    y, steps = y0, 0
    for _ in range(_BOUND_ROUNDS):
        sol = _solve(problem, y, max_steps, rtol, atol)
        steps += int(sol.stats["num_steps"])
        at = _beyond(problem, problem.host_unscale(sol.value))
        on = _placed(problem, sol.value, at)
        sol = eqx.tree_at(lambda s: s.value, sol, on)
        released = _let_go(problem, on, at) if is_success(sol.result) else None
        if released is None:
            return sol, at, True, steps
        if steps >= max_steps:
            break
        y = _placed(problem, on, released, step=1.0)
    return sol, at, False, steps


def _linearised(problem: _Problem, y, linear: tuple):
    """The residual as an affine function of the `linear` entries of `y`, the others
    held (`_linear_part`): ``(held, point, r there, J's product, its transpose, J^T J's
    product)``."""
    held = {k: v for k, v in y.items() if k not in linear}
    # Linearised inside [0, 1], where the clip is the identity (beyond it its slope is 0).
    part = {k: jnp.clip(y[k] / problem.scale[k], _EDGE, 1 - _EDGE) * problem.scale[k] for k in linear}
    r0, jvp_fn = jax.linearize(lambda v: _residual({**held, **v}, problem), part)
    vjp_fn = jax.linear_transpose(jvp_fn, part)
    return held, part, r0, jvp_fn, vjp_fn, _masked_normal(problem, jvp_fn, vjp_fn)


@solve_jit
def _linear_part(problem: _Problem, y, linear: tuple, rtol, stencil=None):
    """`y` with its `linear` entries moved to the minimiser of |r|^2 over them, the
    others (the free exponents) held; with |r|^2 there, its derivative w.r.t. each
    held exponent's log es (an es texture's: one log es added to all its texels), and
    whether the solve converged to a finite value.

    Brightness is linear in ci and cs (an RGB texel, a texture's lookup and the box
    filter are linear too, as is the clip that keeps them in [0, 1] inside it), so
    r is affine in them: one conjugate-gradient solve of the normal equations, linearised
    at `y`, finds the minimiser (outside [0, 1] that of the linear extension). There
    the linear entries' own derivatives of |r|^2 are 0, so a held entry's derivative is
    that of the minimum over the linear ones, the function `_projected_start` searches.

    With `stencil` (`_linear_stencil`: J^T J over the linear entries, in which only the
    scalar cs's columns depend on the exponents) those columns are made at `y`, the
    system is solved on the stencil, and the solve on J^T J's own products starts from
    that solution, to the same tolerances (one iteration where it meets them)."""
    held, part, r0, jvp_fn, vjp_fn, normal = _linearised(problem, y, linear)
    eps = float(jnp.finfo(r0.dtype).eps)
    cg = lx.CG(rtol=jnp.maximum(rtol, 1e3 * eps), atol=_tiny(y), max_steps=_CG_STEPS)
    structure = jax.eval_shape(lambda: part)
    b = jax.tree.map(jnp.negative, vjp_fn(r0)[0])
    options = {}
    if stencil is not None:
        slots = tuple(s for s, (k, _) in enumerate(stencil.entries) if k[1] == "cs")
        if slots:
            units = [
                {**jax.tree.map(jnp.zeros_like, part), k: jnp.zeros_like(part[k]).at[idx].set(1.0)}
                for k, idx in (stencil.entries[s] for s in slots)
            ]
            got = jax.lax.map(normal, jax.tree.map(lambda *x: jnp.stack(x), *units))
            stencil = stencil.replaced(slots, got)
        on_stencil = lx.FunctionLinearOperator(stencil, structure, tags=lx.positive_semidefinite_tag)
        # Closer than the tolerance asked of the solve (that solve would stop there at
        # once, with float32's tolerance 1e-4 a cruder minimiser than from 0), at most
        # `_STENCIL_STEPS` of the stencil's cheap iterations: a start, not checked.
        tight = lx.CG(rtol=jnp.maximum(rtol, 10 * eps), atol=_tiny(y), max_steps=_STENCIL_STEPS)
        x0 = lx.linear_solve(on_stencil, b, tight, throw=False).value
        # Kept where it is nearer the solution than 0 (in J^T J's norm), as it is unless
        # the stencil is wrong: from a worse start conjugate gradients take more steps.
        error = sum(jnp.vdot(x, ax - 2 * bb) for x, ax, bb in zip(*map(jax.tree.leaves, (x0, normal(x0), b))))
        options["y0"] = jax.tree.map(lambda x: jnp.where(error < 0, x, 0.0), x0)
    op = lx.FunctionLinearOperator(normal, structure, tags=lx.positive_semidefinite_tag)
    sol = lx.linear_solve(op, b, cg, options=options, throw=False)
    new = {**held, **{k: part[k] + sol.value[k] for k in part}}
    r = r0 + jvp_fn(sol.value)
    ok = (sol.result == lx.RESULTS.successful) & jnp.all(jnp.isfinite(r))

    def model(values):  # the linearised residual at the solution, as a function of the held values
        at_part, step = jax.jvp(lambda v: _residual({**values, **v}, problem), (part,), (sol.value,))
        return at_part + step

    # w.r.t. log es (y = log es x scale), an es texture's all texels' at once
    zeros = jax.tree.map(jnp.zeros_like, held)
    along = {k: jnp.broadcast_to(problem.scale[k], jnp.shape(held[k])).astype(held[k].dtype) for k in held}
    grads = {k: 2 * jnp.vdot(r, jax.jvp(model, (held,), ({**zeros, k: along[k]},))[1]) for k in held}
    return new, jnp.sum(r**2), grads, ok, sol.stats["num_steps"]


@solve_jit
def _linear_products(problem: _Problem, y, linear: tuple, vectors):
    """J^T J over the `linear` entries, linearised at `y` as `_linear_part` is, applied
    to each of `vectors` (stacked)."""
    return jax.lax.map(_linearised(problem, y, linear)[-1], vectors)


def _linear_stencil(problem: _Problem, y, linear: tuple):
    """J^T J over the `linear` entries at `y` as a stencil (`_first_stencil`), for
    `_linear_part`, or None: where a texture is cs's (its block changes with the
    exponents) or none reproduces J^T J. A ci's columns do not depend on es or on
    any linear value (brightness is linear in each, with no product of two)."""
    if any(k[1] != "ci" for k in problem.maps):
        return None
    _, blocks, entries = _layout(problem, y)
    part = {k: y[k] for k in linear}

    def products(stacked):
        return _linear_products(problem, y, linear, stacked)

    return _first_stencil(problem, part, blocks, [e for e in entries if e[0] in part], products)


#: Each free exponent's search (`_projected_start`): its grid in log es (from es = 1 to
#: 1e4, as `fit`'s start), the first step that widens a bracket beyond the grid and how
#: often it doubles, the steps within a bracket, and the sweeps over several exponents.
_ES_GRID = tuple(float(t) for t in np.log(np.geomspace(1.0, 1e4, 7)))
_ES_STEP = 0.25
_WIDEN = 12
_NARROW = 40
_SWEEPS = 3
#: The linear solves' relative tolerances (traced: one program): the searches', and the last one's.
_SEARCH_RTOL = np.asarray(1e-8)
_FINAL_RTOL = np.asarray(1e-12)


def _projected_start(problem: _Problem, y0):
    """Where Levenberg-Marquardt starts: the minimum of |r|^2 over every free value but
    the exponents, at each exponent (`_linear_part`), minimised over the exponents (each
    a scalar: log es) one at a time (`_search`; a grid first, as the scalar fits' start,
    so that a start in another basin does not decide). With noise, |r|^2 falls along a
    long shallow valley where es trades off against cs and the texels, which
    Levenberg-Marquardt from the start followed in linear steps (64 did not reach its
    tolerances with a 32 x 32 ci texture and free cs and es in a 128 x 128 image). At
    the exponents found, the last solve keeps the linear values in their bounds
    (`_bounded_linear`; where it holds some on a bound, the exponents are searched
    again with those held, until the same are held). An es texture is searched as one
    exponent, all its fitted texels at one value (a start whose texture fits better,
    its linear values solved, is kept), and Levenberg-Marquardt moves each texel from
    there: from a guess of the linear values its steps can send texels' es onto a
    plateau (|r|^2 flat in them, far from the truth) and stop at a local minimum. Returns ``(start, the scalar cs whose minimum lies
    below 0)``; the start `y0` where a solve did not converge."""
    linear = tuple(k for k in problem.free if k[1] != "es")
    exponents = [k for k in problem.free if k[1] == "es"]
    if not linear:
        return y0, ()

    # The search's solves start on J^T J's stencil; without exponents there are two
    # solves, and assembling it (and compiling its programs) costs more than it saves.
    stencil = _linear_stencil(problem, y0, linear) if exponents else None

    def at(y, held):
        new, phi, grads, ok, _ = _linear_part(held, y, linear, _SEARCH_RTOL, stencil)
        return new, float(phi), {k: float(g) for k, g in grads.items()}, bool(ok)

    y, bounds, held = y0, None, problem
    for again in range(_BOUND_ROUNDS):
        new, phi, grads, ok = at(y, held)
        if not ok and not (exponents and not again):  # (the grid may find points that solve)
            return y0, ()
        y, phi = (new, phi) if ok else (y, None)
        for sweep in range(_SWEEPS if exponents else 0):
            moved = 0.0
            for k in exponents:
                t0 = _uniform(problem, y, k)
                grid = not again and not sweep
                if t0 is None and not grid:
                    continue  # a start's es texture kept (below): searched once only
                state = (y, phi if t0 is not None else None, grads)
                scale = _host(problem.scale[k]).astype(np.float64)
                found = _search(functools.partial(at, held=held), state, k, scale, t0, grid=grid)
                if found is None:
                    return y0, ()
                if t0 is None and phi is not None and phi <= found[0][1]:
                    continue  # the start's es texture fits better than any uniform es: kept
                (y, phi, grads), t = found
                moved = max(moved, math.inf if t0 is None else abs(t - t0))
            if len(exponents) == 1 or moved <= 1e-9:
                break
        # The last solve to a tolerance near rounding (the searches' suffice to compare
        # points), within the texels' bounds; where it holds some on them, the
        # exponents searched again with those held, until the same are held.
        before = bounds
        y, bounds = _bounded_linear(problem, y, linear, stencil, bounds)
        if not exponents or all(np.isnan(a).all() for a in bounds.values()):
            break
        if before is not None and all(np.array_equal(before[k], a, equal_nan=True) for k, a in bounds.items()):
            break
        held = _holding(problem, bounds)
    theta = problem.host_unscale(y)
    # A scalar cs whose best value is below 0 has its constrained one at 0 (|r|^2 is
    # convex in the linear values), where its object's es does nothing.
    below = tuple(k for k in linear if k[1] == "cs" and k not in problem.maps and float(theta[k]) < 0)
    return y, below


def _uniform(problem: _Problem, y, k) -> float | None:
    """The log es of the exponent `k` in `y` (an es texture's where its fitted texels
    share it, else None)."""
    t = (_host(y[k]).astype(np.float64) / _host(problem.scale[k]).astype(np.float64))[_host(problem.mask[k]) > 0]
    return float(t.flat[0]) if t.size and np.all(t == t.flat[0]) else None


def _search(at, state, k, scale, t0, grid: bool):
    """The minimum over one exponent (log es `t`, all of an es texture's texels at
    one value, each scaled by its `scale`) of the projected |r|^2 (`at`: a
    `_linear_part` there), the others held, from `state` ``(y, |r|^2, derivatives)``
    (`t0`: its log es, or None where its |r|^2 is None, or it is not on that line):
    with `grid`, each point of `_ES_GRID` too; from the best point seen, a bracket
    towards its downhill side (the nearest point seen there, else steps that double
    until |r|^2 rises or its slope turns), closed by regula falsi (Illinois) on the
    slope. A point whose solve failed is left out (at an extreme es a cs's column can
    vanish, and conjugate gradients break down on it). Returns the best point's state
    and `t`, or None where no solve succeeded (`state`'s own included: None where its
    |r|^2 is)."""
    y = state[0]
    seen = {} if state[1] is None else {t0: state}

    def point(t, base):
        new, f, g, ok = at({**base, k: jax.device_put(np.asarray(t * scale, base[k].dtype))})
        if ok:
            seen[t] = (new, f, g)
        return ok

    def slope(t):
        return seen[t][2][k]

    if grid:
        base = y
        for t in _ES_GRID:
            if point(t, base):
                base = seen[t][0]
    if not seen:
        return None
    a = min(seen, key=lambda t: seen[t][1])
    if slope(a) == 0:
        return seen[a], a
    d = -math.copysign(1.0, slope(a))
    b = min((t for t in seen if (t - a) * d > 0), key=lambda t: abs(t - a), default=None)
    h = _ES_STEP
    for _ in range(0 if b is not None else _WIDEN):
        tb = min(max(a + d * h, _LOG_ES[0]), _LOG_ES[1])
        if tb == a or not point(tb, seen[a][0]):
            break
        if seen[tb][1] > seen[a][1] or math.copysign(1.0, slope(tb)) != math.copysign(1.0, slope(a)):
            b = tb
            break
        a, h = tb, 2 * h
    if b is not None:  # regula falsi (Illinois) on the slope over [a, b], the slope at a downhill
        ga, gb = slope(a), slope(b)
        if math.copysign(1.0, gb) == math.copysign(1.0, ga):  # |r|^2 rose without the slope turning
            gb = -ga
        side = 0
        for _ in range(_NARROW):
            if abs(b - a) <= 1e-8 * max(1.0, abs(a)):
                break
            c = b - gb * (b - a) / (gb - ga)
            if not min(a, b) < c < max(a, b):
                c = 0.5 * (a + b)
            if not point(c, seen[a][0]):
                break
            gc = slope(c)
            if gc == 0:
                break
            if math.copysign(1.0, gc) == math.copysign(1.0, ga):
                a, ga = c, gc
                gb = gb / 2 if side == -1 else gb
                side = -1
            else:
                b, gb = c, gc
                ga = ga / 2 if side == 1 else ga
                side = 1
    best = min(seen, key=lambda t: seen[t][1])
    return seen[best], best


#: Probes solved side by side (`_cg_solves`), and the iterations one may take.
_PROBES_AT_ONCE = 1
_CG_STEPS = 2000
#: The iterations a linear solve's start on J^T J's stencil may take (`_linear_part`).
_STENCIL_STEPS = 500
#: The reaches a stencil of J^T J is tried at (`fitting._stencil`), in order.
_STENCIL_REACHES = (1, 2)


def _masked_normal(problem: _Problem, jvp_fn, vjp_fn):
    """``J^T J`` from a linearised residual's product and its transpose, as a function
    of a dict of free values: the identity on the values not fitted (texels the
    target does not determine, values held on a bound), whose entries are not read."""
    mask = problem.mask

    def normal(v):
        out = vjp_fn(jvp_fn({k: v[k] * mask[k] for k in v}))[0]
        return {k: out[k] * mask[k] + v[k] * (1 - mask[k]) for k in v}

    return normal


def _normal(problem: _Problem, y):
    """J^T J at `y`, as a function of a dict of the free values (`_masked_normal`)."""
    _, jvp_fn = jax.linearize(problem.residual, y)
    return _masked_normal(problem, jvp_fn, jax.linear_transpose(jvp_fn, y))


def _cg_solves(normal, structure, probes, at_once: int, max_steps: int):
    """``normal^-1 b`` for every probe `b` (stacked), by conjugate gradients, `at_once`
    side by side, at most `max_steps` iterations each; with the iterations each took
    and whether it converged (to a finite value). One at a time: four side by side
    (vmapped) on J^T J's own products took 1.5x as long a probe for J v and 2.6x for
    J^T w (the texture lookups' transposes: batched scatters) on the CPU, eight on a
    stencil 1.8x at 512x512, and they hold every probe's working arrays together
    (`benchmarks/texture_fit.py`, "route")."""
    op = lx.FunctionLinearOperator(normal, structure, tags=lx.positive_semidefinite_tag)
    # lineax's tolerances are per entry: a probe's zeros need the absolute one. An error
    # needs a few digits: these moved the errors by 2e-7 relative against rtol 1e-8,
    # far below the probing's own (about 1e-2), in two thirds of the iterations. The
    # absolute one is at least 1e4 eps: rounding leaves each entry of the residual about
    # eps |J^T J| |x|, and a weakly determined scalar's probe (|x| about 2e3 in float32's
    # test) kept float32's above 1e-6 until conjugate gradients broke down.
    eps = float(jnp.finfo(jax.tree.leaves(structure)[0].dtype).eps)
    cg = lx.CG(rtol=1e-4, atol=max(1e-6, 1e4 * eps), max_steps=max_steps)

    def one(b):
        sol = lx.linear_solve(op, b, cg, throw=False)
        ok = (sol.result == lx.RESULTS.successful) & jnp.all(
            jnp.asarray([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(sol.value)])
        )
        return sol.value, sol.stats["num_steps"], ok

    return jax.lax.map(one, probes, batch_size=at_once)


@solve_jit
def _probe_solves(problem: _Problem, y, probes, at_once: int, max_steps: int):
    """``(J^T J)^-1 b`` at `y` for every probe `b` on J^T J's own products."""
    return _cg_solves(_normal(problem, y), jax.eval_shape(lambda: y), probes, at_once, max_steps)


@solve_jit
def _stencil_solves(stencil: _stencil.Stencil, structure, probes, at_once: int, max_steps: int):
    """``(J^T J)^-1 b`` for every probe `b` on J^T J's stencil (the free values of
    `structure`, `jax.ShapeDtypeStruct`s)."""
    return _cg_solves(stencil, structure, probes, at_once, max_steps)


@solve_jit
def _products(problem: _Problem, y, vectors):
    """J^T J at `y` applied to each of `vectors` (stacked)."""
    return jax.lax.map(_normal(problem, y), vectors)


def _assembled(problem: _Problem, y, blocks, entries):
    """J^T J at `y` as a stencil (`fitting._stencil`) at the first of `_STENCIL_REACHES`
    that reproduces it, or None."""
    return _first_stencil(problem, y, blocks, entries, lambda stacked: _products(problem, y, stacked))


def _first_stencil(problem: _Problem, y, blocks, entries, products):
    """The stencil of the matrix whose `products` (of stacked vectors of `y`'s
    structure) are given, at the first of `_STENCIL_REACHES` that reproduces them, or None."""
    wrap = {k: dict(problem.wrap)[k[0]] for k in problem.maps}

    def on_host(stacked):
        return {k: _host(v) for k, v in products(stacked).items()}

    for reach in _STENCIL_REACHES:
        stencil = _stencil.assemble(on_host, y, blocks, entries, wrap, reach)
        if stencil is not None:
            return stencil
    return None


def _layout(problem: _Problem, y):
    """Per texture every flat entry's row, column and channel; the blocks a probe covers
    one colour class of (see `_standard_errors`); each scalar coefficient's entries."""
    where = {}
    for k in problem.maps:
        shape = y[k].shape
        i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        ch = np.zeros(shape[:2], int)
        if len(shape) == 3:
            i, j = (np.repeat(x[..., None], shape[2], -1) for x in (i, j))
            ch = np.broadcast_to(np.arange(shape[2]), shape)
        where[k] = (i.reshape(-1), j.reshape(-1), np.asarray(ch).reshape(-1))
    blocks = (
        [(k, None) for k in problem.maps]
        if len(problem.maps) == 1
        else [(k, c) for k in problem.maps for c in range(y[k].shape[2] if y[k].ndim == 3 else 1)]
    )
    entries = [(k, idx) for k in problem.free if k not in problem.maps for idx in np.ndindex(y[k].shape)]
    return where, blocks, entries


def _inverse(problem: _Problem, y, blocks, entries):
    """A function of stacked probes `b` giving ``(J^T J)^-1 b`` at `y` (with each solve's
    iterations and whether it converged): on J^T J's stencil where one reproduces it,
    else on its own products."""
    stencil = _assembled(problem, y, blocks, entries)
    if stencil is None:
        return lambda stacked: _probe_solves(problem, y, stacked, _PROBES_AT_ONCE, _CG_STEPS)
    structure = {k: jax.ShapeDtypeStruct(np.shape(v), v.dtype) for k, v in y.items()}
    return lambda stacked: _stencil_solves(stencil, structure, stacked, _PROBES_AT_ONCE, _CG_STEPS)


@once_jit
def _gradient(problem: _Problem, y):
    """J^T r at `y` (scaled variables), stacked as one probe."""
    r, vjp_fn = jax.vjp(problem.residual, y)
    (g,) = vjp_fn(r)
    return jax.tree.map(lambda v: v[None], g)


def _remaining(problem: _Problem, y, sigma: float, solve) -> tuple[float, int]:
    """How far, at most, any fitted value (or combination) lies from the Gauss-Newton
    minimum the derivatives at `y` point to, in standard errors of noise `sigma`:
    ``sqrt(g^T C g) / sigma``, g = J^T r, C = (J^T J)^-1 by `solve` (`_inverse`). The
    step is ``dx = -C g`` and a combination's standard error ``sigma sqrt(u^T C u)``,
    so ``|u^T dx|`` is at most that many of them (Cauchy-Schwarz in J^T J's norm).

    Values on a bound (a texel of ci at 0 or 1: the minimum lies beyond it) are held:
    their entries of g are left out, which leaves a bound on the step of the others
    (C's block of them is at least the inverse of J^T J's). 0 where the step is below
    the values' rounding (``1e3 eps`` of each, as `fit`'s report): a noise-free fit's
    step and its noise level are both rounding. NaN where the solve did not converge.
    Returns ``(bound, how many values were held on a bound)``."""
    p = problem.physical(problem.host_unscale(y), np)
    free, held = {}, 0
    for k in y:
        v = _host(p[k])
        lower, upper = bound_sides(v.reshape(-1), np.full(v.size, k[1]), jax.tree.leaves(y)[0].dtype)
        fitted = _host(problem.mask[k]) > 0
        on = (lower | upper).reshape(v.shape) & fitted
        free[k], held = fitted & ~on, held + int(np.sum(on))
    g = {k: np.where(free[k][None], _host(v), 0) for k, v in _gradient(problem, y).items()}
    dx, _, ok = solve(jax.device_put(g))
    dx = {k: _host(v) for k, v in dx.items()}
    if not bool(np.all(_host(ok))) or not sigma > 0:
        return float("nan"), held
    eps = float(np.finfo(np.dtype(jax.tree.leaves(y)[0].dtype)).eps)
    resolved = any(
        bool(np.any(np.abs(dx[k][0]) > 1e3 * eps * np.maximum(np.abs(_host(y[k])), _host(problem.scale[k]))))
        for k in y
    )
    if not resolved:
        return 0.0, held
    quad = sum(float(np.sum((g[k] * dx[k]).astype(np.float64))) for k in g)
    return math.sqrt(max(quad, 0.0)) / sigma, held


#: Random sign vectors that estimate the smoothness prior's share (`_prior_share`).
_PRIOR_PROBES = 32


@solve_jit
def _prior_probes(problem: _Problem, y, z):
    """``J_p^T z`` for each row of `z` (stacked), J_p the prior's rows of J at `y`."""
    _, vjp_fn = jax.vjp(lambda v: problem.prior(problem.unscale(v)), y)
    return jax.vmap(lambda row: vjp_fn(row)[0])(z)


@solve_jit
def _prior_norms(problem: _Problem, y, vectors):
    """``|J_p v|^2`` for each of `vectors` (stacked)."""
    _, jvp_fn = jax.linearize(lambda v: problem.prior(problem.unscale(v)), y)
    return jax.vmap(lambda v: jnp.sum(jvp_fn(v) ** 2))(vectors)


def _prior_share(problem: _Problem, y, solve):
    """The degrees of freedom the smoothness prior gives back to the residual:
    ``tr((C A)^2)``, C = (J^T J)^-1 and A = J_p^T J_p the prior's part of J^T J.

    The residual of a fit with P values and a prior has ``E|r|^2 = sigma^2 (m - P +
    tr((C A)^2))`` (m data values; a value the prior alone sets takes none, one the
    data alone sets a whole one). Estimated as the mean of ``|J_p C J_p^T z|^2`` over
    `_PRIOR_PROBES` random sign vectors z (Hutchinson's estimator of the trace of
    ``(J_p C J_p^T)^2``, whose eigenvalues lie in [0, 1]: for a trace t its standard
    error is at most sqrt(2 t / 32)).
    Returns ``(estimate, whether every solve converged)``."""
    rows = jax.eval_shape(lambda: problem.prior(problem.unscale(y)))
    z = np.random.default_rng(0).choice(np.array([-1.0, 1.0]), size=(_PRIOR_PROBES,) + rows.shape)
    values, _, ok = solve(_prior_probes(problem, y, jax.device_put(np.asarray(z, rows.dtype))))
    if not bool(np.all(_host(ok))):
        return float("nan"), False
    return float(np.mean(_host(_prior_norms(problem, y, values)).astype(np.float64))), True


def _standard_errors(problem: _Problem, y, theta, sigma, spacing, layout, solve):
    """Standard errors of the free values at `y` (scaled variables): the diagonal of
    ``sigma^2 (J^T J)^-1`` by probing (see the module's docstring), its solves by
    `solve` (`_inverse`) on the probes of `layout` (`_layout`). Returns ``(per
    texture, per scalar, probing error, CG iterations, weakly determined values,
    (probes whose solve did not converge, probes, fitted values left without an
    error))``. An error is NaN where its class's solve did not converge, and every one
    where a free scalar's did (its column of the inverse enters every error).

    A probe is one colour class (texels `spacing` apart) of one block: a whole texture
    where it is the only free one (its channels couple only through the free scalars,
    whose part is removed exactly), else each texture's channels apart (a ci texel and
    the cs texel at the same place see the same pixels: their entry of the inverse is
    large)."""
    free, maps, mask, scale = problem.free, problem.maps, problem.mask, problem.scale
    where, blocks, entries = layout
    scalars = [k for k in free if k not in maps]
    zeros = {k: np.zeros(y[k].shape, np.asarray(y[k]).dtype) for k in free}

    def in_block(k, c):
        return np.ones(where[k][0].shape, bool) if c is None else where[k][2] == c

    probes, index = [], {}
    for bk, (k, c) in enumerate(blocks):
        i, j, _ = where[k]
        for a in range(spacing):
            for b in range(spacing):
                v = dict(zeros)
                sel = in_block(k, c) & (i % spacing == a) & (j % spacing == b)
                v[k] = sel.reshape(y[k].shape).astype(zeros[k].dtype)
                index[(bk, a, b)] = len(probes)
                probes.append(v)
    # One probe an entry of each scalar coefficient (an RGB ci has three).
    for k, idx in entries:
        unit = np.zeros(y[k].shape, zeros[k].dtype)
        unit[idx] = 1.0
        probes.append({**zeros, k: unit})
    stacked = jax.device_put({k: np.stack([pr[k] for pr in probes]) for k in free})
    values, counts, ok = solve(stacked)
    x = {k: _host(v) for k, v in values.items()}
    cg_steps = int(np.max(_host(counts)))
    ok = _host(ok)
    failed = int(np.sum(~ok))
    n_cls = len(blocks) * spacing * spacing
    if not ok[n_cls:].all():  # an unconverged solve's column is not the inverse's: no error is given
        nan = {k: np.full(np.shape(y[k]), np.nan) for k in free}
        n_values = sum(int(np.sum(_host(mask[k]) > 0)) for k in free)
        return (
            {k: nan[k] for k in maps}, {k: nan[k] for k in scalars}, float("nan"), cg_steps, 0,
            (failed, len(probes), n_values),
        )
    # The scalars' columns of the inverse: at the texels (X_t) and at the scalars (their block).
    xt = (
        {k: np.stack([x[k][n_cls + s].reshape(-1) for s in range(len(entries))], -1) for k in maps}
        if scalars
        else {}
    )
    s_inv = (
        np.linalg.inv(np.array([[float(x[j][n_cls + s][jdx]) for j, jdx in entries] for s in range(len(entries))]))
        if scalars
        else None
    )

    # Each class solve read at its block, less the low-rank part's sum over the class
    # (``(L 1_C)_e``, removed once here for both spacings).
    parts = []
    for bk, (k, c) in enumerate(blocks):
        i, j, _ = where[k]
        mine = in_block(k, c)
        for a in range(spacing):
            for b in range(spacing):
                n = index[(bk, a, b)]
                sol = x[k][n].reshape(-1) if ok[n] else np.full(where[k][0].shape, np.nan)
                if scalars:
                    cls = mine & (i % spacing == a) & (j % spacing == b)
                    sol = sol - xt[k] @ (s_inv @ xt[k][cls].sum(axis=0))  # X_t^T 1_C
                parts.append((k, mine, a, b, sol))

    def diagonal(space):
        """Per texture (flat), the probing estimate at spacing `space` (a divisor of
        `spacing`: its classes are unions of the solved ones)."""
        out = {k: np.zeros(where[k][0].shape) for k in maps}
        for k, mine, a, b, sol in parts:
            i, j, _ = where[k]
            here = mine & (i % space == a % space) & (j % space == b % space)
            out[k] = np.where(here, out[k] + sol, out[k])
        if scalars:  # the low-rank part's diagonal, exactly
            for k in maps:
                out[k] = out[k] + np.einsum("ei,ij,ej->e", xt[k], s_inv, xt[k])
        return out

    fine, coarse = diagonal(spacing), diagonal(spacing // 2)
    se_tex, worst, weak, missing = {}, 0.0, 0, 0
    for k in maps:
        sc = _host(scale[k]).reshape(-1)
        fitted = _host(mask[k]).reshape(-1) > 0
        missing += int(np.sum(fitted & np.isnan(fine[k])))
        # In the scaled variables an entry alone would have a variance of about 1.
        weak += int(np.sum(fitted & (fine[k] > WEAK)))
        var = np.maximum(fine[k], 0) / sc**2
        var_c = np.maximum(coarse[k], 0) / sc**2
        se = sigma * np.sqrt(var)
        if k[1] == "es":
            se = se * np.exp(_host(theta[k])).reshape(-1)
        se_tex[k] = se.reshape(y[k].shape)
        both = fitted & (var > 0) & np.isfinite(var_c)  # (a coarse class holds a fine one unsolved)
        if both.any():
            worst = max(worst, float(np.max(np.abs(np.sqrt(var_c[both] / var[both]) - 1))))
    se_val = {k: np.zeros(y[k].shape) for k in scalars}
    for s, (k, idx) in enumerate(entries):
        var = float(x[k][n_cls + s][idx]) / float(np.asarray(_host(scale[k]))[idx]) ** 2
        se = sigma * math.sqrt(max(var, 0.0))
        se_val[k][idx] = se * float(np.exp(np.asarray(_host(theta[k]))[idx])) if k[1] == "es" else se
    return se_tex, se_val, worst, cg_steps, weak, (failed, len(probes), missing)
