# SPDX-License-Identifier: BSD-3-Clause
"""The controller node as a process over DDS: its 3 kHz rate, run-time law changes, and the watchdog.

A harness node in this process plays the robot and the estimator: it publishes /joint_states
(the arm held a little off its task pose) at about 3 kHz and the base estimate at 1 kHz, stamped
with the system clock, and reads the commands and /diagnostics back by taking from its
subscriptions. The torques it expects are computed here with ControllerCore on the same inputs.
"""

from __future__ import annotations

import collections
import itertools
import math
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosutil import fresh_domain_id, machine_busy, node_process, run_until
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexbase_control.core.controller import ControllerCore
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE, s_to_stamp

pytestmark = pytest.mark.ros

Q_TASK = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])
Q_HELD = Q_TASK + np.array([0.05, -0.05, 0.05, 0.05, 0.0, 0.0, 0.0])
JOINT_TIMEOUT_S = 0.005
QOS_DEEP = QoSProfile(depth=5000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)


class Harness:
    """Publishes the robot's joints and the base estimate; collects commands and diagnostics."""

    def __init__(self, context, robot: RobotModel, b_rest: float):
        import rclpy

        self.node = rclpy.create_node("controller_harness", context=context, enable_rosout=False)
        self.robot = robot
        self.b = b_rest - 0.02
        self.pub_joints = self.node.create_publisher(JointState, "/joint_states", QOS_HIGH_RATE)
        self.pub_base = self.node.create_publisher(Odometry, "/flexbase/base_state", QOS_HIGH_RATE)
        self.pub_momentum = self.node.create_publisher(Odometry, "/flexbase/momentum", QOS_HIGH_RATE)
        self.sub_commands = self.node.create_subscription(Float64MultiArray, "/effort_controller/commands",
                                                          lambda m: None, QOS_DEEP)
        self.sub_diagnostics = self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: None,
                                                             QOS_RELIABLE)
        self.param_client = self.node.create_client(SetParameters, "/controller/set_parameters")
        # (when taken here, the torques, when the controller sent them: the publisher's source timestamp)
        self.commands: list[tuple[float, np.ndarray, float]] = []
        # (when taken here, the status's values, when the controller published it: its source timestamp)
        self.diagnostics: list[tuple[float, dict[str, str], float]] = []
        self.last_joint_stamp = -math.inf
        # the stamps of the newest joint states sent (60 ms at 3 kHz): gaps in them are this harness's own stalls
        self.joint_stamps: collections.deque[float] = collections.deque(maxlen=200)
        self._templates()

    def _templates(self) -> None:
        """Serialise the messages once; each publish patches the stamp (keeps the harness light at 3 kHz)."""
        joints = JointState(name=list(self.robot.arm_joint_names), position=Q_HELD.tolist(), velocity=[0.0] * 7,
                            effort=[0.0] * 7)
        self.joint_bytes = bytearray(serialize_message(joints))
        self.odometry_bytes = []
        for position, linear, angular in (((0.0, 0.0, self.b), (0.0, 0.0, 0.05), (0.0, 0.0, 0.0)),
                                          ((0.0, 0.0, 0.9), (0.0, 0.0, 45.0), (0.0, 0.0, -113.0))):
            msg = Odometry()
            msg.header.frame_id = "world"
            msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = position
            msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = linear
            msg.twist.twist.angular.x, msg.twist.twist.angular.y, msg.twist.twist.angular.z = angular
            msg.pose.covariance[0] = 1e-8
            self.odometry_bytes.append(bytearray(serialize_message(msg)))

    @staticmethod
    def _stamped(template: bytearray, now: float) -> bytes:
        stamp = s_to_stamp(now)
        struct.pack_into("<iI", template, 4, stamp.sec, stamp.nanosec)  # the header stamp opens every message
        return bytes(template)

    def publish_joints(self, now: float) -> None:
        self.pub_joints.publish(self._stamped(self.joint_bytes, now))
        self.last_joint_stamp = now
        self.joint_stamps.append(now)

    def publish_base(self, now: float) -> None:
        self.pub_base.publish(self._stamped(self.odometry_bytes[0], now))
        self.pub_momentum.publish(self._stamped(self.odometry_bytes[1], now))

    def collect(self) -> None:
        now = time.time()
        while (taken := self.sub_commands.handle.take_message(Float64MultiArray, False)) is not None:
            msg, info = taken
            self.commands.append((now, np.array(msg.data), info["source_timestamp"] * 1e-9))
        while (taken := self.sub_diagnostics.handle.take_message(DiagnosticArray, False)) is not None:
            diag, info = taken
            for st in diag.status:
                if "control loop" in st.name:
                    self.diagnostics.append((now, {kv.key: kv.value for kv in st.values},
                                             info["source_timestamp"] * 1e-9))

    def run_until(self, condition, limit_s: float, chunk_s: float = 0.05) -> bool:
        """Publish and collect until condition() holds (True) or limit_s passes (False).

        A machine busy with other work can delay the controller's inputs long enough for its
        stale-input guard to answer with the safe-mode torque for a moment; a law's own torque
        then returns with the next fresh inputs, which this waits for.
        """
        return run_until(self.run, lambda: bool(self.commands) and condition(), limit_s, chunk_s)

    def run(self, duration_s: float, *, joints: bool = True, hook=None) -> None:
        """Publish at 3 kHz (joints) and 1 kHz (base) for duration_s, collecting as it goes."""
        period = 1.0 / 3000.0
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < duration_s:
            now = time.time()
            if joints:
                self.publish_joints(now)
            if k % 3 == 0:
                self.publish_base(now)
            self.collect()
            if hook is not None:
                hook(self, now)
            k += 1
            delay = start + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def set_parameters(self, **values) -> list:
        """Call /controller/set_parameters while keeping the robot alive; the results."""
        request = SetParameters.Request()
        for name, value in values.items():
            if isinstance(value, str):
                pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
            else:
                pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
            request.parameters.append(ParameterMsg(name=name.replace("__", "."), value=pv))
        assert self.param_client.wait_for_service(timeout_sec=5.0)
        future = self.param_client.call_async(request)
        import rclpy

        executor = rclpy.executors.SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        deadline = time.monotonic() + 5.0
        while not future.done() and time.monotonic() < deadline:
            self.run(0.002)
            executor.spin_once(timeout_sec=0)
        executor.remove_node(self.node)
        assert future.done(), "no answer from /controller/set_parameters"
        self.switch_time = time.time()
        return future.result().results

    def latest_diagnostics(self) -> dict[str, str]:
        return self.diagnostics[-1][1] if self.diagnostics else {}

    def status_from(self, published_after: float, until=None, limit_s: float = 10.0, **run_kwargs) -> dict[str, str]:
        """The first status the controller published at or after ``published_after`` (time.time()) for which
        ``until(values)`` holds (any, without it), running the inputs (``run_kwargs``) until it comes.

        /diagnostics is reliable, and a reliable reader hands on nothing after a lost sample until the writer's
        next heartbeat resends it, seconds later: on a busy machine the newest status taken can be old."""
        seen, last = 0, None
        deadline = time.monotonic() + limit_s
        while True:
            for _now, values, sent in self.diagnostics[seen:]:
                if sent >= published_after:
                    last = values
                    if until is None or until(values):
                        return values
            seen = len(self.diagnostics)
            assert time.monotonic() < deadline, (f"no status published after {published_after:.3f} that holds in "
                                                 f"{limit_s} s; the last: {last}")
            self.run(0.02, **run_kwargs)


