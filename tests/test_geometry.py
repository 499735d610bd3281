"""The geometry pass: intersections against plain numpy, normals, shadows, directions."""

import jax.numpy as jnp
import numpy as np

import difftrace as dt
from difftrace._plane import plane_blocks, ray_plane
from difftrace._sphere import ray_sphere, sphere_blocks
from helpers import one_sphere, sphere_on_plane


def _np_sphere(o, d, c, r):
    oc = o - c
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    if disc < 0:
        return np.inf
    for t in (-b - np.sqrt(disc), -b + np.sqrt(disc)):
        if t > 0:
            return t
    return np.inf


def test_ray_sphere_matches_numpy():
    rng = np.random.default_rng(0)
    o = rng.normal(size=(3, 200)) * 3
    c, r = np.array([0.2, -0.1, 0.3]), 1.3
    # Half the rays aim near the sphere (hits, tangents, near misses), half anywhere.
    aim = c[:, None] + rng.normal(size=(3, 200)) * 0.8 - o
    d = np.where(np.arange(200) < 100, aim, rng.normal(size=(3, 200)))
    d /= np.linalg.norm(d, axis=0)
    got = np.asarray(ray_sphere(jnp.asarray(o), jnp.asarray(d), jnp.asarray(c), jnp.asarray(r)))
    ref = np.array([_np_sphere(o[:, i], d[:, i], c, r) for i in range(200)])
    assert np.isfinite(ref).sum() > 20 and np.isinf(ref).sum() > 20
    np.testing.assert_allclose(got, ref, rtol=1e-12)


def test_ray_plane():
    o = jnp.asarray([[0.0, 0.0], [2.0, 2.0], [0.0, 0.0]])
    d = jnp.asarray([[0.0, 1.0], [-1.0, 0.0], [0.0, 0.0]])  # one down, one parallel
    t = ray_plane(o, d, jnp.asarray([0.0, -1.0, 0.0]), jnp.asarray([0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(t), [3.0, np.inf])


def _np_plane(o, d, p, n):
    denom = d @ n
    if denom == 0:
        return np.inf
    t = ((p - o) @ n) / denom
    return t if t > 0 else np.inf


def test_shadow_segment_tests_match_numpy():
    # Shadow rays are unnormalised segments: blocked where the first crossing ahead of
    # the origin lies before the light (s < 1), or anywhere ahead (directional light).
    rng = np.random.default_rng(1)
    n = 400
    o = rng.normal(size=(3, n)) * 3
    c, r = np.array([0.2, -0.1, 0.3]), 1.3
    p, nrm = np.array([0.0, -1.0, 0.5]), np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    # Segment ends near the sphere (through it, stopping short, inside), or anywhere.
    end = np.where(
        np.arange(n) < n // 2, c[:, None] + rng.normal(size=(3, n)) * 1.5, rng.normal(size=(3, n)) * 4
    )
    delta = end - o
    length = np.linalg.norm(delta, axis=0)
    unit = delta / length
    t_s = np.array([_np_sphere(o[:, i], unit[:, i], c, r) for i in range(n)])
    t_p = np.array([_np_plane(o[:, i], unit[:, i], p, nrm) for i in range(n)])
    O, D = tuple(jnp.asarray(x) for x in o), tuple(jnp.asarray(x) for x in delta)
    cases = [
        (sphere_blocks, (jnp.asarray(c), jnp.asarray(r)), t_s),
        (plane_blocks, (jnp.asarray(p), jnp.asarray(nrm)), t_p),
    ]
    for fn, params, t in cases:
        clear = np.abs(t - length) > 1e-9 * length  # not at the segment's end
        for bounded, expected in ((True, t < length), (False, np.isfinite(t))):
            got = np.asarray(fn(O, D, *params, bounded))
            np.testing.assert_array_equal(got[clear], expected[clear])
            assert 0.1 * n < expected.sum() < 0.9 * n  # both outcomes well represented


def test_normals_are_unit_and_face_the_eye():
    scene = sphere_on_plane(size=16)
    gb = dt.trace(scene)
    hit = np.asarray(gb.hit)
    n = np.asarray(gb.normal)[:, hit]
    np.testing.assert_allclose(np.linalg.norm(n, axis=0), 1, rtol=1e-12)
    e = np.asarray(scene.camera.eye)[:, None] - np.asarray(gb.position)[:, hit]
    assert (np.sum(n * e, axis=0) > 0).all()


def test_normals_face_the_eye_from_inside_a_sphere_and_below_a_plane():
    # The turn is one sign per object (every primary ray starts at the eye): an eye
    # inside a sphere sees its inner side (every hit an exit); below a plane, its
    # underside, above one (the plane not through the origin), its upper side; a small
    # sphere outside keeps its outward normals.
    scene = dt.Scene(
        dt.Camera(eye=(0.0, -0.5, 3.0), look_at=(0.0, 0.3, 0.0), fov=100.0, width=32, height=32),
        [
            dt.Sphere((0.0, 0.0, 0.0), 6.0),
            dt.Plane((0.0, -0.8, 0.0), (0.0, 1.0, 0.0)),
            dt.Plane((0.0, 2.0, 0.0), (0.0, 1.0, 0.0)),
            dt.Sphere((0.8, 0.0, 0.0), 0.4),
        ],
        [dt.PointLight((0.0, 1.0, 2.0))],
    ).astype(jnp.float64)
    gb = dt.trace(scene)
    ids, hit = np.asarray(gb.object_id), np.asarray(gb.hit)
    assert set(ids[hit].tolist()) == {0, 1, 2, 3}  # every object is seen
    n, p = np.asarray(gb.normal), np.asarray(gb.position)
    e = np.asarray(scene.camera.eye)[:, None] - p
    assert (np.sum(n * e, axis=0)[hit] > 0).all()
    big, low, high, small = (ids == i for i in range(4))
    np.testing.assert_allclose(n[:, big], -p[:, big] / 6.0, atol=1e-12)  # inward
    np.testing.assert_allclose(n[:, small], (p[:, small] - [[0.8], [0.0], [0.0]]) / 0.4, atol=1e-12)
    np.testing.assert_array_equal(n[:, low], np.broadcast_to([[0.0], [1.0], [0.0]], n[:, low].shape))
    np.testing.assert_array_equal(n[:, high], np.broadcast_to([[0.0], [-1.0], [0.0]], n[:, high].shape))


def test_sphere_casts_shadow_on_plane():
    # Light straight above the sphere: the plane right below it is dark, far away lit.
    scene = dt.Scene(
        dt.Camera(eye=(5.0, 4.0, 0.0), look_at=(0, -1, 0), fov=60.0, width=31, height=31),
        [
            dt.Sphere((0.0, 1.0, 0.0), 0.5, dt.Material(0.5, 0.0, 1.0)),
            dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), dt.Material(0.5, 0.0, 1.0)),
        ],
        [dt.DirectionalLight((0.0, -1.0, 0.0), 1.0)],
    ).astype(jnp.float64)
    gb = dt.trace(scene)
    vis = np.asarray(gb.visible)[0].reshape(31, 31)
    ids = np.asarray(gb.object_id).reshape(31, 31)
    assert (vis[ids == 0]).all()  # the sphere sees the light wherever it faces it
    assert ids[30, 0] == 1 and vis[30, 0]  # a far corner of the plane is lit
    # The plane just outside the sphere's silhouette lies in its shadow.
    ring = (ids == 1) & ~vis
    assert ring.sum() > 4


