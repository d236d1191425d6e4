# SPDX-License-Identifier: BSD-3-Clause
"""Bad input on every topic the controller subscribes to, sent over DDS while it runs.

The controller runs as a process (law PA on the linear guide, Table II gains, wall clock; a second
one under ``use_sim_time`` for the /clock cases). A harness node in this process plays the robot
and the estimator as in test_controller_node.py: the arm held still off its task pose at 3 kHz,
the base estimate and the momentum at 1 kHz, all pre-serialised with their stamps patched. Each
row of the tables below replaces the good messages of one topic by a bad kind for WINDOW_S, then
sends good ones again, and checks, from the commands and /diagnostics read back:

- the process lives, its log has no traceback, and every command received is finite, within the
  MJCF's torque limits (read with MuJoCo) and within the rate limit of the one before it: two
  commands whose DDS publication sequence numbers differ by k may differ by at most k limit steps
  (the controller publishes exactly one command per cycle, so commands lost in transport are
  counted, not guessed);
- while the input is unusable the torque settles on that of the mode the controller must be in:
  the safe mode for joint states (gravity compensation), CI holding the pose ("fallback") for a
  bad base estimate or momentum; a joint state with the same joints in another order is used,
  reordered by name: the torque is ControllerCore's on the reordered-back input. Afterwards the
  torque returns to PA's on the good input. The references are ControllerCore on the same inputs;
- the fault is counted on /diagnostics as ``fault <topic> <kind>`` (at least once, at most once
  per bad message sent) and no other fault counter moves (but for the consequences a row names);
- the log names topic and kind in a line throttled to one per FaultLog.throttle_s per kind: one
  such line within the throttle period before or in the window, never two closer than it.

Wire-format faults are published as raw bytes (the controller reads its topics as raw CDR):
truncated, big-endian, and zero-length ones, i.e. a CDR header with nothing after it; a payload
of no bytes at all never reaches another process (Fast DDS drops it), so that row sees no fault,
only the input stopping. Joint states carry no frame that the controller could check; the estimator
node's own tests cover the markers and the joint states at the estimator, the sim bridge's the
commands. Run with ``-s`` to see the figures.
"""

from __future__ import annotations

import contextlib
import inspect
import itertools
import math
import re
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from rosutil import ZERO_LENGTH, big_endian, fresh_domain_id, node_process, paced_ticks, truncated
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexbase_control.core.controller import BaseInput, ControllerCore
from flexbase_control.core.laws.params import flatten
from flexbase_control.core.model import RobotModel
from flexbase_control.core.safety import SafetyConfig
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.paths import config_dir, resolve_model
from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE, FaultLog, s_to_stamp
from flexbase_control.ros.wire import read_float64_array

pytestmark = pytest.mark.ros

MODEL = "miro_linear_guide.xml"
LAW = "pa"
RATE_HZ = 3000.0
MAX_RATE_NM_PER_S = SafetyConfig().max_effort_rate_nm_per_s  # the controller's default
MAX_STEP_NM = MAX_RATE_NM_PER_S / RATE_HZ
#: generous watchdog timeouts: a harness held up by a loaded machine must not look like a fault
JOINT_TIMEOUT_S = 0.05
BASE_TIMEOUT_S = 0.1
WINDOW_S = 0.3
#: the mode's torque is reached this long after the bad messages start (timeout + rate-limited ramp; a valid
#: reordered joint state moves the arm's task error: PA takes this long to settle on its new torque)
SETTLED_AFTER_S = 0.2
DIAGNOSTICS_PERIOD_S = 0.05
THROTTLE_S = inspect.signature(FaultLog).parameters["throttle_s"].default
TICK_S = 1.0 / 3000.0
BASE_EVERY = 3  # joint-state ticks per base estimate: 3 kHz and 1 kHz
ATOL_NM = 1e-6

TOPIC_JOINTS, TOPIC_BASE, TOPIC_MOMENTUM, TOPIC_CLOCK = ("/joint_states", "/flexbase/base_state",
                                                         "/flexbase/momentum", "/clock")
TOPIC_COMMANDS, TOPIC_DIAGNOSTICS = "/effort_controller/commands", "/diagnostics"
Q_TASK = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])
Q_HELD = Q_TASK + np.array([0.05, -0.05, 0.05, 0.05, 0.0, 0.0, 0.0])
#: the reordered joint state carries another position, so its use shows in the torque
Q_REORDERED = Q_HELD + np.array([-0.03, 0.04, 0.0, -0.02, 0.05, 0.0, 0.03])
REORDER = [6, 0, 5, 1, 4, 2, 3]
B_DOT, P, P_DOT, P_DDOT = 0.05, 0.9, 45.0, -113.0
QOS_DEEP = QoSProfile(depth=5000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)


