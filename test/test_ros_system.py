# SPDX-License-Identifier: BSD-3-Clause
"""The whole system as separate processes over DDS: sim bridge, estimator, controller and recorder.

Run through flexbase_control.study.ros_runs.run_ros, as ``flexbase-experiment --transport ros`` does.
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

from flexbase_control.bag import bag_custom_data, read_bag
from flexbase_control.core.realtime import CPU_LATENCY_DEVICE
from flexbase_control.study.analysis import compute_metrics
from flexbase_control.study.experiment import Scenario
from flexbase_control.study.processes import EXPERIMENT_CPU_DMA_LATENCY_US
from flexbase_control.study.ros_runs import run_ros
from flexbase_control.topics import (
    TOPIC_BASE_STATE,
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
    TOPIC_MOMENTUM,
)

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
    # the run's controller held the wake-up latency request while active, where this machine lets it
    held = str(EXPERIMENT_CPU_DMA_LATENCY_US) if os.access(CPU_LATENCY_DEVICE, os.W_OK) else "-1"
    active = [values for values in _statuses(result.bag, "controller: control loop") if values["ready"] == "true"]
    assert active and {values["cpu_dma_latency_us"] for values in active} == {held}


def _statuses(bag, name: str) -> list[dict[str, str]]:
    """The key-value pairs of every /diagnostics status called ``name`` in a bag, in the order recorded."""
    from rosbags.highlevel import AnyReader

    from flexbase_control.bag import jazzy_typestore

    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        connections = [c for c in reader.connections if c.topic == "/diagnostics"]
        return [{pair.key: pair.value for pair in status.values}
                for conn, _t, raw in reader.messages(connections=connections)
                for status in reader.deserialize(raw, conn.msgtype).status if status.name == name]


#: the contract topics whose bytes two lockstep runs must repeat (none of them holds a receive time)
REPEATED_TOPICS = (TOPIC_JOINT_STATES, TOPIC_MARKER_POSE, TOPIC_BASE_STATE, TOPIC_MOMENTUM, TOPIC_EFFORT_COMMANDS,
                   TOPIC_BASE_TRUTH, "/clock")


def _raw_messages(bag) -> dict[str, list[bytes]]:
    """The CDR bytes of every message of REPEATED_TOPICS in a bag, per topic, in the order recorded."""
    from rosbags.highlevel import AnyReader

    from flexbase_control.bag import jazzy_typestore

    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        connections = [c for c in reader.connections if c.topic in REPEATED_TOPICS]
        # (log time, position in the file) order: per topic that is the order the recorder took them in
        messages: dict[str, list[bytes]] = {}
        for conn, _t, raw in reader.messages(connections=connections):
            messages.setdefault(conn.topic, []).append(bytes(raw))
    return messages


def test_lockstep_runs_with_the_same_seed_record_the_same_bytes(tmp_path, isolated):
    """Two lockstep runs of the release scenario: byte-identical CDR on every contract topic, message for message.

    1.6 s of simulated time holds the rope's release (0.5 s) and the law's enabling at -7.0 cm shortly
    after, checked from the bag. Nothing here depends on the machine's speed: lockstep content must not.
    """
    scenario = Scenario.load("release")
    record = {"recorder": {"topics": [*REPEATED_TOPICS, "/diagnostics"]}}
    bags = [run_ros(scenario, "pa", tmp_path / f"run{i}", duration_s=1.6, pacing="lockstep",
                    node_parameters=record).bag for i in range(2)]
    runs = [_raw_messages(bag) for bag in bags]
    assert set(runs[0]) == set(runs[1]) == set(REPEATED_TOPICS)
    for topic in REPEATED_TOPICS:
        first, second = runs[0][topic], runs[1][topic]
        assert len(first) == len(second) > 1000, topic
        for i, (a, b) in enumerate(zip(first, second, strict=True)):
            assert a == b, f"{topic}: message {i} of {len(first)} differs"
    # the interesting part happened inside the runs: the base was released and passed the enabling threshold
    truth = read_bag(bags[0], [TOPIC_BASE_TRUTH])[TOPIC_BASE_TRUTH]
    estimates = read_bag(bags[0], [TOPIC_BASE_STATE])[TOPIC_BASE_STATE]
    z = truth["position"][:, 2]
    t = truth.t_s
    assert np.ptp(z[t < 0.49]) < 1e-6 < np.ptp(z[(t > 0.5) & (t < 0.6)])  # held, then released at 0.5 s
    rest = z[t < 0.49][0] + 0.075  # held 7.5 cm below the rest point
    enabled = t[(t > 0.5) & (z - rest > -0.07)]
    assert len(enabled) and enabled[0] < 1.0, "the base never passed -7.0 cm: the law was not enabled in the run"
    assert len(estimates) > 1000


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
    controller = subprocess.Popen([sys.executable, "-m", "flexbase_control.ros.controller", "--ros-args", *params,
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
