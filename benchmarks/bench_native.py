"""The native exact core (``backend="exact"``) against Embree on the default mesh: ratios.

In one process, same rays, alternating runs (``bench_intersect.timed``):

- ``scene.ray_intersect_preliminary`` / ``scene.ray_test`` on a scene holding the native
  shape vs one holding the default tessellation as a plain mesh: camera rays, incoherent rays
  and shadow rays (spawned from the native hits towards a point light and in random
  directions), for the teapot, a 10,000-patch grid of tori and a 100,000-patch terrain; the
  Dr.Jit exact kernel (``ExactIntersector``) on the same rays for scale;
- load time (the shape's construction: leaf bound and native shape, or tessellation) and the
  memory each backend keeps beyond the patches (the native shape: leaf nets, records and
  boxes; the mesh: its buffers);
- ``path`` render time with the native shape vs with the mesh on ``scenes/teapot.xml`` (and
  ``scenes/showcase.xml`` without ``--quick``), same spp.

Times are medians of warm runs (wall clock; the ``cpu`` column is the process CPU-time ratio,
less disturbed by other jobs on a shared machine). Usage::

    .venv/bin/python benchmarks/bench_native.py [--res 512] [--runs 3] [--quick]
"""

import argparse
import re
import time
from pathlib import Path

import mi_bezier  # noqa: F401  (selects LLVM, registers the plugins)
import drjit as dr
import mitsuba as mi
import numpy as np

from mi_bezier import load_bpt, models
from mi_bezier.exact import ExactIntersector
from mi_bezier.exact.build import build_tree
from mi_bezier.mesh.tessellation import default_max_error, tessellate
from mi_bezier.models import teapot_path
from mi_bezier.plugin import native
from mi_bezier.plugin.shape import plain_mesh

from bench_exact import light_above, spawned_rays
from bench_intersect import incoherent_rays, primary_rays, timed

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = teapot_path()  # the Newell teapot shipped in the package


def native_shape(cp):
    """The native exact shape of world-space control points ``cp`` (as ``backend="exact"``
    builds it) and the bytes it keeps beyond the patches."""
    tree = build_tree(cp)
    shape = native.create(tree, cp)
    # What BezierNative keeps beyond the patches' tensor: per leaf its net (51 floats), its
    # record (20 bytes), its box (24 bytes) and its patch for the records (4 bytes); per patch
    # the normal scale. (Embree's own hierarchy over the leaves is not counted.)
    leaves = tree.leaf_count
    extra = leaves * (51 * 4 + 20 + 24 + 4) + len(cp) * 4
    return shape, extra


def shadow_rays(scene, ray, light, seed=0):
    """Shadow rays from the hits of ``ray`` (``si.spawn_ray_to`` a point light and
    ``si.spawn_ray`` in random directions), as a path tracer spawns them."""
    si = scene.ray_intersect(ray)
    si = dr.gather(mi.SurfaceInteraction3f, si, dr.compress(si.is_valid()))
    return [(f"shadow {label}", rays) for label, rays in spawned_rays(si, light, seed)]


def model_rows(name, cp, ray_sets, runs):
    """Throughput ratios, load and memory of one model."""
    start = time.perf_counter()
    shape, extra = native_shape(cp)
    t_native = time.perf_counter() - start
    start = time.perf_counter()
    tess = tessellate(cp, default_max_error(cp))
    t_mesh = time.perf_counter() - start
    mesh_bytes = sum(a.nbytes for a in (tess.positions, tess.normals, tess.texcoords,
                                        tess.faces))
    exact_scene = mi.load_dict({"type": "scene", "s": shape})
    mesh_scene = mi.load_dict({"type": "scene", "m": plain_mesh(tess, "m")})
    kernel = ExactIntersector(cp)
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    ray_sets = ray_sets + shadow_rays(exact_scene, ray_sets[0][1], light_above(lo, hi))

    def scene_query(scene, ray, shadow):
        if shadow:
            return lambda: (dr.eval(scene.ray_test(ray)), dr.sync_thread())
        return lambda: (dr.eval(scene.ray_intersect_preliminary(ray).t), dr.sync_thread())

    def kernel_query(ray, shadow):
        query = kernel.test if shadow else kernel.intersect
        return lambda: (dr.eval(query(ray)), dr.sync_thread())

    rows = []
    for label, ray in ray_sets:
        shadow = label.startswith("shadow")
        fns = [scene_query(exact_scene, ray, shadow), scene_query(mesh_scene, ray, shadow),
               kernel_query(ray, shadow)]
        wall, cpu = timed(fns, runs, cpu=True)
        count = dr.width(ray)
        rows.append((name, len(cp), tess.faces.shape[0], label,
                     *(count / t / 1e6 for t in wall), wall[1] / wall[0], cpu[1] / cpu[0],
                     wall[2] / wall[0]))
    load = (name, kernel.leaf_count, t_native, t_mesh, extra, mesh_bytes)
    return rows, load


