/*
    bezier_native.cpp -- the exact core of the `bezier` shape as a native Mitsuba shape.

    One Embree user primitive per leaf of the certified leaf bound that the Python side builds
    (mi_bezier.exact.build); Embree builds and walks the hierarchy over the leaves' boxes, and
    the callback answers one leaf: the ray as two planes, the leaf's net projected onto them,
    the hull cull, Newton from the corner triangles, the uniqueness test and the split of
    undecided (sub-)leaves -- the leaf step of mi_bezier.exact.kernel, with its constants
    handed in at construction (never restated here).

    The plugin is not meant to be written in a scene: mi_bezier's `bezier` plugin builds it
    (backend="exact") from the patches and the leaves it computed.

    .. pluginparameters::

     * - patches
       - |tensor|
       - World-space float32 control points, shape (N, 4, 4, 3), P[i][j] with u over i.
     * - normal_scale
       - |tensor|
       - (N,) each patch's bounding-box diagonal (mi_bezier.core.patch.normal_scale).
     * - leaf_patch
       - |tensor| (uint32)
       - (L,) the patch of each leaf.
     * - leaf_cells
       - |tensor|
       - (L, 4) each leaf's parameter square u0, v0, side and its bounding-box diagonal.
     * - kernel_*
       - |float| / |int| / |bool|
       - The exact kernel's constants (see mi_bezier.plugin.native.kernel_constants).
     * - flip_normals
       - |bool|
       - Negate the normals normalize(dS/du x dS/dv). (Default: false)

    Records: prim_index is the patch, uv its (u, v); p = S(u, v) and n the unit
    dS/du x dS/dv with the limit normal at poles, as mi_bezier.core.patch.normal.
*/

#include <mitsuba/core/plugin.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/render/interaction.h>
#include <mitsuba/render/shape.h>
#include <drjit/tensor.h>

#include <cmath>
#include <cstring>
#include <vector>

NAMESPACE_BEGIN(mitsuba)
NAMESPACE_BEGIN(bezier)

/// The exact kernel's numbers, read from the constructor's properties (one home: Python).
struct KernelConstants {
    int newton_steps, newton_fixed_steps, max_sub_depth, sub_code_depth;
    float newton_converged, newton_settled, interior_margin, border_margin;
    float residual_relative, residual_rounding, tolerance_side, newton_flatness;
    bool refine;

    explicit KernelConstants(const Properties &props)
        : newton_steps((int) props.get<int64_t>("kernel_newton_steps")),
          newton_fixed_steps((int) props.get<int64_t>("kernel_newton_fixed_steps")),
          max_sub_depth((int) props.get<int64_t>("kernel_max_sub_depth")),
          sub_code_depth((int) props.get<int64_t>("kernel_sub_code_depth")),
          newton_converged((float) props.get<double>("kernel_newton_converged")),
          newton_settled((float) props.get<double>("kernel_newton_settled")),
          interior_margin((float) props.get<double>("kernel_interior_margin")),
          border_margin((float) props.get<double>("kernel_border_margin")),
          residual_relative((float) props.get<double>("kernel_residual_relative")),
          residual_rounding((float) props.get<double>("kernel_residual_rounding")),
          tolerance_side((float) props.get<double>("kernel_tolerance_side")),
          newton_flatness((float) props.get<double>("kernel_newton_flatness")),
          refine(props.get<bool>("kernel_refine")) {
        if (max_sub_depth < 0 || max_sub_depth > sub_code_depth || sub_code_depth > 8)
            Throw("bezier_native: kernel_max_sub_depth %i out of range", max_sub_depth);
    }
};

/// A leaf: its patch, its parameter square in the patch and its bounding-box diagonal.
struct Leaf {
    uint32_t patch;
    float u0, v0, size, diagonal;
};

// Compare-and-select min/max, as the Dr.Jit kernel's _fmin/_fmax (operands are never NaN).
inline float fmin_(float a, float b) { return a < b ? a : b; }
inline float fmax_(float a, float b) { return a > b ? a : b; }
inline float lerp_(float x, float y, float t) { return std::fma(t, y - x, x); }

/// The (sub-)leaf's 16 control points in the ray frame: x, y across the ray, z along it.
struct Net {
    float x[16], y[16], z[16];
};

struct Bounds {
    float x_lo, x_hi, y_lo, y_hi, z_lo, z_hi;
};

inline Bounds net_bounds(const Net &q) {
    Bounds b { q.x[0], q.x[0], q.y[0], q.y[0], q.z[0], q.z[0] };
    for (int m = 1; m < 16; ++m) {
        b.x_lo = fmin_(b.x_lo, q.x[m]); b.x_hi = fmax_(b.x_hi, q.x[m]);
        b.y_lo = fmin_(b.y_lo, q.y[m]); b.y_hi = fmax_(b.y_hi, q.y[m]);
        b.z_lo = fmin_(b.z_lo, q.z[m]); b.z_hi = fmax_(b.z_hi, q.z[m]);
    }
    return b;
}

/// Bernstein coefficients of a cubic restricted to [a, b] (de Casteljau at a and at b).
inline void restrict_curve(float *c0, float *c1, float *c2, float *c3, float a, float b) {
    float a0 = lerp_(*c0, *c1, a), a1 = lerp_(*c1, *c2, a), a2 = lerp_(*c2, *c3, a);
    float aa0 = lerp_(a0, a1, a), aa1 = lerp_(a1, a2, a);
    float b0 = lerp_(*c0, *c1, b), b1 = lerp_(*c1, *c2, b), b2 = lerp_(*c2, *c3, b);
    float bb0 = lerp_(b0, b1, b), bb1 = lerp_(b1, b2, b);
    *c0 = lerp_(aa0, aa1, a); *c1 = lerp_(aa0, aa1, b);
    *c2 = lerp_(bb0, bb1, a); *c3 = lerp_(bb0, bb1, b);
}

/// One coordinate of a net restricted to [a_u, b_u] x [a_v, b_v] (rows along v first).
inline void restrict_net(float *q, float a_u, float b_u, float a_v, float b_v) {
    for (int i = 0; i < 4; ++i)
        restrict_curve(q + 4 * i, q + 4 * i + 1, q + 4 * i + 2, q + 4 * i + 3, a_v, b_v);
    for (int j = 0; j < 4; ++j)
        restrict_curve(q + j, q + 4 + j, q + 8 + j, q + 12 + j, a_u, b_u);
}

/// De Casteljau halves of a cubic at t = 1/2.
inline void split_curve(const float c[4], float lo[4], float hi[4]) {
    float a0 = (c[0] + c[1]) * 0.5f, a1 = (c[1] + c[2]) * 0.5f, a2 = (c[2] + c[3]) * 0.5f;
    float b0 = (a0 + a1) * 0.5f, b1 = (a1 + a2) * 0.5f, m = (b0 + b1) * 0.5f;
    lo[0] = c[0]; lo[1] = a0; lo[2] = b0; lo[3] = m;
    hi[0] = m; hi[1] = b1; hi[2] = a2; hi[3] = c[3];
}

