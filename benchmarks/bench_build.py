"""Build and render cost of the mesh backend (a script that prints a table, not a test).

For the Newell teapot and two procedural 10,000-patch models (a terrain, a grid of tori): subdivision + tessellation time and
triangle count at the default ``max_error`` and at 10x smaller, and the render time of a fixed
scene with the ``bezier`` shape against the same triangles loaded as a plain Mitsuba mesh.
Times are medians of several runs after a warm-up run (Dr.Jit's kernel cache warm).

Usage: python benchmarks/bench_build.py [--teapot PATH] [--runs N]
"""

import argparse
import statistics
import time
from pathlib import Path

import mi_bezier  # noqa: F401  (selects LLVM, registers the plugin)
import drjit as dr
import mitsuba as mi
import numpy as np

from mi_bezier import models
from mi_bezier import load_bpt
from mi_bezier.models import teapot_path
from mi_bezier.plugin.shape import plain_mesh
from mi_bezier.mesh.tessellation import default_max_error, tessellate

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = teapot_path()  # the Newell teapot shipped in the package


def median_time(fn, runs):
    fn()  # warm-up: kernels compiled and cached
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def scene_with(shape, lo, hi, res):
    centre, extent = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    origin = centre + extent * np.array([0.9, -1.1, 0.8])
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 35,
                   "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(),
                                                               target=centre.tolist(),
                                                               up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res},
                   "sampler": {"type": "independent", "sample_count": 16}},
        "light": {"type": "constant"},
        "shape": shape,
    })


def render_time(scene, runs):
    def render():
        image = mi.render(scene, spp=16)
        dr.eval(image)
        dr.sync_thread()
    return median_time(render, runs)


def bench_model(name, control_points, runs, res):
    lo = control_points.reshape(-1, 3).min(0)
    hi = control_points.reshape(-1, 3).max(0)
    default = default_max_error(control_points)
    rows = []
    for label, max_error in (("default", default), ("default/10", default / 10)):
        t = median_time(lambda: tessellate(control_points, max_error), runs)
        tess = tessellate(control_points, max_error)
        rows.append((name, label, f"{max_error:.3g}", control_points.shape[0],
                     tess.faces.shape[0], f"{t:.3f}"))
    tensor = mi.TensorXf(control_points.astype(np.float32).reshape(-1),
                         shape=control_points.shape)
    bezier = scene_with({"type": "bezier", "control_points": tensor, "flip_normals": False},
                        lo, hi, res)
    tess = bezier.shapes()[0].tessellation
    plain = scene_with(plain_mesh(tess), lo, hi, res)
    t_bezier, t_plain = render_time(bezier, runs), render_time(plain, runs)
    return rows, (name, res, f"{t_bezier:.3f}", f"{t_plain:.3f}", f"{t_bezier / t_plain:.3f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--teapot", default=str(TEAPOT))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--res", type=int, default=256)
    args = parser.parse_args()
    mi.set_variant("llvm_ad_rgb")

    cases = []
    if Path(args.teapot).is_file():
        cases.append(("teapot", load_bpt(args.teapot)))
    else:
        print(f"(teapot not found at {args.teapot}; skipped)")
    cases.append(("terrain-10k", models.terrain(n=100)))
    cases.append(("tori-10k", models.grid_of(models.torus(), 625)))

    build, render = [], []
    for name, cp in cases:
        rows, timing = bench_model(name, cp, args.runs, args.res)
        build += rows
        render.append(timing)

    print("Build (subdivision + tessellation), median of %d warm runs" % args.runs)
    print(f"{'model':<12} {'max_error':<11} {'value':>9} {'patches':>8} {'triangles':>10} "
          f"{'build s':>8}")
    for name, label, value, patches, tris, t in build:
        print(f"{name:<12} {label:<11} {value:>9} {patches:>8} {tris:>10} {t:>8}")
    print()
    print("Render, path tracer, 16 spp, same triangles: bezier shape vs plain mi.Mesh")
    print(f"{'model':<12} {'res':>5} {'bezier s':>9} {'plain s':>9} {'ratio':>7}")
    for name, res, tb, tp, ratio in render:
        print(f"{name:<12} {res:>5} {tb:>9} {tp:>9} {ratio:>7}")


if __name__ == "__main__":
    main()
