# SPDX-License-Identifier: BSD-3-Clause
"""Faults of the running system, one test each, over DDS with the nodes as processes.

- A simulation clock that jumps back by several seconds (controller and estimator under
  ``use_sim_time``, a harness publishing /clock, joint states and markers): both survive, the
  estimator resets its filter (``clock_resets``), the controller counts the joint state of the old
  timeline as stale instead of fresh, then runs again on the new one.
- The sim bridge killed and restarted mid-run (release scenario presets, realtime pacing, wall
  clock): the controller goes to the safe mode, then holds the pose again with the new bridge.
- Marker dropouts of 200 ms and 2 s under LVD, IVD and PA (the real estimator; a harness plays
  the camera and the arm, and stops the markers): the controller falls back to CI holding the pose
  once the estimate is ``lost`` and returns to the law when it is ``ok`` again.
- The estimator killed: the controller falls back to CI and resumes with a new estimator.

Throughout: the controller process lives and logs no traceback, and every command it publishes is
finite, within the MJCF's torque limits and within the rate limit of the command before it (by
DDS publication sequence number: one command per cycle; see test_bad_input.check_commands). The
torque of CI holding the pose, and of the safe mode, is ControllerCore's on the same arm state,
to 1e-6 N m. Not here, because the nodes' own tests have them: bad markers and joint states at
the estimator (test_estimator_node.py), bad commands and the command timeout that zeroes the
torque once the controller is gone (test_sim_bridge_node.py). Run with ``-s`` for the figures.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import signal
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rosgraph_msgs.msg import Clock
from rosutil import UDP_ONLY, fresh_domain_id, machine_busy, node_process
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from test_bad_input import (
    FALLBACK,
    Q_HELD,
    Q_TASK,
    QOS_DEEP,
    RUN,
    SAFE,
    Commands,
    check_commands,
    cycle_windows,
    in_mode,
    mujoco_effort_limits,
    ramp_cycles,
    reference_torques,
)

from flexbase_control.bag.template import sentinels
from flexbase_control.core.estimation import EstimatorConfig
from flexbase_control.core.model import RobotModel
from flexbase_control.core.safety import SafetyConfig
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.paths import config_dir
from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE
from flexbase_control.ros.estimator import marker_origin_from_model
from flexbase_control.ros.wire import PatchedMessage, read_odometry

pytestmark = pytest.mark.ros

MODEL = "miro_linear_guide.xml"
PYTHON = Path(sys.executable).name
TICK_S = 1e-3  # the harness: joint states and markers at 1 kHz (the controller's loop stays at 3 kHz)
LATENCY_S = 1e-3  # markers are stamped this long before they are sent, as a camera's
MARKER_NOISE_M = 2e-4
#: watchdogs loose enough for a 1 kHz harness on a loaded machine; the dropouts are far longer (the base
#: estimate's: an estimator held up by a CPU hog for 50 ms made a merely degraded estimate look stale; it stays
#: below lost_timeout_s, so only the estimator's health decides the fallback in a dropout)
JOINT_TIMEOUT_S = 0.02
#: bridges or estimators started after the SIGKILLed one: another each time the middleware does not match one
#: (docs/safety.md)
RESTART_ATTEMPTS = 3
#: how long a restarted node may take to be matched before another is started (seconds; start-up included)
RESTART_WAIT_S = 60.0
BASE_TIMEOUT_S = 0.15
LOST_TIMEOUT_S = EstimatorConfig().lost_timeout_s
DIAGNOSTICS_PERIOD_S = 0.05
ATOL_NM = 1e-6
MAX_STEP_NM = SafetyConfig().max_effort_rate_nm_per_s / 3000.0
#: the arm position the harness reports after the simulation clock jumped back
Q_AFTER = Q_HELD + np.array([0.04, -0.03, 0.02, 0.05, -0.04, 0.03, 0.0])
LOG_LINE = re.compile(r"^\[(?P<level>\w+)\] \[(?P<t>[0-9.]+)\] \[(?P<node>\w+)\]: (?P<text>.*)$", re.MULTILINE)
REPORT: list[str] = []


def report(text: str) -> None:
    """A measured figure: printed (run with -s) and kept for the summary printed by the last test."""
    REPORT.append(text)
    print(f"\n{text}")


def log_times(path: Path, starts_with: str, after: float = -math.inf) -> list[float]:
    """Wall times of the log lines whose text starts with ``starts_with``, after ``after``."""
    text = path.read_text(errors="replace")
    return [float(m["t"]) for m in LOG_LINE.finditer(text) if m["text"].startswith(starts_with)
            and float(m["t"]) > after]


def assert_clean(path: Path) -> None:
    """No traceback, no numpy warning (a division by a negative or zero interval would print one)."""
    text = path.read_text(errors="replace")
    for bad in ("Traceback", "RuntimeWarning"):
        assert bad not in text, f"{bad} in {path.name}:\n{text[-3000:]}"


def counters(diag: dict[str, str], prefix: str) -> dict[str, int]:
    return {key: int(value) for key, value in diag.items() if key.startswith(prefix)}


# ---------------------------------------------------------------------------- harness


class Harness:
    """Arm and camera stand-in (joint states and markers at 1 kHz, optionally /clock) and reader of the outputs."""

    def __init__(self, context, robot: RobotModel, b: float, sim_start_s: float | None = None, seed: int = 1):
        import rclpy

        self.node = rclpy.create_node("faults_harness", context=context, enable_rosout=False,
                                      start_parameter_services=False)
        self.robot = robot
        n = robot.n
        self.pub_joints = self.node.create_publisher(JointState, "/joint_states", QOS_HIGH_RATE)
        self.pub_markers = self.node.create_publisher(PoseStamped, "/base_marker/pose", QOS_HIGH_RATE)
        self.pub_clock = self.node.create_publisher(Clock, "/clock", QOS_HIGH_RATE)
        self.sub_commands = self.node.create_subscription(Float64MultiArray, "/effort_controller/commands",
                                                          lambda _m: None, QOS_DEEP, raw=True)
        self.sub_diagnostics = self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda _m: None,
                                                             QOS_RELIABLE)
        self.sub_base = self.node.create_subscription(Odometry, "/flexbase/base_state", lambda _m: None, QOS_DEEP,
                                                      raw=True)
        #: the estimator's base states: (when it sent them, their stamp, pose covariance[0]; -1: lost)
        self.base_states: list[tuple[float, float, float]] = []
        self.param_client = self.node.create_client(SetParameters, "/controller/set_parameters")
        self.joint_wire = PatchedMessage(JointState(name=list(robot.arm_joint_names),
                                                    position=sentinels("position", n).tolist(),
                                                    velocity=[0.0] * n, effort=[0.0] * n), {"position": n})
        marker = PoseStamped()
        marker.header.frame_id = "world"
        marker.pose.orientation.w = 1.0
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = sentinels("position", 3)
        self.marker_wire = PatchedMessage(marker, {"position": 3})
        self.clock_wire = PatchedMessage(Clock(), {})
        self.marker_at_b = marker_origin_from_model(robot) + robot.base_axes @ np.array([b])
        self.rng = np.random.default_rng(seed)
        self.q = Q_HELD.copy()
        self.sim = sim_start_s is not None
        self._sim_offset = (sim_start_s - time.monotonic()) if self.sim else 0.0
        self.commands = Commands()
        self.controller: list[tuple[float, float, dict[str, str]]] = []  # (received wall, stamp, values)
        self.estimator: list[tuple[float, float, dict[str, str]]] = []
        self.markers_sent: list[float] = []  # wall times

    def now(self) -> float:
        """The nodes' clock: the system clock, or the simulated one this harness publishes."""
        return self._sim_offset + time.monotonic() if self.sim else time.time()

    def jump_clock_to(self, t_s: float) -> None:
        self._sim_offset = t_s - time.monotonic()

    def run(self, duration_s: float, *, markers: bool = True, joints: bool = True) -> None:
        """Publish for duration_s: /clock (simulation time), the joint states and the markers, each tick."""
        deadline = time.monotonic()
        end = deadline + duration_s
        while deadline < end:
            now = self.now()
            if self.sim:
                self.pub_clock.publish(self.clock_wire.render(now))
            if joints:
                self.pub_joints.publish(self.joint_wire.render(now, position=self.q))
            if markers:
                position = self.marker_at_b + self.rng.normal(0.0, MARKER_NOISE_M, 3)
                # noted before it goes out: whatever the nodes make of it is published later than this
                self.markers_sent.append(time.time())
                self.pub_markers.publish(self.marker_wire.render(now - LATENCY_S, position=position))
            self.collect()
            deadline += TICK_S
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.01:
                deadline = time.monotonic()

    def collect(self) -> None:
        self.commands.take_from(self.sub_commands)
        while (taken := self.sub_base.handle.take_message(Odometry, True)) is not None:
            fields_ = read_odometry(taken[0])
            self.base_states.append((taken[1]["source_timestamp"] * 1e-9, fields_.stamp_s,
                                     float(fields_.pose_covariance[0])))
        while (taken := self.sub_diagnostics.handle.take_message(DiagnosticArray, False)) is not None:
            msg = taken[0]
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                if st.name.endswith("control loop"):
                    self.controller.append((time.time(), stamp, values))
                elif st.name.endswith("base estimator"):
                    self.estimator.append((time.time(), stamp, values))

    def listen(self, duration_s: float) -> None:
        """Only read the outputs for duration_s."""
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.collect()
            time.sleep(0.002)

    def wait_for(self, condition, timeout_s: float, kind: str = "controller", before_s: float = math.inf,
                 **run_kwargs) -> dict[str, str]:
        """Keep publishing until a status of that node received from now on, stamped before before_s (its
        clock), satisfies condition; it."""
        source = self.controller if kind == "controller" else self.estimator
        seen = len(source)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.run(0.02, **run_kwargs)
            for _, stamp, values in source[seen:]:
                if stamp < before_s and condition(values):
                    return values
            seen = len(source)
        last = source[-1][2] if source else {}
        raise AssertionError(f"the {kind}'s /diagnostics never satisfied the condition; last: {last}")

    def latest(self, kind: str = "controller", timeout_s: float = 5.0) -> dict[str, str]:
        """A status of that node received from now on (keeps publishing)."""
        source = self.controller if kind == "controller" else self.estimator
        seen = len(source)
        deadline = time.monotonic() + timeout_s
        while len(source) == seen and time.monotonic() < deadline:
            self.run(0.01)
        assert len(source) > seen, f"no /diagnostics from the {kind} within {timeout_s} s"
        return source[-1][2]

    def set_parameters(self, **values: str) -> None:
        """Set string parameters of /controller while the robot keeps publishing; assert they were accepted."""
        import rclpy

        request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_STRING, string_value=value)) for name, value in values.items()])
        assert self.param_client.wait_for_service(timeout_sec=10.0), "no /controller/set_parameters"
        future = self.param_client.call_async(request)
        executor = rclpy.executors.SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        deadline = time.monotonic() + 10.0
        while not future.done() and time.monotonic() < deadline:
            self.run(0.005)
            executor.spin_once(timeout_sec=0)
        executor.remove_node(self.node)
        assert future.done(), "no answer from /controller/set_parameters"
        assert all(result.successful for result in future.result().results), future.result().results

    def commands_between(self, start_wall: float, end_wall: float) -> np.ndarray:
        sent = np.array(self.commands.sent_s)
        tau = np.array(self.commands.tau).reshape(-1, 7)
        return tau[(sent >= start_wall) & (sent < end_wall)]

    def commands_in_mode(self, mode: str, settle_cycles: int, start_wall: float, end_wall: float) -> np.ndarray:
        """The commands sent in [start_wall, end_wall) that the controller computed in ``mode`` alone, settled
        (by its cycle counters on /diagnostics: see test_bad_input.cycle_windows)."""
        seq, sent, tau = self.commands.since(0)
        keep = in_mode(self.windows(), seq, mode, settle_cycles)
        return tau[keep & (sent >= start_wall) & (sent < end_wall)]

    def stale_spells(self, start_wall: float, end_wall: float) -> list[tuple[float, float]]:
        """(from, to) where no base state the estimator had sent was younger than base_state_timeout_s: what
        the controller had, at best, was stale then (an estimator held up by a busy machine), wall clock."""
        spells = []
        for (_, stamp, _), (sent_next, _, _) in itertools.pairwise(self.base_states):
            if sent_next >= start_wall and stamp <= end_wall and sent_next - stamp > BASE_TIMEOUT_S:
                spells.append((stamp + BASE_TIMEOUT_S, sent_next))
        return spells

    def windows(self) -> list[tuple[int, int, frozenset[str]]]:
        """The controller's modes per run of commands between its statuses (test_bad_input.cycle_windows)."""
        return cycle_windows([values for _, _, values in self.controller])

    def sent_at(self, seq: int) -> float:
        """When the controller sent its first command numbered seq or later (the publisher's source timestamp)."""
        numbers = np.array(self.commands.seq)
        index = min(int(np.searchsorted(numbers, seq)), len(numbers) - 1)
        return self.commands.sent_s[index]

    def first_window(self, mode: str, after_wall: float) -> tuple[float, float] | None:
        """(first, last send time) of the first run of commands between two statuses, sent after after_wall, in
        which the controller counted cycles of ``mode``: its first such cycle was sent within them."""
        for first, last, grew in self.windows():
            if mode in grew and self.sent_at(last) > after_wall:
                return max(self.sent_at(first), after_wall), self.sent_at(last)
        return None


