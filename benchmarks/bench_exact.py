"""Scorecard of the exact backend against the mesh backend (a script that prints ratios).

For each target of the exact backend, in one process on the same machine:

- throughput: exact intersector vs Embree on the default tessellation (same rays), for teapot
  primary and incoherent rays, a 10,000-patch grid of tori and a 100,000-patch terrain;
- memory: bytes the exact backend keeps vs the default mesh's buffers (positions, normals, uv,
  faces);
- build: exact build time vs tessellation time (warm), per model;
- rendering: ``exact_path`` vs ``path`` on ``scenes/teapot.xml`` and ``scenes/showcase.xml``.

Times are medians of warm runs. Usage::

    .venv/bin/python benchmarks/bench_exact.py [--res 512] [--runs 3] [--quick]
"""

import argparse
import time
from pathlib import Path

import mi_bezier  # noqa: F401  (selects LLVM, registers the plugins)
import drjit as dr
import mitsuba as mi
import numpy as np

from mi_bezier import load_bpt, models
from mi_bezier.exact import ExactIntersector
from mi_bezier.mesh.tessellation import default_max_error, tessellate
from mi_bezier.plugin.shape import plain_mesh

from bench_intersect import incoherent_rays, primary_rays, timed

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = ROOT.parent / "shared" / "data" / "teapot.bpt"


def seconds(fn, runs):
    fn()
    ts = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - start)
    return float(np.median(ts))


def mesh_bytes(tess):
    return sum(a.nbytes for a in (tess.positions, tess.normals, tess.texcoords, tess.faces))


def model_row(name, cp, rays, runs):
    """Throughput, memory and build ratios of one model."""
    t_tess = seconds(lambda: tessellate(cp, default_max_error(cp)), runs)
    t_exact_build = seconds(lambda: ExactIntersector(cp), runs)
    tess = tessellate(cp, default_max_error(cp))
    exact = ExactIntersector(cp)
    scene = mi.load_dict({"type": "scene", "m": plain_mesh(tess, "m")})
    out = dict(name=name, patches=len(cp), triangles=tess.faces.shape[0],
               memory=exact.memory_bytes / mesh_bytes(tess),
               build=t_exact_build / t_tess, t_build=t_exact_build, t_tess=t_tess)
    for label, ray in rays:
        def run_exact():
            dr.eval(exact.intersect(ray))
            dr.sync_thread()

        def run_embree():
            pi = scene.ray_intersect_preliminary(ray)
            dr.eval(pi.t, pi.prim_uv, pi.prim_index)
            dr.sync_thread()

        t_exact, t_embree = timed((run_exact, run_embree), runs)
        count = dr.width(ray)
        out[label] = (count / t_exact / 1e6, count / t_embree / 1e6)
    return out


def render_ratio(scene_file, spp, res, runs):
    """Seconds of ``exact_path`` and ``path`` on a scene (same spp, resolution)."""
    scene = mi.load_file(str(scene_file))
    params = mi.traverse(scene)
    sensor = scene.sensors()[0]
    film = sensor.film()
    if res is not None:
        key = [k for k in params.keys() if k.endswith("film.size")]
        if key:
            params[key[0]] = res
            params.update()
    out = []
    for name in ("exact_path", "path"):
        integrator = mi.load_dict({"type": name})
        out.append(seconds(lambda: dr.eval(mi.render(scene, integrator=integrator, spp=spp)),
                           runs))
    return out, tuple(film.size())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, default=512, help="rays per side (res² rays)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller models and renders")
    args = parser.parse_args()
    mi.set_variant("llvm_ad_rgb")

    rows = []
    if TEAPOT.is_file():
        teapot = load_bpt(TEAPOT)
        lo, hi = teapot.reshape(-1, 3).min(0), teapot.reshape(-1, 3).max(0)
        rows.append(model_row("teapot", teapot, [
            ("primary", primary_rays([0, -9, 5], [0.2, 0, 1.5], args.res)),
            ("incoherent", incoherent_rays(lo, hi, args.res ** 2))], args.runs))
    tori = models.grid_of(models.torus(), 625)
    n_terrain = 100 if args.quick else 316
    terrain = models.terrain(n=n_terrain, size=20.0)
    for name, cp in ((f"tori-{len(tori) // 1000}k", tori),
                     (f"terrain-{len(terrain) // 1000}k", terrain)):
        lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
        centre, size = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        eye = centre + np.array([0.3, -0.9, 0.6]) * size
        rows.append(model_row(name, cp, [("primary", primary_rays(eye, centre, args.res))],
                              args.runs))

    print(f"\nExact backend vs mesh backend, {args.res}x{args.res} rays, median of "
          f"{args.runs} warm runs (ratios: exact / mesh; targets: throughput >= 1, "
          "memory <= 0.1, build <= 0.2)")
    print(f"{'model':<14} {'patches':>8} {'triangles':>10} {'rays':<11} {'exact Mr/s':>10} "
          f"{'embree Mr/s':>11} {'ratio':>6} {'memory':>7} {'build':>6}")
    for r in rows:
        for label in ("primary", "incoherent"):
            if label in r:
                e, m = r[label]
                print(f"{r['name']:<14} {r['patches']:>8} {r['triangles']:>10} {label:<11} "
                      f"{e:>10.2f} {m:>11.2f} {e / m:>6.2f} {r['memory']:>7.3f} "
                      f"{r['build']:>6.2f}")
    print("build: exact build s / tessellation s = "
          + ", ".join(f"{r['name']} {r['t_build']:.2f}/{r['t_tess']:.2f}" for r in rows))

    print("\nRendering: exact_path / path (target <= 1.5)")
    spp = 4 if args.quick else 16
    for scene_file, res in ((ROOT / "scenes" / "teapot.xml", None),
                            (ROOT / "scenes" / "showcase.xml", [320, 200])):
        (t_exact, t_path), size = render_ratio(scene_file, spp, res, args.runs)
        print(f"{scene_file.name:<20} {size[0]}x{size[1]} {spp} spp: exact_path {t_exact:.2f} s, "
              f"path {t_path:.2f} s, ratio {t_exact / t_path:.2f}")


if __name__ == "__main__":
    main()
