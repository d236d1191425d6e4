# SPDX-License-Identifier: BSD-3-Clause
"""The nodes as managed (lifecycle) nodes over DDS: transitions, refusals, the controller's handover, the bag.

Each node runs as a process started with ``autostart:=false`` and is driven through its lifecycle
services by flexbase_control.ros.lifecycle.LifecycleClient (what ``flexbase-lifecycle`` uses) or by the
command line itself. Behaviour is judged by states, counters, stamps and the commands' values, never by
how long something took.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosutil import UDP_ONLY, fresh_domain_id, node_process, ros_env, run_until
from rosutil import test_context as ros_context
from test_controller_node import Q_HELD, Harness

from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.paths import config_dir
from flexbase_control.ros import lifecycle
from flexbase_control.ros.lifecycle import LifecycleClient

pytestmark = pytest.mark.ros

#: every node's console script and the parameters it needs to configure without a partner
NODES = {
    "controller": ("controller", ["-p", "model_file:=miro_linear_guide.xml", "-p", "use_sim_time:=false"]),
    "estimator": ("estimator", ["-p", "model_file:=miro_linear_guide.xml"]),
    "sim_bridge": ("sim_bridge", ["--params-file", str(config_dir() / "scenario_release.yaml"), "-p",
                                  "pacing:=realtime", "-p", "sim_time:=false"]),
    "recorder": ("recorder", []),
}
#: (transition, state it leads to) of a full cycle through the life cycle, and the transitions each state refuses
CYCLE = [("configure", "inactive"), ("activate", "active"), ("deactivate", "inactive"), ("activate", "active"),
         ("deactivate", "inactive"), ("cleanup", "unconfigured"), ("configure", "inactive")]
REFUSED = {"unconfigured": ("activate", "deactivate", "cleanup"), "inactive": ("configure", "deactivate"),
           "active": ("configure", "activate", "cleanup")}
RATE_HZ = 3000.0
MAX_RATE_NM_PER_S = 2000.0  # the schema's default of safety.max_effort_rate_nm_per_s


@pytest.fixture()
def client():
    """A LifecycleClient on a domain of the test's own: (client, domain id)."""
    domain = fresh_domain_id()
    with ros_context(domain) as context:
        node = rclpy.create_node("lifecycle_test", context=context, enable_rosout=False)
        lifecycle = LifecycleClient(node, timeout_s=60.0)
        try:
            yield lifecycle, domain, context
        finally:
            lifecycle.close()
            node.destroy_node()


def _node_args(name: str, tmp_path: Path) -> list[str]:
    args = ["--ros-args", *NODES[name][1], "-p", "autostart:=false"]
    if name == "recorder":
        args += ["-p", f"output_dir:={tmp_path / 'bag'}"]
    return args


@pytest.mark.parametrize("name", sorted(NODES))
def test_every_transition_of_every_node_and_every_wrong_one_refused(client, tmp_path, name):
    """unconfigured -> inactive -> active -> inactive -> active -> inactive -> unconfigured -> inactive -> finalized,
    each wrong transition refused on the way (the state unchanged), and the process ends after shutdown."""
    lifecycle, domain, _ = client
    log = tmp_path / f"{name}.log"
    with node_process(NODES[name][0], _node_args(name, tmp_path), domain, log, **UDP_ONLY) as proc:
        lifecycle.wait_for(name, 60.0)
        assert lifecycle.get_state(name) == "unconfigured"
        state = "unconfigured"
        for transition, goal in CYCLE:
            for wrong in REFUSED[state]:
                result = lifecycle.change_state(name, wrong)
                assert not result.success and result.state == state, (name, state, wrong, result)
            offered = {label for label, _ in lifecycle.available_transitions(name)}
            assert transition in offered and not offered & set(REFUSED[state]), (state, offered)
            result = lifecycle.change_state(name, transition)
            assert result.success and result.state == goal, (name, transition, result,
                                                             (tmp_path / f"{name}.log").read_text())
            state = goal
        assert lifecycle.change_state(name, "shutdown").success
        assert proc.wait(30) == 0, (tmp_path / f"{name}.log").read_text()
    if name == "recorder":  # activated twice: two bags, each closed (metadata written) by its deactivate
        assert (tmp_path / "bag" / "metadata.yaml").exists() and (tmp_path / "bag_2" / "metadata.yaml").exists()


