# SPDX-License-Identifier: BSD-3-Clause
"""The one executor of the parallel runs: in this process, local processes and a Dask cluster give the same results."""

from __future__ import annotations

import concurrent.futures

import pytest

from flexbase_control.study.executor import (
    DaskExecutor,
    ExecutorError,
    InlineExecutor,
    LocalProcessExecutor,
    check_jobs,
    open_executor,
)
from flexbase_control.study.experiment import Scenario
from flexbase_control.study.sweep import run_sweep


def _square(x: float) -> float:
    return x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three")
    return x


@pytest.fixture(scope="module")
def cluster():
    """A Dask LocalCluster of two worker processes, one thread each (no dashboard)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=50) as local:
        yield local


def test_open_executor_picks_the_executor_and_refuses_bad_jobs():
    assert isinstance(open_executor(1), InlineExecutor)
    with open_executor(2) as executor:
        assert isinstance(executor, LocalProcessExecutor) and executor.jobs == 2
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ExecutorError, match="--jobs"):
            check_jobs(bad)


def test_map_keeps_the_order_and_reports_each_result(cluster):
    items = [3.0, 1.0, 2.0, 5.0]
    for executor in (open_executor(1), open_executor(2), open_executor(scheduler=cluster.scheduler_address)):
        seen = []
        with executor:
            assert executor.map(_square, items, seen.append) == [9.0, 1.0, 4.0, 25.0]
            future = executor.submit(_square, 4.0)
            assert isinstance(future, concurrent.futures.Future) and future.result() == 16.0
        assert sorted(seen) == [1.0, 4.0, 9.0, 25.0]


def test_a_task_error_reaches_the_caller(cluster):
    for executor in (open_executor(1), open_executor(2), open_executor(scheduler=cluster.scheduler_address)):
        with executor, pytest.raises(ValueError, match="three"):
            executor.map(_fail_on_three, [1, 2, 3, 4])


def test_the_dask_executor_counts_the_cluster_threads_and_refuses_a_missing_scheduler(cluster):
    with DaskExecutor(cluster.scheduler_address) as executor:
        assert executor.jobs == 2 and "2 workers" in executor.description
    with pytest.raises(ExecutorError, match="--scheduler"):
        DaskExecutor("tcp://127.0.0.1:9", timeout_s=2.0)


def test_a_sweep_on_a_dask_cluster_gives_the_same_results_as_local_runs(cluster):
    """Two values of PA's K_p, 0.8 s each: in this process, in two local processes, on the two Dask workers."""
    scenario = Scenario.load("release")
    kwargs = dict(duration_s=0.8, state_source="truth", linear=True)
    values = [8e-4, 3.2e-3]
    here = run_sweep(scenario, "pa", "pa.kp_s_per_kg", values, jobs=1, **kwargs)
    local = run_sweep(scenario, "pa", "pa.kp_s_per_kg", values, jobs=2, **kwargs)
    dask = run_sweep(scenario, "pa", "pa.kp_s_per_kg", values, scheduler=cluster.scheduler_address, **kwargs)
    assert "Dask" in dask["executor"]
    for a, b, c in zip(here["points"], local["points"], dask["points"], strict=True):
        for key, value in a.items():
            if key != "wall_s":  # the only figure that depends on where a run executes
                assert value == b[key] == c[key], key


def test_a_tune_on_a_dask_cluster_gives_each_trial_the_figures_of_a_local_run(cluster, tmp_path):
    """Two trials of a robust PA tune on the cluster: each trial's objectives and constraints are those of the
    same trial run in this process."""
    from flexbase_control.study.tune import (
        CONSTRAINT_NAMES,
        Goals,
        ParamRange,
        TrialTask,
        TuneSpec,
        run_trial,
        run_tune,
        sample_variants,
        trial_figures,
    )

    scenario = Scenario.load("release")
    spec = TuneSpec(scenario, "pa", [ParamRange("pa.kp_s_per_kg", 2e-4, 4e-3, True)], 2, tmp_path, 0.6,
                    variants=1, goals=Goals())
    with open_executor(scheduler=cluster.scheduler_address) as executor:
        report = run_tune(spec, executor)
    assert report["trials_completed"] == 2 and "Dask" in report["executor"]
    import optuna

    study = optuna.load_study(study_name=spec.name, storage=spec.storage_url)
    for trial in study.trials:
        task = TrialTask(scenario, "pa", trial.params, 0.6, "truth",
                         tuple(sample_variants(1, [spec.seed, trial.number])), True, trial.number)
        here = trial_figures(run_trial(task), spec.goals)
        assert list(trial.values) == here["values"]
        assert [trial.constraints[name] for name in CONSTRAINT_NAMES] == here["constraints"]
