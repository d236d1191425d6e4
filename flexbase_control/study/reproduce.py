"""Reproduce the paper's comparison with one command: ``flexbase-reproduce``.

``flexbase-reproduce [run] [--out DIR] [--quick]`` runs both scenarios for the four laws
offline, checks the paper's claims (:mod:`flexbase_control.study.claims`), runs the gain sweeps
(:mod:`flexbase_control.study.sweep`) and regenerates ``docs/results.md``: the comparison table
(paper vs this package), the band definitions, the claims held or not held with their
figures, the guide friction and how it was identified, the sweeps' best gains and the
command that made it. Everything it measured is kept in ``DIR/reproduction.json``;
``--render-only DIR/reproduction.json`` rewrites the Markdown from it without running.

``flexbase-reproduce identify-friction [--write-config]`` identifies the guide friction
(not in the paper) once, from CI's release settling time; see :func:`identify_friction`.
Its record, ``DIR/friction.json``, is summarised in the results when present.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flexbase_control.core.laws.params import GAIN_SPECS, LAW_NAMES
from flexbase_control.paths import resolve_config
from flexbase_control.study.analysis import SETTLING_BAND_1MM_M, SETTLING_FRACTION, RunData, jsonable
from flexbase_control.study.claims import (
    SETTLING_RESOLUTION_S,
    ClaimInputError,
    claim_a_base_damping,
    claim_b_base_along_z,
    claim_c_task_error_along_z,
    claim_d_release_order,
    claim_e_ivd_tuning,
)
from flexbase_control.study.experiment import ExperimentError, OfflineLoop, Scenario, positive_float
from flexbase_control.study.sweep import Workers, best_point, check_jobs, linearize, simulate, summary

#: the paper's release settling times (Section VI-C) as printed
PAPER_RELEASE_TEXT = {"ci": "2.5 s", "ivd": "about 1.8 s", "lvd": "about 1.8 s", "pa": "less than 1.5 s"}
#: run lengths (simulated s): full, and --quick
DURATIONS_S = {"release": 8.0, "disturbance": 20.0}
QUICK_DURATIONS_S = {"release": 4.5, "disturbance": 9.0}
#: state sources: the release as in the paper's experiment (camera + Kalman filter), the
#: disturbance as in its simulation (the model's true state)
RELEASE_STATE = "estimated"
DISTURBANCE_STATE = "truth"
#: the gain studies of the full run: (scenario, law, gain, values, simulated s); the paper's value among
#: the values. The release (Table II) is where the paper gives settling times; IVD also in the
#: disturbance (Table I), where claim (e) says its gain is hard to tune.
SWEEPS: tuple[tuple[str, str, str, tuple[float, ...], float], ...] = (
    ("release", "pa", "pa.kp_s_per_kg", (0.0, 4e-4, 8e-4, 1.6e-3, 3.2e-3, 4.8e-3, 6.4e-3, 1.28e-2), 8.0),
    ("release", "lvd", "lvd.kb_n_per_m", (0.0, 360.0, 720.0, 1440.0, 2880.0, 5760.0, 8000.0), 8.0),
    ("release", "ivd", "ivd.d_b_ns_per_m", (0.0, 12.5, 25.0, 50.0, 100.0, 200.0, 400.0), 8.0),
    ("disturbance", "ivd", "ivd.d_b_ns_per_m", (0.0, 12.5, 25.0, 50.0, 100.0, 200.0), 15.0),
)
#: IVD's D_b values of the linear study behind claim (e) (Section V, Table I)
IVD_LINEAR_D_B = (0.0, 5.0, 10.0, 25.0, 50.0, 100.0, 200.0, 400.0)

#: friction identification defaults (see identify_friction)
FRICTION_TARGET_S = 2.5
FRICTION_STICTION_N = 3.0
FRICTION_VISCOUS_RANGE = (0.0, 120.0)
FRICTION_GRID_POINTS = 9
FRICTION_TOLERANCE_NS_PER_M = 0.5
FRICTION_DURATION_S = 8.0
FRICTION_STATE = "truth"
#: the sensitivity checks around the identified point
VISCOUS_SENSITIVITY = 0.2     # +-20 %
STICTION_SENSITIVITY_N = 1.0  # +-1 N
CREEP_CHECK_SOLREF_S = 0.002  # a 10x stiffer frictionloss constraint than MuJoCo's default 0.02 s


class ReproduceError(RuntimeError):
    """A reproduction step that cannot run, with the reason."""


# ---------------------------------------------------------------------------------------------
# the guide friction

def with_guide_friction(scenario: Scenario, viscous_ns_per_m: float, stiction_n: float) -> Scenario:
    """The scenario with the guide's viscous friction and stiction replaced."""
    for value, name in ((viscous_ns_per_m, "viscous_ns_per_m"), (stiction_n, "stiction_n")):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
            raise ReproduceError(f"{name}: expected a finite number >= 0, got {value!r}")
    bridge = {**scenario.bridge, "guide_viscous_ns_per_m": float(viscous_ns_per_m),
              "guide_stiction_n": float(stiction_n)}
    return dataclasses.replace(scenario, bridge=bridge)


@dataclass(frozen=True)
class FrictionTask:
    """One offline run with a given guide friction (sent to a worker process)."""

    scenario: Scenario
    law: str
    viscous_ns_per_m: float
    stiction_n: float
    duration_s: float
    state_source: str = FRICTION_STATE
    friction_solref_s: float | None = None


def _stiffen_friction(loop: OfflineLoop, timeconst_s: float) -> None:
    """Give the guide's frictionloss constraint a shorter time constant (MuJoCo solreffriction)."""
    import mujoco

    model = loop.plant.model
    for name in loop.plant.base_joint_names:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        model.dof_solref[model.jnt_dofadr[joint]] = (timeconst_s, 1.0)


def run_friction_task(task: FrictionTask) -> dict[str, Any]:
    """Run one law with one guide friction; the sweep summary of its metrics plus the friction."""
    scenario = with_guide_friction(task.scenario, task.viscous_ns_per_m, task.stiction_n)
    hook = None
    if task.friction_solref_s is not None:
        timeconst = task.friction_solref_s
        hook = lambda loop: _stiffen_friction(loop, timeconst)  # noqa: E731
    outcome = simulate(scenario, task.law, duration_s=task.duration_s, state_source=task.state_source,
                       loop_hook=hook)
    return {"law": task.law, "viscous_ns_per_m": task.viscous_ns_per_m, "stiction_n": task.stiction_n,
            "friction_solref_s": task.friction_solref_s, **summary(outcome.metrics),
            "diverged_reason": outcome.diverged_reason, "wall_s": outcome.wall_s}


@dataclass
class ViscousSearch:
    """The result of :func:`search_viscous`: every evaluation and the final bracket."""

    target_s: float
    evaluations: dict[float, float | None]
    bracket: tuple[float, float]

    @property
    def viscous_ns_per_m(self) -> float:
        """The identified value: the smallest viscous friction found that meets the target."""
        return self.bracket[1]

    @property
    def settling_s(self) -> float | None:
        """CI's settling time at the identified value."""
        return self.evaluations[self.bracket[1]]

    @property
    def settling_below_s(self) -> float | None:
        """CI's settling time at the other end of the bracket (just too little friction)."""
        return self.evaluations[self.bracket[0]]


