"""De Casteljau subdivision of bicubic patches into a quadtree of sub-patches.

Each patch is split at ``u = v = 1/2`` into four sub-patches, level by level, until a leaf test
accepts a sub-patch. All sub-patches of a level are processed by one vectorized Dr.Jit kernel
(float64, on the LLVM backend when available): there is no Python loop over patches. The
resulting :class:`Hierarchy` keeps every node — its patch, parameter rectangle, bounding box and
children — so the mesh backend can triangulate its leaves and the exact backend can traverse it.

Parameter rectangles are stored as integers on a dyadic grid of ``2**UV_BITS`` steps, so every
corner of every node is exact and can be compared and hashed without rounding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from . import patches
from .patch import split_curve

#: Parameter rectangles are integers in ``[0, 2**UV_BITS]``.
UV_BITS = 20
UV_SCALE = 1 << UV_BITS
#: Deepest level a node may have; one bit is left over for the centre of the finest leaves.
MAX_DEPTH = UV_BITS - 2
#: Refuse to build levels wider than this (a tolerance far too small for the model).
MAX_LEVEL_NODES = 1 << 24


@dataclass
class Hierarchy:
    """The subdivision quadtree of a set of patches, all levels concatenated breadth first.

    The roots (level 0) are the patches themselves, node ``k`` being patch ``k``. The four
    children of an inner node are contiguous, starting at ``first_child``; child ``c = 2 s + t``
    covers the ``s``-th half in ``u`` and the ``t``-th half in ``v``.

    Attributes:
        patch_index: ``(K,)`` int32, the patch each node belongs to.
        depth: ``(K,)`` int32, the level of each node.
        uv_min: ``(K, 2)`` int64, lower parameter corner ``(u0, v0)`` in units of ``1/UV_SCALE``;
            the node's side is ``UV_SCALE >> depth``.
        bbox_min, bbox_max: ``(K, 3)`` float64, bounding box of the node's control points
            (by the convex-hull property it contains the sub-patch).
        is_leaf: ``(K,)`` bool.
        first_child: ``(K,)`` int64, index of the first child, ``-1`` for leaves.
        error: ``(K,)`` float64, the leaf test's error measure of each node.
        level_offsets: ``(L + 1,)`` int64, nodes of level ``d`` are
            ``level_offsets[d]:level_offsets[d + 1]``.
        control_points: ``(K, 4, 4, 3)`` float64 control points of every node when the
            hierarchy was built with ``keep_control_points=True``, else ``None``.
    """

    patch_index: np.ndarray
    depth: np.ndarray
    uv_min: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    is_leaf: np.ndarray
    first_child: np.ndarray
    error: np.ndarray
    level_offsets: np.ndarray
    control_points: np.ndarray | None = field(default=None, repr=False)

    @property
    def node_count(self) -> int:
        return int(self.patch_index.shape[0])

    @property
    def leaves(self) -> np.ndarray:
        """Indices of the leaf nodes."""
        return np.flatnonzero(self.is_leaf)

    def uv_rect(self, nodes=None) -> np.ndarray:
        """Parameter rectangles ``(u0, v0, u1, v1)`` as float64, shape ``(len(nodes), 4)``."""
        nodes = slice(None) if nodes is None else nodes
        lo = self.uv_min[nodes]
        size = (UV_SCALE >> self.depth[nodes].astype(np.int64))[:, None]
        return np.concatenate([lo, lo + size], axis=1) / UV_SCALE


def array_module():
    """The Dr.Jit backend module used for building: ``drjit.llvm`` if available, else CUDA."""
    if dr.has_backend(dr.JitBackend.LLVM):
        import drjit.llvm as backend
    else:
        import drjit.cuda as backend
    return backend


def subdivide(control_points, leaf_test, max_depth: int = MAX_DEPTH,
              keep_control_points: bool = False) -> Hierarchy:
    """Split patches by de Casteljau until ``leaf_test`` accepts every sub-patch.

    Args:
        control_points: ``(N, 4, 4, 3)`` array-like of float64 control points.
        leaf_test: callable ``leaf_test(P, depth) -> (leaf, error)`` taking the 16 control points
            ``P[4*i + j]`` of all sub-patches of one level (Dr.Jit ``Array3f64``, one lane per
            sub-patch) and the level, returning a Dr.Jit mask and a float64 error measure.
            Nodes at ``max_depth`` become leaves whatever it says.
        max_depth: deepest level, at most :data:`MAX_DEPTH`.
        keep_control_points: store every node's control points in the result.

    Returns:
        The :class:`Hierarchy` of all nodes.
    """
    backend = array_module()
    Float, Array3, UInt32 = backend.Float64, backend.Array3f64, backend.UInt32
    cp = patches.validate(control_points)
    max_depth = min(int(max_depth), MAX_DEPTH)

    flat = cp.reshape(-1, 16, 3)
    P = [Array3(*(Float(flat[:, k, c]) for c in range(3))) for k in range(16)]
    patch = np.arange(cp.shape[0], dtype=np.int64)
    uv = np.zeros((cp.shape[0], 2), dtype=np.int64)

    levels = []
    depth = 0
    while True:
        leaf, error = leaf_test(P, depth)
        leaf = leaf | (depth >= max_depth)
        lo, hi = bounds(P)
        dr.eval(leaf, error, lo, hi)
        record = dict(patch_index=patch, uv_min=uv, is_leaf=leaf.numpy().astype(bool),
                      error=error.numpy(), bbox_min=lo.numpy().T, bbox_max=hi.numpy().T)
        if keep_control_points:
            record["control_points"] = np.stack(
                [p.numpy().T for p in P], axis=1).reshape(-1, 4, 4, 3)
        record["depth"] = np.full(patch.shape[0], depth, dtype=np.int32)
        levels.append(record)

        inner = np.flatnonzero(~record["is_leaf"])
        if inner.size == 0:
            break
        if 4 * inner.size > MAX_LEVEL_NODES:
            raise ValueError(
                f"subdivision level {depth + 1} would hold {4 * inner.size} sub-patches; the "
                "requested tolerance is far too small for this model")
        P = _split(P, UInt32(inner.astype(np.uint32)), backend)
        half = UV_SCALE >> (depth + 1)
        child = np.arange(4 * inner.size)
        parent = inner[child >> 2]
        patch = patch[parent]
        uv = uv[parent] + half * np.stack([(child >> 1) & 1, child & 1], axis=1)
        depth += 1

    return _concatenate(levels)


def bounds(P):
    """Componentwise bounding box ``(lo, hi)`` of the 16 control points (it contains the
    sub-patch, by the convex-hull property)."""
    lo, hi = P[0], P[0]
    for p in P[1:]:
        lo, hi = dr.minimum(lo, p), dr.maximum(hi, p)
    return lo, hi


def _split(P, inner, backend):
    """Control points of the four children of the nodes ``inner`` (width ``4 * len(inner)``)."""
    Array3, UInt32 = backend.Array3f64, backend.UInt32
    child = dr.arange(UInt32, 4 * dr.width(inner))
    parent = dr.gather(UInt32, inner, child >> 2)
    s, t = ((child >> 1) & 1) == 1, (child & 1) == 1
    Q = [dr.gather(Array3, p, parent) for p in P]

    # ---- Split along u (over the rows i) ----
    rows = [None] * 16
    for j in range(4):
        left, right = split_curve(*(Q[4 * i + j] for i in range(4)))
        for i in range(4):
            rows[4 * i + j] = dr.select(s, right[i], left[i])
    # ---- Split along v (over the columns j) ----
    out = [None] * 16
    for i in range(4):
        left, right = split_curve(*rows[4 * i:4 * i + 4])
        for j in range(4):
            out[4 * i + j] = dr.select(t, right[j], left[j])
    dr.eval(out)
    return out


def _concatenate(levels) -> Hierarchy:
    """Join per-level records into one :class:`Hierarchy` with child links."""
    counts = np.array([lv["patch_index"].shape[0] for lv in levels], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    first_child = []
    for d, lv in enumerate(levels):
        fc = np.full(counts[d], -1, dtype=np.int64)
        inner = ~lv["is_leaf"]
        fc[inner] = offsets[d + 1] + 4 * np.arange(int(inner.sum()))
        first_child.append(fc)

    def cat(key):
        return np.concatenate([lv[key] for lv in levels])

    return Hierarchy(
        patch_index=cat("patch_index").astype(np.int32), depth=cat("depth"),
        uv_min=cat("uv_min"), bbox_min=cat("bbox_min"), bbox_max=cat("bbox_max"),
        is_leaf=cat("is_leaf"), first_child=np.concatenate(first_child), error=cat("error"),
        level_offsets=offsets,
        control_points=cat("control_points") if "control_points" in levels[0] else None)


def flatness(P):
    """Certified distance bound between a patch and the bilinear patch through its corners.

    By the convex-hull property, ``|S(u, v) - L(u, v)| <= max_ij |P_ij - L(i/3, j/3)|``, where
    ``L`` is the bilinear interpolant of the four corners (``L`` is itself a bicubic patch with
    control points ``L(i/3, j/3)``).

    Args:
        P: 16 control points ``P[4*i + j]`` (Dr.Jit three-vectors).

    Returns:
        ``(distance, twist)``: the bound above, and ``|P00 - P30 - P03 + P33|``, the norm of the
        bilinear patch's twist vector (its deviation from its two triangles is ``twist / 4``).
    """
    P00, P30, P03, P33 = P[0], P[12], P[3], P[15]
    distance = None
    for i in range(4):
        a = i / 3.0
        for j in range(4):
            b = j / 3.0
            L = (P00 * (1 - a) + P30 * a) * (1 - b) + (P03 * (1 - a) + P33 * a) * b
            d = dr.norm(P[4 * i + j] - L)
            distance = d if distance is None else dr.maximum(distance, d)
    twist = dr.norm(P00 - P30 - P03 + P33)
    return distance, twist


def leaf_error(P):
    """Certified distance bound between a sub-patch and its two corner triangles.

    ``flatness + twist / 4`` (see :func:`flatness`): the surface lies within ``flatness`` of the
    bilinear patch through its corners, which lies within ``twist / 4`` of the two triangles
    split along a diagonal. Both backends' leaf tests are built on this one bound.

    Args:
        P: 16 control points ``P[4*i + j]`` (Dr.Jit three-vectors).

    Returns:
        Dr.Jit float, in the units of the control points.
    """
    distance, twist = flatness(P)
    return distance + 0.25 * twist
