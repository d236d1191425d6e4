# SPDX-License-Identifier: BSD-3-Clause
"""Metrics of a run computed from its rosbag2 bag, the per-run figures, and ``flexbase-analyze``.

Everything here is measured from the recorded contract topics (see :mod:`flexbase_control.bag`),
so a bag written by this package's runner and one recorded with ``ros2 bag record`` on a real
robot are analysed the same way. All times are the bag's header stamps in seconds
(simulation time for a simulated run); the log time is used only for Float64MultiArray,
which has no header.

Scenario facts. A bag from this package carries in metadata.yaml's custom_data (string
values, arrays JSON-encoded): ``law``, ``scenario`` ("release" | "disturbance"),
``model_file``, ``b_rest_m`` (nb: the spring's rest point b_d), ``base_axes`` (3 x nb),
``q_desired_rad`` (n: the arm's task configuration), ``effort_limits_nm`` (n),
``t_start_s`` (when the excitation starts: the release, or the disturbance onset 5.0 s),
``diverged`` ("true"/"false": the runner stopped the run because it left a sane envelope)
and ``stiffness`` (JSON of the spring configuration). ``overrides`` (the CLI options)
take precedence over the bag; what neither supplies is derived as documented at
:func:`load_run` and listed in the metrics' ``facts_missing_from_bag`` and ``warnings``.

Definitions (after ``t_start_s`` unless stated otherwise):

- base deflection d(t) = b(t) - b_rest, per base axis, with b = S^T (pose.position of the
  base topic); bands and peaks use its norm |d(t)|;
- base topic: ``/flexbase/sim/base_truth``, or ``/flexbase/base_state`` (the estimate) when
  the bag has no truth (``source_topic`` says which, with a warning);
- settling time: band = 2 % of |d(t_start)| for "release", 2 % of max |d| for
  "disturbance" (the base starts at rest); settling time = the time of the last exit of
  |d| from the band (linearly interpolated between samples) minus t_start; 0 if |d| never
  leaves the band; null with ``not_settled: true`` if |d| is still outside at the end;
  ``base_settling_time_1mm_s`` is the same with a 1 mm band;
- ``base_peak_deflection_m`` = max |d|, ``base_rms_deflection_m`` = RMS of |d| over the samples;
- task error (at the /joint_states stamps, the base interpolated to them), with pinocchio
  on q = col(b, q_m): base frame = end-effector position relative to the base body
  (p_ee - p_base, in base-body axes) and orientation, against the same at q_desired;
  inertial frame = world end-effector pose against the desired world pose with the base at
  b_rest. Position error norm (m); orientation error = angle of R_d^T R (rad), the same in
  both frames because the base does not rotate; quaternion error (alpha, beta, gamma) =
  vector part of the unit quaternion (w >= 0) of R R_d^T, in world axes for the inertial
  frame and base-body axes for the base frame; elbow error = q_elbow - q_elbow,d (rad);
  RMS over the samples, per coordinate also mean and max |.|;
- effort: from ``/effort_controller/commands`` (what was commanded; ``/joint_states`` effort
  with a warning when absent), over the whole bag: ``max_effort_ratio`` = max over time
  and joints of |tau_i| / limit_i, ``peak_effort_nm`` = max |tau_i| per joint;
- log-decrement damping of the base, on the dominant axis (largest max |d_j|): the peaks
  of d_j and of -d_j above the noise floor (height and prominence), refined by a
  parabola through the three samples; per sign, delta_k = ln(x_k / x_{k+1}) for
  successive same-sign peaks (one damped period apart); delta = mean of all delta_k,
  zeta = delta / sqrt(4 pi^2 + delta^2); null with fewer than two peaks of one sign. The
  noise floor is max(1e-5 m, 5 sigma), sigma estimated from the second differences of
  d_j (MAD / sqrt(6)), unless given as ``noise_floor_m``;
- ``messages_lost``: how many messages the recorder node reported lost before they reached it
  (custom_data ``recorder.dds_lost``; 0 for a bag without it), with a warning when not 0: the
  metrics then come from an incomplete bag;
- ``estimator_errors`` (``flexbase-analyze`` only): the estimate against the truth per phase,
  defined in :mod:`flexbase_control.study.estimator_errors`; null for a bag without both.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexbase_control.bag import DDS_LOST_KEY, BagError, TopicData, bag_custom_data, read_bag, recorder_losses
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import StiffnessError, stiffness_from_config
from flexbase_control.study.signals import AnalysisError, log_decrement, rms, settling_time
from flexbase_control.study.task_errors import TaskErrors, coordinate_stats, task_errors
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_BASE_TRUTH, TOPIC_EFFORT_COMMANDS, TOPIC_JOINT_STATES

SCENARIOS = ("release", "disturbance")
#: the disturbance of Section V acts for t > 5 s (paper, eq. 26).
DISTURBANCE_START_S = 5.0
SETTLING_FRACTION = 0.02
SETTLING_BAND_1MM_M = 1e-3
#: without b_rest, the mean base position over this final stretch of the bag stands in for it.
REST_ESTIMATE_TAIL_S = 0.5

FACT_KEYS = ("law", "scenario", "model_file", "b_rest_m", "base_axes", "q_desired_rad",
             "effort_limits_nm", "t_start_s", "diverged", "stiffness")
#: overrides that are not facts stored in a bag.
OPTION_KEYS = ("t_start_after_first_s", "noise_floor_m")
BASE_SOURCES = {TOPIC_BASE_TRUTH: "base_truth", TOPIC_BASE_STATE: "base_state"}


# ---------------------------------------------------------------------------------------------
# scenario facts

@dataclass
class ScenarioFacts:
    """What the analysis needs to know about a run besides its signals, and where each came from.

    ``source[key]`` is "bag" (custom_data), "option" (an override) or a short description of
    how it was derived; ``missing_from_bag`` lists the FACT_KEYS the bag did not carry.
    """

    law: str | None = None
    scenario: str | None = None
    model_file: str | None = None
    b_rest_m: np.ndarray | None = None
    base_axes: np.ndarray | None = None
    q_desired_rad: np.ndarray | None = None
    effort_limits_nm: np.ndarray | None = None
    t_start_s: float | None = None
    diverged: bool | None = None
    stiffness: dict[str, Any] | None = None
    source: dict[str, str] = field(default_factory=dict)
    missing_from_bag: list[str] = field(default_factory=list)


def _decoded(value: Any, key: str) -> Any:
    if not isinstance(value, str):
        return value
    text = value.strip()
    if key in ("law", "scenario", "model_file"):
        return text
    if key == "diverged":
        return text.lower()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        # a comma-separated list, as typed on a command line
        try:
            return [float(x) for x in text.strip("[]").split(",") if x.strip()]
        except ValueError:
            raise AnalysisError(f"{key}: cannot parse {value!r} (expected JSON or comma-separated "
                                "numbers)") from None


def _fact_value(key: str, raw: Any) -> Any:
    value = _decoded(raw, key)
    if key in ("law", "model_file"):
        if not isinstance(value, str) or not value:
            raise AnalysisError(f"{key}: expected a non-empty string, got {raw!r}")
        return value
    if key == "scenario":
        if value not in SCENARIOS:
            raise AnalysisError(f"scenario: expected one of {SCENARIOS}, got {raw!r}")
        return value
    if key == "diverged":
        if isinstance(value, bool):
            return value
        if value in ("true", "false"):
            return value == "true"
        raise AnalysisError(f"diverged: expected 'true' or 'false', got {raw!r}")
    if key == "stiffness":
        if not isinstance(value, Mapping):
            raise AnalysisError(f"stiffness: expected a JSON mapping, got {raw!r}")
        return dict(value)
    if key in ("t_start_s", "t_start_after_first_s", "noise_floor_m"):
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise AnalysisError(f"{key}: expected a number, got {raw!r}") from None
        if not math.isfinite(number) or (key != "t_start_s" and number < 0):
            raise AnalysisError(f"{key}: expected a finite{' non-negative' if key != 't_start_s' else ''} "
                                f"number, got {raw!r}")
        return number
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise AnalysisError(f"{key}: expected numbers, got {raw!r}") from None
    if not np.all(np.isfinite(arr)):
        raise AnalysisError(f"{key}: values must be finite, got {raw!r}")
    if key == "base_axes":
        if arr.ndim == 1:
            arr = arr.reshape(3, -1) if arr.size % 3 == 0 else arr
        if arr.ndim != 2 or arr.shape[0] != 3:
            raise AnalysisError(f"base_axes: expected a 3 x nb matrix, got shape {arr.shape}")
        return arr
    arr = np.atleast_1d(arr)
    if arr.ndim != 1:
        raise AnalysisError(f"{key}: expected a list of numbers, got shape {arr.shape}")
    if key == "effort_limits_nm" and np.any(arr <= 0):
        raise AnalysisError(f"effort_limits_nm: limits must be positive, got {arr.tolist()}")
    return arr


def resolve_facts(custom_data: Mapping[str, str], overrides: Mapping[str, Any] | None) -> ScenarioFacts:
    """The scenario facts from the overrides first, then the bag's custom_data (nothing derived yet)."""
    overrides = dict(overrides or {})
    unknown = set(overrides) - set(FACT_KEYS) - set(OPTION_KEYS)
    if unknown:
        raise AnalysisError(f"overrides: unknown keys {sorted(unknown)} "
                            f"(known: {list(FACT_KEYS + OPTION_KEYS)})")
    facts = ScenarioFacts()
    for key in FACT_KEYS:
        if key not in custom_data or custom_data[key] in ("", None):
            facts.missing_from_bag.append(key)
        if overrides.get(key) is not None:
            setattr(facts, key, _fact_value(key, overrides[key]))
            facts.source[key] = "option"
        elif key not in facts.missing_from_bag:
            try:
                setattr(facts, key, _fact_value(key, custom_data[key]))
            except AnalysisError as exc:
                raise AnalysisError(f"bag custom_data {exc}") from None
            facts.source[key] = "bag"
    return facts


