# SPDX-License-Identifier: BSD-3-Clause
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

import datetime
import json
import math
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.paths import resolve_config
from flexbase_control.study.analysis import RunData, jsonable
from flexbase_control.study.claims import (
    ClaimInputError,
    claim_a_base_damping,
    claim_b_base_along_z,
    claim_c_task_error_along_z,
    claim_d_release_order,
    claim_e_ivd_tuning,
)
from flexbase_control.study.estimator_errors import run_estimator_errors
from flexbase_control.study.executor import Executor, open_executor
from flexbase_control.study.experiment import Scenario
from flexbase_control.study.friction import ReproduceError
from flexbase_control.study.linear import linearize
from flexbase_control.study.progress import SimulatedTime
from flexbase_control.study.sweep import simulate, summary
from flexbase_control.study.wording import metrics_line, settling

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
    return {"law": task.law, "bag": str(result.bag), "wall_s": result.wall_s, "simulated_s": result.simulated_s,
            "notes": result.notes,
            "metrics": metrics, "base_axis_rms_m": base_axis_rms(run),
            "task_position_rms_m": task_position_rms(metrics),
            # the estimate against the truth, per phase (None when the run used the true state)
            "estimator_errors": run_estimator_errors(run, metrics) if task.state_source == "estimated" else None}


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
    return scenario.robot_model().m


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


def check_reproduction(out: Path, *, laws: Sequence[str], durations: Mapping[str, float],
                       extra_config: Sequence[str | Path] = (), overwrite: bool = False) -> tuple[Scenario, Scenario]:
    """Everything a reproduction can be refused for before it runs; its two scenarios (release, disturbance).

    The parameter files (ExperimentError), each duration against its scenario's start, and an
    ``out`` that holds bags of these laws (ReproduceError, unless ``overwrite``).
    """
    scenarios = (Scenario.load("release", extra_config), Scenario.load("disturbance", extra_config))
    for scenario in scenarios:
        scenario.duration_s(durations[scenario.name])
        existing = [law for law in laws if (out / scenario.name / law / "bag").exists()]
        if existing and not overwrite:
            raise ReproduceError(f"--out: {out / scenario.name} already holds bags of {', '.join(existing)}: "
                                 "nothing was run; give --overwrite to replace them, or a new --out")
    return scenarios


def reproduce(out: Path, *, laws: Sequence[str] = LAW_NAMES, durations: Mapping[str, float] = DURATIONS_S,
              sweeps: bool = True, jobs: int = 1, extra_config: Sequence[str | Path] = (), overwrite: bool = False,
              progress: Callable[[str], None] | None = None, scheduler: str | None = None) -> dict[str, Any]:
    """Run everything the results need into ``out``; the JSON-ready reproduction (claims included).

    The runs go to ``jobs`` local processes, or to the Dask cluster at ``scheduler`` (study.executor).
    """
    say = progress or (lambda line: None)
    release, disturbance = check_reproduction(out, laws=laws, durations=durations, extra_config=extra_config,
                                              overwrite=overwrite)
    for name in ("release", "disturbance"):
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
    with open_executor(min(jobs, max(1, len(laws))), scheduler) as workers:
        for name, scenario, state in (("release", release, RELEASE_STATE),
                                      ("disturbance", disturbance, DISTURBANCE_STATE)):
            say(f"{name}: {', '.join(laws)}, {durations[name]:g} s, {state} state")
            tasks = [BagTask(scenario, law, str(out / name), durations[name], state) for law in laws]
            with SimulatedTime(durations[name] * len(laws), f"  {name}") as meter:
                def finished(r: dict[str, Any], meter: SimulatedTime = meter) -> None:
                    say(f"  {r['law']}: {metrics_line(r['metrics'])} ({r['wall_s']:.0f} s wall)")
                    meter.advance(r["simulated_s"])

                results = workers.map(run_bag_task, tasks, finished)
            reproduction[name] = {"state_source": state, "duration_s": durations[name],
                                  "laws": {r["law"]: r for r in results}}
        say("release with the true state")
        truth = workers.map(_truth_task, [(release, law, durations["release"]) for law in laws])
        reproduction["release_truth"] = {"state_source": "truth", "laws": {r["law"]: r for r in truth}}
        say("linearised closed loops")
        reproduction["linear"] = linear_study(release, disturbance, laws)
        if sweeps:
            reproduction["sweeps"] = _run_sweeps(out, {"release": release, "disturbance": disturbance}, laws,
                                                 workers, say)
            reproduction["tuned"] = tuned_comparison(laws, durations["release"], extra_config, workers, say)
    from flexbase_control.study.report import write_report

    figures = []
    for name in ("release", "disturbance"):
        bags = [r["bag"] for r in reproduction[name]["laws"].values()]
        figures += [str(p) for p in write_report(out / name, bags, scenario=name)]
    reproduction["figures"] = figures
    reproduction["claims"] = evaluate_claims(reproduction)
    return reproduction


