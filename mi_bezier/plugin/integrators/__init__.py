"""Integrators that intersect ``bezier`` shapes exactly (Mitsuba 3.9.1 cannot call a Python
intersection from its native integrators): ``exact_path`` and ``exact_aov``."""

import mitsuba as mi

from . import exact_aov, exact_path


def register() -> None:
    """Register ``exact_path`` and ``exact_aov`` in the current JIT variant."""
    variant = mi.variant()
    if variant is None or variant.startswith("scalar"):
        return  # the exact intersection is one vectorized kernel: JIT variants only
    exact_path.register()
    exact_aov.register()
