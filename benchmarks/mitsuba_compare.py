"""difftrace against Mitsuba 3 doing the same work (prints a markdown table).

    pip install mitsuba==3.9.1
    python benchmarks/mitsuba_compare.py [--size 256] [--rounds 5]

Mitsuba renders the example scenes with the same equation, written as a Python BSDF
(`Falk` below: ``Ci*max(0, N.L) + Cs*max(0, R.E)**Es`` with the specular term only
where N.L > 0, two-sided), and an integrator that does exactly difftrace's work: one
camera ray a sample, one shadow ray a light where difftrace traces one (the lights
that `difftrace.effects` keeps shadowed), the ambient term ``A*Ci``, the background on
a miss. Its sampler puts the samples where difftrace's are (pixel centres, or the
centres of an n x n grid in each pixel), its film averages them with a box filter.
The plane is a square of side 2e4 (Mitsuba has no infinite plane). Variant
`llvm_ad_rgb` (Dr.Jit's LLVM backend, all cores), float32.

Rows, per scene: the forward render at 1 and 4x4 samples; the gradient of
``sum(w * image)`` (fixed random weights) w.r.t. every material, eagerly as research code
writes it (difftrace: `jax.grad` through `render`; Mitsuba: `dr.backward` through
`mi.render`); the same gradient jitted (difftrace only: `jax.jit(jax.grad(...))`, the
scene an argument). `ratio` is Mitsuba's time over difftrace's (above 1: difftrace is
faster). Each entry is the median over `--rounds` rounds that interleave every row of
both renderers, each round the median of repeated calls; compiling (the first call) is
excluded. The images at 1 sample are compared: the pixels that differ by more than 1e-3,
and the largest difference of the others.
"""

import argparse
import os
import platform
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _timing import alternating, ms  # noqa: E402

import difftrace as dt  # noqa: E402


def _mitsuba():
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError:
        sys.exit("mitsuba_compare: Mitsuba is not installed; run `pip install mitsuba==3.9.1` first")
    mi.set_variant("llvm_ad_rgb")
    return mi, dr