# ---------------------------------------------------------------------------- processes


def _params(tmp: Path, name: str, text: str) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(text)
    return path


def _controller_file(tmp: Path, law: str, sim_time: bool) -> Path:
    return _params(tmp, "controller", f"""
controller:
  ros__parameters:
    law: {law}
    model_file: {MODEL}
    use_sim_time: {str(sim_time).lower()}
    diagnostics_period_s: {DIAGNOSTICS_PERIOD_S}
    enable:
      mode: always
    safety:
      joint_state_timeout_s: {JOINT_TIMEOUT_S}
      base_state_timeout_s: {BASE_TIMEOUT_S}
    task:
      q_desired_rad: {Q_TASK.tolist()}
""")


def _estimator_file(tmp: Path, sim_time: bool) -> Path:
    return _params(tmp, "estimator", f"""
estimator:
  ros__parameters:
    model_file: {MODEL}
    use_sim_time: {str(sim_time).lower()}
    diagnostics_period_s: {DIAGNOSTICS_PERIOD_S}
    measurement_std_m: {MARKER_NOISE_M}
    # the gate, the timeouts and the health states judged here do not depend on how the filter follows
    # force jumps; the single filter's cost keeps a busy 2-core machine from holding the estimator up
    # (the default IMM's cost: docs/performance.md)
    jump_model: none
""")


