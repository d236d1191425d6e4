# SPDX-License-Identifier: BSD-3-Clause
"""flexbase-tune: search ranges, plant variants, objectives and constraints, the outputs, and resuming after SIGKILL."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexbase_control.cli.tune import main
from flexbase_control.core.laws.params import gains_from
from flexbase_control.study.experiment import OfflineLoop, Scenario
from flexbase_control.study.tune import (
    CONSTRAINT_NAMES,
    STORAGE_CREATION_RETRY_S,
    Goals,
    ParamRange,
    TuneError,
    aggregate,
    apply_variant,
    default_ranges,
    parse_param_range,
    sample_variants,
    trial_figures,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def release() -> Scenario:
    return Scenario.load("release")


def test_a_param_range_is_parsed_and_bad_ones_are_refused():
    assert parse_param_range("pa.kp_s_per_kg=1e-4:1e-2:log") == ParamRange("pa.kp_s_per_kg", 1e-4, 1e-2, True)
    assert parse_param_range("ivd.d_b_ns_per_m=0:400") == ParamRange("ivd.d_b_ns_per_m", 0.0, 400.0, False)
    for bad in ("pa.kp_s_per_kg", "pa.kp=1:2", "pa.kp_s_per_kg=2:1", "pa.kp_s_per_kg=0:1:log",
                "pa.kp_s_per_kg=1:2:lin", "pa.kr_n_per_m=-1:2", "pa.kp_s_per_kg=a:b"):
        with pytest.raises(TuneError, match="--param"):
            parse_param_range(bad)


def test_default_ranges_are_the_laws_own_gains_around_the_scenarios(release):
    ranges = {r.name: r for r in default_ranges(release, "pa")}
    assert set(ranges) == {"pa.kr_n_per_m", "pa.dr_ns_per_m", "pa.dn_nms_per_rad", "pa.kp_s_per_kg"}
    kp = ranges["pa.kp_s_per_kg"]
    assert kp.log and kp.low < 8e-4 < kp.high
    assert {r.name for r in default_ranges(release, "lvd")} >= {"lvd.kb_n_per_m"}


def test_variants_are_seeded_and_within_their_ranges():
    variants = sample_variants(200, [3, 7])
    assert variants == sample_variants(200, [3, 7]) and variants != sample_variants(200, [3, 8])
    for key, low, high in (("base_mass", 0.85, 1.15), ("arm_mass", 0.85, 1.15), ("spring", 0.9, 1.1),
                           ("viscous", 0.5, 1.5), ("stiction", 0.5, 1.5), ("camera_latency_s", 0.0, 0.003)):
        values = np.array([v[key] for v in variants])
        assert values.min() >= low and values.max() <= high, key
        assert values.max() - values.min() > 0.8 * (high - low), key  # spread over the range


def test_a_variant_changes_the_plant_and_not_the_controllers_model(release):
    variant = {"base_mass": 1.15, "arm_mass": 1.15, "spring": 1.1, "viscous": 0.5, "stiction": 1.5,
               "camera_latency_s": 0.002}
    changed = apply_variant(release, variant)
    nominal_loop, loop = OfflineLoop(release, "pa"), OfflineLoop(changed, "pa")
    assert loop.plant.total_mass == pytest.approx(1.15 * nominal_loop.plant.total_mass)
    assert loop.plant.stiffness.gradient(np.array([0.01]))[0] == pytest.approx(1.1 * 2260.0 * 0.01)
    assert loop.stiffness.gradient(np.array([0.01]))[0] == pytest.approx(2260.0 * 0.01)  # the controller's
    assert loop.robot.m == nominal_loop.robot.m  # the model file, as the controller reads it
    assert changed.bridge["guide_viscous_ns_per_m"] == pytest.approx(0.5 * release.bridge["guide_viscous_ns_per_m"])
    assert changed.bridge["camera.latency_s"] == 0.002
    assert changed.controller == {**release.controller, **{k: v for k, v in release.bridge.items()
                                                           if k.startswith("stiffness.")}}
    assert release.bridge.get("mass_scale.base", 1.0) == 1.0  # the original is left alone


def _run(settling, effort, task, diverged=False):
    return {"base_settling_time_s": settling, "max_effort_ratio": effort, "task_position_error_max_m": task,
            "base_rms_deflection_m": 0.01, "diverged": diverged}


def test_objectives_take_the_worst_run_and_constraints_say_why_a_trial_is_infeasible():
    goals = Goals(("settling", "effort", "task_error"), 1.0, 0.8, 0.1, unsettled_s=5.5)
    result = {"runs": [_run(0.9, 0.5, 0.05), _run(1.2, 0.6, 0.07)], "linear": {"max_real_part_per_s": -0.5}}
    figures = trial_figures(result, goals)
    assert figures["values"] == [1.2, 0.6, 0.07] and figures["feasible"]
    unsettled = {"runs": [_run(0.9, 0.5, 0.05), _run(None, 0.9, 0.2)], "linear": {"max_real_part_per_s": 0.1}}
    figures = trial_figures(unsettled, goals)
    assert figures["values"][0] == 5.5 and not figures["feasible"]
    constraints = dict(zip(CONSTRAINT_NAMES, figures["constraints"], strict=True))
    assert constraints["effort_ratio_over_bound"] == pytest.approx(0.1)
    assert constraints["task_error_over_bound_m"] == pytest.approx(0.1)
    assert constraints["linear_max_real_part_per_s"] == 0.1 and constraints["diverged_runs"] == 0
    diverged = trial_figures({"runs": [_run(None, None, None, diverged=True)], "linear": None}, goals)
    assert diverged["constraints"][1] == 1 and all(math.isfinite(v) for v in diverged["values"])
    assert aggregate([1.0, 2.0, 3.0, 4.0], 0.5) == 3.0 and aggregate([1.0, math.inf], 1.0) == math.inf


def test_a_tiny_robust_tune_writes_gains_the_controller_loads_and_its_report(tmp_path, release):
    out = tmp_path / "tune"
    assert main(["--law", "pa", "--trials", "3", "--duration", "0.6", "--variants", "1", "--out", str(out),
                 "--param", "pa.kp_s_per_kg=2e-4:4e-3:log", "--param", "pa.dr_ns_per_m=500:2000"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trials_completed"] == 3 and report["best"] is not None
    assert len(report["best"]["runs"]) == 2 and report["best"]["runs"][1]["variant"]["spring"] > 0
    assert report["pareto_front"] and "Pareto front" in (out / "report.md").read_text()
    gains_file = out / "gains.yaml"
    tree = yaml.safe_load(gains_file.read_text())
    params = tree["controller"]["ros__parameters"]
    assert params["law"] == "pa"
    assert params["pa"]["kp_s_per_kg"] == pytest.approx(report["best"]["params"]["pa.kp_s_per_kg"], rel=1e-4)
    gains_from(params)  # every gain valid
    loaded = Scenario.load("release", [gains_file])
    assert loaded.controller["pa.dr_ns_per_m"] == pytest.approx(report["best"]["params"]["pa.dr_ns_per_m"], rel=1e-4)
    assert loaded.controller["lvd.kb_n_per_m"] == release.controller["lvd.kb_n_per_m"]
    assert tree["tune"]["ros__parameters"]["pa"]["command"].startswith("flexbase-tune --law pa")


def test_bad_options_exit_with_code_2(tmp_path):
    for argv in (["--law", "pa", "--trials", "0", "--out", str(tmp_path)],
                 ["--law", "pa", "--trials", "2", "--out", str(tmp_path), "--param", "lvd.kb_n_per_m=1:2"],
                 ["--law", "pa", "--trials", "2", "--out", str(tmp_path), "--objectives", "speed"],
                 ["--law", "pa", "--trials", "2", "--out", str(tmp_path), "--quantile", "1.5"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv


def _completed(storage: Path) -> dict[int, tuple]:
    """{number: (values, params)} of the completed trials in a study file, read as another process would.

    Read-only: opening a storage writes its tables and schema version where they are not there yet, and a
    reader doing that while the tune creates them made the tune fail (tune.open_storage)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    if not storage.exists():
        return {}
    url = f"sqlite:///file:{storage}?mode=ro&uri=true"
    try:
        (summary,) = optuna.get_all_study_summaries(url)
        study = optuna.load_study(study_name=summary.study_name, storage=url)
    except (ValueError, KeyError, optuna.exceptions.OptunaError, Exception):  # not created yet
        return {}
    return {t.number: (tuple(t.values), dict(t.params)) for t in study.trials if t.state.name == "COMPLETE"}


