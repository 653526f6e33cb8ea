"""Scorecard of the exact backend against the mesh backend (a script that prints ratios).

For each target of the exact backend, in one process on the same machine:

- throughput: exact intersector vs Embree on the default tessellation (same rays), for teapot
  primary and incoherent rays, a 10,000-patch grid of tori and a 100,000-patch terrain;
- shadow rays: ``ExactIntersector.test`` vs Embree's ``scene.ray_test`` on rays spawned from
  the exact hits (``si.spawn_ray_to`` a point light, ``si.spawn_ray`` in random directions);
- memory: bytes the exact backend keeps vs the default mesh's buffers (positions, normals, uv,
  faces), also for a 40,000-patch grid of tori (memory and build only), and bytes per leaf;
- build: exact build time vs tessellation time (warm), per model;
- rendering: ``exact_path`` vs ``path`` on ``scenes/teapot.xml`` and ``scenes/showcase.xml``.

The exact rows are given for the default tree (the build picks fine leaves,
``NEWTON_FLATNESS`` or ``--fine``, where their tree is small, else ``COARSE_FLATNESS``) and for
the other of the two criteria.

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
from mi_bezier.exact.build import COARSE_FLATNESS, NEWTON_FLATNESS
from mi_bezier.mesh.tessellation import default_max_error, tessellate
from mi_bezier.models import teapot_path
from mi_bezier.plugin.shape import plain_mesh

from bench_intersect import incoherent_rays, primary_rays, timed

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = teapot_path()  # the Newell teapot shipped in the package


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


def shadow_rays(exact, ray, light, seed=0):
    """Shadow rays as ``exact_path`` spawns them: from the exact hits of ``ray`` (surface
    points, ``si.spawn_ray_to`` / ``si.spawn_ray``) towards the point ``light`` and in random
    directions. Returns ``[(label, rays), ...]``."""
    valid, _, uv, patch = exact.intersect(ray)
    index = dr.compress(valid)
    count = dr.width(index)
    uv = mi.Point2f(dr.gather(mi.Float, mi.Float(uv.x), index),
                    dr.gather(mi.Float, mi.Float(uv.y), index))
    geometry = exact.surface(uv, dr.gather(mi.UInt32, mi.UInt32(patch), index))
    si = dr.zeros(mi.SurfaceInteraction3f, count)
    si.p, si.n = mi.Point3f(geometry["p"]), mi.Normal3f(geometry["n"])
    return spawned_rays(si, light, seed)


def spawned_rays(si, light, seed=0):
    """Rays spawned from the surface points ``si`` towards the point ``light`` and in random
    directions: ``[("to light", rays), ("random", rays)]``."""
    count = dr.width(si.p)
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(count, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    out = [("to light", si.spawn_ray_to(mi.Point3f(*(float(c) for c in light)))),
           ("random", si.spawn_ray(mi.Vector3f(*w.T.astype(np.float32))))]
    for _, r in out:
        dr.eval(r)
    return out


def model_row(name, cp, rays, runs, fine_flatness, light=None):
    """Throughput, memory, build and shadow-ray ratios of one model, for the default tree and
    the other criterion (``fine_flatness`` or ``COARSE_FLATNESS``)."""
    t_tess = seconds(lambda: tessellate(cp, default_max_error(cp)), runs)
    # The default tree (its criterion chosen by the build), and the other criterion.
    chosen = ExactIntersector(cp).tree.leaf_flatness
    trees = [("default", None),
             ("other", COARSE_FLATNESS if chosen == fine_flatness else fine_flatness)]
    t_build = [seconds(lambda: ExactIntersector(cp, leaf_flatness=f), runs) for _, f in trees]
    tess = tessellate(cp, default_max_error(cp))
    exact = [ExactIntersector(cp, leaf_flatness=f) for _, f in trees]
    scene = mi.load_dict({"type": "scene", "m": plain_mesh(tess, "m")})
    out = dict(name=name, patches=len(cp), triangles=tess.faces.shape[0],
               leaves=[X.leaf_count for X in exact],
               per_leaf=[X.memory_bytes / X.leaf_count for X in exact],
               flatness=[X.tree.leaf_flatness for X in exact],
               memory=[X.memory_bytes / mesh_bytes(tess) for X in exact],
               build=[t / t_tess for t in t_build], t_build=t_build, t_tess=t_tess, rays={},
               shadow={})

    def embree_intersect(ray):
        pi = scene.ray_intersect_preliminary(ray)
        dr.eval(pi.t, pi.prim_uv, pi.prim_index)
        dr.sync_thread()

    def embree_test(ray):
        dr.eval(scene.ray_test(ray))
        dr.sync_thread()

    def compare(ray, query, embree):
        """Mrays/s (wall) of each exact tree and of Embree on ``ray`` (alternating runs), and
        the exact trees' ratios to Embree in CPU time."""
        fns = [lambda X=X: (dr.eval(query(X, ray)), dr.sync_thread()) for X in exact]
        wall, cpu = timed(fns + [lambda: embree(ray)], runs, cpu=True)
        count = dr.width(ray)
        return [count / t / 1e6 for t in wall], [cpu[-1] / c for c in cpu[:-1]]

    for label, ray in rays:
        out["rays"][label] = compare(ray, lambda X, r: X.intersect(r), embree_intersect)
    if light is not None:
        for label, ray in shadow_rays(exact[0], rays[0][1], light):
            out["shadow"][label] = compare(ray, lambda X, r: X.test(r), embree_test)
    return out


