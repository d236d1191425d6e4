# SPDX-License-Identifier: BSD-3-Clause
"""Messages of fixed layout kept serialised (CDR): their fields located once, then patched in place.

Serialising a message costs rosbags about 15 us and rclpy's conversion of a nested Python
message about as much as a filter update; at kHz rates that dominates. A message whose
strings and array lengths do not change has every number at a fixed byte offset. So it is
serialised once with a distinct sentinel in each patched field (:func:`sentinels`) and a
sentinel stamp (:data:`SENTINEL_STAMP`), the offsets are found in the bytes, and each message
is then the same bytes with the stamp and the doubles written in place (little-endian CDR).

One mechanism for the bag writer (rosbags' serialisation), the nodes' publishers (rclpy's,
flexbase_control.ros.wire) and the estimator's Odometry outputs.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping

import numpy as np

#: the little-endian CDR encapsulation header every template must start with
CDR_LE_HEADER = b"\x00\x01\x00\x00"
#: (sec, nanosec) put into a template's header stamp so that it can be found
SENTINEL_STAMP = (0x5EC0_5EC1, 0x2A5F_0E11)
_STAMP = struct.Struct("<iI")


class TemplateError(ValueError):
    """A serialised template in which a field cannot be located exactly once."""


def sentinels(name: str, count: int) -> np.ndarray:
    """Distinct, recognisable doubles that mark field ``name`` in a template message."""
    base = sum(ord(c) for c in name) * 1000
    return 1.0e-300 * (1 + base + np.arange(count)) + 0.987654321e-301


def find_once(data: bytes, pattern: bytes, what: str) -> int:
    """The offset of ``pattern`` in ``data``, which must hold it exactly once."""
    offset = data.find(pattern)
    if offset < 0 or data.find(pattern, offset + 1) >= 0:
        raise TemplateError(f"{what}: cannot locate the field in the serialised template")
    return offset


class CdrTemplate:
    """A serialised message whose stamp and double fields are patched in place.

    ``data`` holds, in each field named in ``fields`` ({name: number of doubles}),
    ``sentinels(name, count)``, and in its header stamp SENTINEL_STAMP when ``stamped`` (unless
    ``stamp_offset`` says where the stamp is: at 4, just after the encapsulation header, in every
    message whose first field is a stamp or a header).
    ``views[name]`` are writable little-endian views of the fields; :meth:`message` returns the
    current bytes. A field not written keeps what it holds; ``zero=True`` clears them first.
    """

    def __init__(self, data: bytes, fields: Mapping[str, int], *, stamped: bool = True, what: str = "message",
                 zero: bool = False, stamp_offset: int | None = None):
        data = bytes(data)
        if data[:4] != CDR_LE_HEADER:
            raise TemplateError(f"{what}: expected little-endian CDR")
        self.buffer = bytearray(data)
        if stamped and stamp_offset is None:
            stamp_offset = find_once(data, _STAMP.pack(*SENTINEL_STAMP), f"{what} stamp")
        self.stamp_offset = stamp_offset if stamped else None
        self.views = {name: np.frombuffer(self.buffer, dtype="<f8", count=count, offset=find_once(
            data, np.asarray(sentinels(name, count), dtype="<f8").tobytes(), f"{what}.{name}"))
            for name, count in fields.items()}
        if zero:
            for view in self.views.values():
                view[:] = 0.0

    def set_stamp(self, sec: int, nanosec: int) -> None:
        """Write the header stamp."""
        _STAMP.pack_into(self.buffer, self.stamp_offset, sec, nanosec)

    def message(self) -> bytes:
        """The serialised message as it stands."""
        return bytes(self.buffer)
