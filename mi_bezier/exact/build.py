"""Building the exact backend's structure: flat leaves in a 4-wide box tree (numpy).

The patches are split by de Casteljau (:func:`~mi_bezier.core.subdivision.subdivide`) until
every sub-patch is flat relative to its own size. The sub-patches (leaves) sit in a 4-wide box
tree: the quadtree of the split under each patch, and a 4-wide BVH over the patches built
top-down by median splits (:func:`_top_tree`). Everything here is numpy (float64 where bounds
are computed, float32 where they are stored, always rounded outwards); the kernel that reads
the result is :mod:`mi_bezier.exact.kernel`.

Layout of the arrays of a :class:`Tree`:

- ``node_q``: one node per 64-byte line, 16 words ``(ox, oy, oz, sx | sy, sz, qlo_x, qlo_y |
  qlo_z, qhi_x, qhi_y, qhi_z | ref0..3)``: the four children's boxes quantized to 8 bits on the
  node's own grid (:func:`_quantize_nodes`) and their references. A reference with
  :data:`LEAF_BIT` is a leaf, :data:`EMPTY` an unused slot.
- ``leaf_cp``: 48 floats per leaf, ``x[16], y[16], z[16]``; ``leaf_header``: ``(u0, v0, size,
  diagonal)``; ``leaf_obb``: the padded oriented box (:func:`_leaf_obbs`, 12 floats);
  ``leaf_patch``: the patch.
- ``patch_cp``: the patches in the layout of :mod:`mi_bezier.core.patches`; ``patch_scale``:
  their :func:`~mi_bezier.core.patch.normal_scale`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from ..core import patch as patch_math
from ..core import patches
from ..core.subdivision import UV_SCALE, Hierarchy, bounds, leaf_error, subdivide

#: A leaf is accepted when its control points lie within this fraction of its bounding-box
#: diagonal of its corners' bilinear patch (about 20° of bending): Newton converges from the
#: two-triangle start, and a ray hits such a leaf at most once unless it grazes it. (0.1 is
#: 5-10 % faster but its residual tolerance, relative to the leaf size, accepted false
#: nearer roots on grazing rays: keep 0.05.)
DEFAULT_LEAF_FLATNESS = 0.05
#: Deepest subdivision level of the leaves.
DEFAULT_MAX_DEPTH = 10
#: Deepest split of a leaf, during traversal, where the ray may meet it more than once (at
#: most 8): sets the stack size.
MAX_SUB_DEPTH = 5

#: Child references: the top bit marks a leaf, ``EMPTY`` an unused slot; on the stack,
#: ``SUB_BIT`` marks a leaf entry whose sub-rectangle code sits in the parallel sub stack.
LEAF_BIT = 0x80000000
SUB_BIT = 0x40000000
LEAF_MASK = 0x3FFFFFFF
EMPTY = 0xFFFFFFFF

#: The arrays of a :class:`Tree` that the kernel reads (uploaded per backend).
DEVICE_ARRAYS = ("node_q", "leaf_header", "leaf_obb", "leaf_patch", "patch_cp",
                 "patch_scale")


@dataclass
class Tree:
    """The exact backend's structure, as numpy arrays (see the module docstring).

    Attributes:
        hierarchy: the subdivision the leaves come from.
        root: index of the root node.
        stack_size: entries of the per-lane traversal stack.
    """

    hierarchy: Hierarchy = field(repr=False)
    node_q: np.ndarray = field(repr=False)
    leaf_header: np.ndarray = field(repr=False)
    leaf_obb: np.ndarray = field(repr=False)
    leaf_patch: np.ndarray = field(repr=False)
    patch_cp: np.ndarray = field(repr=False)
    patch_scale: np.ndarray = field(repr=False)
    root: int = 0
    stack_size: int = 0
    leaf_flatness: float = DEFAULT_LEAF_FLATNESS

    @property
    def leaf_count(self) -> int:
        return int(self.leaf_patch.shape[0])

    @property
    def node_count(self) -> int:
        return int(self.node_q.shape[0] // 16)

    @property
    def memory_bytes(self) -> int:
        """Bytes of the arrays the kernel reads."""
        return int(sum(getattr(self, k).nbytes for k in DEVICE_ARRAYS))


def leaf_test(leaf_flatness):
    """Leaf when :func:`~mi_bezier.core.subdivision.leaf_error` is below ``leaf_flatness``
    times the node's diagonal."""
    def test(P, depth):
        lo, hi = bounds(P)
        diag = dr.norm(hi - lo)
        error = leaf_error(P) / dr.maximum(diag, 1e-300)
        return (error <= leaf_flatness) | (diag == 0.0), error
    return test


