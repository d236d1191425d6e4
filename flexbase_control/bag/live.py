# SPDX-License-Identifier: BSD-3-Clause
"""A rosbag2 bag written while messages arrive, that stays recoverable: MCAP chunks and metadata.yaml.

Used by the recorder node (flexbase_control.ros.recorder), which documents what a stop or a kill can lose.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.rosbag2.metadata import dump_qos_v9

from flexbase_control.bag.messages import BagError, jazzy_typestore
from flexbase_control.bag.writer import BAG_VERSION

#: the ROS distribution whose message definitions the bag carries
ROS_DISTRO = "jazzy"
# ---------------------------------------------------------------------------------------------
# metadata.yaml


@dataclass
class TopicInfo:
    """One topic of a bag as metadata.yaml lists it: name, type, serialisation, QoS and message count."""

    name: str
    msgtype: str
    serialization_format: str
    qos: list[Qos]
    type_hash: str
    count: int


def metadata_info(file_name: str, topics: Sequence[TopicInfo], start_ns: int, end_ns: int,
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


def to_yaml(value: Any) -> str:
    """YAML as rosbag2 writes metadata.yaml: block style, keys in their order."""
    return yaml.safe_dump(value, default_flow_style=False, sort_keys=False)


def replace_text(path: Path, text: str) -> None:
    """Write a file atomically: a reader (or a SIGKILL) sees the old or the new content, never half."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def read_metadata(bag_dir: Path) -> dict[str, Any]:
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
        topics = [TopicInfo(c.topic, c.msgtype, c.ext.serialization_format, list(c.ext.offered_qos_profiles),
                             c.digest, writer.counts[c.id])
                  for c in writer.connections if isinstance(c.ext, ConnectionExtRosbag2)]
        info = metadata_info(self.file_name, topics, writer.min_timestamp, writer.max_timestamp,
                              self.custom_data, ROS_DISTRO)
        replace_text(self.path / "metadata.yaml", to_yaml({"rosbag2_bagfile_information": info}))
