# SPDX-License-Identifier: BSD-3-Clause
"""The ``recorder`` node: records topics into a rosbag2 bag (MCAP storage, Jazzy metadata) without decoding them.

``ros2 run flexbase_control recorder --ros-args -p output_dir:=run1 -p custom_data:="['scenario=release']"``

Every topic is subscribed with ``raw=True``: the callback gets the CDR bytes and hands them to the
rosbags MCAP writer, stamped with the receive time on the node clock (simulation time under
``use_sim_time``, as ``ros2 bag record`` does). The message definitions and type hashes in the bag are
the ROS 2 Jazzy ones (rosbags' Jazzy typestore), so the bag opens in ``rosbags``, in
:func:`flexbase_control.bag.read_bag` and in ``ros2 bag info`` / ``ros2 bag play``; a bag of the same
topics from ``ros2 bag record`` feeds the same analysis.

Parameters (units in the names):

- ``output_dir`` (string): bag directory to create; must not exist. Empty: ``./flexbase_<UTC time>``.
- ``topics`` (string array): topics to record; default the contract topics (README.md, "Topics", plus
  the momentum topic and /diagnostics). Their types are known up front; any other topic's type is
  taken from the ROS graph once a publisher appears (ROS 2 Jazzy message types only: their
  definitions come from rosbags, not from installed packages).
- ``reliable_topics`` (string array): topics subscribed with reliable QoS (default /diagnostics);
  all others best effort, which matches both best-effort and reliable publishers.
- ``queue_depth`` (int): reader history per topic (keep last), deep enough that a burst or a busy
  writer loses nothing.
- ``flush_interval_s`` (double): the MCAP chunk being filled is closed and handed to the operating
  system at this interval, and metadata.yaml refreshed.
- ``min_free_space_mb`` (int): the node refuses to start with less free space on the output file
  system, and stops recording (closing the bag cleanly, exit code 1) when free space falls below it.
- ``stop_drain_s`` (double): after SIGINT/SIGTERM, messages already received keep being written
  for at most this long (until no message arrived for 20 ms), then the bag is closed.
- ``custom_data`` (string array of ``key=value``): stored in metadata.yaml ``custom_data``. The
  recorder adds ``recorder.dds_lost``: JSON {topic: count} of the messages the DDS layer reported
  lost before they reached the recorder (see below), kept current at every flush.

Life cycle (a managed node, flexbase_control.ros.lifecycle): *configure* checks the parameters and
the output directory and subscribes to the topics (so that discovery is done before recording
starts; what arrives while the recorder is not active is taken and dropped, counted as
``dropped_while_stopped``); *activate* opens the bag; *deactivate* writes every message received
until then (draining the readers as after a signal, below) and closes the bag, nothing lost; a later
*activate* opens a new bag, ``<output_dir>_2``, ``<output_dir>_3``, ...; *cleanup* releases
everything. ``autostart`` (default true) configures and activates at start, as before.

How much a stop can lose:

- Messages can be lost before they reach the recorder: with Fast DDS on one machine, a recorder
  process that gets no CPU for longer than its shared-memory port queue lasts (512 messages: about
  0.17 s at 3 kHz) loses the overflow. DDS reports such losses; they appear per topic in
  /diagnostics (``<topic> lost``) and in ``recorder.dds_lost``. A recorder that falls behind by more
  than ``queue_depth`` messages of a topic loses the oldest ones unreported (the publication
  sequence numbers the take returns could count them; not done yet).
- SIGINT / SIGTERM: nothing that reached the process before the signal. The signal only sets a flag;
  the loop goes on taking the messages queued in the readers (up to ``stop_drain_s``), then the
  bag is finished (summary, metadata.yaml) and the node exits with code 0.
- SIGKILL: the MCAP file has no summary, which flexbase_control.bag.recovery rebuilds
  (``flexbase-recover-bag`` is its command line). What survives is every complete chunk. A chunk is completed every
  ``flush_interval_s`` (and whenever it reaches 1 MiB), so a SIGKILL loses at most the messages
  received since the last completed flush: ``flush_interval_s`` plus the flush timer's lateness (at
  most about 20 ms, the executor's period, when it keeps up). At the default 0.5 s and the contract
  rates (3 + 3 + 1 + 1 + 1 + 1 kHz, about 10,000 messages/s) that is at most about 0.5 s, 5,000
  messages. The kernel keeps
  what was handed to it, so this holds for a killed process, not for a power cut (no fsync).

Cost: the subscriptions are not run by an executor; the recording loop takes every waiting
message itself (``take_message``, raw) every millisecond and writes the batch with one clock reading,
and serves its executor (timers, lost-message events, parameter services) every 20 ms (each pass
rebuilds a wait set in Python, about 100 us, on the cores a lockstep loop shares). Beside the
running system at the contract rates (about 10,000 messages/s) the recorder uses about a quarter of a
core on this 2-core machine (flexbase-bench); with an executor callback per message it used 42 %.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import math
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import rclpy
import rclpy.signals
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import WriterError

from flexbase_control.bag import DDS_LOST_KEY, jazzy_typestore, qos_profile
from flexbase_control.bag.live import LiveBag
from flexbase_control.bag.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, ODOMETRY, POSE_STAMPED
from flexbase_control.ros import schema
from flexbase_control.ros.common import (
    ERROR,
    OK,
    QOS_RELIABLE,
    TOPIC_DIAGNOSTICS,
    WARN,
    LoopOwnedGroup,
    NodeStartError,
    diagnostic_array,
    ignore_message,
    refuse_use_sim_time_changes,
    run_node,
    status,
)
from flexbase_control.ros.lifecycle import ManagedNode, freeze_start_up_objects
from flexbase_control.topics import (
    TOPIC_BASE_STATE,
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
    TOPIC_MOMENTUM,
)

DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

#: the contract topics and their types (README.md, "Topics"), recorded by default
CONTRACT_TOPIC_TYPES: dict[str, str] = {
    TOPIC_JOINT_STATES: JOINT_STATE,
    TOPIC_EFFORT_COMMANDS: FLOAT64_MULTI_ARRAY,
    TOPIC_MARKER_POSE: POSE_STAMPED,
    TOPIC_BASE_STATE: ODOMETRY,
    TOPIC_MOMENTUM: ODOMETRY,
    TOPIC_BASE_TRUTH: ODOMETRY,
    TOPIC_DIAGNOSTICS: DIAGNOSTIC_ARRAY,
}
#: other topics whose type is fixed by convention (recorded only when listed)
KNOWN_TOPIC_TYPES: dict[str, str] = {**CONTRACT_TOPIC_TYPES, "/clock": "rosgraph_msgs/msg/Clock"}

#: every parameter: names, types, defaults, units, valid values (flexbase_control/ros/schemas/recorder.yaml)
SCHEMA = schema.load("recorder")


_log = logging.getLogger(__name__)
_NS_PER_S = 1_000_000_000
#: stop draining once no message arrived for this long
_DRAIN_IDLE_S = 0.02
#: the recording loop takes the waiting messages every _POLL_S (the readers hold up to queue_depth, so
#: nothing is lost meanwhile; about ten messages per take at the contract rates) and serves the
#: executor (timers, lost-message events, parameter services) every _SPIN_PERIOD_S
_POLL_S = 0.001
_SPIN_PERIOD_S = 0.02


# ---------------------------------------------------------------------------------------------
# the node


def _bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile (as the graph reports a publisher's) in rosbags' form for the bag metadata."""
    def duration(value: Any) -> QosTime:
        sec, nsec = divmod(int(value.nanoseconds), _NS_PER_S)
        return QosTime(sec=sec, nsec=nsec)

    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)), deadline=duration(profile.deadline),
               lifespan=duration(profile.lifespan), liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=duration(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def _message_class(msgtype: str) -> type:
    package, kind, name = msgtype.split("/")
    if kind != "msg":
        raise ImportError(f"{msgtype} is not a message type")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def default_output_dir() -> Path:
    """./flexbase_<UTC time>, the bag directory when output_dir is empty."""
    return Path(f"flexbase_{datetime.now(UTC):%Y_%m_%d-%H_%M_%S}")


@dataclass
class _Topic:
    """Recording state of one topic."""

    name: str
    msgtype: str | None
    reliable: bool
    subscription: Any = None
    connection: Connection | None = None
    messages: int = 0
    bytes: int = 0
    lost: int = 0
    problem: str = ""
    skipped: bool = False
    msg_class: Any = None
    write: Any = None


def _parse_custom_data(entries: Sequence[str]) -> dict[str, str]:
    custom = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        if not sep or not key.strip():
            raise NodeStartError(f"custom_data: entry {entry!r} is not of the form key=value")
        if key.strip() == DDS_LOST_KEY:
            raise NodeStartError(f"custom_data: key {DDS_LOST_KEY!r} is the recorder's own")
        if key.strip() in custom:
            raise NodeStartError(f"custom_data: key {key.strip()!r} given twice")
        custom[key.strip()] = value
    return custom


class Recorder(ManagedNode):
    """Records topics, undecoded, into a rosbag2 MCAP bag that a SIGKILL leaves recoverable; a managed node."""

    def __init__(self, **kwargs: Any):
        super().__init__("recorder", **kwargs)
        self.failed = ""
        self.stop_requested = ""
        self.bag: LiveBag | None = None
        self._recording = False
        self._topics: dict[str, _Topic] = {}
        #: bags opened so far, kept through cleanup: a node configured again writes its next bag beside the others
        self.bags_opened = 0
        self.autostart()

    def configure(self) -> None:
        """Check the parameters and the output directory, subscribe to the topics; NodeStartError names a problem."""
        values = SCHEMA.declare(self)  # each value checked against its type and range
        self._validate(values)
        self.failed = ""
        self.stop_requested = ""
        self.write_failures = 0
        self.dropped = 0
        self.flushes = 0
        self._recording = False
        self._last_flush = time.monotonic()
        self._cpu_mark = (time.process_time(), 0)
        self._cpu_per_message_us = math.nan
        self._topics: dict[str, _Topic] = {}
        self._loop_owned = LoopOwnedGroup()
        self._topics = {name: _Topic(name, KNOWN_TOPIC_TYPES.get(name), name in self.reliable_topics)
                        for name in self.topic_names}
        self._diagnostics = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, QOS_RELIABLE)
        for topic in self._topics.values():
            if topic.msgtype is not None:
                self._subscribe(topic)
        self._discover()
        self.add_on_set_parameters_callback(refuse_use_sim_time_changes)  # the bag's time base
        self.create_timer(self.flush_interval_s, self._flush)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(1.0, self._discover)

    def activate(self) -> None:
        """Open the bag (the first at output_dir, later ones beside it) and record."""
        self.bags_opened += 1
        path = self._bag_path(self.bags_opened)
        if path.exists() or path.is_symlink():
            self.bags_opened -= 1
            raise NodeStartError(f"output_dir: {path} exists already; the recorder writes a new bag directory")
        self.bag = LiveBag(path, custom_data={**self.custom_data, DDS_LOST_KEY: "{}"})
        try:
            self._open_bag()
        except NodeStartError:
            self.bag = None
            self.bags_opened -= 1
            raise
        for topic in self._topics.values():
            topic.connection = None  # a new bag: each topic is added to it with its first message
        if self.match_wait_s > 0:
            self._await_publishers(self.match_wait_s)
        self._last_flush = time.monotonic()
        self._recording = True
        self.get_logger().info(f"recording {len(self._topics)} topics into {self.bag.path} "
                               f"(chunks completed every {self.flush_interval_s:g} s)")

    def _await_publishers(self, limit_s: float) -> None:
        """Wait (wall time, bounded) until every topic has a matched publisher; warn of those that have none.

        Discovery between processes started together takes up to a second or more on a busy
        machine: without this, the first messages of a run started at once would be missing.
        """
        deadline = time.monotonic() + limit_s
        while True:
            unmatched = [topic.name for topic in self._topics.values() if not topic.skipped and (
                topic.subscription is None or topic.subscription.get_publisher_count() < 1)]
            if not unmatched:
                return
            if time.monotonic() >= deadline:
                self.get_logger().warning(f"match_wait_s: no publisher matched within {limit_s:g} s on "
                                          f"{', '.join(unmatched)}: recording without them")
                return
            time.sleep(0.02)
            self._discover()

    def deactivate(self) -> None:
        """Write every message received until now and a last status, then close the bag."""
        if self._recording:
            self._drain_until_idle(self.stop_drain_s)
            self.record_final_status()
        self._close_bag()

    def record_final_status(self, limit_s: float = 0.2) -> None:
        """Publish a last /diagnostics status with the bag's counts and write it into the bag as it comes back.

        The recorder records /diagnostics too; without this a bag stopped within a second of its start (before
        the first 1 Hz status) would hold none of its own statuses, and every bag would miss its last second."""
        if not self._recording or not self.context.ok():
            return
        topic = self._topics.get(TOPIC_DIAGNOSTICS)
        self._publish_diagnostics()
        if topic is None or topic.subscription is None:
            return
        before, deadline = topic.messages, time.monotonic() + limit_s
        while topic.messages == before and time.monotonic() < deadline:
            self.drain()
            time.sleep(0.001)

    def release(self) -> None:
        """Close the bag if one is open (the base class destroys the subscriptions and timers)."""
        self._close_bag()
        self._topics = {}

    def _drain_until_idle(self, limit_s: float) -> None:
        """Take and write what waits until no message arrived for _DRAIN_IDLE_S, at most limit_s."""
        deadline = time.monotonic() + limit_s
        last_change = time.monotonic()
        while self.context.ok():
            now = time.monotonic()
            if now >= deadline or now - last_change >= _DRAIN_IDLE_S:
                return
            if self.drain():
                last_change = time.monotonic()
            else:
                time.sleep(_POLL_S)

    # -- start-up checks -------------------------------------------------------------------------
    def _validate(self, values: Mapping[str, Any]) -> None:
        def resolved(param: str, names: Sequence[str] | None) -> list[str]:
            out = []
            for name in names or []:
                try:
                    full = self.resolve_topic_name(name)
                except Exception as exc:  # rclpy raises RCLError for an invalid name
                    raise NodeStartError(f"{param}: {name!r} is not a valid topic name ({exc})") from None
                if full in out:
                    raise NodeStartError(f"{param}: {full} is listed twice")
                out.append(full)
            return out

        # the ranges passed the schema; here what needs rclpy's name rules or the file system
        self.topic_names = resolved("topics", values["topics"])
        self.reliable_topics = set(resolved("reliable_topics", values["reliable_topics"]))
        self.custom_data = _parse_custom_data(values["custom_data"] or [])
        self.queue_depth = int(values["queue_depth"])
        self.flush_interval_s = float(values["flush_interval_s"])
        self.stop_drain_s = float(values["stop_drain_s"])
        self.match_wait_s = float(values["match_wait_s"])
        self.min_free_space_mb = int(values["min_free_space_mb"])
        output = Path(values["output_dir"]).expanduser() if values["output_dir"] else default_output_dir()
        self.output_dir = output.absolute()
        next_bag = self._bag_path(self.bags_opened + 1)
        if next_bag.exists() or next_bag.is_symlink():
            raise NodeStartError(f"output_dir: {next_bag} exists already; the recorder writes a new bag "
                                 "directory")
        parent = self.output_dir.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise NodeStartError(f"output_dir: cannot create {self.output_dir}: {parent} is not a directory")
        try:
            # a real write, not os.access: root passes access checks on read-only file systems
            with tempfile.TemporaryFile(dir=parent):
                pass
        except OSError as exc:
            raise NodeStartError(f"output_dir: cannot create {self.output_dir}: {parent} is not writable "
                                 f"({exc.strerror})") from None
        free_mb = self._free_space_mb(parent)
        if free_mb < self.min_free_space_mb:
            raise NodeStartError(f"min_free_space_mb: only {free_mb:.0f} MB free on the file system of "
                                 f"{parent}, fewer than min_free_space_mb={self.min_free_space_mb}")

    def _bag_path(self, index: int) -> Path:
        """Where the index-th bag of this node goes: output_dir, then output_dir_2, output_dir_3, ..."""
        return self.output_dir if index == 1 else self.output_dir.with_name(f"{self.output_dir.name}_{index}")

    @staticmethod
    def _free_space_mb(path: Path) -> float:
        return shutil.disk_usage(path).free / 1e6

    def _open_bag(self) -> None:
        try:
            self.bag.open()
        except (OSError, WriterError) as exc:
            # a half-made directory would make the next start refuse "exists already"
            with contextlib.suppress(OSError):
                if self.bag.path.is_dir():
                    shutil.rmtree(self.bag.path)
            raise NodeStartError(f"output_dir: cannot create bag {self.bag.path}: {exc}") from None

    # -- subscriptions ---------------------------------------------------------------------------
    def _subscribe(self, topic: _Topic) -> None:
        assert topic.msgtype is not None
        if topic.msgtype not in jazzy_typestore().fielddefs:
            self._skip(topic, f"type {topic.msgtype} is not a ROS 2 Jazzy message type; its definition is unknown")
            return
        try:
            msg_class = _message_class(topic.msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self._skip(topic, f"type {topic.msgtype} cannot be imported ({exc})")
            return
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.queue_depth,
                         reliability=ReliabilityPolicy.RELIABLE if topic.reliable else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)

        def on_lost(info: Any) -> None:
            topic.lost = int(info.total_count)

        # the loop takes the messages itself (take_message, no executor callback per message: a third of
        # the cost); the lost-message event goes to the executor, which serves the timers too
        topic.subscription = self.create_subscription(msg_class, topic.name, ignore_message, qos, raw=True,
                                                      callback_group=self._loop_owned)
        topic.msg_class = msg_class
        topic.write = self._callback(topic)
        events = SubscriptionEventCallbacks(message_lost=on_lost)
        for handler in events.create_event_handlers(self.default_callback_group, topic.subscription.handle,
                                                    topic.name):
            self.default_callback_group.add_entity(handler)
            self.add_waitable(handler)

    def _skip(self, topic: _Topic, reason: str) -> None:
        topic.skipped, topic.problem = True, reason
        self.get_logger().warning(f"{topic.name}: not recorded: {reason}")

    def _callback(self, topic: _Topic) -> Callable[[bytes, int], None]:
        """What to do with one message of one topic: write it at log time t_ns, count it."""

        def on_message(raw: bytes, t_ns: int) -> None:
            if not self._recording:
                self.dropped += 1
                return
            connection = topic.connection
            if connection is None:
                connection = self._register(topic)
            try:
                self.bag.write(connection, t_ns, raw)
            except OSError as exc:
                self.write_failures += 1
                self._fail(f"writing {topic.name} failed: {exc}")
                return
            topic.messages += 1
            topic.bytes += len(raw)

        return on_message

    def _register(self, topic: _Topic) -> Connection:
        """Add the topic to the bag on its first message, with the QoS its publishers offer."""
        publishers = self.get_publishers_info_by_topic(topic.name)
        offered = [_bag_qos(info.qos_profile) for info in publishers]
        expected_hash = jazzy_typestore().hash_rihs01(topic.msgtype)
        for info in publishers:
            graph_hash = str(info.topic_type_hash)
            if graph_hash.startswith("RIHS01_") and graph_hash != expected_hash:
                topic.problem = (f"publisher {info.node_name} has type hash {graph_hash}, the Jazzy definition "
                                 f"{expected_hash}: the bag's message definition may not match")
                self.get_logger().warning(f"{topic.name}: {topic.problem}")
                break
        topic.connection = self.bag.add_topic(topic.name, topic.msgtype,
                                              offered or [qos_profile(reliable=topic.reliable)])
        return topic.connection

    def _discover(self) -> None:
        """Subscribe to the topics whose type the graph now tells; warn about type clashes."""
        graph = dict(self.get_topic_names_and_types())
        for topic in self._topics.values():
            types = graph.get(topic.name)
            if topic.skipped or not types:
                continue
            if topic.subscription is None:
                if len(types) > 1:
                    self._skip(topic, f"published with several types {sorted(types)}")
                    continue
                topic.msgtype = types[0]
                self._subscribe(topic)
                if topic.subscription is not None:
                    self.get_logger().info(f"{topic.name}: recording, type {topic.msgtype} (from the graph)")
            elif topic.msgtype not in types and not topic.problem:
                topic.problem = f"subscribed as {topic.msgtype} but published as {sorted(types)}: no data"
                self.get_logger().warning(f"{topic.name}: {topic.problem}")

    # -- periodic work -----------------------------------------------------------------------------
    def _flush(self) -> None:
        if not self._recording:
            return
        try:
            self._store_losses()
            self.bag.flush()
        except OSError as exc:
            self.write_failures += 1
            self._fail(f"flushing the bag failed: {exc}")
            return
        self.flushes += 1
        self._last_flush = time.monotonic()
        free_mb = self._free_space_mb(self.bag.path)
        if free_mb < self.min_free_space_mb:
            self._fail(f"only {free_mb:.0f} MB free, fewer than min_free_space_mb={self.min_free_space_mb}; "
                       "the bag is closed")

    def _store_losses(self) -> None:
        lost = {t.name: t.lost for t in self._topics.values() if t.lost}
        self.bag.set_custom_data(DDS_LOST_KEY, json.dumps(lost, sort_keys=True))

    def _fail(self, reason: str) -> None:
        """Stop recording for good; the spin loop ends and close() finishes the bag if it still can."""
        if not self.failed:
            self.failed = reason
            self.get_logger().error(f"recording stopped: {reason}")
        self._recording = False

    def _publish_diagnostics(self) -> None:
        messages = sum(t.messages for t in self._topics.values())
        cpu_now = time.process_time()
        cpu_then, messages_then = self._cpu_mark
        if messages > messages_then:
            self._cpu_per_message_us = (cpu_now - cpu_then) / (messages - messages_then) * 1e6
        self._cpu_mark = (cpu_now, messages)
        path = str(self.bag.path) if self.bag is not None else ""
        values: dict[str, Any] = {
            "lifecycle_state": self.lifecycle_state, "bags_opened": self.bags_opened,
            "path": path, "messages": messages,
            "bytes": sum(t.bytes for t in self._topics.values()), "write_failures": self.write_failures,
            "dropped_while_stopped": self.dropped, "dds_lost": sum(t.lost for t in self._topics.values()),
            "process_cpu_per_message_us": self._cpu_per_message_us, "flushes": self.flushes,
            "last_flush_age_s": time.monotonic() - self._last_flush,
            "free_space_mb": self._free_space_mb(self.output_dir.parent) if self.output_dir.parent.exists() else 0.0,
        }
        problems = []
        for topic in self._topics.values():
            values[f"{topic.name} messages"] = topic.messages
            values[f"{topic.name} bytes"] = topic.bytes
            values[f"{topic.name} lost"] = topic.lost
            state = topic.problem or (f"recording {topic.msgtype}" if topic.subscription is not None
                                      else "waiting for a publisher to tell its type")
            values[f"{topic.name} status"] = state
            if topic.problem or topic.lost:
                problems.append(topic.name)
        if self.failed:
            level, message = ERROR, f"stopped: {self.failed}"
        elif not self._recording:
            level, message = OK, f"not recording ({self.lifecycle_state}): {messages} messages recorded"
        elif problems:
            level, message = WARN, f"recording; problems on {', '.join(problems)}"
        else:
            level, message = OK, f"recording {messages} messages"
        self._diagnostics.publish(diagnostic_array(self, [status(f"{self.get_name()}: bag", level, message, values,
                                                                 hardware_id=path)]))

    # -- stop ----------------------------------------------------------------------------------
    def drain(self) -> int:
        """Take and write every message waiting on the subscriptions; how many there were.

        One clock reading stamps the batch (the log time is the receive time, as ros2 bag record's).
        """
        now_ns = self.get_clock().now().nanoseconds
        count = 0
        for topic in self._topics.values():
            subscription = topic.subscription
            if subscription is None:
                continue
            take, msg_class, write = subscription.handle.take_message, topic.msg_class, topic.write
            while True:
                taken = take(msg_class, True)
                if taken is None:
                    break
                write(taken[0], now_ns)
                count += 1
        return count

    def message_count(self) -> int:
        """Messages written so far."""
        return sum(t.messages for t in self._topics.values())

    def _close_bag(self) -> None:
        """Finish the bag (summary and metadata.yaml): at deactivate, cleanup, or once spinning has ended."""
        self._recording = False
        if self.bag is None or not self.bag.is_open:
            return
        try:
            self._store_losses()
            self.bag.close()
        except OSError as exc:
            self.failed = self.failed or f"closing the bag failed: {exc}"
            self.get_logger().error(f"bag {self.bag.path} could not be finished ({exc}); make it readable with "
                                    "flexbase_control.ros.recorder.recover_bag")
            return
        lost = {t.name: t.lost for t in self._topics.values() if t.lost}
        self.get_logger().info(f"bag {self.bag.path} closed: {self.message_count()} messages"
                               + (f"; DDS reported lost before they reached the recorder: {lost}" if lost else ""))


