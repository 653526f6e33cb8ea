"""Plugin basics: registration per variant, the three sources of patches, ids, nested objects."""

import subprocess
import sys

import numpy as np
import pytest

import mi_bezier  # noqa: F401
import drjit as dr
import mitsuba as mi
from mi_bezier import parse_bpt, write_bpt
from mi_bezier.models import teapot_path

QUAD = "1\n1 1\n-1 -1 0\n-1 1 0\n1 -1 0\n1 1 0\n"  # the square [-1, 1]^2, normal +z


def test01_registered_in_variants(variants_all):
    shape = mi.load_dict({"type": "bezier", "bpt": QUAD})
    assert isinstance(shape, mi.Mesh) and type(shape).__name__ == "BezierShape"
    assert shape.face_count() == 2 and shape.vertex_count() == 4
    assert float(np.ravel(shape.surface_area())[0]) == pytest.approx(4.0)
    scene = mi.load_dict({"type": "scene", "s": {"type": "bezier", "bpt": QUAD}})
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(0.25, 0.5, 2.0), mi.Vector3f(0, 0, -1)))
    assert np.allclose(np.ravel(si.t), 2.0) and np.allclose(np.ravel(si.n.z), 1.0)
    assert np.allclose(np.ravel(si.uv.x), 0.625) and np.allclose(np.ravel(si.uv.y), 0.75)


SNIPPET = """
import sys
{before}
{after}
for variant in sys.argv[1:]:
    mi.set_variant(variant)
    s = mi.load_dict({{"type": "bezier", "bpt": "1 1 1 0 0 0 1 0 0 0 1 0 1 1 0"}})
    assert type(s).__name__ == "BezierShape", type(s)
print("ok")
"""


@pytest.mark.parametrize("order", ["import_first", "variant_first"])
def test02_import_before_or_after_variant(order):
    variants = [v for v in ("scalar_rgb", "llvm_ad_rgb", "scalar_rgb") if v in mi.variants()]
    first = "import mi_bezier\nimport mitsuba as mi"
    then = f"import mitsuba as mi\nmi.set_variant({variants[0]!r})\nimport mi_bezier"
    code = SNIPPET.format(before=first if order == "import_first" else then, after="")
    result = subprocess.run([sys.executable, "-c", code] + variants, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-2000:]


def test03_filename_relative_to_scene(variant_llvm_ad_rgb, tmp_path):
    (tmp_path / "models").mkdir()
    cp = np.random.default_rng(0).normal(size=(3, 4, 4, 3))
    write_bpt(tmp_path / "models" / "three.bpt", cp)
    xml = ('<scene version="3.0.0"><shape type="bezier" id="three">'
           '<string name="filename" value="models/three.bpt"/></shape></scene>')
    (tmp_path / "scene.xml").write_text(xml)
    scene = mi.load_file(str(tmp_path / "scene.xml"))
    (shape,) = scene.shapes()
    # The shape keeps the file's points rounded to float32 (its differentiable parameter).
    assert shape.control_points.dtype == np.float64
    np.testing.assert_array_equal(shape.control_points, cp.astype(np.float32))
    assert shape.id() == "three"


def test04_inline_bpt_and_control_points(variant_llvm_ad_rgb):
    a = mi.load_dict({"type": "bezier", "bpt": QUAD})
    np.testing.assert_array_equal(a.control_points, parse_bpt(QUAD).astype(np.float32))
    cp = np.random.default_rng(1).normal(size=(2, 4, 4, 3)).astype(np.float32)
    b = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(cp)})
    assert b.control_points.shape == (2, 4, 4, 3) and b.control_points.dtype == np.float64
    np.testing.assert_array_equal(b.control_points, cp)
    np.testing.assert_array_equal(np.unique(b.face_patch_index), [0, 1])
    assert b.face_patch_index.shape == (b.face_count(),)
    xml = f'<scene version="3.0.0"><shape type="bezier"><string name="bpt" value="{QUAD}"/>' \
          '</shape></scene>'
    (c,) = mi.load_string(xml).shapes()
    np.testing.assert_array_equal(c.control_points, a.control_points)