def test_a_configure_with_a_bad_parameter_fails_with_the_reason_and_stays_unconfigured(client, tmp_path):
    """flexbase-lifecycle set controller configure: exit 1, the parameter named; the node stays unconfigured."""
    lifecycle, domain, _ = client
    args = ["--ros-args", "-p", "autostart:=false", "-p", "lifecycle.handover_s:=-1.0"]
    with node_process("controller", args, domain, tmp_path / "controller.log", **UDP_ONLY) as proc:
        lifecycle.wait_for("controller", 60.0)
        cli = subprocess.run([sys.executable, "-m", "flexbase_control.cli.lifecycle", "set", "controller",
                              "configure"], env=ros_env(domain), capture_output=True, text=True, timeout=120)
        assert cli.returncode == 1, cli
        assert "lifecycle.handover_s" in cli.stderr, cli.stderr
        assert lifecycle.get_state("controller") == "unconfigured"
        assert proc.poll() is None  # refused, not ended
        get = subprocess.run([sys.executable, "-m", "flexbase_control.cli.lifecycle", "get", "controller"],
                             env=ros_env(domain), capture_output=True, text=True, timeout=60)
        assert get.returncode == 0 and get.stdout.strip() == "unconfigured", get
    assert "configure refused: lifecycle.handover_s" in (tmp_path / "controller.log").read_text()


def _gravity_torque(q: np.ndarray) -> np.ndarray:
    """The torque the controller's first command holds the arm with: gravity where it stands (base at rest)."""
    robot = RobotModel("miro_linear_guide.xml")
    b_rest = LinearStiffness(2260.0, robot.nb).rest_point(robot.weight_on_base())
    coords = Coordinates(robot)
    coords.update(robot.full_q(b_rest, q), np.zeros(robot.nv), with_transform=False)
    return coords.g[robot.nb:]


def _within_rate_limit(commands: list[tuple[float, np.ndarray, float]]) -> float:
    """The largest ratio of a step between two received commands to what the rate limit allows over the cycles
    between their source stamps (> 1: a step beyond the limit)."""
    worst = 0.0
    for (_, a, ta), (_, b, tb) in itertools.pairwise(commands):
        cycles = max(1, math.ceil((tb - ta) * RATE_HZ + 0.5))
        worst = max(worst, float(np.abs(b - a).max()) / (cycles * MAX_RATE_NM_PER_S / RATE_HZ + 1e-9))
    return worst


def _until(h: Harness, condition, limit_s: float) -> bool:
    """Run the harness (publishing and collecting) until condition() holds, commands or not; whether it held."""
    return run_until(h.run, condition, limit_s)


def test_the_controller_publishes_nothing_inactive_and_hands_over_within_the_rate_limit(client, tmp_path):
    """Inactive: no command. Activate: the first is the gravity torque where the arm stands, then the law (CI, run).
    Deactivate: the safe-mode torque within the rate limit, then nothing. Activate again: the law resumes."""
    lifecycle, domain, context = client
    params = tmp_path / "controller.yaml"
    params.write_text(f"""
controller:
  ros__parameters:
    autostart: false
    law: ci
    model_file: miro_linear_guide.xml
    diagnostics_period_s: 0.05
    lifecycle:
      handover_s: 0.2
    safety:
      joint_state_timeout_s: 0.05
    task:
      q_desired_rad: {(Q_HELD + 0.05).tolist()}
""")
    args = ["--ros-args", "--params-file", str(config_dir() / "gains_table2.yaml"), "--params-file", str(params)]
    robot = RobotModel("miro_linear_guide.xml")
    b_rest = float(LinearStiffness(2260.0, robot.nb).rest_point(robot.weight_on_base())[0])
    h = Harness(context, robot, b_rest)
    gravity = _gravity_torque(Q_HELD)

    def transition(name: str) -> None:
        # the robot keeps publishing while the controller changes state (the client spins its own node)
        future = {}

        def call() -> None:
            future["result"] = lifecycle.change_state("controller", name)

        thread = threading.Thread(target=call)
        thread.start()
        while thread.is_alive():
            h.run(0.01)
        assert future["result"].success, future["result"]

    try:
        with node_process("controller", args, domain, tmp_path / "controller.log", **UDP_ONLY):
            lifecycle.wait_for("controller", 60.0)
            transition("configure")
            h.run(0.3)
            assert not h.commands, "a command while inactive"
            assert _until(h, lambda: h.latest_diagnostics().get("lifecycle_state") == "inactive", 10.0)
            for activation in range(2):
                first = len(h.commands)
                transition("activate")
                assert h.run_until(lambda first=first: len(h.commands) > first + 600, 20.0)
                # from the gravity torque where the arm stands, one rate-limited step towards the law's
                assert np.abs(h.commands[first][1] - gravity).max() <= MAX_RATE_NM_PER_S / RATE_HZ + 1e-9
                assert h.run_until(lambda: h.latest_diagnostics().get("mode") == "run", 20.0), h.latest_diagnostics()
                law_torque = h.commands[-1][1]
                assert np.abs(law_torque - gravity).max() > 0.5  # CI pulls towards its task: not the hold torque
                transition("deactivate")
                handed_over = len(h.commands)
                h.run(0.3)
                assert len(h.commands) == handed_over, "commands after the handover"
                span = h.commands[first:handed_over]
                assert _within_rate_limit(span) <= 1.0 + 1e-6
                # the handover reached the safe-mode torque (gravity compensation; the harness's arm is still)
                np.testing.assert_allclose(span[-1][1], gravity, atol=1e-6)
                assert _until(h, lambda: h.latest_diagnostics().get("lifecycle_state") == "inactive", 10.0)
                diagnostics = h.latest_diagnostics()
                assert int(diagnostics["handovers"]) == activation + 1
                assert int(diagnostics["cycles_in_handover"]) >= 0.2 * RATE_HZ * (activation + 1) - 1
    finally:
        h.node.destroy_node()


