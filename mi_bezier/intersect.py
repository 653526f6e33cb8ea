"""Exact ray × bicubic patch intersection: subdivision into flat sub-patches, then Newton.

The patches are split by de Casteljau (:func:`mi_bezier.subdivision.subdivide`) until every
sub-patch is flat relative to its own size. The sub-patches (leaves) sit in a 4-wide box tree:
the quadtree of the split under each patch, and a 4-wide BVH over the patches built bottom-up on
the Morton order of their centres. One Dr.Jit kernel traces all rays:

- boxes are visited nearest first: a per-lane stack in local memory, the hit children of a node
  sorted by entry distance; a box farther than the best hit so far is skipped. A node is one
  64-byte line: its children's boxes quantized to 8 bits on the node's own grid
  (:func:`_quantize_nodes`, decoded conservatively), and the four references;
- a leaf is first tested against its padded oriented box (:func:`_obb_keep`, 12 floats) in
  the descent, so that most leaves whose hull misses the ray cost a descent step, not a leaf
  step;
- the loop is "while-while": lanes descend through inner nodes until each holds a leaf, then
  the costly leaf step runs with most lanes busy;
- at a leaf, the ray is written as two planes (normals ``n1, n2`` from the direction only; the
  origin enters through the offsets). The leaf's 16 control points, projected onto the ray
  frame ``(n1, n2, d)``, give a 2D bicubic ``F(u, v)`` whose zero is the hit and whose third
  coordinate is ``t``. The projected control points' bounding rectangle culls the leaf when it
  cannot contain the ray (convex hull), and so do two slabs normal to the leaf's own mean
  ``u`` and ``v`` directions (:func:`_separated`: the rectangle is loose for a leaf seen
  edge-on, and those near-silhouette misses were most of the splits below). Newton starts
  from the intersection with the leaf's two corner triangles and runs damped steps (a few on
  every lane, then per lane until the step is below float32 rounding, at most
  :data:`NEWTON_STEPS`); a root is accepted when ``|F|`` is below a tolerance, its
  ``(u, v)`` lies in the leaf up to a margin (generous inside a patch, where the polynomial
  beyond a leaf's edge *is* its neighbour; tiny at the patch's own border, so a ray at a
  shared edge finds one side) and ``0 < t < t_best``;
- uniqueness: an interval bound on ``det(F_u, F_v)`` over the leaf proves that the ray meets it
  at most once; at a pole (an edge collapsed to a point) the collapsed edge's factor is taken
  out of the derivative across it first (:func:`_unique_root_pole`), as that test could never
  succeed there. Where it cannot (grazing rays, silhouettes, folds), the leaf is split
  on the fly into four sub-rectangles (de Casteljau on the projected points), down to
  :data:`MAX_SUB_DEPTH` levels, so the nearest of several roots is found. Children whose hull
  misses the ray are dropped at the split; the others are pushed nearest on top. After a leaf
  step, stack entries that its hit culled are dropped in a tight loop
  (:func:`_skip_culled`), not one descent iteration each.

Performance notes (LLVM backend): min/max are compare-and-select (:func:`_fmin`), one
instruction where ``dr.minimum`` is several. The 4-wide gathers (``dr.gather(Array4f, ...)``)
compile to four hardware gathers each: Dr.Jit emits packet loads only from a 64-byte aligned
source, and ``Type(numpy_array)`` maps numpy's memory as it is; 64-byte aligned buffers
(packet loads plus transposes) measured 3-5 % slower.

:meth:`ExactIntersector.intersect` is pure (gathers only, no scatter), so it can become a
native shape intersection. Geometry at a hit comes from
:meth:`ExactIntersector.surface_interaction`, evaluated on the patch's own control points.

Variants: every JIT variant (``llvm_*``, ``cuda_*``; rgb, mono, spectral, with or without AD)
works. The kernels run on detached types (no derivatives through the intersection). Scalar
variants raise :class:`NotImplementedError`: the traversal is one vectorized symbolic loop.
"""

from __future__ import annotations

import sys
import drjit as dr
import mitsuba as mi
import numpy as np

from . import patch as patch_math
from .subdivision import UV_SCALE, flatness, subdivide

#: A leaf is accepted when its control points lie within this fraction of its bounding-box
#: diagonal of its corners' bilinear patch (about 20° of bending): Newton converges from the
#: two-triangle start, and a ray hits such a leaf at most once unless it grazes it. (0.1 is
#: 5-10 % faster but its residual tolerance, relative to the leaf size, accepted false
#: nearer roots on grazing rays: keep 0.05.)
DEFAULT_LEAF_FLATNESS = 0.05
#: Deepest subdivision level of the leaves.
DEFAULT_MAX_DEPTH = 10
#: Newton steps per leaf (quadratic convergence from a start inside a flat leaf).
NEWTON_STEPS = 6
#: Steps that always run; later ones stop per lane once a step is below ``NEWTON_CONVERGED``
#: (in sub-leaf parameter units, about one float32 ulp of 1).
NEWTON_FIXED_STEPS = 3
NEWTON_CONVERGED = 1e-7
#: Deepest split of a leaf where the ray may meet it more than once (at most 8).
MAX_SUB_DEPTH = 5
#: Accepted overshoot of a root past a leaf edge inside the patch (leaf-local units).
INTERIOR_MARGIN = 0.05
#: Accepted overshoot past the patch's own border (leaf-local units): wide enough for float32
#: rounding so that a ray aimed at a shared edge finds one of the two patches, narrow enough
#: not to widen open borders visibly.
BORDER_MARGIN = 1e-4
#: Residual tolerance: relative to the leaf diagonal, plus float32 rounding of the projection.
RESIDUAL_RELATIVE = 4e-6
RESIDUAL_ROUNDING = 1e-6

#: Child references: the top bit marks a leaf, ``EMPTY`` an unused slot; on the stack,
#: ``SUB_BIT`` marks a leaf entry whose sub-rectangle code sits in the parallel sub stack.
LEAF_BIT = 0x80000000
SUB_BIT = 0x40000000
LEAF_MASK = 0x3FFFFFFF
EMPTY = 0xFFFFFFFF


