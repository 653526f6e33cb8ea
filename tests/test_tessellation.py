"""The mesh backend's tessellation (spec section 4): on the surface, certified, crack-free.

Truths: an independent float64 numpy Bernstein evaluation of the patches (written here), the
closed-form pole of the Newell teapot's lid, and Mitsuba's own ray casts (Embree) against the
shape's triangles.
"""

from pathlib import Path

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (before any mi.set_variant)
import mitsuba as mi
from mi_bezier import load_bpt, tessellate
from mi_bezier.models import teapot_path

TEAPOT = teapot_path()  # the Newell teapot shipped in the package
needs_teapot = pytest.mark.skipif(not TEAPOT.is_file(), reason=f"no teapot at {TEAPOT}")

#: float32 vertex positions add up to a few ulps of the coordinates on top of the certified
#: bound; 1e-6 of the model's diagonal covers that with a wide margin (measured: < 2e-7 * diag).
F32_SLACK = 1e-6


# The float64 reference evaluation (independent of mi_bezier) lives in tests/reference.py.
from reference import bernstein, evaluate as surface  # noqa: E402


def diagonal(cp):
    pts = cp.reshape(-1, 3)
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))


def rotation(a, b, c):
    """A generic rotation, so that no seam lies in a coordinate plane (see test06)."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def edge_uv(e, t):
    """``(u, v)`` of parameter ``t`` on patch edge ``e`` (0: v=0, 1: u=1, 2: v=1, 3: u=0)."""
    one, zero = np.ones_like(t), np.zeros_like(t)
    return [(t, zero), (one, t), (t, one), (zero, t)][e]


def edge_curves(cp):
    return np.stack([cp[:, :, 0], cp[:, 3, :], cp[:, :, 3], cp[:, 0, :]], axis=1)


def shared_edges(cp):
    """``(patch, edge)`` pairs whose boundary curves are equal, in either direction."""
    E = edge_curves(cp).reshape(-1, 4, 3)
    pairs = []
    for a in range(E.shape[0]):
        if np.all(E[a] == E[a][0]):
            continue  # a pole
        for b in range(a + 1, E.shape[0]):
            if np.array_equal(E[a], E[b]) or np.array_equal(E[a], E[b][::-1]):
                pairs.append((divmod(a, 4), divmod(b, 4)))
    return pairs


def grid_2x2():
    """2×2 C0 patches on a 7×7 net with curved (not straight, not planar) seams; patch 0
    carries a tall bump so it subdivides much deeper than its neighbours. Patch 2 runs backwards in u and patch 1 is
    transposed, so shared edges are matched in both directions."""
    x = np.linspace(-1.0, 1.0, 7)
    X, Y = np.meshgrid(x, x, indexing="ij")
    Z = 0.15 * np.sin(3 * X) * np.cos(2 * Y) + 0.1 * np.cos(2.5 * Y)
    Z[1:3, 1:3] += 1.5
    G = np.stack([X, Y, Z], axis=-1)
    cp = np.stack([G[3 * a:3 * a + 4, 3 * b:3 * b + 4] for a in (0, 1) for b in (0, 1)])
    cp[1] = cp[1].transpose(1, 0, 2)
    cp[2] = cp[2][::-1]
    return cp


@pytest.fixture(scope="module")
def teapot():
    if not TEAPOT.is_file():
        pytest.skip(f"no teapot at {TEAPOT}")
    return load_bpt(TEAPOT)


def triangle_samples(mesh, per_triangle, rng):
    """Barycentric points: a lattice of order 4 on each triangle plus random ones."""
    lattice = np.array([(i, j, 4 - i - j) for i in range(5) for j in range(5 - i)]) / 4.0
    random = rng.dirichlet([1.0, 1.0, 1.0], size=(mesh.faces.shape[0], per_triangle))
    bary = np.concatenate([np.broadcast_to(lattice, (mesh.faces.shape[0],) + lattice.shape),
                           random], axis=1)
    tri = mesh.faces.astype(np.int64)
    p = np.einsum("fkt,ftc->fkc", bary, mesh.positions[tri].astype(np.float64))
    uv = np.einsum("fkt,ftc->fkc", bary, mesh.texcoords[tri].astype(np.float64))
    patch = np.repeat(mesh.face_patch_index[:, None], bary.shape[1], 1)
    return p.reshape(-1, 3), uv.reshape(-1, 2), patch.reshape(-1)


def max_triangle_error(mesh, cp, per_triangle=6, seed=0):
    p, uv, patch = triangle_samples(mesh, per_triangle, np.random.default_rng(seed))
    error = 0.0
    for s in range(0, p.shape[0], 1 << 16):  # in slices: cp[patch] is 384 bytes a sample
        k = slice(s, s + (1 << 16))
        # S = sum_ij B_i(u) B_j(v) P_ij with the reference basis, summed over i, then j.
        rows = np.einsum("ki,kijc->kjc", bernstein(uv[k, 0]), cp[patch[k]])
        S = np.einsum("kj,kjc->kc", bernstein(uv[k, 1]), rows)
        error = max(error, float(np.linalg.norm(S - p[k], axis=1).max()))
    return error, p.shape[0]


# ---- Vertices and the certified bound ----

MODELS = ["teapot", "grid"]


@pytest.fixture(params=MODELS)
def model_cp(request):
    if request.param == "teapot":
        return request.getfixturevalue("teapot")
    return grid_2x2()


@pytest.mark.parametrize("relative", [1e-2, 1e-3])
def test01_vertices_on_surface(model_cp, relative):
    diag = diagonal(model_cp)
    mesh = tessellate(model_cp, relative * diag)
    u, v = mesh.texcoords[:, 0].astype(np.float64), mesh.texcoords[:, 1].astype(np.float64)
    S, _, _ = surface(model_cp[mesh.vertex_patch_index], u, v)
    distance = np.linalg.norm(S - mesh.positions, axis=1)
    assert distance.max() <= F32_SLACK * diag, distance.max() / diag
    assert np.all(np.isfinite(mesh.positions))
    assert mesh.faces.max() < mesh.positions.shape[0]
    assert set(np.unique(mesh.face_patch_index)) == set(range(model_cp.shape[0]))


@pytest.mark.parametrize("relative", [3e-2, 1e-2, 1e-3])
def test02_certified_bound(model_cp, relative):
    diag = diagonal(model_cp)
    max_error = relative * diag
    mesh = tessellate(model_cp, max_error)
    assert mesh.certified_error <= max_error
    error, samples = max_triangle_error(mesh, model_cp)
    print(f"max distance {error / max_error:.3f} x max_error over {samples} samples, "
          f"{mesh.faces.shape[0]} triangles")
    assert error <= max_error + F32_SLACK * diag
    # The bound is not vacuous: the mesh uses a good part of the allowance.
    assert error >= 0.2 * max_error


def test03_grid_depths_differ():
    cp = grid_2x2()
    mesh = tessellate(cp, 1e-3 * diagonal(cp))
    depth = mesh.patch_depth
    assert depth[0] >= max(depth[1:]) + 2, depth
    assert mesh.leaf_depth_counts.sum() == mesh.leaf_count
    assert mesh.node_count > mesh.leaf_count


# ---- Normals ----

def test04_normals(model_cp):
    diag = diagonal(model_cp)
    mesh = tessellate(model_cp, 1e-3 * diag)
    n = mesh.normals.astype(np.float64)
    assert np.all(np.isfinite(n))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    u, v = mesh.texcoords[:, 0].astype(np.float64), mesh.texcoords[:, 1].astype(np.float64)
    _, S_u, S_v = surface(model_cp[mesh.vertex_patch_index], u, v)
    N = np.cross(S_u, S_v)
    length = np.linalg.norm(N, axis=1)
    regular = length > 1e-6 * diag ** 2
    cos = np.sum(N[regular] * n[regular], axis=1) / length[regular]
    assert cos.min() > 1.0 - 1e-6, cos.min()


def test05_teapot_poles(variant_llvm_ad_rgb, teapot):
    mesh = tessellate(teapot, 1e-3 * diagonal(teapot))
    top = np.all(np.abs(mesh.positions - [0.0, 0.0, 3.15]) < 1e-6, axis=1)
    bottom = np.all(np.abs(mesh.positions - [0.0, 0.0, 0.0]) < 1e-6, axis=1)
    assert top.sum() > 0 and bottom.sum() > 0
    # The Newell teapot's S_u x S_v points inward: down at the lid's top, up at the bottom.
    np.testing.assert_allclose(mesh.normals[top], np.tile([0, 0, -1], (top.sum(), 1)), atol=1e-5)
    np.testing.assert_allclose(mesh.normals[bottom], np.tile([0, 0, 1], (bottom.sum(), 1)),
                               atol=1e-5)
    # Through Mitsuba, with flip_normals (outward), a ray just beside the lid's pole sees +z.
    for flip, sign in ((False, -1.0), (True, 1.0)):
        scene = mi.load_dict({"type": "scene", "s": {
            "type": "bezier", "filename": str(TEAPOT), "flip_normals": flip}})
        ray = mi.Ray3f(mi.Point3f(1e-4, 2e-4, 5.0), mi.Vector3f(0, 0, -1))
        si = scene.ray_intersect(ray)
        assert bool(si.is_valid()[0])
        assert abs(si.p.z[0] - 3.15) < 1e-3
        for n in (si.n, si.sh_frame.n):
            np.testing.assert_allclose([n.x[0], n.y[0], n.z[0]], [0, 0, sign], atol=1e-2)


# ---- Cracks ----

def welded_boundary_edges(mesh, oriented):
    """Edges used by one triangle only, after merging vertices of equal float32 position."""
    _, weld = np.unique(mesh.positions, axis=0, return_inverse=True)
    F = weld.reshape(-1)[mesh.faces.astype(np.int64)]
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    if oriented:  # consistently oriented patches give a consistently oriented mesh
        assert np.unique(directed, axis=0).shape[0] == directed.shape[0]
    edges, count = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert count.max() <= 2
    points = np.unique(mesh.positions, axis=0)
    return points[edges[count == 1]]


def test06_grid_watertight():
    cp = grid_2x2()
    mesh = tessellate(cp, 1e-3 * diagonal(cp))
    ends = welded_boundary_edges(mesh, oriented=False)  # (B, 2, 3): patches 1, 2 turn over
    on_border = np.all((np.abs(ends[:, :, 0]) == 1.0) | (np.abs(ends[:, :, 1]) == 1.0), axis=1)
    assert on_border.all(), ends[~on_border][:5]


def assert_seams_closed(mesh, cp):
    """Mesh edges lying on a patch edge that another patch shares are used twice."""
    _, weld = np.unique(mesh.positions, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    F = mesh.faces.astype(np.int64)
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    welded = np.sort(weld[edges], axis=1)
    keys, inverse, count = np.unique(welded, axis=0, return_inverse=True, return_counts=True)
    uses = count[inverse.reshape(-1)]
    patch = mesh.vertex_patch_index[edges[:, 0]]
    uv = mesh.texcoords[edges]  # (E, 2, 2)
    on_seam = np.zeros(edges.shape[0], bool)
    for (pa, ea), (pb, eb) in shared_edges(cp):
        for p, e in ((pa, ea), (pb, eb)):
            c, value = (1, 0.0) if e == 0 else (0, 1.0) if e == 1 else (1, 1.0) if e == 2 \
                else (0, 0.0)
            on_seam |= (patch == p) & np.all(uv[:, :, c] == value, axis=1)
    assert on_seam.sum() > 400
    welded_boundary_edges(mesh, oriented=True)
    assert np.all(uses[on_seam] == 2), np.sum(uses[on_seam] != 2)


def test07_teapot_watertight_at_seams(teapot):
    assert_seams_closed(tessellate(teapot, 1e-2 * diagonal(teapot)), teapot)


def seam_rays(cp, angles, K, min_elevation=15.0):
    """Rays aimed exactly at points of shared edges, crossing the seam at several angles.

    At a seam the surface is two half-planes (one per patch) meeting along the edge, possibly
    at a crease. A line through the edge crosses the surface if it makes an angle of at least
    ``min_elevation`` with both half-planes on the same side; other directions (which could
    merely touch a ridge) are dropped.

    Returns:
        origins, unit directions, the distance ``L`` to the target, and the sine of the smaller
        angle between each ray and the two tangent planes.
    """
    t = (np.arange(K) + 0.37) / K  # never dyadic: the targets are no mesh vertices (K = 48)
    into = {0: (2, 1.0), 1: (1, -1.0), 2: (2, -1.0), 3: (1, 1.0)}  # derivative pointing inside
    Q, T, W = [], [], []
    for (pa, ea), (pb, eb) in shared_edges(cp):
        u, v = edge_uv(ea, t)
        S = surface(cp[[pa] * K], u, v)
        Q.append(S[0])
        T.append(S[1] if ea in (0, 2) else S[2])
        which, sign = into[ea]
        w_a = sign * S[which]
        # The same points on patch b (its edge may run the other way).
        qb = surface(cp[[pb] * K], *edge_uv(eb, t))[0]
        tb = t if np.allclose(qb, S[0]) else 1.0 - t
        Sb = surface(cp[[pb] * K], *edge_uv(eb, tb))
        which, sign = into[eb]
        W.append(np.stack([w_a, sign * Sb[which]], axis=1))
    Q, T, W = np.concatenate(Q), np.concatenate(T), np.concatenate(W)
    T = T / np.linalg.norm(T, axis=1)[:, None]
    W = W - np.sum(W * T[:, None], axis=2)[..., None] * T[:, None]
    length = np.linalg.norm(W, axis=2)
    keep = length.min(axis=1) > 1e-9  # no direction at a pole
    Q, T, W = Q[keep], T[keep], W[keep] / length[keep][..., None]
    n_a = np.cross(T, W[:, 0])     # normals of both half-planes, on the same side
    n_b = np.cross(W[:, 1], T)
    mid = n_a + n_b
    mid /= np.linalg.norm(mid, axis=1)[:, None]
    across = np.cross(mid, T)
    dirs = []
    for alpha, beta in angles:
        a, b = np.radians(alpha), np.radians(beta)
        dirs.append(np.cos(a) * np.cos(b) * mid + np.sin(a) * np.cos(b) * across
                    + np.sin(b) * T)
    D = np.concatenate(dirs)
    Q = np.tile(Q, (len(dirs), 1))
    na, nb = np.tile(n_a, (len(dirs), 1)), np.tile(n_b, (len(dirs), 1))
    elevation = np.minimum(np.sum(D * na, 1), np.sum(D * nb, 1))
    ok = elevation >= np.sin(np.radians(min_elevation))
    D, Q, elevation = D[ok], Q[ok], elevation[ok]
    D, Q, elevation = np.concatenate([D, -D]), np.concatenate([Q, Q]), np.tile(elevation, 2)
    L = 0.5
    return Q + L * D, -D, L, elevation


# Crossing angles (alpha across the seam, beta along it), in degrees, all at least ~40 degrees
# from the tangent planes. Rays that could legitimately miss are left out: rays *in* the plane
# of a planar seam (alpha = beta = 0 on the teapot's meridians) or targets at mesh vertices
# hit mesh edges exactly, where Embree's float32 triangle test lets some through (it does so for
# a plain mi.Mesh too; test06/test07 show there is no crack), and grazing rays at a coarse
# tolerance can pass under the chords of a thin convex part (the spout's lip, the handle).
ANGLES = [(a, b) for a in (20, -20, 45, -45) for b in (0, 30, -30)]


@pytest.mark.parametrize("which, relative", [("teapot", 1e-3), ("teapot", 3e-4),
                                             ("grid", 1e-2), ("grid", 1e-3)])
def test08_seam_rays_hit(variant_llvm_ad_rgb, request, which, relative):
    cp = request.getfixturevalue("teapot") if which == "teapot" else grid_2x2()
    cp = cp @ rotation(0.3, 0.7, 1.1).T  # no seam in a coordinate plane
    diag = diagonal(cp)
    max_error = relative * diag
    scene = mi.load_dict({"type": "scene", "s": {
        "type": "bezier", "control_points": mi.TensorXf(cp.astype(np.float32)),
        "max_error": max_error}})
    O, D, L, sin_elevation = seam_rays(cp, ANGLES, K=48)
    assert O.shape[0] > 2000
    ray = mi.Ray3f(mi.Point3f(*O.T.astype(np.float32)), mi.Vector3f(*D.T.astype(np.float32)))
    si = scene.ray_intersect(ray)
    valid, t = np.array(si.is_valid()), np.array(si.t)
    print(f"{which}: {valid.sum()} of {valid.size} seam rays hit")
    assert valid.all(), f"{(~valid).sum()} of {valid.size} rays through seams missed"
    # ... and none goes through: the hit is at the target or in front of it.
    allowance = max_error / sin_elevation + 1e-5 * diag
    assert np.all(t <= L + allowance), np.max(t - L - allowance)


# ---- Orientation, flip_normals, to_world ----

def test09_winding(model_cp):
    mesh = tessellate(model_cp, 1e-2 * diagonal(model_cp))
    a, b, c = (mesh.positions[mesh.faces[:, k]].astype(np.float64) for k in range(3))
    face_n = np.cross(b - a, c - a)
    vertex_n = mesh.normals[mesh.faces].astype(np.float64).sum(axis=1)
    assert np.all(np.sum(face_n * vertex_n, axis=1) > 0.0)


def test10_flip_normals(variant_llvm_ad_rgb):
    cp = grid_2x2()
    xy = np.random.default_rng(3).uniform(-0.9, 0.9, size=(500, 2))
    ray = mi.Ray3f(mi.Point3f(xy[:, 0], xy[:, 1], np.full(500, 5.0)), mi.Vector3f(0, 0, -1))
    result = []
    for flip in (False, True):
        scene = mi.load_dict({"type": "scene", "s": {
            "type": "bezier", "control_points": mi.TensorXf(cp.astype(np.float32)),
            "flip_normals": flip}})
        si = scene.ray_intersect(ray)
        assert np.all(np.array(si.is_valid()))
        result.append((np.array(si.t), np.array(si.n), np.array(si.sh_frame.n), np.array(si.uv)))
    (t0, n0, s0, uv0), (t1, n1, s1, uv1) = result
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_array_equal(uv0, uv1)
    np.testing.assert_allclose(n1, -n0, atol=1e-6)
    np.testing.assert_allclose(s1, -s0, atol=1e-6)
    # Unflipped, n = S_u x S_v: up on patches 0 and 3, down on the transposed patch 1 and
    # on patch 2, which runs backwards in u.
    assert np.mean(n0[2] > 0) > 0.2 and np.mean(n0[2] < 0) > 0.2


def test11_to_world(variant_llvm_ad_rgb):
    cp = grid_2x2()
    max_error = 1e-3
    base = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(cp.astype(np.float32)),
                         "max_error": max_error})
    to_world = mi.ScalarTransform4f().translate([1.0, -2.0, 0.5]).scale(10.0)
    big = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(cp.astype(np.float32)),
                        "max_error": max_error, "to_world": to_world})
    cp32 = cp.astype(np.float32).astype(np.float64)
    world = cp32 * 10.0 + [1.0, -2.0, 0.5]
    np.testing.assert_allclose(big.control_points_world, world, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(big.control_points, cp32)
    assert big.tessellation.max_error == max_error
    assert big.face_count() > 4 * base.face_count()  # quadratic in the scale
    params = mi.traverse(big)
    positions = np.array(params["vertex_positions"]).reshape(-1, 3)
    np.testing.assert_array_equal(positions, big.tessellation.positions)
    bbox = big.bbox()
    np.testing.assert_allclose([bbox.min.x, bbox.max.x], [-9.0, 11.0], atol=1e-5)
    # The bound holds in world units.
    error, _ = max_triangle_error(big.tessellation, world)
    assert error <= max_error + F32_SLACK * diagonal(world)
    # Default tolerance: 1e-4 of the world bounding-box diagonal.
    default = mi.load_dict({"type": "bezier", "control_points": mi.TensorXf(cp.astype(np.float32)),
                            "to_world": to_world})
    assert default.tessellation.max_error == pytest.approx(1e-4 * diagonal(world), rel=1e-9)


# ---- The memory-lean build: runs of patches, both vertex numberings, digest collisions ----

@pytest.fixture
def lean(monkeypatch):
    """Tessellate in tiny runs (a few patches and batches of 16 sub-patches), with the vertex
    numbering by sorting (``dense=False``) or by per-patch grids (``dense=True``)."""
    from mi_bezier.core import subdivision
    from mi_bezier.mesh import tessellation

    def configure(dense):
        monkeypatch.setattr(tessellation, "RUN_LEAVES", 200)
        monkeypatch.setattr(tessellation._DenseNumbering, "FACTOR", 10 ** 9 if dense else -10 ** 9)
        walk = subdivision.subdivide_leaves
        monkeypatch.setattr(tessellation, "subdivide_leaves", lambda cp, accept, bounds, **kw: walk(
            cp, accept, bounds, batch_nodes=16, run_leaves=150, **kw))
    return configure


@pytest.mark.parametrize("dense", [False, True])
def test12_runs_and_numberings(teapot, lean, dense):
    lean(dense)
    for cp in (teapot, grid_2x2()):
        diag = diagonal(cp)
        max_error = 1e-3 * diag
        mesh = tessellate(cp, max_error)
        u, v = mesh.texcoords[:, 0].astype(np.float64), mesh.texcoords[:, 1].astype(np.float64)
        S, _, _ = surface(cp[mesh.vertex_patch_index], u, v)
        assert np.linalg.norm(S - mesh.positions, axis=1).max() <= F32_SLACK * diag
        error, _ = max_triangle_error(mesh, cp)
        assert 0.2 * max_error <= error <= max_error + F32_SLACK * diag
    # Seams stay closed across runs (patches of one run meet patches of another).
    mesh = tessellate(grid_2x2(), 1e-3 * diagonal(grid_2x2()))
    ends = welded_boundary_edges(mesh, oriented=False)
    assert np.all((np.abs(ends[:, :, 0]) == 1.0) | (np.abs(ends[:, :, 1]) == 1.0))
    mesh = tessellate(teapot, 1e-2 * diagonal(teapot))
    welded_boundary_edges(mesh, oriented=True)


def test13_digest_collisions(teapot, monkeypatch):
    """Shared edges are confirmed on the control points: with every digest equal, the
    grouping (and the seams) come out the same."""
    from mi_bezier.core import edges
    expected = edges.edge_statistics(teapot)
    monkeypatch.setattr(edges, "_digest", lambda columns: np.full(columns.shape[1], 7, np.uint64))
    assert edges.edge_statistics(teapot) == expected
    assert expected["shared"] == len(shared_edges(teapot))
    assert_seams_closed(tessellate(teapot, 1e-2 * diagonal(teapot)), teapot)


def test14_input_checks():
    cp = grid_2x2()
    bad = cp.copy()
    bad[2, 1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="patch 2"):
        tessellate(bad, 0.1)
    with pytest.raises(ValueError, match="shape"):
        tessellate(cp[:, :3], 0.1)
    with pytest.raises(ValueError, match="max_error"):
        tessellate(cp, -1.0)
    # Non-contiguous and float32 input are accepted (copied and checked).
    a = tessellate(cp, 0.01)
    b = tessellate(np.asfortranarray(cp), 0.01)
    np.testing.assert_array_equal(a.faces, b.faces)


def test15_bound_holds(teapot):
    """The leaves' bounds re-checked on moved control points: ``leaf_error`` is homogeneous of
    degree one, so shrinking the model about a point keeps the bound and growing it breaks
    it; a local bump breaks it too."""
    from mi_bezier.mesh.tessellation import bound_holds
    max_error = 1e-3 * diagonal(teapot)
    mesh = tessellate(teapot, max_error)
    assert bound_holds(mesh, teapot)
    assert bound_holds(mesh, 0.7 * teapot + 1.0)
    assert not bound_holds(mesh, 1.5 * teapot)
    bumped = teapot.copy()
    bumped[5, 1, 2] += 1000 * max_error
    assert not bound_holds(mesh, bumped)
    with pytest.raises(ValueError, match="patches"):
        bound_holds(mesh, teapot[:10])


def test16_float32_input_and_worker_threads(teapot, lean, monkeypatch):
    """float32 control points are read in float64 chunks: the mesh equals that of their
    float64 copy bit for bit (the certified bound is on the float32 surface). The runs'
    topology threads do not change the mesh either (many tiny runs, one worker vs four)."""
    from mi_bezier.mesh import tessellation
    lean(True)
    cp32 = teapot.astype(np.float32)
    max_error = 1e-3 * diagonal(teapot)
    meshes = []
    monkeypatch.setattr(tessellation, "THREADED_PATCHES", 1)
    for workers, cp in ((1, cp32.astype(np.float64)), (4, cp32), (1, cp32)):
        monkeypatch.setattr(tessellation, "TOPOLOGY_WORKERS", workers)
        meshes.append(tessellate(cp, max_error))
    for mesh in meshes[1:]:
        for key in ("positions", "normals", "texcoords", "faces", "face_patch_index",
                    "vertex_patch_index"):
            np.testing.assert_array_equal(getattr(mesh, key), getattr(meshes[0], key))
    error, _ = max_triangle_error(meshes[0], cp32.astype(np.float64))
    assert error <= max_error + F32_SLACK * diagonal(teapot)


def mesh_as_sets(mesh):
    """A mesh as sorted arrays of its vertices ``(position, uv, patch)`` and of its oriented
    triangles (vertex ids in that order, rotated to start at the smallest, with the patch):
    independent of how vertices and faces are numbered."""
    key = np.concatenate([mesh.positions.view(np.uint32), mesh.texcoords.view(np.uint32),
                          mesh.vertex_patch_index.view(np.uint32)[:, None]], 1)
    vertices, ids = np.unique(key, axis=0, return_inverse=True)
    corners = ids.reshape(-1)[mesh.faces]
    first = np.argmin(corners, 1)
    rows = np.arange(corners.shape[0])
    rotated = np.stack([corners[rows, (first + k) % 3] for k in range(3)]
                       + [mesh.face_patch_index], 1)
    return vertices, np.unique(rotated, axis=0), corners.shape[0]


def test17_uniform_patches_as_adaptive(teapot, monkeypatch):
    """Patches whose leaves all lie at their grid's depth are triangulated from a template;
    the leaf-by-leaf path, forced for every patch, gives the same vertices and triangles.
    The cases mix uniform and adaptive patches (checked), with breakpoints between them."""
    from mi_bezier import models
    from mi_bezier.mesh import tessellation
    grid_depth = tessellation._grid_depth
    cases = [(teapot, 1e-2), (teapot, 1e-3), (models.grid_of(models.torus(), 9), 1e-3),
             (models.terrain(n=12), 1e-4)]
    mixed = 0
    for cp, relative in cases:
        max_error = relative * diagonal(cp)
        mesh = tessellate(cp, max_error)
        leaves = mesh.leaves
        uniform = np.ones(cp.shape[0], bool)
        np.logical_and.at(uniform, leaves.patch_index,
                          leaves.depth == mesh.patch_depth[leaves.patch_index])
        mixed += 0 < uniform.mean() < 1
        monkeypatch.setattr(tessellation, "_grid_depth",
                            lambda *args: grid_depth(*args) + 1)   # no patch is uniform
        adaptive = tessellate(cp, max_error)
        monkeypatch.setattr(tessellation, "_grid_depth", grid_depth)
        a, b = mesh_as_sets(mesh), mesh_as_sets(adaptive)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2] == b[2]
    assert mixed >= 2


def test18_assembly_grows_in_place(teapot, lean, monkeypatch):
    """The mesh arrays are allocated from the first run's estimate and grown when later runs
    need more: with almost no room reserved (growth at nearly every run) the mesh is the
    same, bit for bit, and the arrays own their memory at their exact size."""
    from mi_bezier.mesh import tessellation
    lean(True)
    max_error = 1e-3 * diagonal(teapot)
    expected = tessellate(teapot, max_error)
    grown = []
    room = tessellation._Assembly._room

    def counting(self, keys, rows, run):
        before = self.out[keys[0]].shape[0] if keys[0] in self.out else None
        room(self, keys, rows, run)
        grown.append(before is not None and self.out[keys[0]].shape[0] != before)
    monkeypatch.setattr(tessellation._Assembly, "MARGIN", 1e-3)
    monkeypatch.setattr(tessellation._Assembly, "_room", counting)
    mesh = tessellate(teapot, max_error)
    assert sum(grown) >= 4
    for key in ("positions", "normals", "texcoords", "faces", "face_patch_index",
                "vertex_patch_index"):
        array = getattr(mesh, key)
        np.testing.assert_array_equal(array, getattr(expected, key))
        assert array.flags.owndata and array.flags.c_contiguous


def test19_dense_grid_sized_by_the_finest_vertex(monkeypatch):
    """The per-patch grids of the dense vertex numbering are sized by each patch's finest
    vertex, breakpoints of deeper neighbours included. A flat one-leaf patch (the last of 16
    in its run) beside a bumped one subdivided to depth 8 along their shared edge (the first
    of the next run): its grid would be 257² points for one leaf and a few hundred
    breakpoints, so its run takes the sorting numbering (sized by its leaves alone, the grids
    had looked small), and its side of the seam still gets every breakpoint."""
    from mi_bezier.core import subdivision
    from mi_bezier.mesh import tessellation
    g = np.linspace(0.0, 1.0, 4)
    flat = np.zeros((4, 4, 3))
    flat[..., 0], flat[..., 1] = g[:, None], g[None, :]
    bumped = flat.copy()
    bumped[..., 0] += 1.0
    bumped[1:3, 1:3, 2] = 3.0
    bumped[1, :, 2] = [0.0, 3.0, 3.0, 0.0]
    far = [flat + [0.0, 10.0 + 2.0 * k, 0.0] for k in range(15)]
    cp = np.stack(far + [flat, bumped])
    chosen = []
    for cls in (tessellation._DenseNumbering, tessellation._SparseNumbering):
        monkeypatch.setattr(cls, "__init__", lambda self, depth, _init=cls.__init__: (
            chosen.append((type(self).__name__, int(depth.max()), depth.size)),
            _init(self, depth))[1])
    walk = subdivision.subdivide_leaves
    monkeypatch.setattr(tessellation, "subdivide_leaves", lambda cp, accept, bounds, **kw: walk(
        cp, accept, bounds, batch_nodes=16, **kw))
    monkeypatch.setattr(tessellation, "RUN_LEAVES", 1)
    monkeypatch.setattr(tessellation, "RUN_PATCHES", 1)
    mesh = tessellate(cp, 2e-4)
    depth = int(mesh.patch_depth[16])
    assert mesh.patch_depth[15] == 0 and depth >= 8
    assert ("_SparseNumbering", depth, 1) in chosen      # the flat patch alone is not uniform
    # The flat patch's side of the seam (u = 1) has a vertex at each breakpoint of the other.
    seam = (mesh.vertex_patch_index == 15) & (mesh.texcoords[:, 0] == 1.0)
    other = (mesh.vertex_patch_index == 16) & (mesh.texcoords[:, 0] == 0.0)
    assert seam.sum() == other.sum() > 1 << (depth - 1)
