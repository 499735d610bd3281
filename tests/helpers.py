"""Shared small scenes, a finite-difference helper, and a plain-numpy reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np

import difftrace as dt


def one_sphere(
    size=16,
    *,
    ci=(0.8, 0.4, 0.2),
    cs=0.5,
    es=20.0,
    ambient=0.1,
    light=(-2.0, 3.0, 4.0),
    intensity=(1.0, 0.9, 0.8),
    eye=(0.0, 0.0, 5.0),
    dtype=jnp.float64,
):
    scene = dt.Scene(
        dt.Camera(eye=eye, look_at=(0, 0, 0), fov=35.0, width=size, height=size),
        [dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material(ci, cs, es))],
        [dt.PointLight(light, intensity)],
        ambient=ambient,
        background=(0.05, 0.0, 0.1),
    )
    return scene.astype(dtype)


def sphere_on_plane(size=16, dtype=jnp.float64, *, directional=True):
    lights = [dt.PointLight((2.0, 4.0, 3.0), (0.9, 0.8, 0.7))]
    if directional:
        lights.append(dt.DirectionalLight((0.3, -1.0, -0.2), (0.2, 0.3, 0.4)))
    scene = dt.Scene(
        dt.Camera(eye=(0.0, 1.5, 5.0), look_at=(0, -0.3, 0), fov=45.0, width=size, height=size),
        [
            dt.Sphere((0.0, 0.0, 0.0), 1.0, dt.Material((0.8, 0.3, 0.2), 0.4, 15.0)),
            dt.Plane((0.0, -1.0, 0.0), (0.0, 1.0, 0.0), dt.Material((0.5, 0.6, 0.5), 0.1, 4.0)),
            dt.Sphere((1.6, -0.5, 0.5), 0.5, dt.Material((0.2, 0.3, 0.9), 0.6, 30.0)),
        ],
        lights,
        ambient=(0.1, 0.1, 0.12),
        background=0.02,
    )
    return scene.astype(dtype)


def central_difference(f, x, eps=1e-6):
    """Central differences of scalar-valued `f` at array `x` (float64)."""
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        g[i] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * eps)
    return g


def numpy_shading(scene, gb, *, with_ambiguous=False):
    """Independent plain-numpy evaluation of the equation on the G-buffer's geometry.

    Uses the G-buffer's hit points, normals and visibility (one sample per pixel), but
    recomputes the eye direction from the camera, L, and the reflected vector R
    explicitly (as vectors, not the dot-product identity used by difftrace), and the
    clamps and power in plain numpy. Returns (3, n) per-sample values, and with
    `with_ambiguous` also a mask of the samples where some light's |N.L| < 1e-9: there
    the specular term switches on or off with the sign of N.L (the equation counts it
    only where N.L > 0), so rounding alone decides, and the two evaluations may differ.
    """
    P = np.asarray(gb.position, np.float64)
    N = np.asarray(gb.normal, np.float64)
    ids = np.asarray(gb.object_id)
    vis = np.asarray(gb.visible)
    n = P.shape[1]
    # E is minus the primary ray's direction, recomputed here from the camera (one
    # sample per pixel, at its centre). Not eye - P: a hit a hair's breadth from the eye
    # (1e-252 away, found by the property search) makes that difference pure rounding.
    cam = scene.camera
    eye, look, up = (np.asarray(v, np.float64) for v in (cam.eye, cam.look_at, cam.up))
    fwd = (look - eye) / np.linalg.norm(look - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    tan_half = np.tan(np.deg2rad(float(cam.fov)) / 2)
    col, row = np.arange(n) % cam.width + 0.5, np.arange(n) // cam.width + 0.5
    x = (2 * col / cam.width - 1) * tan_half * cam.width / cam.height
    y = (1 - 2 * row / cam.height) * tan_half
    d = fwd[:, None] + x * right[:, None] + y * true_up[:, None]
    E = -d / np.linalg.norm(d, axis=0)
    A = np.asarray(scene.ambient, np.float64)
    out = np.zeros((3, n))
    ambiguous = np.zeros(n, bool)
    for s in range(n):
        if ids[s] >= len(scene.objects):
            out[:, s] = np.asarray(scene.background, np.float64)
            continue
        obj = scene.objects[ids[s]]
        ci, cs, es = (numpy_coefficient(obj, name, P[:, s]) for name in ("ci", "cs", "es"))
        cs, es = float(cs), float(es)
        b = A * ci
        for k, light in enumerate(scene.lights):
            if isinstance(light, dt.PointLight):
                L = np.asarray(light.position, np.float64) - P[:, s]
            else:
                L = -np.asarray(light.direction, np.float64)
            L = L / np.linalg.norm(L)
            I = np.asarray(light.intensity, np.float64)
            nl = float(N[:, s] @ L)
            ambiguous[s] |= abs(nl) < 1e-9
            if not vis[k, s] or nl <= 0:
                continue
            R = 2 * N[:, s] * nl - L
            re = float(R @ E[:, s])
            b = b + I * ci * nl + (I * cs * max(re, 0.0) ** es if re > 0 else 0.0)
        out[:, s] = b
    return (out, ambiguous) if with_ambiguous else out


def numpy_coefficient(obj, name, p):
    """Material coefficient `name` of `obj` at surface point `p`: its value, or its
    texture's, found here independently: the texture coordinates from the point (a
    sphere's longitude and latitude, a plane's axes), then the four texels around them,
    one at a time."""
    x = getattr(obj.material, name)
    if not isinstance(x, dt.Texture):
        return np.asarray(x, np.float64)
    if isinstance(obj, dt.Sphere):
        q = (p - np.asarray(obj.center, np.float64)) / float(obj.radius)
        u = 0.5 + math.atan2(q[0], -q[2]) / (2 * math.pi)
        v = math.acos(min(1.0, max(-1.0, q[1]))) / math.pi
        wrap_v = False
    else:
        rel = p - np.asarray(obj.point, np.float64)
        u, v = (
            float(rel @ np.asarray(obj.u_axis, np.float64)),
            float(rel @ np.asarray(obj.v_axis, np.float64)),
        )
        wrap_v = True
    values = np.asarray(x.values, np.float64)
    h, w = values.shape[:2]
    col, row = u * w - 0.5, v * h - 0.5
    c0, r0 = math.floor(col), math.floor(row)
    fc, fr = col - c0, row - r0
    out = 0.0
    for dr, wr in ((0, 1 - fr), (1, fr)):
        r = r0 + dr
        r = r % h if wrap_v else min(max(r, 0), h - 1)
        for dc, wc in ((0, 1 - fc), (1, fc)):
            out = out + wr * wc * values[r, (c0 + dc) % w]
    return out


def _equations(jaxpr):
    """Every equation of a (closed) jaxpr, those of its sub-jaxprs included."""
    for eqn in jaxpr.jaxpr.eqns if hasattr(jaxpr, "jaxpr") else jaxpr.eqns:
        yield eqn
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else (p,):
                if isinstance(sub, (jax.extend.core.ClosedJaxpr, jax.extend.core.Jaxpr)):
                    yield from _equations(sub)


def count_primitives(jaxpr, name):
    """How many equations of primitive `name` a jaxpr holds, sub-jaxprs included."""
    return sum(eqn.primitive.name == name for eqn in _equations(jaxpr))


def primitive_elements(jaxpr, name):
    """How many array elements the equations of primitive `name` compute, in total."""
    return sum(
        int(np.prod(v.aval.shape)) for e in _equations(jaxpr) if e.primitive.name == name for v in e.outvars
    )
