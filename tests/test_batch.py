"""Batched fits equal single fits; joint fits over several views; the multi-device path."""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import difftrace as dt
import fitting


def family(n, size=24, seed=0):
    """n scenes of one structure: two spheres on a plane, lights moved and materials
    drawn per member (so each member has its own G-buffer, shadows and highlights)."""
    rng = np.random.default_rng(seed)
    base = dt.Scene(
        dt.Camera(eye=(0.0, 1.5, 5.0), look_at=(0.0, -0.3, 0.0), fov=45.0, width=size, height=size),
        [
            dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), dt.Material(0.5, 0.2, 5.0)),
            dt.Sphere((-0.7, -0.2, 0.0), 0.8, dt.Material(0.5, 0.5, 20.0)),
            dt.Sphere((0.9, -0.5, 0.6), 0.5, dt.Material(0.5, 0.6, 12.0)),
        ],
        [dt.PointLight((-2.0, 4.0, 4.0), (0.8, 0.75, 0.7)), dt.PointLight((3.0, 2.0, 3.0), (0.3, 0.35, 0.5))],
        ambient=0.1,
    ).astype(jnp.float64)
    out = []
    for _ in range(n):
        lights = [
            dt.PointLight(light.position + jnp.asarray(rng.uniform(-0.3, 0.3, 3)), light.intensity)
            for light in base.lights
        ]
        # The plane's highlight is broad (es <= 6) so that it reaches into the view.
        mats = [dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.2, 0.4), rng.uniform(3.0, 6.0))] + [
            dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.3, 0.6), rng.uniform(8.0, 30.0))
            for _ in base.objects[1:]
        ]
        out.append(dt.Scene(base.camera, base.objects, lights, ambient=base.ambient).with_materials(mats))
    return out


def poor(scene):
    return scene.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(scene.objects))


@pytest.fixture(scope="module")
def members():
    truths = family(5)
    rng = np.random.default_rng(1)
    targets = [np.asarray(dt.render(s)) + 0.01 * rng.normal(size=(24, 24, 3)) for s in truths]
    return truths, targets


def crisp(r: fitting.FitResult) -> bool:
    """Whether a fit converged quadratically (Gauss-Newton near its minimum: noise-free
    fits here end in 7 to 15 steps). Beyond, it crept along a weakly determined direction
    or into a bound, and rounding decides the step at which its stopping test passes."""
    return r.steps <= 16


def assert_same_fit(a: fitting.FitResult, b: fitting.FitResult, steps=True):
    """Same answer to rounding (`steps=False`: the number of steps is left uncompared). Along a weakly determined
    direction (a plane's cs, whose bound is a large part of its value) rounding moves the
    end point more than 1e-6 of the value (3e-6 seen): there the values must agree to
    1e-5 of their standard error, far below anything a fit can resolve. A value the
    image does not determine (no standard error: a cs where no highlight shows) ends
    wherever along its direction rounding takes it; there the costs must agree. The
    steps are compared where the fit ends crisply (`crisp`; the batch sums over padded
    chunks, in another order)."""
    assert a.names == b.names
    known = np.isfinite(b.stderr)
    tol = np.maximum(1e-6 * np.abs(b.values) + 1e-9, 1e-5 * np.nan_to_num(b.stderr))
    gap = np.abs(a.values - b.values)
    assert np.all(gap[known] <= tol[known]), (a.names, gap, tol)
    assert a.cost == pytest.approx(b.cost, rel=1e-9)
    np.testing.assert_allclose(a.stderr, b.stderr, rtol=1e-5)
    steps = steps and crisp(b)
    assert a.result == b.result and (a.steps == b.steps or not steps), (a.steps, b.steps, a.result, b.result)
    assert a.warnings == b.warnings
    assert a.at_bound == b.at_bound