def mujoco_effort_limits(model_file: str) -> np.ndarray:
    """The arm's torque limits as MuJoCo reads them from the MJCF (hinge joints' actuatorfrcrange)."""
    model = mujoco.MjModel.from_xml_path(str(resolve_model(model_file)))
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    return np.array([model.jnt_actfrcrange[j][1] for j in hinges])


# ---------------------------------------------------------------------------- messages


def patch_stamp(template: bytes | bytearray, t_s: float) -> bytes:
    """The message with its header stamp (the first field after the 4-byte CDR header) set to t_s."""
    buf = bytearray(template)
    stamp = s_to_stamp(max(t_s, 0.0))
    struct.pack_into("<iI", buf, 4, stamp.sec, stamp.nanosec)
    return bytes(buf)


class Wire:
    """Serialised messages of the contract types, built once per kind."""

    def __init__(self, robot: RobotModel, b: float):
        self.names = list(robot.arm_joint_names)
        self.b = b

    def joint_state(self, names=None, position=Q_HELD, velocity=None) -> bytes:
        position = [float(v) for v in position]
        velocity = [0.0] * len(position) if velocity is None else [float(v) for v in velocity]
        msg = JointState(name=list(self.names if names is None else names), position=position, velocity=velocity,
                         effort=[0.0] * len(position))
        return bytes(serialize_message(msg))

    def base_state(self, *, b=None, b_dot=B_DOT, cov0=1e-8, frame_id="world") -> bytes:
        return self._odometry(frame_id, "base", (0.0, 0.0, self.b if b is None else b), (0.0, 0.0, b_dot),
                              (0.0, 0.0, 0.0), cov0)

    def momentum(self, *, p=P, p_dot=P_DOT, p_ddot=P_DDOT, frame_id="world") -> bytes:
        return self._odometry(frame_id, "momentum", (0.0, 0.0, p), (0.0, 0.0, p_dot), (0.0, 0.0, p_ddot), 1e-6)

    @staticmethod
    def _odometry(frame_id, child, position, linear, angular, cov0) -> bytes:
        msg = Odometry()
        msg.header.frame_id = frame_id
        msg.child_frame_id = child
        msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = position
        msg.pose.pose.orientation.w = 1.0
        msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = linear
        msg.twist.twist.angular.x, msg.twist.twist.angular.y, msg.twist.twist.angular.z = angular
        msg.pose.covariance[0] = cov0
        return bytes(serialize_message(msg))

    @staticmethod
    def clock() -> bytes:
        return bytes(serialize_message(Clock()))


# ---------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class Case:
    """One kind of bad (or unusual but valid) input on one topic.

    message builds the bytes once; stamp says how each publish stamps them: ``now``; ``future``
    (1 s ahead); ``backwards`` (from 1 ms before the last good stamp, further back as time goes on);
    ``duplicate`` (the last good stamp, again and again); None (the bytes as built: no header to patch).
    fault is the kind counted as ``fault <topic> <kind>`` (None: not a fault); mode the controller's
    mode while only these arrive; q the arm position an accepted joint state carries; consequences
    the other fault counters that may grow with it.
    """

    id: str
    topic: str
    fault: str | None
    mode: str
    message: Callable[[Wire], bytes]
    stamp: str | None = "now"
    q: tuple[float, ...] | None = None
    consequences: tuple[str, ...] = ()


def _joints(**kwargs) -> Callable[[Wire], bytes]:
    return lambda w: w.joint_state(**kwargs)


def _renamed(w: Wire) -> bytes:
    return w.joint_state(names=[*w.names[:-1], "joint_x"])


def _doubled(w: Wire) -> bytes:
    return w.joint_state(names=[*w.names[:-1], w.names[0]])


def _reordered(w: Wire) -> bytes:
    return w.joint_state(names=[w.names[i] for i in REORDER], position=Q_REORDERED[REORDER])


def _q_with(index: int, value: float) -> np.ndarray:
    q = Q_HELD.copy()
    q[index] = value
    return q


