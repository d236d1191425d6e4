# SPDX-License-Identifier: BSD-3-Clause
"""Errors of the base-state estimate against the simulator's truth, per phase of a run.

The estimator's accuracy differs by phase: a base held still, the first moments after the
release (or the onset of a disturbance), the settling and the steady state. This module
measures the errors of b, b-dot, p, p-dot and p-ddot in each, from arrays (no ROS, no bag
format); :func:`bag_estimator_errors` feeds it from a bag and ``flexbase-analyze`` reports
it (``estimator_errors`` in metrics.json).

Truth. ``/flexbase/sim/base_truth`` carries b and b-dot. The rest follows from the model as
the estimator defines it (README.md, "The base-state estimator"): p = m b-dot + m_r r-dot (10),
r-dot the arm's CoM rate from the joint states; p-dot = F(b) = w - grad psi(b) (8c) and
p-ddot = -Hess psi(b) b-dot, at the true b. The estimate is compared at its own stamps with the
truth interpolated linearly to them (both come at 1 kHz or faster).

Phases, with t_0 the first estimate, t_s the start (release, or disturbance onset), T the
run's settling time from t_s (None when it has not settled) and t_e the last estimate; each
half-open [from, to), the last one closed:

- ``hold``: [t_0 + 50 ms, t_s): the base before the start, after the filter's start-up;
- ``after_start``: [t_s, t_s + 200 ms): the transient the estimate must follow;
- ``settling``: [t_s + 200 ms, t_s + T), or to t_e when the run has not settled;
- ``steady``: [t_s + T, t_e] (none when the run has not settled);
- ``whole``: [t_0 + 50 ms, t_e].

Per phase and quantity: ``rms`` and ``max`` of the error norm over the base axes, ``mean`` of
the error per axis (estimate minus truth), in SI units; a phase without samples is None.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

PHASES = ("hold", "after_start", "settling", "steady", "whole")
#: estimated quantities and their SI units
QUANTITIES = {"b": "m", "b_dot": "m/s", "p": "kg m/s", "p_dot": "N", "p_ddot": "N/s"}
#: the filter's start-up, left out of the hold phase and the whole run
START_UP_S = 0.05
#: length of the phase right after the start
AFTER_START_S = 0.2


def phase_windows(t_first_s: float, t_end_s: float, t_start_s: float,
                  settling_s: float | None) -> dict[str, tuple[float, float] | None]:
    """The phases' [from, to) intervals (see the module docstring); None for a phase that is empty."""
    after_end = t_start_s + AFTER_START_S
    settled_at = None if settling_s is None else t_start_s + max(settling_s, AFTER_START_S)
    windows = {
        "hold": (t_first_s + START_UP_S, t_start_s),
        "after_start": (t_start_s, after_end),
        "settling": (after_end, t_end_s if settled_at is None else settled_at),
        "steady": None if settled_at is None else (settled_at, t_end_s),
        "whole": (t_first_s + START_UP_S, t_end_s),
    }
    return {name: (w if w is not None and w[1] > w[0] else None) for name, w in windows.items()}


def truth_signals(b: np.ndarray, b_dot: np.ndarray, r_dot: np.ndarray | None, *, m: float, m_r: float,
                  weight: np.ndarray, stiffness) -> dict[str, np.ndarray]:
    """The true quantities (k, nb) from the true b, b-dot (k, nb), the arm's r-dot (k, nb) and the model.

    Without r-dot (no joint states) p, p-dot and p-ddot are left out.
    """
    out = {"b": b, "b_dot": b_dot}
    if r_dot is not None and stiffness is not None:
        out["p"] = m * b_dot + m_r * r_dot
        out["p_dot"] = weight - np.array([stiffness.gradient(bi) for bi in b]).reshape(b.shape)
        out["p_ddot"] = -np.einsum("kij,kj->ki", np.array([stiffness.hessian(bi) for bi in b]), b_dot)
    return out


