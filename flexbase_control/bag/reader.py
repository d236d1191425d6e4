# SPDX-License-Identifier: BSD-3-Clause
"""rosbag2 reading of the contract topics into numpy arrays, with the `rosbags` library.

:func:`read_bag` turns the contract topics of any rosbag2 bag that rosbags reads (MCAP or
sqlite3, metadata versions 1 to 9, recorded by this package or by ``ros2 bag record`` on a
real robot) into numpy arrays, one :class:`TopicData` per topic, decoding each message with
the type recorded in the bag.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import (
    Connection,
)

from flexbase_control.bag.messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    NS_PER_S,
    ODOMETRY,
    POSE_STAMPED,
    BagError,
    jazzy_typestore,
)


@dataclass
class TopicData:
    """The messages of one topic as arrays, in bag order.

    ``t_s`` (k,) are the header stamps in seconds (the bag log time for a type without a
    header, such as Float64MultiArray), ``bag_t_s`` (k,) the log times. ``fields`` holds the
    message content, per type:

    - JointState: ``names`` (n,) str, ``position``, ``velocity``, ``effort`` (k, n), NaN where
      a message lacks a joint or a field (joints are matched by name, so messages with a
      different order or a different joint set line up);
    - Float64MultiArray: ``data`` (k, n), NaN-padded if lengths differ;
    - Odometry: ``position``, ``velocity`` (twist linear), ``angular`` (twist angular) (k, 3),
      ``orientation`` (k, 4) xyzw, ``pose_covariance``, ``twist_covariance`` (k, 6, 6);
    - PoseStamped: ``position`` (k, 3), ``orientation`` (k, 4) xyzw;
    - any other type: no fields (only the times).

    ``frame_id`` / ``child_frame_id`` are those of the first message ("" if none).
    """

    topic: str
    msgtype: str
    t_s: np.ndarray
    bag_t_s: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = ""
    child_frame_id: str = ""

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def __len__(self) -> int:
        return int(self.t_s.size)


def _grow_rows(arr: np.ndarray, rows: int) -> np.ndarray:
    extra = np.full((rows - arr.shape[0], *arr.shape[1:]), np.nan, dtype=arr.dtype)
    return np.concatenate([arr, extra])


def _grow_cols(arr: np.ndarray, cols: int) -> np.ndarray:
    extra = np.full((arr.shape[0], cols - arr.shape[1]), np.nan, dtype=arr.dtype)
    return np.concatenate([arr, extra], axis=1)


class _Extractor:
    """Collects one topic's messages into preallocated arrays (grown if the count was wrong)."""

    has_header = True

    def __init__(self, capacity: int):
        self.capacity = max(capacity, 1)
        self.count = 0
        self.stamp_ns = np.zeros(self.capacity, dtype=np.int64)
        self.log_ns = np.zeros(self.capacity, dtype=np.int64)
        self.arrays: dict[str, np.ndarray] = {}
        self.frame_id = ""
        self.child_frame_id = ""

    def _alloc(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        arr = np.full((self.capacity, *shape), np.nan)
        self.arrays[name] = arr
        return arr

    def _ensure_capacity(self) -> None:
        if self.count < self.capacity:
            return
        self.capacity *= 2
        self.stamp_ns = np.concatenate([self.stamp_ns, np.zeros_like(self.stamp_ns)])
        self.log_ns = np.concatenate([self.log_ns, np.zeros_like(self.log_ns)])
        for name, arr in self.arrays.items():
            self.arrays[name] = _grow_rows(arr, self.capacity)

    def add(self, log_ns: int, msg: Any) -> None:
        self._ensure_capacity()
        i = self.count
        self.log_ns[i] = log_ns
        if self.has_header:
            stamp = msg.header.stamp
            self.stamp_ns[i] = stamp.sec * NS_PER_S + stamp.nanosec
            if i == 0:
                self.frame_id = msg.header.frame_id
        else:
            self.stamp_ns[i] = log_ns
        self.fill(i, msg)
        self.count += 1

    def fill(self, i: int, msg: Any) -> None:
        """Copy the content of message number i."""

    def result(self, topic: str, msgtype: str) -> TopicData:
        k = self.count
        fields = {name: arr[:k].copy() for name, arr in self.arrays.items()}
        fields.update(self.extra_fields())
        return TopicData(topic, msgtype, self.stamp_ns[:k] / NS_PER_S, self.log_ns[:k] / NS_PER_S,
                         fields, self.frame_id, self.child_frame_id)

    def extra_fields(self) -> dict[str, np.ndarray]:
        return {}


class _TimesOnly(_Extractor):
    has_header = False


class _JointStateExtractor(_Extractor):
    def __init__(self, capacity: int):
        super().__init__(capacity)
        self.names: list[str] = []
        self._columns: dict[tuple[str, ...], tuple[slice | np.ndarray, int]] = {}
        for name in ("position", "velocity", "effort"):
            self._alloc(name, (0,))

    def _index(self, names: Sequence[str], n_values: int) -> tuple[slice | np.ndarray, int]:
        key = tuple(names) if names else tuple(f"#{j}" for j in range(n_values))
        index = self._columns.get(key)
        if index is None:
            for name in key:
                if name not in self.names:
                    self.names.append(name)
            if len(self.names) > self.arrays["position"].shape[1]:
                for fname in ("position", "velocity", "effort"):
                    self.arrays[fname] = _grow_cols(self.arrays[fname], len(self.names))
            columns = np.array([self.names.index(name) for name in key], dtype=np.intp)
            # the usual case, every message in the first message's order, takes a cheap slice
            in_order = np.array_equal(columns, np.arange(columns.size))
            index = (slice(0, columns.size) if in_order else columns, columns.size)
            self._columns[key] = index
        return index

    def fill(self, i: int, msg: Any) -> None:
        columns, n = self._index(msg.name, len(msg.position))
        arrays = self.arrays
        for fname, values in (("position", msg.position), ("velocity", msg.velocity),
                              ("effort", msg.effort)):
            if len(values) == n:
                arrays[fname][i, columns] = values

    def extra_fields(self) -> dict[str, np.ndarray]:
        return {"names": np.array(self.names, dtype=str)}


class _MultiArrayExtractor(_Extractor):
    has_header = False

    def __init__(self, capacity: int):
        super().__init__(capacity)
        self._alloc("data", (0,))

    def fill(self, i: int, msg: Any) -> None:
        values = msg.data
        n = len(values)
        if n > self.arrays["data"].shape[1]:
            self.arrays["data"] = _grow_cols(self.arrays["data"], n)
        self.arrays["data"][i, :n] = values


class _OdometryExtractor(_Extractor):
    def __init__(self, capacity: int):
        super().__init__(capacity)
        self.position = self._alloc("position", (3,))
        self.orientation = self._alloc("orientation", (4,))
        self.velocity = self._alloc("velocity", (3,))
        self.angular = self._alloc("angular", (3,))
        self.pose_cov = self._alloc("pose_covariance", (6, 6))
        self.twist_cov = self._alloc("twist_covariance", (6, 6))

    def _ensure_capacity(self) -> None:
        super()._ensure_capacity()
        arrays = self.arrays
        self.position, self.orientation = arrays["position"], arrays["orientation"]
        self.velocity, self.angular = arrays["velocity"], arrays["angular"]
        self.pose_cov, self.twist_cov = arrays["pose_covariance"], arrays["twist_covariance"]

    def fill(self, i: int, msg: Any) -> None:
        if i == 0:
            self.child_frame_id = msg.child_frame_id
        pose, twist = msg.pose.pose, msg.twist.twist
        p, o, v, w = pose.position, pose.orientation, twist.linear, twist.angular
        self.position[i] = (p.x, p.y, p.z)
        self.orientation[i] = (o.x, o.y, o.z, o.w)
        self.velocity[i] = (v.x, v.y, v.z)
        self.angular[i] = (w.x, w.y, w.z)
        self.pose_cov[i] = msg.pose.covariance.reshape(6, 6)
        self.twist_cov[i] = msg.twist.covariance.reshape(6, 6)


class _PoseStampedExtractor(_Extractor):
    def __init__(self, capacity: int):
        super().__init__(capacity)
        self.position = self._alloc("position", (3,))
        self.orientation = self._alloc("orientation", (4,))

    def _ensure_capacity(self) -> None:
        super()._ensure_capacity()
        self.position, self.orientation = self.arrays["position"], self.arrays["orientation"]

    def fill(self, i: int, msg: Any) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        self.position[i] = (p.x, p.y, p.z)
        self.orientation[i] = (o.x, o.y, o.z, o.w)


_EXTRACTORS: dict[str, type[_Extractor]] = {
    JOINT_STATE: _JointStateExtractor,
    FLOAT64_MULTI_ARRAY: _MultiArrayExtractor,
    ODOMETRY: _OdometryExtractor,
    POSE_STAMPED: _PoseStampedExtractor,
}


def _add_missing_definitions(reader: AnyReader, msgtypes: Iterable[str]) -> None:
    """Let a bag whose connections carry no (or only some) definitions decode with the Jazzy ones."""
    missing = [t for t in msgtypes if t not in reader.typestore.fielddefs]
    if not missing:
        return
    jazzy = jazzy_typestore()
    unknown = [t for t in missing if t not in jazzy.fielddefs]
    if unknown:
        raise BagError(f"the bag has no definition of message type(s) {unknown} and ROS 2 Jazzy has none")
    reader.typestore.register({name: fdef for name, fdef in jazzy.fielddefs.items()
                               if name not in reader.typestore.fielddefs})


def read_bag(path: str | Path, topics: Iterable[str] | None = None) -> dict[str, TopicData]:
    """The messages of a rosbag2 bag (directory, or a single .mcap / .db3 file) as arrays.

    ``topics`` selects topics (all when None); a selected topic absent from the bag is
    absent from the result. Each topic is decoded with the message type and definition
    recorded in the bag (the Jazzy definitions where the bag carries none, as old sqlite3
    bags do); types other than JointState, Float64MultiArray, Odometry and PoseStamped
    give only their times. A topic recorded with more than one type is refused.
    """
    path = Path(path)
    check_bag_path(path)
    try:
        with AnyReader([path], default_typestore=jazzy_typestore()) as reader:
            wanted = None if topics is None else set(topics)
            by_topic: dict[str, list[Connection]] = {}
            for conn in reader.connections:
                if wanted is None or conn.topic in wanted:
                    by_topic.setdefault(conn.topic, []).append(conn)
            extractors: dict[str, _Extractor] = {}
            msgtypes: dict[str, str] = {}
            for topic, conns in by_topic.items():
                types = {c.msgtype for c in conns}
                if len(types) > 1:
                    raise BagError(f"topic {topic} was recorded with several types {sorted(types)}")
                msgtypes[topic] = types.pop()
                cls = _EXTRACTORS.get(msgtypes[topic], _TimesOnly)
                extractors[topic] = cls(sum(c.msgcount for c in conns))
            decoded = [t for t in msgtypes.values() if t in _EXTRACTORS]
            _add_missing_definitions(reader, decoded)
            selected = [c for topic, conns in by_topic.items() for c in conns]
            if selected:
                deserialize = reader.typestore.deserialize_cdr
                for conn, log_ns, raw in reader.messages(connections=selected):
                    extractor = extractors[conn.topic]
                    if type(extractor) is _TimesOnly:
                        extractor.add(log_ns, None)
                    else:
                        extractor.add(log_ns, deserialize(raw, conn.msgtype))
    except AnyReaderError as exc:
        hint = (f"; if its recorder was killed, `flexbase-recover-bag {path}` makes it readable"
                if path.is_dir() and any(path.glob("*.mcap")) else "")
        raise BagError(f"cannot read bag {path}: {exc}{hint}") from None
    return {topic: ex.result(topic, msgtypes[topic]) for topic, ex in extractors.items()}


def check_bag_path(path: str | Path) -> None:
    """Refuse, with what to do, a path that is no bag: missing, a folder without a bag, a killed recorder's."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"path: bag {path} does not exist")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        if any(path.glob("*.mcap")) or any(path.glob("*.db3")):
            raise BagError(f"{path}: no metadata.yaml: the recorder did not close the bag (killed?); "
                           f"run `flexbase-recover-bag {path}` first")
        raise BagError(f"{path}: not a rosbag2 bag (no metadata.yaml, no .mcap or .db3 file)")
    if path.is_file() and path.suffix not in (".mcap", ".db3"):
        raise BagError(f"{path}: not a rosbag2 bag (expected a bag directory, or a .mcap or .db3 file)")


def bag_custom_data(path: str | Path) -> dict[str, str]:
    """metadata.yaml's custom_data of a rosbag2 bag ({} when it has none).

    ``path`` is the bag directory, or one of its storage files (the metadata.yaml beside it
    is read); a bare storage file without metadata.yaml has no custom data.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"path: bag {path} does not exist")
    meta_path = (path if path.is_dir() else path.parent) / "metadata.yaml"
    if not meta_path.is_file():
        return {}
    try:
        meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise BagError(f"cannot read {meta_path}: {exc}") from None
    info = (meta or {}).get("rosbag2_bagfile_information") or {}
    custom = info.get("custom_data") or {}
    if not isinstance(custom, Mapping):
        raise BagError(f"{meta_path}: custom_data is not a mapping")
    return {str(k): str(v) for k, v in custom.items()}


