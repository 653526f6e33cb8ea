"""Images of the exact backend against independent truths.

- the mesh backend (Mitsuba's native ``path`` on the certified tessellation) and ``exact_path``
  on the same scenes agree under a per-pixel Welch test (:mod:`render_utils`);
- the test has power: moving one visible control point by 1 % of the model's bounding-box
  diagonal in the exact render makes the same comparison fail. The comparison then runs on a
  window of the frame at 4x the resolution, centred on the moved point: a corner's influence
  covers about 0.1 % of the full 48x36 frame (a few pixels), below the 0.25 % of failing
  pixels that the pass criterion tolerates, whatever the sample count;
- ``exact_aov`` images of analytic patches (a plane, a saddle and a parabolic cylinder, each
  given exactly as four bicubic patches) match closed forms evaluated in numpy on the sensor's
  own pixel-centre rays;
- ``exact_path`` renders match the EXR references in ``tests/references/``
  (regenerate them with ``python tests/make_references.py``).

Renders are tiny (48x36 pixels or fewer) so that each test takes well under 30 s on two cores.
"""

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (before any mi.set_variant)
from mi_bezier import models
from mi_bezier.formats import bpt
from mi_bezier.models import teapot_path
import mitsuba as mi

import make_references
import render_utils
from make_references import REFERENCES, Reference, TEST_SEED
from test_integrators import GRAPHS, f, graph_truth

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = teapot_path()  # the Newell teapot shipped in the package
#: Seed of the first pass of the native renders (the exact ones use ``TEST_SEED``).
NATIVE_SEED = 0
#: Displacement of the perturbed control point, relative to the model's bounding-box diagonal.
PERTURBATION = 0.01
#: Resolution factor of the window in which the power of the comparison is shown.
ZOOM = 4


# ---- Scenes: native path vs exact_path ----

def teapot_scene(control_points=None, res_x=48, res_y=36):
    """``scenes/teapot.xml`` (``control_points``: other patches in place of the teapot)."""
    if not TEAPOT.exists():
        pytest.skip(f"the shared teapot {TEAPOT} is missing")
    if control_points is None:
        return mi.load_file(str(ROOT / "scenes" / "teapot.xml"), res_x=res_x, res_y=res_y,
                            spp=128, filename=str(TEAPOT))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "teapot.bpt"
        bpt.write_bpt(path, control_points)
        return mi.load_file(str(ROOT / "scenes" / "teapot.xml"), res_x=res_x, res_y=res_y,
                            spp=128, filename=str(path))


#: name: (how to load and render the scene, the model's control points or ``None``); a
#: scene with a model loads as ``load(control_points=None, res_x=..., res_y=...)``.
CASES = {
    "teapot": (Reference(teapot_scene, spp=128), lambda: bpt.load_bpt(TEAPOT)),
    "showcase": (REFERENCES["showcase"], None),
    "glass_vase": (REFERENCES["glass_vase"], models.vase),
}
MODELS = [name for name, (_, model) in CASES.items() if model is not None]

_cache = {}


def cached(key, compute):
    """``compute()``, once per ``key`` and variant for this module (scenes take seconds to
    load and estimates to render; the tests share them)."""
    key = (key, mi.variant())
    if key not in _cache:
        _cache[key] = compute()
    return _cache[key]


def scene_of(name):
    return cached(("scene", name), CASES[name][0].load)


def native(name, scene):
    """The mesh backend under Mitsuba's ``path``, seeds from ``NATIVE_SEED``."""
    case = CASES[name][0]
    integrator = mi.load_dict({"type": "path", "max_depth": case.max_depth})
    return render_utils.render_passes(scene, integrator, spp=case.spp, passes=case.passes,
                                      seed=NATIVE_SEED)


def exact(name, scene):
    """``exact_path``, seeds from ``TEST_SEED``."""
    case = CASES[name][0]
    return render_utils.render_passes(scene, case.integrator(), spp=case.spp,
                                      passes=case.passes, seed=TEST_SEED)


@pytest.mark.parametrize("name", list(CASES))
def test01_mesh_backend_matches_exact(variant_llvm_ad_rgb, name):
    a = cached(("native", name), lambda: native(name, scene_of(name)))
    b = cached(("exact", name), lambda: exact(name, scene_of(name)))  # test05 reuses it
    render_utils.assert_same(f"{name}_path_vs_exact_path", a, b)


# ---- Power: one control point moved by 1 % of the diagonal ----