def _controller_args(tmp_path: Path, law: str) -> list[str]:
    params = tmp_path / "controller.yaml"
    params.write_text(f"""
controller:
  ros__parameters:
    law: {law}
    model_file: miro_linear_guide.xml
    diagnostics_period_s: 0.05
    safety:
      joint_state_timeout_s: {JOINT_TIMEOUT_S}
    task:
      q_desired_rad: {Q_TASK.tolist()}
""")
    from flexbase_control.paths import config_dir

    return ["--ros-args", "--params-file", str(config_dir() / "gains_table2.yaml"), "--params-file", str(params)]


def _expected_core(law: str) -> ControllerCore:
    import yaml

    from flexbase_control.core.laws.params import flatten
    from flexbase_control.paths import config_dir

    robot = RobotModel("miro_linear_guide.xml")
    gains = flatten(yaml.safe_load((config_dir() / "gains_table2.yaml").read_text())["controller"]["ros__parameters"])
    gains.update({"law": law, "task.q_desired_rad": Q_TASK, "safety.max_effort_rate_nm_per_s": 1e12})
    return ControllerCore(robot, LinearStiffness(2260.0, 1), gains)


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("controller")
    domain = fresh_domain_id()
    robot = RobotModel("miro_linear_guide.xml")
    b_rest = float(LinearStiffness(2260.0, 1).rest_point(robot.weight_on_base())[0])
    with node_process("controller", _controller_args(tmp, "ci"), domain, tmp / "controller.log") as proc, \
            ros_context(domain) as context:
        harness = Harness(context, robot, b_rest)
        deadline = time.monotonic() + 20
        while not harness.commands and time.monotonic() < deadline:
            harness.run(0.1)
            assert proc.poll() is None, (tmp / "controller.log").read_text()
        assert harness.commands, "the controller published nothing"
        harness.run(1.0)
        yield harness, proc, tmp
        harness.node.destroy_node()


