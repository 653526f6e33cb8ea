"""Independent float64 numpy reference for ray × bicubic Bézier patch intersection.

Written from scratch for the tests (it shares no code with :mod:`mi_bezier`): each ray keeps the
list of (sub-)patches whose control points, projected onto a frame ``(n1, n2, d)`` attached to
the ray, have a bounding rectangle containing the ray (by the convex-hull property a sub-patch
outside it cannot be hit). Candidates are split into four by de Casteljau level after level,
so they shrink around the roots; at the end a float64 Newton iteration on the whole patch,
started at each surviving candidate's centre, polishes the root. The nearest root with
``t > t_min`` and ``t < maxt`` wins.

A ray whose final candidates include one where Newton finds no root is flagged ``ambiguous``:
it passes within the tolerance ``slack`` of the surface without a clean crossing (silhouettes,
grazing rays). Tests may excuse hit/miss disagreements on such rays.
"""

import numpy as np


def bernstein(t):
    """Cubic Bernstein basis: ``(...,) -> (..., 4)``."""
    t = np.asarray(t, dtype=np.float64)
    s = 1.0 - t
    return np.stack([s ** 3, 3 * t * s ** 2, 3 * t ** 2 * s, t ** 3], axis=-1)


def bernstein_derivative(t):
    t = np.asarray(t, dtype=np.float64)
    s = 1.0 - t
    return np.stack([-3 * s ** 2, 3 * s ** 2 - 6 * t * s, 6 * t * s - 3 * t ** 2, 3 * t ** 2],
                    axis=-1)


def evaluate(P, u, v):
    """``S, S_u, S_v`` of patches ``P (K, 4, 4, 3)`` at one ``(u, v)`` each (``(K,)``)."""
    Bu, Bv = bernstein(u), bernstein(v)
    dBu, dBv = bernstein_derivative(u), bernstein_derivative(v)
    S = np.einsum("ki,kj,kijc->kc", Bu, Bv, P)
    S_u = np.einsum("ki,kj,kijc->kc", dBu, Bv, P)
    S_v = np.einsum("ki,kj,kijc->kc", Bu, dBv, P)
    return S, S_u, S_v


def _split_half(P, axis):
    """De Casteljau at 1/2 along ``axis`` (1: u, 2: v) of ``(K, 4, 4, 3)``: both halves."""
    a = np.moveaxis(P, axis, 1)
    p0, p1, p2, p3 = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    q0, q1, q2 = (p0 + p1) / 2, (p1 + p2) / 2, (p2 + p3) / 2
    r0, r1 = (q0 + q1) / 2, (q1 + q2) / 2
    s = (r0 + r1) / 2
    left = np.stack([p0, q0, r0, s], axis=1)
    right = np.stack([s, r1, q2, p3], axis=1)
    return np.moveaxis(left, 1, axis), np.moveaxis(right, 1, axis)


def ray_frame(d):
    """Unit direction and two unit vectors orthogonal to it, ``(M, 3)`` each."""
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    helper = np.where(np.abs(dn[:, :1]) < 0.6, [[1.0, 0, 0]], [[0, 1.0, 0]])
    n1 = np.cross(dn, helper)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(dn, n1)
    return dn, n1, n2