# ---------------------------------------------------------------------------------------------
# one run

@dataclass
class RunData:
    """The signals of one bag that the metrics and figures use, with the facts and warnings."""

    bag_path: Path
    name: str
    facts: ScenarioFacts
    base_topic: str
    base_t_s: np.ndarray
    base_b_m: np.ndarray
    deflection_m: np.ndarray
    base_axis_names: list[str]
    robot: RobotModel | None = None
    task: TaskErrors | None = None
    effort_topic: str | None = None
    effort_t_s: np.ndarray | None = None
    effort_nm: np.ndarray | None = None
    effort_joint_names: list[str] = field(default_factory=list)
    noise_floor_m: float | None = None
    warnings: list[str] = field(default_factory=list)
    #: {topic: count} the recorder reported lost before the messages reached it (bag custom_data)
    messages_lost: dict[str, int] = field(default_factory=dict)

    @property
    def source_topic(self) -> str:
        """"base_truth" or "base_state": where the base signal came from."""
        return BASE_SOURCES[self.base_topic]


def bag_name(path: Path) -> str:
    """The name a bag goes by in reports: its folder, or the run folder above a folder named bag."""
    return path.name if path.is_dir() else path.stem


def _columns_by_name(topic: TopicData, names: Sequence[str], field_name: str) -> np.ndarray | None:
    recorded = list(topic["names"])
    if not all(name in recorded for name in names):
        return None
    return topic[field_name][:, [recorded.index(name) for name in names]]


