# SPDX-License-Identifier: BSD-3-Clause
"""Recovery of a killed recorder's bag: the MCAP summary and metadata.yaml rebuilt from the complete chunks.

The MCAP format (https://mcap.dev/spec) is records of opcode (u8), length (u64), body; a summary and a
footer end a complete file. What survives a SIGKILL is every complete chunk.
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import McapReader, decompress

from flexbase_control.bag.live import ROS_DISTRO, TopicInfo, metadata_info, read_metadata, replace_text, to_yaml
from flexbase_control.bag.messages import BagError, jazzy_typestore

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

_log = logging.getLogger(__name__)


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
    info = read_metadata(bag_dir)
    names = [Path(str(p)).name for p in info.get("relative_file_paths") or []]
    candidates = [bag_dir / n for n in names if (bag_dir / n).is_file()] or sorted(bag_dir.glob("*.mcap"))
    if len(candidates) != 1:
        raise BagError(f"path: {bag_dir} should hold exactly one .mcap file, found "
                       f"{[c.name for c in candidates] or 'none'}")
    return candidates[0]


def _topic_infos(scan: _Scan, old: Mapping[str, Any]) -> list[TopicInfo]:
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
        topics.append(TopicInfo(channel.topic, msgtype, channel.encoding, qos, type_hash,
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
    old = read_metadata(bag_dir)
    complete_count = _complete_message_count(mcap)
    complete = complete_count is not None
    if complete and old.get("message_count") == complete_count:
        return bag_dir
    scan = _scan_mcap(mcap)
    topics = _topic_infos(scan, old)
    times = [log_ns for chunk in scan.chunks for entries in chunk.index.values() for log_ns, _ in entries]
    custom = {str(k): str(v) for k, v in (old.get("custom_data") or {}).items()}
    distro = str(old.get("ros_distro") or ROS_DISTRO)
    info = metadata_info(mcap.name, topics, min(times, default=0), max(times, default=0), custom, distro)
    if not complete:
        tmp = mcap.with_name(mcap.name + ".recovering")
        _write_recovered(scan, tmp, to_yaml(info))
        os.replace(tmp, mcap)
        _log.info("recovered %s: %d messages in %d chunks, dropped %d bytes of torn tail%s", bag_dir,
                  sum(t.count for t in topics), len(scan.chunks), scan.torn_bytes,
                  f", {scan.loose_messages} messages outside chunks not kept" if scan.loose_messages else "")
    replace_text(bag_dir / "metadata.yaml", to_yaml({"rosbag2_bagfile_information": info}))
    return bag_dir