def silhouette_corner(scene, control_points, offset):
    """The patch corner (a control point on the surface) nearest to the silhouette among
    those that the camera sees once moved by ``offset`` along the surface normal, turned away
    from the model's centre (so that the silhouette bulges out).

    Returns:
        ``(patch, i, j, normal)``.
    """
    sensor = scene.sensors()[0]
    centre_ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(0.5, 0.5), mi.Point2f(0.5, 0.5))
    origin = np.array(centre_ray.o, dtype=np.float64).ravel()
    forward = np.array(centre_ray.d, dtype=np.float64).ravel()
    P = np.asarray(control_points, np.float64)
    centre = P.reshape(-1, 3).mean(axis=0)
    diagonal = np.linalg.norm(np.ptp(P.reshape(-1, 3), axis=0))
    candidates = []
    for i, j in ((0, 0), (0, 3), (3, 0), (3, 3)):
        # Tangents at the corner point inward (towards i = 1 or 2, j = 1 or 2).
        di, dj = (1 if i == 0 else -1), (1 if j == 0 else -1)
        n = np.cross((P[:, i + di, j] - P[:, i, j]) * di, (P[:, i, j + dj] - P[:, i, j]) * dj)
        length = np.linalg.norm(n, axis=1)
        for k in np.flatnonzero(length > 1e-8 * np.max(length)):  # poles: no normal
            normal = n[k] / length[k]
            if normal @ (P[k, i, j] - centre) < 0:
                normal = -normal
            candidates.append((k, i, j, P[k, i, j], normal))
    normals = np.array([c[4] for c in candidates])
    # Visible: in the middle of the frame, and nothing (the mesh) in front of the moved point
    # (a ray to the point itself grazes the surface there).
    moved = np.array([c[3] for c in candidates]) + offset * normals
    distance = np.linalg.norm(moved - origin, axis=1)
    d = (moved - origin) / distance[:, None]
    rays = mi.Ray3f(mi.Point3f(*[mi.Float(np.full(len(d), c)) for c in origin]),
                    mi.Vector3f(*[mi.Float(d[:, c]) for c in range(3)]))
    t = np.array(scene.ray_intersect(rays).t, dtype=np.float64)
    visible = (d @ forward > math.cos(math.radians(10.0))) & (t > distance - 1e-4 * diagonal)
    grazing = np.abs(np.einsum("ij,ij->i", normals, d))
    best = int(np.argmin(np.where(visible, grazing, np.inf)))
    assert visible[best], "no patch corner is visible"
    k, i, j, _, normal = candidates[best]
    return k, i, j, normal


def crop_around(scene, point, size):
    """Restrict the film of ``scene`` (in place) to a ``size`` window centred on the pixel
    that sees the world-space ``point``."""
    sensor = scene.sensors()[0]
    it = mi.Interaction3f()
    it.p = mi.Point3f(*(float(c) for c in point))
    it.time = 0.0
    ds, _ = sensor.sample_direction(it, mi.Point2f(0.5, 0.5))
    pixel = np.array(ds.uv, dtype=np.float64).ravel()
    params = mi.traverse(sensor)
    full = np.array(params["film.size"], dtype=np.int64).ravel()
    size = np.asarray(size, dtype=np.int64)
    offset = np.clip(np.round(pixel - size / 2), 0, full - size).astype(int)
    params["film.crop_size"] = mi.ScalarVector2u(*(int(c) for c in size))
    params["film.crop_offset"] = mi.ScalarPoint2u(*(int(c) for c in offset))
    params.update()
    return scene


def power_setup(name):
    """The scene and the scene with one control point moved (see :func:`silhouette_corner`),
    both rendered at ``ZOOM`` times the resolution in a window of the default pixel count
    around the moved point (cached)."""
    def compute():
        case, model = CASES[name]
        P = np.array(model(), dtype=np.float64)
        offset = PERTURBATION * np.linalg.norm(np.ptp(P.reshape(-1, 3), axis=0))
        scene = scene_of(name)
        k, i, j, normal = silhouette_corner(scene, P, offset)
        moved = P.copy()
        moved[k, i, j] += offset * normal
        size = np.array(mi.traverse(scene.sensors()[0])["film.size"]).ravel()
        res = dict(res_x=int(ZOOM * size[0]), res_y=int(ZOOM * size[1]))
        where = f"P[{i}][{j}] of patch {k} moved by {offset:.4g} along the normal"
        return (crop_around(case.load(None, **res), moved[k, i, j], size),
                crop_around(case.load(moved, **res), moved[k, i, j], size), where)
    return cached(("power", name), compute)


