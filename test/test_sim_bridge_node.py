# SPDX-License-Identifier: BSD-3-Clause
"""The sim_bridge node over DDS, and the ROS-free scenario builder it shares with the offline experiment.

Node tests run ``python -m sim_bridge.node`` as a process on a ROS domain of their own (localhost
discovery) and talk to it from a probe node in the test process that polls its subscriptions
with take_message (no executor, so the probe keeps up with 3 kHz). References are independent
of the bridge: the MJCF's torque limits read with MuJoCo, the camera's noise model, finite
differences of the base truth, wall-clock time, and a second run of the same lockstep scenario.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import yaml

from flexbase_control.paths import resolve_model
from sim_bridge.camera import CameraConfig
from sim_bridge.scenario import DEFAULTS, ScenarioError, camera_config, scenario_plant

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
DT = 1.0 / 3000.0
COMMANDS = "/effort_controller/commands"
FAULT_KEY = f"fault {COMMANDS} "


# ----- helpers ----------------------------------------------------------------------------------


def model_limits(model_file: str) -> tuple[list[str], np.ndarray]:
    """Arm joint names and torque limits straight from the MJCF (hinge joints, actuatorfrcrange)."""
    model = mujoco.MjModel.from_xml_path(str(resolve_model(model_file)))
    names, limits = [], []
    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            names.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j))
            limits.append(model.jnt_actfrcrange[j][1])
    return names, np.array(limits)


def base_origin_at_zero(model_file: str) -> np.ndarray:
    """World position of the base body with the base slide joints at 0 (the marker at b = 0)."""
    model = mujoco.MjModel.from_xml_path(str(resolve_model(model_file)))
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_kinematics(model, data)
    return data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base")].copy()


@contextlib.contextmanager
def bridge(tmp_path: Path, domain: int, params: dict[str, Any], scenario: str = "disturbance",
           name: str = "bridge") -> Iterator[subprocess.Popen]:
    """The bridge as a process with the scenario preset and ``params`` (sim_bridge section) on top."""
    from rosutil import ros_env, stop

    extra = tmp_path / f"{name}.yaml"
    extra.write_text(yaml.safe_dump({"sim_bridge": {"ros__parameters": params}}))
    log_path = tmp_path / f"{name}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.node", "--ros-args", "--params-file",
             str(CONFIG / f"scenario_{scenario}.yaml"), "--params-file", str(extra)],
            env=ros_env(domain), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            stop(proc)
            print(f"--- {name} log (exit code {proc.returncode}) ---\n{log_path.read_text()[-3000:]}")


class Probe:
    """The test's side of the topics: subscriptions polled with take_message, plus publishers."""

    def __init__(self, context: Any, depth: int = 1000):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from flexbase_control.ros.common import QOS_HIGH_RATE, QOS_RELIABLE

        self.node = rclpy.create_node(f"probe_{os.getpid()}", context=context)
        # a deep queue so that nothing the bridge sends is lost between two polls
        deep = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.types = {"/joint_states": JointState, "/base_marker/pose": PoseStamped,
                      "/flexbase/sim/base_truth": Odometry, "/clock": Clock, "/diagnostics": DiagnosticArray}
        self.subs = {topic: self.node.create_subscription(kind, topic, lambda _m: None,
                                                          QOS_RELIABLE if topic == "/diagnostics" else deep)
                     for topic, kind in self.types.items()}
        self.Float64MultiArray = Float64MultiArray
        self.Odometry = Odometry
        self.command_pub = self.node.create_publisher(Float64MultiArray, COMMANDS, QOS_HIGH_RATE)
        self.base_state_pub = self.node.create_publisher(Odometry, "/flexbase/base_state", QOS_HIGH_RATE)
        self.diagnostics: list[dict[str, str]] = []

    def take(self, topic: str) -> list[tuple[Any, dict]]:
        """Every message waiting on ``topic`` as (message, rmw info)."""
        sub, kind, out = self.subs[topic], self.types[topic], []
        while (taken := sub.handle.take_message(kind, False)) is not None:
            out.append(taken)
        if topic == "/diagnostics":
            for msg, _info in out:
                for st in msg.status:
                    if st.name == "sim_bridge":
                        self.diagnostics.append({kv.key: kv.value for kv in st.values})
        return out

    def status_from(self, sim_s: float, timeout_s: float = 10.0) -> dict[str, str]:
        """The bridge's newest /diagnostics status, once one that reports simulated time sim_s or later has come.

        /diagnostics is reliable, and a reliable sample lost on the way is sent again only after its writer's
        next heartbeat, seconds later: on a busy machine a status can come long after it was published."""
        def arrived() -> bool:
            self.take("/diagnostics")
            return any(float(d["sim_time_s"]) >= sim_s for d in self.diagnostics)

        assert wait_for(arrived, timeout_s, poll_s=0.01), f"no /diagnostics from sim_bridge from t = {sim_s:.3f} s on"
        return self.diagnostics[-1]

    def command(self, values: Any) -> None:
        """Publish one effort command (bytes are sent as they are: a broken message)."""
        if isinstance(values, bytes):
            self.command_pub.publish(values)
            return
        self.command_pub.publish(self.Float64MultiArray(data=[float(x) for x in values]))

    def close(self) -> None:
        """Destroy the probe node."""
        self.node.destroy_node()