SAFE, FALLBACK, RUN = "safe", "fallback", "run"
JOINT_CASES = [
    Case("reordered", TOPIC_JOINTS, None, RUN, _reordered, q=tuple(Q_REORDERED)),
    Case("velocity_too_short", TOPIC_JOINTS, "wrong_length", SAFE, _joints(velocity=[0.0] * 6)),
    Case("velocity_missing", TOPIC_JOINTS, "wrong_length", SAFE, _joints(velocity=[])),
    Case("names_too_few", TOPIC_JOINTS, "wrong_length", SAFE,
         lambda w: w.joint_state(names=w.names[:-1], position=Q_HELD)),
    Case("nan_position", TOPIC_JOINTS, "non_finite", SAFE, _joints(position=_q_with(1, math.nan))),
    Case("inf_velocity", TOPIC_JOINTS, "non_finite", SAFE, _joints(velocity=[0.0] * 6 + [math.inf])),
    Case("joint_missing", TOPIC_JOINTS, "missing_joints", SAFE,
         lambda w: w.joint_state(names=w.names[:-1], position=Q_HELD[:-1])),
    Case("joint_renamed", TOPIC_JOINTS, "missing_joints", SAFE, _renamed),
    # a robot's broadcaster publishes its other joints too: the arm's are taken by name, the others ignored
    Case("joint_extra", TOPIC_JOINTS, None, RUN,
         lambda w: w.joint_state(names=[*w.names, "gripper"], position=[*Q_HELD, 0.0]), q=tuple(Q_HELD)),
    # another device's joint state on the same topic: skipped, not a fault (the arm's go stale: safe mode)
    Case("other_device", TOPIC_JOINTS, None, SAFE,
         lambda w: w.joint_state(names=["finger_1", "finger_2"], position=[0.01, 0.01])),
    Case("joint_twice", TOPIC_JOINTS, "duplicate_joints", SAFE, _doubled),
    Case("empty", TOPIC_JOINTS, "empty", SAFE, lambda w: w.joint_state(names=[], position=[])),
    Case("huge_position", TOPIC_JOINTS, "huge_values", SAFE, _joints(position=_q_with(3, 1e3))),
    Case("huge_velocity", TOPIC_JOINTS, "huge_values", SAFE, _joints(velocity=[0.0, 1e3, 0, 0, 0, 0, 0])),
    Case("future_stamp", TOPIC_JOINTS, "future_stamp", SAFE, _joints(), "future"),
    Case("stamp_backwards", TOPIC_JOINTS, "stamp_backwards", SAFE, _joints(), "backwards"),
    Case("duplicate", TOPIC_JOINTS, "duplicate", SAFE, _joints(), "duplicate"),
    Case("truncated", TOPIC_JOINTS, "malformed", SAFE, lambda w: truncated(w.joint_state()), None),
    Case("zero_length", TOPIC_JOINTS, "malformed", SAFE, lambda w: ZERO_LENGTH, None),
    Case("empty_payload", TOPIC_JOINTS, None, SAFE, lambda w: b"", None),
    Case("big_endian", TOPIC_JOINTS, "malformed", SAFE, lambda w: big_endian(w.joint_state()), None),
]
BASE_CASES = [
    Case("lost_estimate", TOPIC_BASE, None, FALLBACK, lambda w: w.base_state(cov0=-1.0)),
    Case("wrong_frame", TOPIC_BASE, "wrong_frame", FALLBACK, lambda w: w.base_state(frame_id="camera")),
    Case("empty_frame", TOPIC_BASE, "wrong_frame", FALLBACK, lambda w: w.base_state(frame_id="")),
    Case("nan_position", TOPIC_BASE, "non_finite", FALLBACK, lambda w: w.base_state(b=math.nan)),
    Case("inf_velocity", TOPIC_BASE, "non_finite", FALLBACK, lambda w: w.base_state(b_dot=-math.inf)),
    Case("huge_position", TOPIC_BASE, "huge_values", FALLBACK, lambda w: w.base_state(b=1e3)),
    Case("future_stamp", TOPIC_BASE, "future_stamp", FALLBACK, lambda w: w.base_state(), "future"),
    Case("stamp_backwards", TOPIC_BASE, "stamp_backwards", FALLBACK, lambda w: w.base_state(), "backwards"),
    Case("duplicate", TOPIC_BASE, "duplicate", FALLBACK, lambda w: w.base_state(), "duplicate"),
    Case("truncated", TOPIC_BASE, "malformed", FALLBACK, lambda w: truncated(w.base_state()), None),
    Case("zero_length", TOPIC_BASE, "malformed", FALLBACK, lambda w: ZERO_LENGTH, None),
]
MOMENTUM_CASES = [
    Case("wrong_frame", TOPIC_MOMENTUM, "wrong_frame", FALLBACK, lambda w: w.momentum(frame_id="camera")),
    Case("nan_momentum", TOPIC_MOMENTUM, "non_finite", FALLBACK, lambda w: w.momentum(p=math.nan)),
    Case("inf_p_ddot", TOPIC_MOMENTUM, "non_finite", FALLBACK, lambda w: w.momentum(p_ddot=math.inf)),
    Case("huge_p_dot", TOPIC_MOMENTUM, "huge_values", FALLBACK, lambda w: w.momentum(p_dot=1e8)),
    Case("future_stamp", TOPIC_MOMENTUM, "future_stamp", FALLBACK, lambda w: w.momentum(), "future"),
    Case("stamp_backwards", TOPIC_MOMENTUM, "stamp_backwards", FALLBACK, lambda w: w.momentum(), "backwards"),
    Case("duplicate", TOPIC_MOMENTUM, "duplicate", FALLBACK, lambda w: w.momentum(), "duplicate"),
    Case("truncated", TOPIC_MOMENTUM, "malformed", FALLBACK, lambda w: truncated(w.momentum()), None),
    Case("zero_length", TOPIC_MOMENTUM, "malformed", FALLBACK, lambda w: ZERO_LENGTH, None),
]
CASES = JOINT_CASES + BASE_CASES + MOMENTUM_CASES
#: under use_sim_time: every CLOCK_BAD_EVERY-th /clock malformed (the clock still advances), and a
#: joint state ahead of the simulated clock
CLOCK_BAD_EVERY = 4
#: while the newest /clock is malformed the controller's time stands at the last good one: after a stall
#: data stamped later than that by more than max_future_s is refused too (the safe side)
CLOCK_CONSEQUENCES = tuple(f"fault {topic} future_stamp" for topic in (TOPIC_JOINTS, TOPIC_BASE, TOPIC_MOMENTUM))
SIM_CASES = [
    Case("clock_truncated", TOPIC_CLOCK, "malformed", RUN, lambda w: truncated(w.clock()), None,
         consequences=CLOCK_CONSEQUENCES),
    Case("clock_zero_length", TOPIC_CLOCK, "malformed", RUN, lambda w: ZERO_LENGTH, None,
         consequences=CLOCK_CONSEQUENCES),
    Case("future_stamp_sim_time", TOPIC_JOINTS, "future_stamp", SAFE, _joints(), "future"),
]


