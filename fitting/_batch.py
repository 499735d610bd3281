"""Many fits at once (`fit_batch`) and one fit over several images (`fit_joint`).

Both stand on a *stacked* problem: every member's compacted G-buffer and target (hit
samples in the blocked layout of `fitting._residual.compact`: chunks of rows, each
owned by one object, its owner an array entry) padded with empty chunks to one number
of chunks. Padding rows have weight 0 (they add nothing to any sum), so the structured
Jacobian of `fitting._jacobian` applies unchanged to each member.

- `fit_batch`: independent fits, one compiled program per device. "vmap" mode: each
  member runs its own `StructuredGaussNewton` loop under `jax.vmap`; a member that has
  stopped keeps its state (the batched while-loop's select) while the others go on, and
  the solver's step has no branches (acceptance is a select of cheap n x n values), so
  each member's answer is its own single fit's; rounds of 8 steps with repacking keep
  stragglers from holding a chunk. "map" mode: `jax.lax.map`, one member after another,
  each for exactly its own steps. Chunks go round-robin to the devices of a
  `jax.sharding.Mesh` of local devices, one program per device, no cross-device traffic.
- `fit_joint`: one set of materials seen in several images (other lights, other
  views): the loss, gradient and J^T J are sums over the views of the per-view ones.
"""

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh

import difftrace as dt

from . import _jacobian, _report, _varpro
from ._compile import CompileCache
from ._fit import STARTS, _interior, _unless_encoded, goodness_of, polish, profiled, tolerances
from ._goodness import encoded_warning, view_levels
from ._options import check_options, per_member_noise
from ._params import make_layout
from ._residual import CHUNK, Compact, Problem, compact_rows, take_rows
from ._result import FitResult
from ._solvers import StructuredGaussNewton, box, judge, make_solver
from ._target import Target, load_target, make_target, rms_scale

__all__ = ["fit_batch", "fit_joint", "BatchResult", "stack_problems"]

_BATCH_SOLVERS = ("lm", "gn", "dogleg")
_ROUND = 8  # solver steps per round of a vmapped batch
# On this 2-core CPU, vmapped members beat a loop of fits 1.6x at 64x64 (~4k hit samples)
# and lost 1.6x at 256x256 (~50k), where mapped members ran at the loop's speed.
_MAP_ABOVE = 16384


def _as_members(scenes, targets):
    """(list of scenes, list of targets) of one length, checked."""
    if isinstance(targets, (np.ndarray, jax.Array)) and np.ndim(targets) == 4:
        targets = list(targets)
    elif isinstance(targets, (Target, np.ndarray, jax.Array, str)) or hasattr(targets, "__fspath__"):
        targets = [targets]
    targets = list(targets)
    if isinstance(scenes, dt.Scene):
        scenes = [scenes] * len(targets)
    scenes = list(scenes)
    if not scenes:
        raise ValueError("fit_batch/fit_joint need at least one scene and target")
    if len(scenes) != len(targets):
        raise ValueError(
            f"got {len(scenes)} scenes for {len(targets)} targets: give one scene, or one per target"
        )
    first = jax.tree.structure(scenes[0])
    for i, s in enumerate(scenes):
        if not isinstance(s, dt.Scene):
            raise TypeError(f"scenes[{i}] is a {type(s).__name__}, not a difftrace.Scene")
        if jax.tree.structure(s) != first:
            raise ValueError(
                f"scenes[{i}] differs in structure from scenes[0] (objects, lights, camera size or dtype): "
                "a batch needs scenes of one structure"
            )
    out = []
    for i, (s, t) in enumerate(zip(scenes, targets, strict=True)):
        if isinstance(t, Target):
            out.append(t)
        elif isinstance(t, (str, bytes)) or hasattr(t, "__fspath__"):
            out.append(load_target(t, s))
        else:
            out.append(make_target(t, s, name=f"targets[{i}]"))
    return scenes, out