@pytest.mark.parametrize("name", MODELS)
def test02_window_matches_exact(variant_llvm_ad_rgb, name):
    # The window of test03 with the correct surface: the comparison passes there too.
    scene, _, _ = power_setup(name)
    a = cached(("native window", name), lambda: native(name, scene))
    render_utils.assert_same(f"{name}_window_path_vs_exact_path", a, exact(name, scene))


@pytest.mark.parametrize("name", MODELS)
def test03_moved_control_point_fails(variant_llvm_ad_rgb, name):
    scene, moved, where = power_setup(name)
    a = cached(("native window", name), lambda: native(name, scene))
    comparison = render_utils.compare(a, exact(name, moved))
    print(f"{name}, {where}: {comparison.summary()}")
    assert not comparison.passed, (
        f"{name}: the comparison does not see {where} ({comparison.summary()})")


# ---- exact_aov against closed forms ----

WIDTH, HEIGHT = 40, 30
AOVS = "dd:depth,nn:sh_normal,ng:geo_normal,uv:uv,pp:position,pi:prim_index"


def graph_patches(name):
    """The graph ``z = f(x, y)`` over ``[-1, 1]^2`` as four bicubic patches, one per quadrant
    (``prim_index = 2 * (x > 0) + (y > 0)``, ``x = 2u - 1`` on the left half), found by
    interpolating the (exactly bicubic) surface at the 4x4 nodes ``(a/3, b/3)``."""
    s = np.arange(4) / 3.0
    M = np.array([[math.comb(3, k) * t ** k * (1 - t) ** (3 - k) for k in range(4)] for t in s])
    M_inv = np.linalg.inv(M)
    patches = []
    for qi in (0, 1):
        for qj in (0, 1):
            X, Y = np.meshgrid(qi - 1.0 + s, qj - 1.0 + s, indexing="ij")
            nodes = np.stack([X, Y, f(GRAPHS[name], X, Y)], axis=-1)
            patches.append(np.einsum("ia,jb,abc->ijc", M_inv, M_inv, nodes))
    return np.array(patches)


def aov_sensor(camera):
    T = mi.ScalarTransform4f
    film = {"type": "hdrfilm", "width": WIDTH, "height": HEIGHT, "rfilter": {"type": "box"}}
    sampler = {"type": "independent", "sample_count": 1}
    if camera == "orthographic":
        return {"type": "orthographic", "film": film, "sampler": sampler,
                "to_world": T().look_at(origin=[0.3, -0.2, 5], target=[0, 0, 0], up=[0, 1, 0])
                @ T().scale([1.3, 1.3, 1])}
    # "grazing": low over the ridge's crest, so that its rays fold over the surface.
    origin, target = {"perspective": ([1.2, -2.0, 2.5], [0, 0, 0]),
                      "grazing": ([2.6, -0.9, 0.35], [0, 0, -0.25])}[camera]
    return {"type": "perspective", "fov": 50, "film": film, "sampler": sampler,
            "to_world": T().look_at(origin=origin, target=target, up=[0, 0, 1])}


def sensor_rays(sensor, x, y):
    """Rays of ``sensor`` through film positions ``(x, y)`` (in pixels): ``mi.Ray3f`` and
    float64 numpy ``o, d`` of shape ``x.shape + (3,)``."""
    position = mi.Point2f(mi.Float(x.ravel() / WIDTH), mi.Float(y.ravel() / HEIGHT))
    ray, _ = sensor.sample_ray(0.0, 0.5, position, mi.Point2f(0.5, 0.5))
    o, d = (np.broadcast_to(np.array(v, dtype=np.float64).T.reshape(-1, 3), (x.size, 3))
            .reshape(x.shape + (3,)) for v in (ray.o, ray.d))  # a width-1 d: orthographic
    return ray, o, d


def patch_truth(name, o, d):
    """Closed-form ``hit, depth, normal, position, uv, prim_index`` of the four patches."""
    hit, depth, normal, uv = graph_truth(name, o, d)
    U = 2.0 * uv
    quadrant = np.clip(np.floor(U), 0, 1)
    prim = 2 * quadrant[..., 0] + quadrant[..., 1]
    return hit, depth, normal, o + depth[..., None] * d, U - quadrant, prim


