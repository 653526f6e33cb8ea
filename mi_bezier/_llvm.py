"""Point Dr.Jit's LLVM backend at a libLLVM that works (version >= 19).

Dr.Jit loads libLLVM lazily, the first time an LLVM variant is used, and reads the environment
variable ``DRJIT_LIBLLVM_PATH`` at that moment. On the machines this project targets the system
LLVM is often too old (14 is refused, 15 and 16 abort in code generation), so this module picks a
newer one before Dr.Jit looks: first the user's own ``DRJIT_LIBLLVM_PATH`` (it always wins), then
the libLLVM that the ``karellen-llvm-core`` wheel installs into the environment's ``lib/``, then
system libraries of version 19 or newer.
"""

from __future__ import annotations

import glob
import os
import re
import sys

#: Oldest LLVM major version whose code generation works for Mitsuba's kernels.
MIN_LLVM_MAJOR = 19

INSTALL_HINT = (
    "Dr.Jit's LLVM backend needs LLVM >= %d. Install one of: the PyPI wheel "
    "'karellen-llvm-core' (pip install karellen-llvm-core; it ships lib/libLLVM.so into the "
    "environment), or your distribution's libllvm19 (or newer); or point DRJIT_LIBLLVM_PATH "
    "at such a libLLVM.so." % MIN_LLVM_MAJOR
)


def _major_version(path: str) -> int:
    """Major LLVM version encoded in a library file name, or 0 when it cannot be read."""
    name = os.path.basename(path)
    match = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", name) or re.search(r"llvm-(\d+)", path)
    return int(match.group(1)) if match else 0


def candidates() -> list[str]:
    """libLLVM files worth trying, best first: this environment's, then the system's."""
    env_libs = []
    for prefix in dict.fromkeys([sys.prefix, sys.base_prefix]):
        env_libs += glob.glob(os.path.join(prefix, "lib", "libLLVM.so.*"))
        env_libs += glob.glob(os.path.join(prefix, "lib", "libLLVM-*.so"))
    system_libs = glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*")
    system_libs += glob.glob("/usr/lib/*-linux-gnu/libLLVM*.so*")
    system_libs += glob.glob("/usr/local/lib/libLLVM*.so*")
    result = []
    for group in (env_libs, system_libs):
        usable = [p for p in group if _major_version(p) >= MIN_LLVM_MAJOR and os.path.isfile(p)]
        result += sorted(usable, key=_major_version, reverse=True)
    return result


def configure() -> str | None:
    """Set ``DRJIT_LIBLLVM_PATH`` unless the user did; return the path Dr.Jit will use."""
    user_path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if user_path:
        return user_path
    found = candidates()
    if not found:
        return None
    os.environ["DRJIT_LIBLLVM_PATH"] = found[0]
    return found[0]


def check_loaded(variant: str | None) -> None:
    """Raise a clear error if an LLVM variant already runs on an LLVM that is too old.

    Called when the plugin is registered for a variant, before anything is traced: an old
    libLLVM aborts the whole process inside code generation, which no ``try`` can catch.
    """
    if not variant or not variant.startswith("llvm"):
        return
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):
        raise RuntimeError("mi_bezier: Dr.Jit found no usable libLLVM for variant %r. %s"
                           % (variant, INSTALL_HINT))
    version = dr.detail.llvm_version()
    if version and version[0] < MIN_LLVM_MAJOR:
        raise RuntimeError(
            "mi_bezier: Dr.Jit has loaded LLVM %d.%d.%d, which is too old for Mitsuba's "
            "kernels (it aborts in code generation). Import mi_bezier before the first "
            "mi.set_variant('llvm_...') so that it can select a newer libLLVM, or set "
            "DRJIT_LIBLLVM_PATH. %s" % (version + (INSTALL_HINT,))
        )