def test_the_recorders_bag_after_a_deactivate_holds_every_message_received_before_it(client, tmp_path):
    """Reliable messages published up to the moment of deactivate: all of them in the bag it closed."""
    lifecycle, domain, context = client
    bag = tmp_path / "bag"
    args = ["--ros-args", "-p", "autostart:=false", "-p", f"output_dir:={bag}", "-p", "topics:=['/diagnostics']"]
    node = rclpy.create_node("probe", context=context, enable_rosout=False)
    count = 1500
    # reliable and deep enough to keep every message until the recorder has it
    pub = node.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(
        depth=count, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE))
    try:
        with node_process("recorder", args, domain, tmp_path / "recorder.log", **UDP_ONLY):
            lifecycle.wait_for("recorder", 60.0)
            assert lifecycle.change_state("recorder", "configure").success
            assert lifecycle.change_state("recorder", "activate").success
            deadline = time.monotonic() + 30
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            for i in range(count):
                pub.publish(DiagnosticArray(status=[DiagnosticStatus(name="probe", values=[
                    KeyValue(key="i", value=str(i))])]))
            # every message has reached the recorder's reader (acknowledged); deactivate right after, while the
            # recorder may still be writing them
            assert pub.wait_for_all_acked(rclpy.duration.Duration(seconds=30))
            result = lifecycle.change_state("recorder", "deactivate")
            assert result.success, result
            assert lifecycle.get_state("recorder") == "inactive"
            assert (bag / "metadata.yaml").exists()  # closed by deactivate, with the recorder still running
            from rosbags.highlevel import AnyReader

            from flexbase_control.bag import jazzy_typestore

            seen = []
            with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
                for conn, _t, raw in reader.messages(connections=reader.connections):
                    msg = reader.deserialize(raw, conn.msgtype)
                    seen += [int(kv.value) for st in msg.status if st.name == "probe" for kv in st.values]
            assert sorted(seen) == list(range(count))
    finally:
        node.destroy_node()


@pytest.mark.slow
def test_task_desired_from_current_holds_the_arm_where_it_is_activated(tmp_path, monkeypatch):
    """Lockstep, the base held: activated away from task.q_desired_rad, CI keeps the arm where it stood; with the
    task from the parameter (the control run) it pulls the arm towards task.q_desired_rad."""
    from flexbase_control.bag import read_bag
    from flexbase_control.study.experiment import Scenario
    from flexbase_control.study.ros_runs import run_ros
    from flexbase_control.topics import TOPIC_JOINT_STATES

    monkeypatch.setenv("ROS_DOMAIN_ID", str(fresh_domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    q_task = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])
    q_start = q_task + np.array([0.15, -0.1, 0.1, 0.15, 0.0, 0.0, 0.0])
    motion = {}
    for source in ("current", "parameter"):
        parameters = {"sim_bridge": {"initial": {"q_m_rad": q_start.tolist()}, "release": {"time_s": 100.0}},
                      "controller": {"task": {"desired_from": source}}}
        result = run_ros(Scenario.load("release"), "ci", tmp_path / source, duration_s=0.5, pacing="lockstep",
                         node_parameters=parameters)
        joints = read_bag(result.bag, [TOPIC_JOINT_STATES])[TOPIC_JOINT_STATES]
        q = joints["position"]
        np.testing.assert_allclose(q[0], q_start, atol=1e-9)
        motion[source] = float(np.abs(q - q_start).max())
        log = (result.bag.parent / "logs" / "controller.log").read_text()
        assert ("task.desired_from current: the task is the pose at q" in log) == (source == "current")
    assert motion["current"] < 0.005, motion  # held where it stood (gravity compensated, the base held)
    assert motion["parameter"] > 0.03, motion  # the task's pose pulls it across


