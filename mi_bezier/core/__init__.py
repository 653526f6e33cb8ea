"""The patch core: patch mathematics, patch arrays, subdivision, patch edges, file readers.

Nothing here imports Mitsuba: the mesh and exact backends build on it, and the Mitsuba glue
(:mod:`mi_bezier.plugin`) builds on them.
"""