class ExactIntersector:
    """Subdivision + Newton intersection of rays with bicubic Bézier patches.

    Construction builds the hierarchy and the box tree in numpy (float64); the buffers of a
    Mitsuba variant are uploaded the first time a method runs in that variant.

    Args:
        control_points: ``(N, 4, 4, 3)`` float64 world-space control points ``P[i][j]``.
        leaf_flatness: leaf criterion, see :data:`DEFAULT_LEAF_FLATNESS`.
        max_depth: deepest subdivision level.

    Attributes:
        control_points: the ``(N, 4, 4, 3)`` float64 input.
        hierarchy: the :class:`~mi_bezier.subdivision.Hierarchy` of the leaves.
        leaf_count, node_count: sizes of the tree.
        stack_size: entries of the per-lane traversal stack.
        bbox_min, bbox_max: ``(3,)`` float64 bounds of all control points.
    """

    def __init__(self, control_points, leaf_flatness: float = DEFAULT_LEAF_FLATNESS,
                 max_depth: int = DEFAULT_MAX_DEPTH):
        cp = np.ascontiguousarray(control_points, dtype=np.float64)
        if cp.ndim != 4 or cp.shape[1:] != (4, 4, 3) or cp.shape[0] == 0:
            raise ValueError(f"control_points must have shape (N, 4, 4, 3), got {cp.shape}")
        if not np.all(np.isfinite(cp)):
            raise ValueError("control_points must be finite")
        self.control_points = cp
        self.hierarchy = subdivide(cp, _leaf_test(leaf_flatness), max_depth,
                                   keep_control_points=True)
        self._arrays = _build_tree(cp, self.hierarchy)
        self.leaf_count = int(self._arrays["leaf_patch"].shape[0])
        self.node_count = int(self._arrays["node_q"].shape[0] // 16)
        self.stack_size = int(self._arrays["stack_size"])
        pts = cp.reshape(-1, 3)
        self.bbox_min, self.bbox_max = pts.min(0), pts.max(0)
        self._buffers = {}
        #: Set to a dict to collect per-ray loop counts of the next trace (debugging).
        self._stats = None

    # ------------------------------------------------------------------ public API

    def intersect(self, ray, active=True):
        """Nearest hit of each ray with the patches (pure: no side effects).

        Args:
            ray: ``mi.Ray3f`` (world space); ``ray.maxt`` bounds the search. Rays with a zero
                or non-finite direction or origin miss.
            active: ``mi.Bool`` lane mask.

        Returns:
            ``(valid, t, uv, patch_index)``: ``mi.Bool``; ``mi.Float`` distance in units of
            ``ray.d`` (``inf`` where not valid); ``mi.Point2f`` the patch parameters in
            ``[0, 1]²``; ``mi.UInt32`` the patch. Invalid lanes have ``uv = 0``, index 0.
        """
        return self._trace(ray, active, any_hit=False)

    def test(self, ray, active=True):
        """Whether each ray hits any patch in ``(0, ray.maxt)``; stops at the first hit.

        Returns:
            ``mi.Bool``.
        """
        return self._trace(ray, active, any_hit=True)[0]

    def surface_interaction(self, ray, t, uv, patch_index, active=True, flip_normals=False):
        """Geometry at hits, evaluated exactly on the patches (float32 control points).

        Args:
            ray: the rays that were traced (``mi.Ray3f``); used for ``wi`` only through
                :meth:`fill_surface_interaction`.
            t, uv, patch_index: the hits from :meth:`intersect`.
            active: ``mi.Bool``, typically the ``valid`` of :meth:`intersect`.
            flip_normals: negate ``n``.

        Returns:
            A dict with ``p`` (``S(u, v)``, ``mi.Point3f``), ``n`` (unit
            ``normalize(∂S/∂u × ∂S/∂v)``, the limit normal at poles, never NaN, negated by
            ``flip_normals``; ``mi.Normal3f``), ``dp_du``, ``dp_dv`` (``mi.Vector3f``), ``uv``
            (``mi.Point2f``), ``t`` (``mi.Float``, ``inf`` where not active) and
            ``prim_index`` (``mi.UInt32``). Inactive lanes hold zeros.
        """
        B = self._variant_buffers()
        active = mi.Bool(active)
        uv = mi.Point2f(uv)
        index = dr.select(active, mi.UInt32(patch_index), 0)
        P = []
        for m in range(16):
            P.append(mi.Point3f(*(dr.gather(mi.Float, B.patch_cp, index * 48 + 16 * c + m,
                                            active) for c in range(3))))
        u, v = dr.clip(uv.x, 0.0, 1.0), dr.clip(uv.y, 0.0, 1.0)
        S, S_u, S_v = patch_math.evaluate(P, u, v)
        scale = dr.gather(mi.Float, B.patch_scale, index, active)
        n = patch_math.normal(P, u, v, S_u, S_v, scale)
        if flip_normals:
            n = -n
        zero3 = mi.Vector3f(0.0)
        return dict(
            p=dr.select(active, mi.Point3f(S), mi.Point3f(0.0)),
            n=dr.select(active, mi.Normal3f(n), mi.Normal3f(0.0)),
            dp_du=dr.select(active, mi.Vector3f(S_u), zero3),
            dp_dv=dr.select(active, mi.Vector3f(S_v), zero3),
            uv=dr.select(active, mi.Point2f(u, v), mi.Point2f(0.0)),
            t=dr.select(active, mi.Float(t), dr.inf),
            prim_index=index)

    def fill_surface_interaction(self, si, ray, t, uv, patch_index, active=True,
                                 flip_normals=False):
        """Fill a ``mi.SurfaceInteraction3f`` completely at the hits (as ``sphere.cpp`` does).

        Sets ``t, p, n, sh_frame (from n), uv, dp_du, dp_dv, prim_index, wi, time,
        wavelengths`` and zeroes ``dn_du, dn_dv, duv_dx, duv_dy``. The caller sets ``shape``
        (and ``instance``) itself. Lanes that are not ``active`` get ``t = inf``.

        Args:
            si: the ``mi.SurfaceInteraction3f`` to fill (modified in place and returned).
            ray, t, uv, patch_index, active, flip_normals: as :meth:`surface_interaction`.

        Returns:
            ``si``.
        """
        g = self.surface_interaction(ray, t, uv, patch_index, active, flip_normals)
        si.t = g["t"]
        si.p = g["p"]
        si.n = g["n"]
        si.sh_frame = mi.Frame3f(g["n"])
        si.uv = g["uv"]
        si.dp_du = g["dp_du"]
        si.dp_dv = g["dp_dv"]
        si.dn_du = mi.Vector3f(0.0)
        si.dn_dv = mi.Vector3f(0.0)
        si.duv_dx = mi.Vector2f(0.0)
        si.duv_dy = mi.Vector2f(0.0)
        si.prim_index = g["prim_index"]
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        si.wi = si.to_local(-dr.normalize(ray.d))
        return si

    def preliminary_intersection(self, ray, active=True, shape=None):
        """:meth:`intersect` packed into a ``mi.PreliminaryIntersection3f``.

        Args:
            ray, active: as :meth:`intersect`.
            shape: the ``mi.Shape`` to store in ``pi.shape`` (``None``: left null).

        Returns:
            ``pi`` with ``t`` (``inf`` on a miss), ``prim_uv``, ``prim_index`` (the patch),
            ``shape_index = 0`` and ``shape``.
        """
        valid, t, uv, index = self.intersect(ray, active)
        pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(t))
        pi.t = t
        pi.prim_uv = uv
        pi.prim_index = index
        pi.shape_index = mi.UInt32(0)
        if shape is not None:
            pi.shape = dr.select(valid, mi.ShapePtr(shape), dr.zeros(mi.ShapePtr))
        return pi

    @property
    def memory_bytes(self) -> int:
        """Bytes of the device buffers (tree, leaves, patches)."""
        a = self._arrays
        return int(sum(a[k].nbytes for k in ("node_q", "leaf_cp", "leaf_header", "leaf_obb",
                                              "leaf_patch", "patch_cp", "patch_scale")))

    # ------------------------------------------------------------------ kernels

    def prepare(self):
        """Upload the buffers for the current variant now (else at the first trace)."""
        self._variant_buffers()
        return self

    def _variant_buffers(self):
        variant = mi.variant()
        if variant is None or variant.startswith("scalar"):
            raise NotImplementedError(
                "ExactIntersector needs a JIT variant (llvm_* or cuda_*); got %r" % variant)
        if variant not in self._buffers:
            self._buffers[variant] = _Buffers(self._arrays)
        return self._buffers[variant]

    def _trace(self, ray, active, any_hit):
        B = self._variant_buffers()
        T = B.types
        o = T.Array3f(dr.detach(ray.o))
        d = T.Array3f(dr.detach(ray.d))
        maxt = T.Float(dr.detach(ray.maxt))
        active = T.Bool(dr.detach(mi.Bool(active)))
        width = dr.width((o, d, maxt, active))
        o, d = dr.zeros(T.Array3f, width) + o, dr.zeros(T.Array3f, width) + d
        maxt, active = dr.zeros(T.Float, width) + maxt, active | dr.zeros(T.Bool, width)

        length = dr.norm(d)
        finite = dr.isfinite(o.x) & dr.isfinite(o.y) & dr.isfinite(o.z) & dr.isfinite(length)
        active &= finite & (length > 0.0) & ~(maxt <= 0.0) & ~dr.isnan(maxt)
        length = dr.select(active, length, 1.0)
        dn = dr.select(active, d / length, T.Array3f(0, 0, 1))
        o = dr.select(active, o, 0.0)
        n1, n2 = _orthonormal_basis(dn, T)
        # Safe reciprocal for the slab tests: no 0 · inf = NaN.
        tiny = 1e-30
        d_safe = dr.select(dr.abs(dn) < tiny, dr.copysign(tiny, dn), dn)
        inv_d = dr.rcp(d_safe)
        t_max = dr.select(active, dr.minimum(maxt * length, dr.largest(T.Float)), 0.0)
        o_scale = dr.max(dr.abs(o))

        hit, t_best, u, v, index = _traverse(B, o, dn, n1, n2, inv_d, t_max, o_scale, active,
                                             any_hit, self._stats)
        t = dr.select(hit, t_best / length, dr.inf)
        return (mi.Bool(hit), mi.Float(t), mi.Point2f(dr.select(hit, u, 0.0),
                                                      dr.select(hit, v, 0.0)),
                mi.UInt32(dr.select(hit, index, 0)))


# ---------------------------------------------------------------------- traversal kernel

