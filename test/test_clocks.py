# SPDX-License-Identifier: BSD-3-Clause
"""Two machines, two clocks: the controller and the estimator with inputs stamped 50 ms behind or ahead.

On a robot the joint states are stamped by the robot's computer and the markers by the camera's;
neither clock is the nodes'. A probe in this process plays both computers, with one clock offset
from this machine's by OFFSET_S: joint states at up to 3 kHz and markers at up to 1 kHz of a base
oscillating on its spring. The estimator's base estimates go to the probe (a remapped topic), which
passes them on to the controller stamped with the same offset, as from a third machine. The
controller must leave hold and run the law (PA, which needs the base estimate), the estimator must
track the base, and both must show the offsets on /diagnostics. Before the nodes judged ages by
the stamps, 20 ms behind held the controller in safe mode and 20 ms ahead in hold.

Nothing here depends on the machine's speed beyond the nodes' own timeouts: every condition is
waited for, with generous limits.
"""

from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from rosutil import UDP_ONLY, fresh_domain_id, node_process, paced_ticks, run_until
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from test_controller_node import Q_HELD, Q_TASK
from test_estimator_node import Oscillation

from flexbase_control.core.model import RobotModel
from flexbase_control.paths import config_dir
from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE, s_to_stamp
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE, TOPIC_MOMENTUM

pytestmark = pytest.mark.ros

MODEL = "miro_linear_guide.xml"
#: the camera delivers a marker this long after capture; the estimator is told (inputs.marker_latency_s)
LATENCY_S = 1e-3
SIGMA_M = 0.2e-3
AMPLITUDE_M = 0.01
TICK_S = 1.0 / 3000.0
#: longer than the nodes' timeouts, so a stamp-judged age of 50 ms would be stale, shorter than a stall
#: of a loaded machine need be; the offsets shown may differ from the probe's by the transport's least delay
JOINT_TIMEOUT_S = 0.02
BASE_TIMEOUT_S = 0.04
OFFSET_TOLERANCE_MS = 5.0
B_RMS_BOUND_M = 1e-3
REMAPPED = "/camera_computer"


