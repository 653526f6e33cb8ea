"""Bicubic Bézier patch mathematics: Bernstein evaluation, derivatives and limit normals.

A patch has 4×4 control points ``P[i][j]`` and the surface

    S(u, v) = Σ_i Σ_j B_i(u) B_j(v) P[i][j],    B_k(t) = C(3, k) t^k (1 - t)^(3 - k),

so ``u`` runs over the first index (the rows of a ``.bpt`` block). Every function here is written
with Dr.Jit arithmetic only and takes control points as a sequence of 16 three-vectors in the order
``P[4*i + j]``; the types are derived from the inputs, so one routine serves the float64 build on
the CPU and the float32 kernels of any variant.
"""

from __future__ import annotations

import drjit as dr


def bernstein(t):
    """The four cubic Bernstein polynomials at ``t``.

    Args:
        t: parameter values (any Dr.Jit float type, or a Python float).

    Returns:
        A tuple ``(B_0, B_1, B_2, B_3)`` of the same type as ``t``.
    """
    s = 1.0 - t
    return s * s * s, 3.0 * t * s * s, 3.0 * t * t * s, t * t * t


def bernstein_derivative(t):
    """Derivatives ``dB_k/dt`` of the cubic Bernstein polynomials at ``t``."""
    s = 1.0 - t
    return -3.0 * s * s, 3.0 * s * (s - 2.0 * t), 3.0 * t * (2.0 * s - t), 3.0 * t * t


def bernstein_second_derivative(t):
    """Second derivatives ``d²B_k/dt²`` of the cubic Bernstein polynomials at ``t``."""
    s = 1.0 - t
    return 6.0 * s, 6.0 * (3.0 * t - 2.0), 6.0 * (1.0 - 3.0 * t), 6.0 * t


def _tensor_sum(P, a, b):
    """``Σ_i Σ_j a_i b_j P[4i + j]`` for basis values ``a`` (over u) and ``b`` (over v)."""
    result = None
    for i in range(4):
        row = P[4 * i] * b[0] + P[4 * i + 1] * b[1] + P[4 * i + 2] * b[2] + P[4 * i + 3] * b[3]
        result = row * a[0] if result is None else dr.fma(row, a[i], result)
    return result


def evaluate(P, u, v):
    """Surface point and first derivatives of a patch.

    Args:
        P: sequence of 16 control points ``P[4*i + j]`` (each a Dr.Jit 3-vector, one lane per
           patch or one patch broadcast to all lanes).
        u: first parameter in ``[0, 1]``.
        v: second parameter in ``[0, 1]``.

    Returns:
        ``(S, S_u, S_v)``: the point ``S(u, v)`` and the partial derivatives ``∂S/∂u``,
        ``∂S/∂v``, each of the type of ``P[0]``.
    """
    Bu, Bv = bernstein(u), bernstein(v)
    dBu, dBv = bernstein_derivative(u), bernstein_derivative(v)
    return _tensor_sum(P, Bu, Bv), _tensor_sum(P, dBu, Bv), _tensor_sum(P, Bu, dBv)


def evaluate_second(P, u, v):
    """Second partial derivatives ``(S_uu, S_uv, S_vv)`` of a patch at ``(u, v)``."""
    Bu, Bv = bernstein(u), bernstein(v)
    dBu, dBv = bernstein_derivative(u), bernstein_derivative(v)
    return (_tensor_sum(P, bernstein_second_derivative(u), Bv),
            _tensor_sum(P, dBu, dBv),
            _tensor_sum(P, Bu, bernstein_second_derivative(v)))


def normal(P, u, v, S_u=None, S_v=None, scale=1.0):
    """Unit geometric normal ``normalize(∂S/∂u × ∂S/∂v)``, with the limit normal at poles.

    Where the cross product vanishes (an edge collapsed to a point, such as the top of the Newell
    teapot's lid), the normal is the limit of ``n(u + h d_u, v + h d_v)`` for ``h → 0+`` along the
    direction ``d`` towards the patch centre. Its first-order term is
    ``d_u ∂N/∂u + d_v ∂N/∂v`` with ``N = S_u × S_v``; if that vanishes too, the normal is
    evaluated at a point moved slightly towards the centre. The result is never NaN.

    Args:
        P: 16 control points, as in :func:`evaluate`.
        u, v: parameters.
        S_u, S_v: the first derivatives when already known (saves their evaluation).
        scale: a length typical of the patch (for example its bounding-box diagonal), used to
            decide when ``|S_u × S_v|`` counts as zero.

    Returns:
        A unit three-vector of the type of ``P[0]``.
    """
    if S_u is None or S_v is None:
        _, S_u, S_v = evaluate(P, u, v)
    N = dr.cross(S_u, S_v)
    tiny = 1e-10 * scale * scale
    degenerate = dr.squared_norm(N) <= tiny * tiny

    # ---- First-order limit towards the patch centre ----
    S_uu, S_uv, S_vv = evaluate_second(P, u, v)
    d_u, d_v = 0.5 - u, 0.5 - v
    N_lim = dr.cross(S_uu, S_v) * d_u + dr.cross(S_u, S_uv) * d_u \
        + dr.cross(S_uv, S_v) * d_v + dr.cross(S_u, S_vv) * d_v
    still = dr.squared_norm(N_lim) <= tiny * tiny

    # ---- Last resort: the normal a small step inside the patch ----
    h = 1e-3
    _, S_u2, S_v2 = evaluate(P, u + h * d_u, v + h * d_v)
    N_in = dr.cross(S_u2, S_v2)

    N = dr.select(degenerate, dr.select(still, N_in, N_lim), N)
    length = dr.norm(N)
    fallback = type(N)(0.0, 0.0, 1.0)
    return dr.select(length > 0.0, N / dr.maximum(length, 1e-30), fallback)
