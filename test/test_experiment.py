# SPDX-License-Identifier: BSD-3-Clause
"""flexbase-experiment --transport offline: bags with the contract topics, metrics from the bags, figures."""

from __future__ import annotations

import gc
import json
import math
import os
import subprocess
import sys

import matplotlib.image
import pytest

from flexbase_control.bag import bag_custom_data, read_bag
from flexbase_control.cli.experiment import main
from flexbase_control.study import executor
from flexbase_control.study.analysis import compute_metrics
from flexbase_control.study.experiment import (
    DIVERGED_BASE_M,
    DIVERGED_JOINT_SPEED_RAD_S,
    OfflineLoop,
    Scenario,
    frozen_collector,
)
from flexbase_control.topics import (
    TOPIC_BASE_STATE,
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
    TOPIC_MOMENTUM,
)

METRIC_KEYS = ("base_settling_time_s", "base_settling_time_1mm_s", "base_peak_deflection_m",
               "task_position_error_rms_m", "task_orientation_error_rms_rad", "max_effort_ratio", "diverged")


@pytest.fixture(scope="module")
def release_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("release")
    assert main(["--scenario", "release", "--laws", "ci,pa", "--duration", "1.5", "--out", str(out)]) == 0
    return out


def test_every_law_has_a_bag_with_the_contract_topics(release_run):
    for law in ("ci", "pa"):
        bag = release_run / law / "bag"
        data = read_bag(bag)
        for topic in (TOPIC_JOINT_STATES, TOPIC_EFFORT_COMMANDS, TOPIC_BASE_STATE, TOPIC_BASE_TRUTH,
                      TOPIC_MARKER_POSE, TOPIC_MOMENTUM):
            assert topic in data and len(data[topic]) > 0, topic
        joints = data[TOPIC_JOINT_STATES]
        # 3 kHz joint states and commands, 1 kHz camera, stamped in simulation time from 0
        assert len(joints) == pytest.approx(1.5 * 3000, abs=2)
        assert len(data[TOPIC_EFFORT_COMMANDS]) == len(joints)
        assert len(data[TOPIC_MARKER_POSE]) == pytest.approx(1.5 * 1000, abs=3)
        assert joints.t_s[0] == 0.0
        assert (data[TOPIC_MARKER_POSE].bag_t_s - data[TOPIC_MARKER_POSE].t_s).min() >= 1e-3 - 1e-9  # latency
        facts = bag_custom_data(bag)
        assert facts["law"] == law and facts["scenario"] == "release" and facts["diverged"] == "false"
        assert facts["state_source"] == "estimated"


def test_metrics_json_is_computed_from_the_bags(release_run):
    metrics = json.loads((release_run / "metrics.json").read_text())
    assert set(metrics) == {"ci", "pa"}
    for law, values in metrics.items():
        for key in METRIC_KEYS:
            assert key in values, key
        recomputed = compute_metrics(release_run / law / "bag")
        assert values["base_peak_deflection_m"] == pytest.approx(recomputed["base_peak_deflection_m"])
        assert values["base_peak_deflection_m"] == pytest.approx(0.075, abs=1e-3)  # released from -7.5 cm
        assert 0 < values["max_effort_ratio"] <= 1.0


def test_report_figures_are_written(release_run):
    for name in ("fig3_simplified.png", "fig7_base_release.png", "fig6_task_error_release.png"):
        image = matplotlib.image.imread(release_run / "report" / name)
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert image[..., :3].std() > 0.01  # not blank


