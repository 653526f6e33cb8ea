"""The exact backend's tree build (:mod:`mi_bezier.exact.build`), checked against a float64
numpy reference of the subdivision: the same leaves (sub-patches), every box of the tree
conservative for the leaves' control points, every leaf reached once, the memory of the
arrays the kernel reads no larger than the earlier build's."""

from pathlib import Path

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects the variant)
from mi_bezier import load_bpt, models
from mi_bezier.core.patch import split_curve
from mi_bezier.core.subdivision import UV_SCALE
from mi_bezier.exact import build
from mi_bezier.exact.build import EMPTY, LEAF_BIT, LEAF_MASK, build_tree
from mi_bezier.exact.top_tree import top_tree
from mi_bezier.models import teapot_path

TEAPOT = teapot_path()  # the Newell teapot shipped in the package


def teapot():
    if not TEAPOT.exists():
        pytest.skip(f"{TEAPOT} not found")
    return load_bpt(str(TEAPOT))


#: Models: the teapot (poles, a collapsed row), a torus (curved, no pole), the vase (poles
#: of a surface of revolution), a grid of tori (many patches).
MODELS = {"teapot": teapot, "torus": models.torus, "vase": models.vase,
          "tori": lambda: models.grid_of(models.torus(), 12)}

#: ``memory_bytes`` of the earlier build (the full subdivision hierarchy flattened), at the
#: default leaf flatness and at 0.2.
EARLIER_MEMORY = {("teapot", 0.05): 699088, ("teapot", 0.2): 55352,
                  ("torus", 0.05): 103168, ("torus", 0.2): 8832,
                  ("vase", 0.05): 447040, ("vase", 0.2): 43968}


# ---- Reference: the subdivision in numpy, float64 ----

def leaf_error(nets):
    """``flatness + twist / 4`` of ``(K, 4, 4, 3)`` nets (see ``core.subdivision``)."""
    P00, P30, P03, P33 = nets[:, 0, 0], nets[:, 3, 0], nets[:, 0, 3], nets[:, 3, 3]
    distance = np.zeros(nets.shape[0])
    for i in range(4):
        a = i / 3.0
        for j in range(4):
            b = j / 3.0
            L = (P00 * (1 - a) + P30 * a) * (1 - b) + (P03 * (1 - a) + P33 * a) * b
            distance = np.maximum(distance, np.linalg.norm(nets[:, i, j] - L, axis=1))
    return distance + 0.25 * np.linalg.norm(P00 - P30 - P03 + P33, axis=1)


def split(nets, upper_u, upper_v):
    """The child ``(upper_u, upper_v)`` of each net: de Casteljau along ``u``, then ``v``."""
    halves = split_curve(*(nets[:, i] for i in range(4)))
    nets = np.stack(halves[1] if upper_u else halves[0], axis=1)
    halves = split_curve(*(nets[:, :, j] for j in range(4)))
    return np.stack(halves[1] if upper_v else halves[0], axis=2)


def reference_leaves(cp, leaf_flatness, max_depth=build.DEFAULT_MAX_DEPTH):
    """Leaves ``{(patch, u0, v0, depth): net}`` of the exact leaf test, breadth first."""
    nets, patch = cp.copy(), np.arange(cp.shape[0])
    u = v = np.zeros(cp.shape[0], np.int64)
    out = {}
    for depth in range(max_depth + 1):
        pts = nets.reshape(-1, 16, 3)
        diag = np.linalg.norm(pts.max(1) - pts.min(1), axis=1)
        leaf = ((leaf_error(nets) / np.maximum(diag, 1e-300) <= leaf_flatness) | (diag == 0)
                | (depth == max_depth))
        for k in np.flatnonzero(leaf):
            out[(int(patch[k]), int(u[k]), int(v[k]), depth)] = nets[k]
        inner = ~leaf
        half = UV_SCALE >> (depth + 1)
        children = [(split(nets[inner], s, t), u[inner] + s * half, v[inner] + t * half)
                    for s in (0, 1) for t in (0, 1)]
        nets = np.concatenate([c[0] for c in children])
        u = np.concatenate([c[1] for c in children])
        v = np.concatenate([c[2] for c in children])
        patch = np.tile(patch[inner], 4)
        if nets.shape[0] == 0:
            break
    return out


