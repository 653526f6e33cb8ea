"""The exact backend's top tree (:mod:`mi_bezier.exact.top_tree`): its structure walked node
by node (every item once, boxes the exact unions of the items below, breadth-first ids, the
node count), every split checked against all cuts priced in float64 here (surface area cost;
median splits below the surface area levels, ties included), its depth bounded on nested
boxes, its quality against the earlier median-split builder (``median_split_tree`` in
``tests/top_tree_reference.py``), and the exact intersector on the teapot (hits unchanged)
and in a studio (fewer nodes visited)."""

import os
import sys
from pathlib import Path

import drjit as dr
import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects the variant)
import mitsuba as mi
from mi_bezier import load_bpt
from mi_bezier.exact import ExactIntersector, build
from mi_bezier.exact.layout import EMPTY, LEAF_BIT
from mi_bezier import models
from mi_bezier.exact.top_tree import SAH_ALL_CUTS, SAH_BINS, SAH_EXTRA_LEVELS, sah_cuts, top_tree

sys.path.insert(0, os.path.dirname(__file__))
import top_tree_reference as reference  # noqa: E402
from mi_bezier.models import teapot_path  # noqa: E402

TEAPOT = teapot_path()  # the Newell teapot shipped in the package

#: Id of the root in these tests (item references carry :data:`LEAF_BIT`, nodes do not).
FIRST_ID = 1000


# ---- Inputs ----

def random_items(count, seed, ties=None):
    """``count`` random boxes; ``ties``: the centres snapped to that many values an axis."""
    rng = np.random.default_rng(seed)
    centre = rng.random((count, 3)) * np.array([3.0, 2.0, 1.0])
    if ties is not None:
        centre = np.floor(centre * ties) / ties
    half = rng.random((count, 3)) * 0.05
    return centre - half, centre + half


def grid_items(n, jitter=0.0, seed=0):
    """An ``n x n`` grid of unit boxes in the ``x, y`` plane, optionally jittered."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    centre = np.stack([i.ravel(), j.ravel(), 0.0 * i.ravel()], axis=1).astype(np.float64)
    centre += jitter * np.random.default_rng(seed).random(centre.shape)
    return centre - 0.5, centre + 0.5


def build_top(box_min, box_max, function=top_tree):
    """``function`` over the boxes, items referenced as ``LEAF_BIT | index``."""
    count = box_min.shape[0]
    item_ref = (np.arange(count, dtype=np.uint64) | np.uint64(LEAF_BIT))
    item_lo = np.nextafter(box_min.astype(np.float32), np.float32(-np.inf))
    item_hi = np.nextafter(box_max.astype(np.float32), np.float32(np.inf))
    boxes, refs, levels = function(item_ref, item_lo, item_hi, box_min, box_max, FIRST_ID)
    return boxes, refs, levels, item_lo, item_hi


# ---- Walking a tree ----

def child_items(refs):
    """Per node, per slot: the items below it (a list of indices, in tree order)."""
    M = refs.shape[0]
    below = [None] * M

    def items_of(ref):
        ref = int(ref)
        if ref == EMPTY:
            return []
        if ref & LEAF_BIT:
            return [ref & ~LEAF_BIT]
        return [i for slot in node_items(ref - FIRST_ID) for i in slot]

    def node_items(m):
        if below[m] is None:
            below[m] = [items_of(r) for r in refs[m]]
        return below[m]

    for m in reversed(range(M)):      # children have larger ids: no deep recursion
        node_items(m)
    return below


def quarters(slots):
    """The four groups of a node's two rounds of splits: its children's items, or for a node
    of at most four items (which takes them directly: in its first slots on the last level)
    the same halving of their sequence."""
    flat = [i for slot in slots for i in slot]
    if len(flat) > 4:
        return slots
    if any(len(slot) > 1 for slot in slots):
        raise AssertionError(f"a node of {len(flat)} items does not take them directly")
    if any(slots[k] for k in range(len(flat), 4)):
        # Beside larger nodes of its level: the slots of two median halvings.
        return slots
    a = (len(flat) + 1) // 2
    A, B = flat[:a], flat[a:]
    return [A[:(len(A) + 1) // 2], A[(len(A) + 1) // 2:], B[:(len(B) + 1) // 2],
            B[(len(B) + 1) // 2:]]


def axis_order(centre, group, axis):
    """``group`` in the order of its centres along ``axis``, ties by index."""
    return sorted(group, key=lambda i: (centre[i, axis], i))


def check_median(centre, group, first, second):
    """``first`` + ``second`` = ``group``, split at the median of its longest axis."""
    assert sorted(first + second) == sorted(group)
    assert len(first) == (len(group) + 1) // 2
    if len(group) < 2:
        return
    points = centre[group]
    axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
    assert sorted(first) == sorted(axis_order(centre, group, axis)[:len(first)]), (axis, first)


def cut_cost(box_min, box_max, part_a, part_b):
    """Surface area cost of a cut: area of each part's box times its items (float64)."""
    cost = 0.0
    for part in (part_a, part_b):
        e = box_max[part].max(axis=0) - box_min[part].min(axis=0)
        cost += (e[0] * e[1] + e[1] * e[2] + e[2] * e[0]) * len(part)
    return cost


