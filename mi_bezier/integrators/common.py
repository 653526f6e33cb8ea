"""What the exact integrators share: a scene's geometry with Bézier shapes intersected exactly.

Mitsuba 3.9.1 sends ``scene.ray_intersect`` to Embree with the triangles of every shape, the
``bezier`` shapes' tessellations included. The exact integrators instead intersect each
``bezier`` shape with its own exact routine and everything else with a second scene that holds
only the other shapes, and keep the nearer hit; so a Bézier shape is never hit twice and its
triangles are never seen.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

#: Shadow rays towards points sampled on a Bézier emitter stop this many times its
#: ``max_error`` short of the point: the sample lies on the triangles, within ``max_error`` of
#: the exact surface, which must not occlude its own emission.
EMITTER_OFFSET_FACTOR = 4.0


def is_bezier(shape) -> bool:
    """Whether ``shape`` is a ``bezier`` shape (it carries its patches)."""
    return hasattr(shape, "control_points_world") and hasattr(shape, "exact_intersector")


class ExactGeometry:
    """The surfaces of a scene, with every ``bezier`` shape intersected exactly.

    Args:
        scene: the ``mi.Scene`` to render.
    """

    #: The geometries of the most recently rendered scenes (``mi.Scene`` takes no weak
    #: references, so the cache is bounded instead: it keeps these scenes alive).
    _recent = []
    CACHE_SIZE = 2

    @classmethod
    def of(cls, scene) -> "ExactGeometry":
        """The exact geometry of ``scene``, cached for the last :data:`CACHE_SIZE` scenes."""
        for entry in cls._recent:
            if entry.scene is scene:
                return entry
        entry = cls(scene)
        cls._recent = [entry] + cls._recent[:cls.CACHE_SIZE - 1]
        return entry

    def __init__(self, scene):
        self.scene = scene
        self.beziers = [s for s in scene.shapes() if is_bezier(s)]
        others = [s for s in scene.shapes() if not is_bezier(s)]
        self.others = mi.load_dict({"type": "scene",
                                    **{f"shape_{k}": s for k, s in enumerate(others)}})
        self.has_others = len(others) > 0
        #: (emitter, offset) of the area emitters that sit on Bézier shapes.
        self.bezier_emitters = [(s.emitter(), EMITTER_OFFSET_FACTOR * s.tessellation.max_error)
                                for s in self.beziers if s.emitter() is not None]
        for shape in self.beziers:
            shape.exact_intersector().prepare()  # build and upload before any tracing

    def ray_intersect(self, ray, active=True):
        """Nearest surface interaction along ``ray`` (``mi.SurfaceInteraction3f``)."""
        active = mi.Bool(active)
        si = self.others.ray_intersect(ray, mi.RayFlags.All, False, active)
        for shape in self.beziers:
            ray_b = mi.Ray3f(ray)
            ray_b.maxt = dr.minimum(ray.maxt, si.t)
            si_b = shape.ray_intersect(ray_b, mi.RayFlags.All, active)
            si = dr.select(si_b.is_valid() & (si_b.t < si.t), si_b, si)
        return si

    def ray_test(self, ray, active=True):
        """Whether anything blocks ``ray`` before ``ray.maxt``."""
        active = mi.Bool(active)
        hit = self.others.ray_test(ray, active)
        for shape in self.beziers:
            hit |= shape.ray_test(ray, active & ~hit)
        return hit

    def shadow_ray(self, si, ds):
        """The visibility ray from ``si`` to the emitter sample ``ds``."""
        ray = si.spawn_ray_to(ds.p)
        offset = mi.Float(0.0)
        for emitter, length in self.bezier_emitters:
            offset = dr.select(ds.emitter == mi.EmitterPtr(emitter), length, offset)
        ray.maxt = dr.maximum(ray.maxt - offset, 0.0)
        return ray


def mis_weight(pdf_a, pdf_b):
    """Balance heuristic of ``pdf_a`` against ``pdf_b`` (0 where both vanish)."""
    a2 = dr.square(pdf_a)
    return dr.detach(dr.select(pdf_a > 0, a2 / (a2 + dr.square(pdf_b)), 0))


def make_class(name, holder, base):
    """A subclass of the variant's ``base`` with the methods of ``holder``.

    nanobind types take a single base, so the methods are copied rather than mixed in; they
    call ``base`` explicitly instead of ``super()``.
    """
    members = {k: v for k, v in vars(holder).items() if k not in ("__dict__", "__weakref__")}
    return type(name, (base,), members)
