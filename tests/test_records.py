"""The exact records of a ``bezier`` shape against Mitsuba's own shapes.

Truth: Mitsuba's ``rectangle``. A bicubic patch with ``P[i][j] = (-1 + 2i/3, -1 + 2j/3, 0)``
is ``S(u, v) = (-1 + 2u, -1 + 2v, 0)``: exactly the rectangle, with the rectangle's own
parameterisation (``rectangle.cpp``: vertex ``k`` at ``(2(k&1) - 1, 2((k&2)>>1) - 1, 0)`` with
texture coordinate ``(k&1, (k&2)>>1)``, so ``uv = ((x+1)/2, (y+1)/2)``,
``dp_du = to_world·(2,0,0)``, ``dp_dv = to_world·(0,2,0)``, ``n = normalize(to_world·(0,0,1))``
as a normal). Both shapes get the same ``to_world`` (rotation, translation, non-uniform
scale) and ``flip_normals``. The rectangle is a ``Mesh`` in Mitsuba 3.9.1: its records come from
``Mesh::compute_surface_interaction`` followed by
``SurfaceInteraction::finalize_surface_interaction`` (``interaction.h``).

Curved truth for the derivatives: the parabolic cylinder ``z = x²`` (an exact cubic patch).
The zero pattern of fields a flag does not ask for is compared with Mitsuba's ``sphere``
(an analytic, non-mesh shape), since the rectangle fills some of them with its triangles'
barycentric parameterisation whatever the flags.
"""

import drjit as dr
import numpy as np
import pytest

import mi_bezier  # noqa: F401  (before any mi.set_variant)
import mitsuba as mi

N_RAYS = 3000
BORDER = 1e-4  # rays this close (object space) to the rectangle's border are left out
RTOL_T = 1e-5
# float32 rounding of quantities of size ~1..5 through a few operations (patch evaluation vs
# the rectangle's barycentric interpolation): a few dozen ulps.
RTOL, ATOL = 1e-5, 1e-5

F = mi.RayFlags
FLAGS = {
    "Minimal": F.Minimal,
    "UV": F.UV,
    "dPdUV": F.dPdUV,
    "ShadingFrame": F.ShadingFrame,
    "All": F.All,
    "All+dN": F.All | F.dNGdUV | F.dNSdUV,
    "AllNonDifferentiable": F.AllNonDifferentiable,
}

CONFIGS = ("plain", "to_world", "to_world_flipped")  # flip alone: the cylinder (test04)
# Each exact ``ray_intersect`` compiles a traversal kernel of its own (~1.3 s here, uncached):
# it runs for every flag in the most general configuration, for ``All`` in the others, while
# ``compute_surface_interaction`` (on one evaluated ``pi``) runs for every flag everywhere.
RI_FLAGS = {"plain": ("All",), "to_world": ("All",), "to_world_flipped": tuple(FLAGS)}


def _has(flags, flag):
    return (int(flags) & int(flag)) != 0


def _to_world():
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    return (mi.ScalarTransform4f().translate([0.3, -0.7, 1.2])
            .rotate(axis.tolist(), 37.0).scale([1.7, 0.6, 2.5]))


def _extra(config):
    extra = {}
    if "to_world" in config:
        extra["to_world"] = _to_world()
    if "flipped" in config:
        extra["flip_normals"] = True
    return extra


def _matrix(config):
    return np.array(_to_world().matrix, dtype=np.float64) if "to_world" in config \
        else np.eye(4)


def _flat_patch():
    t = -1.0 + 2.0 * np.arange(4) / 3.0
    P = np.zeros((4, 4, 3))
    P[..., 0], P[..., 1] = t[:, None], t[None, :]
    return P


def _cylinder_patch():
    """``x = -1 + 2u``, ``y = -1 + 2v``, ``z = x²``: the quadratic Bézier ``(1, -1, 1)`` in ``u``
    for ``z``, raised exactly to degree 3: ``(1, -1/3, -1/3, 1)``."""
    P = _flat_patch()
    P[..., 2] = np.array([1.0, -1.0 / 3.0, -1.0 / 3.0, 1.0])[:, None]
    return P


def _bezier(P, **extra):
    tensor = mi.TensorXf(P.astype(np.float32).ravel(), shape=(1, 4, 4, 3))
    return mi.load_dict({"type": "bezier", "control_points": tensor, **extra})


