"""The exact backend's tree build (:mod:`mi_bezier.exact.build`), checked against a float64
numpy reference of the subdivision: the same leaves (sub-patches), every box of the tree
conservative for the leaves' control points (and the oriented boxes for every root the leaf
step accepts), every leaf reached once, the traversal's stack never deeper than its size
(measured per ray), the memory of the arrays the kernel reads no larger than the earlier
build's, the control points read in chunks without changing the tree."""

from pathlib import Path

import numpy as np
import pytest

import drjit as dr
import mi_bezier  # noqa: F401  (selects the variant)
import mitsuba as mi
from mi_bezier import load_bpt, models
from mi_bezier.core import patches
from mi_bezier.core.patch import split_curve
from mi_bezier.core.subdivision import UV_SCALE
from mi_bezier.exact import ExactIntersector, build, kernel, layout
from mi_bezier.exact.build import build_tree
from mi_bezier.exact.layout import EMPTY, LEAF_BIT, LEAF_MASK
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

def leaf_paths(tree):
    """For every leaf, the boxes on its way from the root (decoded as the kernel does, see
    ``test_exact_layout``): a list of ``(lo, hi)`` per leaf (``(D, 3)`` float32 each), and how
    often each leaf is reached."""
    lo, hi, refs = layout.decode_nodes(tree.node_q)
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
    """Each leaf's oriented box decoded from its record in numpy, independently of the
    build's code (the format's constants from ``layout``): axes ``(L, 3, 3)`` (in float64, or
    computed in float32 as the kernel does) and the low and high bounds ``(L, 3)``, the high
    ones as the lower of the two float32 roundings of ``fma(width, diagonal / OBB_STEPS, low)``
    (``layout.obb_high``)."""
    rec = tree.leaf_records
    dt = np.float32 if float32_axes else np.float64
    shift = layout.NORMAL_BITS * np.arange(3, dtype=np.uint32)
    codes = (rec[:, layout.LEAF_NORMAL, None] >> shift) & layout.NORMAL_MAX
    n = (codes.astype(dt) * dt(2.0 / layout.NORMAL_MAX) - dt(1.0))
    box_codes = rec[:, layout.LEAF_BOX_CODES]
    s = layout.code_at(box_codes, 3).astype(dt) * dt(2.0 / layout.CODE_MAX) - dt(1.0)
    sign = np.where(n[:, 2] >= 0, dt(1.0), dt(-1.0))
    a = dt(-1.0) / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    b1 = np.stack([n[:, 0] * n[:, 0] * a * sign + dt(1.0), sign * b, -sign * n[:, 0]], axis=1)
    b2 = np.stack([b, n[:, 1] * n[:, 1] * a + sign, -n[:, 1]], axis=1)
    a1 = (b1 + s[:, None] * b2) / np.sqrt(s * s + dt(1.0))[:, None]
    axes = np.stack([a1, np.cross(n, a1), n], axis=1).astype(np.float64)
    low = rec[:, layout.LEAF_BOX_LOW:layout.LEAF_BOX_LOW + 3].view(np.float32)
    step = tree.leaf_diagonal * np.float32(1.0 / layout.OBB_STEPS)
    widths = layout.code_at(box_codes[:, None], np.arange(3, dtype=np.uint32))
    high = layout.obb_high(widths, step[:, None], low)
    return axes, low.astype(np.float64), high.astype(np.float64)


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


def random_rays(cp, count, seed):
    """Rays from a sphere around the model towards random points of its bounding box."""
    rng = np.random.default_rng(seed)
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    w = rng.normal(size=(count, 3))
    o = 0.5 * (lo + hi) + 1.2 * np.linalg.norm(hi - lo) * w / np.linalg.norm(w, axis=1,
                                                                             keepdims=True)
    d = lo + rng.random((count, 3)) * (hi - lo) - o
    return mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))


