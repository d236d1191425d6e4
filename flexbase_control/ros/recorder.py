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
- SIGKILL: the MCAP file has no summary, which :func:`recover_bag` rebuilds (``recover_main`` is its
  command line). What survives is every complete chunk. A chunk is completed every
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

import argparse
import contextlib
import gc
import importlib
import json
import logging
import math
import os
import shutil
import signal
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import rclpy
import rclpy.signals
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.rosbag2.storage_mcap import McapReader, decompress

from flexbase_control.bag import BAG_VERSION, BagError, jazzy_typestore, qos_profile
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

#: the ROS distribution whose message definitions the bag carries
ROS_DISTRO = "jazzy"
#: custom_data key where the recorder keeps the DDS-reported losses
DDS_LOST_KEY = "recorder.dds_lost"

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
# metadata.yaml


@dataclass
class _TopicInfo:
    name: str
    msgtype: str
    serialization_format: str
    qos: list[Qos]
    type_hash: str
    count: int


def _metadata_info(file_name: str, topics: Sequence[_TopicInfo], start_ns: int, end_ns: int,
                   custom_data: Mapping[str, str], ros_distro: str) -> dict[str, Any]:
    """metadata.yaml's rosbag2_bagfile_information of a one-file MCAP bag, as rosbag2 version 9 writes it.

    custom_data is always a mapping ({} when empty): rosbag2's C++ reader converts it to a map.
    """
    count = sum(t.count for t in topics)
    start = start_ns if count else 0
    duration = max(0, end_ns - start_ns) if count else 0
    info = {
        "version": BAG_VERSION,
        "storage_identifier": "mcap",
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.msgtype, "serialization_format": t.serialization_format,
                                "offered_qos_profiles": dump_qos_v9(t.qos), "type_description_hash": t.type_hash},
             "message_count": t.count}
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": dict(custom_data),
        "ros_distro": ros_distro,
    }
    return info


def _yaml(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=False, sort_keys=False)


def _replace_text(path: Path, text: str) -> None:
    """Write a file atomically: a reader (or a SIGKILL) sees the old or the new content, never half."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _read_metadata(bag_dir: Path) -> dict[str, Any]:
    """metadata.yaml's rosbag2_bagfile_information ({} when missing or unreadable)."""
    try:
        meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
        info = (meta or {}).get("rosbag2_bagfile_information")
    except (OSError, yaml.YAMLError, AttributeError):
        return {}
    return info if isinstance(info, dict) else {}


# ---------------------------------------------------------------------------------------------
# a bag that stays recoverable while it is written