@pytest.mark.parametrize("mode", ["vmap", "map"])
def test_each_member_equals_its_own_fit(members, mode):
    truths, targets = members
    starts = [poor(s) for s in truths]
    batch = fitting.fit_batch(starts, targets, truths=truths, chunk=4, mode=mode)
    assert len(batch) == 5 and batch.devices >= 1 and batch.mode == mode
    singles = [fitting.fit(s, t, truth=tr) for s, t, tr in zip(starts, targets, truths)]
    for a, b in zip(batch, singles):
        # Mapped, a member that ends crisply takes its own fit's steps. Vmapped, its sums
        # run in another order; the stopping rule is decided by the derivatives at one
        # point (not by a rounding-level change), so a member stops at its own fit's step
        # or, where it converges linearly near the threshold, within a few.
        assert_same_fit(a, b, steps=mode == "map")
        if mode == "vmap":
            assert abs(a.steps - b.steps) <= 3
    assert any(crisp(b) for b in singles)  # the steps are compared for some member
    assert batch.values.shape == (5, 15)
    assert "5 fits" in batch.summary()


def test_members_continue_across_rounds_and_stop_where_alone(members):
    # Noise-free, from the projected guess: the fits converge quadratically and end
    # crisply, in 7 to 15 steps. With max_steps one below the slowest member's need,
    # members are continued, with their solver state, past the first round (8 steps),
    # and the slowest stops on max_steps, in the batch as alone.
    truths, _ = members
    starts = [poor(s) for s in truths]
    targets = [dt.render(s) for s in truths]
    kw = dict(start="project", noise=0.01)  # a given sigma: errors not from rounding
    need = [fitting.fit(s, t, **kw).steps for s, t in zip(starts, targets)]
    assert max(need) - 1 > 8, need
    kw["max_steps"] = max(need) - 1
    batch = fitting.fit_batch(starts, targets, truths=truths, chunk=4, **kw)
    singles = [fitting.fit(s, t, truth=tr, **kw) for s, t, tr in zip(starts, targets, truths)]
    assert {r.result for r in singles} == {"successful", "nonlinear_max_steps_reached"}, need
    for a, b in zip(batch, singles):
        assert_same_fit(a, b)


def test_one_scene_many_targets(members):
    truths, _ = members
    scene = truths[0]
    rng = np.random.default_rng(2)
    clean = np.asarray(dt.render(scene))
    targets = np.stack([clean + 0.01 * rng.normal(size=clean.shape) for _ in range(3)])
    batch = fitting.fit_batch(scene, targets, truths=scene)
    for i in range(3):
        assert_same_fit(batch[i], fitting.fit(scene, targets[i], truth=scene), steps=False)


@pytest.mark.library_options  # the same printed values: the same programs as a user's fits
def test_batch_reports_what_single_fits_report():
    # A member whose highlight is absent (cs = 0): the same warnings as its own fit.
    truths = family(2, seed=3)
    mats = [o.material for o in truths[1].objects]
    mats[1] = dt.Material(mats[1].ci, 0.0, 20.0)
    truths[1] = truths[1].with_materials(mats)
    targets = [dt.render(s) for s in truths]
    batch = fitting.fit_batch(truths, targets, free={1: ("ci", "cs", "es")}, start="scene")
    single = fitting.fit(truths[1], targets[1], free={1: ("ci", "cs", "es")}, start="scene")
    assert any("objects[1].es is not identifiable" in w for w in batch[1].warnings), batch[1].warnings
    assert batch[1].warnings == single.warnings


