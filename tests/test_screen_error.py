"""Tessellation with the error bounded in pixels (``mesh/screen.py``).

Truths: a pinhole and an orthographic projection written here in float64 numpy (a camera as
origin and three axes, the focal length from the field of view), the float64 Bernstein
evaluation of ``tests/reference.py``, and Mitsuba's own perspective sensor (the rays it
generates for film positions).
"""

import math

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (before any mi.set_variant)
import mitsuba as mi
from mi_bezier import models, tessellate
from mi_bezier.mesh.screen import ScreenErrorBound, focal_length
from reference import evaluate as surface

WIDTH, HEIGHT = 320, 240


def look_at(origin, target, up):
    """Camera-to-world matrix: the camera at ``origin`` looks along +z towards ``target``."""
    origin, target, up = (np.asarray(a, np.float64) for a in (origin, target, up))
    forward = (target - origin) / np.linalg.norm(target - origin)
    left = np.cross(up, forward)
    left /= np.linalg.norm(left)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = left, np.cross(forward, left), forward, origin
    return M


class Pinhole:
    """Film positions in pixels (relative to the film centre) and depths, in float64."""

    def __init__(self, M, focal=None, pixels_per_unit=None):
        self.origin, self.axes = M[:3, 3], M[:3, :3]
        self.focal, self.pixels_per_unit = focal, pixels_per_unit

    def __call__(self, X):
        local = (X - self.origin) @ self.axes            # coordinates along the three axes
        z = local[:, 2]
        if self.pixels_per_unit is not None:
            return self.pixels_per_unit * local[:, :2], z
        return self.focal * local[:, :2] / z[:, None], z

    def on_film(self, X, near):
        xy, z = self(X)
        return (z >= near) & (np.abs(xy[:, 0]) <= WIDTH / 2) & (np.abs(xy[:, 1]) <= HEIGHT / 2)


def triangle_samples(mesh, cp, rng, per_triangle=4):
    """Triangle points (lattice of order 3 and random barycentrics) and the surface points
    of the same (u, v)."""
    lattice = np.array([(i, j, 3 - i - j) for i in range(4) for j in range(4 - i)]) / 3.0
    random = rng.dirichlet([1.0, 1.0, 1.0], size=(mesh.faces.shape[0], per_triangle))
    bary = np.concatenate([np.broadcast_to(lattice, (mesh.faces.shape[0],) + lattice.shape),
                           random], axis=1)
    tri = mesh.faces.astype(np.int64)
    T = np.einsum("fkt,ftc->fkc", bary, mesh.positions[tri].astype(np.float64)).reshape(-1, 3)
    uv = np.einsum("fkt,ftc->fkc", bary, mesh.texcoords[tri].astype(np.float64)).reshape(-1, 2)
    patch = np.repeat(mesh.face_patch_index, bary.shape[1])
    S, _, _ = surface(cp[patch], uv[:, 0], uv[:, 1])
    return T, S, patch


def film_deviation(mesh, cp, project, near_clip, seed):
    """Which sampled triangle points (or their surface points) land on the film, and their
    projected distance from the surface point of the same ``(u, v)`` there, in pixels."""
    T, S, _ = triangle_samples(mesh, cp, np.random.default_rng(seed))
    seen = project.on_film(S, near_clip) | project.on_film(T, near_clip)
    (a, _), (b, _) = project(T), project(S)
    return seen, np.linalg.norm(a - b, axis=1)[seen]


def scene_of_tori():
    """Tori along a line receding from the camera, some beside the frustum, one behind the
    camera (16 patches each)."""
    torus = models.torus()
    offsets = [(0, 4, 0), (1.5, 9, 0.5), (-3, 16, 0), (5, 28, 1), (0, 60, 0),
               (-14, 10, 0), (0, -6, 0)]       # the last two: off screen, behind
    cp = np.concatenate([torus + np.array(o, np.float64) for o in offsets])
    return cp, len(offsets)


@pytest.mark.parametrize("pixels", [0.5, 2.0])
def test01_perspective_pixel_bound(pixels):
    cp, _ = scene_of_tori()
    M = look_at([0, -1, 1.2], [0, 20, 0], [0, 0, 1])
    fov = 50.0
    focal = 0.5 * WIDTH / math.tan(math.radians(fov) / 2)      # fov along x
    screen = ScreenErrorBound.perspective(M, fov, WIDTH, HEIGHT, pixels, world_floor=0.05)
    mesh = tessellate(cp, screen=screen)
    seen, deviation = film_deviation(mesh, cp, Pinhole(M, focal=focal), screen.near_clip, 1)
    print(f"P = {pixels}: {mesh.faces.shape[0]} triangles, {seen.sum()} of {seen.size} samples "
          f"on the film, largest deviation {deviation.max():.3f} px")
    assert seen.sum() > 10000 and (~seen).sum() > 1000      # partly off screen
    assert deviation.max() <= pixels * (1 + 1e-9)
    assert deviation.max() >= 0.2 * pixels                 # the bound is not vacuous