/// out[s][t]: one coordinate of the child over the s-th half in u and the t-th in v.
inline void split_net(const float *q, float out[2][2][16]) {
    float rows[4][2][4];
    for (int i = 0; i < 4; ++i)
        split_curve(q + 4 * i, rows[i][0], rows[i][1]);
    for (int t = 0; t < 2; ++t)
        for (int j = 0; j < 4; ++j) {
            float column[4] = { rows[0][t][j], rows[1][t][j], rows[2][t][j], rows[3][t][j] };
            float halves[2][4];
            split_curve(column, halves[0], halves[1]);
            for (int s = 0; s < 2; ++s)
                for (int i = 0; i < 4; ++i)
                    out[s][t][4 * i + j] = halves[s][i];
        }
}

/// Whether a line normal to the net's mean u or v direction separates it from the ray.
inline bool separated(const float *qx, const float *qy, float tol) {
    static const int axes[2][4] = { { 12, 0, 15, 3 }, { 3, 0, 15, 12 } };
    for (const auto &e : axes) {
        float ex = (qx[e[0]] - qx[e[1]]) + (qx[e[2]] - qx[e[3]]),
              ey = (qy[e[0]] - qy[e[1]]) + (qy[e[2]] - qy[e[3]]);
        float px = -ey, py = ex;
        float lo = std::fma(px, qx[0], py * qy[0]), hi = lo;
        for (int m = 1; m < 16; ++m) {
            float w = std::fma(px, qx[m], py * qy[m]);
            lo = fmin_(lo, w); hi = fmax_(hi, w);
        }
        float margin = tol * (std::abs(px) + std::abs(py));
        if (lo > margin || hi < -margin)
            return true;
    }
    return false;
}

/// Whether det(A, B) keeps one sign for A, B in the boxes (interval product).
inline bool det_one_sign(float ux0, float ux1, float uy0, float uy1, float vx0, float vx1,
                         float vy0, float vy1) {
    auto mul = [](float a0, float a1, float b0, float b1, float &lo, float &hi) {
        float p0 = a0 * b0, p1 = a0 * b1, p2 = a1 * b0, p3 = a1 * b1;
        lo = fmin_(fmin_(p0, p1), fmin_(p2, p3));
        hi = fmax_(fmax_(p0, p1), fmax_(p2, p3));
    };
    float p0, p1, m0, m1;
    mul(ux0, ux1, vy0, vy1, p0, p1);
    mul(uy0, uy1, vx0, vx1, m0, m1);
    return (p0 - m1 > 0.f) || (p1 - m0 < 0.f);
}

struct Box2 {
    float x_lo, x_hi, y_lo, y_hi;
    void add(float x, float y) {
        x_lo = fmin_(x_lo, x); x_hi = fmax_(x_hi, x);
        y_lo = fmin_(y_lo, y); y_hi = fmax_(y_hi, y);
    }
};

inline bool same(const float *qx, const float *qy, const int (&ids)[4]) {
    for (int k = 1; k < 4; ++k)
        if (!(qx[ids[0]] == qx[ids[k]] && qy[ids[0]] == qy[ids[k]]))
            return false;
    return true;
}

static const int ROW_U0[4] = { 0, 1, 2, 3 }, ROW_U1[4] = { 12, 13, 14, 15 },
                 COL_V0[4] = { 0, 4, 8, 12 }, COL_V1[4] = { 3, 7, 11, 15 };

/// The uniqueness test where an edge of the net may be collapsed to a point (a pole): the
/// collapsed edge's factor taken out of the derivative across it (see the Dr.Jit kernel's
/// _unique_root_pole for the derivation).
inline bool unique_root_pole(const float *qx, const float *qy) {
    bool u0 = same(qx, qy, ROW_U0), u1 = same(qx, qy, ROW_U1) && !u0,
         v0 = same(qx, qy, COL_V0), v1 = same(qx, qy, COL_V1) && !v0;
    // dux[j][i]: along u (i -> i + 1) in column j; dvx[i][j]: along v in row i.
    float dux[4][3], duy[4][3], dvx[4][3], dvy[4][3];
    for (int j = 0; j < 4; ++j)
        for (int i = 0; i < 3; ++i) {
            dux[j][i] = qx[4 * i + 4 + j] - qx[4 * i + j];
            duy[j][i] = qy[4 * i + 4 + j] - qy[4 * i + j];
        }
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 3; ++j) {
            dvx[i][j] = qx[4 * i + j + 1] - qx[4 * i + j];
            dvy[i][j] = qy[4 * i + j + 1] - qy[4 * i + j];
        }
    // The 4 lines' differences with a collapsed first (last) line replaced by the others
    // weighted (3, 3/2, 1) ((1, 3/2, 3)): B_i(t) / t in the quadratic Bernstein basis.
    auto weighted = [](const float (&dx)[4][3], const float (&dy)[4][3], bool lo_edge,
                       bool hi_edge) {
        Box2 b { INFINITY, -INFINITY, INFINITY, -INFINITY };
        for (int line = 0; line < 4; ++line) {
            int src = line;
            float w = 1.f;
            if (line == 1 || line == 2)
                w = lo_edge ? (line == 1 ? 3.f : 1.5f) : (hi_edge ? (line == 1 ? 1.5f : 3.f) : 1.f);
            if (line == 0 && lo_edge)
                src = 3;
            if (line == 3 && hi_edge)
                src = 0;
            for (int k = 0; k < 3; ++k)
                b.add(w * dx[src][k], w * dy[src][k]);
        }
        return b;
    };
    Box2 bu = weighted(dux, duy, v0, v1), bv = weighted(dvx, dvy, u0, u1);
    return det_one_sign(bu.x_lo, bu.x_hi, bu.y_lo, bu.y_hi, bv.x_lo, bv.x_hi, bv.y_lo, bv.y_hi);
}

/// Whether F is one-to-one on the (sub-)leaf: det(A, B) of one sign over the boxes of the
/// derivative nets, after mapping the net by the adjugate of its mean Jacobian.
inline bool unique_root(const float *qx_in, const float *qy_in) {
    float qx[16], qy[16];
    // ---- Precondition: Y = adj(mean Jacobian) / (|e_u| |e_v|), identity near singular ----
    float eux = (qx_in[12] - qx_in[0]) + (qx_in[15] - qx_in[3]),
          euy = (qy_in[12] - qy_in[0]) + (qy_in[15] - qy_in[3]);
    float evx = (qx_in[3] - qx_in[0]) + (qx_in[15] - qx_in[12]),
          evy = (qy_in[3] - qy_in[0]) + (qy_in[15] - qy_in[12]);
    float det = eux * evy - euy * evx;
    float norm_u = std::fma(eux, eux, euy * euy), norm_v = std::fma(evx, evx, evy * evy);
    bool regular = det * det > 1e-6f * norm_u * norm_v;
    float s = regular ? 1.f / std::sqrt(norm_u * norm_v) : 0.f;
    float y00 = regular ? evy * s : 1.f, y01 = regular ? -evx * s : 0.f,
          y10 = regular ? -euy * s : 0.f, y11 = regular ? eux * s : 1.f;
    for (int m = 0; m < 16; ++m) {
        qx[m] = std::fma(y00, qx_in[m], y01 * qy_in[m]);
        qy[m] = std::fma(y10, qx_in[m], y11 * qy_in[m]);
    }
    Box2 bu { INFINITY, -INFINITY, INFINITY, -INFINITY }, bv = bu;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j)
            bu.add(qx[4 * i + 4 + j] - qx[4 * i + j], qy[4 * i + 4 + j] - qy[4 * i + j]);
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 3; ++j)
            bv.add(qx[4 * i + j + 1] - qx[4 * i + j], qy[4 * i + j + 1] - qy[4 * i + j]);
    if (det_one_sign(bu.x_lo, bu.x_hi, bu.y_lo, bu.y_hi, bv.x_lo, bv.x_hi, bv.y_lo, bv.y_hi))
        return true;
    bool collapsed = same(qx, qy, ROW_U0) || same(qx, qy, ROW_U1) || same(qx, qy, COL_V0) ||
                     same(qx, qy, COL_V1);
    return collapsed && unique_root_pole(qx, qy);
}

