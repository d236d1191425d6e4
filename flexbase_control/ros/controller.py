# SPDX-License-Identifier: BSD-3-Clause
"""The controller node: the selected law at 3 kHz on the latest joint state and base estimate.

``ros2 run flexbase_control controller --ros-args --params-file config/gains_table2.yaml
--params-file config/scenario_release.yaml``

Subscribes /joint_states, /flexbase/base_state and /flexbase/momentum; publishes
/effort_controller/commands (std_msgs/Float64MultiArray, joint order of ``joints``) and
/diagnostics at 1 Hz. The cycle itself is flexbase_control.core.controller.ControllerCore; this
node only moves messages in and out of it.

Loop modes (parameter ``loop.mode``):

- ``thread`` (default): a dedicated thread with absolute deadlines on the monotonic clock.
  It takes the newest messages straight from the subscriptions (no executor in the loop),
  so the loop and the executor thread that serves parameters and diagnostics do not
  compete for the GIL at 3 kHz.
- ``timer``: an rclpy timer at ``rate_hz`` on the node's executor.
- ``triggered``: one cycle per received joint state, for the sim bridge's ``lockstep`` pacing. A
  lockstep joint state names (in its frame_id tag, sim_bridge.node) the base estimate its answer
  must use; the loop keeps the estimates it has taken by stamp and waits, at most
  ``loop.estimate_wait_s`` of wall time, for the one named, so every run answers alike. Under
  ``use_sim_time`` its time is the stamp of the joint state it answers (in lockstep /clock is never
  ahead of it): it does not subscribe to /clock, so the 3 kHz clock does not wake the process.

Life cycle (a managed node, flexbase_control.ros.lifecycle): *configure* reads and validates the
parameters, loads the model, builds the core (its compiled kernels loaded or compiled) and creates the
subscriptions and the command publisher; *activate* starts the loop, whose first command is the
gravity torque where the arm stands, the rate limit governing from there (with ``task.desired_from:
current`` it first takes x_d from the newest joint state); *deactivate* hands over: the safe-mode
torque (gravity compensation and joint damping), reached within the rate limit, for
``lifecycle.handover_s``, then no more commands, so that the robot's own command timeout takes over;
*cleanup* releases everything. While inactive, parameter changes are checked and taken and
/diagnostics goes on, but no command is published. ``autostart`` (default true) configures and
activates at start.

Joint states: the arm's joints are taken by name from any message that names them all (a robot's
broadcaster publishes its other joints too); a message that names none of them (another device's) is
skipped without a fault. Outside triggered mode the loop takes every waiting joint state and uses the
newest of the arm.

Clocks: under ``use_sim_time`` the inputs' ages are their stamps against the simulated clock. Under
the wall clock the stamps come from other machines' clocks (the robot's computer, the estimator's):
an input's age counts from when the loop took it, on the steady clock, and its stamp only orders it
(repeated and backwards stamps refused); a stamp further than ``inputs.max_clock_offset_s`` ahead of
or behind its arrival is refused. Each topic's clock offset is measured (core.inputs.ArrivalGuard)
and shown on /diagnostics as ``clock_offset_ms <topic>``.

Base estimate health: the estimator marks a ``lost`` estimate with pose covariance[0] = -1
(the ROS convention for "no estimate"); stale or lost estimates make the laws that need
the base fall back to CI holding the pose, stale joint states switch to the safe mode.
"""

from __future__ import annotations

import math
import struct
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexbase_control.core.controller import (
    MODE_HANDOVER,
    MODE_RUN,
    BaseInput,
    ControllerConfigError,
    ControllerCore,
)
from flexbase_control.core.inputs import (
    HUGE_DISTANCE_M,
    ArrivalGuard,
    InputFault,
    JointStateReader,
    StampGuard,
    check_vector,
)
from flexbase_control.core.laws.params import LawParameterError
from flexbase_control.core.model import ModelError, RobotModel
from flexbase_control.core.realtime import CpuLatencyRequest, RateStats, run_at_rate, tune_thread
from flexbase_control.core.safety import SafetyConfigError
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
    WaitingNotice,
    diagnostic_array,
    drop_clock_subscription,
    ignore_message,
    run_node,
    status,
    steady_clock,
    take_all_raw,
    take_latest,
)
from flexbase_control.ros.lifecycle import ManagedNode, spin_managed
from flexbase_control.ros.wire import (
    TAG_ANY,
    TAG_NONE,
    Float64ArrayWriter,
    JointStateWire,
    WireError,
    parse_lockstep_tag,
    read_clock,
    read_odometry,
    stamp_ns,
)
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_EFFORT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_MOMENTUM

