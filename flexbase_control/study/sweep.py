"""Gain studies, ``flexbase-sweep``: one gain of one law varied over a range, offline, in parallel.

For each value the scenario runs in one process (the offline closed loop of
:mod:`flexbase_control.study.experiment`, without writing a bag unless ``--keep-bags``) and its metrics
are computed with exactly the definitions of :mod:`flexbase_control.study.analysis` (settling time in the
2 % band, peak and RMS base deflection, task error, peak effort ratio). Optionally the closed
loop is also linearised about its equilibrium (:func:`linearize`) to give the base-mode
eigenvalues for that gain (with the guide's viscous friction, without its stiction): where a
mode crosses into the right half-plane the law has lost stability, whatever a finite run shows.

``DIR/sweep.json`` holds every run's figures and the best value; ``DIR/sweep.png`` plots them
against the gain. The best value is the one that settles the base fastest (release) or
deflects it least in RMS (disturbance) among the runs that neither diverged nor reached a
torque limit (peak effort ratio below 1), and whose linearised loop is stable when it was
computed: the task stiffness K_x stays the scenario's.

The linearisation (:func:`linearize`): state x = (q, q_dot), q = col(b, q_m); the arm torque
is the law's own ``compute`` on the true state (b, b_dot, p = S^T m J_c q_dot, p_dot = F(b),
p_ddot = -Hess psi(b) b_dot), the base feels the spring -grad psi(b), and q_ddot solves
M(q) q_ddot = tau - h(q, q_dot) with pinocchio's CRBA and RNEA. A = df/dx by central
differences at the equilibrium (b_d, q_d, 0). The base mode of an axis is the slowest-decaying
mode that shows (with at least BASE_RESIDUE_MIN of the largest weight) in the base's free
response to a displacement of that axis: the mode that decides how fast the base settles.
Base and arm modes mix where their frequencies meet, so a mode's kinetic-energy share of the
base (``base_share``) is reported too. The joints' viscous friction (the guide's) is in the
model unless asked otherwise; not modelled: stiction, the torque guard's limits and rate
limit, the 3 kHz sampling and the estimator: the eigenvalues are those of the ideal
continuous-time loop on the true state.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flexbase_control.core.laws import make_law
from flexbase_control.core.laws.base import ControlState
from flexbase_control.core.laws.params import GAIN_SPECS, LAW_NAMES, LawParameterError, check_gain, gains_from
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import stiffness_from_config
from flexbase_control.study.analysis import FACT_KEYS, RunData, ScenarioFacts, jsonable, metrics_from_run, task_errors
from flexbase_control.study.experiment import SCENARIOS, ExperimentError, OfflineLoop, Scenario
from flexbase_control.topics import TOPIC_BASE_TRUTH, TOPIC_EFFORT_COMMANDS

#: the base truth is sampled at this rate, as run_offline records it (so the metrics agree)
BASE_SAMPLE_RATE_HZ = 1000.0
#: a run whose peak effort ratio reaches this used a torque limit (the guard clamps at 1.0)
EFFORT_LIMIT_RATIO = 1.0 - 1e-6
#: the sweepable gains of each law: the task stiffness, the impedance (CI holds the pose before
#: the law is enabled, so it matters to every law in the release) and the law's own group
SHARED_GROUPS = ("task", "impedance")
#: a mode counts as a base mode of an axis when it carries at least this fraction (of the largest
#: weight) of the base's free response to a displacement of that axis
BASE_RESIDUE_MIN = 0.1


class SweepError(ValueError):
    """A sweep that cannot run as asked; the message names the option."""


# ---------------------------------------------------------------------------------------------
# one offline run, metrics in memory

@dataclass
class OfflineOutcome:
    """One law's offline run: its metrics (analysis definitions), why it stopped early, and costs."""

    law: str
    metrics: dict[str, Any]
    diverged_reason: str | None
    simulated_s: float
    wall_s: float
    run: RunData | None = None