def controller_process(tmp: Path, domain: int, law: str, sim_time: bool):
    args = ["-m", "flexbase_control.ros.controller", "--ros-args", "--params-file",
            str(config_dir() / "gains_table2.yaml"), "--params-file", str(_controller_file(tmp, law, sim_time))]
    return node_process(PYTHON, args, domain, tmp / "controller.log")


def estimator_process(tmp: Path, domain: int, sim_time: bool, log_name: str = "estimator", **env: str):
    args = ["-m", "flexbase_control.ros.estimator", "--ros-args", "--params-file",
            str(_estimator_file(tmp, sim_time))]
    return node_process(PYTHON, args, domain, tmp / f"{log_name}.log", **env)


def _b_held(robot: RobotModel) -> float:
    """The still base the camera sees: 2 cm below its rest point (PA's torque then differs from CI's)."""
    return float(LinearStiffness(2260.0, 1).rest_point(robot.weight_on_base())[0]) - 0.02


def _wait_running(h: Harness, law: str, timeout_s: float = 180.0) -> None:
    # generous: the first controller after a change compiles the laws (tens of seconds, longer beside a hog)
    h.wait_for(lambda d: d.get("law") == law and d.get("mode") == RUN, timeout_s)


# ---------------------------------------------------------------------------- (d) the clock jumps back


