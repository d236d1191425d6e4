# SPDX-License-Identifier: BSD-3-Clause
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
The linearisation is flexbase_control.study.linear.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flexbase_control.core.laws.params import GAIN_SPECS, LAW_NAMES, LawParameterError, check_gain
from flexbase_control.study.analysis import FACT_KEYS, RunData, ScenarioFacts, metrics_from_run, task_errors
from flexbase_control.study.executor import Executor, check_jobs, open_executor
from flexbase_control.study.experiment import ExperimentError, OfflineLoop, Scenario, StepRecord, drive
from flexbase_control.study.linear import linearize
from flexbase_control.study.progress import SimulatedTime
from flexbase_control.study.wording import millimetres, ratio, settling
from flexbase_control.topics import TOPIC_BASE_TRUTH, TOPIC_EFFORT_COMMANDS

#: the base truth is sampled at this rate, as run_offline records it (so the metrics agree)
BASE_SAMPLE_RATE_HZ = 1000.0
#: a run whose peak effort ratio reaches this used a torque limit (the guard clamps at 1.0)
EFFORT_LIMIT_RATIO = 1.0 - 1e-6
#: the sweepable gains of each law: the task stiffness, the impedance (CI holds the pose before
#: the law is enabled, so it matters to every law in the release) and the law's own group
SHARED_GROUPS = ("task", "impedance")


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
    count = 0

    def record(k: int, rec: StepRecord) -> None:
        nonlocal count
        t_joint[k], q_m[k], tau[k] = rec.t_s, rec.q_m, rec.tau
        count = k + 1
        if k % base_every == 0:
            t_base.append(rec.t_s)
            b.append(rec.b)

    wall0 = time.perf_counter()
    reason = drive(loop, duration_s, record)
    wall = time.perf_counter() - wall0
    t_joint, q_m, tau = t_joint[:count], q_m[:count], tau[:count]
    t_b, b_arr = np.array(t_base), np.array(b).reshape(-1, robot.nb)
    facts = ScenarioFacts(
        law=law, scenario=scenario.name, model_file=Path(scenario.plant_model_file).name, b_rest_m=plant.b_rest.copy(),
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
            wall, simulated = result.wall_s, result.simulated_s
            point["bag"] = str(result.bag)
        else:
            outcome = simulate(task.scenario, task.law, duration_s=task.duration_s,
                               state_source=task.state_source, controller_params=params)
            metrics, reason, wall = outcome.metrics, outcome.diverged_reason, outcome.wall_s
            simulated = outcome.simulated_s
    except (ExperimentError, LawParameterError, ValueError) as exc:
        point.update(error=f"{type(exc).__name__}: {exc}", diverged=True)
        return point
    point.update(summary(metrics))
    point.update(diverged_reason=reason, wall_s=wall, simulated_s=simulated)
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
              progress: Callable[[str], None] | None = None, meter: str | None = None,
              scheduler: str | None = None, executor: Executor | None = None) -> dict[str, Any]:
    """Run the sweep (``jobs`` worker processes, 1 = in this process; or the Dask cluster at ``scheduler``).

    ``executor`` runs it on an executor the caller already has open instead (study.executor).
    ``progress`` gets a line per value as it finishes; ``meter`` names a bar (or, in a log, lines)
    of the sweep's simulated time (flexbase_control.study.progress). Returns the JSON-ready result.
    """
    check_sweep_param(law, param)
    values = check_values(param, values)
    check_jobs(jobs)
    tasks = [SweepTask(scenario, law, param, value, duration_s, state_source, linear,
                       None if bag_dir is None else str(bag_dir)) for value in values]
    wall0 = time.perf_counter()
    own = executor is None
    runner = open_executor(min(jobs, len(tasks)), scheduler) if own else executor
    try:
        simulated = SimulatedTime(duration_s * len(tasks), meter or "", enabled=meter is not None)

        def report(point: dict[str, Any]) -> None:
            if progress is not None:
                progress(_progress_line(law, param, point))
            simulated.advance(point.get("simulated_s", duration_s))

        with simulated:
            points = runner.map(run_point, tasks, report)
        where = runner.description
    finally:
        if own:
            runner.close()
    best = best_point(points, scenario.name)
    spec = GAIN_SPECS[param]
    return {"law": law, "param": param, "param_description": spec.description, "scenario": scenario.name,
            "state_source": state_source, "duration_s": duration_s, "scenario_value": scenario.controller.get(param),
            "objective": "base_settling_time_s" if scenario.name == "release" else "base_rms_deflection_m",
            "effort_limit_ratio": EFFORT_LIMIT_RATIO, "points": points,
            "best": None if best is None else dict(best), "wall_s": time.perf_counter() - wall0, "jobs": jobs,
            "executor": where}


def _progress_line(law: str, param: str, point: Mapping[str, Any]) -> str:
    if point.get("error"):
        return f"[{law}] {param} = {point['value']:g}: error {point['error']}"
    status = "DIVERGED" if point.get("diverged") else "ok"
    return (f"[{law}] {param} = {point['value']:g}: {status}, settling {settling(point.get('base_settling_time_s'))}, "
            f"RMS deflection {millimetres(point.get('base_rms_deflection_m'))}, "
            f"peak effort ratio {ratio(point.get('max_effort_ratio'))}")


# ---------------------------------------------------------------------------------------------
# validation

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

