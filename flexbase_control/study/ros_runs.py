"""``flexbase-experiment --transport ros``: the four nodes as separate processes over DDS, one law at a time.

For each law it starts ``recorder``, ``estimator``, ``controller`` and ``sim_bridge`` with the
scenario's parameter files plus a small per-run file (the law, the pacing, the bag path),
waits until every node listens, lets the bridge run the scenario for the requested
simulated time, stops the nodes with SIGINT (the recorder last, so it closes its bag after
the last message), and writes the scenario facts into the bag's metadata. A node that dies
ends the run with an error naming it; every node's log is kept in ``DIR/<law>/logs``.

It sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of its own unless the
user gave them, so an experiment never talks to another machine or another experiment.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from flexbase_control.study.experiment import ExperimentError, RunResult, Scenario, custom_data

#: the nodes of one run, in start order: (name, module run with python -m)
NODES = (("recorder", "flexbase_control.ros.recorder"), ("estimator", "flexbase_control.ros.estimator"),
         ("controller", "flexbase_control.ros.controller"), ("sim_bridge", "sim_bridge.node"))
PACINGS = ("lockstep", "realtime")
STARTUP_TIMEOUT_S = 60.0


def ros_environment() -> dict[str, str]:
    """The environment of the node processes: localhost discovery and a domain id of this run's own."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _run_parameters(law: str, bag: Path, duration_s: float, pacing: str) -> dict:
    """The per-run parameter file: what differs between the runs of one experiment."""
    sim = {"use_sim_time": True}
    return {
        "sim_bridge": {"ros__parameters": {"pacing": pacing, "duration_s": float(duration_s), "sim_time": True,
                                           "lockstep": {"joint_state_subscribers": 3}}},
        "controller": {"ros__parameters": {**sim, "law": law,
                                           "loop": {"mode": "triggered" if pacing == "lockstep" else "thread"}}},
        "estimator": {"ros__parameters": sim},
        "recorder": {"ros__parameters": {**sim, "output_dir": str(bag)}},
    }


def _wait_for_listeners(env: dict[str, str], processes: dict[str, subprocess.Popen], logs: dict[str, Path],
                        timeout_s: float) -> None:
    """Block until the recorder, estimator and controller subscribe to /joint_states (or one of them dies)."""
    import rclpy

    domain = int(env["ROS_DOMAIN_ID"])
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("flexbase_experiment", context=context, enable_rosout=False)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            _check_alive(processes, logs)
            listening = node.count_subscribers("/joint_states")
            commanding = node.count_publishers("/effort_controller/commands")
            if listening >= 3 and commanding >= 1:
                return
            time.sleep(0.1)
        raise ExperimentError(f"the nodes did not come up within {timeout_s:.0f} s (logs in "
                              f"{next(iter(logs.values())).parent})")
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _check_alive(processes: dict[str, subprocess.Popen], logs: dict[str, Path]) -> None:
    for name, proc in processes.items():
        code = proc.poll()
        if code is not None:
            tail = logs[name].read_text(errors="replace").strip().splitlines()[-5:]
            raise ExperimentError(f"node {name} died with exit code {code}; log {logs[name]}:\n  "
                                  + "\n  ".join(tail))