@dr.syntax
def _traverse(B, o, dn, n1, n2, inv_d, t_max, o_scale, active, any_hit, stats=None):
    """The symbolic traversal loop; returns ``(hit, t_world, u, v, patch)``.

    A stack entry is a child reference, its entry distance, and for leaves a sub-rectangle
    code (see :func:`_sub_rect`; 0 is the whole leaf).
    """
    T = B.types
    width = dr.width(active)
    # One 64-bit entry per push: reference (low half) and entry distance (high half).
    stack = dr.alloc_local(T.UInt64, B.stack_size)
    stack_sub = dr.alloc_local(T.UInt32, B.stack_size)
    sp = dr.zeros(T.UInt32, width)
    cur = dr.full(T.UInt32, B.root, width)
    cur_t = dr.zeros(T.Float, width)
    cur_sub = dr.zeros(T.UInt32, width)
    passed = dr.zeros(T.Bool, width)
    t_best = T.Float(t_max)
    hit_u = dr.zeros(T.Float, width)
    hit_v = dr.zeros(T.Float, width)
    hit_patch = dr.zeros(T.UInt32, width)
    done = ~active
    n_iter = dr.zeros(T.UInt32, width)
    n_leaf = dr.zeros(T.UInt32, width)
    n_sub = dr.zeros(T.UInt32, width)

    # While-while traversal: descend through inner nodes until every lane holds a leaf (or
    # is done), then run the costly leaf step with most lanes busy.
    while dr.hint(~done, max_iterations=-1, label="bezier_traverse"):
        # ---- Descend to the next leaf that is not culled ----
        # A leaf is kept only once its oriented box passed (:func:`_obb_keep`), so most
        # culled leaves cost a cheap descent step instead of a leaf step.
        searching = ~done & (~passed | (cur_t > t_best))
        while dr.hint(searching, max_iterations=-1, label="bezier_descend"):
            proceed = dr.zeros(T.Bool, width)
            if stats is not None:
                n_iter += 1
            if (cur_t <= t_best) & ((cur & LEAF_BIT) == 0):
                cur, cur_t, sp, proceed = _visit_node(B, cur, o, inv_d, t_best, stack, sp)
                cur_sub = dr.zeros(T.UInt32, width)
            # A leaf fresh from the node visit, or popped in the last step.
            if ((cur & LEAF_BIT) != 0) & (cur_t <= t_best) & ~passed:
                passed = _obb_keep(B, cur & LEAF_MASK, o, dn, t_best, o_scale)
                proceed = passed
            if ~proceed:
                passed = dr.zeros(T.Bool, width)
                if sp > 0:
                    sp -= 1
                    cur, cur_t, cur_sub = _pop(T, stack, stack_sub, sp)
                else:
                    done |= True
            searching = ~done & (~passed | (cur_t > t_best))

        # ---- Leaf step ----
        if ~done:
            if stats is not None:
                n_leaf += 1
                n_sub += dr.select(cur_sub != 0, T.UInt32(1), T.UInt32(0))
            t_best, hit_u, hit_v, hit_patch, sp = _visit_leaf(
                B, cur & LEAF_MASK, cur_sub, cur_t, o, dn, n1, n2, o_scale, t_best,
                hit_u, hit_v, hit_patch, stack, stack_sub, sp)
            sp = _skip_culled(T, stack, sp, t_best)
            passed = dr.zeros(T.Bool, width)
            if sp > 0:
                sp -= 1
                cur, cur_t, cur_sub = _pop(T, stack, stack_sub, sp)
            else:
                done |= True
        if any_hit:
            done |= t_best < t_max

    if stats is not None:
        stats["iterations"], stats["leaves"], stats["sub"] = n_iter, n_leaf, n_sub
    # A hit lowers t_best (roots are accepted only below it), so no flag is carried.
    return t_best < t_max, t_best, hit_u, hit_v, hit_patch


def _fmin(a, b):
    """``min(a, b)`` as compare and select: one ``vminps`` on x86, where ``dr.minimum``
    (IEEE ``minimum``, NaN- and signed-zero-exact) costs several instructions. The kernel's
    operands are never NaN."""
    return dr.select(a < b, a, b)


def _fmax(a, b):
    """``max(a, b)``, see :func:`_fmin`."""
    return dr.select(a > b, a, b)


def _pack(T, ref, t):
    """A stack entry: ``ref`` in the low 32 bits, the bits of ``t`` in the high ones."""
    return T.UInt64(ref) | (T.UInt64(dr.reinterpret_array(T.UInt32, t)) << 32)


def _top_culled(T, stack, sp, t_best):
    """Whether the stack's top entry lies beyond ``t_best`` (false on an empty stack).

    Entry distances are non-negative floats, whose bit patterns order like the floats."""
    entry = stack[dr.select(sp > 0, sp - 1, 0)]
    bound = T.UInt32(dr.reinterpret_array(T.UInt32, t_best))
    return (sp > 0) & (T.UInt32(entry >> 32) > bound)


@dr.syntax
def _skip_culled(T, stack, sp, t_best):
    """Drop the top entries that a new best hit has culled: a tight loop, where each dropped
    entry would otherwise cost a whole iteration of the descent."""
    culled = _top_culled(T, stack, sp, t_best)
    while dr.hint(culled, max_iterations=-1, label="bezier_skip"):
        sp -= 1
        culled = _top_culled(T, stack, sp, t_best)
    return sp


def _pop(T, stack, stack_sub, sp):
    """Entry ``sp`` of the stack: ``(ref, t, sub)``."""
    entry = stack[sp]
    ref = T.UInt32(entry & 0xFFFFFFFF)
    t = dr.reinterpret_array(T.Float, T.UInt32(entry >> 32))
    sub = dr.select((ref & SUB_BIT) != 0, stack_sub[sp], 0)
    return ref, t, sub


def _visit_node(B, node, o, inv_d, t_best, stack, sp):
    """Slab-test the four children of ``node``; push the far ones, return the nearest."""
    T = B.types
    W0, W1, W2, refs = (dr.gather(T.Array4u, B.node_q, node * 4 + k) for k in range(4))
    f = lambda w: dr.reinterpret_array(T.Float, w)                  # noqa: E731
    org = (f(W0.x), f(W0.y), f(W0.z))
    scl = (f(W0.w), f(W1.x), f(W1.y))
    q_lo, q_hi = (W1.z, W1.w, W2.x), (W2.y, W2.z, W2.w)

    def decode(k, q):
        return T.Array4f(*(dr.fma(T.Float((q >> (8 * c)) & 0xFF), scl[k], org[k])
                           for c in range(4)))
    lo_x, lo_y, lo_z = (decode(k, q_lo[k]) for k in range(3))
    hi_x, hi_y, hi_z = (decode(k, q_hi[k]) for k in range(3))
    t0x, t1x = (lo_x - o.x) * inv_d.x, (hi_x - o.x) * inv_d.x
    t0y, t1y = (lo_y - o.y) * inv_d.y, (hi_y - o.y) * inv_d.y
    t0z, t1z = (lo_z - o.z) * inv_d.z, (hi_z - o.z) * inv_d.z
    near = _fmax(_fmax(_fmin(t0x, t1x), _fmin(t0y, t1y)),
                      _fmax(_fmin(t0z, t1z), 0.0))
    far = _fmin(_fmin(_fmax(t0x, t1x), _fmax(t0y, t1y)),
                     _fmax(t0z, t1z))
    # Conservative: a rounding in the slab test must never drop a box the ray touches.
    far = _fmin(far * (1.0 + 4.8e-7), t_best)
    keys, ids = [], []
    for c in range(4):
        h = (near[c] <= far[c]) & (refs[c] != EMPTY)
        keys.append(dr.select(h, near[c], dr.inf))
        ids.append(refs[c])

    # ---- Sort the four children by entry distance (5-comparator network) ----
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        swap = keys[b] < keys[a]
        keys[a], keys[b] = dr.select(swap, keys[b], keys[a]), dr.select(swap, keys[a], keys[b])
        ids[a], ids[b] = dr.select(swap, ids[b], ids[a]), dr.select(swap, ids[a], ids[b])

    for c in (3, 2, 1):
        stack[sp] = _pack(T, ids[c], keys[c])
        sp = sp + dr.select(keys[c] < dr.inf, T.UInt32(1), T.UInt32(0))
    return ids[0], keys[0], sp, keys[0] < dr.inf