def _union_effects(scenes, ambient_free=False):
    """The effects every member needs (each light's shadow rays tested against every
    object that may occlude it in any member), with the specular term and three
    channels kept for fitting (and the ambient term where it is free, even at 0)."""
    fxs = [dt.effects(s) for s in _distinct(scenes)]
    n_objects = len(scenes[0].objects)
    occluders = tuple(
        tuple(sorted(set().union(*(f.occluders_of(k, n_objects) for f in fxs))))
        for k in range(len(fxs[0].shadows))
    )
    ambient = ambient_free or any(f.ambient for f in fxs)
    return dt.effects(scenes[0], occluders=occluders, specular=True, ambient=ambient, channels=3)


def _distinct(scenes):
    seen, out = set(), []
    for s in scenes:
        if id(s) not in seen:
            seen.add(id(s))
            out.append(s)
    return out


class _Member(eqx.Module):
    """One member's pieces on the host (numpy), compacted to its blocked layout."""

    gbuffer: dt.GBuffer
    rows: np.ndarray
    chunk_object: np.ndarray
    fields: dict
    scale: float


def _member(gb: dt.GBuffer, target: Target) -> _Member:
    rows, chunk_object = compact_rows(gb, target)
    # Kept compacted (hit samples only) until every member is padded to the same size.
    fields = {
        k: take_rows(np.asarray(getattr(target, k)).reshape(-1, 3).T, rows) for k in ("image", "weight", "clipped")
    }
    return _Member(gb, rows, chunk_object, fields, rms_scale(target))


def _trace_members(scenes, layout) -> list:
    """Every member's G-buffer (one trace per distinct scene, checked first), with the
    effects every member needs (`_union_effects`)."""
    for s in _distinct(scenes):
        dt.check_scene(s)
    fx = _union_effects(scenes, ambient_free=bool(layout.ambient))
    traced = {}
    for s in scenes:
        if id(s) not in traced:
            traced[id(s)] = dt.trace(s, effects=fx)
    return [traced[id(s)] for s in scenes]


def stack_problems(
    scenes, targets, *, free=("ci", "cs", "es"), common_scale=False, view_noise=None, gbuffers=None
):
    """Trace every member once and stack their compacted problems: ``(problem, layout)``,
    where `problem` is a `Problem` whose array leaves have a leading member axis.

    `scenes`: one `Scene` for all targets, or one per target (all of one structure).
    `common_scale`: divide every member's residual by the rms of all targets together
    (joint fits: one noise level for every view) instead of each by its own;
    `view_noise` (with it): each member's noise level, its residual then divided by that
    rms times its level over their root mean square (each view weighted by the inverse
    of its noise variance). `gbuffers`: the members' G-buffers, where already traced
    (`_trace_members`).
    Each member keeps its own blocked layout (`fitting._residual.compact`), padded with
    empty chunks (weight 0) to the most chunks of any member. The leaves are numpy
    arrays (one host copy; fits move chunks of it to the devices). The stacked G-buffer
    keeps what shading reads (N.L with shadows folded in, log R.E); its positions, normals
    and visibility are empty.
    """
    scenes, targets = _as_members(scenes, targets)
    layout = make_layout(scenes[0], free)
    if gbuffers is None:
        gbuffers = _trace_members(scenes, layout)
    members = [_member(g, t) for g, t in zip(gbuffers, targets, strict=True)]
    n_chunks = max(len(m.chunk_object) for m in members)
    M = n_chunks * CHUNK
    if common_scale:
        num = sum(float(np.sum(np.asarray(t.image)[np.asarray(t.weight) > 0] ** 2)) for t in targets)
        den = sum(int(np.sum(np.asarray(t.weight) > 0)) for t in targets)
        joint = np.sqrt(num / max(den, 1))
        joint = joint if joint > 0 else 1.0
        if view_noise is None:
            view_noise = np.ones(len(members))
        view_noise = np.asarray(view_noise, np.float64)
        relative = view_noise / np.sqrt(np.mean(view_noise**2))
    dtype = scenes[0].dtype
    B = len(members)
    stacked = {k: np.zeros((B, 3, M), v.dtype) for k, v in members[0].fields.items()}
    chunk_object = np.zeros((B, n_chunks), np.int32)  # padding chunks: object 0, weight 0
    scales, gbuffers = [], []
    for i, m in enumerate(members):
        for k, v in m.fields.items():
            stacked[k][i, :, : v.shape[1]] = v
        chunk_object[i, : len(m.chunk_object)] = m.chunk_object
        rows = np.full(M, -1, np.int64)
        rows[: len(m.rows)] = m.rows
        # What shading reads (objects, N.L with shadows folded in, log R.E); padding rows
        # are lit by nothing.
        gb = m.gbuffer.take(rows, object_id=np.repeat(chunk_object[i], CHUNK), surface=False)
        gbuffers.append(jax.tree.map(np.asarray, gb))
        scales.append(joint * relative[i] if common_scale else m.scale)
        members[i] = None  # done with it
    # A batch of G-buffers: the members' G-buffers (one static layout) with their leaves
    # stacked along a leading member axis, as `vmap` would return them.
    cgb = jax.tree.map(lambda *xs: np.stack(xs), *gbuffers)
    del gbuffers
    compact = Compact(
        cgb,
        stacked["image"].astype(dtype),
        stacked["weight"].astype(dtype),
        stacked["clipped"],
        chunk_object,
        CHUNK,
    )
    scene = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenes)
    problem = Problem(scene, None, None, compact, np.asarray(scales, dtype), layout)
    return problem, layout


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@eqx.filter_jit
def _apply_all(layout, p, scenes):
    return jax.vmap(layout.apply)(p, scenes)


