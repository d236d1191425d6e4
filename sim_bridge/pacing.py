# SPDX-License-Identifier: BSD-3-Clause
"""The sim bridge's waits for its partners' answers: the lockstep protocol (sim_bridge.node's module doc).

A realtime bridge steps on wall-clock deadlines (flexbase_control.core.realtime.Deadlines) and only
waits here for the first command before t = 0. A lockstep bridge waits at every step: for the
controller's answer to the joint state it published and, when a marker went out, for the
estimator's answer to it. :class:`PartnerWaits` holds those waits, bounded in wall time, with
what they decide: which partner is present (one that does not answer in time is no longer
waited for, until it is heard from again), the counters, and the stamp of the estimator's
newest answer, which the next joint states name as the estimate the controller must use.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray

from flexbase_control.ros.common import MessageWaiter
from flexbase_control.ros.wire import TAG_ANY, TAG_NONE, stamp_ns
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_EFFORT_COMMANDS

#: longest single wait for an answer before the loop checks for a stop request again, s
WAIT_SLICE_S = 0.05
#: an estimate stamped this close before the step still answers it (the estimator's query grid rounds to ns)
ANSWER_TOLERANCE_NS = 1000


class PartnerWaits:
    """Bounded waits for the controller's commands and the estimator's answers, and what they decide.

    ``accept(msg) -> bool`` holds a valid command (the bridge's own check); ``stopping()`` says the
    node is shutting down; ``wake_by()`` is the monotonic time by which a wait must return for the
    node's housekeeping, ``housekeeping()`` does it; ``sim_time_s()`` names the step in log lines.
    """

    def __init__(self, node: Any, command_sub: Any, base_state_sub: Any | None, *, command_wait_s: float,
                 estimator_wait_s: float, wait_for_estimator: bool, accept: Callable[[Float64MultiArray], bool],
                 stopping: Callable[[], bool], wake_by: Callable[[], float], housekeeping: Callable[[], None],
                 sim_time_s: Callable[[], float]):
        self._logger = node.get_logger()
        self._command_sub = command_sub
        self._base_state_sub = base_state_sub
        self._command_waiter = MessageWaiter(command_sub, node.context)
        self._base_state_waiter = MessageWaiter(base_state_sub, node.context) if base_state_sub is not None else None
        self.command_wait_s = command_wait_s
        self.estimator_wait_s = estimator_wait_s
        self.wait_for_estimator = wait_for_estimator
        self._accept = accept
        self._stopping = stopping
        self._wake_by = wake_by
        self._housekeeping = housekeeping
        self._sim_time_s = sim_time_s
        self.controller_present = False
        self.estimator_present = False
        #: the stamp of the estimator's newest answer (TAG_NONE: none yet; TAG_ANY: not waited for)
        self.awaited_base_ns = TAG_NONE
        self.stale_commands = 0
        self.command_wait_timeouts = 0
        self.estimator_wait_timeouts = 0
        self.estimator_answers = 0

    def base_tag_ns(self) -> int:
        """The stamp of the estimate the answer to this step's joint state must use (the tag's base field)."""
        if not (self.wait_for_estimator and self.estimator_present):
            return TAG_ANY  # the estimator is not waited for: which estimate the controller has is not ours to say
        return self.awaited_base_ns

    def take_command(self) -> bool | None:
        """Take one command: None if none waits, False if refused (counted by accept), True if now held."""
        taken = self._command_sub.handle.take_message(Float64MultiArray, True)  # bytes: read by accept
        return None if taken is None else self._accept(taken[0])

    def drain_stale(self, running: bool) -> None:
        """Lockstep: whatever waits now answers an earlier step, so it must not count as this step's answer.

        While the controller is considered lost, a command is used as in realtime pacing instead
        (and makes the bridge wait for the controller again from the next step on).
        """
        while (taken := self._command_sub.handle.take_message(Float64MultiArray, True)) is not None:
            if running and not self.controller_present:
                self._accept(taken[0])
            else:
                self.stale_commands += 1
        while self._base_state_sub.handle.take_message(Odometry, True) is not None:
            if not self.estimator_present and self.wait_for_estimator and running:
                self.estimator_present = True
                self._logger.info("lockstep: the estimator is back, waiting for it again")

    def await_command(self, limit_s: float, *, counting: bool = True) -> bool:
        """Wait up to limit_s (wall) for a valid command; on a timeout count it and stop waiting for them."""
        started = time.monotonic()
        while not self._stopping():
            result = self.take_command()
            if result:
                return True
            waited = time.monotonic() - started
            if waited >= limit_s:
                break
            if result is None:
                self._block(self._command_waiter, limit_s - waited)
            self._housekeeping()
        if counting and not self._stopping():
            self.command_wait_timeouts += 1
            self.controller_present = False
            self._logger.warning(
                f"lockstep: no answer on {TOPIC_EFFORT_COMMANDS} within {limit_s:g} s at t = {self._sim_time_s():.4f} "
                f"s: stepping on without waiting [{self.command_wait_timeouts} so far]", throttle_duration_sec=2.0)
        return False

    def await_estimator(self, step_ns: int) -> None:
        """Wait (wall time, bounded) for the estimator's answer to this step's markers: a base state stamped now.

        Earlier stamps (predictions it published before its answer) are not the answer. The answer's
        stamp is what the next joint states tell the controller to use.
        """
        started = time.monotonic()
        take = self._base_state_sub.handle.take_message
        while not self._stopping():
            while (taken := take(Odometry, True)) is not None:
                answer_ns = stamp_ns(taken[0])
                if answer_ns >= step_ns - ANSWER_TOLERANCE_NS:
                    self.estimator_answers += 1
                    self.awaited_base_ns = answer_ns
                    return
            waited = time.monotonic() - started
            if waited >= self.estimator_wait_s:
                break
            self._block(self._base_state_waiter, self.estimator_wait_s - waited)
            self._housekeeping()
        if not self._stopping():
            self.estimator_wait_timeouts += 1
            self.estimator_present = False
            self.awaited_base_ns = TAG_ANY
            self._logger.warning(
                f"lockstep: no answer on {TOPIC_BASE_STATE} within {self.estimator_wait_s:g} s at "
                f"t = {self._sim_time_s():.4f} s: going on without waiting [{self.estimator_wait_timeouts} so far]",
                throttle_duration_sec=2.0)

    def _block(self, waiter: MessageWaiter, remaining_s: float) -> None:
        """Sleep until the waiter's message arrives, remaining_s passes, or housekeeping or a stop check is due."""
        waiter.wait(min(remaining_s, self._wake_by() - time.monotonic(), WAIT_SLICE_S))

    def diagnostics(self) -> dict[str, Any]:
        """The lockstep counters and the partners' presence, for /diagnostics."""
        return {"controller_present": self.controller_present, "command_wait_timeouts": self.command_wait_timeouts,
                "stale_commands": self.stale_commands, "estimator_present": self.estimator_present,
                "estimator_answers": self.estimator_answers, "estimator_wait_timeouts": self.estimator_wait_timeouts}
