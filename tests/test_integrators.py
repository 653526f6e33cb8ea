"""Native integrators render the shape (spec section 5), checked against truths from outside
the code under test:

- closed forms: patches that are graphs ``z = f(x, y)`` over ``[-1, 1]^2`` with ``x = 2u - 1``,
  ``y = 2v - 1`` (a tilted plane, a hyperbolic paraboloid, a parabolic cylinder given exactly
  as a quadratic-by-linear Bézier patch), intersected in numpy with the sensor's own rays;
- the furnace: a convex diffuse patch of albedo ``rho`` under a constant environment ``L``
  sends ``rho * L``, whatever the integrator;
- Mitsuba's own triangles: the same surface triangulated here (a dense numpy grid) as a plain
  ``mi.Mesh``, rendered with the same integrator and seed;
- power: an area emitter's flux ``pi * L * A`` with ``A`` integrated in numpy.

Renders are tiny (at most 32x32, 16 spp).
"""

import numpy as np
import pytest

import mi_bezier  # noqa: F401
import mitsuba as mi

RES = 32
SPP = 16

# Graphs z = A x^2 + B x y + C y^2 + D x + E y + G, as Bézier patches given by .bpt text.
GRAPHS = {
    "plane": dict(A=0.0, B=0.0, C=0.0, D=0.3, E=-0.2, G=0.1),
    "saddle": dict(A=0.0, B=-0.5, C=0.0, D=0.0, E=0.0, G=0.0),
    "ridge": dict(A=-0.6, B=0.0, C=0.0, D=0.0, E=0.0, G=0.0),    # convex: z = -0.6 x^2
    "valley": dict(A=0.6, B=0.0, C=0.0, D=0.0, E=0.0, G=0.0),    # concave: z = 0.6 x^2
}


def f(g, x, y):
    return g["A"] * x * x + g["B"] * x * y + g["C"] * y * y + g["D"] * x + g["E"] * y + g["G"]


def graph_bpt(name):
    """Exact Bézier form of a graph, as .bpt text: bilinear for ``B x y`` plus linear terms;
    degree (2, 1) for ``A x^2`` plus linear terms, with middle row ``z = f(0, y) - A`` (the
    quadratic Bézier control values of ``x^2`` over ``x = -1, 0, 1`` are ``1, -1, 1``)."""
    g = GRAPHS[name]
    assert g["C"] == 0.0
    if g["A"] == 0.0:
        rows = [[(x, y, f(g, x, y)) for y in (-1.0, 1.0)] for x in (-1.0, 1.0)]
        degree = "1 1"
    else:
        assert g["B"] == 0.0
        rows = [[(x, y, f(g, x, y) - (g["A"] if x == 0.0 else 0.0)) for y in (-1.0, 1.0)]
                for x in (-1.0, 0.0, 1.0)]
        degree = "2 1"
    points = "\n".join(" ".join(repr(c) for c in p) for row in rows for p in row)
    return f"1\n{degree}\n{points}\n"


def graph_area(name, n=200):
    """Area of the graph over [-1, 1]^2 by Gauss-Legendre quadrature."""
    g = GRAPHS[name]
    x, w = np.polynomial.legendre.leggauss(n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    fx = 2 * g["A"] * X + g["B"] * Y + g["D"]
    fy = g["B"] * X + 2 * g["C"] * Y + g["E"]
    return float(np.einsum("i,j,ij->", w, w, np.sqrt(1.0 + fx * fx + fy * fy)))


def intersect_graph(name, o, d):
    """Nearest hit ``t`` (``inf`` for misses) of rays with the graph over [-1, 1]^2."""
    g = GRAPHS[name]
    A, B, C, D, E, G = (g[k] for k in "ABCDEG")
    ox, oy, oz = o[..., 0], o[..., 1], o[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a2 = A * dx * dx + B * dx * dy + C * dy * dy
    a1 = 2 * A * ox * dx + B * (ox * dy + oy * dx) + 2 * C * oy * dy + D * dx + E * dy - dz
    a0 = A * ox * ox + B * ox * oy + C * oy * oy + D * ox + E * oy + G - oz
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        linear = np.abs(a2) < 1e-12
        disc = np.sqrt(np.maximum(a1 * a1 - 4 * a2 * a0, 0.0))
        valid_disc = linear | (a1 * a1 - 4 * a2 * a0 >= 0)
        candidates = [np.where(linear, -a0 / a1, (-a1 - disc) / (2 * a2)),
                      np.where(linear, np.inf, (-a1 + disc) / (2 * a2))]
    best = np.full(ox.shape, np.inf)
    for t in candidates:
        t = np.where(np.isfinite(t), t, -1.0)
        x, y = ox + t * dx, oy + t * dy
        ok = valid_disc & (t > 0) & (np.abs(x) <= 1) & (np.abs(y) <= 1) & np.isfinite(t)
        best = np.where(ok & (t < best), t, best)
    return best


def graph_truth(name, o, d):
    """``(hit, depth, normal, uv)`` of rays against a graph, in closed form."""
    g = GRAPHS[name]
    t = intersect_graph(name, o, d)
    hit = np.isfinite(t)
    t0 = np.where(hit, t, 0.0)
    p = o + t0[..., None] * d
    x, y = p[..., 0], p[..., 1]
    n = np.stack([-(2 * g["A"] * x + g["B"] * y + g["D"]),
                  -(g["B"] * x + 2 * g["C"] * y + g["E"]), np.ones_like(x)], axis=-1)
    n /= np.linalg.norm(n, axis=-1)[..., None]
    uv = np.stack([(x + 1) / 2, (y + 1) / 2], axis=-1)
    return hit, t0, n, uv


# ---- Scenes ----

def orthographic(res=RES):
    to_world = mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0])
    return {"type": "orthographic", "to_world": to_world @ mi.ScalarTransform4f().scale([1.25, 1.25, 1]),
            "film": film(res), "sampler": {"type": "independent", "sample_count": SPP}}