def _obb_keep(B, leaf, o, dn, t_best, o_scale):
    """Whether the ray meets the leaf's padded oriented box (:func:`_leaf_obbs`) within
    ``[0, t_best]``: 16 floats instead of the leaf's 48 and a slab test instead of the
    projection. The runtime margin covers float32 rounding of the dot products."""
    T = B.types
    A1, A2, H = (dr.gather(T.Array4f, B.leaf_obb, leaf * 3 + k) for k in range(3))
    a1, a2 = T.Array3f(A1.x, A1.y, A1.z), T.Array3f(A2.x, A2.y, A2.z)
    axes = (a1, a2, dr.cross(a1, a2))
    bounds = ((A1.w, H.x), (A2.w, H.y), (H.z, H.w))
    margin = 4e-6 * o_scale
    tiny = 1e-30
    near, far = T.Float(0.0), T.Float(t_best)
    for a, (lo, hi) in zip(axes, bounds):
        p = dr.fma(a.x, o.x, dr.fma(a.y, o.y, a.z * o.z))
        q = dr.fma(a.x, dn.x, dr.fma(a.y, dn.y, a.z * dn.z))
        inv = dr.rcp(dr.select(dr.abs(q) < tiny, dr.copysign(tiny, q), q))
        t0 = (lo - margin - p) * inv
        t1 = (hi + margin - p) * inv
        near = _fmax(near, _fmin(t0, t1))
        far = _fmin(far, _fmax(t0, t1))
    return near <= far * (1.0 + 4.8e-7)