inline void bernstein(float t, float B[4]) {
    float s = 1.f - t;
    B[0] = s * s * s; B[1] = 3.f * t * s * s; B[2] = 3.f * t * t * s; B[3] = t * t * t;
}

inline void bernstein_derivative(float t, float D[4]) {
    float s = 1.f - t;
    D[0] = -3.f * s * s; D[1] = 3.f * s * (s - 2.f * t);
    D[2] = 3.f * t * (2.f * s - t); D[3] = 3.f * t * t;
}

/// F and its partial derivatives for the projected control points.
inline void eval_2d(const float *qx, const float *qy, float u, float v, float &Fx, float &Fy,
                    float &Fux, float &Fuy, float &Fvx, float &Fvy) {
    float Bu[4], Bv[4], dBu[4], dBv[4];
    bernstein(u, Bu); bernstein(v, Bv);
    bernstein_derivative(u, dBu); bernstein_derivative(v, dBv);
    for (int i = 0; i < 4; ++i) {
        int r = 4 * i;
        float Rx = qx[r] * Bv[0] + qx[r + 1] * Bv[1] + qx[r + 2] * Bv[2] + qx[r + 3] * Bv[3];
        float Ry = qy[r] * Bv[0] + qy[r + 1] * Bv[1] + qy[r + 2] * Bv[2] + qy[r + 3] * Bv[3];
        float Sx = qx[r] * dBv[0] + qx[r + 1] * dBv[1] + qx[r + 2] * dBv[2] + qx[r + 3] * dBv[3];
        float Sy = qy[r] * dBv[0] + qy[r + 1] * dBv[1] + qy[r + 2] * dBv[2] + qy[r + 3] * dBv[3];
        if (i == 0) {
            Fx = Rx * Bu[0]; Fy = Ry * Bu[0]; Fux = Rx * dBu[0]; Fuy = Ry * dBu[0];
            Fvx = Sx * Bu[0]; Fvy = Sy * Bu[0];
        } else {
            Fx = std::fma(Rx, Bu[i], Fx); Fy = std::fma(Ry, Bu[i], Fy);
            Fux = std::fma(Rx, dBu[i], Fux); Fuy = std::fma(Ry, dBu[i], Fuy);
            Fvx = std::fma(Sx, Bu[i], Fvx); Fvy = std::fma(Sy, Bu[i], Fvy);
        }
    }
}

inline float eval_1d(const float *q, const float Bu[4], const float Bv[4]) {
    float acc = 0.f;
    for (int i = 0; i < 4; ++i) {
        int r = 4 * i;
        float row = q[r] * Bv[0] + q[r + 1] * Bv[1] + q[r + 2] * Bv[2] + q[r + 3] * Bv[3];
        acc = i == 0 ? row * Bu[0] : std::fma(row, Bu[i], acc);
    }
    return acc;
}

/// One damped Newton step on F; returns |step| (after damping).
inline float newton_step(const float *qx, const float *qy, float &u, float &v) {
    float Fx, Fy, Fux, Fuy, Fvx, Fvy;
    eval_2d(qx, qy, u, v, Fx, Fy, Fux, Fuy, Fvx, Fvy);
    float det = Fux * Fvy - Fuy * Fvx;
    float inv = std::abs(det) > 0.f ? 1.f / det : 0.f;
    float du = (Fx * Fvy - Fy * Fvx) * inv, dv = (Fux * Fy - Fuy * Fx) * inv;
    // Damping: a step longer than the leaf is cut back, so a bad start cannot run away.
    float step = fmax_(std::abs(du), std::abs(dv));
    float damp = step > 0.5f ? 0.5f / step : 1.f;
    u = fmin_(fmax_(u - du * damp, -0.5f), 1.5f);
    v = fmin_(fmax_(v - dv * damp, -0.5f), 1.5f);
    return step * damp;
}

/// Where the ray (the 2D origin) meets the corners' two triangles, clamped to [0, 1]^2.
inline void triangle_start(const float *qx, const float *qy, float &u, float &v) {
    auto bary = [](float px, float py, float qx_, float qy_, float rx, float ry, float &wq,
                   float &wr) {
        float area = (qx_ - px) * (ry - py) - (qy_ - py) * (rx - px);
        float a = (px * (ry - py) - py * (rx - px)) * -1.f;
        float b = (qx_ - px) * (-py) - (qy_ - py) * (-px);
        bool ok = std::abs(area) > 0.f;
        float inv = ok ? 1.f / area : 0.f;
        wq = a * inv; wr = b * inv;
        return ok;
    };
    float wb, wd, wd2, wc;
    bool ok1 = bary(qx[0], qy[0], qx[12], qy[12], qx[15], qy[15], wb, wd);
    bool ok2 = bary(qx[0], qy[0], qx[15], qy[15], qx[3], qy[3], wd2, wc);
    float u1 = wb + wd, v1 = wd, u2 = wd2, v2 = wd2 + wc;
    bool first = ok1 && (u1 >= v1 || !ok2);
    u = first ? u1 : (ok2 ? u2 : 0.5f);
    v = first ? v1 : (ok2 ? v2 : 0.5f);
    if (!std::isfinite(u)) u = 0.5f;
    if (!std::isfinite(v)) v = 0.5f;
    u = fmin_(fmax_(u, 0.f), 1.f);
    v = fmin_(fmax_(v, 0.f), 1.f);
}

/// Whether the net is flat enough for Newton (the leaf bound below newton_flatness times the
/// net's diagonal), for leaves of a coarse tree.
inline bool flat(const Net &q, float dx, float dy, float dz, float newton_flatness) {
    const float *P[3] = { q.x, q.y, q.z };
    float worst = 0.f;
    for (int i = 0; i < 4; ++i) {
        float a = i / 3.f;
        for (int j = 0; j < 4; ++j) {
            float b = j / 3.f, e2 = 0.f;
            for (int c = 0; c < 3; ++c) {
                const float *p = P[c];
                float L = (p[0] * (1 - a) + p[12] * a) * (1 - b) + (p[3] * (1 - a) + p[15] * a) * b;
                float e = p[4 * i + j] - L;
                e2 = c == 0 ? e * e : std::fma(e, e, e2);
            }
            worst = (i == 0 && j == 0) ? e2 : fmax_(worst, e2);
        }
    }
    float twist2 = 0.f;
    for (int c = 0; c < 3; ++c) {
        const float *p = P[c];
        float w = p[0] - p[12] - p[3] + p[15];
        twist2 = c == 0 ? w * w : std::fma(w, w, twist2);
    }
    float error = std::sqrt(worst) + 0.25f * std::sqrt(twist2);
    return error <= newton_flatness * std::sqrt(std::fma(dx, dx, std::fma(dy, dy, dz * dz)));
}