def simulate(scenario: Scenario, law: str, *, duration_s: float, state_source: str = "truth",
             controller_params: Mapping[str, Any] | None = None, keep_run: bool = False,
             loop_hook: Callable[[OfflineLoop], None] | None = None) -> OfflineOutcome:
    """Run ``law`` through ``scenario`` offline and compute its metrics without writing a bag.

    The signals are sampled as :func:`flexbase_control.study.experiment.run_offline` records them
    (base truth at 1 kHz, joints and commanded torques at the control rate), and the metrics
    come from :func:`flexbase_control.study.analysis.metrics_from_run`, so they equal those of the
    bag of the same run. ``keep_run`` keeps the RunData (signals) in the outcome; ``loop_hook``
    is called with the loop before the first step (to alter the plant for a sensitivity check).
    """
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise SweepError(f"duration_s: expected a positive number of seconds, got {duration_s!r}")
    loop = OfflineLoop(scenario, law, state_source=state_source, controller_params=dict(controller_params or {}))
    if loop_hook is not None:
        loop_hook(loop)
    robot, plant = loop.robot, loop.plant
    steps = round(duration_s * loop.rate_hz)
    base_every = max(1, round(loop.rate_hz / BASE_SAMPLE_RATE_HZ))
    t_joint = np.empty(steps)
    q_m = np.empty((steps, robot.n))
    tau = np.empty((steps, robot.n))
    t_base: list[float] = []
    b: list[np.ndarray] = []
    reason = None
    wall0 = time.perf_counter()
    count = 0
    for k in range(steps):
        rec = loop.step()
        t_joint[k], q_m[k], tau[k] = rec.t_s, rec.q_m, rec.tau
        count = k + 1
        if k % base_every == 0:
            t_base.append(rec.t_s)
            b.append(rec.b)
        reason = loop.diverged()
        if reason is not None:
            break
    wall = time.perf_counter() - wall0
    t_joint, q_m, tau = t_joint[:count], q_m[:count], tau[:count]
    t_b, b_arr = np.array(t_base), np.array(b).reshape(-1, robot.nb)
    facts = ScenarioFacts(
        law=law, scenario=scenario.name, model_file=Path(scenario.model_file).name, b_rest_m=plant.b_rest.copy(),
        base_axes=robot.base_axes, q_desired_rad=np.asarray(scenario.controller["task.q_desired_rad"], dtype=float),
        effort_limits_nm=robot.effort_limits, t_start_s=scenario.start_s, diverged=reason is not None,
        stiffness=scenario.stiffness_config)
    facts.source = dict.fromkeys(FACT_KEYS, "offline run")
    run = RunData(bag_path=Path(f"<offline {scenario.name} {law}>"), name=law, facts=facts,
                  base_topic=TOPIC_BASE_TRUTH, base_t_s=t_b, base_b_m=b_arr, deflection_m=b_arr - plant.b_rest,
                  base_axis_names=list(robot.base_joint_names), robot=robot, effort_topic=TOPIC_EFFORT_COMMANDS,
                  effort_t_s=t_joint, effort_nm=tau, effort_joint_names=list(robot.arm_joint_names))
    b_at_joints = np.column_stack([np.interp(t_joint, t_b, b_arr[:, j]) for j in range(robot.nb)])
    run.task = task_errors(robot, t_joint, q_m, b_at_joints, facts.q_desired_rad, facts.b_rest_m)
    metrics = metrics_from_run(run)
    return OfflineOutcome(law, metrics, reason, plant.time_s, wall, run if keep_run else None)


# ---------------------------------------------------------------------------------------------
# linearised closed loop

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
    robot = RobotModel(scenario.model_file)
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


# ---------------------------------------------------------------------------------------------
# worker processes

def worker_start_method() -> str:
    """"fork" on Linux when this process has no ROS middleware loaded, else "spawn".

    A forked child inherits only the forking thread: the DDS threads of an rclpy process would be
    missing there with their locks possibly held, so such a process spawns its workers.
    """
    if sys.platform.startswith("linux") and "rclpy" not in sys.modules:
        return "fork"
    return "spawn"