class LiveBag:
    """A rosbag2 bag (MCAP, metadata version 9) written by rosbags that a SIGKILL cannot make unreadable.

    Unlike a plain rosbags Writer, whose MCAP summary and metadata.yaml appear only at close,
    :meth:`flush` closes the chunk being filled, hands the file content to the operating system and
    refreshes metadata.yaml, so after a kill every message written before the last flush is in a
    complete chunk that :func:`recover_bag` turns back into a complete bag. ``write`` is the rosbags
    writer's own (connection, log time in ns, CDR bytes), bound once for speed. ``compress``
    zstd-compresses the chunks (smaller files, more CPU).
    """

    def __init__(self, path: str | Path, *, custom_data: Mapping[str, str] | None = None, compress: bool = False):
        self.path = Path(path)
        self.custom_data = dict(custom_data or {})
        self.compress = compress
        self._writer: Writer | None = None
        self.write: Callable[[Connection, int, bytes | memoryview], None] = self._not_open

    def _not_open(self, connection: Connection, t_ns: int, data: bytes | memoryview) -> None:
        raise BagError(f"bag {self.path} is not open")

    @property
    def file_name(self) -> str:
        """Name of the MCAP file inside the bag directory."""
        return f"{self.path.name}.mcap"

    def open(self) -> None:
        """Create the bag directory, its MCAP file and a first metadata.yaml (OSError when that fails)."""
        writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        if self.compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        writer.open()
        storage = writer.storage
        # flush() drives the rosbags MCAP writer's chunking (rosbags 0.11: chunk, close_chunk, bio)
        if not all(hasattr(storage, name) for name in ("chunk", "close_chunk", "bio")):
            writer.abort()
            raise BagError("this rosbags version's MCAP writer has no close_chunk/bio; LiveBag needs rosbags 0.11")
        self._writer = writer
        self.write = writer.write
        self._write_metadata()

    def set_custom_data(self, key: str, value: str) -> None:
        """Add or replace one metadata.yaml custom_data entry (written at the next flush and at close)."""
        self.custom_data[key] = value
        if self._writer is not None:
            self._writer.set_custom_data(key, value)

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Qos]) -> Connection:
        """Register a topic (a ROS 2 Jazzy message type) with the QoS profiles its publishers offer."""
        writer = self._require_open()
        if msgtype not in jazzy_typestore().fielddefs:
            raise BagError(f"msgtype: {msgtype!r} is not a ROS 2 Jazzy message type")
        return writer.add_connection(topic, msgtype, typestore=jazzy_typestore(), offered_qos_profiles=list(qos))

    def flush(self) -> None:
        """Complete the pending chunk, pass everything to the OS and refresh metadata.yaml."""
        storage = self._require_open().storage
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        self._write_metadata()

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) and write the final metadata.yaml."""
        writer = self._require_open()
        self._writer = None
        self.write = self._not_open
        writer.close()
        self._write_metadata(writer)

    @property
    def is_open(self) -> bool:
        """Whether the bag takes messages."""
        return self._writer is not None

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open")
        return self._writer

    def _write_metadata(self, writer: Writer | None = None) -> None:
        writer = writer or self._require_open()
        topics = [_TopicInfo(c.topic, c.msgtype, c.ext.serialization_format, list(c.ext.offered_qos_profiles),
                             c.digest, writer.counts[c.id])
                  for c in writer.connections if isinstance(c.ext, ConnectionExtRosbag2)]
        info = _metadata_info(self.file_name, topics, writer.min_timestamp, writer.max_timestamp,
                              self.custom_data, ROS_DISTRO)
        _replace_text(self.path / "metadata.yaml", _yaml({"rosbag2_bagfile_information": info}))


# ---------------------------------------------------------------------------------------------
# recovery of a killed bag: the MCAP format (https://mcap.dev/spec) is records of
# opcode (u8), length (u64), body; a summary and footer end a complete file.

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_CHUNK_INDEX = 0x06, 0x07, 0x08
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
#: records that only appear after the data section
_SUMMARY_OPS = {_OP_FOOTER, _OP_CHUNK_INDEX, 0x0A, _OP_STATISTICS, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET,
                _OP_DATA_END}
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")
_MESSAGE_HEAD = struct.Struct("<HIQ")


class _Torn(Exception):
    """A record that does not fit in what was written."""


def _record(op: int, body: bytes) -> bytes:
    return bytes([op]) + _U64.pack(len(body)) + body


def _string(value: str | bytes) -> bytes:
    data = value.encode() if isinstance(value, str) else value
    return _U32.pack(len(data)) + data


def _take_string(buf: bytes, pos: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + size
    if end > len(buf):
        raise _Torn
    return buf[pos + 4:end].decode(), end


@dataclass
class _Channel:
    record: bytes
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]


@dataclass
class _Chunk:
    record: bytes
    start_ns: int
    end_ns: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)


@dataclass
class _Scan:
    header: bytes = b""
    schemas: dict[int, tuple[bytes, str]] = field(default_factory=dict)
    channels: dict[int, _Channel] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    complete: bool = False
    loose_messages: int = 0
    torn_bytes: int = 0


def _parse_schema(record: bytes, scan: _Scan) -> None:
    body = record[9:]
    (schema_id,) = _U16.unpack_from(body, 0)
    name, _ = _take_string(body, 2)
    scan.schemas.setdefault(schema_id, (record, name))


def _parse_channel(record: bytes, scan: _Scan) -> None:
    body = record[9:]
    channel_id, schema_id = struct.unpack_from("<HH", body, 0)
    topic, pos = _take_string(body, 4)
    encoding, pos = _take_string(body, pos)
    (size,) = _U32.unpack_from(body, pos)
    pos += 4
    end = pos + size
    metadata = {}
    while pos < end:
        key, pos = _take_string(body, pos)
        value, pos = _take_string(body, pos)
        metadata[key] = value
    scan.channels.setdefault(channel_id, _Channel(record, schema_id, topic, encoding, metadata))


def _parse_chunk(record: bytes, scan: _Scan) -> _Chunk:
    """A chunk record's messages (offsets into its records) and the schemas/channels it defines."""
    body = record[9:]
    start_ns, end_ns, uncompressed_size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    compression, pos = _take_string(body, _CHUNK_HEAD.size)
    (compressed_size,) = _U64.unpack_from(body, pos)
    pos += 8
    if pos + compressed_size != len(body):
        raise _Torn
    try:
        records = decompress(body[pos:], compression, uncompressed_size, crc)
    except (ReaderError, ValueError, RuntimeError) as exc:
        raise _Torn from exc
    chunk = _Chunk(record, start_ns, end_ns, compression, compressed_size, uncompressed_size)
    offset, size = 0, len(records)
    while offset < size:
        if offset + 9 > size:
            raise _Torn
        op = records[offset]
        (length,) = _U64.unpack_from(records, offset + 1)
        end = offset + 9 + length
        if end > size:
            raise _Torn
        if op == _OP_MESSAGE:
            channel_id, _, log_ns = _MESSAGE_HEAD.unpack_from(records, offset + 9)
            chunk.index.setdefault(channel_id, []).append((log_ns, offset))
        elif op == _OP_SCHEMA:
            _parse_schema(records[offset:end], scan)
        elif op == _OP_CHANNEL:
            _parse_channel(records[offset:end], scan)
        offset = end
    return chunk