/// A ray prepared as the kernel's RayFrame: unit direction d, plane normals n1, n2.
struct RayFrame {
    float o[3], d[3], n1[3], n2[3];
    float length;   ///< |ray.d|: t along d is t along the unit direction over this
    bool ok;
};

inline RayFrame ray_frame(const float o[3], const float d[3], float maxt) {
    RayFrame r;
    // The length of d from d scaled by its largest component (no under/overflow).
    float d_scale = fmax_(fmax_(std::abs(d[0]), std::abs(d[1])), std::abs(d[2]));
    float inv_scale = d_scale > 0.f ? d_scale : 1.f;
    float du[3] = { d[0] / inv_scale, d[1] / inv_scale, d[2] / inv_scale };
    float unit_length = std::sqrt(du[0] * du[0] + du[1] * du[1] + du[2] * du[2]);
    r.length = unit_length * d_scale;
    r.ok = std::isfinite(o[0]) && std::isfinite(o[1]) && std::isfinite(o[2]) &&
           std::isfinite(r.length) && r.length > 0.f && !(maxt <= 0.f) && !std::isnan(maxt);
    for (int c = 0; c < 3; ++c) {
        r.o[c] = r.ok ? o[c] : 0.f;
        r.d[c] = r.ok ? du[c] / unit_length : (c == 2 ? 1.f : 0.f);
    }
    if (!r.ok)
        r.length = 1.f;
    // Two vectors orthogonal to d (Duff et al. 2017), as mi_bezier.exact.build.orthonormal_basis.
    const float *n = r.d;
    float sign = std::copysign(1.f, n[2]);
    float a = -1.f / (sign + n[2]);
    float b = n[0] * n[1] * a;
    r.n1[0] = std::fma(n[0] * n[0] * a, sign, 1.f); r.n1[1] = sign * b; r.n1[2] = -sign * n[0];
    r.n2[0] = b; r.n2[1] = std::fma(n[1] * n[1], a, sign); r.n2[2] = -n[1];
    return r;
}

/// A hit inside one leaf: t along the unit direction and the patch's (u, v).
struct LeafHit {
    float t, u, v;
    bool found;
};

/**
 * The nearest root of the ray in one leaf with 0 < t < t_best (t along the unit direction),
 * or any root with `any_hit`: the kernel's leaf step (_visit_leaf), with the sub-rectangles
 * of undecided (sub-)leaves on a local stack, nearest first.
 */
inline LeafHit intersect_leaf(const KernelConstants &K, const Leaf &leaf, const float *cp,
                              const RayFrame &ray, float t_best, bool any_hit) {
    LeafHit hit { t_best, 0.f, 0.f, false };
    // The patch's net in the ray frame (the leaf's is its restriction: both are affine).
    Net patch_net;
    for (int m = 0; m < 16; ++m) {
        float r[3] = { cp[3 * m] - ray.o[0], cp[3 * m + 1] - ray.o[1], cp[3 * m + 2] - ray.o[2] };
        patch_net.x[m] = std::fma(r[0], ray.n1[0], std::fma(r[1], ray.n1[1], r[2] * ray.n1[2]));
        patch_net.y[m] = std::fma(r[0], ray.n2[0], std::fma(r[1], ray.n2[1], r[2] * ray.n2[2]));
        patch_net.z[m] = std::fma(r[0], ray.d[0], std::fma(r[1], ray.d[1], r[2] * ray.d[2]));
    }
    const float unit = 1.f / (float) (1 << K.sub_code_depth);
    // Stack of (entry distance, sub-rectangle code depth | su << 4 | sv << 12); at most
    // three siblings wait per level, plus the four children of the deepest split.
    struct Entry { float key; uint32_t sub; };
    Entry stack[4 * 9];
    int sp = 0;
    stack[sp++] = { 0.f, 0u };
    while (sp > 0) {
        Entry e = stack[--sp];
        if (e.key > hit.t)
            continue;
        uint32_t sub = e.sub, depth = sub & 0xF;
        float r_au = (float) ((sub >> 4) & 0xFF) * unit, r_av = (float) ((sub >> 12) & 0xFF) * unit;
        float r_side = (float) (1u << (K.sub_code_depth - depth)) * unit;
        float a_u = std::fma(r_au, leaf.size, leaf.u0), a_v = std::fma(r_av, leaf.size, leaf.v0);
        float side = r_side * leaf.size;
        Net q = patch_net;
        restrict_net(q.x, a_u, a_u + side, a_v, a_v + side);
        restrict_net(q.y, a_u, a_u + side, a_v, a_v + side);
        restrict_net(q.z, a_u, a_u + side, a_v, a_v + side);

        // ---- Cull: the convex hull of the projected control points must contain the ray ----
        Bounds b = net_bounds(q);
        float tol = K.residual_relative * leaf.diagonal * fmin_(r_side, K.tolerance_side) +
                    K.residual_rounding * fmax_(std::abs(b.z_lo), std::abs(b.z_hi));
        bool candidate = b.x_lo <= tol && b.x_hi >= -tol && b.y_lo <= tol && b.y_hi >= -tol &&
                         b.z_hi > 0.f && b.z_lo <= hit.t && !separated(q.x, q.y, tol);
        if (!candidate)
            continue;

        // ---- Newton from the corner triangles, then acceptance ----
        bool unique = unique_root(q.x, q.y);
        float u, v;
        triangle_start(q.x, q.y, u, v);
        float step = 0.f;
        for (int i = 0; i < K.newton_fixed_steps; ++i)
            step = newton_step(q.x, q.y, u, v);
        for (int i = K.newton_fixed_steps; i < K.newton_steps && step > K.newton_converged; ++i)
            step = newton_step(q.x, q.y, u, v);
        float Bu[4], Bv[4];
        bernstein(u, Bu); bernstein(v, Bv);
        float Fx = eval_1d(q.x, Bu, Bv), Fy = eval_1d(q.y, Bu, Bv), t = eval_1d(q.z, Bu, Bv);
        float ul = std::fma(u, r_side, r_au), vl = std::fma(v, r_side, r_av);
        float margin = K.interior_margin * r_side;
        // Generous inside the patch (beyond a leaf's edge lies its neighbour), tiny at the
        // patch's own border (a ray at a shared edge finds one side).
        float u_lo = leaf.u0 == 0.f ? -K.border_margin : r_au - margin;
        float u_hi = leaf.u0 + leaf.size == 1.f ? 1.f + K.border_margin : r_au + r_side + margin;
        float v_lo = leaf.v0 == 0.f ? -K.border_margin : r_av - margin;
        float v_hi = leaf.v0 + leaf.size == 1.f ? 1.f + K.border_margin : r_av + r_side + margin;
        u_lo = fmax_(u_lo, r_au - margin); u_hi = fmin_(u_hi, r_au + r_side + margin);
        v_lo = fmax_(v_lo, r_av - margin); v_hi = fmin_(v_hi, r_av + r_side + margin);
        bool residual_ok = std::fma(Fx, Fx, Fy * Fy) <= tol * tol;
        bool found = residual_ok && ul >= u_lo && ul <= u_hi && vl >= v_lo && vl <= v_hi &&
                     t > 0.f && t < hit.t;
        bool proven = residual_ok && step <= K.newton_settled && unique && ul >= r_au &&
                      ul <= r_au + r_side && vl >= r_av && vl <= r_av + r_side;
        bool curved = false;
        if (K.refine && !proven && (int) depth < K.max_sub_depth)
            curved = !flat(q, b.x_hi - b.x_lo, b.y_hi - b.y_lo, b.z_hi - b.z_lo, K.newton_flatness);
        if (found) {
            hit.t = t;
            hit.u = fmin_(fmax_(std::fma(ul, leaf.size, leaf.u0), 0.f), 1.f);
            hit.v = fmin_(fmax_(std::fma(vl, leaf.size, leaf.v0), 0.f), 1.f);
            hit.found = true;
            if (any_hit)
                return hit;
        }

        // ---- Undecided: split into four sub-rectangles, nearest on top ----
        if ((unique && !curved) || (int) depth >= K.max_sub_depth || !(b.z_lo <= hit.t))
            continue;
        float halves[3][2][2][16];
        split_net(q.x, halves[0]); split_net(q.y, halves[1]); split_net(q.z, halves[2]);
        float wide = 2.f * tol;
        uint32_t lead = (uint32_t) K.sub_code_depth - 1 - depth;
        uint32_t su0 = (sub >> 4) & 0xFF, sv0 = (sub >> 12) & 0xFF;
        Entry kids[4];
        for (int c = 0; c < 4; ++c) {
            Net child;
            std::memcpy(child.x, halves[0][c >> 1][c & 1], sizeof(child.x));
            std::memcpy(child.y, halves[1][c >> 1][c & 1], sizeof(child.y));
            std::memcpy(child.z, halves[2][c >> 1][c & 1], sizeof(child.z));
            Bounds cb = net_bounds(child);
            bool keep = cb.x_lo <= wide && cb.x_hi >= -wide && cb.y_lo <= wide &&
                        cb.y_hi >= -wide && cb.z_hi > -wide && cb.z_lo <= hit.t + wide &&
                        !separated(child.x, child.y, wide);
            kids[c].key = keep ? fmax_(cb.z_lo - wide, e.key) : INFINITY;
            kids[c].sub = (depth + 1) | ((su0 + ((uint32_t) (c >> 1) << lead)) << 4) |
                          ((sv0 + ((uint32_t) (c & 1) << lead)) << 12);
        }
        // Sort by key (5-comparator network), push the farthest first.
        static const int net5[5][2] = { { 0, 1 }, { 2, 3 }, { 0, 2 }, { 1, 3 }, { 1, 2 } };
        for (const auto &p : net5)
            if (kids[p[1]].key < kids[p[0]].key)
                std::swap(kids[p[0]], kids[p[1]]);
        for (int c = 3; c >= 0; --c)
            if (kids[c].key < INFINITY)
                stack[sp++] = kids[c];
    }
    return hit;
}

