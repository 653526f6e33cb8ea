"""Per-variant classes: Mitsuba's base classes (``mi.Mesh``, ``mi.SamplingIntegrator``) exist
once per variant, so each Python plugin class is made anew for every variant it runs in."""

from __future__ import annotations

import mitsuba as mi

_classes = {}


def variant_class(name: str, holder: type, base_name: str) -> type:
    """The subclass of the current variant's ``mi.<base_name>`` with the methods of ``holder``.

    nanobind types take a single base, so the methods are copied rather than mixed in; they
    call the base explicitly (``mi.Mesh.__init__(self, ...)``) instead of ``super()``. Classes
    are cached per variant, so ``isinstance`` works across calls.

    Args:
        name: the class name.
        holder: a plain class holding the methods (and the docstring).
        base_name: ``"Mesh"``, ``"SamplingIntegrator"``, ...
    """
    key = (mi.variant(), holder)
    if key not in _classes:
        members = {k: v for k, v in vars(holder).items() if k not in ("__dict__", "__weakref__")}
        cls = type(name, (getattr(mi, base_name),), members)
        cls._mi_bezier_holder = holder
        _classes[key] = cls
    return _classes[key]


def is_instance(obj, holder: type) -> bool:
    """Whether ``obj`` was made from ``holder`` by :func:`variant_class`, in any variant."""
    return getattr(type(obj), "_mi_bezier_holder", None) is holder


__all__ = ["is_instance", "variant_class"]
