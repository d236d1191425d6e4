# SPDX-License-Identifier: BSD-3-Clause
"""The four control laws behind one interface, ``law.compute(state) -> tau``, chosen by name."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.laws.base import BACKENDS, ControlState, Law, Task
from flexbase_control.core.laws.ci import CartesianImpedance
from flexbase_control.core.laws.ivd import InertialVibrationDamping
from flexbase_control.core.laws.lvd import LinearVibrationDamper
from flexbase_control.core.laws.pa import MomentumBasedApproach
from flexbase_control.core.laws.params import LAW_NAMES, LawParameterError, check_law_name, gains_from
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import Stiffness

LAWS: dict[str, type[Law]] = {
    "ci": CartesianImpedance,
    "ivd": InertialVibrationDamping,
    "lvd": LinearVibrationDamper,
    "pa": MomentumBasedApproach,
}
assert tuple(LAWS) == LAW_NAMES


def make_law(name: str, robot: RobotModel, stiffness: Stiffness, gains: Mapping[str, Any] | None = None,
             *, q_desired: Any, coords: Coordinates | None = None, task: Task | None = None,
             backend: str = "compiled") -> Law:
    """The law called ``name`` ('ci' | 'ivd' | 'lvd' | 'pa') with validated gains; ``backend`` 'compiled' (the
    numba kernels, default) or 'reference' (numpy)."""
    return LAWS[check_law_name(name)](robot, stiffness, gains, q_desired=q_desired, coords=coords, task=task,
                                      backend=backend)


__all__ = [
    "BACKENDS", "LAWS", "LAW_NAMES", "CartesianImpedance", "ControlState", "Coordinates", "InertialVibrationDamping",
    "Law", "LawParameterError", "LinearVibrationDamper", "MomentumBasedApproach", "Task", "gains_from",
    "make_law",
]
