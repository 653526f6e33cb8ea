"""The exact backend: subdivision + Newton ray × patch intersection.

:mod:`~mi_bezier.exact.build` lays the patches out in a box tree (numpy, the top level by
:mod:`~mi_bezier.exact.top_tree`), :mod:`~mi_bezier.exact.kernel` traverses it in one Dr.Jit
loop (rays in random order first sorted by :mod:`~mi_bezier.exact.ray_order`); both take the
formats of its buffers from :mod:`~mi_bezier.exact.layout`, and
:class:`~mi_bezier.exact.intersector.ExactIntersector` ties the two together.
"""

from .intersector import ExactIntersector

__all__ = ["ExactIntersector"]
