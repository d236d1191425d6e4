# SPDX-License-Identifier: BSD-3-Clause
"""The closed loop linearised about its equilibrium: the base-mode eigenvalues of a law and its gains.

State x = (q, q_dot), q = col(b, q_m); the arm torque is the law's own ``compute`` on the true state
(b, b_dot, p = S^T m J_c q_dot, p_dot = F(b), p_ddot = -Hess psi(b) b_dot), the base feels the spring
-grad psi(b), and q_ddot solves M(q) q_ddot = tau - h(q, q_dot) with pinocchio's CRBA and RNEA.
A = df/dx by central differences at the equilibrium (b_d, q_d, 0). The base mode of an axis is the
slowest-decaying mode that shows (with at least BASE_RESIDUE_MIN of the largest weight) in the base's
free response to a displacement of that axis: the mode that decides how fast the base settles.
Base and arm modes mix where their frequencies meet, so a mode's kinetic-energy share of the base
(``base_share``) is reported too. The joints' viscous friction (the guide's) is in the model unless
asked otherwise; not modelled: stiction, the torque guard's limits and rate limit, the 3 kHz sampling
and the estimator: the eigenvalues are those of the ideal continuous-time loop on the true state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from flexbase_control.core.laws import make_law
from flexbase_control.core.laws.base import ControlState
from flexbase_control.core.laws.params import gains_from
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import stiffness_from_config
from flexbase_control.study.experiment import Scenario

#: a mode counts as a base mode of an axis when it carries at least this fraction (of the largest
#: weight) of the base's free response to a displacement of that axis
BASE_RESIDUE_MIN = 0.1


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of the linearised closed loop (upper half-plane member of a pair).

    ``base_share``: the base coordinates' share of the mode's kinetic energy (their own block
    of M against the sum of the base and arm blocks); ``axis``: the base axis carrying most of it.
    """

    eigenvalue: complex
    base_share: float
    axis: str | None

    @property
    def decay_rate_per_s(self) -> float:
        """-Re(lambda), 1/s: positive for a decaying mode."""
        return -float(self.eigenvalue.real)

    @property
    def natural_frequency_rad_s(self) -> float:
        """|lambda|, rad/s."""
        return float(abs(self.eigenvalue))

    @property
    def damping_ratio(self) -> float:
        """-Re(lambda) / |lambda| (negative: unstable)."""
        magnitude = abs(self.eigenvalue)
        return -float(self.eigenvalue.real) / magnitude if magnitude > 0 else 0.0

    def to_json(self) -> dict[str, Any]:
        """The mode as JSON numbers."""
        return {"real_per_s": float(self.eigenvalue.real), "imag_rad_s": float(self.eigenvalue.imag),
                "decay_rate_per_s": self.decay_rate_per_s, "natural_frequency_rad_s": self.natural_frequency_rad_s,
                "damping_ratio": self.damping_ratio, "base_share": self.base_share, "axis": self.axis}


@dataclass
class LinearModes:
    """Eigen-analysis of one law's closed loop linearised at its equilibrium."""

    law: str
    gains: dict[str, float]
    modes: list[Mode]
    base_modes: dict[str, Mode]
    equilibrium_residual: float
    locked_base: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def max_real_part(self) -> float:
        """The largest Re(lambda) of all modes, 1/s (> 0: unstable)."""
        return max(mode.eigenvalue.real for mode in self.modes)

    @property
    def stable(self) -> bool:
        """Whether every eigenvalue lies in the open left half-plane."""
        return self.max_real_part < 0.0

    def to_json(self) -> dict[str, Any]:
        """Summary for JSON: the base modes, stability and the arm modes."""
        return {"law": self.law, "locked_base": self.locked_base, "stable": self.stable,
                "max_real_part_per_s": self.max_real_part, "equilibrium_residual": self.equilibrium_residual,
                "base_modes": {axis: mode.to_json() for axis, mode in self.base_modes.items()},
                "modes": [mode.to_json() for mode in self.modes], "notes": list(self.notes)}