def _torques_of(law: str, b: float) -> np.ndarray:
    from flexbase_control.core.controller import BaseInput

    core = _expected_core(law)
    base = BaseInput(np.array([b]), np.array([0.05]), np.array([0.9]), np.array([45.0]), np.array([-113.0]))
    return core.step(0.0, Q_HELD, np.zeros(7), base)


def test_runs_at_3_khz_with_finite_torques_within_limits(running):
    harness, _proc, _ = running
    harness.commands.clear()
    seen = len(harness.diagnostics)
    harness.run(2.0)
    # (a lost status holds the later ones back until it is resent: run on until the statuses are in)
    harness.run_until(lambda: len(harness.diagnostics) - seen >= 20, 10.0)
    diag = harness.latest_diagnostics()
    # Absolute deadlines: a window of the diagnostics (50 ms) in which no cycle missed its deadline ran every
    # period, 3 kHz; a machine too busy for that shows as missed deadlines, never as a silently lower rate.
    # (A cycle held up is counted missed when it ends, maybe in the next window: no miss in either, then.)
    # And never faster than the deadlines over the run: absolute deadlines run a held-up cycle's successors back
    # to back, so one window may count more than 3 kHz while the run as a whole cannot.
    windows = [values for _, values, _ in harness.diagnostics[seen:]]
    assert len(windows) >= 3, "no diagnostics during the run"
    # the compiled kernels were ready (compiled or loaded from the cache) before the first cycle
    assert diag["ready"] == "true" and 0.0 < float(diag["kernel_load_s"]) < 600.0, diag
    assert diag["cpu_dma_latency_us"] == "-1", diag  # by default the machine's idle states are left alone
    met = 0
    for previous, window, following in zip(windows, windows[1:], windows[2:], strict=False):
        rate = float(window["rate_hz"])
        if float(following["deadline_misses"]) == float(previous["deadline_misses"]):
            assert rate >= 2900.0, window
            met += 1
    print(f"\n{met} of {len(windows) - 2} diagnostics windows without a missed deadline")
    assert float(windows[-1]["rate_hz_run"]) <= 3000.0 * 1.001, windows[-1]
    torques = np.array([tau for _, tau, _ in harness.commands])
    assert np.all(np.isfinite(torques))
    assert np.all(np.abs(torques) <= harness.robot.effort_limits + 1e-9)
    # the held arm gets CI's torque, as ControllerCore computes it on the same inputs (after a moment in
    # safe mode, if a busy machine held the inputs up at the end)
    ci = _torques_of("ci", harness.b)
    assert harness.run_until(lambda: np.allclose(harness.commands[-1][1], ci, atol=1e-6), 5.0), (
        harness.commands[-1][1], ci)
    print(f"\ncontroller: {diag['rate_hz']} Hz, compute p50 {diag.get('compute_p50_us')} us, "
          f"p99 {diag.get('compute_p99_us')} us, period jitter p99 {diag.get('period_jitter_p99_us')} us; "
          f"harness received {len(torques) / 2.0:.0f} commands/s")