class Probe:
    """The robot's and the camera's computers, on a clock offset_s from this machine's."""

    def __init__(self, context, robot: RobotModel, offset_s: float):
        import rclpy

        self.node = rclpy.create_node("clocks_probe", context=context, start_parameter_services=False,
                                      enable_rosout=False)
        self.robot = robot
        self.offset_s = offset_s
        self.truth = Oscillation(robot, time.time())
        self.truth.amplitude = np.full(robot.nb, AMPLITUDE_M)
        self.rng = np.random.default_rng(5)
        self.pub_joints = self.node.create_publisher(JointState, TOPIC_JOINT_STATES, QOS_HIGH_RATE)
        self.pub_marker = self.node.create_publisher(PoseStamped, TOPIC_MARKER_POSE, QOS_HIGH_RATE)
        self.pub_relay = {topic: self.node.create_publisher(Odometry, topic, QOS_HIGH_RATE)
                          for topic in (TOPIC_BASE_STATE, TOPIC_MOMENTUM)}
        self.sub_estimates = {topic: self.node.create_subscription(Odometry, REMAPPED + topic, lambda _m: None,
                                                                   QOS_HIGH_RATE, raw=True)
                              for topic in (TOPIC_BASE_STATE, TOPIC_MOMENTUM)}
        self.sub_diagnostics = self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda _m: None,
                                                             QOS_RELIABLE)
        joints = JointState(name=list(robot.arm_joint_names), position=Q_HELD.tolist(), velocity=[0.0] * 7,
                            effort=[0.0] * 7)
        self._joint_raw = bytearray(serialize_message(joints))
        self.controller: dict[str, str] = {}
        self.estimator: dict[str, str] = {}
        self.estimates: list[tuple[float, float]] = []  # (stamp in this machine's clock, b) of the estimator
        self.ticks = 0

    def _stamp(self, raw: bytearray, t_s: float) -> bytes:
        stamp = s_to_stamp(t_s)
        struct.pack_into("<iI", raw, 4, stamp.sec, stamp.nanosec)  # the header stamp opens every message
        return bytes(raw)

    def run(self, duration_s: float) -> None:
        """Publish for duration_s, passing the estimates on, reading the diagnostics."""
        for _ in paced_ticks(TICK_S, duration_s):
            now = time.time()
            self.pub_joints.publish(self._stamp(self._joint_raw, now + self.offset_s))
            if self.ticks % 3 == 0:
                capture = now - LATENCY_S
                msg = PoseStamped()
                msg.header.stamp = s_to_stamp(capture + self.offset_s)
                msg.header.frame_id = "world"
                position = self.robot.base_axes @ self.truth.b(capture) + self.rng.normal(0.0, SIGMA_M, 3)
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
                msg.pose.orientation.w = 1.0
                self.pub_marker.publish(msg)
                self._relay()
            if self.ticks % 30 == 0:
                self._read_diagnostics()
            self.ticks += 1

    def _relay(self) -> None:
        for topic, sub in self.sub_estimates.items():
            while (taken := sub.handle.take_message(Odometry, True)) is not None:
                raw = bytearray(taken[0])
                sec, nanosec = struct.unpack_from("<iI", raw, 4)
                stamp = sec + 1e-9 * nanosec
                if topic == TOPIC_BASE_STATE:
                    msg = deserialize_message(bytes(raw), Odometry)
                    if msg.pose.covariance[0] >= 0:  # an estimate, not "lost" or "uninitialised"
                        p = msg.pose.pose.position
                        self.estimates.append((stamp, float((self.robot.base_axes.T @ (p.x, p.y, p.z))[0])))
                self.pub_relay[topic].publish(self._stamp(raw, stamp + self.offset_s))

    def _read_diagnostics(self) -> None:
        while (taken := self.sub_diagnostics.handle.take_message(DiagnosticArray, False)) is not None:
            for st in taken[0].status:
                values = {kv.key: kv.value for kv in st.values}
                if st.name.endswith("control loop"):
                    self.controller = values
                elif st.name.endswith("base estimator"):
                    self.estimator = values

    def run_until(self, condition, limit_s: float) -> bool:
        """Publish until condition() holds (True) or limit_s passes (False)."""
        return run_until(self.run, condition, limit_s)


def _offset_ms(values: dict[str, str], topic: str) -> float:
    text = values.get(f"clock_offset_ms {topic}", "none")
    return math.nan if text == "none" else float(text)


def _offsets_shown(values: dict[str, str], topics: tuple[str, ...], offset_s: float) -> bool:
    return all(abs(_offset_ms(values, topic) - 1e3 * offset_s) < OFFSET_TOLERANCE_MS for topic in topics)


def _count(values: dict[str, str], key: str) -> int:
    return int(float(values.get(key, "0")))


def _arguments(tmp: Path) -> tuple[list[str], list[str]]:
    params = tmp / "params.yaml"
    params.write_text(f"""
controller:
  ros__parameters:
    law: pa
    model_file: {MODEL}
    diagnostics_period_s: 0.1
    safety:
      joint_state_timeout_s: {JOINT_TIMEOUT_S}
      base_state_timeout_s: {BASE_TIMEOUT_S}
    task:
      q_desired_rad: {Q_TASK.tolist()}
estimator:
  ros__parameters:
    model_file: {MODEL}
    diagnostics_period_s: 0.1
    marker_origin_m: [0.0, 0.0, 0.0]
    measurement_std_m: {SIGMA_M}
    inputs:
      marker_latency_s: {LATENCY_S}
""")
    controller = ["--ros-args", "--params-file", str(config_dir() / "gains_table2.yaml"), "--params-file",
                  str(params)]
    remaps = [arg for topic in (TOPIC_BASE_STATE, TOPIC_MOMENTUM) for arg in ("-r", f"{topic}:={REMAPPED}{topic}")]
    estimator = ["--ros-args", "--params-file", str(params), *remaps]
    return controller, estimator


