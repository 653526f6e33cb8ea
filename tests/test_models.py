"""Tests of the procedural models: shapes, exact seams, outward normals, accuracy, C1 terrain."""

import math

import numpy as np
import pytest

from mi_bezier import models

CLOSED = ["vase", "bowl", "bottle", "torus"]
PATCH_COUNTS = {"vase": 64, "bowl": 48, "bottle": 40, "torus": 16, "terrain": 64, "backdrop": 3}


# ---- Reference evaluation (independent of the code under test) ----

from reference import bernstein, bernstein_derivative  # noqa: E402  (float64, independent)


def evaluate(P, u, v):
    """Points ``(N, M, 3)`` of patches ``(N, 4, 4, 3)`` at ``M`` parameter pairs."""
    return np.einsum("mi,mj,nijc->nmc", bernstein(u), bernstein(v), P)


def normal(P, u, v):
    """Unnormalized ``S_u × S_v``, ``(N, M, 3)``."""
    S_u = np.einsum("mi,mj,nijc->nmc", bernstein_derivative(u), bernstein(v), P)
    S_v = np.einsum("mi,mj,nijc->nmc", bernstein(u), bernstein_derivative(v), P)
    return np.cross(S_u, S_v)


def interior_samples(count=8, margin=0.05):
    t = np.linspace(margin, 1.0 - margin, count)
    u, v = np.meshgrid(t, t, indexing="ij")
    return u.ravel(), v.ravel()


def bit_equal(a, b):
    return np.array_equal(np.ascontiguousarray(a).view(np.int64),
                          np.ascontiguousarray(b).view(np.int64))


def boundary_edges(P):
    """The 4 boundary curves of each patch, ``(N, 4, 4, 3)``: u=0, u=1, v=0, v=1."""
    return np.stack([P[:, 0], P[:, 3], P[:, :, 0], P[:, :, 3]], axis=1)


def matched_edges(P, tolerance=1e-9):
    """Pairs of boundary curves of different patches that coincide (same or reversed order).

    Returns:
        ``(pairs, degenerate)``: list of ``(edge_a, edge_b, reversed)`` with flat edge indices
        ``4 * patch + side``, and the flat indices of edges collapsed to a point.
    """
    E = boundary_edges(P).reshape(-1, 4, 3)
    flat = E.reshape(len(E), -1)
    flat_reversed = E[:, ::-1].reshape(len(E), -1)
    extent = np.abs(E - E[:, :1]).max(axis=(1, 2))
    degenerate = np.flatnonzero(extent < tolerance)
    pairs = []
    for rev, other in ((False, flat), (True, flat_reversed)):
        distance = np.abs(flat[:, None, :] - other[None, :, :]).max(axis=-1)
        a, b = np.nonzero(distance < tolerance)
        for ea, eb in zip(a, b):
            if ea < eb and ea // 4 != eb // 4 and extent[ea] >= tolerance:
                pairs.append((ea, eb, rev))
    return pairs, degenerate, E


def profile_polygon(P, samples=200):
    """Cross-section of a z-axis surface of revolution in the (radius, height) plane.

    The arc-0 patches (every 4th, documented order) at ``u = 0`` lie in the half-plane
    ``y = 0, x >= 0``; their ``v`` curves, in order, form the profile.
    """
    t = np.linspace(0.0, 1.0, samples)
    curves = evaluate(P[::4], np.zeros_like(t), t)                     # (K, samples, 3)
    assert np.all(np.abs(curves[..., 1]) < 1e-12)
    return curves[..., [0, 2]].reshape(-1, 2)