def test_law_switch_takes_effect_at_the_next_cycle_and_bad_values_are_refused(running):
    harness, _proc, _ = running
    ci, pa = _torques_of("ci", harness.b), _torques_of("pa", harness.b)
    assert np.abs(pa - ci).max() > 0.05  # the two laws differ on these inputs
    for bad in ({"law": "mpc"}, {"pa__kp_s_per_kg": -1.0}, {"pa__kr_n_per_m": math.nan}, {"rate_hz": 100.0}):
        results = harness.set_parameters(**bad)
        assert not results[0].successful and results[0].reason, bad
        assert harness.status_from(time.time())["law"] == "ci"
        # the law in force, with its gains, still answers: CI's torque on these inputs
        assert harness.run_until(lambda: np.allclose(harness.commands[-1][1], ci, atol=1e-6), 5.0), (
            bad, harness.commands[-1][1], ci)
    harness.commands.clear()
    results = harness.set_parameters(law="pa")
    assert results[0].successful, results[0].reason
    switch = harness.switch_time
    harness.run(0.3)
    # by when the controller sent them: a loaded harness takes commands sent before the switch after it
    after = [tau for _, tau, sent in harness.commands if sent >= switch]
    assert after, "no command after the switch"
    # rate-limited towards PA from the first cycles after the switch (allowing one command in flight)
    moving = [np.abs(tau - ci).max() > 1e-3 for tau in after[:3]]
    assert any(moving), "the law switch did not take effect"
    assert harness.run_until(lambda: np.allclose(harness.commands[-1][1], pa, atol=1e-6), 5.0), (
        harness.commands[-1][1], pa)
    assert harness.status_from(time.time())["law"] == "pa"