def load_run(bag_path: str | Path, overrides: Mapping[str, Any] | None = None) -> RunData:
    """Read a bag and its scenario facts into a RunData, deriving what is missing.

    Facts neither in the bag nor in ``overrides`` are derived (each with a warning):
    ``law`` = the bag's directory name; ``model_file``: none, so no task error (and no
    effort limits unless given); ``base_axes`` = the model's, else the world axes (3 base
    coordinates); ``b_rest_m`` = the rest point of ``stiffness`` on the model, else the mean
    base position over the last 0.5 s of the bag; ``scenario`` = "release" if the first
    deflection exceeds half the peak deflection, else "disturbance"; ``t_start_s`` = 5.0 s
    for a disturbance, else the first base sample (``t_start_after_first_s`` in the
    overrides sets it relative to that sample); ``q_desired_rad`` = the first joint
    sample; ``effort_limits_nm`` = the model's; ``diverged`` = whether the base or
    joint signals hold non-finite values.
    """
    path = Path(bag_path)
    overrides = dict(overrides or {})
    try:
        custom = bag_custom_data(path)
        topics = read_bag(path, [TOPIC_BASE_TRUTH, TOPIC_JOINT_STATES, TOPIC_EFFORT_COMMANDS])
        if len(topics.get(TOPIC_BASE_TRUTH, ())) == 0:
            # decoding the estimate too when the truth is there would only cost time
            topics.update(read_bag(path, [TOPIC_BASE_STATE]))
    except BagError as exc:
        raise AnalysisError(str(exc)) from None
    facts = resolve_facts(custom, overrides)
    warnings: list[str] = []
    try:
        lost = recorder_losses(custom)
    except BagError as exc:
        raise AnalysisError(str(exc)) from None
    if lost:
        # a recorder that fell behind: its metrics describe the messages kept, not the run
        warnings.append(f"the recorder lost {sum(lost.values())} messages before they reached it "
                        f"({DDS_LOST_KEY}: {json.dumps(lost, sort_keys=True)}): the metrics come from an "
                        "incomplete bag; run it again on a less busy machine")
    if facts.missing_from_bag:
        given = [k for k in facts.missing_from_bag if facts.source.get(k) == "option"]
        if "t_start_s" in facts.missing_from_bag and overrides.get("t_start_after_first_s") is not None:
            given.append("t_start_s")
        warnings.append(f"bag custom_data lacks {', '.join(facts.missing_from_bag)}"
                        + (f"; taken from options: {', '.join(given)}" if given else ""))

    if facts.law is None:
        facts.law = bag_name(path)
        facts.source["law"] = "derived: bag name"

    base_topic = next((t for t in (TOPIC_BASE_TRUTH, TOPIC_BASE_STATE) if len(topics.get(t, ())) > 0), None)
    if base_topic is None:
        raise AnalysisError(f"bag {path} has neither {TOPIC_BASE_TRUTH} nor {TOPIC_BASE_STATE} messages")
    if base_topic == TOPIC_BASE_STATE:
        warnings.append(f"{TOPIC_BASE_TRUTH} missing: base metrics use the estimate {TOPIC_BASE_STATE}")
    base = topics[base_topic]

    robot = None
    if facts.model_file is not None:
        try:
            robot = RobotModel(facts.model_file)
        except ValueError as exc:
            raise AnalysisError(f"model_file: {exc}") from None
    else:
        warnings.append("no model_file: task errors are not computed (pass --model)")

    if facts.base_axes is None:
        if robot is not None:
            facts.base_axes, facts.source["base_axes"] = robot.base_axes, "derived: model"
        else:
            facts.base_axes, facts.source["base_axes"] = np.eye(3), "derived: world axes"
            warnings.append("no base_axes and no model: base coordinates taken along the world axes")
    axes = facts.base_axes
    if not np.allclose(axes.T @ axes, np.eye(axes.shape[1]), atol=1e-9):
        raise AnalysisError(f"base_axes: the columns must be orthonormal, got {axes.tolist()}")
    if robot is not None and axes.shape[1] != robot.nb:
        raise AnalysisError(f"base_axes: {axes.shape[1]} axes, but the model {robot.path.name} "
                            f"has {robot.nb}")
    nb = axes.shape[1]

    t_base, b = base.t_s, base["position"] @ axes     # rows: S^T (S b)
    finite = np.all(np.isfinite(b), axis=1)
    nonfinite = not finite.all()
    if nonfinite:
        warnings.append(f"{np.count_nonzero(~finite)} base samples are not finite and were dropped")
        t_base, b = t_base[finite], b[finite]
    if t_base.size < 2:
        raise AnalysisError(f"{base_topic}: fewer than two finite samples")
    if np.any(np.diff(t_base) < 0):
        order = np.argsort(t_base, kind="stable")
        t_base, b = t_base[order], b[order]
        warnings.append(f"{base_topic}: header stamps out of order; sorted")

    if facts.b_rest_m is None and facts.stiffness is not None and robot is not None:
        try:
            spring = stiffness_from_config(facts.stiffness, robot.nb)
            facts.b_rest_m = spring.rest_point(robot.weight_on_base())
            facts.source["b_rest_m"] = "derived: rest point of the stiffness on the model"
        except StiffnessError as exc:
            warnings.append(f"stiffness gives no rest point ({exc})")
    if facts.b_rest_m is None:
        tail = t_base >= t_base[-1] - REST_ESTIMATE_TAIL_S
        facts.b_rest_m = b[tail].mean(axis=0)
        facts.source["b_rest_m"] = f"derived: mean base position over the last {REST_ESTIMATE_TAIL_S} s"
        warnings.append(f"no b_rest_m: the rest point is estimated as the mean base position over the "
                        f"last {REST_ESTIMATE_TAIL_S} s ({facts.b_rest_m.tolist()} m)")
    if facts.b_rest_m.shape != (nb,):
        raise AnalysisError(f"b_rest_m: expected {nb} values (one per base axis), got {facts.b_rest_m.size}")
    deflection = b - facts.b_rest_m
    magnitude = np.linalg.norm(deflection, axis=1)

    if facts.scenario is None:
        facts.scenario = "release" if magnitude[0] > 0.5 * magnitude.max() else "disturbance"
        facts.source["scenario"] = "derived: from the initial deflection"
        warnings.append(f"no scenario: inferred {facts.scenario!r} from the initial deflection")
    if overrides.get("t_start_after_first_s") is not None:
        offset = _fact_value("t_start_after_first_s", overrides["t_start_after_first_s"])
        facts.t_start_s = float(t_base[0]) + offset
        facts.source["t_start_s"] = "option: after the first base sample"
    if facts.t_start_s is None:
        if facts.scenario == "disturbance":
            facts.t_start_s, facts.source["t_start_s"] = DISTURBANCE_START_S, "derived: disturbance onset"
            warnings.append(f"no t_start_s: the disturbance is taken to start at {DISTURBANCE_START_S} s")
        else:
            facts.t_start_s, facts.source["t_start_s"] = float(t_base[0]), "derived: first base sample"
            warnings.append("no t_start_s: the release is taken to be the first base sample")
    if not t_base[0] <= facts.t_start_s < t_base[-1]:
        raise AnalysisError(f"t_start_s: {facts.t_start_s} s is outside the base samples "
                            f"[{t_base[0]}, {t_base[-1]}] s")

    run = RunData(bag_path=path, name=facts.law, facts=facts, base_topic=base_topic, base_t_s=t_base,
                  base_b_m=b, deflection_m=deflection, robot=robot, warnings=warnings, messages_lost=lost,
                  base_axis_names=(list(robot.base_joint_names) if robot is not None
                                   else [f"axis {j}" for j in range(nb)]))
    if overrides.get("noise_floor_m") is not None:
        run.noise_floor_m = _fact_value("noise_floor_m", overrides["noise_floor_m"])

    joints = topics.get(TOPIC_JOINT_STATES)
    if joints is not None and len(joints) > 0 and not np.all(np.isfinite(joints["position"])):
        nonfinite = True
    if robot is not None:
        _add_task_errors(run, joints)
    _add_effort(run, topics.get(TOPIC_EFFORT_COMMANDS), joints)

    if facts.diverged is None:
        facts.diverged = nonfinite
        facts.source["diverged"] = "derived: non-finite samples" if nonfinite else "derived: default false"
    return run


