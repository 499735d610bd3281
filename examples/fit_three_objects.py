"""Three spheres on a plane, two coloured lights, shadows: fit all 20 parameters."""

import jax

jax.config.update("jax_enable_x64", True)

import difftrace as dt  # noqa: E402
import fitting  # noqa: E402

truth = dt.example_scene("three_spheres", size=64)  # shipped with difftrace
target = dt.render(truth)
print(dt.effects(truth))  # shadows on (the spheres shadow the plane), specular, ambient

start = truth.with_materials([dt.Material(0.5, 0.2, 10.0)] * len(truth.objects))
for solver in ("lm", "varpro"):
    r = fitting.fit(start, target, solver=solver, truth=truth)
    print(
        f"{solver}: {r.steps} steps, max relative error {r.max_relative_error():.2g}, "
        f"run {1e3 * r.run_s:.0f} ms (compile {r.compile_s:.1f} s)"
    )
print(r.summary())