def test_a_callback_cut_short_by_the_shutdown_ends_the_spin_and_any_other_failure_is_raised():
    """SIGINT ends the context at once: a timer that then publishes fails, which is the end, not a failure."""
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from flexbase_control.ros.lifecycle import spin_once_unless_shut_down

    for shut_down in (True, False):
        with ros_context(fresh_domain_id()) as context:
            node = rclpy.create_node("shutdown_probe", context=context, enable_rosout=False,
                                     start_parameter_services=False)
            publisher = node.create_publisher(Float64MultiArray, "/shutdown_probe", 1)
            ran = []

            def tick(_shut_down=shut_down, _context=context, _publisher=publisher, _ran=ran):
                _ran.append(True)
                if _shut_down:
                    _context.shutdown()  # what rclpy's SIGINT handler does
                    _publisher.publish(Float64MultiArray())  # raises: the publisher's context is invalid
                raise ValueError("a bug in a callback")

            node.create_timer(0.01, tick)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            if shut_down:
                deadline = time.monotonic() + 5.0
                while not ran and time.monotonic() < deadline:
                    assert spin_once_unless_shut_down(executor, context, 0.05) or ran
                assert ran and not context.ok()
            else:
                with pytest.raises(ValueError, match="a bug in a callback"):
                    for _ in range(100):
                        spin_once_unless_shut_down(executor, context, 0.05)
                node.destroy_node()


def test_a_query_whose_answer_is_lost_is_asked_again(monkeypatch):
    """Just after discovery Fast DDS can drop a service's answer (ros2/rclcpp#2760): get_state asks again."""
    from lifecycle_msgs.srv import GetState
    from rclpy.executors import SingleThreadedExecutor

    from flexbase_control.ros import lifecycle

    monkeypatch.setattr(lifecycle, "QUERY_RETRY_S", 0.5)
    with ros_context(fresh_domain_id()) as context:
        server = rclpy.create_node("fake_node", context=context, enable_rosout=False, start_parameter_services=False)

        def answer(_request, response):
            response.current_state.label = "unconfigured"
            return response

        service = server.create_service(GetState, "/fake_node/get_state", answer)
        dropped, stop = [], threading.Event()

        def serve() -> None:
            # the first request is taken and never answered, as a lost answer looks to the client
            while not dropped and not stop.is_set():
                request, _header = service.handle.service_take_request(GetState.Request)
                if request is not None:
                    dropped.append(time.monotonic())
                time.sleep(0.005)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(server)
            while not stop.is_set():
                executor.spin_once(timeout_sec=0.05)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        node = rclpy.create_node("lifecycle_client", context=context, enable_rosout=False,
                                 start_parameter_services=False)
        try:
            client = LifecycleClient(node, timeout_s=20.0)
            assert client.get_state("fake_node") == "unconfigured"
            assert len(dropped) == 1  # the first was lost, the second answered
        finally:
            stop.set()
            thread.join(timeout=5.0)
            node.destroy_node()
            server.destroy_node()


def test_activating_freezes_what_start_up_made_out_of_the_collectors_passes():
    """A full pass of the cyclic collector walks every object of the process and stops every thread meanwhile: what
    configure made (a cycle here, as a model or message types hold them) is frozen out of its passes once the node
    is activated, what the running node makes later is not, and a cleanup hands the frozen objects back."""
    import gc

    from flexbase_control.ros.lifecycle import ManagedNode

    class Probe(ManagedNode):
        def configure(self) -> None:
            self.start_up = {"cycle": []}
            self.start_up["cycle"].append(self.start_up)

    def walked(obj: object) -> bool:
        return any(o is obj for o in gc.get_objects())

    with ros_context(fresh_domain_id()) as context:
        node = Probe("freeze_probe", context=context, enable_rosout=False, start_parameter_services=False)
        try:
            assert node.trigger_configure() == lifecycle.SUCCESS
            assert walked(node.start_up)
            assert node.trigger_activate() == lifecycle.SUCCESS
            later = {"cycle": []}
            later["cycle"].append(later)
            assert not walked(node.start_up) and gc.get_freeze_count() > 0
            assert walked(later)
            assert node.trigger_deactivate() == lifecycle.SUCCESS
            assert node.trigger_cleanup() == lifecycle.SUCCESS
            assert gc.get_freeze_count() == 0 and walked(node.start_up)
        finally:
            gc.unfreeze()
            node.destroy_node()
