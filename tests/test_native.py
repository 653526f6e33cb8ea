"""The native exact core (``backend="exact"``) against independent truth.

- the float64 numpy reference (``tests/reference.py``) on the rays of ``test_intersect.py``:
  the teapot, a fold, poles, seams, tiny and huge teapots, a teapot far from the origin,
  grazing rays; on fine and coarse leaf bounds;
- the Dr.Jit exact kernel (:class:`~mi_bezier.exact.ExactIntersector`) on the same rays: one
  truth for both exact kernels (hit/miss, patch, ``t``, ``(u, v)``);
- the patch itself at the hit (``reference.evaluate``) for the records;
- Mitsuba's own ``aov`` and ``path`` integrators on the native shape against ``exact_aov`` /
  ``exact_path`` (and the mesh backend in ``scalar_rgb``, which has no Dr.Jit kernel);
- the fallback: a missing or mismatched build gives one warning and a working mesh shape.

The core is compiled at install (``make env``): where a C++ compiler is on the ``PATH`` and
the core did not load, :func:`test01_core_is_built` fails; the other tests skip then.
"""

import functools
import json
import os
import shutil
import sys
import warnings

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects a working libLLVM before Mitsuba starts)
import drjit as dr
import mitsuba as mi

sys.path.insert(0, os.path.dirname(__file__))
import reference  # noqa: E402
from test_intersect import (camera_rays, compare, diagonal, elevate_to_cubic,  # noqa: E402
                            parabolic_patch, teapot, trace)

from mi_bezier.exact import ExactIntersector  # noqa: E402
from mi_bezier.exact.build import COARSE_FLATNESS, NEWTON_FLATNESS, build_tree  # noqa: E402
from mi_bezier.models import teapot_path  # noqa: E402
from mi_bezier.plugin import native  # noqa: E402
from mi_bezier.plugin.shape import is_bezier  # noqa: E402

FLATNESS = pytest.mark.parametrize("leaf_flatness", [NEWTON_FLATNESS, COARSE_FLATNESS],
                                   ids=["fine", "coarse"])


def compiler():
    return next((shutil.which(c) for c in ("c++", "g++", "clang++") if shutil.which(c)), None)


needs_core = pytest.mark.skipif(native.load() is None,
                                reason=f"native core not loaded: {native.unavailable_reason()}")


@pytest.fixture(autouse=True)
def llvm(request):
    if "variant_scalar_rgb" not in request.fixturenames:
        mi.set_variant("llvm_ad_rgb")
    yield


class NativeIntersector:
    """The native shape of world-space control points ``cp`` (a leaf bound of
    ``leaf_flatness``) in a scene, answering like :class:`ExactIntersector`."""

    def __init__(self, cp, leaf_flatness=None, **props):
        self.shape = native.create(build_tree(cp, leaf_flatness), cp, **props)
        self.scene = mi.load_dict({"type": "scene", "s": self.shape})

    def intersect(self, ray):
        si = self.scene.ray_intersect(ray)
        return si.is_valid(), si.t, si.uv, si.prim_index

    def test(self, ray):
        return self.scene.ray_test(ray)


def teapot_shape(**extra):
    return {"type": "bezier", "filename": reference_teapot(), "backend": "exact", **extra}


def reference_teapot():
    """The shipped teapot's path as a string (Mitsuba's properties take no ``Path``)."""
    return str(teapot_path())


# ---- The build ----

def test01_core_is_built():
    """`make env` compiled the core for every scalar and LLVM variant of the wheel."""
    if compiler() is None:
        pytest.skip("no C++ compiler on the PATH: the install could not build the native core")
    assert native.load() is not None, native.unavailable_reason()
    built = set(native.load().variants)
    wanted = {v for v in mi.variants() if v.startswith(("scalar_", "llvm_"))}
    assert wanted <= built or os.environ.get("MI_BEZIER_NATIVE_VARIANTS"), wanted - built


# ---- One truth: the reference and the Dr.Jit kernel ----

def folded_patch():
    net = np.zeros((4, 2, 3))
    for i, (x, z) in enumerate(zip([0.0, 2.2, -1.2, 1.0], [0.0, 0.0, 1.0, 1.0])):
        for j in range(2):
            net[i, j] = [x, j, z]
    return elevate_to_cubic(net)[None]