#: triggered loop: estimates published while it computes must not push out the one the next joint state names
QOS_ESTIMATES_TRIGGERED = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                                     reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
#: triggered loop: estimates kept while no joint state asked for them (a few steps' worth is plenty)
_ESTIMATES_KEPT = 32
#: thread and timer loops: joint states kept between two cycles, so that another device's messages on the
#: same topic (a gripper's) do not push out the arm's before the loop takes them
QOS_JOINT_STATES = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                              durability=DurabilityPolicy.VOLATILE)
#: task.desired_from current: longest wait (wall time) at activation for a joint state of the arm, s
TASK_POSE_WAIT_S = 2.0
#: deactivation: a handover whose loop publishes nothing for this long (wall time) has no robot left to hand
#: over to (no joint states come): it ends there
HANDOVER_STALL_S = 0.5


class TaggedEstimates:
    """Triggered loop: the base states and momenta taken so far, by stamp, for the joint state that names one.

    Both are kept raw (only their stamps are read here); the node reads the chosen pair as usual.
    """

    def __init__(self, sub_base, sub_momentum, context, wait_s: float):
        self.sub_base, self.sub_momentum = sub_base, sub_momentum
        self.wait_s = wait_s
        self.base: dict[int, bytes] = {}
        self.momentum: dict[int, bytes] = {}
        self._waiter = MessageWaiter(sub_base, context, sub_momentum)

    def take(self) -> None:
        """Move every waiting message into the store (the oldest are forgotten beyond _ESTIMATES_KEPT)."""
        for sub, store in ((self.sub_base, self.base), (self.sub_momentum, self.momentum)):
            while (taken := sub.handle.take_message(Odometry, True)) is not None:
                try:
                    store[stamp_ns(taken[0])] = taken[0]
                except struct.error:
                    store[-1] = taken[0]  # too short for a stamp: the node's reader counts it as malformed
                if len(store) > _ESTIMATES_KEPT:
                    del store[min(store)]

    def newest(self) -> tuple[bytes | None, bytes | None]:
        """The newest base state and momentum at hand (each None if there is none), the store emptied."""
        self.take()
        pair = (self.base[max(self.base)] if self.base else None,
                self.momentum[max(self.momentum)] if self.momentum else None)
        self.base.clear()
        self.momentum.clear()
        return pair

    def wait_for(self, wanted_ns: int) -> tuple[bytes, bytes] | None:
        """The pair stamped wanted_ns, waiting up to wait_s (wall) for it; None on a timeout.

        Older entries are dropped; newer ones stay for the joint states that will name them.
        """
        deadline = time.monotonic() + self.wait_s
        while wanted_ns not in self.base or wanted_ns not in self.momentum:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._waiter.wait(min(remaining, 0.05))
            self.take()
        pair = self.base[wanted_ns], self.momentum[wanted_ns]
        for store in (self.base, self.momentum):
            for stamp in [s for s in store if s <= wanted_ns]:
                del store[stamp]
        return pair
_MODE_LOG_PERIOD_S = 0.5

#: every parameter: names, types, defaults, units, valid values (flexbase_control/ros/schemas/controller.yaml)
SCHEMA = schema.load("controller")
#: the declarations made at start
PARAMETERS: tuple[ParamSpec, ...] = SCHEMA.specs()
#: parameters that can change while running (validated by the schema, then by ControllerCore.update_parameters)
RUNTIME_PARAMETERS = SCHEMA.runtime_names()


def _stiffness_message(exc: StiffnessError) -> str:
    """The spring's error under the parameters' names (it says k_n_per_m where the node has stiffness.k_n_per_m)."""
    text = str(exc)
    if text.startswith("stiffness"):
        return text
    return f"stiffness.{text}" if text.startswith(("k_n_per_m", "c_per_m2")) else f"stiffness: {text}"


