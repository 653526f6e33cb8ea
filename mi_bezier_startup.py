"""Start-up hook of mi_bezier (run from ``mi_bezier_llvm.pth``): select a libLLVM >= 19.

Kept outside the package so that it imports nothing heavy; see ``mi_bezier/_llvm.py``.

``site`` runs ``.pth`` files one folder at a time, so when this one runs, folders that come
later (another site-packages, added by a later ``.pth`` file or by ``--system-site-packages``)
are not yet on ``sys.path``. If no libLLVM is found now, the search is tried once more when
``drjit`` (or ``mitsuba``) is first imported, before Dr.Jit can load an LLVM. A user's own
``DRJIT_LIBLLVM_PATH`` always wins. Nothing here raises.
"""

import importlib.util
import os
import sys

#: Imports that make the deferred search run (drjit loads libLLVM; mitsuba imports drjit).
_TRIGGERS = ("drjit", "mitsuba")


def _llvm_module():
    """mi_bezier's ``_llvm.py``, executed without importing the package, or None."""
    spec = importlib.util.find_spec("mi_bezier")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = os.path.join(list(spec.submodule_search_locations)[0], "_llvm.py")
    llvm_spec = importlib.util.spec_from_file_location("_mi_bezier_llvm", path)
    if llvm_spec is None or llvm_spec.loader is None:
        return None
    module = importlib.util.module_from_spec(llvm_spec)
    llvm_spec.loader.exec_module(module)
    return module


def _configure():
    """Set ``DRJIT_LIBLLVM_PATH`` unless it is set; True once it is set."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return True
    module = _llvm_module()
    return bool(module is not None and module.configure())


class _RetryBeforeDrJit:
    """A ``sys.meta_path`` entry that finds nothing: on the first import of drjit or mitsuba it
    removes itself and searches for a libLLVM again, with the complete ``sys.path``."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name in _TRIGGERS:
            try:
                sys.meta_path.remove(cls)
            except ValueError:
                pass
            try:
                _configure()
            except Exception:
                pass
        return None


try:
    if not _configure() and "drjit" not in sys.modules:
        sys.meta_path.insert(0, _RetryBeforeDrJit)
except Exception:
    pass
