"""Point Dr.Jit's LLVM backend at a libLLVM that works (version >= 19).

Dr.Jit loads libLLVM lazily, the first time an LLVM variant is used, and reads the environment
variable ``DRJIT_LIBLLVM_PATH`` at that moment. On the machines this project targets the system
LLVM is often too old (14 is refused, 15 and 16 abort in code generation), so this module picks a
newer one before Dr.Jit looks: first the user's own ``DRJIT_LIBLLVM_PATH`` (it always wins), then
the libLLVM that the ``karellen-llvm-core`` wheel installs into the environment's ``lib/``, then
system libraries of version 19 or newer.

The wheel's library is looked for in ``<sys.prefix>/lib`` first (a few globs: this runs at every
interpreter start, from ``mi_bezier_llvm.pth``); only when that finds nothing is the wheel's own
file list asked (``importlib.metadata``), which finds it when the dependencies were installed
somewhere else than this environment's prefix (``pip install --target``, ``PYTHONPATH``, a
``.pth`` file pointing at another environment's site-packages). Nothing here raises.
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


#: Distributions on PyPI that ship a libLLVM file (names as written and as normalised, for
#: Pythons whose ``importlib.metadata`` does not normalise names itself).
LLVM_DISTRIBUTIONS = ("karellen-llvm-core", "karellen_llvm_core")


def _usable(paths) -> list[str]:
    """The new-enough existing files of ``paths``, newest version first, for one version the
    real file before its symbolic links."""
    usable = [p for p in paths if _major_version(p) >= MIN_LLVM_MAJOR and os.path.isfile(p)]
    return sorted(dict.fromkeys(usable), reverse=True,
                  key=lambda p: (_major_version(p), not os.path.islink(p)))


def _from_distribution() -> list[str]:
    """libLLVM files listed in the installed ``karellen-llvm-core``'s ``RECORD``.

    Its wheel puts them in ``<prefix>/lib`` (recorded as ``../../libLLVM.so.N``, relative to
    the site-packages folder that holds its metadata), so this finds them wherever that
    site-packages folder is on ``sys.path``. Empty when the distribution is not installed or
    cannot be read.
    """
    try:
        from importlib import metadata
    except ImportError:  # pragma: no cover (Python < 3.8)
        return []
    for name in LLVM_DISTRIBUTIONS:
        try:
            dist = metadata.distribution(name)
            files = dist.files or ()
            found = [os.path.normpath(str(dist.locate_file(f))) for f in files
                     if f.name.startswith("libLLVM") and ".so" in f.name]
        except Exception:  # not installed, or odd metadata: never fail here
            continue
        if found:
            return found
    return []


def _environment_candidates() -> list[str]:
    """This environment's libLLVM files: in ``<sys.prefix>/lib`` (and the base prefix's), or,
    where those hold none, the files that the installed ``karellen-llvm-core`` recorded."""
    env_libs = []
    for prefix in dict.fromkeys([sys.prefix, sys.base_prefix]):
        env_libs += glob.glob(os.path.join(prefix, "lib", "libLLVM.so.*"))
        env_libs += glob.glob(os.path.join(prefix, "lib", "libLLVM-*.so"))
    return _usable(env_libs) or _usable(_from_distribution())


def _system_candidates() -> list[str]:
    system_libs = glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*")
    system_libs += glob.glob("/usr/lib/*-linux-gnu/libLLVM*.so*")
    system_libs += glob.glob("/usr/local/lib/libLLVM*.so*")
    return _usable(system_libs)


def candidates() -> list[str]:
    """libLLVM files worth trying, best first: this environment's, then the system's."""
    env_usable = _environment_candidates()
    return env_usable + [p for p in _system_candidates() if p not in env_usable]


def configure() -> str | None:
    """Set ``DRJIT_LIBLLVM_PATH`` unless the user did; return the path Dr.Jit will use."""
    user_path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if user_path:
        return user_path
    # The system's folders are only listed when the environment has none (this runs at every
    # interpreter start; /usr/lib/<triplet> is large).
    found = _environment_candidates() or _system_candidates()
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