@pytest.mark.parametrize("offset_s", [-0.05, 0.05], ids=["50ms_behind", "50ms_ahead"])
def test_the_law_runs_and_the_base_is_tracked_with_other_machines_clocks(tmp_path, offset_s):
    domain = fresh_domain_id()
    robot = RobotModel(MODEL)
    controller_args, estimator_args = _arguments(tmp_path)
    logs = {name: tmp_path / f"{name}.log" for name in ("controller", "estimator")}
    with node_process("estimator", estimator_args, domain, logs["estimator"], **UDP_ONLY) as estimator, \
            node_process("controller", controller_args, domain, logs["controller"], **UDP_ONLY) as controller, \
            ros_context(domain) as context:
        probe = Probe(context, robot, offset_s)

        def alive() -> str:
            return "\n".join(f"{name}: {logs[name].read_text()[-3000:]}"
                             for name, proc in (("controller", controller), ("estimator", estimator))
                             if proc.poll() is not None)
        try:
            # the estimator tracks and shows both offsets; the controller runs PA and shows its three
            assert probe.run_until(lambda: (probe.estimator.get("health") == "ok" and _offsets_shown(
                probe.estimator, (TOPIC_MARKER_POSE, TOPIC_JOINT_STATES), offset_s)) or alive(), 90.0), \
                (probe.estimator, alive())
            assert probe.run_until(lambda: (probe.controller.get("mode") == "run" and _offsets_shown(
                probe.controller, (TOPIC_JOINT_STATES, TOPIC_BASE_STATE, TOPIC_MOMENTUM), offset_s)) or alive(),
                90.0), (probe.controller, alive())
            assert not alive()
            assert probe.controller["input_ages_from"] == "arrival (steady clock)"
            assert probe.estimator["input_times_from"] == "stamps less the measured clock offsets"
            before_c, before_e, since = dict(probe.controller), dict(probe.estimator), time.time()
            probe.run(2.0)
            assert probe.run_until(lambda: _count(probe.controller, "cycles_in_run") > _count(before_c, "cycles_in_run")
                                   and _count(probe.estimator, "accepted") > _count(before_e, "accepted"), 30.0)
            after_c, after_e = dict(probe.controller), dict(probe.estimator)
            # the law ran for most of the cycles (a loaded machine may hold an input up beyond a timeout now and
            # then); judged by the stamps, none would have run
            grew = {mode: _count(after_c, f"cycles_in_{mode}") - _count(before_c, f"cycles_in_{mode}")
                    for mode in ("run", "hold", "safe", "fallback")}
            assert grew["run"] > 0.5 * sum(grew.values()), grew
            assert grew["hold"] == 0, grew
            # the estimates, stamped in this machine's clock, follow the base: the capture times were right
            rows = np.array([row for row in probe.estimates if row[0] >= since + 0.2])
            assert len(rows) > 100, len(rows)
            err = float(np.sqrt(np.mean((rows[:, 1] - probe.truth.b(rows[:, 0])[:, 0]) ** 2)))
            print(f"offset {1e3 * offset_s:+.0f} ms: controller {grew}, offsets shown "
                  f"{[after_c.get(f'clock_offset_ms {t}') for t in (TOPIC_JOINT_STATES, TOPIC_BASE_STATE)]} ms; "
                  f"estimator offsets {after_e.get(f'clock_offset_ms {TOPIC_MARKER_POSE}')} ms, "
                  f"RMS error b {1e3 * err:.3f} mm over {len(rows)} estimates")
            assert err < B_RMS_BOUND_M, err
        finally:
            probe.node.destroy_node()
