"""The exact backend's binary contract: every word format of its buffers, in one place.

The build (:mod:`~mi_bezier.exact.build`) writes these formats and the traversal
(:mod:`~mi_bezier.exact.kernel`) reads them; both take every constant and every encode / decode
pair from here, and so must a native core (:func:`format_constants` hands it the numbers,
:func:`leaf_list` the leaves). The arrays of a :class:`~mi_bezier.exact.build.Tree`, all uint32
words unless said otherwise:

- ``node_q``: one node per 64-byte line, :data:`NODE_WORDS` words: the grid's origin (3 float32,
  from :data:`NODE_ORIGIN`) and step (3 float32, :data:`NODE_STEP`), the four children's low and
  high codes on it (one word per axis, a byte per child: :data:`NODE_LOW`, :data:`NODE_HIGH`;
  :func:`pack_codes`, :func:`decode_node_boxes`) and the four child references
  (:data:`NODE_REFS`): a reference with :data:`LEAF_BIT` is a leaf, :data:`EMPTY` an unused
  slot, any other an inner node.
- ``leaf_data``: one record per leaf, :data:`LEAF_WORDS` words, plus :data:`OBB_WORDS` where the
  tree keeps oriented boxes: the patch (:data:`LEAF_PATCH`), the parameter square
  (:data:`LEAF_CODE`, :func:`leaf_code`), the bounding-box diagonal rounded up (float32,
  :data:`LEAF_DIAGONAL`), the oriented box's three width codes and angle code (a byte each,
  :data:`LEAF_BOX_CODES`); then the box's normal (:data:`LEAF_NORMAL`, :func:`encode_normal`)
  and its three low bounds (float32, from :data:`LEAF_BOX_LOW`). See :func:`decode_obb`.
- ``patch_cp``: float32 control points in the layout of :mod:`mi_bezier.core.patches`;
  ``patch_scale``: float32, each patch's :func:`~mi_bezier.core.patch.normal_scale`.

The traversal's own per-lane buffers: a stack of 64-bit entries (:func:`pack_entry`), sized by
:func:`stack_size` (at most :data:`MAX_STACK_SIZE`), and beside it the sub-rectangle codes of
leaves split during traversal (:func:`sub_code`).

Functions named for both array kinds (:func:`pack_codes`, :func:`code_at`) take numpy or
Dr.Jit integers alike; Dr.Jit decoders take the types to decode in.
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ..core.subdivision import MAX_DEPTH, UV_BITS, UV_SCALE

# ---- Leaf criteria the kernel is sized on ----

#: Leaves this flat (control points within this fraction of the leaf's bounding-box diagonal
#: of its corners' bilinear patch, about 20° of bending) are solved by Newton from the
#: two-triangle start: a ray hits such a leaf at most once unless it grazes it. The kernel
#: sizes its residual tolerance and its per-ray splitting on this leaf size.
NEWTON_FLATNESS = 0.05

# ---- Child references ----

#: A reference with this bit is a leaf (its index in the low bits), without it an inner node.
LEAF_BIT = 0x80000000
#: On the traversal stack only: a leaf entry whose sub-rectangle code is in the sub stack.
SUB_BIT = 0x40000000
#: The index bits of a reference: at most ``LEAF_MASK`` leaves and nodes, so that no index
#: with both bits reads as :data:`EMPTY`.
LEAF_MASK = SUB_BIT - 1
#: An unused child slot.
EMPTY = 0xFFFFFFFF

# ---- Nodes ----

#: Words of a node (one 64-byte line).
NODE_WORDS = 16
#: First word of each field of a node: origin, step (three float32 each), low and high codes
#: (one word per axis), the four references.
NODE_ORIGIN, NODE_STEP, NODE_LOW, NODE_HIGH, NODE_REFS = 0, 3, 6, 9, 12
#: Bits of one code (a child's bound on a node's grid, an oriented box's width or angle).
CODE_BITS = 8
#: The largest code.
CODE_MAX = (1 << CODE_BITS) - 1
#: Steps of a node's grid over its children's extent: a high bound's first code is at most
#: this, which leaves the codes above it for the few steps outwards that the float32 decode
#: may need (see :func:`~mi_bezier.exact.build._quantize_nodes`).
NODE_STEPS = float(CODE_MAX - 2)
#: The smallest step of a node's grid and the smallest stored leaf diagonal: steps stay normal
#: float32 numbers (Dr.Jit's CPU kernels take subnormal operands as 0, which would collapse a
#: box onto its origin).
MIN_STEP = 1e-30

# ---- Leaf records ----

#: Words of a leaf record without an oriented box, and the words an oriented box adds.
LEAF_WORDS = 4
OBB_WORDS = 4
#: Word of each field of a leaf record (see the module docstring).
LEAF_PATCH, LEAF_CODE, LEAF_DIAGONAL, LEAF_BOX_CODES, LEAF_NORMAL, LEAF_BOX_LOW = \
    0, 1, 2, 3, 4, 5
#: Bits of the depth in a :func:`leaf_code`, and of each corner coordinate.
LEAF_DEPTH_BITS = 4
LEAF_CORNER_BITS = 14
#: Where the corner's ``U`` and ``V`` start in a :func:`leaf_code`.
LEAF_U_SHIFT = LEAF_DEPTH_BITS
LEAF_V_SHIFT = LEAF_DEPTH_BITS + LEAF_CORNER_BITS
#: Deepest leaf level a leaf record can name; deeper ``max_depth`` asks are capped here.
LEAF_CODE_DEPTH = LEAF_CORNER_BITS
#: Bits of each coordinate of an oriented box's normal code (:func:`encode_normal`), and its
#: largest value.
NORMAL_BITS = 10
NORMAL_MAX = (1 << NORMAL_BITS) - 1
#: Width steps of an oriented box: its extent along an axis is ``code * diagonal / OBB_STEPS``.
#: The padded extent is at most the stored diagonal times the axis' length (within
#: :data:`AXIS_LENGTH_ERROR` of 1), so a width's first code is at most
#: ``ceil(OBB_STEPS (1 + AXIS_LENGTH_ERROR)) = 253``, below :data:`CODE_MAX` by the steps up
#: that float32 rounding may need.
OBB_STEPS = float(CODE_MAX - 3)
#: Where the angle code sits in the word of the width codes.
OBB_ANGLE_SHIFT = 3 * CODE_BITS
#: Decoded oriented-box axes (:func:`obb_axes`, in float64) are unit vectors up to this
#: relative error (the 10-bit normal's rounding; checked over the codes in the tests).
AXIS_LENGTH_ERROR = 3e-3
#: The float32 decode of the axes differs from the float64 one by at most this (Euclidean
#: norm; checked in the tests): the build measures the bounds along the float64 axes, the
#: kernel tests the ray against the float32 ones.
AXIS_DECODE_ERROR = 5e-7
#: Pads of an oriented box: each bound moves out by ``OBB_PAD_DIAGONAL`` times the leaf's
#: diagonal plus ``OBB_PAD_MAGNITUDE`` times the largest coordinate magnitude of its control
#: points (:func:`obb_pad`); :func:`obb_pad_slack` checks them against the kernel's margins.
OBB_PAD_DIAGONAL = 1e-3
OBB_PAD_MAGNITUDE = 1e-5

# ---- Traversal stack ----

#: Deepest split of a leaf, during traversal, where the ray may meet it more than once (for a
#: :data:`NEWTON_FLATNESS` tree; coarser trees split deeper, :func:`max_sub_depth`).
MAX_SUB_DEPTH = 5
#: Resolution of a sub-rectangle code (:func:`sub_code`): 8 bits per parameter, so leaves are
#: split during traversal at most this deep.
SUB_CODE_DEPTH = 8
#: Bits of the depth in a sub-rectangle code; where its corner's ``su`` and ``sv`` start.
SUB_DEPTH_BITS = 4
SUB_U_SHIFT = SUB_DEPTH_BITS
SUB_V_SHIFT = SUB_DEPTH_BITS + SUB_CODE_DEPTH
#: Stack entries beyond the bound of :func:`stack_size`.
STACK_SPARE = 4
#: Stack sizes are rounded up to a multiple of this, so that trees of about the same depth
#: share a compiled kernel.
STACK_ROUNDING = 8
#: The largest per-lane traversal stack (entries of 12 bytes, in the kernel's local memory);
#: the build refuses a tree that would need more. Any tree the build makes fits: for ``N`` up
#: to ``2**30`` patches, a top tree of at most ``2 ceil(log4 N) + 7`` levels (surface-area
#: splits down to ``ceil(log4 N) + 6``, median splits below) over quadtrees of at most
#: :data:`LEAF_CODE_DEPTH` levels needs at most 192 entries.
MAX_STACK_SIZE = 256

#: The unit roundoff of float32.
FLOAT32_ROUNDOFF = 2.0 ** -24

if LEAF_DEPTH_BITS + 2 * LEAF_CORNER_BITS != 32 or LEAF_CODE_DEPTH >= 1 << LEAF_DEPTH_BITS \
        or LEAF_CODE_DEPTH > min(MAX_DEPTH, UV_BITS):
    raise AssertionError("the leaf code's fields do not fill one word")
if SUB_V_SHIFT + SUB_CODE_DEPTH > 32 or SUB_CODE_DEPTH >= 1 << SUB_DEPTH_BITS:
    raise AssertionError("the sub-rectangle code's fields do not fit one word")


# ---- Leaf codes ----

def leaf_code(uv_min, depth):
    """A leaf's parameter square in one word: ``depth | U << LEAF_U_SHIFT | V << LEAF_V_SHIFT``
    with ``(U, V)`` the lower corner in units of the side ``2**-depth`` (``depth`` at most
    :data:`LEAF_CODE_DEPTH`).

    Args:
        uv_min: ``(L, 2)`` int64 corners in units of ``1 / UV_SCALE``.
        depth: ``(L,)`` int64 levels.

    Returns:
        ``(L,)`` uint32.
    """
    shift = UV_BITS - depth
    U, V = uv_min[:, 0] >> shift, uv_min[:, 1] >> shift
    return (depth | (U << LEAF_U_SHIFT) | (V << LEAF_V_SHIFT)).astype(np.uint32)


def decode_leaf_code(code):
    """The inverse of :func:`leaf_code` (numpy): ``(uv_min, depth)``, ``(L, 2)`` and ``(L,)``
    int64, the corner in units of ``1 / UV_SCALE``."""
    code = np.asarray(code).astype(np.int64)
    depth = code & ((1 << LEAF_DEPTH_BITS) - 1)
    shift = UV_BITS - depth
    uv_min = np.stack([((code >> LEAF_U_SHIFT) & ((1 << LEAF_CORNER_BITS) - 1)) << shift,
                       (code >> LEAF_V_SHIFT) << shift], axis=1)
    return uv_min, depth


def leaf_cell(T, code):
    """A :func:`leaf_code` decoded in a kernel, exactly (dyadic): ``(u0, v0, side)``, ``Float``
    of the types ``T`` (with ``Float``, ``UInt32``); the side ``2**-depth`` is built from its
    float32 exponent bits (bias 127, 23 mantissa bits)."""
    depth = code & ((1 << LEAF_DEPTH_BITS) - 1)
    size = dr.reinterpret_array(T.Float, (127 - depth) << 23)
    u0 = T.Float((code >> LEAF_U_SHIFT) & ((1 << LEAF_CORNER_BITS) - 1)) * size
    return u0, T.Float(code >> LEAF_V_SHIFT) * size, size


def leaf_list(leaf_records) -> dict:
    """The leaves of a tree as plain numpy arrays, for a native builder or reader.

    Args:
        leaf_records: ``(L, words)`` uint32 leaf records (``Tree.leaf_records``).

    Returns:
        A dict of ``(L,)`` arrays: ``patch`` (uint32), ``depth`` (int64) and the parameter
        square ``u0``, ``v0``, ``u1``, ``v1`` (float64, exact).
    """
    records = np.asarray(leaf_records, dtype=np.uint32)
    uv_min, depth = decode_leaf_code(records[:, LEAF_CODE])
    side = (UV_SCALE >> depth).astype(np.float64)
    u0, v0 = uv_min[:, 0] / UV_SCALE, uv_min[:, 1] / UV_SCALE
    return dict(patch=records[:, LEAF_PATCH].copy(), depth=depth, u0=u0, v0=v0,
                u1=u0 + side / UV_SCALE, v1=v0 + side / UV_SCALE)


# ---- Codes packed a byte each ----

def pack_codes(codes):
    """Up to four :data:`CODE_BITS`-bit codes in one word, the first in the lowest byte
    (numpy or Dr.Jit integers)."""
    word = codes[0]
    for k in range(1, len(codes)):
        word = word | (codes[k] << (CODE_BITS * k))
    return word


def code_at(word, k):
    """Code ``k`` of a word of :func:`pack_codes` (numpy or Dr.Jit integers)."""
    return (word >> (CODE_BITS * k)) & CODE_MAX


# ---- Nodes ----

def decode_node_boxes(T, packets):
    """The four children's boxes of a node, as the kernel decodes them: child ``c``'s bound
    along axis ``k`` is ``fma(code, step_k, origin_k)`` in float32.

    Args:
        T: the types to decode in (``Float``, ``Array4f``).
        packets: the node's first three 4-word packets (``Array4u``: words 0-11).

    Returns:
        ``(lo, hi)``: three ``Array4f`` each (x, y, z), a lane per child.
    """
    words = [p[k] for p in packets for k in range(4)]
    f = lambda w: dr.reinterpret_array(T.Float, w)                  # noqa: E731
    origin = [f(words[NODE_ORIGIN + k]) for k in range(3)]
    step = [f(words[NODE_STEP + k]) for k in range(3)]

    def bound(k, word):
        return T.Array4f(*(dr.fma(T.Float(code_at(word, c)), step[k], origin[k])
                           for c in range(4)))
    return (tuple(bound(k, words[NODE_LOW + k]) for k in range(3)),
            tuple(bound(k, words[NODE_HIGH + k]) for k in range(3)))


def decode_nodes(node_q):
    """All nodes of ``node_q`` decoded in numpy, bit for bit as :func:`decode_node_boxes`
    (``code * step`` is exact in float64, so rounding the sum once is the fused result).

    Returns:
        ``(lo, hi, refs)``: ``(M, 4, 3)`` float32 child boxes and ``(M, 4)`` uint32 references.
    """
    q = np.asarray(node_q, dtype=np.uint32).reshape(-1, NODE_WORDS)
    origin = q[:, NODE_ORIGIN:NODE_ORIGIN + 3].view(np.float32).astype(np.float64)
    step = q[:, NODE_STEP:NODE_STEP + 3].view(np.float32).astype(np.float64)
    child = np.arange(4, dtype=np.uint32)

    def bound(first):
        codes = code_at(q[:, first:first + 3, None], child)               # (M, 3, 4)
        return (origin[:, :, None] + codes * step[:, :, None]).astype(np.float32) \
            .transpose(0, 2, 1)
    return bound(NODE_LOW), bound(NODE_HIGH), q[:, NODE_REFS:NODE_REFS + 4]


# ---- Oriented boxes ----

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


def encode_normal(n, UInt32):
    """The normal word of an oriented box: each coordinate of the unit ``n`` (a Dr.Jit
    three-vector) rounded to one of ``NORMAL_MAX + 1`` codes over ``[-1, 1]``, the three in
    :data:`NORMAL_BITS`-bit fields from the lowest."""
    codes = [UInt32(dr.clip(dr.round((n[k] + 1.0) * (0.5 * NORMAL_MAX)), 0.0,
                            float(NORMAL_MAX))) for k in range(3)]
    return codes[0] | (codes[1] << NORMAL_BITS) | (codes[2] << (2 * NORMAL_BITS))


def decode_normal(normal_word, Float, Array3):
    """The normal of :func:`encode_normal`: each code ``c`` decodes to ``c * 2/NORMAL_MAX - 1``
    (an odd multiple of ``1/NORMAL_MAX``, never 0)."""
    return Array3(*(dr.fma(Float((normal_word >> (NORMAL_BITS * k)) & NORMAL_MAX),
                           2.0 / NORMAL_MAX, -1.0) for k in range(3)))


def encode_angle(slope, UInt32):
    """The angle code of an oriented box: the tangent ``slope`` in ``[-1, 1]`` of its first
    axis' angle in the basis of the decoded normal, rounded to one of ``CODE_MAX + 1`` codes."""
    return UInt32(dr.clip(dr.round((slope + 1.0) * (0.5 * CODE_MAX)), 0.0, float(CODE_MAX)))


