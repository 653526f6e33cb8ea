"""Building the exact backend's structure: flat leaves in a 4-wide box tree (numpy).

The patches are split by de Casteljau until every sub-patch is flat relative to its own size;
only the leaves are kept (:func:`~mi_bezier.core.subdivision.subdivide_leaves`, depth first
in bounded batches). The sub-patches (leaves) sit in a 4-wide box tree: the quadtree of the
split under each patch, rebuilt bottom-up from the leaves' ``(patch, u, v, depth)`` codes with
every box the union of its children's (:func:`_build_run`; the union of the children's
control-point boxes lies inside the parent's, so no box is looser than its parent's own), and
a 4-wide BVH over the patches built top-down by median splits
(:func:`~mi_bezier.exact.top_tree.top_tree`). The
leaves' control points are recomputed by the subdivision's own chain of splits, a batch at a
time, and measured at once in one frozen kernel (:func:`_leaf_frames`). The work goes run by
run of patches (:data:`RUN_LEAVES` leaves) into preallocated arrays, so the working memory is
bounded whatever the model: the build's peak is its result, the subdivision's record of the
leaves (13 bytes a leaf) and a few hundred bytes per leaf of one run. Bounds are computed in
float64 and stored in float32, always rounded outwards; the kernel that reads the result is
:mod:`mi_bezier.exact.kernel`.

Layout of the arrays of a :class:`Tree`:

- ``node_q``: one node per 64-byte line, 16 words ``(ox, oy, oz, sx | sy, sz, qlo_x, qlo_y |
  qlo_z, qhi_x, qhi_y, qhi_z | ref0..3)``: the four children's boxes quantized to 8 bits on the
  node's own grid (:func:`_quantize_nodes`) and their references. A reference with
  :data:`LEAF_BIT` is a leaf, :data:`EMPTY` an unused slot. The quadtree nodes come first, run
  by run of patches, each patch's nodes in depth-first (preorder) order; the top tree follows,
  its root is :attr:`Tree.root`.
- ``leaf_data``: one record per leaf, :attr:`Tree.leaf_words` words (16 or 32 bytes, read as
  aligned 4-word packets). Words 0-3: the patch, the parameter square packed in one word
  (:func:`leaf_code`: depth, and the corner in units of the side), the bounding-box diagonal
  rounded up (float32; it sizes the root tolerance and the box's width steps) and the oriented
  box's three widths and in-plane angle (8 bits each). Words 4-7, only where the tree keeps
  oriented boxes (:attr:`Tree.oriented_boxes`, flat leaves): the box's normal (3 x 10 bits) and
  its three low bounds (float32). See :func:`_leaf_words` and :func:`obb_axes`. Leaves are
  ordered by patch, and inside a patch along the Z-order curve of their ``(u, v)`` (siblings
  are adjacent).
- ``patch_cp``: the patches in the layout of :mod:`mi_bezier.core.patches`; ``patch_scale``:
  their :func:`~mi_bezier.core.patch.normal_scale`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from ..core import patches
from ..core.subdivision import (UV_BITS, UV_SCALE, array_module, backend_array, child_net,
                                bounds, frozen, subdivide_leaves)
from .top_tree import top_tree

#: Leaves this flat (control points within this fraction of the leaf's bounding-box diagonal
#: of its corners' bilinear patch, about 20° of bending) are solved by Newton from the
#: two-triangle start: a ray hits such a leaf at most once unless it grazes it. The kernel
#: sizes its residual tolerance and its per-ray splitting on this leaf size.
NEWTON_FLATNESS = 0.05
#: The coarse leaf criterion (about 45° per leaf): the kernel solves such a leaf directly
#: where it can prove the root and splits it per ray where it cannot (silhouettes, folds).
#: Against ``NEWTON_FLATNESS`` leaves it keeps about 1/11 of the memory and builds about 10x
#: faster, and traces 0.73-0.86x as fast on curved models (``benchmarks/bench_exact.py``).
COARSE_FLATNESS = 0.2
#: The default (``leaf_flatness=None``) builds ``NEWTON_FLATNESS`` leaves when their tree is
#: estimated to fit in this many bytes (the speed of fine leaves where memory is no concern:
#: the teapot's fine tree is 0.7 MB), else ``COARSE_FLATNESS`` leaves (a grid of 10k tori:
#: 6.5 MB instead of 75 MB).
FINE_TREE_BUDGET = 32 << 20
#: Deepest subdivision level of the leaves.
DEFAULT_MAX_DEPTH = 10
#: Deepest leaf level a leaf record can name (:func:`leaf_code`: 4 bits of depth, 14 of each
#: corner coordinate); deeper ``max_depth`` asks are capped here.
LEAF_CODE_DEPTH = 14
#: Words of a leaf record without (``LEAF_WORDS``) and with (``LEAF_WORDS + OBB_WORDS``) an
#: oriented box.
LEAF_WORDS = 4
OBB_WORDS = 4
#: Width steps of an oriented box: its extent along an axis is ``code * diagonal / OBB_STEPS``
#: (codes up to 255: the extent is at most the rounded-up diagonal times the axis' length,
#: which the 10-bit normal leaves within 0.4 % of 1).
OBB_STEPS = 252.0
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
DEVICE_ARRAYS = ("node_q", "leaf_data", "patch_cp", "patch_scale")

#: Leaves whose quadtrees are built at once (runs of whole patches): the working memory of
#: the build is a few hundred bytes per leaf of a run.
RUN_LEAVES = 1 << 18
#: Leaves whose control points are recomputed at once (48 float64 each, 12 MB).
NET_BATCH = 1 << 15


@dataclass
class TreeLeaves:
    """The leaves of a :class:`Tree` as sub-patches: patch and integer parameter square.

    Attributes:
        patch_index: ``(L,)`` the patch of each leaf (the tree's ``leaf_patch``).
        uv_min: ``(L, 2)`` int64, lower parameter corner in units of ``1 / UV_SCALE``.
        depth: ``(L,)`` int64, the level; the side is ``UV_SCALE >> depth``.
    """

    patch_index: np.ndarray
    uv_min: np.ndarray
    depth: np.ndarray


@dataclass
class Tree:
    """The exact backend's structure, as numpy arrays (see the module docstring).

    Attributes:
        root: index of the root node.
        stack_size: entries of the per-lane traversal stack.
        leaf_flatness: the leaf criterion the tree was built with.
        curvature: the largest flatness measure (leaf error over diagonal) of a leaf the
            criterion accepted (leaves forced at the depth limit aside): at most
            ``leaf_flatness``, and what the kernel sizes its per-ray refinement on (a coarse
            criterion on flat patches, a terrain say, gives leaves Newton solves as they are).
    """

    node_q: np.ndarray = field(repr=False)
    leaf_data: np.ndarray = field(repr=False)
    patch_cp: np.ndarray = field(repr=False)
    patch_scale: np.ndarray = field(repr=False)
    root: int = 0
    stack_size: int = 0
    leaf_flatness: float = NEWTON_FLATNESS
    curvature: float = NEWTON_FLATNESS
    oriented_boxes: bool = True

    @property
    def leaf_words(self) -> int:
        """Words (uint32) of one leaf record: 8 with oriented boxes, else 4."""
        return LEAF_WORDS + (OBB_WORDS if self.oriented_boxes else 0)

    @property
    def leaf_records(self) -> np.ndarray:
        """``leaf_data`` as ``(L, leaf_words)`` uint32."""
        return self.leaf_data.reshape(-1, self.leaf_words)

    @property
    def leaf_count(self) -> int:
        return int(self.leaf_data.shape[0] // self.leaf_words)

    @property
    def leaf_patch(self) -> np.ndarray:
        """``(L,)`` uint32, the patch of each leaf."""
        return self.leaf_records[:, 0]

    @property
    def leaf_diagonal(self) -> np.ndarray:
        """``(L,)`` float32, each leaf's bounding-box diagonal, rounded up (see
        :func:`_leaf_words`)."""
        return self.leaf_records[:, 2].view(np.float32)

    @property
    def node_count(self) -> int:
        return int(self.node_q.shape[0] // 16)

    @property
    def memory_bytes(self) -> int:
        """Bytes of the arrays the kernel reads."""
        return int(sum(getattr(self, k).nbytes for k in DEVICE_ARRAYS))

    @property
    def leaves(self) -> TreeLeaves:
        """The leaves' sub-patches, decoded from their :func:`leaf_code`."""
        code = self.leaf_records[:, 1].astype(np.int64)
        depth = code & 15
        shift = UV_BITS - depth
        uv_min = np.stack([((code >> 4) & 0x3FFF) << shift, (code >> 18) << shift], axis=1)
        return TreeLeaves(patch_index=self.leaf_patch, uv_min=uv_min, depth=depth)

    @property
    def hierarchy(self) -> TreeLeaves:
        """The leaves (:attr:`leaves`); the name of the full subdivision hierarchy the tree
        was once built from, kept for callers that read its ``patch_index``."""
        return self.leaves


