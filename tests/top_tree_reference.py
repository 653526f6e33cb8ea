"""The exact build's earlier top tree, kept as a reference for the tests: the same median
splits as :func:`mi_bezier.exact.top_tree.top_tree`, by a float sort of every range per round
(``_sort_ranges``) and a reduction over all items per child and level (``_range_bounds``).
Where no centres tie, both give the same arrays."""

import numpy as np

from mi_bezier.exact.build import EMPTY


def median_split_tree(item_ref, item_lo, item_hi, box_min, box_max, first_id):
    """A 4-wide tree over items (the patches' roots), built top-down, vectorized per level.

    Each node's items are sorted along the longest axis of their centres and split at the
    median, and each half again along its own longest axis: four children per node, which are
    items (a single one) or nodes of the next level. Breadth-first node ids from
    ``first_id``; the root is ``first_id``. (Grouping consecutive items along a Morton curve,
    the earlier scheme, made loose boxes wherever the curve jumps: on a 100k-patch terrain rays
    visited 2.5 times the nodes of a root-to-leaf path.)

    Args:
        item_ref: ``(N,)`` references of the items.
        item_lo, item_hi: ``(N, 3)`` float32 boxes of the items (stored as they are).
        box_min, box_max: ``(N, 3)`` float64 boxes (their centres order the split).
        first_id: id of the root node.

    Returns:
        ``(boxes (M, 6, 4) float32, refs (M, 4) uint64, levels)``.
    """
    centre = 0.5 * (box_min + box_max)
    order = np.arange(item_ref.size)
    start, count = np.zeros(1, np.int64), np.array([item_ref.size], np.int64)
    boxes, refs, levels, next_id = [], [], 0, first_id + 1
    while start.size:
        # Two rounds of median splits: halves, then quarters (sub-ranges of ``order``).
        parts = [(start, count)]
        for _ in range(2):
            new = []
            for s0, c0 in parts:
                order = _sort_ranges(order, s0, c0, centre)
                left = (c0 + 1) // 2
                new += [(s0, left), (s0 + left, c0 - left)]
            parts = new
        # A node of 2 or 3 items gets them directly (halving cannot leave it with empty
        # quarters and nodes of one item).
        small = count <= 4
        ranges = []
        for k, (s0, c0) in enumerate(parts):
            s_small = start + np.minimum(k, count)
            c_small = (k < count).astype(np.int64)
            ranges.append((np.where(small, s_small, s0), np.where(small, c_small, c0)))
        node_refs = np.full((start.size, 4), EMPTY, np.uint64)
        node_lo = np.full((start.size, 4, 3), np.inf, np.float32)
        node_hi = np.full((start.size, 4, 3), -np.inf, np.float32)
        child_start, child_count = [], []
        for k, (s0, c0) in enumerate(ranges):
            single = c0 == 1
            node_refs[single, k] = item_ref[order[s0[single]]]
            nonempty = c0 > 0
            lo, hi = _range_bounds(order, s0[nonempty], c0[nonempty], item_lo, item_hi)
            node_lo[nonempty, k], node_hi[nonempty, k] = lo, hi
        # Children that are nodes, numbered node by node, child by child.
        is_node = np.stack([c0 > 1 for _, c0 in ranges], axis=1)           # (S, 4)
        ids = next_id + np.cumsum(is_node.reshape(-1)).reshape(is_node.shape) - 1
        node_refs[is_node] = ids[is_node].astype(np.uint64)
        next_id += int(is_node.sum())
        child_start = np.stack([s0 for s0, _ in ranges], axis=1)[is_node]
        child_count = np.stack([c0 for _, c0 in ranges], axis=1)[is_node]
        boxes.append(np.concatenate([node_lo.transpose(0, 2, 1), node_hi.transpose(0, 2, 1)],
                                    axis=1))
        refs.append(node_refs)
        levels += 1
        start, count = child_start, child_count
    return np.concatenate(boxes), np.concatenate(refs), levels


def _sort_ranges(order, start, count, centre):
    """``order`` with each range ``[start, start + count)`` sorted along the longest axis of
    its items' centres (ranges are disjoint; items outside them keep their place)."""
    keep = count > 1
    start, count = start[keep], count[keep]
    if start.size == 0:
        return order
    position, offsets = _positions(start, count)
    points = centre[order[position]]
    low = np.minimum.reduceat(points, offsets)
    extent = np.maximum.reduceat(points, offsets) - low
    axis = np.argmax(extent, axis=1)
    ranges = np.arange(start.size)
    low, extent = low[ranges, axis], extent[ranges, axis]
    member = np.repeat(ranges, count)
    # One sort on ``member + key`` (the key scaled into [0, 1/2] per range) instead of a
    # two-key ``lexsort``: ranges stay apart, and keys closer than the rounding of the sum
    # (about 1e-16 of the range's extent times its number) keep their order, as ties do.
    scaled = (points[np.arange(position.size), axis[member]] - low[member]) / np.where(
        extent > 0.0, 2.0 * extent, 1.0)[member]
    ranked = np.argsort(member + scaled, kind="stable")
    order = order.copy()
    order[position] = order[position[ranked]]
    return order


def _positions(start, count):
    """The concatenated ranges ``[start, start + count)``, and where each range begins in
    that concatenation (for ``reduceat``)."""
    offsets = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    return np.arange(int(count.sum())) + np.repeat(start - offsets, count), offsets


def _range_bounds(order, start, count, lo, hi):
    """Union boxes of the items of each (non-empty) range of ``order``."""
    if start.size == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    position, offsets = _positions(start, count)
    return (np.minimum.reduceat(lo[order[position]], offsets),
            np.maximum.reduceat(hi[order[position]], offsets))