def _displacement_residues(eigenvalues: np.ndarray, vectors: np.ndarray, coordinate: int) -> np.ndarray:
    """How strongly each eigenvalue shows in x_i(t) after a unit initial displacement of coordinate i.

    With x(0) = e_i = V c, x_i(t) = sum_k V_ik c_k exp(lambda_k t); the weight of eigenvalue k is
    |sum of V_il c_l over the l with lambda_l = lambda_k| (repeated eigenvalues summed, so the
    arbitrary basis of a repeated eigenspace does not matter), doubled for a complex pair.
    """
    initial = np.zeros(vectors.shape[0])
    initial[coordinate] = 1.0
    terms = vectors[coordinate] * np.linalg.solve(vectors, initial)
    scale = np.maximum(1.0, np.abs(eigenvalues))
    same = np.abs(eigenvalues[:, None] - eigenvalues[None, :]) < 1e-6 * scale[:, None]
    weights = np.abs(same.astype(complex) @ terms)
    return np.where(np.abs(eigenvalues.imag) > 1e-9, 2.0 * weights, weights)


def _law_params(scenario: Scenario, controller_params: Mapping[str, Any] | None) -> dict[str, Any]:
    return {**scenario.controller, **dict(controller_params or {})}


@dataclass
class LinearSystem:
    """x_dot = A (x - x0) about the equilibrium x0 = (q0[free], 0); ``free`` indexes q (the base too, unless locked)."""

    A: np.ndarray
    q0: np.ndarray
    free: np.ndarray
    mass_matrix: np.ndarray
    robot: RobotModel
    gains: dict[str, float]
    equilibrium_residual: float


