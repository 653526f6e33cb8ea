"""Certified, crack-free triangle meshes from the leaves of the subdivision.

Every leaf of the quadtree (see :mod:`mi_bezier.core.subdivision`) becomes two triangles, or a fan
around its centre where finer neighbours put extra vertices on its edges. The construction
guarantees, for every point of every triangle, a distance to the surface point of the same
``(u, v)`` of at most the leaf's error bound ``flatness + twist / 4`` (:func:`~mi_bezier.core.subdivision.leaf_error`),
which the subdivision drives below ``max_error``:

- the surface deviates from the bilinear patch ``L`` through the leaf's corners by at most the
  flatness bound (convex hull of the control points' offsets from ``L``);
- triangles whose vertices lie on the surface deviate from triangles with the same parameters
  on ``L`` by at most that same bound (linear interpolation of the offsets);
- a triangle on ``L`` deviates from ``L`` by at most ``|twist| R² / 2``, with ``R`` the
  triangle's circumradius in the leaf's unit parameter square: ``R² / 2 = 1/4`` for the two
  diagonal halves, at most ``1/8`` for the fan triangles.

Cracks are excluded by construction: vertices are keyed by exact dyadic ``(u, v)`` so leaves of a
patch share them; a T-junction gets its vertex on both sides; and a boundary curve shared by two
patches (equal control points, in either direction) gets the union of both sides' vertices, with
positions evaluated once from one canonical copy of the curve, so both sides agree bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from ..core import patch as patch_math
from ..core import patches
from ..core.edges import PatchEdges, edge_points
from ..core.subdivision import UV_SCALE, Hierarchy, array_module, leaf_error, subdivide

#: Default ``max_error`` relative to the diagonal of the model's bounding box.
DEFAULT_RELATIVE_ERROR = 1e-4

_KEY_BASE = UV_SCALE + 1


@dataclass
class Tessellation:
    """A triangle mesh of patches.

    Attributes:
        positions: ``(V, 3)`` float32 vertex positions, every one on the surface.
        normals: ``(V, 3)`` float32 unit normals ``normalize(∂S/∂u × ∂S/∂v)`` (limit normals at
            collapsed edges).
        texcoords: ``(V, 2)`` float32, the patch's own ``(u, v)``.
        faces: ``(F, 3)`` uint32, wound so that face normals agree with ``∂S/∂u × ∂S/∂v``.
        face_patch_index: ``(F,)`` int32, the patch of each triangle.
        vertex_patch_index: ``(V,)`` int32, the patch of each vertex.
        max_error: the tolerance asked for.
        certified_error: the largest error bound over all leaves (``<= max_error`` unless the
            subdivision hit its depth limit).
        hierarchy: the subdivision the mesh came from.
    """

    positions: np.ndarray
    normals: np.ndarray
    texcoords: np.ndarray
    faces: np.ndarray
    face_patch_index: np.ndarray
    vertex_patch_index: np.ndarray
    max_error: float
    certified_error: float
    hierarchy: Hierarchy


def default_max_error(control_points) -> float:
    """The default tolerance: :data:`DEFAULT_RELATIVE_ERROR` times the bounding-box diagonal."""
    pts = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    return DEFAULT_RELATIVE_ERROR * float(np.linalg.norm(pts.max(0) - pts.min(0)))


def leaf_test(max_error: float):
    """The mesh leaf test: accept a sub-patch when ``flatness + twist / 4 <= max_error``.

    Args:
        max_error: tolerance in the units of the control points.

    Returns:
        A ``leaf_test(P, depth) -> (leaf, error)`` callable for :func:`subdivide`.
    """
    def test(P, depth):
        error = leaf_error(P)
        return error <= max_error, error
    return test


def tessellate(control_points, max_error: float | None = None) -> Tessellation:
    """Triangulate patches within ``max_error`` of the surface, without cracks.

    Args:
        control_points: ``(N, 4, 4, 3)`` float64 control points (world space: the tolerance is
            in their units).
        max_error: largest distance between a triangle point and the surface point of the same
            ``(u, v)``; default :func:`default_max_error`.

    Returns:
        The :class:`Tessellation`.
    """
    cp = patches.validate(control_points)
    if max_error is None:
        max_error = default_max_error(cp)
    max_error = float(max_error)
    if not (max_error > 0.0 and np.isfinite(max_error)):
        raise ValueError(f"max_error must be a positive number, got {max_error}")
    hierarchy = subdivide(cp, leaf_test(max_error))
    leaves = hierarchy.leaves
    patch = hierarchy.patch_index[leaves].astype(np.int64)
    lo = hierarchy.uv_min[leaves]
    size = UV_SCALE >> hierarchy.depth[leaves].astype(np.int64)

    # ---- Vertex keys: leaf corners and the union of breakpoints on shared patch edges ----
    U0, V0, U1, V1 = lo[:, 0], lo[:, 1], lo[:, 0] + size, lo[:, 1] + size
    corners = np.stack([np.concatenate([patch] * 4), np.concatenate([U0, U1, U1, U0]),
                        np.concatenate([V0, V0, V1, V1])], axis=1)
    edges = PatchEdges(cp)
    keys = np.unique(np.concatenate([_key_h(corners), _key_h(edges.union_breakpoints(corners))]))

    # ---- Extra vertices on each leaf edge (T-junctions) ----
    order_v = np.argsort(_key_v(_unkey(keys)))
    keys_v = _key_v(_unkey(keys))[order_v]

    def inner(sorted_keys, p, fixed, a, b):
        start = np.searchsorted(sorted_keys, p * _KEY_BASE ** 2 + fixed * _KEY_BASE + a, "right")
        stop = np.searchsorted(sorted_keys, p * _KEY_BASE ** 2 + fixed * _KEY_BASE + b, "left")
        return start, stop

    ranges = [inner(keys, patch, V0, U0, U1), inner(keys_v, patch, U1, V0, V1),
              inner(keys, patch, V1, U0, U1), inner(keys_v, patch, U0, V0, V1)]
    extra = sum(stop - start for start, stop in ranges)

    def vertex(U, V):
        return np.searchsorted(keys, _key_h(np.stack([patch, U, V], axis=1)))

    c00, c10, c11, c01 = vertex(U0, V0), vertex(U1, V0), vertex(U1, V1), vertex(U0, V1)

    # ---- Plain leaves: two triangles ----
    quad = extra == 0
    tris = [np.stack([c00, c10, c11], 1)[quad], np.stack([c00, c11, c01], 1)[quad]]
    tri_patch = [patch[quad], patch[quad]]

    # ---- Leaves with T-junctions: a fan around the centre, boundary counter-clockwise ----
    fan = np.flatnonzero(~quad)
    if fan.size:
        half = size[fan] // 2
        centre_keys = _key_h(np.stack([patch[fan], U0[fan] + half, V0[fan] + half], axis=1))
        centre = keys.size + np.arange(fan.size)
        keys = np.concatenate([keys, centre_keys])
        identity = np.arange(order_v.size)
        parts = [  # (count, source ids in order) for each piece of the boundary
            (np.ones(fan.size, np.int64), c00[fan, None]),
            _range_part(ranges[0], fan, identity, reverse=False),
            (np.ones(fan.size, np.int64), c10[fan, None]),
            _range_part(ranges[1], fan, order_v, reverse=False),
            (np.ones(fan.size, np.int64), c11[fan, None]),
            _range_part(ranges[2], fan, identity, reverse=True),
            (np.ones(fan.size, np.int64), c01[fan, None]),
            _range_part(ranges[3], fan, order_v, reverse=True),
        ]
        boundary, counts = _interleave(parts, fan.size)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        position = np.arange(boundary.size)
        owner = np.repeat(np.arange(fan.size), counts)
        following = np.where(position + 1 == starts[owner] + counts[owner],
                             starts[owner], position + 1)
        tris.append(np.stack([centre[owner], boundary, boundary[following]], 1))
        tri_patch.append(patch[fan][owner])

    faces = np.concatenate(tris).astype(np.int64)
    face_patch = np.concatenate(tri_patch)

    # ---- Vertex attributes ----
    vkeys = _unkey(keys)
    positions, normals = _vertex_attributes(cp, vkeys, edges)
    positions = positions.astype(np.float32)
    texcoords = (vkeys[:, 1:] / UV_SCALE).astype(np.float32)

    # ---- Drop triangles collapsed to a segment (at poles) ----
    a, b, c = (positions[faces[:, k]] for k in range(3))
    keep = ~(np.all(a == b, 1) | np.all(b == c, 1) | np.all(c == a, 1))
    faces, face_patch = faces[keep], face_patch[keep]

    return Tessellation(
        positions=positions, normals=normals.astype(np.float32), texcoords=texcoords,
        faces=faces.astype(np.uint32), face_patch_index=face_patch.astype(np.int32),
        vertex_patch_index=vkeys[:, 0].astype(np.int32), max_error=max_error,
        certified_error=float(hierarchy.error[leaves].max()), hierarchy=hierarchy)


def _key_h(puv):
    """Keys ordering vertices by (patch, v, u): equal v are contiguous, u increasing."""
    return (puv[:, 0] * _KEY_BASE + puv[:, 2]) * _KEY_BASE + puv[:, 1]


def _key_v(puv):
    """Keys ordering vertices by (patch, u, v)."""
    return (puv[:, 0] * _KEY_BASE + puv[:, 1]) * _KEY_BASE + puv[:, 2]


def _unkey(keys_h):
    """``(patch, U, V)`` rows from :func:`_key_h` keys."""
    U = keys_h % _KEY_BASE
    rest = keys_h // _KEY_BASE
    return np.stack([rest // _KEY_BASE, U, rest % _KEY_BASE], axis=1)


def _range_part(bounds, rows, ids_in_order, reverse):
    """Vertex ids of the sorted ranges ``bounds[rows]``, as (counts, padded id matrix)."""
    start, stop = bounds[0][rows], bounds[1][rows]
    counts = stop - start
    width = int(counts.max(initial=0))
    offset = np.arange(width)[None, :]
    index = (stop[:, None] - 1 - offset) if reverse else (start[:, None] + offset)
    index = np.clip(index, 0, max(ids_in_order.size - 1, 0))
    ids = ids_in_order[index] if width else np.zeros((rows.size, 0), np.int64)
    return counts, np.where(offset < counts[:, None], ids, -1)


def _interleave(parts, rows):
    """Concatenate, row by row, the valid entries of several (counts, padded ids) parts."""
    counts = sum(c for c, _ in parts)
    matrix = np.concatenate([ids for _, ids in parts], axis=1)
    flat = matrix.reshape(-1)
    return flat[flat >= 0], counts


def _vertex_attributes(cp, puv, edges):
    """Positions (float64) and normals of vertices given as ``(patch, U, V)`` rows.

    Patch corners take their control point, points on patch edges their canonical boundary
    curve (so patches sharing an edge agree exactly), and interior points the surface.
    """
    backend = array_module()
    Float, Array3, UInt32 = backend.Float64, backend.Array3f64, backend.UInt32
    p, U, V = puv[:, 0], puv[:, 1], puv[:, 2]
    u, v = U / UV_SCALE, V / UV_SCALE
    index = UInt32(p.astype(np.uint32))
    P = patches.gather(Array3, Float(cp.reshape(-1)), index)
    S, _, _, n = patches.surface(P, Float(u), Float(v), Float(patch_math.normal_scale(cp)[p]))
    dr.eval(S, n)
    positions = S.numpy().T.copy()
    normals = n.numpy().T.copy()

    # ---- Points on patch edges: one canonical curve per shared edge ----
    on_u = (U == 0) | (U == UV_SCALE)
    on_v = (V == 0) | (V == UV_SCALE)
    edge = np.flatnonzero(on_u ^ on_v)
    rows, t, point = edge_points(puv[edge])
    T = edges.canonical_parameter(rows, t) / UV_SCALE
    curve = edges.curves[edges.group[rows]]
    B = np.stack(patch_math.bernstein(T), axis=1)          # (K, 4)
    positions[edge[point]] = curve[:, 0] + np.einsum("kj,kjc->kc", B[:, 1:], curve[:, 1:] - curve[:, :1])

    # ---- Patch corners: exactly the control point ----
    corner = on_u & on_v
    i = np.where(U[corner] == 0, 0, 3)
    j = np.where(V[corner] == 0, 0, 3)
    positions[corner] = cp[p[corner], i, j]
    return positions, normals