@contextlib.contextmanager
def probe_on(domain: int) -> Iterator[Probe]:
    """A probe in an rclpy context of the test process on ``domain``."""
    from rosutil import test_context

    with test_context(domain) as context:
        probe = Probe(context)
        try:
            yield probe
        finally:
            probe.close()


def stamp_s(msg: Any) -> float:
    """header.stamp (or Clock.clock) in seconds."""
    stamp = msg.clock if hasattr(msg, "clock") else msg.header.stamp
    return stamp.sec + 1e-9 * stamp.nanosec


def wait_for(condition, timeout_s: float, poll_s: float = 0.001) -> bool:
    """Poll ``condition`` until it holds or timeout_s passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return condition()


# ----- the scenario builder (no ROS) -------------------------------------------------------------


def _preset(name: str) -> dict[str, Any]:
    from flexbase_control.study.config import node_parameters

    return node_parameters([CONFIG / f"scenario_{name}.yaml"], "sim_bridge")


def test_release_scenario_holds_the_base_at_its_offset_and_lets_it_go_at_the_release_time():
    params = _preset("release")
    plant = scenario_plant(params)
    offset = np.asarray(params["initial.base_offset_m"])
    np.testing.assert_array_equal(plant.b, plant.b_rest + offset)
    np.testing.assert_array_equal(plant.q_m, params["initial.q_m_rad"])
    release_s = params["release.time_s"]
    while plant.time_s < release_s - 1e-9:
        plant.step()
        assert plant.held
        np.testing.assert_array_equal(plant.b, plant.b_rest + offset)
    for _ in range(30):
        plant.step()
    assert not plant.held and plant.released_at_s == pytest.approx(release_s, abs=DT)
    # below its rest point the spring pushes the base back up: k |offset| of net force at first
    assert plant.db[0] > 0


def test_disturbance_scenario_applies_the_force_of_eq_26():
    params = _preset("disturbance")
    plant = scenario_plant(params)
    model = mujoco.MjModel.from_xml_path(str(resolve_model(params["model_file"])))
    (force,) = plant.ee_forces
    assert force.omega_rad_s == pytest.approx(math.sqrt(2260.0 / model.body_subtreemass[0]), rel=1e-12)
    assert force.start_s == params["disturbance.start_s"] and force.amplitude_n == 10.0
    assert force.direction == (0.0, 0.0, 1.0) and not plant.held
    np.testing.assert_array_equal(plant.b, plant.b_rest)
    given = scenario_plant({**params, "disturbance.omega_rad_s": 3.0, "disturbance.direction": [0.0, 3.0, 4.0]})
    assert given.ee_forces[0].omega_rad_s == 3.0 and given.ee_forces[0].direction == pytest.approx((0, 0.6, 0.8))


@pytest.mark.parametrize("name", ["release", "disturbance"])
def test_scenario_plant_is_the_plant_of_the_offline_experiment(name):
    from flexbase_control.study.experiment import Scenario, build_plant

    scenario = Scenario.load(name)
    ours, theirs = scenario_plant(scenario.bridge), build_plant(scenario)
    for plant in (ours, theirs):
        plant.set_torque(np.linspace(-2.0, 2.0, plant.n))
        for _ in range(int(0.6 / DT)):  # past the release of the release scenario
            plant.step()
    np.testing.assert_array_equal(ours.b, theirs.b)
    np.testing.assert_array_equal(ours.q_m, theirs.q_m)
    assert ours.ee_forces == theirs.ee_forces and ours.held == theirs.held


@pytest.mark.parametrize(("override", "named"), [
    ({"scenario": "tornado"}, "scenario"),
    ({"model_file": "no_such_robot.xml"}, "model_file"),
    ({"stiffness.k_n_per_m": -1.0}, "stiffness.k_n_per_m"),
    ({"stiffness.k_n_per_m": 10.0}, "stiffness"),  # too weak to carry the robot
    ({"stiffness.type": "cubic"}, "stiffness.c_per_m2"),
    ({"rate_hz": 1000.0}, "rate_hz"),
    ({"rate_hz": -5.0}, "rate_hz"),
    ({"initial.q_m_rad": [0.0] * 6}, "initial.q_m_rad"),
    ({"initial.q_m_rad": [9.0] * 7}, "initial.q_m_rad"),
    ({"initial.base_offset_m": [0.0]}, "initial.base_offset_m"),
    ({"disturbance.direction": [0.0, 0.0, 0.0]}, "disturbance.direction"),
    ({"disturbance.frame": "moon"}, "disturbance.frame"),
    ({"disturbance.amplitude_n": float("nan")}, "disturbance.amplitude_n"),
    ({"guide_stiction_n": -1.0}, "guide_stiction_n"),
    ({"scenario": "release", "release.time_s": -1.0}, "release.time_s"),
])
def test_bad_scenario_parameters_are_refused_by_name(override, named):
    with pytest.raises(ScenarioError, match=rf"^{named.replace('.', '[.]')}"):
        scenario_plant({**_preset("disturbance"), **override})


def test_camera_parameters_take_flat_dropout_windows_and_refuse_bad_values():
    config = camera_config({"camera.seed": 4, "camera.forced_dropouts": [0.5, 0.6, 1.0, 1.5], "other": 1})
    assert config == CameraConfig(seed=4, forced_dropouts=((0.5, 0.6), (1.0, 1.5)))
    with pytest.raises(ScenarioError, match=r"^camera\.forced_dropouts"):
        camera_config({"camera.forced_dropouts": [0.5, 0.6, 1.0]})
    with pytest.raises(ScenarioError, match=r"^camera\.latency_s"):
        camera_config({"camera.latency_s": -1.0})
    assert DEFAULTS["rate_hz"] == 3000.0


def test_the_node_module_imports_no_control_law_coordinates_or_estimator():
    code = "import sys, sim_bridge.node; print(' '.join(m for m in sys.modules if m.startswith('flexbase_control')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    forbidden = {m for m in loaded if m.split(".")[1:2] in (["laws"], ["coordinates"], ["estimation"],
                                                             ["controller"], ["experiment"])}
    assert not forbidden, f"sim_bridge.node imports {forbidden}"
    assert "flexbase_control.ros.common" in loaded


# ----- the node over DDS -------------------------------------------------------------------------


@pytest.mark.ros
def test_realtime_rates_clock_base_truth_and_marker(tmp_path):
    from rosutil import fresh_domain_id, machine_busy, stop

    domain = fresh_domain_id()
    noise = 0.0005  # camera.noise_std_m of the preset
    busy_before = machine_busy()
    with probe_on(domain) as probe, bridge(tmp_path, domain, {"start_on_command": False}) as proc:
        assert wait_for(lambda: probe.take("/joint_states"), 30.0), "no /joint_states from the bridge"
        time.sleep(0.5)  # past the start-up transient of the process
        for topic in probe.types:
            probe.take(topic)
        got: dict[str, list] = {topic: [] for topic in probe.types}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5:
            for topic in got:
                got[topic].extend(probe.take(topic))
            time.sleep(0.002)
        wall = time.monotonic() - t0
        assert proc.poll() is None
        # a status from after the window: it reports a real-time factor over a whole diagnostics period
        last = probe.status_from(stamp_s(got["/joint_states"][-1][0]))
        code = stop(proc, sig=15)  # SIGTERM ends it cleanly too
    assert code == 0

    def sent_at(topic: str) -> np.ndarray:
        """When the bridge published each message (DDS source timestamps, wall clock), s."""
        return np.array([info["source_timestamp"] for _msg, info in got[topic]]) * 1e-9

    js = np.array([stamp_s(m) for m, _ in got["/joint_states"]])
    clock = np.array([stamp_s(m) for m, _ in got["/clock"]])
    markers = [m for m, _ in got["/base_marker/pose"]]
    truth = [m for m, _ in got["/flexbase/sim/base_truth"]]
    def published(topic: str) -> int:
        """How many the bridge published from the first to the last one taken here: its publication sequence
        numbers, so that messages this probe's reader lost while the machine held the probe up still count."""
        numbers = [info.get("publication_sequence_number") for _msg, info in got[topic]]
        assert None not in numbers, f"{topic}: the middleware gave no publication sequence numbers"
        return numbers[-1] - numbers[0] + 1

    js_sent = sent_at("/joint_states")
    rates = {topic: (published(topic) - 1) / np.ptp(sent_at(topic)) for topic in got if topic != "/diagnostics"}
    rtf = np.ptp(js) / np.ptp(js_sent)
    jitter = np.abs(np.diff(js_sent) - DT)
    print(f"published rates {({k: round(v) for k, v in rates.items()})} Hz over {wall:.1f} s, real-time factor "
          f"{rtf:.4f}, period jitter p50 {np.percentile(jitter, 50) * 1e6:.0f} us, p99 "
          f"{np.percentile(jitter, 99) * 1e6:.0f} us, max {jitter.max() * 1e6:.0f} us")
    # one message per 1/3000 s of simulated time, nothing skipped, never ahead of the wall clock
    steps = np.diff(js)
    assert np.mean(np.abs(steps - DT) < 1e-8) > 0.99, "consecutive joint states are not 1/3000 s apart"
    assert rtf < 1.01 and rates["/joint_states"] < 1.01 * 3000 and rates["/clock"] < 1.01 * 3000
    assert rates["/base_marker/pose"] < 1.01 * 1000 and rates["/flexbase/sim/base_truth"] < 1.01 * 1000
    # keeping up needs the CPU: with other work filling the two cores only a warning
    in_time = (rtf > 0.9 and rates["/joint_states"] > 0.8 * 3000 and rates["/clock"] > 0.8 * 3000
               and rates["/base_marker/pose"] > 0.8 * 1000 and rates["/flexbase/sim/base_truth"] > 0.8 * 1000)
    if busy_before:
        if not in_time:
            warnings.warn(f"sim_bridge fell behind real time on a busy machine (load {os.getloadavg()[0]:.1f}): "
                          f"real-time factor {rtf:.2f}", stacklevel=1)
    else:
        assert in_time, f"the bridge did not keep up: real-time factor {rtf:.3f}, rates {rates}"
    # /clock: every step, and the joint states are stamped with it
    assert np.all(np.diff(clock) > 0) and np.mean(np.abs(np.diff(clock) - DT) < 1e-8) > 0.99
    on_grid = lambda t: np.abs(t * 3000 - np.round(t * 3000)).max() < 1e-5  # noqa: E731
    assert on_grid(js) and on_grid(clock)
    # each joint state carries the stamp of the /clock published just before it in the same step. Pairs are
    # found by the bridge's publication order (source times and sequence numbers), not by the stamps, so
    # that /clock messages this probe's reader lost (a busy machine) leave joint states unpaired, not
    # mismatched, and a stamp off by a step cannot pass
    clock_sent = sent_at("/clock")
    clock_seq = np.array([info["publication_sequence_number"] for _msg, info in got["/clock"]])
    before = np.searchsorted(clock_sent, js_sent, side="right") - 1  # the newest /clock sent before each
    paired = (before >= 0) & (before + 1 < len(clock))
    nxt = np.minimum(before + 1, len(clock) - 1)
    # ... whose successor was taken too and was sent after the joint state: it is the same step's /clock
    paired &= (clock_seq[nxt] == clock_seq[before] + 1) & (clock_sent[nxt] >= js_sent)
    assert paired.sum() > 1000, f"only {paired.sum()} joint states paired with their step's /clock"
    assert np.array_equal(np.round(js[paired] * 1e9), np.round(clock[before[paired]] * 1e9))
    # camera and truth at 1 kHz of simulated time
    marker_t = np.array([stamp_s(m) for m in markers])
    truth_t = np.array([stamp_s(m) for m in truth])
    assert np.mean(np.abs(np.diff(marker_t) - 1e-3) < 1e-8) > 0.99
    assert np.mean(np.abs(np.diff(truth_t) - 1e-3) < 1e-8) > 0.99
    # the truth's velocity is the derivative of its position (central differences, 1 ms apart)
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in truth])
    vel = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in truth])
    ok = np.abs(np.diff(truth_t) - 1e-3) < 1e-8
    central = ok[1:] & ok[:-1]
    fd = (pos[2:] - pos[:-2]) / 2e-3
    assert np.abs(vel).max() > 1e-3, "the base should move: the arm falls without commands"
    # (loose: the falling arm hits its joint limits)
    np.testing.assert_allclose(fd[central], vel[1:-1][central], atol=0.02 * np.abs(vel).max())
    # the marker is the base origin (S b from the unstretched spring) plus the camera's noise
    origin = base_origin_at_zero("miro_flexbase_3d.xml")
    truth_at = dict(zip(np.round(truth_t * 1e9).astype(np.int64), pos, strict=True))
    residuals = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                          - (origin + truth_at[round(t * 1e9)])
                          for m, t in zip(markers, marker_t, strict=True) if round(t * 1e9) in truth_at])
    assert len(residuals) > 1000
    assert np.abs(residuals.mean(axis=0)).max() < 4 * noise / math.sqrt(len(residuals))
    np.testing.assert_allclose(residuals.std(axis=0), noise, rtol=0.15)
    assert last["pacing"] == "realtime" and 0.0 < float(last["real_time_factor"]) < 1.05
    print("bridge diagnostics:", {k: last[k] for k in ("rate_hz", "period_jitter_p99_us", "compute_p50_us",
                                                       "compute_p99_us", "deadline_misses", "resyncs")})