def test_a_simulation_clock_jumping_back_resets_the_timers_and_filter(tmp_path):
    domain = fresh_domain_id()
    robot = RobotModel(MODEL)
    torque = reference_torques(_b_held(robot))
    limits = mujoco_effort_limits(MODEL)
    with controller_process(tmp_path, domain, "pa", sim_time=True) as controller, \
            estimator_process(tmp_path, domain, sim_time=True) as estimator, ros_context(domain) as context:
        h = Harness(context, robot, _b_held(robot), sim_start_s=100.0)
        _wait_running(h, "pa")
        h.run(0.3)
        estimator_before = h.latest("estimator")
        controller_before = h.latest()
        old_time = h.now()
        # the clock jumps back 5 s and the robot's first joint state on the new timeline is 0.1 s late:
        # meanwhile the last joint state (stamped 5 s "ahead") must count as stale, not as fresh
        h.jump_clock_to(old_time - 5.0)
        jump_wall = time.time()
        h.run(0.1, markers=False, joints=False)
        resumed_wall = time.time()
        h.q = Q_AFTER
        h.run(0.3)
        after = h.wait_for(lambda d: d.get("mode") == RUN, 20.0, before_s=old_time - 0.5)
        run_again_wall = time.time()
        estimator_after = h.wait_for(lambda d: d.get("health") == "ok", 20.0, kind="estimator",
                                     before_s=old_time - 0.5)
        # on the new timeline the estimate still goes lost without markers, and the controller then
        # holds the arm where the new joint states put it (CI at Q_AFTER)
        h.run(0.1)
        dropout_wall = time.time()
        h.run(0.5, markers=False)
        settle = ramp_cycles(torque[FALLBACK](Q_AFTER), torque[SAFE](Q_AFTER), torque[RUN](Q_AFTER))
        # a harness held up past joint_state_timeout_s rightly puts the controller in the safe mode for a while:
        # keep the markers off until it has reported enough settled cycles of the fallback (generous deadline)
        deadline = time.monotonic() + 20.0
        while len(h.commands_in_mode(FALLBACK, settle, dropout_wall, time.time())) < 30 \
                and time.monotonic() < deadline:
            h.run(0.05, markers=False)
        end_dropout_wall = time.time()
        _wait_running(h, "pa", 20.0)
        assert controller.poll() is None and estimator.poll() is None
    for name in ("controller", "estimator"):
        assert_clean(tmp_path / f"{name}.log")
    seq, _, tau = h.commands.since(0)
    largest = check_commands(seq, tau, limits)

    safe = h.commands_between(jump_wall + 0.05, resumed_wall)
    assert len(safe) > 0 and np.abs(safe - torque[SAFE](Q_HELD)).max() <= ATOL_NM, \
        "the joint state of the old timeline was used as fresh after the clock jumped back"
    # judged by the mode the controller reports per cycle, not by when this harness thinks it should be in it
    held = h.commands_in_mode(FALLBACK, settle, dropout_wall, end_dropout_wall)
    assert len(held) > 0 and np.abs(held - torque[FALLBACK](Q_AFTER)).max() <= ATOL_NM, \
        "no CI hold of the new arm position when the estimate was lost on the new timeline"
    assert int(estimator_after["clock_resets"]) - int(estimator_before["clock_resets"]) == 1
    assert int(estimator_after.get("internal_errors", "0")) == 0
    grown = {k: v - counters(controller_before, "fault ").get(k, 0) for k, v in counters(after, "fault ").items()}
    for topic in ("/joint_states", "/flexbase/base_state", "/flexbase/momentum"):
        # jumps beyond StampGuard.reset_after_backwards_s reset the guards: nothing refused as "backwards"
        assert grown.get(f"fault {topic} stamp_backwards", 0) == 0, grown
    report(f"clock jumped back 5 s: controller in run on the new timeline {run_again_wall - resumed_wall:.2f} s "
           f"(wall) after the joint states resumed; estimator clock_resets +1; controller faults since: "
           f"{ {k: v for k, v in grown.items() if v} }; largest torque change per cycle {largest:.4f} N m "
           f"(limit {MAX_STEP_NM:.4f})")


# ---------------------------------------------------------------------------- (b) the sim bridge dies


