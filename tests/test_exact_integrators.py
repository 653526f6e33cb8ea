"""The exact integrators (`exact_path`, `exact_aov`): Bézier shapes intersected exactly, never
through their triangles; mixed with ordinary shapes; lights, textures and transforms.

Truths: closed-form graphs (see ``test_integrators``), Mitsuba's own spheres, and Mitsuba's
native ``path`` on the same scene (same camera rays for the same seed)."""

import numpy as np
import pytest

import mi_bezier  # noqa: F401
import drjit as dr
import mitsuba as mi

from test_integrators import RES, graph_truth, orthographic, pixel_rays


def coarse_graph(name, max_error):
    from test_integrators import bezier
    return bezier(name, max_error=max_error)


def aov_image(scene_dict, aovs, spp=1, seed=0):
    integrator = mi.load_dict({"type": "exact_aov", "aovs": aovs})
    return np.array(mi.render(mi.load_dict(scene_dict), integrator=integrator, spp=spp,
                              seed=seed))


def pixel_range(values, hit):
    """Per-pixel min and max of a truth over the pixel's ray lattice (hits only)."""
    lo = np.where(hit, values, np.inf).min(axis=2)
    hi = np.where(hit, values, -np.inf).max(axis=2)
    return lo, hi


def test01_exact_not_triangles(variant_llvm_ad_rgb):
    """With a very coarse tessellation the exact depth still matches the closed form, while
    native `aov` (which sees the triangles) visibly does not: the triangles are never used."""
    sensor = orthographic()
    scene = {"type": "scene", "sensor": sensor, "ridge": coarse_graph("ridge", 0.05)}
    exact = aov_image(scene, "dd:depth")[..., -1]
    native = np.array(mi.render(mi.load_dict(scene), spp=1, integrator=mi.load_dict(
        {"type": "aov", "aovs": "dd:depth"})))[..., -1]
    o, d = pixel_rays(sensor)
    hit, depth, _, _ = graph_truth("ridge", o, d)
    inside = hit.all(axis=2)
    lo, hi = pixel_range(depth, hit)
    eps = 2e-4
    assert np.all((exact[inside] >= lo[inside] - eps) & (exact[inside] <= hi[inside] + eps))
    native_err = np.maximum(lo - native, native - hi)[inside]
    assert native_err.max() > 10 * eps, "the coarse mesh should differ: the test lost its power"


def test02_mixed_with_ordinary_shapes(variant_llvm_ad_rgb):
    """A Mitsuba sphere in front of a Bézier plane: the nearer surface wins per pixel, and
    `prim_index` is the patch index on the Bézier shape."""
    from test_integrators import bezier
    sensor = orthographic()
    centre, radius = np.array([0.3, -0.2, 1.0]), 0.4
    sphere = {"type": "sphere", "center": centre.tolist(), "radius": radius}
    scene = {"type": "scene", "sensor": sensor, "plane": bezier("plane"), "ball": sphere}
    image = aov_image(scene, "dd:depth,pi:prim_index")
    depth, prim = image[..., -2], image[..., -1]

    o, d = pixel_rays(sensor)                       # (res, res, 25, 3): lattice per pixel
    hit_plane, t_plane, _, _ = graph_truth("plane", o, d)
    t_plane = np.where(hit_plane, t_plane, np.inf)
    oc = o - centre
    b = np.einsum("...k,...k->...", oc, d)
    disc = b * b - (np.einsum("...k,...k->...", oc, oc) - radius ** 2)
    t_ball = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    ball_wins = t_ball < t_plane
    # Pixels where every lattice ray sees the same surface (no silhouette inside the pixel).
    on_ball = ball_wins.all(axis=2)
    on_plane = (~ball_wins & np.isfinite(t_plane)).all(axis=2)
    truth = np.minimum(t_ball, t_plane)
    lo, hi = truth.min(axis=2), truth.max(axis=2)
    for region in (on_ball, on_plane):
        assert region.mean() > 0.05
        assert np.all((depth[region] >= lo[region] - 2e-4) & (depth[region] <= hi[region] + 2e-4))
    assert np.all(prim[on_plane] == 0.0)


def direct_scene(integrator_bezier, occluder=True, texture=False, flip=False):
    from test_integrators import bezier
    bsdf = {"type": "diffuse"}
    if texture:
        bsdf["reflectance"] = {"type": "checkerboard",
                               "to_uv": mi.ScalarTransform4f().scale([4, 4, 1])}
    scene = {"type": "scene", "sensor": orthographic(),
             "light": {"type": "point", "position": [0.5, 0.5, 3.0],
                       "intensity": {"type": "rgb", "value": 10.0}},
             "plane": bezier("plane", bsdf=bsdf, flip_normals=flip)}
    if occluder:
        scene["ball"] = {"type": "sphere", "center": [0.35, 0.35, 1.5], "radius": 0.35,
                         "bsdf": {"type": "diffuse"}}
    return scene


