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

import jax
import jax.numpy as jnp
import numpy as np

import difftrace as dt

__all__ = ["Layout", "make_layout", "KINDS"]

KINDS = ("ci", "cs", "es")

#: The range of es a fit can reach (a fit that ends on either end reports it).
ES_RANGE = (1e-30, 1e30)
_LOG_ES = (float(np.log(ES_RANGE[0])), float(np.log(ES_RANGE[1])))
_SIZE = {"ci": 3, "cs": 1, "es": 1}


def reflect(u):
    """The triangle wave onto [0, 1]: identity on [0, 1], mirrored outside."""
    return jnp.abs(jnp.mod(u + 1, 2) - 1)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which (object, kind) pairs are free, in θ order (static, hashable).

    `entries[i] = (object index, kind, offset into θ)`.
    """

    n_objects: int
    entries: tuple[tuple[int, str, int], ...]

    @property
    def size(self) -> int:
        return sum(_SIZE[k] for _, k, _ in self.entries)

    def names(self) -> list[str]:
        """One name per element of θ, e.g. ``objects[1].ci[2]``."""
        out = []
        for o, k, _ in self.entries:
            if k == "ci":
                out += [f"objects[{o}].ci[{c}]" for c in range(3)]
            else:
                out.append(f"objects[{o}].{k}")
        return out

    def kinds(self) -> list[str]:
        out = []
        for _, k, _ in self.entries:
            out += [k] * _SIZE[k]
        return out

    def objects(self) -> np.ndarray:
        out = []
        for o, k, _ in self.entries:
            out += [o] * _SIZE[k]
        return np.array(out, int)

    def to_physical(self, theta):
        """θ -> physical values (same order): reflected ci, cs; exp of clipped log es."""
        kinds = self.kinds()
        is_es = np.array([k == "es" for k in kinds])
        log_es = jnp.clip(theta, *_LOG_ES)
        return jnp.where(is_es, jnp.exp(jnp.where(is_es, log_es, 0.0)), reflect(theta))

    def from_physical(self, p):
        kinds = self.kinds()
        is_es = np.array([k == "es" for k in kinds])
        p = jnp.asarray(p)
        return jnp.where(is_es, jnp.log(jnp.clip(jnp.where(is_es, p, 1.0), *ES_RANGE)), p)

    def _index(self):
        """Where each θ element sits in ``concat(ci.T.ravel(), cs, es)`` of per-object
        tables (numpy, static): one gather reads, one scatter writes every entry."""
        n = self.n_objects
        out = []
        for o, k, _ in self.entries:
            out += [3 * o, 3 * o + 1, 3 * o + 2] if k == "ci" else [(3 if k == "cs" else 4) * n + o]
        return np.array(out, np.int32)

    def vector(self, ci, cs, es):
        """The free entries (θ order) of per-object tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)``."""
        return jnp.concatenate([ci.T.reshape(-1), cs, es])[self._index()]

    def read(self, scene: dt.Scene):
        """The physical values of the free parameters in `scene`."""
        return self.vector(*scene_tables(scene))

    def tables(self, p, scene: dt.Scene):
        """Material tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)`` with the free entries
        taken from the physical vector `p` and the rest from `scene`."""
        n = self.n_objects
        ci, cs, es = scene_tables(scene)
        flat = jnp.concatenate([ci.T.reshape(-1), cs, es]).at[self._index()].set(jnp.asarray(p, ci.dtype))
        return flat[: 3 * n].reshape(n, 3).T, flat[3 * n : 4 * n], flat[4 * n :]

    def apply(self, p, scene: dt.Scene) -> dt.Scene:
        """`scene` with the free materials set from the physical vector `p`."""
        ci, cs, es = self.tables(p, scene)
        if not any(isinstance(x, jax.core.Tracer) for x in (ci, cs, es)):
            # Outside a trace, slice on the host: 3 device operations per object cost
            # 2 ms each (64 spheres: 130 ms for a report).
            ci, cs, es = np.asarray(ci), np.asarray(cs), np.asarray(es)
        mats = [dt.Material(ci[:, i], cs[i], es[i]) for i in range(len(scene.objects))]
        return scene.with_materials(mats)


def scene_tables(scene: dt.Scene):
    """The scene's materials as tables ``ci (3, o)``, ``cs (o,)``, ``es (o,)``."""
    mats = [o.material for o in scene.objects]
    return (
        jnp.stack([m.ci for m in mats], axis=-1),
        jnp.stack([m.cs for m in mats]),
        jnp.stack([m.es for m in mats]),
    )


def make_layout(scene: dt.Scene, free) -> Layout:
    """Build a `Layout` from a free-parameter spec.

    `free` is a sequence of kinds applied to every object (``("ci", "cs", "es")``, the
    default), or a dict ``{object index: kinds}``; a string ``"ci,es"`` is split on commas.
    """
    n = len(scene.objects)
    if isinstance(free, str):
        free = [f.strip() for f in free.split(",") if f.strip()]
    if isinstance(free, dict):
        spec = {}
        for o, kinds in free.items():
            if not isinstance(o, (int, np.integer)) or not 0 <= o < n:
                raise ValueError(f"free: object index must be in [0, {n}), got {o!r}")
            spec[int(o)] = [kinds] if isinstance(kinds, str) else list(kinds)
    else:
        spec = {o: list(free) for o in range(n)}
    entries, off = [], 0
    for o in sorted(spec):
        for k in KINDS:
            if k in spec[o]:
                entries.append((o, k, off))
                off += _SIZE[k]
        for k in spec[o]:
            if k not in KINDS:
                raise ValueError(f"free: unknown parameter kind {k!r} for objects[{o}] (use ci, cs, es)")
    if not entries:
        raise ValueError("free: no parameter is free")
    return Layout(n, tuple(entries))