@pytest.mark.ros
def test_holds_the_last_command_and_brakes_within_5_ms_of_the_timeout(tmp_path):
    from rosutil import fresh_domain_id, machine_busy

    names, limits = model_limits("miro_flexbase_3d.xml")
    joints = names[::-1]  # commands and joint states in a non-default order
    limits_msg = limits[::-1]
    command = np.array([3.0, -2.0, 1.0, -0.5, 0.25, -500.0, 0.1])  # the sixth beyond its limit: clamped
    busy_before = machine_busy()
    expected = np.clip(command, -limits_msg, limits_msg)
    assert expected[5] == -limits_msg[5]
    domain = fresh_domain_id()
    with probe_on(domain) as probe, bridge(tmp_path, domain, {"joints": joints}) as proc:
        # start_on_command: the run stands at t = 0 until the first command
        assert wait_for(lambda: probe.take("/joint_states"), 30.0)
        time.sleep(0.3)
        # the state at t = 0 is repeated every 0.1 s; beside stress-ng none came within 0.3 s once, so a
        # held-up bridge is given up to 10 s for the next (what is checked is its stamp, not its timing)
        held: list = []
        wait_for(lambda: held.extend(msg for msg, _ in probe.take("/joint_states")) or held, 10.0, 0.01)
        assert held and all(stamp_s(m) == 0.0 for m in held), "the run should stand at t = 0 before a command"
        assert list(held[-1].name) == joints and not np.any(held[-1].effort)
        taken, sent_until = [], time.monotonic() + 1.0
        last_sent, sent, sends_s = 0.0, 0, []
        while time.monotonic() < sent_until:
            if time.monotonic() - last_sent > 0.0005:
                sending_ns = time.time_ns()
                probe.command(command)
                last_sent, sent = time.monotonic(), sent + 1
                sends_s.append(last_sent)
                # the last send lies between the two: a probe held up right after it returns from the send
                last_sending_ns, last_sent_ns = sending_ns, time.time_ns()
            taken.extend(probe.take("/joint_states"))
            time.sleep(0.0002)
        sending_ended_s = time.monotonic()
        time.sleep(0.1)
        taken.extend(probe.take("/joint_states"))
        last = probe.status_from(stamp_s(taken[-1][0]))
        assert proc.poll() is None
    states = [msg for msg, _ in taken]
    efforts = np.array([m.effort for m in states])
    running = np.array([stamp_s(m) for m in states]) > 0.05
    assert running.sum() > 1000
    matches = np.all(np.abs(efforts - expected) < 1e-12, axis=1)
    print(f"effort = command in {matches[running].mean():.4f} of {running.sum()} joint states")
    brakes = np.all(efforts == 0.0, axis=1)  # a command late by 5 ms on a loaded machine
    assert np.all((matches | brakes)[running]), "a torque other than the command or zero reached the joints"
    # how many depends on how often this Python probe itself falls 5 ms behind (a loaded machine: a quarter of
    # the second was seen braked); a tenth of the second's joint states carrying the command shows it held
    assert matches[running].sum() >= 300, "the held command is not what the joints get"
    # in realtime pacing the timeout runs on the wall clock: compare when the bridge published
    # (DDS source timestamps) with when the last command left the probe (same system clock), which lies between
    # last_sending_ns and last_sent_ns. The joint states that carry the command from then on are the last
    # command's (a probe held up before its last send can find the brakes on already, from the command before:
    # those zeros come first, and end with it; one held up after it finds the command's joint states published
    # before it read the clock again).
    published_ns = np.array([info["source_timestamp"] for _m, info in taken])
    tail = published_ns > last_sending_ns
    assert last["brakes_on"] == "True" and int(last["command_timeouts"]) >= 1
    assert 100 < int(last["commands_received"]) <= sent
    # this process held up at the end of its sending for longer than the bridge's timeout: between two sends in
    # the last 20 ms (the probe braked the bridge itself, and only the last command, one best-effort message,
    # could carry the joint states after it), or after its last send (a process starved that long also stops
    # taking its joint states in, and best effort can drop what no longer fits in the meantime)
    sends_s = np.array(sends_s)
    final = sends_s >= sends_s[-1] - 0.020
    end_gap_s = max(float(np.diff(sends_s[final]).max(initial=0.0)), sending_ended_s - sends_s[-1])
    probe_held_up = end_gap_s > 0.005
    if not np.any(matches & tail):
        # commands and joint states are best effort, as a controller's are: on a starved machine, or with this
        # probe held up, the last command or the few joint states that carried it can be lost on the way; the
        # bridge's status above says its brakes came on all the same
        assert busy_before or machine_busy() or probe_held_up, (
            f"the last command never reached the joints (the probe's longest hold-up at the end of its sending: "
            f"{1e3 * end_gap_s:.1f} ms)")
        assert tail.any(), "no joint state came after the last command"
        warnings.warn(f"the last command's joint states never came, on a busy machine (the probe's longest hold-up "
                      f"at the end of its sending: {1e3 * end_gap_s:.1f} ms)", stacklevel=1)
        return
    last_held = np.flatnonzero(matches & tail)[-1]
    zero = brakes & (np.arange(len(taken)) > last_held)
    assert zero.any(), "the torque was not zeroed after the commands stopped"
    first_zero = np.argmax(zero)
    delay_s = (published_ns[first_zero] - last_sent_ns) * 1e-9  # at most the delay after the last send
    delay_from_sending_s = (published_ns[first_zero] - last_sending_ns) * 1e-9  # at least that delay
    print(f"zero torque published {1e3 * delay_s:.2f}-{1e3 * delay_from_sending_s:.2f} ms (wall) after the last "
          "command was sent")
    # held until the 5 ms timeout (one lost command allowed), zero within 5 ms after it; brakes stay on
    assert 0.005 - 0.001 <= delay_from_sending_s
    assert brakes[first_zero:].all()
    # the bridge's own steps show a stall: a gap of more than 10 ms between its joint states after the last
    # command (it publishes one every 0.33 ms) means it was starved of CPU, and reacted late like any watchdog
    window = published_ns[tail & (published_ns <= published_ns[first_zero])]
    stalled = np.diff(np.concatenate([[last_sending_ns], window])).max() > 10e6
    if delay_s > 0.005 + 0.005 and (busy_before or stalled):
        warnings.warn(f"zero torque only {1e3 * delay_s:.1f} ms after the last command on a busy machine",
                      stacklevel=1)
    else:
        assert delay_s <= 0.005 + 0.005


