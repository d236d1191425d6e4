# SPDX-License-Identifier: BSD-3-Clause
"""The four nodes of a simulated run as separate processes over DDS: start, watch and stop them.

One implementation for every caller that runs the whole system (``flexbase-experiment
--transport ros``, ``flexbase-bench`` and the tests): each node runs as ``python -m <module>``
with the given parameter files, its output in a log file of its own. The sim bridge starts last,
once the recorder, estimator and controller listen, so that no message of the run is lost; the
nodes stop with SIGINT in the reverse order (the recorder last, so it closes its bag after the
last message). ``launch/flexbase_sim.launch.py`` starts the same nodes on a full ROS 2 install.

The environment sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of the run's
own unless the user gave them, so a run never talks to another machine or another run.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

#: the nodes of one run, in start order: (name, module run with python -m)
NODES = (("recorder", "flexbase_control.ros.recorder"), ("estimator", "flexbase_control.ros.estimator"),
         ("controller", "flexbase_control.ros.controller"), ("sim_bridge", "sim_bridge.node"))
#: how long the recorder, estimator and controller may take to come up, s
STARTUP_TIMEOUT_S = 60.0


class NodeFailure(RuntimeError):
    """A node of the run died or did not come up; the message names it and quotes its log."""


def ros_environment(domain_id: int | None = None) -> dict[str, str]:
    """The environment of the node processes: localhost discovery and a domain id of this run's own."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    elif "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int | None:
    """Send ``sig`` and wait; SIGKILL if it does not end in time. The exit code."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


class NodeSystem:
    """The recorder, estimator, controller and sim bridge of one run, as a context manager.

    ``with NodeSystem(params, log_dir) as system: system.wait_for_bridge(limit_s)``: entering
    starts the nodes (the bridge once the others listen), leaving stops them all.
    """

    def __init__(self, param_files: Sequence[str | Path], log_dir: Path, env: Mapping[str, str] | None = None,
                 startup_timeout_s: float = STARTUP_TIMEOUT_S):
        self.param_files = [str(p) for p in param_files]
        self.log_dir = Path(log_dir)
        self.env = dict(env) if env is not None else ros_environment()
        self.startup_timeout_s = startup_timeout_s
        self.processes: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self._handles: list = []

    def __enter__(self) -> NodeSystem:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def start(self) -> None:
        """Start the nodes in order, the sim bridge once the others listen."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        params = [arg for path in self.param_files for arg in ("--params-file", path)]
        for name, module in NODES:
            if name == "sim_bridge":
                self.wait_for_listeners(self.startup_timeout_s)
            self.logs[name] = self.log_dir / f"{name}.log"
            handle = open(self.logs[name], "w")
            self._handles.append(handle)
            self.processes[name] = subprocess.Popen(
                [sys.executable, "-m", module, "--ros-args", *params, "-r", f"__node:={name}"],
                env=self.env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)

    def wait_for_listeners(self, timeout_s: float) -> None:
        """Block until the recorder, estimator and controller subscribe to /joint_states (or one dies)."""
        import rclpy

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=int(self.env["ROS_DOMAIN_ID"]),
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        node = rclpy.create_node("flexbase_experiment", context=context, enable_rosout=False)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.check_alive()
                if node.count_subscribers("/joint_states") >= 3 and node.count_publishers(
                        "/effort_controller/commands") >= 1:
                    return
                time.sleep(0.1)
            raise NodeFailure(f"the nodes did not come up within {timeout_s:.0f} s (logs in {self.log_dir})")
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=context)

    def check_alive(self, names: Sequence[str] | None = None) -> None:
        """Raise NodeFailure, quoting the end of its log, if one of these nodes (default: all) has ended."""
        for name in names if names is not None else list(self.processes):
            code = self.processes[name].poll()
            if code is not None:
                tail = self.logs[name].read_text(errors="replace").strip().splitlines()[-5:]
                raise NodeFailure(f"node {name} died with exit code {code}; log {self.logs[name]}:\n  "
                                  + "\n  ".join(tail))

    def wait_for_bridge(self, limit_s: float, poll_s: float = 0.2, while_waiting=None) -> None:
        """Wait until the sim bridge ends its run, checking the other nodes stay up; ``while_waiting()`` each poll."""
        bridge = self.processes["sim_bridge"]
        others = [name for name in self.processes if name != "sim_bridge"]
        deadline = time.monotonic() + limit_s
        while bridge.poll() is None:
            self.check_alive(others)
            if time.monotonic() > deadline:
                raise NodeFailure(f"sim_bridge did not finish its run within {limit_s:.0f} s "
                                  f"(log {self.logs['sim_bridge']})")
            if while_waiting is not None:
                while_waiting()
            else:
                time.sleep(poll_s)
        if bridge.returncode != 0:
            self.check_alive(["sim_bridge"])

    def stop(self) -> None:
        """Stop every node with SIGINT, the bridge first and the recorder last; close the logs."""
        for name in ("sim_bridge", "controller", "estimator", "recorder"):
            if name in self.processes:
                stop_process(self.processes[name])
        for handle in self._handles:
            handle.close()
        self._handles.clear()

    def exit_code(self, name: str) -> int | None:
        """The exit code of a node that has ended (None while it runs or if it never started)."""
        proc = self.processes.get(name)
        return None if proc is None else proc.returncode


class DiagnosticsListener:
    """Collects the latest /diagnostics values per status name."""

    def __init__(self, env: dict[str, str]):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from flexbase_control.ros.common import QOS_RELIABLE

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=int(env["ROS_DOMAIN_ID"]),
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("flexbase_run_monitor", context=self.context, enable_rosout=False)
        self.latest: dict[str, dict[str, str]] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, QOS_RELIABLE)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on(self, msg) -> None:
        for st in msg.status:
            self.latest[st.name] = {kv.key: kv.value for kv in st.values}

    def spin(self, seconds: float, into: dict[str, dict[str, str]]) -> None:
        """Process messages for ``seconds``; copy the latest values into ``into``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)
        into.update(self.latest)

    def close(self) -> None:
        """Release the ROS context."""
        import rclpy

        self.executor.remove_node(self.node)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def status_named(diagnostics: dict[str, dict[str, str]], part: str) -> dict[str, str]:
    """The values of the first status whose name contains ``part`` ({} if none)."""
    for name, values in diagnostics.items():
        if part in name:
            return values
    return {}
