# SPDX-License-Identifier: BSD-3-Clause
"""The estimator node as a process over DDS: tracking, health over a marker gap, bad input, clock jumps, refusals.

A harness node in this process publishes what a camera and a still arm would: a base oscillating
at the natural frequency of its spring (an exact solution of m b-ddot = w - k b, so the truth is
a closed form), seen by the marker at 1 kHz with N(0, 0.5 mm) noise and stamped 1 ms before it
is sent, and /joint_states at 3 kHz. It reads /flexbase/base_state, /flexbase/momentum and
/diagnostics back by taking from its subscriptions (no executor in the 3 kHz loop). The marker's
rest position comes from MuJoCo, independently of the pinocchio model the node uses.

Run with ``-s`` to see the measured rates, errors, latency and cost.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import struct
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path

import mujoco
import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from rosutil import big_endian, fresh_domain_id, node_process, paced_ticks, ros_env, truncated
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState

from flexbase_control.core.estimation import (
    HEALTH_DEGRADED,
    HEALTH_LOST,
    HEALTH_OK,
    HEALTH_UNINITIALISED,
    MEASUREMENT_OUTCOMES,
    BaseEstimate,
    EstimatorConfig,
)
from flexbase_control.core.inputs import StampGuard
from flexbase_control.core.model import RobotModel
from flexbase_control.ros import estimator as estimator_node
from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE, TOPIC_CLOCK, TOPIC_DIAGNOSTICS, s_to_stamp
from flexbase_control.ros.estimator import (
    PARAMETERS,
    EstimatorNode,
    OdometryMessage,
    OdometryWire,
    covariance_6x6,
    estimator_config,
    marker_origin_from_model,
)
from flexbase_control.ros.wire import JointStateInput, PoseStampedInput
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE, TOPIC_MOMENTUM

pytestmark = pytest.mark.ros

K_SPRING = 2260.0
SIGMA_M = 0.5e-3
LATENCY_S = 1e-3
MARKER_EVERY = 3  # joint-state ticks per marker: 3 kHz joints, 1 kHz markers
JOINT_WINDOW_S = 0.04  # each kind of bad joint state is sent this long (its stamps stay within history_s)
JOINT_WINDOW_ATTEMPTS = 5  # windows of one kind at most, while the node has not counted it
TICK_S = 1.0 / 3000.0
DIAGNOSTICS_PERIOD_S = 0.05
Q_ARM = [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
PYTHON = Path(sys.executable).name
NODE = ["-m", "flexbase_control.ros.estimator", "--ros-args"]
#: RMS bounds: a few times what the core reaches offline (0.12 mm, a few mm/s) at 1 kHz, 0.5 mm noise
B_RMS_BOUND_M = 0.4e-3
B_DOT_RMS_BOUND_M_S = 12e-3
#: load-tolerant floors, against a node that stops using or publishing markers, not performance targets
#: (-s prints the figures): the share of the markers sent that must arrive through best-effort DDS (near 1),
#: and the estimates per second published for markers. A node held up takes the markers waiting together
#: and publishes once for them: near 1000/s on an idle machine, 400-900/s on the shared 2-core one, and
#: 38/s once with two test runs beside it (about 24 markers per publication)
MIN_ARRIVED_SHARE = 0.5
MIN_PUBLISHED_RATE_HZ = 10.0
_CONFIG = EstimatorConfig()


def _report(text: str) -> None:
    print(text)


def mujoco_marker_origin(model_file: str) -> np.ndarray:
    """World position of the base body at base qpos = 0, computed by MuJoCo (not pinocchio)."""
    robot = RobotModel(model_file)
    model = mujoco.MjModel.from_xml_path(str(robot.path))
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0  # b = 0 (the arm's joints do not move the base body)
    mujoco.mj_kinematics(model, data)
    return data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.base_body_name)].copy()


class Oscillation:
    """b = b_d + A sin(omega (t - t_ref) + phase) per axis, omega = sqrt(k/m): exact with the arm still."""

    def __init__(self, robot: RobotModel, t_ref: float):
        self.m = robot.m
        self.omega = math.sqrt(K_SPRING / robot.m)
        self.b_d = robot.base_axes.T @ (robot.m * robot.gravity) / K_SPRING
        self.amplitude = np.array([0.03, 0.02, 0.07]) if robot.nb == 3 else np.array([0.07])
        self.phase = np.array([0.0, 0.5 * math.pi, 0.0])[:robot.nb]
        self.t_ref = t_ref

    def b(self, t: np.ndarray) -> np.ndarray:
        return self.b_d + self.amplitude * np.sin(self.omega * (np.asarray(t)[..., None] - self.t_ref) + self.phase)

    def b_dot(self, t: np.ndarray) -> np.ndarray:
        return self.amplitude * self.omega * np.cos(self.omega * (np.asarray(t)[..., None] - self.t_ref)
                                                    + self.phase)


@dataclass
class Received:
    """What the harness read back, one row per message."""

    # recv, stamp, S b (3), S b-dot (3), pose covariance[0], then the diagonals (xx, yy, zz) of the
    # pose and twist covariances
    base: list[tuple] = field(default_factory=list)
    momentum: list[tuple] = field(default_factory=list)   # stamp, p(3), p_dot(3), p_ddot(3), cov0
    diagnostics: list[tuple[float, dict[str, str]]] = field(default_factory=list)

    def base_array(self, since: float = -math.inf, until: float = math.inf) -> np.ndarray:
        rows = np.array(self.base, dtype=float).reshape(-1, 15)
        return rows[(rows[:, 1] >= since) & (rows[:, 1] < until)]

    def momentum_array(self) -> np.ndarray:
        return np.array(self.momentum, dtype=float).reshape(-1, 11)

    def latest_diagnostics(self) -> dict[str, str]:
        return self.diagnostics[-1][1] if self.diagnostics else {}


class Harness:
    """Camera, arm and clock stand-ins on one node, and the reader of the node's outputs."""

    def __init__(self, context, robot: RobotModel, origin: np.ndarray, sim_time_s: float | None = None,
                 seed: int = 1):
        self.robot = robot
        self.origin = origin
        self.node = rclpy.create_node("estimator_test_harness", context=context, start_parameter_services=False,
                                      enable_rosout=False)
        self.pub_marker = self.node.create_publisher(PoseStamped, TOPIC_MARKER_POSE, QOS_HIGH_RATE)
        self.pub_joints = self.node.create_publisher(JointState, TOPIC_JOINT_STATES, QOS_HIGH_RATE)
        self.pub_clock = self.node.create_publisher(Clock, TOPIC_CLOCK, QOS_HIGH_RATE)
        deep = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.sub_base = self.node.create_subscription(Odometry, TOPIC_BASE_STATE, lambda _m: None, deep)
        self.sub_momentum = self.node.create_subscription(Odometry, TOPIC_MOMENTUM, lambda _m: None, deep)
        self.sub_diagnostics = self.node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, lambda _m: None,
                                                             QOS_RELIABLE)
        self.sim = sim_time_s is not None
        self._sim_offset = (sim_time_s - time.monotonic()) if self.sim else 0.0
        self.truth = Oscillation(robot, self.now())
        self.rng = np.random.default_rng(seed)
        self.received = Received()
        self.markers_sent: list[float] = []  # stamps of the good markers
        self.bad_sent: dict[str | None, int] = {}  # bad markers sent, per kind of marker hook
        self.ticks = 0
        # the arm is still: the good joint state and the clock are sent pre-serialised, only their stamps
        # patched (the first field of both; little-endian CDR after a 4-byte header), to spare the CPU
        self._joint_raw = bytearray(serialize_message(self.joint_state(0.0)))
        self._clock_raw = bytearray(serialize_message(Clock()))
        assert self._joint_raw[1] == 1 and self._clock_raw[1] == 1

    def now(self) -> float:
        """The clock the node runs on: the system clock, or the simulated one this harness publishes."""
        return self._sim_offset + time.monotonic() if self.sim else time.time()

    def jump_clock_to(self, sim_time_s: float) -> None:
        self._sim_offset = sim_time_s - time.monotonic()
        self.truth = Oscillation(self.robot, self.now())  # a restarted simulation

    def marker(self, stamp: float, *, offset_m: np.ndarray | float = 0.0, frame_id: str = "world") -> PoseStamped:
        msg = PoseStamped()
        msg.header.stamp = s_to_stamp(stamp)
        msg.header.frame_id = frame_id
        position = (self.origin + self.robot.base_axes @ self.truth.b(stamp) + self.rng.normal(0.0, SIGMA_M, 3)
                    + offset_m)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
        msg.pose.orientation.w = 1.0
        return msg

    def joint_state(self, stamp: float, names=None, position=None, velocity=None) -> JointState:
        msg = JointState()
        msg.header.stamp = s_to_stamp(stamp)
        msg.name = list(self.robot.arm_joint_names if names is None else names)
        msg.position = [float(v) for v in (Q_ARM if position is None else position)]
        msg.velocity = [0.0] * len(msg.position) if velocity is None else [float(v) for v in velocity]
        return msg

    def run(self, duration_s: float, *, markers: bool = True, marker_hook=None, joint_hook=None) -> None:
        """Publish for duration_s; hooks return the messages to send instead of (or besides) the good one."""
        for _ in paced_ticks(TICK_S, duration_s):
            now = self.now()
            stamp_now = s_to_stamp(now)
            if self.sim:
                struct.pack_into("<iI", self._clock_raw, 4, stamp_now.sec, stamp_now.nanosec)
                self.pub_clock.publish(bytes(self._clock_raw))
            if joint_hook is None:
                struct.pack_into("<iI", self._joint_raw, 4, stamp_now.sec, stamp_now.nanosec)
                self.pub_joints.publish(bytes(self._joint_raw))
            else:
                for msg in joint_hook(self, now):
                    self.pub_joints.publish(msg)
            if self.ticks % MARKER_EVERY == 0:
                if markers:
                    stamp = now - LATENCY_S
                    good = self.marker(stamp)
                    self.markers_sent.append(stamp)
                    for msg in (marker_hook(self, good, now) if marker_hook else [good]):
                        self.pub_marker.publish(msg)
                    if marker_hook is not None:
                        kind = getattr(marker_hook, "kind", None)
                        self.bad_sent[kind] = self.bad_sent.get(kind, 0) + 1
                self.drain()
            self.ticks += 1
        self.drain()

    def drain(self) -> None:
        base = _take_all(self.sub_base, Odometry)
        momentum = _take_all(self.sub_momentum, Odometry)
        diagnostics = _take_all(self.sub_diagnostics, DiagnosticArray)
        recv = self.now()  # after the takes: every message taken was sent before it
        for msg in base:
            p, v, c, tc = msg.pose.pose.position, msg.twist.twist.linear, msg.pose.covariance, msg.twist.covariance
            self.received.base.append((recv, _stamp(msg), p.x, p.y, p.z, v.x, v.y, v.z, c[0], c[0], c[7], c[14],
                                       tc[0], tc[7], tc[14]))
        for msg in momentum:
            p, dp, ddp = msg.pose.pose.position, msg.twist.twist.linear, msg.twist.twist.angular
            self.received.momentum.append((_stamp(msg), p.x, p.y, p.z, dp.x, dp.y, dp.z, ddp.x, ddp.y, ddp.z,
                                           msg.pose.covariance[0]))
        for msg in diagnostics:
            for st in msg.status:
                if st.name.endswith("base estimator"):
                    self.received.diagnostics.append((recv, {kv.key: kv.value for kv in st.values}))

    def wait_for_diagnostics(self, condition, timeout_s: float = 3.0, **run_kwargs) -> dict[str, str]:
        """Keep publishing until the newest diagnostics satisfy condition; that status."""
        deadline = time.monotonic() + timeout_s
        seen = len(self.received.diagnostics)
        while time.monotonic() < deadline:
            self.run(0.02, **run_kwargs)
            if len(self.received.diagnostics) > seen and condition(self.received.latest_diagnostics()):
                return self.received.latest_diagnostics()
        raise AssertionError(f"diagnostics never satisfied the condition; last: {self.received.latest_diagnostics()}")


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _take_all(subscription, msg_type) -> list:
    taken = []
    while (item := subscription.handle.take_message(msg_type, False)) is not None:
        taken.append(item[0])
    return taken


