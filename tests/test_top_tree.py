"""The exact backend's top tree (:mod:`mi_bezier.exact.top_tree`): its structure walked node
by node (every item once, boxes the exact unions of the items below, breadth-first ids, the
node count), the median split rule checked on the items' centres (ties included), the tree
of the earlier builder (``median_split_tree`` in ``tests/top_tree_reference.py``) reproduced
where no centres tie, and the exact intersector's hits unchanged on the teapot."""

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
from mi_bezier.exact.build import EMPTY, LEAF_BIT
from mi_bezier.exact.top_tree import top_node_count, top_tree

sys.path.insert(0, os.path.dirname(__file__))
import top_tree_reference as reference  # noqa: E402

TEAPOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "teapot.bpt"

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
    of at most four items (which takes them in its first slots) the same halving of their
    sequence."""
    flat = [i for slot in slots for i in slot]
    if len(flat) > 4:
        return slots
    if any(len(slot) > 1 for slot in slots) or any(slots[k] for k in range(len(flat), 4)):
        raise AssertionError(f"a node of {len(flat)} items does not take them directly")
    a = (len(flat) + 1) // 2
    A, B = flat[:a], flat[a:]
    return [A[:(len(A) + 1) // 2], A[(len(A) + 1) // 2:], B[:(len(B) + 1) // 2],
            B[(len(B) + 1) // 2:]]


def check_median(centre, group, first, second):
    """``first`` + ``second`` = ``group``, split at the median of its longest axis."""
    assert sorted(first + second) == sorted(group)
    assert len(first) == (len(group) + 1) // 2
    if len(group) < 2:
        return
    points = centre[group]
    axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
    if second:
        boundary = centre[first, axis].max()
        assert boundary <= centre[second, axis].min(), (axis, first, second)
        # Documented tie rule: of equal centres the lower indices go left.
        tied_left = [i for i in first if centre[i, axis] == boundary]
        tied_right = [i for i in second if centre[i, axis] == boundary]
        if tied_right:
            assert max(tied_left) < min(tied_right), (axis, tied_left, tied_right)


def surface_area_sum(boxes, refs):
    """Sum over the nodes of their children's box surface areas (float64)."""
    lo, hi = boxes[:, 0:3, :].astype(np.float64), boxes[:, 3:6, :].astype(np.float64)
    e = np.where((refs != EMPTY)[:, None, :], hi - lo, 0.0)
    return float(np.sum(2.0 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0])))


# ---- Tests ----

def test01_node_count():
    for count in list(range(0, 71)) + [1000, 4097, 65537, 99856, 123457, 2**20 + 3]:
        assert top_node_count(count) == reference.node_count(count), count
    with pytest.raises(ValueError):
        top_node_count(-1)


@pytest.mark.parametrize("count", list(range(0, 71)) + [257, 1000, 3001])
def test02_structure(count):
    box_min, box_max = random_items(count, seed=count, ties=4 if count % 2 else None)
    boxes, refs, levels, item_lo, item_hi = build_top(box_min, box_max)
    M = top_node_count(count)
    assert boxes.shape == (M, 6, 4) and boxes.dtype == np.float32
    assert refs.shape == (M, 4) and refs.dtype == np.uint64
    # Node ids breadth-first: read node by node, slot by slot, the inner references count up
    # from the root's successor, each node referenced once; ``levels`` is the depth.
    inner = [int(r) - FIRST_ID for r in refs.reshape(-1) if r != EMPTY and not r & LEAF_BIT]
    assert inner == list(range(1, M))
    depth = np.zeros(M, int)
    for m in range(M):
        for r in refs[m]:
            if r != EMPTY and not r & LEAF_BIT:
                depth[int(r) - FIRST_ID] = depth[m] + 1
    assert levels == depth.max() + 1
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
def test03_median_split(count, ties):
    if ties == 0:                                   # all items equal
        box_min, box_max = np.zeros((count, 3)), np.ones((count, 3))
    else:
        box_min, box_max = random_items(count, seed=10 + count, ties=ties)
    centre = 0.5 * (box_min + box_max)
    boxes, refs, levels, _, _ = build_top(box_min, box_max)
    for slots in child_items(refs):
        q = quarters(slots)
        A, B = q[0] + q[1], q[2] + q[3]
        check_median(centre, A + B, A, B)
        check_median(centre, A, q[0], q[1])
        check_median(centre, B, q[2], q[3])


def test04_median_split_detects_a_wrong_split():
    """The check above fails on a tree whose splits are not at the median."""
    box_min, box_max = random_items(40, seed=3)
    centre = 0.5 * (box_min + box_max)
    _, refs, _, _, _ = build_top(box_min, box_max)
    q = quarters(child_items(refs)[0])
    with pytest.raises(AssertionError):
        check_median(centre, q[0] + q[1] + q[2] + q[3], q[0] + q[2], q[1] + q[3])


@pytest.mark.parametrize("name", ["jittered grid", "random", "random large", "thin"])
def test05_same_tree_as_the_earlier_builder(name):
    """Where no centres tie, the splits are those of the earlier builder's (``tests/top_tree_reference.py``): the same surface
    area sum, and in fact the same arrays."""
    if name == "jittered grid":
        box_min, box_max = grid_items(37, jitter=1e-3)
    elif name == "random":
        box_min, box_max = random_items(777, seed=5)
    elif name == "random large":
        box_min, box_max = random_items(20000, seed=6)
    else:                                            # long and thin: one axis dominates
        box_min, box_max = random_items(999, seed=7)
        box_min[:, 0] *= 100.0
        box_max[:, 0] *= 100.0
    centre = 0.5 * (box_min + box_max)
    assert all(np.unique(centre[:, k]).size == centre.shape[0] for k in range(3))
    new = build_top(box_min, box_max)
    old = build_top(box_min, box_max, reference.median_split_tree)
    assert new[2] == old[2]
    a, b = surface_area_sum(new[0], new[1]), surface_area_sum(old[0], old[1])
    assert abs(a - b) <= 1e-6 * b
    assert np.array_equal(new[0], old[0]) and np.array_equal(new[1], old[1])


def test06_grid_with_ties():
    """On an exact grid (every centre ties with a row or a column) the split rule still
    holds and the tree is as good as the earlier builder's."""
    box_min, box_max = grid_items(40)
    centre = 0.5 * (box_min + box_max)
    new = build_top(box_min, box_max)
    old = build_top(box_min, box_max, reference.median_split_tree)
    for slots in child_items(new[1]):
        q = quarters(slots)
        check_median(centre, q[0] + q[1] + q[2] + q[3], q[0] + q[1], q[2] + q[3])
    a, b = surface_area_sum(new[0], new[1]), surface_area_sum(old[0], old[1])
    assert a <= b * (1.0 + 1e-6)


def test07_invalid_inputs():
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


def test08_teapot_hits_unchanged(monkeypatch):
    """The exact intersector built with this top tree answers as the earlier one does, bit
    for bit, though the teapot's patch centres tie (its symmetry) and the trees differ."""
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
    assert patched.tree.node_q.shape == earlier.tree.node_q.shape
    a, b = answers(earlier), answers(patched)
    assert a[0].sum() > 1000                               # the rays do hit the teapot
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