class ControllerNode(ManagedNode):
    """rclpy adapter of ControllerCore, a managed node; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("controller", **kwargs)
        self.io: Node | None = None
        self._thread: threading.Thread | None = None
        #: triggered: whether both estimates had a matched publisher when the loop started (None: not triggered)
        self.estimates_matched: bool | None = None
        self._loop_timer = None
        self._stop = threading.Event()
        self._handover_done = threading.Event()
        self._handover_left = 0
        self.cycles_published = 0
        self._first_joint_msg: bytes | None = None
        self.cpu_latency = CpuLatencyRequest()
        self.autostart()

    def configure(self) -> None:
        """Parameters, model, core (kernels compiled or loaded) and the interfaces; NodeStartError names a problem."""
        values = SCHEMA.declare(self)  # each value checked against its type and range
        self.values = values
        try:
            self.robot = RobotModel.from_parameters(values)  # model_file or robot_description, and robot.*
        except ModelError as exc:  # its message starts with the parameter
            raise NodeStartError(str(exc)) from None
        try:
            spring = {"type": values["stiffness.type"], "k_n_per_m": values["stiffness.k_n_per_m"]}
            if values["stiffness.type"] == "cubic":
                spring["c_per_m2"] = values["stiffness.c_per_m2"]
            self.stiffness = stiffness_from_config(spring, self.robot.nb)
            core_params = {name: value for name, value in values.items()
                           if (name in RUNTIME_PARAMETERS or name.split(".")[0] in ("task", "enable", "safety"))
                           and name != "task.desired_from"}  # the node's, read at activation
            # the laws' compiled kernels are compiled here, or loaded from numba's cache, before any cycle runs
            started = time.monotonic()
            self.core = ControllerCore(self.robot, self.stiffness, core_params, rate_hz=values["rate_hz"])
            self.kernel_load_s = time.monotonic() - started
        except StiffnessError as exc:
            raise NodeStartError(_stiffness_message(exc)) from None
        except (ControllerConfigError, LawParameterError, SafetyConfigError) as exc:
            raise NodeStartError(str(exc)) from None
        # what the schema cannot say (it needs the model) is checked by the model, the spring, the core and here
        self._setup_joint_order(values["joints"])
        self.period_s = 1.0 / values["rate_hz"]
        self.use_sim_time = bool(self.get_parameter("use_sim_time").value)
        self.faults = FaultLog(self)
        self.stats = RateStats(self.period_s)
        self.reader = JointStateReader(self.robot.arm_joint_names)
        self.joint_stamps = StampGuard()
        self.base_stamps = StampGuard()
        self.momentum_stamps = StampGuard()  # a repeated or backwards momentum is refused like a base state
        # wall clock: the inputs come from other machines' clocks; their ages are counted from their arrival
        # (steady clock) and their stamps only order them (see the module docstring, "Clocks")
        self.arrivals: dict[str, ArrivalGuard] | None = None
        if not self.use_sim_time:
            self.arrivals = {topic: ArrivalGuard(values["inputs.max_clock_offset_s"])
                             for topic in (TOPIC_JOINT_STATES, TOPIC_BASE_STATE, TOPIC_MOMENTUM)}
        self._steady_s = 0.0  # the monotonic clock when this cycle took its inputs (wall clock only)
        self.joint_arrival_s = -math.inf
        self.base_arrival_s = -math.inf
        self.momentum_arrival_s = -math.inf
        self.base_frame_id = values["base_frame_id"]
        S = self.robot.base_axes
        self._S_T = S.T
        self._along_base = self.core.coords.along_base  # S^T x, a row selection for world-aligned axes
        nb = self.robot.nb
        self.q_m = np.zeros(self.robot.n)
        self.dq_m = np.zeros(self.robot.n)
        self.joint_stamp_s = -math.inf
        self.base_stamp_s = -math.inf
        self.momentum_stamp_s = -math.inf
        self.base = BaseInput(np.zeros(nb), np.zeros(nb), np.zeros(nb), np.zeros(nb), np.zeros(nb), "lost")
        self.have_base = False
        self._applied_estimate_ns = TAG_NONE  # triggered: the stamp of the tagged estimate in use
        self.estimate_wait_timeouts = 0
        self.clock_s: float | None = None
        self.last_mode = None
        self._waiting_notice = WaitingNotice(self, "no torques until it comes")
        self.internal_errors = 0
        self._last_error_log = -math.inf
        self._last_mode_log = -math.inf
        self._mode_changes_unlogged = 0
        self.task_from = values["task.desired_from"]
        self.handover_cycles = max(1, round(values["lifecycle.handover_s"] * values["rate_hz"]))
        self.handovers = 0
        self.activations = 0

        # The hot subscriptions live on a node of their own that no executor spins: the loop takes
        # their newest messages itself (in triggered mode, woken by a wait set on the joint states).
        io_overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, False)]
        self.io = rclpy.create_node(f"{self.get_name()}_io", namespace=self.get_namespace(),
                                    context=self.context, start_parameter_services=False,
                                    parameter_overrides=io_overrides, enable_rosout=False)
        # no executor spins the I/O node: every loop mode takes from these subscriptions itself
        triggered = values["loop.mode"] == "triggered"
        # triggered: one cycle per joint state, the newest (a lockstep bridge waits for each answer)
        self.sub_joints = self.io.create_subscription(JointState, TOPIC_JOINT_STATES, ignore_message,
                                                      QOS_HIGH_RATE if triggered else QOS_JOINT_STATES, raw=True)
        # triggered (lockstep): the estimate a joint state asks for must not be overwritten by the next one
        # before the loop takes it, so those readers keep a few
        estimate_qos = QOS_ESTIMATES_TRIGGERED if triggered else QOS_HIGH_RATE
        self.sub_base = self.io.create_subscription(Odometry, TOPIC_BASE_STATE, ignore_message, estimate_qos)
        self.sub_momentum = self.io.create_subscription(Odometry, TOPIC_MOMENTUM, ignore_message, estimate_qos)
        self.estimates = (TaggedEstimates(self.sub_base, self.sub_momentum, self.context,
                                          values["loop.estimate_wait_s"]) if triggered else None)
        # triggered under simulation time: the joint state answered gives the time (lockstep publishes /clock
        # after it and never ahead of it), so /clock, one more delivery and wake-up per step, is not read
        self._time_from_joint_states = triggered and self.use_sim_time
        self.sub_clock = self.io.create_subscription(Clock, TOPIC_CLOCK, ignore_message, QOS_HIGH_RATE) \
            if self.use_sim_time and not self._time_from_joint_states else None
        self.pub_command = self.io.create_publisher(Float64MultiArray, TOPIC_EFFORT_COMMANDS, QOS_HIGH_RATE)
        self.command = Float64ArrayWriter(self.robot.n, "joints")
        self.joint_wire = JointStateWire()
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, QOS_RELIABLE)
        if self.use_sim_time:
            drop_clock_subscription(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # steady timers: under use_sim_time the node's own clock is not fed (the loop reads /clock itself)
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics, clock=steady_clock())
        self.get_logger().info(f"kernels compiled or loaded in {self.kernel_load_s:.2f} s; law {self.core.law_name} "
                               f"on {self.robot.source}")

    def activate(self) -> None:
        """Start the loop; its first command is the gravity torque where the arm stands.

        With ``task.desired_from: current`` the task is first taken from the newest joint state of the arm.
        """
        values = self.values
        if self.task_from == "current":
            self._take_task_from_current()
        self.core.restart()
        self._handover_left = 0
        self._handover_done.clear()
        self._stop.clear()
        self.activations += 1
        # held while the loop runs; the kernel withdraws it by itself if the process dies
        for warning in self.cpu_latency.hold(values["loop.cpu_dma_latency_us"]):
            self.get_logger().warning(warning)
        if values["loop.mode"] == "thread":
            self._thread = threading.Thread(target=self._run_thread, name="control-loop", daemon=True)
            self._thread.start()
        elif values["loop.mode"] == "timer":
            self._loop_timer = self.create_timer(self.period_s, self._timer_cycle, clock=steady_clock())
        else:
            self.estimates_matched = self._await_estimate_publishers(values["loop.estimate_match_wait_s"])
            self._thread = threading.Thread(target=self._run_triggered, name="control-loop", daemon=True)
            self._thread.start()
        self.get_logger().info(
            f"ready: law {self.core.law_name} at {values['rate_hz']:.0f} Hz ({values['loop.mode']} loop) on "
            f"{self.robot.source}; enable: {self.core.enable.mode}; commands on {TOPIC_EFFORT_COMMANDS}")

    def _await_estimate_publishers(self, limit_s: float) -> bool:
        """Triggered: wait (wall time, bounded) until the estimates' subscriptions each have a matched publisher.

        A lockstep joint state names the estimate to use; one published before discovery had matched
        this node would never come, and the wait for it would end in a timeout (the run then repeats no
        longer). Without an estimator in the graph after limit_s, the loop starts anyway, with a warning.
        """
        deadline = time.monotonic() + limit_s
        subscriptions = (self.sub_base, self.sub_momentum)
        while any(sub.get_publisher_count() < 1 for sub in subscriptions):
            if time.monotonic() >= deadline:
                if limit_s > 0:
                    self.get_logger().warning(
                        f"loop.estimate_match_wait_s: no publisher matched on {TOPIC_BASE_STATE} and "
                        f"{TOPIC_MOMENTUM} within {limit_s:g} s: starting without")
                return False
            time.sleep(0.02)
        return True

    def deactivate(self) -> None:
        """Hand over: the safe-mode torque within the rate limit for lifecycle.handover_s, then no more commands."""
        self.handovers += 1
        self._handover_left = self.handover_cycles
        self.core.handing_over = True
        watch = _HandoverWatch(self, self.values["lifecycle.handover_s"])
        if self._loop_timer is not None:
            # the executor that ran the timer is busy with this transition: the handover's cycles run here
            self.destroy_timer(self._loop_timer)
            self._loop_timer = None
            # _timer_cycle records each cycle in self.stats itself: the schedule's own record goes to a spare
            run_at_rate(self.period_s, self._timer_cycle, watch.going, RateStats(self.period_s))
        else:
            while watch.going():
                self._handover_done.wait(0.01)
        self._stop_loop()
        self.get_logger().info(f"handed over: {watch.published} commands of the safe-mode torque"
                               + (f" ({watch.why_ended})" if watch.why_ended else "")
                               + "; no more commands (the robot's command timeout takes over)")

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
        if self._loop_timer is not None:
            self.destroy_timer(self._loop_timer)
            self._loop_timer = None
        self.cpu_latency.release()

    def _take_task_from_current(self) -> None:
        """task.desired_from current: x_d from the newest joint state of the arm (waited for, bounded)."""
        waiter = MessageWaiter(self.sub_joints, self.context)
        deadline = time.monotonic() + TASK_POSE_WAIT_S
        reader = JointStateReader(self.robot.arm_joint_names)  # the loop's reader keeps its own cache
        wire = JointStateWire()
        while True:
            for raw in reversed(take_all_raw(self.sub_joints, JointState)):
                try:
                    _, names, position, velocity, _ = wire.read(raw)
                    read = reader.read(names, position, velocity)
                except (WireError, InputFault):
                    continue
                if read is None:
                    continue
                try:
                    self.core.set_task_pose(read[0])
                except LawParameterError as exc:
                    raise NodeStartError(f"task.desired_from current: {exc}") from None
                # the loop answers this joint state too (triggered: it is the one a lockstep bridge waits on)
                self._first_joint_msg = raw
                q_text = ", ".join(f"{v:.4f}" for v in read[0])
                self.get_logger().info(f"task.desired_from current: the task is the pose at q = [{q_text}] rad")
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise NodeStartError(f"task.desired_from current: no joint state of the arm on {TOPIC_JOINT_STATES} "
                                     f"within {TASK_POSE_WAIT_S:g} s")
            waiter.wait(min(remaining, 0.05))

    # ------------------------------------------------------------------ configuration
    def _setup_joint_order(self, joints: Sequence[str]) -> None:
        names = self.robot.arm_joint_names
        joints = [j for j in joints or () if j] or list(names)  # None: `joints: []`, the model's order as [""]
        if sorted(joints) != sorted(names):
            raise NodeStartError(f"joints: must name the model's arm joints {names} once each, got {joints}")
        self.joint_names = joints
        self._command_order = np.array([names.index(j) for j in joints])

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes = {}
        for param in params:
            if param.name == "use_sim_time":
                # the loop chose its clock at start (it reads /clock itself): a change would go unheeded
                return SetParametersResult(successful=False, reason="use_sim_time: cannot change while running")
            if param.name not in RUNTIME_PARAMETERS:
                return SetParametersResult(successful=False,
                                           reason=f"{param.name}: cannot change while running (read-only)")
            if problem := SCHEMA.problem(param.name, param.value):
                self.get_logger().warning(f"parameter change refused: {problem}")
                return SetParametersResult(successful=False, reason=problem)
            changes[param.name] = param.value
        if not changes:
            return SetParametersResult(successful=True)
        try:
            self.core.update_parameters(changes)
        except LawParameterError as exc:
            self.get_logger().warning(f"parameter change refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        self.get_logger().info(f"parameter change accepted, applied at the next cycle: {changes}")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ loops
    def _run_thread(self) -> None:
        self._tune_thread()
        run_at_rate(self.period_s, self._thread_cycle, lambda: not self._stop.is_set() and self.context.ok(),
                    self.stats)

    def _thread_cycle(self) -> None:
        try:
            self._cycle()
        except Exception as exc:
            # SIGINT/SIGTERM shut the context down under a publish: not a failure, and no traceback at shutdown
            if self._stop.is_set() or not self.context.ok():
                self._stop.set()
                return
            self._internal_error(exc)

    def _timer_cycle(self) -> None:
        start = time.monotonic()
        try:
            self._cycle()
        except Exception as exc:
            self._internal_error(exc)
        end = time.monotonic()
        self.stats.record(start, end - start, end - start > self.period_s)

    def _run_triggered(self) -> None:
        self._tune_thread()
        waiter = MessageWaiter(self.sub_joints, self.context)
        take = self.sub_joints.handle.take_message
        first, self._first_joint_msg = self._first_joint_msg, None
        if first is not None:
            self._on_joint_state_triggered(first)
        while not self._stop.is_set() and self.context.ok():
            try:
                waiter.wait(0.05)
                while (taken := take(JointState, True)) is not None:  # one cycle (one answer) per joint state
                    self._on_joint_state_triggered(taken[0])
            except Exception as exc:
                if self._stop.is_set() or not self.context.ok():
                    return  # SIGINT/SIGTERM shut the context down under the wait
                self._internal_error(exc)

    def _on_joint_state_triggered(self, msg: bytes) -> None:
        start = time.monotonic()
        try:
            self._cycle(msg)
        except Exception as exc:
            if self._stop.is_set() or not self.context.ok():
                return
            self._internal_error(exc)
        end = time.monotonic()
        self.stats.record(start, end - start, False)

    def _tune_thread(self) -> None:
        for warning in tune_thread(self.values["loop.cpu"], self.values["loop.realtime_priority"]):
            self.get_logger().warning(warning)

    # ------------------------------------------------------------------ one cycle
    def _now_s(self) -> float | None:
        """ROS time: the newest /clock under use_sim_time (None before the first), else the system clock.

        Triggered under use_sim_time: the stamp of the joint state being answered (set by _cycle).
        """
        if self._time_from_joint_states:
            return self.clock_s
        if self.sub_clock is not None:
            taken = take_latest(self.sub_clock, Clock, raw=True)
            if taken is not None:
                try:
                    self.clock_s = read_clock(taken)
                except WireError as exc:
                    self.faults.report(TOPIC_CLOCK, "malformed", str(exc))
            return self.clock_s
        return time.time()

    def _cycle(self, joint_msg: bytes | None = None) -> None:
        # the inputs are taken before the clock is read, so none is newer than "now": read first, a thread
        # preempted between the two (a loaded machine) refused good messages as future_stamp
        if self._handover_done.is_set():
            return  # handed over: the robot's command timeout has the arm now
        if joint_msg is None:
            waiting = take_all_raw(self.sub_joints, JointState)
            if self._first_joint_msg is not None:
                waiting.insert(0, self._first_joint_msg)
                self._first_joint_msg = None
        if self.estimates is None:
            base_msg = take_latest(self.sub_base, Odometry, raw=True)
            momentum_msg = take_latest(self.sub_momentum, Odometry, raw=True)
        else:
            self.estimates.take()
        if self._time_from_joint_states and joint_msg is not None:
            try:
                stamp = read_clock(joint_msg)  # the header stamp, read as /clock would be
            except (WireError, struct.error):
                stamp = None  # malformed: the reader below counts it; the time stays
            # as the bridge's /clock, time steps on by a period (or jumps back on a restart); a stamp further ahead
            # than the future check allows does not move it, so the joint-state guard still refuses that state
            if stamp is not None and (self.clock_s is None or stamp <= self.clock_s + self.joint_stamps.max_future_s):
                self.clock_s = stamp
        now = self._now_s()
        if now is None:
            self._say_waiting()
            return  # simulation time has not started
        if self.arrivals is not None:
            self._steady_s = time.monotonic()  # when the inputs taken above arrived, as far as ages go
        tag = None
        if joint_msg is not None:
            read = self._read_joint_state(joint_msg, now)
            if read is None:
                return  # another device's joint state: not one to answer
            if read:
                tag = parse_lockstep_tag(self.joint_wire.frame_id)
            # triggered (lockstep): this cycle answers that joint state, so it is the time of the cycle even
            # if its /clock has not arrived yet (the two topics need not arrive in order)
            if self.use_sim_time:
                now = max(now, self.joint_stamp_s)
        else:
            # the newest joint state of the arm decides (a fault in it is counted, older ones are not read)
            for raw in reversed(waiting):
                if self._read_joint_state(raw, now) is not None:
                    break
        if self.estimates is not None:
            base_msg, momentum_msg = self._tagged_estimates(tag)
        if base_msg is not None:
            self._read_base_state(base_msg, now)
        if momentum_msg is not None:
            self._read_momentum(momentum_msg, now)
        if self.arrivals is not None:
            joint_age = self._steady_s - self.joint_arrival_s
            base_age = self._steady_s - min(self.base_arrival_s, self.momentum_arrival_s)
        else:
            joint_age = now - self.joint_stamp_s
            base_age = now - min(self.base_stamp_s, self.momentum_stamp_s)
            # a stamp further ahead of now than the guards accept dates from before the clock jumped back (a
            # restarted simulation): stale, not fresh (else the old timeline's last joint state would pass as fresh)
            if joint_age < -self.joint_stamps.max_future_s:
                joint_age = math.inf
            if base_age < -self.base_stamps.max_future_s:
                base_age = math.inf
        if self.joint_stamp_s == -math.inf:
            self._say_waiting()
            return  # nothing to act on yet: publish nothing rather than a guess
        tau = self.core.step(now, self.q_m, self.dq_m, self.base if self.have_base else None, joint_age, base_age)
        self.pub_command.publish(self.command.write(tau[self._command_order]))
        self.cycles_published += 1
        # only a cycle stepped in the handover counts: one stepped just before deactivate() set it may publish after
        if self._handover_left and self.core.mode == MODE_HANDOVER:
            self._handover_left -= 1
            if not self._handover_left:
                self._handover_done.set()
        mode = self.core.mode
        if mode != self.last_mode:
            self._log_mode(mode)
            self.last_mode = mode

    def waiting_for(self) -> str:
        """The input the controller waits for before its first torque ('' once it runs): /clock, /joint_states."""
        if self.joint_stamp_s != -math.inf:
            return ""
        if self.use_sim_time and not self._time_from_joint_states and self.clock_s is None:
            return TOPIC_CLOCK
        return TOPIC_JOINT_STATES

    def _say_waiting(self) -> None:
        """Log once per input that the controller waits for it (a controller started alone would look hung)."""
        self._waiting_notice.note(self.waiting_for())

    def _read_joint_state(self, raw: bytes, now: float) -> bool | None:
        """Take the joint state in (True), count its fault (False), or skip another device's (None)."""
        try:
            stamp, names, position, velocity, _ = self.joint_wire.read(raw)
            read = self.reader.read(names, position, velocity)
            if read is None:
                return None
            q, dq = read
            self._check_stamp(TOPIC_JOINT_STATES, self.joint_stamps, stamp, now)
        except WireError as exc:
            self.faults.report(TOPIC_JOINT_STATES, "malformed", str(exc))
            return False
        except InputFault as fault:
            self.faults.report(TOPIC_JOINT_STATES, fault.kind, fault.detail)
            return False
        self.q_m, self.dq_m = q, dq
        self.joint_stamp_s = stamp
        self.joint_arrival_s = self._steady_s
        return True

    def _check_stamp(self, topic: str, guard: StampGuard, stamp: float, now: float) -> None:
        """The stamp checks of one message (InputFault): against its arrival (wall clock) or against now (sim)."""
        if self.arrivals is None:
            guard.check(stamp, now)
        else:
            self.arrivals[topic].check(stamp, now, self._steady_s)

    def _tagged_estimates(self, tag: tuple[int, int] | None) -> tuple[bytes | None, bytes | None]:
        """Triggered loop: the base state and momentum to read for this joint state (None: keep the current).

        A lockstep joint state names the estimate to use (the estimator's answer to the newest marker
        of an earlier step): that one, waited for if it has not arrived yet, whatever else has arrived.
        Without a tag (another source of joint states) or with TAG_ANY: the newest at hand.
        """
        estimates = self.estimates
        if tag is None or tag[0] == TAG_ANY:
            return estimates.newest()
        if tag[0] == TAG_NONE or tag[0] == self._applied_estimate_ns:
            return None, None  # none yet, or the one already in use
        pair = estimates.wait_for(tag[0])
        if pair is None:
            self.estimate_wait_timeouts += 1
            self.get_logger().warning(
                f"lockstep: the base estimate stamped {tag[0] * 1e-9:.6f} s did not come within "
                f"{estimates.wait_s:g} s: using the newest at hand [{self.estimate_wait_timeouts} so far]",
                throttle_duration_sec=2.0)
            self._applied_estimate_ns = tag[0]  # the joint states that name it too: no second wait
            return estimates.newest()
        self._applied_estimate_ns = tag[0]
        return pair

    def _checked_odometry(self, raw: bytes, topic: str, guard: StampGuard, now: float,
                          fields: tuple[tuple[str, float, str], ...]) -> tuple[float, list[np.ndarray], float] | None:
        """(stamp, the named vectors, pose covariance[0]) of an estimate on ``topic``, or None (the fault counted).

        ``fields`` names each vector (an OdometryFields attribute), its largest allowed magnitude and what it
        is; the frame is checked, then the vectors, then the stamp (last: the guard remembers what it accepts).
        """
        try:
            msg = read_odometry(raw)
            if self.base_frame_id and msg.frame_id != self.base_frame_id:
                raise InputFault("wrong_frame", f"frame_id {msg.frame_id!r}, expected {self.base_frame_id!r}")
            vectors = [check_vector(getattr(msg, name), limit, what) for name, limit, what in fields]
            self._check_stamp(topic, guard, msg.stamp_s, now)
        except WireError as exc:
            self.faults.report(topic, "malformed", str(exc))
            return None
        except InputFault as fault:
            self.faults.report(topic, fault.kind, fault.detail)
            return None
        return msg.stamp_s, vectors, float(msg.pose_covariance[0])

    _BASE_FIELDS = (("position", HUGE_DISTANCE_M, "the base position"),
                    ("linear", HUGE_DISTANCE_M, "the base velocity"))
    _MOMENTUM_FIELDS = (("position", 1e7, "the momentum"), ("linear", 1e7, "the momentum rate"),
                        ("angular", 1e9, "the momentum acceleration"))

    def _read_base_state(self, raw: bytes, now: float) -> None:
        checked = self._checked_odometry(raw, TOPIC_BASE_STATE, self.base_stamps, now, self._BASE_FIELDS)
        if checked is None:
            return
        stamp, (b, db), covariance = checked
        self.base.b = self._along_base(b)
        self.base.db = self._along_base(db)
        self.base.health = "lost" if covariance < 0 else "ok"
        self.base_stamp_s = stamp
        self.base_arrival_s = self._steady_s

    def _read_momentum(self, raw: bytes, now: float) -> None:
        # its own stamp guard: a repeated or backwards momentum must be refused (and counted) too
        checked = self._checked_odometry(raw, TOPIC_MOMENTUM, self.momentum_stamps, now, self._MOMENTUM_FIELDS)
        if checked is None:
            return
        stamp, (p, dp, ddp), _ = checked
        along = self._along_base
        self.base.p, self.base.dp, self.base.ddp = along(p), along(dp), along(ddp)
        self.momentum_stamp_s = stamp
        self.momentum_arrival_s = self._steady_s
        self.have_base = True

    def _internal_error(self, exc: Exception) -> None:
        """A bug in a cycle: count it, log it (throttled), and go on with the next cycle.

        The loop must not die with the process still alive (the robot would see commands stop: the
        bridge's timeout brakes it, but nothing would say why); a cycle that raised published nothing.
        """
        self.internal_errors += 1
        now = time.monotonic()
        if now - self._last_error_log >= 2.0:
            self._last_error_log = now
            self.get_logger().error(f"internal error in the control cycle ({self.internal_errors} so far): "
                                    f"{type(exc).__name__}: {exc}")

    def _log_mode(self, mode: str) -> None:
        # a mode that flaps (stale inputs on a loaded machine) must not flood the log: at most one line per
        # _MODE_LOG_PERIOD_S, saying how many changes it summarises
        now = time.monotonic()
        self._mode_changes_unlogged += 1
        if now - self._last_mode_log < _MODE_LOG_PERIOD_S:
            return
        changes, self._mode_changes_unlogged, self._last_mode_log = self._mode_changes_unlogged, 0, now
        logger = self.get_logger()
        text = {"safe": "SAFE MODE (gravity compensation + joint damping): joint states stale or law failure",
                "hold": "holding the pose with CI until the enable condition is met",
                "fallback": "FALLBACK to CI holding the pose: the base estimate is stale or lost "
                            f"({self.core.law_name} needs it)",
                "run": f"running {self.core.law_name}",
                MODE_HANDOVER: "HANDOVER (deactivating): the safe-mode torque, then no more commands"}[mode]
        if self.core.last_failure and mode == "safe":
            text += f" (last failure: {self.core.last_failure})"
        if changes > 1:
            text += f" ({changes} mode changes since the last such line)"
        # rclpy ties a severity to each call site: one call per severity
        if mode in (MODE_RUN, "hold"):
            logger.info(text)
        else:
            logger.warning(text)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        if self._mode_changes_unlogged:
            # the changes the throttle held back: say where the mode ended up
            self._mode_changes_unlogged -= 1
            self._last_mode_log = -math.inf
            self._log_mode(self.core.mode)
        summary = self.stats.summary(time.monotonic())
        core = self.core
        mode = core.mode
        state = self.lifecycle_state
        if state != "active":
            level = OK
            mode = "inactive"  # nothing published: no mode of the law's
        else:
            level = OK if mode in ("run", "hold") else (WARN if mode in ("fallback", MODE_HANDOVER) else ERROR)
        values = {"ready": str(state == "active").lower(), "lifecycle_state": state,
                  "kernel_load_s": round(self.kernel_load_s, 3), "law": core.law_name,
                  "cpu_dma_latency_us": self.cpu_latency.held_us,
                  "mode": mode, **summary, "task_from": self.task_from,
                  "task_q_desired_rad": "[" + ", ".join(f"{v:.4f}" for v in core.task.q_desired) + "]",
                  "activations": self.activations, "handovers": self.handovers, "law_failures": core.law_failures,
                  "estimate_wait_timeouts": self.estimate_wait_timeouts,
                  "internal_errors": self.internal_errors,
                  "torques_clamped": core.guard.clamped, "torques_rate_limited": core.guard.rate_limited,
                  "torques_rejected": core.guard.rejected, "faults_total": self.faults.total(),
                  **{f"cycles_in_{m}": c for m, c in core.mode_counts.items()}, **self._clock_values(),
                  **self.faults.as_values()}
        message = f"{core.law_name} {mode} at {summary['rate_hz']:.0f} Hz"
        values["waiting_for"] = waiting = self.waiting_for()
        if waiting:
            self._say_waiting()  # a triggered loop runs no cycle before its first joint state
            message = f"waiting for {waiting}: no torques published yet"
        stamp = self.clock_s if self.use_sim_time else None
        self.pub_diagnostics.publish(diagnostic_array(self, [status(f"{self.get_name()}: control loop", level,
                                                                      message, values)], stamp))


    def _clock_values(self) -> dict[str, Any]:
        """/diagnostics: what the inputs' ages are judged by, and each input's measured clock offset (ms)."""
        if self.arrivals is None:
            return {"input_ages_from": "stamps (simulation time)"}
        values: dict[str, Any] = {"input_ages_from": "arrival (steady clock)",
                                  "max_clock_offset_ms": round(1e3 * self.values["inputs.max_clock_offset_s"], 3)}
        for topic, guard in self.arrivals.items():
            offset = guard.offset_s
            values[f"clock_offset_ms {topic}"] = "none" if offset is None else round(1e3 * offset, 3)
        return values


class _HandoverWatch:
    """Deactivation: whether the handover goes on (not done, the loop still publishing, within a wall bound)."""

    def __init__(self, node: ControllerNode, handover_s: float):
        self.node = node
        self.started = time.monotonic()
        # the loop's time may run slower than the wall's (lockstep on a loaded machine): a generous bound
        self.limit = self.started + 50.0 * handover_s + 1.0
        self._mark = (node.cycles_published, self.started)
        self.why_ended = ""
        self.published = 0

    def going(self) -> bool:
        """True while the handover's cycles remain to be published."""
        node = self.node
        now = time.monotonic()
        count = node.cycles_published
        if node._handover_done.is_set():
            return False
        if count != self._mark[0]:
            self.published += count - self._mark[0]
            self._mark = (count, now)
        elif now - self._mark[1] > HANDOVER_STALL_S:
            self.why_ended = f"no joint states for {HANDOVER_STALL_S:g} s: ended early"
            return False
        if now > self.limit:
            self.why_ended = "its wall-clock bound passed: ended early"
            return False
        return True


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run flexbase_control controller``."""
    return run_node(ControllerNode, args, spin=spin_managed)


if __name__ == "__main__":
    sys.exit(main())