def test02_orthographic_pixel_bound():
    cp = models.grid_of(models.torus(), 9)                  # 3 x 3 tori, about 8 x 8 units
    M = look_at([1.0, -6.0, 5.0], [1.0, 0.5, 0.0], [0, 0, 1])
    scale = 60.0                                            # pixels per world unit
    screen = ScreenErrorBound.orthographic(M, scale, WIDTH, HEIGHT, 0.5, world_floor=0.02)
    mesh = tessellate(cp, screen=screen)
    seen, deviation = film_deviation(mesh, cp, Pinhole(M, pixels_per_unit=scale),
                                     screen.near_clip, 2)
    print(f"{mesh.faces.shape[0]} triangles, {seen.mean():.2f} of the samples on the film, "
          f"largest deviation {deviation.max():.3f} px")
    assert seen.mean() > 0.3 and seen.mean() < 0.9
    assert deviation.max() <= 0.5 * (1 + 1e-9)
    assert deviation.max() >= 0.1


def test03_off_screen_parts_use_the_world_floor():
    cp, count = scene_of_tori()
    M = look_at([0, -1, 1.2], [0, 20, 0], [0, 0, 1])
    floor = 0.01
    screen = ScreenErrorBound.perspective(M, 50.0, WIDTH, HEIGHT, 1.0, world_floor=floor)
    mesh = tessellate(cp, screen=screen)
    T, S, patch = triangle_samples(mesh, cp, np.random.default_rng(3))
    unseen = patch >= 16 * (count - 2)                      # the torus beside, the one behind
    error = np.linalg.norm(T - S, axis=1)[unseen]
    diag = np.linalg.norm(np.ptp(cp.reshape(-1, 3), axis=0))
    assert error.max() <= floor + 1e-6 * diag
    assert error.max() >= 0.2 * floor
    # Wholly off screen, they are tessellated as with a world tolerance of world_floor.
    alone = tessellate(cp[16 * (count - 2):], floor)
    assert np.sum(mesh.face_patch_index >= 16 * (count - 2)) == alone.faces.shape[0]


def test04_far_objects_get_fewer_triangles():
    torus = models.torus()
    distances = [4.0, 8.0, 16.0, 32.0]
    cp = np.concatenate([torus + np.array([0.0, d, 0.0]) for d in distances])
    M = look_at([0, 0, 3.0], [0, 10, 0], [0, 0, 1])
    screen = ScreenErrorBound.perspective(M, 60.0, WIDTH, HEIGHT, 0.5, world_floor=1e-3)
    mesh = tessellate(cp, screen=screen)
    counts = np.bincount(mesh.face_patch_index // 16, minlength=len(distances))
    print("triangles per torus, near to far:", counts)
    assert np.all(counts[1:] < counts[:-1])
    assert counts[-1] * 8 < counts[0]     # the tolerance grows about with the distance squared


def test05_focal_length_matches_mitsuba(variant_llvm_ad_rgb):
    M = look_at([0.3, -2.0, 0.7], [0.1, 1.0, 0.2], [0, 0, 1])
    for fov_axis in ("x", "y", "diagonal"):
        sensor = mi.load_dict({
            "type": "perspective", "fov": 35.0, "fov_axis": fov_axis,
            "to_world": mi.ScalarTransform4f(M.tolist()),
            "film": {"type": "hdrfilm", "width": WIDTH, "height": HEIGHT}})
        screen = ScreenErrorBound.perspective(M, 35.0, WIDTH, HEIGHT, 1.0, 1e-3,
                                              fov_axis=fov_axis)
        assert screen.scale == pytest.approx(focal_length(35.0, WIDTH, HEIGHT, fov_axis))
        # Rays through known film positions land there under the bound's projection.
        film = np.array([[0.5, 0.5], [0.1, 0.2], [0.9, 0.7], [0.0, 1.0]])
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(*film.T.astype(np.float32)),
                                   mi.Point2f(0.5, 0.5))
        points = np.array(ray.o).T + 5.0 * np.array(ray.d).T
        xy, z = screen.project(points)
        expected = (film - 0.5) * [WIDTH, HEIGHT]
        np.testing.assert_allclose(np.abs(xy), np.abs(expected), atol=1e-3 * WIDTH)
        assert np.all(z > 0)


def test06_bad_cameras():
    M = np.eye(4)
    with pytest.raises(ValueError, match="rigid"):
        ScreenErrorBound.perspective(np.diag([2.0, 2.0, 2.0, 1.0]), 40, 64, 64, 1.0, 1e-3)
    with pytest.raises(ValueError, match="kind"):
        ScreenErrorBound(M, "fisheye", 100.0, 64, 64, 1.0, 1e-3)
    with pytest.raises(ValueError, match="pixels"):
        ScreenErrorBound.perspective(M, 40, 64, 64, 0.0, 1e-3)
    with pytest.raises(ValueError, match="fov"):
        ScreenErrorBound.perspective(M, 180, 64, 64, 1.0, 1e-3)
    with pytest.raises(ValueError, match="near_clip"):
        ScreenErrorBound.perspective(M, 40, 64, 64, 1.0, 1e-3, near_clip=0.0)
