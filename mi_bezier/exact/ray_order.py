"""Ray order for SIMD coherence: similar rays side by side before an evaluated query.

A CPU kernel runs the traversal on packets of neighbouring lanes (8 on AVX2), and a packet
takes as long as its slowest lane. Rays in random order (random origins and directions,
shadow rays towards random directions) put unrelated rays in a packet, whose lanes then
descend different paths and mostly wait for one another; camera rays in their rows do not.

:func:`coherent_order` sorts such rays by a Morton code of their origin's cell in the rays'
bounding box and of their direction's cell in the octahedral map (a stable radix sort,
:func:`sort_keys`); rays that already come grouped (most neighbours in one cell, as a
camera's rows) keep their order. Only the evaluated queries
(:func:`~mi_bezier.exact.kernel.trace_evaluated`) reorder: a query traced into a render's
kernel cannot.
"""

from __future__ import annotations

import drjit as dr

#: Bits per coordinate of the key: the origin's cell (three coordinates) and the direction's
#: cell in the octahedral map (two), so ``5 * ORDER_BITS`` bits.
ORDER_BITS = 4
#: Rays count as already grouped when at least this fraction of neighbours share a cell.
GROUPED_FRACTION = 0.5
#: Fewer rays than this are not reordered (the sort would cost more than it saves).
MIN_RAYS = 1 << 14


def cell_keys(T, o, d, active):
    """The Morton code of each ray's cells (``UInt32``; inactive rays get the largest).

    Args:
        T: the :class:`~mi_bezier.exact.kernel.Types` of the rays' backend.
        o, d: origins and directions (``Array3f``, one width).
        active: lane mask; inactive rays do not widen the origins' box.
    """
    width = dr.width(o)
    cells = 1 << ORDER_BITS
    coords = []
    for c in o:
        lo = dr.min(dr.select(active, c, dr.inf))
        hi = dr.max(dr.select(active, c, -dr.inf))
        span = hi - lo
        scale = dr.select(dr.isfinite(span) & (span > 0.0), cells / span, 0.0)
        coords.append(_cell(T, active, (c - lo) * scale, cells))
    # Octahedral map of the direction, onto [-1, 1]^2.
    norm = dr.abs(d.x) + dr.abs(d.y) + dr.abs(d.z)
    norm = dr.select(active & (norm > 0.0), norm, 1.0)
    px, py = d.x / norm, d.y / norm
    fold = d.z < 0.0
    px, py = (dr.select(fold, dr.copysign(1.0 - dr.abs(py), px), px),
              dr.select(fold, dr.copysign(1.0 - dr.abs(px), py), py))
    for p in (px, py):
        coords.append(_cell(T, active, (p + 1.0) * (0.5 * cells), cells))
    key = dr.zeros(T.UInt32, width)
    for bit in range(ORDER_BITS - 1, -1, -1):
        for c in coords:
            key = (key << 1) | ((c >> bit) & 1)
    return dr.select(active, key, (1 << (len(coords) * ORDER_BITS)) - 1)


def _cell(T, active, x, cells):
    """``x`` as a cell index in ``[0, cells)``: 0 where inactive or not finite (rays the
    traversal refuses), so that a key never exceeds its bits (the radix passes index their
    histograms with it)."""
    x = dr.select(active & dr.isfinite(x), x, 0.0)
    return T.UInt32(dr.clip(x, 0.0, cells - 1.0)) & (cells - 1)


def grouped(T, key) -> bool:
    """Whether most neighbouring rays share a cell already (:data:`GROUPED_FRACTION`)."""
    width = dr.width(key)
    following = dr.gather(T.UInt32, key, dr.minimum(dr.arange(T.UInt32, width) + 1,
                                                    width - 1))
    return dr.count(key == following)[0] >= GROUPED_FRACTION * width


def scatters_masked(T, width) -> bool:
    """Whether Dr.Jit masks scatters to a wavefront of ``width`` here: in the body of an
    evaluated loop or conditional it pushes the active lanes onto its mask stack, and a
    scatter from an inactive lane does not happen. The answers of reordered rays go back to
    the caller's order by such a scatter, so reordering must not happen there (the unwritten
    entries of that inverse permutation would make out-of-range gathers, which crash the
    process). One scatter of ``width`` ones, counted."""
    probe = dr.zeros(T.UInt32, width)
    dr.scatter(probe, T.UInt32(1), dr.arange(T.UInt32, width))
    return dr.count(probe == 0)[0] > 0


def coherent_order(T, o, d, active):
    """A permutation that puts similar rays side by side, or ``None`` where the given order
    is as good (few rays, or rays already grouped) or must stay (where Dr.Jit masks
    scatters: :func:`scatters_masked`).

    Args:
        T: the :class:`~mi_bezier.exact.kernel.Types` of the rays' backend.
        o, d: origins and directions (``Array3f``, one width, evaluated or not).
        active: lane mask.

    Returns:
        ``UInt32`` indices: position ``k`` of the new order holds ray ``order[k]``; or
        ``None``.
    """
    if dr.width(o) < MIN_RAYS or scatters_masked(T, dr.width(o)):
        return None
    key = cell_keys(T, o, d, active)
    dr.eval(key)
    if grouped(T, key):
        return None
    return sort_keys(T, key)


def sort_keys(T, key):
    """The stable order of ``key`` (``UInt32`` below ``2**(5 * ORDER_BITS)``): two radix
    passes of Dr.Jit's stable ``block_mkperm`` over the key's bits (``drjit.argsort``, which
    it uses too, makes three over all 32 bits), or ``drjit.argsort`` where a Dr.Jit release
    has no such pass."""
    mkperm = getattr(getattr(dr, "detail", None), "block_mkperm", None)
    if mkperm is None:
        return dr.argsort(key)
    width, bits = dr.width(key), 5 * ORDER_BITS
    low_bits = bits // 2
    low = key & ((1 << low_bits) - 1)
    dr.eval(low)
    first = mkperm(low, width, 1 << low_bits)
    high = dr.gather(T.UInt32, key >> low_bits, first)
    dr.eval(high)
    return dr.gather(T.UInt32, first, mkperm(high, width, 1 << (bits - low_bits)))