def obb_axes(normal_word, angle_code, Float, Array3):
    """The three axes of a leaf's oriented box, decoded from its codes: the normal ``n``
    (:func:`decode_normal`), ``a1 = b1 + s b2`` in the plane of the basis ``(b1, b2)`` of
    ``n`` (:func:`orthonormal_basis`), with ``s = angle_code * 2/CODE_MAX - 1`` (the tangent of
    the angle: the box being the same for ``a1`` and ``a2``, any angle is one of
    ``[-45, 45]`` degrees), scaled by ``1 / sqrt(1 + s²)``, and ``a2 = n x a1``. The axes are
    unit vectors up to :data:`AXIS_LENGTH_ERROR` (the slab test needs none); the build measures
    the bounds along the axes this decode gives in float64.

    Args:
        normal_word: ``UInt32`` of the backend; angle_code: ``UInt32`` in ``[0, CODE_MAX]``.
        Float, Array3: the Dr.Jit types to decode in.

    Returns:
        ``(a1, a2, n)``.
    """
    n = decode_normal(normal_word, Float, Array3)
    s = dr.fma(Float(angle_code), 2.0 / CODE_MAX, -1.0)
    r = dr.rsqrt(dr.fma(s, s, 1.0))
    b1, b2 = orthonormal_basis(n, Array3)
    a1 = Array3(dr.fma(b2.x, s, b1.x) * r, dr.fma(b2.y, s, b1.y) * r,
                dr.fma(b2.z, s, b1.z) * r)
    return a1, dr.cross(n, a1), n


