"""What every control law shares: the state it is given, the task x_t, and the law interface."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pinocchio as pin

from flexbase_control.coordinates import Coordinates
from flexbase_control.laws.params import LawParameterError, gains_from
from flexbase_control.model import RobotModel
from flexbase_control.stiffness import Stiffness


@dataclass
class ControlState:
    """Everything a law may use in one cycle, so that no law reaches for hidden globals.

    q_m, dq_m: arm joint positions (rad) and velocities (rad/s), joint order of the model;
    b, db: base position (m, from the unstretched spring) and velocity along the base axes;
    p, dp, ddp: the momentum estimate p (kg m/s), p_dot (N) and p_ddot (N/s) along the base axes;
    t_s: the time the state refers to.
    """

    t_s: float
    q_m: np.ndarray
    dq_m: np.ndarray
    b: np.ndarray
    db: np.ndarray
    p: np.ndarray
    dp: np.ndarray
    ddp: np.ndarray


class Task:
    """The task x_t: end-effector pose relative to the base plus the elbow joint (7 coordinates).

    The desired x_d is the pose at the arm configuration ``q_desired``.  The error is
    e = col(position error in the base frame, rotation vector log(R_d^T R), elbow error), and
    the potential U = 1/2 e^T K_x e (15) has the exact gradient J_x^T K_x e with
    J_x = [R_b^T J_pos; J_rot,local; e_elbow^T] over the arm joints (the local angular
    Jacobian makes the rotation-vector gradient exact: Jlog(theta)^T theta = theta).
    """

    def __init__(self, robot: RobotModel, q_desired: Any):
        q_desired = np.asarray(q_desired, dtype=float)
        if q_desired.shape != (robot.n,):
            raise LawParameterError(f"task.q_desired_rad: expected {robot.n} values, got shape "
                                    f"{q_desired.shape}")
        if not np.all(np.isfinite(q_desired)):
            raise LawParameterError(f"task.q_desired_rad: values must be finite, got {q_desired}")
        outside = (q_desired < robot.lower_limits) | (q_desired > robot.upper_limits)
        if outside.any():
            names = [robot.arm_joint_names[i] for i in np.flatnonzero(outside)]
            raise LawParameterError(f"task.q_desired_rad: outside the joint range for {names}")
        self.robot = robot
        self.q_desired = q_desired
        coords = Coordinates(robot)
        coords.update(robot.full_q(np.zeros(robot.nb), q_desired), np.zeros(robot.nv))
        self.rotation_base = coords.base_rotation.copy()
        self.position_desired = self.rotation_base.T @ (coords.ee_position - coords.base_position)
        self.rotation_desired = self.rotation_base.T @ coords.ee_rotation
        self.elbow_desired = q_desired[robot.elbow_index]
        self.r_desired = coords.r.copy()  # r_c: the arm CoM at the task configuration
        self._jacobian = np.zeros((7, robot.n))
        self._jacobian[6, robot.elbow_index] = 1.0
        self._error = np.zeros(7)
        self._base_aligned = bool(np.array_equal(self.rotation_base, np.eye(3)))

    def error_and_jacobian(self, coords: Coordinates, q_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e, J_x) at the configuration coords was updated with (arrays reused between calls)."""
        nb = self.robot.nb
        e, J = self._error, self._jacobian
        J_local = coords.J_ee_local
        if self._base_aligned:  # the usual base frame: world-aligned, so R_b^T drops out
            e[:3] = coords.ee_position - coords.base_position - self.position_desired
            e[3:6] = pin.log3(self.rotation_desired.T @ coords.ee_rotation)
            J[:3] = coords.ee_rotation @ J_local[:3, nb:]
        else:
            R_b = self.rotation_base
            e[:3] = R_b.T @ (coords.ee_position - coords.base_position) - self.position_desired
            e[3:6] = pin.log3(self.rotation_desired.T @ (R_b.T @ coords.ee_rotation))
            J[:3] = R_b.T @ coords.ee_rotation @ J_local[:3, nb:]
        e[6] = q_m[self.robot.elbow_index] - self.elbow_desired
        J[3:6] = J_local[3:, nb:]  # row 6 (the elbow) is constant
        return e, J


class Law(ABC):
    """A control law: ``compute(state) -> tau`` (arm joint torques, N m, before the safety layer).

    Each law validates its gains on construction (LawParameterError naming the parameter)
    and may share a :class:`Coordinates` object with other laws of the same controller.
    """

    name: ClassVar[str]
    #: does the law use the base state (b, b_dot) and the momentum estimate?
    uses_base_state: ClassVar[bool] = True
    #: does the law need the coordinate transformation T (and Gamma, Lambda)?
    needs_transform: ClassVar[bool] = True

    def __init__(self, robot: RobotModel, stiffness: Stiffness, gains: Mapping[str, Any] | None = None,
                 *, q_desired: Any, coords: Coordinates | None = None, task: Task | None = None):
        if stiffness.nb != robot.nb:
            raise LawParameterError(f"stiffness: spring has {stiffness.nb} axes, the base {robot.nb}")
        self.robot = robot
        self.stiffness = stiffness
        self.gains = gains_from(gains)
        self.coords = coords if coords is not None else Coordinates(robot)
        self.task = task if task is not None else Task(robot, q_desired)
        self.b_rest = stiffness.rest_point(robot.weight_on_base())
        g = self.gains
        self.k_x = np.array([g["task.k_pos_n_per_m"]] * 3 + [g["task.k_orient_nm_per_rad"]] * 3
                            + [g["task.k_elbow_nm_per_rad"]])
        self.K_x = np.diag(self.k_x)
        self._q = np.zeros(robot.nv)
        self._dq = np.zeros(robot.nv)
        self.configure()

    @abstractmethod
    def configure(self) -> None:
        """Derive the law's matrices from self.gains (called on construction)."""

    def _update(self, state: ControlState) -> None:
        nb = self.robot.nb
        self._q[:nb] = state.b
        self._q[nb:] = state.q_m
        self._dq[:nb] = state.db
        self._dq[nb:] = state.dq_m
        self.coords.update(self._q, self._dq, with_transform=self.needs_transform)

    @abstractmethod
    def compute(self, state: ControlState) -> np.ndarray:
        """Joint torques (n,) for this state."""