def check_sah(box_min, box_max, group, first, second):
    """``first`` + ``second`` = ``group``, cut along the longest axis of its centres, and no
    candidate cut (:func:`~mi_bezier.exact.top_tree.sah_cuts`) along it is cheaper, all of
    them priced here in float64 (the build prices them in float32 and takes, of costs equal
    up to 1e-5, the most balanced cut: hence the slack)."""
    assert sorted(first + second) == sorted(group)
    assert first and second
    centre = 0.5 * (box_min + box_max)
    points = centre[group]
    axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
    order = axis_order(centre, group, axis)
    assert sorted(order[:len(first)]) == sorted(first), (axis, first)
    _, candidates = sah_cuts(np.array([len(group)]))
    assert len(first) in candidates
    best = min(cut_cost(box_min, box_max, order[:c], order[c:]) for c in candidates)
    chosen = cut_cost(box_min, box_max, first, second)
    assert chosen <= best * (1.0 + 1e-4) + 1e-12, (chosen, best)


def node_depths(refs):
    """Depth of every node (the root at 0)."""
    depth = np.zeros(refs.shape[0], int)
    for m in range(refs.shape[0]):
        for r in refs[m]:
            if r != EMPTY and not r & LEAF_BIT:
                depth[int(r) - FIRST_ID] = depth[m] + 1
    return depth


def sah_levels(count):
    """Levels of surface area splits (see :data:`SAH_EXTRA_LEVELS`)."""
    return int(np.ceil(np.log2(max(count, 1)) / 2.0)) + SAH_EXTRA_LEVELS


def check_splits(box_min, box_max, refs):
    """Every node's two rounds: surface area cuts (median ones below :func:`sah_levels`, and
    for nodes of at most four items, which take them directly)."""
    centre = 0.5 * (box_min + box_max)
    depth = node_depths(refs)
    levels = sah_levels(box_min.shape[0])
    for m, slots in enumerate(child_items(refs)):
        q = quarters(slots)
        A, B = q[0] + q[1], q[2] + q[3]
        if len(A + B) <= 4 or depth[m] >= levels:
            check_median(centre, A + B, A, B)
            check_median(centre, A, q[0], q[1])
            check_median(centre, B, q[2], q[3])
            continue
        check_sah(box_min, box_max, A + B, A, B)
        for half, (a, b) in ((A, (q[0], q[1])), (B, (q[2], q[3]))):
            if len(half) > 2:
                check_sah(box_min, box_max, half, a, b)
            else:
                check_median(centre, half, a, b)