def test_joint_views_of_unequal_noise_are_weighted_by_it():
    # Two views of one sphere, the one that sees the highlight well 15x noisier. The
    # standard errors are the weighted fit's, sqrt(diag((sum_v J_v^T J_v / sigma_v^2)^-1)),
    # with J from jacfwd through render (independent of the fit's coloured J); without
    # `noise` the levels are estimated from each target.
    import jax

    def view(light):
        return dt.Scene(
            dt.Camera(eye=(0.0, 0.0, 5.0), fov=30.0, width=32, height=32),
            [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.8, 0.5, 0.3), 0.5, 20.0))],
            [dt.PointLight(light, 1.0)],
            ambient=0.1,
        ).astype(jnp.float64)

    views, sigmas = [view((-3.0, 0.0, 4.0)), view((0.5, 1.0, 5.0))], [0.002, 0.03]
    rng = np.random.default_rng(2)
    targets = [np.asarray(dt.render(v)) + s * rng.normal(size=(32, 32, 3)) for v, s in zip(views, sigmas)]
    given = fitting.fit_joint(views, targets, noise=sigmas, truth=views[0])
    layout = fitting.make_layout(views[0], ("ci", "cs", "es"))

    def info(p):
        total = 0
        for v, s in zip(views, sigmas):
            J = jax.jacfwd(lambda q, v=v: dt.render(layout.apply(q, v)).reshape(-1))(p)
            total = total + J.T @ J / s**2
        return total

    crb = np.sqrt(np.diag(np.linalg.inv(np.asarray(info(jnp.asarray(given.values))))))
    np.testing.assert_allclose(given.stderr, crb, rtol=1e-3)
    assert np.all(np.abs(given.values - given.truth) < 5 * given.stderr), given.summary()
    estimated = fitting.fit_joint(views, targets, truth=views[0])
    np.testing.assert_allclose(estimated.stderr, crb, rtol=0.15)
    alike = fitting.fit_joint(views, targets, noise=0.02)  # one level for both: another fit
    assert np.max(np.abs(alike.stderr / crb - 1)) > 0.3
    with pytest.raises(ValueError, match="noise has 3 values for 2 views"):
        fitting.fit_joint(views, targets, noise=[0.01, 0.01, 0.01])
    with pytest.raises(ValueError, match="noise"):
        fitting.fit_joint(views, targets, noise=[0.01, -1.0])


def test_batch_members_take_their_own_noise(members):
    truths, targets = members
    sigmas = [0.01, 0.02, 0.005, 0.01, 0.03]
    batch = fitting.fit_batch([poor(s) for s in truths], targets, noise=sigmas)
    for r, s, t, sigma in zip(batch, truths, targets, sigmas):
        alone = fitting.fit(poor(s), t, noise=sigma)
        np.testing.assert_allclose(r.stderr, alone.stderr, rtol=1e-5)
        assert r.goodness.noise == sigma and r.warnings == alone.warnings
    with pytest.raises(ValueError, match="noise has 2 values for 5 targets"):
        fitting.fit_batch(truths, targets, noise=[0.01, 0.01])
    with pytest.raises(ValueError, match=r"noise\[1\] must be a number"):
        fitting.fit_batch(truths, targets, noise=[0.01, "0.01", 0.01, 0.01, 0.01])


def test_joint_fit_recovers_truth_and_errors_shrink_with_views():
    views = family(4, seed=4)
    truth_mats = [o.material for o in views[0].objects]
    views = [v.with_materials(truth_mats) for v in views]  # one material, four lightings
    clean = [dt.render(v) for v in views]
    r = fitting.fit_joint([poor(v) for v in views], clean, truth=views[0])
    assert r.success and r.max_relative_error() <= 1e-8, r.summary()
    rng = np.random.default_rng(5)
    noisy = [np.asarray(c) + 0.01 * rng.normal(size=c.shape) for c in clean]
    se = [fitting.fit_joint(views[:k], noisy[:k], noise=0.01).stderr for k in (1, 2, 4)]
    assert np.all(np.isfinite(se[0]))
    assert np.all(se[1] < se[0]) and np.all(se[2] < se[1]), se
    # One view's joint fit is that view's own fit.
    one = fitting.fit_joint(views[:1], noisy[:1], noise=0.01)
    alone = fitting.fit(views[0], noisy[0], noise=0.01)
    np.testing.assert_allclose(one.values, alone.values, rtol=1e-5)  # plane cs-es correlated 0.98
    np.testing.assert_allclose(one.stderr, alone.stderr, rtol=1e-4)