def test_a_study_killed_with_sigkill_resumes_without_losing_a_completed_trial(tmp_path):
    """Kill the tune (SIGKILL) once a trial is complete, then start it again: every completed trial is still
    there, the one it was running is failed and its gains run again, and the study reaches its count."""
    out = tmp_path / "tune"
    command = [sys.executable, "-m", "flexbase_control.cli.tune", "--law", "pa", "--duration", "0.6", "--jobs", "1",
               "--out", str(out), "--param", "pa.kp_s_per_kg=2e-4:4e-3:log"]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # far more trials than it can run before it is killed: the kill comes while trials remain
    log = tmp_path / "tune.log"
    with open(log, "w") as log_file:
        process = subprocess.Popen([*command, "--trials", "500"], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while not _completed(out / "study.db"):
            assert process.poll() is None, f"the tune stopped by itself:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, "no trial completed"
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
        process.wait()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    before = _completed(out / "study.db")
    assert before
    target = len(before) + 2
    done = subprocess.run([*command, "--trials", str(target)], env=env, capture_output=True, text=True,
                          check=False, timeout=300)
    assert done.returncode == 0, done.stderr
    after = _completed(out / "study.db")
    assert len(after) == target
    for number, record in before.items():
        assert after[number] == record, number
    report = json.loads((out / "report.json").read_text())
    assert report["trials_completed"] == target


#: one process opening a new storage, after every other is ready to, and creating the study in it
_OPEN_AT_ONCE = """
import sys, time
from pathlib import Path
import optuna
from flexbase_control.study.tune import open_storage
url, ready, go = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
ready.touch()
while not go.exists():
    time.sleep(0.001)
optuna.logging.set_verbosity(optuna.logging.ERROR)
optuna.create_study(storage=open_storage(url), study_name="shared", load_if_exists=True)
"""


def test_processes_that_open_a_new_storage_at_the_same_moment_all_get_the_study(tmp_path):
    """Several machines' flexbase-tune may create one study's storage together: every one of them opens it.
    (Without the retry, half of three processes started together failed in Optuna's table creation; the race is
    not lost every time, so the next test checks the retry itself.)"""
    import optuna

    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for round_ in range(3):
        url = f"sqlite:///{tmp_path / f'study{round_}.db'}"
        go = tmp_path / f"go{round_}"
        ready = [tmp_path / f"ready{round_}_{k}" for k in range(3)]
        processes = [subprocess.Popen([sys.executable, "-c", _OPEN_AT_ONCE, url, str(r), str(go)], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in ready]
        try:
            deadline = time.monotonic() + 120
            while not all(r.exists() for r in ready):
                assert all(p.poll() is None for p in processes), [p.communicate() for p in processes]
                assert time.monotonic() < deadline, "the processes did not start"
                time.sleep(0.01)
            go.touch()
            errors = [p.communicate(timeout=120)[1] for p in processes]  # (reading the pipes while it waits)
            results = list(zip([p.returncode for p in processes], errors, strict=True))
        finally:
            for p in processes:
                if p.poll() is None:
                    p.kill()
        assert [code for code, _ in results] == [0, 0, 0], results
        (summary,) = optuna.get_all_study_summaries(url)
        assert summary.study_name == "shared"


def test_a_lost_creation_race_is_opened_again_and_nothing_else_is(tmp_path, monkeypatch):
    """open_storage tries again after the errors of a lost race only, whenever the race above happens to be lost
    or not: the first two openings fail as Optuna's do when another process created the tables first."""
    import optuna
    from sqlalchemy.exc import IntegrityError, OperationalError

    from flexbase_control.study import tune

    real = optuna.storages.RDBStorage
    lost = [IntegrityError("INSERT INTO alembic_version", {}, Exception("UNIQUE constraint failed")),
            OperationalError("CREATE TABLE studies", {}, Exception("table studies already exists"))]
    calls = []

    def racing(url, **kwargs):
        calls.append(url)
        if lost:
            raise lost.pop(0)
        return real(url, **kwargs)

    monkeypatch.setattr(optuna.storages, "RDBStorage", racing)
    url = f"sqlite:///{tmp_path / 'study.db'}"
    assert isinstance(tune.open_storage(url), real) and calls == [url] * 3
    monkeypatch.setattr(optuna.storages, "RDBStorage", lambda url, **kwargs: (_ for _ in ()).throw(
        OperationalError("SELECT", {}, Exception("disk I/O error"))))
    with pytest.raises(TuneError, match="disk I/O error"):
        tune.open_storage(url)
    lost.append(IntegrityError("INSERT", {}, Exception("UNIQUE constraint failed")))
    monkeypatch.setattr(optuna.storages, "RDBStorage", racing)
    with pytest.raises(TuneError, match="UNIQUE"):
        tune.open_storage(url, retry_s=0.0)  # lost for longer than the retry: given up


def test_a_storage_that_cannot_be_opened_is_a_clear_error_at_once(tmp_path, capsys):
    """A storage URL that fails for another reason than the creation race is not retried."""
    url = f"sqlite:///{tmp_path / 'no_such_folder' / 'study.db'}"
    started = time.monotonic()
    code = main(["--law", "pa", "--trials", "1", "--duration", "0.6", "--out", str(tmp_path / "out"),
                 "--storage", url])
    assert code == 1
    assert time.monotonic() - started < STORAGE_CREATION_RETRY_S / 2  # not the retry of the race
    err = capsys.readouterr().err
    assert f"storage {url}: cannot open it" in err and "unable to open database file" in err, err


def test_the_results_list_the_tuned_gains_and_their_targets():
    from flexbase_control.study.results_doc import render_tuned

    def run(settle, effort=0.5, task=0.08):
        return {"base_settling_time_s": settle, "max_effort_ratio": effort, "task_position_error_max_m": task}

    rows = [{"law": "pa", "label": "paper (Table II)", "file": None, "command": None, "nominal": run(1.88),
             "target_variant": run(1.91), "worst_variant": run(1.95), "worst_variant_text": "spring +10.0 %"},
            {"law": "pa", "label": "tuned robustly", "file": "gains_tuned_release.yaml",
             "command": "flexbase-tune --law pa --trials 100", "nominal": run(0.95),
             "target_variant": run(1.4), "worst_variant": run(1.4), "worst_variant_text": "base mass +15.0 %",
             "tune": {"wall_s": 600.0, "trials": 100, "duration_s": 6.0, "variants": 2, "executor": "2 local",
                      "cpu": "a CPU"}}]
    text = "\n".join(render_tuned(rows))
    assert "`flexbase-tune --law pa --trials 100`" in text and "config/gains_tuned_release.yaml" in text
    assert "0.950 s, **met**" in text and "1.400 s, **not met**" in text and "took 10.0 min" in text
    assert render_tuned(None) == []
