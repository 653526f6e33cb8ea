"""Selection of a working libLLVM for Dr.Jit (mi_bezier/_llvm.py and the start-up hook)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mi_bezier import _llvm

OLD_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"


def run_python(code, **env):
    environment = dict(os.environ)
    environment.pop("DRJIT_LIBLLVM_PATH", None)
    environment.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=environment, timeout=120)


def test01_version_from_file_name():
    assert _llvm._major_version("/x/lib/libLLVM.so.23.1") == 23
    assert _llvm._major_version("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == 15
    assert _llvm._major_version("/usr/lib/llvm-19/lib/libLLVM.so") == 19
    assert _llvm._major_version("/x/libfoo.so") == 0


def test02_candidates_are_new_enough():
    for path in _llvm.candidates():
        assert _llvm._major_version(path) >= _llvm.MIN_LLVM_MAJOR
        assert os.path.isfile(path)


def test03_selected_before_mitsuba_is_imported():
    """With no DRJIT_LIBLLVM_PATH, `import mitsuba` first (the start-up hook has run) or
    `import mi_bezier` first: Dr.Jit runs on LLVM >= 19 and a render works."""
    if not _llvm.candidates():
        pytest.skip("no libLLVM >= 19 on this machine")
    for first in ("import mitsuba as mi; import mi_bezier", "import mi_bezier; import mitsuba as mi"):
        result = run_python(first + "; import drjit as dr; mi.set_variant('llvm_ad_rgb');"
                            "print(dr.detail.llvm_version()[0]);"
                            "print(mi.render(mi.load_dict(mi.cornell_box()), spp=1).shape)")
        assert result.returncode == 0, result.stderr
        assert int(result.stdout.split()[0]) >= _llvm.MIN_LLVM_MAJOR


def test04_user_path_wins():
    found = _llvm.candidates()
    if not found:
        pytest.skip("no libLLVM >= 19 on this machine")
    result = run_python("import mi_bezier, os; print(os.environ['DRJIT_LIBLLVM_PATH'])",
                        DRJIT_LIBLLVM_PATH=found[-1])
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == found[-1]


@pytest.mark.skipif(not Path(OLD_LLVM).is_file(), reason="no old LLVM on this machine")
def test05_old_llvm_is_a_clear_error_not_an_abort():
    """A user forcing LLVM 15 (which aborts in Mitsuba's code generation) gets a Python error
    that says what to do when loading a bezier shape, instead of a crashed process."""
    result = run_python(
        "import mi_bezier, mitsuba as mi; mi.set_variant('llvm_ad_rgb')\n"
        "try:\n"
        "    mi.load_dict({'type': 'bezier', 'bpt': '1 1 1 0 0 0 0 1 0 1 0 0 1 1 0'})\n"
        "except Exception as e:\n"
        "    print('ERROR', e)\n", DRJIT_LIBLLVM_PATH=OLD_LLVM)
    assert result.returncode == 0, result.stderr
    assert "ERROR" in result.stdout and "too old" in result.stdout
    assert "karellen-llvm-core" in result.stdout
