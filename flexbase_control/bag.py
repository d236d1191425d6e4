"""rosbag2 (MCAP) recording and reading of the contract topics, with the `rosbags` library.

Writing: :class:`BagWriter` produces a rosbag2 directory (metadata version 9, as ROS 2
Jazzy writes it, MCAP storage) whose messages are serialised with the Jazzy message
definitions, so ``ros2 bag play`` / ``ros2 bag info`` on a Jazzy install accept it. The
bag's log time of every message is its simulation time, and so is its ``header.stamp``.

Reading: :func:`read_bag` turns the contract topics of any rosbag2 bag that rosbags reads
(MCAP or sqlite3, metadata versions 1 to 9, recorded by this package or by
``ros2 bag record`` on a real robot) into numpy arrays, one :class:`TopicData` per topic,
decoding each message with the type recorded in the bag.

Topic contract (README.md, "Topics", plus the momentum topic of the estimator):

- ``/joint_states`` sensor_msgs/msg/JointState: arm joint position, velocity, effort;
- ``/effort_controller/commands`` std_msgs/msg/Float64MultiArray: commanded joint torques, N m;
- ``/base_marker/pose`` geometry_msgs/msg/PoseStamped: camera marker on the base, world frame;
- ``/flexbase/base_state`` nav_msgs/msg/Odometry (estimate): pose.position = S b (m),
  twist.linear = S b-dot (m/s);
- ``/flexbase/sim/base_truth`` nav_msgs/msg/Odometry: the same quantities, true (simulation);
- ``/flexbase/momentum`` nav_msgs/msg/Odometry: pose.position = p (kg m/s), twist.linear =
  p-dot (N), twist.angular = p-ddot (N/s), child_frame_id ``momentum``.

b is the base displacement from the unstretched-spring position and S the base axes
(3 x nb), so ``S b`` is that displacement along the world axes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EFFORT_COMMANDS = "/effort_controller/commands"
TOPIC_MARKER_POSE = "/base_marker/pose"
TOPIC_BASE_STATE = "/flexbase/base_state"
TOPIC_BASE_TRUTH = "/flexbase/sim/base_truth"
TOPIC_MOMENTUM = "/flexbase/momentum"

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

#: rosbag2 metadata version written (9 is what ROS 2 Jazzy's rosbag2 writes).
BAG_VERSION = 9

#: how ROS 2 writes an infinite QoS duration (RMW_DURATION_INFINITE) into bag metadata.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)

_NS_PER_S = 1_000_000_000


class BagError(ValueError):
    """A bag that cannot be written or read as asked, with the reason in the message."""


def qos_profile(*, reliable: bool = False, depth: int = 1) -> Qos:
    """A QoS profile as ``ros2 bag record`` stores it in metadata (offered_qos_profiles).

    The default is the contract's high-rate profile: best effort, keep last(1), volatile.
    """
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.VOLATILE,
        deadline=_INFINITE,
        lifespan=_INFINITE,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE,
        avoid_ros_namespace_conventions=False,
    )


#: typed messages handed to rosbags together (a few hundred kB at the contract's sizes)
WRITE_BATCH = 1024
#: every contract topic this module writes is high rate: best effort, keep last(1).
HIGH_RATE_QOS = qos_profile()


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """The ROS 2 Jazzy message definitions (shared, read-only)."""
    return get_typestore(Stores.ROS2_JAZZY)


def _to_ns(t_s: float, name: str = "t_s") -> int:
    t = float(t_s)
    if not math.isfinite(t) or t < 0:
        raise BagError(f"{name}: a time stamp must be finite and >= 0 s, got {t_s!r}")
    return round(t * _NS_PER_S)


def _vector(value: Any, size: int | None, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).ravel()
    if size is not None and arr.size != size:
        raise BagError(f"{name}: expected {size} values, got {arr.size}")
    return arr


_ZERO_COVARIANCE = np.zeros(36)
_ZERO_COVARIANCE.flags.writeable = False


def _covariance(value: Any, name: str) -> np.ndarray:
    if value is None:
        return _ZERO_COVARIANCE
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != 36:
        raise BagError(f"{name}: expected a 6x6 matrix (36 values), got shape {arr.shape}")
    return arr.reshape(36)


class _Template:
    """A message of fixed layout (same strings, same array lengths) serialised by patching its numbers.

    rosbags serialises a message in about 15 us; a 3 kHz run writes 10,000 of them per simulated
    second. A template is serialised once by rosbags with a sentinel in every patched field, the
    byte offsets of those fields are found, and each message is then a copy of the template with
    the stamp and the doubles written in place (little-endian CDR, as rosbags writes it). The
    test suite compares the bytes with rosbags' own serialisation.
    """

    _SENTINEL_SEC, _SENTINEL_NSEC = 0x5EC0_5EC1, 0x2A5F_0E11

    def __init__(self, store: Typestore, msgtype: str, msg: object, arrays: Mapping[str, int],
                 stamped: bool = True):
        data = bytes(store.serialize_cdr(msg, msgtype))
        if data[:4] != b"\x00\x01\x00\x00":
            raise BagError(f"{msgtype}: expected little-endian CDR from rosbags")
        self.template = data
        self.stamp_offset = self._find(data, struct.pack("<iI", self._SENTINEL_SEC, self._SENTINEL_NSEC),
                                       f"{msgtype} stamp") if stamped else None
        self.offsets = {}
        for name, base in arrays.items():
            self.offsets[name] = self._find(data, struct.pack("<d", _sentinel(base)), f"{msgtype}.{name}")

    @staticmethod
    def _find(data: bytes, pattern: bytes, what: str) -> int:
        offset = data.find(pattern)
        if offset < 0 or data.find(pattern, offset + 1) >= 0:
            raise BagError(f"{what}: cannot locate the field in the serialised template")
        return offset

    def render(self, t_ns: int | None, arrays: Mapping[str, np.ndarray]) -> bytes:
        """The serialised message with this stamp and these arrays (doubles, lengths as in the template)."""
        buf = self._buffer
        if self.stamp_offset is not None:
            sec, nanosec = divmod(t_ns, _NS_PER_S)
            struct.pack_into("<iI", buf, self.stamp_offset, sec, nanosec)
        views = self._views
        for name, values in arrays.items():
            views[name][:] = values
        return bytes(buf)

    def bind(self, sizes: Mapping[str, int]) -> _Template:
        """Prepare the writable buffer and the little-endian views of its arrays (sizes in doubles)."""
        self._buffer = bytearray(self.template)
        self._views = {name: np.frombuffer(self._buffer, dtype="<f8", count=sizes[name], offset=offset)
                       for name, offset in self.offsets.items()}
        return self


def _sentinel(base: int, count: int = 1) -> float | np.ndarray:
    """Distinct, recognisable doubles for locating fields in a serialised template."""
    values = 1.0e-300 * (1 + base * 97 + np.arange(count)) + 0.123456789e-301
    return float(values[0]) if count == 1 else values


class BagWriter:
    """Writes a rosbag2 bag directory (MCAP storage, metadata version 9) of the contract topics.

    Use as a context manager; the bag is complete (metadata.yaml written) when the block
    ends without an exception. ``path`` must not exist. ``custom_data`` (string keys and
    string values) goes into metadata.yaml's ``custom_data``. Topics are registered on
    their first message, with the Jazzy message definition and a best-effort keep-last(1)
    QoS profile. Times are in seconds (simulation time): each message is logged at
    ``t_s`` and its header stamp, where it has one, is ``t_s`` too.

    The typed methods hand their messages to rosbags WRITE_BATCH at a time (and ``close`` the
    rest): written between simulation steps one by one, rosbags' code ran cold each time;
    batched, an offline run is about 5 % faster. ``write_serialized`` (the recorder) writes at
    once, after whatever is batched.
    """

    def __init__(self, path: str | Path, *, custom_data: Mapping[str, str] | None = None):
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"path: {self.path} exists already; a bag is written into a new directory")
        self.custom_data: dict[str, str] = {}
        for key, value in (custom_data or {}).items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise BagError(f"custom_data[{key!r}]: keys and values must be strings (JSON-encode "
                               f"arrays), got {type(value).__name__}")
            self.custom_data[key] = value
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        store = jazzy_typestore()
        self._store = store
        types = store.types
        self._header = types["std_msgs/msg/Header"]
        self._time = types["builtin_interfaces/msg/Time"]
        self._joint_state = types[JOINT_STATE]
        self._multi_array = types[FLOAT64_MULTI_ARRAY]
        self._layout = types["std_msgs/msg/MultiArrayLayout"]
        self._odometry = types[ODOMETRY]
        self._pose_cov = types["geometry_msgs/msg/PoseWithCovariance"]
        self._twist_cov = types["geometry_msgs/msg/TwistWithCovariance"]
        self._pose = types["geometry_msgs/msg/Pose"]
        self._twist = types["geometry_msgs/msg/Twist"]
        self._point = types["geometry_msgs/msg/Point"]
        self._vector3 = types["geometry_msgs/msg/Vector3"]
        self._quaternion = types["geometry_msgs/msg/Quaternion"]
        self._pose_stamped = types[POSE_STAMPED]
        self._templates: dict[tuple, _Template] = {}
        self._batch: list[tuple[Connection, int, bytes]] = []
        self._names_given: tuple = ()
        self._names: tuple[str, ...] = ()

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Create the bag directory and its MCAP file."""
        if self._writer is not None:
            raise BagError(f"bag {self.path} is already open")
        writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        try:
            writer.open()
        except WriterError as exc:
            raise BagError(f"path: {exc}") from None
        self._writer = writer

    def set_custom_data(self, values: Mapping[str, str]) -> None:
        """Add or replace metadata.yaml custom_data entries (string values), also while the bag is open."""
        for key, value in values.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise BagError(f"custom_data[{key!r}]: keys and values must be strings (JSON-encode "
                               f"arrays), got {type(value).__name__}")
            self.custom_data[key] = value
            if self._writer is not None:
                self._writer.set_custom_data(key, value)

    def close(self) -> None:
        """Finish the MCAP file and write metadata.yaml."""
        self._flush_batch()
        writer, self._writer = self._require_open(), None
        writer.close()

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._writer is None:
            return
        if exc_type is None:
            self.close()
            return
        # a failed run leaves no half-written bag that looks complete
        writer, self._writer = self._writer, None
        self._batch.clear()
        writer.abort()

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open (use BagWriter as a context manager)")
        return self._writer

    def _connection(self, topic: str, msgtype: str, qos: Sequence[Qos] | None = None,
                    msgdef: str | None = None, rihs01: str | None = None) -> Connection:
        conn = self._connections.get(topic)
        if conn is not None:
            if conn.msgtype != msgtype:
                raise BagError(f"topic {topic}: registered as {conn.msgtype}, cannot also carry {msgtype}")
            return conn
        writer = self._require_open()
        if msgdef is None and msgtype not in self._store.fielddefs:
            raise BagError(f"msgtype: {msgtype!r} is not a ROS 2 Jazzy message type; pass msgdef and rihs01")
        conn = writer.add_connection(topic, msgtype, typestore=self._store, msgdef=msgdef, rihs01=rihs01,
                                     offered_qos_profiles=list(qos) if qos is not None else [HIGH_RATE_QOS])
        self._connections[topic] = conn
        return conn

    # -- contract topics ----------------------------------------------------------------------
    def _stamp_template(self, frame_id: str):
        return self._header(stamp=self._time(sec=_Template._SENTINEL_SEC, nanosec=_Template._SENTINEL_NSEC),
                            frame_id=frame_id)

    def _write_raw(self, topic: str, msgtype: str, t_ns: int, data: bytes) -> None:
        batch = self._batch
        batch.append((self._connection(topic, msgtype), t_ns, data))
        if len(batch) >= WRITE_BATCH:
            self._flush_batch()

    def _flush_batch(self) -> None:
        """Hand the batched messages to rosbags, in the order they came."""
        if self._batch:
            write = self._require_open().write
            for conn, t_ns, data in self._batch:
                write(conn, t_ns, data)
            self._batch.clear()

    def joint_state(self, t_s: float, names: Sequence[str], position: Any, velocity: Any,
                    effort: Any) -> None:
        """One /joint_states message; velocity or effort may be None (sent empty, as ROS allows)."""
        t_ns = _to_ns(t_s)
        given = tuple(names)
        if given != self._names_given:  # the same names every message: converted once
            self._names_given, self._names = given, tuple(str(n) for n in given)
        names = self._names
        n = len(names)
        arrays = {"position": _vector(position, n, "position")}
        if velocity is not None:
            arrays["velocity"] = _vector(velocity, n, "velocity")
        if effort is not None:
            arrays["effort"] = _vector(effort, n, "effort")
        key = (JOINT_STATE, names, tuple(arrays))
        template = self._templates.get(key)
        if template is None:
            fields = {name: _sentinel(i, n) if name in arrays else np.empty(0)
                      for i, name in enumerate(("position", "velocity", "effort"))}
            msg = self._joint_state(header=self._stamp_template(""), name=list(names), **fields)
            template = self._templates[key] = _Template(
                self._store, JOINT_STATE, msg, {name: i for i, name in enumerate(("position", "velocity", "effort"))
                                                if name in arrays}).bind(dict.fromkeys(arrays, n))
        self._write_raw(TOPIC_JOINT_STATES, JOINT_STATE, t_ns, template.render(t_ns, arrays))

    def effort_command(self, t_s: float, tau: Any) -> None:
        """One /effort_controller/commands message (joint torques, N m, arm joint order)."""
        t_ns = _to_ns(t_s)
        data = _vector(tau, None, "tau")
        key = (FLOAT64_MULTI_ARRAY, data.size)
        template = self._templates.get(key)
        if template is None:
            msg = self._multi_array(layout=self._layout(dim=[], data_offset=0), data=_sentinel(0, data.size)
                                    if data.size > 1 else np.array([_sentinel(0)]))
            template = self._templates[key] = _Template(self._store, FLOAT64_MULTI_ARRAY, msg, {"data": 0},
                                                        stamped=False).bind({"data": data.size})
        self._write_raw(TOPIC_EFFORT_COMMANDS, FLOAT64_MULTI_ARRAY, t_ns, template.render(None, {"data": data}))

    def odometry(self, topic: str, t_s: float, position: Any, velocity: Any, *,
                 pose_covariance: Any = None, twist_covariance: Any = None, angular: Any = None,
                 frame_id: str = "world", child_frame_id: str = "base") -> None:
        """One nav_msgs/Odometry message: pose.position, twist.linear (and twist.angular), identity
        orientation; covariances are 6x6 (zeros when None).

        Used for /flexbase/base_state and /flexbase/sim/base_truth (S b, S b-dot) and for
        /flexbase/momentum (p, p-dot, p-ddot as ``angular``, child_frame_id "momentum").
        """
        t_ns = _to_ns(t_s)
        arrays = {"position": _vector(position, 3, "position"), "linear": _vector(velocity, 3, "velocity"),
                  "angular": np.zeros(3) if angular is None else _vector(angular, 3, "angular"),
                  "pose_covariance": _covariance(pose_covariance, "pose_covariance"),
                  "twist_covariance": _covariance(twist_covariance, "twist_covariance")}
        key = (ODOMETRY, frame_id, child_frame_id)
        template = self._templates.get(key)
        if template is None:
            s = {name: _sentinel(i, arr.size) for i, (name, arr) in enumerate(arrays.items())}
            pose = self._pose(position=self._point(x=s["position"][0], y=s["position"][1], z=s["position"][2]),
                              orientation=self._quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            twist = self._twist(linear=self._vector3(x=s["linear"][0], y=s["linear"][1], z=s["linear"][2]),
                                angular=self._vector3(x=s["angular"][0], y=s["angular"][1], z=s["angular"][2]))
            msg = self._odometry(header=self._stamp_template(frame_id), child_frame_id=child_frame_id,
                                 pose=self._pose_cov(pose=pose, covariance=s["pose_covariance"]),
                                 twist=self._twist_cov(twist=twist, covariance=s["twist_covariance"]))
            template = self._templates[key] = _Template(self._store, ODOMETRY, msg,
                                                        {name: i for i, name in enumerate(arrays)}).bind(
                {name: arr.size for name, arr in arrays.items()})
        self._write_raw(topic, ODOMETRY, t_ns, template.render(t_ns, arrays))

    def marker_pose(self, t_s: float, position: Any, quaternion_xyzw: Any = (0.0, 0.0, 0.0, 1.0),
                    frame_id: str = "world", *, log_time_s: float | None = None) -> None:
        """One /base_marker/pose message (the camera marker on the base, world frame).

        ``t_s`` is the capture time (header stamp); ``log_time_s`` the time it arrived, which
        a camera's latency makes later (default: t_s).
        """
        t_ns = _to_ns(t_s)
        log_ns = t_ns if log_time_s is None else _to_ns(log_time_s, "log_time_s")
        quat = _vector(quaternion_xyzw, 4, "quaternion_xyzw")
        if not abs(np.linalg.norm(quat) - 1.0) < 1e-6:
            raise BagError(f"quaternion_xyzw: must be a unit quaternion, got norm {np.linalg.norm(quat)}")
        arrays = {"position": _vector(position, 3, "position"), "orientation": quat}
        key = (POSE_STAMPED, frame_id)
        template = self._templates.get(key)
        if template is None:
            p, q = _sentinel(0, 3), _sentinel(1, 4)
            pose = self._pose(position=self._point(x=p[0], y=p[1], z=p[2]),
                              orientation=self._quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            msg = self._pose_stamped(header=self._stamp_template(frame_id), pose=pose)
            template = self._templates[key] = _Template(self._store, POSE_STAMPED, msg,
                                                        {"position": 0, "orientation": 1}).bind(
                {"position": 3, "orientation": 4})
        self._write_raw(TOPIC_MARKER_POSE, POSE_STAMPED, log_ns, template.render(t_ns, arrays))

    def write_serialized(self, topic: str, msgtype: str, t_ns: int, rawdata: bytes | memoryview, *,
                         offered_qos_profiles: Sequence[Qos] | None = None, msgdef: str | None = None,
                         rihs01: str | None = None) -> None:
        """Store an already CDR-serialised message (as a recorder node receives it) at log time t_ns.

        The QoS profiles apply when the topic is first registered (default: best effort,
        keep last 1); ``msgdef`` / ``rihs01`` are needed only for types outside ROS 2 Jazzy.
        """
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer) or t_ns < 0:
            raise BagError(f"t_ns: expected a non-negative integer of nanoseconds, got {t_ns!r}")
        self._flush_batch()  # after the typed messages before it, as they came
        conn = self._connection(topic, msgtype, offered_qos_profiles, msgdef, rihs01)
        self._require_open().write(conn, int(t_ns), rawdata)


# ---------------------------------------------------------------------------------------------
# reading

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
            self.stamp_ns[i] = stamp.sec * _NS_PER_S + stamp.nanosec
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
        return TopicData(topic, msgtype, self.stamp_ns[:k] / _NS_PER_S, self.log_ns[:k] / _NS_PER_S,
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
    if not path.exists():
        raise BagError(f"path: bag {path} does not exist")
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
        raise BagError(f"cannot read bag {path}: {exc}") from None
    return {topic: ex.result(topic, msgtypes[topic]) for topic, ex in extractors.items()}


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