def inside_polygon(points, polygon):
    """Crossing-number test of ``(M, 2)`` points against a closed ``(E, 2)`` polygon."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    px, py = points[:, None, 0], points[:, None, 1]
    straddles = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.count_nonzero(straddles & (px < x_cross), axis=1) % 2 == 1


def signed_volume(P, order=8):
    """``1/3 ∮ S · (S_u × S_v) du dv`` by Gauss-Legendre quadrature: > 0 for outward normals."""
    x, w = np.polynomial.legendre.leggauss(order)
    t, w = 0.5 * (x + 1.0), 0.5 * w
    u, v = np.meshgrid(t, t, indexing="ij")
    weight = np.outer(w, w).ravel()
    S = evaluate(P, u.ravel(), v.ravel())
    n = normal(P, u.ravel(), v.ravel())
    return float(np.einsum("nmc,nmc,m->", S, n, weight) / 3.0)


def random_profile(rng, segments=3, pole=False):
    profile = np.empty((3 * segments + 1, 2))
    profile[:, 0] = rng.uniform(0.2, 2.0, len(profile))
    profile[:, 1] = np.cumsum(rng.uniform(0.05, 0.5, len(profile)))
    if pole:
        profile[0, 0] = 0.0
    return profile


# ---- Tests ----

@pytest.mark.parametrize("name", sorted(models.MODELS))
def test01_shapes_finite(name):
    P = models.MODELS[name]()
    assert P.dtype == np.float64
    assert P.shape == (PATCH_COUNTS[name], 4, 4, 3)
    assert np.all(np.isfinite(P))
    assert bit_equal(P, models.MODELS[name]())  # deterministic


@pytest.mark.parametrize("name", CLOSED)
def test02_closed_seams_shared_exactly(name):
    P = models.MODELS[name]()
    pairs, degenerate, E = matched_edges(P)
    partners = np.zeros(len(E), dtype=int)
    for ea, eb, rev in pairs:
        assert bit_equal(E[ea], E[eb][::-1] if rev else E[eb]), (ea, eb)
        partners[ea] += 1
        partners[eb] += 1
    # Watertight: every edge has exactly one partner, except poles.
    partners[degenerate] = 1
    assert np.all(partners == 1), np.flatnonzero(partners != 1)
    # Poles are collapsed exactly, to one point with +0.0 coordinates.
    for e in degenerate:
        assert bit_equal(E[e], np.broadcast_to(E[e][:1], (4, 3)))
        assert not np.any(np.signbit(E[e]) & (E[e] == 0.0))
    if name != "torus":
        assert len(degenerate) == 2 * 4  # outer and inner (or top) pole, 4 arcs each


def test03_terrain_seams_shared_exactly():
    n = 5
    P = models.terrain(n=n)
    pairs, degenerate, E = matched_edges(P)
    assert len(degenerate) == 0
    assert len(pairs) == 2 * n * (n - 1)
    for ea, eb, rev in pairs:
        assert not rev
        assert bit_equal(E[ea], E[eb])
    grid = P.reshape(n, n, 4, 4, 3)
    assert bit_equal(grid[:-1, :, 3], grid[1:, :, 0])
    assert bit_equal(grid[:, :-1, :, 3], grid[:, 1:, :, 0])


@pytest.mark.parametrize("name", ["vase", "bowl", "bottle", "torus"])
def test04_outward_normals_pointwise(name):
    # A step along the normal leaves the solid, a step against it enters it.
    P = models.MODELS[name]()
    polygon = profile_polygon(P)
    u, v = interior_samples()
    p = evaluate(P, u, v).reshape(-1, 3)
    n = normal(P, u, v).reshape(-1, 3)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    eps = 0.005
    for sign, expected in ((1.0, False), (-1.0, True)):
        q = p + sign * eps * n
        cross_section = np.stack([np.hypot(q[:, 0], q[:, 1]), q[:, 2]], axis=-1)
        assert np.all(inside_polygon(cross_section, polygon) == expected)


@pytest.mark.parametrize("name", CLOSED)
def test05_outward_normals_volume(name):
    P = models.MODELS[name]()
    assert signed_volume(P) > 0.0


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test06_torus_normals_point_away_from_tube_centre(axis):
    R, r = 1.5, 0.4
    P_z = models.torus(R, r)
    # The same profile revolved around another axis keeps its orientation.
    segment = P_z[::4, 0][..., [0, 2]]                                # (4, 4, 2): (x, z)
    profile = np.concatenate([segment[:, :3].reshape(-1, 2), segment[-1:, 3]])
    P = models.revolution(profile, axis=axis) if axis != "z" else P_z
    k = "xyz".index(axis)
    u, v = interior_samples()
    p = evaluate(P, u, v).reshape(-1, 3)
    n = normal(P, u, v).reshape(-1, 3)
    planar = p.copy()
    planar[:, k] = 0.0
    centre = R * planar / np.linalg.norm(planar, axis=-1, keepdims=True)
    offset = p - centre
    cosine = np.einsum("mc,mc->m", n, offset) / (np.linalg.norm(n, axis=-1) * r)
    assert np.all(cosine > 0.999)
    assert signed_volume(P) == pytest.approx(2 * math.pi**2 * R * r**2, rel=2e-3)


@pytest.mark.parametrize("R, r", [(1.0, 0.35), (2.0, 0.5)])
def test07_torus_implicit_equation(R, r):
    P = models.torus(R, r)
    assert P.shape == (16, 4, 4, 3)
    t = np.linspace(0.0, 1.0, 21)
    u, v = np.meshgrid(t, t, indexing="ij")
    p = evaluate(P, u.ravel(), v.ravel()).reshape(-1, 3)
    tube = np.hypot(np.hypot(p[:, 0], p[:, 1]) - R, p[:, 2])
    tolerance = models.CIRCLE_ERROR * (R + 2 * r)
    assert np.all(np.abs(tube - r) <= tolerance)
    assert np.abs(tube - r).max() > 0.5 * models.CIRCLE_ERROR * r  # an approximation, as stated


@pytest.mark.parametrize("segments", [3, 4, 8])
def test08_revolution_radial_error(segments):
    rng = np.random.default_rng(1)
    profile = random_profile(rng)
    P = models.revolution(profile, segments=segments)
    assert P.shape == (3 * segments, 4, 4, 3)
    t = np.linspace(0.0, 1.0, 33)
    u, v = np.meshgrid(t, t, indexing="ij")
    u, v = u.ravel(), v.ravel()
    p = evaluate(P, u, v).reshape(3, segments, -1, 3)
    # The profile curve itself, evaluated directly.
    segment = profile[3 * np.arange(3)[:, None] + np.arange(4)]        # (3, 4, 2)
    curve = np.einsum("mj,kjc->kmc", bernstein(v), segment)            # (3, M, 2)
    radius = np.hypot(p[..., 0], p[..., 1])
    relative = radius / curve[:, None, :, 0] - 1.0
    assert np.allclose(p[..., 2], curve[:, None, :, 1], rtol=0, atol=1e-12)
    assert relative.min() > -1e-12  # the arcs lie outside the circle
    if segments == 4:
        assert relative.max() <= models.CIRCLE_ERROR
        assert relative.max() > 2.7e-4
    else:
        assert relative.max() <= models.CIRCLE_ERROR * (4 / segments) ** 6 * 1.01
    assert np.allclose(models.CIRCLE_K, 0.5523, atol=1e-4)


@pytest.mark.parametrize("axis, k", [("x", 0), ("y", 1), ("z", 2)])
def test09_revolution_axis_and_pole(axis, k):
    rng = np.random.default_rng(2)
    profile = random_profile(rng, segments=2, pole=True)
    P = models.revolution(profile, axis=axis)
    assert P.shape == (8, 4, 4, 3)
    # Height along the chosen axis, the circle in the two other coordinates.
    assert np.allclose(np.sort(np.unique(P[..., k])), np.sort(np.unique(profile[:, 1])))
    # The radius-0 profile point is a pole: the v=0 edges of the first 4 patches collapse.
    pole = P[:4, :, 0]
    assert bit_equal(pole, np.broadcast_to(pole[:1, :1], pole.shape))
    assert signed_volume(P) != 0.0


def test10_revolution_rejects_bad_profiles():
    with pytest.raises(ValueError):
        models.revolution(np.zeros((5, 2)))
    with pytest.raises(ValueError):
        models.revolution(np.array([[-1.0, 0], [1, 1], [1, 2], [1, 3]]))
    with pytest.raises(ValueError):
        models.revolution(np.ones((4, 2)), segments=2)


def test11_terrain_c1_across_seams():
    n = 6
    P = models.terrain(n=n, size=3.0, amplitude=0.3, seed=3)
    grid = P.reshape(n, n, 4, 4, 3)
    h = 1e-4
    s = np.linspace(0.0, 1.0, 9)
    one, zero = np.ones_like(s), np.zeros_like(s)

    def tangent_end(Q, along_u):
        # One-sided, second-order finite differences of S at the u=1 (or v=1) edge.
        f = [evaluate(Q, one - k * h, s) if along_u else evaluate(Q, s, one - k * h)
             for k in range(3)]
        return (3 * f[0] - 4 * f[1] + f[2]) / (2 * h)

    def tangent_start(Q, along_u):
        f = [evaluate(Q, zero + k * h, s) if along_u else evaluate(Q, s, zero + k * h)
             for k in range(3)]
        return (-3 * f[0] + 4 * f[1] - f[2]) / (2 * h)

    for along_u, A, B in ((True, grid[:-1], grid[1:]), (False, grid[:, :-1], grid[:, 1:])):
        A, B = A.reshape(-1, 4, 4, 3), B.reshape(-1, 4, 4, 3)
        t_a, t_b = tangent_end(A, along_u), tangent_start(B, along_u)
        assert np.allclose(t_a, t_b, rtol=0, atol=1e-6 * np.abs(t_a).max())
        # Not trivially: the tangents do vary in height.
        assert np.ptp(t_a[..., 2]) > 1e-3


def test12_terrain_layout_and_normals():
    n, size, amplitude = 8, 2.0, 0.15
    P = models.terrain(n=n, size=size, amplitude=amplitude)
    assert np.all(np.abs(P[..., :2]) <= 0.5 * size)
    u, v = interior_samples()
    z = evaluate(P, u, v)[..., 2]
    assert np.abs(z).max() <= amplitude
    assert np.abs(z).max() > 0.3 * amplitude
    assert np.all(normal(P, u, v)[..., 2] > 0.0)
    assert not np.allclose(P, models.terrain(n=n, seed=1))
    # Cell (a, b) of patch a*n + b: u along x, v along y.
    grid = P.reshape(n, n, 4, 4, 3)
    assert np.all(np.diff(grid[:, 0, 0, 0, 0]) > 0) and np.all(np.diff(grid[0, :, 0, 0, 1]) > 0)


def test13_large_models():
    P = models.terrain(n=100)
    assert P.shape == (10000, 4, 4, 3) and np.all(np.isfinite(P))
    T = models.torus()
    G = models.grid_of(T, 625)
    assert G.shape == (10000, 4, 4, 3)
    copies = G.reshape(625, 16, 4, 4, 3)
    assert np.allclose(copies - copies[:, :1, :1, :1], T - T[:1, :1, :1])
    centres = copies.mean(axis=(1, 2, 3))
    assert np.allclose(centres.mean(axis=0), 0.0)
    assert len(np.unique(np.round(centres[:, :2], 9), axis=0)) == 625


def test14_backdrop():
    width, depth, height, radius = 8.0, 5.0, 3.0, 1.0
    P = models.backdrop(width, depth, height, radius)
    assert P.shape == (3, 4, 4, 3)
    assert bit_equal(P[:-1, :, 3], P[1:, :, 0])
    lo, hi = P.reshape(-1, 3).min(axis=0), P.reshape(-1, 3).max(axis=0)
    assert np.allclose(lo, [-width / 2, -depth, 0.0]) and np.allclose(hi, [width / 2, 0.0, height])
    u, v = interior_samples()
    n = normal(P, u, v)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    assert np.allclose(n[0], [0, 0, 1]) and np.allclose(n[2], [0, -1, 0])  # facing the room
    # The bend is a quarter circle around (y, z) = (-radius, radius).
    p = evaluate(P[1:2], u, v)[0]
    distance = np.hypot(p[:, 1] + radius, p[:, 2] - radius)
    assert np.all(np.abs(distance / radius - 1.0) <= models.CIRCLE_ERROR)
    assert np.all(np.abs(n[1, :, 0]) < 1e-12) and np.all(np.einsum("mc,mc->m", n[1, :, 1:],
                                                         p[:, 1:] - [-radius, radius]) < 0)


def test15_main_writes_bpt(tmp_path):
    from mi_bezier import load_bpt

    models.main([str(tmp_path), "torus", "bottle"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bottle.bpt", "torus.bpt"]
    assert bit_equal(load_bpt(tmp_path / "torus.bpt"), models.torus())
    assert bit_equal(load_bpt(tmp_path / "bottle.bpt"), models.bottle())
