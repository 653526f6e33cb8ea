"""Start-up hook of mi_bezier (run from ``mi_bezier_llvm.pth``): select a libLLVM >= 19.

Kept outside the package so that it imports nothing heavy; see ``mi_bezier/_llvm.py``.
"""

import importlib.util
import os

_spec = importlib.util.find_spec("mi_bezier")
if _spec is not None and _spec.submodule_search_locations:
    _path = os.path.join(list(_spec.submodule_search_locations)[0], "_llvm.py")
    _llvm_spec = importlib.util.spec_from_file_location("_mi_bezier_llvm", _path)
    _module = importlib.util.module_from_spec(_llvm_spec)
    _llvm_spec.loader.exec_module(_module)
    _module.configure()
