# SPDX-License-Identifier: BSD-3-Clause
"""The guide friction (not given in the paper), identified once from CI's release settling time.

``flexbase-reproduce identify-friction [--write-config]`` runs :func:`identify_friction` and can write
the result into the scenario's parameter file (:func:`write_friction_to_config`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.analysis import SETTLING_FRACTION
from flexbase_control.study.executor import Executor, open_executor
from flexbase_control.study.experiment import OfflineLoop, Scenario
from flexbase_control.study.sweep import simulate, summary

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

def seconds_text(value: float | None, digits: int = 2) -> str:
    """A settling time as the results write it: "1.23 s", or "not settled"."""
    return "not settled" if value is None else f"{value:.{digits}f} s"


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
                      predict: bool = True, sensitivity: bool = True, workers: Executor | None = None,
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
    workers = workers if workers is not None else open_executor(1)
    say = progress or (lambda line: None)
    try:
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
            workers.close()
    return record


def _spring_rate(scenario: Scenario) -> float:
    """The spring's stiffness along the first base axis at the rest point, N/m."""
    from flexbase_control.core.stiffness import stiffness_from_config

    robot = scenario.robot_model()
    spring = stiffness_from_config(scenario.stiffness_config, robot.nb)
    return float(spring.hessian(spring.rest_point(robot.weight_on_base()))[0, 0])


def stick_zone_mm(record: Mapping[str, Any]) -> float:
    """The stick zone of the identified stiction, F_s / k, mm."""
    return 1e3 * record["stiction_n"] / record["spring_stiffness_n_per_m"]


def _identify_one(scenario: Scenario, stiction_n: float, target_s: float, viscous_range: tuple[float, float],
                  grid_points: int, tolerance: float, duration_s: float, workers: Executor,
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


def _predictions(scenario: Scenario, viscous: float, stiction: float, duration_s: float, workers: Executor,
                 say: Callable[[str], None]) -> dict[str, Any]:
    tasks = [FrictionTask(scenario, law, viscous, stiction, duration_s) for law in LAW_NAMES]
    results = workers.map(run_friction_task, tasks)
    for r in results:
        say(f"  {r['law']} at ({viscous:.3f} N s/m, {stiction:g} N): settling {r['base_settling_time_s']}")
    return {r["law"]: r for r in results}


def _sensitivity(scenario: Scenario, viscous: float, stiction: float, duration_s: float, workers: Executor,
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
        f"{stick_zone_mm(record):.2f} mm lies inside the 2 % settling band of {1e3 * record['band_m']:.1f} mm, "
        "so where the base sticks (and MuJoCo's soft frictionloss creep) does not decide the settling time.  "
        f"The viscous friction was searched over [{low:g}, {high:g}] N s/m (grid, then bisection to "
        f"{record['tolerance_ns_per_m']:g} N s/m) for the smallest value at which CI's release settling time "
        f"(2 % band of the initial deflection, from the release, true state, Table II gains, "
        f"{record['duration_s']:g} s runs) meets the paper's {record['target_settling_s']:g} s: "
        f"{seconds_text(record['ci_settling_s'], 3)} at {record['viscous_ns_per_m']:.2f} N s/m "
        f"({seconds_text(record['ci_settling_at_bracket_low_s'], 3)} at {record['bracket_ns_per_m'][0]:.2f} N s/m).  "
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