def test05_id_and_nested_objects(variant_llvm_ad_rgb):
    scene = mi.load_dict({
        "type": "scene",
        "patch": {"type": "bezier", "bpt": QUAD,
                  "bsdf": {"type": "conductor"},
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 2.0}}},
    })
    (shape,) = scene.shapes()
    assert shape.id() == "patch"
    assert "Conductor" in type(shape.bsdf()).__name__ or "conductor" in str(shape.bsdf()).lower()
    assert shape.is_emitter() and shape.emitter() is not None
    assert len(scene.emitters()) == 1
    xml = ('<scene version="3.0.0"><shape type="bezier" id="lamp">'
           f'<string name="bpt" value="{QUAD}"/><bsdf type="diffuse"/>'
           '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape></scene>')
    (shape,) = mi.load_string(xml).shapes()
    assert shape.id() == "lamp" and shape.is_emitter()
    assert "diffuse" in str(shape.bsdf()).lower()
    assert "BezierShape" in str(shape)


def test10_interior_medium_volpath(variant_llvm_ad_rgb):
    """A closed Bézier model with an interior medium and a null BSDF renders under volpath:
    the medium absorbs, so the object darkens a constant background."""
    import numpy as np
    from mi_bezier import models
    cp = models.torus()
    sensor = {"type": "orthographic",
              "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0],
                                                         up=[0, 1, 0])
              @ mi.ScalarTransform4f().scale([1.5, 1.5, 1]),
              "film": {"type": "hdrfilm", "width": 24, "height": 24}}
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "volpath"}, "sensor": sensor,
        "sky": {"type": "constant"},
        "torus": {"type": "bezier", "bsdf": {"type": "null"},
                  "control_points": mi.TensorXf(cp.astype(np.float32).ravel(), shape=cp.shape),
                  "interior": {"type": "homogeneous", "sigma_t": 4.0, "albedo": 0.0}}})
    image = np.array(mi.render(scene, spp=8))[..., 0]
    assert image[0, 0] == pytest.approx(1.0, abs=1e-3)          # background, outside the torus
    ring = image[12, 12 + 8]                                     # through the tube (x = 1)
    assert ring < 0.2                                            # exp(-4 * 0.7) = 0.06
    assert image[12, 12] == pytest.approx(1.0, abs=1e-3)        # the hole in the middle


def test11_control_points_gradient(variant_llvm_ad_rgb):
    """`control_points` is a differentiable scene parameter: the derivative of a `prb` render
    with respect to lifting the patch towards a point light matches finite differences."""
    import drjit as dr
    import numpy as np
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "prb"},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16}},
        "light": {"type": "point", "position": [0, 0, 2], "intensity": {"type": "rgb",
                                                                         "value": 10.0}},
        "plane": {"type": "bezier", "bpt": "1 1 1 -1 -1 0 -1 1 0 1 -1 0 1 1 0",
                  "bsdf": {"type": "diffuse"}}})
    params = mi.traverse(scene)
    key = "plane.control_points"
    cp0 = np.array(params[key])
    lift = np.zeros_like(cp0)
    lift[..., 2] = 1.0

    def mean_at(dz):
        params[key] = mi.TensorXf((cp0 + dz * lift).astype(np.float32))
        params.update()
        return float(np.mean(np.array(mi.render(scene, params, spp=4, seed=0))))

    finite_difference = (mean_at(0.01) - mean_at(-0.01)) / 0.02
    x = mi.Float(0.0)
    dr.enable_grad(x)
    params[key] = mi.TensorXf(mi.Float(cp0.ravel()) + mi.Float(lift.ravel()) * x,
                              shape=cp0.shape)
    params.update()
    image = mi.render(scene, params, spp=4, seed=0)
    dr.forward(x)
    gradient = float(np.mean(np.array(dr.grad(image))))
    assert abs(finite_difference) > 0.05
    assert gradient == pytest.approx(finite_difference, rel=0.02)


