"""The examples run as documented: ``examples/inverse_rendering.py --quick`` recovers the
teapot's moved lid and spout, reducing the control-point error at least tenfold."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test01_inverse_rendering_quick(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "inverse_rendering.py"),
                             "--quick", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    last = result.stdout.strip().splitlines()[-1]
    match = re.fullmatch(r"control-point error: ([0-9.eE+-]+) -> ([0-9.eE+-]+)", last)
    assert match, last
    start, end = float(match.group(1)), float(match.group(2))
    assert abs(start - 0.05) < 1e-3          # both parts moved by 5 % of the diagonal
    assert end <= start / 10, last
    for name in ("inverse_convergence.png", "inverse_strip.png"):
        assert (tmp_path / name).stat().st_size > 1000
