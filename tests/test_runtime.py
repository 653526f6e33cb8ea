"""Runtime safety (:mod:`mi_bezier.core.jit`): frozen kernels against Python's garbage
collector, shapes and scenes freed without it, bounded caches, one rule for where kernels
run, and scenes loaded in parallel without a deadlock."""

import ast
import gc
import os
import subprocess
import sys
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import drjit as dr
import numpy as np
import pytest

import mi_bezier
import mitsuba as mi
from mi_bezier.core import jit, subdivision
from mi_bezier.mesh import tessellation

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "scenes" / "models"
#: The unit square in z = 0 as one bilinear patch: S(u, v) = (u, v, 0).
SQUARE = "1  1 1  0 0 0  0 1 0  1 0 0  1 1 0"


def run_python(code, *args, timeout=120):
    """Run ``code`` in a fresh interpreter with this checkout first on the path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def collector_off():
    """Python's cyclic collector disabled for the test (what is freed is then freed by
    reference counting alone)."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


# ---- The collector inside a recording (issue 25) ----

COLLECTION_IN_RECORDING = """
import gc, sys
import numpy as np
import mi_bezier
import mitsuba as mi
import drjit as dr
from mi_bezier.core import subdivision
from mi_bezier.exact import kernel

mi.set_variant("llvm_ad_rgb")
kind, square = sys.argv[1], sys.argv[2]
# What only the collector can free once it is garbage: arrays whose release enqueues a host
# function (a dropped shape's buffers, numpy memory that Dr.Jit maps without a copy).
if kind == "exact":
    doomed = [mi.load_dict({"type": "bezier", "bpt": square})]
    doomed[0].exact_intersector()
    module, name = kernel, "trace"           # the body of the recorded exact query
else:
    doomed = [mi.TensorXf(np.zeros((1, 4, 4, 3), np.float32))]
    module, name = subdivision, "leaf_error"  # called by the subdivision's frozen kernels
original = getattr(module, name)


class Cycle:
    pass


def dropping(*args, **kwargs):
    # Runs while the first call records: the doomed arrays become cyclic garbage here.
    if doomed:
        cycle = Cycle()
        cycle.self, cycle.payload = cycle, doomed.pop()
        del cycle
        print("dropped while recording", flush=True)
    return original(*args, **kwargs)


setattr(module, name, dropping)
gc.set_threshold(1)        # a collection at nearly every allocation
if kind == "exact":
    shape = mi.load_dict({"type": "bezier", "bpt": square})
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0.05, 0.95, (2, 1000)).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(x, y, 1.0), mi.Vector3f(0, 0, -1))
    pi = shape.ray_intersect_preliminary(ray)
    dr.eval(pi)
    error = max(np.abs(pi.t.numpy() - 1.0).max(), np.abs(pi.prim_uv.numpy()[0] - x).max(),
                np.abs(pi.prim_uv.numpy()[1] - y).max())
    print("hits", dr.count(pi.is_valid())[0], "error", error)
else:
    # z = u v over the unit square, as a bicubic patch (a bilinear surface, degree-raised).
    i, j = np.meshgrid(np.arange(4) / 3, np.arange(4) / 3, indexing="ij")
    P = np.stack([i, j, i * j], axis=-1)[None]
    mesh = mi_bezier.tessellate(P, 1e-4)
    p = mesh.positions.astype(np.float64)
    print("hits", mesh.faces.shape[0], "error", np.abs(p[:, 2] - p[:, 0] * p[:, 1]).max())
"""


@pytest.mark.parametrize("kind", ["exact", "subdivision"])
def test01_collection_inside_a_recording(kind):
    """Cyclic garbage holding Dr.Jit arrays, made unreachable while a frozen kernel records
    and collected by the next allocation, aborted the process ("RecordThreadState::
    enqueue_host_func(): this function cannot be recorded!"). The collector now waits."""
    result = run_python(COLLECTION_IN_RECORDING, kind, SQUARE)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "dropped while recording" in result.stdout, result.stdout
    words = result.stdout.split()
    hits, error = int(words[words.index("hits") + 1]), float(words[words.index("error") + 1])
    assert hits == 1000 if kind == "exact" else hits > 0
    assert error < 1e-5


def test02_every_frozen_kernel_goes_through_the_rule():
    """One mechanism: ``drjit.freeze`` is called in :mod:`mi_bezier.core.jit` only, and the
    thread / symbolic-scope rule is written there only."""
    offenders = []
    for path in sorted((ROOT / "mi_bezier").rglob("*.py")):
        if path.name == "jit.py" and path.parent.name == "core":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr in ("freeze", "main_thread",
                                                                  "SymbolicScope"):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} uses {node.attr}")
    assert not offenders, "\n".join(offenders)