def pole_rays(cp, count=150, seed=8):
    poles = [edge[0] for P in cp for edge in (P[0, :], P[3, :], P[:, 0], P[:, 3])
             if np.allclose(edge, edge[0])]
    poles = np.unique(np.round(np.array(poles), 9), axis=0)
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(len(poles), count, 3))
    w /= np.linalg.norm(w, axis=2, keepdims=True)
    o = poles[:, None] + 4.0 * w
    d = poles[:, None] + rng.normal(size=w.shape) * 1e-3 - o
    return o.reshape(-1, 3), d.reshape(-1, 3)


def seam_rays(cp, seed=7):
    """Rays at 0-80 degrees from the normal aimed at points of every patch's four edges."""
    s = np.linspace(0.05, 0.95, 7)
    u = np.concatenate([np.zeros(7), np.ones(7), s, s])
    v = np.concatenate([s, s, np.zeros(7), np.ones(7)])
    P = np.repeat(cp, len(u), axis=0)
    S, S_u, S_v = reference.evaluate(P, np.tile(u, len(cp)), np.tile(v, len(cp)))
    n = np.cross(S_u, S_v)
    keep = np.linalg.norm(n, axis=1) > 1e-9
    S, n = S[keep], n[keep] / np.linalg.norm(n[keep], axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    o, d = [], []
    for angle in np.radians([0, 30, 60, 80]):
        w = rng.normal(size=S.shape)
        w -= np.sum(w * n, 1, keepdims=True) * n
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        back = -n * np.cos(angle) + w * np.sin(angle)
        o.append(S + 1e-2 * back)
        d.append(-back)
    return np.concatenate(o), np.concatenate(d)


def grazing_rays(n=3000, seed=10):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-0.9, 0.9, n)
    offset = rng.choice([-1, 1], n) * 10 ** rng.uniform(-4, -2, n)
    slope = 2 * x0
    d = np.stack([np.ones(n), np.zeros(n), slope], 1)
    o = np.stack([x0 - 2, rng.uniform(0.05, 0.95, n), x0 ** 2 - 2 * slope + offset], 1)
    return o, d


def pinhole_rays(cp, res=64):
    """Camera rays from one eye through a grid, in scanline order: Embree hands them to a leaf
    as packets with many live lanes (the packet path; random rays come one lane at a time)."""
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    centre, size = 0.5 * (lo + hi), np.linalg.norm(hi - lo)
    eye = centre + np.array([0.3, -1.2, 0.7]) * size
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    s = np.linspace(-0.25, 0.25, res)
    x, y = np.meshgrid(s, s)
    d = forward + x.reshape(-1, 1) * right + y.reshape(-1, 1) * up
    return np.broadcast_to(eye, d.shape).copy(), d


def _scaled(scale, shift):
    def make():
        cp = (teapot() * scale + shift).astype(np.float32).astype(np.float64)
        o, d = (a.astype(np.float32).astype(np.float64) for a in camera_rays(cp, 1500, 11))
        return cp, o, d
    return make


#: name: () -> (control points, origins, directions).
CASES = {
    "teapot": lambda: (teapot(), *camera_rays(teapot(), 4000, 6)),
    "camera": lambda: (teapot(), *pinhole_rays(teapot())),
    "fold": lambda: (folded_patch(), *camera_rays(folded_patch(), 2000, 5)),
    "poles": lambda: (teapot(), *pole_rays(teapot())),
    "seams": lambda: (teapot(), *seam_rays(teapot())),
    "tiny": _scaled(1e-3, 0.0),
    "huge": _scaled(1e4, 0.0),
    "far": _scaled(1.0, 1e5),
    "grazing": lambda: (parabolic_patch(), *grazing_rays()),
}


@functools.lru_cache(maxsize=None)
def case_rays(case):
    """The rays of a case and the reference's answers (computed once per session)."""
    cp, o, d = CASES[case]()
    return cp, o, d, reference.intersect(cp, o, d)