def leaf_accept(leaf_flatness):
    """The exact leaf test for :func:`~mi_bezier.core.subdivision.subdivide_leaves`: a leaf
    when :func:`~mi_bezier.core.subdivision.leaf_error` is at most ``leaf_flatness`` times the
    sub-patch's bounding-box diagonal, or the diagonal is zero. The test's ``curvature``
    attribute is the largest such ratio it has accepted so far."""
    flatness = float(leaf_flatness)

    def accept(error, lo, hi, depth):
        extent = hi - lo
        diag = np.sqrt(np.einsum("kc,kc->k", extent, extent))
        ratio = error / np.maximum(diag, 1e-300)
        leaf = (ratio <= flatness) | (diag == 0.0)
        accepted = ratio[leaf & (diag > 0.0)]
        if accepted.size:
            accept.curvature = max(accept.curvature, float(accepted.max()))
            # The measure halves per split (error ~ size², diagonal ~ size): leaves of a
            # NEWTON_FLATNESS tree below this one.
            levels = np.ceil(np.log2(np.maximum(accepted, NEWTON_FLATNESS) / NEWTON_FLATNESS))
            accept.fine_leaves += float(np.sum(4.0 ** levels))
        accept.fine_leaves += float(np.count_nonzero(leaf)) - accepted.size
        return leaf
    accept.curvature = 0.0
    accept.fine_leaves = 0.0
    return accept


def leaf_code(uv_min, depth):
    """A leaf's parameter square in one word: ``depth | U << 4 | V << 18`` with ``(U, V)`` the
    lower corner in units of the side ``2**-depth`` (``depth`` at most
    :data:`LEAF_CODE_DEPTH`).

    Args:
        uv_min: ``(L, 2)`` int64 corners in units of ``1 / UV_SCALE``.
        depth: ``(L,)`` int64 levels.

    Returns:
        ``(L,)`` uint32.
    """
    shift = UV_BITS - depth
    U, V = uv_min[:, 0] >> shift, uv_min[:, 1] >> shift
    return (depth | (U << 4) | (V << 18)).astype(np.uint32)


