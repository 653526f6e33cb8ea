"""Tests of the exact intersector against independent truth.

Truth comes from closed forms (plane, bilinear and parabolic patches), from the float64 numpy
reference in ``tests/reference.py`` (subdivision + Newton, written separately), and from the
mesh backend's tessellation traced by Embree (hit/miss coverage). Each comparison prints its
hit/miss agreement and worst ``|Δt|`` relative to the bounding-box diagonal (``pytest -s``).
"""

import math
import os
import sys

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects a working libLLVM before Mitsuba starts)
import drjit as dr
import mitsuba as mi

sys.path.insert(0, os.path.dirname(__file__))
import reference  # noqa: E402

from mi_bezier import load_bpt  # noqa: E402
from mi_bezier.exact import ExactIntersector  # noqa: E402
from mi_bezier.exact.build import COARSE_FLATNESS, NEWTON_FLATNESS  # noqa: E402
from mi_bezier.mesh.tessellation import tessellate
from mi_bezier.plugin.shape import plain_mesh
from mi_bezier.models import teapot_path  # noqa: E402

TEAPOT = teapot_path()  # the Newell teapot shipped in the package
#: The accuracy tests run on a fine tree (leaves Newton solves as they are) and on coarse ones
#: (curved leaves, which the kernel solves directly where it can prove the root and splits per
#: ray where it cannot): 0.2 (four leaves per patch of the tori grid, ~45° each; the default
#: for large models) and 0.4 (one per patch, ~90°).
FLATNESS = pytest.mark.parametrize("leaf_flatness", [NEWTON_FLATNESS, COARSE_FLATNESS, 0.4],
                                   ids=["fine", "coarse", "coarsest"])


@pytest.fixture(scope="module", autouse=True)
def variant_llvm_ad_rgb():
    mi.set_variant("llvm_ad_rgb")
    yield


# ---- Helpers ----

def elevate_to_cubic(points):
    """Exact degree elevation of a ``(du+1, dv+1, 3)`` Bézier net to ``(4, 4, 3)``."""
    P = np.asarray(points, dtype=np.float64)
    for axis in (0, 1):
        while P.shape[axis] < 4:
            A = np.moveaxis(P, axis, 0)
            n = A.shape[0] - 1
            Q = [A[0]] + [k / (n + 1) * A[k - 1] + (1 - k / (n + 1)) * A[k]
                          for k in range(1, n + 1)] + [A[n]]
            P = np.moveaxis(np.stack(Q), 0, axis)
    return P


def plane_patch():
    """``S(u, v) = (u, v, 0)``."""
    i, j = np.meshgrid(np.arange(4) / 3, np.arange(4) / 3, indexing="ij")
    return np.stack([i, j, 0 * i], axis=-1)[None]


def trace(X, o, d, maxt=None):
    """Run the intersector on numpy rays; return numpy ``(valid, t, uv, index)``."""
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    if maxt is not None:
        ray.maxt = mi.Float(np.broadcast_to(maxt, o.shape[:1]).astype(np.float32))
    valid, t, uv, index = X.intersect(ray)
    dr.eval(valid, t, uv, index)
    return valid.numpy(), t.numpy(), uv.numpy().T, index.numpy()


def diagonal(cp):
    pts = cp.reshape(-1, 3)
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))


def compare(name, cp, o, d, valid, t, ref, max_rel_dt=1e-4, max_bad_fraction=0.0,
            excuse_grazing=0.0):
    """Compare with the reference; excuse ambiguous (near-silhouette) rays, return stats."""
    diag = diagonal(cp)
    excused = ref["ambiguous"] | (ref["hit"] & (ref["cos"] < excuse_grazing))
    disagree = valid != ref["hit"]
    bad = disagree & ~excused
    both = valid & ref["hit"]
    with np.errstate(invalid="ignore"):
        dt = np.abs(t - ref["t"])[both] * np.linalg.norm(d[both], axis=1) / diag
    worst = float(dt.max()) if dt.size else 0.0
    worst_clean = float(dt[~excused[both]].max()) if np.any(~excused[both]) else 0.0
    print(f"\n[{name}] rays {len(valid)}, hits {int(ref['hit'].sum())}, agreement "
          f"{1 - disagree.mean():.5f} ({int(disagree.sum())} differ, {int(bad.sum())} "
          f"unexcused), worst |dt|/diag {worst:.2e} (non-grazing {worst_clean:.2e})")
    assert bad.mean() <= max_bad_fraction, np.flatnonzero(bad)[:10]
    assert worst_clean <= max_rel_dt
    return worst


def teapot():
    return load_bpt(TEAPOT)


