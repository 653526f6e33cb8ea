"""The exact backend: subdivision + Newton ray × patch intersection.

:mod:`~mi_bezier.exact.build` lays the patches out in a box tree (numpy),
:mod:`~mi_bezier.exact.kernel` traverses it in one Dr.Jit loop (rays in random order first
sorted by :mod:`~mi_bezier.exact.ray_order`), and
:class:`~mi_bezier.exact.intersector.ExactIntersector` ties the two together.
"""

from .intersector import ExactIntersector

__all__ = ["ExactIntersector"]