def test_members_with_free_lighting_equal_their_own_fits():
    # A light's intensity and the ambient light free with the materials: J is dense (they
    # touch every object's pixels); each member fits its own lighting, as `fit` does.
    truths = family(3, size=20)
    rng = np.random.default_rng(1)
    targets = [np.asarray(dt.render(s)) + 0.01 * rng.normal(size=(20, 20, 3)) for s in truths]
    starts = [poor(s) for s in truths]
    free = {0: ("ci", "cs", "es"), 1: ("ci", "cs", "es"), 2: ("ci", "cs", "es"), "intensity": [1], "ambient": True}
    batch = fitting.fit_batch(starts, targets, free=free, mode="vmap", noise=0.01, truths=truths)
    assert "lights[1].intensity[2]" in batch[0].names and "ambient[0]" in batch[0].names
    for a, s, t, tr in zip(batch, starts, targets, truths):
        b = fitting.fit(s, t, free=free, noise=0.01, truth=tr)
        assert_same_fit(a, b, steps=False)  # vmapped: within a few steps of its own fit
        assert abs(a.steps - b.steps) <= 3
        seen = np.isfinite(a.stderr)  # a value the image does not determine has none
        assert a.success and np.all(np.abs(a.values - a.truth)[seen] < 5 * a.stderr[seen]), a.summary()
    with pytest.raises(ValueError, match="fit_joint fits materials only"):
        fitting.fit_joint(starts, targets, free=free)


def test_bad_batch_input():
    truths = family(2)
    targets = [dt.render(s) for s in truths]
    with pytest.raises(ValueError, match="solver='bfgs'"):
        fitting.fit_batch(truths, targets, solver="bfgs")
    with pytest.raises(ValueError, match="mode must be"):
        fitting.fit_batch(truths, targets, mode="pmap")
    with pytest.raises(ValueError, match="2 scenes for 1 targets"):
        fitting.fit_batch(truths, targets[:1])
    other = dt.Scene(truths[1].camera, truths[1].objects[:2], truths[1].lights, ambient=0.1).astype(
        jnp.float64
    )
    with pytest.raises(ValueError, match=r"scenes\[1\] differs in structure"):
        fitting.fit_batch([truths[0], other], targets)
    with pytest.raises(fitting.TargetError, match=r"targets\[1\]"):
        fitting.fit_batch(truths, [targets[0], np.zeros((3, 3, 3))])


