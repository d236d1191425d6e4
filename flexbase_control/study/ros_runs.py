# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-experiment --transport ros``: the four nodes as separate processes over DDS, one law at a time.

For each law it starts ``recorder``, ``estimator``, ``controller`` and ``sim_bridge`` with the
scenario's parameter files plus a small per-run file (the law, the pacing, the bag path),
waits until every node listens, lets the bridge run the scenario for the requested
simulated time, stops the nodes with SIGINT (the recorder last, so it closes its bag after
the last message), and writes the scenario facts into the bag's metadata. A node that dies
ends the run with an error naming it; every node's log is kept in ``DIR/<law>/logs``.

The processes are started, watched and stopped by flexbase_control.study.processes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from flexbase_control.study.experiment import ExperimentError, RunResult, Scenario, custom_data
from flexbase_control.study.processes import (
    EXPERIMENT_CPU_DMA_LATENCY_US,
    STARTUP_TIMEOUT_S,
    DiagnosticsListener,
    NodeFailure,
    NodeSystem,
    status_named,
)

PACINGS = ("lockstep", "realtime")


def check_ros_options(state_source: str, pacing: str) -> None:
    """Refuse (ExperimentError) what a run over ROS cannot do, before anything starts."""
    if state_source != "estimated":
        raise ExperimentError("--state truth works with --transport offline only: over ROS the controller "
                              "gets its base state from the estimator, as on the robot")
    if pacing not in PACINGS:
        raise ExperimentError(f"--pacing: expected one of {PACINGS}, got {pacing!r}")


#: the recorder's wait at activation for a publisher on every topic (the run's first messages recorded), s
RECORDER_MATCH_WAIT_S = 20.0


def run_parameters(law: str, bag: Path, duration_s: float, pacing: str) -> dict:
    """The per-run parameter file: what differs between the runs of one experiment."""
    sim = {"use_sim_time": True}
    return {
        "sim_bridge": {"ros__parameters": {"pacing": pacing, "duration_s": float(duration_s), "sim_time": True,
                                           "lockstep": {"joint_state_subscribers": 3}}},
        "controller": {"ros__parameters": {**sim, "law": law,
                                           "loop": {"mode": "triggered" if pacing == "lockstep" else "thread",
                                                    "cpu_dma_latency_us": EXPERIMENT_CPU_DMA_LATENCY_US}}},
        "estimator": {"ros__parameters": sim},
        # every topic matched before the run starts: its first messages are in the bag
        "recorder": {"ros__parameters": {**sim, "output_dir": str(bag), "match_wait_s": RECORDER_MATCH_WAIT_S}},
    }


def run_ros(scenario: Scenario, law: str, out_dir: Path, *, duration_s: float, state_source: str = "estimated",
            pacing: str = "lockstep", progress: Callable[[float], None] | None = None,
            node_parameters: dict[str, dict] | None = None) -> RunResult:
    """One law through one scenario over DDS; the bag at ``out_dir/<law>/bag``, logs at ``out_dir/<law>/logs``.

    ``progress(t_s)`` is told the sim bridge's simulated time as the run goes (from its /diagnostics).

    ``node_parameters`` ({node: {name: value}}) adds to, or overrides, the run's parameters of those nodes.
    """
    from flexbase_control.bag import update_custom_data
    from flexbase_control.core.stiffness import stiffness_from_config

    check_ros_options(state_source, pacing)
    run_dir = out_dir / law
    bag = run_dir / "bag"
    if bag.exists():
        raise ExperimentError(f"{bag} exists: choose a new --out directory")
    log_dir = run_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    run_params = run_dir / "run_parameters.yaml"
    per_run = run_parameters(law, bag, duration_s, pacing)
    for node, extra in (node_parameters or {}).items():
        per_run.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(extra)
    run_params.write_text(yaml.safe_dump(per_run, sort_keys=False))
    system = NodeSystem([*scenario.files, run_params], log_dir)
    wall0 = time.perf_counter()
    try:
        with system:
            listener = DiagnosticsListener(system.env) if progress is not None else None
            try:
                def report() -> None:  # the bridge's simulated time, from its /diagnostics (1 Hz)
                    diagnostics: dict[str, dict[str, str]] = {}
                    listener.spin(0.2, diagnostics)
                    t = status_named(diagnostics, "sim_bridge").get("sim_time_s")
                    if t is not None:
                        progress(float(t))

                # lockstep may run slower than real time on a loaded machine; allow generously, then stop
                system.wait_for_bridge(STARTUP_TIMEOUT_S + 30.0 * duration_s,
                                       while_waiting=report if listener is not None else None)
            finally:
                if listener is not None:
                    listener.close()
    except NodeFailure as exc:
        raise ExperimentError(str(exc)) from None
    wall = time.perf_counter() - wall0
    if system.exit_code("recorder") not in (0, None):
        raise ExperimentError(f"recorder ended with exit code {system.exit_code('recorder')} "
                              f"(log {system.logs['recorder']})")
    robot = scenario.robot_model()
    stiffness = stiffness_from_config(scenario.stiffness_config, robot.nb)
    b_rest = stiffness.rest_point(robot.weight_on_base())
    diverged, simulated = _diverged_and_length(bag, robot, b_rest)
    facts = custom_data(scenario, law, robot, b_rest, "ros", state_source, diverged)
    facts["pacing"] = pacing
    update_custom_data(bag, facts)
    notes = [f"ROS_DOMAIN_ID={system.env['ROS_DOMAIN_ID']}, pacing {pacing}, logs in {log_dir}"]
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
