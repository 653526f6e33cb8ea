"""Compile the native exact core (``bezier_native.cpp``) against the installed Mitsuba wheel.

``setup.py`` runs :func:`build` from its ``build_ext`` step (``pip install .``, ``pip install
-e .``); ``python native/build.py OUTPUT`` runs it by hand. Nothing here imports Mitsuba: the
headers and libraries are found from the installed ``mitsuba``, ``drjit`` and ``nanobind``
packages' folders (the wheel's own CMake package configuration is unusable: it exports only a
stale jpeg target).

One object file per variant, compiled in parallel, linked into one shared library; the build
record (:func:`record_path`) says what was compiled against, or why nothing was.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

SOURCE = Path(__file__).resolve().parent / "bezier_native.cpp"

#: The scalar and LLVM variants of the mitsuba 3.9.1 wheel (no out-of-tree shape runs on
#: cuda: OptiX's intersection programs are compiled into libmitsuba).
VARIANTS = ("scalar_rgb", "scalar_spectral", "scalar_spectral_polarized", "llvm_ad_rgb",
            "llvm_ad_mono", "llvm_ad_mono_polarized", "llvm_ad_spectral",
            "llvm_ad_spectral_polarized")
#: Compiled whatever ``MI_BEZIER_NATIVE_VARIANTS`` asks (Mitsuba looks a plugin's type up in
#: scalar_rgb).
REQUIRED_VARIANTS = ("scalar_rgb",)

#: Defines and flags that must match the wheel's own build: its feature macros (they change
#: class layouts), AVX2/FMA code (packets passed through the virtual packet methods must have
#: one layout on both sides), no fused multiply-adds beyond the explicit ones (the kernel's
#: rounding is the Dr.Jit kernel's).
DEFINES = ("MI_ENABLE_LLVM=1", "MI_ENABLE_CUDA=1", "MI_ENABLE_EMBREE=1", "MI_ENABLE_AUTODIFF=1",
           "NDEBUG")
FLAGS = ("-std=c++17", "-O3", "-march=haswell", "-fPIC", "-fvisibility=hidden",
         "-fno-strict-aliasing", "-ffp-contract=off")
LIBRARIES = {"mitsuba": ("mitsuba",), "drjit": ("drjit-extra", "drjit-core", "nanothread")}


class BuildError(RuntimeError):
    """The native core could not be built; the message says why."""


def record_path(output) -> Path:
    """The build record beside the library ``output``: JSON with ``mitsuba``, ``drjit`` (the
    versions compiled against), ``variants``, ``seconds`` and ``error`` (``None`` on success)."""
    output = Path(output)
    return output.with_name(output.name.split(".")[0] + ".json")


def package_dir(name: str) -> Path:
    """The folder of an installed package, without importing it."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise BuildError(f"the package '{name}' is not installed in the build environment")
    return Path(next(iter(spec.submodule_search_locations)))


def compiler() -> str:
    """The C++ compiler: ``$CXX``, else ``c++`` or ``g++`` on the ``PATH``."""
    names = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    for name in names:
        path = shutil.which(name)
        if path:
            return path
    raise BuildError(f"no C++ compiler found (looked for {', '.join(names)}; set CXX)")


def variants() -> tuple:
    """The variants to compile: ``MI_BEZIER_NATIVE_VARIANTS`` (comma-separated), else all
    of :data:`VARIANTS`."""
    asked = os.environ.get("MI_BEZIER_NATIVE_VARIANTS")
    if not asked:
        return VARIANTS
    names = [v.strip() for v in asked.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise BuildError(f"MI_BEZIER_NATIVE_VARIANTS names unknown variants {unknown} "
                         f"(known: {', '.join(VARIANTS)})")
    return tuple(dict.fromkeys(list(REQUIRED_VARIANTS) + names))


def build(output) -> dict:
    """Compile and link the library at ``output``; write and return the build record.

    Raises:
        BuildError: no compiler, a missing package, or a compiler error (its last lines).
    """
    start = time.perf_counter()
    mitsuba_dir, drjit_dir = package_dir("mitsuba"), package_dir("drjit")
    import nanobind   # a build requirement: the two headers the wheel's headers need
    nanobind_dir = Path(nanobind.__file__).resolve().parent
    includes = [mitsuba_dir / "include", drjit_dir / "include", Path(nanobind.include_dir()),
                nanobind_dir / "ext" / "robin_map" / "include"]
    cxx = compiler()
    chosen = variants()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="mi_bezier_native_") as tmp:
        def compile_one(variant):
            obj = Path(tmp) / f"{variant}.o"
            command = [cxx, *FLAGS, *(f"-D{d}" for d in DEFINES),
                       f"-DMI_BEZIER_VARIANT={variant}", f"-DMI_BEZIER_VARIANT_{variant}",
                       *(f"-I{p}" for p in includes), "-c", str(SOURCE), "-o", str(obj)]
            _run(command, f"compiling {variant}")
            return obj
        with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
            objects = list(pool.map(compile_one, chosen))
        # Linked by name; the RUNPATH finds the wheels' libraries from site-packages (a
        # process that imported mitsuba has them loaded already, by these sonames).
        runpath = ":".join(f"$ORIGIN/../../{p}" for p in LIBRARIES)
        command = [cxx, "-shared", "-o", str(output), *map(str, objects),
                   f"-L{mitsuba_dir}", f"-L{drjit_dir}",
                   *(f"-l{lib}" for libs in LIBRARIES.values() for lib in libs),
                   f"-Wl,-rpath,{runpath}", "-Wl,--no-undefined"]
        _run(command, "linking")
    record = dict(mitsuba=importlib.metadata.version("mitsuba"),
                  drjit=importlib.metadata.version("drjit"), variants=list(chosen),
                  seconds=round(time.perf_counter() - start, 1), error=None)
    record_path(output).write_text(json.dumps(record, indent=1))
    return record


def record_failure(output, error) -> dict:
    """Write the build record of a failed build (the library is removed if it exists)."""
    output = Path(output)
    if output.exists():
        output.unlink()
    record = dict(mitsuba=None, drjit=None, variants=[], seconds=None, error=str(error))
    output.parent.mkdir(parents=True, exist_ok=True)
    record_path(output).write_text(json.dumps(record, indent=1))
    return record


def _run(command, what):
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        tail = "\n".join((result.stderr or result.stdout).strip().splitlines()[-15:])
        raise BuildError(f"{what} failed ({command[0]} exited with {result.returncode}):\n"
                         f"{tail}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python native/build.py OUTPUT.so")
    print(json.dumps(build(sys.argv[1]), indent=1))
