# SPDX-License-Identifier: BSD-3-Clause
"""One controller cycle without ROS: the law under test, CI holding the pose, the watchdog and the guard.

The ROS controller node and the offline experiment both drive this class, so a law cannot
tell which transport feeds it.  Each cycle picks a mode:

- ``safe``: joint states are stale (or a law failed): gravity compensation with joint damping;
- ``hold``: the enable condition has not been met yet: CI holds the arm's pose;
- ``fallback``: the law needs the base state but the estimate is stale or ``lost``: CI holds the pose;
- ``run``: the selected law;
- ``handover``: the node is being deactivated: gravity compensation with joint damping (the safe
  mode's torque) for a while, reached within the rate limit, before the commands stop.

Whatever the mode, the torque leaves through the :class:`~flexbase_control.core.safety.TorqueGuard`
(finite, within limits, within the rate limit), so a mode or law change never jumps.
Parameter changes are validated completely before anything is swapped, and are swapped
at the start of a cycle.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.laws import LAW_NAMES, ControlState, Law, Task, make_law
from flexbase_control.core.laws.params import LawParameterError, check_law_name, flatten, gains_from
from flexbase_control.core.model import RobotModel
from flexbase_control.core.safety import SafetyConfig, SafetyConfigError, TorqueGuard, all_finite
from flexbase_control.core.stiffness import Stiffness

MODE_SAFE, MODE_HOLD, MODE_FALLBACK, MODE_RUN, MODE_HANDOVER = "safe", "hold", "fallback", "run", "handover"
USABLE_HEALTH = ("ok", "degraded")

#: the pose both scenarios hold: MIRO-like arm bent over the base (assumption; the paper does not give it)
DEFAULT_Q_DESIRED_RAD = (0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0)


class ControllerConfigError(ValueError):
    """An invalid controller parameter; the message starts with the parameter's name."""


@dataclass(frozen=True)
class EnableCondition:
    """When the law under test takes over from CI (it stays enabled once it did).

    mode ``always``; ``base_above`` / ``base_below``: when base coordinate ``axis`` minus its
    rest point rises above / falls below ``threshold_m`` (the release experiment enables the
    law when the base passes -7.0 cm on its way up: ``base_above``, -0.07).
    """

    mode: str = "always"
    axis: int = 0
    threshold_m: float = 0.0

    @classmethod
    def from_params(cls, params: Mapping[str, Any], nb: int) -> EnableCondition:
        """Read ``enable.mode``, ``enable.axis`` and ``enable.threshold_m``."""
        mode = params.get("enable.mode", "always")
        if mode not in ("always", "base_above", "base_below"):
            raise ControllerConfigError(f"enable.mode: expected always, base_above or base_below, got {mode!r}")
        axis = params.get("enable.axis", 0)
        if isinstance(axis, bool) or not isinstance(axis, int) or not 0 <= axis < nb:
            raise ControllerConfigError(f"enable.axis: expected an integer in [0, {nb - 1}], got {axis!r}")
        threshold = params.get("enable.threshold_m", 0.0)
        if isinstance(threshold, bool) or not isinstance(threshold, int | float) or not math.isfinite(threshold):
            raise ControllerConfigError(f"enable.threshold_m: expected a finite number, got {threshold!r}")
        return cls(mode, axis, float(threshold))

    def met(self, b_relative: np.ndarray) -> bool:
        """Is the condition met for the base at b_relative = b - b_d?"""
        if self.mode == "always":
            return True
        value = b_relative[self.axis]
        return bool(value > self.threshold_m) if self.mode == "base_above" else bool(value < self.threshold_m)


@dataclass
class BaseInput:
    """The latest base and momentum estimate as the controller received it."""

    b: np.ndarray
    db: np.ndarray
    p: np.ndarray
    dp: np.ndarray
    ddp: np.ndarray
    health: str = "ok"


def safety_config_from(params: Mapping[str, Any]) -> SafetyConfig:
    """SafetyConfig from the ``safety.*`` parameters (defaults where absent)."""
    names = {"effort_limit_scale", "max_effort_rate_nm_per_s", "joint_state_timeout_s",
             "base_state_timeout_s", "safe_mode_damping_nms_per_rad"}
    given = {key.split(".", 1)[1]: value for key, value in params.items() if key.startswith("safety.")}
    unknown = set(given) - names
    if unknown:
        raise ControllerConfigError(f"safety.{sorted(unknown)[0]}: unknown parameter (known: {sorted(names)})")
    return SafetyConfig(**given)


class _LawSet:
    """The four laws built from one set of gains, sharing one Coordinates and one Task."""

    def __init__(self, robot: RobotModel, stiffness: Stiffness, gains: dict[str, float], task: Task,
                 coords: Coordinates, backend: str):
        self.gains = gains
        self.laws: dict[str, Law] = {name: make_law(name, robot, stiffness, gains, q_desired=task.q_desired,
                                                    coords=coords, task=task, backend=backend) for name in LAW_NAMES}
        # the compiled laws hand their torque over as a view of the shared workspace (the guard copies it)
        self.torque = {name: law.torque_into_work if law.backend == "compiled" else law.compute
                       for name, law in self.laws.items()}