@needs_core
@FLATNESS
@pytest.mark.parametrize("case", list(CASES))
def test02_agrees_with_the_reference(case, leaf_flatness):
    cp, o, d, ref = case_rays(case)
    X = NativeIntersector(cp, leaf_flatness)
    valid, t, uv, index = trace(X, o, d)
    compare(f"native {case}", cp, o, d, valid, t, ref, max_rel_dt=2e-4, max_bad_fraction=0.0,
            excuse_grazing=0.01)
    if case == "seams":
        assert valid.all()      # either side of a shared edge is right
    elif case != "poles":       # at a pole every u (or v) is the same point
        hits = valid & ref["hit"]
        assert np.mean(index[hits] == ref["patch"][hits]) > 0.99
        both = hits & (index == ref["patch"])
        assert np.abs(uv[both] - np.stack([ref["u"], ref["v"]], 1)[both]).max() < 1e-3


@needs_core
@FLATNESS
@pytest.mark.parametrize("case", list(CASES))
def test03_agrees_with_the_drjit_kernel(case, leaf_flatness):
    """Both exact kernels answer the same rays the same way: the same hits on the same
    patches, ``t`` and ``(u, v)`` to float32 rounding of the Newton solve."""
    cp, o, d, ref = case_rays(case)
    X, kernel = NativeIntersector(cp, leaf_flatness), ExactIntersector(cp,
                                                                     leaf_flatness=leaf_flatness)
    valid, t, uv, index = trace(X, o, d)
    valid_k, t_k, uv_k, index_k = trace(kernel, o, d)
    differ = valid != valid_k
    both = valid & valid_k
    # At a shared edge either patch is right (seams); t and (u, v) are compared where the
    # ray crosses the surface cleanly (near a tangency, two roots merge and t is
    # ill-conditioned) and away from poles (where u or v is any).
    clean = both & (ref["cos"] >= 0.01) & ~ref["ambiguous"]
    same = clean & (index == index_k)
    # The roots' rounding (residual tolerance ~4e-6 of the diagonal) moves t by that over the
    # cosine between the ray and the normal.
    scale = np.linalg.norm(d, axis=1) * ref["cos"] / diagonal(cp)
    dt = np.abs(t[same] - t_k[same]) * scale[same]
    print(f"\n[native vs Dr.Jit, {case}] rays {len(valid)}, hits {int(valid_k.sum())}, "
          f"{int(differ.sum())} differ on hit/miss, {int((both & ~(index == index_k)).sum())} "
          f"on the patch, worst |dt| cos/diag {dt.max() if dt.size else 0:.1e}")
    assert differ.mean() <= 1e-3
    assert dt.size == 0 or dt.max() < 1e-5
    # Shadow rays: any hit below maxt.
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    ray.maxt = mi.Float(np.where(valid_k, 0.5 * t_k, 10.0).astype(np.float32))
    test, test_k = X.test(ray).numpy(), kernel.test(ray).numpy()
    assert np.mean(test != test_k) <= 1e-3
    if case not in ("seams", "poles"):
        assert (both & (index != index_k)).mean() <= 1e-3
        assert np.abs(uv - uv_k)[same].max(initial=0.0) < 1e-4


@needs_core
def test04_scalar_variant(variant_scalar_rgb):
    """scalar_rgb: Embree calls the one-ray routine."""
    cp = teapot()
    o, d = camera_rays(cp, 300, 21)
    scene = mi.load_dict({"type": "scene", "s": teapot_shape()})
    assert not is_bezier(scene.shapes()[0])
    valid, t = np.zeros(len(o), bool), np.full(len(o), np.inf)
    for k in range(len(o)):
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o[k]), mi.Vector3f(*d[k])))
        valid[k], t[k] = bool(si.is_valid()), float(si.t)
        assert scene.ray_test(mi.Ray3f(mi.Point3f(*o[k]), mi.Vector3f(*d[k]))) == valid[k]
    compare("native scalar teapot", cp, o, d, valid, t, reference.intersect(cp, o, d),
            max_rel_dt=2e-4, excuse_grazing=0.01)


# ---- Records ----