@pytest.mark.ros
def test_bad_commands_never_reach_the_plant_and_are_counted(tmp_path):
    from rclpy.serialization import serialize_message
    from rosutil import fresh_domain_id, truncated
    from std_msgs.msg import Float64MultiArray

    good = np.full(7, 0.5)
    bad = {"wrong_length": [1.0] * 6, "empty": [], "non_finite": [float("nan")] + [0.0] * 6,
           "huge_values": [1.0e9] * 7,
           "malformed": truncated(bytes(serialize_message(Float64MultiArray(data=[0.25] * 7))))}
    inf_command = [0.0] * 6 + [float("inf")]
    domain = fresh_domain_id()
    sent = dict.fromkeys(bad, 0)
    with probe_on(domain) as probe, bridge(tmp_path, domain, {"command_timeout_s": 0.05}) as proc:
        assert wait_for(lambda: probe.take("/joint_states"), 30.0)
        states = []
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 1.5:
            kind = list(bad)[k % len(bad)]
            probe.command(good)
            time.sleep(0.002)
            probe.command(bad[kind] if k % 8 != 7 else inf_command)
            sent[kind if k % 8 != 7 else "non_finite"] += 1
            time.sleep(0.002)
            states.extend(msg for msg, _ in probe.take("/joint_states"))
            k += 1
        states.extend(msg for msg, _ in probe.take("/joint_states"))
        time.sleep(0.2)
        assert proc.poll() is None, "the bridge died"
        # still stepping after the bad input; a status from after that step has counted every command sent
        later = []
        assert wait_for(lambda: later.extend(probe.take("/joint_states")) or later, 1.0)
        last = probe.status_from(stamp_s(later[-1][0]))
    efforts = np.array([m.effort for m in states if stamp_s(m) > 0])
    assert len(efforts) > 1000 and np.all(np.isfinite(efforts))
    ok = np.all(efforts == good, axis=1) | np.all(efforts == 0.0, axis=1)
    assert ok.all(), f"efforts other than the good command or zero: {efforts[~ok][:3]}"
    # the good commands between the bad ones keep the torque on: every change from the good command to
    # zero torque is a timeout the bridge counted (a bridge or a sender stalled beyond 50 ms on a busy
    # machine), and such timeouts need 50 ms each without a fresh command, so there can be at most one
    # per 50 ms sent; a bad command that put the brakes on would make one every 4 ms
    is_good = np.all(efforts == good, axis=1)
    braked = int(np.count_nonzero(is_good[:-1] & ~is_good[1:]))
    timeouts = int(last["command_timeouts"])
    assert braked <= timeouts <= 1.5 / 0.05 + 2, f"{braked} changes to zero torque, {timeouts} timeouts counted"
    assert is_good.any()
    counted = {kind: int(last.get(FAULT_KEY + kind, 0)) for kind in sent}
    print("sent", sent, "counted", counted)
    # keep-last(1): a command overwritten before the bridge's next step is never seen, so not all need
    # be counted on a busy machine; none may be counted twice. Good and bad commands alternate 2 ms
    # apart, so the share of the good ones the bridge held measures that loss in this very run.
    held = int(last["commands_received"])
    assert 0 < held <= k
    for kind, n in sent.items():
        assert 0 < counted[kind] <= n, f"{kind}: {counted[kind]} counted of {n} sent"
    assert sum(counted.values()) >= 0.5 * held / k * sum(sent.values()), f"{counted} of {sent}; {held} of {k} held"
    assert int(last["commands_refused"]) == sum(counted.values())
    log = (tmp_path / "bridge.log").read_text()
    assert f"{COMMANDS}: refused input (wrong_length)" in log
    assert log.count("refused input (wrong_length)") < sent["wrong_length"] / 4, "fault log not throttled"


