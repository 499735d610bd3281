"""A hand-fused reference renderer: the bar `render_speed.py` measures difftrace against.

One sample per pixel, spheres and planes, point lights, each pass one jitted program
written out component by component on ``(height, width)`` arrays, run in the same
process as the renderer it is compared with. No checks, no effects decisions, no
G-buffer pytree: only the arithmetic. It is not part of the package.
"""

import jax
import jax.numpy as jnp

import difftrace as dt


def _sphere_t(o, d, c, r):
    p = [o[i] - c[i] for i in range(3)]
    b = d[0] * p[0] + d[1] * p[1] + d[2] * p[2]
    f = [p[i] - b * d[i] for i in range(3)]  # the centre to the ray's nearest point
    disc = r * r - (f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    s = jnp.sqrt(jnp.maximum(disc, 0))
    t0, t1 = -b - s, -b + s
    t = jnp.where(t0 > 0, t0, jnp.where(t1 > 0, t1, jnp.inf))
    return jnp.where(disc >= 0, t, jnp.inf)


def _plane_t(o, d, q, n):
    den = d[0] * n[0] + d[1] * n[1] + d[2] * n[2]
    num = (q[0] - o[0]) * n[0] + (q[1] - o[1]) * n[1] + (q[2] - o[2]) * n[2]
    t = num / jnp.where(den != 0, den, 1)
    return jnp.where((den != 0) & (t > 0), t, jnp.inf)


def reference(scene: dt.Scene, shadows: tuple[bool, ...]):
    """``(geometry, shade)``: jitted functions of the scene's arrays; ``shade(*geometry(
    *geo_args), *mat_args)`` is the image. Returns them with their arguments."""
    cam = scene.camera
    h, w = cam.height, cam.width
    objs = scene.objects
    dtype = scene.dtype
    kinds = tuple(isinstance(o, dt.Sphere) for o in objs)
    geo = [
        (o.center, o.radius) if s else (o.point, o.normal / jnp.linalg.norm(o.normal))
        for o, s in zip(objs, kinds)
    ]
    lights = [light.position for light in scene.lights]

    def intersect(o, d, i, g):
        return _sphere_t(o, d, *g[i]) if kinds[i] else _plane_t(o, d, *g[i])

    @jax.jit
    def geometry(eye, look_at, up, fov, g, lp):
        f = look_at - eye
        f = f / jnp.linalg.norm(f)
        r = jnp.cross(f, up)
        r = r / jnp.linalg.norm(r)
        u = jnp.cross(r, f)
        th = jnp.tan(jnp.deg2rad(fov) / 2)
        x = (2 * (jnp.arange(w, dtype=dtype) + 0.5)[None, :] / w - 1) * th * (w / h)
        y = (1 - 2 * (jnp.arange(h, dtype=dtype) + 0.5)[:, None] / h) * th
        d = [f[i] + x * r[i] + y * u[i] for i in range(3)]
        inv = jax.lax.rsqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d = [c * inv for c in d]
        o = [eye[i] for i in range(3)]
        best, which = intersect(o, d, 0, g), jnp.zeros((h, w), jnp.int32)
        for i in range(1, len(objs)):
            t = intersect(o, d, i, g)
            closer = t < best
            best, which = jnp.where(closer, t, best), jnp.where(closer, i, which)
        hit = jnp.isfinite(best)
        t = jnp.where(hit, best, 0)
        p = [o[i] + t * d[i] for i in range(3)]
        n = [jnp.zeros_like(t)] * 3
        for i in range(len(objs)):
            if kinds[i]:
                ni = [(p[j] - g[i][0][j]) / g[i][1] for j in range(3)]
            else:
                ni = [g[i][1][j] for j in range(3)]
            n = [jnp.where(which == i, ni[j], n[j]) for j in range(3)]
        e = [-c for c in d]
        ne = n[0] * e[0] + n[1] * e[1] + n[2] * e[2]
        sign = jnp.where(ne < 0, -1.0, 1.0).astype(dtype)
        n, ne = [c * sign for c in n], ne * sign
        scale = 1 + jnp.maximum(jnp.maximum(jnp.abs(p[0]), jnp.abs(p[1])), jnp.abs(p[2]))
        s = [p[i] + 1e-4 * scale * n[i] for i in range(3)]
        out = []
        for k in range(len(lp)):
            v = [lp[k][i] - p[i] for i in range(3)]
            dist = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            v = [c / dist for c in v]
            ndl = n[0] * v[0] + n[1] * v[1] + n[2] * v[2]
            rde = 2 * ndl * ne - (v[0] * e[0] + v[1] * e[1] + v[2] * e[2])
            vis = jnp.ones((h, w), bool)
            if shadows[k]:
                blocked = intersect(s, v, 0, g) < dist
                for i in range(1, len(objs)):
                    blocked = blocked | (intersect(s, v, i, g) < dist)
                vis = ~(blocked & (ndl > 0))
            out += [jnp.where(vis & hit, ndl, 0), jnp.where(hit, rde, 0)]
        return which, hit, jnp.stack(out)

    @jax.jit
    def shade(which, hit, nd, ci, cs, es, intensity, ambient, background):
        def pick(values):
            out = jnp.broadcast_to(values[0], which.shape)
            for i in range(1, len(objs)):
                out = jnp.where(which == i, values[i], out)
            return out

        cs_, es_ = pick(cs), pick(es)
        power = []
        for k in range(len(lights)):
            ndl, rde = nd[2 * k], nd[2 * k + 1]
            ok = (rde > 0) & (ndl > 0)
            power.append(jnp.where(ok, jnp.exp(es_ * jnp.log(jnp.where(ok, rde, 1))), 0))
        img = []
        for c in range(3):
            diffuse = ambient[c] + sum(
                intensity[k][c] * jnp.maximum(nd[2 * k], 0) for k in range(len(lights))
            )
            specular = sum(intensity[k][c] * power[k] for k in range(len(lights)))
            img.append(jnp.where(hit, pick(ci[:, c]) * diffuse + cs_ * specular, background[c]))
        return jnp.stack(img, axis=-1)

    mats = [o.material for o in objs]
    geo_args = (cam.eye, cam.look_at, cam.up, cam.fov, geo, lights)
    mat_args = (
        jnp.stack([m.ci for m in mats]),
        jnp.stack([m.cs for m in mats]),
        jnp.stack([m.es for m in mats]),
        [light.intensity for light in scene.lights],
        scene.ambient,
        scene.background,
    )
    return geometry, shade, geo_args, mat_args
