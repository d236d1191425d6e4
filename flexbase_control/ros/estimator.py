# SPDX-License-Identifier: BSD-3-Clause
"""The estimator node: the base state and momentum from the camera marker and the joint states.

``ros2 run flexbase_control estimator --ros-args --params-file config/scenario_release.yaml``

Subscribes ``/base_marker/pose`` (geometry_msgs/PoseStamped, the camera marker on the base)
and ``/joint_states`` (sensor_msgs/JointState); publishes, with the same stamp,

- ``/flexbase/base_state`` (nav_msgs/Odometry): pose.position = S b (m), twist.linear = S b-dot
  (m/s), pose.covariance position block S cov_b S^T, twist.covariance linear block
  S cov_b-dot S^T, child_frame_id ``base``;
- ``/flexbase/momentum`` (nav_msgs/Odometry): pose.position = S p (kg m/s), twist.linear = S p-dot
  (N, the estimated total force on the base coordinates), twist.angular = S p-ddot (N/s),
  covariances of p (pose block), p-dot (twist linear block) and p-ddot (twist angular block),
  child_frame_id ``momentum``;

both with header.frame_id = ``base_frame_id`` and header.stamp = the time the estimate refers
to: the node's time when it publishes (the filter predicts to it: latency compensation),
rounded up to a ``query_grid_s`` (0.1 ms) grid counted from the filter's own time, so that the
linear filter reuses its cached discretisations instead of a matrix exponential per query. While
the estimate is ``lost`` or ``uninitialised``, pose.covariance[0] of both messages is -1 (the ROS
convention for "no estimate", which the controller reads as lost); they are still published,
so the controller always sees the estimator's state. /diagnostics (reliable, every
``diagnostics_period_s``) carries the health, the filter, the core's counters, the refused
inputs per topic and fault, the marker-to-publish latency and the cycle cost.

The filter is flexbase_control.core.estimation.BaseEstimator; this node only moves messages in and
out of it. The measurement is b = S^T (marker position - marker_origin), marker_origin the
world position of the base body's origin at b = 0 (from the model unless ``marker_origin_m``
gives it). The arm's CoM (r, r-dot) comes from the joint states through ArmCom.

Publication: once per wake-up of the loop in which at least one marker message reached the
filter, whatever the filter made of it (accepted, gated as an outlier, late or duplicate):
one message per marker at the camera's rate while the node keeps up; markers that queued
while it was held up (up to 50, best effort) are all filtered at their own stamps and
published for once. Markers refused by the checks below publish nothing. When no marker
reaches the filter for ``idle_publish_period_s`` the prediction is published anyway, so a gap
shows as ``degraded`` and then ``lost``. A stamp is never published twice, compared as the wire
carries it (whole nanoseconds): the controller refuses repeated stamps. Where a wake-up's answer to
markers would repeat the last stamp (two wake-ups at one clock reading, as when a simulation runs
behind its schedule), it goes out one ``query_grid_s`` after it instead.

Threads and cost. A loop thread waits on the marker subscription of a hidden I/O node (no
executor spins it) and takes, per marker, only the newest joint state and /clock: 3 kHz joint
states cost nothing between markers (taking and converting each would cost about as much as
the filter), and the filter interpolates the arm's CoM between the samples it is given. The
markers and joint states are taken as bytes and read by wire.PoseStampedInput and
wire.JointStateInput (rclpy's message objects cost 16 us per marker here, the bytes 2 us); bytes
that are no such message are refused as ``malformed``. The
two estimates are published as pre-serialised messages patched in place (OdometryWire). The
node's own executor serves parameters and the diagnostics timer (on the steady clock, so a
paused or restarted simulation does not stop it); under ``use_sim_time`` rclpy's own /clock
subscription of that node is removed (the loop reads /clock) and use_sim_time cannot change
while running. OpenBLAS is limited to one thread unless the environment says otherwise. The loop
thread can be pinned (``loop.cpu``) and run at SCHED_FIFO (``loop.realtime_priority``), as the
controller's: on a loaded machine a normal-priority estimator takes several markers per wake-up, and
the controller falls back to CI when its estimate is older than base_state_timeout_s
(docs/performance.md).

Joint states: the arm's joints are taken by name (a robot's broadcaster publishes its other joints
too, sometimes in messages of their own on the same topic): of the joint states waiting, the newest
that names the arm's joints is used, and one naming none of them is skipped without a fault.

Life cycle (a managed node, flexbase_control.ros.lifecycle): *configure* reads and validates the
parameters, loads the model, builds the filter and creates the subscriptions and publishers;
*activate* starts the loop thread, with the filter started afresh; *deactivate* stops it (nothing is
published while inactive; /diagnostics goes on); *cleanup* releases everything. ``autostart``
(default true) configures and activates at start.

Bad input on either topic (NaN or Inf, wrong array lengths, empty messages, some of the arm's joints
missing (a reordered set is reordered by name), a wrong frame_id, huge values, stamps from the
future, going backwards, repeated or older than ``history_s``) is dropped before the filter,
counted per topic and fault on /diagnostics and logged, throttled, naming the topic.

Lockstep (joint states tagged by a lockstep sim bridge, see sim_bridge.node): the answer to a
marker uses the joint state the bridge sent with it (waited for, at most JOINT_TAG_WAIT_S of wall
time): its stamp is "now" and its arm CoM the filter's input, so the answer does not depend on which
messages happened to have arrived. Predictions during a marker gap are not published at wall-clock
wake-ups but when the gap ends, on the grid last published + n ``idle_publish_period_s``.

Time: the system clock, or under ``use_sim_time`` the newest /clock (nothing is processed
before the first). A clock that jumps backwards by more than ``clock_jump_tolerance_s`` (a
restarted simulation) resets the filter and the stamp checks instead of predicting over a
negative interval; it is counted (``clock_resets``) and logged.

Clocks: under ``use_sim_time`` the stamps are the capture times. Under the wall clock the camera
and the robot stamp with clocks of their own: each stamp is checked against its arrival (within
``inputs.max_clock_offset_s``, and for order), each topic's clock offset is measured from arrival
times (core.inputs.ArrivalGuard, shown on /diagnostics; the arrival is when the middleware received
the message, so that a node held up does not measure its own delay as an offset), and with
``inputs.clock_offset: measured`` the filter takes a message at its capture time in this node's
clock, the stamp less the offset (``inputs.marker_latency_s``, the camera's own latency, which
arrivals cannot tell from an offset, added back), so that the latency compensation predicts from
the capture; with ``zero`` the stamps are the capture times (synchronised clocks).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import fields
from typing import Any

import numpy as np
import pinocchio as pin
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.time import Time as RosTime
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from flexbase_control.bag.template import SENTINEL_STAMP, CdrTemplate, TemplateError, sentinels
from flexbase_control.core.coordinates import ArmCom
from flexbase_control.core.estimation import (
    ARM_OUTCOMES,
    HEALTH_DEGRADED,
    HEALTH_LOST,
    HEALTH_OK,
    HEALTH_UNINITIALISED,
    MEASUREMENT_OUTCOMES,
    BaseEstimate,
    BaseEstimator,
    EstimatorConfig,
    EstimatorConfigError,
    EstimatorInputError,
)
from flexbase_control.core.inputs import (
    HUGE_DISTANCE_M,
    ArrivalGuard,
    InputFault,
    JointStateReader,
    StampGuard,
    check_frame,
    check_vector,
)
from flexbase_control.core.model import ModelError, RobotModel
from flexbase_control.core.realtime import tune_thread
from flexbase_control.core.stiffness import StiffnessError, stiffness_from_config
from flexbase_control.ros import schema
from flexbase_control.ros.common import (
    ERROR,
    OK,
    QOS_HIGH_RATE,
    QOS_RELIABLE,
    TOPIC_CLOCK,
    TOPIC_DIAGNOSTICS,
    WARN,
    FaultLog,
    MessageWaiter,
    NodeStartError,
    ParamSpec,
    SequenceGaps,
    WaitingNotice,
    diagnostic_array,
    drop_clock_subscription,
    ignore_message,
    refuse_use_sim_time_changes,
    run_node,
    s_to_stamp,
    stamp_to_s,
    status,
    take_all_raw,
    take_latest,
)
from flexbase_control.ros.lifecycle import ManagedNode, spin_managed
from flexbase_control.ros.wire import (
    TAG_ANY,
    JointStateInput,
    JointStateWire,
    PoseStampedInput,
    WireError,
    parse_lockstep_tag,
    zero_padded,
)
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE, TOPIC_MOMENTUM

#: the markers queue up to history_s at 1 kHz: after a stall each is still used at its own stamp
#: (best effort like every high-rate topic, so any publisher's QoS matches)
QOS_MARKERS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)

#: the joint states waiting between two markers (3 at the contract rates; more where other devices publish too)
QOS_JOINT_STATES = QoSProfile(depth=20, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                              durability=DurabilityPolicy.VOLATILE)
#: lockstep: longest wait (wall time) for the joint state the bridge sent with a marker, s (as the bridge's waits)
JOINT_TAG_WAIT_S = 1.0
_TIME_EPS_S = 1e-9
#: with query_grid_s 0, how far after the last stamp sent a markers' answer goes when it would repeat that stamp, s
_MIN_STAMP_STEP_S = 1e-6
CHILD_FRAME_BASE = "base"
CHILD_FRAME_MOMENTUM = "momentum"
#: diagnostics level of each health
_HEALTH_LEVEL = {HEALTH_OK: OK, HEALTH_DEGRADED: WARN, HEALTH_UNINITIALISED: WARN, HEALTH_LOST: ERROR}
#: fault name and topic of an exception escaping the estimator core (never expected; counted, then reset)
INTERNAL_ERROR = "internal_error"
#: what one wake-up of the loop published
_PUBLISHED_MARKERS, _PUBLISHED_IDLE = "markers", "idle"
#: every parameter: names, types, defaults, units, valid values (flexbase_control/ros/schemas/estimator.yaml);
#: the filter's settings are EstimatorConfig's fields under their own names
SCHEMA = schema.load("estimator")
PARAMETERS: tuple[ParamSpec, ...] = SCHEMA.specs()


def marker_origin_from_model(robot: RobotModel) -> np.ndarray:
    """World position (3,) of the base body's origin at the neutral configuration (b = 0): the marker at rest."""
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, pin.neutral(robot.model))
    return np.array(data.oMf[robot.base_frame_id].translation)