def surface_area_sum(boxes, refs):
    """Sum over the nodes of their children's box surface areas (float64)."""
    lo, hi = boxes[:, 0:3, :].astype(np.float64), boxes[:, 3:6, :].astype(np.float64)
    e = np.where((refs != EMPTY)[:, None, :], hi - lo, 0.0)
    return float(np.sum(2.0 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0])))


# ---- Tests ----

@pytest.mark.parametrize("count", list(range(0, 71)) + [257, 1000, 3001])
def test01_structure(count):
    box_min, box_max = random_items(count, seed=count, ties=4 if count % 2 else None)
    boxes, refs, levels, item_lo, item_hi = build_top(box_min, box_max)
    M = refs.shape[0]
    assert 1 <= M <= max(1, count - 1)
    assert boxes.shape == (M, 6, 4) and boxes.dtype == np.float32
    assert refs.shape == (M, 4) and refs.dtype == np.uint64
    # Node ids breadth-first: read node by node, slot by slot, the inner references count up
    # from the root's successor, each node referenced once; ``levels`` is the depth.
    inner = [int(r) - FIRST_ID for r in refs.reshape(-1) if r != EMPTY and not r & LEAF_BIT]
    assert inner == list(range(1, M))
    assert levels == node_depths(refs).max() + 1
    below = child_items(refs)
    everything = [i for slot in below[0] for i in slot]
    assert sorted(everything) == list(range(count))
    for m in range(M):
        for k, items in enumerate(below[m]):
            if not items:
                assert refs[m, k] == EMPTY
                assert np.all(boxes[m, 0:3, k] == np.inf) and np.all(boxes[m, 3:6, k] == -np.inf)
                continue
            assert np.array_equal(boxes[m, 0:3, k], item_lo[items].min(axis=0))
            assert np.array_equal(boxes[m, 3:6, k], item_hi[items].max(axis=0))
            if len(items) == 1:
                assert refs[m, k] == LEAF_BIT | items[0]


@pytest.mark.parametrize("count, ties", [(1, None), (2, None), (3, None), (4, None), (5, None),
                                         (17, None), (17, 2), (5, 1), (33, 3), (200, None),
                                         (200, 5), (1000, 8), (64, 0)])
def test02_surface_area_splits(count, ties):
    if ties == 0:                                   # all items equal
        box_min, box_max = np.zeros((count, 3)), np.ones((count, 3))
    else:
        box_min, box_max = random_items(count, seed=10 + count, ties=ties)
    _, refs, _, _, _ = build_top(box_min, box_max)
    check_splits(box_min, box_max, refs)


def test03_split_check_detects_a_worse_cut():
    """The check above fails on a candidate cut that is not the cheapest."""
    box_min, box_max = random_items(40, seed=3)
    _, refs, _, _, _ = build_top(box_min, box_max)
    q = quarters(child_items(refs)[0])
    group = q[0] + q[1] + q[2] + q[3]
    centre = 0.5 * (box_min + box_max)
    points = centre[group]
    order = axis_order(centre, group, int(np.argmax(points.max(axis=0) - points.min(axis=0))))
    chosen = cut_cost(box_min, box_max, q[0] + q[1], q[2] + q[3])
    worse = [c for c in range(1, len(group))
             if cut_cost(box_min, box_max, order[:c], order[c:]) > 1.01 * chosen]
    with pytest.raises(AssertionError):
        check_sah(box_min, box_max, group, order[:worse[0]], order[worse[0]:])


