# SPDX-License-Identifier: BSD-3-Clause
"""Checks of every input a node receives, without ROS: a message is used, reordered, or refused with a fault.

A fault is a short name (``wrong_length``, ``non_finite``, ``missing_joints`` ...) that the
nodes count per topic on /diagnostics and log, throttled, with the topic's name; the message
itself is then dropped, so a bad message never reaches a law or a filter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: joint positions beyond this (rad) or speeds beyond this (rad/s) are not a robot's
HUGE_POSITION_RAD = 100.0
HUGE_VELOCITY_RAD_S = 100.0
HUGE_EFFORT_NM = 1.0e5
#: base or marker positions beyond this (m) and speeds beyond this (m/s) are not a base's
HUGE_DISTANCE_M = 100.0
HUGE_SPEED_M_S = 100.0


class InputFault(ValueError):
    """A refused input; ``kind`` names the fault, the message says what was wrong."""

    def __init__(self, kind: str, detail: str):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


class JointStateReader:
    """Maps /joint_states onto the configured joint order (by name), or raises InputFault.

    A robot's joint state broadcaster publishes every joint it has (gripper fingers, a guide's
    encoder, other devices), sometimes in several messages on the same topic: the configured joints
    are taken by name wherever they stand, the others ignored. A message with none of them (another
    device's) is not ours: :meth:`read` returns None and no fault is counted. One with some but not
    all of them, with arrays of the wrong length, empty, or with non-finite or huge values for the
    configured joints, is refused.
    """

    def __init__(self, joint_names: Sequence[str]):
        self.joint_names = list(joint_names)
        self._index = {name: i for i, name in enumerate(self.joint_names)}
        self._order: np.ndarray | None = None
        self._last_names: list[str] | None = None
        self.n = len(self.joint_names)

    def read(self, names: Sequence[str], position: Sequence[float],
             velocity: Sequence[float]) -> tuple[np.ndarray, np.ndarray] | None:
        """(q, dq) in the configured order, new arrays; None for a message that names none of the joints."""
        names = list(names)
        if not names and len(position) == 0:
            raise InputFault("empty", "no joints in the message")
        if len(names) != len(position) or len(velocity) != len(position):
            raise InputFault("wrong_length", f"{len(names)} names, {len(position)} positions, "
                             f"{len(velocity)} velocities")
        order = self._order if names == self._last_names else self._map(names)
        if order is None:
            return None
        q = np.asarray(position, dtype=float)[order]
        dq = np.asarray(velocity, dtype=float)[order]
        # the largest magnitudes answer both questions: NaN and Inf propagate through max
        largest_q, largest_dq = float(np.abs(q).max()), float(np.abs(dq).max())
        if not math.isfinite(largest_q + largest_dq):
            raise InputFault("non_finite", "NaN or Inf in position or velocity")
        if largest_q > HUGE_POSITION_RAD or largest_dq > HUGE_VELOCITY_RAD_S:
            raise InputFault("huge_values", f"|q| up to {largest_q:.3g} rad, |dq| up to {largest_dq:.3g} rad/s")
        return q, dq

    def _map(self, names: list[str]) -> np.ndarray | None:
        if len(set(names)) != len(names):
            raise InputFault("duplicate_joints", f"a joint is named twice: {names}")
        position_of = {name: i for i, name in enumerate(names)}
        missing = [name for name in self.joint_names if name not in position_of]
        if len(missing) == len(self.joint_names):
            return None  # another device's joints: not a fault, nothing to read
        if missing:
            raise InputFault("missing_joints", f"missing {missing} (the message names {names})")
        order = np.array([position_of[name] for name in self.joint_names])
        self._order, self._last_names = order, names
        return order


class StampGuard:
    """Refuses stamps from the future, stamps going backwards and repeated stamps, per topic.

    ``max_future_s`` allows for /clock arriving after the data it dates (simulation time); a clock
    that jumps backwards by more than ``reset_after_backwards_s`` (a restarted simulation) resets the
    guard instead of locking the topic out forever. Under the wall clock the future check is
    ArrivalGuard's, which uses :meth:`check_order` and :meth:`accept` for the rest.
    """

    def __init__(self, max_future_s: float = 0.005, reset_after_backwards_s: float = 1.0):
        self.max_future_s = max_future_s
        self.reset_after_backwards_s = reset_after_backwards_s
        self.last_s: float | None = None
        self.resets = 0

    def check(self, stamp_s: float, now_s: float) -> None:
        """Accept ``stamp_s`` (remembering it) or raise InputFault."""
        if not math.isfinite(stamp_s):
            raise InputFault("bad_stamp", f"stamp {stamp_s}")
        if stamp_s > now_s + self.max_future_s:
            raise InputFault("future_stamp", f"stamp {stamp_s:.6f} s is {stamp_s - now_s:.6f} s ahead of now")
        self.accept(stamp_s, self.check_order(stamp_s, now_s))

    def check_order(self, stamp_s: float, now_s: float) -> bool:
        """Raise InputFault for a repeated or backwards stamp; True where accepting it resets the guard.

        ``now_s`` is the time in the stamps' clock: a stamp far before the last one is a reset only if
        the clock itself is before the last one too (the clock went back, not one message).
        """
        last = self.last_s
        if last is None or stamp_s > last:
            return False
        if stamp_s == last:
            raise InputFault("duplicate", f"stamp {stamp_s:.6f} s seen already")
        if last - stamp_s > self.reset_after_backwards_s and now_s < last:
            return True  # the clock itself went back (simulation restarted)
        raise InputFault("stamp_backwards", f"stamp {stamp_s:.6f} s before the last {last:.6f} s")

    def accept(self, stamp_s: float, resets: bool = False) -> None:
        """Remember ``stamp_s`` as the last accepted (``resets``: counted as a reset, see check_order)."""
        if resets:
            self.resets += 1
        self.last_s = stamp_s

    def reset(self) -> None:
        """Forget the last stamp."""
        self.last_s = None


class ClockOffset:
    """How far a sender's stamps run ahead of this node's clock, measured from arrival times.

    Each accepted message gives a sample ``stamp - arrival`` = (the sender's clock - ours) - (the
    message's latency). The latency is never negative and its floor is nearly constant, so the
    largest samples are the offset less that floor: the estimate is the median of the largest
    sample of each of the last ``blocks`` closed blocks of ``block_s`` (before the first block
    closes, the largest sample so far). A median, so that one block spoilt by a message with a
    wrong stamp does not move it; blocks on the steady clock, so that the estimate follows a clock
    that drifts, or steps, within a few blocks (half of ``blocks`` and one).
    The minimal latency itself cannot be told from an offset by arrival times alone: a sender on
    the same clock shows as the negative of its fastest delivery (tens of microseconds over DDS on
    one machine, the camera's own latency for markers).
    """

    def __init__(self, block_s: float = 0.1, blocks: int = 5):
        self.block_s = block_s
        self.blocks = blocks
        self._closed: list[float] = []  # the largest sample of each closed block, oldest first
        self._block_end = -math.inf
        self._block_max = -math.inf
        self.offset_s: float | None = None  # None before the first sample
        self.samples = 0

    def add(self, sample_s: float, steady_s: float) -> None:
        """One accepted message's ``stamp - arrival`` (s), arriving at ``steady_s`` (monotonic clock)."""
        self.samples += 1
        if steady_s < self._block_end:
            if sample_s > self._block_max:
                self._block_max = sample_s
                if not self._closed:
                    self.offset_s = sample_s  # no block closed yet: the largest sample so far
            return
        if self._block_max > -math.inf:
            self._closed.append(self._block_max)
            del self._closed[:-self.blocks]
            values = sorted(self._closed)
            mid = len(values) // 2
            self.offset_s = values[mid] if len(values) % 2 else 0.5 * (values[mid - 1] + values[mid])
        else:
            self.offset_s = sample_s
        # a gap longer than a block: the blocks it skipped are not counted, the next starts here
        self._block_end = steady_s + self.block_s if steady_s >= self._block_end + self.block_s \
            else self._block_end + self.block_s
        self._block_max = sample_s

    def reset(self) -> None:
        """Forget every sample (the sender's clock or this one jumped)."""
        self._closed.clear()
        self._block_end = -math.inf
        self._block_max = -math.inf
        self.offset_s = None


class ArrivalGuard:
    """The stamp checks of one topic under the wall clock: freshness is judged by arrival, not by stamps.

    Stamps from another machine's clock say nothing of a message's age here; arrivals do. The
    stamps still order the messages: repeated and backwards stamps are refused as StampGuard does.
    A stamp further than ``max_offset_s`` ahead of its arrival is refused as ``future_stamp``, one
    further behind as ``stale_stamp`` (a sender's clock off by more than that, or a message that
    late); the others' ``stamp - arrival`` feed the topic's ClockOffset (``clock``), and :meth:`check`
    answers with the message's capture time in this node's clock, for the nodes that need it.
    """

    def __init__(self, max_offset_s: float, reset_after_backwards_s: float = 1.0, latency_s: float = 0.0):
        if not max_offset_s > 0.0:
            raise ValueError(f"max_offset_s must be > 0, got {max_offset_s}")
        self.max_offset_s = max_offset_s
        self.latency_s = latency_s  # the sender's least latency, known otherwise (arrivals cannot tell it)
        self.order = StampGuard(math.inf, reset_after_backwards_s)
        self.clock = ClockOffset()
        self._last_local = -math.inf

    @property
    def offset_s(self) -> float | None:
        """The sender's clock less this node's (s), the known latency added back; None before a message."""
        measured = self.clock.offset_s
        return None if measured is None else measured + self.latency_s

    def check(self, stamp_s: float, arrival_s: float, steady_s: float) -> float:
        """Accept the message stamped ``stamp_s`` that arrived at ``arrival_s`` (this node's wall clock,
        ``steady_s`` its monotonic clock), or raise InputFault; its capture time in this node's clock.

        The capture time is the stamp less the offset (this message's sample included), never after the
        arrival less the known latency, and later than the last one (the stamps increase, so do their
        times here, while the estimate of the offset moves).
        """
        if not math.isfinite(stamp_s):
            raise InputFault("bad_stamp", f"stamp {stamp_s}")
        sample = stamp_s - arrival_s
        resets = self.order.check_order(stamp_s, stamp_s)  # in the sender's clock, now is this stamp
        if sample > self.max_offset_s:
            raise InputFault("future_stamp", f"stamp {stamp_s:.6f} s is {sample:.6f} s ahead of its arrival "
                             f"(more than the {self.max_offset_s:g} s a clock may be off)")
        if sample < -self.max_offset_s:
            raise InputFault("stale_stamp", f"stamp {stamp_s:.6f} s is {-sample:.6f} s behind its arrival "
                             f"(more than the {self.max_offset_s:g} s a clock may be off)")
        if resets:
            self.clock.reset()
            self._last_local = -math.inf
        self.order.accept(stamp_s, resets)
        self.clock.add(sample, steady_s)
        latest = arrival_s - self.latency_s
        local = min(stamp_s - self.offset_s, latest)
        if local <= self._last_local:
            local = self._last_local + 1e-6
        self._last_local = local
        return local

    def check_taken(self, stamp_s: float, taken_s: float, steady_s: float, received_s: float = math.nan) -> float:
        """:meth:`check` of a message the node took at ``taken_s`` (its wall clock; ``steady_s`` its monotonic
        clock then) and the middleware received at ``received_s`` (NaN: not known): its capture time here.

        The arrival is the reception. A node held up takes its messages late, and arrivals read when they
        are taken would make the measured offset late by that delay, and every capture time with it.
        """
        arrival = received_s if received_s <= taken_s else taken_s  # (NaN compares False: taken_s)
        return self.check(stamp_s, arrival, steady_s - (taken_s - arrival))

    def reset(self) -> None:
        """Forget the last stamp and the offset."""
        self.order.reset()
        self.clock.reset()
        self._last_local = -math.inf


def check_frame(frame_id: str, expected: str) -> None:
    """Refuse a message in another frame than ``expected`` (empty ``expected`` accepts any)."""
    if expected and frame_id != expected:
        raise InputFault("wrong_frame", f"frame_id {frame_id!r}, expected {expected!r}")


def check_vector(values: Sequence[float], limit: float, what: str) -> np.ndarray:
    """A finite vector no larger than ``limit`` in any component, as an array."""
    arr = np.asarray(values, dtype=float)
    if arr.size:
        largest = float(np.abs(arr).max())  # NaN and Inf propagate through max
        if not math.isfinite(largest):
            raise InputFault("non_finite", f"NaN or Inf in {what}")
        if largest > limit:
            raise InputFault("huge_values", f"{what} up to {largest:.3g}")
    return arr


def check_effort_command(data: Sequence[float], n: int) -> np.ndarray:
    """A joint torque command of n finite values, or InputFault."""
    if len(data) == 0:
        raise InputFault("empty", "no torques in the command")
    if len(data) != n:
        raise InputFault("wrong_length", f"{len(data)} torques for {n} joints")
    return check_vector(data, HUGE_EFFORT_NM, "the torques")
