"""The top level of the exact backend's tree: a 4-wide BVH over the patches' root boxes.

The tree is built top-down, a level at a time, vectorized over the level's nodes (numpy).
Each node's items are split in two, and each half in two again: four children per node, which
are items (a single one), nodes of the next level, or empty. A node of at most four items takes
them directly. A split cuts the items' order along the longest axis of their centres, at the
cut of least surface area cost (:func:`_sah_splits`), so that a large patch (a floor, a
backdrop) is not grouped with small ones, whose boxes every ray near it would then enter.
Below the depth of a balanced tree plus :data:`SAH_EXTRA_LEVELS`, the cut is at the median
(:func:`_median_splits`), which bounds the depth.

Nothing is sorted per level: the items are sorted once along each of the three axes (three
permutations), and every split keeps the three permutations grouped by range (every range's
items are a contiguous slice of each, still sorted along that axis). A range's candidate cuts
along an axis are then positions in its slice, and a split is applied to the three
permutations by one stable partition of each (:func:`_split`: the positions of the left and
of the right items, in order, by ``flatnonzero``; no float sort). The nodes' boxes are unions
of their children's, computed bottom-up once the structure is known.

Cuts are priced rather than taken at the median or along a space-filling curve: a curve's
jumps make loose boxes, and a median split groups a large patch with small ones, whose boxes
every ray near the large one would then enter.
"""

from __future__ import annotations

import numpy as np

from .layout import EMPTY


#: Levels of surface area splits beyond the depth of a balanced tree (``ceil(log4 N)``);
#: deeper levels split at the median, which bounds the depth (and the traversal stack).
SAH_EXTRA_LEVELS = 6
#: Chunks of a range's items in one axis' order between the cuts a surface area split prices
#: (see :func:`sah_cuts`).
SAH_BINS = 16
#: Ranges of at most this many items price every cut.
SAH_ALL_CUTS = 64

#: A box of six float32 (``lo``, ``-hi``) as one numpy record.
_RECORD = np.dtype((np.void, 24))