def _count(diag: dict[str, str], key: str) -> int:
    return int(float(diag.get(key, "0")))


def _deltas(before: dict[str, str], after: dict[str, str]) -> dict[str, int]:
    """Growth of every counter on /diagnostics between two statuses (a counter absent before counts from 0)."""
    return {key: _count(after, key) - _count(before, key) for key, value in after.items()
            if re.fullmatch(r"[0-9]+", value)}


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=0))


def _tracking_errors(h: Harness, since: float, until: float = math.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RMS errors of b and b-dot per base coordinate against the truth at each estimate's stamp; the rows."""
    rows = h.received.base_array(since, until)
    rows = rows[rows[:, 8] >= 0]
    S = h.robot.base_axes
    b = rows[:, 2:5] @ S
    b_dot = rows[:, 5:8] @ S
    return _rms(b - h.truth.b(rows[:, 1])), _rms(b_dot - h.truth.b_dot(rows[:, 1])), rows


def _start(tmp_path: Path, name: str, robot_file: str, domain: int, *extra: str):
    # the harness's camera delivers its markers LATENCY_S after capture, on this machine's clock: the node's
    # measured clock offset adds it back (arrival times alone cannot tell it from an offset)
    args = [*NODE, "-p", f"model_file:={robot_file}", "-p", f"diagnostics_period_s:={DIAGNOSTICS_PERIOD_S}",
            "-p", f"inputs.marker_latency_s:={LATENCY_S}", *extra]
    return node_process(PYTHON, args, domain, tmp_path / f"{name}.log")


def _log(tmp_path: Path, name: str) -> str:
    return (tmp_path / f"{name}.log").read_text()


# ---------------------------------------------------------------------------- without DDS


@pytest.mark.parametrize("model_file", ["miro_flexbase_3d.xml", "miro_linear_guide.xml"])
def test_marker_origin_is_where_mujoco_puts_the_base_body(model_file):
    np.testing.assert_allclose(marker_origin_from_model(RobotModel(model_file)), mujoco_marker_origin(model_file),
                               atol=1e-12)


def test_every_filter_setting_is_a_parameter_of_the_same_name_and_default():
    specs = {spec.name: spec for spec in PARAMETERS}
    defaults = {}
    for name in (f.name for f in fields(EstimatorConfig)):
        value = getattr(_CONFIG, name)
        assert name in specs, f"EstimatorConfig.{name} is not a parameter of the node"
        default = specs[name].default
        assert (value is None and isinstance(default, rclpy.parameter.Parameter.Type)) or default == value, name
        defaults[name] = None if value is None else default
    assert estimator_config(defaults) == _CONFIG
    unitless = {"kind", "gate_probability", "gate_chi2", "model_file", "stiffness.type", "base_frame_id",
                "marker_frame_id", "jump_model", "imm_backend", "jump_false_alarm_probability", "autostart",
                "allow_unknown_parameters", "inputs.clock_offset", "robot_description", "robot.base_joints",
                "robot.arm_joints", "robot.ee_frame", "robot.elbow_joint", "loop.cpu", "loop.realtime_priority"}
    for spec in PARAMETERS:  # every other setting carries its SI unit in its name
        assert spec.name in unitless or re.search(r"_(s|m|n|n_per_m|per_m2|sqrt_s|m_per_s|m_per_s2|hz|kgm2)$",
                                                  spec.name), \
            spec.name


def test_odometry_wire_reads_back_as_the_plain_message():
    rng = np.random.default_rng(3)
    for child in ("base", "momentum"):
        wire, plain = OdometryWire("world", child), OdometryMessage("world", child)
        for _ in range(20):
            args = (float(rng.uniform(0, 2e9)), *rng.normal(size=(3, 3)), rng.normal(size=36), rng.normal(size=36))
            got = deserialize_message(wire.write(*args), Odometry)
            assert got == deserialize_message(serialize_message(plain.write(*args)), Odometry)
            assert got.header.frame_id == "world" and got.child_frame_id == child
            assert _stamp(got) == pytest.approx(args[0], abs=1e-9)
            np.testing.assert_array_equal(got.twist.covariance, args[5])


def _publish_reference(wire_momentum: OdometryWire, wire_base: OdometryWire, S: np.ndarray,
                       est: BaseEstimate) -> list[bytes]:
    """The bytes EstimatorNode._publish sent before it patched the covariance blocks in place (its former body)."""
    known = est.health != HEALTH_UNINITIALISED
    base_pose_cov = covariance_6x6(S, est.cov_b if known else None)
    momentum_pose_cov = covariance_6x6(S, est.cov_p if known else None)
    if est.health in (HEALTH_LOST, HEALTH_UNINITIALISED):
        base_pose_cov[0] = -1.0
        momentum_pose_cov[0] = -1.0
    return [wire_momentum.write(est.t_s, S @ est.p, S @ est.p_dot, S @ est.p_ddot, momentum_pose_cov,
                                covariance_6x6(S, est.cov_p_dot if known else None,
                                               est.cov_p_ddot if known else None)),
            wire_base.write(est.t_s, S @ est.b, S @ est.b_dot, None, base_pose_cov,
                            covariance_6x6(S, est.cov_b_dot if known else None))]


class SentBytes(list):
    """Stands in for the node's publishers: keeps the bytes each publish sends, in order."""

    def publish(self, raw):
        self.append(raw)


@contextmanager
def stopped_sim_time_node(context):
    """An estimator node on the guide under use_sim_time, its loop stopped so that the test drives the wake-ups,
    and a harness beside it."""
    robot = RobotModel("miro_linear_guide.xml")
    node = EstimatorNode(context=context, parameter_overrides=[
        rclpy.parameter.Parameter("use_sim_time", value=True),
        rclpy.parameter.Parameter("model_file", value="miro_linear_guide.xml")])
    harness = Harness(context, robot, mujoco_marker_origin("miro_linear_guide.xml"), sim_time_s=0.0)
    try:
        node._stop.set()
        node._thread.join(5.0)
        assert not node._thread.is_alive()
        yield node, harness
    finally:
        harness.node.destroy_node()
        node.close()
        node.destroy_node()


@pytest.mark.parametrize("model_file", ["miro_flexbase_3d.xml", "miro_linear_guide.xml"])
def test_publish_sends_the_same_bytes_as_the_plain_computation(model_file):
    """_publish writes S cov S^T by a precomputed S (x) S into the serialised messages, one stamp for both:
    byte for byte what covariance_6x6 and OdometryWire.write sent, for every health in turn (a block cleared
    when an uninitialised estimate follows a known one), and the message the plain fallback publishes."""
    rng = np.random.default_rng(11)
    with ros_context(fresh_domain_id()) as context:
        node = EstimatorNode(context=context, parameter_overrides=[
            rclpy.parameter.Parameter("model_file", value=model_file)])
        try:
            node._stop.set()  # this test calls _publish itself
            node._thread.join(5.0)
            node._forget_published()  # (the loop may have published an idle prediction already)
            node.pub_momentum = node.pub_base = sent = SentBytes()
            S, nb = node.S, node.robot.nb
            # the reference writes through the node's own wires: rclpy leaves the CDR padding of each template
            # unset, so two wires differ there; it rewrites every field, leaving what _publish would have left
            reference = (node.wire_momentum, node.wire_base)
            plain = (OdometryMessage("world", "momentum", S), OdometryMessage("world", "base", S))
            expected: list[bytes] = []
            healths = [HEALTH_OK, HEALTH_DEGRADED, HEALTH_LOST, HEALTH_UNINITIALISED, HEALTH_OK, HEALTH_UNINITIALISED,
                       HEALTH_LOST, HEALTH_OK] * 3
            t = 1_700_000_000.0
            for index, health in enumerate(healths):
                t += float(rng.uniform(1e-4, 2e-3)) if index != 5 else 0.9999999996  # a stamp that rounds up
                def cov():
                    a = rng.normal(size=(nb, nb))
                    return a @ a.T
                est = BaseEstimate(t, *rng.normal(size=(5, nb)), cov(), cov(), cov(), cov(), cov(), health)
                assert node._publish(est)
                expected += _publish_reference(*reference, S, est)
                assert expected[-2:] == sent[-2:], f"estimate {index} ({health})"
                known, lost = health != HEALTH_UNINITIALISED, health in (HEALTH_LOST, HEALTH_UNINITIALISED)
                stamp = estimator_node.stamp_parts(t)
                assert stamp == (s_to_stamp(t).sec, s_to_stamp(t).nanosec)
                for wire, args in ((plain[0], (est.p, est.p_dot, est.p_ddot, est.cov_p, est.cov_p_dot, est.cov_p_ddot)),
                                   (plain[1], (est.b, est.b_dot, None, est.cov_b, est.cov_b_dot, None))):
                    vectors, covs = args[:3], [c if known else None for c in args[3:]]
                    msg = wire.write_estimate(stamp, *vectors, *covs, lost)
                    # (as messages: rclpy leaves the CDR padding bytes unset, so they differ between serialisations)
                    assert deserialize_message(sent[-2 if wire is plain[0] else -1], Odometry) == msg
            assert len(sent) == len(expected) == 2 * len(healths)
        finally:
            node.close()
            node.destroy_node()


def test_marker_origin_parameter_replaces_the_models():
    with ros_context(fresh_domain_id()) as context:
        for override, expected in (([0.1, -0.2, 0.7], [0.1, -0.2, 0.7]),
                                   (None, mujoco_marker_origin("miro_flexbase_3d.xml"))):
            params = [] if override is None else [rclpy.parameter.Parameter("marker_origin_m", value=override)]
            node = EstimatorNode(context=context, parameter_overrides=params)
            try:
                np.testing.assert_allclose(node.marker_origin, expected, atol=1e-12)
            finally:
                node.close()
                node.destroy_node()


def test_an_idle_wake_up_under_sim_time_keeps_the_joint_state_for_the_next_marker():
    """Lockstep: an idle wake-up before the first marker publishes nothing, yet uses the joint state it took.

    (Dropping it made the first marker's fate depend on whether a wake-up fell between the joint state
    and the marker: two lockstep runs of the same seed recorded different base states.)
    """
    with ros_context(fresh_domain_id()) as context, stopped_sim_time_node(context) as (node, harness):
        deadline = time.monotonic() + 10.0
        while (harness.pub_joints.get_subscription_count() < 1 or harness.pub_clock.get_subscription_count() < 1
               or node.sub_joints.get_publisher_count() < 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # both sides of the match settle
        harness.pub_clock.publish(Clock(clock=s_to_stamp(0.0)))
        harness.pub_joints.publish(harness.joint_state(0.0))
        time.sleep(0.2)
        with node._lock:
            assert node._cycle([], idle=True) is None  # nothing to predict before the first marker
            assert node.joint_states_used == 1 and node.published == 0
            marker = PoseStampedInput(serialize_message(harness.marker(0.0)))  # as the loop takes it
            assert node._cycle([marker], idle=False) == estimator_node._PUBLISHED_MARKERS
        assert node.published == 1


def test_wake_ups_at_one_clock_reading_never_repeat_a_stamp_on_the_wire():
    """A simulation behind its schedule: the estimator woke for the marker of 1.309 s with the clock at 1.312 s,
    then for the next markers at the same reading. The first answer's stamp was 1.309 + 30 x 0.1 ms, which is
    1.3119999999999998 in floating point, the second's 1.312 exactly: newer as a float, the same stamp in whole
    nanoseconds, and the controller refused it as a duplicate (a realtime run counted 27 in 6 s). Every stamp
    sent must be newer on the wire, and every wake-up with markers must still send their answer."""
    with ros_context(fresh_domain_id()) as context, stopped_sim_time_node(context) as (node, harness):
        node.pub_momentum = node.pub_base = sent = SentBytes()
        deadline = time.monotonic() + 10.0
        joint = None
        while joint is None and time.monotonic() < deadline:
            harness.pub_joints.publish(harness.joint_state(1.311))
            time.sleep(0.05)
            joint = node._take_joint_state()
        assert joint is not None, "the joint state never arrived"
        clock = {"now": 1.0}
        node._now_s = lambda: clock["now"]
        rng = np.random.default_rng(5)
        wake_ups = [(1.312, [1.309]), (1.312, [1.310, 1.311])]  # the case a realtime run showed
        stamp_ms = 1312
        for _ in range(400):  # and random ones: each reading 1/3 ms on, the markers 1 ms late, some held up
            reading = stamp_ms + 1 + int(rng.integers(0, 4))
            markers = [stamp_ms + 1 + i for i in range(int(rng.integers(1, 4)))]
            stamp_ms = markers[-1]
            for split in ([markers] if len(markers) == 1 or rng.random() < 0.5 else [markers[:1], markers[1:]]):
                wake_ups.append((round(reading * 3 + int(rng.integers(0, 3))) / 3000.0,
                                 [ms / 1000.0 for ms in split]))
        node._joint_seen = joint
        answered = 0
        for now, stamps in wake_ups:
            clock["now"] = max(clock["now"], now)
            msgs = [PoseStampedInput(serialize_message(harness.marker(t))) for t in stamps]
            with node._lock:
                answered += node._cycle(msgs, idle=False) == estimator_node._PUBLISHED_MARKERS
        wire = [deserialize_message(raw, Odometry).header.stamp for raw in sent[1::2]]  # the base states
        ns = [stamp.sec * 1_000_000_000 + stamp.nanosec for stamp in wire]
        assert all(b > a for a, b in itertools.pairwise(ns)), "a stamp was sent twice"
        assert answered == len(wake_ups) == len(ns), "a wake-up's markers went unanswered"
        assert ns[0] == 1_312_000_000 and ns[1] == 1_312_100_000  # the second answer: one grid step on


def test_a_joint_state_ahead_of_the_clock_under_sim_time_is_used_within_the_controllers_allowance():
    """Under simulation time /clock can reach the node after the joint state it dates: DDS keeps no order between
    topics, and a realtime run refused 8 joint states 2.3-3.7 ms ahead of the estimator's clock in 6 s, each a
    lost arm-CoM sample and a warning. The estimator allows a joint state as far ahead as the controller does
    (its StampGuard's), and refuses one beyond that as before."""
    allowance = StampGuard().max_future_s
    with ros_context(fresh_domain_id()) as context, stopped_sim_time_node(context) as (node, harness):
        def joint(stamp: float) -> JointStateInput:
            return JointStateInput(node._joint_wire, bytes(serialize_message(harness.joint_state(stamp))), 0.0)

        with node._lock:
            node._use_joint_state(joint(1.0037), 1.0)
            assert node.joint_states_used == 1 and node.faults.total() == 0
            node._use_joint_state(joint(1.0 + allowance + 1e-3), 1.0)
            assert node.joint_states_used == 1
            assert node.faults.counts == {(TOPIC_JOINT_STATES, "future_stamp"): 1}


def _fifo_permitted() -> bool:
    """Whether this process may put a thread at SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit)."""
    result = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result.append(True)
        except (OSError, AttributeError):
            result.append(False)

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return result[0]


def test_the_marker_loop_thread_is_pinned_and_at_sched_fifo_as_asked():
    """loop.cpu and loop.realtime_priority apply to the marker loop's thread (not the node's other threads);
    where SCHED_FIFO is not permitted the thread runs at normal priority, with a warning."""
    cpu = max(os.sched_getaffinity(0))
    with ros_context(fresh_domain_id()) as context:
        node = EstimatorNode(context=context, parameter_overrides=[
            rclpy.parameter.Parameter("loop.cpu", value=cpu),
            rclpy.parameter.Parameter("loop.realtime_priority", value=5)])
        try:
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and (node._thread.native_id is None
                                                   or os.sched_getaffinity(node._thread.native_id) != {cpu}):
                time.sleep(0.01)
            tid = node._thread.native_id
            assert os.sched_getaffinity(tid) == {cpu}
            expected = os.SCHED_FIFO if _fifo_permitted() else os.SCHED_OTHER
            assert os.sched_getscheduler(tid) == expected
            if expected == os.SCHED_FIFO:
                assert os.sched_getparam(tid).sched_priority == 5
            assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER  # this (the main) thread
        finally:
            node.close()
            node.destroy_node()


# ---------------------------------------------------------------------------- start-up refusal


@pytest.mark.parametrize(("override", "name"), [
    ("measurement_std_m:=-0.001", "measurement_std_m"),
    ("kind:=particle", "kind"),
    ("imm_backend:=numba", "imm_backend"),
    ("loop.realtime_priority:=100", "loop.realtime_priority"),
    ("marker_origin_m:=[0.0, 0.6]", "marker_origin_m"),
])
def test_a_bad_parameter_refuses_to_start_naming_it(override, name):
    proc = subprocess.run([sys.executable, *NODE, "-p", override], env=ros_env(fresh_domain_id()),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert re.search(rf"cannot start: .*{re.escape(name)}", proc.stderr), proc.stderr


# ---------------------------------------------------------------------------- simulation time (before the
# module-scoped wall-clock node starts: the two would share the CPU)


def test_a_sim_clock_jumping_back_resets_the_filter(tmp_path):
    domain = fresh_domain_id()
    model = "miro_linear_guide.xml"
    robot = RobotModel(model)
    with ros_context(domain) as context, _start(tmp_path, "sim", model, domain, "-p", "use_sim_time:=true") as proc:
        h = Harness(context, robot, mujoco_marker_origin(model), sim_time_s=100.0, seed=2)
        h.wait_for_diagnostics(lambda d: d.get("health") == "ok" and _count(d, "accepted") > 100, timeout_s=20.0)
        t0 = h.now()
        h.run(1.0)
        err_b, err_b_dot, rows = _tracking_errors(h, t0 + 0.2, h.now())
        assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
        assert np.all(np.abs(rows[:, 0] - rows[:, 1]) < 1.0)  # stamped with simulation time
        before = h.received.latest_diagnostics()
        h.jump_clock_to(20.0)
        t_jump = h.now()
        h.run(1.0)
        after = h.wait_for_diagnostics(lambda d: d["health"] == "ok")
        assert proc.poll() is None
        err_b, err_b_dot, rows = _tracking_errors(h, t_jump + 0.3, h.now())
        _report(f"sim time, clock jumped back 80 s: clock_resets {after['clock_resets']}; afterwards RMS b "
                f"{1e3 * err_b} mm, b-dot {1e3 * err_b_dot} mm/s")
        assert _count(after, "clock_resets") - _count(before, "clock_resets") == 1
        assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
        assert len(rows) >= 50, len(rows)
        delta = _deltas(before, after)
        assert delta["published"] - delta["published_idle"] >= MIN_PUBLISHED_RATE_HZ * (h.now() - t_jump), delta
        # what arrived after the jump is stamped on the new timeline, increasing again
        later = h.received.base_array()
        later = later[(later[:, 0] >= t_jump + 0.05) & (later[:, 0] < t_jump + 10.0)]
        assert len(later) >= 50, len(later)
        assert np.all(np.abs(later[:, 1] - later[:, 0]) < 1.0)
        assert np.all(np.diff(later[:, 1]) > 0)
        # the accepted count is kept across the reset (it only grows)
        assert _count(after, "accepted") > _count(before, "accepted")
        h.node.destroy_node()
    assert "the clock jumped back from" in _log(tmp_path, "sim")


def test_the_compiled_imm_tracks_as_filterpys_does(tmp_path):
    """imm_backend: compiled in the node: the diagnostics name it, and it tracks within the same bounds."""
    domain = fresh_domain_id()
    model = "miro_linear_guide.xml"
    robot = RobotModel(model)
    with ros_context(domain) as context, _start(tmp_path, "compiled", model, domain,
                                                "-p", "imm_backend:=compiled") as proc:
        h = Harness(context, robot, mujoco_marker_origin(model), seed=3)
        h.wait_for_diagnostics(lambda d: d.get("health") == "ok" and _count(d, "accepted") > 100, timeout_s=20.0)
        t0 = h.now()
        h.run(1.5)
        after = h.wait_for_diagnostics(lambda d: d["health"] == "ok")
        err_b, err_b_dot, rows = _tracking_errors(h, t0 + 0.2, h.now())
        _report(f"compiled IMM (guide, wall clock): RMS b {1e3 * err_b} mm, b-dot {1e3 * err_b_dot} mm/s; "
                f"update p50/p99 {after['update_p50_us']}/{after['update_p99_us']} us")
        assert proc.poll() is None
        assert after["filter"] == "compiled IMM of 2 KalmanFilter" and after["jump_model"] == "imm"
        assert len(rows) >= 50, len(rows)
        assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
        h.node.destroy_node()


# ---------------------------------------------------------------------------- the running node


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    """The node on the 3-DoF base (wall clock) and a harness that has it tracking."""
    tmp = tmp_path_factory.mktemp("estimator")
    domain = fresh_domain_id()
    robot = RobotModel("miro_flexbase_3d.xml")
    with ros_context(domain) as context, _start(tmp, "wall", "miro_flexbase_3d.xml", domain) as proc:
        harness = Harness(context, robot, mujoco_marker_origin("miro_flexbase_3d.xml"))
        harness.wait_for_diagnostics(lambda d: d.get("health") == "ok" and _count(d, "accepted") > 100,
                                     timeout_s=20.0)
        yield harness, proc, tmp
        harness.node.destroy_node()


def test_tracks_an_oscillating_base_at_the_marker_rate(running):
    h, proc, _ = running
    n_markers = len(h.markers_sent)
    before = h.wait_for_diagnostics(lambda d: True)
    start = h.now()
    h.run(3.0)
    duration = h.now() - start
    # the first status back in health (a machine that held the node up past degraded_timeout_s just now
    # shows a moment of degraded; a node that stopped tracking never gets back within the wait)
    after = h.wait_for_diagnostics(lambda d: d["health"] == "ok")
    sent = len(h.markers_sent) - n_markers
    err_b, err_b_dot, rows = _tracking_errors(h, start + 0.2, start + duration)
    mom = h.received.momentum_array()
    mom = mom[(mom[:, 0] >= start + 0.2) & (mom[:, 0] < start + duration)]
    S = h.robot.base_axes
    var_b = rows[:, 9:12] @ (S * S)
    nees = np.mean((rows[:, 2:5] @ S - h.truth.b(rows[:, 1])) ** 2 / var_b, axis=0)
    _report(f"tracking (3-DoF base, wall clock): {sent / duration:.0f} markers/s sent, "
            f"{len(rows) / (duration - 0.2):.0f} estimates/s received; RMS error b {1e3 * err_b} mm, "
            f"b-dot {1e3 * err_b_dot} mm/s, NEES of b {nees}; latency p50/p99 {after['latency_p50_ms']}/"
            f"{after['latency_p99_ms']} ms; update p50/p99 {after['update_p50_us']}/{after['update_p99_us']} us, "
            f"cycle p50/p99 {after['cycle_p50_us']}/{after['cycle_p99_us']} us")
    assert proc.poll() is None
    assert after["health"] == "ok" and after["kind"] == "model" and after["filter"] == "IMMEstimator of 2 KalmanFilter"
    assert after["jump_model"] == "imm"
    delta = _deltas(before, after)
    # every marker that arrived reached the filter and was accepted, none gated; where the machine held
    # the node up for longer than the filter's timeouts, a few were used late (at their own stamps)
    # or, beyond history_s, refused as stale
    stale = delta.get(f"fault {TOPIC_MARKER_POSE} stale_stamp", 0)
    stale_joints = delta.get(f"fault {TOPIC_JOINT_STATES} stale_stamp", 0)  # (joint states held up likewise)
    assert delta["markers_received"] == sum(delta.get(k, 0) for k in MEASUREMENT_OUTCOMES) + stale
    assert delta["faults_total"] == stale + stale_joints and delta.get("gated", 0) == 0
    assert delta["accepted"] >= MIN_ARRIVED_SHARE * sent
    # none accepted twice: counted over the node's whole life, against every good marker this harness sent
    # (a window's count is no bound: beside stress-ng a node 20 ms behind took 23 markers sent before it
    # began after the status that opened it)
    assert _count(after, "accepted") <= len(h.markers_sent) + 3, (_count(after, "accepted"), len(h.markers_sent))
    # at most one publication per marker; a node that falls behind takes the waiting markers together
    # and publishes once for them, so on a loaded machine fewer (the rate is reported above)
    published_for_markers = delta["published"] - delta["published_idle"]
    assert MIN_PUBLISHED_RATE_HZ * duration <= published_for_markers <= delta["accepted"] + 3
    assert len(rows) >= MIN_PUBLISHED_RATE_HZ * (duration - 0.2)
    assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
    # stamped with the node's time when publishing (up to the query grid ahead): increasing, never
    # later than their arrival here, and later than the markers' capture by the camera's latency
    assert np.all(np.diff(rows[:, 1]) > 0) and np.all(rows[:, 1] <= rows[:, 0] + 1e-4 + 1e-6)
    assert float(after["latency_p50_ms"]) >= 1e3 * LATENCY_S
    # covariances: positive, and honest about the error (normalised squared error near 1)
    assert np.all(rows[:, 9:15] > 0)
    assert np.all((nees > 0.2) & (nees < 5.0)), nees
    # momentum with the arm still: p = m b-dot, p-dot = -k (b - b_d) (+ f_ext), p-ddot = -k b-dot
    base_by_stamp = {row[1]: row for row in rows}
    paired = np.array([(*base_by_stamp[m[0]][2:8], *m[1:10]) for m in mom if m[0] in base_by_stamp])
    assert len(paired) >= 0.95 * len(rows)
    b_dot_w, p_w, p_dot_w, p_ddot_w = (paired[:, i:i + 3] for i in range(3, 15, 3))
    np.testing.assert_allclose(p_w, h.robot.m * b_dot_w, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p_ddot_w, -K_SPRING * b_dot_w, rtol=1e-9, atol=1e-9)
    stamps = np.array([m[0] for m in mom if m[0] in base_by_stamp])
    p_dot_err = _rms(p_dot_w @ S - (-K_SPRING * (h.truth.b(stamps) - h.truth.b_d)))
    assert np.all(p_dot_err <= K_SPRING * B_RMS_BOUND_M + 2.0), p_dot_err
    assert np.all(_rms(p_w @ S - h.robot.m * h.truth.b_dot(stamps)) <= h.robot.m * B_DOT_RMS_BOUND_M_S)


# bad markers, each sent right after a good one (which stays the only one the filter may use)
def _bad_marker(kind: str):
    def hook(h: Harness, good: PoseStamped, now: float) -> list[PoseStamped]:
        stamp = now - LATENCY_S
        bad = {
            "nan": lambda: _with_position(h.marker(stamp + 1e-4), math.nan),
            "inf": lambda: _with_position(h.marker(stamp + 1e-4), math.inf),
            "wrong_frame": lambda: h.marker(stamp + 1e-4, frame_id="camera"),
            "future": lambda: h.marker(now + 1.0),
            "backwards": lambda: h.marker(stamp - 0.0105, offset_m=0.05),
            "duplicate": lambda: h.marker(stamp, offset_m=0.05),
            "huge": lambda: h.marker(stamp + 1e-4, offset_m=1e4),
            "stale": lambda: h.marker(now - 5.0),
            # bytes that are no PoseStamped: read from the wire, refused before the filter
            "truncated": lambda: truncated(bytes(serialize_message(h.marker(stamp + 1e-4)))),
            "big_endian": lambda: big_endian(bytes(serialize_message(h.marker(stamp + 1e-4)))),
        }[kind]()
        return [good, bad]
    hook.kind = kind  # the harness counts the bad markers it sent by this
    return hook


def _with_position(msg: PoseStamped, value: float) -> PoseStamped:
    msg.pose.position.y = value
    return msg


MARKER_FAULTS = {"nan": "non_finite", "inf": "non_finite", "wrong_frame": "wrong_frame", "future": "future_stamp",
                 "backwards": "stamp_backwards", "duplicate": "duplicate", "huge": "huge_values",
                 "stale": "stale_stamp", "truncated": "malformed", "big_endian": "malformed"}


def _bad_joints(kind: str):
    def hook(h: Harness, now: float) -> list[JointState]:
        names = list(h.robot.arm_joint_names)
        bad = {
            "missing": lambda: h.joint_state(now, names[:-1], Q_ARM[:-1]),
            "renamed": lambda: h.joint_state(now, [*names[:-1], "joint_x"]),
            "empty": lambda: h.joint_state(now, [], []),
            "wrong_length": lambda: h.joint_state(now, names, Q_ARM, [0.0] * 6),
            "nan": lambda: h.joint_state(now, names, [math.nan, *Q_ARM[1:]]),
            "huge": lambda: h.joint_state(now, names, [1e3, *Q_ARM[1:]]),
            "future": lambda: h.joint_state(now + 1.0),
            # from 1 ms ahead of the window's start (accepted once), then slowly back in time
            "backwards": lambda: h.joint_state(h.window_start + 1e-3 - 0.2 * (now - h.window_start)),
            "duplicate": lambda: h.joint_state(h.window_start + 1e-3),  # accepted once, then repeated
            "truncated": lambda: truncated(bytes(serialize_message(h.joint_state(now)))),
        }[kind]()
        return [bad]
    return hook


JOINT_FAULTS = {"missing": "missing_joints", "renamed": "missing_joints", "empty": "empty",
                "wrong_length": "wrong_length", "nan": "non_finite", "huge": "huge_values", "future": "future_stamp",
                "backwards": "stamp_backwards", "duplicate": "duplicate", "truncated": "malformed"}


def _reordered(h: Harness, now: float) -> list[JointState]:
    order = [6, 0, 5, 1, 4, 2, 3]
    return [h.joint_state(now, [h.robot.arm_joint_names[i] for i in order], [Q_ARM[i] for i in order])]


def test_joint_states_of_the_whole_robot_and_of_other_devices_are_taken_by_name(running):
    """/joint_states as ros2_control publishes it: the arm's joints among others, and a gripper's own messages.

    The estimator takes the arm's joints by name and skips the gripper-only messages without a fault,
    so it goes on using joint states and tracking as with the arm's joints alone.
    """
    h, proc, _ = running
    others = ["finger_joint_1", "finger_joint_2", "guide_encoder"]
    names = [others[0], *h.robot.arm_joint_names[:4], others[2], *h.robot.arm_joint_names[4:], others[1]]
    position = [0.01, *Q_ARM[:4], 0.5, *Q_ARM[4:], 0.02]

    def whole_robot(harness, now):
        robot_msg = serialize_message(harness.joint_state(now, names=names, position=position))
        gripper = serialize_message(harness.joint_state(now, names=others[:2], position=[0.01, 0.02]))
        return [robot_msg, gripper]

    before = h.wait_for_diagnostics(lambda d: True)
    start = h.now()
    h.run(1.5, joint_hook=whole_robot)
    # (the first status back in health, as in the tracking test above)
    after = h.wait_for_diagnostics(lambda d: d["health"] == "ok", joint_hook=whole_robot)
    delta = _deltas(before, after)
    assert proc.poll() is None
    assert after["health"] == "ok", after
    assert delta["joint_states_used"] > 0 and delta.get("arm_accepted", 0) > 0, delta
    # (stale_stamp only: an input held up beyond history_s by a loaded machine)
    stale = sum(delta.get(f"fault {topic} stale_stamp", 0) for topic in (TOPIC_MARKER_POSE, TOPIC_JOINT_STATES))
    assert delta["faults_total"] == stale, delta
    assert not any(key.startswith(f"fault {TOPIC_JOINT_STATES}") and not key.endswith("stale_stamp") and n
                   for key, n in delta.items()), delta
    err_b, err_b_dot, _ = _tracking_errors(h, start + 0.2, h.now())
    assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S), (err_b, err_b_dot)


def test_bad_inputs_change_nothing_and_are_counted(running):
    h, proc, tmp = running
    h.run(0.3)
    n_markers = len(h.markers_sent)
    before = h.wait_for_diagnostics(lambda d: True)
    start = h.now()
    per_kind = 20
    h.bad_sent.clear()
    log_start = len(_log(tmp, "wall"))  # the module's node logged earlier tests' faults before this one
    for kind in MARKER_FAULTS:
        h.run(per_kind * MARKER_EVERY * TICK_S, marker_hook=_bad_marker(kind))
    h.run(0.1)
    reordered_from = h.wait_for_diagnostics(lambda d: True)
    h.run(0.1, joint_hook=_reordered)  # a valid message in another order: used, not a fault
    joints_from = h.wait_for_diagnostics(lambda d: True)
    for kind, fault in JOINT_FAULTS.items():
        key = f"fault {TOPIC_JOINT_STATES} {fault}"
        counted_before = _count(h.received.latest_diagnostics(), key)
        # the node examines the newest joint state once per marker: one held up through the whole window
        # examined too few of them (a duplicate or a step back needs two), so the window comes again, after
        # good joint states until the next status, until this fault is counted (a few times at most)
        for _attempt in range(JOINT_WINDOW_ATTEMPTS):
            h.window_start = h.now()
            h.run(JOINT_WINDOW_S, joint_hook=_bad_joints(kind))
            if _count(h.wait_for_diagnostics(lambda d: True), key) > counted_before:
                break
    h.run(0.1)
    until = h.now()
    after = h.wait_for_diagnostics(lambda d: d["health"] == "ok")  # (as in the tracking test above)
    good_sent = len(h.markers_sent) - n_markers
    assert proc.poll() is None, "the node died"
    err_b, err_b_dot, _ = _tracking_errors(h, start, until)
    _report(f"under bad input: RMS error b {1e3 * err_b} mm, b-dot {1e3 * err_b_dot} mm/s; faults "
            f"{ {k: v for k, v in after.items() if k.startswith('fault ')} }")
    assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
    # nothing bad reached the filter: each marker that arrived was refused before it, or reached it
    # and was not found wrong there (a bad one that did would be gated, NaN, duplicate or future)
    delta = _deltas(before, after)
    marker_faults = {fault: delta.get(f"fault {TOPIC_MARKER_POSE} {fault}", 0) for fault in MARKER_FAULTS.values()}
    assert delta["markers_received"] == sum(delta.get(k, 0) for k in MEASUREMENT_OUTCOMES) + sum(
        marker_faults.values())
    for key in ("gated", "duplicate", "future", "non_finite", "bad_shape", "reinitialised", "internal_errors",
                "clock_resets", "arm_out_of_order", "arm_non_finite", "arm_bad_shape"):
        assert delta.get(key, 0) == 0, key
    assert delta["accepted"] >= MIN_ARRIVED_SHARE * good_sent
    assert _count(after, "accepted") <= len(h.markers_sent) + 3, (_count(after, "accepted"), len(h.markers_sent))
    assert after["health"] == "ok"
    # a refused marker publishes nothing: one publication per accepted marker at most
    assert delta["published"] - delta["published_idle"] <= delta["accepted"] + 3
    # counted as sent, not assumed from the run's duration (a stalled harness sends fewer)
    assert all(0 < h.bad_sent.get(kind, 0) <= per_kind for kind in MARKER_FAULTS), h.bad_sent
    expected = {}
    for kind, fault in MARKER_FAULTS.items():
        expected[fault] = expected.get(fault, 0) + h.bad_sent[kind]
    # every bad marker sent was counted as its fault, or never reached the node (its reader's queue
    # overwrote it while a loaded machine held the node up: markers_lost, from the gaps in the
    # harness's sequence numbers), or arrived so late that it was refused as stale_stamp instead
    lost = delta.get("markers_lost", 0)  # (gaps found in this window, some maybe of markers sent before it)
    late = max(0, marker_faults["stale_stamp"] - expected["stale_stamp"] + lost)
    for fault, count in expected.items():
        # good markers held up beyond history_s by a loaded machine are refused as stale too
        most = math.inf if fault == "stale_stamp" else count
        assert count - lost - late <= marker_faults[fault] <= most, (fault, marker_faults[fault], count, lost, late)
        assert marker_faults[fault] > 0 or lost >= count, fault
    # joint states: the newest is examined once per marker; reordered ones are used, each bad kind counted
    def joint_faults_at(d: dict[str, str]) -> int:  # but stale_stamp: a late one, where the machine held us up
        return sum(_count(d, key) for key in d
                   if key.startswith(f"fault {TOPIC_JOINT_STATES}") and not key.endswith("stale_stamp"))

    assert joint_faults_at(joints_from) == joint_faults_at(reordered_from)
    assert _count(joints_from, "arm_accepted") > _count(reordered_from, "arm_accepted")
    joint_faults = {fault: _count(after, f"fault {TOPIC_JOINT_STATES} {fault}") for fault in JOINT_FAULTS.values()}
    assert all(count >= 1 for count in joint_faults.values()), joint_faults
    seen = {key.split()[-1] for key in after if key.startswith(f"fault {TOPIC_JOINT_STATES}")}
    assert seen - set(joint_faults) <= {"stale_stamp"}  # (a good one, where the machine held us up)
    # one clear, throttled line per topic and fault (logged once per 2 s: a fault an earlier test, or a
    # loaded machine's late input, logged just before may have no line of this test's own); a fault the
    # node ever counted was logged at least once (its first is never throttled). One it never counted is
    # not required: beside stress-ng every bad marker of a kind was once lost in the reader's queue
    whole_log = _log(tmp, "wall")
    log = whole_log[log_start:]
    for topic, faults in ((TOPIC_MARKER_POSE, MARKER_FAULTS.values()), (TOPIC_JOINT_STATES, JOINT_FAULTS.values())):
        for fault in set(faults):
            pattern = rf"{re.escape(topic)}: refused input \({fault}\)"
            lines = re.findall(pattern, log)
            counted = _count(after, f"fault {topic} {fault}")
            assert len(lines) <= 3 and (counted == 0 or re.search(pattern, whole_log)), (topic, fault, len(lines))


def test_a_marker_gap_degrades_then_loses_the_estimate_and_resumes(running):
    h, proc, _ = running
    h.run(0.3)
    before = h.wait_for_diagnostics(lambda d: True)
    last_marker = h.markers_sent[-1]
    seen_from = len(h.received.diagnostics)
    h.run(0.6, markers=False)
    gap_end = h.now()
    gap_diagnostics = [d["health"] for _, d in h.received.diagnostics[seen_from:]]
    gap = h.received.base_array(last_marker, gap_end)
    mom = h.received.momentum_array()
    mom = mom[(mom[:, 0] > last_marker) & (mom[:, 0] < gap_end)]
    resume = h.now()
    h.run(0.6)
    after = h.wait_for_diagnostics(lambda d: d["health"] == "ok")
    assert proc.poll() is None
    # still published through the gap (every idle_publish_period_s = 5 ms on an idle machine)
    assert len(gap) >= 20
    # marked lost exactly when the estimate's stamp is lost_timeout_s past the last accepted marker
    # (the last one sent, unless the last one or two were lost in transport), as captured in the node's
    # clock: the stamp less the clock offset it measured from arrivals, which on one machine is the
    # fastest delivery (so the node's capture time is up to that much after the stamp)
    age = gap[:, 1] - last_marker
    lost = gap[:, 8] < 0
    timeout = _CONFIG.lost_timeout_s
    delivery = max(0.0, -1e-3 * float(before[f"clock_offset_ms {TOPIC_MARKER_POSE}"]))
    assert not lost[age < timeout - 0.002].any()
    assert lost[age > timeout + delivery + 0.001].all() and lost.any(), delivery
    first_lost = age[lost].min()
    assert first_lost <= timeout + 0.1
    lost_at = dict(zip(gap[:, 1], lost, strict=True))
    assert all((m[10] < 0) == lost_at[m[0]] for m in mom if m[0] in lost_at)  # the momentum says so too
    # predicting only: the variance of b grows through the gap
    var_z = gap[:, 11]
    assert var_z[-1] > 10 * var_z[0]
    # health on /diagnostics: degraded, then lost, then ok again with one re-initialisation
    assert "degraded" in gap_diagnostics and "lost" in gap_diagnostics
    assert gap_diagnostics.index("degraded") < gap_diagnostics.index("lost")
    assert _count(after, "reinitialised") - _count(before, "reinitialised") == 1
    assert _count(after, "entered_lost") - _count(before, "entered_lost") == 1
    err_b, err_b_dot, _ = _tracking_errors(h, resume + 0.3, h.now())
    _report(f"gap: first lost {1e3 * first_lost:.1f} ms after the last marker (lost_timeout_s {timeout}); "
            f"after resuming: RMS b {1e3 * err_b} mm, b-dot {1e3 * err_b_dot} mm/s")
    assert np.all(err_b <= B_RMS_BOUND_M) and np.all(err_b_dot <= B_DOT_RMS_BOUND_M_S)