def spin_recorder(node: Recorder) -> None:
    """Record until SIGINT/SIGTERM or a storage failure, then drain the readers.

    The signals only set a flag (the rclpy handlers, which would shut the context down at once, are
    replaced), so messages queued before the signal are still written; a second signal ends the drain.
    The flag-only handlers stay installed afterwards, so no signal can interrupt closing the bag.
    """
    # the executor serves the timers, the lost-message events and the parameter services; the messages
    # themselves are taken by this loop (Recorder.drain), which polls every _POLL_S at most
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    signals_seen: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        signals_seen.append(signal.Signals(signum).name)
        node.stop_requested = signals_seen[0]

    rclpy.signals.uninstall_signal_handlers()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    # as at activation (ManagedNode): an autostarted recorder opened its bag after that freeze, and the bag's
    # writer and message definitions never die either
    freeze_start_up_objects()
    try:
        next_spin = 0.0
        while node.context.ok() and not node.stop_requested and not node.failed and not node.finalized:
            node.drain()
            now = time.monotonic()
            if now >= next_spin:
                # an executor pass rebuilds its wait set (~100 us): every few ms is enough for the timers
                executor.spin_once(timeout_sec=0.0)
                next_spin = now + _SPIN_PERIOD_S
            time.sleep(_POLL_S)
        if node.stop_requested and not node.failed:
            deadline = time.monotonic() + node.stop_drain_s
            count, last_change = node.message_count(), time.monotonic()
            while node.context.ok() and len(signals_seen) < 2:
                now = time.monotonic()
                if now >= deadline or now - last_change >= _DRAIN_IDLE_S:
                    break
                node.drain()
                executor.spin_once(timeout_sec=0.002)
                if node.message_count() != count:
                    count, last_change = node.message_count(), time.monotonic()
            node.record_final_status()
            node.get_logger().info(f"{node.stop_requested}: stopping")
    finally:
        executor.remove_node(node)
        executor.shutdown()


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``recorder``: 0 after SIGINT/SIGTERM, 1 if recording failed, 2 if it cannot start."""
    nodes: list[Recorder] = []

    def factory() -> Recorder:
        nodes.append(Recorder())
        return nodes[-1]

    code = run_node(factory, args, spin=spin_recorder)
    if code == 0 and nodes and nodes[0].failed:
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
