"""Throughput of the exact intersector against Embree on the mesh backend's tessellation.

Same process, same rays; Embree traces ``scene.ray_intersect_preliminary`` on the certified
tessellation at ``max_error = 1e-4`` of the bounding-box diagonal. Times are medians over several
runs after a warm-up run (kernel compilation excluded), exact and Embree runs alternating so that
load from other jobs hits both alike. Prints a table; not a test.

    .venv/bin/python benchmarks/bench_intersect.py [--res 1024] [--runs 5]
"""

import argparse
import time

import mi_bezier  # noqa: F401  (selects a working libLLVM before Mitsuba starts)
import drjit as dr
import mitsuba as mi
import numpy as np

from mi_bezier import load_bpt
from mi_bezier.exact import ExactIntersector
from mi_bezier.mesh.tessellation import tessellate
from mi_bezier.plugin.shape import plain_mesh
from mi_bezier.models import teapot_path

TEAPOT = teapot_path()  # the Newell teapot shipped in the package


def wavy_grid(n=100):
    """``n × n`` bicubic patches of a height field with C0 seams (shared boundary points)."""
    m = 3 * n + 1
    x, y = np.meshgrid(np.linspace(0, n, m), np.linspace(0, n, m), indexing="ij")
    z = 0.4 * np.sin(0.7 * x) * np.cos(0.5 * y) + 0.2 * np.sin(1.3 * x + 0.9 * y)
    grid = np.stack([x, y, z], axis=-1)
    i = 3 * np.arange(n)
    rows = i[:, None, None, None] + np.arange(4)[None, None, :, None]
    cols = i[None, :, None, None] + np.arange(4)[None, None, None, :]
    patches = grid[rows, cols]                           # (n, n, 4, 4, 3)
    return patches.reshape(-1, 4, 4, 3)


def mesh_scene(cp, max_error):
    tess = tessellate(cp, max_error)
    mesh = plain_mesh(tess, "m")
    scene = mi.load_dict({"type": "scene", "m": mesh})
    return scene, tess.positions.nbytes + tess.faces.nbytes, tess.faces.shape[0]


def primary_rays(origin, target, res, fov=35.0):
    sensor = mi.load_dict({
        "type": "perspective", "fov": fov,
        "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target, up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": res, "height": res}})
    idx = dr.arange(mi.UInt32, res * res)
    pos = (mi.Point2f(mi.Float(idx % res), mi.Float(idx // res)) + 0.5) / res
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    ray = mi.Ray3f(ray)
    dr.eval(ray)
    return ray


def incoherent_rays(lo, hi, count, seed=0):
    """Random origins in the box (inflated by 20 %) and random directions."""
    rng = np.random.default_rng(seed)
    centre, half = 0.5 * (lo + hi), 0.6 * (hi - lo)
    o = centre + (2 * rng.random((count, 3)) - 1) * half
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    dr.eval(ray)
    return ray


def timed(fns, runs, cpu=False):
    """Median seconds of each function. The runs alternate between the functions, so that on
    a shared machine a burst of other work slows all of them alike (the ratio stays fair).

    Args:
        fns: functions without arguments.
        runs: timed runs of each (after one warm-up run).
        cpu: also return the median CPU seconds of the process (all its threads, Dr.Jit's
            pool included), which other jobs on the machine disturb less than wall time.

    Returns:
        A list of median wall seconds, or with ``cpu`` a pair of lists ``(wall, cpu)``.
    """
    for fn in fns:
        fn()                                           # warm-up: compiles the kernel
    times = [[] for _ in fns]
    cpu_times = [[] for _ in fns]
    for _ in range(runs):
        for fn, ts, cs in zip(fns, times, cpu_times):
            start, cpu_start = time.perf_counter(), time.process_time()
            fn()
            ts.append(time.perf_counter() - start)
            cs.append(time.process_time() - cpu_start)
    wall = [float(np.median(ts)) for ts in times]
    return (wall, [float(np.median(cs)) for cs in cpu_times]) if cpu else wall


def bench(name, cp, ray, runs):
    pts = cp.reshape(-1, 3)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    exact = ExactIntersector(cp)
    scene, mesh_bytes, faces = mesh_scene(cp, 1e-4 * diag)

    def run_exact():
        result = exact.intersect(ray)
        dr.eval(result)
        dr.sync_thread()
        return result

    def run_embree():
        pi = scene.ray_intersect_preliminary(ray)
        dr.eval(pi.t, pi.prim_uv, pi.prim_index)
        dr.sync_thread()
        return pi

    count = dr.width(ray)
    t_exact, t_embree = timed((run_exact, run_embree), runs)
    valid = run_exact()[0].numpy()
    hits = run_embree().is_valid().numpy()
    return dict(name=name, patches=len(cp), leaves=exact.leaf_count, triangles=faces,
                exact=count / t_exact / 1e6, embree=count / t_embree / 1e6,
                exact_mb=exact.memory_bytes / 2 ** 20, mesh_mb=mesh_bytes / 2 ** 20,
                agree=float(np.mean(valid == hits)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, default=1024)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--variant", default="llvm_ad_rgb")
    args = parser.parse_args()
    mi.set_variant(args.variant)

    teapot = load_bpt(TEAPOT)
    lo, hi = teapot.reshape(-1, 3).min(0), teapot.reshape(-1, 3).max(0)
    grid = wavy_grid(100)
    rows = [
        bench("teapot primary", teapot,
              primary_rays([0, -9, 5], [0.2, 0, 1.5], args.res), args.runs),
        bench("teapot incoherent", teapot, incoherent_rays(lo, hi, args.res ** 2), args.runs),
        bench("grid 100x100 primary", grid,
              primary_rays([-20, -20, 40], [50, 50, 0], args.res, fov=50), args.runs),
    ]
    print(f"\n{args.res}x{args.res} rays, variant {args.variant}, median of {args.runs} runs")
    header = (f"{'case':24s} {'patches':>7s} {'leaves':>7s} {'triangles':>9s} "
              f"{'exact Mr/s':>10s} {'embree Mr/s':>11s} {'ratio':>6s} "
              f"{'exact MiB':>9s} {'mesh MiB':>8s} {'hit agree':>9s}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['name']:24s} {r['patches']:7d} {r['leaves']:7d} {r['triangles']:9d} "
              f"{r['exact']:10.2f} {r['embree']:11.2f} {r['exact'] / r['embree']:6.2f} "
              f"{r['exact_mb']:9.2f} {r['mesh_mb']:8.2f} {r['agree']:9.5f}")
    print("mesh MiB: vertex and index buffers only (Embree's BVH comes on top).")


if __name__ == "__main__":
    main()