def perspective(res=RES):
    to_world = mi.ScalarTransform4f().look_at(origin=[1.2, -2.0, 3.5], target=[0, 0, 0],
                                              up=[0, 0, 1])
    return {"type": "perspective", "fov": 45, "to_world": to_world, "film": film(res),
            "sampler": {"type": "independent", "sample_count": SPP}}


def film(res):
    return {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"},
            "pixel_format": "rgb"}


def bezier(name, **extra):
    return dict({"type": "bezier", "bpt": graph_bpt(name), "max_error": 1e-4}, **extra)


def reference_mesh(name, n=96):
    """The same graph as a plain Mitsuba mesh: an n x n grid triangulated in numpy."""
    g = GRAPHS[name]
    s = np.linspace(0.0, 1.0, n + 1)
    U, V = np.meshgrid(s, s, indexing="ij")
    X, Y = 2 * U - 1, 2 * V - 1
    P = np.stack([X, Y, f(g, X, Y)], -1).reshape(-1, 3)
    N = np.stack([-(2 * g["A"] * X + g["B"] * Y + g["D"]), -(g["B"] * X + 2 * g["C"] * Y + g["E"]),
                  np.ones_like(X)], -1).reshape(-1, 3)
    N /= np.linalg.norm(N, axis=1)[:, None]
    k = np.arange(n + 1)
    i, j = np.meshgrid(k[:-1], k[:-1], indexing="ij")
    a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = mi.Mesh("reference", P.shape[0], F.shape[0], has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(P.ravel().astype(np.float32))
    params["vertex_normals"] = mi.Float(N.ravel().astype(np.float32))
    params["vertex_texcoords"] = mi.Float(np.stack([U, V], -1).ravel().astype(np.float32))
    params["faces"] = mi.UInt32(F.ravel().astype(np.uint32))
    params.update()
    return mesh


def render(scene_dict, seed=0, spp=SPP):
    return np.array(mi.render(mi.load_dict(scene_dict), seed=seed, spp=spp))


def pixel_rays(sensor_dict, res=RES, sub=5):
    """The sensor's rays through a sub x sub lattice of points of each pixel (corners
    included): arrays ``(res, res, sub * sub, 3)``."""
    sensor = mi.load_dict(sensor_dict)
    a = np.arange(res)[:, None] + np.linspace(0.0, 1.0, sub)[None, :]   # (res, sub)
    px = np.broadcast_to(a[None, :, None, :], (res, res, sub, sub))     # column
    py = np.broadcast_to(a[:, None, :, None], (res, res, sub, sub))     # row
    sample = mi.Point2f(px.ravel() / res, py.ravel() / res)
    ray, _ = sensor.sample_ray(0.0, 0.5, sample, mi.Point2f(0.5, 0.5))
    shape = (res, res, sub * sub, 3)
    o, d = (np.broadcast_to(np.array(v, dtype=np.float64).T.reshape(-1, 3),
                            (res * res * sub * sub, 3)).reshape(shape) for v in (ray.o, ray.d))
    return o, d


def check_range(rendered, lo, hi, eps, what):
    bad = (rendered < lo - eps) | (rendered > hi + eps)
    assert not bad.any(), (f"{what}: {bad.sum()} of {bad.size} values outside the pixel's range;"
                           f" worst excess {np.max(np.maximum(lo - eps - rendered, rendered - hi - eps)):.3g}")


# ---- Closed-form AOVs ----

@pytest.mark.parametrize("camera", ["orthographic", "perspective"])
@pytest.mark.parametrize("name", ["plane", "saddle", "ridge"])
def test01_aov_closed_form(variant_llvm_ad_rgb, name, camera):
    sensor = orthographic() if camera == "orthographic" else perspective()
    image = render({"type": "scene", "sensor": sensor, "s": bezier(name),
                    "integrator": {"type": "aov", "aovs": "dd:depth,nn:sh_normal,uv:uv"}})
    assert image.shape == (RES, RES, 6)
    o, d = pixel_rays(sensor)
    hit, depth, normal, uv = graph_truth(name, o, d)
    inside, outside = hit.all(axis=2), ~hit.any(axis=2)
    assert inside.sum() > 100 and outside.sum() > 20
    # Coverage: fully covered pixels see the patch on every sample, uncovered ones never.
    covered = image[..., 0] > 0
    assert covered[inside].all() and not covered[outside].any()
    # Values: each pixel's mean lies within the range of the truth over the pixel.
    for channels, truth, eps, what in (([0], depth[..., None], 1e-3, "depth"),
                                       ([1, 2, 3], normal, 3e-3, "normal"),
                                       ([4, 5], uv, 1e-3, "uv")):
        rendered = image[inside][:, channels]
        t = truth[inside]
        check_range(rendered, t.min(axis=1), t.max(axis=1), eps, what)


def test02_depth_integrator(variant_llvm_ad_rgb):
    sensor = perspective()
    image = render({"type": "scene", "sensor": sensor, "s": bezier("saddle"),
                    "integrator": {"type": "depth"}})
    o, d = pixel_rays(sensor)
    hit, depth, _, _ = graph_truth("saddle", o, d)
    inside, outside = hit.all(axis=2), ~hit.any(axis=2)
    value = image[..., 0]
    check_range(value[inside], depth[inside].min(1), depth[inside].max(1), 1e-3, "depth")
    assert np.all(value[outside] == 0.0)


# ---- Furnace: rho * L on a convex diffuse patch ----

RADIANCE_INTEGRATORS = ["path", "volpath", "direct", "ptracer", "prb", "prb_basic",
                        "direct_projective"]


def furnace(integrator, res=RES, spp=SPP):
    return {"type": "scene", "integrator": {"type": integrator},
            "sensor": dict(orthographic(res), sampler={"type": "independent", "sample_count": spp}),
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
            "s": bezier("ridge", bsdf={"type": "diffuse",
                                       "reflectance": {"type": "rgb", "value": 0.5}})}


def furnace_masks(res):
    # Orthographic view of [-1.25, 1.25]^2: pixels fully inside / outside the unit square.
    edges = -1.25 + 2.5 * np.arange(res + 1) / res
    lo, hi = edges[:-1], edges[1:]
    inner = (lo >= -1) & (hi <= 1)
    outer = (hi <= -1) | (lo >= 1)
    inside = inner[:, None] & inner[None, :]
    outside = outer[:, None] | outer[None, :]
    return inside, outside


def check_furnace(image, res):
    inside, outside = furnace_masks(res)
    patch, env = image[inside], image[outside]
    assert np.all(np.isfinite(image))
    mean_patch, mean_env = patch.mean(), env.mean()
    print(f"patch {mean_patch:.4f} (truth 0.5), environment {mean_env:.4f} (truth 1)")
    assert abs(mean_patch - 0.5) < 0.02
    assert abs(mean_env - 1.0) < 0.02
    # Per pixel: well within the noise of a few samples.
    assert np.mean(np.abs(patch - 0.5) < 0.25) > 0.97


@pytest.mark.parametrize("integrator", [i for i in RADIANCE_INTEGRATORS if i != "ptracer"])
def test03_furnace_llvm(variant_llvm_ad_rgb, integrator):
    # (ptracer can neither emit from a constant environment nor connect to an orthographic
    # camera: Endpoint::sample_direction is not implemented; test04 covers it.)
    check_furnace(render(furnace(integrator)), RES)


@pytest.mark.parametrize("integrator", [i for i in RADIANCE_INTEGRATORS if i != "prb_basic"])
def test04_point_light_llvm(variant_llvm_ad_rgb, integrator):
    # A point light of intensity I above the convex ridge (which it lights without shadows):
    # L = rho / pi * I * cos / r^2, in closed form per pixel; the light is not seen directly.
    # (prb_basic cannot reach a delta light.)
    rho, I, light = 0.5, 10.0, np.array([0.2, 0.1, 3.0])
    sensor = perspective()  # ptracer connects to the sensor: no orthographic camera
    image = render({"type": "scene", "integrator": {"type": integrator}, "sensor": sensor,
                    "lamp": {"type": "point", "position": light.tolist(),
                             "intensity": {"type": "rgb", "value": I}},
                    "s": bezier("ridge", bsdf={"type": "diffuse",
                                               "reflectance": {"type": "rgb", "value": rho}})},
                   spp=512 if integrator == "ptracer" else SPP)  # light tracing is noisy
    o, d = pixel_rays(sensor)
    hit, depth, normal, _ = graph_truth("ridge", o, d)
    inside, outside = hit.all(axis=2), ~hit.any(axis=2)
    to_light = light - (o + depth[..., None] * d)
    r2 = np.sum(to_light ** 2, axis=-1)
    truth = rho / np.pi * I * np.sum(normal * to_light, axis=-1) / r2 ** 1.5
    value = image[..., 1]
    relative = value[inside].mean() / truth[inside].mean(axis=1).mean() - 1.0
    print(f"{integrator}: mean relative error {relative:.4f}")
    assert abs(relative) < 0.02
    assert np.all(np.abs(value[outside]) < 1e-6)
    if integrator == "ptracer":  # light tracing: noisy per pixel
        close = np.abs(value[inside] / truth[inside].mean(axis=1) - 1.0) < 0.3
        assert close.mean() > 0.95
    else:  # emitter sampling of a delta light is exact: per-pixel ranges
        t = truth[inside]
        check_range(value[inside], t.min(axis=1), t.max(axis=1), 2e-3, "radiance")


def test05_furnace_scalar_path(variant_scalar_rgb):
    res = 12
    image = np.array(mi.render(mi.load_dict(furnace("path", res=res, spp=8)), seed=0))
    check_furnace(image, res)


# ---- Mitsuba's own triangles ----

@pytest.fixture
def valley_ply(variant_llvm_ad_rgb, tmp_path):
    path = tmp_path / "valley.ply"
    reference_mesh("valley").write_ply(str(path))
    return str(path)


@pytest.mark.parametrize("integrator", RADIANCE_INTEGRATORS)
def test06_same_as_plain_mesh(variant_llvm_ad_rgb, valley_ply, integrator):
    # A concave valley (it sees itself: interreflection), lit by a sky and a small area light,
    # through a perspective camera (silhouettes).
    def scene(shape):
        options = {} if integrator == "direct" else {"max_depth": 4}
        return {"type": "scene", "integrator": dict(type=integrator, **options),
                "sensor": perspective(),
                "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}},
                "lamp": {"type": "rectangle", "to_world": mi.ScalarTransform4f()
                         .translate([0.5, 0.5, 2.0]).scale(0.3).rotate([1, 0, 0], 180),
                         "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 20.0}}},
                "s": shape}
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.6, 0.4]}}
    ours = render(scene(bezier("valley", bsdf=bsdf)))
    theirs = render(scene({"type": "ply", "filename": valley_ply, "bsdf": bsdf}))
    difference = np.abs(ours - theirs).mean() / theirs.mean()
    bias = abs(ours.mean() - theirs.mean()) / theirs.mean()
    print(f"{integrator}: mean {theirs.mean():.4f}, mean |difference| {difference:.2e}, "
          f"mean bias {bias:.2e} (relative)")
    assert theirs.mean() > 0.05
    assert bias < 0.02
    assert difference < 0.08