def test12_control_points_update_moves_both_backends(variant_llvm_ad_rgb):
    """After an update the vertices lie on the new surface, seams stay welded exactly, and
    the exact intersection follows."""
    teapot = teapot_path()
    shape = mi.load_dict({"type": "bezier", "filename": str(teapot)})
    before = np.array(mi.traverse(shape)["vertex_positions"]).reshape(-1, 3)
    params = mi.traverse(shape)
    cp = np.array(params["control_points"])
    params["control_points"] = mi.TensorXf((cp + [0.0, 0.0, 0.5]).astype(np.float32))
    params.update()
    after = np.array(mi.traverse(shape)["vertex_positions"]).reshape(-1, 3)
    assert np.abs(after - before - [0.0, 0.0, 0.5]).max() < 1e-5
    # Vertices that coincided (seams, poles) still coincide bit for bit.
    _, inverse = np.unique(before, axis=0, return_inverse=True)
    _, first = np.unique(inverse.reshape(-1), return_index=True)
    assert np.array_equal(after, after[first[inverse.reshape(-1)]])
    ray = mi.Ray3f(mi.Point3f(0.1, -10.0, 1.0), mi.Vector3f(0, 1, 0))
    assert shape.ray_intersect(ray).p.z[0] == pytest.approx(1.0, abs=1e-4)
    assert shape.control_points_world[..., 2].min() == pytest.approx(0.5)


def test13_parallel_loading_of_many_shapes(variant_llvm_ad_rgb, tmp_path):
    """Mitsuba's parallel loader constructs shapes inside Dr.Jit's thread pool; building
    several at once there used to crash the process (segmentation fault in dr.eval)."""
    import numpy as np
    for k in range(4):
        write_bpt(tmp_path / f"m{k}.bpt", np.random.default_rng(k).normal(size=(2, 4, 4, 3)))
    shapes = "".join(f'<shape type="bezier"><string name="filename" value="m{k % 4}.bpt"/>'
                     "</shape>" for k in range(12))
    (tmp_path / "scene.xml").write_text(f'<scene version="3.0.0">{shapes}</scene>')
    scene = mi.load_file(str(tmp_path / "scene.xml"), parallel=True)
    assert len(scene.shapes()) == 12


# ---- Re-tessellation after control-point updates ----

def bernstein(t):
    t = np.asarray(t, dtype=np.float64)
    return np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3], -1)


def surface_points(control_points, patch, u, v):
    """float64 ``S(u, v)`` of the given patches, written for the tests."""
    return np.einsum("ki,kj,kijc->kc", bernstein(u), bernstein(v), control_points[patch])


def largest_deviation(shape, control_points, samples=4):
    """The largest distance, over points at barycentric samples of every triangle, between the
    triangle point and the surface point of the same (interpolated) ``(u, v)`` (float64)."""
    tess = shape.tessellation
    faces = tess.faces.astype(np.int64)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(samples):
        b = rng.dirichlet([1, 1, 1], faces.shape[0])
        X = np.einsum("fk,fkc->fc", b, tess.positions[faces].astype(np.float64))
        uv = np.einsum("fk,fkc->fc", b, tess.texcoords[faces].astype(np.float64))
        S = surface_points(control_points, tess.face_patch_index, uv[:, 0], uv[:, 1])
        worst = max(worst, float(np.linalg.norm(X - S, axis=1).max()))
    return worst


def bump(amount):
    """A 2x2-patch height field whose centre control points are raised by ``amount``."""
    g = np.linspace(0.0, 2.0, 7)
    grid = np.stack(list(np.meshgrid(g, g, indexing="ij")) + [np.zeros((7, 7))], -1)
    grid[2:5, 2:5, 2] = amount
    return np.stack([grid[3 * a:3 * a + 4, 3 * b:3 * b + 4] for a in (0, 1) for b in (0, 1)])


def test14_large_update_retessellates(variant_llvm_ad_rgb):
    """A small update keeps the triangles; one that breaks the certified bound replaces them
    (new counts), after which every sampled triangle point is again within max_error of the
    surface (float64 check), and gradients still reach the control points."""
    flat = bump(0.0)
    shape = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(flat), "id": "s",
                          "max_error": 1e-3})
    params = mi.traverse(shape)
    faces_before = shape.tessellation.faces.shape[0]
    small = bump(1e-4)
    params["control_points"] = mi.TensorXf(small)
    params.update()
    assert shape.retessellations == 0 and shape.tessellation.faces.shape[0] == faces_before

    large = bump(0.8)
    value = mi.TensorXf(large)
    dr.enable_grad(value)
    params["control_points"] = value
    params.update()
    assert shape.retessellations == 1
    assert shape.tessellation.faces.shape[0] > 4 * faces_before
    assert shape.face_count() == shape.tessellation.faces.shape[0]
    assert largest_deviation(shape, large) <= 1e-3 * (1 + 1e-4)
    positions = mi.traverse(shape)["vertex_positions"]
    dr.backward(dr.sum(positions))
    grad = np.array(dr.grad(value)).reshape(large.shape)
    # Every vertex moves with its patch (Bernstein weights sum to 1): the z gradients sum to
    # the new vertex count, the x and y ones to it too.
    for c in range(3):
        assert np.isclose(grad[..., c].sum(), shape.vertex_count(), rtol=1e-4)