def _too_slow(settling: float | None, target: float) -> bool:
    return settling is None or settling > target


def search_viscous(settling_of: Callable[[list[float]], list[float | None]], *, target_s: float,
                   lower: float, upper: float, grid_points: int = FRICTION_GRID_POINTS,
                   tolerance: float = FRICTION_TOLERANCE_NS_PER_M, batch: int = 1) -> ViscousSearch:
    """The smallest viscous friction in [lower, upper] whose settling time meets ``target_s``, to ``tolerance``.

    ``settling_of(values)`` returns the settling times (None: not settled) for a batch of
    viscous values. A grid of ``grid_points`` values locates the first crossing (the settling
    time falls, not always strictly, as friction grows); then ``batch`` equally spaced values
    per round split the bracket until it is narrower than ``tolerance``. The settling time
    may jump there (the last band exit moves to an earlier oscillation peak): both ends are kept.
    """
    if not (math.isfinite(lower) and math.isfinite(upper) and 0 <= lower < upper):
        raise ReproduceError(f"--viscous-range: expected 0 <= lower < upper, got {lower}, {upper}")
    if grid_points < 2 or tolerance <= 0 or batch < 1:
        raise ReproduceError(f"grid_points >= 2, tolerance > 0 and batch >= 1 needed, got {grid_points}, "
                             f"{tolerance}, {batch}")
    grid = [float(v) for v in np.linspace(lower, upper, grid_points)]
    evaluations = dict(zip(grid, settling_of(grid), strict=True))
    if not _too_slow(evaluations[grid[0]], target_s):
        raise ReproduceError(f"--viscous-range: CI already settles within {target_s} s at {lower} N s/m "
                             f"({evaluations[grid[0]]} s): lower the range")
    first = next((i for i, v in enumerate(grid) if not _too_slow(evaluations[v], target_s)), None)
    if first is None:
        raise ReproduceError(f"--viscous-range: CI does not settle within {target_s} s even at {upper} N s/m "
                             f"({evaluations[grid[-1]]}): raise the range or the stiction")
    low, high = grid[first - 1], grid[first]
    while high - low > tolerance:
        inner = [low + (high - low) * k / (batch + 1) for k in range(1, batch + 1)]
        evaluations.update(zip(inner, settling_of(inner), strict=True))
        points = [low, *inner, high]
        j = next(i for i, v in enumerate(points) if not _too_slow(evaluations[v], target_s))
        low, high = points[j - 1], points[j]
    return ViscousSearch(target_s, dict(sorted(evaluations.items())), (low, high))