@needs_core
@pytest.mark.parametrize("flip", [False, True])
def test05_records(flip):
    cp = teapot()
    o, d = camera_rays(cp, 3000, 14)
    o = np.concatenate([o, *pole_rays(cp, 20)[:1]])
    d = np.concatenate([d, pole_rays(cp, 20)[1]])
    X = NativeIntersector(cp, flip_normals=flip)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    si = X.scene.ray_intersect(ray)
    valid = si.is_valid().numpy()
    uv, index = si.uv.numpy().T[valid], si.prim_index.numpy()[valid]
    S, S_u, S_v = reference.evaluate(cp[index], uv[:, 0], uv[:, 1])
    diag = diagonal(cp)
    p, n = si.p.numpy().T[valid], si.n.numpy().T[valid]
    assert np.abs(p - S).max() < 1e-5 * diag
    assert np.abs(p - (o + si.t.numpy()[:, None] * d)[valid]).max() < 1e-4 * diag
    assert np.all(np.isfinite(n)) and np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    N = np.cross(S_u, S_v)
    good = np.linalg.norm(N, axis=1) > 1e-6 * diag ** 2
    N = N[good] / np.linalg.norm(N[good], axis=1, keepdims=True)
    assert np.abs(n[good] - (-N if flip else N)).max() < 1e-3
    assert np.allclose(si.sh_frame.n.numpy().T[valid], n)
    assert np.allclose(si.dp_du.numpy().T[valid], S_u, atol=1e-4 * diag)
    assert np.allclose(si.dp_dv.numpy().T[valid], S_v, atol=1e-4 * diag)
    assert np.all(np.isinf(si.t.numpy()[~valid]))
    wi = si.wi.numpy().T[valid]
    assert np.allclose(np.linalg.norm(wi, axis=1), np.linalg.norm(d[valid], axis=1), rtol=1e-4)
    # The pole rays hit at the poles: their normals are finite too (checked above).
    assert valid[-20:].any()


# ---- Mitsuba's integrators ----

def _scene(backend, spp=8, res=24):
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 35,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[2, -7, 5],
                                                              target=[0.2, 0, 1.4],
                                                              up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "light": {"type": "constant"},
        "sun": {"type": "directional", "direction": [1, 1, -2], "irradiance": 3.0},
        "teapot": {"type": "bezier", "filename": reference_teapot(), "backend": backend,
                   "flip_normals": True,
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                               "value": [0.6, 0.5, 0.3]}}},
    })


@needs_core
def test06_aov_matches_exact_aov():
    """Mitsuba's `aov` on the native shape sees what `exact_aov` sees on the same rays."""
    aovs = "d:depth,uv:uv,n:geo_normal,i:prim_index"
    native_img = np.array(mi.render(_scene("exact"), spp=1, seed=3,
                                    integrator=mi.load_dict({"type": "aov", "aovs": aovs})))
    exact_img = np.array(mi.render(_scene("mesh"), spp=1, seed=3,
                                   integrator=mi.load_dict({"type": "exact_aov",
                                                            "aovs": aovs})))
    depth, depth_x = native_img[..., 0], exact_img[..., 0]
    hit, hit_x = depth > 0, depth_x > 0
    assert hit.sum() > 100
    assert np.mean(hit != hit_x) < 0.01
    both = hit & hit_x & (native_img[..., 6] == exact_img[..., 6])
    assert both.mean() > 0.95 * hit.mean()
    assert np.abs(depth - depth_x)[both].max() < 1e-4 * depth[both].max()
    assert np.abs(native_img[..., 1:6] - exact_img[..., 1:6])[both].max() < 2e-3


def _relative_difference(a, b):
    return float(np.abs(a - b).mean() / max(np.abs(b).mean(), 1e-8))


@needs_core
def test07_path_matches_exact_path():
    """`path` on the native shape against `exact_path` on the mesh-backed shape: the same
    image up to noise (independent seeds), measured against the noise between two seeds."""
    spp = 32
    path = {"type": "path", "max_depth": 4}
    a = np.array(mi.render(_scene("exact", spp), spp=spp, seed=1, integrator=mi.load_dict(path)))
    b = np.array(mi.render(_scene("mesh", spp), spp=spp, seed=2,
                           integrator=mi.load_dict({"type": "exact_path", "max_depth": 4})))
    c = np.array(mi.render(_scene("mesh", spp), spp=spp, seed=3,
                           integrator=mi.load_dict({"type": "exact_path", "max_depth": 4})))
    noise = _relative_difference(b, c)
    print(f"\n[path native vs exact_path] {_relative_difference(a, b):.4f}, noise {noise:.4f}")
    assert _relative_difference(a, b) < 1.5 * noise + 1e-3