class ControllerCore:
    """The controller's cycle: ``step(...) -> tau`` at ``rate_hz``, with run-time law and gain changes.

    ``backend`` 'compiled' (default) runs the laws and the guard through the numba kernels, compiled or
    loaded from their cache here, before the first cycle; 'reference' runs the numpy reference.
    """

    def __init__(self, robot: RobotModel, stiffness: Stiffness, params: Mapping[str, Any] | None = None,
                 *, rate_hz: float = 3000.0, backend: str = "compiled"):
        params = flatten(params or {})
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not (
                math.isfinite(rate_hz) and rate_hz > 0):
            raise ControllerConfigError(f"rate_hz: expected a positive number, got {rate_hz!r}")
        self.robot = robot
        self.stiffness = stiffness
        self.dt_s = 1.0 / rate_hz
        self.law_name = check_law_name(params.get("law", "pa"))
        q_desired = params.get("task.q_desired_rad", DEFAULT_Q_DESIRED_RAD)
        self.task = Task(robot, q_desired)
        self.coords = Coordinates(robot)
        self.backend = backend
        self._laws = _LawSet(robot, stiffness, gains_from(params), self.task, self.coords, backend)
        # a spring model the kernels do not know runs the reference laws, which leave the finite check to the core
        self._compiled = self._laws.laws["ci"].backend == "compiled"
        try:
            self.safety = safety_config_from(params)
        except SafetyConfigError as exc:
            raise ControllerConfigError(str(exc)) from None
        self.enable = EnableCondition.from_params(params, robot.nb)
        self.guard = TorqueGuard(robot.effort_limits, self.safety, self.dt_s)
        self.b_rest = stiffness.rest_point(robot.weight_on_base())
        self.enabled = self.enable.mode == "always"
        self.mode = MODE_HOLD
        self.mode_counts = dict.fromkeys((MODE_SAFE, MODE_HOLD, MODE_FALLBACK, MODE_RUN, MODE_HANDOVER), 0)
        #: set while the node hands over (deactivation): every cycle is a handover cycle
        self.handing_over = False
        self.law_failures = 0
        self.last_failure = ""
        self._pending: tuple[str, _LawSet] | None = None
        self._primed = False
        self._lock = threading.Lock()
        zeros = np.zeros(robot.nb)
        self._hold_state = ControlState(0.0, np.zeros(robot.n), np.zeros(robot.n), self.b_rest.copy(),
                                        zeros.copy(), zeros.copy(), zeros.copy(), zeros.copy())
        # the state handed to a law that uses the base, refilled each cycle rather than built anew
        self._base_state = ControlState(0.0, np.zeros(robot.n), np.zeros(robot.n), zeros.copy(), zeros.copy(),
                                        zeros.copy(), zeros.copy(), zeros.copy())

    # ------------------------------------------------------------------ configuration
    @property
    def gains(self) -> dict[str, float]:
        """The gains in force."""
        return dict(self._laws.gains)

    @property
    def law(self) -> Law:
        """The law under test (not necessarily the one running: see ``mode``)."""
        return self._laws.laws[self.law_name]

    def update_parameters(self, changes: Mapping[str, Any]) -> None:
        """Validate ``law`` and gain changes completely, then queue them for the next cycle.

        Raises LawParameterError (naming the parameter) and leaves everything in force
        untouched when any value is invalid.
        """
        changes = flatten(changes)
        unknown = [name for name in changes if name != "law" and name.split(".", 1)[0] not in
                   ("task", "impedance", "ivd", "lvd", "pa")]
        if unknown:
            raise LawParameterError(f"{unknown[0]}: not a run-time parameter of the control law")
        if "task.q_desired_rad" in changes:
            raise LawParameterError("task.q_desired_rad: the task pose cannot change at run time")
        with self._lock:
            pending_name, pending_set = self._pending or (self.law_name, self._laws)
            law_name = check_law_name(changes.get("law", pending_name))
            gains = gains_from({**pending_set.gains, **{k: v for k, v in changes.items() if k != "law"}})
            law_set = pending_set if gains == pending_set.gains else _LawSet(
                self.robot, self.stiffness, gains, self.task, self.coords, self.backend)
            self._pending = (law_name, law_set)

    def set_task_pose(self, q_desired: Any) -> None:
        """Take the task x_d from the arm configuration ``q_desired`` (n,), from the next cycle on.

        The laws are rebuilt around the new task (their compiled kernels are loaded already, so this
        takes milliseconds, never inside a cycle); LawParameterError for a configuration outside the
        joint range. Queued like a parameter change, with any change still pending.
        """
        task = Task(self.robot, q_desired)
        with self._lock:
            law_name, pending_set = self._pending or (self.law_name, self._laws)
            self.task = task
            self._pending = (law_name, _LawSet(self.robot, self.stiffness, pending_set.gains, task, self.coords,
                                               self.backend))

    def restart(self) -> None:
        """Start again as after construction, keeping the law, the gains, the task and the enable state.

        The first command after it is again the gravity torque where the arm stands (a controller that
        is activated again takes over from whatever held the arm meanwhile), and no handover is on.
        """
        self._primed = False
        self.handing_over = False

    def _apply_pending(self) -> None:
        if self._pending is None:  # the usual cycle: no lock taken (reading a reference is atomic)
            return
        with self._lock:
            if self._pending is not None:
                self.law_name, self._laws = self._pending
                self._pending = None

    # ------------------------------------------------------------------ the cycle
    def select_mode(self, base: BaseInput | None, joint_age_s: float, base_age_s: float) -> str:
        """The mode of this cycle from the freshness of the inputs and the enable condition."""
        if self.handing_over:
            return MODE_HANDOVER
        if not joint_age_s <= self.safety.joint_state_timeout_s:  # also catches NaN ages
            return MODE_SAFE
        base_usable = (base is not None and base_age_s <= self.safety.base_state_timeout_s
                       and base.health in USABLE_HEALTH)
        if not self.enabled and base_usable and self.enable.met(base.b - self.b_rest):
            self.enabled = True
        if not self.enabled:
            return MODE_HOLD
        if self.law.uses_base_state and not base_usable:
            return MODE_FALLBACK
        return MODE_RUN

    def step(self, t_s: float, q_m: np.ndarray, dq_m: np.ndarray, base: BaseInput | None,
             joint_age_s: float = 0.0, base_age_s: float = 0.0) -> np.ndarray:
        """The guarded torque of this cycle (n,): always finite, within limits and the rate limit."""
        self._apply_pending()
        mode = self.select_mode(base, joint_age_s, base_age_s)
        raw = None
        if mode not in (MODE_SAFE, MODE_HANDOVER):
            try:
                raw = self._law_torque(mode, t_s, q_m, dq_m, base)
                # a compiled law returns None for a torque that is not finite (its kernel checked every entry)
                if raw is None or not (self._compiled or all_finite(raw)):
                    self.law_failures += 1
                    self.last_failure = "non-finite torque"
                    raw = None
            except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
                self.law_failures += 1
                self.last_failure = f"{type(exc).__name__}: {exc}"
                raw = None
            if raw is None:
                mode = MODE_SAFE
        if mode in (MODE_SAFE, MODE_HANDOVER):
            raw = self._safe_torque(q_m, dq_m)
        if not self._primed:
            # the first command holds the arm where it is (gravity compensation), as a robot's drives do when
            # they take over from the brakes; the rate limit then governs every change from there
            self._primed = True
            self.guard.reset(self._safe_torque(q_m, np.zeros_like(dq_m)))
        self.mode = mode
        self.mode_counts[mode] += 1
        return self.guard.apply(raw)

    def _law_torque(self, mode: str, t_s: float, q_m: np.ndarray, dq_m: np.ndarray,
                    base: BaseInput | None) -> np.ndarray:
        laws = self._laws
        if mode == MODE_RUN:
            name = self.law_name
            if laws.laws[name].uses_base_state:
                state = self._base_state
                state.t_s, state.q_m, state.dq_m = t_s, q_m, dq_m
                state.b, state.db, state.p, state.dp, state.ddp = base.b, base.db, base.p, base.dp, base.ddp
            else:
                state = self._base_free_state(t_s, q_m, dq_m)
            return laws.torque[name](state)
        return laws.torque["ci"](self._base_free_state(t_s, q_m, dq_m))

    def _base_free_state(self, t_s: float, q_m: np.ndarray, dq_m: np.ndarray) -> ControlState:
        state = self._hold_state
        state.t_s, state.q_m, state.dq_m = t_s, q_m, dq_m
        return state

    def _safe_torque(self, q_m: np.ndarray, dq_m: np.ndarray) -> np.ndarray:
        """Gravity compensation with joint damping, from the last joint state (held if it is not finite)."""
        if not (np.all(np.isfinite(q_m)) and np.all(np.isfinite(dq_m))):
            return self.guard.previous.copy()
        coords = self.coords
        coords.update(self.robot.full_q(self.b_rest, q_m), np.concatenate([np.zeros(self.robot.nb), dq_m]),
                      with_transform=False)
        return coords.g[self.robot.nb:] - self.safety.safe_mode_damping_nms_per_rad * dq_m


def compile_kernels(model_files: tuple[str, ...] = ("miro_linear_guide.xml", "miro_flexbase_3d.xml")) -> float:
    """Compile every numba kernel of the control laws and the estimator (or load them from numba's on-disk
    cache) for the shipped models; the seconds it took.

    A process that builds a ControllerCore compiles the laws' kernels itself; this warms the cache once, so
    that processes started afterwards (the nodes of an experiment, a test session's nodes) only load it.
    """
    import time

    from flexbase_control.core import estimation_imm, estimation_kernels
    from flexbase_control.core.stiffness import LinearStiffness

    started = time.perf_counter()
    for name in model_files:
        robot = RobotModel(name)
        ControllerCore(robot, LinearStiffness(2260.0, robot.nb))
    estimation_kernels.warm_up()
    estimation_imm.warm_up()
    return time.perf_counter() - started