def camera_rays(cp, count, seed, distance=3.0):
    """Rays from random points on a sphere around the model towards random points in it."""
    rng = np.random.default_rng(seed)
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    w = rng.normal(size=(count, 3))
    o = centre + distance * radius * w / np.linalg.norm(w, axis=1, keepdims=True)
    target = lo + rng.random((count, 3)) * (hi - lo)
    return o, target - o


def mesh_scene(cp, max_error):
    """A plain Mitsuba mesh of the mesh backend's tessellation, in a scene."""
    tess = tessellate(cp, max_error)
    mesh = plain_mesh(tess, "m")
    return mi.load_dict({"type": "scene", "m": mesh})


# ---- Analytic patches ----

@FLATNESS
def test01_plane_closed_form(leaf_flatness):
    cp = plane_patch()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(1)
    n = 4000
    target = np.stack([rng.uniform(-0.2, 1.2, n), rng.uniform(-0.2, 1.2, n), np.zeros(n)], 1)
    w = rng.normal(size=(n, 3))
    w[:, 2] = np.abs(w[:, 2]) + 0.05
    o = target + w * rng.uniform(0.2, 3.0, (n, 1))
    d = target - o
    valid, t, uv, index = trace(X, o, d)
    inside = np.all((target[:, :2] >= 0) & (target[:, :2] <= 1), axis=1)
    margin = np.min(np.abs(np.concatenate([target[:, :2], 1 - target[:, :2]], 1)), axis=1)
    clear = margin > 1e-5
    assert np.all(valid[clear] == inside[clear])
    # float32 rays: the error along the plane grows like |o| / cos(angle to the normal).
    cos = np.abs(d[:, 2]) / np.linalg.norm(d, axis=1)
    allowed = 1e-6 + 1e-6 * np.linalg.norm(o, axis=1) / cos
    sel = valid & inside
    assert np.all(np.abs(t[sel] - 1.0) * np.linalg.norm(d[sel], axis=1) < allowed[sel])
    assert np.all(np.abs(uv[sel] - target[sel, :2]).max(1) < allowed[sel])
    assert np.all(index[valid] == 0)
    print(f"\n[plane] {n} rays, hit/miss agreement {np.mean(valid[clear] == inside[clear]):.5f}, "
          f"worst |dt|/diag {np.abs(t[sel] - 1).max() / diagonal(cp):.2e}")


@FLATNESS
def test02_bilinear_closed_form(leaf_flatness):
    h = 0.7
    corners = np.array([[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, h]]], dtype=np.float64)
    cp = elevate_to_cubic(corners)[None]        # S(u, v) = (u, v, h u v)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(2)
    n = 4000
    x, y = rng.uniform(0.001, 0.999, n), rng.uniform(0.001, 0.999, n)
    o = np.stack([x, y, np.full(n, 5.0)], 1)
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    valid, t, uv, _ = trace(X, o, d)
    assert valid.all()
    assert np.abs(t - (5.0 - h * x * y)).max() < 1e-5
    assert np.abs(uv - np.stack([x, y], 1)).max() < 1e-5
    # Oblique rays against the reference.
    o, d = camera_rays(cp, 3000, 3)
    valid, t, _, _ = trace(X, o, d)
    compare("bilinear", cp, o, d, valid, t, reference.intersect(cp, o, d))


def parabolic_patch(a=1.0):
    """``S(u, v) = (2u - 1, v, a (2u - 1)²)``: a parabolic cylinder, exactly quadratic in u."""
    x = np.array([-1.0, 0.0, 1.0])
    z = np.array([a, -a, a])            # Bézier net of a x² on [-1, 1]
    net = np.zeros((3, 2, 3))
    for i in range(3):
        for j in range(2):
            net[i, j] = [x[i], j, z[i]]
    return elevate_to_cubic(net)[None]


@FLATNESS
def test03_parabolic_cylinder_closed_form(leaf_flatness):
    a = 1.0
    cp = parabolic_patch(a)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(4)
    n = 4000
    # Rays in the x-z plane (y fixed): solve a x² = z for x = ox + s dx, z = oz + s dz.
    o = np.stack([rng.uniform(-2, 2, n), rng.uniform(0.05, 0.95, n), rng.uniform(1.5, 3, n)], 1)
    d = np.stack([rng.uniform(-1, 1, n), np.zeros(n), -np.ones(n)], 1)
    A = a * d[:, 0] ** 2
    B = 2 * a * o[:, 0] * d[:, 0] - d[:, 2]
    C = a * o[:, 0] ** 2 - o[:, 2]
    disc = B * B - 4 * A * C
    roots = np.full((n, 2), np.inf)
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(np.abs(A) > 1e-12, (-B - sq) / (2 * A), -C / B)
        r2 = np.where(np.abs(A) > 1e-12, (-B + sq) / (2 * A), np.inf)
    for k, r in enumerate((r1, r2)):
        x = o[:, 0] + r * d[:, 0]
        good = ok & (r > 0) & (np.abs(x) <= 1)
        roots[:, k] = np.where(good, r, np.inf)
    t_true = roots.min(1)
    hit_true = np.isfinite(t_true)
    x_hit = o[:, 0] + np.where(hit_true, t_true, 0) * d[:, 0]
    clear = ~hit_true | (np.abs(np.abs(x_hit) - 1) > 1e-4)
    valid, t, uv, _ = trace(X, o, d)
    assert np.all(valid[clear] == hit_true[clear])
    both = valid & hit_true
    worst = np.abs(t[both] - t_true[both]).max()
    print(f"\n[parabolic] {n} rays, agreement {np.mean(valid == hit_true):.5f}, worst |dt|/diag "
          f"{worst / diagonal(cp):.2e}")
    assert worst < 1e-5 * diagonal(cp) * 10