@needs_core
def test08_scalar_path_matches_the_mesh(variant_scalar_rgb):
    """scalar_rgb (no Dr.Jit kernel there): `path` on the native shape against `path` on the
    mesh backend (within its certified 1e-4 of the surface), within noise."""
    spp = 8
    path = {"type": "path", "max_depth": 3}
    a = np.array(mi.render(_scene("exact", spp, 16), spp=spp, seed=1,
                           integrator=mi.load_dict(path)))
    b = np.array(mi.render(_scene("mesh", spp, 16), spp=spp, seed=2,
                           integrator=mi.load_dict(path)))
    c = np.array(mi.render(_scene("mesh", spp, 16), spp=spp, seed=3,
                           integrator=mi.load_dict(path)))
    noise = _relative_difference(b, c)
    print(f"\n[scalar path native vs mesh] {_relative_difference(a, b):.4f}, noise {noise:.4f}")
    assert _relative_difference(a, b) < 1.5 * noise + 1e-3


# ---- Fallback and refusals ----

@pytest.fixture
def fresh_state():
    native.reset()
    yield
    native.reset()


def _fallback_shapes(monkeypatch, record):
    """Two exact-backend shapes loaded while the build record is ``record`` (None: absent),
    and the warnings they raised."""
    monkeypatch.setattr(native, "record_path", lambda: record)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        shapes = [mi.load_dict(teapot_shape()) for _ in range(2)]
    return shapes, [w for w in caught if "backend='exact'" in str(w.message)]


def test09_fallback_without_a_build(monkeypatch, tmp_path, fresh_state):
    shapes, caught = _fallback_shapes(monkeypatch, tmp_path / "absent.json")
    assert len(caught) == 1, [str(w.message) for w in caught]
    assert "not built" in str(caught[0].message) and "pip install" in str(caught[0].message)
    assert all(is_bezier(s) for s in shapes)
    # The mesh shape works.
    scene = mi.load_dict({"type": "scene", "s": shapes[0]})
    ray = mi.Ray3f(mi.Point3f(0, -8, 1.5), mi.Vector3f(0, 1, 0))
    assert scene.ray_intersect(ray).is_valid().numpy().all()


def test10_fallback_on_another_mitsuba_version(monkeypatch, tmp_path, fresh_state):
    record = tmp_path / "record.json"
    record.write_text(json.dumps(dict(mitsuba="3.8.0", drjit=dr.__version__,
                                      variants=["scalar_rgb"], seconds=1.0, error=None)))
    shapes, caught = _fallback_shapes(monkeypatch, record)
    assert len(caught) == 1
    assert "mitsuba 3.8.0" in str(caught[0].message) and mi.__version__ in str(caught[0].message)
    assert all(is_bezier(s) for s in shapes)


def test11_fallback_after_a_failed_build(monkeypatch, tmp_path, fresh_state):
    record = tmp_path / "record.json"
    record.write_text(json.dumps(dict(mitsuba=None, drjit=None, variants=[], seconds=None,
                                      error="no C++ compiler found (set CXX)")))
    shapes, caught = _fallback_shapes(monkeypatch, record)
    assert len(caught) == 1 and "no C++ compiler found" in str(caught[0].message)


@needs_core
def test12_refusals():
    """What the exact shape cannot do yet is refused naming backend="mesh"."""
    with pytest.raises(RuntimeError, match='backend="mesh"'):
        mi.load_dict(teapot_shape(sensor={"type": "irradiancemeter",
                                          "film": {"type": "hdrfilm", "rfilter": {"type": "box"}}}))
    with pytest.raises(RuntimeError, match='backend="mesh"'):
        mi.load_dict(teapot_shape()).surface_area()   # computed for emitters only
    scene = mi.load_dict({"type": "scene", "t": teapot_shape()})
    params = mi.traverse(scene)
    key = "t.control_points"
    assert key in params
    params[key] = params[key] * 1.01
    with pytest.raises(RuntimeError, match='backend="mesh"'):
        params.update()
    with pytest.raises(RuntimeError, match="backend must be one of mesh, exact"):
        mi.load_dict(teapot_shape(backend="bogus"))


