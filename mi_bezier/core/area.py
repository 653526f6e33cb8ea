"""Surface area of bicubic sub-patches, and bounds of their area element, in numpy float64.

A sub-patch ``[u0, u0 + s] × [v0, v0 + s]`` of a patch is itself a bicubic patch ``Q`` in
local parameters ``(x, y) ∈ [0, 1]²`` (:func:`sub_nets`). Its area element is
``|∂Q/∂x × ∂Q/∂y|``, the patch's own ``|∂S/∂u × ∂S/∂v|`` times ``s²``:

- :func:`area_element_bound` bounds it over the whole sub-patch: ``∂Q/∂x × ∂Q/∂y`` is a
  polynomial of bidegree (5, 5) whose Bernstein coefficients are exact combinations of the
  hodographs' control points (the product rule for Bernstein polynomials,
  ``B_i^m B_k^n = C(m, i) C(n, k) / C(m + n, i + k) · B_{i+k}^{m+n}``), and a Bernstein
  polynomial lies in the convex hull of its coefficients, so its norm is at most theirs;
- :func:`areas` integrates it with a tensor Gauss-Legendre rule.

The native exact core samples area emitters with these: a leaf in proportion to its bound, a
point uniformly in it, accepted with probability (area element / bound), which is uniform in
the surface's area whatever the parameterisation.
"""

from __future__ import annotations

from math import comb

import numpy as np

from . import patch as patch_math

#: Gauss-Legendre nodes per parameter of :func:`areas` (exact for polynomials of degree 11;
#: the area element of a regular sub-patch is smooth).
GAUSS_NODES = 8
#: Relative widening of :func:`area_element_bound` for the rounding of its float64 sums.
BOUND_ROUNDING = 1e-9
#: Sub-patches measured at once (the bound's products take about 3.5 KB a sub-patch).
CHUNK = 8192


def _restriction(a, b):
    """``(L, 4, 4)`` matrices taking a cubic's Bernstein coefficients on ``[0, 1]`` to those
    of its restriction to ``[a, b]`` (its blossom values, by de Casteljau)."""
    def lerp(x, y, t):
        return x + t[:, None] * (y - x)
    eye = np.broadcast_to(np.eye(4), (len(a), 4, 4))
    c0, c1, c2, c3 = (eye[:, k] for k in range(4))
    a0, a1, a2 = lerp(c0, c1, a), lerp(c1, c2, a), lerp(c2, c3, a)
    aa0, aa1 = lerp(a0, a1, a), lerp(a1, a2, a)
    b0, b1, b2 = lerp(c0, c1, b), lerp(c1, c2, b), lerp(c2, c3, b)
    bb0, bb1 = lerp(b0, b1, b), lerp(b1, b2, b)
    return np.stack([lerp(aa0, aa1, a), lerp(aa0, aa1, b), lerp(bb0, bb1, a),
                     lerp(bb0, bb1, b)], axis=1)


def sub_nets(control_points, patch_index, u0, v0, side) -> np.ndarray:
    """Control points of sub-patches, float64.

    Args:
        control_points: ``(N, 4, 4, 3)`` patches (``P[i][j]``, ``u`` along ``i``).
        patch_index: ``(L,)`` the patch of each sub-patch.
        u0, v0, side: ``(L,)`` each sub-patch's lower parameter corner and side.

    Returns:
        ``(L, 4, 4, 3)`` the sub-patches' control points.
    """
    P = np.asarray(control_points, dtype=np.float64)[np.asarray(patch_index)]
    u0, v0, side = (np.asarray(x, dtype=np.float64) for x in (u0, v0, side))
    Mu, Mv = _restriction(u0, u0 + side), _restriction(v0, v0 + side)
    return np.einsum("lri,lijc,lsj->lrsc", Mu, P, Mv, optimize=True)


def _hodographs(Q):
    """Bernstein coefficients of ``∂Q/∂x`` (bidegree (2, 3)) and ``∂Q/∂y`` (bidegree (3, 2))."""
    return 3.0 * (Q[:, 1:] - Q[:, :-1]), 3.0 * (Q[:, :, 1:] - Q[:, :, :-1])


def _product_weights() -> np.ndarray:
    """``(36, 144)``: coefficient ``(r, s)`` of ``∂Q/∂x × ∂Q/∂y`` from the cross products of
    hodograph coefficients ``(i, j)`` and ``(k, l)``, flattened as ``((i*4 + j)*4 + k)*3 + l``."""
    W = np.zeros((6, 6, 3, 4, 4, 3))
    for i in range(3):
        for j in range(4):
            for k in range(4):
                for l in range(3):
                    W[i + k, j + l, i, j, k, l] = (comb(2, i) * comb(3, k) / comb(5, i + k) *
                                                   comb(3, j) * comb(2, l) / comb(5, j + l))
    return W.reshape(36, 144)


_WEIGHTS = _product_weights()


def area_element_bound(Q) -> np.ndarray:
    """An upper bound of ``|∂Q/∂x × ∂Q/∂y|`` over each sub-patch ``Q`` (``(L, 4, 4, 3)``):
    the largest norm of the product's Bernstein coefficients, widened for rounding."""
    out = np.empty(len(Q))
    for k in range(0, len(Q), CHUNK):
        Du, Dv = _hodographs(np.asarray(Q[k:k + CHUNK], dtype=np.float64))
        crosses = np.cross(Du[:, :, :, None, None, :], Dv[:, None, None, :, :, :])
        coefficients = np.einsum("rm,lmc->lrc", _WEIGHTS,
                                 crosses.reshape(len(Du), 144, 3), optimize=True)
        out[k:k + CHUNK] = np.sqrt(np.max(np.sum(coefficients ** 2, axis=-1), axis=1))
    return out * (1.0 + BOUND_ROUNDING)


def areas(Q, nodes: int = GAUSS_NODES) -> np.ndarray:
    """Surface area of each sub-patch ``Q`` (``(L, 4, 4, 3)``), by a ``nodes × nodes``
    Gauss-Legendre rule on ``|∂Q/∂x × ∂Q/∂y|``."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    B = np.stack(patch_math.bernstein(x), axis=1)               # (nodes, 4)
    dB = np.stack(patch_math.bernstein_derivative(x), axis=1)
    out = np.empty(len(Q))
    for k in range(0, len(Q), CHUNK):
        P = np.asarray(Q[k:k + CHUNK], dtype=np.float64)
        S_x = np.einsum("ai,bj,lijc->labc", dB, B, P, optimize=True)
        S_y = np.einsum("ai,bj,lijc->labc", B, dB, P, optimize=True)
        element = np.linalg.norm(np.cross(S_x, S_y), axis=-1)
        out[k:k + CHUNK] = np.einsum("a,b,lab->l", w, w, element)
    return out


__all__ = ["BOUND_ROUNDING", "GAUSS_NODES", "area_element_bound", "areas", "sub_nets"]
