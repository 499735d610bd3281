"""Which parameters are free, and the map between the solver's vector and the scene.

The solver works on an unconstrained vector θ. Coefficients in [0, 1] (each channel of
ci, and cs) are reached through a reflection (triangle wave) ``p = |((u + 1) mod 2) - 1|``:
it is the identity inside [0, 1], folds an overshoot back into the box instead of
saturating, and reaches a bound at a finite u with slope ±1, so a truth on a bound
(ci = (1, 0, 0), cs = 0) is reached without the vanishing gradient of a sigmoid. The
exponent is ``es = exp(v)`` with v clipped to ``log ES_RANGE`` = log [1e-30, 1e30]:
positive by construction, and finite (in float32 too) where the image does not
constrain it: a noisy target whose highlight is lost in the noise drove an unclipped es
to inf, and NaN, in 6 steps. The range is far outside any material's so that it never
binds on the way: a narrower one ([1e-2, 1e6]) changed which minimum LM from a poor
guess ended in (its path passes through es < 0.01), and a reflection sent steps past
the top back to es ~ 1e3. A fit that ends on an end of the range is reported.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import difftrace as dt
from difftrace._validate import is_concrete

__all__ = ["Layout", "make_layout", "KINDS", "LIGHTING"]

KINDS = ("ci", "cs", "es")
#: Lighting parameters a fit may free besides the materials.
LIGHTING = ("intensity", "ambient")

#: The range of es a fit can reach (a fit that ends on either end reports it).
ES_RANGE = (1e-30, 1e30)
#: A ci or cs within this of 0 or 1 (a light's intensity within this fraction of the
#: largest value of 0) is on its bound.
BOUND_TOL = 1e-7


def bound_tol(dtype) -> float:
    """`BOUND_TOL`, or 4 rounding steps of 1 in `dtype` where those are coarser: `reflect`
    maps θ to [0, 1] through ``u + 1``, so that near 0 a value moves in steps of half a
    step of 1 (a float32 solve ended a cs meant for 0 at 1.19e-7, two such steps)."""
    return max(BOUND_TOL, 4 * float(np.finfo(dtype).eps))


def bound_sides(p, kinds, dtype=None):
    """Which parameters sit on their lower and which on their upper bound: ``(lower,
    upper)`` boolean arrays (jit-able; `kinds` as `Layout.kinds()`; `dtype`: the solve's,
    where `p` is a copy in another, see `bound_tol`)."""
    lo, hi = ES_RANGE
    tol = bound_tol(p.dtype if dtype is None else dtype)
    kinds = np.asarray(kinds)
    unit = (kinds == "ci") | (kinds == "cs")
    light = (kinds == "intensity") | (kinds == "ambient")
    es = kinds == "es"
    xp = np if isinstance(p, np.ndarray) else jnp  # numpy values: no device programs
    top = xp.maximum(1.0, xp.max(p, initial=-np.inf))
    lower = (unit & (p <= tol)) | (es & (p <= lo * (1 + 1e-5))) | (light & (p <= tol * top))
    upper = (unit & (p >= 1 - tol)) | (es & (p >= hi * (1 - 1e-5)))
    return lower, upper
_LOG_ES = (float(np.log(ES_RANGE[0])), float(np.log(ES_RANGE[1])))
_SIZE = {"ci": 3, "cs": 1, "es": 1}


def _with_slope(slope):
    """Decorator: the function with derivative ``slope(u) * du`` (`slope` gives +1, -1
    or 0 per element; 0 times any tangent is 0), chosen at its corners, where JAX's own
    derivative is not what the solve needs."""

    def wrap(fn):
        fn = jax.custom_jvp(fn)

        @fn.defjvp
        def _jvp(primals, tangents):
            (u,), (du,) = primals, tangents
            s = slope(u).astype(du.dtype)
            return fn(u), jnp.where(s == 0, jnp.zeros_like(du), s * du)

        return fn

    return wrap


@_with_slope(lambda u: jnp.where(jnp.mod(u, 2) <= 1, 1, -1))
def reflect(u):
    """The triangle wave onto [0, 1]: identity on [0, 1], mirrored outside. Its slope is
    ±1 everywhere, at the corners too: +1 on all of [0, 1], ends included (JAX's own
    derivative of ``|x|`` at 0 is 0, which would hold a parameter on 0 for good)."""
    return jnp.abs(jnp.mod(u + 1, 2) - 1)


@_with_slope(lambda u: jnp.where((u >= 0) & (u <= 1), 1, 0))
def clip_unit(u):
    """`u` clipped to [0, 1], with slope 1 on [0, 1], its ends included, and 0 beyond: a
    value that crosses a bound stays on it, flat, where the reflection's corner would
    turn it back (a texture fit's texels, `fitting._texture._solve_in_bounds`)."""
    return jnp.clip(u, 0, 1)


@_with_slope(lambda u: jnp.where(u >= 0, 1, -1))
def _magnitude(u):
    """``|u|`` with slope +1 at 0 (into the box ``u >= 0``)."""
    return jnp.abs(u)


@_with_slope(lambda v: jnp.where((v >= _LOG_ES[0]) & (v <= _LOG_ES[1]), 1, 0))
def _clip_log_es(v):
    """`v` clipped to ``log ES_RANGE``, with slope 1 on the range, its ends included."""
    return jnp.clip(v, *_LOG_ES)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which parameters are free, in θ order (static, hashable).

    `entries[i] = (object index, kind, offset into θ)` for the materials; then, after
    them in θ, the RGB intensity of each light in `lights` and, if `ambient`, the
    ambient light (the *lighting* parameters: they touch every object's pixels).
    """

    n_objects: int
    entries: tuple[tuple[int, str, int], ...]
    n_lights: int = 0
    lights: tuple[int, ...] = ()
    ambient: bool = False

    @property
    def n_materials(self) -> int:
        """How many elements of θ are material coefficients (they come first)."""
        return sum(_SIZE[k] for _, k, _ in self.entries)

    @property
    def size(self) -> int:
        return self.n_materials + 3 * len(self.lights) + 3 * self.ambient

    @property
    def has_lighting(self) -> bool:
        """Whether a light intensity or the ambient light is free."""
        return bool(self.lights) or self.ambient

    def names(self) -> list[str]:
        """One name per element of θ, e.g. ``objects[1].ci[2]``, ``lights[0].intensity[1]``."""
        out = []
        for o, k, _ in self.entries:
            if k == "ci":
                out += [f"objects[{o}].ci[{c}]" for c in range(3)]
            else:
                out.append(f"objects[{o}].{k}")
        for j in self.lights:
            out += [f"lights[{j}].intensity[{c}]" for c in range(3)]
        if self.ambient:
            out += [f"ambient[{c}]" for c in range(3)]
        return out

    def kinds(self) -> list[str]:
        out = []
        for _, k, _ in self.entries:
            out += [k] * _SIZE[k]
        return out + ["intensity"] * (3 * len(self.lights)) + ["ambient"] * (3 * self.ambient)

    def objects(self) -> np.ndarray:
        """Each θ element's object (-1 for the lighting parameters)."""
        out = []
        for o, k, _ in self.entries:
            out += [o] * _SIZE[k]
        return np.array(out + [-1] * (self.size - self.n_materials), int)

    def to_physical(self, theta):
        """θ -> physical values (same order): reflected ci, cs; exp of clipped log es;
        |u| for intensities and the ambient light (>= 0, reaching 0 with slope ±1)."""
        kinds = np.array(self.kinds())
        is_es = kinds == "es"
        is_light = (kinds == "intensity") | (kinds == "ambient")
        log_es = _clip_log_es(theta)
        unit = jnp.where(is_light, _magnitude(theta), reflect(theta))
        return jnp.where(is_es, jnp.exp(jnp.where(is_es, log_es, 0.0)), unit)

    def box(self):
        """The bounds of θ that a structured solve keeps to, ``(lo, hi)`` (numpy, θ
        order; `fitting._solvers.StructuredGaussNewton`): [0, 1] for ci, 1 above cs (0
        below it too where its object's es is not free), and ``log ES_RANGE`` around
        log es. A parameter whose minimum lies beyond one of them ends exactly on it.
        The other lower bounds of 0 (a cs whose es is free, a light intensity, the
        ambient light) are left to the reflection and ``|u|``, which fold a step that
        crosses 0 back: there other parameters lose their effect on the image (at
        cs = 0, es), so a cs held on 0 while its es is far off (the highlight in the
        wrong place makes every cs > 0 worse) would hold es too, for good;
        Gauss-Newton from a guess ended there on three_spheres (cost 0.0121 at
        256x256, against 1e-28)."""
        kinds = np.array(self.kinds())
        unit = (kinds == "ci") | (kinds == "cs")
        es = kinds == "es"
        with_es = np.isin(self.objects(), [o for o, k, _ in self.entries if k == "es"])
        floor = (kinds == "ci") | ((kinds == "cs") & ~with_es)  # nothing else lost at 0
        lo = np.where(es, _LOG_ES[0], np.where(floor, 0.0, -np.inf))
        hi = np.where(unit, 1.0, np.where(es, _LOG_ES[1], np.inf))
        return lo, hi

    def from_physical(self, p):
        is_es = np.array([k == "es" for k in self.kinds()])
        p = jnp.asarray(p)
        return jnp.where(is_es, jnp.log(jnp.clip(jnp.where(is_es, p, 1.0), *ES_RANGE)), p)

    def _index(self):
        """Where each θ element sits in the flat vector of every parameter
        ``concat(ci.T.ravel(), cs, es, intensity.T.ravel(), ambient)`` (numpy, static):
        one gather reads, one scatter writes every entry."""
        n = self.n_objects
        out = []
        for o, k, _ in self.entries:
            out += [3 * o, 3 * o + 1, 3 * o + 2] if k == "ci" else [(3 if k == "cs" else 4) * n + o]
        for j in self.lights:
            out += [5 * n + 3 * j + c for c in range(3)]
        if self.ambient:
            out += [5 * n + 3 * self.n_lights + c for c in range(3)]
        return np.array(out, np.int32)

    def vector(self, ci, cs, es, intensity, ambient):
        """The free entries (θ order) of the tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)``,
        ``intensity (3, k)``, ``ambient (3,)``."""
        return _flat(ci, cs, es, intensity, ambient)[self._index()]

    def read(self, scene: dt.Scene):
        """The physical values of the free parameters in `scene`."""
        return _read(self, scene)

    def tables(self, p, scene: dt.Scene):
        """``(ci (3, o), cs (o,), es (o,), intensity (3, k), ambient (3,))`` with the free
        entries taken from the physical vector `p` and the rest from `scene`."""
        flat = _flat(*scene_tables(scene), *lighting_tables(scene))
        return self._split(self._placed(flat, jnp.asarray(p, flat.dtype)))

    def _placed(self, flat, p):
        """`flat` with the θ-order entries `p` written at `_index` (a gather from ``p``
        and a select, not a scatter: XLA's CPU backend compiles each scatter into a loop
        of its own)."""
        index = self._index()
        source = np.full(flat.shape[0], len(index), np.int32)  # where each flat entry comes from
        source[index] = np.arange(len(index), dtype=np.int32)
        taken = jnp.concatenate([p, jnp.zeros((1,), p.dtype)])[source]
        return jnp.where(source < len(index), taken, flat)

    def _split(self, flat):
        """The tables of `tables` from the flat vector of every parameter (`_index`)."""
        n, k = self.n_objects, self.n_lights
        ci, cs, es = flat[: 3 * n].reshape(n, 3).T, flat[3 * n : 4 * n], flat[4 * n : 5 * n]
        return ci, cs, es, flat[5 * n : 5 * n + 3 * k].reshape(k, 3).T, flat[5 * n + 3 * k :]

    def apply(self, p, scene: dt.Scene) -> dt.Scene:
        """`scene` with the free materials set from the physical vector `p`."""
        if is_concrete((p, scene)):
            return _apply_host(self, np.asarray(p), scene)
        return _apply(self, jnp.asarray(p), scene)


# `read` and `apply` are each one compiled program (inlined where they are called under
# a trace): called eagerly, each of their slices and stacks would compile a program of its own.
@eqx.filter_jit
def _read(layout: Layout, scene: dt.Scene):
    return layout.vector(*scene_tables(scene), *lighting_tables(scene))


@eqx.filter_jit
def _apply(layout: Layout, p, scene: dt.Scene) -> dt.Scene:
    return _with_tables(layout, scene, layout.tables(p, scene))


def _apply_host(layout: Layout, p: np.ndarray, scene: dt.Scene) -> dt.Scene:
    """`_apply` on the host (the same scene, leaves and dtypes, with no compiled program:
    a fit's fitted scene is made once, from concrete numbers)."""
    flat = _flat(*scene_tables(scene, np), *lighting_tables(scene, np), xp=np)
    flat[layout._index()] = p
    return _with_tables(layout, scene, layout._split(flat), put=jax.device_put)


def _with_tables(layout: Layout, scene: dt.Scene, tables, put=lambda x: x) -> dt.Scene:
    """`scene` with every material, and the free lighting, read from `tables` (as
    `Layout.tables` gives them), each value through `put`."""
    ci, cs, es, intensity, ambient = tables
    out = scene.with_materials([dt.Material(put(ci[:, i]), put(cs[i]), put(es[i])) for i in range(len(scene.objects))])
    if layout.lights:
        out = eqx.tree_at(lambda s: [s.lights[j].intensity for j in layout.lights], out,
                          [put(intensity[:, j]) for j in layout.lights])
    if layout.ambient:
        out = eqx.tree_at(lambda s: s.ambient, out, put(ambient))
    return out


def scene_tables(scene: dt.Scene, xp=jnp):
    """The scene's materials as tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)`` (`xp`:
    ``jax.numpy``, or ``numpy`` for host copies)."""
    mats = [o.material for o in scene.objects]
    return (
        xp.stack([m.ci for m in mats], axis=-1),
        xp.stack([m.cs for m in mats]),
        xp.stack([m.es for m in mats]),
    )


def lighting_tables(scene: dt.Scene, xp=jnp):
    """The scene's light intensities ``(3, k)`` and ambient light ``(3,)``."""
    k = len(scene.lights)
    dtype = scene.ambient.dtype
    intensity = (
        xp.stack([light.intensity for light in scene.lights], axis=-1) if k else xp.zeros((3, 0), dtype)
    )
    return intensity, xp.asarray(scene.ambient)


def _flat(ci, cs, es, intensity, ambient, xp=jnp):
    return xp.concatenate([ci.T.reshape(-1), cs, es, intensity.T.reshape(-1), ambient])


def make_layout(scene: dt.Scene, free) -> Layout:
    """Build a `Layout` from a free-parameter spec.

    `free` is a sequence of kinds: material kinds (ci, cs, es) apply to every object,
    "intensity" frees every light's RGB intensity and "ambient" the ambient light;
    or a dict ``{object index: kinds}``, with optional keys ``"intensity"`` (True, or
    a list of light indices) and ``"ambient"`` (True). A string ``"ci,es"`` is split on
    commas.
    """
    n, k = len(scene.objects), len(scene.lights)
    for i, o in enumerate(scene.objects):
        if o.material.textures:
            raise ValueError(
                f"objects[{i}].material.{o.material.textures[0]} is a texture: fit textures, or other "
                "objects with a textured one held, with fitting.fit_texture (object=..., free=...; fit, "
                "fit_batch and fit_joint fit one value per coefficient)"
            )
    if isinstance(free, str):
        free = [f.strip() for f in free.split(",") if f.strip()]
    lights, ambient = [], False
    if isinstance(free, dict):
        spec = {}
        for o, kinds in free.items():
            if o == "intensity":
                lights = list(range(k)) if kinds is True else list(kinds)
                continue
            if o == "ambient":
                ambient = bool(kinds)
                continue
            if not isinstance(o, (int, np.integer)) or not 0 <= o < n:
                raise ValueError(
                    f"free: object index must be in [0, {n}) (or the key 'intensity' or 'ambient'), got {o!r}"
                )
            spec[int(o)] = [kinds] if isinstance(kinds, str) else list(kinds)
    else:
        free = list(free)
        lights = list(range(k)) if "intensity" in free else []
        ambient = "ambient" in free
        mats = [f for f in free if f not in LIGHTING]
        spec = {o: mats for o in range(n)} if mats else {}
    for j in lights:
        if not isinstance(j, (int, np.integer)) or not 0 <= j < k:
            raise ValueError(f"free: light index must be in [0, {k}), got {j!r}")
    entries, off = [], 0
    for o in sorted(spec):
        for kind in KINDS:
            if kind in spec[o]:
                entries.append((o, kind, off))
                off += _SIZE[kind]
        for kind in spec[o]:
            if kind not in KINDS:
                raise ValueError(
                    f"free: unknown parameter kind {kind!r} for objects[{o}] (use ci, cs, es; "
                    "'intensity' and 'ambient' are the lights')"
                )
    if not entries and not lights and not ambient:
        raise ValueError("free: no parameter is free")
    return Layout(n, tuple(entries), k, tuple(sorted({int(j) for j in lights})), ambient)