@pytest.mark.parametrize("texture", [False, True])
def test03_direct_light_matches_native(variants_jit, texture):
    """Point light, diffuse Bézier plane, a sphere casting a shadow: with max_depth 2 the
    image is deterministic given the camera rays, which the same seed makes identical, so
    `exact_path` must match native `path` pixel for pixel (up to silhouette pixels)."""
    scene = mi.load_dict(direct_scene(True, texture=texture))
    kwargs = dict(spp=4, seed=3)
    native = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": 2}), **kwargs))
    exact = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "exact_path", "max_depth": 2}), **kwargs))
    if not texture:  # the background and the sphere's shadow are black, the rest lit
        dark = native[..., 0] < 0.05 * native[..., 0].max()
        assert 0.4 < dark.mean() < 0.6, "the shadow of the sphere should be in the picture"
    close = np.abs(exact - native) <= 1e-3 * np.abs(native).max() + 1e-5
    assert close.mean() > 0.97, f"only {close.mean():.3f} of the pixels agree"


@pytest.mark.parametrize("shape,max_error", [("ridge", 1e-4), ("valley", 0.02)])
def test04_area_light_on_patch(variant_llvm_ad_rgb, shape, max_error):
    """A Bézier patch emitter above a diffuse floor: the floor's brightness under `exact_path`
    matches native `path` (there the emitter is its triangles; `exact_path` samples it on the
    exact surface, which must not block its own light — the coarse valley's triangles lie
    above its surface, 2 % of the brightness is the tolerance for that difference)."""
    from test_integrators import bezier
    lamp = bezier(shape, flip_normals=True, max_error=max_error,
                  to_world=mi.ScalarTransform4f().translate([0, 0, 1.5]).scale([0.5, 0.5, 0.5]),
                  emitter={"type": "area", "radiance": {"type": "rgb", "value": 5.0}})
    scene = mi.load_dict({
        "type": "scene", "sensor": orthographic(),
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"}},
        "lamp": lamp})
    means = []
    for kind in ("path", "exact_path"):
        image = np.array(mi.render(scene, integrator=mi.load_dict(
            {"type": kind, "max_depth": 3}), spp=64, seed=1))
        means.append(image[..., 0].mean())
    assert means[0] > 0.05
    assert abs(means[1] - means[0]) < 0.02 * means[0], means