# ---- Reading the tree back ----

def decoded_nodes(tree):
    """Each node's four child boxes ``(M, 4, 3)`` lo and hi, decoded as the kernel does
    (``fma(q, s, o)`` in float32), and the references ``(M, 4)``."""
    q = tree.node_q.reshape(-1, 16)
    org = q[:, 0:3].view(np.float32).astype(np.float64)
    scl = q[:, 3:6].view(np.float32).astype(np.float64)
    shift = 8 * np.arange(4, dtype=np.uint32)
    codes_lo = (q[:, 6:9, None] >> shift) & 255                       # (M, 3, 4)
    codes_hi = (q[:, 9:12, None] >> shift) & 255
    lo = (org[:, :, None] + codes_lo * scl[:, :, None]).astype(np.float32)
    hi = (org[:, :, None] + codes_hi * scl[:, :, None]).astype(np.float32)
    return lo.transpose(0, 2, 1), hi.transpose(0, 2, 1), q[:, 12:16]


def leaf_paths(tree):
    """For every leaf, the boxes on its way from the root: a list of ``(lo, hi)`` per leaf
    (``(D, 3)`` float32 each), and how often each leaf is reached."""
    lo, hi, refs = decoded_nodes(tree)
    paths = [[] for _ in range(tree.leaf_count)]
    reached = np.zeros(tree.leaf_count, np.int64)
    stack = [(tree.root, [])]
    while stack:
        node, above = stack.pop()
        for slot in range(4):
            r = int(refs[node, slot])
            if r == EMPTY:
                continue
            path = above + [(lo[node, slot], hi[node, slot])]
            if r & LEAF_BIT:
                paths[r & LEAF_MASK] = path
                reached[r & LEAF_MASK] += 1
            else:
                stack.append((r, path))
    return paths, reached


def obb_bounds(tree, float32_axes=False):
    """Each leaf's oriented box decoded from its record, independently of the build's code:
    axes ``(L, 3, 3)`` (in float64, or computed in float32 as the kernel does) and the low and
    high bounds ``(L, 3)``, the high ones as the lower of the two float32 roundings of
    ``fma(width, diagonal / 252, low)``."""
    rec = tree.leaf_records
    dt = np.float32 if float32_axes else np.float64
    codes = (rec[:, 4, None] >> (10 * np.arange(3, dtype=np.uint32))) & 1023
    n = (codes.astype(dt) * dt(2.0 / 1023.0) - dt(1.0))
    s = ((rec[:, 3] >> 24) & 255).astype(dt) * dt(2.0 / 255.0) - dt(1.0)
    sign = np.where(n[:, 2] >= 0, dt(1.0), dt(-1.0))
    a = dt(-1.0) / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    b1 = np.stack([n[:, 0] * n[:, 0] * a * sign + dt(1.0), sign * b, -sign * n[:, 0]], axis=1)
    b2 = np.stack([b, n[:, 1] * n[:, 1] * a + sign, -n[:, 1]], axis=1)
    a1 = (b1 + s[:, None] * b2) / np.sqrt(s * s + dt(1.0))[:, None]
    axes = np.stack([a1, np.cross(n, a1), n], axis=1).astype(np.float64)
    low = rec[:, 5:8].view(np.float32)
    step = tree.leaf_diagonal * np.float32(1.0 / 252.0)
    widths = ((rec[:, 3, None] >> (8 * np.arange(3, dtype=np.uint32))) & 255)
    fused = (widths * step[:, None].astype(np.float64) + low).astype(np.float32)
    apart = widths.astype(np.float32) * step[:, None] + low
    return axes, low.astype(np.float64), np.minimum(fused, apart).astype(np.float64)


def tree_leaf_keys(tree):
    leaves = tree.leaves
    return [(int(p), int(u), int(v), int(d)) for p, (u, v), d in
            zip(leaves.patch_index, leaves.uv_min, leaves.depth)]


# ---- Tests ----