def _run_sweeps(out: Path, scenarios: Mapping[str, Scenario], laws: Sequence[str], workers: Executor,
                say: Callable[[str], None]) -> dict[str, Any]:
    """The SWEEPS (true state), each written to DIR/sweeps/<scenario>-<law>-<gain>/sweep.json and .png."""
    from flexbase_control.study.sweep import figure_sweep, run_sweep

    results = {}
    for scenario_name, law, param, values, duration in SWEEPS:
        if law not in laws:
            continue
        say(f"sweep {law} in the {scenario_name} scenario: {param} over {list(values)}")
        result = run_sweep(scenarios[scenario_name], law, param, values, duration_s=duration, state_source="truth",
                           jobs=workers.jobs, progress=lambda line: say(f"  {line}"), meter=f"  sweep {law} {param}",
                           executor=workers)
        listed = ",".join(f"{v:g}" for v in values)
        result["command"] = (f"flexbase-sweep --law {law} --param {param} --values {listed} "
                             f"--scenario {scenario_name} --duration {duration:g} --jobs {workers.jobs}")
        target = out / "sweeps" / f"{scenario_name}-{law}-{param.replace('.', '-')}"
        target.mkdir(parents=True, exist_ok=True)
        write_json(result, target / "sweep.json")
        figure_sweep(result).savefig(target / "sweep.png", dpi=110)
        result["figure"] = str(target / "sweep.png")
        results[f"{scenario_name}-{law}"] = result
    return results


def tuned_comparison(laws: Sequence[str], duration_s: float, extra_config: Sequence[str | Path], workers: Executor,
                     say: Callable[[str], None]) -> list[dict[str, Any]]:
    """The paper's release gains (Table II) against the shipped tuned ones, for PA and LVD (true state).

    Each gain set runs on the nominal plant and on the comparison variants of study.tune (the target's
    masses +15 % and spring +10 %, then sampled ones, the same for every set); a row per law and set
    with the command that produced the gains (the ``tune`` section of the file).
    """
    from flexbase_control.study.tune import (
        TUNED_GAIN_FILES,
        TUNED_LAWS,
        TrialTask,
        comparison_summary,
        comparison_variants,
        run_trial,
        tune_provenance,
    )

    sets: list[tuple[str, Path | None]] = [("paper (Table II)", None)]
    for label, name in TUNED_GAIN_FILES:
        try:
            sets.append((label, resolve_config(name)))
        except FileNotFoundError:
            say(f"tuned gains: {name} not found, left out")
    variants = tuple(comparison_variants())
    tasks, rows = [], []
    for law in (law for law in TUNED_LAWS if law in laws):
        for label, path in sets:
            scenario = Scenario.load("release", [*extra_config, *([path] if path else [])])
            tasks.append(TrialTask(scenario, law, {}, duration_s, "truth", variants, True))
            provenance = tune_provenance(path) if path else {}
            gains = {name: scenario.controller.get(name) for name in scenario.controller
                     if name.startswith(f"{law}.")}
            rows.append({"law": law, "label": label, "file": None if path is None else path.name, "gains": gains,
                         "command": provenance.get(f"{law}.command"),
                         "tune": {key.split(".", 1)[1]: value for key, value in provenance.items()
                                  if key.startswith(f"{law}.")}})
    if not tasks:
        return []
    say(f"tuned gains against the paper's: {len(tasks)} gain sets, each on the nominal plant and "
        f"{len(variants)} variants, {duration_s:g} s")
    for row, result in zip(rows, workers.map(run_trial, tasks), strict=True):
        row.update(comparison_summary(result))
        say(f"  {row['law']} {row['label']}: settling {settling(row['nominal'].get('base_settling_time_s'))}, "
            f"worst variant {settling((row['worst_variant'] or {}).get('base_settling_time_s'))}")
    return rows


def _git_commit() -> str | None:
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                                cwd=Path(__file__).resolve().parent, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


def write_json(data: Any, path: Path) -> Path:
    """Write a record as indented JSON (NaN refused), making its folder; the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path