def decode_obb(T, head, box):
    """A leaf's oriented box as the kernel decodes it: its axes (:func:`obb_axes`, float32)
    and per axis ``(low, high)``, the high bound ``fma(width, diagonal / OBB_STEPS, low)``.

    Args:
        T: the types to decode in (``Float``, ``Array3f``).
        head, box: the record's two 4-word packets (``Array4u``: words 0-3 and 4-7).

    Returns:
        ``(axes, bounds)``: three ``Array3f`` and three ``(low, high)`` pairs of ``Float``.
    """
    f = lambda w: dr.reinterpret_array(T.Float, w)                  # noqa: E731
    codes = head[LEAF_BOX_CODES]
    axes = obb_axes(box[LEAF_NORMAL - LEAF_WORDS], codes >> OBB_ANGLE_SHIFT, T.Float,
                    T.Array3f)
    step = f(head[LEAF_DIAGONAL]) * (1.0 / OBB_STEPS)
    lows = [f(box[LEAF_BOX_LOW - LEAF_WORDS + k]) for k in range(3)]
    return axes, [(lo, dr.fma(T.Float(code_at(codes, k)), step, lo))
                  for k, lo in enumerate(lows)]


def obb_high(width, step, low):
    """The lower of the two float32 roundings of ``fma(width, step, low)`` (fused, or product
    and sum rounded apart), in numpy: what a decode of a high bound reaches whether or not the
    decoding machine fuses it."""
    fused = (width * step.astype(np.float64) + low).astype(np.float32)
    apart = np.asarray(width).astype(np.float32) * step + low
    return np.minimum(fused, apart)


