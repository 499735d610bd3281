"""Large meshes traced on the host (`difftrace._embree`): Embree proposes, the watertight
test decides; the answers are the brute force's, under jit, vmap and grad."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from test_mesh import CENTRE, icosphere, torus

import difftrace as dt
from difftrace import _embree, _mesh

pytestmark = pytest.mark.skipif(not _embree.installed(), reason="embreex is not installed")


def _params(mesh):
    return tuple(p[..., 0] for p in dt.Mesh.pack([mesh]))


def _engines(mesh):
    """(brute force, host) nearest-hit functions of rays given as (n, 3) arrays."""
    params = _params(mesh)
    return (lambda o, d: _BRUTE(params, o, d)), (lambda o, d: _HOST(params, o, d))


# The mesh is an argument (as in a render), not a constant of each test's program.
_BRUTE = jax.jit(lambda params, o, d: _mesh.ray_mesh(params, tuple(o.T), tuple(d.T)))
_HOST = jax.jit(lambda params, o, d: _embree.nearest(params, tuple(o.T), tuple(d.T)))


def _soup(rng, n=400):
    """Random triangles in a box: overlapping, crossing, some slivers (an adversary for
    the grown copies)."""
    centre = rng.uniform(-1, 1, (n, 1, 3))
    size = 10 ** rng.uniform(-2, -0.3, (n, 1, 1))
    tri = centre + size * rng.normal(size=(n, 3, 3))
    sliver = rng.random(n) < 0.2
    tri[sliver, 2] = tri[sliver, 0] + 1e-3 * (tri[sliver, 1] - tri[sliver, 0]) + 1e-4 * rng.normal(size=(sliver.sum(), 3))
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)


def _rays(rng, n, scale=3.0):
    o = rng.normal(size=(n, 3)) * scale
    target = rng.uniform(-1, 1, (n, 3))
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _crossed(mesh, o, d, faces):
    """Distance at which each ray crosses the given triangle exactly (inf: it does not)."""
    params = _params(mesh)
    rows = np.asarray(params[0])[:, faces]
    swaps = np.asarray(params[1])[:, faces]
    frame = _mesh._frame(tuple(d.T), np)
    t, det, inside = _mesh._crossing(frame, tuple(o.T), tuple(rows), tuple(swaps), np)
    with np.errstate(all="ignore"):
        return np.where(inside, t / np.where(inside, det, 1), np.inf)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("which", ["soup", "torus", "icosphere"])
def test_the_host_engine_finds_the_brute_force_nearest_hits(which, dtype):
    rng = np.random.default_rng({"soup": 3, "torus": 4, "icosphere": 5}[which])
    if which == "soup":
        v, f = _soup(rng)
    elif which == "torus":
        v, f = torus(n=40, m=16)
    else:
        v, f = icosphere(3)
    mesh = dt.Mesh(v.astype(dtype), f, smooth=False)
    assert _embree.wanted(mesh.triangles.shape[0])
    o, d = _rays(rng, 20_000)
    o, d = o.astype(dtype), d.astype(dtype)
    brute, host = _engines(mesh)
    tb, fb = map(np.asarray, brute(o, d))
    th, fh = map(np.asarray, host(o, d))
    hit = np.isfinite(tb)
    assert 0.1 < hit.mean() < 0.99
    np.testing.assert_array_equal(np.isfinite(th), hit)
    rtol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(th[hit], tb[hit], rtol=rtol)
    # Where the two name different triangles, both are crossed at that distance (a ray
    # through a shared edge or vertex: either triangle is the nearest).
    other = hit & (fb != fh)
    assert other.mean() < 1e-3
    np.testing.assert_allclose(_crossed(mesh, o[other], d[other], fh[other]), tb[other], rtol=rtol)


@pytest.mark.parametrize("dtype, offset", [(np.float32, 0.0), (np.float64, 0.0), (np.float64, 300.0)])
def test_rays_at_shared_edges_and_vertices_never_slip_through_the_host_engine(dtype, offset):
    # As tests/test_mesh.py's test of the brute force, on a mesh large enough for the
    # host engine (Embree alone lets 20 of 17,586 such rays through a 1,280-face one).
    # Far from the origin, a float64 mesh's float32 copy in Embree is off by 3e-5: the
    # grown copies must still contain every crossing.
    rng = np.random.default_rng(6)
    v, f = icosphere(3, centre=CENTRE + offset)
    v = v.astype(dtype)
    _, host = _engines(dt.Mesh(v, f))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    s = rng.uniform(0, 1, (len(edges), 1)).astype(dtype)
    targets = np.concatenate([v, v[edges[:, 0]] + s * (v[edges[:, 1]] - v[edges[:, 0]])]).astype(dtype)
    radial = (targets - CENTRE - offset) / np.linalg.norm(targets - CENTRE - offset, axis=1, keepdims=True)
    through = 0
    for _ in range(4):
        out = radial + 0.4 * rng.normal(size=targets.shape)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        enters = np.sum(out * radial, 1) > 0.3
        o = (targets + 4 * out).astype(dtype)
        d = targets - o
        dist = np.linalg.norm(d, axis=1)
        t, _ = host(o, (d / dist[:, None]).astype(dtype))
        through += int(np.sum(enters & ~(np.abs(np.asarray(t, np.float64) - dist) < 1e-3 * dist)))
    assert through == 0


@pytest.mark.parametrize("bounded", [True, False])
def test_the_host_engine_blocks_the_brute_force_segments(bounded):
    rng = np.random.default_rng(7)
    v, f = _soup(rng)
    mesh = dt.Mesh(v, f)
    params = _params(mesh)
    o, d = _rays(rng, 20_000)
    delta = d * rng.uniform(0.5, 5, (len(d), 1))
    args = (tuple(jnp.asarray(o.T)), tuple(jnp.asarray(delta.T)))
    brute = np.asarray(jax.jit(lambda o, d: _mesh.mesh_blocks(params, o, d, bounded))(*args))
    host = np.asarray(jax.jit(lambda o, d: _embree.blocks(params, o, d, bounded))(*args))
    assert 0.05 < brute.mean() < 0.95
    np.testing.assert_array_equal(host, brute)


def _ball_scene(size=24, subdivisions=3):
    ball = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.8)
    v, f = np.asarray(ball.vertices), np.asarray(ball.faces)
    return dt.Scene(
        dt.Camera(eye=(0, 1.2, 4), look_at=(0.2, -0.2, 0), fov=35, width=size, height=size),
        [
            dt.Mesh(v, f, dt.Material((0.8, 0.4, 0.2), 0.5, 20.0)),
            dt.Mesh(v * 0.5 + (1.2, 0, 0), f, dt.Material((0.2, 0.4, 0.8), 0.3, 12.0), smooth=False),
            dt.Plane((0, -0.8, 0), (0, 1, 0), dt.Material(0.6, 0.2, 5.0)),
        ],
        [dt.PointLight((-2, 3, 3), 1.0), dt.PointLight((2, 1, 4), 0.3)],
        ambient=0.1,
    ).astype(jnp.float64)


def test_a_large_mesh_scene_renders_as_the_brute_force_does_in_a_fresh_process_jit_first(tmp_path):
    code = f"""
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {os.path.dirname(__file__)!r})
from test_mesh_engine import _ball_scene
import difftrace as dt
scene = _ball_scene()
if sys.argv[2] == "auto":
    jitted = np.asarray(jax.jit(lambda s: dt.render(s, samples=2))(scene))  # jit first: nothing known yet