def test_the_sim_bridge_killed_and_restarted_puts_the_controller_in_safe_mode_and_back(tmp_path):
    domain = fresh_domain_id()
    # this process keeps the default transports (shared memory and UDP): its Fast DDS loaded its profiles with
    # its first participant, so a context made now cannot take the UDP-only profile (docs/safety.md)
    presets = ["--params-file", str(config_dir() / "gains_table2.yaml"),
               "--params-file", str(config_dir() / "scenario_release.yaml")]
    controller_args = ["-m", "flexbase_control.ros.controller", "--ros-args", *presets,
                       "-p", "use_sim_time:=false", "-p", "diagnostics_period_s:=0.05",
                       # the bridge paces itself against the wall clock: on a loaded machine 5 ms (the preset) is
                       # missed now and then; the SIGKILL is not a late joint state, 20 ms still tells them apart
                       "-p", f"safety.joint_state_timeout_s:={JOINT_TIMEOUT_S}"]
    bridge_args = ["-m", "sim_bridge.node", "--ros-args", *presets, "-p", "sim_time:=false", "-p", "pacing:=realtime"]
    log = tmp_path / "controller.log"
    hold_text = "holding the pose with CI"
    with node_process(PYTHON, controller_args, domain, log) as controller, ros_context(domain) as context:
        listener = Harness(context, RobotModel(MODEL), 0.0)  # it only listens here
        # both bridges talk over UDP only (UDP_ONLY): a writer of Fast DDS's shared memory whose reader was
        # SIGKILLed may block for its port's health check (1-2 s, docs/safety.md), the middleware's answer, not
        # the controller's
        with node_process(PYTHON, bridge_args, domain, tmp_path / "bridge1.log", **UDP_ONLY) as bridge:
            deadline = time.monotonic() + 60
            # holding the pose, and this process discovered (it hears the commands and the diagnostics)
            while not (log_times(log, hold_text) and listener.commands.seq and listener.controller) \
                    and time.monotonic() < deadline:
                assert controller.poll() is None and bridge.poll() is None, log.read_text()
                listener.listen(0.1)
            assert log_times(log, hold_text) and listener.controller, log.read_text()
            listener.listen(1.0)
            bridge.send_signal(signal.SIGKILL)
            killed = time.time()
            bridge.wait(10)
        listener.listen(1.0)
        # the mode it reports once it has a status from after the kill to send (a busy machine delays that): safe,
        # and safe in every status after that one until a new bridge runs
        deadline = time.monotonic() + 20.0
        while not [v for _, stamp, v in listener.controller if stamp > killed + JOINT_TIMEOUT_S and
                   v["mode"] == SAFE] and time.monotonic() < deadline:
            listener.listen(0.1)
        statuses = [v["mode"] for _, stamp, v in listener.controller if stamp > killed + JOINT_TIMEOUT_S]
        mode_without_bridge = statuses[statuses.index(SAFE):] if SAFE in statuses else statuses
        safe_window = listener.first_window(SAFE, killed)
        safe_lines = log_times(log, "SAFE MODE", after=killed)
        # (over UDP too: Fast DDS's shared memory may deliver nothing between a participant started after another
        # was SIGKILLed and the others, as for the restarted estimator below)
        for attempt in range(1, RESTART_ATTEMPTS + 1):
            restarted = time.time()
            bridge_log = tmp_path / f"bridge{1 + attempt}.log"
            with node_process(PYTHON, bridge_args, domain, bridge_log, **UDP_ONLY) as bridge:
                deadline = time.monotonic() + 30
                # Until discovery has matched the bridge's command subscription, the bridge holds t = 0 and repeats
                # its state every 0.1 s: the controller holds for the 20 ms after each and is in safe mode in
                # between. Judged from the first hold after the bridge has taken a command (it steps from then on).
                while not (log_times(bridge_log, "/effort_controller/commands: commands flowing")
                           and log_times(log, hold_text, after=restarted)) and time.monotonic() < deadline:
                    assert controller.poll() is None and bridge.poll() is None, log.read_text()
                    listener.listen(0.1)
                held_again = log_times(log, hold_text, after=restarted)
                stepping = log_times(bridge_log, "/effort_controller/commands: commands flowing")
                if not stepping and attempt < RESTART_ATTEMPTS:
                    # the controller got the new bridge's joint states, the bridge none of its commands in 30 s:
                    # the middleware did not match a participant started after a SIGKILLed one (docs/safety.md)
                    warnings.warn(f"restarted bridge {attempt} got no command in 30 s over UDP (Fast DDS did not "
                                  "match it): starting another", stacklevel=1)
                    continue
                assert stepping, f"the new bridge took no command:\n{bridge_log.read_text()[-3000:]}"
                while not log_times(log, hold_text, after=stepping[0]) and time.monotonic() < deadline:
                    listener.listen(0.1)
                listener.listen(0.2)
                first_status = listener.latest()
                listener.listen(2.0)
                last_status = listener.latest()
                assert controller.poll() is None and bridge.poll() is None
                break
        listener.node.destroy_node()
    assert_clean(log)
    seq, _, tau = listener.commands.since(0)
    largest = check_commands(seq, tau, mujoco_effort_limits("miro_linear_guide.xml"))
    assert mode_without_bridge and set(mode_without_bridge) == {SAFE}, mode_without_bridge
    assert safe_lines, "no SAFE MODE line after the bridge was killed"
    assert safe_window is not None, "no safe-mode cycle after the bridge was killed"
    # The first safe cycle was sent by the end of the first run of commands (between two statuses) that had one,
    # and before the SAFE MODE line (logged in a later cycle, or later still behind the log throttle: never
    # earlier). Both bounds: under stress-ng this process once received no command and no status for 2 s after the
    # SIGKILL (one window spanning 2 s; likely Fast DDS's shared memory, as in the estimator-killed test), and the
    # line alone is late whenever a safe-mode episode of a bridge held up by the load was logged just before.
    latency = min(safe_window[1], safe_lines[0]) - killed
    late = f"safe mode {latency:.3f} s after the bridge was killed ({safe_window}, {safe_lines})"
    if latency > 0.2 + 0.05 and machine_busy():
        # beside stress-ng --cpu 1 the controller once sent nothing for 1.0 s after the
        # SIGKILL and no status for 2.0 s after that (docs/safety.md): a stall of the process, not of its
        # watchdog, which a quiet machine still holds to the bound
        warnings.warn(f"{late}: the machine is busy (load {os.getloadavg()[0]:.1f})", stacklevel=1)
        assert latency <= 5.0, late
    else:
        assert latency <= 0.2 + 0.05, late
    assert held_again, "the controller did not hold the pose again with the new bridge"
    # mostly holding over the last 2 s: a loaded machine may still delay a joint state beyond the timeout, and a
    # Fast DDS port opened by the bridge's first /diagnostics was seen to stall it once for 0.33 s (docs/safety.md)
    grown = {mode: int(last_status[f"cycles_in_{mode}"]) - int(first_status[f"cycles_in_{mode}"])
             for mode in ("safe", "hold", "fallback", "run")}
    assert grown["hold"] > 0.5 * sum(grown.values()), grown
    report(f"sim bridge killed: safe mode sent by {1e3 * latency:.1f} ms after the SIGKILL (joint state timeout "
           f"{1e3 * JOINT_TIMEOUT_S:g} ms); holding the pose again {held_again[0] - restarted:.2f} s after the new "
           f"bridge was started (cycles over the last 2 s {grown}); {len(tau)} commands, largest change per "
           f"cycle {largest:.4f} N m (limit {MAX_STEP_NM:.4f})")