def obb_pad(diagonal, magnitude):
    """How far each bound of an oriented box is moved out: ``OBB_PAD_DIAGONAL`` of the
    leaf's ``diagonal`` plus ``OBB_PAD_MAGNITUDE`` of its control points' largest coordinate
    ``magnitude`` (numpy)."""
    return OBB_PAD_DIAGONAL * diagonal + OBB_PAD_MAGNITUDE * magnitude


def obb_pad_slack(residual_relative, residual_rounding, border_margin, origin_margin):
    """How many times the oriented box's pads (and the kernel's margin) exceed the reach of a
    root that the leaf step accepts: the oriented box drops no leaf where such a root lies
    when all three are above 1.

    A leaf step accepts a point ``X = S(u, v)`` within its residual tolerance ``tol`` of the
    ray, at ``(u, v)`` in the leaf's square widened by ``border_margin`` of its side at the
    patch's border (inside the patch a root beyond the leaf's square is the neighbouring
    leaf's, whose box holds it). With ``D`` the leaf's diagonal, ``M`` its control points'
    largest coordinate magnitude and ``O`` the ray origin's, along an axis of length at most
    ``1 + AXIS_LENGTH_ERROR``, the ray's point nearest ``X`` lies beyond the exact box by at
    most ``(1 + AXIS_LENGTH_ERROR) (tol + 6 e (1 + 2 e)² D)`` with ``e = border_margin`` (a
    cubic's derivative is at most 3 times its control points' differences, which the box's
    diagonal bounds; once along ``u`` and once along ``v``), where
    ``tol <= residual_relative D' + residual_rounding |z|`` with the stored diagonal
    ``D' <= (1 + 2 OBB_PAD_DIAGONAL) D + 2 OBB_PAD_MAGNITUDE M`` (where its rounding makes the
    build double it, the step is below an ulp of ``M`` and the magnitude term dominates) and
    the distance along the ray ``|z| <= sqrt(3) (M + O)``. The kernel's float32 axes move the
    projections of the control points and of the origin by ``AXIS_DECODE_ERROR`` of their
    norms (at most ``sqrt(3) M``, ``sqrt(3) O``), and the origin's projection rounds by about
    four float32 roundings of ``sqrt(3) O``. The pads take the ``D`` and ``M`` terms, the
    kernel's ``origin_margin`` the ``O`` terms.

    Args:
        residual_relative: the residual tolerance per unit of the stored diagonal.
        residual_rounding: the residual tolerance per unit of distance along the ray.
        border_margin: accepted overshoot past the patch's border, in leaf units.
        origin_margin: the kernel's margin per unit of the origin's magnitude.

    Returns:
        ``(diagonal, magnitude, origin)``: the ratio of each pad (margin) to the reach it
        must cover.
    """
    axis = 1.0 + AXIS_LENGTH_ERROR
    root3 = math.sqrt(3.0)
    reach_d = axis * (residual_relative * (1.0 + 2.0 * OBB_PAD_DIAGONAL)
                      + 6.0 * border_margin * (1.0 + 2.0 * border_margin) ** 2)
    reach_m = axis * (residual_relative * 2.0 * OBB_PAD_MAGNITUDE + root3 * residual_rounding) \
        + root3 * AXIS_DECODE_ERROR
    reach_o = axis * root3 * residual_rounding + root3 * (AXIS_DECODE_ERROR
                                                          + 4.0 * FLOAT32_ROUNDOFF * axis)
    return OBB_PAD_DIAGONAL / reach_d, OBB_PAD_MAGNITUDE / reach_m, origin_margin / reach_o


