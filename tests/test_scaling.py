"""Many objects: the blocked layout of a fit, and programs that do not grow with the objects
or change with every problem's size."""

import logging
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting
from difftrace import _ops, _passes
from fitting import _jacobian, _residual
from helpers import _equations

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data_synthetic"))
from random_scenes import spheres_on_a_plane  # noqa: E402


def many_spheres(n, size=24, dtype=jnp.float64):
    """n small spheres in a row over a plane, one point light: every sphere visible."""
    rng = np.random.default_rng(n)
    objects = [dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), dt.Material((0.5, 0.55, 0.5), 0.2, 4.0))]
    for i in range(n):
        x = (i + 0.5) / n * 4.0 - 2.0
        mat = dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.3, 0.6), rng.uniform(8.0, 30.0))
        objects.append(dt.Sphere((x, -0.7, 0.3 * (i % 2)), 0.9 / n + 0.1, mat))
    cam = dt.Camera(eye=(0.0, 1.0, 5.0), look_at=(0.0, -0.7, 0.0), fov=40.0, width=size, height=size)
    return dt.Scene(cam, objects, [dt.PointLight((1.0, 4.0, 4.0), 1.0)], ambient=0.1).astype(dtype)


def test_blocked_rows_cover_every_sample_once_one_object_a_chunk():
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 5, 1000)
    ids[ids == 3] = 4  # an object with no sample
    rows, chunk_object = _residual.blocked_rows(ids, 5, chunk=16)
    assert sorted(rows[rows >= 0].tolist()) == list(range(1000))
    owner = np.repeat(chunk_object, 16)
    valid = rows >= 0
    np.testing.assert_array_equal(ids[rows[valid]], owner[valid])
    counts = np.bincount(ids, minlength=5)
    assert 3 not in chunk_object.tolist()
    np.testing.assert_array_equal(np.bincount(chunk_object, minlength=5), -(-counts // 16))
    # Within each object, samples keep their order (a stable sort).
    for o in range(5):
        mine = rows[(owner == o) & valid]
        assert (np.diff(mine) > 0).all()


def test_chunk_counts_are_padded_to_few_sizes_by_at_most_an_eighth():
    counts = np.arange(1, 5000)
    padded = np.array([_residual.padded_chunks(int(n)) for n in counts])
    assert (padded >= counts).all() and (np.diff(padded) >= 0).all()
    assert (padded[counts >= 8] <= counts[counts >= 8] * 9 / 8).all() and (padded[counts < 8] == 8).all()
    assert len(np.unique(padded)) <= 75  # 4999 sizes: 75 programs
    assert [_residual.padded_chunks(n) for n in (23, 24, 25, 33, 512, 513)] == [24, 24, 26, 36, 512, 576]


class _Compiles(logging.Handler):
    """The names of the programs XLA compiles while installed (JAX's compile log)."""

    def __init__(self):
        super().__init__()
        self.names = []

    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (\S+)", record.getMessage())
        if m:
            self.names.append(m.group(1))

    def __enter__(self):
        self._was = jax.config.jax_log_compiles
        jax.config.update("jax_log_compiles", True)
        logging.getLogger("jax").addHandler(self)
        return self

    def __exit__(self, *exc):
        logging.getLogger("jax").removeHandler(self)
        jax.config.update("jax_log_compiles", self._was)


def test_a_fit_of_a_similar_scene_compiles_nothing():
    # Two random scenes of the same kind (other positions, other materials): their hit
    # pixels fill 19 and 20 chunks, both fitted as 20, so the second fit (geometry pass,
    # start, solve, report, profile check) runs the first one's programs. The profile
    # check's two stages run in blocks of one program; the highlight test, which only the
    # second fit runs, was compiled by the first.
    first, second = spheres_on_a_plane(0, size=56), spheres_on_a_plane(11, size=56)
    with _Compiles() as one:
        r1 = fitting.fit(*first, noise=0.01)
    with _Compiles() as two:
        r2 = fitting.fit(*second, noise=0.01)
    assert r1.success and r2.success and r2.compile_s < 0.05 < r1.compile_s
    assert two.names == [], two.names
    assert one.names.count("jit(profile_program)") <= 1, one.names
    assert "jit(rows_program)" in one.names, one.names
    checked = ("profile", "rests on a highlight")
    assert any(c in w for c in checked for w in r1.warnings + r2.warnings), (r1.warnings, r2.warnings)


def test_other_tolerances_run_the_same_programs():
    # rtol and atol are arguments of the compiled solve, not constants in it: a fit, a
    # joint fit and a batch at other tolerances compile nothing, and stop where they say.
    scene, target = spheres_on_a_plane(3, size=40)
    # A second member: the same scene, another noise draw (a member the model explains:
    # a misfit's result may need programs, the polish's, that the other fits did not).
    other = target + 0.01 * np.random.default_rng(1).normal(size=target.shape)
    tight = fitting.fit(scene, target, noise=0.01)
    joint = fitting.fit_joint([scene], [target], noise=0.01)
    batch = fitting.fit_batch([scene, scene], [target, other], noise=0.01)
    with _Compiles() as again:
        loose = fitting.fit(scene, target, noise=0.01, rtol=1e-2, atol=1e-2, restart=False)
        loose_joint = fitting.fit_joint([scene], [target], noise=0.01, rtol=1e-2, atol=1e-2)
        loose_batch = fitting.fit_batch([scene, scene], [target, other], noise=0.01, rtol=1e-2, atol=1e-2)
    assert again.names == [], again.names
    assert loose_joint.steps < joint.steps and loose.steps <= tight.steps, (loose_joint.steps, joint.steps)
    assert loose_joint.remaining > joint.remaining, (loose_joint.remaining, joint.remaining)
    few, many = [r.steps for r in loose_batch.results], [r.steps for r in batch.results]
    assert sum(few) < sum(many), (few, many)


def test_object_sums_equal_bincount():
    scene = many_spheres(12)
    pb = fitting.make_problem(scene, dt.render(scene))
    c = pb.compact
    assert c.chunk_object.shape[0] * c.chunk == c.weight.shape[1]
    w = np.asarray(c.weight)
    sums = np.asarray(c.object_sums(c.weight))  # (3, objects)
    ids = np.asarray(pb.gbuffer.object_id)
    tw = np.asarray(pb.target.weight).reshape(-1, 3)
    hit = ids < len(scene.objects)
    for ch in range(3):
        ref = np.bincount(ids[hit], weights=tw[hit, ch], minlength=len(scene.objects))
        np.testing.assert_allclose(sums[ch], ref)
    assert w.sum() == tw[hit].sum()


def test_many_objects_gather_path_equals_select_chain(monkeypatch):
    # Beyond SELECT_CHAIN_MAX objects, lookups are gathers and the nearest hit is its own
    # program; the image must be the chained, one-program one's, and each hit the
    # nearest sphere by a plain numpy ray cast.
    scene = many_spheres(12, size=20)
    assert len(scene.objects) > _ops.SELECT_CHAIN_MAX
    gb = dt.trace(scene)
    img = dt.render(scene)
    monkeypatch.setattr(_ops, "SELECT_CHAIN_MAX", 100)
    monkeypatch.setattr(_passes, "SELECT_CHAIN_MAX", 100)
    np.testing.assert_array_equal(np.asarray(dt.trace(scene).object_id), np.asarray(gb.object_id))
    np.testing.assert_allclose(np.asarray(dt.render(scene)), np.asarray(img), rtol=1e-13, atol=1e-14)

    eye = np.asarray(scene.camera.eye)
    ids, pos = np.asarray(gb.object_id), np.asarray(gb.position)
    checked = 0
    for s in np.flatnonzero(ids < len(scene.objects)):
        d = pos[:, s] - eye
        d /= np.linalg.norm(d)
        ts = []
        for ob in scene.objects:
            if isinstance(ob, dt.Sphere):
                oc = eye - np.asarray(ob.center)
                b = d @ oc
                disc = b * b - (oc @ oc - float(ob.radius) ** 2)
                t = -b - np.sqrt(disc) if disc >= 0 else np.inf
                ts.append(t if t > 0 else np.inf)
            else:
                n = np.asarray(ob.normal)
                t = (np.asarray(ob.point) - eye) @ n / (d @ n)
                ts.append(t if t > 0 else np.inf)
        best = int(np.argmin(ts))
        if sorted(ts)[1] - ts[best] > 1e-9:  # skip near-ties at silhouettes
            assert ids[s] == best
            checked += 1
    assert checked > 200 and len(np.unique(ids)) > 10


def _derivative_equations(n):
    scene = many_spheres(n, size=16)
    pb = fitting.make_problem(scene, dt.render(scene))
    theta = pb.layout.from_physical(pb.layout.read(scene))
    jaxpr = jax.make_jaxpr(lambda t, p: _jacobian.grad_and_matrix(t, p))(theta, pb)
    return sum(1 for _ in _equations(jaxpr))


def test_fit_derivatives_do_not_unroll_over_objects():
    # The structured f, J^T r, J^T J (every solver step) come from a program whose size
    # does not depend on how many objects there are (304 equations for 2 spheres and for
    # 18). Per-object loops of slices and sums, as before the blocked layout, added about
    # 80 equations per object (459 and 1747).
    small, large = _derivative_equations(2), _derivative_equations(18)
    assert large - small <= 16, (small, large)


@pytest.mark.slow
def test_fit_of_many_objects_recovers_the_truth():
    truth = many_spheres(12, size=32)
    # ci and cs of 13 objects (52 parameters), es known: small spheres at 32 x 32 show
    # too little of their highlights to pin es down.
    guess = truth.with_materials([dt.Material(0.5, 0.2, o.material.es) for o in truth.objects])
    r = fitting.fit(guess, dt.render(truth), truth=truth, free=("ci", "cs"), start="scene")
    assert r.success and r.max_relative_error() < 1e-8, r.summary()
