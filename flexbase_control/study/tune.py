# SPDX-License-Identifier: BSD-3-Clause
"""Gain tuning, ``flexbase-tune``: an Optuna study over several gains of one law, nominal or robust.

Each trial is an offline run of the scenario (:func:`flexbase_control.study.sweep.simulate`, the metrics
of :mod:`flexbase_control.study.analysis`), or, for a robust study, one run on the nominal plant and one
on each of ``variants`` plant variants sampled for that trial (:func:`sample_variants`: the masses of
the base and of the arm +-15 %, the spring +-10 %, the guide's viscous and Coulomb friction +-50 %, the
camera latency 0-3 ms). A variant is a change of the scenario's sim bridge parameters only
(``mass_scale.*``, ``stiffness.k_n_per_m``, ``guide_*``, ``camera.latency_s``): the controller and
the estimator keep the nominal model, so a variant is a model error they do not know. The camera
latency acts only through the estimator, so only with ``state_source="estimated"``.

The objectives (minimised; Optuna's TPE sampler, multi-objective when more than one) are taken over
the trial's runs as the worst case, or a quantile of them (``quantile``): the settling time (a run
that does not settle counts as the whole run after the start), the peak effort ratio, the max task
position error and, if asked, the RMS base deflection. The constraints are Optuna constraints
(feasible when <= 0): the peak effort ratio at most ``max_effort_ratio`` in every run, no run
diverged, a stable linearised closed loop (nominal plant, :func:`flexbase_control.study.linear.linearize`),
and the max task position error at most ``max_task_error_m`` in every run.

Trials run in parallel through the executor (:mod:`flexbase_control.study.executor`): this process
asks Optuna for a trial, sends its runs to a worker, and tells Optuna the result; it keeps as many
trials in flight as the executor has workers. The study lives in an Optuna storage: by default an
SQLite file in the output folder (``DIR/study.db``), written as each trial ends, so a study stopped
by Ctrl-C, a crash or SIGKILL keeps every completed trial and resumes where it stopped; any Optuna
storage URL (PostgreSQL, MySQL, SQLite) lets several machines work on one study. Trials left
running by a process that died are failed (embedded storage: at once, since a lock shows that no
other process has the folder; a shared storage: once their heartbeat is stale) and their gains
asked again.

Output: ``DIR/gains.yaml`` (the best gains as a ROS parameter file the controller loads as it is, in
the form of config/gains_table2.yaml), ``DIR/report.json`` and ``DIR/report.md`` (the Pareto front, the
importance of each gain, the best trial's figures per run).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import fcntl
import math
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flexbase_control.core.laws.params import GAIN_SPECS, LAW_NAMES, LawParameterError, check_gain
from flexbase_control.study.bench import cpu_model
from flexbase_control.study.config import unflatten
from flexbase_control.study.executor import Executor
from flexbase_control.study.experiment import ExperimentError, Scenario
from flexbase_control.study.linear import linearize
from flexbase_control.study.sweep import SHARED_GROUPS, simulate, summary

#: the constraints' defaults: the targets of the tuned gains
MAX_EFFORT_RATIO = 0.8
MAX_TASK_ERROR_M = 0.1
#: the plant variants of a robust study: relative half-ranges, and the camera latency range (s)
MASS_RANGE = 0.15
SPRING_RANGE = 0.10
FRICTION_RANGE = 0.50
LATENCY_RANGE_S = (0.0, 0.003)
#: objectives a study can minimise: name -> the per-run figure it aggregates
OBJECTIVES = {"settling": "base_settling_time_s", "effort": "max_effort_ratio",
              "task_error": "task_position_error_max_m", "rms": "base_rms_deflection_m"}
DEFAULT_OBJECTIVES = ("settling", "effort", "task_error")
CONSTRAINT_NAMES = ("effort_ratio_over_bound", "diverged_runs", "linear_max_real_part_per_s",
                    "task_error_over_bound_m")
#: the default search range of a gain: [value / f, value * f] on a log scale around the scenario's value,
#: wider for the gain that damps the base (the one the paper says is hard to tune)
RANGE_FACTOR = 4.0
WIDE_RANGE_FACTOR = 16.0
WIDE_GAINS = frozenset({"pa.kp_s_per_kg", "lvd.kb_n_per_m", "ivd.d_b_ns_per_m"})
#: the default gains of each law's study: its own group (CI: the impedance, its only gains of its own)
LAW_GROUPS = {"ci": "impedance", "ivd": "ivd", "lvd": "lvd", "pa": "pa"}
#: heartbeat of the trials this process runs (s), and how long a silent trial may stay running
HEARTBEAT_S = 10
GRACE_S = 60
#: how long opening a storage keeps retrying while other processes create its tables at the same moment
STORAGE_CREATION_RETRY_S = 60.0


class TuneError(ValueError):
    """A tune that cannot run as asked; the message names the option."""


# ---------------------------------------------------------------------------------------------
# what is searched

@dataclass(frozen=True)
class ParamRange:
    """The search range of one gain: [low, high], on a log scale or not."""

    name: str
    low: float
    high: float
    log: bool = False

    def to_json(self) -> dict[str, Any]:
        """The range as JSON."""
        return {"name": self.name, "low": self.low, "high": self.high, "log": self.log}


def parse_param_range(text: str) -> ParamRange:
    """'pa.kp_s_per_kg=1e-4:1e-2:log' -> ParamRange; refuses unknown gains and empty or invalid ranges."""
    name, sep, rest = text.partition("=")
    parts = rest.split(":")
    if not sep or len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "log"):
        raise TuneError(f"--param: expected NAME=LOW:HIGH[:log], got {text!r}")
    name = name.strip()
    if name not in GAIN_SPECS:
        raise TuneError(f"--param: unknown gain {name!r} (known: {', '.join(GAIN_SPECS)})")
    try:
        low, high = float(parts[0]), float(parts[1])
        check_gain(name, low)
        check_gain(name, high)
    except ValueError as exc:
        raise TuneError(f"--param {text}: {exc}") from None
    log = len(parts) == 3
    if not low < high:
        raise TuneError(f"--param {text}: LOW must be below HIGH")
    if log and low <= 0:
        raise TuneError(f"--param {text}: a log range needs LOW > 0")
    return ParamRange(name, low, high, log)


def default_ranges(scenario: Scenario, law: str) -> list[ParamRange]:
    """The law's own gains, each on a log scale from value / 4 to value * 4 around the scenario's (x 16 for
    the base-damping gain; a gain at 0 is searched on [0, its default x 4] linearly)."""
    group = LAW_GROUPS[law]
    ranges = []
    for name, spec in GAIN_SPECS.items():
        if name.split(".", 1)[0] != group:
            continue
        value = float(scenario.controller.get(name, spec.default))
        factor = WIDE_RANGE_FACTOR if name in WIDE_GAINS else RANGE_FACTOR
        if value > 0:
            ranges.append(ParamRange(name, value / factor, value * factor, True))
        else:
            ranges.append(ParamRange(name, 0.0, max(spec.default, 1.0) * factor, False))
    return ranges


def check_ranges(law: str, ranges: Sequence[ParamRange]) -> list[ParamRange]:
    """Refuse a range of a gain the law does not use, a gain given twice, or none at all."""
    if law not in LAW_NAMES:
        raise TuneError(f"--law: unknown law {law!r} (known: {', '.join(LAW_NAMES)})")
    if not ranges:
        raise TuneError("--param: no gain to tune")
    names = [r.name for r in ranges]
    if len(set(names)) != len(names):
        raise TuneError(f"--param: a gain is given twice: {names}")
    for r in ranges:
        if r.name.split(".", 1)[0] not in (*SHARED_GROUPS, law):
            raise TuneError(f"--param: {r.name} is not a gain of {law}")
    return list(ranges)


# ---------------------------------------------------------------------------------------------
# plant variants

def sample_variants(count: int, seed: Sequence[int] | int) -> list[dict[str, float]]:
    """``count`` plant variants, each as relative factors and a latency; the same seed, the same variants.

    A variant: ``base_mass`` and ``arm_mass`` in 1 +- 15 %, ``spring`` in 1 +- 10 %, ``viscous`` and
    ``stiction`` (the guide's friction) in 1 +- 50 %, each uniform and independent, and
    ``camera_latency_s`` uniform in 0-3 ms (drawn also for a study on the true state, where it changes
    nothing, so that both state sources see the same masses, springs and frictions).
    """
    rng = np.random.default_rng(seed)
    variants = []
    for _ in range(count):
        draw = rng.uniform(-1.0, 1.0, size=5)
        variants.append({"base_mass": 1.0 + MASS_RANGE * draw[0], "arm_mass": 1.0 + MASS_RANGE * draw[1],
                         "spring": 1.0 + SPRING_RANGE * draw[2], "viscous": 1.0 + FRICTION_RANGE * draw[3],
                         "stiction": 1.0 + FRICTION_RANGE * draw[4],
                         "camera_latency_s": float(rng.uniform(*LATENCY_RANGE_S))})
    return [{key: float(value) for key, value in variant.items()} for variant in variants]


def apply_variant(scenario: Scenario, variant: Mapping[str, float]) -> Scenario:
    """The scenario with the plant of ``variant``: only the sim bridge's parameters change (see the module doc)."""
    bridge = dict(scenario.bridge)
    bridge["mass_scale.base"] = float(bridge.get("mass_scale.base", 1.0)) * variant.get("base_mass", 1.0)
    bridge["mass_scale.arm"] = float(bridge.get("mass_scale.arm", 1.0)) * variant.get("arm_mass", 1.0)
    spring = bridge.get("stiffness.k_n_per_m", 2260.0)
    factor = variant.get("spring", 1.0)
    bridge["stiffness.k_n_per_m"] = ([float(k) * factor for k in spring] if isinstance(spring, list | tuple)
                                     else float(spring) * factor)
    for key, name in (("viscous", "guide_viscous_ns_per_m"), ("stiction", "guide_stiction_n")):
        if bridge.get(name) is not None:  # unset: the model file's friction, which a variant leaves alone
            bridge[name] = float(bridge[name]) * variant.get(key, 1.0)
    if "camera_latency_s" in variant:
        bridge["camera.latency_s"] = float(variant["camera_latency_s"])
    controller = dict(scenario.controller)
    # the controller keeps the nominal spring even where the scenario gave it only to the sim bridge
    for name, value in scenario.bridge.items():
        if name.startswith("stiffness.") and name not in controller:
            controller[name] = value
    return dataclasses.replace(scenario, bridge=bridge, controller=controller)


def variant_text(variant: Mapping[str, float]) -> str:
    """'base mass +12.0 %, arm mass -3.1 %, spring +4.2 %, ...' for reports."""
    parts = [f"{label} {100 * (variant[key] - 1):+.1f} %" for key, label in
             (("base_mass", "base mass"), ("arm_mass", "arm mass"), ("spring", "spring"),
              ("viscous", "viscous friction"), ("stiction", "stiction")) if key in variant]
    if "camera_latency_s" in variant:
        parts.append(f"camera latency {1e3 * variant['camera_latency_s']:.2f} ms")
    return ", ".join(parts) or "nominal"


# ---------------------------------------------------------------------------------------------
# one trial (in a worker)

@dataclass(frozen=True)
class TrialTask:
    """The runs of one trial, as sent to a worker: the gains on the nominal plant and on each variant."""

    scenario: Scenario
    law: str
    params: Mapping[str, float]
    duration_s: float
    state_source: str = "truth"
    variants: tuple[Mapping[str, float], ...] = ()
    linear: bool = True
    trial: int | None = None


def run_trial(task: TrialTask) -> dict[str, Any]:
    """Run one trial's runs (in a worker process); each run's figures, and the nominal loop's linearisation."""
    wall0 = time.perf_counter()
    runs = [_one_run(task.scenario, task, None)]
    runs += [_one_run(apply_variant(task.scenario, variant), task, variant) for variant in task.variants]
    out: dict[str, Any] = {"trial": task.trial, "params": dict(task.params), "runs": runs}
    if task.linear:
        try:
            modes = linearize(task.scenario, task.law, dict(task.params))
            out["linear"] = {"stable": modes.stable, "max_real_part_per_s": modes.max_real_part}
        except (LawParameterError, ValueError, np.linalg.LinAlgError) as exc:
            out["linear"] = {"stable": False, "max_real_part_per_s": math.inf, "error": str(exc)}
    out["wall_s"] = time.perf_counter() - wall0
    return out


def _one_run(scenario: Scenario, task: TrialTask, variant: Mapping[str, float] | None) -> dict[str, Any]:
    run: dict[str, Any] = {"variant": None if variant is None else dict(variant)}
    try:
        outcome = simulate(scenario, task.law, duration_s=task.duration_s, state_source=task.state_source,
                           controller_params=dict(task.params))
    except (ExperimentError, LawParameterError, ValueError) as exc:
        run.update(error=f"{type(exc).__name__}: {exc}", diverged=True)
        return run
    run.update(summary(outcome.metrics))
    run.update(diverged_reason=outcome.diverged_reason, simulated_s=outcome.simulated_s)
    return run


# ---------------------------------------------------------------------------------------------
# a trial's objectives and constraints

@dataclass(frozen=True)
class Goals:
    """What a study minimises and within which bounds (see the module doc)."""

    objectives: tuple[str, ...] = DEFAULT_OBJECTIVES
    quantile: float = 1.0
    max_effort_ratio: float = MAX_EFFORT_RATIO
    max_task_error_m: float = MAX_TASK_ERROR_M
    #: the settling time a run that did not settle counts as: the whole run after the start (s)
    unsettled_s: float = math.inf

    def to_json(self) -> dict[str, Any]:
        """The goals as JSON."""
        return {"objectives": list(self.objectives), "quantile": self.quantile,
                "max_effort_ratio": self.max_effort_ratio, "max_task_error_m": self.max_task_error_m,
                "unsettled_s": self.unsettled_s}


def check_goals(goals: Goals) -> Goals:
    """Refuse unknown or repeated objectives, a quantile outside (0, 1] and bounds that are not positive."""
    unknown = [name for name in goals.objectives if name not in OBJECTIVES]
    if not goals.objectives or unknown or len(set(goals.objectives)) != len(goals.objectives):
        raise TuneError(f"--objectives: expected distinct names of {', '.join(OBJECTIVES)}, got "
                        f"{','.join(goals.objectives)}")
    if not 0.0 < goals.quantile <= 1.0:
        raise TuneError(f"--quantile: expected a number in (0, 1], got {goals.quantile}")
    for name in ("max_effort_ratio", "max_task_error_m"):
        value = getattr(goals, name)
        if not (math.isfinite(value) and value > 0):
            raise TuneError(f"--{name.replace('_', '-')}: expected a positive number, got {value}")
    return goals


def _figure(run: Mapping[str, Any], key: str, goals: Goals) -> float:
    """A run's figure for an objective; a failed or diverged run, or an unsettled one, at its worst."""
    if run.get("error") or run.get("diverged"):
        return goals.unsettled_s if key == "base_settling_time_s" else math.inf
    value = run.get(key)
    if value is None:
        return goals.unsettled_s if key == "base_settling_time_s" else math.inf
    return float(value)


def aggregate(values: Sequence[float], quantile: float) -> float:
    """The worst value (quantile 1) or the given quantile of a trial's runs (inf counts as the largest)."""
    arr = np.asarray(values, dtype=float)
    if quantile >= 1.0 or not np.isfinite(arr).all():
        if quantile >= 1.0:
            return float(arr.max())
        arr = np.where(np.isfinite(arr), arr, np.finfo(float).max)
    return float(np.quantile(arr, quantile, method="higher"))


def trial_figures(result: Mapping[str, Any], goals: Goals) -> dict[str, Any]:
    """A trial's objective values (finite: Optuna stores no inf), its constraints and its worst-run figures."""
    runs = result["runs"]
    cap = 1e6  # an unusable run's objective: far above every usable one, yet finite
    values = [min(cap, aggregate([_figure(run, OBJECTIVES[name], goals) for run in runs], goals.quantile))
              for name in goals.objectives]
    effort = max(_figure(run, "max_effort_ratio", goals) for run in runs)
    task = max(_figure(run, "task_position_error_max_m", goals) for run in runs)
    diverged = sum(1 for run in runs if run.get("error") or run.get("diverged"))
    linear = result.get("linear")
    real = linear["max_real_part_per_s"] if linear else -math.inf
    constraints = [min(cap, effort - goals.max_effort_ratio), float(diverged), max(-cap, min(cap, real)),
                   min(cap, task - goals.max_task_error_m)]
    return {"values": values, "constraints": constraints, "feasible": all(c <= 0 for c in constraints)}


# ---------------------------------------------------------------------------------------------
# the study

@dataclass
class TuneSpec:
    """Everything a tune needs (the command line's options, checked)."""

    scenario: Scenario
    law: str
    ranges: list[ParamRange]
    trials: int
    out: Path
    duration_s: float
    state_source: str = "truth"
    variants: int = 0
    goals: Goals = dataclasses.field(default_factory=Goals)
    storage: str | None = None
    study_name: str | None = None
    seed: int = 0
    linear: bool = True

    @property
    def name(self) -> str:
        """The study's name in its storage."""
        robust = f"-robust{self.variants}" if self.variants else ""
        return self.study_name or f"{self.law}-{self.scenario.name}{robust}"

    @property
    def storage_url(self) -> str:
        """The storage: the given URL, else the embedded SQLite file DIR/study.db."""
        return self.storage or f"sqlite:///{(self.out / 'study.db').resolve()}"

    @property
    def embedded(self) -> bool:
        """Whether the study lives in the embedded file of DIR (no other machine uses it)."""
        return self.storage is None


def _optuna():
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _constraints(trial) -> list[float]:
    """A trial's constraints (Optuna's, set before the trial is told); all violated for a trial without them."""
    stored = getattr(trial, "constraints", None) or {}
    return [float(stored.get(name, 1.0)) for name in CONSTRAINT_NAMES]


def open_storage(url: str, retry_s: float = STORAGE_CREATION_RETRY_S):
    """Optuna's RDBStorage at ``url`` with this package's heartbeat, safe against other processes opening the
    same new storage at the same moment.

    Opening a storage creates its tables and stamps its schema version when they are not there yet, as a check
    then a write: two processes that open a new storage together (several machines' flexbase-tune on one study,
    or any reader, beside a tune that is creating it) race there, and the loser fails with "table ... already
    exists" or a UNIQUE constraint on the version (optuna/optuna#1092; with SQLite, half of three processes
    started together failed). Whatever the winner wrote stays, so the loser tries again, after a short random
    wait, for up to ``retry_s``. Any other database error (a wrong URL, a file that cannot be written) raises
    TuneError at once.
    """
    optuna = _optuna()
    from sqlalchemy.exc import IntegrityError, SQLAlchemyError

    give_up = time.monotonic() + retry_s
    rng = np.random.default_rng()
    while True:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # the heartbeat's
                return optuna.storages.RDBStorage(url, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S)
        except SQLAlchemyError as exc:
            lost_the_race = isinstance(exc, IntegrityError) or "already exists" in str(exc)
            if not lost_the_race or time.monotonic() >= give_up:
                first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise TuneError(f"storage {url}: cannot open it: {first_line}") from exc
            time.sleep(rng.uniform(0.05, 0.3))


def open_study(spec: TuneSpec):
    """Create the study in its storage, or load it to resume (the same name and objectives); (study, storage)."""
    optuna = _optuna()
    storage = open_storage(spec.storage_url)
    # constant liar: the trials in flight count as bad guesses, so parallel workers do not ask the same gains
    sampler = optuna.samplers.TPESampler(seed=spec.seed, multivariate=True, constant_liar=True,
                                         n_startup_trials=10)
    directions = ["minimize"] * len(spec.goals.objectives)
    study = optuna.create_study(storage=storage, study_name=spec.name, sampler=sampler, directions=directions,
                                load_if_exists=True)
    stored = study.user_attrs.get("spec")
    if stored is not None and (stored["law"] != spec.law or stored["objectives"] != list(spec.goals.objectives)):
        raise TuneError(f"--study {spec.name}: the stored study tunes {stored['law']} for {stored['objectives']}; "
                        "choose another --study or --out")
    if stored is None:
        study.set_user_attr("spec", {"law": spec.law, "scenario": spec.scenario.name,
                                     "objectives": list(spec.goals.objectives), "variants": spec.variants,
                                     "duration_s": spec.duration_s, "state_source": spec.state_source})
    return study, storage


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[bool]:
    """Hold DIR/study.lock while the tune runs; yields whether this process is the only one on DIR."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "study.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def recover_stale_trials(study, *, all_running: bool) -> list[int]:
    """Fail the trials a dead process left running, and ask their gains again; their numbers.

    ``all_running``: every running trial is stale (the embedded storage, whose folder lock this process
    holds); otherwise only those whose heartbeat is older than the grace period.
    """
    optuna = _optuna()
    from optuna.trial import TrialState

    if all_running:
        stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        for trial in stale:
            study.tell(trial.number, state=TrialState.FAIL, skip_if_finished=True)
    else:
        before = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
        optuna.storages.fail_stale_trials(study)
        running = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
        stale = [t for t in study.get_trials(deepcopy=False) if t.number in before - running]
    for trial in stale:
        if trial.params:
            study.enqueue_trial(dict(trial.params), user_attrs={"retry_of": trial.number}, skip_if_exists=True)
    return [trial.number for trial in stale]


def _completed(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))


def run_tune(spec: TuneSpec, executor: Executor, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the study until it has ``spec.trials`` completed trials; the report (see write_outputs)."""
    say = progress or (lambda line: None)
    check_ranges(spec.law, spec.ranges)
    goals = check_goals(spec.goals)
    if goals.unsettled_s == math.inf:
        goals = dataclasses.replace(goals, unsettled_s=spec.duration_s - spec.scenario.start_s)
        spec.goals = goals
    from optuna.trial import TrialState

    wall0 = time.perf_counter()
    with folder_lock(spec.out) as alone:
        study, storage = open_study(spec)
        stale = recover_stale_trials(study, all_running=spec.embedded and alone)
        if stale:
            say(f"trials {stale} were left running by a process that stopped: failed, their gains asked again")
        done_before = _completed(study)
        if done_before:
            say(f"resuming study {spec.name!r}: {done_before} of {spec.trials} trials completed")
        in_flight: dict[concurrent.futures.Future, Any] = {}
        try:
            while True:
                while len(in_flight) < executor.jobs and _completed(study) + len(in_flight) < spec.trials:
                    with warnings.catch_warnings():
                        # Optuna warns that heartbeats are meant for Study.optimize: this loop records them itself
                        warnings.simplefilter("ignore", UserWarning)
                        trial = study.ask()
                    params = {r.name: trial.suggest_float(r.name, r.low, r.high, log=r.log) for r in spec.ranges}
                    variants = tuple(sample_variants(spec.variants, [spec.seed, trial.number]))
                    if variants:
                        trial.set_user_attr("variants", list(variants))
                    task = TrialTask(spec.scenario, spec.law, params, spec.duration_s, spec.state_source, variants,
                                     spec.linear, trial.number)
                    in_flight[executor.submit(run_trial, task)] = trial
                if not in_flight:
                    break
                done, _ = concurrent.futures.wait(in_flight, timeout=HEARTBEAT_S / 2,
                                                  return_when=concurrent.futures.FIRST_COMPLETED)
                for future in done:
                    trial = in_flight.pop(future)
                    result = future.result()
                    figures = trial_figures(result, goals)
                    for name, value in zip(CONSTRAINT_NAMES, figures["constraints"], strict=True):
                        trial.set_constraint(name, value)
                    trial.set_user_attr("feasible", figures["feasible"])
                    trial.set_user_attr("runs", _compact_runs(result["runs"]))
                    trial.set_user_attr("linear", result.get("linear"))
                    trial.set_user_attr("wall_s", result["wall_s"])
                    study.tell(trial, figures["values"])
                    say(_trial_line(trial.number, params_of(result), figures, goals, _completed(study), spec.trials))
                for trial in in_flight.values():
                    # a trial is stale to other processes once its heartbeat stops (see recover_stale_trials)
                    storage.record_heartbeat(trial._trial_id)
        except BaseException:
            # Ctrl-C or an error: the trials in flight are failed and their gains asked again on resume
            for future, trial in in_flight.items():
                future.cancel()
                with contextlib.suppress(Exception):
                    study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
                    study.enqueue_trial(dict(trial.params), user_attrs={"retry_of": trial.number},
                                        skip_if_exists=True)
            raise
        wall = time.perf_counter() - wall0
        report = build_report(study, spec)
        report["wall_s_this_run"] = wall
        report["executor"] = executor.description
        report["jobs"] = executor.jobs
    return report


def params_of(result: Mapping[str, Any]) -> dict[str, float]:
    """The gains a trial ran."""
    return dict(result["params"])


def _compact_runs(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    keys = ("variant", "error", "diverged", "diverged_reason", "base_settling_time_s", "base_peak_deflection_m",
            "base_rms_deflection_m", "max_effort_ratio", "task_position_error_rms_m", "task_position_error_max_m",
            "task_position_error_inertial_max_m")
    return [{key: run.get(key) for key in keys if run.get(key) is not None or key == "base_settling_time_s"}
            for run in runs]


def _trial_line(number: int, params: Mapping[str, float], figures: Mapping[str, Any], goals: Goals, done: int,
                total: int) -> str:
    gains = ", ".join(f"{name.split('.', 1)[1]} {value:.4g}" for name, value in params.items())
    values = ", ".join(f"{name} {value:.4g}" for name, value in zip(goals.objectives, figures["values"], strict=True))
    return (f"trial {number} ({done}/{total}): {values}; {'feasible' if figures['feasible'] else 'infeasible'}; "
            f"{gains}")


# ---------------------------------------------------------------------------------------------
# the report

def _feasible(trial) -> bool:
    return bool(trial.user_attrs.get("feasible")) and all(c <= 0 for c in _constraints(trial))


def pareto_front(trials: Sequence[Any]) -> list[Any]:
    """The feasible trials no other feasible trial beats in every objective (ties kept once)."""
    feasible = [t for t in trials if _feasible(t)]
    front = []
    for t in feasible:
        dominated = any(all(a <= b for a, b in zip(o.values, t.values, strict=True))
                        and any(a < b for a, b in zip(o.values, t.values, strict=True)) for o in feasible)
        if not dominated and not any(f.values == t.values for f in front):
            front.append(t)
    return sorted(front, key=lambda t: tuple(t.values))


def best_trial(trials: Sequence[Any]) -> Any | None:
    """The feasible trial with the smallest first objective (ties: the next objectives), or None."""
    feasible = [t for t in trials if _feasible(t)]
    return min(feasible, key=lambda t: (tuple(t.values), t.number)) if feasible else None


def importances(study, objectives: Sequence[str]) -> dict[str, dict[str, float]] | None:
    """The importance of each gain for each objective (Optuna's fANOVA; PED-ANOVA where that fails)."""
    optuna = _optuna()
    from optuna.trial import TrialState

    if len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))) < 4:
        return None
    out = {}
    warnings.filterwarnings("ignore", module="optuna.importance")  # its notes on few or tied trials
    for i, name in enumerate(objectives):
        target = lambda t, i=i: t.values[i]  # noqa: E731
        try:
            values = optuna.importance.get_param_importances(study, target=target)
        except Exception:  # fANOVA needs a spread of values it may not have: the other evaluator
            try:
                values = optuna.importance.get_param_importances(
                    study, target=target, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
            except Exception:
                continue
        out[name] = {param: float(value) for param, value in values.items()}
    return out or None


def build_report(study, spec: TuneSpec) -> dict[str, Any]:
    """The study as JSON: its setup, the Pareto front, the importances and the best trial with its runs."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    best = best_trial(trials)

    def trial_json(t) -> dict[str, Any]:
        return {"number": t.number, "params": dict(t.params), "values": dict(zip(spec.goals.objectives, t.values,
                                                                                 strict=True)),
                "constraints": dict(zip(CONSTRAINT_NAMES, _constraints(t), strict=True)), "feasible": _feasible(t),
                "runs": t.user_attrs.get("runs"), "linear": t.user_attrs.get("linear")}

    return {
        "law": spec.law, "scenario": spec.scenario.name, "study": spec.name,
        "storage": spec.storage_url if not spec.embedded else str(spec.out / "study.db"),
        "duration_s": spec.duration_s, "state_source": spec.state_source, "variants": spec.variants,
        "seed": spec.seed, "goals": spec.goals.to_json(), "ranges": [r.to_json() for r in spec.ranges],
        "trials_completed": len(trials), "trials_feasible": sum(1 for t in trials if _feasible(t)),
        "elapsed_s": _elapsed_s(trials),
        "pareto_front": [trial_json(t) for t in pareto_front(trials)],
        "importance": importances(study, spec.goals.objectives),
        "best": None if best is None else trial_json(best),
        "gains": None if best is None else tuned_gains(spec.scenario, spec.law, best.params),
    }


def _elapsed_s(trials: Sequence[Any]) -> float | None:
    """From the first trial's start to the last one's end (s): the study's wall time, pauses included."""
    starts = [t.datetime_start for t in trials if t.datetime_start is not None]
    ends = [t.datetime_complete for t in trials if t.datetime_complete is not None]
    return (max(ends) - min(starts)).total_seconds() if starts and ends else None


def tuned_gains(scenario: Scenario, law: str, params: Mapping[str, float]) -> dict[str, Any]:
    """The controller's parameters of a gain file: the law and every gain, the tuned ones replaced."""
    gains = {name: float(scenario.controller.get(name, spec.default)) for name, spec in GAIN_SPECS.items()}
    gains.update({name: float(value) for name, value in params.items()})
    return {"law": law, **gains}


def gains_yaml(gains: Mapping[str, Any], header: Sequence[str], provenance: Mapping[str, Any] | None = None) -> str:
    """A ROS parameter file of the controller's gains (the form of config/gains_table2.yaml), and a ``tune``
    section with how they were found (no node has that name, so the nodes ignore it)."""
    tree: dict[str, Any] = {"controller": {"ros__parameters": unflatten({k: _round(v) for k, v in gains.items()})}}
    if provenance:
        tree["tune"] = {"ros__parameters": unflatten(dict(provenance))}
    lines = ["# SPDX-License-Identifier: BSD-3-Clause", *(f"# {line}".rstrip() for line in header)]
    return "\n".join(lines) + "\n" + yaml.safe_dump(tree, sort_keys=False, width=110)


def _round(value: Any) -> Any:
    return float(f"{value:.5g}") if isinstance(value, float) else value


def best_figures_text(report: Mapping[str, Any]) -> list[str]:
    """The best trial's figures, a line per run (nominal, then each variant)."""
    best = report.get("best")
    if best is None:
        return ["no feasible trial"]
    lines = []
    for run in best["runs"] or []:
        label = "nominal" if run.get("variant") is None else variant_text(run["variant"])
        if run.get("error") or run.get("diverged"):
            lines.append(f"{label}: diverged ({run.get('error') or run.get('diverged_reason')})")
            continue
        settle = run.get("base_settling_time_s")
        lines.append(f"{label}: settling {'not settled' if settle is None else f'{settle:.3f} s'}, RMS base "
                     f"deflection {1e3 * run['base_rms_deflection_m']:.2f} mm, peak "
                     f"{1e3 * run['base_peak_deflection_m']:.1f} mm, peak effort ratio {run['max_effort_ratio']:.3f}, "
                     "task error RMS / max "
                     f"{1e3 * run['task_position_error_rms_m']:.1f} / {1e3 * run['task_position_error_max_m']:.1f} mm")
    return lines


def _over(quantile: float) -> str:
    return "the worst" if quantile >= 1 else f"the {quantile:g} quantile"


def report_markdown(report: Mapping[str, Any]) -> str:
    """DIR/report.md: the setup, the best gains and their figures, the Pareto front and the importances."""
    goals = report["goals"]
    objectives = goals["objectives"]
    lines = [f"# {report['law'].upper()} tuned for the {report['scenario']} scenario", "",
             f"    {report.get('command', 'flexbase-tune')}", "",
             f"Study `{report['study']}` in `{report['storage']}`: {report['trials_completed']} trials completed, "
             f"{report['trials_feasible']} feasible; {report['duration_s']:g} s runs, {report['state_source']} state, "
             + (f"{report['variants']} plant variants per trial (objective: {_over(goals['quantile'])} over the "
                "nominal plant and the variants)" if report["variants"] else "nominal plant only")
             + f". Constraints: peak effort ratio <= {goals['max_effort_ratio']:g}, no divergence, a stable "
             f"linearised loop, max task error <= {1e3 * goals['max_task_error_m']:g} mm.", ""]
    if report.get("wall_s_this_run") is not None:
        lines += [f"Wall time of this run: {report['wall_s_this_run']:.0f} s on {report.get('executor', '?')}; from "
                  f"the first trial's start to the last one's end: {report.get('elapsed_s') or 0:.0f} s.", ""]
    best = report.get("best")
    lines += ["## Best trial", ""]
    if best is None:
        lines += ["No trial met the constraints.", ""]
    else:
        lines += [f"Trial {best['number']}: " + ", ".join(f"`{k}` = {v:.5g}" for k, v in best["params"].items()), "",
                  *(f"- {line}" for line in best_figures_text(report)), ""]
    lines += ["## Pareto front (feasible trials)", "",
              "| trial | " + " | ".join(objectives) + " | " + " | ".join(f"`{r['name']}`" for r in report["ranges"])
              + " |", "|---" * (1 + len(objectives) + len(report["ranges"])) + "|"]
    for t in report["pareto_front"]:
        lines.append(f"| {t['number']} | " + " | ".join(f"{t['values'][o]:.4g}" for o in objectives) + " | "
                     + " | ".join(f"{t['params'].get(r['name'], math.nan):.4g}" for r in report["ranges"]) + " |")
    lines += ["", "## Importance of each gain", ""]
    if not report.get("importance"):
        lines += ["Too few trials to tell.", ""]
    else:
        names = [r["name"] for r in report["ranges"]]
        lines += ["| objective | " + " | ".join(f"`{n}`" for n in names) + " |", "|---" * (1 + len(names)) + "|"]
        for objective, values in report["importance"].items():
            lines.append(f"| {objective} | " + " | ".join(f"{values.get(n, 0.0):.2f}" for n in names) + " |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def write_outputs(report: Mapping[str, Any], spec: TuneSpec, command: str) -> list[Path]:
    """DIR/report.json, DIR/report.md and (with a feasible trial) DIR/gains.yaml; the files written."""
    import json

    from flexbase_control.study.analysis import jsonable
    from flexbase_control.study.config import read_params_file

    out = spec.out
    report = {**report, "command": command}
    written = [out / "report.json", out / "report.md"]
    written[0].write_text(json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    written[1].write_text(report_markdown(report), encoding="utf-8")
    if report.get("gains"):
        best = report["best"]
        nominal = best["runs"][0] if best["runs"] else {}
        robust = f", worst of the nominal plant and {spec.variants} variants per trial" if spec.variants else ""
        header = [f"{spec.law.upper()} gains tuned for the {spec.scenario.name} scenario by flexbase-tune "
                  f"(trial {best['number']} of {report['trials_completed']}{robust}):",
                  f"  {command}",
                  "The other gains are those of the scenario and its --config files. Load it as it is:",
                  "  controller --ros-args --params-file gains.yaml ..."]
        provenance: dict[str, Any] = {}
        for path in spec.scenario.files:  # the tune sections of the files in use (earlier tunes), not '/**'
            provenance.update(read_params_file(path).get("tune", {}))
        settle = nominal.get("base_settling_time_s")
        provenance.update({f"{spec.law}.command": command, f"{spec.law}.trials": report["trials_completed"],
                           f"{spec.law}.variants": spec.variants, f"{spec.law}.duration_s": spec.duration_s,
                           f"{spec.law}.state_source": spec.state_source,
                           f"{spec.law}.nominal_settling_s": -1.0 if settle is None else round(settle, 4),
                           f"{spec.law}.wall_s": round(float(report.get("elapsed_s") or 0.0), 1),
                           f"{spec.law}.executor": str(report.get("executor", "")), f"{spec.law}.cpu": cpu_model()})
        gains_file = out / "gains.yaml"
        gains_file.write_text(gains_yaml(report["gains"], header, provenance), encoding="utf-8")
        written.append(gains_file)
    return written


# ---------------------------------------------------------------------------------------------
# the tuned gains against the paper's (flexbase-reproduce)

#: the plant of the tuned gains' robustness target: masses +15 %, spring +10 %, nothing else changed
TARGET_VARIANT = {"base_mass": 1.15, "arm_mass": 1.15, "spring": 1.10}
#: the comparison's sampled plant variants, the same for every gain set (after the target's)
COMPARISON_VARIANTS = 8
COMPARISON_SEED = 2026
#: the shipped tuned gain files (config/), with how results.md labels them
TUNED_GAIN_FILES = (("tuned on the nominal plant", "gains_tuned_release.yaml"),
                    ("tuned robustly", "gains_tuned_release_robust.yaml"))
#: the laws the shipped files were tuned for
TUNED_LAWS = ("pa", "lvd")
#: the targets of the shipped gains (PA, release, true state)
TARGET_SETTLING_S = 1.0
TARGET_VARIANT_SETTLING_S = 1.3
TARGET_TUNE_WALL_S = 30 * 60.0


def comparison_variants() -> list[dict[str, float]]:
    """The plant variants every gain set is compared on: the target's, then the sampled ones."""
    return [dict(TARGET_VARIANT), *sample_variants(COMPARISON_VARIANTS, COMPARISON_SEED)]


def tune_provenance(path: str | Path) -> dict[str, Any]:
    """The ``tune`` section of a gains file (how each law's gains were found), flat; {} without one."""
    from flexbase_control.study.config import read_params_file

    return dict(read_params_file(path).get("tune", {}))


def comparison_summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """A compared gain set's runs: the nominal plant's, the target variant's and the worst variant's figures."""
    runs = result["runs"]

    def key(run: Mapping[str, Any]) -> tuple[float, float]:
        settle = run.get("base_settling_time_s")
        bad = run.get("error") or run.get("diverged") or settle is None
        return (math.inf if bad else float(settle), float(run.get("max_effort_ratio") or math.inf))

    variants = runs[1:]
    worst = max(variants, key=key) if variants else None
    return {"nominal": runs[0], "target_variant": variants[0] if variants else None, "worst_variant": worst,
            "worst_variant_text": None if worst is None else variant_text(worst["variant"]),
            "variants": len(variants), "linear": result.get("linear")}
