# SPDX-License-Identifier: BSD-3-Clause
"""What every flexbase_control node shares: QoS, the main() wrapper, parameters, diagnostics, fault logs.

Kept thin on purpose: the nodes convert messages to arrays and back and call the core.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import rclpy
import yaml
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import CallbackGroup
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexbase_control.ros.declarations import NodeStartError, ParamSpec

__all__ = ["NodeStartError", "ParamSpec"]  # re-exported: the nodes take them from here

#: high-rate topics: the latest sample is all that matters (README.md, "Topics")
QOS_HIGH_RATE = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE)
#: configuration and diagnostics: nothing may be lost
QOS_RELIABLE = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_CLOCK = "/clock"

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def stamp_to_s(stamp: TimeMsg) -> float:
    """A header stamp in seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


def s_to_stamp(t_s: float) -> TimeMsg:
    """Seconds as a header stamp (t_s >= 0)."""
    sec = math.floor(t_s)
    nanosec = round((t_s - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return TimeMsg(sec=int(sec), nanosec=int(nanosec))


def now_s(node: Node) -> float:
    """The node's clock (simulation time when use_sim_time is set) in seconds."""
    return node.get_clock().now().nanoseconds * 1e-9


def declare(node: Node, specs: Sequence[ParamSpec], also_known: Iterable[str] = (),
            log_ignored: bool = True) -> dict[str, Any]:
    """Declare the parameters and return their values (from the parameter file where given).

    With ``log_ignored``, parameters the file sets for this node that neither a spec nor
    ``also_known`` (those the node declares later) names are logged once as ignored; the nodes'
    schemas refuse them instead (flexbase_control.ros.schema.check_unknown_parameters).
    """
    values = {}
    for spec in specs:
        descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only,
                                         dynamic_typing=spec.dynamic_typing)
        try:
            param = node.declare_parameter(spec.name, spec.default, descriptor)
        except Exception as exc:  # wrong type in the file: rclpy raises InvalidParameterTypeException
            raise NodeStartError(f"{spec.name}: {exc}") from None
        values[spec.name] = param.value
    declared = {spec.name for spec in specs} | set(also_known) | {"use_sim_time"}
    overrides = set(getattr(node, "_parameter_overrides", {}))
    ignored = sorted(overrides - declared)
    if ignored and log_ignored:
        node.get_logger().info(f"parameters not used by this node (ignored): {', '.join(ignored)}")
    return values


def status(name: str, level: int, message: str, values: Mapping[str, Any], hardware_id: str = "") -> DiagnosticStatus:
    """A DiagnosticStatus with its values as strings."""
    level_byte = bytes([level]) if isinstance(level, int) else level
    return DiagnosticStatus(level=level_byte, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()])


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_array(node: Node, statuses: Sequence[DiagnosticStatus], stamp_s: float | None = None) -> DiagnosticArray:
    """A DiagnosticArray stamped at ``stamp_s`` (a node's own notion of now), else with the node's clock."""
    msg = DiagnosticArray(status=list(statuses))
    msg.header.stamp = s_to_stamp(stamp_s) if stamp_s is not None else node.get_clock().now().to_msg()
    return msg


def steady_clock() -> RosClock:
    """The monotonic clock, for timers that must run whatever simulation time does (diagnostics, control)."""
    return RosClock(clock_type=ClockType.STEADY_TIME)


class FaultLog:
    """Counts refused inputs per (topic, fault) and logs each kind at most once per ``throttle_s``."""

    def __init__(self, node: Node, throttle_s: float = 2.0):
        self.node = node
        self.throttle_s = throttle_s
        self.counts: dict[tuple[str, str], int] = {}
        self._last_logged: dict[tuple[str, str], float] = {}

    def report(self, topic: str, kind: str, detail: str) -> None:
        """Count one fault, and log it unless the same kind was logged less than throttle_s ago."""
        key = (topic, kind)
        self.counts[key] = self.counts.get(key, 0) + 1
        now = time.monotonic()
        if now - self._last_logged.get(key, -math.inf) >= self.throttle_s:
            self._last_logged[key] = now
            self.node.get_logger().warning(f"{topic}: refused input ({kind}): {detail} "
                                           f"[{self.counts[key]} so far]")

    def total(self) -> int:
        """All faults counted."""
        return sum(self.counts.values())

    def as_values(self) -> dict[str, int]:
        """{'<topic> <fault>': count} for /diagnostics."""
        return {f"fault {topic} {kind}": count for (topic, kind), count in sorted(self.counts.items())}