def _lockstep_run(tmp_path: Path, name: str, params: dict[str, Any], stop_answering_at_s: float = math.inf,
                  estimator_delay_s: float = 0.001) -> dict[str, Any]:
    """One lockstep run with the probe as controller (a PD on the joints) and estimator (marker -> base state)."""
    from rosutil import fresh_domain_id

    q0 = np.array(DEFAULTS["initial.q_m_rad"])
    domain = fresh_domain_id()
    joints, markers, events, answers = [], [], [], {}
    with probe_on(domain) as probe, bridge(tmp_path, domain, {"pacing": "lockstep",
                                                               "lockstep.joint_state_subscribers": 1, **params},
                                           scenario="release", name=name) as proc:
        deadline = time.monotonic() + 60.0
        first = last = None
        while proc.poll() is None and time.monotonic() < deadline:
            busy = False
            for msg, _info in probe.take("/base_marker/pose"):
                busy = True
                markers.append((stamp_s(msg), msg.pose.position.x, msg.pose.position.y, msg.pose.position.z))
                time.sleep(estimator_delay_s)  # a slow estimator: the bridge must wait for it
                answer = probe.Odometry()
                answer.header = msg.header
                # stamped at the step that delivered the marker (capture + the camera's 1 ms latency), as the
                # estimator's prediction to now is: that is the answer the bridge waits for
                delivered_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + 1_000_000
                answer.header.stamp.sec, answer.header.stamp.nanosec = divmod(delivered_ns, 1_000_000_000)
                answer.pose.pose.position = msg.pose.position
                # before: the bridge may answer within publish()
                events.append(("base_state", time.time_ns(), delivered_ns * 1e-9))
                probe.base_state_pub.publish(answer)
            for msg, info in probe.take("/joint_states"):
                busy = True
                t = stamp_s(msg)
                events.append(("joint_state", info["source_timestamp"], t))
                if t in answers:
                    continue  # a repeat of the initial state: answered already
                q, dq = np.asarray(msg.position), np.asarray(msg.velocity)
                joints.append((t, *q, *dq, *msg.effort))
                if t < stop_answering_at_s:
                    answers[t] = -30.0 * (q - q0) - 1.0 * dq + 0.5
                    events.append(("command", time.time_ns(), t))
                    probe.command(answers[t])
                first = first or time.monotonic()
                last = time.monotonic()
            if not busy:
                time.sleep(2e-5)
        probe.take("/diagnostics")
        code = proc.wait(10.0)
    return {"code": code, "joints": np.array(joints), "markers": np.array(markers), "events": events,
            "answers": answers, "wall_s": (last or 0) - (first or 0), "diagnostics": probe.diagnostics,
            "log": (tmp_path / f"{name}.log").read_text()}