def _register(mi, dr):
    """The equation as a Mitsuba BSDF and difftrace's work as an integrator."""

    class Falk(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.ci = mi.Color3f(props["ci_r"], props["ci_g"], props["ci_b"])
            self.cs = mi.Float(props["cs"])
            self.es = mi.Float(props["es"])
            flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            self.m_components = [flags]
            self.m_flags = flags

        def eval(self, ctx, si, wo, active=True):
            side = dr.select(si.wi.z < 0, -1.0, 1.0)  # two-sided: the normal towards the eye
            ndotl = side * wo.z
            rdote = 2 * ndotl * (side * si.wi.z) - dr.dot(wo, si.wi)  # R = 2N(N.L) - L
            # max(0, x) as a select: Dr.Jit's maximum lowers to an LLVM intrinsic that the
            # LLVM 14 and 15 of Debian 12 cannot compile for x86-64
            power = dr.select((ndotl > 0) & (rdote > 0), dr.power(dr.select(rdote > 0, rdote, 1), self.es), 0)
            value = self.ci * dr.select(ndotl > 0, ndotl, 0) + self.cs * power
            return dr.select(active, value, 0)

        def eval_diffuse_reflectance(self, si, active=True):
            return self.ci

        def sample(self, ctx, si, sample1, sample2, active=True):
            return mi.BSDFSample3f(), mi.Color3f(0)

        def pdf(self, ctx, si, wo, active=True):
            return mi.Float(0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), mi.Float(0)

        def traverse(self, callback):
            for name in ("ci", "cs", "es"):
                callback.put(name, getattr(self, name), mi.ParamFlags.Differentiable)

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return "Falk[]"

    class Direct(mi.SamplingIntegrator):
        """One camera ray; per light, a shadow ray where asked, and the BSDF's value."""

        lights: list = []  # (position, intensity, shadowed), set before loading a scene
        ambient = 0.0
        background = (0.0, 0.0, 0.0)

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(ray, active)
            hit = si.is_valid()
            bsdf = si.bsdf(ray)
            ctx = mi.BSDFContext()
            out = mi.Color3f(self.ambient) * bsdf.eval_diffuse_reflectance(si, hit)
            for position, intensity, shadowed in self.lights:
                p = mi.Point3f(*position)
                lit = hit
                if shadowed:
                    lit = lit & ~scene.ray_test(si.spawn_ray_to(p), hit)
                wo = si.to_local(dr.normalize(p - si.p))
                out += mi.Color3f(*intensity) * bsdf.eval(ctx, si, wo, lit)
            out = dr.select(hit, out, mi.Color3f(*self.background))
            return out, mi.Bool(True), []

        def aov_names(self):
            return []

        def to_string(self):
            return "Direct[]"

    mi.register_bsdf("falk", lambda props: Falk(props))
    mi.register_integrator("direct_falk", lambda props: Direct(props))
    return Direct


def _rgb(x):
    a = np.broadcast_to(np.asarray(x, float), (3,))
    return tuple(float(v) for v in a)


def mitsuba_scene(mi, direct, scene, shadowed, samples):
    """`scene` (a difftrace `Scene` of spheres and planes) as a Mitsuba scene."""
    cam = scene.camera
    shapes = {}
    for i, obj in enumerate(scene.objects):
        m = obj.material
        ci = _rgb(m.ci)
        bsdf = {"type": "falk", "ci_r": ci[0], "ci_g": ci[1], "ci_b": ci[2], "cs": float(m.cs), "es": float(m.es)}
        if isinstance(obj, dt.Sphere):
            shapes[f"object{i}"] = {
                "type": "sphere",
                "center": [float(v) for v in obj.center],
                "radius": float(obj.radius),
                "bsdf": bsdf,
            }
        elif isinstance(obj, dt.Plane):
            n = np.asarray(obj.normal, float)
            n /= np.linalg.norm(n)
            p = np.asarray(obj.point, float)
            up = [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0]
            to_world = mi.ScalarTransform4f().look_at(origin=p, target=p + n, up=up) @ mi.ScalarTransform4f().scale(1e4)
            shapes[f"object{i}"] = {"type": "rectangle", "to_world": to_world, "bsdf": bsdf}
        else:
            raise SystemExit(f"mitsuba_compare: no Mitsuba shape for {type(obj).__name__}")
    if not all(isinstance(light, dt.PointLight) for light in scene.lights):
        raise SystemExit("mitsuba_compare: only point lights are written here")
    direct.lights = [
        (tuple(float(v) for v in light.position), _rgb(light.intensity), bool(s))
        for light, s in zip(scene.lights, shadowed)
    ]
    ambient = _rgb(scene.ambient)
    if len(set(ambient)) != 1:
        raise SystemExit("mitsuba_compare: a coloured ambient light is not written here")
    direct.ambient = ambient[0]
    direct.background = _rgb(scene.background)
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct_falk"},
            "sensor": {
                "type": "perspective",
                "fov": float(cam.fov),
                "fov_axis": "y",
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=[float(v) for v in cam.eye],
                    target=[float(v) for v in cam.look_at],
                    up=[float(v) for v in cam.up],
                ),
                "sampler": {"type": "stratified", "sample_count": samples * samples, "jitter": False},
                "film": {
                    "type": "hdrfilm",
                    "width": int(cam.width),
                    "height": int(cam.height),
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                },
            },
            **shapes,
        }
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    mi, dr = _mitsuba()
    direct = _register(mi, dr)
    kept = dt.keep_freed_memory()
    print(
        f"# mitsuba_compare: {args.size}x{args.size}, float32, jax {jax.__version__}, mitsuba {mi.__version__} "
        f"(llvm_ad_rgb), {os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
        f"keep_freed_memory={kept}"
    )
    print()
    print("| scene | work | difftrace ms | Mitsuba ms | ratio |")
    print("|---|---|---:|---:|---:|")
    notes = []
    for name in ("one_sphere", "three_spheres"):
        scene = dt.example_scene(name, size=args.size, dtype=jnp.float32)
        fx = dt.effects(scene)
        shadowed = [bool(s) for s in fx.shadows]
        w_np = np.random.default_rng(0).uniform(size=(args.size, args.size, 3)).astype(np.float32)
        w = jnp.asarray(w_np)
        mats = [o.material for o in scene.objects]

        def loss(m, s=scene):
            s = eqx.tree_at(lambda t: [o.material for o in t.objects], s, m)
            return jnp.sum(w * dt.render(s))

        jit_grad = jax.jit(jax.grad(loss))
        ms_scenes = {n: mitsuba_scene(mi, direct, scene, shadowed, n) for n in (1, 4)}
        params = mi.traverse(ms_scenes[1])
        keys = [k for k in params.keys() if k.split(".")[-1] in ("ci", "cs", "es")]
        w_mi = mi.TensorXf(w_np)

        def mi_render(n):
            img = mi.render(ms_scenes[n], spp=n * n)
            dr.eval(img)
            dr.sync_thread()
            return img

        def mi_grad():
            for k in keys:
                dr.enable_grad(params[k])
            params.update()
            img = mi.render(ms_scenes[1], params, spp=1)
            dr.backward(dr.sum(w_mi * img))
            dr.eval(*[dr.grad(params[k]) for k in keys])
            dr.sync_thread()
            for k in keys:
                dr.disable_grad(params[k])

        rows = {  # (difftrace, Mitsuba); the timed Mitsuba calls return nothing (they have synchronised)
            "render, 1 sample": (lambda: dt.render(scene), lambda: mi_render(1) is None),
            "render, 4x4 samples": (lambda: dt.render(scene, samples=4), lambda: mi_render(4) is None),
            "grad of a loss through render, eager": (lambda: jax.grad(loss)(mats), mi_grad),
            "the same gradient, jit": (lambda: jit_grad(mats, scene), None),
        }
        diff = np.abs(np.asarray(dt.render(scene)) - np.asarray(mi_render(1))).max(axis=-1)
        gb = dt.trace(scene)
        # beyond the square that stands for the plane: Mitsuba's ray misses, difftrace's hits
        far = (np.linalg.norm(np.asarray(gb.position), axis=0) > 5e3).reshape(diff.shape)
        off = diff > 1e-3
        notes.append(
            f"{name}: {(off & far).sum()} pixels differ on the plane's far edge (beyond Mitsuba's square), "
            f"{(off & ~far).sum()} of the other {(~far).sum()} by more than 1e-3 (a sample on a shadow's edge); "
            f"the rest by at most {diff[~off].max():.1e}"
        )
        fns = [f for pair in rows.values() for f in pair if f is not None]
        medians = iter(alternating(fns, rounds=args.rounds))
        for k, (_, theirs) in rows.items():
            t_ours = next(medians)
            if theirs is not None:
                t_theirs = next(medians)
                print(f"| {name} | {k} | {ms(t_ours)} | {ms(t_theirs)} | {t_theirs / t_ours:5.2f} |", flush=True)
            else:
                print(f"| {name} | {k} | {ms(t_ours)} | | |", flush=True)
    print()
    for n in notes:
        print(n)


if __name__ == "__main__":
    main()