# ---------------------------------------------------------------------------- references


def expected_core() -> ControllerCore:
    """ControllerCore with the node's gains and no rate limit: the torque each mode settles on."""
    robot = RobotModel(MODEL)
    gains = flatten(yaml.safe_load((config_dir() / "gains_table2.yaml").read_text())["controller"]["ros__parameters"])
    gains.update({"law": LAW, "task.q_desired_rad": Q_TASK, "safety.max_effort_rate_nm_per_s": 1e12})
    return ControllerCore(robot, LinearStiffness(2260.0, 1), gains)


def reference_torques(b: float) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """Torque of each mode for an arm held still at q, the base estimate at b (first cycle of a fresh core)."""
    def base(health: str) -> BaseInput:
        return BaseInput(np.array([b]), np.array([B_DOT]), np.array([P]), np.array([P_DOT]), np.array([P_DDOT]),
                         health)

    return {
        RUN: lambda q: expected_core().step(0.0, q, np.zeros(7), base("ok")),
        FALLBACK: lambda q: expected_core().step(0.0, q, np.zeros(7), base("lost")),
        SAFE: lambda q: expected_core().step(0.0, q, np.zeros(7), base("ok"), joint_age_s=math.inf),
    }


# ---------------------------------------------------------------------------- harness


@dataclass
class Commands:
    """Commands received: publication sequence number, source (publish) wall time, torques."""

    seq: list[int] = field(default_factory=list)
    sent_s: list[float] = field(default_factory=list)
    tau: list[np.ndarray] = field(default_factory=list)

    def take_from(self, subscription) -> None:
        """Append every command waiting on the subscription (taken raw, with its publication info)."""
        while (taken := subscription.handle.take_message(Float64MultiArray, True)) is not None:
            raw, info = taken
            self.seq.append(info["publication_sequence_number"])
            self.sent_s.append(info["source_timestamp"] * 1e-9)
            self.tau.append(read_float64_array(raw).copy())

    def since(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.seq[index:], dtype=np.int64), np.array(self.sent_s[index:]),
                np.array(self.tau[index:]).reshape(-1, 7))


