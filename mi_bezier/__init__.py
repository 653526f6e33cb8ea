"""mi_bezier: bicubic Bézier patches as a first-class shape of Mitsuba 3.

``import mi_bezier`` registers the shape plugin ``bezier`` and the integrators ``exact_path``
and ``exact_aov`` in the current Mitsuba variant and in every variant set later. Refused input
raises :class:`InputError` (a ``ValueError``) naming the file, shape or patch.

Layout: :mod:`mi_bezier.core` (patch maths, patch arrays, bases, subdivision, edges), :mod:`mi_bezier.formats` (patch files: ``.bpt``, RIB, OBJ, USD),
:mod:`mi_bezier.mesh` (the certified tessellation and its export), :mod:`mi_bezier.exact` (the
exact intersection), :mod:`mi_bezier.plugin` (the Mitsuba glue), and the tools
:mod:`mi_bezier.cli` and :mod:`mi_bezier.models` (the Newell teapot, shipped in ``data/``, and
procedural models). Import it before the first ``mi.set_variant('llvm_...')`` when possible;
the package's start-up hook normally selects a working libLLVM even earlier.
"""

from . import _llvm

_llvm.configure()

import mitsuba as mi  # noqa: E402  (after the LLVM selection, which must precede drjit)

from .core.errors import InputError  # noqa: E402
from .formats.bpt import BptError, load_bpt, parse_bpt, write_bpt  # noqa: E402
from .exact import ExactIntersector  # noqa: E402
from .mesh.tessellation import Tessellation, tessellate  # noqa: E402
from . import plugin as _plugin  # noqa: E402
from .plugin.camera import tessellate_for_sensor  # noqa: E402

__version__ = "0.1.0"


def _on_variant_change(old, new):
    _plugin.register(new)


_plugin.register(mi.variant())
mi.detail.add_variant_callback(_on_variant_change)

__all__ = ["BptError", "ExactIntersector", "InputError", "Tessellation", "load_bpt", "parse_bpt",
           "tessellate", "tessellate_for_sensor", "write_bpt"]