def stack_cases():
    """A backdrop's three large patches with a small vase's (an unbalanced top tree), and 256
    copies of one torus patch (every ray that meets one meets all: each node visit pushes
    three children)."""
    return {"mixed": np.concatenate([models.backdrop(), models.vase() * 0.5]),
            "copies": np.repeat(models.torus()[:1], 256, axis=0)}


@pytest.mark.parametrize("name", ["mixed", "copies"])
@pytest.mark.parametrize("leaf_flatness", [0.05, 0.2])
def test05_every_leaf_once_and_measured_stack_within_its_size(variant_llvm_ad_rgb, name,
                                                             leaf_flatness):
    """Every leaf is reached once, no path is deeper than ``tree.levels``, and the stack a ray
    actually uses (the kernel's own count, nearest and any hit, per-ray splits included)
    never exceeds the stack it is given; where every child is hit it holds three entries
    per level of the top tree."""
    cp = stack_cases()[name]
    tree = build_tree(cp, leaf_flatness)
    paths, reached = leaf_paths(tree)
    assert np.all(reached == 1)
    depth = tree.leaves.depth
    assert max(len(p) for p in paths) <= tree.levels - 1
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    assert X.buffers(dr.JitBackend.LLVM).stack_size == tree.stack_size
    ray = random_rays(cp, 6000, 5)
    nearest, shadow = {}, {}
    valid = X.intersect(ray, stats=nearest)[0].numpy()
    X.test(ray, stats=shadow)
    assert valid.mean() > 0.2
    deepest = max(int(nearest[kernel.STACK_DEPTH].numpy().max()),
                  int(shadow[kernel.STACK_DEPTH].numpy().max()))
    assert deepest <= tree.stack_size
    if name == "copies":
        top_levels = min(len(p) - int(d) for p, d in zip(paths, depth))
        assert top_levels >= 4 and deepest >= 3 * top_levels
        assert nearest["splits"].numpy().max() > 0 or leaf_flatness == 0.05


def test06_leaves_and_checked_parameters():
    """``tree.leaves`` names the leaves' patches; bad parameters are refused before anything
    is built."""
    cp = np.concatenate([models.torus()[:2], models.vase()[:1] + 3.0])
    tree = build_tree(cp)
    assert tree.leaves.patch_index.max() == 2
    np.testing.assert_array_equal(tree.leaves.patch_index, tree.leaf_patch)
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


def test08_depth_cap():
    """Deeper ``max_depth`` asks than a leaf record can name are capped there (the leaf code's
    own round trip is in ``test_exact_layout``)."""
    cp = teapot()
    capped = build_tree(cp, 0.05, max_depth=30)
    at_cap = build_tree(cp, 0.05, max_depth=layout.LEAF_CODE_DEPTH)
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
    d_lo, d_hi, d_ref = layout.decode_nodes(words)
    np.testing.assert_array_equal(d_ref, ref)
    valid = (ref != EMPTY)[:, :, None]
    lo_t, hi_t = lo.transpose(0, 2, 1), hi.transpose(0, 2, 1)
    first = layout.NODE_ORIGIN
    origin = words.reshape(-1, layout.NODE_WORDS)[:, None, first:first + 3].view(np.float32)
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


def leaf_surface(nets, s, t):
    """``S(s, t)`` of each leaf's net ``(L, 4, 4, 3)`` at leaf-local parameters ``s, t`` (any
    numbers: the polynomial beyond the leaf), float64: ``(L, P, 3)`` for ``P`` parameters."""
    def basis(x):
        x = np.asarray(x, np.float64)[:, None]
        k = np.arange(4)
        return np.array([1, 3, 3, 1]) * x ** k * (1 - x) ** (3 - k)         # (P, 4)
    return np.einsum("pi,pj,lijc->lpc", basis(s), basis(t), nets)