def _ray(o, d, maxt=None, time=None):
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    if maxt is not None:
        ray.maxt = mi.Float(maxt.astype(np.float32))
    if time is not None:
        ray.time = mi.Float(time.astype(np.float32))
    return ray


def _rays(config, seed=0):
    """Random world-space rays at the rectangle: hits from both sides, misses beside it,
    rays pointing away, rays parallel to it, rays stopped before it by ``maxt``; directions
    not normalised. Returns ``(ray, t_plane, maxt, active_pi, active_si, inside)``: the
    float64 ray parameter of the plane (``inf`` where the ray does not reach it), the rays'
    ``maxt``, two activity masks (for the preliminary query and for the surface interaction)
    and whether the ray's line meets the plane inside the square."""
    rng = np.random.default_rng(seed)
    n = N_RAYS
    target = rng.uniform(-1.4, 1.4, (n, 2))
    keep = np.all(np.abs(np.abs(target) - 1.0) > BORDER, axis=1)
    target = target[keep]
    n = target.shape[0]
    side = rng.choice([-1.0, 1.0], n)
    o = np.c_[target + rng.normal(0.0, 1.0, (n, 2)), side * rng.uniform(0.5, 3.0, n)]
    d = np.c_[target, np.zeros(n)] - o
    d *= rng.uniform(0.5, 2.0, n)[:, None] / np.linalg.norm(d, axis=1)[:, None]
    kind = rng.uniform(size=n)
    away = kind < 0.1
    d[away] = -d[away]
    parallel = (kind >= 0.1) & (kind < 0.15)
    d[parallel, 2] = 0.0
    t_plane = np.where(away | parallel, np.inf, -o[:, 2] / np.where(d[:, 2] == 0, 1, d[:, 2]))
    maxt = np.full(n, np.inf)
    short = (kind >= 0.15) & (kind < 0.35)
    factor = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0.3, 0.99, n),
                      rng.uniform(1.01, 2.0, n))
    maxt[short] = np.where(np.isfinite(t_plane[short]), t_plane[short], 5.0) * factor[short]
    M = _matrix(config)
    o_w = o @ M[:3, :3].T + M[:3, 3]
    d_w = d @ M[:3, :3].T
    ray = _ray(o_w, d_w, maxt, rng.uniform(0.0, 1.0, n))
    active_pi = rng.uniform(size=n) > 0.05
    active_si = rng.uniform(size=n) > 0.05
    inside = np.all(np.abs(target) < 1.0, axis=1)
    return ray, t_plane, maxt, active_pi, active_si, inside


def _np(x, n):
    a = np.asarray(x)
    if a.ndim == 1:
        return np.broadcast_to(a, (n,)).copy() if a.size in (1, n) else a
    return np.broadcast_to(a, (a.shape[0], n)).T.copy() if a.shape[-1] in (1, n) else a.T


SI_FIELDS = ("t", "p", "n", "uv", "dp_du", "dp_dv", "dn_du", "dn_dv", "duv_dx", "duv_dy", "wi",
             "time", "prim_index")


def _si_arrays(si):
    out = {f: getattr(si, f) for f in SI_FIELDS}
    out["sh_n"], out["sh_s"], out["sh_t"] = si.sh_frame.n, si.sh_frame.s, si.sh_frame.t
    out["shape_null"] = dr.reinterpret_array(mi.UInt32, si.shape) == 0
    out["instance_null"] = dr.reinterpret_array(mi.UInt32, si.instance) == 0
    out["valid"] = si.is_valid()
    out["wavelengths"] = si.wavelengths
    return out


def _pi_arrays(pi):
    return {"valid": pi.is_valid(), "t": pi.t, "prim_uv": pi.prim_uv,
            "prim_index": pi.prim_index, "shape_index": pi.shape_index,
            "shape_null": dr.reinterpret_array(mi.UInt32, pi.shape) == 0,
            "instance_null": dr.reinterpret_array(mi.UInt32, pi.instance) == 0}


_CACHE = {}