def orthonormal_basis(n, Array3):
    """Two vectors orthogonal to ``n`` (Duff et al. 2017, branchless); orthonormal for a
    unit ``n``, and for any ``n`` with ``n.z != 0`` the same formula, whatever the Dr.Jit
    type ``Array3`` (float32 in the kernel, float64 in the build)."""
    sign = dr.copysign(1.0, n.z)
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    s = Array3(dr.fma(n.x * n.x * a, sign, 1.0), sign * b, -sign * n.x)
    t = Array3(b, dr.fma(n.y * n.y, a, sign), -n.y)
    return s, t


def decode_normal(normal_word, Float, Array3):
    """The normal of a leaf's oriented box from its word: three 10-bit codes ``c``, each
    ``c * 2/1023 - 1`` (an odd multiple of ``1/1023``, never 0)."""
    return Array3(*(dr.fma(Float((normal_word >> (10 * k)) & 1023), 2.0 / 1023.0, -1.0)
                    for k in range(3)))


def obb_axes(normal_word, angle_code, Float, Array3):
    """The three axes of a leaf's oriented box, decoded from its codes: the normal ``n``
    (three 10-bit codes ``c``, each ``c * 2/1023 - 1``, never 0), ``a1 = b1 + s b2`` in the
    plane of the basis ``(b1, b2)`` of ``n`` (:func:`orthonormal_basis`), with
    ``s = angle_code * 2/255 - 1`` (the tangent of the angle, the box being the same for
    ``a1`` and ``a2``, any angle is one of ``[-45, 45]`` degrees), scaled by
    ``1 / sqrt(1 + s²)``, and ``a2 = n x a1``. The axes are unit vectors only up to the
    normal's quantization (0.2 %; the slab test needs none); the build measures the bounds
    along the axes this decode gives (in float64) and pads them by more than the float32
    decode differs.

    Args:
        normal_word: ``UInt32`` of the backend; angle_code: ``UInt32`` in ``[0, 255]``.
        Float, Array3: the Dr.Jit types to decode in.

    Returns:
        ``(a1, a2, n)``.
    """
    n = decode_normal(normal_word, Float, Array3)
    s = dr.fma(Float(angle_code), 2.0 / 255.0, -1.0)
    r = dr.rsqrt(dr.fma(s, s, 1.0))
    b1, b2 = orthonormal_basis(n, Array3)
    a1 = Array3(dr.fma(b2.x, s, b1.x) * r, dr.fma(b2.y, s, b1.y) * r,
                dr.fma(b2.z, s, b1.z) * r)
    return a1, dr.cross(n, a1), n