def _scan_mcap(path: Path) -> _Scan:
    """Every complete record of an MCAP file's data section, up to its end or the first torn record."""
    scan = _Scan()
    size = path.stat().st_size
    with path.open("rb") as stream:
        if stream.read(8) != _MAGIC:
            raise BagError(f"path: {path} is not an MCAP file (no MCAP magic)")
        pos = 8
        while True:
            head = stream.read(9)
            if len(head) < 9:
                break
            op = head[0]
            (length,) = _U64.unpack_from(head, 1)
            if pos + 9 + length > size:
                break
            record = head + stream.read(length)
            if op in _SUMMARY_OPS:
                scan.complete = True
                break
            try:
                if op == _OP_HEADER:
                    scan.header = record
                elif op == _OP_SCHEMA:
                    _parse_schema(record, scan)
                elif op == _OP_CHANNEL:
                    _parse_channel(record, scan)
                elif op == _OP_CHUNK:
                    scan.chunks.append(_parse_chunk(record, scan))
                elif op == _OP_MESSAGE:
                    scan.loose_messages += 1
            except (_Torn, struct.error, UnicodeDecodeError):
                break
            pos += len(record)
        scan.torn_bytes = 0 if scan.complete else size - pos
    return scan


def _complete_message_count(path: Path) -> int | None:
    """The message count of a complete MCAP file (footer and summary readable), None if it is not complete."""
    size = path.stat().st_size
    if size < 8 + 37:
        return None
    with path.open("rb") as stream:
        stream.seek(size - 37)
        tail = stream.read(37)
    if not (tail[-8:] == _MAGIC and tail[0] == _OP_FOOTER and _U64.unpack_from(tail, 1)[0] == 20):
        return None
    reader = McapReader(path)
    try:
        reader.open()
    except (ReaderError, struct.error, ValueError, KeyError, IndexError, AssertionError):
        return None
    count = reader.metadata.message_count
    reader.close()
    return count