@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("leaf_flatness", [0.05, 0.2])
def test01_leaves_are_the_reference_sub_patches(name, leaf_flatness):
    """The leaves are exactly the sub-patches of the float64 reference subdivision (patch,
    corner, depth), each once; the record holds their parameter square and their diagonal,
    rounded up by at most the oriented box's pads (``2e-3`` of it and ``2e-5`` of the
    coordinates' magnitude)."""
    cp = MODELS[name]()
    tree = build_tree(cp, leaf_flatness)
    reference = reference_leaves(cp, leaf_flatness)
    keys = tree_leaf_keys(tree)
    assert len(keys) == len(set(keys)) == tree.leaf_count
    assert set(keys) == set(reference)
    nets = np.stack([reference[k] for k in keys]).reshape(-1, 16, 3)
    diag = np.linalg.norm(nets.max(1) - nets.min(1), axis=1)
    scale = np.abs(nets).max(axis=(1, 2))
    stored = tree.leaf_diagonal.astype(np.float64)
    assert np.all(stored >= diag)
    assert np.all(stored <= (1.0 + 2.01e-3) * diag + 2.01e-5 * scale)
    # Leaves ordered by patch (a patch's leaves, and its nodes, lie together).
    assert np.all(np.diff(tree.leaf_patch.astype(np.int64)) >= 0)


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("leaf_flatness", [0.05, 0.2])
def test02_boxes_contain_the_leaf_control_points(name, leaf_flatness):
    """Every leaf is reached once from the root, and every box on its way (as the kernel
    decodes it) and its oriented box contain its float64 control points (the reference's)."""
    cp = MODELS[name]()
    tree = build_tree(cp, leaf_flatness)
    reference = reference_leaves(cp, leaf_flatness)
    paths, reached = leaf_paths(tree)
    assert np.all(reached == 1)
    depth = tree.leaves.depth
    keys = tree_leaf_keys(tree)
    for k, key in enumerate(keys):
        pts = reference[key].reshape(16, 3)
        # The quadtree above the leaf has one box per level, the top tree at least one.
        assert len(paths[k]) >= depth[k] + 1
        for lo, hi in paths[k]:
            assert np.all(pts >= lo) and np.all(pts <= hi), (key, lo, hi)
    # Flat leaves keep oriented boxes (and only they, by default).
    assert tree.oriented_boxes == (tree.curvature <= build.NEWTON_FLATNESS)
    if tree.oriented_boxes:
        check_oriented_boxes(tree, np.stack([reference[k] for k in keys]))


def check_oriented_boxes(tree, nets):
    """Every leaf's control points (``nets``, float64) lie in its oriented box as decoded by
    :func:`obb_bounds`, along the float64 axes and along the kernel's float32 ones."""
    pts = nets.reshape(-1, 16, 3)
    for float32_axes in (False, True):
        axes, low, high = obb_bounds(tree, float32_axes)
        proj = np.einsum("lpc,lkc->lpk", pts, axes)
        bad = np.flatnonzero(np.any(proj < low[:, None], axis=(1, 2))
                             | np.any(proj > high[:, None], axis=(1, 2)))
        assert bad.size == 0, (float32_axes, bad[:5])


@pytest.mark.parametrize("name", ["teapot", "torus", "vase"])
@pytest.mark.parametrize("leaf_flatness", [0.05, 0.2])
def test03_memory_no_larger_than_before(name, leaf_flatness):
    """The arrays the kernel reads take no more bytes than those of the earlier build (which
    flattened the whole subdivision hierarchy); nodes: one per split, plus the top tree."""
    cp = MODELS[name]()
    tree = build_tree(cp, leaf_flatness)
    assert tree.memory_bytes <= EARLIER_MEMORY[name, leaf_flatness]
    N = cp.shape[0]
    assert 1 <= tree.node_count - (tree.leaf_count - N) // 3 <= max(1, N - 1)