def test03b_candidate_cuts():
    """Every cut up to SAH_ALL_CUTS items; beyond, both single-item ends and the bins'."""
    rows, cuts = sah_cuts(np.array([2, 5, SAH_ALL_CUTS, SAH_ALL_CUTS + 1, 1000]))
    per = [cuts[rows == r].tolist() for r in range(5)]
    assert per[0] == [1] and per[1] == [1, 2, 3, 4]
    assert per[2] == list(range(1, SAH_ALL_CUTS))
    for count, got in ((SAH_ALL_CUTS + 1, per[3]), (1000, per[4])):
        want = sorted({1, count - 1} | {i * count // SAH_BINS for i in range(1, SAH_BINS)})
        assert got == want


def mixed_items(seed=4):
    """A few large boxes (a floor, a wall) among many small ones (a model on the floor)."""
    box_min, box_max = random_items(300, seed=seed)
    box_min[:3] = [[-20.0, -20.0, -0.1], [-20.0, 5.0, -0.1], [-20.0, 5.0, 0.0]]
    box_max[:3] = [[20.0, 5.0, 0.0], [20.0, 5.1, 20.0], [20.0, 8.0, 3.0]]
    return box_min, box_max


def large_item_depth(refs):
    """The deepest level (0: the root) of a node that holds one of :func:`mixed_items`' large
    boxes in a slot of its own."""
    depth = node_depths(refs)
    return max(int(depth[m]) for m in range(refs.shape[0]) for r in refs[m]
               if r != EMPTY and r & LEAF_BIT and (int(r) & ~LEAF_BIT) < 3)


def test04_large_items_kept_apart():
    """Large boxes among small ones are taken near the root, so rays that meet only them
    enter no node of the small ones (median splits took them beside small ones, levels
    down)."""
    box_min, box_max = mixed_items()
    assert large_item_depth(build_top(box_min, box_max)[1]) <= 1
    assert large_item_depth(build_top(box_min, box_max, reference.median_split_tree)[1]) >= 3


@pytest.mark.parametrize("name", ["jittered grid", "grid", "random", "thin", "mixed"])
def test05_no_worse_than_median_splits(name):
    """The children's surface area summed over the nodes (what rays pay for entering boxes)
    is no larger than with the earlier median splits, and much smaller on mixed sizes."""
    if name == "jittered grid":
        box_min, box_max = grid_items(37, jitter=1e-3)
    elif name == "grid":
        box_min, box_max = grid_items(40)
    elif name == "random":
        box_min, box_max = random_items(777, seed=5)
    elif name == "thin":                               # long and thin: one axis dominates
        box_min, box_max = random_items(999, seed=7)
        box_min[:, 0] *= 100.0
        box_max[:, 0] *= 100.0
    else:
        box_min, box_max = mixed_items()
    new = build_top(box_min, box_max)
    old = build_top(box_min, box_max, reference.median_split_tree)
    a, b = surface_area_sum(new[0], new[1]), surface_area_sum(old[0], old[1])
    assert a <= b * (1.0 + 1e-6)
    if name == "mixed":
        assert a <= 0.8 * b


def test06_depth_bounded_on_nested_boxes():
    """Boxes each twice the size of the next (surface area cuts would peel one per level):
    the median splits below the surface area levels bound the depth."""
    count = 300
    size = 2.0 ** (-np.arange(count) / 4.0)
    box_min = np.stack([-size, -size, -size], axis=1)
    box_max = np.stack([size, 0.5 * size, size], axis=1) + 1e-3 * np.arange(count)[:, None]
    _, refs, levels, _, _ = build_top(box_min, box_max)
    balanced = int(np.ceil(np.log2(count) / 2.0))
    assert levels <= sah_levels(count) + balanced + 1
    check_splits(box_min, box_max, refs)
    assert sorted(i for slot in child_items(refs)[0] for i in slot) == list(range(count))


def test07_identical_items_halve():
    """Of equal costs the cut nearest the middle wins: identical items make a balanced tree."""
    for count in (5, 64, 1000):
        box_min, box_max = np.zeros((count, 3)), np.ones((count, 3))
        new = build_top(box_min, box_max)
        old = build_top(box_min, box_max, reference.median_split_tree)
        assert new[2] == old[2] and new[1].shape == old[1].shape


def test08_invalid_inputs():
    box_min, box_max = random_items(10, seed=1)
    ref = np.arange(10, dtype=np.uint64)
    lo, hi = box_min.astype(np.float32), box_max.astype(np.float32)
    with pytest.raises(ValueError):
        top_tree(ref, lo[:9], hi, box_min, box_max, 0)
    with pytest.raises(ValueError):
        top_tree(ref, lo, hi, box_min[:, :2], box_max, 0)
    bad = box_max.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError):
        top_tree(ref, lo, hi, box_min, bad, 0)


def test09_teapot_hits_unchanged(monkeypatch):
    """The exact intersector built with this top tree answers as the median-split one does,
    bit for bit, though the teapot's patch centres tie (its symmetry) and the trees differ."""
    if not TEAPOT.exists():
        pytest.skip(f"{TEAPOT} not found")
    mi.set_variant("llvm_ad_rgb")
    cp = load_bpt(str(TEAPOT))
    box_min, box_max = build._patch_boxes(cp)
    centre = 0.5 * (box_min + box_max)
    assert any(np.unique(centre[:, k]).size < centre.shape[0] for k in range(3))

    rng = np.random.default_rng(8)
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    w = rng.normal(size=(4000, 3))
    o = 0.5 * (lo + hi) + 1.5 * np.linalg.norm(hi - lo) * w / np.linalg.norm(w, axis=1,
                                                                             keepdims=True)
    d = lo + rng.random((4000, 3)) * (hi - lo) - o
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))

    def answers(intersector):
        valid, t, uv, index = intersector.intersect(ray)
        dr.eval(valid, t, uv, index)
        return valid.numpy(), t.numpy(), uv.numpy(), index.numpy()

    patched = ExactIntersector(cp)
    monkeypatch.setattr(build, "top_tree", reference.median_split_tree)
    earlier = ExactIntersector(cp)
    assert patched.tree.root == earlier.tree.root
    a, b = answers(earlier), answers(patched)
    assert a[0].sum() > 1000                               # the rays do hit the teapot
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test10_studio_fewer_nodes(monkeypatch):
    """A studio backdrop (3 large patches) and the teapot in one tree: camera rays visit
    fewer nodes than with median splits, and their hits agree but where a ray meets a seam
    (both trees find one of its two patches, at the same distance)."""
    if not TEAPOT.exists():
        pytest.skip(f"{TEAPOT} not found")
    mi.set_variant("llvm_ad_rgb")
    backdrop = models.backdrop() * 2.0
    backdrop[..., 1] += 7.0
    cp = np.concatenate([backdrop, load_bpt(str(TEAPOT))])
    x, y = np.meshgrid(np.linspace(-0.6, 0.6, 96), np.linspace(-0.45, 0.45, 72))
    eye, ahead = np.array([2.2, -10.5, 5.2]), np.array([-1.9, 10.5, -3.85])
    ahead /= np.linalg.norm(ahead)
    right = np.cross(ahead, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, ahead)
    d = ahead + x.reshape(-1, 1) * right + y.reshape(-1, 1) * up
    o = np.broadcast_to(eye, d.shape)
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))

    def run(intersector):
        stats = {}
        valid, t, uv, index = intersector.intersect(ray, stats=stats)
        return (valid.numpy(), t.numpy(), uv.numpy(), index.numpy()), stats["nodes"].numpy()

    (new, new_nodes) = run(ExactIntersector(cp))
    monkeypatch.setattr(build, "top_tree", reference.median_split_tree)
    (old, old_nodes) = run(ExactIntersector(cp))
    assert new[0].mean() > 0.9
    on_floor = new[0] & (new[3] < 3)
    assert on_floor.sum() > 1000
    assert new_nodes[on_floor].mean() < 0.8 * old_nodes[on_floor].mean()
    assert new_nodes.mean() < old_nodes.mean()
    assert np.array_equal(new[0], old[0])
    assert np.allclose(new[1], old[1], rtol=1e-6, atol=0.0)
    differ = (new[3] != old[3]) | np.any(new[2] != old[2], axis=0)
    assert differ.sum() <= 0.002 * differ.size
    seam = lambda uv: np.any((uv < 1e-4) | (uv > 1.0 - 1e-4), axis=0)  # noqa: E731
    assert np.all(seam(new[2][:, differ]) & seam(old[2][:, differ]))