def rate_steps(seq: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For consecutive commands of one publisher: cycles between them and the largest torque change.

    A sequence number that does not grow marks a new publisher (a restarted controller): no pair there.
    """
    if len(seq) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    cycles = np.diff(seq)
    change = np.abs(np.diff(tau, axis=0)).max(axis=1)
    keep = cycles > 0
    return cycles[keep], change[keep]


def check_commands(seq: np.ndarray, tau: np.ndarray, limits: np.ndarray, max_step: float = MAX_STEP_NM) -> float:
    """Assert the safety properties of every command; the largest change per cycle observed (N m)."""
    assert len(tau), "no command received"
    assert np.all(np.isfinite(tau)), "a non-finite torque was published"
    assert np.all(np.abs(tau) <= limits * (1 + 1e-12)), f"beyond the limits: {np.abs(tau).max(axis=0)} > {limits}"
    cycles, change = rate_steps(seq, tau)
    excess = change - cycles * max_step
    assert np.all(excess <= 1e-9), (f"torque step beyond the rate limit: {change[excess.argmax()]:.6f} N m over "
                                    f"{cycles[excess.argmax()]} cycles (limit {max_step:.6f} N m per cycle)")
    single = change[cycles == 1]
    return float(single.max()) if single.size else 0.0


MODES = ("safe", "hold", "fallback", "run")
#: cycles a /diagnostics read of the mode counters may be off by (the control loop runs on while it reads them)
READ_SKEW_CYCLES = 30


def cycle_windows(statuses: list[dict[str, str]]) -> list[tuple[int, int, frozenset[str]]]:
    """(first, last publication sequence number, modes) of the commands between consecutive control-loop statuses.

    The controller counts every cycle in ``cycles_in_<mode>`` and publishes exactly one command per cycle, so
    the sum of the counters is the sequence number of the last command sent before the status: the commands
    in between were computed in the modes whose counters grew -- what the controller says, not what a loaded
    harness could infer from when it got to them.
    """
    windows = []
    for before, after in itertools.pairwise(statuses):
        counts_before = [int(before[f"cycles_in_{m}"]) for m in MODES]
        counts_after = [int(after[f"cycles_in_{m}"]) for m in MODES]
        grew = frozenset(m for m, a, b in zip(MODES, counts_before, counts_after, strict=True) if b > a)
        if grew:
            windows.append((sum(counts_before) + 1, sum(counts_after), grew))
    return windows


def in_mode(windows: list[tuple[int, int, frozenset[str]]], seq: np.ndarray, mode: str,
            settle_cycles: int) -> np.ndarray:
    """Which commands (by sequence number) the controller computed in ``mode`` alone, settled.

    Only runs of consecutive windows in which no other mode's counter grew count, from settle_cycles after
    the run's first cycle (the rate-limited ramp from the mode before, plus the counters' read skew) to
    READ_SKEW_CYCLES before its last.
    """
    keep = np.zeros(len(seq), dtype=bool)
    start = None
    for index, (first, last, grew) in enumerate(windows):
        if grew != {mode}:
            start = None
            continue
        if start is None:
            start = first
        ends_run = index + 1 == len(windows) or windows[index + 1][2] != {mode}
        top = last - READ_SKEW_CYCLES if ends_run else last
        keep |= (seq >= max(first, start + settle_cycles)) & (seq <= top)
    return keep


def ramp_cycles(*torques: np.ndarray) -> int:
    """Cycles the rate limit needs between the most different of these torques, plus the read skew."""
    largest = max(float(np.abs(a - b).max()) for a in torques for b in torques)
    return math.ceil(largest / MAX_STEP_NM) + READ_SKEW_CYCLES


class Harness:
    """The robot and the estimator for the controller: good messages by default, a case's bad ones on demand."""

    def __init__(self, context, wire: Wire, sim_start_s: float | None = None):
        import rclpy

        self.node = rclpy.create_node("bad_input_harness", context=context, enable_rosout=False,
                                      start_parameter_services=False)
        self.wire = wire
        self.pubs = {topic: self.node.create_publisher(kind, topic, QOS_HIGH_RATE) for topic, kind in (
            (TOPIC_JOINTS, JointState), (TOPIC_BASE, Odometry), (TOPIC_MOMENTUM, Odometry), (TOPIC_CLOCK, Clock))}
        self.sub_commands = self.node.create_subscription(Float64MultiArray, TOPIC_COMMANDS, lambda _m: None,
                                                          QOS_DEEP, raw=True)
        self.sub_diagnostics = self.node.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, lambda _m: None,
                                                             QOS_RELIABLE)
        self.sim = sim_start_s is not None
        self._sim_offset = (sim_start_s - time.monotonic()) if self.sim else 0.0
        self.good = {TOPIC_JOINTS: wire.joint_state(), TOPIC_BASE: wire.base_state(), TOPIC_MOMENTUM: wire.momentum(),
                     TOPIC_CLOCK: wire.clock()}
        self.last_good: dict[str, float] = {}
        self.commands = Commands()
        self.diagnostics: list[tuple[float, dict[str, str]]] = []
        self.ticks = 0

    def now(self) -> float:
        """The controller's clock: the system clock, or the simulated one this harness publishes."""
        return self._sim_offset + time.monotonic() if self.sim else time.time()

    def run(self, duration_s: float, bad: dict[str, Callable[[float], bytes | None]] | None = None) -> None:
        """Publish for duration_s at 3 kHz (joints, clock) and 1 kHz (base, momentum); ``bad`` replaces topics."""
        bad = bad or {}
        for _ in paced_ticks(TICK_S, duration_s):
            now = self.now()
            topics = [TOPIC_JOINTS, *((TOPIC_CLOCK,) if self.sim else ())]
            if self.ticks % BASE_EVERY == 0:
                topics += [TOPIC_BASE, TOPIC_MOMENTUM]
            for topic in sorted(topics, key=lambda t: t != TOPIC_CLOCK):  # the clock first
                raw = bad[topic](now) if topic in bad else None
                if raw is None:
                    raw = patch_stamp(self.good[topic], now)
                    self.last_good[topic] = now
                self.pubs[topic].publish(raw)
            self.collect()
            self.ticks += 1

    def collect(self) -> None:
        self.commands.take_from(self.sub_commands)
        while (taken := self.sub_diagnostics.handle.take_message(DiagnosticArray, False)) is not None:
            msg = taken[0]
            for st in msg.status:
                if st.name.endswith("control loop"):
                    stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                    self.diagnostics.append((stamp, {kv.key: kv.value for kv in st.values}))

    def settle(self, target: np.ndarray, timeout_s: float = 10.0, count: int = 30) -> bool:
        """Send good input until the last ``count`` commands equal target; whether they did in time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.run(0.02)
            recent = self.commands.tau[-count:]
            if len(recent) == count and all(np.abs(t - target).max() <= ATOL_NM for t in recent):
                return True
        return False

    def diagnostics_after(self, t_s: float, timeout_s: float = 10.0) -> dict[str, str]:
        """Send good input until a /diagnostics status stamped after t_s (controller clock) arrives; it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for stamp, values in self.diagnostics:
                if stamp > t_s:
                    return values
            self.run(0.01)
        raise AssertionError(f"no /diagnostics stamped after {t_s:.3f} within {timeout_s} s")


