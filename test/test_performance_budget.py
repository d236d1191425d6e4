# SPDX-License-Identifier: BSD-3-Clause
"""A regression guard of the 3 kHz cycle that does not depend on wall-clock time.

A slow or busy machine can neither fail nor hide it: it counts what one controller cycle
(ControllerCore.step: mode, law, torque guard) asks of pinocchio and how much memory it
allocates, against budgets written here. If a change needs more, raise the budget in the
same commit and say why; flexbase-bench measures the time itself.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core.controller import BaseInput, ControllerCore
from flexbase_control.core.laws import LAW_NAMES
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import LinearStiffness

#: pinocchio calls per cycle: crba, updateFramePlacements and getFrameJacobian for every law; jacobianCenterOfMass
#: for the impedance laws (CI, IVD); computeCoriolisMatrix and dccrba for the transformation (LVD, PA). The rotation
#: error's log3 is part of the compiled kernel (flexbase_control/core/kernels.py), which the cycle calls once.
PINOCCHIO_CALLS = {"ci": 4, "ivd": 4, "lvd": 5, "pa": 5}
#: peak memory allocated during one cycle above what was live before it, bytes (measured: CI 1.2 kB,
#: IVD 1.6 kB, LVD and PA 5.5 kB on numpy 2.4 -- a few dozen 10x10 temporaries at most at a time)
PEAK_TRANSIENT_BYTES = {"ci": 2_000, "ivd": 2_500, "lvd": 6_000, "pa": 6_000}
#: memory still held after 2,000 more cycles (after 1,000 of warm-up under tracing): nothing accumulates from
#: cycle to cycle -- one leaked 10x10 array per cycle would be 1.6 MB; Python's own caches settle within the
#: warm-up (measured: 0 to 800 bytes afterwards)
RETAINED_BYTES_PER_2000_CYCLES = 4_000

Q = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]) + 0.01


@pytest.fixture(scope="module")
def guide():
    return RobotModel("miro_linear_guide.xml"), LinearStiffness(2260.0, 1)


def _core_and_inputs(guide, law):
    robot, spring = guide
    core = ControllerCore(robot, spring, {"law": law})
    base = BaseInput(core.b_rest + 0.01, np.array([0.1]), np.array([1.0]), np.array([10.0]), np.array([100.0]))
    dq = np.full(7, 0.05)
    for _ in range(20):  # past the first cycles (priming, basis seeding)
        core.step(0.0, Q, dq, base)
    return core, (0.0, Q, dq, base)


@pytest.mark.parametrize("law", LAW_NAMES)
def test_pinocchio_calls_per_cycle(guide, law, monkeypatch):
    core, inputs = _core_and_inputs(guide, law)
    counts: dict[str, int] = {}
    for name in ("computeAllTerms", "updateFramePlacements", "getFrameJacobian", "computeCoriolisMatrix",
                 "computeCentroidalMapTimeVariation", "computeJointJacobiansTimeVariation", "crba", "rnea",
                 "computeGeneralizedGravity", "log3", "centerOfMass", "jacobianCenterOfMass", "forwardKinematics",
                 "dccrba", "computeCentroidalMap", "ccrba", "computeJointJacobians", "nonLinearEffects"):
        original = getattr(pin, name)

        def counted(*args, _name=name, _original=original, **kwargs):
            counts[_name] = counts.get(_name, 0) + 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(pin, name, counted)
    core.step(*inputs)
    assert sum(counts.values()) == PINOCCHIO_CALLS[law], counts


@pytest.mark.parametrize("law", LAW_NAMES)
def test_memory_per_cycle(guide, law):
    core, inputs = _core_and_inputs(guide, law)
    tracemalloc.start()
    try:
        core.step(*inputs)
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        core.step(*inputs)
        _, peak = tracemalloc.get_traced_memory()
        assert peak - before <= PEAK_TRANSIENT_BYTES[law], peak - before
        for _ in range(1000):
            core.step(*inputs)
        start, _ = tracemalloc.get_traced_memory()
        for _ in range(2000):
            core.step(*inputs)
        end, _ = tracemalloc.get_traced_memory()
        assert end - start <= RETAINED_BYTES_PER_2000_CYCLES, end - start
    finally:
        tracemalloc.stop()