@needs_core
def test13_bad_input_and_degenerate_rays():
    cp = teapot()
    bad = cp.copy()
    bad[3, 1, 2, 0] = np.nan
    with pytest.raises(RuntimeError, match="patch 3 are not finite"):
        mi.load_dict({"type": "bezier", "backend": "exact", "control_points": mi.TensorXf(
            bad.astype(np.float32).ravel(), shape=bad.shape)})
    X = NativeIntersector(cp)
    nan, inf = float("nan"), float("inf")
    o = np.array([[0, -8, 1.5]] * 3 + [[nan, 0, 0], [inf, 0, 0], [0, -8, 1.5]])
    d = np.array([[0, 0, 0], [nan, 1, 0], [inf, 1, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0]])
    valid, t, _, _ = trace(X, o, d)
    assert not valid[:5].any() and valid[5]
    # Long and short directions: the same hit, t in units of d. (Embree's own traversal, for
    # triangles too, loses rays beyond about 1e-20 and 1e20: they never reach the shape.)
    for scale in (1e-10, 1e10):
        valid_s, t_s, _, _ = trace(X, o[5:], d[5:] * scale)
        assert valid_s.all() and np.allclose(t_s * scale, t[5], rtol=1e-4)


@needs_core
@pytest.mark.parametrize("variant", ["scalar_spectral", "llvm_ad_mono", "llvm_ad_spectral",
                                     "llvm_ad_spectral_polarized"])
def test14_other_variants(variant):
    """The other compiled variants: Mitsuba's `path`, `direct` and `volpath` render the native
    shape, an emissive one lights a floor as its mesh does, and its hits agree with the mesh
    backend's to within the mesh's max_error."""
    from conftest import use_variant
    use_variant(variant)
    if variant not in native.load().variants:
        pytest.skip(f"the native core was not compiled for {variant}")
    for integrator in ("path", "direct", "volpath"):
        image = np.array(mi.render(_scene("exact", 2, 8), spp=2,
                                   integrator=mi.load_dict({"type": integrator})))
        assert np.isfinite(image).all() and image.mean() > 0
    # An exact emitter lights a floor as its mesh does (sample_position in this variant).
    lit = [lit_floor(teapot_light(backend), 16, res=8) for backend in ("exact", "mesh")]
    assert abs(lit[0].mean() / lit[1].mean() - 1) < 0.1
    ray = mi.Ray3f(mi.Point3f(0.2, -8, 1.5), mi.Vector3f(0, 1, 0))
    # The scenes outlive the (lazily evaluated) queries.
    scenes = [mi.load_dict({"type": "scene", "s": teapot_shape(backend=b)})
              for b in ("exact", "mesh")]
    t = [float(np.asarray(scene.ray_intersect(ray).t).ravel()[0]) for scene in scenes]
    assert abs(t[0] - t[1]) < 1e-3, t


@needs_core
@pytest.mark.parametrize("count", [1, 3])
def test15_quiet_load(capfd, count):
    """A model of 1 or 3 patches loads without a word on stderr (the shape's
    tensors of length 3 were tried as vectors and colours, and nanobind printed each failure);
    `control_points` keeps its (N, 4, 4, 3) shape. (The patches come as .bpt text: a
    `control_points` tensor of 3 patches is tried so by Mitsuba whatever the backend.)"""
    cp = np.repeat(folded_patch(), count, axis=0) + np.arange(count)[:, None, None, None]
    bpt = f"{count}\n" + "".join("3 3\n" + " ".join(f"{x:.17g}" for x in P.ravel()) + "\n"
                                  for P in cp)
    scene = mi.load_dict({"type": "scene", "s": {"type": "bezier", "backend": "exact",
                                                  "bsdf": {"type": "diffuse"}, "bpt": bpt}})
    assert not is_bezier(scene.shapes()[0])          # the native shape
    assert "nanobind" not in capfd.readouterr().err
    assert tuple(mi.traverse(scene)["s.control_points"].shape) == (count, 4, 4, 3)


