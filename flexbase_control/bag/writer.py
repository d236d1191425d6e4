# SPDX-License-Identifier: BSD-3-Clause
"""rosbag2 (MCAP) writing of the contract topics, with the `rosbags` library.

:class:`BagWriter` produces a rosbag2 directory (metadata version 9, as ROS 2 Jazzy writes
it, MCAP storage) whose messages are serialised with the Jazzy message definitions, so
``ros2 bag play`` / ``ros2 bag info`` on a Jazzy install accept it. The bag's log time of
every message is its simulation time, and so is its ``header.stamp``. The topics and their
fields are listed in flexbase_control/topics.py.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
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

from flexbase_control.bag.messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    NS_PER_S,
    ODOMETRY,
    POSE_STAMPED,
    BagError,
    jazzy_typestore,
)
from flexbase_control.bag.template import SENTINEL_STAMP, CdrTemplate, TemplateError, sentinels
from flexbase_control.topics import TOPIC_EFFORT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE

#: rosbag2 metadata version written (9 is what ROS 2 Jazzy's rosbag2 writes).
BAG_VERSION = 9

#: how ROS 2 writes an infinite QoS duration (RMW_DURATION_INFINITE) into bag metadata.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)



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


def _to_ns(t_s: float, name: str = "t_s") -> int:
    t = float(t_s)
    if not math.isfinite(t) or t < 0:
        raise BagError(f"{name}: a time stamp must be finite and >= 0 s, got {t_s!r}")
    return round(t * NS_PER_S)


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


def _render(template: CdrTemplate, t_ns: int | None, arrays: dict[str, np.ndarray]) -> bytes:
    """The template's bytes stamped t_ns (ns; None: unstamped) with these arrays."""
    if t_ns is not None:
        template.set_stamp(*divmod(t_ns, NS_PER_S))
    views = template.views
    for name, values in arrays.items():
        views[name][:] = values
    return template.message()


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
        self._templates: dict[tuple, CdrTemplate] = {}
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
        return self._header(stamp=self._time(sec=SENTINEL_STAMP[0], nanosec=SENTINEL_STAMP[1]),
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

    def _template(self, msgtype: str, msg: object, fields: dict[str, int], *, stamped: bool = True) -> CdrTemplate:
        """A message of fixed layout, serialised once by rosbags, to patch (flexbase_control.bag.template)."""
        try:
            return CdrTemplate(bytes(self._store.serialize_cdr(msg, msgtype)), fields, stamped=stamped, what=msgtype)
        except TemplateError as exc:
            raise BagError(str(exc)) from None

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
            fields = {name: sentinels(name, n) if name in arrays else np.empty(0)
                      for name in ("position", "velocity", "effort")}
            msg = self._joint_state(header=self._stamp_template(""), name=list(names), **fields)
            template = self._templates[key] = self._template(JOINT_STATE, msg, dict.fromkeys(arrays, n))
        self._write_raw(TOPIC_JOINT_STATES, JOINT_STATE, t_ns, _render(template, t_ns, arrays))

    def effort_command(self, t_s: float, tau: Any) -> None:
        """One /effort_controller/commands message (joint torques, N m, arm joint order)."""
        t_ns = _to_ns(t_s)
        data = _vector(tau, None, "tau")
        key = (FLOAT64_MULTI_ARRAY, data.size)
        template = self._templates.get(key)
        if template is None:
            msg = self._multi_array(layout=self._layout(dim=[], data_offset=0), data=sentinels("data", data.size))
            template = self._templates[key] = self._template(FLOAT64_MULTI_ARRAY, msg, {"data": data.size},
                                                             stamped=False)
        self._write_raw(TOPIC_EFFORT_COMMANDS, FLOAT64_MULTI_ARRAY, t_ns, _render(template, None, {"data": data}))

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
            s = {name: sentinels(name, arr.size) for name, arr in arrays.items()}
            pose = self._pose(position=self._point(x=s["position"][0], y=s["position"][1], z=s["position"][2]),
                              orientation=self._quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            twist = self._twist(linear=self._vector3(x=s["linear"][0], y=s["linear"][1], z=s["linear"][2]),
                                angular=self._vector3(x=s["angular"][0], y=s["angular"][1], z=s["angular"][2]))
            msg = self._odometry(header=self._stamp_template(frame_id), child_frame_id=child_frame_id,
                                 pose=self._pose_cov(pose=pose, covariance=s["pose_covariance"]),
                                 twist=self._twist_cov(twist=twist, covariance=s["twist_covariance"]))
            template = self._templates[key] = self._template(ODOMETRY, msg,
                                                             {name: arr.size for name, arr in arrays.items()})
        self._write_raw(topic, ODOMETRY, t_ns, _render(template, t_ns, arrays))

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
            p, q = sentinels("position", 3), sentinels("orientation", 4)
            pose = self._pose(position=self._point(x=p[0], y=p[1], z=p[2]),
                              orientation=self._quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            msg = self._pose_stamped(header=self._stamp_template(frame_id), pose=pose)
            template = self._templates[key] = self._template(POSE_STAMPED, msg, {"position": 3, "orientation": 4})
        self._write_raw(TOPIC_MARKER_POSE, POSE_STAMPED, log_ns, _render(template, t_ns, arrays))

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