#: custom_data key where the recorder node keeps the losses the DDS layer reported: JSON {topic: count}
DDS_LOST_KEY = "recorder.dds_lost"


def recorder_losses(custom: Mapping[str, str]) -> dict[str, int]:
    """{topic: messages lost before they reached the recorder} from a bag's custom_data ({} if none reported).

    A value that is not a JSON mapping of counts is a BagError: a bag must not pass as complete on a
    key nobody could read.
    """
    text = custom.get(DDS_LOST_KEY)
    if not text:
        return {}
    try:
        value = json.loads(text)
        lost = {str(topic): int(count) for topic, count in value.items()}
    except (ValueError, TypeError, AttributeError):
        raise BagError(f"custom_data {DDS_LOST_KEY}: expected JSON {{topic: count}}, got {text!r}") from None
    return {topic: count for topic, count in lost.items() if count}


def update_custom_data(path: str | Path, values: Mapping[str, str]) -> None:
    """Add or replace custom_data entries in a closed bag's metadata.yaml (string values)."""
    import yaml

    meta_path = Path(path) / "metadata.yaml"
    if not meta_path.is_file():
        raise BagError(f"path: {path} has no metadata.yaml (not a closed rosbag2 bag)")
    for key, value in values.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise BagError(f"custom_data[{key!r}]: keys and values must be strings, got {type(value).__name__}")
    meta = yaml.safe_load(meta_path.read_text())
    info = meta["rosbag2_bagfile_information"]
    custom = dict(info.get("custom_data") or {})
    custom.update(values)
    info["custom_data"] = custom
    tmp = meta_path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(meta, sort_keys=False))
    tmp.replace(meta_path)

