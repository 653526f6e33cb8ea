"""The mesh backend: a certified, crack-free tessellation of the patches, and its export."""

from .tessellation import Tessellation, default_max_error, tessellate

__all__ = ["Tessellation", "default_max_error", "tessellate"]