def _stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> int | None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def run_ros(scenario: Scenario, law: str, out_dir: Path, *, duration_s: float, state_source: str = "estimated",
            pacing: str = "lockstep", progress=None, node_parameters: dict[str, dict] | None = None) -> RunResult:
    """One law through one scenario over DDS; the bag at ``out_dir/<law>/bag``, logs at ``out_dir/<law>/logs``.

    ``node_parameters`` ({node: {name: value}}) adds to, or overrides, the run's parameters of those nodes.
    """
    from flexbase_control.bag import update_custom_data
    from flexbase_control.core.model import RobotModel
    from flexbase_control.core.stiffness import stiffness_from_config

    if state_source != "estimated":
        raise ExperimentError("--state truth works with --transport offline only: over ROS the controller "
                              "gets its base state from the estimator, as on the robot")
    if pacing not in PACINGS:
        raise ExperimentError(f"--pacing: expected one of {PACINGS}, got {pacing!r}")
    run_dir = out_dir / law
    bag = run_dir / "bag"
    if bag.exists():
        raise ExperimentError(f"{bag} exists: choose a new --out directory")
    log_dir = run_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    run_params = run_dir / "run_parameters.yaml"
    per_run = _run_parameters(law, bag, duration_s, pacing)
    for node, extra in (node_parameters or {}).items():
        per_run.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(extra)
    run_params.write_text(yaml.safe_dump(per_run, sort_keys=False))
    params = [arg for path in (*scenario.files, run_params) for arg in ("--params-file", str(path))]
    env = ros_environment()
    processes: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    handles = []
    wall0 = time.perf_counter()
    try:
        for name, module in NODES:
            if name == "sim_bridge":
                _wait_for_listeners(env, processes, logs, STARTUP_TIMEOUT_S)
            logs[name] = log_dir / f"{name}.log"
            handle = open(logs[name], "w")
            handles.append(handle)
            processes[name] = subprocess.Popen(
                [sys.executable, "-m", module, "--ros-args", *params, "-r", f"__node:={name}"],
                env=env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)
        bridge = processes["sim_bridge"]
        # lockstep may run slower than real time on a loaded machine; allow generously, then stop
        limit = STARTUP_TIMEOUT_S + 30.0 * duration_s
        deadline = time.monotonic() + limit
        while bridge.poll() is None:
            others = {k: v for k, v in processes.items() if k != "sim_bridge"}
            _check_alive(others, logs)
            if time.monotonic() > deadline:
                raise ExperimentError(f"sim_bridge did not finish {duration_s} s of simulated time within "
                                      f"{limit:.0f} s (log {logs['sim_bridge']})")
            time.sleep(0.2)
        if bridge.returncode != 0:
            _check_alive({"sim_bridge": bridge}, logs)
    finally:
        for name in ("sim_bridge", "controller", "estimator", "recorder"):
            if name in processes:
                _stop(processes[name])
        for handle in handles:
            handle.close()
    wall = time.perf_counter() - wall0
    if processes.get("recorder") is not None and processes["recorder"].returncode not in (0, None):
        raise ExperimentError(f"recorder ended with exit code {processes['recorder'].returncode} "
                              f"(log {logs['recorder']})")
    robot = RobotModel(scenario.model_file)
    stiffness = stiffness_from_config(scenario.stiffness_config, robot.nb)
    b_rest = stiffness.rest_point(robot.weight_on_base())
    diverged, simulated = _diverged_and_length(bag, robot, b_rest)
    facts = custom_data(scenario, law, robot, b_rest, "ros", state_source, diverged)
    facts["pacing"] = pacing
    update_custom_data(bag, facts)
    notes = [f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, pacing {pacing}, logs in {log_dir}"]
    return RunResult(law, bag, diverged, simulated, wall, notes)


def _diverged_and_length(bag: Path, robot, b_rest: np.ndarray) -> tuple[bool, float]:
    """Did the base leave the sane envelope, and how much simulated time the bag covers."""
    from flexbase_control.bag import read_bag
    from flexbase_control.study.experiment import DIVERGED_BASE_M
    from flexbase_control.topics import TOPIC_BASE_TRUTH

    truth = read_bag(bag, [TOPIC_BASE_TRUTH]).get(TOPIC_BASE_TRUTH)
    if truth is None or len(truth) == 0:
        raise ExperimentError(f"{bag}: no {TOPIC_BASE_TRUTH} recorded: the simulation did not run")
    b = truth["position"] @ robot.base_axes
    diverged = bool(not np.all(np.isfinite(b)) or np.abs(b - b_rest).max() > DIVERGED_BASE_M)
    return diverged, float(truth.t_s[-1] - truth.t_s[0])
