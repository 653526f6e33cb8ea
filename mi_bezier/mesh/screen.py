"""Tessellation tolerances in pixels: each sub-patch's allowed world error from a camera.

A :class:`ScreenErrorBound` describes a pinhole (perspective) or orthographic camera in plain
numpy and turns a number of pixels ``P`` into a world-space tolerance per sub-patch, from the
sub-patch's bounding box. The mesh is then certified on the film: for every triangle point
``T`` and the surface point ``S`` of the same ``(u, v)``, with ``S`` or ``T`` visible, the
projections are at most ``P`` pixels apart. Off screen (outside the view frustum, behind the
near plane or the camera) a world tolerance ``world_floor`` applies instead, so that shadows
and reflections of unseen parts stay right.

Derivation (perspective). In camera space (``z`` forward) the film position of ``X`` is
``π(X) = f (x / z, y / z)`` with ``f`` the focal length in pixels. Its Jacobian
``(f / z) [[1, 0, -x/z], [0, 1, -y/z]]`` has the singular values ``f / z`` and
``f |X| / z²``, so ``|dπ| <= f |X| / z² |dX|``, off axis included (the ``1 / cos`` stretch
towards the film's corners is the factor ``|X| / z``). The leaf test certifies
``|T - S| <= e``, where ``e`` is the leaf's error bound plus the float32 rounding of the
vertices (``2⁻²⁴`` of their magnitude); the segment from ``S`` to ``T`` then lies in the
sub-patch's bounding box grown by ``e``, where ``|X| <= d_max`` (the box's farthest corner)
and ``z >= z_min`` (its nearest depth). When ``S`` or ``T`` is visible (``z >= near``), also
``z >= near - e`` on the segment. Hence

    |π(T) - π(S)| <= e · f · d_max / z_lo²,   z_lo = max(z_min, near - e) > 0,

and a sub-patch whose grown box meets the frustum is accepted when that is at most ``P``.
Orthographic: ``π(X) = s (x, y)`` with ``s`` pixels per world unit, so ``e <= P / s``.
A box that misses the frustum (tested conservatively against its planes, grown by
``margin`` pixels for the reconstruction filter) is off screen, and ``e <= world_floor``
suffices there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError

#: Unit roundoff of float32: rounding a vertex moves it by at most this times its length.
FLOAT32_ROUNDING = 2.0 ** -24

#: The sensors :class:`ScreenErrorBound` models.
KINDS = ("perspective", "orthographic")

#: Mitsuba's ``fov_axis`` values: the film extent the field of view spans.
FOV_AXES = ("x", "y", "diagonal", "smaller", "larger")


@dataclass(frozen=True)
class ScreenErrorBound:
    """A camera and a deviation in pixels, giving each sub-patch its world tolerance.

    Args:
        camera_to_world: ``(4, 4)`` rigid transform (rotation, possibly a reflection, and
            translation) from camera space, where the camera looks along ``+z``, to world.
        kind: ``"perspective"`` or ``"orthographic"``.
        scale: perspective: focal length in pixels, ``(width / 2) / tan(x_fov / 2)``;
            orthographic: pixels per world unit.
        width, height: film size in pixels.
        pixels: the largest deviation on the film, in pixels (``P``).
        world_floor: world-space tolerance off screen.
        near_clip: distance of the near plane (nothing nearer is seen).
        far_clip: distance of the far plane.
        margin: pixels around the film that count as on screen (the reconstruction filter
            reaches that far; Mitsuba's default Gaussian has a radius of 2 pixels).

    Raises:
        ValueError: for a non-rigid transform, an unknown ``kind`` or non-positive sizes.
    """

    camera_to_world: np.ndarray
    kind: str
    scale: float
    width: int
    height: int
    pixels: float
    world_floor: float
    near_clip: float = 1e-2
    far_clip: float = math.inf
    margin: float = 2.0

    def __post_init__(self):
        M = np.array(self.camera_to_world, dtype=np.float64)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise InputError(f"camera_to_world must be a finite 4x4 matrix, got shape {M.shape}")
        R = M[:3, :3]
        if not (np.allclose(M[3], [0, 0, 0, 1]) and np.allclose(R.T @ R, np.eye(3), atol=1e-6)):
            raise InputError("camera_to_world must be rigid (rotation and translation): "
                             "give the scale of an orthographic camera as pixels per unit")
        if self.kind not in KINDS:
            raise InputError(f"kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("scale", "width", "height", "pixels", "world_floor"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise InputError(f"{name} must be a positive number, got {value}")
        if not (self.near_clip >= 0 and self.far_clip > self.near_clip and self.margin >= 0):
            raise InputError("need 0 <= near_clip < far_clip and margin >= 0, got "
                             f"{self.near_clip}, {self.far_clip}, {self.margin}")
        if self.kind == "perspective" and not self.near_clip > 0:
            raise InputError("a perspective camera needs near_clip > 0")
        object.__setattr__(self, "camera_to_world", M)

    @classmethod
    def perspective(cls, camera_to_world, fov, width, height, pixels, world_floor,
                    fov_axis="x", **kwargs) -> "ScreenErrorBound":
        """A pinhole camera from Mitsuba's ``perspective`` parameters.

        Args:
            camera_to_world: as for the class.
            fov: field of view in degrees, along ``fov_axis``.
            width, height: film size in pixels.
            pixels, world_floor: as for the class.
            fov_axis: one of :data:`FOV_AXES`.
            **kwargs: ``near_clip``, ``far_clip``, ``margin``.
        """
        return cls(camera_to_world, "perspective", focal_length(fov, width, height, fov_axis),
                   width, height, pixels, world_floor, **kwargs)

    @classmethod
    def orthographic(cls, camera_to_world, pixels_per_unit, width, height, pixels,
                     world_floor, **kwargs) -> "ScreenErrorBound":
        """An orthographic camera: ``pixels_per_unit`` film pixels per world unit."""
        return cls(camera_to_world, "orthographic", pixels_per_unit, width, height, pixels,
                   world_floor, **kwargs)

    @property
    def origin(self) -> np.ndarray:
        """The camera's position (the projection centre of a perspective camera)."""
        return self.camera_to_world[:3, 3]

    def _planes(self):
        """``(5 or 6, 3)`` world normals ``n`` and offsets ``d`` of the frustum's half spaces
        ``n · (x - origin) <= d``."""
        R = self.camera_to_world[:3, :3]
        ax = (0.5 * self.width + self.margin) / self.scale
        ay = (0.5 * self.height + self.margin) / self.scale
        if self.kind == "perspective":   # |x| <= ax z, |y| <= ay z
            normals = [(1, 0, -ax), (-1, 0, -ax), (0, 1, -ay), (0, -1, -ay)]
            offsets = [0.0, 0.0, 0.0, 0.0]
        else:                            # |x| <= ax, |y| <= ay
            normals = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]
            offsets = [ax, ax, ay, ay]
        normals.append((0, 0, -1))       # z >= near
        offsets.append(-self.near_clip)
        if math.isfinite(self.far_clip):
            normals.append((0, 0, 1))
            offsets.append(self.far_clip)
        return np.asarray(normals, np.float64) @ R.T, np.asarray(offsets, np.float64)

    def visible(self, lo, hi) -> np.ndarray:
        """Whether boxes ``[lo, hi]`` (``(K, 3)`` world) may meet the view frustum (a box that
        lies outside one of its planes does not)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        mid, half = 0.5 * (lo + hi) - self.origin, 0.5 * (hi - lo)
        normals, offsets = self._planes()
        lowest = mid @ normals.T - half @ np.abs(normals).T      # (K, planes)
        return np.all(lowest <= offsets, axis=1)

    def allowed_error(self, lo, hi, expand=0.0) -> np.ndarray:
        """The world tolerance of each box ``[lo, hi]`` grown by ``expand`` on every side.

        Returns:
            ``(K,)``: on screen, the largest ``e`` with ``e f d_max / z_lo² <= P`` for
            ``e = expand`` (perspective; ``P / s`` orthographic); off screen, ``world_floor``.
            A perspective box that reaches the camera's plane with ``expand >= near_clip``
            gets 0.
        """
        allowed, on_screen = self._tolerance(lo, hi, expand)
        return np.where(on_screen, allowed, self.world_floor)

    def _tolerance(self, lo, hi, expand):
        """The film-derived tolerance of the grown boxes, and whether they are on screen."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        expand = np.broadcast_to(np.asarray(expand, np.float64), lo.shape[:1])
        lo, hi = lo - expand[:, None], hi + expand[:, None]
        on_screen = self.visible(lo, hi)
        if self.kind == "orthographic":
            allowed = np.full(lo.shape[0], self.pixels / self.scale)
        else:
            R = self.camera_to_world[:3, :3]
            forward = R[:, 2]
            mid, half = 0.5 * (lo + hi) - self.origin, 0.5 * (hi - lo)
            z_min = mid @ forward - half @ np.abs(forward)
            z_lo = np.maximum(z_min, self.near_clip - expand)
            far = np.maximum(np.abs(lo - self.origin), np.abs(hi - self.origin))
            d_max = np.sqrt(np.sum(far * far, axis=1))
            with np.errstate(divide="ignore", invalid="ignore"):
                allowed = np.where(z_lo > 0, self.pixels * z_lo * z_lo
                                   / (self.scale * np.maximum(d_max, z_lo)), 0.0)
        return allowed, on_screen

    def accepts(self, lo, hi, error) -> np.ndarray:
        """The leaf test: sub-patches with boxes ``[lo, hi]`` and error bounds ``error``
        (``(K,)``, world units) that meet their tolerance.

        On screen the float32 rounding of the vertices is added to ``error`` (the film bound
        is then certified for the mesh as stored); off screen ``error <= world_floor``.
        """
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        error = np.asarray(error, np.float64)
        size = np.sqrt(np.sum(np.maximum(np.abs(lo), np.abs(hi)) ** 2, axis=1))
        e = error + FLOAT32_ROUNDING * size + 2.0 ** -149
        allowed, on_screen = self._tolerance(lo, hi, e)
        return np.where(on_screen, e <= allowed, error <= self.world_floor)

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Film positions in pixels (from the film's centre) and camera depths of world
        points ``(K, 3)``."""
        M = self.camera_to_world
        local = (np.asarray(points, np.float64) - M[:3, 3]) @ M[:3, :3]
        z = local[:, 2]
        if self.kind == "orthographic":
            return self.scale * local[:, :2], z
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.scale * local[:, :2] / z[:, None], z


def focal_length(fov, width, height, fov_axis="x") -> float:
    """Focal length in pixels of a pinhole camera, Mitsuba's way: ``fov`` degrees span the
    film's width (``"x"``), height (``"y"``), diagonal, smaller or larger side."""
    if fov_axis not in FOV_AXES:
        raise InputError(f"fov_axis must be one of {FOV_AXES}, got {fov_axis!r}")
    if not 0.0 < fov < 180.0:
        raise InputError(f"fov must be in (0, 180) degrees, got {fov}")
    extent = {"x": width, "y": height, "diagonal": math.hypot(width, height),
              "smaller": min(width, height), "larger": max(width, height)}[fov_axis]
    return 0.5 * extent / math.tan(math.radians(fov) / 2.0)


__all__ = ["FLOAT32_ROUNDING", "FOV_AXES", "KINDS", "ScreenErrorBound", "focal_length"]
