"""Area emitters on Bézier shapes under ``exact_path``: sampled on the exact surface.

Truths: Lambert's closed-form irradiance of a uniformly emitting polygon, the area of a
planar patch, and an opaque cover that must block all the light."""

import numpy as np

import mi_bezier  # noqa: F401
import mitsuba as mi

from mi_bezier.plugin.integrators.emitters import GRID, cell_areas


def tensor(cp):
    return mi.TensorXf(cp.astype(np.float32).reshape(-1), shape=cp.shape)


def planar_wall():
    """The square ``x = -0.05``, ``(y, z) ∈ [0, 1]²``, facing ``+x``, with a non-uniform
    parametrization (so a sampler that ignored ``|∂S/∂u × ∂S/∂v|`` would be biased)."""
    s, t = [0.0, 0.1, 0.45, 1.0], [0.0, 0.5, 0.7, 1.0]
    cp = np.zeros((1, 4, 4, 3))
    for i in range(4):
        for j in range(4):
            cp[0, i, j] = [-0.05, s[i], t[j]]
    corners = np.array([[-0.05, 0, 0], [-0.05, 1, 0], [-0.05, 1, 1], [-0.05, 0, 1]])
    return cp, corners


def polygon_irradiance(corners, q, radiance):
    """Irradiance at ``q`` (normal ``+z``) from a uniformly emitting polygon (Lambert)."""
    total = 0.0
    for k in range(len(corners)):
        a, b = corners[k] - q, corners[(k + 1) % len(corners)] - q
        g = np.cross(a, b)
        angle = np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
        total += angle * g[2] / np.linalg.norm(g)
    return abs(total) * radiance / 2


def test01_cell_areas_sum_to_the_area():
    cp, _ = planar_wall()
    areas = cell_areas(cp)
    assert areas.shape == (1, GRID, GRID)
    assert abs(areas.sum() - 1.0) < 1e-3
    assert (areas > 0).all()


def test02_planar_emitter_matches_lambert(variant_llvm_ad_rgb):
    """A diffuse floor lit by the wall (direct light only, orthographic view from above):
    the image equals ``ρ/π · E`` from Lambert's formula, within 4σ of the noise, overall and
    per block of 4x4 pixels."""
    cp, corners = planar_wall()
    L, rho, res = 3.0, 0.6, 32
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "exact_path", "max_depth": 2},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[0.5, 0.5, 2], target=[0.5, 0.5, 0], up=[0, 1, 0])
                   @ mi.ScalarTransform4f().scale([0.5, 0.5, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}, "pixel_format": "luminance"},
                   "sampler": {"type": "independent", "sample_count": 256}},
        "floor": {"type": "rectangle",
                  "to_world": mi.ScalarTransform4f().translate([0.5, 0.5, 0]).scale(0.5),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}},
        "wall": {"type": "bezier", "control_points": tensor(cp),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": L}}}})
    image = np.array(mi.render(scene, seed=1))[..., 0]
    centres = (np.arange(res) + 0.5) / res
    # Pixel columns run along +x; the picture is symmetric in y about 0.5.
    truth = np.array([[polygon_irradiance(corners, np.array([x, y, 0.0]), L)
                       for x in centres] for y in centres]) * rho / np.pi
    residual = image - truth
    sigma = residual.std()
    assert abs(residual.mean()) < 4 * sigma / res, (residual.mean(), sigma)
    blocks = residual.reshape(res // 4, 4, res // 4, 4).mean(axis=(1, 3))
    assert np.abs(blocks).max() < 4.5 * sigma / 4, (np.abs(blocks).max(), sigma)


def dome():
    """A gentle single-patch dome over the unit square, facing ``+z``."""
    g = np.linspace(0, 1, 4)
    cp = np.zeros((1, 4, 4, 3))
    for i in range(4):
        for j in range(4):
            cp[0, i, j] = [g[i], g[j], 0.3 * (i in (1, 2)) * (j in (1, 2))]
    return cp


def test03_cover_closer_than_the_tolerance_blocks_the_light(variant_llvm_ad_rgb):
    """A coarse emitting dome (max_error 0.01) under an opaque copy of itself 0.005 higher:
    the ceiling above must stay dark. The emitter's triangles lie up to 0.009 from its
    surface, so shadow rays aimed at triangle samples (stopped 4 × that short) passed the
    cover and let 99.6 % of the light through; samples on the exact surface see the cover."""
    cp = dome()

    def render(cover):
        shapes = {"light": {"type": "bezier", "control_points": tensor(cp), "max_error": 0.01,
                            "emitter": {"type": "area", "radiance": {"type": "rgb",
                                                                      "value": 5.0}}}}
        if cover:
            shapes["cover"] = {"type": "bezier", "max_error": 0.01,
                               "control_points": tensor(cp + [0.0, 0.0, 0.005])}
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "exact_path", "max_depth": 2},
            "sensor": {"type": "perspective", "fov": 60,
                       "to_world": mi.ScalarTransform4f().look_at(
                           origin=[0.5, -1.5, 1.0], target=[0.5, 0.5, 2.0], up=[0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 16, "height": 16,
                                "pixel_format": "luminance"},
                       "sampler": {"type": "independent", "sample_count": 32}},
            "ceiling": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                        "to_world": mi.ScalarTransform4f().translate([0.5, 0.5, 2.0]).scale(3.0)
                        @ mi.ScalarTransform4f().rotate([1, 0, 0], 180)},
            **shapes})
        return np.array(mi.render(scene, seed=2)).mean()

    lit = render(False)
    assert lit > 0.01
    assert render(True) < 0.01 * lit