def closed_loop_matrix(scenario: Scenario, law: str, controller_params: Mapping[str, Any] | None = None, *,
                       lock_base: bool = False, viscous_friction: bool = True, step: float = 1e-6) -> LinearSystem:
    """The closed loop of ``law`` in ``scenario`` linearised at its equilibrium (see the module doc).

    ``lock_base`` holds the base at b_d (b_dot = 0, its acceleration zero): the arm's own
    closed-loop dynamics on a rigid base. ``viscous_friction`` adds the joints' viscous damping
    (the guide's ``guide_viscous_ns_per_m`` of the scenario, else the model file's), which is
    linear; stiction is not. ``step`` is the central-difference step on every state coordinate.
    """
    robot = scenario.robot_model()
    stiffness = stiffness_from_config(scenario.stiffness_config, robot.nb)
    params = _law_params(scenario, controller_params)
    gains = gains_from(params)
    q_desired = np.asarray(params.get("task.q_desired_rad"), dtype=float)
    controller = make_law(law, robot, stiffness, gains, q_desired=q_desired)
    model, data = robot.model, robot.create_data()
    nb, nv = robot.nb, robot.nv
    b_rest = stiffness.rest_point(robot.weight_on_base())
    S, mass = robot.base_axes, robot.m
    weight = robot.weight_on_base()
    q0 = robot.full_q(b_rest, q_desired)
    damping = np.array(robot.model.damping, dtype=float)
    if scenario.bridge.get("guide_viscous_ns_per_m") is not None:
        damping[:nb] = float(scenario.bridge["guide_viscous_ns_per_m"])
    if not viscous_friction:
        damping[:] = 0.0
    free = np.arange(nb, nv) if lock_base else np.arange(nv)
    size = free.size
    zero = np.zeros(nv)

    def acceleration(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """q_ddot of the free coordinates: M_ff q_ddot_f = (tau - h(q, dq))_f (the others held)."""
        b, db = q[:nb], dq[:nb]
        momentum = S.T @ (mass * (pin.jacobianCenterOfMass(model, data, q) @ dq))
        state = ControlState(0.0, q[nb:].copy(), dq[nb:].copy(), b.copy(), db.copy(), momentum,
                             weight - stiffness.gradient(b), -stiffness.hessian(b) @ db)
        generalized = np.concatenate([stiffness.force(b), controller.compute(state)]) - damping * dq
        bias = pin.rnea(model, data, q, dq, zero)
        inertia = pin.crba(model, data, q)
        inertia = np.triu(inertia) + np.triu(inertia, 1).T
        return np.linalg.solve(inertia[np.ix_(free, free)], (generalized - bias)[free])

    def derivative(x: np.ndarray) -> np.ndarray:
        q, dq = q0.copy(), np.zeros(nv)
        q[free], dq[free] = x[:size], x[size:]
        return np.concatenate([x[size:], acceleration(q, dq)])

    x0 = np.concatenate([q0[free], np.zeros(size)])
    residual = float(np.linalg.norm(derivative(x0)))
    jac = np.empty((2 * size, 2 * size))
    for i in range(2 * size):
        dx = np.zeros(2 * size)
        dx[i] = step
        jac[:, i] = (derivative(x0 + dx) - derivative(x0 - dx)) / (2.0 * step)
    inertia = pin.crba(model, data, q0)
    inertia = np.triu(inertia) + np.triu(inertia, 1).T
    return LinearSystem(jac, q0, free, inertia, robot, gains, residual)


def linearize(scenario: Scenario, law: str, controller_params: Mapping[str, Any] | None = None, *,
              lock_base: bool = False, viscous_friction: bool = True, step: float = 1e-6) -> LinearModes:
    """Eigenvalues of ``law``'s closed loop in ``scenario`` linearised at the equilibrium (see module doc).

    ``lock_base`` removes the base coordinates (held at b_d, b_dot = 0): the arm's own
    closed-loop modes on a rigid base, against which the paper's "separation of bandwidths"
    is judged; ``viscous_friction`` as in :func:`closed_loop_matrix`.
    """
    system = closed_loop_matrix(scenario, law, controller_params, lock_base=lock_base,
                                viscous_friction=viscous_friction, step=step)
    jac, free, robot, residual = system.A, system.free, system.robot, system.equilibrium_residual
    nb, size = robot.nb, system.free.size
    gains = system.gains
    eigenvalues, vectors = np.linalg.eig(jac)
    M_free = system.mass_matrix[np.ix_(free, free)]
    base_idx = [i for i, j in enumerate(free) if j < nb]
    arm_idx = [i for i, j in enumerate(free) if j >= nb]
    arm_block = M_free[np.ix_(arm_idx, arm_idx)]
    modes, axis_shares = [], []
    for lam, vec in zip(eigenvalues, vectors.T, strict=True):
        if lam.imag < -1e-9:
            continue  # the conjugate of a mode already listed
        v = vec[:size]
        base_energy = np.array([float(np.real(np.conj(v[i]) * M_free[i, i] * v[i])) for i in base_idx])
        arm_energy = float(np.real(np.conj(v[arm_idx]) @ arm_block @ v[arm_idx]))
        total = float(base_energy.sum()) + arm_energy
        shares = base_energy / total if total > 0 else np.zeros(len(base_idx))
        axis = robot.base_joint_names[int(np.argmax(base_energy))] if base_idx else None
        modes.append(Mode(complex(lam), float(shares.sum()), axis))
        axis_shares.append(shares)
    base_modes: dict[str, Mode] = {}
    listed = [k for k, lam in enumerate(eigenvalues) if lam.imag >= -1e-9]
    for j, name in enumerate([] if lock_base else robot.base_joint_names):
        residues = _displacement_residues(eigenvalues, vectors, base_idx[j])[listed]
        candidates = np.flatnonzero(residues >= BASE_RESIDUE_MIN * residues.max())
        base_modes[name] = modes[min(candidates, key=lambda i: modes[i].decay_rate_per_s)]
    order = sorted(range(len(modes)), key=lambda i: (modes[i].natural_frequency_rad_s, modes[i].eigenvalue.real))
    modes = [modes[i] for i in order]
    notes = [] if residual < 1e-6 else [f"the equilibrium residual |f(x0)| = {residual:.2e} is not small"]
    return LinearModes(law, gains, modes, base_modes, residual, lock_base, notes)