def intersect(control_points, o, d, maxt=None, t_min=0.0, depth=9, slack=1e-7,
              chunk=512):
    """Nearest intersections of rays with patches.

    Args:
        control_points: ``(N, 4, 4, 3)`` float64.
        o, d: ``(M, 3)`` ray origins and directions (any length, not zero).
        maxt: ``(M,)`` or scalar upper bound on ``t`` (in units of ``d``); default infinity.
        t_min: lower bound on ``t`` (exclusive).
        depth: subdivision levels before Newton.
        slack: cull tolerance, relative to the model's bounding-box diagonal.
        chunk: rays processed together.

    Returns:
        dict of ``hit (M,) bool``, ``t (M,)`` (inf on a miss), ``u, v (M,)``,
        ``patch (M,) int`` (-1 on a miss), ``ambiguous (M,) bool``, ``cos (M,)`` the cosine
        between the ray and the normal at the hit (0 on a miss).
    """
    cp = np.asarray(control_points, dtype=np.float64)
    o = np.asarray(o, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    M = o.shape[0]
    maxt = np.broadcast_to(np.inf if maxt is None else np.asarray(maxt, np.float64), (M,))
    pts = cp.reshape(-1, 3)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    out = dict(hit=np.zeros(M, bool), t=np.full(M, np.inf), u=np.zeros(M), v=np.zeros(M),
               patch=np.full(M, -1), ambiguous=np.zeros(M, bool), cos=np.zeros(M))
    for start in range(0, M, chunk):
        sl = slice(start, min(M, start + chunk))
        res = _intersect_chunk(cp, o[sl], d[sl], maxt[sl], t_min, depth, slack * diag)
        for k in out:
            out[k][sl] = res[k]
    return out


def _intersect_chunk(cp, o, d, maxt, t_min, depth, tol):
    M, N = o.shape[0], cp.shape[0]
    length = np.linalg.norm(d, axis=1)
    dn, n1, n2 = ray_frame(d)
    frame = np.stack([n1, n2, dn], axis=1)                    # (M, 3, 3)
    t_hi = maxt * length

    # ---- All (ray, patch) pairs to start ----
    ray = np.repeat(np.arange(M), N)
    patch = np.tile(np.arange(N), M)
    P = cp[patch]
    uv0 = np.zeros((ray.size, 2))
    size = 1.0
    for level in range(depth + 1):
        q = np.einsum("kmc,kac->kma", P.reshape(-1, 16, 3) - o[ray][:, None, :], frame[ray])
        lo, hi = q.min(axis=1), q.max(axis=1)
        keep = (lo[:, 0] <= tol) & (hi[:, 0] >= -tol) & (lo[:, 1] <= tol) & \
            (hi[:, 1] >= -tol) & (hi[:, 2] > t_min * length[ray] - tol) & \
            (lo[:, 2] < t_hi[ray] + tol)
        ray, patch, P, uv0 = ray[keep], patch[keep], P[keep], uv0[keep]
        if level == depth:
            break
        left, right = _split_half(P, 1)
        parts, offsets = [], []
        for su, half_u in ((0, left), (1, right)):
            a, b = _split_half(half_u, 2)
            parts += [a, b]
            offsets += [(su, 0), (su, 1)]
        half = size / 2
        P = np.concatenate(parts)
        uv0 = np.concatenate([uv0 + half * np.array(off, float) for off in offsets])
        ray = np.tile(ray, 4)
        patch = np.tile(patch, 4)
        size = half

    # ---- Newton on the whole patch from each candidate's centre ----
    u = uv0[:, 0] + size / 2
    v = uv0[:, 1] + size / 2
    Pp = cp[patch]
    o_r, fr = o[ray], frame[ray]
    for _ in range(30):
        S, S_u, S_v = evaluate(Pp, u, v)
        r = S - o_r
        F = np.stack([np.einsum("kc,kc->k", r, fr[:, 0]), np.einsum("kc,kc->k", r, fr[:, 1])], 1)
        J = np.stack([np.einsum("kc,kac->ka", S_u, fr[:, :2]),
                      np.einsum("kc,kac->ka", S_v, fr[:, :2])], axis=2)     # (K, 2, 2)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        safe = np.where(np.abs(det) > 1e-300, det, 1e-300)
        du = (F[:, 0] * J[:, 1, 1] - F[:, 1] * J[:, 0, 1]) / safe
        dv = (J[:, 0, 0] * F[:, 1] - J[:, 1, 0] * F[:, 0]) / safe
        step = np.maximum(np.abs(du), np.abs(dv))
        damp = np.where(step > 2 * size, 2 * size / np.maximum(step, 1e-300), 1.0)
        u = np.clip(u - du * damp, uv0[:, 0] - 2 * size, uv0[:, 0] + 3 * size)
        v = np.clip(v - dv * damp, uv0[:, 1] - 2 * size, uv0[:, 1] + 3 * size)
    S, S_u, S_v = evaluate(Pp, u, v)
    r = S - o_r
    res = np.hypot(np.einsum("kc,kc->k", r, fr[:, 0]), np.einsum("kc,kc->k", r, fr[:, 1]))
    t = np.einsum("kc,kc->k", r, fr[:, 2]) / length[ray]
    eps = 1e-9
    inside = (u >= -eps) & (u <= 1 + eps) & (v >= -eps) & (v <= 1 + eps)
    good = (res <= 1e-9 * max(1.0, np.abs(o).max())) & inside & (t > t_min) & (t < maxt[ray])
    # A candidate whose root lies outside it belongs to a neighbour (also a candidate) unless
    # it fell outside the patch; a candidate without any root is a near miss.
    near = ~((res <= 1e-9 * max(1.0, np.abs(o).max())) & np.isfinite(t))

    out = dict(hit=np.zeros(M, bool), t=np.full(M, np.inf), u=np.zeros(M), v=np.zeros(M),
               patch=np.full(M, -1), ambiguous=np.zeros(M, bool), cos=np.zeros(M))
    np.logical_or.at(out["ambiguous"], ray[near], True)
    idx = np.flatnonzero(good)
    if idx.size:
        order = idx[np.lexsort((t[idx], ray[idx]))]
        first = order[np.r_[True, ray[order][1:] != ray[order][:-1]]]
        rr = ray[first]
        out["hit"][rr] = True
        out["t"][rr] = t[first]
        out["u"][rr] = np.clip(u[first], 0, 1)
        out["v"][rr] = np.clip(v[first], 0, 1)
        out["patch"][rr] = patch[first]
        n = np.cross(S_u[first], S_v[first])
        nn = np.linalg.norm(n, axis=1)
        out["cos"][rr] = np.where(nn > 0, np.abs(np.einsum("kc,kc->k", n, dn[rr]))
                                  / np.maximum(nn, 1e-300), 1.0)
    return out
