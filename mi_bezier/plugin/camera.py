"""Tessellation tolerances in pixels for a scene's camera: the Mitsuba side of
:class:`~mi_bezier.mesh.screen.ScreenErrorBound`.

:func:`screen_error_bound` reads a Mitsuba sensor (``perspective``, ``thinlens``,
``orthographic``) into the plain description the tessellation uses; :func:`tessellate_for_sensor`
re-tessellates every ``bezier`` shape of a loaded scene so that its triangles deviate from the
surface by at most a given number of pixels on that sensor's film.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import mitsuba as mi

from ..core.errors import InputError
from ..mesh.screen import ScreenErrorBound
from .shape import is_bezier


def screen_error_bound(sensor, pixels: float, world_floor: float) -> ScreenErrorBound:
    """The pixel bound of ``sensor`` at time 0.

    Args:
        sensor: a loaded ``mi.Sensor``: ``perspective`` or ``thinlens`` (modelled as a pinhole
            at the lens centre: defocus blurs more than the bound allows anyway) or
            ``orthographic``.
        pixels: the largest deviation on the film, in pixels.
        world_floor: the world-space tolerance of everything off screen.

    Raises:
        ValueError: for another kind of sensor.
    """
    params = mi.traverse(sensor)
    film = sensor.film()
    width, height = (int(x) for x in film.size())
    # The reconstruction filter reaches that far beyond the film's edge; a principal point
    # offset shifts the frustum (a larger margin covers it: more of the scene counts as seen).
    margin = float(film.rfilter().radius())
    matrix = _matrix(sensor.world_transform())
    name = _plugin_name(sensor)
    perspective, orthographic = "x_fov" in params, name.startswith("Orthographic")
    if not (perspective or orthographic):
        raise InputError(f"a pixel tolerance needs a perspective, thinlens or orthographic "
                         f"sensor, not {name or type(sensor).__name__}")
    common = dict(near_clip=float(sensor.near_clip()), far_clip=float(sensor.far_clip()),
                  margin=margin)
    if perspective:
        for axis, extent in (("x", width), ("y", height)):
            key = f"principal_point_offset_{axis}"
            if key in params:
                common["margin"] += abs(float(_scalar(params[key]))) * extent
        return ScreenErrorBound.perspective(matrix, float(_scalar(params["x_fov"])), width,
                                            height, pixels, world_floor, fov_axis="x",
                                            **common)
    # Orthographic: camera space [-1, 1] (x) spans the film's width, [-1/aspect, 1/aspect]
    # (y) its height, so width / 2 pixels per camera unit in either direction; a scale that
    # differs between x and y is modelled by the larger magnification (conservative along
    # the other axis).
    scales = np.linalg.norm(matrix[:3, :2], axis=0)
    rigid = matrix.copy()
    rigid[:3, :3] = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=0)
    return ScreenErrorBound.orthographic(rigid, 0.5 * width / float(scales.min()), width,
                                         height, pixels, world_floor, **common)


def tessellate_for_sensor(scene, pixels: float, sensor=0, world_floor: float | None = None):
    """Re-tessellate every ``bezier`` shape of ``scene`` for at most ``pixels`` pixels of
    deviation on ``sensor``'s film (certified: see :mod:`mi_bezier.mesh.screen`).

    Each shape keeps its control points, material and gradients; its triangles are replaced
    (new vertex and face counts) and the scene's acceleration structure is rebuilt. Parts off
    screen (outside the view frustum, behind the camera) get ``world_floor``, so that shadows
    and reflections of unseen parts stay right.

    Args:
        scene: a loaded ``mi.Scene``.
        pixels: the deviation in pixels (e.g. 0.5).
        sensor: the sensor or its index in ``scene.sensors()``.
        world_floor: the world tolerance off screen; default each shape's own ``max_error``
            (the world tolerance it was loaded with).

    Returns:
        ``{shape id: (triangles before, triangles after)}``.
    """
    if not pixels > 0.0:
        raise InputError(f"pixels must be positive, got {pixels}")
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    counts = {}
    bound = None
    for k, shape in enumerate(s for s in scene.shapes() if is_bezier(s)):
        floor = shape.world_max_error if world_floor is None else world_floor
        bound = screen_error_bound(sensor, pixels, floor) if bound is None \
            else dataclasses.replace(bound, world_floor=floor)
        before = shape.tessellation.faces.shape[0]
        shape.retessellate(screen=bound)
        counts[shape.id() or f"bezier_{k}"] = (before, shape.tessellation.faces.shape[0])
    scene.parameters_changed([])  # the shapes are dirty: the scene rebuilds its accel
    return counts


def _matrix(transform) -> np.ndarray:
    m = np.array(transform.matrix, dtype=np.float64)
    return m.reshape(4, 4) if m.size == 16 else m[..., 0].reshape(4, 4)


def _scalar(value):
    array = np.array(value, dtype=np.float64).reshape(-1)
    return array[0]


def _plugin_name(obj) -> str:
    text = str(obj)
    return text.split("[", 1)[0].strip()


__all__ = ["screen_error_bound", "tessellate_for_sensor"]
