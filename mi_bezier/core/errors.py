"""The exception type of input that mi_bezier refuses (every layer raises it; the command
line reports it as the user's error, anything else as a bug)."""


class InputError(ValueError):
    """Input that mi_bezier refuses, with a one-line message that names its source and the
    problem: a patch file that cannot be read (the file and line), control points of the
    wrong shape or beyond float32 (the shape or file, and the patch), a plugin parameter of
    the wrong type or value, a tolerance far too small, a plugin used in a variant it does
    not run in.

    It is a ``ValueError``, so that ``except ValueError`` keeps catching it. The readers'
    :class:`~mi_bezier.formats.PatchFileError` derives from it.
    """


__all__ = ["InputError"]