def test03_frozen_kernels_keep_a_bounded_number_of_recordings(variant_llvm_ad_rgb):
    """Inputs of a new layout make Dr.Jit record again; no more than ``limit`` recordings
    are kept."""
    f = jit.frozen(lambda *xs: sum(xs[1:], xs[0]) + 1, limit=3, warn_after=100)
    for n in range(1, 8):            # seven layouts: 1 to 7 arguments
        result = f(*[dr.arange(mi.Float, 4) for _ in range(n)])
        np.testing.assert_array_equal(result.numpy(), n * np.arange(4) + 1)
    assert f.frozen.n_recordings == 7
    assert f.frozen.n_cached_recordings == 3


def test04_the_rule(variant_llvm_ad_rgb):
    """Kernels run, and frozen ones record, on the main thread outside symbolic code only;
    elsewhere a frozen kernel is traced and :func:`~mi_bezier.core.jit.run_apart` moves a
    build to a thread of its own."""
    assert jit.may_evaluate()
    seen = {}
    worker = threading.Thread(target=lambda: seen.update(thread=jit.may_evaluate()))
    worker.start()
    worker.join()
    assert seen == {"thread": False}

    square = mi_bezier.parse_bpt(SQUARE)
    built = []

    def body(i):
        seen["loop"] = jit.may_evaluate()
        # A build from inside a symbolic loop: it evaluates, so it runs apart.
        built.append(jit.run_apart(lambda: mi_bezier.tessellate(square, 1e-3)))
        return (i + 1,)
    dr.while_loop((mi.UInt32(0, 0),), lambda i: i < 1, body, mode="symbolic")
    assert seen["loop"] is False and built[0].faces.shape[0] >= 2
    np.testing.assert_allclose(built[0].positions[:, 2], 0.0)


# ---- Shapes freed without the collector (issue 25) ----

def test05_a_dropped_shape_is_freed_at_once(variant_llvm_ad_rgb, collector_off):
    """A loaded and queried shape is freed by its last reference (nothing but the collector
    could free a shape in a reference cycle, and the collector may run inside a recording)."""
    shape = mi.load_dict({"type": "bezier", "filename": str(MODELS / "vase.bpt")})
    ray = mi.Ray3f(mi.Point3f(0, 0, 5), mi.Vector3f(0, 0, -1))
    dr.eval(shape.ray_intersect(ray), shape.ray_test(ray))
    alive = weakref.ref(shape)
    del shape
    assert alive() is None


@pytest.fixture
def small_level_limit(monkeypatch):
    """Subdivision levels refused beyond 2**18 sub-patches: a tolerance that is too small
    for a model then fails in milliseconds, not seconds."""
    monkeypatch.setattr(subdivision, "MAX_LEVEL_NODES", 1 << 18)


def test06_a_shape_whose_build_failed_on_a_thread_is_freed(variant_llvm_ad_rgb,
                                                          collector_off, small_level_limit):
    """A build that fails off the main thread (here a retessellation asked for a tolerance
    far too small) raises its error in the caller's thread. The waiting frame kept that
    error, whose traceback holds the frame, so every object of the failed build's frames
    (the shape among them) sat in a reference cycle."""
    shape = mi.load_dict({"type": "bezier", "filename": str(MODELS / "vase.bpt")})
    errors = []

    def retessellate():
        try:
            shape.retessellate(max_error=1e-9)
        except ValueError as e:
            errors.append(str(e))
    worker = threading.Thread(target=retessellate)
    worker.start()
    worker.join()
    assert errors and "far too small" in errors[0]
    alive = weakref.ref(shape)
    del shape, worker
    assert alive() is None


def test07_a_load_refused_on_the_loaders_threads_leaves_no_garbage(
        variant_llvm_ad_rgb, collector_off, small_level_limit, tmp_path):
    """The same cycle when the parallel loader refuses a shape whose tessellation fails: the
    half-built shape stayed until a collection."""
    cls = mi_bezier.plugin.shape.shape_class()

    def shapes():
        return sum(isinstance(o, cls) for o in gc.get_objects())
    before = shapes()
    model = str(MODELS / "vase.bpt")
    xml = ('<scene version="3.0.0">'
           f'<shape type="bezier"><string name="filename" value="{model}"/></shape>'
           f'<shape type="bezier"><string name="filename" value="{model}"/>'
           '<float name="max_error" value="1e-9"/></shape></scene>')
    (tmp_path / "scene.xml").write_text(xml)
    with pytest.raises(Exception, match="far too small"):
        mi.load_file(str(tmp_path / "scene.xml"))
    assert shapes() == before


# ---- Bounded caches (issue 24) ----