def test05_flip_normals_one_sided_emitter(variants_jit):
    """An area emitter emits on the side of its normal: seen from +z, a plane patch with
    normal +z is bright, with flip_normals dark, exactly as in native `path`."""
    from test_integrators import bezier
    for flip in (False, True):
        scene = mi.load_dict({
            "type": "scene", "sensor": orthographic(),
            "lamp": bezier("plane", flip_normals=flip,
                           emitter={"type": "area", "radiance": {"type": "rgb", "value": 1.0}})})
        values = [np.array(mi.render(scene, integrator=mi.load_dict({"type": k}), spp=1))
                  [RES // 2, RES // 2, 0] for k in ("path", "exact_path")]
        if flip or not mi.is_spectral:
            assert values[0] == pytest.approx(0.0 if flip else 1.0, abs=1e-6)
        else:   # one sampled wavelength of a flat RGB spectrum, developed to RGB
            assert values[0] > 0.5
        assert values[1] == pytest.approx(values[0], abs=1e-6)


@pytest.mark.parametrize("max_depth", [0, 1, 2])
def test05b_max_depth_as_native(variants_jit, max_depth):
    """`max_depth` means what it means in native `path`: 0 renders nothing (not even a
    directly visible emitter, and alpha 0), 1 only what is directly visible."""
    from test_integrators import bezier
    scene = mi.load_dict({
        "type": "scene", "sensor": orthographic(),
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(3.0),
                  "bsdf": {"type": "diffuse"}},
        "lamp": bezier("plane", to_world=mi.ScalarTransform4f().translate([0, 0, 0.5]),
                       emitter={"type": "area", "radiance": {"type": "rgb", "value": 1.0}})})
    images = [np.array(mi.render(scene, spp=1, seed=2, integrator=mi.load_dict(
        {"type": kind, "max_depth": max_depth}))) for kind in ("path", "exact_path")]
    assert images[0].shape == images[1].shape
    if max_depth == 0:
        assert np.all(images[1] == 0.0) and np.all(images[0] == 0.0)
    else:
        assert images[0][RES // 2, RES // 2, 0] > 0.5           # the lamp is seen directly
        close = np.abs(images[1] - images[0]) <= 1e-3
        assert close.mean() > 0.97


def test06_to_world_position(variant_llvm_ad_rgb):
    """`exact_aov` positions of a transformed patch lie on the transformed closed-form surface."""
    from test_integrators import GRAPHS, bezier, f
    T = mi.ScalarTransform4f().translate([0.1, -0.2, 0.3]).rotate([0, 0, 1], 30).scale(
        [0.8, 0.8, 1.6])
    scene = {"type": "scene", "sensor": orthographic(), "g": bezier("saddle", to_world=T)}
    image = aov_image(scene, "p:position,dd:depth")
    p, depth = image[..., -4:-1].reshape(-1, 3), image[..., -1].reshape(-1)
    valid = depth > 0
    inverse = np.array(T.inverse().matrix, dtype=np.float64)
    q = p[valid] @ inverse[:3, :3].T + inverse[:3, 3]
    residual = q[:, 2] - f(GRAPHS["saddle"], q[:, 0], q[:, 1])
    assert valid.mean() > 0.3
    assert np.abs(residual).max() < 1e-4


def test07_exact_aov_channels(variant_llvm_ad_rgb):
    """Channel names are those of Mitsuba's `aov` (one-channel AOVs take a suffix: `.T`);
    bad AOV strings are rejected with its message (see `test_exact_aov` for the details)."""
    integrator = mi.load_dict({"type": "exact_aov", "aovs": "dd.y:depth,nn:sh_normal,uv:uv"})
    assert list(integrator.aov_names()) == ["dd.y.T", "nn.X", "nn.Y", "nn.Z", "uv.U", "uv.V"]
    with pytest.raises(Exception, match='Invalid AOV type "curvature"'):
        mi.load_dict({"type": "exact_aov", "aovs": "dd:curvature"})


def test08_first_trace_inside_a_symbolic_loop(variant_llvm_ad_rgb):
    """A shape whose exact buffers are first needed inside a symbolic loop (as in a user's own
    integrator) works: the upload has no side effects that the loop would reject."""
    from test_integrators import bezier
    shape = mi.load_dict(bezier("plane"))
    ray = mi.Ray3f(mi.Point3f(0.2, 0.1, 2.0), mi.Vector3f(0, 0, -1))

    @dr.syntax
    def trace(shape, ray):
        t = mi.Float(0.0)
        i = mi.UInt32(0)
        while i < 2:
            t += shape.ray_intersect(ray).t
            i += 1
        return t

    expected = 2.0 - (0.3 * 0.2 - 0.2 * 0.1 + 0.1)   # plane z = 0.3 x - 0.2 y + 0.1
    assert trace(shape, ray)[0] == pytest.approx(2 * expected, abs=1e-5)


def flat_patch(z, x0=-1.0, x1=1.0):
    """A bilinear patch ``[x0, x1] × [-1, 1]`` at height ``z`` (normal +z)."""
    i, j = np.meshgrid(np.arange(4) / 3, np.arange(4) / 3, indexing="ij")
    P = np.stack([x0 + (x1 - x0) * i, -1 + 2 * j, np.full_like(i, z)], axis=-1)[None]
    return mi.TensorXf(P.astype(np.float32).ravel(), shape=P.shape)


def test09_one_exact_query_for_several_shapes(variant_llvm_ad_rgb):
    """Three Bézier shapes share one exact structure (one query per ray); each hit is
    attributed to the right shape and patch, the nearest wins, and the statistics AOVs count
    the query. After a control-point update the scene's structure is rebuilt."""
    from mi_bezier.plugin.integrators.geometry import ExactGeometry
    camera = {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at(
        origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
        "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}}
    scene = mi.load_dict({
        "type": "scene", "sensor": camera,
        "low": {"type": "bezier", "control_points": flat_patch(0.0)},
        "mid": {"type": "bezier", "control_points": flat_patch(1.0, -1.0, 0.0)},
        "high": {"type": "bezier", "control_points": flat_patch(2.0, -0.5, 0.0)}})
    geometry = ExactGeometry.of(scene)
    assert geometry.exact.tree.leaves.patch_index.max() == 2   # the three patches, one tree
    assert ExactGeometry.of(scene).exact is geometry.exact         # built once for the shapes
    integrator = mi.load_dict({"type": "exact_aov",
                               "aovs": "p:position,s:shape_index,n:exact_nodes,l:exact_leaves"})
    assert integrator.aov_names() == ["p.X", "p.Y", "p.Z", "s.I", "n.I", "l.I"]
    image = np.array(mi.render(scene, integrator=integrator, spp=1))
    x, z = image[..., 0], image[..., 2]
    clear = (np.abs(x + 0.5) > 0.05) & (np.abs(x) > 0.05)     # not on a step's edge
    layer = np.where(x < -0.5, 1, np.where(x < 0.0, 2, 0))    # mid, high, low
    assert np.allclose(z[clear], layer[clear], atol=1e-5)
    ids = {int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]): s.id()
           for s in scene.shapes()}
    names = np.vectorize(lambda v: ids.get(int(v), "?"))(image[..., 3])
    assert np.all(names[clear] == np.array(["low", "mid", "high"])[layer[clear]])
    assert (image[..., 4] > 0).all() and (image[..., 5] >= 1).all()

    # Move the lowest patch up to z = 0.5: the cached structure of the scene is stale.
    params = mi.traverse(scene)
    params["low.control_points"] = flat_patch(0.5)
    params.update()
    assert ExactGeometry.of(scene).exact is not geometry.exact
    image = np.array(mi.render(scene, integrator=integrator, spp=1))
    assert np.allclose(image[..., 2][image[..., 0] > 0.05], 0.5, atol=1e-5)
