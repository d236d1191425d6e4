"""The whole system as separate processes over DDS: sim bridge, estimator, controller and recorder.

Run through flexbase_control.ros_experiment.run_ros, as ``flexbase-experiment --transport ros`` does.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rosutil import fresh_domain_id

from flexbase_control.analysis import compute_metrics
from flexbase_control.bag import (
    TOPIC_BASE_STATE,
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
    bag_custom_data,
    read_bag,
)
from flexbase_control.experiment import Scenario
from flexbase_control.ros_experiment import run_ros

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture()
def isolated(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(fresh_domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def test_four_nodes_run_the_release_scenario(tmp_path, isolated):
    """3 kHz commands and 1 kHz markers in the bag, and the base released from -7.5 cm settles under PA.

    Lockstep pacing, so that a loaded test machine slows the run down instead of changing it;
    flexbase-bench measures the same system against the wall clock (realtime pacing).
    """
    scenario = Scenario.load("release")
    result = run_ros(scenario, "pa", tmp_path, duration_s=4.5, pacing="lockstep")
    data = read_bag(result.bag)
    span = data[TOPIC_JOINT_STATES].t_s[-1] - data[TOPIC_JOINT_STATES].t_s[0]
    assert span == pytest.approx(4.5, abs=0.05)
    rates = {topic: (len(data[topic]) - 1) / span for topic in (TOPIC_EFFORT_COMMANDS, TOPIC_MARKER_POSE,
                                                                TOPIC_JOINT_STATES, TOPIC_BASE_STATE)}
    print(f"\nrates over {span:.2f} s of simulated time: {json.dumps({k: round(v, 1) for k, v in rates.items()})}; "
          f"wall {result.wall_s:.1f} s")
    assert rates[TOPIC_EFFORT_COMMANDS] >= 2900.0
    assert rates[TOPIC_MARKER_POSE] >= 980.0
    metrics = compute_metrics(result.bag)
    assert not metrics["diverged"]
    assert metrics["base_settling_time_s"] is not None, metrics
    assert metrics["base_settling_time_s"] < 3.0
    facts = bag_custom_data(result.bag)
    assert facts["transport"] == "ros" and facts["law"] == "pa" and facts["pacing"] == "lockstep"


def _contents(bag):
    data = read_bag(bag)
    return {topic: data[topic] for topic in (TOPIC_JOINT_STATES, TOPIC_EFFORT_COMMANDS, TOPIC_MARKER_POSE,
                                             TOPIC_BASE_STATE, TOPIC_BASE_TRUTH)}


def test_lockstep_runs_with_the_same_seed_record_the_same_messages(tmp_path, isolated):
    """Two lockstep runs: the same stamps and the same values (to round-off) on every contract topic."""
    scenario = Scenario.load("release")
    scenario.bridge["release.time_s"] = 0.1  # the release and the law's enabling happen within the run
    runs = [_contents(run_ros(scenario, "pa", tmp_path / f"run{i}", duration_s=0.4, pacing="lockstep").bag)
            for i in range(2)]
    for topic in runs[0]:
        first, second = runs[0][topic], runs[1][topic]
        assert len(first) == len(second) > 0, topic
        if topic != TOPIC_EFFORT_COMMANDS:  # its t_s is the recorder's receive time: no header to compare
            np.testing.assert_array_equal(first.t_s, second.t_s, err_msg=topic)
        for name, values in first.fields.items():
            # identical to floating-point round-off: the estimator's filter may reach the same instant by
            # a different sequence of prediction steps, which changes the last bits only
            if values.dtype.kind == "f":
                np.testing.assert_allclose(values, second.fields[name], rtol=1e-12, atol=1e-14,
                                           err_msg=f"{topic} {name}")
            else:
                np.testing.assert_array_equal(values, second.fields[name], err_msg=f"{topic} {name}")


def _last_mode_line(log) -> str | None:
    """Which of the controller's mode lines it logged last (SAFE MODE, holding the pose, FALLBACK, running)."""
    found = re.findall(r"\]: (SAFE MODE|holding the pose|FALLBACK|running)", log.read_text())
    return found[-1] if found else None


def test_killing_the_sim_bridge_puts_the_controller_in_safe_mode(tmp_path, isolated):
    """The robot goes away: the controller's watchdog switches to the safe mode and says so."""
    from flexbase_control.paths import config_dir

    params = ["--params-file", str(config_dir() / "gains_table2.yaml"),
              "--params-file", str(config_dir() / "scenario_release.yaml")]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("controller", "sim_bridge")}
    controller = subprocess.Popen([sys.executable, "-m", "flexbase_control.nodes.controller", "--ros-args", *params,
                                   "-p", "use_sim_time:=false", "-p", "diagnostics_period_s:=0.2"],
                                  env=env, stdout=logs["controller"], stderr=subprocess.STDOUT)
    bridge = subprocess.Popen([sys.executable, "-m", "sim_bridge.node", "--ros-args", *params, "-p", "sim_time:=false",
                               "-p", "pacing:=realtime"], env=env, stdout=logs["sim_bridge"], stderr=subprocess.STDOUT)
    try:
        log = tmp_path / "controller.log"
        # generous: the first controller after a change compiles the laws (tens of seconds, longer beside a hog)
        deadline = time.monotonic() + 180
        while "holding the pose with CI" not in log.read_text() and time.monotonic() < deadline:
            assert controller.poll() is None and bridge.poll() is None, log.read_text()
            time.sleep(0.2)
        assert "holding the pose with CI" in log.read_text(), log.read_text()
        time.sleep(1.0)
        bridge.send_signal(signal.SIGKILL)
        bridge.wait(10)
        # the mode it ends up in, by its latest mode line: on a busy machine a bridge paced by the wall clock may
        # have been late before the kill (a safe-mode episode, rightly), so a SAFE MODE line anywhere would not do
        deadline = time.monotonic() + 10
        while _last_mode_line(log) != "SAFE MODE" and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # and it stays there without joint states
        assert _last_mode_line(log) == "SAFE MODE", log.read_text()
        assert controller.poll() is None  # the controller survives the loss of its robot
    finally:
        for proc in (bridge, controller):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(10)
        for handle in logs.values():
            handle.close()