class Workers:
    """``jobs`` worker processes for independent runs.

    ``jobs == 1`` runs everything in the calling process. Use as a context manager; ``map``
    returns the results in the order of the inputs. Workers are forked where that is safe
    (see :func:`worker_start_method`): they start with the package already imported, which
    saves each about half a second; otherwise spawned, each importing the package afresh.
    """

    def __init__(self, jobs: int):
        self.jobs = check_jobs(jobs)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Workers:
        if self.jobs > 1:
            method = worker_start_method()
            if method == "fork":
                # the compiled kernels, loaded here once, are inherited by every forked worker (each would
                # otherwise load numba's cache itself, about half a second, inside the run)
                from flexbase_control.core.controller import compile_kernels

                compile_kernels()
            context = multiprocessing.get_context(method)
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=context)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def map(self, function: Callable[[Any], Any], items: Sequence[Any],
            progress: Callable[[Any], None] | None = None) -> list[Any]:
        """[function(item) for item in items], in parallel when there are workers."""
        results = []
        iterator = map(function, items) if self._pool is None or len(items) < 2 else self._pool.map(function, items)
        for result in iterator:
            results.append(result)
            if progress is not None:
                progress(result)
        return results


# ---------------------------------------------------------------------------------------------
# the sweep

@dataclass(frozen=True)
class SweepTask:
    """One value of a sweep, as sent to a worker process."""

    scenario: Scenario
    law: str
    param: str
    value: float
    duration_s: float
    state_source: str
    linear: bool
    bag_dir: str | None = None


def run_point(task: SweepTask) -> dict[str, Any]:
    """Run one value of a sweep (in a worker process); its figures as a JSON-ready dict."""
    params = {task.param: task.value}
    point: dict[str, Any] = {"value": task.value}
    try:
        if task.bag_dir is not None:
            from flexbase_control.study.analysis import compute_metrics
            from flexbase_control.study.experiment import run_offline

            out = Path(task.bag_dir) / f"{task.param}={task.value:g}"
            result = run_offline(task.scenario, task.law, out, duration_s=task.duration_s,
                                 state_source=task.state_source, controller_params=params)
            metrics = compute_metrics(result.bag)
            reason = result.notes[0] if result.notes else None
            wall = result.wall_s
            point["bag"] = str(result.bag)
        else:
            outcome = simulate(task.scenario, task.law, duration_s=task.duration_s,
                               state_source=task.state_source, controller_params=params)
            metrics, reason, wall = outcome.metrics, outcome.diverged_reason, outcome.wall_s
    except (ExperimentError, LawParameterError, ValueError) as exc:
        point.update(error=f"{type(exc).__name__}: {exc}", diverged=True)
        return point
    point.update(summary(metrics))
    point.update(diverged_reason=reason, wall_s=wall)
    if task.linear:
        modes = linearize(task.scenario, task.law, params)
        point["linear"] = {"stable": modes.stable, "max_real_part_per_s": modes.max_real_part,
                           "base_decay_rate_per_s": min(m.decay_rate_per_s for m in modes.base_modes.values()),
                           "base_modes": {axis: mode.to_json() for axis, mode in modes.base_modes.items()}}
    return point


SUMMARY_KEYS = ("diverged", "base_settling_time_s", "not_settled", "base_settling_time_1mm_s",
                "base_peak_deflection_m", "base_rms_deflection_m", "base_damping_ratio_log_decrement",
                "max_effort_ratio", "max_effort_ratio_joint", "task_position_error_rms_m",
                "task_position_error_max_m", "task_position_error_inertial_rms_m",
                "task_position_error_inertial_max_m", "task_orientation_error_rms_rad")