# ---------------------------------------------------------------------------- (a), (c): camera and estimator


@dataclass
class System:
    """Estimator and controller processes (wall clock) fed by one harness."""

    harness: Harness
    controller: object
    estimators: list
    tmp: Path
    domain: int
    torque: dict
    limits: np.ndarray


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    domain = fresh_domain_id()
    robot = RobotModel(MODEL)
    with controller_process(tmp, domain, "lvd", sim_time=False) as controller, ros_context(domain) as context:
        # over UDP: it is SIGKILLed below, and a shared-memory writer of a killed reader may block (docs/safety.md)
        with estimator_process(tmp, domain, sim_time=False, **UDP_ONLY) as estimator:
            harness = Harness(context, robot, _b_held(robot))
            system = System(harness, controller, [estimator], tmp, domain, reference_torques(_b_held(robot)),
                            mujoco_effort_limits(MODEL))
            _wait_running(harness, "lvd")
            yield system
            harness.node.destroy_node()
    for path in tmp.glob("*.log"):
        assert_clean(path)


@pytest.mark.parametrize("law", ["lvd", "ivd", "pa"])
def test_marker_dropouts_fall_back_to_ci_only_once_the_estimate_is_lost(system, law):
    h = system.harness
    h.set_parameters(law=law)
    _wait_running(h, law)
    h.run(0.3)
    first = len(h.commands.seq)
    hold = system.torque[FALLBACK](Q_HELD)
    figures = []
    for dropout_s in (0.2, 2.0):
        estimator_before, before = h.latest("estimator"), h.latest()
        last_marker = h.markers_sent[-1]
        h.run(dropout_s, markers=False)
        h.run(0.6)
        after = h.wait_for(lambda d, running=law: d.get("mode") == RUN and d.get("law") == running, 20.0)
        estimator_after = h.latest("estimator")
        entered = {health: int(estimator_after[f"entered_{health}"]) - int(estimator_before[f"entered_{health}"])
                   for health in ("degraded", "lost")}
        gap = h.markers_sent[h.markers_sent.index(last_marker) + 1] - last_marker
        resumed = last_marker + gap
        fallback_cycles = int(after["cycles_in_fallback"]) - int(before["cycles_in_fallback"])
        # markers the estimator refused as too old for its history: it was held up (a busy machine), and what it
        # accepted may then be further apart than what this harness sent
        late = sum(int(estimator_after.get(key, 0)) - int(estimator_before.get(key, 0))
                   for key in ("fault /base_marker/pose stale_stamp", "late_dropped"))
        published = [t for t, _, _ in h.base_states if last_marker <= t <= resumed + 0.1]
        stall = max(np.diff(published), default=0.0)
        if gap < LOST_TIMEOUT_S - 0.02 and entered["lost"] and (late or gap + stall > LOST_TIMEOUT_S):
            # the estimator held up past history_s or lost_timeout_s - gap: lost rightly (no marker accepted for
            # lost_timeout_s), so the short dropout cannot be judged as one
            figures.append(f"{1e3 * gap:.0f} ms gap: estimator held up ({late} markers refused as late, "
                           f"{1e3 * stall:.0f} ms without a publication): lost, not judged")
        elif gap < LOST_TIMEOUT_S - 0.02:
            # short of lost_timeout_s the estimate is only degraded: the law keeps running
            assert entered["degraded"] >= 1 and entered["lost"] == 0, (entered, late, stall)
            sent = [cov0 for t, _, cov0 in h.base_states if last_marker <= t <= resumed]
            assert sent and min(sent) >= 0.0, "a lost base estimate was published during a short dropout"
            # the controller falls back on a degraded estimate only where the estimator was held up past
            # base_state_timeout_s (the controller then had nothing fresh: stale, rightly CI)
            stale = h.stale_spells(last_marker, time.time())
            assert fallback_cycles == 0 or stale, (gap, fallback_cycles)
            figures.append(f"{1e3 * gap:.0f} ms gap: estimate degraded, never lost, "
                           + (f"{fallback_cycles} cycles of fallback in {len(stale)} spells of a held-up estimator"
                              if fallback_cycles else "no fallback"))
        elif gap > LOST_TIMEOUT_S + 0.02:
            assert entered["lost"] == 1, entered
            # When the controller changed mode, from its cycle counters between two statuses (DIAGNOSTICS_PERIOD_S
            # apart) and when it sent those commands: its log lines are throttled, and come late on a busy machine.
            # (after any spell of a held-up estimator before lost_timeout_s: the controller rightly fell back then)
            stale = [end for start, end in h.stale_spells(last_marker, last_marker + LOST_TIMEOUT_S)
                     if start < last_marker + LOST_TIMEOUT_S]
            fell_window = h.first_window(FALLBACK, max([last_marker, *stale]))
            assert fell_window is not None, "no fallback after the markers stopped"
            run_window = h.first_window(RUN, fell_window[1])
            assert run_window is not None, f"never {law} again after the markers resumed"
            fell = (fell_window[0] - last_marker, fell_window[1] - last_marker)
            left = (run_window[0] - resumed, run_window[1] - resumed)
            # not before lost_timeout_s (nor the law before the first new marker), and soon after each
            assert fell[1] >= LOST_TIMEOUT_S - 0.005 and fell[0] <= LOST_TIMEOUT_S + 0.3, fell
            assert left[1] >= 0.0 and left[0] <= 0.5, left
            settle = ramp_cycles(hold, system.torque[SAFE](Q_HELD), system.torque[RUN](Q_HELD))
            held = h.commands_in_mode(FALLBACK, settle, last_marker, resumed)
            assert len(held) > 0 and np.abs(held - hold).max() <= ATOL_NM, \
                "not CI holding the pose while the estimate was lost"
            safe_cycles = int(after["cycles_in_safe"]) - int(before["cycles_in_safe"])
            if safe_cycles:  # this harness held up past joint_state_timeout_s: safe mode, rightly
                figures.append(f"(harness stalls: {safe_cycles} safe-mode cycles)")
            figures.append(f"{1e3 * gap:.0f} ms gap: lost, fallback {1e3 * fell[0]:.0f}-{1e3 * fell[1]:.0f} ms after "
                           f"the last marker, {law} again {1e3 * left[0]:.0f}-{1e3 * left[1]:.0f} ms after the first "
                           f"new one ({fallback_cycles} cycles of CI)")
        else:  # a harness held up for tens of ms made the gap too close to lost_timeout_s to say
            figures.append(f"{1e3 * gap:.0f} ms gap: too close to lost_timeout_s to judge")
    seq, _, tau = h.commands.since(first)
    largest = check_commands(seq, tau, system.limits)
    assert system.controller.poll() is None
    report(f"marker dropouts under {law}: " + "; ".join(figures)
           + f"; largest change per cycle {largest:.4f} N m (limit {MAX_STEP_NM:.4f})")