def top_tree(item_ref, item_lo, item_hi, box_min, box_max, first_id):
    """A 4-wide tree over items (the patches' roots), built top-down, vectorized per level.

    Each node's items are cut in two along the longest axis of their centres (the first axis
    of the largest extent), at the cut of least surface area cost (:func:`_sah_splits`;
    from level ``ceil(log4 N) + SAH_EXTRA_LEVELS`` on at the median, the first
    ``ceil(n / 2)`` items going left), and each half again; the four parts are the children.
    A part of one item is that item, one of more items a node of the next level, an empty
    part an :data:`~mi_bezier.exact.layout.EMPTY` slot. A node of at most four items takes them
    directly: on the last level in their order of two median splits, in its first slots;
    beside larger nodes of its level, in the slots of two median halvings (two items: slots 0
    and 2). Node ids are breadth-first from ``first_id`` (the root), each level's nodes
    numbered node by node, child by child.

    Ties: items with equal centres along a cut's axis are ordered by their index in the
    input (the three axis orders come from one stable sort each, and every split keeps them
    stable), so of equal centres the lower indices go left.

    Args:
        item_ref: ``(N,)`` references of the items (stored as they are, as uint64).
        item_lo, item_hi: ``(N, 3)`` float32 boxes of the items (stored as they are).
        box_min, box_max: ``(N, 3)`` float64 boxes (their centres order the cuts, their
            areas price them; finite).
        first_id: id of the root node.

    Returns:
        ``(boxes (M, 6, 4) float32, refs (M, 4) uint64, levels)``: per node, its children's
        boxes (rows: low x, y, z, then high x, y, z; empty slots ``+inf`` / ``-inf``) and
        references, ``M`` nodes in id order (at most ``max(1, N - 1)``: every node but a
        root of fewer than two items has two children or more), and the number of levels.
    """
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
    # The items' boxes scaled into [0, 1] (one scale for all axes, which keeps the areas'
    # ratios), as (lo, -hi) rows of float32, for the surface area splits.
    unit_box = np.empty((N, 6), np.float32)
    if N:
        low = box_min.min(axis=0)
        size = float(np.max(box_max.max(axis=0) - low))
        size = size if size > 0.0 else 1.0
        unit_box[:, :3] = np.clip((box_min - low) / size, 0.0, 1.0)
        unit_box[:, 3:] = -np.clip((box_max - low) / size, 0.0, 1.0)
    sah_levels = int(np.ceil(np.log2(max(N, 1)) / 2.0)) + SAH_EXTRA_LEVELS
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
        for smallest in (4, 2):       # a node of at most 4 items takes them: halves, then 1s
            if len(level_nodes) < sah_levels:
                axis, left = _sah_splits(perms, unit_box, n, part_start, part_count, centre,
                                         smallest)
            else:
                axis, left = _median_splits(perms, part_start, part_count, centre)
            part_start, part_count = _split(perms, spare, n, part_start, part_count, axis,
                                            left, scratch)
            perms, spare = spare, perms
        # The parts come all first halves, then all second halves: quarter ``2 a + b`` of
        # node ``s`` is part ``(b * 2 + a) * S + s``.
        child_start = part_start.reshape(2, 2, S).transpose(2, 1, 0).reshape(-1)
        child_count = part_count.reshape(2, 2, S).transpose(2, 1, 0).reshape(-1)
        # (A node of at most 4 items here, beside larger ones, is halved twice at the median:
        # it gets them as its quarters.)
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
        records = _records(slots)
        records[level_single[level]] = _records(np.take(item_box, level_items[level], axis=0))
        if below is not None:
            v = below.reshape(-1, 4, 6)
            union = np.minimum(np.minimum(v[:, 0], v[:, 1]), np.minimum(v[:, 2], v[:, 3]))
            records[level_nodes[level][1]] = _records(union)
        boxes[offsets[level]:offsets[level + 1]] = slots.reshape(-1, 4, 6).transpose(0, 2, 1)
        below = slots
    np.negative(boxes[:, 3:], out=boxes[:, 3:])
    return boxes, np.concatenate(refs), len(refs)


def _split(perms, out, n, start, count, axis, left, scratch):
    """One round of splits of the ranges ``[start, start + count)`` of ``perms``: range ``r``
    sends the first ``left[r]`` of its items along axis ``axis[r]`` left.

    Args:
        perms: ``(3, N)`` item indices, the first ``n`` columns in use: the ranges, contiguous
            and in order, cover ``[0, n)``; inside a range, row ``k`` is sorted along axis
            ``k``.
        out: ``(3, N)`` buffer that receives the split permutations.
        n: the columns in use.
        start, count: ``(R,)`` the ranges.
        axis, left: ``(R,)`` each range's split (:func:`_median_splits`, :func:`_sah_splits`).
        scratch: ``(3, N)`` bool buffer.

    Returns:
        ``(start, count)``: the ``2 R`` parts, in their order in ``out``: the left parts of
        all ranges, range by range, then the right parts, every part in its former order (so
        still sorted along every axis).
    """
    N = perms.shape[1]
    right = count - left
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


def _median_splits(perms, start, count, centre):
    """The median split of each range: ``(axis, left)``, the axis of the largest extent of
    the centres (last minus first of each axis' slice) and ``ceil(count / 2)``."""
    axis = np.zeros(start.size, np.int64)
    split = np.flatnonzero(count > 1)
    if split.size:
        first, last = start[split], start[split] + count[split] - 1
        extent = [centre[k].take(perms[k].take(last)) - centre[k].take(perms[k].take(first))
                  for k in range(3)]
        axis[split] = _longest(extent)
    return axis, (count + 1) // 2