def summary(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The metrics a sweep reports, from a full metrics dict."""
    return {key: metrics.get(key) for key in SUMMARY_KEYS}


def objective(point: Mapping[str, Any], scenario: str) -> float:
    """What a sweep minimises: settling time (release) or RMS base deflection (disturbance); inf if unusable.

    Unusable: an error, a diverged run, a run that reached a torque limit, a gain whose
    linearised loop is unstable (a finite run may not show it yet), or (release) a run that
    did not settle.
    """
    if point.get("error") or point.get("diverged"):
        return math.inf
    if point.get("linear") is not None and not point["linear"].get("stable", True):
        return math.inf
    ratio = point.get("max_effort_ratio")
    if ratio is None or ratio >= EFFORT_LIMIT_RATIO:
        return math.inf
    value = point.get("base_settling_time_s") if scenario == "release" else point.get("base_rms_deflection_m")
    return math.inf if value is None else float(value)


def best_point(points: Sequence[Mapping[str, Any]], scenario: str) -> Mapping[str, Any] | None:
    """The point with the smallest objective (ties: the smaller RMS deflection), or None if none is usable."""
    usable = [p for p in points if math.isfinite(objective(p, scenario))]
    if not usable:
        return None
    return min(usable, key=lambda p: (objective(p, scenario), p.get("base_rms_deflection_m") or math.inf))


def run_sweep(scenario: Scenario, law: str, param: str, values: Sequence[float], *, duration_s: float,
              state_source: str = "truth", jobs: int = 1, linear: bool = True, bag_dir: Path | None = None,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the sweep (``jobs`` worker processes; 1 = in this process); the JSON-ready result."""
    check_sweep_param(law, param)
    values = check_values(param, values)
    check_jobs(jobs)
    tasks = [SweepTask(scenario, law, param, value, duration_s, state_source, linear,
                       None if bag_dir is None else str(bag_dir)) for value in values]
    wall0 = time.perf_counter()
    report = None if progress is None else (lambda point: progress(_progress_line(law, param, point)))
    with Workers(min(jobs, len(tasks))) as workers:
        points = workers.map(run_point, tasks, report)
    best = best_point(points, scenario.name)
    spec = GAIN_SPECS[param]
    return {"law": law, "param": param, "param_description": spec.description, "scenario": scenario.name,
            "state_source": state_source, "duration_s": duration_s, "scenario_value": scenario.controller.get(param),
            "objective": "base_settling_time_s" if scenario.name == "release" else "base_rms_deflection_m",
            "effort_limit_ratio": EFFORT_LIMIT_RATIO, "points": points,
            "best": None if best is None else dict(best), "wall_s": time.perf_counter() - wall0, "jobs": jobs}


def _progress_line(law: str, param: str, point: Mapping[str, Any]) -> str:
    if point.get("error"):
        return f"[{law}] {param} = {point['value']:g}: error {point['error']}"
    settle = point.get("base_settling_time_s")
    status = "DIVERGED" if point.get("diverged") else "ok"
    return (f"[{law}] {param} = {point['value']:g}: {status}, settling "
            f"{'-' if settle is None else f'{settle:.3f} s'}, RMS deflection "
            f"{1e3 * (point.get('base_rms_deflection_m') or math.nan):.2f} mm, peak effort ratio "
            f"{point.get('max_effort_ratio') or math.nan:.2f}")


# ---------------------------------------------------------------------------------------------
# validation

def check_jobs(jobs: Any) -> int:
    """The number of worker processes, refusing anything but an integer >= 1."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise SweepError(f"--jobs: expected an integer >= 1, got {jobs!r}")
    return jobs


def check_sweep_param(law: str, param: str) -> None:
    """Refuse an unknown law, an unknown gain, or a gain the law does not use."""
    if law not in LAW_NAMES:
        raise SweepError(f"--law: unknown law {law!r} (known: {', '.join(LAW_NAMES)})")
    if param not in GAIN_SPECS:
        raise SweepError(f"--param: unknown gain {param!r} (known: {', '.join(GAIN_SPECS)})")
    group = param.split(".", 1)[0]
    if group not in (*SHARED_GROUPS, law):
        usable = [name for name in GAIN_SPECS if name.split(".", 1)[0] in (*SHARED_GROUPS, law)]
        raise SweepError(f"--param: {param} is not a gain of {law} (its gains: {', '.join(usable)})")


def check_values(param: str, values: Sequence[Any]) -> list[float]:
    """The values as floats, each a valid value of ``param``; refuses none and duplicates."""
    if not values:
        raise SweepError("--values: give at least one value")
    checked = []
    for value in values:
        try:
            checked.append(check_gain(param, value))
        except LawParameterError as exc:
            raise SweepError(f"--values: {exc}") from None
    if len(set(checked)) != len(checked):
        raise SweepError(f"--values: a value is listed twice: {checked}")
    return checked


def parse_values(text: str) -> list[float]:
    """'0,1e-3, 2e-3' -> [0.0, 0.001, 0.002]; a clear error for anything that is not a number."""
    parts = [part.strip() for part in text.split(",")]
    if not any(parts):
        raise argparse.ArgumentTypeError("expected comma-separated numbers, got nothing")
    values = []
    for part in parts:
        if not part:
            raise argparse.ArgumentTypeError(f"empty entry in {text!r}")
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {part!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"not a finite number: {part!r}")
        values.append(value)
    return values


# ---------------------------------------------------------------------------------------------
# figure

def figure_sweep(result: Mapping[str, Any]) -> Figure:
    """Settling time, RMS base deflection, peak effort ratio, task error and base-mode decay vs the gain."""
    points = sorted(result["points"], key=lambda p: p["value"])
    x = np.array([p["value"] for p in points])

    def column(key: str, scale: float = 1.0) -> np.ndarray:
        return np.array([math.nan if p.get(key) is None else scale * p[key] for p in points], dtype=float)

    panels = [("base_settling_time_s", 1.0, "settling time, 2 % band (s)"),
              ("base_rms_deflection_m", 1e3, "RMS base deflection (mm)"),
              ("max_effort_ratio", 1.0, "peak |tau_i| / limit_i (-)"),
              ("task_position_error_max_m", 1e3, "max task position error (mm)")]
    has_linear = any("linear" in p for p in points)
    fig = Figure(figsize=(8, 2.2 * (len(panels) + has_linear) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels) + has_linear, 1, sharex=True, squeeze=False)[:, 0]
    diverged = np.array([bool(p.get("diverged") or p.get("error")) for p in points])
    unsettled = np.array([p.get("base_settling_time_s") is None for p in points]) & ~diverged
    for ax, (key, scale, label) in zip(axes, panels, strict=False):
        y = column(key, scale)
        ax.plot(x[~diverged], y[~diverged], "o-", lw=1.0, ms=4)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for ax in axes[: len(panels)]:
        for value in x[diverged]:
            ax.axvline(value, color="tab:red", lw=1.0, ls="--")
    if diverged.any():
        axes[0].plot([], [], color="tab:red", ls="--", label="diverged")
    if unsettled.any():
        top = np.nanmax(column("base_settling_time_s")) if np.isfinite(column("base_settling_time_s")).any() else 1.0
        axes[0].plot(x[unsettled], np.full(unsettled.sum(), top), "^", color="tab:orange", label="not settled")
    axes[2].axhline(1.0, color="0.4", lw=0.8, ls=":", label="torque limit")
    if has_linear:
        linear = [p.get("linear") for p in points]
        decay = np.array([math.nan if lin is None else lin["base_decay_rate_per_s"] for lin in linear])
        unstable = np.array([lin is not None and not lin["stable"] for lin in linear])
        ax = axes[-1]
        ax.plot(x, decay, "s-", lw=1.0, ms=4, color="tab:purple", label="slowest base mode")
        if unstable.any():
            ax.plot(x[unstable], decay[unstable], "s", ms=7, color="tab:red", label="closed loop unstable")
        ax.axhline(0.0, color="tab:red", lw=0.8)
        ax.set_ylabel("linear: -Re(lambda) (1/s)")
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.3)
    best = result.get("best")
    if best is not None:
        for ax in axes:
            ax.axvline(best["value"], color="tab:green", lw=1.0, ls="-.")
        axes[0].plot([], [], color="tab:green", ls="-.", label=f"best {best['value']:g}")
    paper = result.get("scenario_value")
    if isinstance(paper, int | float):
        for ax in axes:
            ax.axvline(paper, color="0.3", lw=0.8, ls=":")
        axes[0].plot([], [], color="0.3", ls=":", label=f"preset {paper:g}")
    for ax in axes[:3]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel(f"{result['param']} ({GAIN_SPECS[result['param']].description})")
    fig.suptitle(f"{result['law'].upper()} gain sweep, {result['scenario']} scenario, {result['state_source']} state, "
                 f"{result['duration_s']:g} s")
    return fig


# ---------------------------------------------------------------------------------------------
# command line

def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-sweep."""
    parser = argparse.ArgumentParser(
        prog="flexbase-sweep",
        description="Run the offline experiment over a range of one gain of one law (in parallel) and plot "
                    "settling time, peak effort ratio and task error against it: DIR/sweep.json, DIR/sweep.png.")
    parser.add_argument("--law", choices=LAW_NAMES, required=True)
    parser.add_argument("--param", required=True, metavar="NAME",
                        help="dotted gain name, e.g. pa.kp_s_per_kg, lvd.kb_n_per_m, ivd.d_b_ns_per_m")
    parser.add_argument("--values", type=parse_values, required=True, metavar="V1,V2,...")
    parser.add_argument("--scenario", choices=SCENARIOS, default="release")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds per run (default: the scenario preset's)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default: out/sweep-<law>-<param>)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                        help="worker processes (default: the number of cores)")
    parser.add_argument("--state", choices=("truth", "estimated"), default="truth",
                        help="base state from the simulator's truth (default) or the estimator")
    parser.add_argument("--config", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter files, applied after the preset (repeatable)")
    parser.add_argument("--no-linear", action="store_true", help="skip the linearised base-mode eigenvalues")
    parser.add_argument("--keep-bags", action="store_true", help="write a bag per value under DIR/bags")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-sweep``; exit code 2 for bad options, 1 when nothing could run."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_sweep_param(args.law, args.param)
        values = check_values(args.param, args.values)
        check_jobs(args.jobs)
        scenario = Scenario.load(args.scenario, args.config)
        duration = scenario.duration_s(args.duration)
    except (SweepError, ExperimentError) as exc:
        parser.error(str(exc))
    out: Path = args.out or Path("out") / f"sweep-{args.law}-{args.param.replace('.', '-')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out: cannot create {out}: {exc.strerror}")
    print(f"[{args.law}] sweeping {args.param} over {values} in the {args.scenario} scenario, {duration:g} s each, "
          f"{args.state} state, {min(args.jobs, len(values))} process(es)", flush=True)
    result = run_sweep(scenario, args.law, args.param, values, duration_s=duration, state_source=args.state,
                       jobs=args.jobs, linear=not args.no_linear, bag_dir=out / "bags" if args.keep_bags else None,
                       progress=lambda line: print(line, flush=True))
    result["command"] = "flexbase-sweep " + " ".join(sys.argv[1:] if argv is None else argv)
    target = out / "sweep.json"
    target.write_text(json.dumps(jsonable(result), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    figure = out / "sweep.png"
    figure_sweep(result).savefig(figure, dpi=110)
    best = result["best"]
    if best is None:
        print("no value was usable (every run diverged, reached a torque limit or did not settle)")
    else:
        print(f"best {args.param} = {best['value']:g}: settling {best.get('base_settling_time_s')}, RMS deflection "
              f"{best.get('base_rms_deflection_m')}, peak effort ratio {best.get('max_effort_ratio')}")
    print(f"wrote {target} and {figure}")
    errors = [p for p in result["points"] if p.get("error")]
    return 1 if len(errors) == len(result["points"]) else 0


if __name__ == "__main__":
    sys.exit(main())