# ---- Area light: power and surface area ----

@pytest.mark.parametrize("name", ["plane", "saddle", "ridge"])
def test07_surface_area(variant_llvm_ad_rgb, name):
    shape = mi.load_dict({"type": "bezier", "bpt": graph_bpt(name),
                          "emitter": {"type": "area"}})
    area = float(np.ravel(shape.surface_area())[0])
    truth = graph_area(name)
    print(f"{name}: mesh area {area:.7f}, integral {truth:.7f}")
    assert area == pytest.approx(truth, rel=2e-4)


def test08_emitted_power(variant_llvm_ad_rgb):
    # All light of a one-sided Lambertian emitter (flux pi L A) lands on an enclosing black
    # sphere of radius R: its mean irradiance is L A / (4 R^2).
    L, R = 3.0, 2.0
    spp = 1 << 18
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 2},
        "lamp": bezier("ridge", bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
                       emitter={"type": "area", "radiance": {"type": "rgb", "value": L}}),
        "ball": {"type": "sphere", "radius": R, "flip_normals": True,
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
                 "meter": {"type": "irradiancemeter",
                           "film": {"type": "hdrfilm", "width": 1, "height": 1,
                                    "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                           "sampler": {"type": "independent", "sample_count": spp}}},
    })
    measured = float(np.array(mi.render(scene, seed=1)).mean())
    truth = L * graph_area("ridge") / (4 * R * R)
    print(f"irradiance {measured:.5f}, truth {truth:.5f}")
    assert measured == pytest.approx(truth, rel=0.02)
