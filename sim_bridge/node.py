# SPDX-License-Identifier: BSD-3-Clause
"""The ``sim_bridge`` ROS 2 node: the MuJoCo plant and camera model on the robot's topics.

``ros2 run flexbase_control sim_bridge --ros-args --params-file config/scenario_release.yaml``
(or ``python -m sim_bridge.node ...``). It stands in for the robot, the linear guide and the
motion-capture camera (README.md, "The nodes" and "Topics"):

- publishes ``/joint_states`` (sensor_msgs/JointState: the arm joints in the order of the
  ``joints`` parameter; effort = the torque actually applied over the period that led to this
  state, after clamping and the command timeout) every step, i.e. at ``rate_hz`` (3 kHz);
- publishes ``/base_marker/pose`` (geometry_msgs/PoseStamped, world frame) when the camera model
  delivers a sample: header.stamp = capture time, published ``camera.latency_s`` later;
- publishes ``/flexbase/sim/base_truth`` (nav_msgs/Odometry: pose.position = S b, twist.linear =
  S b-dot, b from the unstretched spring) every ``rate_hz / base_truth_rate_hz`` steps;
- publishes ``/clock`` every step when ``sim_time`` is true; all stamps are then simulation time
  (the other nodes run with use_sim_time). With ``sim_time`` false the stamps are wall time
  (simulation time plus the wall-clock time at which the run started);
- subscribes to ``/effort_controller/commands`` (std_msgs/Float64MultiArray, torques in the order
  of ``joints``) and holds the last valid command. A command older than ``command_timeout_s`` is
  replaced by zero torque (the "brakes"); so is the torque before the first command. Refused
  commands (empty, wrong length, NaN/Inf, |tau| > 1e5 N m) never reach the plant: they are counted
  per fault on /diagnostics and logged, throttled, with the topic's name; valid ones are clamped
  to the model's torque limits by the plant;
- publishes ``/diagnostics`` (reliable) once per wall-clock second: real-time factor, steps,
  achieved step rate and period jitter, commands received, command timeouts and whether the
  brakes are on now, faults per kind, the pacing mode and the lockstep counters.

The age of a command is measured in wall-clock time (time.monotonic) with ``pacing: realtime``,
as the watchdog of a real robot does, so a bridge that itself falls behind does not blame the
controller, and in simulation time with ``pacing: lockstep``, so that a run repeats exactly.

Pacing. ``realtime``: a dedicated thread steps the plant against absolute wall-clock deadlines
(time.monotonic, sleeping to each deadline with a 1 us timer slack where Linux allows it). At each
deadline it publishes the state of step k, takes the latest command (Subscription.handle.take_message,
no executor in the loop) and steps the physics; the command that acts over [t_k, t_k+1] is thus the
latest that arrived by t_k, one period of delay as on hardware. A loop more than MAX_CATCH_UP_S late
resynchronises its deadlines instead of bursting (counted as ``resyncs``; the steps it skipped count as
missed deadlines). An executor in the main
thread serves only the parameter services.

``lockstep`` protocol (each step waits for its answers, so a run repeats bit for bit and may run faster
than real time; it needs ``sim_time: true``). One round trip per step. Step k:

1. take and discard whatever commands and base states are waiting (answers to earlier steps,
   counted as ``stale_commands``);
2. publish /joint_states for t_k, tagged (below), then the marker samples the camera delivers at t_k,
   then /clock = t_k and the base truth when due (the partners need only the first two to answer). The
   joint state goes first: it is the critical path (the controller answers it at once), and the
   estimator, woken by the marker, then usually finds the joint state tagged with it already taken
   in instead of waking a second time for it (the order of arrival decides nothing, see the tag);
3. wait (at most ``lockstep.command_wait_s`` of wall time) for the first valid command received
   after that publish: it is the controller's answer to state k and acts over [t_k, t_k+1];
4. if a marker was published and ``lockstep.wait_for_estimator`` is true: wait (at most
   ``lockstep.estimator_wait_s``) for the estimator's answer, a /flexbase/base_state stamped t_k (its
   prediction to the step that delivered the marker; earlier stamps are not the answer);
5. step the physics to t_k+1.

The tag. In lockstep the joint state's header.frame_id is
``lockstep;base=<+ns>;marker=<+ns>`` (flexbase_control.ros.wire.lockstep_tag, fixed width): ``base``
is the stamp of the estimator's newest answer the bridge received before step k (-1: none yet; -2:
the bridge is not waiting for the estimator, use the newest you have), ``marker`` the capture stamp
of the newest marker sent with this joint state (-1: none). From it each partner knows, whatever
order the topics arrive in, which inputs its answer must use, and waits (bounded, wall time) for
exactly those:

- the controller (``loop.mode: triggered``, which takes its time from the joint state it answers
  and does not read /clock) answers joint state k with the base estimate and momentum stamped
  ``base``, the estimate of a marker of an earlier step (on hardware, too, the estimate of a
  marker taken in the same period is never there yet: the camera's latency is 1 ms);
- the estimator answers a marker with the joint state tagged with it: its stamp t_k is the
  estimator's "now" (the prediction's stamp) and its arm CoM the filter's input.

A run then depends on nothing but the seed: two runs record the same bytes on every contract topic.
Start-up: the bridge waits until /joint_states has a subscriber and /effort_controller/commands a publisher (and, with
``wait_for_estimator``, /flexbase/base_state a publisher), lets discovery settle for
STARTUP_SETTLE_S, publishes the state of t = 0 and waits for its answer as long as it takes,
repeating the joint state every ``lockstep.command_wait_s``. When an answer or the estimator does
not come in time the bridge counts it (``command_wait_timeouts``, ``estimator_wait_timeouts``),
steps on with the held command (which the timeout, in simulation time, turns into zero torque after
``command_timeout_s``) and stops waiting for that partner, pacing itself in real time, until it
hears from it again; such a run is no longer repeatable. After ``duration_s`` the bridge still waits
for the answers to the last state, so every run ends with the same messages sent.

``start_on_command`` (default true) holds a realtime run at t = 0 too, repeating the initial
state every 0.1 s, until the first valid command: the arm does not fall while the controller
starts. A controller whose loop is a timer on simulation time never fires while /clock stands
still; run such a controller with ``start_on_command: false``.

Life cycle (a managed node, flexbase_control.ros.lifecycle): *configure* reads and validates the
parameters, builds the plant and the camera (t = 0) and creates the publishers and subscriptions;
*activate* starts stepping (the first time, with the start-up above); *deactivate* pauses at the end of
the step in progress (nothing is published while paused; /clock stands still; in realtime pacing the
commands held go stale in wall time, so the brakes are on when it resumes until a new command comes);
*activate* again resumes where it paused; *cleanup* ends the run and releases everything (the next
configure starts again from t = 0). ``autostart`` (default true) configures and activates at start.

``duration_s`` > 0 ends the run (and the process, exit code 0) after that much simulated time.
Bad parameters stop the node at start with exit code 2 and a message naming the parameter.
The module imports no control law, coordinate transformation or estimator.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexbase_control.bag.template import sentinels
from flexbase_control.core.inputs import InputFault, check_effort_command
from flexbase_control.core.realtime import Deadlines, RateStats, set_timer_slack_ns
from flexbase_control.ros import schema
from flexbase_control.ros.common import (
    OK,
    QOS_HIGH_RATE,
    QOS_RELIABLE,
    TOPIC_CLOCK,
    TOPIC_DIAGNOSTICS,
    WARN,
    FaultLog,
    LoopOwnedGroup,
    NodeStartError,
    WaitingNotice,
    run_node,
    s_to_stamp,
    status,
)
from flexbase_control.ros.lifecycle import ManagedNode, spin_once_unless_shut_down
from flexbase_control.ros.wire import (
    TAG_NONE,
    PatchedMessage,
    WireError,
    lockstep_tag,
    read_float64_array,
    stamp_ns,
)
from flexbase_control.topics import (
    TOPIC_BASE_STATE,
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
)
from sim_bridge.pacing import PartnerWaits
from sim_bridge.scenario import ScenarioError, scenario_camera, scenario_plant

NODE_NAME = "sim_bridge"
#: a realtime loop later than this behind its deadline starts a new schedule rather than bursting
MAX_CATCH_UP_S = 0.01
#: lockstep start-up: time for discovery to finish on both sides once the partners are seen
STARTUP_SETTLE_S = 0.2
#: a realtime run held by start_on_command repeats the initial state this often (wall time)
START_REPEAT_S = 0.1
DIAGNOSTICS_PERIOD_S = 1.0
#: timer slack asked of Linux for the loop thread (the default 50 us would be 15 % of a period)
TIMER_SLACK_NS = 1000
#: deactivation: longest wait (wall time) for the loop to pause, beyond the waits of one lockstep step
PAUSE_WAIT_S = 2.0
#: at the end of a run, longest wait (wall time) for the reliable readers of /diagnostics to acknowledge the last status
FINAL_STATUS_ACK_S = 2.0
#: floating-point tolerance of time comparisons (ages, durations)
_TIME_EPS_S = 1e-9


#: every parameter: names, types, defaults, units, valid values (sim_bridge/schemas/sim_bridge.yaml)
SCHEMA = schema.load_resource("sim_bridge", "schemas/sim_bridge.yaml")


_LoopOwned = LoopOwnedGroup  # the subscriptions the stepping loop takes from itself




class SimBridge(ManagedNode):
    """The simulation bridge node, a managed node (see the module doc); activate runs the stepping loop."""

    def __init__(self, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._pause_requested = threading.Event()
        self._paused = threading.Event()
        self._error: BaseException | None = None  # what ended the loop (a node stopped before configure has none)
        self.autostart()

    def configure(self) -> None:
        """Parameters, the plant and the camera at t = 0, and the interfaces; NodeStartError names a problem."""
        # each value checked against its type and range; `[]` for a list the scenario needs arrives as "not set",
        # which the schema refuses (not_empty) rather than letting the scenario read its default
        values = SCHEMA.declare(self)
        self._configure(values)
        try:
            self.plant = scenario_plant(values)
            self.camera = scenario_camera(values)
        except ScenarioError as exc:
            raise NodeStartError(str(exc)) from None
        joints = SCHEMA.declare_deferred(self, "joints", list(self.plant.arm_joint_names))  # the model's order
        self._configure_joints(joints)
        if self.get_parameter("use_sim_time").value:
            # the bridge is the clock: following its own /clock would only load its executor
            self.set_parameters([Parameter("use_sim_time", value=False)])
            self.get_logger().info("use_sim_time ignored: the sim bridge publishes /clock itself")
        self._create_interfaces()
        self._init_loop_state()
        self.get_logger().info(
            f"{self.scenario} scenario on {self.plant.model_file.name}, {self.pacing} pacing at {self.rate_hz:g} Hz, "
            f"sim_time {self.sim_time}, command timeout {self.command_timeout_s * 1e3:g} ms, joints {self.joints}")

    # ----- configuration --------------------------------------------------------------------

    def _configure(self, values: dict[str, Any]) -> None:
        # the values passed the schema; what it cannot say, rules between parameters, is checked here
        self.scenario = values["scenario"]
        self.pacing = values["pacing"]
        self.lockstep = self.pacing == "lockstep"
        self.rate_hz = float(values["rate_hz"])
        self.command_timeout_s = float(values["command_timeout_s"])
        truth_rate = float(values["base_truth_rate_hz"])
        if truth_rate > self.rate_hz * (1 + 1e-9):
            raise NodeStartError(f"base_truth_rate_hz: {truth_rate:g} Hz exceeds rate_hz = {self.rate_hz:g} Hz")
        self.truth_every = max(1, math.floor(self.rate_hz / truth_rate + 1e-9))
        self.duration_s = float(values["duration_s"])
        self.sim_time = bool(values["sim_time"])
        if self.lockstep and not self.sim_time:
            raise NodeStartError("sim_time: lockstep pacing runs at its own speed, so it needs sim_time true")
        self.start_on_command = bool(values["start_on_command"]) or self.lockstep
        self.command_wait_s = float(values["lockstep.command_wait_s"])
        self.estimator_wait_s = float(values["lockstep.estimator_wait_s"])
        self.wait_for_estimator = bool(values["lockstep.wait_for_estimator"])
        self.joint_state_subscribers = int(values["lockstep.joint_state_subscribers"])

    def _configure_joints(self, joints: Sequence[str]) -> None:
        model_order = list(self.plant.arm_joint_names)
        self.joints = list(joints or [])  # None: `joints: []` in a parameter file
        if sorted(self.joints) != sorted(model_order) or len(set(self.joints)) != len(self.joints):
            raise NodeStartError(f"joints: expected the model's arm joints {model_order} in some order, "
                                 f"got {self.joints}")
        #: plant value i goes to message position i of the `joints` order: msg = plant[to_msg]
        self._to_msg = np.array([model_order.index(name) for name in self.joints])
        #: command position j acts on plant joint to_msg[j]: plant = cmd[to_plant]
        self._to_plant = np.argsort(self._to_msg)

    def _create_interfaces(self) -> None:
        self._joint_pub = self.create_publisher(JointState, TOPIC_JOINT_STATES, QOS_HIGH_RATE)
        self._marker_pub = self.create_publisher(PoseStamped, TOPIC_MARKER_POSE, QOS_HIGH_RATE)
        self._truth_pub = self.create_publisher(Odometry, TOPIC_BASE_TRUTH, QOS_HIGH_RATE)
        self._clock_pub = self.create_publisher(Clock, TOPIC_CLOCK, QOS_HIGH_RATE) if self.sim_time else None
        self._diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, QOS_RELIABLE)
        loop_owned = _LoopOwned()
        self._command_sub = self.create_subscription(Float64MultiArray, TOPIC_EFFORT_COMMANDS, lambda _msg: None,
                                                     QOS_HIGH_RATE, callback_group=loop_owned)
        self._base_state_sub = (self.create_subscription(Odometry, TOPIC_BASE_STATE, lambda _msg: None,
                                                         QOS_HIGH_RATE, callback_group=loop_owned)
                                if self.lockstep else None)
        self.waits = PartnerWaits(
            self, self._command_sub, self._base_state_sub, command_wait_s=self.command_wait_s,
            estimator_wait_s=self.estimator_wait_s, wait_for_estimator=self.wait_for_estimator, accept=self._accept,
            stopping=self._stopping, wake_by=lambda: self._next_diag_s, housekeeping=self._housekeeping_while_waiting,
            sim_time_s=lambda: self.plant.time_s)
        self._last_clock_bytes: bytes | None = None
        self._last_joint_bytes: bytes | None = None
        # the 3 kHz messages go out as bytes patched into a serialised template (rclpy's conversion of a
        # Python message costs tens of microseconds per publish)
        n = len(self.joints)
        self._joint_wire = PatchedMessage(
            JointState(name=list(self.joints), position=sentinels("position", n).tolist(),
                       velocity=sentinels("velocity", n).tolist(), effort=sentinels("effort", n).tolist()),
            {"position": n, "velocity": n, "effort": n},
            frame_id_width=len(lockstep_tag(0, 0)) if self.lockstep else 0)
        self._clock_wire = PatchedMessage(Clock(), {})
        truth = Odometry(child_frame_id="base")
        truth.header.frame_id = "world"
        truth.pose.pose.orientation.w = 1.0
        p, v = sentinels("position", 3), sentinels("linear", 3)
        truth.pose.pose.position.x, truth.pose.pose.position.y, truth.pose.pose.position.z = p
        truth.twist.twist.linear.x, truth.twist.twist.linear.y, truth.twist.twist.linear.z = v
        self._truth_wire = PatchedMessage(truth, {"position": 3, "linear": 3})
        marker = PoseStamped()
        marker.header.frame_id = "world"
        marker.pose.orientation.w = 1.0
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = p
        self._marker_wire = PatchedMessage(marker, {"position": 3})

    def _init_loop_state(self) -> None:
        plant = self.plant
        self.faults = FaultLog(self)
        self.stats = RateStats(1.0 / self.rate_hz)
        self.step_index = 0
        self._emitted_step = -1
        self._answered = False
        self._held = np.zeros(plant.n)
        self._held_at: float | None = None
        self._last_applied = plant.applied_torque
        self._estimate_due = False
        self._step_ns = 0
        self._wall_offset_s = 0.0
        self.brakes_on = True
        self.commands_received = 0
        self.command_timeouts = 0
        self.markers_published = 0
        self._deadlines: Deadlines | None = None
        self.state = "starting"
        self.timer_slack_tightened = False
        self._stop.clear()
        self._finished.clear()
        self._pause_requested.clear()
        self._paused.clear()
        self.pauses = 0
        self._error = None
        self._next_diag_s = 0.0
        self._diag_mark: tuple[float, float] | None = None
        self._last_wait_log_s = -math.inf
        self._waiting_notice = WaitingNotice(self, "the simulation holds t = 0 until it comes")

    # ----- life cycle -----------------------------------------------------------------------

    def activate(self) -> None:
        """Start stepping, or resume where deactivate paused."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop_main, name="sim_bridge_loop", daemon=True)
            self._thread.start()
        else:
            self._pause_requested.clear()

    def deactivate(self) -> None:
        """Pause at the end of the step in progress (bounded wait); nothing is published while paused."""
        self._pause_requested.set()
        limit = time.monotonic() + PAUSE_WAIT_S + self.command_wait_s + self.estimator_wait_s
        while not (self._paused.is_set() or self._finished.is_set()) and time.monotonic() < limit:
            self._paused.wait(0.01)
        if not (self._paused.is_set() or self._finished.is_set()):
            self.get_logger().warning("the stepping loop did not pause in time; it pauses at the end of its step")

    def release(self) -> None:
        """End the run: stop the loop thread (the next configure starts again from t = 0)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    @property
    def running(self) -> bool:
        """Whether the stepping loop still runs."""
        return self._thread is not None and not self._finished.is_set()

    @property
    def run_ended(self) -> bool:
        """Whether the loop ended by itself (duration_s reached, or a failure): the process is done."""
        return self._finished.is_set() and not self._stop.is_set()

    def _pause_if_asked(self) -> bool:
        """Deactivated: wait, publishing nothing, until activated again (True) or stopped (False)."""
        if not self._pause_requested.is_set():
            return True
        state = self.state
        self.state = "paused"
        self.pauses += 1
        self._paused.set()
        self.get_logger().info(f"paused at t = {self.plant.time_s:.4f} s")
        while self._pause_requested.is_set():
            if self._stopping():
                return False
            self._housekeeping_while_waiting()
            time.sleep(0.01)
        self._paused.clear()
        self.state = state
        self._anchor_wall_clock()  # wall-clock stamps go on from the wall's now, not from before the pause
        if self._deadlines is not None:
            self._deadlines.restart()
        self.get_logger().info(f"resumed at t = {self.plant.time_s:.4f} s")
        return True

    def raise_loop_error(self) -> None:
        """Re-raise, in the caller's thread, an exception that ended the loop."""
        if self._error is not None:
            raise RuntimeError(f"sim_bridge loop failed: {self._error!r}") from self._error

    def _stopping(self) -> bool:
        return self._stop.is_set() or not self.context.ok()

    def _loop_main(self) -> None:
        try:
            self.timer_slack_tightened = set_timer_slack_ns(TIMER_SLACK_NS)
            self._loop()
            if not self._stopping():
                self._publish_diagnostics(time.monotonic())
                # the run's last status, with its whole-run figures: acknowledged by its reliable readers (a recorder,
                # a monitor) before the process ends, or a loaded machine's reader may never get it
                self._diag_pub.wait_for_all_acked(Duration(seconds=FINAL_STATUS_ACK_S))
        except Exception as exc:
            if not self._stopping():  # errors while ROS shuts down are expected, not a failure
                self._error = exc
                self.get_logger().error(f"stepping loop failed: {exc!r}")
        finally:
            self._finished.set()

    # ----- the loop -------------------------------------------------------------------------

    def _loop(self) -> None:
        if self.start_on_command and not self._await_start():
            return
        self.state = "running"
        waits = self.waits
        waits.controller_present = self._held_at is not None
        self._anchor_wall_clock()
        deadlines = self._deadlines = Deadlines(self.plant.control_dt_s, MAX_CATCH_UP_S)
        while not self._stopping():
            if not self._pause_if_asked():
                return
            # lockstep waits for the controller's answer while it answers; realtime (or a lockstep bridge
            # whose controller went quiet) steps on the wall clock's deadlines
            in_lockstep = self.lockstep and waits.controller_present
            skipped = deadlines.skipped
            if in_lockstep:
                start = time.monotonic()
            else:
                planned, resyncs = deadlines.deadline, deadlines.resyncs
                start = deadlines.sleep_until_due()
                if deadlines.resyncs != resyncs and not self.sim_time:
                    self._wall_offset_s += start - planned  # wall-clock stamps: simulated time trails the wall more
            if self._emitted_step != self.step_index:
                self._emit_state()
            if in_lockstep and not self._answered:
                self._answered = waits.await_command(self.command_wait_s)
            elif not in_lockstep:
                self._take_commands()
            if self._estimate_due:  # after the command: the two answers were computed at the same time
                self._estimate_due = False
                waits.await_estimator(self._step_ns)
            # the last state's answers are waited for too: every run ends with the same messages sent
            if self.duration_s > 0 and self.plant.time_s >= self.duration_s - _TIME_EPS_S:
                return
            self._advance()
            end = time.monotonic()
            if in_lockstep:
                deadlines.restart()
            self.stats.record(start, end - start, missed=not in_lockstep and deadlines.finish(end),
                              skipped=deadlines.skipped - skipped)
            if end >= self._next_diag_s:
                self._publish_diagnostics(end)

    def _await_start(self) -> bool:
        """Hold t = 0 until the first valid command (lockstep: once the partners are matched); False if stopped."""
        if self.lockstep:
            self.state = "waiting for partners"
            while not self._partners_matched():
                if self._stopping() or not self._pause_if_asked():
                    return False
                self._housekeeping_while_waiting()
                time.sleep(0.01)
            time.sleep(STARTUP_SETTLE_S)
            self.waits.estimator_present = self.wait_for_estimator
        self.state = "waiting for the first command"
        self._waiting_notice.note(TOPIC_EFFORT_COMMANDS)
        self._anchor_wall_clock()
        self._emit_state()
        repeat_s = self.command_wait_s if self.lockstep else START_REPEAT_S
        while not self._stopping():
            if not self._pause_if_asked():
                return False
            if self.waits.await_command(repeat_s, counting=False):
                self._answered = True
                return True
            self._republish_initial_state()
        return False

    def _partners_matched(self) -> bool:
        needed = self._missing_partners()
        if needed and time.monotonic() - self._last_wait_log_s > 2.0:
            self._last_wait_log_s = time.monotonic()
            self.get_logger().info(f"lockstep: waiting for {', '.join(needed)}")
        return not needed

    def _missing_partners(self) -> list[str]:
        missing = []
        # every reader of the joint states must be matched before t = 0, or a late match would change
        # what it saw of the first steps (the estimator's arm CoM input): a run would not repeat
        subscribers = self._joint_pub.get_subscription_count()
        if subscribers < self.joint_state_subscribers:
            missing.append(f"{self.joint_state_subscribers - subscribers} more subscriber(s) on {TOPIC_JOINT_STATES}")
        if self._command_sub.get_publisher_count() < 1:
            missing.append(f"a publisher on {TOPIC_EFFORT_COMMANDS}")
        if self.wait_for_estimator and self._base_state_sub is not None:
            if self._base_state_sub.get_publisher_count() < 1:
                missing.append(f"a publisher on {TOPIC_BASE_STATE} (lockstep.wait_for_estimator is true)")
            if self._marker_pub.get_subscription_count() < 1:
                missing.append(f"a subscriber on {TOPIC_MARKER_POSE}")
        return missing

    def _republish_initial_state(self) -> None:
        if not self.sim_time and self._last_joint_bytes is not None:
            # wall-clock stamps: the plant held at t = 0 is the robot's state now. Repeating the first stamp
            # would age it as a clock running further and further behind, which the partners refuse beyond
            # inputs.max_clock_offset_s (their ages run from arrival, their stamp checks against it)
            self._anchor_wall_clock()
            self._publish_joint_state(self.plant.time_s + self._wall_offset_s, tag=None)
            self._step_ns = stamp_ns(self._last_joint_bytes)
            return
        if self._last_clock_bytes is not None and self._clock_pub is not None:
            self._clock_pub.publish(self._last_clock_bytes)
        if self._last_joint_bytes is not None:
            self._joint_pub.publish(self._last_joint_bytes)

    def _anchor_wall_clock(self) -> None:
        if not self.sim_time:
            self._wall_offset_s = time.time() - self.plant.time_s

    def _emit_state(self) -> None:
        """Publish the state of the current step: /clock, the base truth, the markers and the joint state.

        Lockstep: after the drain, all at once: the joint state tagged (wire.lockstep_tag) with the base
        estimate its answer must use and the newest marker sent with it, the markers, then /clock and
        the truth; the loop then waits for both answers (_await_command, _await_estimator).
        """
        plant = self.plant
        t = plant.time_s
        if self.lockstep:
            self.waits.drain_stale(self.state == "running")
        stamp = t + self._wall_offset_s
        if not self.lockstep:  # realtime: the clock first, so no stamp is ahead of the others' now
            self._publish_clock_and_truth(stamp)
        delivered = self.camera.observe(t, plant.marker_position())
        marker_ns = TAG_NONE
        markers = []
        for measurement in delivered:
            raw = self._marker_wire.render(measurement.stamp_s + self._wall_offset_s, position=measurement.position)
            markers.append(raw)
            marker_ns = max(marker_ns, stamp_ns(raw))
        if not self.lockstep:  # realtime: the markers first, as the camera delivered them before this state
            self._publish_markers(markers)
        tag = lockstep_tag(self.waits.base_tag_ns(), marker_ns) if self.lockstep else None
        self._publish_joint_state(stamp, tag)
        if self.lockstep:
            # lockstep: the joint state first, the critical path (the controller answers it at once); the
            # estimator, woken by the marker, then finds the joint state tagged with it already there
            self._publish_markers(markers)
            # the partners' answers need only the markers and the joint state: they compute while these go out
            # (their times come from the joint state's stamp and tag, not from /clock)
            self._publish_clock_and_truth(stamp)
        # the estimator's answer to these markers is stamped at this step (its prediction to now)
        self._step_ns = stamp_ns(self._last_joint_bytes)
        self._estimate_due = (bool(delivered) and self.lockstep and self.wait_for_estimator
                              and self.waits.estimator_present)
        self._emitted_step = self.step_index
        self._answered = False

    def _publish_joint_state(self, stamp: float, tag: str | None) -> None:
        """The plant's joint state, stamped and (lockstep) tagged, kept for a repeat while held at t = 0."""
        plant, order = self.plant, self._to_msg
        self._last_joint_bytes = self._joint_wire.render(stamp, frame_id=tag, position=plant.q_m[order],
                                                         velocity=plant.dq_m[order], effort=self._last_applied[order])
        self._joint_pub.publish(self._last_joint_bytes)

    def _publish_markers(self, markers: list[bytes]) -> None:
        for raw in markers:
            self._marker_pub.publish(raw)
            self.markers_published += 1

    def _publish_clock_and_truth(self, stamp: float) -> None:
        """/clock (with sim_time) and, when due, the base truth of the current step."""
        if self._clock_pub is not None:
            self._last_clock_bytes = self._clock_wire.render(stamp)
            self._clock_pub.publish(self._last_clock_bytes)
        if self.step_index % self.truth_every == 0:
            self._publish_truth(stamp)

    def _publish_truth(self, stamp_s: float) -> None:
        plant = self.plant
        self._truth_pub.publish(self._truth_wire.render(stamp_s, position=plant.base_axes @ plant.b,
                                                        linear=plant.base_axes @ plant.db))

    def _stamp(self, t_sim_s: float) -> Any:
        return s_to_stamp(t_sim_s + self._wall_offset_s)

    def _advance(self) -> None:
        """Apply the held command (or zero torque once it is too old) and step the physics one period."""
        now = self.plant.time_s if self.lockstep else time.monotonic()
        fresh = self._held_at is not None and now - self._held_at <= self.command_timeout_s + _TIME_EPS_S
        if fresh != (not self.brakes_on):
            if not fresh and self._held_at is not None:
                self.command_timeouts += 1
                self.get_logger().warning(
                    f"{TOPIC_EFFORT_COMMANDS}: no command for {self.command_timeout_s * 1e3:g} ms: zero torque "
                    f"(brakes on) at t = {self.plant.time_s:.4f} s [{self.command_timeouts} timeouts so far]",
                    throttle_duration_sec=1.0)
            elif fresh:
                self.get_logger().info(f"{TOPIC_EFFORT_COMMANDS}: commands flowing: brakes off at "
                                       f"t = {self.plant.time_s:.4f} s", throttle_duration_sec=1.0)
            self.brakes_on = not fresh
        self._last_applied = self.plant.set_torque(self._held if fresh else np.zeros(self.plant.n))
        self.plant.step()
        self.step_index += 1

    # ----- taking messages ------------------------------------------------------------------

    def _accept(self, raw: bytes) -> bool:
        """Hold a valid command (its bytes, received now), or count and log its fault; whether it was held.

        The command is read from its bytes (wire.read_float64_array): rclpy's message object cost about a tenth
        of a lockstep step's CPU here."""
        try:
            tau = check_effort_command(read_float64_array(raw), self.plant.n)
        except WireError as exc:
            self.faults.report(TOPIC_EFFORT_COMMANDS, "malformed", str(exc))
            return False
        except InputFault as fault:
            self.faults.report(TOPIC_EFFORT_COMMANDS, fault.kind, fault.detail)
            return False
        self._held = tau[self._to_plant]
        self._held_at = self.plant.time_s if self.lockstep else time.monotonic()
        self.commands_received += 1
        if self.lockstep and not self.waits.controller_present and self.state == "running":
            self.waits.controller_present = True
            self.get_logger().info("lockstep: commands are back, waiting for them again")
        return True

    def _take_commands(self) -> None:
        while self.waits.take_command() is not None:
            pass

    def _housekeeping_while_waiting(self) -> None:
        now = time.monotonic()
        if now >= self._next_diag_s:
            self._publish_diagnostics(now)

    # ----- diagnostics ----------------------------------------------------------------------

    def diagnostics_values(self, now_mono_s: float) -> dict[str, Any]:
        """The values of the /diagnostics status (also the real-time factor since the last call)."""
        sim_now = self.plant.time_s
        rtf = 0.0
        if self._diag_mark is not None and now_mono_s > self._diag_mark[0]:
            rtf = (sim_now - self._diag_mark[1]) / (now_mono_s - self._diag_mark[0])
        self._diag_mark = (now_mono_s, sim_now)
        values: dict[str, Any] = {
            "pacing": self.pacing, "state": self.state, "lifecycle_state": self.lifecycle_state, "pauses": self.pauses,
            "waiting_for": self.waiting_for(),
            "real_time_factor": rtf, "sim_time_s": sim_now,
            "steps": self.step_index,
        }
        values.update(self.stats.summary(now_mono_s))
        values.update({
            "resyncs": self._deadlines.resyncs if self._deadlines is not None else 0,
            "commands_received": self.commands_received,
            "commands_refused": self.faults.total(), "command_timeouts": self.command_timeouts,
            "brakes_on": self.brakes_on, "command_timeout_s": self.command_timeout_s,
            "markers_published": self.markers_published, "camera_dropped": self.camera.dropped_count,
            "camera_outliers": self.camera.outlier_count, "timer_slack_tightened": self.timer_slack_tightened,
        })
        if self.lockstep:
            values.update(self.waits.diagnostics())
        values.update(self.faults.as_values())
        return values

    def waiting_for(self) -> str:
        """What holds t = 0 ('' once running): the partners not matched yet, then the first command."""
        if self.state == "waiting for partners":
            return "; ".join(self._missing_partners())
        return TOPIC_EFFORT_COMMANDS if self.state == "waiting for the first command" else ""

    def _publish_diagnostics(self, now_mono_s: float) -> None:
        self._next_diag_s = now_mono_s + DIAGNOSTICS_PERIOD_S
        values = self.diagnostics_values(now_mono_s)
        problems = []
        if self.state != "running":
            problems.append(self.state)
        elif self.brakes_on:
            problems.append("brakes on (no fresh command)")
        if self.pacing == "realtime" and self.state == "running" and 0 < values["real_time_factor"] < 0.95:
            problems.append("slower than real time")
        message = (f"{self.pacing} t = {values['sim_time_s']:.3f} s, real-time factor "
                   f"{values['real_time_factor']:.3g}" + (f": {'; '.join(problems)}" if problems else ""))
        msg = DiagnosticArray(status=[status(NODE_NAME, WARN if problems else OK, message, values,
                                             hardware_id=self.plant.model_file.name)])
        msg.header.stamp = self._stamp(self.plant.time_s)
        self._diag_pub.publish(msg)


def spin(node: SimBridge) -> None:
    """Run the node: the loop thread steps, an executor in this thread serves the parameter and lifecycle services.

    The process ends when the run does (duration_s), when the node is shut down, or on SIGINT/SIGTERM.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok() and not node.finalized and not node.run_ended:
            if not spin_once_unless_shut_down(executor, node.context, 0.1):
                break
    finally:
        executor.remove_node(node)
    node.raise_loop_error()


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``sim_bridge`` (``ros2 run flexbase_control sim_bridge``)."""
    return run_node(SimBridge, args, spin=spin)


if __name__ == "__main__":
    sys.exit(main())