def identify_friction(scenario: Scenario, *, stiction_n: float = FRICTION_STICTION_N,
                      target_s: float = FRICTION_TARGET_S,
                      viscous_range: tuple[float, float] = FRICTION_VISCOUS_RANGE,
                      grid_points: int = FRICTION_GRID_POINTS, tolerance: float = FRICTION_TOLERANCE_NS_PER_M,
                      duration_s: float = FRICTION_DURATION_S, alternatives: Sequence[float] = (),
                      predict: bool = True, sensitivity: bool = True, workers: Workers | None = None,
                      progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Identify the guide friction from CI's release settling time; a JSON-ready record.

    One number (the paper's 2.5 s) cannot fix two parameters, so the stiction is fixed at
    ``stiction_n`` and the viscous friction is searched (:func:`search_viscous`) so that CI,
    with the scenario's Table II gains, settles within ``target_s`` (2 % band of the initial
    deflection, from the release, true state: CI does not read the base state, so the
    estimator cannot change its run). Then, at the identified point: the other laws' settling
    times (``predict``: predictions, not fits), CI's sensitivity to +-20 % viscous friction, to
    +-1 N stiction and to a 10x stiffer MuJoCo frictionloss constraint (its creep), and the same
    identification for each stiction in ``alternatives`` with the other laws' times under it
    (how much the predictions depend on the choice that identifiability forced).
    """
    own = workers is None
    workers = workers if workers is not None else Workers(1)
    say = progress or (lambda line: None)
    try:
        if own:
            workers.__enter__()
        primary = _identify_one(scenario, stiction_n, target_s, viscous_range, grid_points, tolerance, duration_s,
                                workers, say)
        offset = np.asarray(scenario.bridge.get("initial.base_offset_m", [0.0]), dtype=float)
        record: dict[str, Any] = {
            "target_settling_s": target_s, "band": f"{SETTLING_FRACTION:.0%} of the initial deflection",
            "band_m": SETTLING_FRACTION * float(np.linalg.norm(offset)),
            "spring_stiffness_n_per_m": _spring_rate(scenario),
            "state_source": FRICTION_STATE, "duration_s": duration_s, "viscous_range_ns_per_m": list(viscous_range),
            "grid_points": grid_points, "tolerance_ns_per_m": tolerance, **primary,
        }
        viscous = primary["viscous_ns_per_m"]
        if predict:
            record["predictions"] = _predictions(scenario, viscous, stiction_n, duration_s, workers, say)
        if sensitivity:
            record["sensitivity"] = _sensitivity(scenario, viscous, stiction_n, duration_s, workers, say)
        record["alternatives"] = []
        for other in alternatives:
            alternative = _identify_one(scenario, float(other), target_s, viscous_range, grid_points, tolerance,
                                        duration_s, workers, say)
            if predict and "viscous_ns_per_m" in alternative:
                alternative["predictions"] = _predictions(scenario, alternative["viscous_ns_per_m"], float(other),
                                                          duration_s, workers, say)
            record["alternatives"].append(alternative)
    finally:
        if own:
            workers.__exit__(None, None, None)
    return record


def _spring_rate(scenario: Scenario) -> float:
    """The spring's stiffness along the first base axis at the rest point, N/m."""
    from flexbase_control.core.model import RobotModel
    from flexbase_control.core.stiffness import stiffness_from_config

    robot = RobotModel(scenario.model_file)
    spring = stiffness_from_config(scenario.stiffness_config, robot.nb)
    return float(spring.hessian(spring.rest_point(robot.weight_on_base()))[0, 0])


def _stick_zone_mm(record: Mapping[str, Any]) -> float:
    return 1e3 * record["stiction_n"] / record["spring_stiffness_n_per_m"]


def _identify_one(scenario: Scenario, stiction_n: float, target_s: float, viscous_range: tuple[float, float],
                  grid_points: int, tolerance: float, duration_s: float, workers: Workers,
                  say: Callable[[str], None]) -> dict[str, Any]:
    def settling_of(values: list[float]) -> list[float | None]:
        tasks = [FrictionTask(scenario, "ci", v, stiction_n, duration_s) for v in values]
        results = workers.map(run_friction_task, tasks)
        for r in results:
            say(f"  CI, viscous {r['viscous_ns_per_m']:7.3f} N s/m, stiction {stiction_n:g} N: settling "
                f"{r['base_settling_time_s']}")
        return [r["base_settling_time_s"] for r in results]

    try:
        search = search_viscous(settling_of, target_s=target_s, lower=viscous_range[0], upper=viscous_range[1],
                                grid_points=grid_points, tolerance=tolerance, batch=workers.jobs)
    except ReproduceError as exc:
        return {"stiction_n": stiction_n, "error": str(exc)}
    return {"stiction_n": stiction_n, "viscous_ns_per_m": search.viscous_ns_per_m,
            "ci_settling_s": search.settling_s, "bracket_ns_per_m": list(search.bracket),
            "ci_settling_at_bracket_low_s": search.settling_below_s,
            "evaluations": [{"viscous_ns_per_m": v, "ci_settling_s": s} for v, s in search.evaluations.items()]}


def _predictions(scenario: Scenario, viscous: float, stiction: float, duration_s: float, workers: Workers,
                 say: Callable[[str], None]) -> dict[str, Any]:
    tasks = [FrictionTask(scenario, law, viscous, stiction, duration_s) for law in LAW_NAMES]
    results = workers.map(run_friction_task, tasks)
    for r in results:
        say(f"  {r['law']} at ({viscous:.3f} N s/m, {stiction:g} N): settling {r['base_settling_time_s']}")
    return {r["law"]: r for r in results}


def _sensitivity(scenario: Scenario, viscous: float, stiction: float, duration_s: float, workers: Workers,
                 say: Callable[[str], None]) -> list[dict[str, Any]]:
    cases = [("viscous -20 %", viscous * (1 - VISCOUS_SENSITIVITY), stiction, None),
             ("viscous +20 %", viscous * (1 + VISCOUS_SENSITIVITY), stiction, None),
             ("stiction -1 N", viscous, max(0.0, stiction - STICTION_SENSITIVITY_N), None),
             ("stiction +1 N", viscous, stiction + STICTION_SENSITIVITY_N, None),
             (f"frictionloss solref {CREEP_CHECK_SOLREF_S:g} s (10x stiffer: less creep)", viscous, stiction,
              CREEP_CHECK_SOLREF_S)]
    tasks = [FrictionTask(scenario, "ci", v, s, duration_s, friction_solref_s=solref) for _, v, s, solref in cases]
    results = workers.map(run_friction_task, tasks)
    out = []
    for (label, *_), r in zip(cases, results, strict=True):
        say(f"  sensitivity, {label}: CI settling {r['base_settling_time_s']}")
        out.append({"case": label, **r})
    return out


_FRICTION_BLOCK = re.compile(
    r"(?P<comment>(?:^[ \t]*#[^\n]*\n)*)"
    r"^(?P<indent>[ \t]*)guide_viscous_ns_per_m:[^\n]*\n"
    r"^[ \t]*guide_stiction_n:[^\n]*\n", re.MULTILINE)


def friction_comment(record: Mapping[str, Any], width: int = 96) -> list[str]:
    """The YAML comment that says how the friction in the config was found (lines without '#')."""
    low, high = record["viscous_range_ns_per_m"]
    text = (
        "Friction of the guide: not given in the paper.  Identified once with `flexbase-reproduce "
        "identify-friction --write-config` (flexbase_control/study/reproduce.py).  One number cannot fix two "
        f"parameters, so the stiction is fixed at {record['stiction_n']:g} N: its stick zone F/k = "
        f"{_stick_zone_mm(record):.2f} mm lies inside the 2 % settling band of {1e3 * record['band_m']:.1f} mm, "
        "so where the base sticks (and MuJoCo's soft frictionloss creep) does not decide the settling time.  "
        f"The viscous friction was searched over [{low:g}, {high:g}] N s/m (grid, then bisection to "
        f"{record['tolerance_ns_per_m']:g} N s/m) for the smallest value at which CI's release settling time "
        f"(2 % band of the initial deflection, from the release, true state, Table II gains, "
        f"{record['duration_s']:g} s runs) meets the paper's {record['target_settling_s']:g} s: "
        f"{_s(record['ci_settling_s'], 3)} at {record['viscous_ns_per_m']:.2f} N s/m "
        f"({_s(record['ci_settling_at_bracket_low_s'], 3)} at {record['bracket_ns_per_m'][0]:.2f} N s/m).  "
        "Sensitivity and alternatives: docs/results.md.  The other laws' settling times are predictions, "
        "not fits.")
    return textwrap.wrap(text, width=width, break_on_hyphens=False)


def write_friction_to_config(path: str | Path, viscous_ns_per_m: float, stiction_n: float,
                             comment_lines: Sequence[str]) -> Path:
    """Replace the guide friction (and the comment block above it) in a scenario YAML; the file written.

    Everything else in the file is kept as it is; the result is read back and checked.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    matches = list(_FRICTION_BLOCK.finditer(text))
    if len(matches) != 1:
        raise ReproduceError(f"{path}: expected one guide_viscous_ns_per_m / guide_stiction_n pair, "
                             f"found {len(matches)}")
    match = matches[0]
    indent = match.group("indent")
    block = "".join(f"{indent}# {line}".rstrip() + "\n" for line in comment_lines)
    block += (f"{indent}guide_viscous_ns_per_m: {viscous_ns_per_m:.2f}\n"
              f"{indent}guide_stiction_n: {float(stiction_n)!r}\n")
    updated = text[: match.start()] + block + text[match.end():]
    tree = yaml.safe_load(updated)
    bridge = tree["sim_bridge"]["ros__parameters"]
    if (abs(bridge["guide_viscous_ns_per_m"] - round(viscous_ns_per_m, 2)) > 1e-9
            or abs(bridge["guide_stiction_n"] - stiction_n) > 1e-9):
        raise ReproduceError(f"{path}: the rewritten file does not read back the new friction")
    path.write_text(updated, encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------------
# the runs

@dataclass(frozen=True)
class BagTask:
    """One law through one scenario with a bag (sent to a worker process)."""

    scenario: Scenario
    law: str
    out_dir: str
    duration_s: float
    state_source: str


def run_bag_task(task: BagTask) -> dict[str, Any]:
    """run_offline, then the bag's metrics and the per-axis figures the claims need."""
    from flexbase_control.study.analysis import load_run, metrics_from_run
    from flexbase_control.study.experiment import run_offline

    result = run_offline(task.scenario, task.law, Path(task.out_dir), duration_s=task.duration_s,
                         state_source=task.state_source)
    run = load_run(result.bag)
    metrics = metrics_from_run(run)
    return {"law": task.law, "bag": str(result.bag), "wall_s": result.wall_s, "notes": result.notes,
            "metrics": metrics, "base_axis_rms_m": base_axis_rms(run),
            "task_position_rms_m": task_position_rms(metrics)}


def base_axis_rms(run: RunData) -> dict[str, float]:
    """RMS base deflection per base axis after the excitation starts, m."""
    after = run.base_t_s >= run.facts.t_start_s
    deflection = run.deflection_m[after]
    return {name: float(np.sqrt(np.mean(deflection[:, j] ** 2))) for j, name in enumerate(run.base_axis_names)}


def task_position_rms(metrics: Mapping[str, Any], frame: str = "inertial_frame") -> dict[str, float] | None:
    """RMS task position error per axis (x_m, y_m, z_m) from a metrics dict, m (None without task errors)."""
    per = metrics.get("task_error_per_coordinate")
    if not per:
        return None
    return {axis: per[frame][axis]["rms"] for axis in ("x_m", "y_m", "z_m")}


def _truth_task(task: tuple[Scenario, str, float]) -> dict[str, Any]:
    scenario, law, duration = task
    outcome = simulate(scenario, law, duration_s=duration, state_source="truth")
    return {"law": law, **summary(outcome.metrics), "diverged_reason": outcome.diverged_reason,
            "wall_s": outcome.wall_s}


def linear_study(release: Scenario, disturbance: Scenario, laws: Sequence[str]) -> dict[str, Any]:
    """Base-mode eigenvalues of each law in both scenarios, the arm's own modes, and IVD over D_b (claim e)."""
    out: dict[str, Any] = {"release": {}, "release_viscous": {}, "disturbance": {}}
    for name, scenario in (("release", release), ("disturbance", disturbance)):
        for law in laws:
            out[name][law] = linearize(scenario, law, viscous_friction=False).to_json()
        arm = linearize(scenario, "ci", lock_base=True, viscous_friction=False)
        out[f"{name}_arm_locked_base"] = arm.to_json()
    for law in laws:
        out["release_viscous"][law] = linearize(release, law).to_json()
    robot_mass = _total_mass(disturbance)
    k = float(disturbance.stiffness_config.get("k_n_per_m", 2260.0))
    decay = []
    for d_b in IVD_LINEAR_D_B:
        modes = linearize(disturbance, "ivd", {"ivd.d_b_ns_per_m": d_b}, viscous_friction=False)
        decay.append(modes.base_modes["base_z"].decay_rate_per_s)
    out["ivd_d_b_scan"] = {"d_b_ns_per_m": list(IVD_LINEAR_D_B), "base_z_decay_rate_per_s": decay,
                           "total_mass_kg": robot_mass, "base_frequency_rad_s": math.sqrt(k / robot_mass),
                           "paper_d_b_ns_per_m": float(disturbance.controller.get("ivd.d_b_ns_per_m", 25.0))}
    return out


def _total_mass(scenario: Scenario) -> float:
    from flexbase_control.core.model import RobotModel

    return RobotModel(scenario.model_file).m


def evaluate_claims(reproduction: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Check claims (a)-(e) on a reproduction's figures; a claim without its figures is 'not checked'."""
    disturbance = reproduction.get("disturbance", {}).get("laws", {})
    release = reproduction.get("release", {}).get("laws", {})
    linear = reproduction.get("linear", {})

    def attempt(claim: str, statement: str, check: Callable[[], Any]) -> dict[str, Any]:
        try:
            return check().to_json()
        except (ClaimInputError, KeyError, TypeError) as exc:
            return {"claim": claim, "statement": statement, "held": None, "figures": {},
                    "explanation": f"missing figures ({exc})"}

    def arm_frequencies() -> list[float]:
        return [m["natural_frequency_rad_s"] for m in linear["disturbance_arm_locked_base"]["modes"]
                if m["imag_rad_s"] > 1e-6]

    scan = linear.get("ivd_d_b_scan", {})
    return [
        attempt("a", "Section V: LVD and PA damp the base better than CI and IVD",
                lambda: claim_a_base_damping({law: r["metrics"] for law, r in disturbance.items()})),
        attempt("b", "Section V: for LVD and PA the disturbance moves the base only along z",
                lambda: claim_b_base_along_z({law: r["base_axis_rms_m"] for law, r in disturbance.items()})),
        attempt("c", "Section V: for LVD and PA the task error is mainly along z",
                lambda: claim_c_task_error_along_z({law: r["task_position_rms_m"] for law, r in disturbance.items()
                                                    if r.get("task_position_rms_m")})),
        attempt("d", "Section VI: CI settles slowest and PA fastest",
                lambda: claim_d_release_order({law: r["metrics"]["base_settling_time_s"]
                                               for law, r in release.items()})),
        attempt("e", "Section V: IVD's gain is hard to tune because base and arm share a frequency band",
                lambda: claim_e_ivd_tuning(scan["d_b_ns_per_m"], scan["base_z_decay_rate_per_s"],
                                           base_frequency_rad_s=scan["base_frequency_rad_s"],
                                           arm_frequencies_rad_s=arm_frequencies(),
                                           total_mass_kg=scan["total_mass_kg"],
                                           paper_d_b=scan["paper_d_b_ns_per_m"])),
    ]


def _remove_old_bags(out: Path, scenario: str, laws: Sequence[str]) -> None:
    for law in laws:
        bag = out / scenario / law / "bag"
        if bag.exists():
            shutil.rmtree(bag)


def reproduce(out: Path, *, laws: Sequence[str] = LAW_NAMES, durations: Mapping[str, float] = DURATIONS_S,
              sweeps: bool = True, jobs: int = 1, extra_config: Sequence[str | Path] = (), overwrite: bool = False,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run everything the results need into ``out``; the JSON-ready reproduction (claims included)."""
    say = progress or (lambda line: None)
    release = Scenario.load("release", extra_config)
    disturbance = Scenario.load("disturbance", extra_config)
    for name in ("release", "disturbance"):
        existing = [law for law in laws if (out / name / law / "bag").exists()]
        if existing and not overwrite:
            raise ReproduceError(f"{out / name} already holds bags of {existing}: use --overwrite or a new --out")
        _remove_old_bags(out, name, laws)
    started = datetime.datetime.now(datetime.UTC)
    reproduction: dict[str, Any] = {
        "generated_utc": started.isoformat(timespec="seconds"), "git_commit": _git_commit(),
        "laws": list(laws), "durations_s": dict(durations),
        "friction": {"guide_viscous_ns_per_m": release.bridge.get("guide_viscous_ns_per_m"),
                     "guide_stiction_n": release.bridge.get("guide_stiction_n"),
                     "config": str(resolve_config("scenario_release.yaml"))},
        "scenarios": {"release": {"release_s": release.start_s,
                                  "offset_m": release.bridge.get("initial.base_offset_m"),
                                  "enable_threshold_m": release.controller.get("enable.threshold_m")},
                      "disturbance": {"start_s": disturbance.start_s}},
    }
    with Workers(min(jobs, max(1, len(laws)))) as workers:
        for name, scenario, state in (("release", release, RELEASE_STATE),
                                      ("disturbance", disturbance, DISTURBANCE_STATE)):
            say(f"{name}: {', '.join(laws)}, {durations[name]:g} s, {state} state")
            tasks = [BagTask(scenario, law, str(out / name), durations[name], state) for law in laws]
            results = workers.map(run_bag_task, tasks, lambda r: say(
                f"  {r['law']}: settling {r['metrics']['base_settling_time_s']}, peak "
                f"{r['metrics']['base_peak_deflection_m']:.4f} m ({r['wall_s']:.0f} s wall)"))
            reproduction[name] = {"state_source": state, "duration_s": durations[name],
                                  "laws": {r["law"]: r for r in results}}
        say("release with the true state")
        truth = workers.map(_truth_task, [(release, law, durations["release"]) for law in laws])
        reproduction["release_truth"] = {"state_source": "truth", "laws": {r["law"]: r for r in truth}}
        say("linearised closed loops")
        reproduction["linear"] = linear_study(release, disturbance, laws)
        if sweeps:
            reproduction["sweeps"] = _run_sweeps(out, {"release": release, "disturbance": disturbance}, laws,
                                                 workers.jobs, say)
    from flexbase_control.study.report import write_report

    figures = []
    for name in ("release", "disturbance"):
        bags = [r["bag"] for r in reproduction[name]["laws"].values()]
        figures += [str(p) for p in write_report(out / name, bags, scenario=name)]
    reproduction["figures"] = figures
    reproduction["claims"] = evaluate_claims(reproduction)
    return reproduction


def _run_sweeps(out: Path, scenarios: Mapping[str, Scenario], laws: Sequence[str], jobs: int,
                say: Callable[[str], None]) -> dict[str, Any]:
    """The SWEEPS (true state), each written to DIR/sweeps/<scenario>-<law>-<gain>/sweep.json and .png."""
    from flexbase_control.study.sweep import figure_sweep, run_sweep

    results = {}
    for scenario_name, law, param, values, duration in SWEEPS:
        if law not in laws:
            continue
        say(f"sweep {law} in the {scenario_name} scenario: {param} over {list(values)}")
        result = run_sweep(scenarios[scenario_name], law, param, values, duration_s=duration, state_source="truth",
                           jobs=jobs, progress=lambda line: say(f"  {line}"))
        listed = ",".join(f"{v:g}" for v in values)
        result["command"] = (f"flexbase-sweep --law {law} --param {param} --values {listed} "
                             f"--scenario {scenario_name} --duration {duration:g} --jobs {jobs}")
        target = out / "sweeps" / f"{scenario_name}-{law}-{param.replace('.', '-')}"
        target.mkdir(parents=True, exist_ok=True)
        _write_json(result, target / "sweep.json")
        figure_sweep(result).savefig(target / "sweep.png", dpi=110)
        result["figure"] = str(target / "sweep.png")
        results[f"{scenario_name}-{law}"] = result
    return results


def _git_commit() -> str | None:
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                                cwd=Path(__file__).resolve().parent, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


# ---------------------------------------------------------------------------------------------
# the Markdown

def _s(value: float | None, digits: int = 2) -> str:
    return "not settled" if value is None else f"{value:.{digits}f} s"


def _mm(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{1e3 * value:.{digits}f} mm"


def _num(value: Any, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _band_text(release_facts: Mapping[str, Any]) -> str:
    offset = release_facts.get("offset_m")
    if not offset:
        return "of the initial deflection"
    return f"{1e3 * SETTLING_FRACTION * float(np.linalg.norm(offset)):.1f} mm"


def _cm(value: Any) -> str:
    if isinstance(value, list | tuple):
        value = value[0] if len(value) == 1 else None
    return "?" if value is None else f"{100 * value:+.1f} cm"


def _verdict(held: bool | None) -> str:
    return "**held**" if held else "not checked" if held is None else "**not held**"


def _eig(mode: Mapping[str, Any]) -> str:
    return f"{mode['real_per_s']:+.2f} ± {abs(mode['imag_rad_s']):.2f}j"


def render_results(reproduction: Mapping[str, Any], friction_record: Mapping[str, Any] | None = None) -> str:
    """docs/results.md from a reproduction (and the friction identification record, if any)."""
    laws = list(reproduction["laws"])
    release = reproduction.get("release", {}).get("laws", {})
    truth = reproduction.get("release_truth", {}).get("laws", {})
    disturbance = reproduction.get("disturbance", {}).get("laws", {})
    durations = reproduction["durations_s"]
    friction = reproduction["friction"]
    rel_facts = reproduction.get("scenarios", {}).get("release", {})
    dist_start = reproduction.get("scenarios", {}).get("disturbance", {}).get("start_s", 5.0)
    lines = [
        "# Results: the paper's comparison reproduced offline",
        "",
        "<!-- generated by flexbase-reproduce (flexbase_control/study/reproduce.py); do not edit by hand -->",
        "",
        f"Generated {reproduction['generated_utc']} at commit `{reproduction.get('git_commit') or 'unknown'}` by",
        "",
        f"    {reproduction.get('command', 'flexbase-reproduce')}",
        "",
        "Offline transport (MuJoCo plant at 3 kHz, the package's laws and estimator in one process).",
        f"Release (Section VI, linear guide, Table II gains): {durations['release']:g} s, base released at "
        f"{rel_facts.get('release_s', 0.5):g} s from {_cm(rel_facts.get('offset_m'))}, law enabled at "
        f"{_cm(rel_facts.get('enable_threshold_m'))}, base and momentum from the camera model and the "
        f"Kalman filter ({RELEASE_STATE} state) as in the paper's experiment; the true-state column "
        "is the same run fed by the simulator's state. "
        f"Disturbance (Section V, 3-DoF base, Table I gains): {durations['disturbance']:g} s, eq. (26) from "
        f"{dist_start:g} s, {DISTURBANCE_STATE} state as in the paper's simulation. Guide friction: viscous "
        f"{friction['guide_viscous_ns_per_m']} N s/m, stiction {friction['guide_stiction_n']} N "
        + ("(identified, see below). " if friction_record and "viscous_ns_per_m" in friction_record
           else "(see below). ")
        + "The arm's task pose is an assumption (the paper does not give it).",
        "",
        "## Comparison table",
        "",
        "| law | release settling, paper | release settling, here (estimated state) | here (true state) "
        "| release RMS base deflection | disturbance: peak base deflection | RMS base deflection "
        "| task position error RMS / max (inertial) | peak effort ratio release / disturbance |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for law in laws:
        r = release.get(law, {}).get("metrics", {})
        t = truth.get(law, {})
        d = disturbance.get(law, {}).get("metrics", {})
        lines.append(
            f"| {law.upper()} | {PAPER_RELEASE_TEXT.get(law, '-')} | {_s(r.get('base_settling_time_s'))} "
            f"| {_s(t.get('base_settling_time_s'))} | {_mm(r.get('base_rms_deflection_m'), 2)} "
            f"| {_mm(d.get('base_peak_deflection_m'), 2)} "
            f"| {_mm(d.get('base_rms_deflection_m'), 2)} "
            f"| {_mm(d.get('task_position_error_inertial_rms_m'), 2)} / "
            f"{_mm(d.get('task_position_error_inertial_max_m'), 2)} "
            f"| {_num(r.get('max_effort_ratio'))} / {_num(d.get('max_effort_ratio'))} |")
    lines += [
        "",
        "The paper gives no numbers for the disturbance scenario: its Figs. 5 and 6 are qualitative "
        "(LVD and PA damp the base better, and decouple it; see the claims below), so the paper's "
        "column for it would be empty. Release settling times in the paper are read off Fig. 7.",
        "",
        "Definitions (flexbase_control.study.analysis):",
        "",
        f"- settling time: the last exit of |b - b_d| from the band, minus the start (release: the "
        f"rope is cut; disturbance: its onset, {dist_start:g} s); band = {SETTLING_FRACTION:.0%} of the "
        "initial deflection "
        f"for the release ({_band_text(rel_facts)}), {SETTLING_FRACTION:.0%} of the peak deflection for the "
        "disturbance; "
        "'not settled' if the base is still outside, or has not stayed inside for 1 s, when the run "
        f"ends. A {1e3 * SETTLING_BAND_1MM_M:g} mm band is in the metrics too.",
        "- base deflection: |b - b_d| from the simulator's true base state, after the start; RMS over "
        "the samples after the start.",
        "- task position error: world end-effector position against the desired one with the base at "
        "b_d (the paper's Fig. 6), after the start.",
        "- peak effort ratio: max over time and joints of |tau_i| / limit_i of the commanded torque.",
        "",
    ]
    lines += _render_linear(reproduction.get("linear"), laws)
    lines += _render_claims(reproduction.get("claims", []))
    lines += _render_friction(friction, friction_record)
    lines += _render_sweeps(reproduction.get("sweeps"))
    lines += [
        "## Notes on the method", "",
        "- The settling time moves in steps of about half an oscillation period (0.28 s here): the last exit "
        "from the band jumps from one peak to the one before as damping grows. Laws whose last band exit falls "
        "on the same oscillation tie, which is why claim (d) treats times within "
        f"{SETTLING_RESOLUTION_S:g} s as equal; the release RMS deflection is a smoother companion measure.",
        "- The guide friction is identified from one number, so the other laws' release times depend on how "
        "it is split between stiction and viscous friction (see the table of alternatives above).",
        "- The linearised eigenvalues leave out stiction, torque limits, the rate limit and the estimator; the "
        "time-domain runs have all of them.",
        "",
    ]
    if reproduction.get("figures"):
        lines += ["## Figures", "", "Written by this run (not in the repository):", ""]
        lines += [f"- `{path}`" for path in reproduction["figures"]]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _render_linear(linear: Mapping[str, Any] | None, laws: Sequence[str]) -> list[str]:
    if not linear:
        return []
    lines = ["## Linearised closed loop (true state)", "",
             "Slowest base mode, eigenvalue in 1/s (flexbase_control.study.sweep.linearize: finite differences of "
             "pinocchio's dynamics with the law's torque at the equilibrium; no stiction, no torque limits, "
             "continuous time). The 3-DoF base of Section V has no friction; the guide is shown without and "
             "with its viscous friction.", "",
             "| law | release (guide, Table II), no friction | with viscous friction "
             "| disturbance, base z (3-DoF, Table I) | disturbance, base x / y |",
             "|---|---|---|---|---|"]
    for law in laws:
        rel = linear["release"].get(law)
        dis = linear["disturbance"].get(law)
        if rel is None or dis is None:
            continue
        viscous = linear.get("release_viscous", {}).get(law)
        modes = dis["base_modes"]
        lines.append(f"| {law.upper()} | {_eig(rel['base_modes']['base_z'])} "
                     f"| {_eig(viscous['base_modes']['base_z']) if viscous else '-'} | {_eig(modes['base_z'])} "
                     f"| {_eig(modes['base_x'])} / {_eig(modes['base_y'])} |")
    arm = linear.get("disturbance_arm_locked_base", {}).get("modes", [])
    oscillating = [m for m in arm if m["imag_rad_s"] > 1e-6]
    scan = linear.get("ivd_d_b_scan")
    lines.append("")
    if oscillating:
        lines.append("Arm modes on a locked base with CI, Table I: " + ", ".join(
            f"{m['natural_frequency_rad_s']:.1f} rad/s (zeta {m['damping_ratio']:.2f})" for m in oscillating)
            + (f"; the base alone: sqrt(k/m) = {scan['base_frequency_rad_s']:.2f} rad/s." if scan else "."))
        lines.append("")
    return lines


def _render_claims(claims: Sequence[Mapping[str, Any]]) -> list[str]:
    if not claims:
        return []
    lines = ["## The paper's claims", "",
             "Each claim is a function in flexbase_control/study/claims.py; the thresholds that turn the paper's "
             "words into numbers are stated with each verdict.", ""]
    for claim in claims:
        lines.append(f"- ({claim['claim']}) {claim['statement']}: {_verdict(claim['held'])}. {claim['explanation']}")
    lines.append("")
    return lines


def _render_friction(friction: Mapping[str, Any], record: Mapping[str, Any] | None) -> list[str]:
    lines = ["## Guide friction (not in the paper)", "",
             f"In use: viscous {friction['guide_viscous_ns_per_m']} N s/m, stiction {friction['guide_stiction_n']} N "
             f"(`{Path(friction['config']).name}`; MuJoCo joint damping and frictionloss of the guide)."]
    if record is None or "viscous_ns_per_m" not in record:
        lines += ["", "No identification record was given (`flexbase-reproduce identify-friction --out DIR` "
                  "writes DIR/friction.json; pass it with --friction-record).", ""]
        return lines
    low, high = record["viscous_range_ns_per_m"]
    lines += [
        "",
        f"Identified with `{record.get('command', 'flexbase-reproduce identify-friction')}`. Procedure: one "
        f"number (CI's {record['target_settling_s']:g} s) cannot fix two parameters, so the stiction was fixed at "
        f"{record['stiction_n']:g} N: its stick zone F/k = {_stick_zone_mm(record):.2f} mm lies inside "
        f"the {1e3 * record['band_m']:.1f} mm settling band, so where the base sticks, and MuJoCo's soft "
        "frictionloss (a 'stuck' base creeps), cannot decide the settling time. The viscous friction was "
        "then searched over "
        f"[{low:g}, {high:g}] N s/m ({record['grid_points']} grid points, then bisection to "
        f"{record['tolerance_ns_per_m']:g} N s/m) for the smallest value at which CI settles within "
        f"{record['target_settling_s']:g} s ({record['band']}, from the release, {record['state_source']} state: "
        f"CI does not read the base state, so the estimator cannot change its run; {record['duration_s']:g} s runs).",
        "",
        f"Result: viscous **{record['viscous_ns_per_m']:.2f} N s/m** at stiction **{record['stiction_n']:g} N**: CI "
        f"settles in {_s(record['ci_settling_s'], 3)} ({_s(record['ci_settling_at_bracket_low_s'], 3)} at "
        f"{record['bracket_ns_per_m'][0]:.2f} N s/m).",
        "",
        "CI's settling time against the viscous friction (every evaluation of the search):",
        "",
        "| viscous (N s/m) | " + " | ".join(f"{e['viscous_ns_per_m']:.1f}" for e in record["evaluations"]) + " |",
        "|---|" + "---|" * len(record["evaluations"]),
        "| CI settling | " + " | ".join(_s(e["ci_settling_s"]) for e in record["evaluations"]) + " |",
        "",
    ]
    if record.get("sensitivity"):
        lines += ["Sensitivity of CI's settling time at the identified point:", ""]
        lines += [f"- {case['case']}: {_s(case['base_settling_time_s'], 3)}" for case in record["sensitivity"]]
        lines.append("")
    rows = []
    if record.get("predictions"):
        rows.append((record["stiction_n"], record["viscous_ns_per_m"], record["predictions"]))
    for alternative in record.get("alternatives", []):
        if alternative.get("predictions"):
            rows.append((alternative["stiction_n"], alternative["viscous_ns_per_m"], alternative["predictions"]))
        elif alternative.get("error"):
            lines.append(f"- stiction {alternative['stiction_n']:g} N: {alternative['error']}")
    if rows:
        lines += ["Release settling times (true state) under each friction pair that reproduces CI's 2.5 s: "
                  "the other laws' times are predictions, and this is how much they depend on the choice "
                  "identifiability forced:", "",
                  "| stiction (N) | viscous (N s/m) | " + " | ".join(law.upper() for law in LAW_NAMES) + " |",
                  "|---|---|" + "---|" * len(LAW_NAMES)]
        for stiction, viscous, predictions in rows:
            lines.append(f"| {stiction:g} | {viscous:.2f} | "
                         + " | ".join(_s(predictions[law]["base_settling_time_s"]) for law in LAW_NAMES) + " |")
        lines += ["| paper | | " + " | ".join(PAPER_RELEASE_TEXT[law] for law in LAW_NAMES) + " |", ""]
    return lines


def _render_best_gains(sweeps: Mapping[str, Any]) -> list[str]:
    """One row per release sweep: the paper's gain and the best one, and what each achieves."""
    rows = []
    for result in sweeps.values():
        if result["scenario"] != "release":
            continue
        law, param, paper_value = result["law"], result["param"], result.get("scenario_value")
        best = best_point(result["points"], "release")
        paper_point = next((p for p in result["points"] if paper_value is not None
                            and math.isclose(p["value"], paper_value)), None)

        def cells(point: Mapping[str, Any] | None) -> str:
            if point is None:
                return "- | - | -"
            return (f"{point['value']:g} | {_s(point.get('base_settling_time_s'))} "
                    f"| {_num(point.get('max_effort_ratio'))}, {_mm(point.get('task_position_error_max_m'), 0)}")

        rows.append(f"| {law.upper()} | `{param}` | {cells(paper_point)} | {cells(best)} "
                    f"| {PAPER_RELEASE_TEXT.get(law, '-')} |")
    if not rows:
        return []
    return ["Release, best gains against the paper's (true state, identified friction):", "",
            "| law | gain | paper's value | settling | peak effort ratio, max task error | best value | settling "
            "| peak effort ratio, max task error | paper's settling |",
            "|---|---|---|---|---|---|---|---|---|", *rows, ""]


def _render_sweeps(sweeps: Mapping[str, Any] | None) -> list[str]:
    if not sweeps:
        return []
    lines = ["## Gain sweeps (true state)", "",
             "One gain of one law varied, everything else (the task stiffness K_x included) as in the paper's "
             "table; guide friction as identified. Best: release, the fastest settling; disturbance, the "
             "smallest RMS base deflection; among the runs that neither diverged nor reached a torque limit "
             "(peak effort ratio < 1) and whose linearised loop is stable. Linear column: the slowest base "
             "mode's decay rate -Re(lambda) of the linearised loop (with the guide's viscous friction, without "
             "stiction), marked when any of its modes is unstable. Each sweep is rerun alone by the command "
             "above its table.", ""]
    lines += _render_best_gains(sweeps)
    for result in sweeps.values():
        law, param, scenario = result["law"], result["param"], result["scenario"]
        paper_value = result.get("scenario_value")
        table = "Table II" if scenario == "release" else "Table I"
        lines += [f"### {law.upper()}, {scenario} scenario ({table}): `{param}` ({GAIN_SPECS[param].description})",
                  "", f"    {result.get('command', '')}".rstrip(), "",
                  "| value | settling | RMS base deflection | peak effort ratio | max task position error "
                  "| linear decay rate (1/s) |", "|---|---|---|---|---|---|"]
        for point in sorted(result["points"], key=lambda p: p["value"]):
            marks = " (paper)" if paper_value is not None and math.isclose(point["value"], paper_value) else ""
            if point.get("error"):
                lines.append(f"| {point['value']:g}{marks} | error: {point['error']} | | | | |")
                continue
            linear = point.get("linear", {})
            decay_text = _num(linear.get("base_decay_rate_per_s"), 3)
            if linear and not linear["stable"]:
                decay_text += f" (unstable: max Re {linear['max_real_part_per_s']:+.3f})"
            status = "diverged" if point.get("diverged") else _s(point.get("base_settling_time_s"))
            lines.append(f"| {point['value']:g}{marks} | {status} | {_mm(point.get('base_rms_deflection_m'), 2)} "
                         f"| {_num(point.get('max_effort_ratio'))} | {_mm(point.get('task_position_error_max_m'), 1)} "
                         f"| {decay_text} |")
        best = best_point(result["points"], scenario)
        paper_point = next((p for p in result["points"] if paper_value is not None
                            and math.isclose(p["value"], paper_value)), None)
        lines.append("")
        if best is None:
            lines.append("Best: none of the values was usable.")
        elif scenario == "release":
            lines.append(f"Best: {param} = {best['value']:g}: settling {_s(best.get('base_settling_time_s'))}, peak "
                         f"effort ratio {_num(best.get('max_effort_ratio'))}"
                         + (f"; at the paper's {paper_value:g}: {_s(paper_point.get('base_settling_time_s'))}"
                            if paper_point else "")
                         + f"; the paper reports {PAPER_RELEASE_TEXT.get(law, '-')} for {law.upper()}.")
        else:
            lines.append(f"Best: {param} = {best['value']:g}: RMS base deflection "
                         f"{_mm(best.get('base_rms_deflection_m'), 2)}"
                         + (f"; at the paper's {paper_value:g}: {_mm(paper_point.get('base_rms_deflection_m'), 2)}"
                            if paper_point else "") + ".")
        lines.append("")
    return lines


# ---------------------------------------------------------------------------------------------
# command line

def _write_json(data: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


def _parse_laws(text: str) -> list[str]:
    from flexbase_control.study.experiment import parse_laws

    return parse_laws(text)


def _non_negative_list(text: str) -> list[float]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {part!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {part}")
        values.append(value)
    return values


def _range(text: str) -> tuple[float, float]:
    values = _non_negative_list(text)
    if len(values) != 2 or not values[0] < values[1]:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH with 0 <= LOW < HIGH, got {text!r}")
    return values[0], values[1]


def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-reproduce (subcommands run and identify-friction)."""
    parser = argparse.ArgumentParser(
        prog="flexbase-reproduce",
        description="Reproduce the paper's comparison offline and regenerate docs/results.md "
                    "('run', the default), or identify the guide friction ('identify-friction').")
    commands = parser.add_subparsers(dest="command")
    run = commands.add_parser("run", help="run both scenarios, the claims and the sweeps; write the results")
    run.add_argument("--out", type=Path, default=Path("out/reproduce"), metavar="DIR")
    run.add_argument("--quick", action="store_true",
                     help=f"short runs ({QUICK_DURATIONS_S['release']:g} s / {QUICK_DURATIONS_S['disturbance']:g} s), "
                          "no sweeps; the results go to DIR/results.md unless --results is given")
    run.add_argument("--results", type=Path, default=None, metavar="PATH",
                     help="the Markdown to write (default: docs/results.md; DIR/results.md with --quick)")
    run.add_argument("--laws", type=_parse_laws, default=list(LAW_NAMES), help="comma-separated (default: all four)")
    run.add_argument("--release-duration", type=positive_float, default=None, metavar="S")
    run.add_argument("--disturbance-duration", type=positive_float, default=None, metavar="S")
    run.add_argument("--no-sweeps", action="store_true")
    run.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N")
    run.add_argument("--config", action="append", default=[], metavar="YAML",
                     help="extra ROS parameter files for both scenarios (repeatable)")
    run.add_argument("--friction-record", type=Path, default=None, metavar="JSON",
                     help="the identification record to summarise (default: DIR/friction.json if present)")
    run.add_argument("--overwrite", action="store_true", help="replace the bags of an earlier run in DIR")
    run.add_argument("--render-only", type=Path, default=None, metavar="JSON",
                     help="rewrite the Markdown from a saved DIR/reproduction.json without running anything")
    ident = commands.add_parser("identify-friction", help="identify the guide friction from CI's settling time")
    ident.add_argument("--out", type=Path, default=Path("out/reproduce"), metavar="DIR")
    ident.add_argument("--stiction", type=float, default=FRICTION_STICTION_N, metavar="N",
                       help=f"the fixed stiction, N (default {FRICTION_STICTION_N:g})")
    ident.add_argument("--alternatives", type=_non_negative_list, default=[], metavar="N1,N2",
                       help="other stictions to identify the viscous friction for (identifiability study)")
    ident.add_argument("--viscous-range", type=_range, default=FRICTION_VISCOUS_RANGE, metavar="LOW,HIGH")
    ident.add_argument("--target", type=positive_float, default=FRICTION_TARGET_S, metavar="S")
    ident.add_argument("--grid-points", type=int, default=FRICTION_GRID_POINTS)
    ident.add_argument("--tolerance", type=positive_float, default=FRICTION_TOLERANCE_NS_PER_M, metavar="NS_PER_M")
    ident.add_argument("--duration", type=positive_float, default=FRICTION_DURATION_S, metavar="S")
    ident.add_argument("--no-predict", action="store_true", help="skip the other laws' settling times")
    ident.add_argument("--no-sensitivity", action="store_true")
    ident.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N")
    ident.add_argument("--config", action="append", default=[], metavar="YAML")
    ident.add_argument("--write-config", action="store_true",
                       help="write the identified friction into config/scenario_release.yaml (or --config-file)")
    ident.add_argument("--from-record", type=Path, default=None, metavar="JSON",
                       help="take an earlier DIR/friction.json instead of searching (with --write-config)")
    ident.add_argument("--config-file", type=Path, default=None, metavar="YAML",
                       help="the scenario file --write-config rewrites (default: the package's scenario_release.yaml)")
    return parser


def _command_line(argv: Sequence[str]) -> str:
    return "flexbase-reproduce " + " ".join(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-reproduce``; exit code 2 for bad options, 1 when a step fails."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("run", "identify-friction", "-h", "--help"):
        argv = ["run", *argv]
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_jobs(args.jobs)
    except ValueError as exc:
        parser.error(str(exc))
    say = lambda line: print(line, flush=True)  # noqa: E731
    if args.command == "identify-friction":
        return _main_identify(parser, args, argv, say)
    return _main_run(parser, args, argv, say)


def _main_identify(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str],
                   say: Callable[[str], None]) -> int:
    if args.grid_points < 2:
        parser.error(f"--grid-points: expected at least 2, got {args.grid_points}")
    if not (math.isfinite(args.stiction) and args.stiction >= 0):
        parser.error(f"--stiction: expected a finite number >= 0, got {args.stiction}")
    try:
        scenario = Scenario.load("release", args.config)
    except ExperimentError as exc:
        parser.error(str(exc))
    if args.from_record is not None:
        if not args.from_record.is_file():
            parser.error(f"--from-record: {args.from_record} not found")
        record = json.loads(args.from_record.read_text())
    else:
        say(f"identifying the guide friction: stiction {args.stiction:g} N fixed, viscous in "
            f"{list(args.viscous_range)} N s/m, CI's settling target {args.target:g} s")
        with Workers(args.jobs) as workers:
            record = identify_friction(scenario, stiction_n=args.stiction, target_s=args.target,
                                       viscous_range=args.viscous_range, grid_points=args.grid_points,
                                       tolerance=args.tolerance, duration_s=args.duration,
                                       alternatives=args.alternatives, predict=not args.no_predict,
                                       sensitivity=not args.no_sensitivity, workers=workers, progress=say)
        record["command"] = _command_line(argv)
        say(f"wrote {_write_json(record, args.out / 'friction.json')}")
    if "error" in record:
        print(f"flexbase-reproduce: error: {record['error']}", file=sys.stderr)
        return 1
    say(f"identified: viscous {record['viscous_ns_per_m']:.2f} N s/m at stiction {record['stiction_n']:g} N "
        f"(CI settles in {record['ci_settling_s']} s)")
    if args.write_config:
        path = args.config_file or resolve_config("scenario_release.yaml")
        write_friction_to_config(path, record["viscous_ns_per_m"], record["stiction_n"], friction_comment(record))
        say(f"wrote the friction into {path}")
    return 0


def _main_run(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str],
              say: Callable[[str], None]) -> int:
    results = args.results or ((args.out / "results.md") if args.quick else Path("docs/results.md"))
    friction_path = args.friction_record or (args.out / "friction.json")
    if args.friction_record is not None and not args.friction_record.is_file():
        parser.error(f"--friction-record: {args.friction_record} not found")
    friction_record = json.loads(friction_path.read_text()) if friction_path.is_file() else None
    if args.render_only is not None:
        if not args.render_only.is_file():
            parser.error(f"--render-only: {args.render_only} not found")
        reproduction = json.loads(args.render_only.read_text())
    else:
        durations = dict(QUICK_DURATIONS_S if args.quick else DURATIONS_S)
        if args.release_duration is not None:
            durations["release"] = args.release_duration
        if args.disturbance_duration is not None:
            durations["disturbance"] = args.disturbance_duration
        try:
            reproduction = reproduce(args.out, laws=args.laws, durations=durations,
                                     sweeps=not (args.quick or args.no_sweeps), jobs=args.jobs,
                                     extra_config=args.config, overwrite=args.overwrite, progress=say)
        except (ExperimentError, ReproduceError) as exc:
            print(f"flexbase-reproduce: error: {exc}", file=sys.stderr)
            return 1
        reproduction["command"] = _command_line(argv)
        say(f"wrote {_write_json(reproduction, args.out / 'reproduction.json')}")
    for claim in reproduction["claims"]:
        say(f"claim ({claim['claim']}): {_verdict(claim['held']).strip('*')}: {claim['explanation']}")
    results.parent.mkdir(parents=True, exist_ok=True)
    rendered = render_results(reproduction, friction_record)
    results.write_text(rendered, encoding="utf-8")
    say(f"wrote {results}")
    readme = results.resolve().parent.parent / "README.md"
    if not args.quick and results.name == "results.md" and readme.is_file() and README_BEGIN in readme.read_text():
        update_readme(readme, rendered)
        say(f"updated the results section of {readme}")
    return 0


README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"
#: the sections of docs/results.md that the README shows (the rest stays in docs/results.md)
README_SECTIONS = ("## Comparison table", "## The paper's claims")


def _sections(markdown: str, headings: Sequence[str]) -> list[str]:
    """The named level-2 sections of a Markdown text, each up to the next level-2 heading."""
    parts = re.split(r"(?m)^(?=## )", markdown)
    return [part.strip() for part in parts if part.startswith(tuple(headings))]


def update_readme(readme: Path, rendered: str) -> None:
    """Replace the README's generated results block with the comparison table and the claims."""
    text = readme.read_text(encoding="utf-8")
    start, end = text.index(README_BEGIN) + len(README_BEGIN), text.index(README_END)
    best = re.search(r"(?ms)^Release, best gains.*?(?=^###|\Z)", rendered)
    body = ["", "## Results: the paper reproduced", "",
            "<!-- generated by flexbase-reproduce (make reproduce) from docs/results.md; do not edit by hand -->", "",
            "Regenerate with `make reproduce` (`flexbase-reproduce --out out/reproduce --jobs 2`, about 10 min on "
            "2 cores). The full report (linearised modes, friction identification, every sweep) is "
            "[docs/results.md](docs/results.md).", ""]
    for section in _sections(rendered, README_SECTIONS):
        body += ["#" + section, ""]
    if best is not None:
        body += ["### Best gains found by the sweeps", "", best.group(0).strip(), ""]
    readme.write_text(text[:start] + "\n".join(body) + "\n" + text[end:], encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