def estimator_config(values: Mapping[str, Any]) -> EstimatorConfig:
    """The EstimatorConfig of the node's parameters (each field under its own name; unset gate_chi2 = None)."""
    return EstimatorConfig.from_mapping({f.name: values.get(f.name) for f in fields(EstimatorConfig)})


def covariance_6x6(S: np.ndarray, upper: np.ndarray | None, lower: np.ndarray | None = None) -> np.ndarray:
    """Row-major 6x6 covariance (36,): S upper S^T in the first 3x3 block, S lower S^T in the second."""
    out = np.zeros((6, 6))
    if upper is not None:
        out[:3, :3] = S @ upper @ S.T
    if lower is not None:
        out[3:, 3:] = S @ lower @ S.T
    return out.reshape(36)


def stamp_parts(t_s: float) -> tuple[int, int]:
    """(sec, nanosec) of the header stamp of t_s >= 0, rounded as common.s_to_stamp does, without its Time message."""
    sec = math.floor(t_s)
    nanosec = round((t_s - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


class WireLayoutError(RuntimeError):
    """The middleware serialises Odometry in a layout OdometryWire does not recognise."""


class OdometryMessage:
    """The plain way to publish what OdometryWire does, where the middleware's layout is not the expected one."""

    def __init__(self, frame_id: str, child_frame_id: str, axes: np.ndarray | None = None):
        self._msg = Odometry()
        self._S = np.eye(3) if axes is None else np.asarray(axes, dtype=float)
        self._msg.header.frame_id = frame_id
        self._msg.child_frame_id = child_frame_id

    def write(self, t_s: float, position: np.ndarray, linear: np.ndarray, angular: np.ndarray | None,
              pose_covariance: np.ndarray, twist_covariance: np.ndarray) -> Odometry:
        """The message stamped t_s with these vectors (3,) and row-major covariances (36,)."""
        msg = self._msg
        msg.header.stamp = s_to_stamp(t_s)
        _set_vector(msg.pose.pose.position, position)
        _set_vector(msg.twist.twist.linear, linear)
        if angular is not None:
            _set_vector(msg.twist.twist.angular, angular)
        msg.pose.covariance = pose_covariance
        msg.twist.covariance = twist_covariance
        return msg

    def write_estimate(self, stamp: tuple[int, int], position: np.ndarray, linear: np.ndarray,
                       angular: np.ndarray | None, pose_cov: np.ndarray | None, twist_cov: np.ndarray | None,
                       twist_cov_lower: np.ndarray | None, no_estimate: bool) -> Odometry:
        """What OdometryWire.write_estimate writes, as a message (see there)."""
        S = self._S
        pose_covariance = covariance_6x6(S, pose_cov)
        if no_estimate:
            pose_covariance[0] = -1.0
        msg = self.write(0.0, S @ position, S @ linear, None if angular is None else S @ angular, pose_covariance,
                         covariance_6x6(S, twist_cov, twist_cov_lower))
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
        return msg


class OdometryWire:
    """An Odometry kept serialised (CDR): the node patches its numbers in place and publishes the bytes.

    rclpy converts a nested Python message field by field on every publish; at 1 kHz and two
    messages per marker that cost as much as the filter. The frame ids are fixed, so every number
    sits at a fixed offset, found once from a template with a distinct value in each field and
    checked by deserialising a written message.
    """

    def __init__(self, frame_id: str, child_frame_id: str, axes: np.ndarray | None = None):
        template = Odometry()
        template.header.frame_id = frame_id
        template.child_frame_id = child_frame_id
        template.header.stamp.sec, template.header.stamp.nanosec = SENTINEL_STAMP
        template.pose.pose.orientation.w = 1.0
        sizes = {"position": 3, "pose_cov": 36, "linear": 3, "angular": 3, "twist_cov": 36}
        _set_vector(template.pose.pose.position, sentinels("position", 3))
        _set_vector(template.twist.twist.linear, sentinels("linear", 3))
        _set_vector(template.twist.twist.angular, sentinels("angular", 3))
        template.pose.covariance = sentinels("pose_cov", 36)
        template.twist.covariance = sentinels("twist_cov", 36)
        # zero padding: rclpy's serialiser leaves whatever memory held there, and every run must send the same bytes
        try:
            layout = CdrTemplate(zero_padded(bytes(serialize_message(template)), template), sizes, what="Odometry",
                                 zero=True)
        except TemplateError as exc:
            raise WireLayoutError(str(exc)) from None
        self._buffer = layout.buffer
        self._stamp = np.frombuffer(self._buffer, dtype="<u4", count=2, offset=layout.stamp_offset)
        self._views = layout.views
        self._check(template)
        # write_estimate: S cov S^T straight into the 3x3 blocks of the covariances, by one product with the
        # precomputed S (x) S (vec(S A S^T) = (S (x) S) vec(A), row-major), instead of building a 6x6 array each
        self._S = np.eye(3) if axes is None else np.asarray(axes, dtype=float)
        self._SS = np.kron(self._S, self._S)
        pose_cov, twist_cov = self._views["pose_cov"].reshape(6, 6), self._views["twist_cov"].reshape(6, 6)
        self._blocks = (pose_cov[:3, :3], twist_cov[:3, :3], twist_cov[3:, 3:])
        self._block_set = [False, False, False]  # whether a block may hold non-zeros (else no need to clear it)

    def write(self, t_s: float, position: np.ndarray, linear: np.ndarray, angular: np.ndarray | None,
              pose_covariance: np.ndarray, twist_covariance: np.ndarray) -> bytes:
        """The serialised message stamped t_s with these vectors (3,) and row-major covariances (36,)."""
        stamp = s_to_stamp(t_s)
        self._stamp[0], self._stamp[1] = stamp.sec, stamp.nanosec
        views = self._views
        views["position"][:] = position
        views["linear"][:] = linear
        if angular is not None:
            views["angular"][:] = angular
        views["pose_cov"][:] = pose_covariance
        views["twist_cov"][:] = twist_covariance
        return bytes(self._buffer)

    def write_estimate(self, stamp: tuple[int, int], position: np.ndarray, linear: np.ndarray,
                       angular: np.ndarray | None, pose_cov: np.ndarray | None, twist_cov: np.ndarray | None,
                       twist_cov_lower: np.ndarray | None, no_estimate: bool) -> bytes:
        """The bytes of write(t_s, S position, S linear, S angular, covariance_6x6(S, pose_cov) (covariance[0] -1
        if no_estimate), covariance_6x6(S, twist_cov, twist_cov_lower)), stamp = stamp_parts(t_s) (computed once
        for both messages), S the axes of this wire; the vectors are (nb,) and the covariances (nb, nb) in base
        coordinates, None: zeros."""
        self._stamp[0], self._stamp[1] = stamp
        S, views = self._S, self._views
        np.matmul(S, position, out=views["position"])
        np.matmul(S, linear, out=views["linear"])
        if angular is not None:
            np.matmul(S, angular, out=views["angular"])
        SS, blocks, block_set = self._SS, self._blocks, self._block_set
        for index, cov in enumerate((pose_cov, twist_cov, twist_cov_lower)):
            if cov is not None:
                blocks[index][:] = (SS @ cov.reshape(-1)).reshape(3, 3)
                block_set[index] = True
            elif block_set[index]:
                blocks[index][:] = 0.0
                block_set[index] = False
        if no_estimate:
            views["pose_cov"][0] = -1.0
            block_set[0] = True
        return bytes(self._buffer)

    def _check(self, template: Odometry) -> None:
        """Write distinct numbers and read them back through rclpy: the offsets must be right."""
        values = np.arange(1.0, 82.0)
        raw = self.write(1234.5, values[:3], values[3:6], values[6:9], values[9:45], values[45:81])
        back = deserialize_message(raw, Odometry)
        ok = (back.header.stamp.sec == 1234 and back.header.stamp.nanosec == 500_000_000
              and back.header.frame_id == template.header.frame_id and back.child_frame_id == template.child_frame_id
              and np.array_equal(_vector(back.pose.pose.position), values[:3])
              and np.array_equal(_vector(back.twist.twist.linear), values[3:6])
              and np.array_equal(_vector(back.twist.twist.angular), values[6:9])
              and np.array_equal(back.pose.covariance, values[9:45])
              and np.array_equal(back.twist.covariance, values[45:81]) and back.pose.pose.orientation.w == 1.0)
        if not ok:
            raise WireLayoutError("Odometry: the serialised layout is not the expected one")
        for view in self._views.values():
            view[:] = 0.0


def _vector(point) -> np.ndarray:
    return np.array([point.x, point.y, point.z])


class _Window:
    """The last ``size`` samples of a quantity, for percentiles on /diagnostics."""

    def __init__(self, size: int = 4096):
        self._values = np.zeros(size)
        self._count = 0

    def add(self, value: float) -> None:
        self._values[self._count % self._values.size] = value
        self._count += 1

    def copy(self) -> _Window:
        """An independent copy (for reading while the original keeps filling)."""
        other = _Window(self._values.size)
        other._values[:] = self._values
        other._count = self._count
        return other

    def percentiles(self, *q: float) -> list[float]:
        """The q-th percentiles of the window (NaN while empty)."""
        filled = self._values[:min(self._count, self._values.size)]
        if not filled.size:
            return [math.nan] * len(q)
        return [float(v) for v in np.percentile(filled, q)]


class EstimatorNode(ManagedNode):
    """rclpy adapter of BaseEstimator, a managed node; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("estimator", **kwargs)
        self.io: Node | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.activations = 0
        self.autostart()

    def configure(self) -> None:
        """Parameters, model, filter and the interfaces; NodeStartError names a problem."""
        values = SCHEMA.declare(self)  # each value checked against its type and range
        self.values = values
        try:
            self.robot = RobotModel.from_parameters(values)  # model_file or robot_description, and robot.*; its
            # errors start with the parameter
            spring = {"type": values["stiffness.type"], "k_n_per_m": values["stiffness.k_n_per_m"]}
            if values["stiffness.type"] == "cubic":
                spring["c_per_m2"] = values["stiffness.c_per_m2"]
            try:
                self.stiffness = stiffness_from_config(spring, self.robot.nb)
            except StiffnessError as exc:
                text = str(exc)
                raise StiffnessError(text if text.startswith("stiffness") else f"stiffness.{text}") from None
            self.config = estimator_config(values)
            self.estimator = BaseEstimator(self.config, nb=self.robot.nb, m_b=self.robot.m_b, m_r=self.robot.m_r,
                                           weight=self.robot.weight_on_base(), stiffness=self.stiffness)
        except (ModelError, StiffnessError, EstimatorConfigError, EstimatorInputError) as exc:
            raise NodeStartError(str(exc)) from None
        self.marker_origin = (marker_origin_from_model(self.robot) if not values["marker_origin_m"]
                              else np.array(values["marker_origin_m"], dtype=float))
        self.base_frame_id = values["base_frame_id"]
        self.marker_frame_id = values["marker_frame_id"]
        self.idle_period_s = float(values["idle_publish_period_s"])
        self.loop_thread_settings = (int(values["loop.cpu"]), int(values["loop.realtime_priority"]))
        self.query_grid_s = float(values["query_grid_s"])
        self.clock_jump_tolerance_s = float(values["clock_jump_tolerance_s"])
        self.S = self.robot.base_axes
        self._S_T = self.S.T
        self.use_sim_time = bool(self.get_parameter("use_sim_time").value)

        self.arm_com = ArmCom(self.robot)
        self.reader = JointStateReader(self.robot.arm_joint_names)
        self._arm_joints = frozenset(self.robot.arm_joint_names)
        self.marker_stamps = StampGuard(max_future_s=self.config.max_future_s)
        # the controller's allowance for a /clock that reaches the node after the joint state it dates (DDS keeps
        # no order between topics), not the filter's max_future_s for markers: a joint state only dates the arm's CoM
        self.joint_stamps = StampGuard()
        # wall clock: the camera and the robot stamp with their own clocks; the stamps are checked against the
        # arrivals and, with inputs.clock_offset measured, turned into capture times in this node's clock
        self.marker_arrivals: ArrivalGuard | None = None
        self.joint_arrivals: ArrivalGuard | None = None
        self.offset_measured = values["inputs.clock_offset"] == "measured"
        if not self.use_sim_time:
            max_offset = float(values["inputs.max_clock_offset_s"])
            latency = float(values.get("inputs.marker_latency_s") or 0.0) if self.offset_measured else 0.0
            if latency >= max_offset:
                raise NodeStartError(f"inputs.marker_latency_s: {latency:g} s must be below "
                                     f"inputs.max_clock_offset_s ({max_offset:g} s)")
            self.marker_arrivals = ArrivalGuard(max_offset, latency_s=latency)
            self.joint_arrivals = ArrivalGuard(max_offset)
        self._steady_s = 0.0  # the monotonic clock when this wake-up took its inputs (wall clock only)
        self.faults = FaultLog(self)
        self._lock = threading.Lock()  # the loop's bookkeeping, read by the diagnostics timer
        self._counts_before_reset = dict.fromkeys(self.estimator.counters, 0)
        self.clock_resets = 0
        self.internal_errors = 0
        self.markers_received = 0
        self.marker_gaps = SequenceGaps()  # markers the reader's queue overwrote while the loop was held up
        self.joint_states_used = 0
        self.published = 0
        self.published_idle = 0
        self.health = HEALTH_UNINITIALISED
        self.health_entries = dict.fromkeys((HEALTH_OK, HEALTH_DEGRADED, HEALTH_LOST), 0)
        self.clock_s: float | None = None
        self._newest_now = -math.inf
        self._forget_published()
        self._last_marker_stamp = -math.inf
        self._last_joint_stamp = -math.inf
        self._last_estimate: BaseEstimate | None = None
        self._joint_seen: JointStateInput | None = None  # the newest joint state taken and not yet used
        self._joint_wire = JointStateWire()
        self.tag_wait_timeouts = 0
        self._waiting_notice = WaitingNotice(self, "no base estimate until it comes")
        self.latency_ms = _Window()
        self.cycle_us = _Window()
        self.filter_us = _Window()
        self._rate_mark = (time.monotonic(), 0, 0)

        # The hot subscriptions live on a node of their own that no executor spins: the loop thread
        # waits on the markers and takes the newest joint state and /clock itself.
        io_overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, False)]
        self.io = rclpy.create_node(f"{self.get_name()}_io", namespace=self.get_namespace(), context=self.context,
                                    start_parameter_services=False, parameter_overrides=io_overrides,
                                    enable_rosout=False)
        self.sub_marker = self.io.create_subscription(PoseStamped, TOPIC_MARKER_POSE, ignore_message, QOS_MARKERS)
        # raw, several deep: the newest of the arm is picked from what waits (another device's may be newer)
        self.sub_joints = self.io.create_subscription(JointState, TOPIC_JOINT_STATES, ignore_message, QOS_JOINT_STATES,
                                                      raw=True)
        self.sub_clock = (self.io.create_subscription(Clock, TOPIC_CLOCK, ignore_message, QOS_HIGH_RATE)
                          if self.use_sim_time else None)
        self._tag_waiter = MessageWaiter(self.sub_joints, self.context, self.sub_marker)
        self.pub_base = self.io.create_publisher(Odometry, TOPIC_BASE_STATE, QOS_HIGH_RATE)
        self.pub_momentum = self.io.create_publisher(Odometry, TOPIC_MOMENTUM, QOS_HIGH_RATE)
        try:
            self.wire_base = OdometryWire(self.base_frame_id, CHILD_FRAME_BASE, self.S)
            self.wire_momentum = OdometryWire(self.base_frame_id, CHILD_FRAME_MOMENTUM, self.S)
        except WireLayoutError as exc:
            self.get_logger().warning(f"{exc}: publishing plain messages (slower)")
            self.wire_base = OdometryMessage(self.base_frame_id, CHILD_FRAME_BASE, self.S)
            self.wire_momentum = OdometryMessage(self.base_frame_id, CHILD_FRAME_MOMENTUM, self.S)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, QOS_RELIABLE)
        if self.use_sim_time:
            drop_clock_subscription(self)
        self.add_on_set_parameters_callback(refuse_use_sim_time_changes)
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics,
                          clock=RosClock(clock_type=ClockType.STEADY_TIME))
        origin = ", ".join(f"{v:.4f}" for v in self.marker_origin)
        self.get_logger().info(
            f"{self.estimator.filter_name} ({self.config.kind}) on {self.robot.source}, nb = {self.robot.nb}, "
            f"marker origin ({origin}) m{' [sim time]' if self.use_sim_time else ''}; publishing "
            f"{TOPIC_BASE_STATE} and {TOPIC_MOMENTUM}")

    def activate(self) -> None:
        """Start filtering: the loop thread, with the filter and the stamp checks started afresh after a pause."""
        if self.activations:
            with self._lock:
                self._reset_filter()
        self.activations += 1
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="estimator-loop", daemon=True)
        self._thread.start()

    def deactivate(self) -> None:
        """Stop filtering: the loop thread ends (nothing is published while inactive)."""
        self._stop_loop()

    def release(self) -> None:
        """Stop the loop and destroy the I/O node (the base class destroys the node's own entities)."""
        self._stop_loop()
        if self.io is not None:
            self.io.destroy_node()
            self.io = None

    def _stop_loop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _take_joint_state(self) -> JointStateInput | None:
        """The newest waiting joint state that names any of the arm's joints (another device's are skipped).

        One naming no joint at all is not another device's but a broken message: the reader counts it, as it
        counts bytes that are no JointState (malformed).
        """
        received: list[float] = []
        taken = take_all_raw(self.sub_joints, JointState, received=received)
        for raw, received_s in zip(reversed(taken), reversed(received), strict=True):
            try:
                msg = JointStateInput(self._joint_wire, raw, received_s)
            except WireError as exc:
                self.faults.report(TOPIC_JOINT_STATES, "malformed", str(exc))
                continue
            if not msg.name or not self._arm_joints.isdisjoint(msg.name):
                return msg
        return None

    def _take_markers(self) -> list[PoseStampedInput]:
        """Every waiting marker, read from its bytes, with when the middleware received it."""
        received: list[float] = []
        taken = take_all_raw(self.sub_marker, PoseStamped, self.marker_gaps, received)
        return [PoseStampedInput(raw, t) for raw, t in zip(taken, received, strict=True)]

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        for warning in tune_thread(*self.loop_thread_settings):
            self.get_logger().warning(warning)
        waiter = MessageWaiter(self.sub_marker, self.context)  # no executor in the 1 kHz path
        next_idle = time.monotonic() + self.idle_period_s
        while not self._stop.is_set() and self.context.ok():
            try:
                waiter.wait(next_idle - time.monotonic())
                markers = self._take_markers()
                woke = time.monotonic()
            except Exception as exc:
                if not self.context.ok() or self._stop.is_set():
                    return  # the context shut down under the wait (SIGINT): nothing left to do
                self.faults.report(TOPIC_MARKER_POSE, "wait_failed", f"{type(exc).__name__}: {exc}")
                time.sleep(self.idle_period_s)
                continue
            start = time.perf_counter()
            with self._lock:
                try:
                    published = self._cycle(markers, idle=woke >= next_idle)
                except Exception as exc:  # a bug must not silence the estimator: count, reset, go on
                    if not self.context.ok() or self._stop.is_set():
                        return  # shutting down: the publishers are gone
                    published = None
                    self._internal_error(exc)
                if published == _PUBLISHED_MARKERS:
                    self.cycle_us.add((time.perf_counter() - start) * 1e6)
            if published is not None or woke >= next_idle:
                next_idle = woke + self.idle_period_s

    def _cycle(self, markers: list[PoseStampedInput], idle: bool) -> str | None:
        """One wake-up: clock, newest joint state, the markers, then publish; what it published (or None)."""
        if not markers and not idle:
            return None
        # the clock is read after the inputs are taken: none of them can be newer than "now"
        taken = self._take_joint_state()
        if taken is not None:
            self._joint_seen = taken  # kept until a marker uses it (lockstep) or used now
        now = self._now_s()
        self._steady_s = time.monotonic()
        if now is None:
            for _ in markers:
                self.faults.report(TOPIC_MARKER_POSE, "no_clock", "no /clock received yet under use_sim_time")
            return None
        joint_msg = None
        if self.use_sim_time and markers and self._joint_seen is None:
            self._wait_for_joint_state(markers)  # the first marker needs the arm's CoM: its joint state is out
        if self.use_sim_time and _bridge_waits(self._joint_seen):
            if not markers:
                # lockstep: predictions go out only where the bridge waits for them (the flush below), so that
                # when a wake-up happens in wall time decides nothing the run records
                return None
            markers, joint_msg = self._tagged_joint_state(markers)
            if joint_msg is not None:
                now = joint_msg.stamp_s  # the step that delivered the markers: now, exactly
                self._joint_seen = None
                self._flush_idle(now)
        if joint_msg is None:
            joint_msg, self._joint_seen = self._joint_seen, None
        if joint_msg is not None:
            # before the gate below: a joint state taken is used, or the next marker would lack its arm CoM
            self._use_joint_state(joint_msg, now)
        if idle and not markers and self.use_sim_time and (
                self._last_marker_stamp == -math.inf or now - self._last_published_stamp < self.idle_period_s):
            # under simulation time "no marker for a while" is simulated time (a bridge may run slower than
            # the wall clock), and before the first marker there is nothing to predict
            return None
        t0 = time.perf_counter()
        used = 0
        newest_stamp = -math.inf
        for msg in markers:
            self.markers_received += 1
            try:
                stamp, b = self._read_marker(msg, now)
                if self.joint_states_used == 0:
                    # b = c - (m_r/m) r: without the arm's CoM r the filter would start off by up to m_r/m |r|
                    raise InputFault("no_joint_state", "no usable /joint_states yet: the arm's CoM is unknown")
            except InputFault as fault:
                self.faults.report(TOPIC_MARKER_POSE, fault.kind, fault.detail)
                continue
            self.estimator.add_measurement(stamp, b, now_s=now)
            used += 1
            newest_stamp = max(newest_stamp, stamp)
        if not used and not idle:
            return None
        query = self._query_time(now)
        if used and stamp_parts(query) <= self._last_published_parts:
            # two wake-ups at one clock reading (a bridge behind its schedule) would otherwise share a stamp on
            # the wire, whole nanoseconds, and the controller refuses the second: the markers' answer then goes
            # out at the next grid point after the last stamp sent instead
            query = self._last_published_stamp + (self.query_grid_s or _MIN_STAMP_STEP_S)
        estimate = self.estimator.estimate(query)
        if used:
            self.filter_us.add((time.perf_counter() - t0) * 1e6)
            self._last_marker_stamp = max(self._last_marker_stamp, newest_stamp)
        if not self._publish(estimate):
            return None
        self._note_health(estimate.health)
        if not used:
            self.published_idle += 1
            return _PUBLISHED_IDLE
        published_at = now if self.use_sim_time else time.time()
        self.latency_ms.add((published_at - newest_stamp) * 1e3)
        return _PUBLISHED_MARKERS

    def _wait_for_joint_state(self, markers: list[PoseStampedInput]) -> None:
        """Simulation time, no joint state yet: wait (bounded) for one, so the first marker is not refused for it."""
        deadline = time.monotonic() + JOINT_TAG_WAIT_S
        while self._joint_seen is None and time.monotonic() < deadline and not self._stop.is_set():
            self._tag_waiter.wait(min(deadline - time.monotonic(), 0.05))
            self._joint_seen = self._take_joint_state()

    def _tagged_joint_state(self, markers: list[PoseStampedInput]
                            ) -> tuple[list[PoseStampedInput], JointStateInput | None]:
        """Lockstep: the markers of this step and the joint state the bridge sent with the newest of them.

        The bridge tags each joint state with the newest marker it published with it (wire.lockstep_tag):
        waiting (bounded, wall time) for that joint state, and for any marker it names that has not been
        taken yet, makes the inputs of this answer the same in every run. None for the joint state: it
        did not come, or the bridge stopped waiting for this node (its tags say TAG_ANY); the caller then
        uses what it has.
        """
        newest = max(m.stamp_ns for m in markers)
        deadline = time.monotonic() + JOINT_TAG_WAIT_S
        while not self._stop.is_set():
            latest = self._joint_seen
            tag = parse_lockstep_tag(latest.frame_id) if latest is not None else None
            if tag is None or tag[0] == TAG_ANY:
                return markers, None
            if tag[1] == newest:
                return markers, latest
            if tag[1] > newest:  # a marker sent with it is still on its way
                more = self._take_markers()
                if more:
                    markers = markers + more
                    newest = max(newest, *(m.stamp_ns for m in more))
                    continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self._tag_waiter.wait(min(remaining, 0.05))
            taken = self._take_joint_state()
            if taken is not None:
                self._joint_seen = taken
        self.tag_wait_timeouts += 1
        self.get_logger().warning(f"lockstep: the joint state sent with the marker stamped {newest * 1e-9:.6f} s did "
                                  f"not come within {JOINT_TAG_WAIT_S:g} s [{self.tag_wait_timeouts} so far]",
                                  throttle_duration_sec=2.0)
        return markers, None

    def _flush_idle(self, now: float) -> None:
        """Lockstep: the predictions of a marker gap, on the grid last published + n idle_publish_period_s before now.

        Published when the gap ends (the next marker), in stamp order before its answer: the same
        messages in every run, and a gap still shows as degraded and then lost in the record.
        """
        if self._last_marker_stamp == -math.inf:
            return
        while self._last_published_stamp + self.idle_period_s < now - _TIME_EPS_S:
            estimate = self.estimator.estimate(self._last_published_stamp + self.idle_period_s)
            if not self._publish(estimate):
                return
            self._note_health(estimate.health)
            self.published_idle += 1

    def _query_time(self, now: float) -> float:
        """now, rounded up to the query grid counted from the filter's time.

        The linear filter caches its discretisation per step length; predictions to arbitrary
        instants would miss that cache every time (a matrix exponential each, half the cost).
        """
        anchor = self.estimator.filter_time_s
        if anchor is None or self.query_grid_s == 0 or now <= anchor:
            return now
        return anchor + math.ceil((now - anchor) / self.query_grid_s - 1e-9) * self.query_grid_s

    def _now_s(self) -> float | None:
        """The node's time (newest /clock under use_sim_time, None before the first); resets on a jump back."""
        if self.sub_clock is not None:
            taken = take_latest(self.sub_clock, Clock)
            if taken is not None:
                self.clock_s = stamp_to_s(taken.clock)
            now = self.clock_s
            if now is None:
                return None
        else:
            now = time.time()
        if now < self._newest_now - self.clock_jump_tolerance_s:
            self._reset_for_clock_jump(now)
        self._newest_now = max(self._newest_now, now)
        return now

    def _reset_for_clock_jump(self, now: float) -> None:
        self.get_logger().warning(f"the clock jumped back from {self._newest_now:.6f} s to {now:.6f} s: "
                                  "filter and stamp checks reset")
        self._reset_filter()
        self.clock_resets += 1
        self._newest_now = now

    def _reset_filter(self) -> None:
        for key, count in self.estimator.counters.items():
            self._counts_before_reset[key] = self._counts_before_reset.get(key, 0) + count
        self.estimator.reset()
        self.marker_stamps.reset()
        self.joint_stamps.reset()
        for guard in (self.marker_arrivals, self.joint_arrivals):
            if guard is not None:
                guard.reset()
        self._forget_published()
        self._last_marker_stamp = -math.inf
        self._last_joint_stamp = -math.inf
        self._last_estimate = None

    def _internal_error(self, exc: Exception) -> None:
        self.internal_errors += 1
        self.faults.report("estimator", INTERNAL_ERROR, f"{type(exc).__name__}: {exc} (filter reset)")
        self._reset_filter()

    # ------------------------------------------------------------------ inputs
    def _check_age(self, stamp: float, now: float) -> None:
        if stamp < now - self.config.history_s:
            raise InputFault("stale_stamp", f"stamp {stamp:.6f} s is {now - stamp:.6f} s old "
                             f"(more than history_s = {self.config.history_s} s)")

    def _read_marker(self, msg: PoseStampedInput, now: float) -> tuple[float, np.ndarray]:
        """(stamp, b) of one marker message, or InputFault."""
        if msg.error:
            raise InputFault("malformed", msg.error)
        check_frame(msg.frame_id, self.marker_frame_id)
        x, y, z = msg.position
        ox, oy, oz, ow = msg.orientation
        isfinite = math.isfinite
        # the usual marker checked with plain floats (numpy's per-call overhead was most of this function);
        # anything else goes through check_vector, which raises the fault with its usual detail
        if isfinite(x) and isfinite(y) and isfinite(z) and max(abs(x), abs(y), abs(z)) <= HUGE_DISTANCE_M:
            position = np.array((x, y, z))
        else:
            position = check_vector((x, y, z), HUGE_DISTANCE_M, "the marker position")
        if not (isfinite(ox) and isfinite(oy) and isfinite(oz) and isfinite(ow)):
            raise InputFault("non_finite", "NaN or Inf in the marker orientation")
        stamp = self._checked_time(msg.stamp_s, now, self.marker_stamps, self.marker_arrivals, msg.received_s)
        return stamp, self._S_T @ (position - self.marker_origin)

    def _checked_time(self, stamp: float, now: float, guard: StampGuard, arrivals: ArrivalGuard | None,
                      received_s: float = math.nan) -> float:
        """The time of a message stamped ``stamp`` in the filter's clock, its stamp checked (InputFault).

        Simulation time: the stamp, checked against now (the guard, last: it remembers what it accepts).
        Wall clock: checked against its arrival (when the middleware received it, ``received_s``, else
        now: ArrivalGuard.check_taken), then the capture time in this node's clock (the stamp with
        inputs.clock_offset zero), which must lie within history_s of now.
        """
        if arrivals is None:
            self._check_age(stamp, now)
            guard.check(stamp, now)
            return stamp
        local = arrivals.check_taken(stamp, now, self._steady_s, received_s)
        if not self.offset_measured:
            local = stamp
        self._check_age(local, now)
        return local

    def _use_joint_state(self, msg: JointStateInput, now: float) -> None:
        try:
            read = self.reader.read(msg.name, msg.position, msg.velocity)
            if read is None:
                return  # another device's joints only
            q_m, dq_m = read
            stamp = self._checked_time(msg.stamp_s, now, self.joint_stamps, self.joint_arrivals, msg.received_s)
        except InputFault as fault:
            self.faults.report(TOPIC_JOINT_STATES, fault.kind, fault.detail)
            return
        r, r_dot = self.arm_com(q_m, dq_m)
        self.estimator.set_arm_com(stamp, r, r_dot)
        self.joint_states_used += 1
        self._last_joint_stamp = stamp

    # ------------------------------------------------------------------ outputs
    def _publish(self, est: BaseEstimate) -> bool:
        """Both estimates at est.t_s; False (nothing sent) when that stamp, as the wire carries it (whole
        nanoseconds), is not newer than the last sent."""
        stamp = stamp_parts(est.t_s)  # one stamp for both messages
        if stamp <= self._last_published_parts:
            return False
        known = est.health != HEALTH_UNINITIALISED
        # an uninitialised estimate has infinite variances: send none rather than Inf; lost or uninitialised is
        # ROS's "no estimate", pose covariance[0] = -1
        no_estimate = est.health in (HEALTH_LOST, HEALTH_UNINITIALISED)
        # momentum first: a lockstep bridge goes on when it sees the base state, and the controller's answer
        # to the next joint state must find this step's momentum already sent
        self.pub_momentum.publish(self.wire_momentum.write_estimate(
            stamp, est.p, est.p_dot, est.p_ddot, est.cov_p if known else None,
            est.cov_p_dot if known else None, est.cov_p_ddot if known else None, no_estimate))
        self.pub_base.publish(self.wire_base.write_estimate(
            stamp, est.b, est.b_dot, None, est.cov_b if known else None, est.cov_b_dot if known else None, None,
            no_estimate))
        self._last_published_stamp = est.t_s
        self._last_published_parts = stamp
        self._last_estimate = est
        self.published += 1
        return True

    def _forget_published(self) -> None:
        """No stamp sent yet: the next estimate goes out whatever its stamp."""
        self._last_published_stamp = -math.inf
        self._last_published_parts = (-1, 0)  # (sec, nanosec), before any stamp_parts of a time >= 0

    def _note_health(self, health: str) -> None:
        previous = self.health
        if health == previous:
            return
        self.health = health
        if health in self.health_entries:
            self.health_entries[health] += 1
        logger = self.get_logger()
        if health == HEALTH_LOST:
            logger.warning(f"base estimate LOST: no marker accepted for more than {self.config.lost_timeout_s} s "
                           f"(publishing with pose.covariance[0] = -1)")
        elif previous == HEALTH_LOST or previous == HEALTH_UNINITIALISED:
            logger.info(f"base estimate {health} (was {previous})")

    # ------------------------------------------------------------------ diagnostics
    def waiting_for(self) -> str:
        """The inputs not seen yet while active ('' once filtering): /clock, then the markers and joint states."""
        if self.lifecycle_state != "active":
            return ""
        if self.use_sim_time and self.clock_s is None:
            return TOPIC_CLOCK
        missing = [topic for topic, seen in ((TOPIC_MARKER_POSE, self.markers_received),
                                             (TOPIC_JOINT_STATES, self.joint_states_used)) if not seen]
        return ", ".join(missing)

    def counters(self) -> dict[str, int]:
        """The core's counters since start (kept across filter resets)."""
        return {key: self._counts_before_reset.get(key, 0) + count for key, count in self.estimator.counters.items()}

    def _publish_diagnostics(self) -> None:
        try:
            if self.use_sim_time and math.isfinite(self._newest_now):
                self.get_clock().set_ros_time_override(RosTime(nanoseconds=round(self._newest_now * 1e9)))
            self.pub_diagnostics.publish(diagnostic_array(self, [self._status()]))
        except Exception as exc:  # diagnostics must never take the node down
            self.get_logger().error(f"diagnostics failed: {type(exc).__name__}: {exc}", throttle_duration_sec=10.0)

    def _status(self):
        with self._lock:
            mono = time.monotonic()
            last_mono, last_markers, last_published = self._rate_mark
            elapsed = mono - last_mono
            self._rate_mark = (mono, self.markers_received, self.published)
            counters = self.counters()
            health = self.health
            now = self._newest_now if math.isfinite(self._newest_now) else math.inf
            est = self._last_estimate
            values: dict[str, Any] = {
                "health": health, "lifecycle_state": self.lifecycle_state, "kind": self.config.kind,
                "filter": self.estimator.filter_name, "jump_model": self.config.jump_model,
                "publish_rate_hz": (self.published - last_published) / elapsed if elapsed > 0 else 0.0,
                "marker_rate_hz": (self.markers_received - last_markers) / elapsed if elapsed > 0 else 0.0,
                "markers_received": self.markers_received, "markers_lost": self.marker_gaps.lost,
                "marker_writer_restarts": self.marker_gaps.restarts, "joint_states_used": self.joint_states_used,
                "published": self.published, "published_idle": self.published_idle,
                "last_accepted_age_s": now - (self.estimator.last_accepted_s or -math.inf),
                "joint_state_age_s": now - self._last_joint_stamp,
            }
            windows = (self.latency_ms.copy(), self.cycle_us.copy(), self.filter_us.copy())
            values.update({key: counters[key] for key in MEASUREMENT_OUTCOMES})
            values.update({f"arm_{key}": counters[f"arm_{key}"] for key in ARM_OUTCOMES})
            values.update(reinitialised=counters["reinitialised"], refiltered=counters["refiltered"],
                          clock_resets=self.clock_resets, internal_errors=self.internal_errors,
                          tag_wait_timeouts=self.tag_wait_timeouts,
                          **{f"entered_{h}": n for h, n in self.health_entries.items()},
                          faults_total=self.faults.total(), **self.faults.as_values())
            values.update(self._clock_values())
            if est is not None and est.f_ext is not None:
                values["external_force_n"] = "[" + ", ".join(f"{v:.4g}" for v in self.S @ est.f_ext) + "]"
        # percentiles outside the lock: the loop must not wait for them
        latency, cycle, filt = (w.percentiles(*q) for w, q in zip(windows, ((50, 99, 100), (50, 99), (50, 99)),
                                                                   strict=True))
        values.update(latency_p50_ms=latency[0], latency_p99_ms=latency[1], latency_max_ms=latency[2],
                      cycle_p50_us=cycle[0], cycle_p99_us=cycle[1], update_p50_us=filt[0], update_p99_us=filt[1])
        level = _HEALTH_LEVEL.get(health, ERROR)
        values["waiting_for"] = waiting = self.waiting_for()
        if level == OK and values["joint_state_age_s"] > self.config.lost_timeout_s:
            level = WARN  # without the arm's CoM a moving arm looks like a moving base
        message = (f"{health}: {self.estimator.filter_name} ({self.config.kind}) at "
                   f"{values['publish_rate_hz']:.0f} Hz, {values['faults_total']} refused inputs")
        if values["joint_state_age_s"] > self.config.lost_timeout_s:
            message += ", no recent joint states"
        if waiting:
            self._waiting_notice.note(waiting)
            message = f"waiting for {waiting}: no base estimate yet"
        return status(f"{self.get_name()}: base estimator", level, message, values)


    def _clock_values(self) -> dict[str, Any]:
        """/diagnostics: what the inputs' times come from, and each input's measured clock offset (ms)."""
        if self.marker_arrivals is None:
            return {"input_times_from": "stamps (simulation time)"}
        values: dict[str, Any] = {
            "input_times_from": ("stamps less the measured clock offsets" if self.offset_measured
                                 else "stamps (clocks synchronised)"),
            "max_clock_offset_ms": round(1e3 * self.marker_arrivals.max_offset_s, 3)}
        for topic, guard in ((TOPIC_MARKER_POSE, self.marker_arrivals), (TOPIC_JOINT_STATES, self.joint_arrivals)):
            offset = guard.offset_s
            values[f"clock_offset_ms {topic}"] = "none" if offset is None else round(1e3 * offset, 3)
        return values


def _bridge_waits(joint_state: JointStateInput | None) -> bool:
    """Whether this joint state comes from a lockstep bridge that waits for this node's answers (its tag)."""
    tag = parse_lockstep_tag(joint_state.frame_id) if joint_state is not None else None
    return tag is not None and tag[0] != TAG_ANY


def _set_vector(target, values: np.ndarray) -> None:
    target.x, target.y, target.z = float(values[0]), float(values[1]), float(values[2])


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run flexbase_control estimator``."""
    return run_node(EstimatorNode, args, spin=spin_managed)


if __name__ == "__main__":
    sys.exit(main())
