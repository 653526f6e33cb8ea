"""The mesh backend at scale: time and peak memory of the tessellation of large models (a script
that prints a table, not a test).

Models: grids of tori (16 patches each; 10,000, 40,000 and 100,000 patches) and a 1000 x 1000
patch terrain, at the default ``max_error`` (1e-4 of the bounding-box diagonal). Each size runs
in a subprocess of its own, so that peak memories are separate: the peak is the process's
high-water mark (``VmHWM``) during :func:`~mi_bezier.mesh.tessellation.tessellate` minus its
resident memory just before (the model's control points are input, not counted), and the budget
is 3x the final mesh buffers + 300 MiB. Times are wall clock after a warm-up tessellation of
one torus (Dr.Jit's kernels compiled and traced), best and median of ``--runs`` runs; the
machine may be shared, so compare the CPU time too.

``--shape`` also loads the model as a ``bezier`` shape through ``mi.load_dict`` from a float32
``mi.TensorXf`` made before (the whole load, everything the shape keeps; wall and CPU time, peak
memory against the same budget) and renders it (256 x 256, 4 spp, ``path``).

Usage: python benchmarks/bench_scale.py [--quick] [--runs N] [--shape] [--case NAME:PATCHES]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

#: (model, patches) of the full benchmark, and of ``--quick``.
CASES = [("tori", 10_000), ("tori", 40_000), ("tori", 100_000), ("terrain", 1_000_000)]
QUICK = [("tori", 1_024), ("tori", 4_096), ("terrain", 10_000)]

MIB = float(1 << 20)


def build_model(name, patches):
    from mi_bezier import models
    if name == "tori":
        return models.grid_of(models.torus(), patches // 16)
    if name == "terrain":
        side = int(round(patches ** 0.5))
        return models.terrain(n=side)
    raise SystemExit(f"unknown model {name!r} (tori, terrain)")


def memory(field):
    """``VmRSS`` or ``VmHWM`` of this process, in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak():
    """Reset the high-water mark to the current RSS (Linux ``clear_refs``); False if refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def run_case(name, patches, runs, shape):
    """Measure one model in this process; returns a dict (printed as JSON by ``--case``)."""
    import mi_bezier  # noqa: F401  (selects LLVM, registers the plugin)
    import numpy as np
    from mi_bezier import models
    from mi_bezier.mesh.tessellation import tessellate

    started = time.perf_counter()
    tessellate(models.torus())                      # warm-up: kernels compiled and traced
    warm_up = time.perf_counter() - started
    cp = build_model(name, patches)
    record = dict(model=name, patches=int(cp.shape[0]), warm_up_s=warm_up,
                  model_mib=cp.nbytes / MIB)

    # ---- Peak memory and time of the first run ----
    exact_peak = reset_peak()
    base = memory("VmRSS")
    started, cpu = time.perf_counter(), time.process_time()
    mesh = tessellate(cp)
    times, cpus = [time.perf_counter() - started], [time.process_time() - cpu]
    peak = (memory("VmHWM") if exact_peak else float("nan")) - base
    buffers = _buffers(mesh)
    kept = (mesh.leaves.patch_index.nbytes + mesh.leaves.uv_min.nbytes
            + mesh.leaves.depth.nbytes + mesh.patch_depth.nbytes) / MIB
    record.update(triangles=int(mesh.faces.shape[0]), vertices=int(mesh.positions.shape[0]),
                  buffers_mib=buffers, leaves_mib=kept, peak_mib=peak,
                  budget_mib=3 * buffers + 300, certified=mesh.certified_error <= mesh.max_error)
    del mesh
    for _ in range(runs - 1):
        started, cpu = time.perf_counter(), time.process_time()
        tessellate(cp)
        times.append(time.perf_counter() - started)
        cpus.append(time.process_time() - cpu)
    record.update(time_best_s=min(times), time_median_s=statistics.median(times),
                  time_max_s=max(times), cpu_best_s=min(cpus))

    if shape:
        record.update(_load_and_render(cp))
    return record


def _load_and_render(cp):
    """Load ``cp`` as a ``bezier`` shape (time and peak memory of the whole load) and render it."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    mi.set_variant("llvm_ad_rgb")
    tensor = mi.TensorXf(cp.astype(np.float32).reshape(-1), shape=cp.shape)
    exact_peak = reset_peak()
    base = memory("VmRSS")
    started, cpu = time.perf_counter(), time.process_time()
    shape = mi.load_dict({"type": "bezier", "control_points": tensor})
    load, load_cpu = time.perf_counter() - started, time.process_time() - cpu
    peak = (memory("VmHWM") if exact_peak else float("nan")) - base
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    centre, extent = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    origin = centre + extent * np.array([0.35, -0.55, 0.45])
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=origin.tolist(), target=centre.tolist(), up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 256, "height": 256},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "light": {"type": "constant"}, "shape": shape})
    started = time.perf_counter()
    image = mi.render(scene, spp=4)
    dr.eval(image)
    dr.sync_thread()
    render = time.perf_counter() - started
    mean = float(np.mean(np.array(image)))
    return dict(load_s=load, load_cpu_s=load_cpu, load_peak_mib=peak,
                load_budget_ok=bool(peak <= 3 * _buffers(shape.tessellation) + 300),
                render_s=render, render_mean=mean)