def _records(config):
    """All records of one configuration, evaluated and copied to NumPy (cached)."""
    key = (mi.variant(), config)
    if key in _CACHE:
        return _CACHE[key]
    extra = _extra(config)
    bz = _bezier(_flat_patch(), **extra)
    rc = mi.load_dict({"type": "rectangle", **extra})
    scene = mi.load_dict({"type": "scene", "r": {"type": "rectangle", **extra}})
    ray, t_plane, maxt, act_pi, act_si, inside = _rays(config)
    n = t_plane.shape[0]
    a_pi, a_si = mi.Bool(act_pi), mi.Bool(act_si)
    ours_pi = bz.ray_intersect_preliminary(ray, 0, a_pi)
    dr.eval(ours_pi)
    todo = {"pi/bezier": _pi_arrays(ours_pi),
            "pi/rectangle": _pi_arrays(rc.ray_intersect_preliminary(ray, 0, a_pi)),
            "pi/scene": _pi_arrays(scene.ray_intersect_preliminary(ray, active=a_pi)),
            "test/bezier": {"hit": bz.ray_test(ray, a_pi)},
            "test/rectangle": {"hit": rc.ray_test(ray, a_pi)},
            "truth_uv": _si_arrays(rc.ray_intersect(ray, F.All, a_pi))}
    for name, flags in FLAGS.items():
        todo[f"csi/{name}"] = _si_arrays(
            bz.compute_surface_interaction(ray, ours_pi, flags, a_si))
        if name in RI_FLAGS[config]:
            todo[f"ri/{name}"] = _si_arrays(bz.ray_intersect(ray, flags, a_pi & a_si))
        todo[f"rect/{name}"] = _si_arrays(rc.ray_intersect(ray, flags, a_pi & a_si))
    out = {}
    for k, v in todo.items():  # one record at a time: one giant kernel compiles for minutes
        dr.eval(v)
        out[k] = {f: _np(x, n) for f, x in v.items()}
    out["bezier"] = bz
    out["ray"] = {"d": _np(ray.d, n), "time": _np(ray.time, n)}
    out["t_plane"], out["maxt"], out["active_pi"], out["active_si"], out["inside"] = \
        t_plane, maxt, act_pi, act_si, inside
    _CACHE[key] = out
    return out