def bad_producer(h: Harness, case: Case, counter: list[int]) -> Callable[[float], bytes]:
    """What the harness publishes on the case's topic instead of the good message, per tick."""
    raw = case.message(h.wire)
    start = h.now()
    last_good = h.last_good.get(case.topic, start)
    rule = case.stamp
    if case.topic == TOPIC_CLOCK:
        def clock(now: float) -> bytes | None:
            # only every CLOCK_BAD_EVERY-th clock is bad: the good ones keep the simulated clock running
            if h.ticks % CLOCK_BAD_EVERY:
                return None
            counter[0] += 1
            return raw
        return clock

    def produce(now: float) -> bytes:
        counter[0] += 1
        if rule is None:
            return raw
        stamp = {"now": now, "future": now + 1.0, "backwards": last_good - 1e-3 - (now - start),
                 "duplicate": last_good}[rule]
        return patch_stamp(raw, stamp)
    return produce


# ---------------------------------------------------------------------------- log


LOG_LINE = re.compile(r"^\[(?P<level>\w+)\] \[(?P<t>[0-9.]+)\] \[controller\]: (?P<text>.*)$", re.MULTILINE)


def fault_lines(log: str, topic: str, kind: str) -> np.ndarray:
    """Wall times of the controller's log lines reporting this fault on this topic."""
    text = f"{topic}: refused input ({kind})"
    return np.array([float(m["t"]) for m in LOG_LINE.finditer(log) if m["text"].startswith(text)])


def fault_counts(diag: dict[str, str]) -> dict[str, int]:
    return {key: int(value) for key, value in diag.items() if key.startswith("fault ")}