def _add_task_errors(run: RunData, joints: TopicData | None) -> None:
    robot, facts = run.robot, run.facts
    assert robot is not None
    if joints is None or len(joints) == 0:
        run.warnings.append(f"no {TOPIC_JOINT_STATES}: task errors are not computed")
        return
    q_m = _columns_by_name(joints, robot.arm_joint_names, "position")
    if q_m is None:
        run.warnings.append(f"{TOPIC_JOINT_STATES} lacks some of the arm joints {robot.arm_joint_names}: "
                            "task errors are not computed")
        return
    finite = np.all(np.isfinite(q_m), axis=1)
    t_joint, q_m = joints.t_s[finite], q_m[finite]
    if t_joint.size == 0:
        run.warnings.append(f"{TOPIC_JOINT_STATES} has no finite arm positions: task errors are not computed")
        return
    if facts.q_desired_rad is None:
        facts.q_desired_rad = q_m[0].copy()
        facts.source["q_desired_rad"] = "derived: first joint sample"
        run.warnings.append("no q_desired_rad: task errors are measured against the first joint sample")
    b_at_joints = np.column_stack([np.interp(t_joint, run.base_t_s, run.base_b_m[:, j])
                                   for j in range(run.base_b_m.shape[1])])
    run.task = task_errors(robot, t_joint, q_m, b_at_joints, facts.q_desired_rad, facts.b_rest_m)