def sah_cuts(count):
    """The cuts :func:`_sah_splits` prices for a range of ``count`` items, as the numbers of
    items that go left: every cut (``1 .. count - 1``) for at most :data:`SAH_ALL_CUTS` items,
    else ``1`` and ``count - 1`` (a single item at either end, such as a large patch whose
    centre lies outside the others') and ``floor(i count / SAH_BINS)`` for
    ``0 < i < SAH_BINS``, sorted, without repeats.

    Args:
        count: ``(R,)`` int64 counts (``>= 2``).

    Returns:
        ``(range, left)``: int64 arrays, the candidates of all ranges, range by range.
    """
    count = np.asarray(count, np.int64)
    # Every cut: 1 .. count - 1; binned: 1, the bins' cuts, count - 1 (already ascending, as
    # count > SAH_ALL_CUTS >= SAH_BINS), repeats dropped.
    every = count <= SAH_ALL_CUTS
    width = max(SAH_ALL_CUTS - 1, SAH_BINS + 1)
    left = np.broadcast_to(np.arange(1, width + 1), (count.size, width)).copy()
    big = np.flatnonzero(~every)
    if big.size:
        c = count[big, None]
        binned = np.concatenate([np.ones_like(c), np.arange(1, SAH_BINS) * c // SAH_BINS,
                                 c - 1], axis=1)
        left[big, :SAH_BINS + 1] = binned
        left[big, SAH_BINS + 1:] = 0
    keep = (left > 0) & (left < count[:, None])
    keep[:, 1:] &= left[:, 1:] != left[:, :-1]
    rows = np.broadcast_to(np.arange(count.size)[:, None], left.shape)
    return rows[keep], left[keep]


def _sah_splits(perms, unit_box, n, start, count, centre, smallest):
    """The cut of least surface area cost of each range of more than ``smallest`` items, along
    the longest axis of its centres (the others: :func:`_median_splits`): ``(axis, left)``.

    The cuts priced are those of :func:`sah_cuts`, of the range's items in their order along
    the axis; a cut's cost is ``area(left box) * left items + area(right box) * right items``
    (every item costs the same). Of costs equal up to ``1e-5`` (relative; float32 boxes) the
    cut nearest the middle wins, then the one of fewer items left, so that identical items
    still halve. The items between two candidate cuts form a chunk (every item one where all
    cuts are priced), the chunks' boxes come from one ``reduceat``, and the boxes left and
    right of every cut from running unions over the chunks, laid out chunk by chunk (each
    chunk index a ``(ranges, 6)`` block, padded with empty boxes).

    Args:
        perms, n, start, count: as :func:`_split`.
        unit_box: ``(N, 6)`` float32 item boxes ``(lo, -hi)``, scaled into ``[0, 1]``
            (``[-1, 0]`` for ``-hi``).
        centre: ``(3, N)`` float64 centres.
        smallest: ranges of at most this many items are not searched.
    """
    axis, left = _median_splits(perms, start, count, centre)
    big = np.flatnonzero(count > smallest)
    if not big.size:
        return axis, left
    # The items' boxes in the order of their range's axis (the longest of its centres).
    ranges = np.flatnonzero(count > 0)
    along = np.repeat(axis[ranges], count[ranges])
    items = perms.reshape(-1).take(along * perms.shape[1] + np.arange(n))
    item_box = np.empty((n + 1, 6), np.float32)
    np.take(_records(unit_box), items, out=_records(item_box[:n]))
    item_box[n] = np.inf                                         # the padding's empty box
    b_count = count[big]
    if b_count.max() <= SAH_ALL_CUTS:
        # Every cut is a candidate: the chunks are the items. Ranges of similar sizes are
        # priced together, so that the rows are padded little.
        bucket = np.ceil(np.log2(b_count)).astype(np.int64)
        for size in np.unique(bucket):
            rows = np.flatnonzero(bucket == size)
            width = int(b_count[rows].max())
            rank = np.arange(width)[:, None]
            slot = np.where(rank < b_count[rows], start[big[rows]] + rank, n)
            n_left = np.where(rank[:-1] < b_count[rows] - 1, rank[:-1] + 1, 0)
            left[big[rows]] = _cheapest_cut(item_box, slot, n_left, b_count[rows])
        return axis, left
    row, cut = sah_cuts(b_count)                      # row: index into big
    # Chunks: every non-empty range from its start, the searched ones from each cut too.
    first = np.searchsorted(big[row], ranges)
    chunk_at = np.insert(cut, first, 0)                          # chunk start in its range
    offsets = start[np.insert(big[row], first, ranges)] + chunk_at
    # The searched ranges' chunks: chunk j of big range b at [j, b].
    mine = np.insert(np.ones(cut.size, bool), first, np.isin(ranges, big, assume_unique=True))
    b_row = np.insert(row, first, np.searchsorted(big, ranges))[mine]
    per_row = np.bincount(b_row, minlength=big.size)
    col = np.arange(b_row.size) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    width = int(per_row.max())
    # Where each row's chunks are in the reduceat's output (padding: the empty box after it),
    # chunk-major: the rows' chunks j are one contiguous (rows, 6) block.
    slot = np.full((width, big.size), mine.size, np.int64)
    slot[col, b_row] = np.flatnonzero(mine)
    # Cut after chunk j: the items of chunks 0..j go left (chunk j + 1's start).
    n_left = np.zeros((width, big.size), np.int64)
    n_left[col, b_row] = chunk_at[mine]
    chunk = np.empty((mine.size + 1, 6), np.float32)
    chunk[-1] = np.inf
    np.minimum.reduceat(item_box[:n], offsets, axis=0, out=chunk[:-1])
    left[big] = _cheapest_cut(chunk, slot, n_left[1:], b_count)
    return axis, left