def print_rows(rows, fine_flatness):
    """The scorecard table: per model and ray set, each tree's ratio to Embree."""
    print(f"{'model':<14} {'patches':>8} {'triangles':>10} {'rays':<17} {'embree Mr/s':>11} "
          f"{'default Mr/s':>12} {'ratio':>6} {'(cpu)':>6} {'other Mr/s':>11} {'ratio':>6} "
          f"{'(cpu)':>6}")
    for r in rows:
        for kind, table in (("", r["rays"]), ("shadow ", r["shadow"])):
            for label, ((e_default, e_fine, m), (c_default, c_fine)) in table.items():
                print(f"{r['name']:<14} {r['patches']:>8} {r['triangles']:>10} "
                      f"{kind + label:<17} {m:>11.2f} {e_default:>12.2f} {e_default / m:>6.2f} "
                      f"{c_default:>6.2f} {e_fine:>11.2f} {e_fine / m:>6.2f} "
                      f"{c_fine:>6.2f}")
    print("\nMemory and build (exact / mesh) of the default tree (its leaf_flatness chosen by "
          f"the build: {fine_flatness} where the fine tree is small, else {COARSE_FLATNESS}) and "
          "of the other criterion; targets: memory <= 0.1, build <= 0.2")
    print(f"{'model':<14} {'flatness':>8} {'leaves':>9} {'B/leaf':>6} {'memory':>7} {'build':>6} | "
          f"{'flatness':>8} {'leaves':>9} {'B/leaf':>6} {'memory':>7} {'build':>6}")
    for r in rows:
        print(f"{r['name']:<14} " + " | ".join(
            f"{r['flatness'][k]:>8} {r['leaves'][k]:>9} {r['per_leaf'][k]:>6.1f} "
            f"{r['memory'][k]:>7.3f} {r['build'][k]:>6.2f}" for k in (0, 1)))
    print("build: exact build s (default, other) / tessellation s = "
          + ", ".join(f"{r['name']} {r['t_build'][0]:.2f}, {r['t_build'][1]:.2f} / "
                      f"{r['t_tess']:.2f}" for r in rows))


def memory_row(name, cp, runs):
    """Memory and build ratios of the default tree only (no rays): for models too large to
    trace in the scorecard's time."""
    t_tess = seconds(lambda: tessellate(cp, default_max_error(cp)), runs)
    t_build = seconds(lambda: ExactIntersector(cp), runs)
    tess = tessellate(cp, default_max_error(cp))
    X = ExactIntersector(cp)
    return dict(name=name, flatness=X.tree.leaf_flatness, leaves=X.leaf_count,
                per_leaf=X.memory_bytes / X.leaf_count,
                memory=X.memory_bytes / mesh_bytes(tess), build=t_build / t_tess)


def light_above(lo, hi):
    """A point light above and in front of the box ``[lo, hi]`` (outside it)."""
    centre, size = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    return centre + np.array([0.4, -0.6, 0.9]) * size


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
        out.append(seconds(lambda: (dr.eval(mi.render(scene, integrator=integrator, spp=spp)),
                                    dr.sync_thread()), runs))
    return out, tuple(film.size())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, default=512, help="rays per side (res² rays)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller models and renders")
    parser.add_argument("--fine", type=float, default=NEWTON_FLATNESS,
                        help="leaf_flatness of the finer tree compared with the default one")
    args = parser.parse_args()
    mi.set_variant("llvm_ad_rgb")

    rows = []
    if TEAPOT.is_file():
        teapot = load_bpt(TEAPOT)
        lo, hi = teapot.reshape(-1, 3).min(0), teapot.reshape(-1, 3).max(0)
        rows.append(model_row("teapot", teapot, [
            ("primary", primary_rays([0, -9, 5], [0.2, 0, 1.5], args.res)),
            ("incoherent", incoherent_rays(lo, hi, args.res ** 2))], args.runs, args.fine,
            light=light_above(lo, hi)))
    tori = models.grid_of(models.torus(), 625)
    n_terrain = 100 if args.quick else 316
    terrain = models.terrain(n=n_terrain, size=20.0)
    for name, cp in ((f"tori-{len(tori) // 1000}k", tori),
                     (f"terrain-{len(terrain) // 1000}k", terrain)):
        lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
        centre, size = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        eye = centre + np.array([0.3, -0.9, 0.6]) * size
        rows.append(model_row(name, cp, [("primary", primary_rays(eye, centre, args.res))],
                              args.runs, args.fine, light=light_above(lo, hi)))

    print(f"\nExact backend vs mesh backend (Embree on the default mesh), {args.res}x{args.res} "
          f"rays, median of {args.runs} warm runs; ratio = exact / Embree (target >= 1); "
          "shadow rays: ExactIntersector.test vs scene.ray_test, spawned from the exact hits "
          "of the first ray set")
    print_rows(rows, args.fine)
    if not args.quick:
        r = memory_row("tori-40k", models.grid_of(models.torus(), 2500), args.runs)
        print(f"{r['name']:<14} {r['flatness']:>8} {r['leaves']:>9} {r['per_leaf']:>6.1f} "
              f"{r['memory']:>7.3f} {r['build']:>6.2f}   (default tree only, no rays)")

    print("\nRendering: exact_path / path (target <= 1.5)")
    spp = 4 if args.quick else 16
    for scene_file, res in ((ROOT / "scenes" / "teapot.xml", None),
                            (ROOT / "scenes" / "showcase.xml", [320, 200])):
        (t_exact, t_path), size = render_ratio(scene_file, spp, res, args.runs)
        print(f"{scene_file.name:<20} {size[0]}x{size[1]} {spp} spp: exact_path {t_exact:.2f} s, "
              f"path {t_path:.2f} s, ratio {t_exact / t_path:.2f}")


if __name__ == "__main__":
    main()