# ---- Area emitters on the exact shape ----

def extruded_curve(xs, ys, height=2.0):
    """The patch ``S(u, v) = (x(u), y(u), height v)`` of the cubic ``(x(u), y(u))`` with control
    points ``xs``, ``ys`` (float32-representable), its normal ``(y'(u), -x'(u), 0) height``."""
    P = np.zeros((1, 4, 4, 3))
    for i in range(4):
        for j in range(4):
            P[0, i, j] = (xs[i], ys[i], height * j / 3.0)
    return P.astype(np.float32).astype(np.float64)


def arc_length_cdf(P, u):
    """``(length from 0 to u) / (whole length)`` of the patch's ``v = 0`` curve, and its
    length: float64 Gauss-Legendre (48 nodes on each of 64 intervals), not mi_bezier's."""
    x, w = np.polynomial.legendre.leggauss(48)
    edges = np.linspace(0.0, 1.0, 65)
    a, b = edges[:-1, None], edges[1:, None]
    t = (0.5 * (b - a) * (x + 1) + a).ravel()
    _, S_u, _ = reference.evaluate(np.repeat(P, t.size, axis=0), t, np.zeros_like(t))
    speed = (np.linalg.norm(S_u, axis=1).reshape(64, 48) * 0.5 * (b - a)) @ w
    cumulative = np.concatenate([[0.0], np.cumsum(speed)])
    return np.interp(u, edges, cumulative) / cumulative[-1], cumulative[-1]


# Control points bunched at the start: the curve's speed varies about tenfold along u.
BUNCHED = (np.array([0.0, 0.05, 0.1, 3.0]), np.array([0.0, 0.4, -0.3, 0.5]))


@needs_core
def test16_emitter_surface_area():
    """The exact shape's area against analytic values: a planar square with an uneven net
    (4), and an extruded cubic (height times the curve's length)."""
    square = np.zeros((1, 4, 4, 3))
    for i in range(4):
        for j in range(4):
            square[0, i, j] = (-1 + 2 * (i / 3) ** 1.5, -1 + 2 * j / 3, 0.0)
    square = square.astype(np.float32).astype(np.float64)
    curve = extruded_curve(*BUNCHED)
    length = arc_length_cdf(curve, np.array([1.0]))[1]
    for P, area in ((square, 4.0), (curve, 2.0 * length), (teapot(), None)):
        emitter = {"type": "area", "radiance": 1.0}
        shape = native.create(build_tree(P), P, emitter=mi.load_dict(emitter))
        exact = float(np.ravel(shape.surface_area())[0])
        if area is None:   # the teapot: above its certified triangles' area, within 0.1 %
            mesh = mi.load_dict({"type": "bezier", "filename": reference_teapot()})
            area = float(np.ravel(mesh.surface_area())[0])
            assert area < exact < area * 1.001
        else:
            assert exact == pytest.approx(area, rel=2e-6)


@needs_core
@pytest.mark.parametrize("flip", [False, True])
def test17_emitter_samples_are_uniform_in_area(flip):
    """sample_position on the extruded bunched curve: points on the surface with its normal,
    pdf 1 / area, and uniform in area (Kolmogorov-Smirnov against the arc-length CDF in u and
    the uniform CDF in v; sampling uniformly in u instead is 0.2 away)."""
    P = extruded_curve(*BUNCHED)
    shape = native.create(build_tree(P), P, emitter=mi.load_dict({"type": "area"}),
                          flip_normals=flip)
    n = 1 << 16
    sample = np.random.default_rng(5).random((2, n)).astype(np.float32)
    ps = shape.sample_position(0.0, mi.Point2f(sample))
    p, normal, uv = (np.array(x, dtype=np.float64).T for x in (ps.p, ps.n, ps.uv))
    S, S_u, S_v = reference.evaluate(np.repeat(P, n, axis=0), uv[:, 0], uv[:, 1])
    assert np.abs(p - S).max() < 1e-5 * diagonal(P)
    N = np.cross(S_u, S_v) * (-1 if flip else 1)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    assert np.abs(normal - N).max() < 1e-4
    cdf_u, length = arc_length_cdf(P, uv[:, 0])
    assert np.allclose(np.array(ps.pdf), 1.0 / (2.0 * length), rtol=2e-6)
    bound = 1.63 / np.sqrt(n)      # the 1 % level of the Kolmogorov distribution
    for values in (cdf_u, uv[:, 1]):
        ks = np.abs(np.sort(values) - (np.arange(n) + 0.5) / n).max()
        assert ks < bound, ks
    assert np.abs(np.sort(arc_length_cdf(P, sample[0])[0]) - (np.arange(n) + 0.5) / n).max() > 0.1