def _pad_boxes(lo, hi):
    """float32 boxes that contain the float64 ones, widened by a few ulps."""
    scale = np.maximum(np.abs(lo), np.abs(hi)).max(axis=-1, keepdims=True)
    pad = 1e-6 * np.maximum(scale, (hi - lo).max(axis=-1, keepdims=True)) + 1e-30
    lo32 = np.nextafter((lo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((hi + pad).astype(np.float32), np.float32(np.inf))
    return lo32, hi32


def build_tree(control_points, leaf_flatness: float = DEFAULT_LEAF_FLATNESS,
               max_depth: int = DEFAULT_MAX_DEPTH) -> Tree:
    """Subdivide the patches into flat leaves and lay them out in a 4-wide box tree.

    Args:
        control_points: ``(N, 4, 4, 3)`` float64 world-space control points.
        leaf_flatness: the leaf criterion, see :data:`DEFAULT_LEAF_FLATNESS`.
        max_depth: deepest subdivision level.

    Returns:
        The :class:`Tree`.
    """
    cp = patches.validate(control_points)
    h = subdivide(cp, leaf_test(leaf_flatness), max_depth, keep_control_points=True)
    return Tree(hierarchy=h, leaf_flatness=float(leaf_flatness), **_flatten(cp, h))


def _flatten(cp, h):
    """Flatten the quadtrees and a 4-wide BVH over the patches into numpy arrays."""
    N = cp.shape[0]
    K = h.node_count
    leaves = np.flatnonzero(h.is_leaf)
    inner = np.flatnonzero(~h.is_leaf)
    if leaves.size > LEAF_MASK or inner.size + N > LEAF_MASK:
        raise ValueError("too many sub-patches for the 30-bit node references")
    leaf_id = np.full(K, -1, np.int64)
    leaf_id[leaves] = np.arange(leaves.size)
    inner_id = np.full(K, -1, np.int64)
    inner_id[inner] = np.arange(inner.size)
    ref = np.where(h.is_leaf, leaf_id | LEAF_BIT, inner_id).astype(np.uint64)
    lo32, hi32 = _pad_boxes(h.bbox_min, h.bbox_max)

    # ---- Quadtree nodes: the four children of every inner hierarchy node ----
    children = h.first_child[inner][:, None] + np.arange(4)[None, :]          # (I, 4)
    boxes = [np.stack([lo32[children][..., c] for c in range(3)]
                      + [hi32[children][..., c] for c in range(3)], axis=1)]  # (I, 6, 4)
    refs = [ref[children]]
    depth_below = np.zeros(K, np.int64)        # levels of inner nodes on the way to a leaf
    for d in range(int(h.depth.max()) - 1, -1, -1):
        nodes = inner[h.depth[inner] == d]
        ch = h.first_child[nodes][:, None] + np.arange(4)
        depth_below[nodes] = 1 + depth_below[ch].max(axis=1)

    # ---- Top level: a 4-wide tree over the patch roots, split top-down at medians ----
    roots = np.arange(N)
    top_box, top_ref, top_levels = _top_tree(ref[roots], lo32[roots], hi32[roots],
                                             h.bbox_min[roots], h.bbox_max[roots], inner.size)
    boxes.append(top_box)
    refs.append(top_ref)
    root = inner.size                                   # the first node of the top tree
    node_box = np.concatenate(boxes).astype(np.float32)                       # (M, 6, 4)
    node_ref = np.concatenate(refs).astype(np.uint32)                         # (M, 4)
    # Nearest-first pushes at most three entries per level.
    levels = top_levels + int(depth_below[:N].max()) + 1
    stack_size = 3 * levels + 4 * MAX_SUB_DEPTH + 4

    # ---- Leaves: control points in float32 (x[16], y[16], z[16]) and parameter rectangle ----
    size = (UV_SCALE >> h.depth[leaves].astype(np.int64)) / UV_SCALE
    diag = np.linalg.norm(h.bbox_max[leaves] - h.bbox_min[leaves], axis=1)
    header = np.stack([h.uv_min[leaves, 0] / UV_SCALE, h.uv_min[leaves, 1] / UV_SCALE, size,
                       diag], axis=1)
    leaf_obb = _leaf_obbs(h.control_points[leaves].reshape(-1, 16, 3), diag)
    return dict(
        node_q=_quantize_nodes(node_box, node_ref),
        leaf_header=np.ascontiguousarray(header.astype(np.float32).reshape(-1)),
        leaf_obb=leaf_obb,
        leaf_patch=h.patch_index[leaves].astype(np.uint32),
        patch_cp=patches.flat_buffer(cp),
        patch_scale=patch_math.normal_scale(cp).astype(np.float32),
        root=int(root), stack_size=int(stack_size))


def _top_tree(item_ref, item_lo, item_hi, box_min, box_max, first_id):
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
    axis = np.argmax(np.maximum.reduceat(points, offsets) - np.minimum.reduceat(points, offsets),
                     axis=1)
    member = np.repeat(np.arange(start.size), count)
    key = points[np.arange(position.size), axis[member]]
    ranked = np.lexsort((key, member))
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


def _quantize_nodes(node_box, node_ref):
    """Nodes as 16 words (one 64-byte line): ``(ox, oy, oz, sx | sy, sz, qlo_x, qlo_y |
    qlo_z, qhi_x, qhi_y, qhi_z | ref0..3)``; child ``c``'s bound along axis ``k`` is
    ``fma(q_k >> 8c & 255, s_k, o_k)`` in float32. The codes are chosen, and checked against
    that float32 decode (with a spare ulp), so that every decoded box contains the float32
    box it replaces: the slab test stays conservative."""
    M = node_box.shape[0]
    lo, hi = node_box[:, 0:3, :].astype(np.float32), node_box[:, 3:6, :].astype(np.float32)
    valid = (node_ref != EMPTY)[:, None, :] & np.isfinite(lo) & np.isfinite(hi)   # (M,3,4)
    big = np.float32(np.finfo(np.float32).max)
    org = np.where(valid, lo, big).min(axis=2)                                # (M, 3)
    top = np.where(valid, hi, -big).max(axis=2)
    org = np.where(org <= top, org, 0.0).astype(np.float32)
    top = np.where(org <= top, top, org).astype(np.float32)
    ext = top.astype(np.float64) - org.astype(np.float64)
    scl = np.nextafter((ext / 253.0).astype(np.float32), np.float32(np.inf))
    # A code step below one ulp (a node thin along an axis, away from the origin) could not
    # carry the spare ulp the check below asks for: steps are at least an ulp of the bounds.
    scl = np.maximum(scl, np.spacing(np.maximum(np.abs(org), np.abs(top))))
    scl = np.maximum(scl, np.float32(1e-30))

    def decode(q):
        return (org[:, :, None].astype(np.float64)
                + q.astype(np.float64) * scl[:, :, None].astype(np.float64)).astype(np.float32)

    lo_t = np.where(valid, lo, org[:, :, None])
    hi_t = np.where(valid, hi, org[:, :, None])
    o64, s64 = org[:, :, None].astype(np.float64), scl[:, :, None].astype(np.float64)
    q_lo = np.clip(np.floor((lo_t - o64) / s64), 0, 255).astype(np.int64)
    q_hi = np.clip(np.ceil((hi_t - o64) / s64), 0, 255).astype(np.int64)
    for _ in range(8):
        bad = np.nextafter(decode(q_lo), np.float32(np.inf)) > lo_t
        q_lo = np.where(bad & (q_lo > 0), q_lo - 1, q_lo)
        bad = np.nextafter(decode(q_hi), np.float32(-np.inf)) < hi_t
        q_hi = np.where(bad & (q_hi < 255), q_hi + 1, q_hi)
    ok_lo = (q_lo == 0) | ~(np.nextafter(decode(q_lo), np.float32(np.inf)) > lo_t)
    ok_hi = ~(np.nextafter(decode(q_hi), np.float32(-np.inf)) < hi_t)
    if not (ok_lo.all() and ok_hi.all() and (decode(np.zeros_like(q_lo)) <= lo_t).all()):
        raise ValueError("node quantization failed")
    shift = (8 * np.arange(4, dtype=np.uint64))[None, None, :]
    pack_lo = (q_lo.astype(np.uint64) << shift).sum(axis=2).astype(np.uint32)  # (M, 3)
    pack_hi = (q_hi.astype(np.uint64) << shift).sum(axis=2).astype(np.uint32)
    out = np.zeros((M, 16), np.uint32)
    out[:, 0:3] = org.view(np.uint32)
    out[:, 3:6] = scl.view(np.uint32)
    out[:, 6:9] = pack_lo
    out[:, 9:12] = pack_hi
    out[:, 12:16] = node_ref
    return np.ascontiguousarray(out.reshape(-1))


def _leaf_obbs(pts, diag):
    """Oriented boxes of the leaves' control points (float64 in, padded float32 out).

    Axes: the normal of the corners' mean ``u`` and ``v`` directions, the ``u`` direction, and
    their cross product (the world axes where those degenerate). Each row ``k < 3`` holds the
    unit axis and the low bound along it; row 3 the three high bounds. The bounds are widened
    by more than the leaf's root acceptance (residual tolerance, border margin), so the cull
    drops no leaf where a root would be accepted; see :func:`_obb_keep`."""
    e_u = (pts[:, 12] - pts[:, 0]) + (pts[:, 15] - pts[:, 3])
    e_v = (pts[:, 3] - pts[:, 0]) + (pts[:, 15] - pts[:, 12])
    n = np.cross(e_u, e_v)
    ln, lu = np.linalg.norm(n, axis=1), np.linalg.norm(e_u, axis=1)
    ok = (ln > 1e-9 * np.maximum(diag, 1e-300) ** 2) & (lu > 0.0)
    a3 = np.where(ok[:, None], n / np.where(ok, ln, 1.0)[:, None], [0.0, 0.0, 1.0])
    a1 = np.where(ok[:, None], e_u / np.where(ok, lu, 1.0)[:, None], [1.0, 0.0, 0.0])
    a2 = np.cross(a3, a1)
    axes = np.stack([a1, a2, a3], axis=1)                            # (L, 3, 3)
    proj = np.einsum("lmc,lkc->lmk", pts, axes)                      # (L, 16, 3)
    lo, hi = proj.min(1), proj.max(1)
    scale = np.abs(pts).max(axis=(1, 2))
    pad = (1e-3 * diag + 1e-5 * scale)[:, None]
    lo32 = np.nextafter((lo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((hi + pad).astype(np.float32), np.float32(np.inf))
    out = np.zeros((pts.shape[0], 3, 4), np.float32)
    out[:, :2, :3] = axes[:, :2]
    out[:, :2, 3] = lo32[:, :2]
    out[:, 2] = np.stack([hi32[:, 0], hi32[:, 1], lo32[:, 2], hi32[:, 2]], axis=1)
    return np.ascontiguousarray(out.reshape(-1))