def _cheapest_cut(chunk, slot, n_left, total):
    """The cheapest cut of each of ``R`` ranges (see :func:`_sah_splits`): its items left.

    Args:
        chunk: ``(C + 1, 6)`` float32 boxes ``(lo, -hi)`` of the chunks, the last one empty.
        slot: ``(W, R)`` each range's chunks in order (padding: ``C``).
        n_left: ``(W - 1, R)`` items left of the cut after each chunk (0: no cut there).
        total: ``(R,)`` items of each range.
    """
    width, ranges = slot.shape
    is_cut = n_left > 0
    total = total[None, :]
    gap = np.abs(2 * n_left - total)
    # Bound-major (6, chunks, ranges): every operation below runs over contiguous planes.
    grid = np.ascontiguousarray(
        _records(chunk).take(slot).view(np.float32).reshape(width, ranges, 6)
        .transpose(2, 0, 1))
    # Running unions along the chunks, left to right and right to left.
    prefix, suffix = grid, grid.copy()
    for j in range(1, width):
        np.minimum(prefix[:, j - 1], prefix[:, j], out=prefix[:, j])
        np.minimum(suffix[:, width - j], suffix[:, width - j - 1], out=suffix[:, width - j - 1])
    with np.errstate(invalid="ignore"):                      # inf - inf on padding
        cost = _half_area(prefix[:, :-1]) * n_left.astype(np.float32)
        cost += _half_area(suffix[:, 1:]) * (total - n_left).astype(np.float32)
    cost[~is_cut] = np.inf
    low = cost.min(axis=0)
    tied = np.where(cost <= low * (1.0 + 1e-5), gap, np.iinfo(np.int64).max)
    best = tied.argmin(axis=0)                       # nearest the middle, then fewest left
    return n_left[best, np.arange(ranges)]


def _records(rows):
    """``(M, 6)`` float32 rows as ``M`` 24-byte records (a view)."""
    return rows.view(_RECORD).reshape(-1)


def _half_area(box):
    """Half the surface area of boxes ``(lo, -hi)`` stacked bound-major ``(6, ...)``."""
    extent = box[3:] + box[:3]               # -(hi - lo)
    return extent[0] * extent[1] + extent[1] * extent[2] + extent[2] * extent[0]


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