@pytest.mark.ros
def test_lockstep_steps_on_each_answer_and_repeats_exactly(tmp_path):
    params = {"duration_s": 0.2, "release.time_s": 0.05}
    runs = [_lockstep_run(tmp_path, f"lockstep{i}", params) for i in range(2)]
    _names, limits = model_limits("miro_linear_guide.xml")
    for run in runs:
        assert run["code"] == 0, "the bridge should exit cleanly after duration_s"
        joints = run["joints"]
        # one state per step from t = 0 to duration_s, none skipped or repeated
        np.testing.assert_allclose(joints[:, 0], np.arange(len(joints)) * DT, atol=1e-9)
        assert len(joints) == round(0.2 / DT) + 1
        # the torque over [t_k, t_k+1] is the (clamped) answer to the state of t_k
        for k in range(len(joints) - 1):
            expected = np.clip(run["answers"][joints[k, 0]], -limits, limits)
            np.testing.assert_array_equal(joints[k + 1, 15:22], expected)
        # one round trip per step: the joint state of a marker's step goes out with the marker, and a slow
        # estimator is waited for: no later step's joint state is sent before its answer
        events = run["events"]
        sent = {t: ts for kind, ts, t in events if kind == "joint_state"}
        for kind, answered_ns, delivered in events:
            if kind == "base_state":
                step = min(sent, key=lambda t: abs(t - delivered))
                assert abs(step - delivered) < 1e-6, "no joint state went out with the marker"
                later = [ts for t, ts in sent.items() if t > step + 1e-6]
                assert not later or min(later) > answered_ns, "a joint state left before the estimator answered"
        assert len(run["markers"]) == round(0.2 / 1e-3)  # captures at 0..199 ms, each delivered 1 ms later
        print(f"lockstep: {len(joints)} steps in {run['wall_s']:.2f} s wall, "
              f"real-time factor {0.2 / run['wall_s']:.2f}")
    np.testing.assert_array_equal(runs[0]["joints"], runs[1]["joints"])
    np.testing.assert_array_equal(runs[0]["markers"], runs[1]["markers"])
    # the base was released and moved: the runs are not trivially equal
    assert np.ptp(runs[0]["markers"][:, 3]) > 1e-3