def scene_dict(*shapes):
    camera = {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at(
        origin=[0, -4, 2], target=[0, 0, 0.5], up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": 8, "height": 8}}
    return {"type": "scene", "sensor": camera, "light": {"type": "constant"},
            "floor": {"type": "rectangle"}, **dict(shapes)}


def test08_a_rendered_scene_is_freed_when_dropped(variant_llvm_ad_rgb, collector_off):
    """The exact integrators' geometry cache held the last two rendered scenes; it now holds
    none, and what it caches for a scene's shapes goes with them."""
    from mi_bezier.plugin.integrators.geometry import _Structure
    scene = mi.load_dict(scene_dict(
        ("a", {"type": "bezier", "filename": str(MODELS / "vase.bpt")}),
        ("b", {"type": "bezier", "bpt": SQUARE, "emitter": {"type": "area"}})))
    integrator = mi.load_dict({"type": "exact_path", "max_depth": 3})
    first = np.array(mi.render(scene, integrator=integrator, spp=1))
    assert len(_Structure._entries) == 1
    (entry,) = _Structure._entries.values()
    # Rendered again: the cached structure serves (same image, same exact tree).
    second = np.array(mi.render(scene, integrator=integrator, spp=1))
    np.testing.assert_array_equal(first, second)
    assert list(_Structure._entries.values()) == [entry]
    alive = [weakref.ref(s) for s in scene.shapes() if mi_bezier.plugin.shape.is_bezier(s)]
    del scene, entry
    assert [a() for a in alive] == [None, None]
    assert not _Structure._entries


def test09_deep_grid_templates_are_not_kept():
    """Uniform-patch templates are kept up to ``CACHED_TEMPLATE_DEPTH`` (a template grows
    fourfold a level; depth 12 is 512 MiB); deeper ones are rebuilt, and equal."""
    depth = tessellation.CACHED_TEMPLATE_DEPTH
    assert tessellation._grid_template(depth) is tessellation._grid_template(depth)
    deeper = tessellation._grid_template(depth + 1)
    again = tessellation._grid_template(depth + 1)
    assert deeper is not again
    for a, b in zip(deeper, again):
        np.testing.assert_array_equal(a, b)
    faces, U, V = deeper
    cells = 1 << (depth + 1)
    assert faces.shape == (2 * cells * cells, 3) and U.size == (cells + 1) ** 2
    size = sum(sum(a.nbytes for a in tessellation._grid_template(d)) for d in range(depth + 1))
    assert size < 3 << 20


# ---- Parallel scene loading (issue 21) ----

LOAD = """
import sys
import mi_bezier
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
scene = mi.load_file(sys.argv[1])
print("shapes", len(scene.shapes()))
"""


def mixed_scene(folder):
    """A scene of several USD, RIB and OBJ shapes (and one .bpt), coarse so it loads fast."""
    shapes = []
    for k, name in enumerate(["vase.usda", "bspline_torus.rib", "bottle.obj", "vase.usda",
                              "bspline_torus.rib", "bottle.obj", "vase.usda", "torus.bpt"]):
        shapes.append(f'<shape type="bezier"><string name="filename" value="{MODELS / name}"/>'
                      f'<float name="max_error" value="0.01"/><transform name="to_world">'
                      f'<translate x="{3 * k}"/></transform></shape>')
    path = folder / "mixed.xml"
    path.write_text('<scene version="3.0.0">' + "".join(shapes) + "</scene>")
    return path, len(shapes)


def test10_parallel_loads_do_not_hang(tmp_path):
    """Loading ``scenes/formats.xml`` (USD, OBJ, RIB and .bpt shapes) hung in about one
    process of six: the loader's threads build shapes at once, the first ``import pxr`` ran
    in one of them, and OpenUSD's initialisers waited for the GIL while holding the loader
    lock that a build thread holding the GIL needed (8 to 10 of 30 loads hung). Thirty fresh
    processes load it, and ten a scene of several USD, RIB and OBJ shapes, four at a time,
    each bounded in time."""
    mixed, count = mixed_scene(tmp_path)
    runs = [(ROOT / "scenes" / "formats.xml", 7)] * 30 + [(mixed, count)] * 10

    def load(run):
        scene, shapes = run
        try:
            result = run_python(LOAD, scene, timeout=60)
        except subprocess.TimeoutExpired:
            return f"{scene.name}: no answer within 60 s (a hang)"
        if result.returncode != 0 or f"shapes {shapes}" not in result.stdout:
            return f"{scene.name}: exit {result.returncode}: {result.stderr[-1500:]}"
        return None
    with ThreadPoolExecutor(4) as pool:
        failures = [f for f in pool.map(load, runs) if f]
    assert not failures, f"{len(failures)} of {len(runs)} loads failed:\n" + "\n".join(failures)
