"""Patch edges: boundary curves, poles, and the curves patches share.

Edge ``e`` of a patch, with its parameter ``t`` running along the listed control points:
``0: v = 0, P[i][0], t = u``; ``1: u = 1, P[3][j], t = v``; ``2: v = 1, P[i][3], t = u``;
``3: u = 0, P[0][j], t = v``. Edge row ``4 * patch + e`` indexes the arrays below.

Two patch edges are *shared* when their control points are equal, read in either direction;
an edge whose four control points coincide is *collapsed* (a pole) and is never shared. The
mesh backend keeps seams crack-free with this analysis, and ``mi-bezier info`` reports it.
"""

from __future__ import annotations

import numpy as np

from .subdivision import UV_SCALE

#: Names of the four edges, by edge number.
EDGE_NAMES = ("v=0", "u=1", "v=1", "u=0")


class PatchEdges:
    """The four boundary curves of every patch, grouped where patches share them.

    Each curve is stored once in a canonical direction (the lexicographically smaller of the
    two readings).

    Args:
        control_points: ``(N, 4, 4, 3)`` float64.

    Attributes:
        reversed: ``(4N,)`` bool, whether each patch edge runs against its canonical curve.
        collapsed: ``(4N,)`` bool, edges collapsed to a point.
        group: ``(4N,)`` int64, the canonical curve of each edge (collapsed edges each get a
            group of their own).
        curves: ``(G, 4, 3)`` float64, the canonical curves.
    """

    def __init__(self, control_points):
        cp = np.asarray(control_points, dtype=np.float64)
        curves = np.stack([cp[:, :, 0], cp[:, 3, :], cp[:, :, 3], cp[:, 0, :]], axis=1)
        flat = curves.reshape(-1, 12)                       # (N * 4, 12), row = 4 * patch + e
        backwards = curves[:, :, ::-1].reshape(-1, 12)
        self.reversed = _lexicographic_less(backwards, flat)
        canonical = np.where(self.reversed[:, None], backwards, flat)
        self.collapsed = np.all(flat == np.tile(flat[:, :3], 4), axis=1)
        # Collapsed edges (poles) stand alone: matching them would only join points.
        unique, group = np.unique(canonical, axis=0, return_inverse=True)
        group = group.reshape(-1)
        loners = np.flatnonzero(self.collapsed)
        self.group = group.copy()
        self.group[loners] = unique.shape[0] + np.arange(loners.size)
        self.curves = np.concatenate([unique, canonical[loners]]).reshape(-1, 4, 3)

    def members(self) -> np.ndarray:
        """``(G,)`` number of patch edges on each canonical curve."""
        return np.bincount(self.group, minlength=self.curves.shape[0])

    def canonical_parameter(self, row, t):
        """Integer parameter along the canonical curve for parameter ``t`` on edge ``row``."""
        return np.where(self.reversed[row], UV_SCALE - t, t)

    def union_breakpoints(self, corners):
        """Vertices each patch edge needs so that all patches sharing it agree.

        Args:
            corners: ``(M, 3)`` rows ``(patch, U, V)`` of leaf corners.

        Returns:
            ``(K, 3)`` rows ``(patch, U, V)``: every breakpoint of every edge of a group,
            expressed on every member edge of that group.
        """
        rows, t, _ = edge_points(corners)
        group = self.group[rows]
        T = self.canonical_parameter(rows, t)
        pairs = np.unique(np.stack([group, T], 1), axis=0)
        # Members of each group, contiguous after sorting.
        members = np.argsort(self.group, kind="stable")
        first = np.searchsorted(self.group[members], np.arange(self.group.max() + 1))
        n = self.members()[pairs[:, 0]]
        owner = np.repeat(np.arange(pairs.shape[0]), n)
        rank = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
        row = members[first[pairs[owner, 0]] + rank]
        t_member = self.canonical_parameter(row, pairs[owner, 1])
        return edge_uv(row, t_member)


def edge_statistics(control_points) -> dict:
    """Collapsed, shared and open boundary curves of ``(N, 4, 4, 3)`` patches.

    Returns:
        A dict with ``collapsed`` (list of ``(patch, edge)``), ``collapsed_inner``
        (descriptions of interior control-point rows or columns that collapse to a point),
        ``shared`` (curves met by two or more patch edges), ``shared_members`` (the patch edges
        on them), ``open`` (curves of one patch edge) and ``nonmanifold`` (curves of three or
        more).
    """
    cp = np.asarray(control_points, dtype=np.float64)
    edges = PatchEdges(cp)
    counts = edges.members()[np.unique(edges.group[~edges.collapsed])]
    inner_rows = np.all(cp[:, 1:3, :] == cp[:, 1:3, :1], axis=(2, 3))     # (N, 2): i = 1, 2
    inner_cols = np.all(cp[:, :, 1:3] == cp[:, :1, 1:3], axis=(1, 3))     # (N, 2): j = 1, 2
    inner = [f"patch {p} row i={i + 1}" for p, i in zip(*np.nonzero(inner_rows))]
    inner += [f"patch {p} column j={j + 1}" for p, j in zip(*np.nonzero(inner_cols))]
    collapsed = np.flatnonzero(edges.collapsed)
    return dict(collapsed=[(int(r // 4), int(r % 4)) for r in collapsed],
                collapsed_inner=inner,
                shared=int(np.sum(counts >= 2)), shared_members=int(counts[counts >= 2].sum()),
                open=int(np.sum(counts == 1)), nonmanifold=int(np.sum(counts >= 3)))


def _lexicographic_less(a, b):
    """Row-wise ``a < b`` in lexicographic order."""
    differ = a != b
    first = np.argmax(differ, axis=1)
    rows = np.arange(a.shape[0])
    return differ.any(axis=1) & (a[rows, first] < b[rows, first])


def edge_points(puv):
    """Edge rows ``4 * patch + e`` and parameters of the points that lie on patch edges.

    Args:
        puv: ``(M, 3)`` integer rows ``(patch, U, V)`` on the dyadic grid.

    Returns:
        ``(rows, t, point)``: for each (point, edge) incidence, the edge row, the parameter
        along the edge and the index of the point in ``puv``. A corner lies on two edges and
        is listed for both.
    """
    p, U, V = puv[:, 0], puv[:, 1], puv[:, 2]
    rows, ts, points = [], [], []
    for e, on, t in ((0, V == 0, U), (1, U == UV_SCALE, V), (2, V == UV_SCALE, U),
                     (3, U == 0, V)):
        rows.append(4 * p[on] + e)
        ts.append(t[on])
        points.append(np.flatnonzero(on))
    return np.concatenate(rows), np.concatenate(ts), np.concatenate(points)


def edge_uv(row, t):
    """``(patch, U, V)`` of parameter ``t`` on edge rows ``row``."""
    p, e = row // 4, row % 4
    U = np.select([e == 0, e == 1, e == 2], [t, UV_SCALE, t], 0)
    V = np.select([e == 0, e == 1, e == 2], [0, t, UV_SCALE], t)
    return np.stack([p, U, V], 1)


__all__ = ["EDGE_NAMES", "PatchEdges", "edge_points", "edge_statistics", "edge_uv"]