@pytest.mark.ros
def test_lockstep_command_timeout_counts_simulated_time(tmp_path):
    stop_at = 0.05
    run = _lockstep_run(tmp_path, "lockstep_timeout", {"duration_s": 0.1, "lockstep.command_wait_s": 0.05},
                        stop_answering_at_s=stop_at)
    assert run["code"] == 0
    joints = run["joints"]
    t, effort = joints[:, 0], joints[:, 15:22]
    np.testing.assert_allclose(np.diff(t), DT, atol=1e-9)  # simulation-time stamps, also when paced
    last_answered = max(run["answers"])
    zero = ~np.any(effort, axis=1) & (t > last_answered)
    first_zero = t[np.argmax(zero)]
    print(f"lockstep: zero torque {1e3 * (first_zero - last_answered):.3f} ms (simulated) after the last answer")
    # held for 5 ms of simulated time after the last answer, then zero: exactly, to one step
    assert 0.005 < first_zero - last_answered <= 0.005 + 2 * DT
    held = (t > last_answered) & (t < first_zero)
    np.testing.assert_array_equal(effort[held], np.tile(effort[np.argmax(t > last_answered)], (held.sum(), 1)))
    assert zero[np.argmax(zero):].all()
    assert "no answer on /effort_controller/commands" in run["log"]