def _add_effort(run: RunData, commands: TopicData | None, joints: TopicData | None) -> None:
    robot, facts = run.robot, run.facts
    if commands is not None and len(commands) > 0:
        run.effort_topic, run.effort_t_s = TOPIC_EFFORT_COMMANDS, commands.t_s
        run.effort_nm = commands["data"]
        n = run.effort_nm.shape[1]
        names = robot.arm_joint_names if robot is not None and robot.n == n else None
    elif joints is not None and len(joints) > 0:
        names = robot.arm_joint_names if robot is not None else list(joints["names"])
        effort = _columns_by_name(joints, names, "effort")
        if effort is None or np.isnan(effort).all():
            run.warnings.append(f"no {TOPIC_EFFORT_COMMANDS} and no arm efforts: effort metrics not computed")
            return
        run.effort_topic, run.effort_t_s, run.effort_nm = TOPIC_JOINT_STATES, joints.t_s, effort
        run.warnings.append(f"no {TOPIC_EFFORT_COMMANDS}: effort metrics use the measured "
                            f"{TOPIC_JOINT_STATES} effort")
        n = effort.shape[1]
    else:
        run.warnings.append(f"no {TOPIC_EFFORT_COMMANDS} and no {TOPIC_JOINT_STATES}: "
                            "effort metrics not computed")
        return
    run.effort_joint_names = list(names) if names is not None else [f"joint_index_{i}" for i in range(n)]
    if facts.effort_limits_nm is None and robot is not None:
        facts.effort_limits_nm, facts.source["effort_limits_nm"] = robot.effort_limits, "derived: model"
    if facts.effort_limits_nm is None:
        run.warnings.append("no effort_limits_nm and no model: max_effort_ratio is not computed")
    elif facts.effort_limits_nm.size != n:
        run.warnings.append(f"effort_limits_nm has {facts.effort_limits_nm.size} values but "
                            f"{run.effort_topic} carries {n} efforts: max_effort_ratio is not computed")