def _mcap_file(bag_dir: Path) -> Path:
    info = _read_metadata(bag_dir)
    names = [Path(str(p)).name for p in info.get("relative_file_paths") or []]
    candidates = [bag_dir / n for n in names if (bag_dir / n).is_file()] or sorted(bag_dir.glob("*.mcap"))
    if len(candidates) != 1:
        raise BagError(f"path: {bag_dir} should hold exactly one .mcap file, found "
                       f"{[c.name for c in candidates] or 'none'}")
    return candidates[0]


def _topic_infos(scan: _Scan, old: Mapping[str, Any]) -> list[_TopicInfo]:
    """The bag's topics with their counts; type hashes from the old metadata.yaml or the Jazzy set."""
    old_hashes = {}
    for entry in old.get("topics_with_message_count") or []:
        meta = (entry or {}).get("topic_metadata") or {}
        old_hashes[(meta.get("name"), meta.get("type"))] = meta.get("type_description_hash") or ""
    counts: dict[int, int] = {}
    for chunk in scan.chunks:
        for channel_id, entries in chunk.index.items():
            counts[channel_id] = counts.get(channel_id, 0) + len(entries)
    store = jazzy_typestore()
    topics = []
    for channel_id in sorted(scan.channels):
        channel = scan.channels[channel_id]
        msgtype = scan.schemas.get(channel.schema_id, (b"", ""))[1]
        type_hash = old_hashes.get((channel.topic, msgtype)) or (
            store.hash_rihs01(msgtype) if msgtype in store.fielddefs else "")
        qos = parse_qos(channel.metadata.get("offered_qos_profiles", ""))
        topics.append(_TopicInfo(channel.topic, msgtype, channel.encoding, qos, type_hash,
                                 counts.get(channel_id, 0)))
    return topics


def _write_recovered(scan: _Scan, target: Path, metadata_text: str) -> None:
    # metadata_text: the bag information (without the rosbag2_bagfile_information key), as rosbag2
    # stores it in the file's "rosbag2" metadata record
    """A complete MCAP file of the scanned chunks, with regenerated message indexes and summary."""
    with target.open("wb") as out:
        out.write(_MAGIC)
        out.write(scan.header or _record(_OP_HEADER, _string("ros2") + _string("flexbase_control recover_bag")))
        chunk_indexes = []
        for chunk in scan.chunks:
            chunk_start = out.tell()
            out.write(chunk.record)
            chunk_end = out.tell()
            offsets = b""
            for channel_id in sorted(chunk.index):
                entries = chunk.index[channel_id]
                offsets += struct.pack("<HQ", channel_id, out.tell())
                pairs = b"".join(struct.pack("<QQ", log_ns, offset) for log_ns, offset in entries)
                out.write(_record(_OP_MESSAGE_INDEX, _U16.pack(channel_id) + _string(pairs)))
            chunk_indexes.append(_record(_OP_CHUNK_INDEX, struct.pack("<QQQQ", chunk.start_ns, chunk.end_ns,
                                                                      chunk_start, chunk_end - chunk_start)
                                         + _string(offsets) + _U64.pack(out.tell() - chunk_end)
                                         + _string(chunk.compression)
                                         + struct.pack("<QQ", chunk.compressed_size, chunk.uncompressed_size)))
        metadata_start = out.tell()
        out.write(_record(_OP_METADATA, _string("rosbag2") + _string(_string("serialized_metadata")
                                                                     + _string(metadata_text))))
        metadata_end = out.tell()
        out.write(_record(_OP_DATA_END, _U32.pack(0)))

        groups: list[tuple[int, int, int]] = []

        def group(op: int, records: Sequence[bytes]) -> None:
            start = out.tell()
            for rec in records:
                out.write(rec)
            if records:
                groups.append((op, start, out.tell() - start))

        summary_start = out.tell()
        group(_OP_SCHEMA, [rec for _, (rec, _) in sorted(scan.schemas.items())])
        group(_OP_CHANNEL, [ch.record for _, ch in sorted(scan.channels.items())])
        group(_OP_CHUNK_INDEX, chunk_indexes)
        group(_OP_METADATA_INDEX, [_record(_OP_METADATA_INDEX, struct.pack("<QQ", metadata_start,
                                                                          metadata_end - metadata_start)
                                           + _string("rosbag2"))])
        per_channel: dict[int, int] = {}
        times = []
        for chunk in scan.chunks:
            for channel_id, entries in chunk.index.items():
                per_channel[channel_id] = per_channel.get(channel_id, 0) + len(entries)
                times.extend((min(e[0] for e in entries), max(e[0] for e in entries)))
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(per_channel.items()))
        statistics = struct.pack("<QHIIIIQQ", sum(per_channel.values()), len(scan.schemas), len(scan.channels),
                                 0, 1, len(scan.chunks), min(times, default=0), max(times, default=0))
        group(_OP_STATISTICS, [_record(_OP_STATISTICS, statistics + _string(counts))])
        summary_offset_start = out.tell()
        for op, start, length in groups:
            out.write(_record(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, start, length)))
        out.write(_record(_OP_FOOTER, struct.pack("<QQI", summary_start, summary_offset_start, 0)))
        out.write(_MAGIC)
        out.flush()
        os.fsync(out.fileno())