def with_backend(xml: str, backend: str) -> str:
    """A scene's XML with ``backend`` set on every ``bezier`` shape."""
    return re.sub(r'(<shape type="bezier">)',
                  rf'\1<string name="backend" value="{backend}"/>', xml)


def render_times(scene_file, spp, res, runs):
    """Seconds of ``path`` with the native shapes and with the meshes."""
    mi.file_resolver().prepend(str(scene_file.parent))
    xml = scene_file.read_text()
    out = []
    for backend in ("exact", "mesh"):
        scene = mi.load_string(with_backend(xml, backend), spp=str(spp), res_x=str(res[0]),
                               res_y=str(res[1]))
        out.append(lambda scene=scene: (dr.eval(mi.render(scene, spp=spp)), dr.sync_thread()))
    return timed(out, runs)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, default=512, help="rays per side (res² rays)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller models and renders")
    args = parser.parse_args()
    mi.set_variant("llvm_ad_rgb")
    if native.load() is None:
        raise SystemExit(f"the native core is not available: {native.unavailable_reason()}")

    rows, loads = [], []
    teapot = load_bpt(TEAPOT)
    lo, hi = teapot.reshape(-1, 3).min(0), teapot.reshape(-1, 3).max(0)
    models_ = [("teapot", teapot, [("camera", primary_rays([0, -9, 5], [0.2, 0, 1.5], args.res)),
                                   ("incoherent", incoherent_rays(lo, hi, args.res ** 2))])]
    tori = models.grid_of(models.torus(), 625)
    terrain = models.terrain(n=100 if args.quick else 316, size=20.0)
    for name, cp in ((f"tori-{len(tori) // 1000}k", tori),
                     (f"terrain-{len(terrain) // 1000}k", terrain)):
        lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
        centre, size = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        eye = centre + np.array([0.3, -0.9, 0.6]) * size
        models_.append((name, cp, [("camera", primary_rays(eye, centre, args.res)),
                                   ("incoherent", incoherent_rays(lo, hi, args.res ** 2))]))
    for name, cp, ray_sets in models_:
        r, load = model_rows(name, cp, ray_sets, args.runs)
        rows += r
        loads.append(load)

    print(f"\nNative exact shape vs Embree on the default mesh, {args.res}x{args.res} rays, "
          f"median of {args.runs} warm runs; ratio = mesh time / native time (target >= 1)")
    # native/Dr.Jit: the native core's speed over the Dr.Jit kernel's (same rays).
    print(f"{'model':<12} {'patches':>8} {'triangles':>10} {'rays':<16} {'native Mr/s':>11} "
          f"{'mesh Mr/s':>10} {'Dr.Jit Mr/s':>11} {'ratio':>6} {'(cpu)':>6} "
          f"{'native/Dr.Jit':>13}")
    for name, n, tris, label, m_native, m_mesh, m_kernel, ratio, ratio_cpu, vs_kernel in rows:
        print(f"{name:<12} {n:>8} {tris:>10} {label:<16} {m_native:>11.2f} {m_mesh:>10.2f} "
              f"{m_kernel:>11.2f} {ratio:>6.2f} {ratio_cpu:>6.2f} {vs_kernel:>13.2f}")
    print("\nLoad (leaf bound + native shape vs tessellation, s) and memory beyond the patches "
          "(native shape vs the mesh's buffers)")
    for name, leaves, t_native, t_mesh, extra, mesh_bytes in loads:
        print(f"{name:<12} leaves {leaves:>8}  load {t_native:6.2f} s vs {t_mesh:6.2f} s "
              f"({t_native / t_mesh:.2f})  memory {extra / 2**20:7.1f} MiB vs "
              f"{mesh_bytes / 2**20:7.1f} MiB ({extra / mesh_bytes:.2f})")

    print("\nRendering: path with the native shapes / path with the meshes (target <= 1)")
    spp = 4 if args.quick else 16
    scenes = [(ROOT / "scenes" / "teapot.xml", (400, 300))]
    if not args.quick:
        scenes.append((ROOT / "scenes" / "showcase.xml", (320, 200)))
    for scene_file, res in scenes:
        t_native, t_mesh = render_times(scene_file, spp, res, args.runs)
        print(f"{scene_file.name:<16} {res[0]}x{res[1]} {spp} spp: native {t_native:.2f} s, "
              f"mesh {t_mesh:.2f} s, ratio {t_native / t_mesh:.2f}")


if __name__ == "__main__":
    main()