NAMESPACE_END(bezier)

template <typename Float, typename Spectrum>
class BezierNative final : public Shape<Float, Spectrum> {
public:
    MI_IMPORT_BASE(Shape, m_to_world, m_emitter, m_sensor, m_discontinuity_types, initialize,
                   mark_dirty, get_children_string)
    MI_IMPORT_TYPES()

    using typename Base::ScalarIndex;
    using typename Base::ScalarSize;
    using FloatStorage = DynamicBuffer<Float>;
    using UInt32Storage = DynamicBuffer<UInt32>;
    using TensorXu = dr::Tensor<UInt32Storage>;

    BezierNative(const Properties &props) : Base(props), m_constants(props) {
        m_flip_normals = props.get<bool>("flip_normals", false);
        m_degenerate_relative = (float) props.get<double>("kernel_degenerate_relative");
        if (m_emitter || m_sensor)
            Throw("bezier shape: area emitters and sensors on the exact shape are not "
                  "implemented yet; use backend=\"mesh\" for this shape");
        // No discontinuities are reported: projective integrators do not sample this shape.
        m_discontinuity_types = (uint32_t) DiscontinuityFlags::Empty;

        const TensorXf &patches = props.get_any<TensorXf>("patches");
        const TensorXf &scale = props.get_any<TensorXf>("normal_scale");
        const TensorXu &leaf_patch = props.get_any<TensorXu>("leaf_patch");
        const TensorXf &cells = props.get_any<TensorXf>("leaf_cells");
        std::vector<float> cp = host_copy<float>(patches.array()),
                           cell = host_copy<float>(cells.array());
        std::vector<uint32_t> lp = host_copy<uint32_t>(leaf_patch.array());
        size_t N = cp.size() / 48, L = lp.size();
        if (N == 0 || cp.size() != 48 * N || cell.size() != 4 * L || L == 0 ||
            host_copy<float>(scale.array()).size() != N)
            Throw("bezier_native: inconsistent patches (%zu numbers) and leaves (%zu, %zu)",
                  cp.size(), L, cell.size());
        m_cp_host = std::move(cp);
        m_leaves.resize(L);
        m_leaf_boxes.resize(L);
        for (size_t k = 0; k < L; ++k) {
            if (lp[k] >= N)
                Throw("bezier_native: leaf %zu names patch %u of %zu", k, lp[k], N);
            m_leaves[k] = { lp[k], cell[4 * k], cell[4 * k + 1], cell[4 * k + 2], cell[4 * k + 3] };
            m_leaf_boxes[k] = leaf_box(m_leaves[k]);
            m_bbox.expand(m_leaf_boxes[k]);
        }
        // The records' buffers (differentiable types; detached in this slice).
        m_cp = dr::load<FloatStorage>(m_cp_host.data(), m_cp_host.size());
        m_normal_scale = FloatStorage(scale.array());
        m_leaf_patch = UInt32Storage(leaf_patch.array());
        m_patch_tensor = patches;
        initialize();
    }

    // =============================================================
    //! @{ \name Sizes and boxes
    // =============================================================

    ScalarBoundingBox3f bbox() const override { return m_bbox; }

    ScalarBoundingBox3f bbox(ScalarIndex index) const override { return m_leaf_boxes[index]; }

    ScalarSize primitive_count() const override { return (ScalarSize) m_leaves.size(); }

