# SPDX-License-Identifier: BSD-3-Clause
"""What every control law shares: the state it is given, the task x_t, and the law interface."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pinocchio as pin

from flexbase_control.core import kernels
from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.laws.params import LawParameterError, gains_from
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness, Stiffness

#: the implementations of a law's cycle: the compiled kernels (what the loops run) and the numpy reference
BACKENDS = ("compiled", "reference")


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

    def write_constants(self, c: np.ndarray) -> None:
        """The task's entries of a compiled law's constants vector (see kernels.py)."""
        nb = self.robot.nb
        c[kernels.C_POS_D:kernels.C_POS_D + 3] = self.position_desired
        c[kernels.C_R_D:kernels.C_R_D + 9] = self.rotation_desired.ravel()
        c[kernels.C_R_B:kernels.C_R_B + 9] = self.rotation_base.ravel()
        c[kernels.C_ELBOW_D] = self.elbow_desired
        c[kernels.C_R_DESIRED:kernels.C_R_DESIRED + nb] = self.r_desired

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

    ``backend`` chooses the implementation of :meth:`compute`: ``compiled`` (default, the numba
    kernels of :mod:`flexbase_control.core.kernels`) or ``reference`` (numpy, :meth:`compute_reference`).
    The test suite holds the two together; the compiled one is compiled, or loaded from its cache,
    on construction (:meth:`warm_up`), so that the first cycle does not wait for it.
    """

    name: ClassVar[str]
    #: does the law use the base state (b, b_dot) and the momentum estimate?
    uses_base_state: ClassVar[bool] = True
    #: does the law need the coordinate transformation T (and Gamma, Lambda)?
    needs_transform: ClassVar[bool] = True
    #: the compiled cycle (a kernels.*_cycle function) and whether it reads the momentum estimate
    cycle_kernel: ClassVar[Any]
    uses_momentum: ClassVar[bool] = False

    def __init__(self, robot: RobotModel, stiffness: Stiffness, gains: Mapping[str, Any] | None = None,
                 *, q_desired: Any, coords: Coordinates | None = None, task: Task | None = None,
                 backend: str = "compiled"):
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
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
        self.backend = backend
        self.constants = self.coords.constants.copy()
        self.task.write_constants(self.constants)
        self._write_spring(self.constants)
        self.write_gains(self.constants)
        self.constants[kernels.C_REST:kernels.C_REST + robot.nb] = self.b_rest
        self._elbow = int(robot.elbow_index)
        self._momentum = np.zeros((3, robot.nb))
        self._compiled_supported = isinstance(stiffness, LinearStiffness | CubicStiffness)
        if backend == "compiled" and not self._compiled_supported:
            self.backend = "reference"  # a spring model the kernels do not know: numpy computes it
        self.compute = self.compute_compiled if self.backend == "compiled" else self.compute_reference
        self._cycle_arguments = self.coords.cycle_arguments(self.constants, self._q, self._dq, self._momentum,
                                                            self._elbow)
        if self.backend == "compiled":
            self.warm_up()

    @abstractmethod
    def configure(self) -> None:
        """Derive the law's matrices from self.gains (called on construction)."""

    def write_gains(self, c: np.ndarray) -> None:
        """The law's gains into the compiled constants vector (C_K_X, C_D_X, C_GAIN_*; see kernels.py)."""
        c[kernels.C_K_X:kernels.C_K_X + 7] = self.k_x

    def _write_spring(self, c: np.ndarray) -> None:
        stiffness, nb = self.stiffness, self.robot.nb
        K = np.zeros((3, 3))
        if isinstance(stiffness, CubicStiffness):
            c[kernels.C_SPRING_CUBIC] = 1.0
            K[:nb, :nb] = np.diag(stiffness.k)
            c[kernels.C_SPRING_C:kernels.C_SPRING_C + nb] = stiffness.c
        elif isinstance(stiffness, LinearStiffness):
            K[:nb, :nb] = stiffness.k
        c[kernels.C_SPRING_K:kernels.C_SPRING_K + 9] = K.ravel()

    def _update_state(self, state: ControlState) -> None:
        """The full q = col(b, q_m) and q-dot of this state into the law's buffers, as pinocchio takes them."""
        nb = self.robot.nb
        self._q[:nb] = state.b
        self._q[nb:] = state.q_m
        self._dq[:nb] = state.db
        self._dq[nb:] = state.dq_m

    def _update(self, state: ControlState) -> None:
        self._update_state(state)
        self.coords.update(self._q, self._dq, with_transform=self.needs_transform)

    def warm_up(self) -> None:
        """Run the compiled cycle once at the task configuration, so that numba compiles (or loads from its
        cache) every kernel this law calls with the argument types the loops pass.

        It runs on coordinates of its own: the shared ones may be in use by a running cycle (a law set built
        for a run-time gain change is warmed up beside the loop)."""
        robot = self.robot
        zeros = np.zeros(robot.nb)
        state = ControlState(0.0, self.task.q_desired.copy(), np.zeros(robot.n), self.b_rest.copy(), zeros,
                             zeros, zeros, zeros)
        shared, shared_arguments = self.coords, self._cycle_arguments
        self.coords = Coordinates(robot)
        self._cycle_arguments = self.coords.cycle_arguments(self.constants, self._q, self._dq, self._momentum,
                                                            self._elbow)
        try:
            self.compute_compiled(state)
        finally:
            self.coords, self._cycle_arguments = shared, shared_arguments

    def compute_compiled(self, state: ControlState) -> np.ndarray:
        """Joint torques (n,) for this state by the compiled kernels (a new array; NaN where not finite)."""
        tau = self.torque_into_work(state)
        return np.full(self.robot.n, np.nan) if tau is None else tau.copy()

    def torque_into_work(self, state: ControlState) -> np.ndarray | None:
        """The compiled cycle: joint torques (n,) as a view of the coordinates' workspace (valid until the next
        cycle of any law sharing it), or None when they are not finite."""
        self._update_state(state)
        if self.uses_momentum:
            momentum = self._momentum
            momentum[0] = state.p
            momentum[1] = state.dp
            momentum[2] = state.ddp
        coords = self.coords
        coords.update_terms(self._q, self._dq, with_transform=self.needs_transform)
        return coords.run_cycle(self.cycle_kernel, self._cycle_arguments, self.needs_transform)

    @abstractmethod
    def compute_reference(self, state: ControlState) -> np.ndarray:
        """Joint torques (n,) for this state, in numpy: the readable reference of the compiled cycle."""

    def compute(self, state: ControlState) -> np.ndarray:
        """Joint torques (n,) for this state (the backend chosen on construction; replaced per instance)."""
        return self.compute_reference(state)