@FLATNESS
def test04_folded_patch_nearest_root(leaf_flatness):
    """An S-shaped patch that a vertical ray crosses three times: the nearest root wins."""
    # z = 0 plane folded over in x: x(u) runs 0 → 1 → 0 → 1 with height rising.
    net = np.zeros((4, 2, 3))
    xs, zs = [0.0, 2.2, -1.2, 1.0], [0.0, 0.0, 1.0, 1.0]
    for i in range(4):
        for j in range(2):
            net[i, j] = [xs[i], j, zs[i]]
    cp = elevate_to_cubic(net)[None]
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(5)
    n = 3000
    o = np.stack([rng.uniform(0.0, 1.0, n), rng.uniform(0.05, 0.95, n), np.full(n, 3.0)], 1)
    d = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.1, 0.1, n), -np.ones(n)], 1)
    ref = reference.intersect(cp, o, d)
    valid, t, _, _ = trace(X, o, d)
    compare("folded", cp, o, d, valid, t, ref, max_bad_fraction=0.0)
    # From below the nearest root is the lowest sheet.
    o2 = o.copy()
    o2[:, 2] = -2.0
    d2 = -d
    ref2 = reference.intersect(cp, o2, d2)
    valid2, t2, _, _ = trace(X, o2, d2)
    compare("folded from below", cp, o2, d2, valid2, t2, ref2)


# ---- The teapot ----

@FLATNESS
def test05_teapot_against_reference(leaf_flatness):
    cp = teapot()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    o, d = camera_rays(cp, 6000, 6)
    ref = reference.intersect(cp, o, d)
    valid, t, uv, index = trace(X, o, d)
    compare("teapot", cp, o, d, valid, t, ref, max_bad_fraction=0.0, excuse_grazing=0.01)
    both = valid & ref["hit"] & (index == ref["patch"])
    assert np.abs(uv[both] - np.stack([ref["u"], ref["v"]], 1)[both]).max() < 1e-3


