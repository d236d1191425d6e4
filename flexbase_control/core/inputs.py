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

    ``max_future_s`` allows for clock offsets between machines; a clock that jumps backwards
    by more than ``reset_after_backwards_s`` (a restarted simulation) resets the guard
    instead of locking the topic out forever.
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
        last = self.last_s
        if last is not None:
            if stamp_s == last:
                raise InputFault("duplicate", f"stamp {stamp_s:.6f} s seen already")
            if stamp_s < last:
                if last - stamp_s > self.reset_after_backwards_s and now_s < last:
                    self.resets += 1  # the clock itself went back (simulation restarted)
                else:
                    raise InputFault("stamp_backwards", f"stamp {stamp_s:.6f} s before the last {last:.6f} s")
        self.last_s = stamp_s

    def reset(self) -> None:
        """Forget the last stamp."""
        self.last_s = None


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