def test15_retessellation_can_be_turned_off(variant_llvm_ad_rgb):
    shape = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(bump(0.0)),
                          "max_error": 1e-3, "retessellate": False})
    params = mi.traverse(shape)
    faces_before = shape.tessellation.faces.shape[0]
    params["control_points"] = mi.TensorXf(bump(0.8))
    params.update()
    assert shape.retessellations == 0 and shape.tessellation.faces.shape[0] == faces_before
    assert largest_deviation(shape, bump(0.8)) > 1e-2  # the bound no longer holds
    shape.retessellate()                                # on request
    assert shape.retessellations == 1
    assert largest_deviation(shape, bump(0.8)) <= 1e-3 * (1 + 1e-4)


def test16_update_keeps_normals_of_coinciding_vertices(variant_llvm_ad_rgb):
    """An update that changes nothing leaves the vertex normals as the tessellation made
    them, also where two vertices coincide with different normals (the teapot's handle meets
    the body: before, both took the body's normal, 114 degrees off)."""
    teapot = teapot_path()
    shape = mi.load_dict({"type": "bezier", "filename": str(teapot)})
    normals = shape.tessellation.normals.copy()
    positions = shape.tessellation.positions.copy()
    params = mi.traverse(shape)
    params.set_dirty("control_points")
    params.update()
    after = mi.traverse(shape)
    n = np.array(after["vertex_normals"]).reshape(-1, 3)
    p = np.array(after["vertex_positions"]).reshape(-1, 3)
    assert np.abs(p - positions).max() < 1e-5
    cosine = np.sum(n * normals, axis=1)
    assert cosine.min() > 1 - 1e-5


def test17_not_merged_with_meshes_of_the_same_material(variant_llvm_ad_rgb, tmp_path):
    """Mitsuba 3.9's loader merges meshes of the same material into one plain mesh; bezier
    shapes carry the ``face_patch_index`` attribute, so they stay Bézier shapes (before: 24
    tori with equal ``diffuse`` BSDFs came back as one ``Mesh``). The attribute is each
    triangle's patch, readable by the ``mesh_attribute`` texture."""
    quad = parse_bpt(QUAD)
    shapes = {f"s{k}": {"type": "bezier", "control_points": mi.TensorXf(quad + [0, 0, k]),
                        "bsdf": {"type": "diffuse"}} for k in range(3)}
    shapes["rect"] = {"type": "rectangle", "bsdf": {"type": "diffuse"}}
    scene = mi.load_dict({"type": "scene", **shapes})
    kinds = sorted(type(s).__name__ for s in scene.shapes())
    assert kinds.count("BezierShape") == 3
    xml = tmp_path / "refs.xml"
    xml.write_text(f"""<scene version="3.0.0"><bsdf type="diffuse" id="clay"/>
        <shape type="bezier"><string name="bpt" value="{QUAD}"/><ref id="clay"/></shape>
        <shape type="bezier"><string name="bpt" value="{QUAD}"/><ref id="clay"/>
            <transform name="to_world"><translate z="1"/></transform></shape>
    </scene>""")
    scene = mi.load_file(str(xml))
    assert [type(s).__name__ for s in scene.shapes()] == ["BezierShape", "BezierShape"]
    two = np.concatenate([quad, quad + [0, 0, 1.0]])
    shape = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(two)})
    values = np.array(mi.traverse(shape)["face_patch_index"])
    assert np.array_equal(values, shape.face_patch_index.astype(np.float32))
    assert set(values.tolist()) == {0.0, 1.0}


# ---- One float32 copy of the control points ----

