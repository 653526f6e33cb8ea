"""mi_bezier: bicubic Bézier patches as a first-class shape of Mitsuba 3.

``import mi_bezier`` registers the shape plugin ``bezier`` in the current Mitsuba variant and in
every variant set later. Import it before the first ``mi.set_variant('llvm_...')`` when possible;
the package's start-up hook normally selects a working libLLVM even earlier.
"""

from . import _llvm

_llvm.configure()

import mitsuba as mi  # noqa: E402  (after the LLVM selection, which must precede drjit)

from .bpt import BptError, load_bpt, parse_bpt, write_bpt  # noqa: E402
from .tessellation import Tessellation, tessellate  # noqa: E402
from . import shape as _shape  # noqa: E402

__version__ = "0.1.0"


def _on_variant_change(old, new):
    _shape.register(new)


_shape.register(mi.variant())
mi.detail.add_variant_callback(_on_variant_change)

__all__ = ["BptError", "Tessellation", "load_bpt", "parse_bpt", "tessellate", "write_bpt"]