def _json_facts(facts: ScenarioFacts) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in FACT_KEYS:
        value = getattr(facts, key)
        out[key] = value.tolist() if isinstance(value, np.ndarray) else value
    return out


def metrics_from_run(run: RunData) -> dict[str, Any]:
    """The metrics of one run (JSON-serialisable dict), as defined in the module docstring."""
    facts = run.facts
    t_start = float(facts.t_start_s)
    t, deflection = run.base_t_s, run.deflection_m
    magnitude = np.linalg.norm(deflection, axis=1)
    after = t >= t_start
    initial = float(np.linalg.norm([np.interp(t_start, t, deflection[:, j])
                                    for j in range(deflection.shape[1])]))
    peak = float(magnitude[after].max())
    band = SETTLING_FRACTION * (initial if facts.scenario == "release" else peak)
    settle = settling_time(t, magnitude, band, t_start)
    settle_1mm = settling_time(t, magnitude, SETTLING_BAND_1MM_M, t_start)
    dominant = int(np.argmax(np.abs(deflection[after]).max(axis=0)))
    damping = log_decrement(t[after], deflection[after, dominant], noise_floor_m=run.noise_floor_m)

    metrics: dict[str, Any] = {
        "law": facts.law,
        "scenario": facts.scenario,
        "bag": str(run.bag_path),
        "source_topic": run.source_topic,
        "base_topic": run.base_topic,
        "diverged": bool(facts.diverged),
        "t_start_s": t_start,
        "duration_after_start_s": float(t[-1] - t_start),
        "base_initial_deflection_m": initial,
        "base_settling_band_m": band,
        "base_settling_time_s": settle,
        "not_settled": settle is None,
        "base_settling_time_1mm_s": settle_1mm,
        "not_settled_1mm": settle_1mm is None,
        "base_peak_deflection_m": peak,
        "base_rms_deflection_m": rms(magnitude[after]),
        "base_dominant_axis": run.base_axis_names[dominant],
        "base_log_decrement": damping["delta"],
        "base_damping_ratio_log_decrement": damping["zeta"],
        "base_damping_peak_count": damping["peak_count"],
        "base_damped_frequency_hz": damping["damped_frequency_hz"],
        "base_noise_floor_m": damping["noise_floor_m"],
    }
    metrics.update(_task_metrics(run.task, t_start))
    metrics.update(_effort_metrics(run))
    metrics["facts"] = _json_facts(facts)
    metrics["facts_source"] = dict(facts.source)
    metrics["facts_missing_from_bag"] = list(facts.missing_from_bag)
    metrics["messages_lost"] = sum(run.messages_lost.values())
    metrics["warnings"] = list(run.warnings)
    return metrics


