# SPDX-License-Identifier: BSD-3-Clause
"""The scripts in examples/ run as a user runs them (a subprocess), on a short duration."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_offline_release_example_plots_a_damped_base(tmp_path):
    png = tmp_path / "release.png"
    env = {**os.environ, "MPLBACKEND": "Agg",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    run = subprocess.run([sys.executable, str(ROOT / "examples" / "offline_release.py"), str(png), "1.5"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((ROOT / "examples" / "offline_release.py").read_text().splitlines()) <= 40
    # released from -75 mm at 0.5 s: a run that did not diverge stays well inside that after 1 s
    peak_mm = float(re.search(r"after t = 1 s: ([0-9.]+) mm", run.stdout).group(1))
    assert 5.0 < peak_mm < 75.0, run.stdout
