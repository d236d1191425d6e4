# SPDX-License-Identifier: BSD-3-Clause
"""Offline example: PA damps the released base on the MuJoCo plant; plots b - b_d to a PNG.

    python examples/offline_release.py [OUT.png] [DURATION_S]

The scenario (Section VI: linear guide, Table II gains) and the model come from the package's
presets; the law runs in the same ControllerCore as in the controller node, on the estimator's
state from the camera model.  Prints the largest deflection after t = 1 s.
"""

import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from flexbase_control.study.experiment import OfflineLoop, Scenario

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp()) / "offline_release.png"
duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 4.0

loop = OfflineLoop(Scenario.load("release"), "pa")  # loads the model, builds the law, the plant, the estimator
print(f"model {loop.robot.path.name}, law {loop.core.law_name}, {loop.rate_hz:.0f} Hz")
t, b = [], []
for _ in range(round(duration_s * loop.rate_hz)):
    record = loop.step()
    t.append(record.t_s)
    b.append(1e3 * (record.b[0] - loop.plant.b_rest[0]))
    if loop.diverged():
        sys.exit(f"diverged at t = {record.t_s:.3f} s: {loop.diverged()}")

plt.figure(figsize=(7, 3))
plt.plot(t, b, label="PA")
plt.xlabel("time (s)"), plt.ylabel("b - b_d (mm)"), plt.grid(alpha=0.3), plt.legend()
plt.savefig(out, dpi=100, bbox_inches="tight")
print(f"largest |b - b_d| after t = 1 s: {np.abs(b)[np.array(t) > 1.0].max():.2f} mm -> {out}")