@pytest.mark.parametrize("name", ["teapot", "vase", "small_far"])
def test11_oriented_boxes_hold_every_accepted_root(name):
    """Every point the leaf step can accept on a ray from the world origin lies in the leaf's
    oriented box (as the kernel decodes it): the surface over the leaf's square widened by the
    border margin, each point with the residual tolerance around it (the kernel's constants),
    along float64 and float32 axes. This is what :func:`layout.obb_pad_slack` asserts in
    general; here it is checked on real leaves and roots."""
    cp = small_far_patches() if name == "small_far" else MODELS[name]()
    tree = build_tree(cp, 0.05, oriented_boxes=True)
    reference = reference_leaves(cp, 0.05)
    nets = np.stack([reference[k] for k in tree_leaf_keys(tree)])
    e = kernel.BORDER_MARGIN
    grid = np.linspace(-e, 1.0 + e, 7)
    s, t = (x.ravel() for x in np.meshgrid(grid, grid, indexing="ij"))
    X = leaf_surface(nets, s, t)                                             # (L, P, 3)
    # The residual tolerance on a ray from the origin: the stored diagonal's share (the whole
    # leaf) and the rounding share of the distance along the ray, at most |X|.
    tol = (kernel.RESIDUAL_RELATIVE * tree.leaf_diagonal.astype(np.float64))[:, None] + \
        kernel.RESIDUAL_ROUNDING * np.linalg.norm(X, axis=2)
    for float32_axes in (False, True):
        axes, low, high = obb_bounds(tree, float32_axes)
        proj = np.einsum("lpc,lkc->lpk", X, axes)
        inside = (proj - tol[..., None] >= low[:, None]) & (proj + tol[..., None] <= high[:, None])
        assert inside.all(), (float32_axes, np.flatnonzero(~inside.all(axis=(1, 2)))[:5])


def test12_built_from_chunks_without_a_float64_copy(variant_llvm_ad_rgb):
    """A float32 array with a transform, read in world-space chunks
    (:class:`~mi_bezier.core.patches.ControlPoints`, small chunks here), builds the tree of its
    float64 world copy bit for bit, and the intersector keeps no float64 copy of the control
    points: the tree's float32 buffer is the only one, and the uploaded buffers map it."""
    cp32 = np.ascontiguousarray(models.grid_of(models.torus(), 3), dtype=np.float32)
    to_world = np.array([[0.0, -2.0, 0.0, 1.0], [1.5, 0.0, 0.0, -3.0], [0.0, 0.0, 0.5, 2.0],
                         [0.0, 0.0, 0.0, 1.0]])
    source = patches.ControlPoints(cp32, to_world)
    source.CHUNK_PATCHES = 7
    world = source.world()
    whole, chunked = build_tree(world), build_tree(source)
    for name in build.DEVICE_ARRAYS:
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name))
    assert chunked.stack_size == whole.stack_size and chunked.root == whole.root
    X = ExactIntersector(source)
    np.testing.assert_array_equal(X.bbox_min, world.reshape(-1, 3).min(0))
    kept = [v for v in vars(X).values() if isinstance(v, np.ndarray) and v.dtype == np.float64
            and v.size >= world.size]
    assert not kept
    B = X.buffers(dr.JitBackend.LLVM)
    for name in build.DEVICE_ARRAYS:
        array = getattr(X.tree, name)
        assert array.ctypes.data % 64 == 0
        # Mapped, not copied: the device array reads the tree's own memory.
        assert getattr(B, name).numpy().ctypes.data == array.ctypes.data
    # A shape builds the same tree from its float32 parameter, read in chunks.
    shape = mi.load_dict({"type": "bezier", "to_world": mi.ScalarTransform4f(to_world.tolist()),
                          "control_points": mi.TensorXf(cp32.ravel(), shape=cp32.shape)})
    from_shape = shape.exact_intersector().tree
    for name in build.DEVICE_ARRAYS:
        np.testing.assert_array_equal(getattr(from_shape, name), getattr(whole, name))