#: (parameter the refusal must name, parameters that make the node refuse to start)
BAD_PARAMETERS = [
    ("pacing", {"pacing": "as_fast_as_you_can"}),
    ("command_timeout_s", {"command_timeout_s": -1.0}),
    ("joints", {"joints": ["joint1", "joint2"]}),
    ("joints", {"joints": [1, 2, 3]}),  # not names
    ("camera.noise_std_m", {"camera.noise_std_m": -1.0}),
    ("camera.seed", {"camera.seed": -3}),
    ("model_file", {"model_file": "no_such_robot.xml"}),
    ("initial.q_m_rad", {"initial.q_m_rad": [0.0, 0.0]}),
    ("release.time_s", {"release.time_s": "soon"}),  # wrong type
    ("sim_time", {"pacing": "lockstep", "sim_time": False}),
    ("base_truth_rate_hz", {"base_truth_rate_hz": 5000.0}),
    ("duration_s", {"duration_s": -1.0}),
    ("lockstep.command_wait_s", {"lockstep.command_wait_s": 0.0}),
    ("stiffness", {"stiffness": {"k_n_per_m": 10.0}}),  # too weak to carry the robot
    ("disturbance.direction", {"disturbance.direction": [0.0, 0.0, 0.0]}),
]


@pytest.mark.parametrize(("name", "params"), BAD_PARAMETERS, ids=[f"{n}={p}" for n, p in BAD_PARAMETERS])
def test_bad_parameters_stop_the_node_at_start_naming_the_parameter(name, params, tmp_path, capsys, monkeypatch):
    from rosutil import fresh_domain_id

    from sim_bridge.node import main

    monkeypatch.setenv("ROS_DOMAIN_ID", str(fresh_domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"sim_bridge": {"ros__parameters": params}}))
    code = main(["sim_bridge", "--ros-args", "--params-file", str(CONFIG / "scenario_disturbance.yaml"),
                 "--params-file", str(path)])
    assert code == 2
    assert f"cannot start: {name}:" in capsys.readouterr().err


@pytest.mark.ros
def test_a_refused_start_exits_the_process_with_code_2(tmp_path):
    from rosutil import fresh_domain_id, ros_env

    procs = {}
    for name, params in (BAD_PARAMETERS[0], BAD_PARAMETERS[7]):
        path = tmp_path / f"{name}.yaml"
        path.write_text(yaml.safe_dump({"sim_bridge": {"ros__parameters": params}}))
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.node", "--ros-args", "--params-file",
             str(CONFIG / "scenario_disturbance.yaml"), "--params-file", str(path)],
            env=ros_env(fresh_domain_id()), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for name, proc in procs.items():
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2, f"{name}: exit code {proc.returncode}\n{out}"
        assert f"cannot start: {name}:" in out, f"{name} not named:\n{out}"