def _pad_boxes(lo, hi):
    """float32 boxes that contain the float64 ones, widened by a few ulps."""
    def largest(x):          # over the last axis (x, y, z): faster than a reduction
        return np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2])[..., None]

    scale = largest(np.maximum(np.abs(lo), np.abs(hi)))
    pad = 1e-6 * np.maximum(scale, largest(hi - lo)) + 1e-30
    lo32 = np.nextafter((lo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((hi + pad).astype(np.float32), np.float32(np.inf))
    return lo32, hi32


def build_tree(control_points, leaf_flatness: float | None = None,
               max_depth: int = DEFAULT_MAX_DEPTH, oriented_boxes: bool | None = None) -> Tree:
    """Subdivide the patches into flat leaves and lay them out in a 4-wide box tree.

    Args:
        control_points: ``(N, 4, 4, 3)`` float64 world-space control points.
        leaf_flatness: the leaf criterion (positive; :data:`NEWTON_FLATNESS`,
            :data:`COARSE_FLATNESS`), or ``None``: coarse leaves, or fine ones where their tree
            is estimated to fit in :data:`FINE_TREE_BUDGET` (the estimate comes from the
            coarse subdivision, so a fine one follows a cheap coarse one; only the leaves
            chosen are laid out).
        max_depth: deepest subdivision level (at most :data:`LEAF_CODE_DEPTH`, deeper asks
            are capped there).
        oriented_boxes: keep an oriented box per leaf (16 more bytes) for the descent's
            cull, or ``None``: where the leaves are flat (``curvature`` at most
            :data:`NEWTON_FLATNESS`; a curved leaf's box is loose, and measured on coarse
            grids of tori the cull saved nothing).

    Returns:
        The :class:`Tree`.

    Raises:
        ValueError: bad control points or parameters, or more leaves than the 30-bit node
            references can address.
    """
    cp = patches.validate(control_points, copy=False)
    if leaf_flatness is None:
        coarse = _subdivide(cp, COARSE_FLATNESS, max_depth)
        # A fine tree: its leaf records with oriented boxes, a node per three leaves, and the
        # patches (their control points and normal scale, float32).
        per_leaf = 4 * (LEAF_WORDS + OBB_WORDS) + 64 / 3
        per_patch = 4 * (patches.FLOATS_PER_PATCH + 1)
        fine_bytes = coarse.accept.fine_leaves * per_leaf + cp.shape[0] * per_patch
        if coarse.accept.curvature > NEWTON_FLATNESS and fine_bytes <= FINE_TREE_BUDGET:
            coarse = _subdivide(cp, NEWTON_FLATNESS, max_depth)
        return _lay_out(cp, coarse, oriented_boxes)
    return _lay_out(cp, _subdivide(cp, leaf_flatness, max_depth), oriented_boxes)


@dataclass
class _Subdivision:
    """The leaves of the patches under one criterion (:func:`_subdivide`)."""

    leaves: object
    accept: object
    leaf_flatness: float


def _subdivide(cp, leaf_flatness, max_depth) -> _Subdivision:
    """The flat leaves of the patches under ``leaf_flatness`` (checked here), down to
    ``max_depth`` (capped at :data:`LEAF_CODE_DEPTH`); the accept test keeps the largest
    accepted flatness and the estimated leaf count of a :data:`NEWTON_FLATNESS` tree."""
    leaf_flatness = float(leaf_flatness)
    if not (leaf_flatness > 0.0 and np.isfinite(leaf_flatness)):
        raise ValueError(f"leaf_flatness must be a positive number, got {leaf_flatness}")
    if int(max_depth) != max_depth or int(max_depth) < 0:
        raise ValueError(f"max_depth must be a non-negative integer, got {max_depth}")
    max_depth = min(int(max_depth), LEAF_CODE_DEPTH)
    accept = leaf_accept(leaf_flatness)
    leaves = subdivide_leaves(cp, accept, with_bounds=True, max_depth=int(max_depth))
    return _Subdivision(leaves=leaves, accept=accept, leaf_flatness=leaf_flatness)


def _lay_out(cp, subdivision, oriented_boxes=None) -> Tree:
    """The :class:`Tree` of the leaves of ``subdivision`` (see :func:`build_tree`)."""
    leaves, accept = subdivision.leaves, subdivision.accept
    leaf_flatness = subdivision.leaf_flatness
    N, L = cp.shape[0], leaves.count
    inner_count = (L - N) // 3              # a complete quadtree: 3 more leaves per split
    if 3 * inner_count != L - N:
        raise ValueError("the subdivision's leaves do not tile the patches")
    # The top tree has fewer nodes than patches (every node has two children or more).
    if L > LEAF_MASK or inner_count + max(N, 1) > LEAF_MASK:
        raise ValueError("too many sub-patches for the 30-bit node references")

    curvature = min(accept.curvature, leaf_flatness)
    if oriented_boxes is None:
        oriented_boxes = curvature <= NEWTON_FLATNESS
    words = LEAF_WORDS + (OBB_WORDS if oriented_boxes else 0)
    inner_q = np.empty(16 * inner_count, np.uint32)
    leaf_data = np.empty(words * L, np.uint32)
    root_ref = np.empty(N, np.uint64)
    root_lo, root_hi = np.empty((N, 3), np.float32), np.empty((N, 3), np.float32)
    out = dict(node_q=inner_q.reshape(-1, 16), leaf_data=leaf_data.reshape(-1, words),
               root_ref=root_ref, root_lo=root_lo, root_hi=root_hi)
    first_node = 0
    for first_patch, last_patch, sl in leaves.runs(RUN_LEAVES):
        first_node = _build_run(cp, leaves, first_patch, last_patch, sl, first_node, out)
    if first_node != inner_count:
        raise ValueError("the subdivision's leaves do not tile the patches")

    # ---- Top level: a 4-wide tree over the patch roots, split top-down (surface area) ----
    box_min, box_max = _patch_boxes(cp)
    top_box, top_ref, top_levels = top_tree(root_ref, root_lo, root_hi, box_min, box_max,
                                            inner_count)
    node_q = np.concatenate([inner_q, _quantize_nodes(top_box, top_ref.astype(np.uint32))
                             .reshape(-1)])
    del inner_q
    # Nearest-first pushes at most three entries per level; below a patch's root there are as
    # many levels of inner nodes as its deepest leaf's depth.
    levels = top_levels + int(leaves.patch_depth.max()) + 1
    stack_size = 3 * levels + 4 * MAX_SUB_DEPTH + 4
    tree = Tree(node_q=node_q, leaf_data=leaf_data, patch_cp=patches.flat_buffer(cp),
                # normal_scale(cp), the diagonal of the same boxes: bit for bit, one pass less.
                patch_scale=np.linalg.norm(box_max - box_min, axis=1).astype(np.float32),
                root=int(inner_count), stack_size=int(stack_size),
                leaf_flatness=leaf_flatness, curvature=curvature,
                oriented_boxes=bool(oriented_boxes))
    return tree


def _patch_boxes(cp):
    """float64 bounding boxes ``(N, 3)`` of the patches' control points, measured by the
    leaf kernel (:func:`_leaf_frames` at depth 0), :data:`NET_BATCH` patches at a time."""
    N = cp.shape[0]
    box_min, box_max = np.empty((N, 3)), np.empty((N, 3))
    for s in range(0, N, NET_BATCH):
        index = np.arange(s, min(N, s + NET_BATCH))
        zero = np.zeros(index.size, np.int64)
        frame = _leaf_frames(cp, index, np.zeros((index.size, 2), np.int64), zero)
        box_min[index], box_max[index] = frame["lo"], frame["hi"]
    return box_min, box_max


def _spread_bits(x):
    """The bits of ``x`` (uint64, below ``2**32``) spread to the even bit positions."""
    x = x.astype(np.uint64)
    for shift, mask in ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF),
                        (4, 0x0F0F0F0F0F0F0F0F), (2, 0x3333333333333333),
                        (1, 0x5555555555555555)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def _build_run(cp, leaves, first_patch, last_patch, sl, first_node, out):
    """Lay out the leaves and quadtrees of the patches ``first_patch:last_patch`` (leaves
    ``sl`` of ``leaves``) into ``out``; return the next free node id.

    Leaves are numbered by patch and along the Z-order curve of their corners (key
    :func:`_spread_bits`: ``(patch, morton(u, v))``, the ``u`` bit above the ``v`` bit as in
    the child number ``c = 2 s + t``), inner nodes by patch in preorder, from ``first_node``.
    """
    patch = leaves.patch_index[sl].astype(np.int64) - first_patch
    depth = leaves.depth[sl].astype(np.int64)
    D = int(depth.max())
    patch_bits = max(1, int(last_patch - first_patch - 1).bit_length())
    if patch_bits + 2 * D > 63:
        raise ValueError("a run of patches is too large for the leaf keys")
    shift = UV_BITS - D
    morton = ((_spread_bits(leaves.uv_min[sl, 0].astype(np.int64) >> shift) << np.uint64(1))
              | _spread_bits(leaves.uv_min[sl, 1].astype(np.int64) >> shift))
    key = (patch.astype(np.uint64) << np.uint64(2 * D)) | morton
    order = np.argsort(key, kind="stable")
    key, depth = key[order], depth[order]
    uv_min = leaves.uv_min[sl][order]
    patch_index = patch[order] + first_patch
    first_leaf = sl.start

    # ---- Leaves: records (with oriented boxes), and the float32 box their parents take ----
    L = key.size
    lo32, hi32 = np.empty((L, 3), np.float32), np.empty((L, 3), np.float32)
    records = out["leaf_data"][first_leaf:first_leaf + L]
    records[:, 0] = patch_index
    records[:, 1] = leaf_code(uv_min, depth)
    for s in range(0, L, NET_BATCH):
        part = slice(s, min(L, s + NET_BATCH))
        frame = _leaf_frames(cp, patch_index[part], uv_min[part], depth[part])
        records[part, 2:] = _leaf_words(frame, records.shape[1] > LEAF_WORDS)
        lo32[part], hi32[part] = _pad_boxes(frame["lo"], frame["hi"])

    # ---- Quadtree nodes, bottom-up: each level's nodes grouped by fours under a parent ----
    ref = (first_leaf + np.arange(L, dtype=np.uint64)) | np.uint64(LEAF_BIT)
    level_key = np.zeros(0, np.uint64)
    level_ref = np.zeros(0, np.uint64)
    level_lo, level_hi = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    rows_box, rows_ref, rows_key, rows_depth = [], [], [], []
    temp_id = 0
    for d in range(D, 0, -1):
        here = np.flatnonzero(depth == d)
        k = np.concatenate([key[here], level_key])
        r = np.concatenate([ref[here], level_ref])
        lo = np.concatenate([lo32[here], level_lo])
        hi = np.concatenate([hi32[here], level_hi])
        by_key = np.argsort(k, kind="stable")
        k, r, lo, hi = k[by_key], r[by_key], lo[by_key], hi[by_key]
        # The four children of a node: consecutive keys with child digits 0, 1, 2, 3 and one
        # parent code.
        if k.size % 4:
            raise ValueError("the subdivision's leaves do not tile the patches")
        n = k.size // 4
        digit = ((k >> np.uint64(2 * (D - d))) & np.uint64(3)).reshape(n, 4)
        parent = (k >> np.uint64(2 * (D - d + 1))).reshape(n, 4)
        if np.any(digit != np.arange(4, dtype=np.uint64)) or np.any(parent != parent[:, :1]):
            raise ValueError("the subdivision's leaves do not tile the patches")
        lo, hi = lo.reshape(n, 4, 3), hi.reshape(n, 4, 3)
        rows_box.append(np.concatenate([lo.transpose(0, 2, 1), hi.transpose(0, 2, 1)], axis=1))
        rows_ref.append(r.reshape(n, 4))
        rows_key.append(k[0::4])
        rows_depth.append(np.full(n, d - 1, np.int64))
        level_key = k[0::4]
        level_ref = temp_id + np.arange(n, dtype=np.uint64)
        level_lo = _reduce4(np.minimum, lo.transpose(0, 2, 1))
        level_hi = _reduce4(np.maximum, hi.transpose(0, 2, 1))
        temp_id += n

    # ---- The patches' roots: a leaf of depth 0, or the inner node of depth 0 ----
    here = np.flatnonzero(depth == 0)
    root_key = np.concatenate([key[here], level_key])
    root_patch = (root_key >> np.uint64(2 * D)).astype(np.int64) + first_patch
    root_ref = np.concatenate([ref[here], level_ref])
    out["root_lo"][root_patch] = np.concatenate([lo32[here], level_lo])
    out["root_hi"][root_patch] = np.concatenate([hi32[here], level_hi])
    if root_patch.size != last_patch - first_patch:
        raise ValueError("the subdivision's leaves do not tile the patches")
    if temp_id == 0:
        out["root_ref"][root_patch] = root_ref
        return first_node

    # ---- Preorder numbering of the inner nodes (a parent before its children) ----
    node_key, node_depth = np.concatenate(rows_key), np.concatenate(rows_depth)
    preorder = np.lexsort((node_depth, node_key))
    new_id = np.empty(temp_id, np.uint64)
    new_id[preorder] = first_node + np.arange(temp_id, dtype=np.uint64)

    def renumber(refs):
        inner = (refs & np.uint64(LEAF_BIT)) == 0
        refs[inner] = new_id[refs[inner].astype(np.int64)]
        return refs

    node_ref = renumber(np.concatenate(rows_ref)[preorder])
    node_box = np.concatenate(rows_box)[preorder]
    out["root_ref"][root_patch] = renumber(root_ref)
    out["node_q"][first_node:first_node + temp_id] = _quantize_nodes(
        node_box, node_ref.astype(np.uint32)).reshape(-1, 16)
    return first_node + temp_id


def _leaf_frames(cp, patch_index, uv_min, depth):
    """Boxes of the sub-patches ``(patch_index, uv_min, depth)``, measured in float64 on
    their control points, each reached by the subdivision's own chain of splits (so they are
    its sub-patches bit for bit).

    Returns:
        A dict of numpy arrays: ``lo``, ``hi`` ``(B, 3)`` float64, the axis-aligned box;
        ``diag`` ``(B,)`` its diagonal; ``normal_word``, ``angle_code`` ``(B,)`` uint32, the
        codes of the oriented box's axes (:func:`obb_axes`) and ``obb_lo``, ``obb_hi``
        ``(B, 3)`` the control points' extent along those decoded axes, in float64;
        ``scale`` ``(B,)`` the largest coordinate magnitude of the control points.
    """
    backend = array_module()
    Float, Array3, UInt32 = backend.Float64, backend.Array3f64, backend.UInt32
    first, last = int(patch_index.min()), int(patch_index.max()) + 1
    measured = _measure_leaves(
        backend_array(Float, cp[first:last]),
        backend_array(UInt32, (patch_index - first).astype(np.uint32)),
        backend_array(UInt32, uv_min[:, 0].astype(np.uint32)),
        backend_array(UInt32, uv_min[:, 1].astype(np.uint32)),
        backend_array(UInt32, depth.astype(np.uint32)), int(depth.max()))
    names = ("lo", "hi", "diag", "normal_word", "angle_code", "obb_lo", "obb_hi", "scale")
    return {name: (value.numpy().T if isinstance(value, Array3) else value.numpy())
            for name, value in zip(names, measured)}


@frozen
def _measure_leaves(buffer, patch_index, U, V, depth, levels):
    """Split each lane's patch (``patch_index`` in the flat ``buffer``) down to its sub-patch
    ``(U, V, depth)``, as the subdivision does (de Casteljau along ``u``, the upper half where
    the level's bit of ``U`` is set, then along ``v``), and measure its boxes
    (:func:`_leaf_frames`). The patches are gathered inside the frozen kernel: passed in
    gathered, their 48 float64 arrays would be evaluated and stored before the replay."""
    Array3 = array_module().Array3f64
    P = patches.gather(Array3, buffer, patch_index)
    for level in range(levels):
        bit = UV_SCALE >> (level + 1)
        split = child_net(P, (U & bit) != 0, (V & bit) != 0)
        deeper = depth > level
        P = [dr.select(deeper, q, p) for q, p in zip(split, P)]

    lo, hi = bounds(P)
    diag = dr.norm(hi - lo)
    # Oriented box axes: the normal of the corners' mean u and v directions, the u direction
    # and their cross product; the world axes where those degenerate.
    e_u = (P[12] - P[0]) + (P[15] - P[3])
    e_v = (P[3] - P[0]) + (P[15] - P[12])
    n = dr.cross(e_u, e_v)
    ln, lu = dr.norm(n), dr.norm(e_u)
    ok = (ln > 1e-9 * dr.square(dr.maximum(diag, 1e-300))) & (lu > 0.0)
    a3 = dr.select(ok, n / dr.select(ok, ln, 1.0), Array3(0.0, 0.0, 1.0))
    a1 = dr.select(ok, e_u / dr.select(ok, lu, 1.0), Array3(1.0, 0.0, 0.0))
    # Quantized (see obb_axes): the normal to 10 bits a coordinate, then the in-plane angle
    # of a1 in the decoded normal's basis, folded into [-45, 45] degrees, to 8 bits.
    UInt32 = array_module().UInt32
    codes = [UInt32(dr.clip(dr.round((a3[k] + 1.0) * 511.5), 0.0, 1023.0)) for k in range(3)]
    normal_word = codes[0] | (codes[1] << 10) | (codes[2] << 20)
    Float = array_module().Float64
    b1, b2 = orthonormal_basis(decode_normal(normal_word, Float, Array3), Array3)
    x, y = dr.dot(a1, b1), dr.dot(a1, b2)
    steep = dr.abs(y) > dr.abs(x)                      # turn by -90 degrees
    x, y = dr.select(steep, y, x), dr.select(steep, -x, y)
    back = x < 0.0                                     # turn by 180 degrees
    x, y = dr.select(back, -x, x), dr.select(back, -y, y)
    slope = dr.select(x > 0.0, y / dr.select(x > 0.0, x, 1.0), 0.0)
    angle_code = UInt32(dr.clip(dr.round((slope + 1.0) * 127.5), 0.0, 255.0))
    a1, a2, a3 = obb_axes(normal_word, angle_code, Float, Array3)
    proj_lo = proj_hi = None
    scale = None
    for p in P:
        q = Array3(dr.dot(p, a1), dr.dot(p, a2), dr.dot(p, a3))
        m = dr.max(dr.abs(p))
        if proj_lo is None:
            proj_lo, proj_hi, scale = q, q, m
        else:
            proj_lo, proj_hi = dr.minimum(proj_lo, q), dr.maximum(proj_hi, q)
            scale = dr.maximum(scale, m)
    return lo, hi, diag, normal_word, angle_code, proj_lo, proj_hi, scale


def _quantize_nodes(node_box, node_ref):
    """Nodes as 16 words (one 64-byte line): ``(ox, oy, oz, sx | sy, sz, qlo_x, qlo_y |
    qlo_z, qhi_x, qhi_y, qhi_z | ref0..3)``; child ``c``'s bound along axis ``k`` is
    ``fma(q_k >> 8c & 255, s_k, o_k)`` in float32. The codes are chosen, and checked against
    that float32 decode (with a spare ulp), so that every decoded box contains the float32
    box it replaces: the slab test stays conservative. One frozen kernel
    (:func:`_quantize_kernel`), :data:`NODE_BATCH` nodes at a time.

    Args:
        node_box: ``(M, 6, 4)`` float32, rows ``lo_x, lo_y, lo_z, hi_x, hi_y, hi_z`` of the
            four children.
        node_ref: ``(M, 4)`` uint32 child references (:data:`EMPTY` for none).

    Returns:
        ``(16 M,)`` uint32.

    Raises:
        ValueError: a box the 8-bit codes cannot hold (never seen; a guard).
    """
    backend = array_module()
    M = node_box.shape[0]
    out = np.empty((M, 16), np.uint32)
    box = np.ascontiguousarray(node_box, dtype=np.float32).reshape(M, 24)
    ref = np.ascontiguousarray(node_ref, dtype=np.uint32).reshape(M, 4)
    for s in range(0, M, NODE_BATCH):
        part = slice(s, min(M, s + NODE_BATCH))
        n = part.stop - part.start
        words, failed = _quantize_kernel(backend_array(backend.Float, box[part]),
                                         backend_array(backend.UInt32, ref[part]),
                                         dr.arange(backend.UInt32, n))
        if dr.any(failed):
            raise ValueError("node quantization failed")
        out[part, :12] = np.stack([w.numpy() for w in words], axis=1)
    out[:, 12:16] = ref
    return out.reshape(-1)


#: Nodes quantized by one launch of :func:`_quantize_kernel` (40 words each in and out).
NODE_BATCH = 1 << 17
#: Steps a code may be widened by after its first guess (the guess is at most a few ulps of
#: the decode away).
WIDEN_STEPS = 8


def _next_float(T, x, up):
    """The float32 after the finite ``x`` towards +inf (``up``) or -inf: ``numpy.nextafter``
    bit for bit, except after 0, where it is the smallest normal float (Dr.Jit's CPU kernels
    treat subnormal operands as 0, which would make the step vanish)."""
    bits = dr.reinterpret_array(T.UInt32, x)
    away = (x > 0.0) if up else (x < 0.0)
    stepped = dr.select(away, bits + 1, bits - 1)
    return dr.reinterpret_array(T.Float, dr.select(x == 0.0, 0x00800000 if up else 0x80800000,
                                                   stepped))


@frozen
def _quantize_kernel(box, refs, index):
    """The codes of the nodes ``index`` (see :func:`_quantize_nodes`): ``(words, failed)``
    with ``words`` the first 12 words of each node (``UInt32`` each) and ``failed`` where a
    code could not be made to hold its bound.

    Per axis: the grid's origin ``o`` is the lowest low bound of the valid children (a
    reference other than :data:`EMPTY` and finite bounds; 0 for none), its step ``s`` the
    float32 above ``(top - o) / 253`` (at least an ulp of the bounds, and ``1e-30``). A low
    code starts at ``floor((lo - o) / s)``, a high one at ``ceil((hi - o) / s)`` (clamped to
    ``[0, 255]``; an invalid child takes ``o`` for both bounds), and steps outwards while its
    decode ``float32(o + q s)`` (evaluated in float64, where ``q s`` is exact: fused or not,
    the same value) is not a spare ulp beyond the bound: the float after a low code's decode
    towards +inf must not exceed the low bound, the float before a high one's must reach the
    high bound. A low code of 0 decodes to ``o`` and always holds."""
    T = array_module()
    Float64 = T.Float64
    big = float(np.finfo(np.float32).max)
    lo = [[dr.gather(T.Float, box, index * 24 + (4 * k + c)) for c in range(4)]
          for k in range(3)]
    hi = [[dr.gather(T.Float, box, index * 24 + (4 * (3 + k) + c)) for c in range(4)]
          for k in range(3)]
    ref = [dr.gather(T.UInt32, refs, index * 4 + c) for c in range(4)]
    failed = dr.zeros(T.Bool, dr.width(index))
    origin, step, q_lo, q_hi = [], [], [], []
    for k in range(3):
        valid = [(ref[c] != EMPTY) & dr.isfinite(lo[k][c]) & dr.isfinite(hi[k][c])
                 for c in range(4)]
        org, top = T.Float(big), T.Float(-big)
        for c in range(4):
            org = dr.select(valid[c] & (lo[k][c] < org), lo[k][c], org)
            top = dr.select(valid[c] & (hi[k][c] > top), hi[k][c], top)
        some = org <= top
        org, top = dr.select(some, org, 0.0), dr.select(some, top, 0.0)
        scl = _next_float(T, T.Float((Float64(top) - Float64(org)) / 253.0), True)
        magnitude = dr.select(dr.abs(org) > dr.abs(top), dr.abs(org), dr.abs(top))
        ulp = _next_float(T, magnitude, True) - magnitude
        scl = dr.select(ulp > scl, ulp, scl)
        scl = dr.select(scl < 1e-30, T.Float(1e-30), scl)
        o64, s64 = Float64(org), Float64(scl)

        def decode(q, up):
            return _next_float(T, T.Float(dr.fma(q, s64, o64)), up)

        codes_lo, codes_hi = [], []
        for c in range(4):
            lo_t = dr.select(valid[c], lo[k][c], org)
            hi_t = dr.select(valid[c], hi[k][c], org)
            failed |= org > lo_t
            q = dr.clip(dr.floor((Float64(lo_t) - o64) / s64), 0.0, 255.0)
            for _ in range(WIDEN_STEPS):
                q -= dr.select((decode(q, True) > lo_t) & (q > 0.0), 1.0, 0.0)
            failed |= (decode(q, True) > lo_t) & (q > 0.0)
            codes_lo.append(T.UInt32(q))
            q = dr.clip(dr.ceil((Float64(hi_t) - o64) / s64), 0.0, 255.0)
            for _ in range(WIDEN_STEPS):
                short = decode(q, False) < hi_t
                failed |= short & (q == 255.0)
                q += dr.select(short & (q < 255.0), 1.0, 0.0)
            failed |= decode(q, False) < hi_t
            codes_hi.append(T.UInt32(q))
        origin.append(dr.reinterpret_array(T.UInt32, org))
        step.append(dr.reinterpret_array(T.UInt32, scl))
        q_lo.append(codes_lo[0] | (codes_lo[1] << 8) | (codes_lo[2] << 16) | (codes_lo[3] << 24))
        q_hi.append(codes_hi[0] | (codes_hi[1] << 8) | (codes_hi[2] << 16) | (codes_hi[3] << 24))
    return origin + step + q_lo + q_hi, failed


def _reduce4(op, values):
    """``op`` over the last axis (of length 4) of ``values``: faster than numpy's reduction
    along a short inner axis."""
    return op(op(values[..., 0], values[..., 1]), op(values[..., 2], values[..., 3]))


def _leaf_words(frame, oriented_boxes):
    """Words 2.. of the leaf records (:class:`Tree`): the diagonal and, with
    ``oriented_boxes``, the padded oriented box of the leaves' control points.

    The box's axes are the decoded ones of :func:`obb_axes` (:func:`_leaf_frames` measured the
    control points along them, in float64). Each bound is widened by ``1e-3`` of the diagonal
    plus ``1e-5`` of the coordinates' magnitude: more than the leaf's root acceptance
    (residual tolerance, border margin), so the cull drops no leaf where a root would be
    accepted, and more than the float32 decode of the axes differs from the float64 one
    (about ``1e-7`` relative; see the kernel's ``_obb_keep``). The low bounds are stored in
    float32, rounded down; the high ones as 8-bit widths ``w`` above them, decoded
    ``fma(w, diagonal * (1 / OBB_STEPS), low)`` in float32: a code is taken only when both
    roundings of that decode (fused, or product and sum rounded apart) with a spare ulp lie at
    or above the bound. The stored diagonal is rounded up from the diagonal plus both pads (and
    at least ``1e-30``), so every width fits its 255 codes; a rare leaf whose rounding of the
    low bound still leaves it short doubles its stored diagonal until it fits (the diagonal
    only sizes tolerances).

    Returns:
        ``(B, 2)`` or with ``oriented_boxes`` ``(B, 6)`` uint32: the diagonal (float32 bits)
        and the widths and angle word; then the normal word and the three low bounds.
    """
    pad = 1e-3 * frame["diag"] + 1e-5 * frame["scale"]
    diag = np.nextafter((frame["diag"] + 2.0 * pad).astype(np.float32), np.float32(np.inf))
    diag = np.maximum(diag, np.float32(1e-30))          # width steps stay normal floats
    B = diag.shape[0]
    if not oriented_boxes:
        return np.stack([diag.view(np.uint32), np.zeros(B, np.uint32)], axis=1)
    lo32 = np.nextafter((frame["obb_lo"] - pad[:, None]).astype(np.float32),
                        np.float32(-np.inf))
    bound = frame["obb_hi"] + pad[:, None]
    codes = np.zeros((B, 3), np.int64)
    todo = np.arange(B)
    for _ in range(64):
        lo_t, bound_t = lo32[todo], bound[todo]
        step = (diag[todo] * np.float32(1.0 / OBB_STEPS))[:, None]
        q = np.clip(np.ceil((bound_t - lo_t) / step), 0.0, 255.0)
        # Codes whose decode falls short step up (at most a few times, only those).
        short = np.flatnonzero(_width_decode(q, step, lo_t) < bound_t)
        for _ in range(4):
            if short.size == 0:
                break
            row = short // 3
            q.reshape(-1)[short] += 1.0
            decoded = _width_decode(q.reshape(-1)[short], step[row, 0],
                                    lo_t.reshape(-1)[short])
            short = short[decoded < bound_t.reshape(-1)[short]]
        fits = np.all(q <= 255.0, axis=1)
        fits[short // 3] = False
        codes[todo[fits]] = q[fits]
        todo = todo[~fits]
        if todo.size == 0:
            break
        diag[todo] = diag[todo] * np.float32(2.0)
    else:
        raise ValueError("oriented box quantization failed")
    widths = (codes[:, 0] | (codes[:, 1] << 8) | (codes[:, 2] << 16)).astype(np.uint32)
    out = np.empty((B, 6), np.uint32)
    out[:, 0] = diag.view(np.uint32)
    out[:, 1] = widths | (frame["angle_code"].astype(np.uint32) << 24)
    out[:, 2] = frame["normal_word"]
    out[:, 3:6] = lo32.view(np.uint32)
    return out


def _width_decode(q, step, lo32):
    """The lower of the two float32 roundings of ``fma(q, step, lo32)`` (fused, or product
    and sum rounded apart), one ulp lower still: what the kernel's decode of a high bound is
    certain to exceed or equal, in float64."""
    fused = (q * step.astype(np.float64) + lo32).astype(np.float32)
    apart = q.astype(np.float32) * step + lo32
    low = np.minimum(fused, apart)
    return np.nextafter(low, np.float32(-np.inf)).astype(np.float64)