def interpolate(t_to: np.ndarray, t_from: np.ndarray, values: np.ndarray) -> np.ndarray:
    """values (k, nb) sampled at t_from, linearly interpolated per column to t_to."""
    return np.column_stack([np.interp(t_to, t_from, values[:, j]) for j in range(values.shape[1])])


def phase_errors(t_est: np.ndarray, estimate: Mapping[str, np.ndarray], t_truth: np.ndarray,
                 truth: Mapping[str, np.ndarray],
                 windows: Mapping[str, tuple[float, float] | None]) -> dict[str, dict[str, Any] | None]:
    """Per phase: its interval, sample count and, per quantity both sides have, rms / max / mean of the error.

    Estimates outside the truth's time span are left out (no extrapolation).
    """
    inside = (t_est >= t_truth[0]) & (t_est <= t_truth[-1])
    t = t_est[inside]
    errors = {q: estimate[q][inside] - interpolate(t, t_truth, truth[q])
              for q in QUANTITIES if q in estimate and q in truth}
    out: dict[str, dict[str, Any] | None] = {}
    last = max((w[1] for w in windows.values() if w is not None), default=np.inf)
    for name in PHASES:
        window = windows.get(name)
        if window is None:
            out[name] = None
            continue
        lo, hi = window
        sel = (t >= lo) & ((t < hi) | ((hi == last) & (t <= hi)))
        if not sel.any():
            out[name] = None
            continue
        phase: dict[str, Any] = {"from_s": float(lo), "to_s": float(hi), "samples": int(sel.sum())}
        for q, err in errors.items():
            e = err[sel]
            norm = np.linalg.norm(e, axis=1)
            phase[q] = {"rms": float(np.sqrt(np.mean(norm**2))), "max": float(norm.max()),
                        "mean": e.mean(axis=0).tolist()}
        out[name] = phase
    return out


def run_errors(t_est: np.ndarray, estimate: Mapping[str, np.ndarray], t_truth: np.ndarray,
               truth: Mapping[str, np.ndarray], *, t_start_s: float,
               settling_s: float | None) -> dict[str, dict[str, Any] | None]:
    """:func:`phase_errors` over the phases of a run that starts at t_start_s and settles settling_s later."""
    windows = phase_windows(float(t_est[0]), float(t_est[-1]), t_start_s, settling_s)
    return phase_errors(t_est, estimate, t_truth, truth, windows)


def bag_estimator_errors(bag_path: str | Path, *, base_axes: np.ndarray, t_start_s: float,
                         settling_s: float | None, robot=None, stiffness=None) -> dict[str, Any] | None:
    """The estimator errors of a bag with the truth and the estimate, else None.

    ``robot`` (a RobotModel) and ``stiffness`` give p, p-dot and p-ddot their truth (from the
    joint states); without them only b and b-dot are compared.
    """
    from flexbase_control.bag import read_bag
    from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_BASE_TRUTH, TOPIC_JOINT_STATES, TOPIC_MOMENTUM

    topics = read_bag(bag_path, [TOPIC_BASE_STATE, TOPIC_BASE_TRUTH, TOPIC_MOMENTUM, TOPIC_JOINT_STATES])
    truth_topic, state = topics.get(TOPIC_BASE_TRUTH), topics.get(TOPIC_BASE_STATE)
    if truth_topic is None or state is None or len(truth_topic) < 2 or len(state) < 2:
        return None
    S = base_axes
    t_truth = truth_topic.t_s
    b_true, b_dot_true = truth_topic["position"] @ S, truth_topic["velocity"] @ S
    t_est = state.t_s
    estimate = {"b": state["position"] @ S, "b_dot": state["velocity"] @ S}
    momentum = topics.get(TOPIC_MOMENTUM)
    if momentum is not None and len(momentum) == len(state) and np.array_equal(momentum.t_s, t_est):
        estimate.update(p=momentum["position"] @ S, p_dot=momentum["velocity"] @ S, p_ddot=momentum["angular"] @ S)
    r_dot = None
    joints = topics.get(TOPIC_JOINT_STATES)
    if robot is not None and joints is not None and len(joints) >= 2:
        r_dot = _arm_com_rate(robot, joints, t_truth)
    truth = truth_signals(b_true, b_dot_true, r_dot, m=getattr(robot, "m", 0.0), m_r=getattr(robot, "m_r", 0.0),
                          weight=None if robot is None else robot.weight_on_base(), stiffness=stiffness)
    order = np.argsort(t_est, kind="stable")
    phases = run_errors(t_est[order], {k: v[order] for k, v in estimate.items()}, t_truth, truth,
                        t_start_s=t_start_s, settling_s=settling_s)
    return {"truth_topic": TOPIC_BASE_TRUTH, "estimate_topic": TOPIC_BASE_STATE,
            "units": dict(QUANTITIES), "phases": phases}