def lit_floor(emitter_shape, spp, integrator="direct", res=24):
    """A diffuse floor under ``emitter_shape`` (emitting downwards, at height 1), seen from
    above at an angle."""
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": integrator},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, -3.5, 3],
                                                              target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4),
                  "bsdf": {"type": "diffuse"}},
        "light": emitter_shape})
    return np.array(mi.render(scene, seed=1), dtype=np.float64)


def square_light():
    """The square [-0.5, 0.5]^2 at z = 1 as a bicubic patch (normal +z, flipped down)."""
    P = np.zeros((1, 4, 4, 3))
    for i in range(4):
        for j in range(4):
            P[0, i, j] = (-0.5 + (i / 3) ** 1.5, -0.5 + j / 3, 1.0)  # uneven in u
    return P


def compare_blocks(image, truth, mean_tolerance, block_tolerance, blocks=4):
    """The images' means within ``mean_tolerance``, and their means over ``blocks`` x
    ``blocks`` tiles within ``block_tolerance`` (relative)."""
    h, w = truth.shape[:2]
    k = blocks

    def tiles(x):
        return x[:h // k * k, :w // k * k].reshape(k, h // k, k, w // k, -1).mean((1, 3))
    assert abs(image.mean() / truth.mean() - 1) < mean_tolerance
    assert np.abs(tiles(image) / tiles(truth) - 1).max() < block_tolerance


@needs_core
@pytest.mark.parametrize("integrator", ["direct", "path"])
def test18_emitter_lights_like_mitsubas_rectangle(integrator):
    """An emissive exact square (uneven parameterisation) lights a floor as Mitsuba's own
    rectangle emitter does (emitter sampling and BSDF-sampled hits, MIS)."""
    P = square_light()
    ours = native.create(build_tree(P), P, flip_normals=True,
                         emitter=mi.load_dict({"type": "area", "radiance": 5.0}))
    truth = {"type": "rectangle", "flip_normals": True,
             "emitter": {"type": "area", "radiance": 5.0},
             "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).scale(0.5)}
    image, reference_image = lit_floor(ours, 64, integrator), lit_floor(truth, 64, integrator)
    compare_blocks(image, reference_image, 0.02, 0.06)


def teapot_light(backend):
    """An emissive teapot, a quarter of its size, hovering at height 1."""
    return {"type": "bezier", "filename": reference_teapot(), "backend": backend,
            "flip_normals": True,   # its normals point inward
            "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).scale(0.25),
            "emitter": {"type": "area", "radiance": 3.0}}


@needs_core
def test19_curved_emitter_against_its_mesh(variant_scalar_rgb):
    """An emissive teapot (poles, folds) lights a floor as its certified triangles do, in the
    scalar variant too; its own image agrees with Mitsuba's rendering of the mesh backend."""
    image = lit_floor(teapot_light("exact"), 64, res=16)
    truth = lit_floor(teapot_light("mesh"), 64, res=16)
    compare_blocks(image, truth, 0.03, 0.2, blocks=2)


@needs_core
def test20_emitter_nested_in_xml():
    """An ``<emitter>`` nested in an exact ``bezier`` shape in scene XML (Mitsuba names it by
    position, not "emitter") gets the shape's sampling table."""
    scene = mi.load_string(f"""<scene version="3.0.0">
        <shape type="bezier">
            <string name="filename" value="{reference_teapot()}"/>
            <string name="backend" value="exact"/>
            <emitter type="area"><rgb name="radiance" value="2"/></emitter>
        </shape>
    </scene>""")
    (shape,) = scene.shapes()
    assert not is_bezier(shape) and shape.emitter() is not None
    assert float(np.ravel(shape.surface_area())[0]) > 52.8
