"""Install hooks.

- ``mi_bezier_llvm.pth`` so Dr.Jit finds a usable LLVM at interpreter start. Dr.Jit loads libLLVM
  when ``drjit`` is first imported, so ``mi_bezier`` alone cannot fix the choice once a script
  has imported ``mitsuba`` first. The ``.pth`` file runs the small module ``mi_bezier_startup``
  at start-up, which sets ``DRJIT_LIBLLVM_PATH`` unless the user set it.
- The native exact core (``native/``), compiled against the installed Mitsuba wheel by
  ``native/build.py``. A failed build (no compiler, a compiler error) does not fail the
  install: the build record says why, and the ``bezier`` shape falls back to its mesh backend
  with one warning that repeats it.
"""

import importlib.util
import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

PTH = "mi_bezier_llvm.pth"


class build_py_with_pth(build_py):
    def run(self):
        super().run()
        self.copy_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), PTH),
                       os.path.join(self.build_lib, PTH))

    def get_outputs(self, include_bytecode=1):
        return super().get_outputs(include_bytecode) + [os.path.join(self.build_lib, PTH)]


def _native_builder():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "native", "build.py")
    spec = importlib.util.spec_from_file_location("mi_bezier_native_build", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class build_native(build_ext):
    """Builds the native core with ``native/build.py`` instead of setuptools' compiler
    driver (its flags must match the Mitsuba wheel's)."""

    def build_extension(self, ext):
        builder = _native_builder()
        output = self.get_ext_fullpath(ext.name)
        try:
            record = builder.build(output)
            print(f"mi_bezier: native exact core built for {', '.join(record['variants'])} "
                  f"in {record['seconds']} s")
        except Exception as error:  # noqa: BLE001  (any failure leaves the mesh backend)
            builder.record_failure(output, error)
            print(f"mi_bezier: WARNING: the native exact core was not built ({error}); "
                  "the bezier shape will use its mesh backend")

    def copy_extensions_to_source(self):
        # Editable installs: the library where it was built, and always its build record
        # (setuptools' own copy would fail on a library a failed build did not make).
        builder = _native_builder()
        build_py = self.get_finalized_command("build_py")
        for ext in self.extensions:
            fullname = self.get_ext_fullname(ext.name)
            package = ".".join(fullname.split(".")[:-1])
            regular = os.path.join(self.build_lib, self.get_ext_filename(fullname))
            inplace = os.path.join(build_py.get_package_dir(package), os.path.basename(regular))
            if os.path.exists(regular):
                self.copy_file(regular, inplace, level=self.verbose)
            elif os.path.exists(inplace):
                os.remove(inplace)     # a stale library of an earlier build
            self.copy_file(str(builder.record_path(regular)), str(builder.record_path(inplace)),
                           level=self.verbose)

    def get_outputs(self):
        # The build record always, the library where it was built.
        builder = _native_builder()
        outputs = []
        for ext in self.extensions:
            output = self.get_ext_fullpath(ext.name)
            outputs.append(str(builder.record_path(output)))
            if os.path.exists(output):
                outputs.append(output)
        return outputs


setup(cmdclass={"build_py": build_py_with_pth, "build_ext": build_native},
      ext_modules=[Extension("mi_bezier.plugin._bezier_native",
                             sources=["native/bezier_native.cpp"])])