    Float surface_area() const override {
        Throw("bezier shape: surface_area() of the exact shape is not implemented yet; use "
              "backend=\"mesh\"");
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Ray tracing routines
    // =============================================================

    template <typename FloatP, typename Ray3fP>
    std::tuple<dr::mask_t<FloatP>, FloatP, Point<FloatP, 2>, dr::uint32_array_t<FloatP>,
               dr::uint32_array_t<FloatP>>
    ray_intersect_preliminary_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                   dr::mask_t<FloatP> active) const {
        MI_MASK_ARGUMENT(active);
        using UInt32P = dr::uint32_array_t<FloatP>;
        if constexpr (dr::is_jit_v<FloatP>) {
            refuse_jit_call();
            return { false, dr::Infinity<FloatP>, 0.f, UInt32P(0), UInt32P(0) };
        } else {
        constexpr size_t N = lanes<FloatP>();
        Lanes<N> rays(ray, active);
        alignas(64) float t[N], u[N], v[N];
        for (size_t i = 0; i < N; ++i) {
            t[i] = dr::Infinity<float>;
            u[i] = v[i] = 0.f;
            // Lane by lane: Embree hands a packet of rays to one leaf, and most lanes of an
            // incoherent packet are inactive there.
            if (rays.active[i]) {
                bezier::LeafHit h = intersect_lane(rays, i, prim_index, false);
                if (h.found) {
                    t[i] = h.t;
                    u[i] = h.u;
                    v[i] = h.v;
                }
            }
        }
        FloatP tp = from_lanes<FloatP>(t);
        return { tp < dr::Infinity<FloatP>, tp,
                 Point<FloatP, 2>(from_lanes<FloatP>(u), from_lanes<FloatP>(v)),
                 UInt32P((uint32_t) -1), UInt32P(prim_index) };
        }
    }