eager = np.asarray(dt.render(scene, samples=2))
if sys.argv[2] == "auto":
    np.testing.assert_allclose(jitted, eager, rtol=1e-12, atol=1e-12)
np.save(sys.argv[1], eager)
"""
    images = {}
    for engine in ("auto", "jax"):  # the brute force's image is the reference
        env = dict(os.environ, DIFFTRACE_MESH_ENGINE=engine)
        out = tmp_path / f"{engine}.npy"
        subprocess.run([sys.executable, "-c", code, str(out), engine], check=True, env=env, timeout=600)
        images[engine] = np.load(out)
    assert images["auto"].std() > 0.05
    np.testing.assert_allclose(images["auto"], images["jax"], rtol=0, atol=1e-9)


def test_a_script_that_ends_while_its_last_trace_runs_exits_cleanly():
    # A trace dispatches its programs asynchronously; the host engine's call back into
    # Python. A script that kept one field of its last trace and dropped the rest ended
    # while the shadow rays' program still ran: its callback met the finalising
    # interpreter and the process aborted ("PyGILState_Release", status 134: 5 of 6 runs
    # of a script like this one) unless the trace waits for its host engine's programs.
    # Run 3 times.
    code = f"""
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {os.path.dirname(__file__)!r})
from test_mesh_engine import _ball_scene
import difftrace as dt
scene = _ball_scene(size=96)
dt.render(scene)
print(int(np.sum(np.asarray(dt.trace(scene).object_id) == 0)))
"""
    env = {k: v for k, v in os.environ.items() if k != "DIFFTRACE_MESH_ENGINE"}
    for _ in range(3):
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "Fatal Python error" not in r.stderr, (r.returncode, r.stderr[-1500:])


def test_a_large_mesh_under_jit_vmap_and_grad():
    scene = _ball_scene(size=12)
    program = jax.make_jaxpr(dt.render)(scene)
    assert "callback" in str(program)  # the host engine is in use
    eager = np.asarray(dt.render(scene))
    np.testing.assert_allclose(np.asarray(jax.jit(dt.render)(scene)), eager, rtol=1e-12, atol=1e-12)

    def with_cs(cs):
        m = scene.objects[0].material
        return scene.with_materials([dt.Material(m.ci, cs, m.es)] + [o.material for o in scene.objects[1:]])

    images = jax.vmap(lambda cs: dt.render(with_cs(cs)))(jnp.asarray([0.2, 0.5]))
    np.testing.assert_allclose(np.asarray(images[1]), eager, rtol=1e-12, atol=1e-12)

    def loss(cs):
        return jnp.sum(dt.render(with_cs(cs)) ** 2)

    g = jax.grad(loss)(0.5)
    gj = jax.jit(jax.grad(loss))(0.5)
    fd = (loss(0.5 + 1e-6) - loss(0.5 - 1e-6)) / 2e-6
    assert abs(g - fd) < 1e-6 * abs(fd) and abs(gj - g) < 1e-10 * abs(g)


def test_small_meshes_stay_in_the_jax_program():
    scene = _ball_scene(size=8, subdivisions=1)  # 80 faces
    assert not _embree.wanted(scene.objects[0].triangles.shape[0])
    assert "callback" not in str(jax.make_jaxpr(dt.render)(scene))


def test_rays_at_an_open_meshs_border_hit_as_in_the_brute_force():
    # A flat grid far from the origin (float64): rays aimed exactly at points of its
    # outer border. Embree traces a float32 copy, whose border lies up to 2e-5 off; the
    # grown copy must still propose a triangle for each ray the exact test counts as a hit.
    rng = np.random.default_rng(8)
    n = 20
    x, z = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="ij")
    v = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], 1) + 300.0
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = dt.Mesh(v, f, smooth=False)
    s = rng.uniform(0, 1, 4000)
    side = rng.integers(0, 4, 4000)
    u = np.where(side < 2, s, side - 2.0)
    w = np.where(side < 2, side.astype(float), s)
    targets = np.stack([u, np.zeros_like(u), w], 1) + 300.0
    o = targets + rng.normal(size=targets.shape) * (1, 0, 1) * 0.5 + (0, 2, 0)
    d = targets - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    brute, host = _engines(mesh)
    tb, th = np.asarray(brute(o, d)[0]), np.asarray(host(o, d)[0])
    assert np.isfinite(tb).mean() > 0.3
    np.testing.assert_array_equal(np.isfinite(th), np.isfinite(tb))


def test_a_large_mesh_left_to_the_brute_force_says_so():
    code = """