class WaitingNotice:
    """Says once per input, in the node's log, that the node waits for its first message there.

    A node started alone would otherwise look hung; /diagnostics carries the same name under
    ``waiting_for`` (see docs/nodes.md, "Diagnostics").
    """

    def __init__(self, node: Node, consequence: str):
        self._logger = node.get_logger()
        self._consequence = consequence
        self._said = ""

    def note(self, waiting: str) -> str:
        """Log ``waiting`` (the inputs not seen yet, '' for none) if it differs from the last one logged."""
        if waiting and waiting != self._said:
            self._logger.info(f"waiting for the first message on {waiting}: {self._consequence}")
        self._said = waiting or self._said
        return waiting


class LoopOwnedGroup(CallbackGroup):
    """Callback group of subscriptions a loop takes from itself: no executor ever runs (or takes) them."""

    def can_execute(self, entity: Any) -> bool:
        """Never: the loop thread takes these messages."""
        return False

    def beginning_execution(self, entity: Any) -> bool:
        """Never."""
        return False

    def ending_execution(self, entity: Any) -> None:
        """Nothing to release."""


def refuse_use_sim_time_changes(params: list) -> SetParametersResult:
    """A node's clock is set up at start: use_sim_time cannot change while it runs (the bag's or the loop's time)."""
    if any(param.name == "use_sim_time" for param in params):
        return SetParametersResult(successful=False, reason="use_sim_time: cannot change while running")
    return SetParametersResult(successful=True)


def ignore_message(_msg: object) -> None:
    """Callback of the subscriptions a loop takes from directly (never spun by an executor)."""


def take_latest(subscription, msg_type, raw: bool = False):
    """The newest message waiting on ``subscription`` (older ones discarded), or None; its bytes if ``raw``."""
    latest = None
    while True:
        taken = subscription.handle.take_message(msg_type, raw)
        if taken is None:
            return latest
        latest = taken[0]


class MessageWaiter:
    """Blocks a loop thread until a message waits on one subscription (or a timeout), with no executor.

    What rclpy.wait_for_message does, kept for the life of the loop: an rcl wait set woken by
    the middleware the moment a message arrives. Polling with short sleeps added 60-100 us of
    latency per wait on this machine (Linux sleeps at least that long), and an executor's
    spin_once costs hundreds of us of Python per message.
    """

    def __init__(self, subscription, context, *more) -> None:
        self.subscription = subscription
        self._subscriptions = (subscription, *more)  # ``more``: wake on any of these too
        self._wait_set = _rclpy.WaitSet(len(self._subscriptions), 0, 0, 0, 0, 0, context.handle)

    def wait(self, timeout_s: float) -> None:
        """Return once a message is ready on a subscription, or after timeout_s (>= 0) seconds."""
        wait_set = self._wait_set
        wait_set.clear_entities()
        for subscription in self._subscriptions:
            wait_set.add_subscription(subscription.handle)
        wait_set.wait(max(0, int(timeout_s * 1e9)))


class SequenceGaps:
    """Messages of one writer that never reached its reader, from gaps in the writer's publication sequence numbers.

    A best-effort keep-last reader that falls behind by more than its depth overwrites the oldest
    messages before they are taken, and DDS reports no loss for that; the sequence numbers the take
    returns show it. Counted for a single writer of the topic: a number at or below the last one seen
    (another writer, or one restarted) starts the count again from it, counted in ``restarts``.
    """

    def __init__(self) -> None:
        self.lost = 0
        self.restarts = 0
        self._last: int | None = None

    def see(self, sequence_number: int | None) -> None:
        """One message taken, with the writer's sequence number (None where the middleware gives none)."""
        if sequence_number is None:
            return
        last = self._last
        if last is not None:
            if sequence_number > last:
                self.lost += sequence_number - last - 1
            else:
                self.restarts += 1
        self._last = sequence_number