def test_bad_arguments_are_refused(tmp_path, capsys):
    for argv in (["--scenario", "earthquake", "--out", str(tmp_path)],
                 ["--scenario", "release", "--laws", "pa,mpc", "--out", str(tmp_path)],
                 ["--scenario", "release", "--duration", "-1", "--out", str(tmp_path)],
                 ["--scenario", "release", "--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path)]):
        try:
            code = main(argv)  # a file's problem: one line and exit code 2
        except SystemExit as exc:  # an option's: argparse's usage and exit code 2
            code = exc.code
        assert code == 2, argv


def test_laws_in_parallel_give_the_same_bags_as_one_after_the_other(tmp_path, monkeypatch):
    """--jobs runs laws in worker processes, forked or spawned; the offline loop is deterministic, so nothing
    may change."""
    runs = {}
    for jobs, start_method in ((1, None), (2, "fork"), (2, "spawn")):
        monkeypatch.setattr(executor, "worker_start_method", lambda method=start_method: method)
        out = tmp_path / f"jobs{jobs}{start_method}"
        assert main(["--scenario", "release", "--laws", "ci,pa", "--duration", "0.8", "--out", str(out),
                     "--jobs", str(jobs), "--no-report"]) == 0
        runs[start_method] = json.loads((out / "metrics.json").read_text())
    for law in ("ci", "pa"):
        for key in METRIC_KEYS:
            assert runs[None][law][key] == runs["fork"][law][key] == runs["spawn"][law][key], (law, key)


def test_workers_fork_only_without_ros_middleware_in_the_process(monkeypatch):
    monkeypatch.setitem(sys.modules, "rclpy", object())
    assert executor.worker_start_method() == "spawn"
    monkeypatch.delitem(sys.modules, "rclpy")
    assert executor.worker_start_method() == ("fork" if sys.platform.startswith("linux") else "spawn")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers fork only on Linux")
def test_the_offline_commands_load_no_ros_middleware_so_their_workers_fork():
    """The offline tools read the nodes' parameter schemas; doing so must not import rclpy, or every worker
    of --jobs is spawned and imports the package afresh (1.3 s each, a 1 s run's worth)."""
    code = ("import sys, importlib\n"
            "for name in sys.argv[1:]:\n"
            "    importlib.import_module(name)\n"
            "from flexbase_control.study.config import check_files\n"
            "check_files([])\n"
            "from flexbase_control.study.experiment import Scenario\n"
            "Scenario.load('release')\n"
            "from flexbase_control.study.executor import worker_start_method\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rcl_interfaces')))\n"
            "print(worker_start_method())\n")
    modules = [f"flexbase_control.cli.{name}" for name in ("experiment", "sweep", "tune", "reproduce", "analyze")]
    done = subprocess.run([sys.executable, "-c", code, *modules], capture_output=True, text=True, check=True)
    loaded, method = done.stdout.strip().splitlines()
    assert loaded == "[]"
    assert method == "fork"


@pytest.mark.parametrize("joint_speed, base_offset, reason", [
    (0.0, 0.0, None),
    (0.99 * DIVERGED_JOINT_SPEED_RAD_S, 0.99 * DIVERGED_BASE_M, None),
    (1.01 * DIVERGED_JOINT_SPEED_RAD_S, 0.0, "|q_dot|"),
    (-1.01 * DIVERGED_JOINT_SPEED_RAD_S, 0.0, "|q_dot|"),
    (0.0, -1.01 * DIVERGED_BASE_M, "|b - b_d|"),
    (math.nan, 0.0, "non-finite state"),
    (0.0, math.inf, "non-finite state"),
])
def test_the_offline_loop_stops_outside_the_sane_envelope_and_says_why(joint_speed, base_offset, reason):
    loop = OfflineLoop(Scenario.load("release"), "ci", state_source="truth")
    model, data = loop.plant.model, loop.plant.data
    data.qvel[model.joint("joint4").dofadr[0]] = joint_speed
    data.qpos[model.joint("base_z").qposadr[0]] = loop.plant.b_rest[0] + base_offset
    verdict = loop.diverged()
    assert (verdict is None) if reason is None else (verdict is not None and reason in verdict)


def test_a_run_freezes_the_collector_and_gives_everything_back():
    before = gc.get_freeze_count()
    with pytest.raises(RuntimeError), frozen_collector():
        assert gc.get_freeze_count() > before
        raise RuntimeError("a failed run")
    assert gc.get_freeze_count() == before


def test_the_recorder_of_a_ros_run_gets_a_higher_priority_where_permitted():
    """Only the recorder is in no lockstep wait: on a loaded machine it must not be the process left behind."""
    import subprocess

    from flexbase_control.study.processes import RECORDER_NICE, _raise_priority

    proc, probe = subprocess.Popen(["sleep", "30"]), subprocess.Popen(["sleep", "30"])
    try:
        before = os.getpriority(os.PRIO_PROCESS, proc.pid)
        _raise_priority(proc.pid)
        after = os.getpriority(os.PRIO_PROCESS, proc.pid)
        try:  # whether this user may raise a priority at all (on another child: this process stays as it is)
            os.setpriority(os.PRIO_PROCESS, probe.pid, before - 1)
            permitted = True
        except OSError:
            permitted = False
        assert after == (RECORDER_NICE if permitted else before)
    finally:
        for child in (proc, probe):
            child.kill()
            child.wait()