    template <typename FloatP, typename Ray3fP>
    dr::mask_t<FloatP> ray_test_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                     dr::mask_t<FloatP> active) const {
        MI_MASK_ARGUMENT(active);
        if constexpr (dr::is_jit_v<FloatP>) {
            refuse_jit_call();
            return false;
        } else {
            constexpr size_t N = lanes<FloatP>();
            Lanes<N> rays(ray, active);
            alignas(64) float hit[N];
            for (size_t i = 0; i < N; ++i)
                hit[i] = rays.active[i] && intersect_lane(rays, i, prim_index, true).found ? 1.f : 0.f;
            return from_lanes<FloatP>(hit) > 0.f;
        }
    }

    /// The per-primitive routines answer Embree's callbacks (scalar rays and packets); the
    /// shape's whole answer is the scene's (scene.ray_intersect), which Embree assembles.
    [[noreturn]] static void refuse_jit_call() {
        Throw("bezier shape (exact backend): the shape's own ray_intersect_preliminary / "
              "ray_test answer one leaf for Embree; query the scene "
              "(scene.ray_intersect / scene.ray_test) instead");
    }

    MI_SHAPE_DEFINE_RAY_INTERSECT_METHODS()

    SurfaceInteraction3f compute_surface_interaction(const Ray3f &ray,
                                                     const PreliminaryIntersection3f &pi,
                                                     uint32_t ray_flags,
                                                     uint32_t recursion_depth,
                                                     Mask active) const override {
        MI_MASK_ARGUMENT(active);
        if (recursion_depth > 0)
            return dr::zeros<SurfaceInteraction3f>();
        bool need_dn_duv = has_flag(ray_flags, RayFlags::dNSdUV) ||
                           has_flag(ray_flags, RayFlags::dNGdUV);
        bool need_dp_duv = has_flag(ray_flags, RayFlags::dPdUV) || need_dn_duv;
        bool need_uv = has_flag(ray_flags, RayFlags::UV) || need_dp_duv;
        active &= pi.is_valid();

        // pi.prim_index is the Embree primitive: the leaf; its patch is the record's.
        UInt32 leaf = dr::select(active, pi.prim_index, 0u);
        UInt32 patch = dr::gather<UInt32>(m_leaf_patch, leaf, active);
        Point3f P[16];
        for (int m = 0; m < 16; ++m)
            for (int c = 0; c < 3; ++c)
                P[m][c] = dr::gather<Float>(m_cp, patch * 48u + (uint32_t) (3 * m + c), active);
        Float scale = dr::gather<Float>(m_normal_scale, patch, active);
        Float u = dr::clip(pi.prim_uv.x(), 0.f, 1.f), v = dr::clip(pi.prim_uv.y(), 0.f, 1.f);

        auto [S, S_u, S_v] = evaluate(P, u, v);
        Vector3f n = limit_normal(P, u, v, S_u, S_v, scale);
        if (m_flip_normals)
            n = -n;

        SurfaceInteraction3f si = dr::zeros<SurfaceInteraction3f>();
        si.t = dr::select(active, pi.t, dr::Infinity<Float>);
        si.p = dr::select(active, S, 0.f);
        si.n = dr::select(active, Normal3f(n), 0.f);
        si.sh_frame.n = si.n;
        if (need_uv)
            si.uv = dr::select(active, Point2f(u, v), 0.f);
        if (need_dp_duv) {
            si.dp_du = dr::select(active, S_u, 0.f);
            si.dp_dv = dr::select(active, S_v, 0.f);
        }
        if (need_dn_duv) {
            auto [S_uu, S_uv, S_vv] = evaluate_second(P, u, v);
            Vector3f N = dr::cross(S_u, S_v);
            Float length = dr::norm(N);
            Float inv = dr::select(length > 0.f, dr::rcp(length), 0.f) * dr::sign(dr::dot(N, n));
            Vector3f dN_du = dr::cross(S_uu, S_v) + dr::cross(S_u, S_uv),
                     dN_dv = dr::cross(S_uv, S_v) + dr::cross(S_u, S_vv);
            si.dn_du = dr::select(active, (dN_du - n * dr::dot(n, dN_du)) * inv, 0.f);
            si.dn_dv = dr::select(active, (dN_dv - n * dr::dot(n, dN_dv)) * inv, 0.f);
        }
        si.prim_index = dr::select(active, patch, 0u);
        si.shape = this;
        si.instance = nullptr;
        return si;
    }

    //! @}
    // =============================================================

    void traverse(TraversalCallback *cb) override {
        Base::traverse(cb);
        cb->put("control_points", m_patch_tensor, ParamFlags::NonDifferentiable);
    }

    void parameters_changed(const std::vector<std::string> &keys) override {
        if (string::contains(keys, "control_points"))
            Throw("bezier shape: control_points updates on the exact shape are not "
                  "implemented yet; use backend=\"mesh\" for shapes whose control points "
                  "change (or are differentiated)");
        Base::parameters_changed(keys);
    }

    bool parameters_grad_enabled() const override { return false; }

    std::string to_string() const override {
        std::ostringstream oss;
        oss << "BezierNative[" << std::endl
            << "  patches = " << m_cp_host.size() / 48 << "," << std::endl
            << "  leaves = " << m_leaves.size() << "," << std::endl
            << "  bbox = " << string::indent(m_bbox) << "," << std::endl
            << "  " << string::indent(get_children_string()) << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(BezierNative)

private:
    template <typename T, typename Array> static std::vector<T> host_copy(const Array &a) {
        std::vector<T> out(dr::width(a));
        // LLVM arrays live in host memory: evaluated and synchronized, they are read in place.
        if constexpr (dr::is_jit_v<Array>) {
            dr::eval(a);
            dr::sync_thread();
        }
        std::memcpy(out.data(), a.data(), out.size() * sizeof(T));
        return out;
    }

    /// The leaf's box: its control-point hull (float64 de Casteljau of the float32 patch),
    /// padded outwards so that float32 rounding in Embree's box test never drops it.
    ScalarBoundingBox3f leaf_box(const bezier::Leaf &leaf) const {
        const float *cp = &m_cp_host[48 * (size_t) leaf.patch];
        double q[3][16];
        for (int m = 0; m < 16; ++m)
            for (int c = 0; c < 3; ++c)
                q[c][m] = cp[3 * m + c];
        double a_u = leaf.u0, b_u = (double) leaf.u0 + leaf.size,
               a_v = leaf.v0, b_v = (double) leaf.v0 + leaf.size;
        auto restrict = [](double *c, int s, double a, double b) {
            auto lerp = [](double x, double y, double t) { return x + t * (y - x); };
            double c0 = c[0], c1 = c[s], c2 = c[2 * s], c3 = c[3 * s];
            double a0 = lerp(c0, c1, a), a1 = lerp(c1, c2, a), a2 = lerp(c2, c3, a);
            double aa0 = lerp(a0, a1, a), aa1 = lerp(a1, a2, a);
            double b0 = lerp(c0, c1, b), b1 = lerp(c1, c2, b), b2 = lerp(c2, c3, b);
            double bb0 = lerp(b0, b1, b), bb1 = lerp(b1, b2, b);
            c[0] = lerp(aa0, aa1, a); c[s] = lerp(aa0, aa1, b);
            c[2 * s] = lerp(bb0, bb1, a); c[3 * s] = lerp(bb0, bb1, b);
        };
        double lo[3], hi[3], scale = 0.0, extent = 0.0;
        for (int c = 0; c < 3; ++c) {
            for (int i = 0; i < 4; ++i)
                restrict(q[c] + 4 * i, 1, a_v, b_v);
            for (int j = 0; j < 4; ++j)
                restrict(q[c] + j, 4, a_u, b_u);
            lo[c] = hi[c] = q[c][0];
            for (int m = 1; m < 16; ++m) {
                lo[c] = std::min(lo[c], q[c][m]);
                hi[c] = std::max(hi[c], q[c][m]);
            }
            scale = std::max(scale, std::max(std::abs(lo[c]), std::abs(hi[c])));
            extent = std::max(extent, hi[c] - lo[c]);
        }
        double pad = 1e-6 * std::max(scale, extent) + 1e-30;
        ScalarBoundingBox3f box;
        for (int c = 0; c < 3; ++c) {
            box.min[c] = std::nextafter((float) (lo[c] - pad), -INFINITY);
            box.max[c] = std::nextafter((float) (hi[c] + pad), INFINITY);
        }
        return box;
    }

    template <typename FloatP> static constexpr size_t lanes() {
        if constexpr (std::is_arithmetic_v<FloatP>)
            return 1;
        else
            return dr::size_v<FloatP>;
    }

    template <typename T> static void to_lanes(const T &x, float *out) {
        if constexpr (std::is_arithmetic_v<T>)
            out[0] = (float) x;
        else
            dr::store(out, x);
    }

    template <typename FloatP> static FloatP from_lanes(const float *in) {
        if constexpr (std::is_arithmetic_v<FloatP>)
            return in[0];
        else
            return dr::load<FloatP>(in);
    }

    /// A packet of rays (or one ray) as plain float lanes.
    template <size_t N> struct Lanes {
        alignas(64) float o[3][N], d[3][N], maxt[N];
        bool active[N];

        template <typename Ray3fP, typename MaskP> Lanes(const Ray3fP &ray, const MaskP &mask) {
            for (int c = 0; c < 3; ++c) {
                to_lanes(ray.o[c], o[c]);
                to_lanes(ray.d[c], d[c]);
            }
            to_lanes(ray.maxt, maxt);
            alignas(64) float m[N];
            using FloatP = std::decay_t<decltype(ray.maxt)>;
            if constexpr (std::is_arithmetic_v<FloatP>)
                m[0] = mask ? 1.f : 0.f;
            else
                to_lanes(dr::select(mask, FloatP(1.f), FloatP(0.f)), m);
            for (size_t i = 0; i < N; ++i)
                active[i] = m[i] != 0.f;
        }
    };

    template <size_t N>
    bezier::LeafHit intersect_lane(const Lanes<N> &rays, size_t i, ScalarIndex prim_index,
                                   bool any_hit) const {
        float o[3] = { rays.o[0][i], rays.o[1][i], rays.o[2][i] },
              d[3] = { rays.d[0][i], rays.d[1][i], rays.d[2][i] };
        float maxt = rays.maxt[i];
        bezier::RayFrame frame = bezier::ray_frame(o, d, maxt);
        if (!frame.ok)
            return { 0.f, 0.f, 0.f, false };
        const bezier::Leaf &leaf = m_leaves[prim_index];
        float t_max = std::min(maxt * frame.length, std::numeric_limits<float>::max());
        bezier::LeafHit h = bezier::intersect_leaf(m_constants, leaf,
                                                   &m_cp_host[48 * (size_t) leaf.patch], frame,
                                                   t_max, any_hit);
        h.t /= frame.length;
        return h;
    }

    // ---- Patch evaluation for the records (mi_bezier.core.patch, in Mitsuba types) ----

    static void basis(const Float &t, Float B[4]) {
        Float s = 1.f - t;
        B[0] = s * s * s; B[1] = 3.f * t * s * s; B[2] = 3.f * t * t * s; B[3] = t * t * t;
    }

    static Vector3f tensor_sum(const Point3f *P, const Float a[4], const Float b[4], bool transposed = false) {
        Vector3f result;
        for (int i = 0; i < 4; ++i) {
            auto at = [&](int r, int c) { return Vector3f(transposed ? P[4 * c + r] : P[4 * r + c]); };
            Vector3f row = at(i, 0) * b[0] + at(i, 1) * b[1] + at(i, 2) * b[2] + at(i, 3) * b[3];
            result = i == 0 ? row * a[0] : dr::fmadd(row, a[i], result);
        }
        return result;
    }

    /// dS/du from the differences of the control points (exactly zero at a pole).
    static Vector3f hodograph_u(const Point3f *P, const Float &u, const Float Bv[4], bool transposed) {
        Float s = 1.f - u;
        Float Q[3] = { s * s, 2.f * u * s, u * u };
        auto at = [&](int r, int c) { return transposed ? P[4 * c + r] : P[4 * r + c]; };
        Vector3f result;
        for (int i = 0; i < 3; ++i) {
            Vector3f row;
            for (int j = 0; j < 4; ++j) {
                Vector3f term = (at(i + 1, j) - at(i, j)) * Bv[j];
                row = j == 0 ? term : row + term;
            }
            result = i == 0 ? row * Q[0] : dr::fmadd(row, Q[i], result);
        }
        return result * 3.f;
    }

    static std::tuple<Point3f, Vector3f, Vector3f> evaluate(const Point3f *P, const Float &u,
                                                            const Float &v) {
        Float Bu[4], Bv[4];
        basis(u, Bu); basis(v, Bv);
        return { Point3f(tensor_sum(P, Bu, Bv)), hodograph_u(P, u, Bv, false),
                 hodograph_u(P, v, Bu, true) };
    }

    static std::tuple<Vector3f, Vector3f, Vector3f> evaluate_second(const Point3f *P,
                                                                    const Float &u,
                                                                    const Float &v) {
        auto second = [](const Float &t, Float D[4]) {
            Float s = 1.f - t;
            D[0] = 6.f * s; D[1] = 6.f * (3.f * t - 2.f); D[2] = 6.f * (1.f - 3.f * t); D[3] = 6.f * t;
        };
        auto first = [](const Float &t, Float D[4]) {
            Float s = 1.f - t;
            D[0] = -3.f * s * s; D[1] = 3.f * s * (s - 2.f * t);
            D[2] = 3.f * t * (2.f * s - t); D[3] = 3.f * t * t;
        };
        Float Bu[4], Bv[4], dBu[4], dBv[4], ddBu[4], ddBv[4];
        basis(u, Bu); basis(v, Bv); first(u, dBu); first(v, dBv); second(u, ddBu); second(v, ddBv);
        return { tensor_sum(P, ddBu, Bv), tensor_sum(P, dBu, dBv), tensor_sum(P, Bu, ddBv) };
    }

    /// The unit normal normalize(S_u x S_v), with the limit normal towards the patch centre
    /// where the cross product vanishes (poles), as mi_bezier.core.patch.normal.
    Vector3f limit_normal(const Point3f *P, const Float &u, const Float &v, const Vector3f &S_u,
                          const Vector3f &S_v, const Float &scale) const {
        Vector3f N = dr::cross(S_u, S_v);
        Float tiny = m_degenerate_relative * scale * scale;
        Mask degenerate = dr::squared_norm(N) <= tiny * tiny;
        if (dr::any_or<true>(degenerate)) {
            auto [S_uu, S_uv, S_vv] = evaluate_second(P, u, v);
            Float d_u = 0.5f - u, d_v = 0.5f - v;
            Vector3f N_lim = dr::cross(S_uu, S_v) * d_u + dr::cross(S_u, S_uv) * d_u +
                             dr::cross(S_uv, S_v) * d_v + dr::cross(S_u, S_vv) * d_v;
            Mask still = dr::squared_norm(N_lim) <= tiny * tiny;
            Float h = 1e-3f;
            auto [S2, S_u2, S_v2] = evaluate(P, u + h * d_u, v + h * d_v);
            Vector3f N_in = dr::cross(S_u2, S_v2);
            N = dr::select(degenerate, dr::select(still, N_in, N_lim), N);
        }
        Float length = dr::norm(N);
        return dr::select(length > 0.f, N / dr::maximum(length, 1e-30f), Vector3f(0.f, 0.f, 1.f));
    }

    bezier::KernelConstants m_constants;
    std::vector<bezier::Leaf> m_leaves;
    std::vector<ScalarBoundingBox3f> m_leaf_boxes;
    std::vector<float> m_cp_host;
    ScalarBoundingBox3f m_bbox;
    FloatStorage m_cp, m_normal_scale;
    UInt32Storage m_leaf_patch;
    TensorXf m_patch_tensor;
    bool m_flip_normals;
    /// DEGENERATE_RELATIVE of mi_bezier.core.patch (handed from Python).
    float m_degenerate_relative;
};