def test_directional_light_points_the_way_light_travels():
    # Light travelling along -z (towards the camera at z=-5 looking at +z... here the
    # camera sits at +z): the sphere's camera-facing side is lit when light travels -z.
    s = one_sphere(size=9)
    lit = dt.Scene(s.camera, s.objects, [dt.DirectionalLight((0.0, 0.0, -1.0), 1.0)]).astype(jnp.float64)
    dark = dt.Scene(s.camera, s.objects, [dt.DirectionalLight((0.0, 0.0, 1.0), 1.0)]).astype(jnp.float64)
    assert float(dt.render(lit)[4, 4, 0]) > 0.5
    assert float(dt.render(dark)[4, 4, 0]) == 0.0


def test_misses_are_background():
    s = one_sphere(size=16)
    img = np.asarray(dt.render(s))
    np.testing.assert_array_equal(img[0, 0], [0.05, 0.0, 0.1])


def test_take_gives_the_chosen_samples_and_lit_nothing_padding():
    s = sphere_on_plane(size=10)
    gb = dt.trace(s)
    rows = np.asarray([57, -1, 3, 99, -1, 0])
    part = gb.take(rows)
    assert (part.height, part.width, part.samples, part.adaptive) == (1, 6, 1, False)
    real = rows >= 0
    for name in ("object_id", "position", "normal", "ndotl", "log_rdote", "visible"):
        np.testing.assert_array_equal(
            np.asarray(getattr(part, name))[..., real], np.asarray(getattr(gb, name))[..., rows[real]]
        )
    assert np.all(np.asarray(part.object_id)[~real] == len(s.objects))
    assert np.all(np.asarray(part.ndotl)[:, ~real] == 0) and np.all(
        np.asarray(part.log_rdote)[:, ~real] == -np.inf
    )
    assert np.all(np.asarray(part.visible)[:, ~real])
    values = np.asarray(dt.shade_samples(gb, s))
    np.testing.assert_array_equal(np.asarray(dt.shade_samples(part, s))[:, real], values[:, rows[real]])
    # Padding counted for an object is lit by nothing: only the ambient term remains.
    ids = np.asarray([0, 1, 0, 0, 2, 0], np.int32)
    lean = gb.take(rows, object_id=ids, surface=False)
    assert lean.position.shape == (3, 0) and lean.visible.shape == (len(s.lights), 0)
    padded = np.asarray(dt.shade_samples(lean, s))
    np.testing.assert_array_equal(
        padded[:, real], np.asarray(dt.shade_samples(gb.take(rows, object_id=ids), s))[:, real]
    )
    for j in np.flatnonzero(~real):
        ci = np.asarray(s.objects[ids[j]].material.ci)
        np.testing.assert_allclose(padded[:, j], ci * np.asarray(s.ambient), rtol=1e-15)