def _buffers(mesh):
    """MiB of a tessellation's mesh arrays."""
    return sum(a.nbytes for a in (mesh.positions, mesh.normals, mesh.texcoords, mesh.faces,
                                  mesh.face_patch_index, mesh.vertex_patch_index)) / MIB


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument("--runs", type=int, default=3, help="timed runs per size")
    parser.add_argument("--shape", action="store_true",
                        help="also load as a bezier shape and render (256², 4 spp, path)")
    parser.add_argument("--case", help="NAME:PATCHES, measured in this process (JSON out)")
    args = parser.parse_args()

    if args.case:
        name, patches = args.case.split(":")
        print(json.dumps(run_case(name, int(patches), max(1, args.runs), args.shape)))
        return

    rows = []
    for name, patches in (QUICK if args.quick else CASES):
        command = [sys.executable, os.path.abspath(__file__), "--case", f"{name}:{patches}",
                   "--runs", str(args.runs)] + (["--shape"] if args.shape else [])
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            print(f"{name} {patches}: failed\n{result.stderr[-2000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(result.stdout.strip().splitlines()[-1]))
        print_rows(rows[-1:], header=len(rows) == 1)
    if not rows:
        sys.exit(1)


def print_rows(rows, header=True):
    if header:
        print("Tessellation at the default max_error; times after a warm-up, wall clock "
              "(best / median of the runs, CPU of the best); peak = high-water mark minus the "
              "RSS before, budget = 3 x buffers + 300 MiB")
        print(f"{'model':<8} {'patches':>9} {'triangles':>10} {'best s':>7} {'median':>7} "
              f"{'cpu s':>7} {'Mtri/s':>7} {'buffers':>8} {'peak':>7} {'budget':>7}"
              f"{'  load s   cpu s  load peak  render s' if 'load_s' in rows[0] else ''}")
    for r in rows:
        line = (f"{r['model']:<8} {r['patches']:>9} {r['triangles']:>10} "
                f"{r['time_best_s']:>7.2f} {r['time_median_s']:>7.2f} {r['cpu_best_s']:>7.2f} "
                f"{r['triangles'] / r['time_best_s'] / 1e6:>7.2f} {r['buffers_mib']:>7.0f}M "
                f"{r['peak_mib']:>6.0f}M {r['budget_mib']:>6.0f}M")
        if "load_s" in r:
            line += (f"  {r['load_s']:>6.2f} {r['load_cpu_s']:>7.2f} {r['load_peak_mib']:>8.0f}M "
                     f"{r['render_s']:>9.2f}")
        print(line, flush=True)


if __name__ == "__main__":
    main()