# ---------------------------------------------------------------------------- the running controller


@dataclass
class Running:
    """A controller process, its harness and what the rows learnt (for the summary)."""

    harness: Harness
    proc: object
    log_path: Path
    limits: np.ndarray
    torque: dict[str, Callable[[np.ndarray], np.ndarray]]
    results: dict[str, dict] = field(default_factory=dict)


def _controller_args(tmp: Path, sim_time: bool) -> list[str]:
    params = tmp / "controller.yaml"
    params.write_text(f"""
controller:
  ros__parameters:
    law: {LAW}
    model_file: {MODEL}
    rate_hz: {RATE_HZ}
    use_sim_time: {str(sim_time).lower()}
    diagnostics_period_s: {DIAGNOSTICS_PERIOD_S}
    enable:
      mode: always
    safety:
      joint_state_timeout_s: {JOINT_TIMEOUT_S}
      base_state_timeout_s: {BASE_TIMEOUT_S}
      max_effort_rate_nm_per_s: {MAX_RATE_NM_PER_S}
    task:
      q_desired_rad: {Q_TASK.tolist()}
""")
    return ["--ros-args", "--params-file", str(config_dir() / "gains_table2.yaml"), "--params-file", str(params)]


@contextlib.contextmanager
def running_controller(tmp: Path, sim_time: bool) -> Iterator[Running]:
    """A controller process running PA on the harness's good input."""
    domain = fresh_domain_id()
    robot = RobotModel(MODEL)
    b = float(LinearStiffness(2260.0, 1).rest_point(robot.weight_on_base())[0]) - 0.02
    log_path = tmp / "controller.log"
    with node_process("controller", _controller_args(tmp, sim_time), domain, log_path) as proc, \
            ros_context(domain) as context:
        harness = Harness(context, Wire(robot, b), sim_start_s=1000.0 if sim_time else None)
        running = Running(harness, proc, log_path, mujoco_effort_limits(MODEL), reference_torques(b))
        deadline = time.monotonic() + 30
        while not harness.commands.tau and time.monotonic() < deadline:
            harness.run(0.1)
            assert proc.poll() is None, log_path.read_text()
        assert harness.commands.tau, "the controller published nothing"
        assert harness.settle(running.torque[RUN](Q_HELD)), "the controller does not run PA on the good input"
        try:
            yield running
        finally:
            harness.node.destroy_node()