def _close(a, b, what, rtol=RTOL, atol=ATOL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    bad = ~np.isclose(a, b, rtol=rtol, atol=atol)
    if bad.ndim > 1:
        bad = bad.any(axis=1)
    assert not bad.any(), (f"{what}: {bad.sum()} of {bad.size} lanes differ; e.g. "
                           f"{a[bad][:3].tolist()} vs {b[bad][:3].tolist()}")


# ---- 1. ray_intersect_preliminary --------------------------------------------------------

@pytest.mark.parametrize("config", CONFIGS)
def test01_preliminary_matches_rectangle(variant_llvm_ad_rgb, config):
    r = _records(config)
    ours, rect, scene = r["pi/bezier"], r["pi/rectangle"], r["pi/scene"]
    valid = rect["valid"]
    # The rays are a real mix: hits, misses beside, misses by maxt, inactive lanes.
    assert 0.3 < valid.mean() < 0.8
    assert np.array_equal(valid, scene["valid"])
    assert np.array_equal(ours["valid"], valid), \
        f"{np.sum(ours['valid'] != valid)} lanes disagree on hit/miss"
    # By construction (float64): the hits are the active rays reaching the plane inside the
    # square before maxt.
    expected = r["active_pi"] & r["inside"] & np.isfinite(r["t_plane"]) \
        & (r["t_plane"] <= r["maxt"])
    assert np.array_equal(valid, expected)
    _close(ours["t"][valid], rect["t"][valid], "t", rtol=RTOL_T, atol=0)
    _close(ours["t"][valid], r["t_plane"][valid], "t vs float64", rtol=RTOL_T, atol=0)
    assert np.all(np.isinf(ours["t"][~valid]))
    assert np.all(ours["prim_index"][valid] == 0)
    # The patch's (u, v) is the rectangle's uv (its texture coordinates).
    _close(ours["prim_uv"][valid], r["truth_uv"]["uv"][valid], "prim_uv")
    # Null shape exactly on misses, as Scene::ray_intersect_preliminary (Mitsuba's shape-level
    # rectangle sets pi.shape = this on every lane and shape_index = 2^32-1; the scene nulls
    # the shape of misses, and that is the documented contract of the bezier shape).
    assert np.array_equal(ours["shape_null"], ~valid)
    assert np.array_equal(scene["shape_null"], ~valid)
    assert ours["instance_null"].all() and scene["instance_null"].all()
    assert np.all(ours["shape_index"][valid] == scene["shape_index"][valid])


# ---- 2. compute_surface_interaction / ray_intersect, per ray flag -----------------------

def _check_si(ours, rect, r, flags, where):
    hit = rect["valid"]
    assert 0.3 < hit.mean() < 0.8
    assert np.array_equal(ours["valid"], hit), f"{where}: validity"
    assert np.array_equal(ours["shape_null"], ~hit), f"{where}: shape null exactly on misses"
    assert np.array_equal(rect["shape_null"], ~hit)
    assert ours["instance_null"].all()
    h, m = hit, ~hit

    # Every lane (finalize_surface_interaction): time, wavelengths from the ray; duv_* zero.
    assert np.array_equal(ours["time"], r["ray"]["time"]) and \
        np.array_equal(rect["time"], r["ray"]["time"])
    assert np.array_equal(ours["wavelengths"], rect["wavelengths"])
    for f in ("duv_dx", "duv_dy"):
        assert np.all(ours[f] == 0) and np.all(rect[f] == 0), f"{where}: {f}"

    # Hits: position, geometric normal, t.
    _close(ours["t"][h], rect["t"][h], f"{where}: t", rtol=RTOL_T, atol=0)
    _close(ours["p"][h], rect["p"][h], f"{where}: p")
    _close(ours["n"][h], rect["n"][h], f"{where}: n")
    assert np.all(ours["prim_index"][h] == 0), f"{where}: prim_index is the patch"
    # (rect's prim_index is its triangle, 0 or 1: not compared.)

    need_dn = _has(flags, F.dNGdUV) or _has(flags, F.dNSdUV)
    need_dp = _has(flags, F.dPdUV) or need_dn
    need_uv = _has(flags, F.UV) or need_dp
    frame = _has(flags, F.ShadingFrame)

    # uv: the rectangle interpolates its texture coordinates when UV or dPdUV is asked for.
    # Otherwise it leaves the triangle's barycentrics there (a mesh artefact); ours, like
    # Mitsuba's sphere (need_uv = UV | dPdUV | dN..), leaves uv zero.
    if need_uv:
        _close(ours["uv"][h], rect["uv"][h], f"{where}: uv")
    else:
        assert np.all(ours["uv"] == 0), f"{where}: uv must stay zero"
    # dp_du, dp_dv: the rectangle's are dp/d(uv) from its texture coordinates with dPdUV;
    # without it, the triangle's edges p1 - p0, p2 - p0 (barycentric parameterisation, a mesh
    # artefact); ours, like the sphere, leaves them zero.
    if need_dp:
        _close(ours["dp_du"][h], rect["dp_du"][h], f"{where}: dp_du")
        _close(ours["dp_dv"][h], rect["dp_dv"][h], f"{where}: dp_dv")
    else:
        assert np.all(ours["dp_du"] == 0) and np.all(ours["dp_dv"] == 0), \
            f"{where}: dp_du/dp_dv must stay zero"
    # dn_du, dn_dv: zero on a plane (the rectangle: always zero); ours exactly zero unless
    # dNGdUV/dNSdUV is asked for (sphere and Mesh convention), then ≈ 0.
    assert np.all(rect["dn_du"] == 0) and np.all(rect["dn_dv"] == 0)
    if need_dn:
        _close(ours["dn_du"][h], 0 * ours["dn_du"][h], f"{where}: dn_du")
        _close(ours["dn_dv"][h], 0 * ours["dn_dv"][h], f"{where}: dn_dv")
    else:
        assert np.all(ours["dn_du"] == 0) and np.all(ours["dn_dv"] == 0), \
            f"{where}: dn_du/dn_dv must stay zero"
    # sh_frame.n: the (vertex-interpolated) shading normal with ShadingFrame, else si.n.
    _close(ours["sh_n"][h], rect["sh_n"][h], f"{where}: sh_frame.n")
    if not frame:
        # Without ShadingFrame Mitsuba never builds the frame: s and t stay zero, and
        # wi = to_local(-d) = (0, 0, n·(-d)).
        for f in ("sh_s", "sh_t"):
            assert np.all(rect[f] == 0)
            assert np.all(ours[f] == 0), f"{where}: sh_frame.{f[-1]} must stay zero"
        _close(ours["wi"][h], rect["wi"][h], f"{where}: wi")
    elif need_dp:
        # initialize_sh_frame: s = Gram-Schmidt of dp_du against n, t = n × s.
        _close(ours["sh_s"][h], rect["sh_s"][h], f"{where}: sh_frame.s")
        _close(ours["sh_t"][h], rect["sh_t"][h], f"{where}: sh_frame.t")
        _close(ours["wi"][h], rect["wi"][h], f"{where}: wi")
    else:
        # ShadingFrame without dPdUV: the rectangle builds s from its triangle's edge
        # (mesh artefact); ours has dp_du = 0, so initialize_sh_frame falls back to
        # coordinate_system(n), as Mitsuba's sphere does. Check that frame and wi in it.
        nn = ours["sh_n"][h].astype(np.float64)
        sign = np.where(nn[:, 2] >= 0, 1.0, -1.0)  # copysign(1, n.z), n.z != ±0 here
        a = -1.0 / (sign + nn[:, 2])
        b = nn[:, 0] * nn[:, 1] * a
        s = np.c_[1 + sign * nn[:, 0] ** 2 * a, sign * b, -sign * nn[:, 0]]
        _close(ours["sh_s"][h], s, f"{where}: sh_frame.s = coordinate_system(n)")
        _close(ours["sh_t"][h], np.cross(nn, s), f"{where}: sh_frame.t = n × s")
        local = np.einsum("ij,ij->i", -r["ray"]["d"][h], s), \
            np.einsum("ij,ij->i", -r["ray"]["d"][h], np.cross(nn, s)), \
            np.einsum("ij,ij->i", -r["ray"]["d"][h], nn)
        _close(ours["wi"][h], np.stack(local, axis=1), f"{where}: wi")
        _close(ours["wi"][h][:, 2], rect["wi"][h][:, 2], f"{where}: wi.z")
    # Misses (and inactive lanes): t = inf, null shape, wi = -d; Mitsuba's vcall through the
    # null shape leaves every geometric field zero (and initialize_sh_frame's frame of a zero
    # normal where ShadingFrame is asked for): ours must be the same record.
    assert np.all(np.isinf(ours["t"][m]))
    same = np.array_equal(ours["wi"][m], -r["ray"]["d"][m])
    assert same, f"{where}: wi on misses"
    for f in ("p", "n", "uv", "dp_du", "dp_dv", "dn_du", "dn_dv", "sh_n", "sh_s", "sh_t",
              "wi", "prim_index"):
        same = np.array_equal(ours[f][m], rect[f][m])
        assert same, (f"{where}: field {f} on misses: {ours[f][m][:2].tolist()} vs "
                      f"{rect[f][m][:2].tolist()}")


@pytest.mark.parametrize("flags", list(FLAGS))
@pytest.mark.parametrize("config", CONFIGS)
def test02_surface_interaction_matches_rectangle(variant_llvm_ad_rgb, config, flags):
    r = _records(config)
    rect = r[f"rect/{flags}"]
    _check_si(r[f"csi/{flags}"], rect, r, FLAGS[flags], f"{config}/{flags}/compute_si")
    if flags in RI_FLAGS[config]:
        _check_si(r[f"ri/{flags}"], rect, r, FLAGS[flags], f"{config}/{flags}/ray_intersect")


def test03_zero_fields_follow_sphere(variant_llvm_ad_rgb):
    """Which fields a flag leaves zero on a hit: the same as Mitsuba's analytic sphere (the
    rectangle's mesh code fills ``uv`` and ``dp_du, dp_dv`` with its triangles' barycentric
    parameterisation whatever the flags, so it is no truth for this)."""
    r = _records("plain")
    sphere = mi.load_dict({"type": "sphere"})
    rng = np.random.default_rng(3)
    o = np.c_[rng.uniform(-0.6, 0.6, (256, 2)), np.full(256, 3.0)]
    ray = _ray(o, np.tile([0.0, 0.0, -1.0], (256, 1)))
    names = ("uv", "dp_du", "dp_dv", "dn_du", "dn_dv", "sh_s", "sh_t")
    for name, flags in FLAGS.items():
        si = sphere.ray_intersect(ray, flags)
        got = [si.is_valid(), si.uv, si.dp_du, si.dp_dv, si.dn_du, si.dn_dv,
               si.sh_frame.s, si.sh_frame.t]
        dr.eval(got)
        valid, *fields = (_np(x, 256) for x in got)
        assert valid.all()
        ours = r[f"csi/{name}"]
        hit = ours["valid"]
        zero_sphere = {f: bool(np.all(x == 0)) for f, x in zip(names, fields)}
        zero_ours = {f: bool(np.all(ours[f][hit] == 0)) for f in names}
        if _has(flags, F.dNGdUV) or _has(flags, F.dNSdUV):
            # a plane's dn is zero (up to rounding) where the sphere's is not: not compared
            del zero_sphere["dn_du"], zero_sphere["dn_dv"], zero_ours["dn_du"], zero_ours["dn_dv"]
        assert zero_ours == zero_sphere, f"{name}: ours {zero_ours}, sphere {zero_sphere}"


# ---- 3. Curved truth: the parabolic cylinder z = x² ----------------------------------------

def _cylinder_rays(rng, n):
    """Rays from above the surface (inside the convex epigraph z > x²) to a random point of
    the patch: by convexity that point is the first hit, at ``t = s`` (``|d| = 1``)."""
    u, v = rng.uniform(0.02, 0.98, n), rng.uniform(0.02, 0.98, n)
    x = -1 + 2 * u
    S = np.c_[x, -1 + 2 * v, x * x]
    s = rng.uniform(0.5, 3.0, n)
    d = np.empty((n, 3))
    todo = np.ones(n, bool)
    while todo.any():  # redraw the directions whose origin is not above the surface
        k = int(todo.sum())
        dd = np.c_[rng.normal(0, 0.5, (k, 2)), -np.ones(k)]
        dd /= np.linalg.norm(dd, axis=1)[:, None]
        oo = S[todo] - s[todo, None] * dd
        ok = oo[:, 2] > oo[:, 0] ** 2 + 0.05
        idx = np.flatnonzero(todo)[ok]
        d[idx], todo[idx] = dd[ok], False
    return S - s[:, None] * d, d, s, u, v, x


def _rigid():
    """Rotation, uniform scale and translation: the closed forms carry over (``p, dp`` map by
    the matrix, the unit ``n`` and ``dn`` by the rotation alone)."""
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    return (mi.ScalarTransform4f().translate([0.3, -0.7, 1.2])
            .rotate(axis.tolist(), 37.0).scale(1.5))


@pytest.mark.parametrize("case", ["plain", "flipped", "rigid_flipped"])
def test04_parabolic_cylinder_derivatives(variant_llvm_ad_rgb, case):
    rng = np.random.default_rng(4)
    n = 1000
    o, d, s, u, v, x = _cylinder_rays(rng, n)
    extra = {"flip_normals": "flipped" in case}
    M = np.eye(4)
    if "rigid" in case:
        extra["to_world"] = _rigid()
        M = np.array(_rigid().matrix, dtype=np.float64)
    A, T = M[:3, :3], M[:3, 3]
    R = A / np.cbrt(np.linalg.det(A))  # the rotation
    bz = _bezier(_cylinder_patch(), **extra)
    ray = _ray(o @ A.T + T, d @ A.T)
    pi = bz.ray_intersect_preliminary(ray)
    dr.eval(pi)
    out = {}
    for name, flags in (("G", F.All | F.dNGdUV), ("S", F.All | F.dNSdUV),
                        ("both", F.All | F.dNGdUV | F.dNSdUV)):
        out[name] = _si_arrays(bz.compute_surface_interaction(ray, pi, flags))
        dr.eval(out[name])
    sign = -1.0 if extra["flip_normals"] else 1.0
    f = 1.0 / np.sqrt(1 + 4 * x * x)
    zeros = np.zeros(n)
    truth = {  # object space
        "p": np.c_[x, -1 + 2 * v, x * x],
        "dp_du": np.c_[np.full(n, 2.0), zeros, 4 * x],
        "dp_dv": np.c_[zeros, np.full(n, 2.0), zeros],
        "n": sign * np.c_[-2 * x * f, zeros, f],
        # d/dx of (-2x, 0, 1)/sqrt(1+4x²) = (-2, 0, -4x) / (1+4x²)^{3/2}; dx/du = 2.
        "dn_du": sign * 2 * np.c_[-2 * f ** 3, zeros, -4 * x * f ** 3],
        "dn_dv": np.zeros((n, 3)),
    }
    truth["sh_s"] = truth["dp_du"] / np.linalg.norm(truth["dp_du"], axis=1)[:, None]
    truth["sh_t"] = np.cross(truth["n"], truth["sh_s"])  # dp_du ⟂ n: Gram-Schmidt keeps it
    truth["p"] = truth["p"] @ A.T + T
    for k in ("dp_du", "dp_dv"):
        truth[k] = truth[k] @ A.T
    for k in ("n", "dn_du", "dn_dv", "sh_s", "sh_t"):
        truth[k] = truth[k] @ R.T
    truth["sh_n"], truth["t"], truth["uv"] = truth["n"], s, np.c_[u, v]
    for name, rec in out.items():
        got = {k: _np(val, n) for k, val in rec.items()}
        assert got["valid"].all() and not got["shape_null"].any()
        _close(got["t"], truth["t"], f"{name}: t", rtol=RTOL_T, atol=0)
        for k in ("p", "uv", "dp_du", "dp_dv", "n", "dn_du", "dn_dv", "sh_n", "sh_s", "sh_t"):
            _close(got[k], truth[k], f"{case}/{name}: {k}")


# ---- 4. ray_test -----------------------------------------------------------------------------

@pytest.mark.parametrize("config", CONFIGS)
def test05_ray_test_agrees(variant_llvm_ad_rgb, config):
    r = _records(config)
    assert np.array_equal(r["test/bezier"]["hit"], r["pi/bezier"]["valid"])
    assert np.array_equal(r["test/rectangle"]["hit"], r["pi/rectangle"]["valid"])


@pytest.mark.parametrize("config", ["plain", "to_world_flipped"])
def test06_maxt_just_below_the_hit(variant_llvm_ad_rgb, config):
    """The hits of test01, again with ``maxt`` a hair (1e-4 relative) below and above ``t``.
    (Called as in :func:`_records`, so that the kernels compiled there are reused.)"""
    r = _records(config)
    hit = r["pi/bezier"]["valid"]
    ray, *_ = _rays(config)  # the same rays (same seed)
    idx = np.flatnonzero(hit)
    o, d = _np(ray.o, hit.size)[idx], _np(ray.d, hit.size)[idx]
    t = r["t_plane"][hit]
    k = idx.size
    ray = _ray(np.r_[o, o], np.r_[d, d], np.r_[t * (1 - 1e-4), t * (1 + 1e-4)], np.zeros(2 * k))
    on = mi.Bool(np.ones(2 * k, bool))
    bz = r["bezier"]
    rc = mi.load_dict({"type": "rectangle", **_extra(config)})
    got = {"preliminary": _pi_arrays(bz.ray_intersect_preliminary(ray, 0, on)),
           "ray_test": {"hit": bz.ray_test(ray, on)},
           "ray_intersect": _si_arrays(bz.ray_intersect(ray, F.All, on & on)),
           "rectangle": {"hit": rc.ray_test(ray, on)}}
    for what, x in got.items():
        dr.eval(x)  # the whole record: the same kernel as in _records
        x = _np(x["valid" if "valid" in x else "hit"], 2 * k)
        below, above = x[:k], x[k:]
        assert not below.any(), f"{what}: {below.sum()} of {k} rays hit past maxt"
        assert above.all(), f"{what}: {(~above).sum()} of {k} rays miss before maxt"


# ---- DetachShape -------------------------------------------------------------------------

def test07_detach_shape(variant_llvm_ad_rgb):
    """``DetachShape`` (in ``AllNonDifferentiable``): no field carries a gradient to the
    shape's ``control_points``; with ``All`` the geometry does. (Mitsuba's own shapes are no
    clean truth here: called directly with another grad-enabled shape about, the sphere's
    ``DetachShape`` record kept gradients in ``t``, ``n`` and ``dp_du`` in this Dr.Jit.)"""
    bz = _bezier(_flat_patch())
    ray = _ray(np.array([[0.2, 0.3, 2.0]]), np.array([[0.0, 0.0, -1.0]]))
    params = mi.traverse(bz)
    dr.enable_grad(params["control_points"])
    params.update()
    flags = F.All | F.dNGdUV
    si = bz.ray_intersect(ray, flags)
    assert np.ravel(si.is_valid()).all()
    for f in ("p", "n", "dp_du", "dp_dv", "dn_du", "wi"):
        assert dr.grad_enabled(getattr(si, f)), f"All: {f} should follow control_points"
    si = bz.ray_intersect(ray, flags | F.DetachShape)
    for f in ("t", "p", "n", "uv", "dp_du", "dp_dv", "dn_du", "dn_dv", "wi", "sh_frame"):
        assert not dr.grad_enabled(getattr(si, f)), f"DetachShape: {f} has a gradient"