_MULTI = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh
    sys.path.insert(0, sys.argv[1])
    from test_batch import family, poor
    import difftrace as dt, fitting
    assert len(jax.devices()) == 2, jax.devices()
    truths = family(6, size=16)
    targets = [dt.render(s) for s in truths]
    starts = [poor(s) for s in truths]
    kw = dict(truths=truths, noise=0.01)  # a given sigma: standard errors not from rounding
    one = fitting.fit_batch(starts, targets, mesh=Mesh(np.array(jax.devices()[:1]), ("batch",)), **kw)
    # One mode: both share the multi-device path (chunks round-robin over the devices);
    # "map" against single fits is test_each_member_equals_its_own_fit[map]. Three chunks
    # of 2 over 2 devices: the first device runs two (one compiled program a device).
    two = fitting.fit_batch(starts, targets, mode="vmap", chunk=2, **kw)  # the default mesh: both devices
    assert two.devices == 2 and one.devices == 1 and two.chunk == 2
    np.testing.assert_allclose(two.values, one.values, rtol=0, atol=1e-9)
    np.testing.assert_allclose(two.stderr, one.stderr, rtol=1e-6)
    assert [r.steps for r in two] == [r.steps for r in one]
    assert max(r.max_relative_error() for r in two) < 1e-6
    print("ok", two.summary())
    """
)


def test_two_host_devices_give_the_single_device_answers():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(
        [sys.executable, "-c", _MULTI, os.path.dirname(__file__)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok 6 fits on 2 device(s) (vmap)" in out.stdout, out.stdout


@pytest.mark.library_options  # the same steps: the same programs as a user's fits
def test_noisy_members_stop_by_their_own_criterion():
    # Three spheres on a plane at 96x96, sigma = 0.01, each member with its own lights
    # and materials. Mapped and vmapped: every member's result, values and steps are its
    # own fit's. Members 0 and 3 end with the plane's cs on its bound of 1, and end as
    # crisply as the others: the solve holds cs on the bound (it crawled into that corner,
    # 34 and 37 steps, while the reflection folded every step that crossed it).
    rng = np.random.default_rng(5)
    base = dt.example_scene("three_spheres", size=96, dtype=jnp.float64)
    truths, targets = [], []
    for _ in range(4):
        lights = [
            dt.PointLight(light.position + jnp.asarray(rng.uniform(-0.3, 0.3, 3)), light.intensity)
            for light in base.lights
        ]
        mats = [dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.1, 0.3), rng.uniform(4.0, 8.0))] + [
            dt.Material(rng.uniform(0.2, 0.8, 3), rng.uniform(0.3, 0.6), rng.uniform(8.0, 40.0))
            for _ in base.objects[1:]
        ]
        s = dt.Scene(base.camera, base.objects, lights, ambient=base.ambient).with_materials(mats)
        truths.append(s)
        targets.append(np.asarray(dt.render(s)) + 0.01 * rng.normal(size=(96, 96, 3)))
    starts = [s.with_materials([dt.Material(0.5, 0.2, 10.0)] * 4) for s in truths]
    singles = [fitting.fit(s, t) for s, t in zip(starts, targets)]
    mapped = fitting.fit_batch(starts, targets, mode="map")
    vmapped = fitting.fit_batch(starts, targets, mode="vmap")
    assert [c.at_bound for c in singles] == [["objects[0].cs"], [], [], ["objects[0].cs"]]
    for a, b, c in zip(mapped, vmapped, singles):
        assert crisp(c), c.steps
        assert_same_fit(a, c)
        assert b.result == c.result and b.steps == c.steps
        scale = np.maximum(np.nan_to_num(c.stderr), 1e-6 * np.abs(c.values))
        assert np.all(np.abs(b.values - c.values) <= 1e-4 * scale), (b.values - c.values) / scale


def test_members_and_views_of_srgb_or_gamma_codes_are_named():
    # As `fit` names them (tests/test_report.py): each unexplained member of a batch is
    # fitted decoded; a joint fit decodes every view.
    views = family(2, seed=6)
    views = [v.with_materials([o.material for o in views[0].objects]) for v in views]  # one material
    linear = [np.asarray(dt.render(v)) for v in views]
    codes = [np.asarray(dt.srgb_encode(np.clip(x, 0, 1))) for x in linear]
    gamma = np.clip(linear[0], 0, 1) ** (1 / 2.2)
    batch = fitting.fit_batch(views[0], np.stack([linear[0], codes[0], gamma]))
    named = [[w for w in r.warnings if "looks" in w and "encoded" in w] for r in batch]
    assert named[0] == [] and batch[0].goodness.verdict == "consistent", batch[0].summary()
    assert named[1][0].startswith("the target looks sRGB-encoded:"), named[1]
    assert named[2][0].startswith("the target looks gamma-encoded"), named[2]
    joint = fitting.fit_joint(views, codes)
    assert joint.warnings[0].startswith("the target looks sRGB-encoded:"), joint.warnings
    plain = fitting.fit_joint(views, linear)
    assert plain.goodness.verdict == "consistent" and not any("encoded" in w for w in plain.warnings)
