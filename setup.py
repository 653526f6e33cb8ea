"""Install hook: ship ``mi_bezier_llvm.pth`` so Dr.Jit finds a usable LLVM at interpreter start.

Dr.Jit loads libLLVM when ``drjit`` is first imported, so ``mi_bezier`` alone cannot fix the
choice once a script has imported ``mitsuba`` first. The ``.pth`` file runs the small module
``mi_bezier_startup`` at start-up, which sets ``DRJIT_LIBLLVM_PATH`` unless the user set it.
"""

import os

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "mi_bezier_llvm.pth"


class build_py_with_pth(build_py):
    def run(self):
        super().run()
        self.copy_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), PTH),
                       os.path.join(self.build_lib, PTH))

    def get_outputs(self, include_bytecode=1):
        return super().get_outputs(include_bytecode) + [os.path.join(self.build_lib, PTH)]


setup(cmdclass={"build_py": build_py_with_pth})