def test18_control_points_kept_once_in_float32(variant_llvm_ad_rgb):
    """A float32 ``mi.TensorXf`` is kept as the parameter without a copy (the same Dr.Jit
    variable), under a tensor object of the shape's own: a parameter update leaves the
    caller's tensor alone. ``control_points`` / ``control_points_world`` are float64 arrays
    made at each access, and the mesh is the tessellation of the float32 surface."""
    from mi_bezier import models, tessellate
    cp = models.torus()
    tensor = mi.TensorXf(cp.astype(np.float32).ravel(), shape=cp.shape)
    shape = mi.load_dict({"type": "bezier", "control_points": tensor})
    params = mi.traverse(shape)
    kept = params["control_points"]
    assert kept.array.index == tensor.array.index and kept is not tensor
    assert shape.patch_count == cp.shape[0]
    world = shape.control_points_world
    assert world.dtype == np.float64 and world is not shape.control_points_world
    np.testing.assert_array_equal(world, cp.astype(np.float32))
    reference = tessellate(cp.astype(np.float32))
    np.testing.assert_array_equal(shape.tessellation.positions, reference.positions)
    np.testing.assert_array_equal(shape.tessellation.faces, reference.faces)
    # An update replaces the shape's variable, not the caller's.
    params["control_points"] = mi.TensorXf((cp + [0.0, 0.0, 1.0]).astype(np.float32))
    params.update()
    np.testing.assert_array_equal(np.array(tensor), cp.astype(np.float32))
    np.testing.assert_array_equal(shape.control_points_world[..., 2],
                                  (cp[..., 2] + 1.0).astype(np.float32))
    moved = np.array(mi.traverse(shape)["vertex_positions"]).reshape(-1, 3)
    np.testing.assert_allclose(moved - reference.positions, np.tile([0, 0, 1], (len(moved), 1)),
                               atol=1e-5)


def test19_to_world_applied_per_chunk(variant_llvm_ad_rgb, monkeypatch):
    """With ``to_world``, the shape's chunked float64 world points (in slices of 5 patches)
    equal those of one whole-array transform bit for bit, and so does the mesh."""
    from mi_bezier import models, tessellate
    from mi_bezier.core import patches
    monkeypatch.setattr(patches.ControlPoints, "CHUNK_PATCHES", 5)
    cp = models.torus().astype(np.float32)
    to_world = mi.ScalarTransform4f().translate([0.3, -2.0, 7.0]).rotate([1, 2, 3], 25.0) \
        .scale([1.5, 0.7, 2.0])
    shape = mi.load_dict({"type": "bezier", "to_world": to_world,
                          "control_points": mi.TensorXf(cp.ravel(), shape=cp.shape)})
    M = np.array(to_world.matrix, dtype=np.float64)
    whole = patches.transform_points(cp.astype(np.float64), M)
    np.testing.assert_array_equal(shape.control_points_world, whole)
    np.testing.assert_allclose(whole, cp.astype(np.float64) @ M[:3, :3].T + M[:3, 3],
                               rtol=0, atol=1e-12)
    reference = tessellate(whole, shape.world_max_error)
    for key in ("positions", "normals", "faces", "texcoords"):
        np.testing.assert_array_equal(getattr(shape.tessellation, key), getattr(reference, key))


def test20_control_points_the_only_geometry_parameter(variant_llvm_ad_rgb):
    """The triangle buffers are derived from the control points: `mi.traverse` shows them
    read-only (writing one raises), so the mesh (`aov`) and the exact surface (`exact_aov`)
    cannot drift apart; `control_points` moves both, and the materials stay writable."""
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at(
            origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 8, "height": 8}},
        "floor": {"type": "bezier", "bpt": QUAD, "bsdf": {"type": "diffuse"}}})
    params = mi.traverse(scene)
    for key in ("vertex_positions", "vertex_normals", "vertex_texcoords", "faces",
                "face_patch_index"):
        assert params.flags(f"floor.{key}") & mi.ParamFlags.ReadOnly, key
        with pytest.raises(Exception, match="Read-Only"):
            params[f"floor.{key}"] = params[f"floor.{key}"] + 1
    assert not params.flags("floor.control_points") & mi.ParamFlags.ReadOnly
    params["floor.bsdf.reflectance.value"] = 0.25          # other parameters stay writable
    P = np.array(params["floor.control_points"])
    P[..., 2] += 1.0
    params["floor.control_points"] = mi.TensorXf(P)
    params.update()
    depths = []
    for kind in ("aov", "exact_aov"):
        image = np.array(mi.render(scene, spp=1, integrator=mi.load_dict(
            {"type": kind, "aovs": "p:position"})))
        depths.append(image[..., 2])
    assert np.allclose(depths[0], 1.0, atol=1e-6) and np.allclose(depths[1], 1.0, atol=1e-6)