import json, warnings, trimesh, difftrace as dt
ball = trimesh.creation.icosphere(subdivisions=5)  # 20,480 faces
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    dt.Mesh(ball.vertices, ball.faces)
    dt.Mesh(ball.vertices[:12], trimesh.creation.icosphere(subdivisions=0).faces)
print(json.dumps([str(w.message) for w in caught]))
"""
    for engine, expected in (("jax", 1), ("auto", 0)):
        env = dict(os.environ, DIFFTRACE_MESH_ENGINE=engine)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        messages = json.loads(out.stdout.strip().splitlines()[-1])
        assert len(messages) == expected, messages
        if expected:
            assert "20480 triangles is traced by brute force" in messages[0]
            assert "turned off by DIFFTRACE_MESH_ENGINE" in messages[0]


def test_an_unknown_engine_setting_is_named_with_its_value():
    env = dict(os.environ, DIFFTRACE_MESH_ENGINE="embree")
    out = subprocess.run(
        [sys.executable, "-W", "always", "-c", "import difftrace"], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "DIFFTRACE_MESH_ENGINE must be 'auto' or 'jax', got 'embree': using 'auto'" in out.stderr


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_the_host_knows_a_mesh_by_every_bit_of_its_corners(dtype):
    # The host keeps each mesh's engine under a checksum of its corners computed in the
    # program: any one value changed by its last bit must give another checksum (else
    # the host traces the old mesh), and every program must compute the same one.
    rng = np.random.default_rng(3)
    corners = rng.normal(size=(9, 200_000)).astype(dtype)
    corners[:, -100:] = np.nan  # `pack`'s padding
    base = np.asarray(jax.jit(_embree._fingerprint)(jnp.asarray(corners)))
    np.testing.assert_array_equal(np.asarray(_embree._fingerprint(jnp.asarray(corners))), base)
    inside = jax.jit(lambda c: _embree._fingerprint(jnp.concatenate([c, c])[: c.shape[0]] * 1))
    np.testing.assert_array_equal(np.asarray(inside(jnp.asarray(corners))), base)
    for _ in range(30):
        r, i = rng.integers(9), rng.integers(200_000 - 100)
        moved = corners.copy()
        moved[r, i] = np.nextafter(moved[r, i], np.inf, dtype=dtype)
        other = np.asarray(jax.jit(_embree._fingerprint)(jnp.asarray(moved)))
        assert np.all(other[:-1] != base[:-1]), (r, i)
    swapped = corners.copy()
    swapped[:, [5, 7]] = swapped[:, [7, 5]]  # the same triangles in another order
    assert not np.array_equal(np.asarray(jax.jit(_embree._fingerprint)(jnp.asarray(swapped))), base)


def test_a_vertex_moved_after_a_render_is_traced_where_it_now_is():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v, f = np.asarray(ball.vertices), np.asarray(ball.faces)
    k = int(np.argmin(v[:, 2]))  # the vertex nearest the rays' side
    o = np.tile([[0.0, 0.0, -3.0]], (64, 1)) + np.c_[np.linspace(-0.05, 0.05, 64), np.zeros((64, 2))]
    o = o + v[k] * [1, 1, 0]
    d = np.tile([[0.0, 0.0, 1.0]], (64, 1))
    first = None
    for shift in (0.0, 1e-3, 2e-3):
        w = v.copy()
        w[k, 2] -= shift
        brute, host = _engines(dt.Mesh(w, f))
        tb, fb = (np.asarray(x) for x in brute(o, d))
        th, fh = (np.asarray(x) for x in host(o, d))
        np.testing.assert_array_equal(fh, fb)
        np.testing.assert_allclose(th, tb, rtol=1e-12)
        first = tb if first is None else first
    assert np.min(first - tb) > 1e-3  # the rays did meet the moved vertex's triangles


def test_the_host_keeps_engines_within_a_budget_of_triangles(monkeypatch):
    monkeypatch.setattr(_embree, "KEEP_FACES", 3000)
    _embree._engines.clear()
    ball = trimesh.creation.icosphere(subdivisions=3)  # 1,280 faces
    v, f = np.asarray(ball.vertices), np.asarray(ball.faces)
    fingerprint = jax.jit(_embree._fingerprint)

    def register(k):
        params = _params(dt.Mesh(v + k, f))
        fp = np.asarray(fingerprint(params[0]))
        _embree._register(fp, np.asarray(params[0]))
        return _embree._key(fp)

    for k in range(4):
        newest = register(k)
        assert len(_embree._engines) == min(k + 1, 2)  # 2 x 1,280 fit in 3,000; 3 do not
    monkeypatch.setattr(_embree, "KEEP_FACES", 1000)
    newest = register(9)
    assert list(_embree._engines) == [newest]  # the newest stays, whatever its size


def test_shadow_rays_are_cast_only_from_hits_that_face_the_light(monkeypatch):
    # A sample that misses, or whose normal faces away from a light, cannot be shadowed
    # from it: the host engine is not asked about its shadow ray. The G-buffer's
    # visibility is still that of testing every sample.
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.8)  # 1,280 faces, closed, convex
    v, f = np.asarray(ball.vertices), np.asarray(ball.faces)
    light = np.array([3.0, 1.0, 1.0])  # to the side: about half of what the eye sees is lit
    scene = dt.Scene(
        dt.Camera(eye=(0, 1.2, 4), look_at=(0, 0, 0), fov=35, width=32, height=32),
        [dt.Mesh(v, f, smooth=False)],
        [dt.PointLight(tuple(light), 1.0), dt.DirectionalLight((0.0, -1.0, 0.0), 0.5)],
    ).astype(jnp.float64)
    asked, towards_sun = [], []
    first = _embree._Engine.first

    def counted(self, o, d, bounded=False):
        cast = int(np.sum(np.all(np.isfinite(o), axis=1)))
        if bounded:  # the point light's shadow segments
            asked.append(cast)
        elif not np.allclose(d, d[:1]):  # primary rays; the directional light's share one d
            pass
        else:
            towards_sun.append(cast)
        return first(self, o, d, bounded)

    monkeypatch.setattr(_embree._Engine, "first", counted)
    fx = dt.effects(scene, shadows=True)
    gb = dt.trace(scene, effects=fx)
    hit = np.asarray(gb.object_id) == 0
    position, normal = np.asarray(gb.position), np.asarray(gb.normal)
    facing = np.sum(normal * (light[:, None] - position), axis=0)
    front = hit & (facing > 0)
    assert len(asked) == 1 and 0.2 * hit.sum() < front.sum() <= asked[0] < 0.8 * hit.sum()
    assert asked[0] <= np.sum(hit & (facing > -1e-3 * np.linalg.norm(light[:, None] - position, axis=0)))
    # The directional light shines from above: only the upper half of the ball faces it.
    lit_from_above = hit & (normal[1] > 0)
    assert len(towards_sun) == 1 and 0 < lit_from_above.sum() <= towards_sun[0] < hit.sum()
    # A convex ball seen from outside shadows none of its lit points; an unlit one is "visible" too
    # (N.L <= 0 is never shadowed): every sample is.
    assert np.asarray(gb.visible).all()
    # The image with the shadow rays is the one without them (the ball cannot shadow itself).
    np.testing.assert_allclose(
        np.asarray(dt.render(scene, effects=fx)), np.asarray(dt.render(scene)), rtol=0, atol=1e-12
    )
