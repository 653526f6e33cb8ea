"""The Mitsuba glue: the ``bezier`` shape, the exact integrators, their registration.

This is the only package (with the command line) that imports Mitsuba; it builds on the
patch core (:mod:`mi_bezier.core`) and the two backends (:mod:`mi_bezier.mesh`,
:mod:`mi_bezier.exact`), never the reverse.
"""

import mitsuba as mi

from . import integrators, shape


def register(variant=None) -> None:
    """Register the ``bezier`` shape and the exact integrators in the current variant
    (nothing if no variant is set)."""
    if mi.variant() is None:
        return
    shape.register()
    integrators.register()