def _visit_leaf(B, leaf, sub, entry_t, o, dn, n1, n2, o_scale, t_best, hit_u, hit_v,
                hit_patch, stack, stack_sub, sp):
    """Newton on one leaf (or a sub-rectangle of it); returns the updated best-hit record.

    A (sub-)leaf where the ray might meet the surface more than once (the projected Jacobian
    cannot be shown to keep its sign) is split into four, pushed on the stack, unless it is
    at :data:`MAX_SUB_DEPTH`; a root found there still counts (it is a true root) and bounds
    the search in the children.
    """
    T = B.types
    X = [dr.gather(T.Array4f, B.leaf_cp, leaf * 12 + k) for k in range(12)]
    qx, qy, qz = [], [], []
    for m in range(16):
        rx = X[m // 4][m % 4] - o.x
        ry = X[4 + m // 4][m % 4] - o.y
        rz = X[8 + m // 4][m % 4] - o.z
        qx.append(dr.fma(rx, n1.x, dr.fma(ry, n1.y, rz * n1.z)))
        qy.append(dr.fma(rx, n2.x, dr.fma(ry, n2.y, rz * n2.z)))
        qz.append(dr.fma(rx, dn.x, dr.fma(ry, dn.y, rz * dn.z)))
    depth, a_u, a_v, side = _sub_rect(sub, T)
    qx, qy, qz = _restrict(qx, qy, qz, sub != 0, a_u, a_v, side)

    # ---- Cull: the convex hull of the projected control points must contain the ray ----
    x_lo, x_hi, y_lo, y_hi, z_lo, z_hi = qx[0], qx[0], qy[0], qy[0], qz[0], qz[0]
    for m in range(1, 16):
        x_lo, x_hi = _fmin(x_lo, qx[m]), _fmax(x_hi, qx[m])
        y_lo, y_hi = _fmin(y_lo, qy[m]), _fmax(y_hi, qy[m])
        z_lo, z_hi = _fmin(z_lo, qz[m]), _fmax(z_hi, qz[m])
    header = dr.gather(T.Array4f, B.leaf_header, leaf)
    u0, v0, size, diag = header.x, header.y, header.z, header.w
    tol = RESIDUAL_RELATIVE * diag + RESIDUAL_ROUNDING * (o_scale + _fmax(
        dr.abs(z_lo), dr.abs(z_hi)))
    candidate = (x_lo <= tol) & (x_hi >= -tol) & (y_lo <= tol) & (y_hi >= -tol) & \
        (z_hi > 0.0) & (z_lo <= t_best)
    candidate &= ~_separated(qx, qy, tol)
    found, t, ul, vl, unique = _solve_candidates(
        T, candidate, qx, qy, qz, tol, t_best, u0, v0, size, a_u, a_v, side)
    patch = dr.gather(T.UInt32, B.leaf_patch, leaf)
    t_best = dr.select(found, t, t_best)
    hit_u = dr.select(found, dr.clip(dr.fma(ul, size, u0), 0.0, 1.0), hit_u)
    hit_v = dr.select(found, dr.clip(dr.fma(vl, size, v0), 0.0, 1.0), hit_v)
    hit_patch = dr.select(found, patch, hit_patch)

    # ---- Undecided: split into four sub-rectangles ----
    split = candidate & ~unique & (depth < MAX_SUB_DEPTH) & (z_lo <= t_best)
    sp = _push_children(T, split, leaf, sub, depth, qx, qy, qz, tol, entry_t, t_best, stack,
                        stack_sub, sp)
    return t_best, hit_u, hit_v, hit_patch, sp


@dr.syntax
def _solve_candidates(T, candidate, qx, qy, qz, tol, t_best, u0, v0, size, a_u, a_v, side):
    """Newton and the uniqueness test, only where the hull test left a candidate.

    Returns ``(found, t, ul, vl, unique)``: the root's distance and leaf-local parameters.
    """
    width = dr.width(candidate)
    found = dr.zeros(T.Bool, width)
    unique = dr.full(T.Bool, True, width)
    t, ul, vl = dr.zeros(T.Float, width), dr.zeros(T.Float, width), dr.zeros(T.Float, width)
    if candidate:
        found, t, ul, vl, unique = _solve(T, candidate, qx, qy, qz, tol, t_best, u0, v0,
                                          size, a_u, a_v, side)
    return found, t, ul, vl, unique


def _solve(T, candidate, qx, qy, qz, tol, t_best, u0, v0, size, a_u, a_v, side):
    """See :func:`_solve_candidates`."""
    unique = _unique_root(qx, qy)

    # ---- Start: the ray's intersection with the corners' two triangles ----
    u, v = _triangle_start(qx[0], qy[0], qx[12], qy[12], qx[3], qy[3], qx[15], qy[15])

    # ---- Newton on F(u, v) = (<S - o, n1>, <S - o, n2>) ----
    # The first steps run on every lane; the rest only while some lane still moves.
    for _ in range(NEWTON_FIXED_STEPS):
        u, v, step = _newton_step(qx, qy, u, v)
    u, v = _newton_finish(T, qx, qy, u, v, step)

    # ---- Accept: residual, parameter rectangle (with margins), t range ----
    Fx, Fy, t = _eval_final(qx, qy, qz, u, v)
    ul, vl = dr.fma(u, side, a_u), dr.fma(v, side, a_v)       # leaf-local parameters
    margin = INTERIOR_MARGIN * side
    u_lo = dr.select(u0 == 0.0, -BORDER_MARGIN, a_u - margin)
    u_hi = dr.select((u0 + size) == 1.0, 1.0 + BORDER_MARGIN, a_u + side + margin)
    v_lo = dr.select(v0 == 0.0, -BORDER_MARGIN, a_v - margin)
    v_hi = dr.select((v0 + size) == 1.0, 1.0 + BORDER_MARGIN, a_v + side + margin)
    u_lo = _fmax(u_lo, a_u - margin)
    u_hi = _fmin(u_hi, a_u + side + margin)
    v_lo = _fmax(v_lo, a_v - margin)
    v_hi = _fmin(v_hi, a_v + side + margin)
    found = candidate & (dr.fma(Fx, Fx, Fy * Fy) <= tol * tol) & \
        (ul >= u_lo) & (ul <= u_hi) & (vl >= v_lo) & (vl <= v_hi) & (t > 0.0) & (t < t_best)
    return found, t, ul, vl, unique


@dr.syntax
def _push_children(T, split, leaf, sub, depth, qx, qy, qz, tol, entry_t, t_best, stack,
                   stack_sub, sp):
    """Push the four sub-rectangles of ``sub`` where ``split`` (rare: a symbolic branch).

    The children are split off here (de Casteljau at the middle) only to cull those whose
    hull misses the ray (bounding rectangle and :func:`_separated`) and to push the others
    nearest on top; a visit recomputes them from the leaf. The cull uses twice the visit's
    tolerance, so it never drops a child that the visit would keep.
    """
    if split:
        sp = _push_split(T, leaf, sub, depth, qx, qy, qz, tol, entry_t, t_best, stack,
                         stack_sub, sp)
    return sp


def _push_split(T, leaf, sub, depth, qx, qy, qz, tol, entry_t, t_best, stack, stack_sub, sp):
    lead = MAX_SUB_DEPTH - 1 - depth
    su0, sv0 = (sub >> 4) & 0xFF, (sub >> 12) & 0xFF
    halves = [_split_half(q) for q in (qx, qy, qz)]   # [coord][s][t] -> 16 points
    wide = 2.0 * tol
    keys, codes = [], []
    for c in range(4):
        cx, cy, cz = (halves[k][c >> 1][c & 1] for k in range(3))
        x_lo, x_hi, y_lo, y_hi, z_lo, z_hi = cx[0], cx[0], cy[0], cy[0], cz[0], cz[0]
        for m in range(1, 16):
            x_lo, x_hi = _fmin(x_lo, cx[m]), _fmax(x_hi, cx[m])
            y_lo, y_hi = _fmin(y_lo, cy[m]), _fmax(y_hi, cy[m])
            z_lo, z_hi = _fmin(z_lo, cz[m]), _fmax(z_hi, cz[m])
        keep = (x_lo <= wide) & (x_hi >= -wide) & (y_lo <= wide) & (y_hi >= -wide) & \
            (z_hi > -wide) & (z_lo <= t_best + wide)
        keep &= ~_separated(cx, cy, wide)
        keys.append(dr.select(keep, _fmax(z_lo - wide, entry_t), dr.inf))
        codes.append((depth + 1) | ((su0 + (T.UInt32(c >> 1) << lead)) << 4) |
                     ((sv0 + (T.UInt32(c & 1) << lead)) << 12))
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        swap = keys[b] < keys[a]
        keys[a], keys[b] = dr.select(swap, keys[b], keys[a]), dr.select(swap, keys[a], keys[b])
        codes[a], codes[b] = (dr.select(swap, codes[b], codes[a]),
                              dr.select(swap, codes[a], codes[b]))
    ref = T.UInt32(leaf | LEAF_BIT | SUB_BIT)
    for c in (3, 2, 1, 0):
        stack[sp] = _pack(T, ref, keys[c])
        stack_sub[sp] = codes[c]
        sp = sp + dr.select(keys[c] < dr.inf, T.UInt32(1), T.UInt32(0))
    return sp


def _split_half(q):
    """De Casteljau split of a 4×4 net at ``u = v = 1/2``: ``[s][t]`` the child over the
    ``s``-th half in ``u`` and the ``t``-th half in ``v``."""
    def mid(c0, c1, c2, c3):
        a0, a1, a2 = 0.5 * (c0 + c1), 0.5 * (c1 + c2), 0.5 * (c2 + c3)
        b0, b1 = 0.5 * (a0 + a1), 0.5 * (a1 + a2)
        m = 0.5 * (b0 + b1)
        return (c0, a0, b0, m), (m, b1, a2, c3)
    rows = [mid(*q[4 * i:4 * i + 4]) for i in range(4)]           # rows[i][t]: along v
    out = [[[None] * 16 for _ in range(2)] for _ in range(2)]
    for t in range(2):
        for j in range(4):
            halves = mid(*(rows[i][t][j] for i in range(4)))          # along u
            for s in range(2):
                for i in range(4):
                    out[s][t][4 * i + j] = halves[s][i]
    return out


def _sub_rect(sub, T):
    """Decode a sub-rectangle code: ``depth | su << 4 | sv << 12`` (``su, sv`` in units of
    ``2**-MAX_SUB_DEPTH``); returns ``(depth, a_u, a_v, side)`` in leaf-local parameters."""
    depth = sub & 0xF
    unit = 1.0 / (1 << MAX_SUB_DEPTH)
    a_u = T.Float((sub >> 4) & 0xFF) * unit
    a_v = T.Float((sub >> 12) & 0xFF) * unit
    side = T.Float(T.UInt32(1) << (MAX_SUB_DEPTH - depth)) * unit
    return depth, a_u, a_v, side


@dr.syntax
def _restrict(qx, qy, qz, active, a_u, a_v, side):
    """Control points of the sub-rectangle ``[a_u, a_u + side] × [a_v, a_v + side]``."""
    qx, qy, qz = list(qx), list(qy), list(qz)
    if active:
        qx, qy, qz = _restrict_all(qx, qy, qz, a_u, a_v, side)
    return qx, qy, qz


def _restrict_all(qx, qy, qz, a_u, a_v, side):
    b_u, b_v = a_u + side, a_v + side
    out = []
    for q in (qx, qy, qz):
        q = list(q)
        for i in range(4):                  # along v, each row
            q[4 * i:4 * i + 4] = _restrict_curve(*q[4 * i:4 * i + 4], a_v, b_v)
        for j in range(4):                  # along u, each column
            col = _restrict_curve(q[j], q[4 + j], q[8 + j], q[12 + j], a_u, b_u)
            for i in range(4):
                q[4 * i + j] = col[i]
        out.append(q)
    return out


def _restrict_curve(c0, c1, c2, c3, a, b):
    """Bernstein coefficients of a cubic restricted to ``[a, b]`` (its blossom values)."""
    def lerp(x, y, t):
        return dr.fma(t, y - x, x)
    a0, a1, a2 = lerp(c0, c1, a), lerp(c1, c2, a), lerp(c2, c3, a)
    aa0, aa1 = lerp(a0, a1, a), lerp(a1, a2, a)
    b0, b1, b2 = lerp(c0, c1, b), lerp(c1, c2, b), lerp(c2, c3, b)
    bb0, bb1 = lerp(b0, b1, b), lerp(b1, b2, b)
    return lerp(aa0, aa1, a), lerp(aa0, aa1, b), lerp(bb0, bb1, a), lerp(bb0, bb1, b)


def _newton_step(qx, qy, u, v):
    """One damped Newton step on ``F``; returns ``(u, v, |step|)``."""
    Fx, Fy, Fux, Fuy, Fvx, Fvy = _eval_2d(qx, qy, u, v)
    det = Fux * Fvy - Fuy * Fvx
    ok = dr.abs(det) > 0.0
    inv = dr.select(ok, dr.rcp(det), 0.0)
    du = (Fx * Fvy - Fy * Fvx) * inv
    dv = (Fux * Fy - Fuy * Fx) * inv
    # Damping: a step longer than the leaf is cut back, so a bad start cannot run away.
    step = _fmax(dr.abs(du), dr.abs(dv))
    damp = dr.select(step > 0.5, 0.5 / step, 1.0)
    u = _fmin(_fmax(u - du * damp, -0.5), 1.5)
    v = _fmin(_fmax(v - dv * damp, -0.5), 1.5)
    return u, v, step * damp


@dr.syntax
def _newton_finish(T, qx, qy, u, v, step):
    """The remaining steps up to :data:`NEWTON_STEPS`, per lane until its step is below
    :data:`NEWTON_CONVERGED` (further steps would move ``(u, v)`` by rounding only)."""
    i = T.UInt32(NEWTON_FIXED_STEPS)
    while dr.hint((i < NEWTON_STEPS) & (step > NEWTON_CONVERGED), max_iterations=-1,
                  label="bezier_newton"):
        u, v, step = _newton_step(qx, qy, u, v)
        i += 1
    return u, v


def _unique_root(qx, qy):
    """Whether ``F`` is one-to-one on the (sub-)leaf, so the ray meets it at most once.

    ``F(p) - F(q) = Δu A + Δv B`` with ``A``, ``B`` averages of ``F_u``, ``F_v``, which lie in the
    bounding boxes of their Bézier nets; if ``det(A, B)`` keeps one sign over both boxes
    (interval arithmetic), ``F(p) = F(q)`` forces ``p = q``. Where that fails, the test for
    collapsed edges (:func:`_unique_root_pole`) runs, only on packets that need it.
    """
    def box(pairs):
        xs = [qx[b] - qx[a] for a, b in pairs]
        ys = [qy[b] - qy[a] for a, b in pairs]
        x_lo, x_hi, y_lo, y_hi = xs[0], xs[0], ys[0], ys[0]
        for x, y in zip(xs[1:], ys[1:]):
            x_lo, x_hi = _fmin(x_lo, x), _fmax(x_hi, x)
            y_lo, y_hi = _fmin(y_lo, y), _fmax(y_hi, y)
        return x_lo, x_hi, y_lo, y_hi

    ux0, ux1, uy0, uy1 = box([(4 * i + j, 4 * i + 4 + j) for i in range(3) for j in range(4)])
    vx0, vx1, vy0, vy1 = box([(4 * i + j, 4 * i + j + 1) for i in range(4) for j in range(3)])
    unique = _det_one_sign(ux0, ux1, uy0, uy1, vx0, vx1, vy0, vy1)
    return _unique_fallback(qx, qy, unique)


@dr.syntax
def _unique_fallback(qx, qy, unique):
    if ~unique:
        unique = _unique_root_pole(qx, qy)
    return unique


def _det_one_sign(ux0, ux1, uy0, uy1, vx0, vx1, vy0, vy1):
    """Whether ``det(A, B)`` keeps one sign for ``A``, ``B`` in the boxes (interval product)."""
    def mul(a0, a1, b0, b1):
        p = (a0 * b0, a0 * b1, a1 * b0, a1 * b1)
        return (_fmin(_fmin(p[0], p[1]), _fmin(p[2], p[3])),
                _fmax(_fmax(p[0], p[1]), _fmax(p[2], p[3])))

    p0, p1 = mul(ux0, ux1, vy0, vy1)          # F_u.x * F_v.y
    m0, m1 = mul(uy0, uy1, vx0, vx1)          # F_u.y * F_v.x
    det_lo, det_hi = p0 - m1, p1 - m0
    return (det_lo > 0.0) | (det_hi < 0.0)


def _unique_root_pole(qx, qy):
    """:func:`_unique_root` where an edge of the net may be collapsed.

    Poles: where an edge of the net is collapsed to one point (say the row ``u = 0``), ``F_v``
    vanishes there and its box contains 0, so the plain test cannot succeed. Then
    ``F_v = u G`` with ``G`` in the hull of the other rows' ``v``-differences weighted
    ``(3, 3/2, 1)`` (``B_i(u) / u`` in the quadratic Bernstein basis), and
    ``F(p) - F(q) = Δu A + Δv ū G̅`` with ``ū >= 0`` the mean of ``u`` on the segment and
    ``G̅`` a weighted mean of ``G``: one sign of ``det(A, G)`` over the boxes forces ``p = q``
    or both points on the collapsed edge, which is one point of the surface. Likewise for the
    other three edges (the row ``u = 1``: weights ``(1, 3/2, 3)`` on rows 0..2; columns in ``v``).
    """
    def box(xs, ys):
        x_lo, x_hi, y_lo, y_hi = xs[0], xs[0], ys[0], ys[0]
        for x, y in zip(xs[1:], ys[1:]):
            x_lo, x_hi = _fmin(x_lo, x), _fmax(x_hi, x)
            y_lo, y_hi = _fmin(y_lo, y), _fmax(y_hi, y)
        return x_lo, x_hi, y_lo, y_hi

    def same(ids):
        ok = (qx[ids[0]] == qx[ids[1]]) & (qy[ids[0]] == qy[ids[1]])
        for k in ids[2:]:
            ok &= (qx[ids[0]] == qx[k]) & (qy[ids[0]] == qy[k])
        return ok

    # Differences along u (i -> i + 1) by column j, and along v (j -> j + 1) by row i.
    dux = [[qx[4 * i + 4 + j] - qx[4 * i + j] for i in range(3)] for j in range(4)]
    duy = [[qy[4 * i + 4 + j] - qy[4 * i + j] for i in range(3)] for j in range(4)]
    dvx = [[qx[4 * i + j + 1] - qx[4 * i + j] for j in range(3)] for i in range(4)]
    dvy = [[qy[4 * i + j + 1] - qy[4 * i + j] for j in range(3)] for i in range(4)]

    def weighted(dx, dy, lo_edge, hi_edge):
        """The differences of the 4 lines (rows for ``F_v``, columns for ``F_u``), the
        collapsed first (last) line replaced by the others weighted (3, 3/2, 1)
        ((1, 3/2, 3))."""
        lines_x, lines_y = list(dx), list(dy)
        for line in range(4):
            if line in (1, 2):
                w_a = dr.select(lo_edge, 3.0 if line == 1 else 1.5,
                                dr.select(hi_edge, 1.5 if line == 1 else 3.0, 1.0))
                lines_x[line] = [w_a * x for x in dx[line]]
                lines_y[line] = [w_a * y for y in dy[line]]
        # Line 0 collapsed (lo_edge): its zero differences become line 3's (weight 1);
        # line 3 collapsed (hi_edge): become line 0's (weight 1).
        lines_x[0] = [dr.select(lo_edge, a, b) for a, b in zip(dx[3], dx[0])]
        lines_y[0] = [dr.select(lo_edge, a, b) for a, b in zip(dy[3], dy[0])]
        lines_x[3] = [dr.select(hi_edge, a, b) for a, b in zip(dx[0], dx[3])]
        lines_y[3] = [dr.select(hi_edge, a, b) for a, b in zip(dy[0], dy[3])]
        return ([x for line in lines_x for x in line], [y for line in lines_y for y in line])

    u0 = same([0, 1, 2, 3])            # row u = 0 collapsed
    u1 = same([12, 13, 14, 15])        # row u = 1
    v0 = same([0, 4, 8, 12])           # column v = 0
    v1 = same([3, 7, 11, 15])          # column v = 1
    # F_v carries the factor of a collapsed row (u0 first: where both rows collapse, the
    # other's zero differences stay in the box and the test fails, which is safe).
    ux0, ux1, uy0, uy1 = box(*weighted(dux, duy, v0, v1 & ~v0))
    vx0, vx1, vy0, vy1 = box(*weighted(dvx, dvy, u0, u1 & ~u0))
    return _det_one_sign(ux0, ux1, uy0, uy1, vx0, vx1, vy0, vy1)


def _separated(qx, qy, tol):
    """Whether a line normal to the net's mean ``u`` or ``v`` direction separates the projected
    control points from the ray (the origin), by more than ``tol``.

    The bounding rectangle in the ray frame is loose for a leaf seen edge-on along a diagonal
    of the frame (near silhouettes, where misses would be split); these two axes follow the
    leaf's own edges."""
    out = None
    for (a, b, c, d) in ((12, 0, 15, 3), (3, 0, 15, 12)):
        ex, ey = (qx[a] - qx[b]) + (qx[c] - qx[d]), (qy[a] - qy[b]) + (qy[c] - qy[d])
        px, py = -ey, ex
        lo = hi = dr.fma(px, qx[0], py * qy[0])
        for m in range(1, 16):
            w = dr.fma(px, qx[m], py * qy[m])
            lo, hi = _fmin(lo, w), _fmax(hi, w)
        margin = tol * (dr.abs(px) + dr.abs(py))
        sep = (lo > margin) | (hi < -margin)
        out = sep if out is None else out | sep
    return out


def _triangle_start(ax, ay, bx, by, cx, cy, dx, dy):
    """Parameters where the ray (the 2D origin) meets the corner triangles, clamped to [0,1]².

    Corners ``a = S(0,0)``, ``b = S(1,0)``, ``c = S(0,1)``, ``d = S(1,1)`` (projected). Triangle
    ``(a, b, d)`` maps to ``u >= v`` and ``(a, d, c)`` to ``v >= u``.
    """
    def bary(px, py, qx_, qy_, rx, ry):
        # Barycentric weights of the origin in triangle (p, q, r); None-safe for degenerate ones.
        area = (qx_ - px) * (ry - py) - (qy_ - py) * (rx - px)
        wq = (px * (ry - py) - py * (rx - px)) * -1.0
        wr = (qx_ - px) * (-py) - (qy_ - py) * (-px)
        ok = dr.abs(area) > 0.0
        inv = dr.select(ok, dr.rcp(area), 0.0)
        return wq * inv, wr * inv, ok

    # Triangle (a, b, d): (u, v) = (w_b + w_d, w_d).
    wb, wd, ok1 = bary(ax, ay, bx, by, dx, dy)
    u1, v1 = wb + wd, wd
    # Triangle (a, d, c): (u, v) = (w_d, w_d + w_c).
    wd2, wc, ok2 = bary(ax, ay, dx, dy, cx, cy)
    u2, v2 = wd2, wd2 + wc
    use_first = ok1 & ((u1 >= v1) | ~ok2)
    u = dr.select(use_first, u1, dr.select(ok2, u2, 0.5))
    v = dr.select(use_first, v1, dr.select(ok2, v2, 0.5))
    u = dr.select(dr.isfinite(u), u, 0.5)
    v = dr.select(dr.isfinite(v), v, 0.5)
    return _fmin(_fmax(u, 0.0), 1.0), _fmin(_fmax(v, 0.0), 1.0)


def _eval_2d(qx, qy, u, v):
    """``F`` and its partial derivatives for the projected control points (2 coordinates)."""
    Bu, Bv = patch_math.bernstein(u), patch_math.bernstein(v)
    dBu, dBv = patch_math.bernstein_derivative(u), patch_math.bernstein_derivative(v)
    Fx = Fy = Fux = Fuy = Fvx = Fvy = None
    for i in range(4):
        r = 4 * i
        Rx = qx[r] * Bv[0] + qx[r + 1] * Bv[1] + qx[r + 2] * Bv[2] + qx[r + 3] * Bv[3]
        Ry = qy[r] * Bv[0] + qy[r + 1] * Bv[1] + qy[r + 2] * Bv[2] + qy[r + 3] * Bv[3]
        Sx = qx[r] * dBv[0] + qx[r + 1] * dBv[1] + qx[r + 2] * dBv[2] + qx[r + 3] * dBv[3]
        Sy = qy[r] * dBv[0] + qy[r + 1] * dBv[1] + qy[r + 2] * dBv[2] + qy[r + 3] * dBv[3]
        if i == 0:
            Fx, Fy, Fux, Fuy = Rx * Bu[0], Ry * Bu[0], Rx * dBu[0], Ry * dBu[0]
            Fvx, Fvy = Sx * Bu[0], Sy * Bu[0]
        else:
            Fx, Fy = dr.fma(Rx, Bu[i], Fx), dr.fma(Ry, Bu[i], Fy)
            Fux, Fuy = dr.fma(Rx, dBu[i], Fux), dr.fma(Ry, dBu[i], Fuy)
            Fvx, Fvy = dr.fma(Sx, Bu[i], Fvx), dr.fma(Sy, Bu[i], Fvy)
    return Fx, Fy, Fux, Fuy, Fvx, Fvy


def _eval_final(qx, qy, qz, u, v):
    """``F`` and the distance ``t`` along the unit direction at ``(u, v)``."""
    Bu, Bv = patch_math.bernstein(u), patch_math.bernstein(v)
    out = []
    for q in (qx, qy, qz):
        acc = None
        for i in range(4):
            r = 4 * i
            row = q[r] * Bv[0] + q[r + 1] * Bv[1] + q[r + 2] * Bv[2] + q[r + 3] * Bv[3]
            acc = row * Bu[0] if acc is None else dr.fma(row, Bu[i], acc)
        out.append(acc)
    return out


def _orthonormal_basis(n, T):
    """Two unit vectors orthogonal to the unit ``n`` (Duff et al. 2017, branchless)."""
    sign = dr.copysign(1.0, n.z)
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    s = T.Array3f(dr.fma(n.x * n.x * a, sign, 1.0), sign * b, -sign * n.x)
    t = T.Array3f(b, dr.fma(n.y * n.y, a, sign), -n.y)
    return s, t


# ---------------------------------------------------------------------- build (numpy)

def _leaf_test(leaf_flatness):
    """Leaf when the flatness bound is below ``leaf_flatness`` times the node's diagonal."""
    def test(P, depth):
        distance, twist = flatness(P)
        lo, hi = P[0], P[0]
        for p in P[1:]:
            lo, hi = dr.minimum(lo, p), dr.maximum(hi, p)
        diag = dr.norm(hi - lo)
        error = (distance + 0.25 * twist) / dr.maximum(diag, 1e-300)
        return (error <= leaf_flatness) | (diag == 0.0), error
    return test


def _pad_boxes(lo, hi):
    """float32 boxes that contain the float64 ones, widened by a few ulps."""
    scale = np.maximum(np.abs(lo), np.abs(hi)).max(axis=-1, keepdims=True)
    pad = 1e-6 * np.maximum(scale, (hi - lo).max(axis=-1, keepdims=True)) + 1e-30
    lo32 = np.nextafter((lo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((hi + pad).astype(np.float32), np.float32(np.inf))
    return lo32, hi32


def _build_tree(cp, h):
    """Flatten the quadtrees and a 4-wide BVH over the patches into numpy arrays."""
    N = cp.shape[0]
    K = h.node_count
    leaves = np.flatnonzero(h.is_leaf)
    inner = np.flatnonzero(~h.is_leaf)
    if leaves.size > LEAF_MASK or inner.size + N > LEAF_MASK:
        raise ValueError("too many sub-patches for the 30-bit node references")
    leaf_id = np.full(K, -1, np.int64)
    leaf_id[leaves] = np.arange(leaves.size)
    inner_id = np.full(K, -1, np.int64)
    inner_id[inner] = np.arange(inner.size)
    ref = np.where(h.is_leaf, leaf_id | LEAF_BIT, inner_id).astype(np.uint64)
    lo32, hi32 = _pad_boxes(h.bbox_min, h.bbox_max)

    # ---- Quadtree nodes: the four children of every inner hierarchy node ----
    children = h.first_child[inner][:, None] + np.arange(4)[None, :]          # (I, 4)
    boxes = [np.stack([lo32[children][..., c] for c in range(3)]
                      + [hi32[children][..., c] for c in range(3)], axis=1)]  # (I, 6, 4)
    refs = [ref[children]]
    depth_below = np.zeros(K, np.int64)        # levels of inner nodes on the way to a leaf
    for d in range(int(h.depth.max()) - 1, -1, -1):
        nodes = inner[h.depth[inner] == d]
        ch = h.first_child[nodes][:, None] + np.arange(4)
        depth_below[nodes] = 1 + depth_below[ch].max(axis=1)

    # ---- Top level: group patch roots four by four along the Morton order ----
    roots = np.arange(N)
    centre = 0.5 * (h.bbox_min[roots] + h.bbox_max[roots])
    order = np.argsort(_morton(centre), kind="stable")
    items_ref = ref[roots][order]
    items_lo, items_hi = lo32[roots][order], hi32[roots][order]
    top_levels = 0
    next_id = inner.size
    while True:
        count = items_ref.size
        groups = (count + 3) // 4
        pad = 4 * groups - count
        r = np.concatenate([items_ref, np.full(pad, EMPTY, np.uint64)]).reshape(groups, 4)
        lo = np.concatenate([items_lo, np.full((pad, 3), np.inf, np.float32)]).reshape(
            groups, 4, 3)
        hi = np.concatenate([items_hi, np.full((pad, 3), -np.inf, np.float32)]).reshape(
            groups, 4, 3)
        boxes.append(np.concatenate([lo.transpose(0, 2, 1), hi.transpose(0, 2, 1)], axis=1))
        refs.append(r)
        top_levels += 1
        items_ref = (next_id + np.arange(groups)).astype(np.uint64)
        items_lo, items_hi = lo.min(axis=1), hi.max(axis=1)
        next_id += groups
        if groups == 1:
            break
    root = next_id - 1
    node_box = np.concatenate(boxes).astype(np.float32)                       # (M, 6, 4)
    node_ref = np.concatenate(refs).astype(np.uint32)                         # (M, 4)
    # Nearest-first pushes at most three entries per level.
    levels = top_levels + int(depth_below[:N].max()) + 1
    stack_size = 3 * levels + 4 * MAX_SUB_DEPTH + 4

    # ---- Leaves: control points in float32 (x[16], y[16], z[16]) and parameter rectangle ----
    leaf_cp = h.control_points[leaves].reshape(-1, 16, 3).transpose(0, 2, 1)
    size = (UV_SCALE >> h.depth[leaves].astype(np.int64)) / UV_SCALE
    diag = np.linalg.norm(h.bbox_max[leaves] - h.bbox_min[leaves], axis=1)
    header = np.stack([h.uv_min[leaves, 0] / UV_SCALE, h.uv_min[leaves, 1] / UV_SCALE, size,
                       diag], axis=1)
    leaf_obb = _leaf_obbs(h.control_points[leaves].reshape(-1, 16, 3), diag)
    patch_cp = cp.reshape(-1, 16, 3).transpose(0, 2, 1)
    flat = cp.reshape(-1, 16, 3)
    patch_scale = np.linalg.norm(flat.max(1) - flat.min(1), axis=1)
    return dict(
        node_q=_quantize_nodes(node_box, node_ref),
        leaf_cp=np.ascontiguousarray(leaf_cp.astype(np.float32).reshape(-1)),
        leaf_header=np.ascontiguousarray(header.astype(np.float32).reshape(-1)),
        leaf_obb=leaf_obb,
        leaf_patch=h.patch_index[leaves].astype(np.uint32),
        patch_cp=np.ascontiguousarray(patch_cp.astype(np.float32).reshape(-1)),
        patch_scale=patch_scale.astype(np.float32),
        root=root, stack_size=stack_size)


def _quantize_nodes(node_box, node_ref):
    """Nodes as 16 words (one 64-byte line): ``(ox, oy, oz, sx | sy, sz, qlo_x, qlo_y |
    qlo_z, qhi_x, qhi_y, qhi_z | ref0..3)``; child ``c``'s bound along axis ``k`` is
    ``fma(q_k >> 8c & 255, s_k, o_k)`` in float32. The codes are chosen, and checked against
    that float32 decode (with a spare ulp), so that every decoded box contains the float32
    box it replaces: the slab test stays conservative."""
    M = node_box.shape[0]
    lo, hi = node_box[:, 0:3, :].astype(np.float32), node_box[:, 3:6, :].astype(np.float32)
    valid = (node_ref != EMPTY)[:, None, :] & np.isfinite(lo) & np.isfinite(hi)   # (M,3,4)
    big = np.float32(np.finfo(np.float32).max)
    org = np.where(valid, lo, big).min(axis=2)                                # (M, 3)
    top = np.where(valid, hi, -big).max(axis=2)
    org = np.where(org <= top, org, 0.0).astype(np.float32)
    top = np.where(org <= top, top, org).astype(np.float32)
    ext = top.astype(np.float64) - org.astype(np.float64)
    scl = np.nextafter((ext / 253.0).astype(np.float32), np.float32(np.inf))
    # A code step below one ulp (a node thin along an axis, away from the origin) could not
    # carry the spare ulp the check below asks for: steps are at least an ulp of the bounds.
    scl = np.maximum(scl, np.spacing(np.maximum(np.abs(org), np.abs(top))))
    scl = np.maximum(scl, np.float32(1e-30))

    def decode(q):
        return (org[:, :, None].astype(np.float64)
                + q.astype(np.float64) * scl[:, :, None].astype(np.float64)).astype(np.float32)

    lo_t = np.where(valid, lo, org[:, :, None])
    hi_t = np.where(valid, hi, org[:, :, None])
    o64, s64 = org[:, :, None].astype(np.float64), scl[:, :, None].astype(np.float64)
    q_lo = np.clip(np.floor((lo_t - o64) / s64), 0, 255).astype(np.int64)
    q_hi = np.clip(np.ceil((hi_t - o64) / s64), 0, 255).astype(np.int64)
    for _ in range(8):
        bad = np.nextafter(decode(q_lo), np.float32(np.inf)) > lo_t
        q_lo = np.where(bad & (q_lo > 0), q_lo - 1, q_lo)
        bad = np.nextafter(decode(q_hi), np.float32(-np.inf)) < hi_t
        q_hi = np.where(bad & (q_hi < 255), q_hi + 1, q_hi)
    ok_lo = (q_lo == 0) | ~(np.nextafter(decode(q_lo), np.float32(np.inf)) > lo_t)
    ok_hi = ~(np.nextafter(decode(q_hi), np.float32(-np.inf)) < hi_t)
    if not (ok_lo.all() and ok_hi.all() and (decode(np.zeros_like(q_lo)) <= lo_t).all()):
        raise ValueError("node quantization failed")
    shift = (8 * np.arange(4, dtype=np.uint64))[None, None, :]
    pack_lo = (q_lo.astype(np.uint64) << shift).sum(axis=2).astype(np.uint32)  # (M, 3)
    pack_hi = (q_hi.astype(np.uint64) << shift).sum(axis=2).astype(np.uint32)
    out = np.zeros((M, 16), np.uint32)
    out[:, 0:3] = org.view(np.uint32)
    out[:, 3:6] = scl.view(np.uint32)
    out[:, 6:9] = pack_lo
    out[:, 9:12] = pack_hi
    out[:, 12:16] = node_ref
    return np.ascontiguousarray(out.reshape(-1))


def _leaf_obbs(pts, diag):
    """Oriented boxes of the leaves' control points (float64 in, padded float32 out).

    Axes: the normal of the corners' mean ``u`` and ``v`` directions, the ``u`` direction, and
    their cross product (the world axes where those degenerate). Each row ``k < 3`` holds the
    unit axis and the low bound along it; row 3 the three high bounds. The bounds are widened
    by more than the leaf's root acceptance (residual tolerance, border margin), so the cull
    drops no leaf where a root would be accepted; see :func:`_obb_keep`."""
    e_u = (pts[:, 12] - pts[:, 0]) + (pts[:, 15] - pts[:, 3])
    e_v = (pts[:, 3] - pts[:, 0]) + (pts[:, 15] - pts[:, 12])
    n = np.cross(e_u, e_v)
    ln, lu = np.linalg.norm(n, axis=1), np.linalg.norm(e_u, axis=1)
    ok = (ln > 1e-9 * np.maximum(diag, 1e-300) ** 2) & (lu > 0.0)
    a3 = np.where(ok[:, None], n / np.where(ok, ln, 1.0)[:, None], [0.0, 0.0, 1.0])
    a1 = np.where(ok[:, None], e_u / np.where(ok, lu, 1.0)[:, None], [1.0, 0.0, 0.0])
    a2 = np.cross(a3, a1)
    axes = np.stack([a1, a2, a3], axis=1)                            # (L, 3, 3)
    proj = np.einsum("lmc,lkc->lmk", pts, axes)                      # (L, 16, 3)
    lo, hi = proj.min(1), proj.max(1)
    scale = np.abs(pts).max(axis=(1, 2))
    pad = (1e-3 * diag + 1e-5 * scale)[:, None]
    lo32 = np.nextafter((lo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((hi + pad).astype(np.float32), np.float32(np.inf))
    out = np.zeros((pts.shape[0], 3, 4), np.float32)
    out[:, :2, :3] = axes[:, :2]
    out[:, :2, 3] = lo32[:, :2]
    out[:, 2] = np.stack([hi32[:, 0], hi32[:, 1], lo32[:, 2], hi32[:, 2]], axis=1)
    return np.ascontiguousarray(out.reshape(-1))


def _morton(points):
    """30-bit Morton codes of points in their bounding cube (one scale for all axes, so that a
    thin axis does not scramble the order of the others)."""
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / max(float((hi - lo).max()), 1e-300) * 1023).astype(np.uint64)
    code = np.zeros(points.shape[0], np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return code


class _Types:
    """The detached JIT types of the current variant (``drjit.llvm`` or ``drjit.cuda``)."""

    def __init__(self):
        module = sys.modules[dr.detached_t(mi.Float).__module__]
        self.Float, self.UInt32, self.Bool = module.Float, module.UInt32, module.Bool
        self.Array3f, self.Array4f, self.Array4u = module.Array3f, module.Array4f, module.Array4u
        self.UInt64 = module.UInt64


class _Buffers:
    """The tree uploaded to one variant's backend."""

    def __init__(self, arrays):
        T = self.types = _Types()
        self.node_q = _owned(T.UInt32, arrays["node_q"], T)
        self.leaf_cp = _owned(T.Float, arrays["leaf_cp"], T)
        self.leaf_header = _owned(T.Float, arrays["leaf_header"], T)
        self.leaf_obb = _owned(T.Float, arrays["leaf_obb"], T)
        self.leaf_patch = _owned(T.UInt32, arrays["leaf_patch"], T)
        self.patch_cp = mi.Float(_owned(T.Float, arrays["patch_cp"], T))
        self.patch_scale = mi.Float(_owned(T.Float, arrays["patch_scale"], T))
        self.root = int(arrays["root"])
        self.stack_size = int(arrays["stack_size"])


def _owned(Type, array, T):
    """``array`` as a Dr.Jit array of ``Type``.

    (Copying it into memory Dr.Jit allocated itself, which makes its gathers packet loads,
    measured no faster and needs a scatter, which is not allowed when the buffers are first
    uploaded inside a symbolic loop, e.g. an integrator's.)"""
    return Type(array)