@FLATNESS
def test06_teapot_mesh_coverage(leaf_flatness):
    """Hit/miss agrees with Embree on a fine tessellation except at silhouettes."""
    cp = teapot()
    diag = diagonal(cp)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    scene = mesh_scene(cp, 1e-5 * diag)
    res = 160
    sensor = mi.load_dict({
        "type": "perspective", "fov": 40,
        "to_world": mi.ScalarTransform4f().look_at(origin=[2, -8, 5], target=[0.2, 0, 1.4],
                                                   up=[0, 0, 1]),
        "film": {"type": "hdrfilm", "width": res, "height": res}})
    idx = dr.arange(mi.UInt32, res * res)
    # Jittered pixel positions: avoid rays aligned with rows of mesh vertices.
    pos = (mi.Point2f(mi.Float(idx % res), mi.Float(idx // res)) + 0.37) / res
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    valid, t, _, _ = X.intersect(ray)
    pi = scene.ray_intersect_preliminary(ray)
    ve, vm = valid.numpy(), pi.is_valid().numpy()
    te, tm = t.numpy(), pi.t.numpy()
    both = ve & vm
    dt = np.abs(te[both] - tm[both]) / diag
    print(f"\n[teapot vs mesh 1e-5] rays {res * res}, hits {int(vm.sum())}, agreement "
          f"{np.mean(ve == vm):.5f}, median |dt|/diag {np.median(dt):.1e}, "
          f"99.9% {np.quantile(dt, 0.999):.1e}")
    # Along grazing rays the mesh's 1e-5 chordal error grows like 1 / cos: look at quantiles.
    assert np.mean(ve != vm) < 2e-3
    assert np.median(dt) < 1e-5 and np.quantile(dt, 0.99) < 1e-4


@FLATNESS
def test07_seams(leaf_flatness):
    """Rays aimed exactly at shared patch edges, at several crossing angles, all hit."""
    cp = teapot()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(7)
    # Points on the v = 1 / u = 1 edges of every patch, where most teapot patches meet.
    s = np.linspace(0.05, 0.95, 7)
    targets, normals = [], []
    for P in cp:
        for fixed_u in (0.0, 1.0):
            for w in s:
                S, S_u, S_v = reference.evaluate(P[None], np.array([fixed_u]), np.array([w]))
                targets.append(S[0])
                normals.append(np.cross(S_u[0], S_v[0]))
        for fixed_v in (0.0, 1.0):
            for w in s:
                S, S_u, S_v = reference.evaluate(P[None], np.array([w]), np.array([fixed_v]))
                targets.append(S[0])
                normals.append(np.cross(S_u[0], S_v[0]))
    targets, normals = np.array(targets), np.array(normals)
    keep = np.linalg.norm(normals, axis=1) > 1e-9
    targets = targets[keep]
    normals = normals[keep] / np.linalg.norm(normals[keep], axis=1, keepdims=True)
    # Directions at 0°, 30°, 60°, 80° from the normal, from outside (-n is outside for the
    # teapot, whose normals point inward), so that nothing else is in the way near the target.
    origins, dirs, expect = [], [], []
    for angle in (0, 30, 60, 80):
        w = rng.normal(size=targets.shape)
        w -= np.sum(w * normals, 1, keepdims=True) * normals
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        a = math.radians(angle)
        back = -normals * math.cos(a) + w * math.sin(a)
        origins.append(targets + 1e-2 * back)
        dirs.append(-back)
        expect.append(np.full(len(targets), 1e-2))
    o, d = np.concatenate(origins), np.concatenate(dirs)
    ref = reference.intersect(cp, o, d)
    valid, t, _, _ = trace(X, o, d)
    # The reference may find the surface nearer (a concave neighbour); it must find a hit.
    assert ref["hit"].all()
    compare("seams", cp, o, d, valid, t, ref, max_bad_fraction=0.0)
    assert valid.all()


@FLATNESS
def test08_poles(leaf_flatness):
    """Rays at the collapsed edges of the lid and bottom: hits with a finite, unit normal."""
    cp = teapot()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    flat = cp.reshape(len(cp), 4, 4, 3)
    poles = []
    for P in flat:
        for edge in (P[0, :], P[3, :], P[:, 0], P[:, 3]):
            if np.allclose(edge, edge[0]):
                poles.append(edge[0])
    poles = np.unique(np.round(np.array(poles), 9), axis=0)
    assert len(poles) >= 2
    rng = np.random.default_rng(8)
    o, d = [], []
    for p in poles:
        for _ in range(200):
            w = rng.normal(size=3)
            w /= np.linalg.norm(w)
            jitter = rng.normal(size=3) * 1e-3
            o.append(p + 4.0 * w)
            d.append(p + jitter - o[-1])
    o, d = np.array(o), np.array(d)
    ref = reference.intersect(cp, o, d)
    valid, t, uv, index = trace(X, o, d)
    compare("poles", cp, o, d, valid, t, ref, excuse_grazing=0.01)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    g = X.surface(mi.Point2f(*uv.T), mi.UInt32(index), mi.Bool(valid))
    n = g["n"].numpy().T[valid]
    assert np.all(np.isfinite(n))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    # Exactly at the pole parameters too.
    uvp = mi.Point2f(mi.Float([0.0, 0.0, 1.0]), mi.Float([0.0, 0.5, 1.0]))
    for k in range(len(cp)):
        g = X.surface(uvp, mi.UInt32(k), True)
        assert np.all(np.isfinite(g["n"].numpy()))


@FLATNESS
def test09_scales_and_transforms(leaf_flatness):
    """Scaled (1e-3, 1e4), rotated and translated teapots: results transform along."""
    cp0 = teapot()
    o0, d0 = camera_rays(cp0, 1500, 9)
    ref = reference.intersect(cp0, o0, d0)
    rng = np.random.default_rng(9)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for scale, shift in ((1e-3, 0.0), (1e4, 0.0), (1.0, 50.0), (0.5, -3.0)):
        R = q * scale
        c = np.array([shift, -shift, 0.5 * shift])
        cp = cp0 @ R.T + c
        o, d = o0 @ R.T + c, d0 @ R.T
        X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
        valid, t, _, _ = trace(X, o, d)
        compare(f"teapot x{scale:g} +{shift:g}", cp, o, d, valid, t, ref, max_rel_dt=2e-4,
                max_bad_fraction=0.0, excuse_grazing=0.01)


@FLATNESS
def test22_far_from_the_origin(leaf_flatness):
    """Models whose coordinates are much larger than their size, seen from nearby: the root
    acceptance follows the float32 rounding of coordinates relative to the ray's origin, not
    the origin's magnitude, so silhouettes do not widen (accepting residuals up to 1e-6 of
    the origin's magnitude, the teapot at 1e5 had 228 of 4,000 rays hit beside it). The
    reference gets the same float32 control points and rays."""
    cp0 = teapot()
    for scale, shift in ((1.0, 1e4), (1.0, 1e5), (1e-3, 100.0)):
        cp = (cp0 * scale + shift).astype(np.float32).astype(np.float64)
        o, d = (a.astype(np.float32).astype(np.float64) for a in camera_rays(cp, 2000, 11))
        ref = reference.intersect(cp, o, d)
        valid, t, _, _ = trace(ExactIntersector(cp, leaf_flatness=leaf_flatness), o, d)
        compare(f"teapot x{scale:g} +{shift:g}", cp, o, d, valid, t, ref, max_rel_dt=1e-4,
                max_bad_fraction=0.0)


@FLATNESS
def test10_grazing_rays(leaf_flatness):
    """Rays nearly tangent to the parabolic cylinder: no holes, no false hits."""
    a = 1.0
    cp = parabolic_patch(a)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    rng = np.random.default_rng(10)
    n = 4000
    # Tangent lines of z = a x² at x0 have slope 2 a x0; shift them up or down by a little.
    x0 = rng.uniform(-0.9, 0.9, n)
    offset = rng.choice([-1, 1], n) * 10 ** rng.uniform(-6, -2, n)
    slope = 2 * a * x0
    d = np.stack([np.ones(n), np.zeros(n), slope], 1)
    o = np.stack([x0 - 2, rng.uniform(0.05, 0.95, n), a * x0 ** 2 - 2 * slope + offset], 1)
    ref = reference.intersect(cp, o, d)
    valid, t, _, _ = trace(X, o, d)
    # Above the tangent (offset > 0) the line crosses the convex parabola twice; below, misses.
    truth = offset > 0
    # Rays within the residual tolerance (~1e-5 of the diagonal) of the surface may go
    # either way.
    distance = np.abs(offset) / np.sqrt(1 + slope ** 2)
    clear = distance > 1e-5 * diagonal(cp)
    print(f"\n[grazing] {n} rays, agreement with truth {np.mean(valid == truth):.5f} "
          f"(clear {np.mean(valid[clear] == truth[clear]):.5f})")
    assert np.all(valid[clear] == truth[clear])
    # Near a tangency the two roots merge and t is ill-conditioned (|dt| ~ sqrt(distance)).
    ref_clear = {k: v[clear] for k, v in ref.items()}
    compare("grazing (clear)", cp, o[clear], d[clear], valid[clear], t[clear], ref_clear,
            max_rel_dt=1e-2, max_bad_fraction=0.0)


def bezier_shape(cp, **extra):
    """A ``bezier`` shape of world-space control points ``cp``."""
    return mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(
        cp.astype(np.float32).ravel(), shape=cp.shape), **extra})


@FLATNESS
def test11_spawned_rays_do_not_rehit(leaf_flatness):
    """A ray spawned from a hit (``si.spawn_ray``) does not find the same point again."""
    cp = teapot()
    shape = bezier_shape(cp)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    o, d = camera_rays(cp, 4000, 11)
    valid, t, uv, index = trace(X, o, d)
    o, d, t, uv, index = o[valid], d[valid], t[valid], uv[valid], index[valid]
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    si = shape.ray_intersect(ray)
    assert np.allclose(si.t.numpy(), t, rtol=1e-5)
    rng = np.random.default_rng(12)
    w = rng.normal(size=(len(t), 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    spawned = si.spawn_ray(mi.Vector3f(*w.T.astype(np.float32)))
    valid2, t2, _, _ = X.intersect(spawned)
    p = si.p.numpy().T
    t2 = t2.numpy()
    hit_p = spawned.o.numpy().T + t2[:, None] * w
    dist = np.linalg.norm(hit_p - p, axis=1)
    so, sd = spawned.o.numpy().T.astype(np.float64), spawned.d.numpy().T.astype(np.float64)
    ref = reference.intersect(cp, so, sd)
    # A re-hit: a hit near the origin where the surface, seen from the spawned origin, has
    # none (concave neighbourhoods legitimately give nearby hits, which the reference sees).
    diag = diagonal(cp)
    same = np.abs(np.where(ref["hit"], ref["t"], 0.0) - np.where(valid2.numpy(), t2, 0.0))
    rehit = valid2.numpy() & (dist < 1e-3 * diag) & ~(ref["hit"] & (same < 1e-4 * diag))
    print(f"\n[spawn] {len(t)} spawned rays, {int(rehit.sum())} re-hit their origin")
    assert not rehit.any()
    # The rest agree with the reference from the same origins.
    compare("spawned", cp, so, sd, valid2.numpy(), t2, ref, max_bad_fraction=2e-3,
            excuse_grazing=0.01)


@FLATNESS
def test12_degenerate_rays_and_maxt(leaf_flatness):
    cp = teapot()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    nan, inf = float("nan"), float("inf")
    o = np.array([[0, -8, 1.5], [0, -8, 1.5], [0, -8, 1.5], [nan, 0, 0], [inf, 0, 0],
                  [0, -8, 1.5]], dtype=np.float64)
    d = np.array([[0, 0, 0], [nan, 1, 0], [inf, 1, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0]],
                 dtype=np.float64)
    valid, t, uv, index = trace(X, o, d)
    assert not valid[:5].any() and valid[5]
    assert np.all(np.isinf(t[:5])) and np.all(np.isfinite(uv))
    # maxt just below / above the hit distance.
    t_hit = t[5]
    v2, t2, _, _ = trace(X, o[5:6].repeat(2, 0), d[5:6].repeat(2, 0),
                         maxt=np.array([t_hit * 0.999, t_hit * 1.001]))
    assert not v2[0] and v2[1] and abs(t2[1] - t_hit) < 1e-5
    # A ray starting beyond the model, pointing away, misses; test() agrees with intersect().
    o3, d3 = camera_rays(cp, 2000, 13)
    valid3, _, _, _ = trace(X, o3, d3)
    ray = mi.Ray3f(mi.Point3f(*o3.T.astype(np.float32)), mi.Vector3f(*d3.T.astype(np.float32)))
    assert np.all(X.test(ray).numpy() == valid3)
    ray.d = -ray.d
    assert not X.intersect(ray)[0].numpy().any()
    # Directions of any length (their squares would underflow or overflow float32): the
    # same hits, at t in units of d.
    for scale in (1e-30, 1e30):
        v4, t4, _, _ = trace(X, o3, d3 * scale)
        assert np.all(v4 == valid3)
        t_ref = trace(X, o3, d3)[1][valid3]
        assert np.allclose(t4[valid3] * scale, t_ref, rtol=1e-4)
    # No rays: empty answers (Dr.Jit cannot trace the loop at width 0).
    empty = dr.zeros(mi.Ray3f, 0)
    for evaluate in (True, False):
        assert [dr.width(a) for a in X.intersect(empty, evaluate=evaluate)] == [0, 0, 0, 0]
        assert dr.width(X.test(empty, evaluate=evaluate)) == 0


@FLATNESS
def test13_surface_interaction(leaf_flatness):
    cp = teapot()
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    o, d = camera_rays(cp, 2000, 14)
    valid, t, uv, index = trace(X, o, d)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    g = X.surface(mi.Point2f(*uv.T), mi.UInt32(index), mi.Bool(valid))
    p, n = g["p"].numpy().T[valid], g["n"].numpy().T[valid]
    S, S_u, S_v = reference.evaluate(cp[index[valid]], uv[valid, 0], uv[valid, 1])
    diag = diagonal(cp)
    assert np.abs(p - S).max() < 1e-5 * diag
    # p agrees with the ray at t.
    assert np.abs(p - (o + t[:, None] * d)[valid]).max() < 1e-4 * diag
    N = np.cross(S_u, S_v)
    good = np.linalg.norm(N, axis=1) > 1e-6
    N = N[good] / np.linalg.norm(N[good], axis=1, keepdims=True)
    assert np.abs(n[good] - N).max() < 1e-3
    assert np.allclose(g["dp_du"].numpy().T[valid], S_u, atol=1e-4 * diag)
    assert np.allclose(g["dp_dv"].numpy().T[valid], S_v, atol=1e-4 * diag)
    # The shape's records: the same geometry, flipped normals, Mitsuba's wi, t = inf on misses.
    for flip in (False, True):
        shape = bezier_shape(cp, flip_normals=flip)
        si = shape.ray_intersect(ray)
        assert np.all(si.is_valid().numpy() == valid)
        assert np.all(np.isinf(si.t.numpy()[~valid]))
        assert np.abs(si.p.numpy().T[valid] - p).max() < 1e-5 * diag
        assert np.abs(si.n.numpy().T[valid] - (-n if flip else n)).max() < 1e-4, \
            np.abs(si.n.numpy().T[valid] - (-n if flip else n)).max()
        assert np.allclose(si.sh_frame.n.numpy().T[valid], si.n.numpy().T[valid])
        wi = si.wi.numpy().T[valid]
        assert np.allclose(np.linalg.norm(wi, axis=1), np.linalg.norm(d[valid], axis=1),
                           rtol=1e-4)
        pi = shape.ray_intersect_preliminary(ray)
        assert np.all(pi.is_valid().numpy() == valid)
        assert np.all(np.isfinite(pi.t.numpy()) == valid)
        assert np.allclose(pi.t.numpy()[valid], t[valid])


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral", "llvm_ad_spectral_polarized"])
def test14_variants(variant):
    cp = teapot()
    X = ExactIntersector(cp)
    o, d = camera_rays(cp, 500, 15)
    mi.set_variant("llvm_ad_rgb")
    v_rgb, t_rgb, _, _ = trace(X, o, d)
    try:
        mi.set_variant(variant)
        v, t, uv, index = trace(X, o, d)
        assert np.all(v == v_rgb) and np.allclose(t[v], t_rgb[v])
    finally:
        mi.set_variant("llvm_ad_rgb")


def test15_scalar_variant_is_refused():
    X = ExactIntersector(plane_patch())
    try:
        mi.set_variant("scalar_rgb")
        with pytest.raises(NotImplementedError):
            X.intersect(mi.Ray3f([0.5, 0.5, 1], [0, 0, -1]))
    finally:
        mi.set_variant("llvm_ad_rgb")


@pytest.mark.parametrize("offset", [0.0, 5.0, 1e4])
def test18_builds_for_every_model_and_flat_patches(variant_llvm_ad_rgb, offset):
    """The tree builds (its compressed node boxes stay conservative) for every procedural
    model and for patches that are exactly flat along an axis away from the origin, and a ray
    hits such a flat patch at the right distance."""
    from mi_bezier import models
    for make in models.MODELS.values():
        ExactIntersector(make() + offset)
    g = np.stack(np.meshgrid(np.linspace(0, 1, 4), np.linspace(0, 1, 4), indexing="ij"), -1)
    P = np.concatenate([g + offset, np.full((4, 4, 1), 0.7 + offset)], -1)[None]
    ray = mi.Ray3f(mi.Point3f(offset + 0.5, offset + 0.5, offset + 2.0), mi.Vector3f(0, 0, -1))
    valid, t, _, _ = ExactIntersector(P).intersect(ray)
    assert bool(valid[0])
    assert float(t[0]) == pytest.approx(1.3, abs=1e-5 + 1e-6 * offset)  # float32 at offset


@FLATNESS
@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 17, 300])
def test19_tree_reaches_every_leaf_once(count, leaf_flatness):
    """The box tree over the patches (built top-down) reaches every leaf exactly once from the
    root, for patch counts around the node width; its rays agree with the reference."""
    from mi_bezier.exact.build import EMPTY, LEAF_BIT, LEAF_MASK
    rng = np.random.default_rng(count)
    base = plane_patch()[0]
    cp = np.stack([base * rng.uniform(0.2, 1.0) + rng.uniform(-5, 5, 3) for _ in range(count)])
    cp[..., 2] += 0.3 * np.sin(cp[..., 0])                        # a little curvature
    tree = ExactIntersector(cp, leaf_flatness=leaf_flatness).tree
    refs = tree.node_q.reshape(-1, 16)[:, 12:16]
    seen, stack = [], [tree.root]
    while stack:
        for r in refs[stack.pop()]:
            if r == EMPTY:
                continue
            if r & LEAF_BIT:
                seen.append(int(r & LEAF_MASK))
            else:
                stack.append(int(r))
    assert sorted(seen) == list(range(tree.leaf_count))
    o, d = camera_rays(cp, 1000, count)
    valid, t, uv, _ = trace(ExactIntersector(cp, leaf_flatness=leaf_flatness), o, d)
    ref = reference.intersect(cp, o, d)
    # Roots up to BORDER_MARGIN past a patch's open border count as hits (so that rays at a
    # shared edge find a side); with 300 patches' open borders a ray may graze one.
    at_border = valid & ~ref["hit"] & np.any((uv < 1e-4) | (uv > 1 - 1e-4), axis=1)
    ref["ambiguous"] = ref["ambiguous"] | at_border
    compare(f"{count} patches", cp, o, d, valid, t, ref, excuse_grazing=0.01)


@FLATNESS
def test20_oriented_boxes_are_a_pure_cull(leaf_flatness):
    """With or without the leaves' quantized oriented boxes (forced either way, whatever the
    criterion), camera rays and rays spawned from their hits give the same answers, and those
    agree with the float64 reference: the boxes only cull leaves that hold no root."""
    cp = teapot()
    shape = bezier_shape(cp)
    o, d = camera_rays(cp, 6000, 20)
    ref = reference.intersect(cp, o, d)
    answers = []
    for boxes in (True, False):
        X = ExactIntersector(cp, leaf_flatness=leaf_flatness, oriented_boxes=boxes)
        assert X.tree.oriented_boxes == boxes
        valid, t, uv, index = trace(X, o, d)
        compare(f"teapot, oriented boxes {boxes}", cp, o, d, valid, t, ref, excuse_grazing=0.01)
        ray = mi.Ray3f(mi.Point3f(*o[valid].T.astype(np.float32)),
                       mi.Vector3f(*d[valid].T.astype(np.float32)))
        si = shape.ray_intersect(ray)
        w = np.random.default_rng(21).normal(size=(int(valid.sum()), 3))
        spawned = si.spawn_ray(mi.Vector3f(*(w / np.linalg.norm(w, axis=1)[:, None]).T
                                           .astype(np.float32)))
        shadow = X.test(spawned).numpy()
        answers.append((valid, t, index, shadow))
    (v1, t1, i1, s1), (v2, t2, i2, s2) = answers
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(i1[v1], i2[v1])
    np.testing.assert_allclose(t1[v1], t2[v1], rtol=1e-6)
    np.testing.assert_array_equal(s1, s2)


def test21_replayed_queries_equal_traced_ones(variant_llvm_ad_rgb):
    """``intersect`` and ``test`` replay a recorded kernel outside symbolic code
    (``evaluate=True``, the default) and trace lazily with ``evaluate=False``, inside a
    symbolic loop and on a worker thread: every way gives the same answers bit for bit, for
    trees of different layouts called in turn (a recording of one tree must never answer for
    another), for any number of rays, and the statistics too. Trees of one layout share one
    frozen function."""
    import threading
    from mi_bezier.exact import kernel

    cp = teapot()
    trees = [ExactIntersector(cp, leaf_flatness=NEWTON_FLATNESS),
             ExactIntersector(cp, leaf_flatness=COARSE_FLATNESS),
             ExactIntersector(cp[:20], leaf_flatness=NEWTON_FLATNESS)]
    for count in (1, 3000):
        ray = _rays_in_jit_memory(*camera_rays(cp, count, 31 + count))
        for X in trees:
            lazy_stats, replay_stats = {}, {}
            lazy = X.intersect(ray, True, lazy_stats, evaluate=False)
            dr.eval(lazy, lazy_stats)         # one kernel (each .numpy() would launch its own)
            replayed = X.intersect(ray, True, replay_stats)
            for a, b in zip(lazy, replayed):
                np.testing.assert_array_equal(a.numpy(), b.numpy())
            for name in kernel.STATISTICS:
                np.testing.assert_array_equal(lazy_stats[name].numpy(),
                                              replay_stats[name].numpy())
            assert lazy_stats["steps"].numpy().sum() > 0
            np.testing.assert_array_equal(X.test(ray, evaluate=False).numpy(),
                                          X.test(ray).numpy())

    # Inside a symbolic loop (nothing may be evaluated there) and on another thread.
    X = trees[1]
    ray = _rays_in_jit_memory(*camera_rays(cp, 500, 5))
    expected = X.intersect(ray)[1].numpy()

    np.testing.assert_array_equal(_looped_distances(X, ray).numpy(),
                                  2 * np.where(np.isfinite(expected), expected, 0.0))
    out = {}
    worker = threading.Thread(target=lambda: out.update(t=X.intersect(ray)[1].numpy()))
    worker.start()
    worker.join()
    np.testing.assert_array_equal(out["t"], expected)

    # Rays of incompatible sizes are refused (no read past the end of an input), as the
    # lazy trace refuses them.
    bad = mi.Ray3f(ray)
    bad.maxt = mi.Float([1.0, 2.0])
    with pytest.raises((ValueError, RuntimeError)):
        dr.eval(X.intersect(bad, evaluate=False))
    with pytest.raises(RuntimeError, match="ragged"):
        X.intersect(bad)

    # Another model of a recorded layout shares its recording.
    other = ExactIntersector(cp[4:24], leaf_flatness=NEWTON_FLATNESS)
    layout = other.buffers(dr.JitBackend.LLVM).layout
    assert other.tree.root != trees[2].tree.root
    assert layout == trees[2].buffers(dr.JitBackend.LLVM).layout
    replay = kernel._recorder(layout, False, False)
    lazy = other.intersect(ray, evaluate=False)
    dr.eval(lazy)
    np.testing.assert_array_equal(other.intersect(ray)[1].numpy(), lazy[1].numpy())
    assert kernel._recorder(layout, False, False) is replay


def _rays_in_jit_memory(o, d):
    """Rays from numpy arrays, copied into Dr.Jit's own memory: a lazily traced kernel reading
    numpy's memory compiles anew for each pattern of the arrays' alignments."""
    index = dr.arange(mi.UInt32, o.shape[0])
    ray = mi.Ray3f(*(T(*(dr.gather(mi.Float, mi.Float(c.astype(np.float32)), index)
                         for c in a.T)) for T, a in ((mi.Point3f, o), (mi.Vector3f, d))))
    dr.make_opaque(ray)
    return ray


@dr.syntax
def _looped_distances(X, ray):
    """Twice the nearest hit distance of ``ray`` (0 on a miss), summed in a symbolic loop."""
    t, i = dr.zeros(mi.Float, dr.width(ray.o)), mi.UInt32(0)
    while i < 2:
        valid, hit_t, _, _ = X.intersect(ray)
        t += dr.select(valid, hit_t, 0.0)
        i += 1
    return t
