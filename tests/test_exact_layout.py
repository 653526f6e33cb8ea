"""The exact backend's binary contract (:mod:`mi_bezier.exact.layout`): every word format
round-trips from its encoder to the decoders the kernel runs (Dr.Jit, LLVM) and the numpy
ones a native core may use, at the extremes of every field; the oriented box's axes are as
close to unit length and to their float64 decode as the contract says; the stack size is one
formula with a guard the build obeys; the oriented box's pads exceed the kernel's margins;
the constants come as one plain dict."""

import drjit as dr
import drjit.llvm as L
import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects a working LLVM)
from mi_bezier import models
from mi_bezier.core.subdivision import UV_BITS, UV_SCALE
from mi_bezier.exact import build, kernel, layout
from mi_bezier.exact.build import build_tree

T = kernel.Types(dr.JitBackend.LLVM)


def unit_vectors(count, seed):
    """Random unit vectors, the six axis directions and the eight diagonals first."""
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(count, 3))
    special = np.concatenate([np.eye(3), -np.eye(3),
                              np.stack(np.meshgrid(*[[-1.0, 1.0]] * 3), -1).reshape(-1, 3)])
    n[:special.shape[0]] = special
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test01_leaf_code_round_trip():
    """``leaf_code`` decodes to its depth and corner in numpy and in the kernel (exact dyadic
    corner and side), and to the leaf list's squares, from depth 0 to the deepest code,
    corners 0 and the last one of their level included."""
    rng = np.random.default_rng(3)
    depth = rng.integers(0, layout.LEAF_CODE_DEPTH + 1, 600)
    depth[:4] = (0, layout.LEAF_CODE_DEPTH, layout.LEAF_CODE_DEPTH, 1)
    corner = rng.integers(0, 1 << 30, (600, 2)) % (1 << depth)[:, None]
    corner[1] = 0
    corner[2] = (1 << layout.LEAF_CODE_DEPTH) - 1
    corner[3] = (1, 0)
    uv_min = corner << (UV_BITS - depth)[:, None]
    code = layout.leaf_code(uv_min, depth)
    assert code.dtype == np.uint32
    back, back_depth = layout.decode_leaf_code(code)
    np.testing.assert_array_equal(back_depth, depth)
    np.testing.assert_array_equal(back, uv_min)
    u0, v0, side = layout.leaf_cell(T, T.UInt32(code))
    np.testing.assert_array_equal(side.numpy(), 2.0 ** -depth)
    np.testing.assert_array_equal(u0.numpy(), corner[:, 0] * 2.0 ** -depth)
    np.testing.assert_array_equal(v0.numpy(), corner[:, 1] * 2.0 ** -depth)
    records = np.zeros((code.size, layout.LEAF_WORDS), np.uint32)
    records[:, layout.LEAF_PATCH] = np.arange(code.size)
    records[:, layout.LEAF_CODE] = code
    leaves = layout.leaf_list(records)
    np.testing.assert_array_equal(leaves["patch"], np.arange(code.size))
    np.testing.assert_array_equal(leaves["depth"], depth)
    for name, value in (("u0", corner[:, 0]), ("v0", corner[:, 1]),
                        ("u1", corner[:, 0] + 1), ("v1", corner[:, 1] + 1)):
        np.testing.assert_array_equal(leaves[name], value * 2.0 ** -depth)


def test02_leaf_list_of_a_tree():
    """The leaf list of a built tree gives the tree's own leaves (patch, depth, squares)."""
    tree = build_tree(models.vase(), 0.05)
    leaves, listed = tree.leaves, layout.leaf_list(tree.leaf_records)
    np.testing.assert_array_equal(listed["patch"], leaves.patch_index)
    np.testing.assert_array_equal(listed["depth"], leaves.depth)
    side = (UV_SCALE >> leaves.depth) / UV_SCALE
    np.testing.assert_array_equal(listed["u0"], leaves.uv_min[:, 0] / UV_SCALE)
    np.testing.assert_array_equal(listed["v1"], leaves.uv_min[:, 1] / UV_SCALE + side)


def test03_references():
    """A leaf reference keeps its index and is told from an inner node's; no index a tree can
    have reads as ``EMPTY``, with or without the stack's ``SUB_BIT``."""
    index = np.array([0, 1, 12345, layout.LEAF_MASK - 1], np.uint64)
    for bits in (layout.LEAF_BIT, layout.LEAF_BIT | layout.SUB_BIT):
        ref = index | np.uint64(bits)
        np.testing.assert_array_equal(ref & np.uint64(layout.LEAF_MASK), index)
        assert np.all(ref & np.uint64(layout.LEAF_BIT)) and np.all(ref != layout.EMPTY)
    assert np.all((index & np.uint64(layout.LEAF_BIT)) == 0)
    assert layout.LEAF_MASK & (layout.LEAF_BIT | layout.SUB_BIT) == 0