# ---- Traversal stack ----

def pack_entry(T, ref, t):
    """A stack entry: the reference ``ref`` in the low 32 bits, the bits of the (non-negative)
    entry distance ``t`` in the high ones, so that entries order by distance like their high
    halves."""
    return T.UInt64(ref) | (T.UInt64(dr.reinterpret_array(T.UInt32, t)) << 32)


def entry_ref(T, entry):
    """The reference of a :func:`pack_entry` entry."""
    return T.UInt32(entry & 0xFFFFFFFF)


def entry_distance_bits(T, entry):
    """The bits of the entry distance of a :func:`pack_entry` entry (``UInt32``)."""
    return T.UInt32(entry >> 32)


def sub_code(depth, su, sv):
    """A sub-rectangle of a leaf split during traversal in one word:
    ``depth | su << SUB_U_SHIFT | sv << SUB_V_SHIFT``, its corner ``(su, sv)`` in units of
    ``2**-SUB_CODE_DEPTH`` of the leaf (0: the whole leaf)."""
    return depth | (su << SUB_U_SHIFT) | (sv << SUB_V_SHIFT)


def sub_depth(sub):
    """The depth of a :func:`sub_code`."""
    return sub & ((1 << SUB_DEPTH_BITS) - 1)


def sub_corner(sub, k):
    """Coordinate ``k`` (0: ``su``, 1: ``sv``) of the corner of a :func:`sub_code`."""
    return (sub >> (SUB_U_SHIFT if k == 0 else SUB_V_SHIFT)) & ((1 << SUB_CODE_DEPTH) - 1)