def run_case(r: Running, case: Case) -> None:
    """One row: good input, WINDOW_S of the bad kind, good input again; every check of the module doc."""
    h = r.harness
    run_torque = r.torque[RUN](Q_HELD)
    assert h.settle(run_torque), f"not running {LAW} on the good input before the row"
    before = h.diagnostics_after(h.now())
    first, first_status = len(h.commands.seq), len(h.diagnostics)
    sent = [0]
    wall_start = time.time()
    bad = {case.topic: bad_producer(h, case, sent)}
    target = r.torque[case.mode](np.array(case.q) if case.q is not None else Q_HELD)
    settle_cycles = ramp_cycles(target, *(r.torque[m](Q_HELD) for m in (SAFE, FALLBACK, RUN)))

    def judged(until: float = math.inf) -> np.ndarray:
        """The commands sent from wall_start to until that the controller computed in the case's mode alone."""
        seq, sent_s, tau = h.commands.since(first)
        windows = cycle_windows([values for _, values in h.diagnostics[max(first_status - 1, 0):]])
        # settled since the bad input started too (a valid one, reordered, changes the torque within a mode)
        during = sent_s >= wall_start + SETTLED_AFTER_S
        return tau[in_mode(windows, seq, case.mode, settle_cycles) & during & (sent_s < until)]

    h.run(WINDOW_S, bad=bad)
    # a starved harness or controller may spend part of the window in another mode (a late joint state is
    # rightly the safe mode): go on sending the bad input until the controller reports the case's mode
    # long enough to judge its torque (generous deadline)
    deadline = time.monotonic() + 20.0
    while len(judged()) < 30 and time.monotonic() < deadline:
        h.run(0.05, bad=bad)
    wall_end, t_end = time.time(), h.now()
    h.diagnostics_after(t_end)  # the status that closes the last window of the bad input
    recovered = h.settle(run_torque)
    recovered_s = time.time() - wall_end
    after = h.diagnostics_after(max(t_end, h.now()))
    time.sleep(0.05)  # the log line of the last fault reaches the file
    log = r.log_path.read_text()
    assert r.proc.poll() is None, f"the controller died:\n{log[-3000:]}"
    assert "Traceback" not in log, log[-3000:]

    seq, _, tau = h.commands.since(first)
    largest_step = check_commands(seq, tau, r.limits)
    # by what the controller reports per cycle: while the bad input flowed, every command of the case's mode
    # (past the rate-limited ramp into it) is that mode's torque
    settled = judged(wall_end)
    assert len(settled) > 0, "no command of the case's mode while the bad input flowed"
    error = np.abs(settled - target).max()
    assert error <= ATOL_NM, (f"not the torque of the {case.mode} mode while {case.id} arrived on {case.topic}: "
                              f"off by {error:.3g} N m")
    assert recovered, f"the torque did not return to {LAW}'s within 10 s after the bad input stopped"

    counts_before, counts_after = fault_counts(before), fault_counts(after)
    grown = {key: counts_after[key] - counts_before.get(key, 0) for key in counts_after
             if counts_after[key] != counts_before.get(key, 0)}
    key = f"fault {case.topic} {case.fault}"
    if case.fault is None:
        assert grown == {}, f"{case.id} is valid input, yet faults were counted: {grown}"
    else:
        assert key in grown and set(grown) <= {key, *case.consequences}, f"expected {key} to grow, got {grown}"
        assert 1 <= grown[key] <= sent[0], (grown[key], sent[0])
        lines = fault_lines(log, case.topic, case.fault)
        in_window = lines[(lines >= wall_start) & (lines <= wall_end + 0.5)]
        covering = lines[(lines >= wall_start - THROTTLE_S - 0.05) & (lines <= wall_end + 0.5)]
        # one line per throttle period (the window is longer than WINDOW_S where the controller was slow to judge)
        most = 1 + math.floor((wall_end - wall_start) / THROTTLE_S)
        assert len(in_window) <= most and len(covering) >= 1, (case.id, lines - wall_start)
        assert np.all(np.diff(lines) >= THROTTLE_S - 0.01), f"log lines closer than {THROTTLE_S} s: {np.diff(lines)}"
    mode_cycles = {m: int(after[f"cycles_in_{m}"]) - int(before[f"cycles_in_{m}"]) for m in (SAFE, FALLBACK, RUN)}
    if case.mode != RUN:
        assert mode_cycles[case.mode] > 0, mode_cycles
    r.results[f"{case.topic} {case.id}"] = {
        "sent": sent[0], "counted": grown.get(key, 0) if case.fault else 0, "largest_step": largest_step,
        "cycles": mode_cycles, "recovered_s": recovered_s}


def test_bad_input_under_simulation_time(tmp_path):
    """The SIM_CASES rows on a controller under use_sim_time (first: no other controller is running then)."""
    with running_controller(tmp_path, sim_time=True) as r:
        for case in SIM_CASES:
            run_case(r, case)
            res = r.results[f"{case.topic} {case.id}"]
            print(f"\nsim time {case.topic} {case.id}: sent {res['sent']}, counted {res['counted']}, "
                  f"cycles {res['cycles']}")


@pytest.fixture(scope="module")
def wall_clock(tmp_path_factory):
    with running_controller(tmp_path_factory.mktemp("bad_input_wall"), sim_time=False) as running:
        yield running


@pytest.mark.parametrize("case", CASES, ids=[f"{c.topic.rsplit('/', 1)[-1]}-{c.id}" for c in CASES])
def test_bad_input_on_a_topic_is_refused_counted_logged_and_survived(wall_clock, case):
    run_case(wall_clock, case)


def test_summary_of_the_wall_clock_rows(wall_clock):
    """Every command of the whole run, and the log, once more; print the figures."""
    r = wall_clock
    seq, _, tau = r.harness.commands.since(0)
    largest = check_commands(seq, tau, r.limits)
    log = r.log_path.read_text()
    assert "Traceback" not in log and r.proc.poll() is None
    for case in CASES:
        if case.fault is not None:
            lines = fault_lines(log, case.topic, case.fault)
            assert len(lines) >= 1 and np.all(np.diff(lines) >= THROTTLE_S - 0.01), (case.topic, case.fault)
    print(f"\n{len(tau)} commands checked; largest change in one cycle {largest:.4f} N m "
          f"(limit {MAX_STEP_NM:.4f})")
    for name, res in r.results.items():
        print(f"  {name}: sent {res['sent']}, counted {res['counted']}, cycles {res['cycles']}, "
              f"largest step {res['largest_step']:.4f} N m, back to {LAW} in {1e3 * res['recovered_s']:.0f} ms")