def test04_packed_codes_round_trip():
    """Four codes in a word come back from ``code_at``, in numpy and in Dr.Jit, for every
    slot at 0 and at ``CODE_MAX``."""
    rng = np.random.default_rng(4)
    codes = rng.integers(0, layout.CODE_MAX + 1, (1000, 4))
    codes[:8] = np.kron(np.eye(4, dtype=np.int64), [[1], [0]]) * layout.CODE_MAX
    codes[8] = layout.CODE_MAX
    word = layout.pack_codes([codes[:, k] for k in range(4)]).astype(np.uint32)
    jit = layout.pack_codes([T.UInt32(codes[:, k].astype(np.uint32)) for k in range(4)])
    np.testing.assert_array_equal(jit.numpy(), word)
    for k in range(4):
        np.testing.assert_array_equal(layout.code_at(word, k), codes[:, k])
        np.testing.assert_array_equal(layout.code_at(jit, k).numpy(), codes[:, k])


def test05_nodes_decode_alike():
    """A node's children decode alike in the kernel (``decode_node_boxes``, float32 fma) and
    in numpy (``decode_nodes``), bit for bit: on a real tree and on words with codes 0 and
    ``CODE_MAX`` on grids of every scale."""
    tree = build_tree(np.concatenate([models.backdrop(), models.vase() * 0.5]), 0.05)
    rng = np.random.default_rng(5)
    M = 4000
    synthetic = rng.integers(0, 1 << 32, (M, layout.NODE_WORDS), dtype=np.uint64)
    synthetic[:, layout.NODE_ORIGIN:layout.NODE_STEP + 3] = np.concatenate(
        [rng.normal(size=(M, 3)) * 10.0 ** rng.uniform(-5, 7, (M, 1)),
         10.0 ** rng.uniform(-20, 3, (M, 3))], axis=1).astype(np.float32).view(np.uint32)
    synthetic[0, layout.NODE_LOW:layout.NODE_HIGH + 3] = 0
    synthetic[1, layout.NODE_LOW:layout.NODE_HIGH + 3] = 0xFFFFFFFF
    words = np.concatenate([tree.node_q, synthetic.astype(np.uint32).reshape(-1)])
    lo, hi, refs = layout.decode_nodes(words)
    node = L.UInt32(np.arange(words.size // layout.NODE_WORDS, dtype=np.uint32))
    packets = [dr.gather(T.Array4u, L.UInt32(words), node * 4 + k) for k in range(3)]
    jit_lo, jit_hi = layout.decode_node_boxes(T, packets)
    for k in range(3):
        np.testing.assert_array_equal(jit_lo[k].numpy().T, lo[:, :, k])
        np.testing.assert_array_equal(jit_hi[k].numpy().T, hi[:, :, k])
    np.testing.assert_array_equal(refs[:tree.node_count],
                                  tree.node_q.reshape(-1, 16)[:, layout.NODE_REFS:])
    origin = words.reshape(-1, layout.NODE_WORDS)[:, :3].view(np.float32)
    np.testing.assert_array_equal(lo[tree.node_count], origin[tree.node_count][None].repeat(4, 0))


def test06_normal_and_angle_round_trip():
    """A unit normal's codes decode within half a step (``1 / NORMAL_MAX``) of each
    coordinate, never to 0, and -1 and 1 to themselves; a slope in ``[-1, 1]`` within half an
    angle step (``1 / CODE_MAX``), its ends and 0 to themselves or a half step off."""
    n = unit_vectors(20000, 6)
    word = layout.encode_normal(L.Array3f64(*n.T), L.UInt32)
    decoded = np.array(layout.decode_normal(word, L.Float64, L.Array3f64).numpy()).T
    assert np.all(np.abs(decoded - n) <= 1.0 / layout.NORMAL_MAX + 1e-15)
    assert np.all(decoded != 0.0)
    ends = n[:6] != 0.0
    np.testing.assert_array_equal(decoded[:6][ends], n[:6][ends])
    codes = (word.numpy()[:, None] >> (layout.NORMAL_BITS * np.arange(3))) & layout.NORMAL_MAX
    assert codes.min() == 0 and codes.max() == layout.NORMAL_MAX
    slope = np.concatenate([[-1.0, 0.0, 1.0], np.random.default_rng(6).uniform(-1, 1, 5000)])
    angle = layout.encode_angle(L.Float64(slope), L.UInt32).numpy()
    assert angle[0] == 0 and angle[2] == layout.CODE_MAX
    back = angle * (2.0 / layout.CODE_MAX) - 1.0
    assert np.all(np.abs(back - slope) <= 1.0 / layout.CODE_MAX + 1e-15)


def test07_axes_lengths_and_float32_decode():
    """Over the normals the encoder gives and every angle code, the decoded axes are unit
    vectors up to ``AXIS_LENGTH_ERROR`` (the slab test needs neither unit nor orthogonal
    axes; their lengths size the width codes), and the kernel's float32 decode lies within
    ``AXIS_DECODE_ERROR`` of the float64 one the build measures with."""
    n = unit_vectors(60000, 7)
    word = layout.encode_normal(L.Array3f64(*n.T), L.UInt32).numpy()
    angles = np.arange(layout.CODE_MAX + 1, dtype=np.uint32)
    word = np.repeat(word[:3000], angles.size)
    angle = np.tile(angles, word.size // angles.size)
    word = np.concatenate([word, layout.encode_normal(L.Array3f64(*n.T), L.UInt32).numpy()])
    angle = np.concatenate([angle, np.random.default_rng(7).integers(0, 256, n.shape[0])])
    a64 = layout.obb_axes(L.UInt32(word), L.UInt32(angle.astype(np.uint32)), L.Float64,
                          L.Array3f64)
    a32 = layout.obb_axes(L.UInt32(word), L.UInt32(angle.astype(np.uint32)), L.Float, L.Array3f)
    axes64 = [np.array(a.numpy()).T for a in a64]
    for a, b in zip(axes64, a32):
        assert np.abs(np.linalg.norm(a, axis=1) - 1.0).max() <= layout.AXIS_LENGTH_ERROR
        b = np.array(b.numpy()).T.astype(np.float64)
        assert np.linalg.norm(a - b, axis=1).max() <= layout.AXIS_DECODE_ERROR


def test08_oriented_box_words():
    """A tree's oriented boxes as the kernel decodes them (``decode_obb``): its low bounds
    are the stored float32 ones, its high bounds at or above ``obb_high`` (what any machine's
    decode reaches), its widths within ``CODE_MAX``, its axes those of ``obb_axes``."""
    tree = build_tree(models.vase(), 0.05, oriented_boxes=True)
    rec = tree.leaf_records
    leaf = L.UInt32(np.arange(tree.leaf_count, dtype=np.uint32))
    buffer = L.UInt32(tree.leaf_data)
    head, box = (dr.gather(T.Array4u, buffer, leaf * 2 + k) for k in range(2))
    axes, bounds = layout.decode_obb(T, head, box)
    low = rec[:, layout.LEAF_BOX_LOW:layout.LEAF_BOX_LOW + 3].view(np.float32)
    step = tree.leaf_diagonal * np.float32(1.0 / layout.OBB_STEPS)
    for k, (lo, hi) in enumerate(bounds):
        np.testing.assert_array_equal(lo.numpy(), low[:, k])
        width = layout.code_at(rec[:, layout.LEAF_BOX_CODES], k)
        assert width.max() <= layout.CODE_MAX
        assert np.all(hi.numpy() >= layout.obb_high(width, step, low[:, k]))
    expected = layout.obb_axes(L.UInt32(rec[:, layout.LEAF_NORMAL]),
                               L.UInt32(rec[:, layout.LEAF_BOX_CODES] >> layout.OBB_ANGLE_SHIFT),
                               T.Float, T.Array3f)
    for a, b in zip(axes, expected):
        np.testing.assert_array_equal(np.array(a.numpy()), np.array(b.numpy()))


def test09_stack_entries_and_sub_codes_round_trip():
    """A stack entry gives back its reference and the bits of its distance (0, the smallest
    float, 1, the largest, infinity), and entries order like their distances; a sub-rectangle
    code gives back its depth and corner, to the deepest level and the last corner, and the
    kernel's sub-rectangle sits there."""
    refs = np.array([0, 1, layout.LEAF_MASK - 1, (layout.LEAF_MASK - 1) | layout.LEAF_BIT |
                     layout.SUB_BIT, layout.EMPTY], np.uint32)
    t = np.array([0.0, np.finfo(np.float32).tiny, 1.0, np.finfo(np.float32).max, np.inf],
                 np.float32)
    ref, dist = np.repeat(refs, t.size), np.tile(t, refs.size)
    entry = layout.pack_entry(T, T.UInt32(ref), T.Float(dist))
    np.testing.assert_array_equal(layout.entry_ref(T, entry).numpy(), ref)
    bits = layout.entry_distance_bits(T, entry).numpy()
    np.testing.assert_array_equal(bits.view(np.float32), dist)
    assert np.all(np.diff(bits.reshape(refs.size, t.size).astype(np.int64), axis=1) > 0)

    depth = np.repeat(np.arange(layout.SUB_CODE_DEPTH + 1), 3)
    top = (1 << layout.SUB_CODE_DEPTH) - 1
    su = np.tile([0, top, 1], layout.SUB_CODE_DEPTH + 1)
    sv = np.tile([top, 0, top], layout.SUB_CODE_DEPTH + 1)
    code = T.UInt32(layout.sub_code(depth, su, sv).astype(np.uint32))
    np.testing.assert_array_equal(layout.sub_depth(code).numpy(), depth)
    np.testing.assert_array_equal(layout.sub_corner(code, 0).numpy(), su)
    np.testing.assert_array_equal(layout.sub_corner(code, 1).numpy(), sv)
    rect = kernel._sub_rect(code, T)
    unit = 2.0 ** -layout.SUB_CODE_DEPTH
    np.testing.assert_array_equal(rect.a_u.numpy(), su * unit)
    np.testing.assert_array_equal(rect.side.numpy(), 2.0 ** -depth)


def test10_stack_size_formula_and_guard(monkeypatch):
    """The stack holds three entries per level and four per level of splitting, plus the
    spare, rounded; the build refuses a tree whose stack would exceed ``MAX_STACK_SIZE``
    (rather than let the kernel write past its local array), and the sub-depth grows one
    level per doubling of the curvature, up to the sub-code's resolution."""
    assert layout.stack_size(10, 5) == 56 and layout.stack_size(4, 5) == 40
    for levels in range(1, 40):
        for sub in (5, 8):
            size = layout.stack_size(levels, sub)
            assert size >= 3 * levels + 4 * sub and size % layout.STACK_ROUNDING == 0
    with pytest.raises(ValueError, match="too deep"):
        layout.stack_size(100, 8)
    assert layout.max_sub_depth(0.0) == layout.max_sub_depth(layout.NEWTON_FLATNESS) == \
        layout.MAX_SUB_DEPTH
    assert layout.max_sub_depth(2 * layout.NEWTON_FLATNESS) == layout.MAX_SUB_DEPTH + 1
    assert layout.max_sub_depth(1e9) == layout.SUB_CODE_DEPTH
    cp = np.repeat(models.torus()[:1], 64, axis=0)
    tree = build_tree(cp, 0.2)
    monkeypatch.setattr(layout, "MAX_STACK_SIZE", tree.stack_size - layout.STACK_ROUNDING)
    with pytest.raises(ValueError, match="too deep for the traversal stack"):
        build_tree(cp, 0.2)


def test11_padding_exceeds_the_kernel_margins():
    """The oriented box's pads and the kernel's origin margin exceed the reach of a root the
    leaf step accepts, for the kernel's own constants (the kernel checks it on import), and
    the check fails where a margin outgrows them."""
    args = (kernel.RESIDUAL_RELATIVE, kernel.RESIDUAL_ROUNDING, kernel.BORDER_MARGIN,
            kernel.OBB_ORIGIN_MARGIN)
    assert min(layout.obb_pad_slack(*args)) > 1.0
    wider_border = (args[0], args[1], 3.0 * kernel.BORDER_MARGIN, args[3])
    assert layout.obb_pad_slack(*wider_border)[0] < 1.0
    coarser_rounding = (args[0], 10.0 * kernel.RESIDUAL_ROUNDING, args[2], args[3])
    assert max(layout.obb_pad_slack(*coarser_rounding)[1:]) < 1.0


def test12_format_constants_for_native_code():
    """``format_constants`` is a plain dict of numbers holding every field a native reader
    needs, equal to the module's values."""
    constants = layout.format_constants()
    assert all(type(v) in (int, float) for v in constants.values())
    for name in ("LEAF_BIT", "SUB_BIT", "LEAF_MASK", "EMPTY", "NODE_WORDS", "NODE_ORIGIN",
                 "NODE_STEP", "NODE_LOW", "NODE_HIGH", "NODE_REFS", "CODE_BITS", "CODE_MAX",
                 "LEAF_WORDS", "OBB_WORDS", "LEAF_PATCH", "LEAF_CODE", "LEAF_DIAGONAL",
                 "LEAF_BOX_CODES", "LEAF_NORMAL", "LEAF_BOX_LOW", "LEAF_DEPTH_BITS",
                 "LEAF_CORNER_BITS", "LEAF_U_SHIFT", "LEAF_V_SHIFT", "NORMAL_BITS",
                 "NORMAL_MAX", "OBB_STEPS", "OBB_ANGLE_SHIFT", "UV_BITS", "NEWTON_FLATNESS"):
        assert constants[name] == getattr(layout, name)
    assert build.LEAF_WORDS == constants["LEAF_WORDS"]