def take_all_raw(subscription, msg_type, gaps: SequenceGaps | None = None,
                 received: list[float] | None = None) -> list[bytes]:
    """The bytes of every message waiting on a raw ``subscription``, oldest first; ``gaps`` sees their
    publication sequence numbers, and ``received`` gets, per message, when the middleware received it
    (the system clock, s; NaN where the middleware does not say)."""
    taken = []
    take = subscription.handle.take_message
    while (item := take(msg_type, True)) is not None:
        taken.append(item[0])
        if gaps is not None:
            gaps.see(item[1].get("publication_sequence_number"))
        if received is not None:
            ns = item[1].get("received_timestamp") or 0
            received.append(ns * 1e-9 if ns > 0 else math.nan)
    return taken


def take_all(subscription, msg_type) -> list:
    """Every message waiting on ``subscription``, oldest first."""
    taken = []
    while True:
        item = subscription.handle.take_message(msg_type, False)
        if item is None:
            return taken
        taken.append(item[0])


def drop_clock_subscription(node: Node) -> None:
    """Remove rclpy's own /clock subscription of a node under use_sim_time.

    It would run a callback per simulation step (3 kHz) on the executor thread; the nodes'
    loops read /clock themselves and set the node's clock where a stamp needs it.
    """
    for subscription in list(node.subscriptions):
        if subscription.topic_name == TOPIC_CLOCK:
            node.destroy_subscription(subscription)


#: the parameter files of this process's command line and the sections of each (set by run_node)
_launch_files: list[tuple[str, list[str]]] = []


def params_file_arguments(args: Sequence[str]) -> list[str]:
    """The ``--params-file`` paths of a command line's ``--ros-args`` blocks, in order."""
    paths, in_ros_args, tokens = [], False, list(args)
    for i, token in enumerate(tokens):
        if token == "--ros-args":
            in_ros_args = True
        elif token == "--":
            in_ros_args = False
        elif in_ros_args and token == "--params-file" and i + 1 < len(tokens):
            paths.append(tokens[i + 1])
    return paths


def read_params_files(args: Sequence[str]) -> list[tuple[str, list[str]]]:
    """(path, section names) of each parameter file of a command line; NodeStartError for one rcl cannot read.

    rcl's own refusal is an RCLError with a stack and a C source line; this one names the file and why.
    """
    files = []
    for path in params_file_arguments(args):
        where = f"--params-file {path}"
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise NodeStartError(f"{where}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise NodeStartError(f"{where}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
        try:
            tree = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            line = f" at line {mark.line + 1}" if mark is not None else ""
            raise NodeStartError(f"{where}: not valid YAML{line} ({getattr(exc, 'problem', None) or exc})") from None
        if tree is None:
            tree = {}
        if not isinstance(tree, Mapping) or any(not isinstance(v, Mapping) or "ros__parameters" not in v
                                                for v in tree.values()):
            raise NodeStartError(f"{where}: expected node names, each with ros__parameters")
        files.append((path, [str(name) for name in tree]))
    return files


def launch_params_files() -> list[tuple[str, list[str]]]:
    """(path, section names) of the parameter files this process was started with (empty outside run_node)."""
    return list(_launch_files)


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None,
             spin: Callable[[Node], None] | None = None) -> int:
    """main() of a node: init, build, spin until SIGINT/SIGTERM, clean up; exit code 2 if it cannot start."""
    argv = list(args) if args is not None else sys.argv
    try:
        _launch_files[:] = read_params_files(argv)
        rclpy.init(args=argv)
    except NodeStartError as exc:
        print(f"[FATAL] cannot start: {exc}", file=sys.stderr, flush=True)
        return 2
    except (_rclpy.RCLError, _rclpy.RCLInvalidROSArgsError, _rclpy.UnknownROSArgsError) as exc:
        # rcl's message carries its C source lines: the first clause says what is wrong
        print(f"[FATAL] cannot start: {str(exc).split(', at ')[0]}", file=sys.stderr, flush=True)
        return 2
    node: Node | None = None
    code = 0
    try:
        node = factory()
        (spin or rclpy.spin)(node)
    except NodeStartError as exc:
        print(f"[FATAL] cannot start: {exc}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