def test04_runs_and_batches_do_not_change_the_tree(monkeypatch):
    """Built in runs of a few patches and small leaf batches, the tree has the same leaves,
    the same boxes and reaches every leaf once (the run boundaries are invisible)."""
    cp = models.grid_of(models.torus(), 3)
    whole = build_tree(cp)
    monkeypatch.setattr(build, "RUN_LEAVES", 40)
    monkeypatch.setattr(build, "NET_BATCH", 24)
    pieces = build_tree(cp)
    assert tree_leaf_keys(pieces) == tree_leaf_keys(whole)
    for name in ("leaf_data", "patch_cp"):
        np.testing.assert_array_equal(getattr(pieces, name), getattr(whole, name))
    _, reached = leaf_paths(pieces)
    assert np.all(reached == 1)
    assert pieces.node_count == whole.node_count and pieces.stack_size == whole.stack_size


def test05_mixed_sizes_every_leaf_once_and_stack_deep_enough():
    """Patches of very different sizes (a backdrop's three and a vase's), whose top tree is
    no longer balanced: every leaf is reached once, and the stack holds three entries per
    level of the deepest path with room for the per-ray splits."""
    cp = np.concatenate([models.backdrop(), models.vase() * 0.5])
    tree = build_tree(cp)
    paths, reached = leaf_paths(tree)
    assert np.all(reached == 1)
    deepest = max(len(p) for p in paths)
    assert tree.stack_size >= 3 * deepest + 4 * build.MAX_SUB_DEPTH


def test06_compatible_leaf_record_and_checked_parameters():
    """``tree.hierarchy`` still names the leaves' patches; bad parameters are refused before
    anything is built."""
    cp = np.concatenate([models.torus()[:2], models.vase()[:1] + 3.0])
    tree = build_tree(cp)
    assert tree.hierarchy.patch_index.max() == 2
    np.testing.assert_array_equal(tree.hierarchy.patch_index, tree.leaf_patch)
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="leaf_flatness"):
            build_tree(cp, bad)
    with pytest.raises(ValueError, match="max_depth"):
        build_tree(cp, max_depth=-1)
    shallow = build_tree(cp, max_depth=1)
    assert shallow.leaves.depth.max() <= 1


def small_far_patches():
    """Tiny curved patches far from the origin (the oriented box's pads and float32 steps are
    at their limits there), a degenerate one (all points equal) and one at the origin."""
    base = models.torus()[:4]
    far = base * 1e-3 + np.array([3e4, -2e4, 1e4])
    point = np.zeros_like(base[:1]) + np.array([1.0, 2.0, 3.0])
    return np.concatenate([far, point, base * 1e-6])


@pytest.mark.parametrize("leaf_flatness", [0.05, 0.2])
def test07_oriented_boxes_conservative_at_the_limits(leaf_flatness):
    """Quantized oriented boxes (10-bit normal, 8-bit angle and widths) hold the float64
    control points of the reference's leaves also for tiny leaves far from the origin, a
    degenerate patch and micro patches; the tree with boxes forced on a coarse criterion
    holds them too, and keeps the same leaves and node boxes as the one without."""
    cp = small_far_patches()
    reference = reference_leaves(cp, leaf_flatness)
    with_boxes = build_tree(cp, leaf_flatness, oriented_boxes=True)
    without = build_tree(cp, leaf_flatness, oriented_boxes=False)
    keys = tree_leaf_keys(with_boxes)
    assert set(keys) == set(reference) and keys == tree_leaf_keys(without)
    check_oriented_boxes(with_boxes, np.stack([reference[k] for k in keys]))
    np.testing.assert_array_equal(with_boxes.node_q, without.node_q)
    np.testing.assert_array_equal(with_boxes.leaf_records[:, :2], without.leaf_records[:, :2])
    assert with_boxes.leaf_words == 8 and without.leaf_words == 4
    _, reached = leaf_paths(with_boxes)
    assert np.all(reached == 1)