def test_the_estimator_killed_falls_back_to_ci_and_a_new_one_resumes(system):
    h, log = system.harness, system.tmp / "controller.log"
    h.set_parameters(law="pa")
    _wait_running(h, "pa")
    h.run(0.3)
    first = len(h.commands.seq)
    estimator = system.estimators[-1]
    estimator.send_signal(signal.SIGKILL)
    killed = time.time()
    # joint states go on while the process dies: waiting for it first stalled them past the 5 ms timeout, and the
    # SAFE MODE line that followed held the FALLBACK line back by the log throttle (entered looked 1 s late)
    h.run(1.0)
    estimator.wait(10)
    try:
        h.wait_for(lambda d: d.get("mode") == FALLBACK, 20.0)
    except AssertionError:
        # Beside stress-ng in a full run, the controller once received none of this harness's joint states for
        # the 20 s after the SIGKILL, and rightly stayed in the safe mode (no fault counted: nothing arrived).
        # Fast DDS drops a killed participant when its lease (20 s by default) runs out; the cause is not
        # established (docs/safety.md). Only that case waits longer; the fallback is still required.
        modes = {v["mode"] for _, stamp, v in h.controller if stamp > killed + 1.0}
        if modes != {SAFE}:
            raise
        warnings.warn("no joint state reached the controller in the 20 s after the estimator's SIGKILL (safe "
                      "mode throughout): waiting up to 60 s more for the fallback", stacklevel=1)
        h.wait_for(lambda d: d.get("mode") == FALLBACK, 60.0)
    fallbacks = log_times(log, "FALLBACK to CI", after=killed)
    assert fallbacks, "no FALLBACK line after the estimator was killed"
    # when it fell back: from the controller's cycle counters and when it sent those commands (its log line is
    # throttled behind a SAFE MODE line of a harness held up on a busy machine)
    fell_window = h.first_window(FALLBACK, killed)
    assert fell_window is not None
    entered = fell_window[1] - killed  # the first fallback cycle was sent by then
    settle = ramp_cycles(system.torque[FALLBACK](Q_HELD), system.torque[SAFE](Q_HELD), system.torque[RUN](Q_HELD))
    # CI holding the pose in every settled cycle the controller reports as fallback (a stalled harness puts it in
    # the safe mode for a while, rightly); keep the estimator away until it has reported enough of them
    deadline = time.monotonic() + 20.0
    while len(h.commands_in_mode(FALLBACK, settle, killed, time.time())) < 30 and time.monotonic() < deadline:
        h.run(0.05)
    held = h.commands_in_mode(FALLBACK, settle, killed, time.time())
    assert len(held) > 0 and np.abs(held - system.torque[FALLBACK](Q_HELD)).max() <= ATOL_NM
    # the new estimator talks over UDP only: Fast DDS's shared-memory transport may deliver nothing to a
    # participant started after another was SIGKILLed (eProsima/Fast-DDS#5053, #5469), a fault of the
    # middleware, not of the fallback and resume checked here. Before UDP_ONLY really left shared memory out
    # (docs/safety.md), new estimators received no marker for 60 s, 180 s, and three in a row in one run, as a
    # new bridge once got no command: so another is started, up to RESTART_ATTEMPTS in all, as the bridge test does.
    for attempt in range(1, RESTART_ATTEMPTS + 1):
        started = time.time()
        name = f"estimator{1 + attempt}"
        with estimator_process(system.tmp, system.domain, sim_time=False, log_name=name,
                               **UDP_ONLY) as new_estimator:
            system.estimators.append(new_estimator)
            try:
                _wait_running(h, "pa", RESTART_WAIT_S)
            except AssertionError:
                took_markers = log_times(system.tmp / f"{name}.log", "base estimate ok")
                if attempt == RESTART_ATTEMPTS:
                    if took_markers:
                        raise
                    # In a quiet full run all three new estimators once received no marker (their logs end at
                    # "waiting for the first message"): the middleware delivered nothing to them, and the resume
                    # cannot be judged. What can: the controller stayed off PA with no estimate (docs/safety.md).
                    statuses = [v for _, stamp, v in h.controller if stamp > started]
                    assert statuses and all(v["mode"] in (FALLBACK, SAFE) for v in statuses), statuses[-1:]
                    warnings.warn(f"none of the {RESTART_ATTEMPTS} estimators started after the SIGKILL received a "
                                  "marker (Fast DDS did not match them): the resume is not checked in this run; "
                                  "the controller stayed off PA (fallback or safe mode), as it must", stacklevel=1)
                    resumed = None
                    break
                warnings.warn(f"restarted estimator {attempt}: the controller not running pa on it in "
                              f"{RESTART_WAIT_S:g} s over UDP ("
                              + ("it took markers, its estimates did not reach the controller" if took_markers
                                 else "it received no marker")
                              + ": Fast DDS did not match it): starting another", stacklevel=1)
                continue
            resumed = log_times(log, "running pa", after=started)
            h.run(0.3)
            assert new_estimator.poll() is None
            break
    seq, _, tau = h.commands.since(first)
    largest = check_commands(seq, tau, system.limits)
    assert system.controller.poll() is None
    # PA stopped on the stale estimate in time: the first cycle of fallback, or of the safe mode, was sent within
    # the first window that had one, late for certain only if that window began after the bound (its end bounds
    # it only while the statuses come on time). The safe mode counts: this harness's joint states once stopped
    # for 1.0 s at the kill (the controller refused the first one after as 1.0 s stale), and the controller
    # rightly went from PA to the safe mode, and to fallback only once joint states came again.
    left = min(w for w in (fell_window, h.first_window(SAFE, killed)) if w is not None)
    assert left[0] - killed <= BASE_TIMEOUT_S + 0.2 + DIAGNOSTICS_PERIOD_S, (left, fell_window)
    report(f"estimator killed: PA left {1e3 * (left[0] - killed):.0f}-{1e3 * (left[1] - killed):.0f} ms after the "
           f"SIGKILL, fallback by {1e3 * entered:.0f} ms (base_state_timeout_s "
           f"{BASE_TIMEOUT_S}); "
           + (f"pa again {resumed[0] - started:.2f} s after a new estimator was started (process start-up "
              "included)" if resumed else "no new estimator matched")
           + f"; largest change per cycle {largest:.4f} N m (limit {MAX_STEP_NM:.4f})")
    print("\n" + "\n".join(REPORT))