def _task_metrics(task: TaskErrors | None, t_start: float) -> dict[str, Any]:
    keys = ("task_position_error_rms_m", "task_orientation_error_rms_rad", "task_elbow_error_rms_rad",
            "task_position_error_max_m", "task_orientation_error_max_rad",
            "task_position_error_inertial_rms_m", "task_orientation_error_inertial_rms_rad",
            "task_position_error_inertial_max_m")
    if task is None:
        return dict.fromkeys(keys) | {"task_error_per_coordinate": None}
    after = task.t_s >= t_start
    if not after.any():
        return dict.fromkeys(keys) | {"task_error_per_coordinate": None}
    pos_b, pos_w = task.position_norm_base_m[after], task.position_norm_inertial_m[after]
    angle = task.orientation_angle_rad[after]
    return {
        "task_position_error_rms_m": rms(pos_b),
        "task_orientation_error_rms_rad": rms(angle),
        "task_elbow_error_rms_rad": rms(task.base_frame[after, 6]),
        "task_position_error_max_m": float(pos_b.max()),
        "task_orientation_error_max_rad": float(angle.max()),
        "task_position_error_inertial_rms_m": rms(pos_w),
        "task_orientation_error_inertial_rms_rad": rms(angle),
        "task_position_error_inertial_max_m": float(pos_w.max()),
        "task_error_per_coordinate": {"base_frame": coordinate_stats(task.base_frame[after]),
                                      "inertial_frame": coordinate_stats(task.inertial_frame[after])},
    }


def _effort_metrics(run: RunData) -> dict[str, Any]:
    out: dict[str, Any] = {"effort_topic": run.effort_topic, "peak_effort_nm": None,
                           "max_effort_ratio": None, "max_effort_ratio_joint": None}
    if run.effort_nm is None:
        return out
    with np.errstate(invalid="ignore"):
        peak = np.nanmax(np.abs(run.effort_nm), axis=0) if run.effort_nm.size else np.zeros(0)
    out["peak_effort_nm"] = {name: (float(v) if np.isfinite(v) else None)
                             for name, v in zip(run.effort_joint_names, peak, strict=True)}
    limits = run.facts.effort_limits_nm
    if limits is not None and limits.size == peak.size and peak.size and np.isfinite(peak).any():
        ratio = np.where(np.isfinite(peak), peak / limits, -np.inf)
        worst = int(np.argmax(ratio))
        out["max_effort_ratio"] = float(ratio[worst])
        out["max_effort_ratio_joint"] = run.effort_joint_names[worst]
    return out


def compute_metrics(bag_path: str | Path, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The metrics of the run recorded in a bag; ``overrides`` supply or replace scenario facts."""
    return metrics_from_run(load_run(bag_path, overrides))


def jsonable(value: Any) -> Any:
    """A JSON-ready copy: numpy scalars and arrays as Python numbers and lists, NaN and Inf as None, paths as text."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_metrics_json(metrics_by_law: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """Write {law: metrics} as JSON (NaN and infinities become null); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(jsonable(metrics_by_law), indent=2, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")
    return path