@pytest.mark.parametrize("camera", ["orthographic", "perspective", "grazing"])
@pytest.mark.parametrize("name", ["plane", "saddle", "ridge"])
def test04_exact_aov_closed_form(variant_llvm_ad_rgb, name, camera):
    P = graph_patches(name)
    scene = mi.load_dict({"type": "scene", "sensor": aov_sensor(camera),
                          "s": {"type": "bezier", "control_points": mi.TensorXf(P)}})
    sensor = scene.sensors()[0]
    integrator = mi.load_dict({"type": "exact_aov", "aovs": AOVS})
    assert list(integrator.aov_names()) == [
        "dd.T", "nn.X", "nn.Y", "nn.Z", "ng.X", "ng.Y", "ng.Z", "uv.U", "uv.V",
        "pp.X", "pp.Y", "pp.Z", "pi.I"]   # Mitsuba's aov names

    # One exact ray per pixel centre, and the truth at the pixel corners to find silhouettes.
    col, row = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    ray, o, d = sensor_rays(sensor, col, row)
    corner_x, corner_y = np.meshgrid(np.arange(WIDTH + 1.0), np.arange(HEIGHT + 1.0))
    _, o_c, d_c = sensor_rays(sensor, corner_x, corner_y)
    sampler = sensor.sampler().clone()
    sampler.seed(0, WIDTH * HEIGHT)
    _, valid, channels = integrator.sample(scene, sampler, ray)
    image = np.stack([np.array(c, dtype=np.float64) for c in channels], -1)
    image = image.reshape(HEIGHT, WIDTH, -1)
    valid = np.array(valid).reshape(HEIGHT, WIDTH)

    hit, depth, normal, position, uv, prim = patch_truth(name, o, d)
    corner_hit = graph_truth(name, o_c, d_c)[0]
    corners = np.stack([corner_hit[:-1, :-1], corner_hit[1:, :-1], corner_hit[:-1, 1:],
                        corner_hit[1:, 1:]])
    clean = np.all(corners == hit, axis=0)  # the pixel does not straddle a silhouette
    assert (clean & hit).sum() > 150 and (clean & ~hit).sum() > 50

    # ---- Coverage: exact away from silhouettes ----
    wrong = clean & (valid != hit)
    assert not wrong.any(), f"coverage differs on {wrong.sum()} pixels away from silhouettes"
    assert np.all(image[~valid] == 0.0)

    # ---- Values where both hit ----
    both = hit & valid
    size = np.linalg.norm(np.ptp(P.reshape(-1, 3), axis=0))
    away_from_seams = np.all((uv > 1e-3) & (uv < 1 - 1e-3), axis=-1)
    errors = {
        "depth": (np.abs(image[..., 0] - depth)[both] / size, 1e-4),
        "position": (np.abs(image[..., 9:12] - position)[both].max(-1) / size, 1e-4),
        "sh_normal": (np.abs(image[..., 1:4] - normal)[both].max(-1), 1e-4),
        "geo_normal": (np.abs(image[..., 4:7] - normal)[both].max(-1), 1e-4),
        "uv": (np.abs(image[..., 7:9] - uv)[both & away_from_seams].max(-1), 1e-4),
        "prim_index": (np.abs(image[..., 12] - prim)[both & away_from_seams], 0.0),
    }
    print(f"{name}, {camera}: {both.sum()} pixels; max errors " + ", ".join(
        f"{key} {value.max():.2e}" for key, (value, _) in errors.items())
        + " (depth, position relative to the scene size)")
    for key, (value, tolerance) in errors.items():
        assert value.max() <= tolerance, f"{key}: error {value.max():.3g} > {tolerance:g}"


# ---- Regression references ----

@pytest.mark.parametrize("name", list(REFERENCES))
def test05_matches_reference(variant_llvm_ad_rgb, name):
    path = make_references.reference_path(name)
    if not path.exists():
        pytest.fail(f"reference {path} is missing: regenerate it with "
                    f"'{make_references.COMMAND} {name}' (from the repository root)")
    reference = render_utils.read_exr(path)
    case = REFERENCES[name]
    assert (reference.passes, reference.spp) == (case.passes, case.spp), (
        f"{path} was rendered with {reference.passes} x {reference.spp} spp, the test renders "
        f"{case.passes} x {case.spp}: regenerate it with '{make_references.COMMAND} {name}'")
    render_utils.assert_same(f"{name}_reference", reference,
                             cached(("exact", name), lambda: exact(name, scene_of(name))))
