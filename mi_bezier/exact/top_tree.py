"""The top level of the exact backend's tree: a 4-wide BVH over the patches' root boxes.

The tree is built top-down by median splits, a level at a time, vectorized over the level's
nodes (numpy). Each node's items are split at the median of the longest axis of their centres,
and each half again along its own longest axis: four children per node, which are items (a
single one), nodes of the next level, or empty. A node of at most four items takes them
directly.

Nothing is sorted per level: the items are sorted once along each of the three axes (three
permutations), and every split keeps the three permutations grouped by range (every range's
items are a contiguous slice of each, still sorted along that axis). A range's extent along an
axis is then the last minus the first centre of its slice, its median split the first half of
the slice of the chosen axis, and the split is applied to the three permutations by one stable
partition of each (:func:`_split`: the positions of the left and of the right items, in
order, by ``flatnonzero``; no float sort, no reduction over the items). The nodes' boxes are
unions of their children's, computed bottom-up once the structure is known.

(Grouping consecutive items along a Morton curve, an earlier scheme, made loose boxes wherever
the curve jumps: on a 100k-patch terrain rays visited 2.5 times the nodes of a root-to-leaf
path.)
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


#: A box of six float32 (``lo``, ``-hi``) as one numpy record.
_RECORD = np.dtype((np.void, 24))


def top_node_count(count):
    """Nodes :func:`top_tree` makes over ``count`` items (the shape depends on the count only).

    Args:
        count: number of items (``>= 0``).

    Returns:
        ``int``, the number of nodes, the root included (1 for 0 to 4 items).
    """
    count = int(count)
    if count < 0:
        raise ValueError(f"the item count must be non-negative, got {count}")
    return _subtree_nodes(count)


def top_tree(item_ref, item_lo, item_hi, box_min, box_max, first_id):
    """A 4-wide tree over items (the patches' roots), built top-down, vectorized per level.

    Each node's items are split at the median along the longest axis of their centres (the
    first axis of the largest extent), the first ``ceil(n / 2)`` items in that axis' order
    going left, and each half again along its own longest axis; the four quarters are the
    children. A quarter of one item is that item, one of more items a node of the next level,
    an empty quarter an :data:`~mi_bezier.exact.build.EMPTY` slot. A node of at most four items
    takes them directly, in their order of the two splits, in its first slots. Node ids are
    breadth-first from ``first_id`` (the root), each level's nodes numbered node by node,
    child by child.

    Ties: items with equal centres along a split's axis are ordered by their index in the
    input (the three axis orders come from one stable sort each, and every split keeps them
    stable), so of equal centres the lower indices go left.

    Args:
        item_ref: ``(N,)`` references of the items (stored as they are, as uint64).
        item_lo, item_hi: ``(N, 3)`` float32 boxes of the items (stored as they are).
        box_min, box_max: ``(N, 3)`` float64 boxes (their centres order the split; finite).
        first_id: id of the root node.

    Returns:
        ``(boxes (M, 6, 4) float32, refs (M, 4) uint64, levels)``: per node, its children's
        boxes (rows: low x, y, z, then high x, y, z; empty slots ``+inf`` / ``-inf``) and
        references, ``M = top_node_count(N)`` nodes in id order, and the number of levels.
    """
    from .build import EMPTY          # not at the top: build.py may import this module

    item_ref = np.asarray(item_ref).astype(np.uint64, copy=False).reshape(-1)
    N = item_ref.size
    item_lo = np.asarray(item_lo, np.float32)
    item_hi = np.asarray(item_hi, np.float32)
    box_min, box_max = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    for name, a in (("item_lo", item_lo), ("item_hi", item_hi), ("box_min", box_min),
                    ("box_max", box_max)):
        if a.shape != (N, 3):
            raise ValueError(f"{name} must have shape ({N}, 3), got {a.shape}")
    centre = 0.5 * (box_min + box_max)
    if not np.all(np.isfinite(centre)):
        raise ValueError("the items' boxes must be finite")

    # ---- Structure, top-down: per level, the children's items and which are nodes ----
    # The level's nodes are ranges of the first ``n`` columns of ``perms``, contiguous and in
    # id order; ``spare`` receives each rearrangement (two buffers reused: fresh arrays of
    # this size cost page faults every round). Index arrays rather than boolean masks
    # throughout: numpy's masked copies branch per element, several times slower here.
    index = np.int32 if N < 2**31 else np.int64      # half the memory traffic
    perms, spare = np.empty((3, N), index), np.empty((3, N), index)
    for k in range(3):
        perms[k] = np.argsort(centre[:, k], kind="stable")
    centre = np.ascontiguousarray(centre.T)           # (3, N): rows contiguous
    scratch = np.empty((3, N), bool)                  # left_side, goes_left, goes_right
    n = N
    start, count = np.zeros(1, np.int64), np.array([N], np.int64)
    level_single, level_items, level_nodes = [], [], []
    while start.size:
        S = start.size
        if count.max() <= 4:
            # The last level: every node takes its items directly, in its first slots, in
            # the order of the splits (halving would leave a node of 2 the slots 0 and 2).
            items = _small_nodes(perms, start, count, centre).reshape(-1)
            single = np.flatnonzero(items >= 0)
            level_single.append(single)
            level_items.append(items[single])
            level_nodes.append((S, np.zeros(0, np.int64)))
            break
        part_start, part_count = start, count
        for _ in range(2):
            part_start, part_count = _split(perms, spare, n, part_start, part_count, centre,
                                            scratch)
            perms, spare = spare, perms
        # The parts come all first halves, then all second halves: quarter ``2 a + b`` of
        # node ``s`` is part ``(b * 2 + a) * S + s``.
        child_start = part_start.reshape(2, 2, S).transpose(2, 1, 0).reshape(-1)
        child_count = part_count.reshape(2, 2, S).transpose(2, 1, 0).reshape(-1)
        # (The counts of a level's nodes differ by one at most, as halving keeps them so: here
        # no node has fewer than 4 items, and one of 4 gets them as its quarters.)
        single = np.flatnonzero(child_count == 1)                # slots, flat (4 S)
        level_single.append(single)
        level_items.append(perms[0, :n].take(child_start[single]))
        is_node = np.flatnonzero(child_count > 1)
        level_nodes.append((S, is_node))
        # The next level: the node children's slices, gathered in id order.
        count = child_count[is_node]
        start = np.cumsum(count) - count
        keep = np.repeat(child_start[is_node] - start, count) + np.arange(int(count.sum()))
        for k in range(3):
            np.take(perms[k, :n], keep, out=spare[k, :keep.size], mode="clip")
        perms, spare, n = spare, perms, keep.size

    # ---- References, in breadth-first id order ----
    refs, next_id = [], int(first_id) + 1
    for single, items, (S, is_node) in zip(level_single, level_items, level_nodes):
        node_refs = np.full(4 * S, EMPTY, np.uint64)
        node_refs[single] = item_ref.take(items)
        node_refs[is_node] = np.arange(next_id, next_id + is_node.size, dtype=np.uint64)
        next_id += is_node.size
        refs.append(node_refs.reshape(S, 4))

    # ---- Boxes, bottom-up: a node's box is the union of its children's ----
    # Per slot ``(lo, -hi)`` until the end, so that a union is one elementwise minimum; rows
    # of 6 are moved as 24-byte records (``np.take`` and void views: numpy's 2-D fancy
    # indexing is several times slower).
    item_box = np.empty((N, 6), np.float32)
    item_box[:, :3] = item_lo
    np.negative(item_hi, out=item_box[:, 3:])
    sizes = [S for S, _ in level_nodes]
    offsets = np.cumsum([0] + sizes)
    boxes = np.empty((int(offsets[-1]), 6, 4), np.float32)
    below = None
    for level in reversed(range(len(sizes))):
        slots = np.full((4 * sizes[level], 6), np.inf, np.float32)
        records = slots.view(_RECORD).reshape(-1)
        records[level_single[level]] = np.take(item_box, level_items[level], axis=0).view(
            _RECORD).reshape(-1)
        if below is not None:
            v = below.reshape(-1, 4, 6)
            union = np.minimum(np.minimum(v[:, 0], v[:, 1]), np.minimum(v[:, 2], v[:, 3]))
            records[level_nodes[level][1]] = union.view(_RECORD).reshape(-1)
        boxes[offsets[level]:offsets[level + 1]] = slots.reshape(-1, 4, 6).transpose(0, 2, 1)
        below = slots
    np.negative(boxes[:, 3:], out=boxes[:, 3:])
    return boxes, np.concatenate(refs), len(refs)


def _split(perms, out, n, start, count, centre, scratch):
    """One round of median splits of the ranges ``[start, start + count)`` of ``perms``.

    Args:
        perms: ``(3, N)`` item indices, the first ``n`` columns in use: the ranges, contiguous
            and in order, cover ``[0, n)``; inside a range, row ``k`` is sorted along axis
            ``k``.
        out: ``(3, N)`` buffer that receives the split permutations.
        n: the columns in use.
        start, count: ``(R,)`` the ranges.
        centre: ``(3, N)`` float64 centres of all items, a row per axis.
        scratch: ``(3, N)`` bool buffer.

    Returns:
        ``(start, count)``: the ``2 R`` halves, in their order in ``out``: the left halves of
        all ranges (the first ``ceil(count / 2)`` items of each along its longest axis), range
        by range, then the right halves, every half in its former order (so still sorted
        along every axis).
    """
    N = perms.shape[1]
    left = (count + 1) // 2
    right = count - left
    # The axis of the largest extent of the centres: last minus first of each axis' slice.
    split = np.flatnonzero(count > 1)
    axis = np.zeros(start.size, np.int64)
    if split.size:
        first, last = start[split], start[split] + count[split] - 1
        extent = [centre[k].take(perms[k].take(last)) - centre[k].take(perms[k].take(first))
                  for k in range(3)]
        axis[split] = _longest(extent)
    # The items of the left halves: the first ``left`` of each range in its axis' row.
    left_start = np.cumsum(left) - left
    n_left = int(left_start[-1] + left[-1]) if left.size else 0
    left_side, goes_left, goes_right = scratch[0], scratch[1, :n], scratch[2, :n]
    left_side.fill(False)
    left_side[perms.reshape(-1).take(np.repeat(axis * N + start - left_start, left)
                                     + np.arange(n_left))] = True
    # A stable partition of each row: its left items in order, which are the left halves
    # range by range (ranges are contiguous and in order), then its right items.
    for k in range(3):
        row = perms[k, :n]
        np.take(left_side, row, out=goes_left, mode="clip")
        np.logical_not(goes_left, out=goes_right)
        np.take(row, np.flatnonzero(goes_left), out=out[k, :n_left], mode="clip")
        np.take(row, np.flatnonzero(goes_right), out=out[k, n_left:n], mode="clip")
    right_start = n_left + np.cumsum(right) - right
    return np.concatenate([left_start, right_start]), np.concatenate([left, right])


def _small_nodes(perms, start, count, centre):
    """The slots of nodes of at most four items: the items in the order of the two rounds of
    splits (as :func:`_split` would leave them), without partitioning the permutations.

    Args:
        perms: ``(3, N)`` item indices, the nodes' ranges sorted along each row's axis.
        start, count: ``(S,)`` the nodes' ranges (``count <= 4``).
        centre: ``(3, N)`` float64 centres of all items.

    Returns:
        ``(S, 4)`` int64 items (``-1``: an empty slot).
    """
    N = perms.shape[1]
    if N == 0:
        return np.full((start.size, 4), -1, np.int64)
    axis = np.zeros(start.size, np.int64)
    split = np.flatnonzero(count > 1)
    first, last = start[split], start[split] + count[split] - 1
    axis[split] = _longest([centre[k].take(perms[k].take(last))
                            - centre[k].take(perms[k].take(first)) for k in range(3)])
    # The first split: the items along the node's axis, the first ceil(count / 2) left.
    slot = np.arange(4)
    position = axis[:, None] * N + start[:, None] + np.minimum(slot, count[:, None] - 1)
    items = np.where(slot < count[:, None], perms.reshape(-1).take(np.maximum(position, 0)),
                     -1).astype(np.int64)
    # The second: a half of two items in the order of its own longest axis. (Tied along it,
    # they tie along every axis, and the first split's row has them by index.)
    flat = centre.reshape(-1)
    for a, b, rows in ((0, 1, np.flatnonzero(count >= 3)), (2, 3, np.flatnonzero(count == 4))):
        x, y = items[rows, a], items[rows, b]
        cx, cy = centre[:, x], centre[:, y]
        along = _longest(list(np.maximum(cx, cy) - np.minimum(cx, cy)))
        vx, vy = flat.take(along * N + x), flat.take(along * N + y)
        swap = rows[vy < vx]
        items[swap, a], items[swap, b] = items[swap, b], items[swap, a]
    return items


def _longest(extent):
    """``argmax`` over three ``(R,)`` extents: the first axis of the largest."""
    longest = np.where(extent[1] > extent[0], 1, 0)
    longest[extent[2] > np.maximum(extent[0], extent[1])] = 2
    return longest


@lru_cache(maxsize=None)
def _subtree_nodes(count):
    """Nodes of the subtree over ``count`` items (see :func:`top_node_count`)."""
    if count <= 4:
        return 1
    nodes = 1
    for half in ((count + 1) // 2, count // 2):
        for quarter in ((half + 1) // 2, half // 2):
            if quarter > 1:
                nodes += _subtree_nodes(quarter)
    return nodes