@eqx.filter_jit
def _read_all(layout, scenes):
    return jax.vmap(layout.read)(scenes)


def _as_stack(scenes, n):
    if isinstance(scenes, dt.Scene):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), scenes)
    scenes = list(scenes)
    if len(scenes) != n:
        raise ValueError(f"got {len(scenes)} truths for {n} targets")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenes)


class _Config(eqx.Module):
    """What the batch's programs are compiled for; the tolerances `tol` = (rtol, atol)
    are their arguments (`fitting._fit.tolerances`)."""

    solver: str = eqx.field(static=True)
    start: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    def make(self, tol):
        return make_solver(self.solver, rtol=tol[0], atol=tol[1], structured=True)


class _Carry(eqx.Module):
    """One member's solve in flight (batched: a leading member axis on every leaf)."""

    y: jnp.ndarray
    state: eqx.Module
    steps: jnp.ndarray
    done: jnp.ndarray


class _begin(eqx.Module):
    """Start vector and solver state of one member (vmapped)."""

    config: _Config

    def __call__(self, problem: Problem, tol):
        layout = problem.layout
        feat = (
            None
            if self.config.start == "scene"
            else _varpro.Features(problem.scene, problem.compact, problem.scale)
        )
        p0 = _varpro.start_vector(feat, layout, problem.scene, self.config.start)[0]
        y0 = layout.from_physical(_interior(layout, p0))
        f_struct = jax.ShapeDtypeStruct((), y0.dtype)
        state = self.config.make(tol).init(_jacobian.loss, y0, problem, {}, f_struct, None, frozenset())
        return p0, _Carry(y0, state, jnp.array(0), jnp.array(False))


def _where(mask, a, b):
    da, sa = eqx.partition(a, eqx.is_array)
    db, _ = eqx.partition(b, eqx.is_array)
    out = jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), da, db)
    return eqx.combine(out, sa)


def _one_step(config: "_Config", problem: Problem, c: "_Carry", tol) -> "_Carry":
    """One solver step of one member; it stops exactly where optimistix's loop would:
    terminated, a non-successful result, or `max_steps`."""
    solver = config.make(tol)
    y, state, _ = solver.step(_jacobian.loss, c.y, problem, {}, c.state, frozenset())
    terminate, result = solver.terminate(_jacobian.loss, y, problem, {}, state, frozenset())
    result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result, optx.RESULTS.nonfinite)
    steps = c.steps + 1
    stop = terminate | (result != optx.RESULTS.successful) | (steps >= config.max_steps)
    return _Carry(y, state, steps, stop)


class _whole(eqx.Module):
    """One member's whole fit in one loop: start, solve to the end, report arrays.
    Mapped (`jax.lax.map`) over the members of a chunk: one after another inside one
    program, each running exactly its own number of steps."""

    config: _Config

    def __call__(self, problem: Problem, tol):
        p0, carry = _begin(self.config)(problem, tol)
        carry = jax.lax.while_loop(lambda c: ~c.done, lambda c: _one_step(self.config, problem, c, tol), carry)
        return p0, carry, _finish(self.config)(problem, carry, tol)