NAMESPACE_END(mitsuba)

// -----------------------------------------------------------------------------
//  Registration: one translation unit per variant (MI_BEZIER_VARIANT names it), each with
//  an extern "C" entry point that mi_bezier.plugin.native calls through ctypes after
//  `import mitsuba` (the plugin manager is libmitsuba's own, so no file is installed
//  into Mitsuba's folders).
// -----------------------------------------------------------------------------

#define MI_BEZIER_CAT2(a, b) a##b
#define MI_BEZIER_CAT(a, b) MI_BEZIER_CAT2(a, b)
#define MI_BEZIER_STR2(x) #x
#define MI_BEZIER_STR(x) MI_BEZIER_STR2(x)

NAMESPACE_BEGIN(mitsuba)
NAMESPACE_BEGIN(bezier)
using LLVMFloat = dr::DiffArray<JitBackend::LLVM, float>;
#define MI_BEZIER_TYPES(F, ...) using VariantFloat = F; using VariantSpectrum = __VA_ARGS__;
#if defined(MI_BEZIER_VARIANT_scalar_rgb)
MI_BEZIER_TYPES(float, Color<float, 3>)
#elif defined(MI_BEZIER_VARIANT_scalar_spectral)
MI_BEZIER_TYPES(float, Spectrum<float, 4>)
#elif defined(MI_BEZIER_VARIANT_scalar_spectral_polarized)
MI_BEZIER_TYPES(float, MuellerMatrix<Spectrum<float, 4>>)
#elif defined(MI_BEZIER_VARIANT_llvm_ad_rgb)
MI_BEZIER_TYPES(LLVMFloat, Color<LLVMFloat, 3>)
#elif defined(MI_BEZIER_VARIANT_llvm_ad_mono)
MI_BEZIER_TYPES(LLVMFloat, Color<LLVMFloat, 1>)
#elif defined(MI_BEZIER_VARIANT_llvm_ad_mono_polarized)
MI_BEZIER_TYPES(LLVMFloat, MuellerMatrix<Color<LLVMFloat, 1>>)
#elif defined(MI_BEZIER_VARIANT_llvm_ad_spectral)
MI_BEZIER_TYPES(LLVMFloat, Spectrum<LLVMFloat, 4>)
#elif defined(MI_BEZIER_VARIANT_llvm_ad_spectral_polarized)
MI_BEZIER_TYPES(LLVMFloat, MuellerMatrix<Spectrum<LLVMFloat, 4>>)
#else
#  error "define MI_BEZIER_VARIANT and MI_BEZIER_VARIANT_<name> for one scalar or llvm variant"
#endif

static ref<Object> instantiate(void *, const Properties &props) {
    return new BezierNative<VariantFloat, VariantSpectrum>(props);
}

static void release(void *) { }
NAMESPACE_END(bezier)
NAMESPACE_END(mitsuba)

/// Register `bezier_native` in this translation unit's variant; 0 on success, else 1 and the
/// reason in `error` (at most `size` bytes).
extern "C" MI_EXPORT int MI_BEZIER_CAT(mi_bezier_register_, MI_BEZIER_VARIANT)(char *error,
                                                                              size_t size) {
    try {
        mitsuba::PluginManager::instance()->register_plugin(
            "bezier_native", MI_BEZIER_STR(MI_BEZIER_VARIANT), mitsuba::ObjectType::Shape,
            mitsuba::bezier::instantiate, mitsuba::bezier::release, nullptr);
        return 0;
    } catch (const std::exception &e) {
        std::snprintf(error, size, "%s", e.what());
        return 1;
    }
}

#if defined(MI_BEZIER_VARIANT_scalar_rgb)
/// The mitsuba and drjit versions whose headers this library was compiled with.
extern "C" MI_EXPORT const char *mi_bezier_native_versions() {
    return MI_VERSION " " MI_BEZIER_STR(DRJIT_VERSION_MAJOR) "." MI_BEZIER_STR(
        DRJIT_VERSION_MINOR) "." MI_BEZIER_STR(DRJIT_VERSION_PATCH);
}
#endif