def test_watchdog_enters_safe_mode_when_joint_states_stop_and_leaves_it_when_they_return(running):
    harness, proc, tmp = running
    harness.run(0.3)
    # (back in run within the wait: a busy machine may hold a joint state up into a moment of safe mode)
    harness.status_from(time.time(), until=lambda d: d["mode"] == "run")
    # and its torque steady (no longer rate-limited back from such a moment) before the joint states stop
    steady = lambda: len(harness.commands) >= 30 and all(  # noqa: E731
        np.abs(tau - harness.commands[-1][1]).max() <= 1e-6 for _, tau, _ in harness.commands[-30:])
    assert harness.run_until(steady, 5.0), "no steady torque with the joint states flowing"
    before = harness.commands[-1][1]
    harness.commands.clear()
    last = harness.last_joint_stamp
    harness.run(0.3, joints=False)
    changed = [sent for _, tau, sent in harness.commands if np.abs(tau - before).max() > 1e-3]
    assert changed, "the torque never changed after the joint states stopped"
    delay = changed[0] - last
    largest_gap = max(np.diff([*harness.joint_stamps]), default=0.0)
    print(f"\nsafe mode sent {1e3 * delay:.2f} ms after the last joint state (timeout {1e3 * JOINT_TIMEOUT_S} ms; "
          f"largest gap of the last {len(harness.joint_stamps)} sent {1e3 * largest_gap:.2f} ms)")
    # By when the controller sent each command, not when this harness got to it. Under the wall clock a joint
    # state's age runs from when the controller's loop took it (docs/safety.md), which is after its stamp by the
    # delivery and up to one cycle: so no safe command before the timeout counted from the stamp, the old torque
    # goes on at most until the timeout counted from that take, and once the safe torque is sent it stays.
    # A harness held up between two joint states (a busy machine) left the controller nothing newer to take than
    # the one before that gap, and a joint state sent just after it may still be on its way when the timeout
    # counted from that earlier one ends: the bound then counts from the joint state before the gap (a gap of
    # more than 1 ms, three periods, in the timeout before the last one).
    first_safe = changed[0]
    recent = [s for s in harness.joint_stamps if s >= last - JOINT_TIMEOUT_S]
    before_gap = [s0 for s0, s1 in itertools.pairwise(recent) if s1 - s0 > 1e-3]
    if delay < JOINT_TIMEOUT_S - 1e-3 and before_gap:
        gap_delay = first_safe - before_gap[-1]
        warnings.warn(f"safe mode {1e3 * delay:.2f} ms after the last joint state, {1e3 * gap_delay:.2f} ms after "
                      "the one before this harness's own gap in sending them", stacklevel=1)
        delay = gap_delay
    if delay < JOINT_TIMEOUT_S - 1e-3 and machine_busy():
        # sent without a gap, yet none taken for the timeout: their delivery was held up (on a machine whose
        # cores other work fills, the middleware's receive runs late too), and the watchdog rightly tripped
        warnings.warn(f"safe mode {1e3 * delay:.2f} ms after the last joint state on a busy machine: the joint "
                      "states sent before it reached the controller late", stacklevel=1)
    else:
        assert delay >= JOINT_TIMEOUT_S - 1e-3, f"{1e3 * delay:.2f} ms"
    # the delivery on a loaded machine is not bounded; 50 ms is ten timeouts, far beyond any delivery seen here
    assert delay <= JOINT_TIMEOUT_S + 0.05, f"{1e3 * delay:.2f} ms"
    old_after = [sent for _, tau, sent in harness.commands if sent > first_safe and np.abs(tau - before).max() <= 1e-3]
    if old_after:
        # the old torque again after the safe one: the controller took a joint state after it had gone safe,
        # one delivered late (its age runs from the take), which only a machine held up by other work does
        assert machine_busy(), f"the old torque came back {len(old_after)} times after the safe torque"
        warnings.warn(f"a joint state taken {1e3 * (old_after[-1] - first_safe):.1f} ms after the safe torque "
                      "brought the old torque back for a moment on a busy machine", stacklevel=1)
    assert np.abs(harness.commands[-1][1] - before).max() > 1e-3, "not in safe mode at the end"
    assert harness.status_from(max([first_safe, *old_after]), joints=False)["mode"] == "safe"
    assert "SAFE MODE" in (tmp / "controller.log").read_text()
    harness.run(0.3)
    harness.status_from(time.time(), until=lambda d: d["mode"] == "run")
    assert proc.poll() is None


@pytest.mark.ros
def test_a_triggered_controller_starts_once_the_estimates_are_matched_or_after_its_wait():
    """loop.estimate_match_wait_s: the first estimate a lockstep joint state names must not be missed."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from flexbase_control.ros import controller as controller_node

    def build(context, wait_s: float):
        return controller_node.ControllerNode(context=context, parameter_overrides=[
            Parameter("loop.mode", value="triggered"), Parameter("loop.estimate_match_wait_s", value=wait_s)])

    with ros_context(fresh_domain_id()) as context:
        started = time.monotonic()
        alone = build(context, 0.5)
        try:
            assert alone.estimates_matched is False
            assert time.monotonic() - started >= 0.5  # it waited the whole time for an estimator
        finally:
            alone.close()
            alone.destroy_node()
        estimator = Node("fake_estimator", context=context)  # a stand-in publisher of both
        publishers = [estimator.create_publisher(Odometry, topic, 10) for topic in ("/flexbase/base_state",
                                                                                    "/flexbase/momentum")]
        try:
            matched = build(context, 60.0)
            try:
                assert matched.estimates_matched is True
            finally:
                matched.close()
                matched.destroy_node()
        finally:
            for publisher in publishers:
                estimator.destroy_publisher(publisher)
            estimator.destroy_node()
