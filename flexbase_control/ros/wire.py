# SPDX-License-Identifier: BSD-3-Clause
"""The contract messages read from, and written to, their CDR bytes directly.

rclpy builds a Python object per message and per nested field: taking one nav_msgs/Odometry
costs about 40 us, a 3 kHz loop's whole budget for a few messages. The nodes take their
high-rate topics raw and decode only the numbers they need here (little-endian XCDR1, as
every ROS 2 rmw on this platform writes it), and publish commands as bytes. The test suite
checks every reader and writer against rclpy's own (de)serialisation.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from flexbase_control.bag.template import CdrTemplate, TemplateError

_HEADER = b"\x00\x01\x00\x00"  # CDR little endian
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")


class WireError(ValueError):
    """Bytes that are not the expected message (truncated, big-endian, lengths that do not fit)."""


def _check(raw: bytes) -> memoryview:
    if len(raw) < 12 or raw[:4] != _HEADER:
        raise WireError("not a little-endian CDR message")
    return memoryview(raw)


def _align(offset: int, size: int) -> int:
    # alignment counts from the end of the 4-byte encapsulation header
    rel = offset - 4
    return offset + (-rel % size)


def _string(buf: memoryview, offset: int) -> tuple[str, int]:
    offset = _align(offset, 4)
    (length,) = _U32.unpack_from(buf, offset)
    start = offset + 4
    end = start + length
    if length == 0 or end > len(buf):
        raise WireError("string does not fit in the message")
    return bytes(buf[start:end - 1]).decode("utf-8", errors="replace"), end


def _doubles(buf: memoryview, offset: int, count: int) -> tuple[np.ndarray, int]:
    offset = _align(offset, 8)
    end = offset + 8 * count
    if end > len(buf):
        raise WireError("array does not fit in the message")
    return np.frombuffer(buf, dtype="<f8", count=count, offset=offset), end


def _double_sequence(buf: memoryview, offset: int) -> tuple[np.ndarray, int]:
    offset = _align(offset, 4)
    (count,) = _U32.unpack_from(buf, offset)
    if count == 0:
        return np.empty(0), offset + 4
    return _doubles(buf, offset + 4, count)


def _header(buf: memoryview) -> tuple[float, str, int]:
    sec, nanosec = _STAMP.unpack_from(buf, 4)
    frame_id, offset = _string(buf, 12)
    return sec + 1e-9 * nanosec, frame_id, offset


class JointStateWire:
    """Reads sensor_msgs/JointState bytes; the joint names are decoded once per distinct name list."""

    def __init__(self) -> None:
        self._names_bytes: bytes | None = None
        self._names: list[str] = []
        #: header.frame_id of the last message read (a lockstep bridge's tag, see lockstep_tag)
        self.frame_id = ""

    def read(self, raw: bytes) -> tuple[float, list[str], np.ndarray, np.ndarray, np.ndarray]:
        """(stamp_s, names, position, velocity, effort); the arrays are read-only views of ``raw``."""
        try:
            buf = _check(raw)
            stamp, self.frame_id, offset = _header(buf)
            start = _align(offset, 4)
            cached = self._names_bytes
            if cached is not None and buf[start:start + len(cached)] == cached:
                names_bytes, offset = cached, start + len(cached)  # the usual case: the same joints as before
            else:
                (count,) = _U32.unpack_from(buf, start)
                if count > 10_000:
                    raise WireError(f"{count} joint names")
                offset = start + 4
                for _ in range(count):
                    _, offset = _string(buf, offset)
                names_bytes = bytes(buf[start:offset])
            if names_bytes != self._names_bytes:
                (count,) = _U32.unpack_from(buf, start)
                names, pos = [], start + 4
                for _ in range(count):
                    name, pos = _string(buf, pos)
                    names.append(name)
                self._names, self._names_bytes = names, names_bytes
            position, offset = _double_sequence(buf, offset)
            velocity, offset = _double_sequence(buf, offset)
            effort, _ = _double_sequence(buf, offset)
        except struct.error as exc:
            raise WireError(f"truncated JointState ({exc})") from None
        return stamp, self._names, position, velocity, effort


class OdometryFields:
    """The numbers of one nav_msgs/Odometry (views of the message's bytes)."""

    __slots__ = ("angular", "child_frame_id", "frame_id", "linear", "orientation", "pose_covariance", "position",
                 "stamp_s", "twist_covariance")

    def __init__(self, raw: bytes):
        try:
            buf = _check(raw)
            self.stamp_s, self.frame_id, offset = _header(buf)
            self.child_frame_id, offset = _string(buf, offset)
            pose, offset = _doubles(buf, offset, 7 + 36)
            twist, _ = _doubles(buf, offset, 6 + 36)
        except struct.error as exc:
            raise WireError(f"truncated Odometry ({exc})") from None
        self.position, self.orientation, self.pose_covariance = pose[:3], pose[3:7], pose[7:]
        self.linear, self.angular, self.twist_covariance = twist[:3], twist[3:6], twist[6:]


def read_odometry(raw: bytes) -> OdometryFields:
    """The numbers of a nav_msgs/Odometry message."""
    return OdometryFields(raw)


_POSE = struct.Struct("<7d")


class PoseStampedInput:
    """One geometry_msgs/PoseStamped from its bytes, as the estimator takes its markers: the stamp (ns and s),
    the frame and the pose as plain floats; or, for bytes that are not one, ``error`` (the stamp then -1).

    An eighth of the cost of having rclpy build the message object (2 against 16 us on the Intel Xeon of
    docs/performance.md), which was most of what taking a marker cost.
    """

    __slots__ = ("error", "frame_id", "orientation", "position", "received_s", "stamp_ns", "stamp_s")

    def __init__(self, raw: bytes, received_s: float = math.nan):
        #: when the middleware received it (system clock, s; NaN: not known)
        self.received_s = received_s
        try:
            buf = _check(raw)
            sec, nanosec = _STAMP.unpack_from(buf, 4)
            frame_id, offset = _string(buf, 12)
            offset = _align(offset, 8)
            if offset + _POSE.size > len(buf):
                raise WireError("the pose does not fit in the message")
            pose = _POSE.unpack_from(buf, offset)
        except (WireError, struct.error) as exc:
            self.stamp_ns, self.stamp_s, self.frame_id = -1, math.nan, ""
            self.position, self.orientation = (), ()
            self.error = f"not a PoseStamped ({exc})"
            return
        self.stamp_ns = sec * 1_000_000_000 + nanosec
        self.stamp_s = sec + 1e-9 * nanosec
        self.frame_id = frame_id
        self.position, self.orientation = pose[:3], pose[3:]
        self.error = ""


class JointStateInput:
    """One sensor_msgs/JointState from its bytes (read by a :class:`JointStateWire`): stamp, frame (a lockstep
    bridge's tag), names, positions and velocities, kept after the wire reads the next message."""

    __slots__ = ("frame_id", "name", "position", "received_s", "stamp_s", "velocity")

    def __init__(self, wire: JointStateWire, raw: bytes, received_s: float = math.nan):
        self.stamp_s, self.name, self.position, self.velocity, _ = wire.read(raw)
        self.frame_id = wire.frame_id
        #: when the middleware received it (system clock, s; NaN: not known)
        self.received_s = received_s


def read_clock(raw: bytes) -> float:
    """The time of a rosgraph_msgs/Clock message, s."""
    buf = _check(raw) if len(raw) >= 12 else None
    if buf is None:
        raise WireError("not a Clock message")
    sec, nanosec = _STAMP.unpack_from(buf, 4)
    return sec + 1e-9 * nanosec


def read_float64_array(raw: bytes) -> np.ndarray:
    """The data of a std_msgs/Float64MultiArray (its layout is skipped)."""
    try:
        buf = _check(raw)
        (dims,) = _U32.unpack_from(buf, 4)
        offset = 8
        for _ in range(dims):
            _, offset = _string(buf, offset)
            offset = _align(offset, 4) + 8  # size, stride
        offset = _align(offset, 4) + 4  # data_offset
        data, _ = _double_sequence(buf, offset)
    except struct.error as exc:
        raise WireError(f"truncated Float64MultiArray ({exc})") from None
    return data


class Float64ArrayWriter:
    """std_msgs/Float64MultiArray bytes of n values with a fixed layout (one dimension labelled ``label``)."""

    def __init__(self, n: int, label: str = "joints"):
        encoded = label.encode() + b"\x00"
        body = bytearray(_HEADER)
        body += _U32.pack(1)                               # dim: one MultiArrayDimension
        body += _U32.pack(len(encoded)) + encoded          # label
        body += b"\x00" * (-(len(body) - 4) % 4)
        body += _U32.pack(n) + _U32.pack(n)                # size, stride
        body += _U32.pack(0)                               # data_offset
        body += _U32.pack(n)                               # data: n doubles
        body += b"\x00" * (-(len(body) - 4) % 8)
        self._offset = len(body)
        self._buffer = body + bytearray(8 * n)
        self._view = np.frombuffer(self._buffer, dtype="<f8", count=n, offset=self._offset)

    def write(self, values: np.ndarray) -> bytes:
        """The message's bytes with these values."""
        self._view[:] = values
        return bytes(self._buffer)


#: lockstep: the sim bridge's joint states carry, in header.frame_id, which base estimate the controller
#: must use and which marker went out with them (sim_bridge.node, "lockstep protocol"); fixed width, so the
#: serialised joint state keeps one layout
LOCKSTEP_TAG_PREFIX = "lockstep;base="
#: a tag's stamp fields: an estimate or marker stamp in ns, or one of these
TAG_NONE = -1  # base: no estimate to use yet; marker: no marker went out with this joint state
TAG_ANY = -2  # base: the bridge does not wait for the estimator: use the newest estimate at hand
_TAG_FIELD = 21  # "+" / "-" and 20 digits


def lockstep_tag(base_ns: int, marker_ns: int) -> str:
    """The frame_id of a lockstep joint state: the base estimate stamp to use and the marker sent with it (ns)."""
    return f"{LOCKSTEP_TAG_PREFIX}{base_ns:+0{_TAG_FIELD}d};marker={marker_ns:+0{_TAG_FIELD}d}"


def parse_lockstep_tag(frame_id: str) -> tuple[int, int] | None:
    """(base_ns, marker_ns) of a lockstep joint state's frame_id, or None for any other frame_id."""
    if not frame_id.startswith(LOCKSTEP_TAG_PREFIX):
        return None
    try:
        base, marker = frame_id[len(LOCKSTEP_TAG_PREFIX):].split(";marker=")
        return int(base), int(marker)
    except ValueError:
        return None


def stamp_ns(raw: bytes | memoryview) -> int:
    """The header stamp of a stamped message's CDR bytes, in integer nanoseconds (no rounding)."""
    sec, nanosec = _STAMP.unpack_from(raw, 4)
    return sec * 1_000_000_000 + nanosec


class PatchedMessage:
    """A message of fixed layout published as bytes: serialised once, then its stamp and doubles patched.

    Build it from a message whose patched fields hold the sentinels of
    :func:`flexbase_control.bag.template.sentinels` (one
    distinct block per field); ``render(stamp_s, field=values, ...)`` then costs a few
    microseconds instead of rclpy's per-publish conversion of the Python message.
    """

    def __init__(self, msg: object, fields: dict[str, int], *, stamped: bool = True, frame_id_width: int = 0):
        from rclpy.serialization import serialize_message

        if frame_id_width:
            # a placeholder of the width the patched frame ids will have: the layout stays fixed
            msg.header.frame_id = "#" * frame_id_width
        data = zero_padded(bytes(serialize_message(msg)), msg)
        try:
            self._template = CdrTemplate(data, fields, stamped=stamped, stamp_offset=4, what=type(msg).__name__)
        except TemplateError as exc:
            raise WireError(str(exc)) from None
        self._buffer = self._template.buffer
        self._stamped = stamped
        self._frame_id_width = frame_id_width
        # header: stamp (8 bytes), then the frame_id's length (4) and characters
        self._frame_id_offset = 16
        self._views = self._template.views

    def render(self, stamp_s: float | None = None, frame_id: str | None = None, **values: np.ndarray) -> bytes:
        """The message's bytes with this header stamp (at the start of every stamped message) and values.

        ``frame_id`` (only with ``frame_id_width``) must have exactly that many ASCII characters.
        """
        if self._stamped and stamp_s is not None:
            sec = int(stamp_s // 1)
            self._template.set_stamp(sec, min(999_999_999, round((stamp_s - sec) * 1e9)))
        if frame_id is not None:
            encoded = frame_id.encode("ascii")
            if len(encoded) != self._frame_id_width:
                raise WireError(f"frame_id: expected {self._frame_id_width} characters, got {len(encoded)}")
            start = self._frame_id_offset
            self._buffer[start:start + len(encoded)] = encoded
        for name, value in values.items():
            self._views[name][:] = value
        return bytes(self._buffer)


def zero_padded(data: bytes, msg: object) -> bytes:
    """The same message re-serialised by rosbags, whose alignment padding is zeros.

    rclpy's serialiser leaves the padding bytes as it found the memory: the same message could
    go out as different bytes from two processes (two lockstep runs would not record the same bytes).
    """
    from flexbase_control.bag import jazzy_typestore

    module = type(msg).__module__.split(".")
    msgtype = f"{module[0]}/{module[1]}/{type(msg).__name__}"
    store = jazzy_typestore()
    padded = bytes(store.serialize_cdr(store.deserialize_cdr(data, msgtype), msgtype))
    if len(padded) != len(data):
        raise WireError(f"{msgtype}: rosbags and rclpy serialise it to different lengths")
    return padded