def test08_leaf_code_and_depth_cap():
    """The leaf record's parameter square (one word: depth and corner) decodes to the
    subdivision's, in numpy and in the kernel (exact dyadic corners and sides), down to the
    deepest level it can name; deeper ``max_depth`` asks are capped there."""
    import drjit as dr
    from mi_bezier.exact import kernel
    rng = np.random.default_rng(3)
    depth = rng.integers(0, build.LEAF_CODE_DEPTH + 1, 500)
    depth[:2] = (0, build.LEAF_CODE_DEPTH)
    corner = rng.integers(0, 1 << 30, (500, 2)) % (1 << depth)[:, None]
    corner[1] = (1 << build.LEAF_CODE_DEPTH) - 1
    uv_min = corner << (build.UV_BITS - depth)[:, None]
    code = build.leaf_code(uv_min, depth)
    wide = code.astype(np.int64)
    assert np.array_equal(wide & 15, depth)
    assert np.array_equal(np.stack([(wide >> 4) & 0x3FFF, wide >> 18], axis=1), corner)
    T = kernel.Types(dr.JitBackend.LLVM)
    zero = np.zeros(code.size, np.uint32)
    _, cell, _ = kernel._leaf_record(T, T.Array4u(zero, code, zero, zero))
    side = 2.0 ** -depth
    np.testing.assert_array_equal(cell.size.numpy(), side)
    np.testing.assert_array_equal(cell.u0.numpy(), corner[:, 0] * side)
    np.testing.assert_array_equal(cell.v0.numpy(), corner[:, 1] * side)
    cp = teapot()
    capped = build_tree(cp, 0.05, max_depth=30)
    at_cap = build_tree(cp, 0.05, max_depth=build.LEAF_CODE_DEPTH)
    np.testing.assert_array_equal(capped.leaf_data, at_cap.leaf_data)
    np.testing.assert_array_equal(capped.node_q, at_cap.node_q)


def test09_node_codes_hold_any_box():
    """Node quantization on boxes of every magnitude and offset (1e-8 to 1e2 wide, at up to
    1e7 from the origin, some slots empty, some degenerate): every decoded child box, as the
    kernel decodes it (``fma`` in float32, here float64 then rounded, which an exact
    ``q * s`` makes the same), contains the float32 box, with an ulp to spare where the
    decode rounds."""
    rng = np.random.default_rng(9)
    M = 20000
    centre = rng.normal(size=(M, 3, 4)) * 10.0 ** rng.uniform(-6, 6, (M, 1, 1)) + \
        rng.choice([0.0, 1e3, -1e5, 1e7], (M, 1, 1))
    width = np.abs(rng.normal(size=(M, 3, 4))) * 10.0 ** rng.uniform(-8, 2, (M, 1, 1))
    width[rng.random((M, 3, 4)) < 0.05] = 0.0
    lo = centre.astype(np.float32)
    hi = np.maximum((centre + width).astype(np.float32), lo)
    ref = rng.integers(0, 1 << 20, (M, 4)).astype(np.uint32)
    ref[rng.random((M, 4)) < 0.2] = EMPTY
    words = build._quantize_nodes(np.concatenate([lo, hi], axis=1), ref)

    class Nodes:
        node_q = words
    d_lo, d_hi, d_ref = decoded_nodes(Nodes)
    np.testing.assert_array_equal(d_ref, ref)
    valid = (ref != EMPTY)[:, :, None]
    lo_t, hi_t = lo.transpose(0, 2, 1), hi.transpose(0, 2, 1)
    origin = words.reshape(-1, 16)[:, None, 0:3].view(np.float32)
    assert np.all(~valid | (d_lo <= lo_t)) and np.all(~valid | (d_hi >= hi_t))
    # The spare ulp, except at a low code of 0 (the origin itself, decoded exactly).
    spare = (np.nextafter(d_lo, np.float32(np.inf)) <= lo_t) | (d_lo == origin)
    assert np.all(~valid | spare)
    assert np.all(~valid | (np.nextafter(d_hi, np.float32(-np.inf)) >= hi_t))


@pytest.mark.parametrize("name", list(MODELS))
def test10_patch_scale_is_the_normal_scale(name):
    """The tree's per-patch normal scale is ``core.patch.normal_scale`` (the diagonal of
    the patch's control-point box) in float32, bit for bit."""
    from mi_bezier.core.patch import normal_scale
    cp = MODELS[name]()
    np.testing.assert_array_equal(build_tree(cp, 0.2).patch_scale,
                                  normal_scale(cp).astype(np.float32))