def recover_bag(path: str | Path) -> Path:
    """Make a bag whose recorder was killed (SIGKILL, crash) complete again; the bag directory.

    The MCAP file is rebuilt from its complete chunks: a torn last chunk is dropped, the message
    indexes of the kept chunks are regenerated and a summary and footer appended; metadata.yaml is
    rewritten from the recovered content (custom_data and type hashes kept from the one the recorder
    refreshed). A bag that is already complete is left untouched (only a missing or stale metadata.yaml
    is rewritten). The rebuilt file replaces the old one atomically, so the directory needs free space
    for one more copy of the MCAP file while it runs. Messages an MCAP writer put outside chunks
    (not done by this recorder, rosbags or rosbag2) are not kept; their count is logged.
    """
    bag_dir = Path(path)
    if bag_dir.is_file():
        bag_dir = bag_dir.parent
    if not bag_dir.is_dir():
        raise BagError(f"path: bag directory {bag_dir} does not exist")
    mcap = _mcap_file(bag_dir)
    old = _read_metadata(bag_dir)
    complete_count = _complete_message_count(mcap)
    complete = complete_count is not None
    if complete and old.get("message_count") == complete_count:
        return bag_dir
    scan = _scan_mcap(mcap)
    topics = _topic_infos(scan, old)
    times = [log_ns for chunk in scan.chunks for entries in chunk.index.values() for log_ns, _ in entries]
    custom = {str(k): str(v) for k, v in (old.get("custom_data") or {}).items()}
    distro = str(old.get("ros_distro") or ROS_DISTRO)
    info = _metadata_info(mcap.name, topics, min(times, default=0), max(times, default=0), custom, distro)
    if not complete:
        tmp = mcap.with_name(mcap.name + ".recovering")
        _write_recovered(scan, tmp, _yaml(info))
        os.replace(tmp, mcap)
        _log.info("recovered %s: %d messages in %d chunks, dropped %d bytes of torn tail%s", bag_dir,
                  sum(t.count for t in topics), len(scan.chunks), scan.torn_bytes,
                  f", {scan.loose_messages} messages outside chunks not kept" if scan.loose_messages else "")
    _replace_text(bag_dir / "metadata.yaml", _yaml({"rosbag2_bagfile_information": info}))
    return bag_dir


