"""Integrators that intersect ``bezier`` shapes exactly (Mitsuba 3.9.1 cannot call a Python
intersection from its native integrators): ``exact_path`` and ``exact_aov``."""

import mitsuba as mi

from ...core.errors import InputError
from . import exact_aov, exact_path

#: The plugin names, registered in every variant (as stand-ins that explain themselves in
#: scalar variants).
NAMES = ("exact_path", "exact_aov")


def register() -> None:
    """Register ``exact_path`` and ``exact_aov`` in the current variant: the integrators in
    JIT variants; in scalar ones, plugins of the same names whose construction raises an
    :class:`~mi_bezier.core.errors.InputError` saying which variants to use, so that a scene
    naming them fails with that reason rather than ``Plugin "exact_path" not found``."""
    variant = mi.variant()
    if variant is None:
        return
    if variant.startswith("scalar"):
        for name in NAMES:
            mi.register_integrator(name, _needs_jit_variant(name, variant))
        return
    exact_path.register()
    exact_aov.register()


def _needs_jit_variant(name, variant):
    def construct(props):
        raise InputError(f"{name} needs a JIT variant (llvm_* or cuda_*, e.g. llvm_ad_rgb): "
                         f"its exact intersection is one vectorized Dr.Jit kernel, and the "
                         f"current variant is {variant}")
    return construct