class _mapped(eqx.Module):
    """`_whole` over a chunk laid out ``(devices, members per device, ...)``: mapped
    within a device, vmapped across devices (the device axis is the sharded one)."""

    config: _Config

    def __call__(self, problems: Problem, tol):
        whole = _whole(self.config)
        return jax.vmap(lambda pbs: jax.lax.map(lambda pb: whole(pb, tol), pbs))(problems)  # (1, width, ...)


class _advance(eqx.Module):
    """Up to `budget` more solver steps for every member of a chunk that is not done."""

    config: _Config

    def __call__(self, problems: Problem, carry: _Carry, budget, tol):
        def one(problem, c):
            return _one_step(self.config, problem, c, tol)

        def cond(loop):
            i, c = loop
            return (i < budget) & ~jnp.all(c.done)

        def body(loop):
            i, c = loop
            new = eqx.filter_vmap(one)(problems, c)
            return i + 1, _where(c.done, c, new)

        _, carry = jax.lax.while_loop(cond, body, (jnp.array(0), carry))
        return carry


class _finish(eqx.Module):
    """A stopped member's physical values, result code and report arrays (vmapped)."""

    config: _Config

    def __call__(self, problem: Problem, c: _Carry, tol):
        solver = self.config.make(tol)
        terminate, result = solver.terminate(_jacobian.loss, c.y, problem, {}, c.state, frozenset())
        result = optx.RESULTS.where(jnp.all(jnp.isfinite(c.y)), result, optx.RESULTS.nonfinite)
        result = optx.RESULTS.where(
            (result == optx.RESULTS.successful) & ~terminate, optx.RESULTS.nonlinear_max_steps_reached, result
        )
        p = problem.layout.to_physical(c.y)
        return p, result, _report.stats(problem, p)


_COMPILED = CompileCache()


def _compiled(name, fn, device, *args):
    """`fn` compiled for `args` on one device: ``(compiled, the array part of args
    there)``. One program per device, no collectives: the members are independent. (A
    single program partitioned over the mesh deadlocked in XLA's in-process collectives
    on forced CPU host devices with 16 or more members per device.)"""
    dyn, static = eqx.partition(args, eqx.is_array)
    dyn = jax.device_put(dyn, device)
    leaves, treedef = jax.tree.flatten(dyn)
    key = (name, device, treedef, tuple((x.shape, x.dtype) for x in leaves), jax.tree.structure(static))

    def run(d):
        return fn(*eqx.combine(d, static))

    return _COMPILED.compiled(key, lambda: jax.jit(run).lower(dyn)), dyn


def default_mesh() -> Mesh:
    """A 1-D mesh named "batch" over this process's devices (`jax.local_devices()`)."""
    return Mesh(np.array(jax.local_devices()), ("batch",))


@dataclasses.dataclass
class BatchResult:
    """The fits of a batch, in input order, and what the batch cost.

    - `results`: one `FitResult` per target (their `compile_s` and `run_s` are the
      batch's, divided by the number of fits).
    - `prepare_s`: tracing and padding; `compile_s`; `run_s`: the solves (and their
      report arrays); `report_s`: building the results on the host.
    - `devices`: how many devices the batch was spread over; `chunk`: fits per program
      call; `mode`: "map" or "vmap" (see `fit_batch`).
    """

    results: list
    prepare_s: float
    compile_s: float
    run_s: float
    report_s: float
    devices: int
    chunk: int
    mode: str

    def __len__(self):
        return len(self.results)

    def __getitem__(self, i) -> FitResult:
        return self.results[i]

    def __iter__(self):
        return iter(self.results)

    @property
    def values(self) -> np.ndarray:
        """``(fits, parameters)`` fitted values."""
        return np.stack([r.values for r in self.results])

    @property
    def stderr(self) -> np.ndarray:
        return np.stack([r.stderr for r in self.results])

    @property
    def per_fit_s(self) -> float:
        """Steady-state seconds per fit (everything but compilation)."""
        return (self.prepare_s + self.run_s + self.report_s) / max(len(self.results), 1)

    def summary(self) -> str:
        ok = sum(r.success for r in self.results)
        worst = ""
        if all(r.truth is not None for r in self.results):
            worst = f", worst max relative error {max(r.max_relative_error() for r in self.results):.3g}"
        return (
            f"{len(self.results)} fits on {self.devices} device(s) ({self.mode}), {ok} converged{worst}; "
            f"prepare {self.prepare_s:.2f} s, compile {self.compile_s:.2f} s, run {self.run_s:.2f} s, "
            f"report {self.report_s:.2f} s: {1e3 * self.per_fit_s:.1f} ms per fit"
        )