def recover_main(argv: Sequence[str] | None = None) -> int:
    """Command line of :func:`recover_bag`: ``flexbase-recover-bag BAG_DIR [BAG_DIR ...]``."""
    parser = argparse.ArgumentParser(description="Make rosbag2 MCAP bags of a killed recorder readable again.")
    parser.add_argument("bags", nargs="+", type=Path, help="bag directories")
    options = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    code = 0
    for bag in options.bags:
        try:
            print(recover_bag(bag))
        except (BagError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = 1
    return code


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


class Recorder(Node):
    """Records topics, undecoded, into a rosbag2 MCAP bag that a SIGKILL leaves recoverable."""

    def __init__(self, **kwargs: Any):
        super().__init__("recorder", **kwargs)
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
        self.bag = LiveBag(self.output_dir, custom_data={**self.custom_data, DDS_LOST_KEY: "{}"})
        self._open_bag()
        try:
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
            self._recording = True
        except BaseException:
            self.close()
            raise
        self.get_logger().info(f"recording {len(self._topics)} topics into {self.bag.path} "
                               f"(chunks completed every {self.flush_interval_s:g} s)")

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
        self.min_free_space_mb = int(values["min_free_space_mb"])
        output = Path(values["output_dir"]).expanduser() if values["output_dir"] else default_output_dir()
        self.output_dir = output.absolute()
        if self.output_dir.exists() or self.output_dir.is_symlink():
            raise NodeStartError(f"output_dir: {self.output_dir} exists already; the recorder writes a new bag "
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

    @staticmethod
    def _free_space_mb(path: Path) -> float:
        return shutil.disk_usage(path).free / 1e6

    def _open_bag(self) -> None:
        try:
            self.bag.open()
        except (OSError, WriterError) as exc:
            # a half-made directory would make the next start refuse "exists already"
            with contextlib.suppress(OSError):
                if self.output_dir.is_dir():
                    shutil.rmtree(self.output_dir)
            raise NodeStartError(f"output_dir: cannot create bag {self.output_dir}: {exc}") from None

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
        bag = self.bag

        def on_message(raw: bytes, t_ns: int) -> None:
            if not self._recording:
                self.dropped += 1
                return
            connection = topic.connection
            if connection is None:
                connection = self._register(topic)
            try:
                bag.write(connection, t_ns, raw)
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
        free_mb = self._free_space_mb(self.output_dir)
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
        values: dict[str, Any] = {
            "path": str(self.bag.path), "messages": messages,
            "bytes": sum(t.bytes for t in self._topics.values()), "write_failures": self.write_failures,
            "dropped_while_stopped": self.dropped, "dds_lost": sum(t.lost for t in self._topics.values()),
            "process_cpu_per_message_us": self._cpu_per_message_us, "flushes": self.flushes,
            "last_flush_age_s": time.monotonic() - self._last_flush,
            "free_space_mb": self._free_space_mb(self.output_dir) if self.output_dir.exists() else 0.0,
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
        elif problems:
            level, message = WARN, f"recording; problems on {', '.join(problems)}"
        else:
            level, message = OK, f"recording {messages} messages"
        self._diagnostics.publish(diagnostic_array(self, [status(f"{self.get_name()}: bag", level, message, values,
                                                                 hardware_id=str(self.bag.path))]))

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

    def close(self) -> None:
        """Finish the bag (summary and metadata.yaml); called once spinning has ended."""
        self._recording = False
        if not self.bag.is_open:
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
    # the start-up objects (message definitions above all) never die: keeping them out of the
    # collector's scans avoids full-collection pauses of tens of ms while recording
    gc.collect()
    gc.freeze()
    try:
        next_spin = 0.0
        while node.context.ok() and not node.stop_requested and not node.failed:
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
