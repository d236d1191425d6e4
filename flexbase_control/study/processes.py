# SPDX-License-Identifier: BSD-3-Clause
"""The four nodes of a simulated run as separate processes over DDS: start, watch and stop them.

One implementation for every caller that runs the whole system (``flexbase-experiment
--transport ros``, ``flexbase-bench`` and the tests): each node runs as ``python -m <module>``
with the given parameter files and ``autostart:=false``, its output in a log file of its own. The
nodes are managed (flexbase_control.ros.lifecycle) and brought up in order through their lifecycle
services: all configured (parameters, models, subscriptions: discovery is done before anything
moves), then the recorder, the sim bridge and the estimator activated, then the controller, so that
no message of the run is lost. At the end they are taken down in the reverse order: each node still
running is deactivated (the controller hands over, the recorder closes its bag through *deactivate*
with every message it received), then all stop with SIGINT. ``launch/flexbase_sim.launch.py`` starts
the same nodes on a full ROS 2 install.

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

#: the nodes of one run, in the order they are configured: (name, module run with python -m)
NODES = (("recorder", "flexbase_control.ros.recorder"), ("estimator", "flexbase_control.ros.estimator"),
         ("controller", "flexbase_control.ros.controller"), ("sim_bridge", "sim_bridge.node"))
#: the order of activation: what records and what feeds the controller first, the controller last
ACTIVATION_ORDER = ("recorder", "sim_bridge", "estimator", "controller")
#: a deactivation's longest wait (the recorder drains, the controller hands over, the bridge pauses), s
TAKE_DOWN_TIMEOUT_S = 30.0
#: how long the recorder, estimator and controller may take to come up, s
STARTUP_TIMEOUT_S = 60.0
#: the wake-up latency request the runs' controller holds while active (its loop.cpu_dma_latency_us): 0, idle
#: CPUs poll instead of halting; on one 2-core virtual machine a lockstep run was a quarter faster so, on a
#: slower one no faster (docs/performance.md). Withdrawn when the controller stops, however it stops
EXPERIMENT_CPU_DMA_LATENCY_US = 0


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


#: the recorder's nice value where permitted: of the four nodes only it is in no lockstep wait, so on a
#: loaded machine it alone can fall behind (and Fast DDS's shared memory drops what overflows its queue)
RECORDER_NICE = -5


def _raise_priority(pid: int) -> None:
    """Give a freshly started process RECORDER_NICE (its threads, made later, inherit it); nothing if not permitted."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, RECORDER_NICE)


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
        self._ros: tuple | None = None  # (context, node, LifecycleClient) of the bring-up and the take-down
        #: {node: problem} of the deactivations that failed at the end (empty: all went through)
        self.take_down_problems: dict[str, str] = {}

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
        """Start the node processes (unconfigured), then bring them up in order through their life cycle."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        params = [arg for path in self.param_files for arg in ("--params-file", path)]
        for name, module in NODES:
            self.logs[name] = self.log_dir / f"{name}.log"
            handle = open(self.logs[name], "w")
            self._handles.append(handle)
            self.processes[name] = subprocess.Popen(
                [sys.executable, "-m", module, "--ros-args", *params, "-r", f"__node:={name}", "-p",
                 "autostart:=false"], env=self.env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)
            if name == "recorder":
                _raise_priority(self.processes[name].pid)
        self.bring_up(self.startup_timeout_s)

    def _client(self):
        """The lifecycle client of this run (made on first use, in an rclpy context of its own)."""
        if self._ros is None:
            import rclpy

            from flexbase_control.ros.lifecycle import LifecycleClient

            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
            context = rclpy.context.Context()
            rclpy.init(context=context, domain_id=int(self.env["ROS_DOMAIN_ID"]),
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
            node = rclpy.create_node("flexbase_experiment", context=context, enable_rosout=False,
                                     start_parameter_services=False)
            client = LifecycleClient(node, timeout_s=1.0, transition_timeout_s=self.startup_timeout_s)
            self._ros = (context, node, client)
        return self._ros[2]

    def bring_up(self, timeout_s: float) -> None:
        """Configure every node, then activate them in ACTIVATION_ORDER; NodeFailure names a node that refuses."""
        from flexbase_control.ros.lifecycle import LifecycleError

        client = self._client()
        deadline = time.monotonic() + timeout_s
        for name, _module in NODES:
            while True:  # the process's imports and the discovery of its services take a while
                self.check_alive([name])
                try:
                    client.wait_for(name, 0.5)
                    break
                except LifecycleError:
                    if time.monotonic() > deadline:
                        raise NodeFailure(f"node {name} did not come up within {timeout_s:.0f} s "
                                          f"(log {self.logs[name]})") from None
        for transition, names in (("configure", [n for n, _ in NODES]), ("activate", ACTIVATION_ORDER)):
            for name in names:
                self.check_alive([name])
                try:
                    result = client.change_state(name, transition)
                except LifecycleError as exc:
                    raise NodeFailure(f"node {name}: {transition}: {exc} (log {self.logs[name]})") from None
                if not result.success:
                    raise NodeFailure(f"node {name}: {transition} refused: {'; '.join(result.reasons)} "
                                      f"(log {self.logs[name]})")

    def take_down(self) -> dict[str, str]:
        """Deactivate every node still running, the controller first and the recorder last; {node: problem}."""
        running = [name for name in reversed(ACTIVATION_ORDER)
                   if name in self.processes and self.processes[name].poll() is None]
        if not running:
            return {}
        client = self._client()
        client.transition_timeout_s = TAKE_DOWN_TIMEOUT_S
        return client.take_down(running)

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
        """Take the nodes down (deactivate, in reverse), then SIGINT each, the recorder last; close the logs."""
        try:
            self.take_down_problems = self.take_down()
        except Exception as exc:  # stopping goes on: SIGINT still ends every node, and the recorder closes its bag
            self.take_down_problems = {"take_down": f"{type(exc).__name__}: {exc}"}
        finally:
            self._close_client()
        for name in ("sim_bridge", "controller", "estimator", "recorder"):
            if name in self.processes:
                stop_process(self.processes[name])
        for handle in self._handles:
            handle.close()
        self._handles.clear()

    def _close_client(self) -> None:
        if self._ros is not None:
            import rclpy

            context, node, client = self._ros
            self._ros = None
            client.close()
            node.destroy_node()
            rclpy.try_shutdown(context=context)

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