def _check_options(solver, start, noise, max_steps, rtol, atol):
    if solver not in _BATCH_SOLVERS:
        raise ValueError(
            f"batched and joint fits use the structured least-squares solvers {', '.join(_BATCH_SOLVERS)}; "
            f"got solver={solver!r} (use fitting.fit for the others)"
        )
    check_options(
        solver=solver, solvers=_BATCH_SOLVERS, start=start, starts=STARTS, noise=noise, max_steps=max_steps,
        rtol=rtol, atol=atol,
    )


def fit_batch(
    scenes,
    targets,
    *,
    free=("ci", "cs", "es"),
    solver: str = "lm",
    start: str = "varpro",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    noise: float | Sequence | None = None,
    truths=None,
    chunk: int = 64,
    mesh: Mesh | None = None,
    mode: str = "auto",
) -> BatchResult:
    """Fit many targets independently, with one compiled program.

    - `scenes`: one `Scene` (the same geometry and lights for every target: traced
      once) or one per target, all of one structure (numbers may differ: lights,
      cameras, objects' places, start materials).
    - `targets`: an array ``(fits, height, width, 3)``, or a sequence of images,
      `Target`s or paths.
    - `free`, `solver` ("lm", "gn", "dogleg"), `start`, `max_steps`, `rtol`, `atol`,
      `noise`: as in `fitting.fit` (free light intensities and the ambient light
      included: each member fits its own, with a dense J as in `fit`); `noise` is one
      standard deviation for every member, or one a member.
    - `truths`: one true scene per target (or one for all), for the errors.
    - `chunk`: most fits per call of the compiled program on one device (memory grows
      with it).
    - `mesh`: a 1-D `jax.sharding.Mesh` of this process's devices to spread the chunks
      over, one program per device (default: `default_mesh()`, every local device).
    - `mode`: how a device runs its members. "vmap": side by side (`jax.vmap`) in
      rounds of 8 steps, repacking the members not done after each: what fills a
      GPU, and a CPU with small images. "map": one after another inside one program
      (`jax.lax.map`), each for exactly its own steps: on a CPU with large images one
      fit already keeps the cores and the memory busy, and side by side only adds
      cache misses. "auto" (default): "vmap", except on CPU devices for members of more
      than `_MAP_ABOVE` hit samples (measured here: docs/benchmarks.md).
    """
    if mode not in ("auto", "map", "vmap"):
        raise ValueError(f"mode must be 'auto', 'map' or 'vmap', got {mode!r}")
    t0 = time.perf_counter()
    scenes, targets = _as_members(scenes, targets)
    noise = per_member_noise(noise, len(targets), "fit_batch", "target")
    _check_options(solver, start, None, max_steps, rtol, atol)
    problem, layout = stack_problems(scenes, targets, free=free)
    B = problem.scale.shape[0]
    mesh = default_mesh() if mesh is None else mesh
    devices = list(mesh.devices.flat)
    if any(d.process_index != jax.process_index() for d in devices):
        raise ValueError(
            "fit_batch runs on this process's devices: give a mesh of jax.local_devices() "
            "(several hosts: give each process its share, see docs/batching.md)"
        )
    n_dev = len(devices)
    width = max(1, min(chunk, -(-B // n_dev)))  # members per program call (per device)
    if mode == "auto":
        cpu = devices[0].platform == "cpu"
        mode = "map" if cpu and problem.compact.gbuffer.width > _MAP_ABOVE else "vmap"
    dyn, static = eqx.partition(problem, eqx.is_array)
    host = jax.tree.map(np.asarray, dyn)
    config = _Config(solver, start, max_steps)
    tol = tolerances(rtol, atol)
    begin = eqx.filter_vmap(_begin(config), in_axes=(eqx.if_array(0), None))
    advance = _advance(config)
    finish = eqx.filter_vmap(_finish(config), in_axes=(eqx.if_array(0), eqx.if_array(0), None))
    mapped = _mapped(config)
    t1 = time.perf_counter()
    timing = {"compile": 0.0, "run": 0.0}

    def call(name, fn, jobs):
        """Run `fn` on every job's arguments, job j on device j mod n: all dispatched
        (asynchronously, so the devices work at once), then all fetched."""
        ta = time.perf_counter()
        ready = [
            _compiled((name, solver, start, max_steps), fn, devices[j % n_dev], *args, tol)
            for j, args in enumerate(jobs)
        ]
        tb = time.perf_counter()
        if devices[0].platform == "cpu":
            # One at a time: two CPU "devices" share the process's thread pool, and
            # programs dispatched to both at once deadlocked there (forced host devices,
            # 2 cores, 16 vmapped members a program); one CPU program uses every core.
            outs = [jax.device_get(compiled(dyn_args)) for compiled, dyn_args in ready]
        else:
            futures = [compiled(dyn_args) for compiled, dyn_args in ready]  # all devices at once
            outs = [jax.device_get(f) for f in futures]
        timing["compile"] += tb - ta
        timing["run"] += time.perf_counter() - tb
        return outs

    def members(idx):
        return eqx.combine(jax.tree.map(lambda x: x[idx], host), static)

    def chunks(order, w):
        for lo in range(0, len(order), w):
            idx = order[lo : lo + w]
            yield idx, np.concatenate([idx, np.repeat(idx[-1:], w - len(idx))])

    def store(into, idx, out):
        if into is None:
            into = jax.tree.map(lambda x: np.empty((B,) + x.shape[1:], x.dtype), out)
        for a, x in zip(jax.tree.leaves(into), jax.tree.leaves(out), strict=True):
            a[idx] = x[: len(idx)]
        return into

    p0s = carries = outs = None
    if mode == "map":
        parts = list(chunks(np.arange(B), width))
        results_ = call("map", mapped, [(members(full[None]),) for _, full in parts])
        for (idx, _), res in zip(parts, results_, strict=True):
            p0, carry, out = jax.tree.map(lambda x: x[0], res)
            p0s, carries, outs = store(p0s, idx, p0), store(carries, idx, carry), store(outs, idx, out)
        pending = np.arange(0)
    else:
        parts = list(chunks(np.arange(B), width))
        for (idx, _), (p0, carry) in zip(
            parts, call("begin", begin, [(members(f),) for _, f in parts]), strict=True
        ):
            p0s, carries = store(p0s, idx, p0), store(carries, idx, carry)
        pending = np.arange(B)
    # vmap: rounds of `_ROUND` steps: after each, the members not done (the stragglers: a
    # vmapped loop runs until its slowest member stops) are packed, with their solver
    # states, into full chunks again (chunks of one member, given every step they may
    # still take, once fewer are left than fill the devices), so a chunk's members stop
    # within a round of each other.
    while len(pending):
        w = width if len(pending) > n_dev * width // 4 else 1
        budget = _ROUND if w > 1 else max_steps  # a chunk of one has no one to wait for
        parts = list(chunks(pending, w))
        jobs = [(members(full), _take(carries, full), np.int32(budget)) for _, full in parts]
        for (idx, _), carry in zip(parts, call("advance", advance, jobs), strict=True):
            carries = store(carries, idx, carry)
        pending = pending[~carries.done[pending]]
    if mode == "vmap":
        parts = list(chunks(np.arange(B), width))
        jobs = [(members(full), _take(carries, full)) for _, full in parts]
        for (idx, _), out in zip(parts, call("finish", finish, jobs), strict=True):
            outs = store(outs, idx, out)
    t2 = time.perf_counter()
    results = _member_results(
        outs, p0s, carries.steps, problem.scene, scenes, targets, truths, members, host.scale, layout,
        problem.compact.gbuffer.effects, solver=solver, noise=noise, compile_s=timing["compile"] / B,
        run_s=timing["run"] / B,
    )
    options = dict(
        solver=solver, max_steps=max_steps, rtol=rtol, atol=atol, noise=None, truth=None, progress=False,
        structured=True,
    )
    # A member's target of sRGB or gamma codes (as `fit` checks: only misfits pay).
    results = [
        _unless_encoded(r, targets[i], scenes[i], free, 1, False, options) if r.goodness.unexplained() else r
        for i, r in enumerate(results)
    ]
    t3 = time.perf_counter()
    prepare = (t1 - t0) + (t2 - t1 - timing["compile"] - timing["run"])
    return BatchResult(results, prepare, timing["compile"], timing["run"], t3 - t2, n_dev, width, mode)


def _member_results(
    outs, p0s, steps, stacked_scene, scenes, targets, truths, member, scales, layout, fx, *, solver, noise,
    compile_s, run_s,
) -> list:
    """Every member's `FitResult` from the batch's arrays (`outs`: values, result codes,
    `Stats`), with its goodness of fit and, where it stopped short of its minimum, the
    polishing `fit` does. `member(i)` is member i's own `Problem`."""
    B = len(scenes)
    fitted = jax.device_get(_apply_all(layout, outs[0], stacked_scene))
    if truths is None:
        truth_vecs = [None] * B
    else:
        truth_vecs = list(np.asarray(_read_all(layout, _as_stack(truths, B)), np.float64))
    results = []
    geometry = {}  # each distinct scene's full G-buffer, for the goodness of fit
    for i in range(B):
        p, code, st = _take(outs, i)
        scene_i = jax.tree.map(lambda x, i=i: jnp.asarray(x[i]), fitted)
        pb = Problem(scene_i, None, None, None, scales[i], layout)
        own = member(i)
        if id(scenes[i]) not in geometry:
            geometry[id(scenes[i])] = dt.trace(scenes[i], effects=fx)

        def rebuild(p, st, n, i=i, pb=pb, code=code, scene_i=scene_i):
            fitted_i = layout.apply(jnp.asarray(p), scenes[i]) if n else scene_i
            good = goodness_of(geometry[id(scenes[i])], targets[i], fitted_i, noise[i], layout.size)
            return _report.build_result(
                st, pb, p, p0s[i], code, int(steps[i]) + n, solver, compile_s, run_s, noise[i], truth_vecs[i],
                fitted=fitted_i, goodness=good,
            )

        out = polish(own, p, st, rebuild(p, st, 0), rebuild)
        results.append(profiled(out, own, lambda own=own: _varpro.features(own.scene, own.compact, own.scale)))
    return results


class _joint_derivatives(eqx.Module):
    """``(f, J^T r, J^T J)`` summed over the views (stacked problems in `args`)."""

    def __call__(self, theta, problems):
        f, g, H = jax.vmap(lambda pb: _jacobian.grad_and_matrix(theta, pb))(problems)
        return f.sum(), g.sum(0), H.sum(0)


def _joint_judge(theta, problems):
    counts, free = jax.vmap(lambda pb: judge(theta, pb))(problems)
    return jnp.sum(counts), free[0]


def _joint_loss(theta, problems):
    return jnp.sum(jax.vmap(lambda pb: _jacobian.loss(theta, pb))(problems))


class _joint_fit(eqx.Module):
    solver: str = eqx.field(static=True)
    start: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    def __call__(self, problems: Problem, tol):
        layout = problems.layout
        scene0 = _take(problems.scene, 0)
        feats = (
            None
            if self.start == "scene"
            else _view_features(problems)
        )
        p0 = _varpro.start_vector(feats, layout, scene0, self.start)[0]
        theta0 = layout.from_physical(_interior(layout, p0))
        s = StructuredGaussNewton(
            _joint_derivatives(), kind=self.solver, rtol=tol[0], atol=tol[1], judge=_joint_judge, box=box
        )
        sol = optx.minimise(_joint_loss, s, theta0, args=problems, max_steps=self.max_steps, throw=False)
        p = layout.to_physical(sol.value)
        st = jax.vmap(lambda pb: _report.stats(pb, p))(problems)
        st = _report.Stats(
            st.ssq.sum(),
            st.used.sum(),
            st.H.sum(0),
            st.g.sum(0),
            st.nonzero.sum(0),
            st.rows.sum(0),
            jnp.any(st.visible, axis=0),
            st.M.sum(0),
        )
        return p, p0, sol.result, sol.stats["num_steps"], st


def fit_joint(
    scenes,
    targets,
    *,
    free=("ci", "cs", "es"),
    solver: str = "lm",
    start: str = "varpro",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    noise: float | Sequence | None = None,
    truth=None,
) -> FitResult:
    """Fit one set of materials to several images of it together.

    `scenes[i]` describes how `targets[i]` was taken (its camera and lights; the objects
    and their places are the same in every view, and `scenes[0]`'s materials are the
    start). The result's `scene` is `scenes[0]` with the fitted materials; its standard
    errors use every view. Only materials are free here (each view has lights of its
    own).

    Each view's residual is weighted by the inverse of its noise variance: `noise` is
    one standard deviation for every view, or one a view; without it, each view's is
    estimated from its own target (as the goodness of fit does), and levels within 20%
    of each other are taken as one (the estimates' own spread). The standard errors are
    then those of the weighted fit, scaled by the noise given or by the weighted
    residual.
    """
    scenes, targets = _as_members(scenes, targets)
    noise = per_member_noise(noise, len(scenes), "fit_joint", "view")
    _check_options(solver, start, None, max_steps, rtol, atol)
    options = dict(free=free, solver=solver, start=start, max_steps=max_steps, rtol=rtol, atol=atol)
    result = _joint(scenes, targets, noise=noise, truth=truth, **options)

    def refit(decoded):  # the views' values decoded (as `fit` checks: only misfits pay)
        other = _joint(scenes, decoded, noise=[None] * len(scenes), truth=None, **options)
        result.compile_s += other.compile_s
        result.run_s += other.run_s
        return other.goodness

    warning = encoded_warning(result.goodness, targets, refit)
    if warning is not None:
        result.warnings.insert(0, warning)
    return result


def _joint(scenes, targets, *, free, solver, start, max_steps, rtol, atol, noise, truth) -> FitResult:
    """`fit_joint` of checked views, without the check for encoded targets."""
    layout = make_layout(scenes[0], free)
    if layout.has_lighting:
        raise ValueError(
            f"fit_joint fits materials only, got free={free!r}; free light intensities or ambient with "
            "fitting.fit or fitting.fit_batch"
        )
    gbs = _trace_members(scenes, layout)  # for the weights, the stacked problem and the report
    levels = view_levels(noise, scenes, targets, gbs)
    problems, layout = stack_problems(
        scenes, targets, free=free, common_scale=True, view_noise=levels, gbuffers=gbs
    )
    fn = _joint_fit(solver, start, max_steps)
    from ._fit import _timed

    (p, p0, code, steps, st), t_compile, t_run = _timed(("joint", fn), fn, problems, tolerances(rtol, atol))
    first = scenes[0]
    pb = Problem(first, None, None, None, problems.scale[0], layout)
    views = []
    for k, (s, t, g) in enumerate(zip(scenes, targets, gbs, strict=True)):
        good = goodness_of(g, t, layout.apply(jnp.asarray(p), s), noise[k], layout.size)
        views.append(dataclasses.replace(good, cause=f"in view {k}, {good.cause}"))
    # The view that fits worst speaks for the fit (a misfit first, then the largest ratio).
    worst = max(views, key=lambda g: (g.verdict == "misfit", np.nan_to_num(g.ratio, nan=-1.0)))
    # In the weighted units every view's noise is view 0's over its scale.
    noise = noise[0]
    result = _report.build_result(st, pb, p, p0, code, int(steps), solver, t_compile, t_run, noise, truth, goodness=worst)
    return profiled(result, problems, lambda: _stacked_features(problems), scale=problems.scale[0])


def _view_features(problems: Problem) -> _varpro.Features:
    """The variable-projection features of each of the stacked views, stacked."""
    return eqx.filter_vmap(lambda pb: _varpro.Features(pb.scene, pb.compact, pb.scale))(problems)


#: `_view_features` as a program of its own (the joint fit's report, outside its solve).
_stacked_features = eqx.filter_jit(_view_features)