def max_sub_depth(curvature: float) -> int:
    """How deep a leaf of a tree with this ``curvature`` may be split during traversal:
    :data:`MAX_SUB_DEPTH`, one level deeper for each doubling of ``curvature`` over
    :data:`NEWTON_FLATNESS` (leaves grow like the flatness), so that the smallest sub-leaves
    are as small as a :data:`NEWTON_FLATNESS` tree's; at most :data:`SUB_CODE_DEPTH`. (The
    ``1e-9`` keeps a ratio that is a power of two, up to rounding, from a level more.)"""
    ratio = max(curvature, NEWTON_FLATNESS) / NEWTON_FLATNESS
    return min(SUB_CODE_DEPTH, MAX_SUB_DEPTH + int(np.ceil(np.log2(ratio) - 1e-9)))


def stack_size(levels: int, sub_depth_limit: int) -> int:
    """Entries of the per-lane traversal stack of a tree whose deepest path from the root has
    ``levels`` levels (its leaf included) and whose leaves may be split ``sub_depth_limit``
    deep: a node visit pushes at most its three farther children, and the pushes of one level
    stay below those of the next (last in, first out), so a path holds at most three per
    level; a split pushes its four sub-rectangles, one of which is split next. Plus
    :data:`STACK_SPARE`, rounded up to a multiple of :data:`STACK_ROUNDING`.

    Raises:
        ValueError: more than :data:`MAX_STACK_SIZE` entries.
    """
    size = 3 * int(levels) + 4 * int(sub_depth_limit) + STACK_SPARE
    size = -(-size // STACK_ROUNDING) * STACK_ROUNDING
    if size > MAX_STACK_SIZE:
        raise ValueError(f"the tree is too deep for the traversal stack ({levels} levels need "
                         f"{size} entries, at most {MAX_STACK_SIZE})")
    return size


# ---- For a native core ----

def format_constants() -> dict:
    """Every number of the formats above as a plain dict of ints and floats (upper-case
    names as here), to hand to native code at construction."""
    return {name: value for name, value in globals().items()
            if name.isupper() and isinstance(value, (int, float)) and not isinstance(value, bool)}


__all__ = ["decode_leaf_code", "decode_node_boxes", "decode_nodes", "decode_normal",
           "decode_obb", "encode_angle", "encode_normal", "format_constants", "leaf_cell",
           "leaf_code", "leaf_list", "obb_axes", "obb_high", "obb_pad", "obb_pad_slack",
           "orthonormal_basis", "pack_codes", "code_at", "pack_entry", "entry_ref",
           "entry_distance_bits", "stack_size", "max_sub_depth", "sub_code", "sub_depth",
           "sub_corner"]