def _arm_com_rate(robot, joints, t_s: np.ndarray) -> np.ndarray | None:
    """r-dot (k, nb) at t_s from the recorded joint states (ArmCom), None when the arm joints are missing."""
    from flexbase_control.core.coordinates import ArmCom

    recorded = list(joints["names"])
    names = list(robot.arm_joint_names)
    if not all(name in recorded for name in names):
        return None
    cols = [recorded.index(name) for name in names]
    q, dq = joints["position"][:, cols], joints["velocity"][:, cols]
    finite = np.isfinite(q).all(axis=1) & np.isfinite(dq).all(axis=1)
    if finite.sum() < 2:
        return None
    arm = ArmCom(robot)
    r_dot = np.array([arm(qi, dqi)[1] for qi, dqi in zip(q[finite], dq[finite], strict=True)])
    return interpolate(t_s, joints.t_s[finite], r_dot)


def format_table(errors: Mapping[str, Any]) -> str:
    """The phases' RMS errors as a Markdown table (b in mm, b-dot in mm/s, p in kg m/s, p-dot N, p-ddot N/s)."""
    scale = {"b": (1e3, "b RMS (mm)"), "b_dot": (1e3, "b-dot RMS (mm/s)"), "p": (1.0, "p RMS (kg m/s)"),
             "p_dot": (1.0, "p-dot RMS (N)"), "p_ddot": (1.0, "p-ddot RMS (N/s)")}
    phases = errors["phases"]
    present = [q for q in QUANTITIES if any(p is not None and q in p for p in phases.values())]
    lines = ["| phase | from (s) | to (s) | " + " | ".join(scale[q][1] for q in present) + " |",
             "|---|---|---|" + "---|" * len(present)]
    for name in PHASES:
        phase = phases.get(name)
        if phase is None:
            lines.append(f"| {name} | | | " + " | ".join("-" for _ in present) + " |")
            continue
        cells = [f"{scale[q][0] * phase[q]['rms']:.3g}" if q in phase else "-" for q in present]
        lines.append(f"| {name} | {phase['from_s']:.3f} | {phase['to_s']:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_estimator_errors(run, metrics: Mapping[str, Any]) -> dict[str, Any] | None:
    """:func:`bag_estimator_errors` of an analysed run (``analysis.RunData`` and its metrics), or None.

    The phases start at the run's ``t_start_s`` and settle at its ``base_settling_time_s``; the
    spring of the bag's facts gives the momentum's truth.
    """
    from flexbase_control.core.stiffness import StiffnessError, stiffness_from_config

    facts = run.facts
    stiffness = None
    if facts.stiffness is not None and run.robot is not None:
        try:
            stiffness = stiffness_from_config(facts.stiffness, run.robot.nb)
        except StiffnessError:
            stiffness = None
    return bag_estimator_errors(run.bag_path, base_axes=facts.base_axes, t_start_s=float(facts.t_start_s),
                                settling_s=metrics.get("base_settling_time_s"), robot=run.robot,
                                stiffness=stiffness)
