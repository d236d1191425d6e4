# SPDX-License-Identifier: BSD-3-Clause
"""The real-time side of a loop, free of ROS: absolute-deadline scheduling, thread tuning and loop statistics.

The controller's ``thread`` loop runs :func:`run_at_rate`; ``flexbase-bench --loop-floor`` runs the
same function with an empty cycle, which measures what the machine itself allows (its wake-up
latency and the time the hypervisor takes the CPU away) apart from any work or any ROS.
"""

from __future__ import annotations

import ctypes
import os
import struct
import time
from collections.abc import Callable

import numpy as np

#: a cycle that ends more than this many periods late restarts the schedule instead of bursting to catch up
STALL_PERIODS = 10


def set_timer_slack_ns(ns: int) -> bool:
    """Tighten the kernel's sleep slack for this thread (Linux prctl); False where not possible."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    return prctl(29, ns, 0, 0, 0) == 0  # 29 = PR_SET_TIMERSLACK


def tune_thread(cpu: int, realtime_priority: int) -> list[str]:
    """Prepare the calling thread for a fast loop: 1 us timer slack, pinned to ``cpu`` (>= 0) and SCHED_FIFO
    at ``realtime_priority`` (> 0) where permitted.

    Returns a warning per setting that could not be applied (the thread then runs unpinned or at normal
    priority, which is the clean fallback on a machine without the privilege).
    """
    warnings = []
    set_timer_slack_ns(1000)
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            warnings.append(f"loop.cpu: cannot pin the loop to CPU {cpu} ({exc}); running unpinned")
    if realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"loop.realtime_priority: SCHED_FIFO {realtime_priority} not permitted ({exc}); "
                            "running at normal priority")
    return warnings


#: Linux's PM QoS request for the CPUs' wake-up latency (what cyclictest holds while it measures)
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
#: Linux's own default of the request, "no bound"
MAX_CPU_LATENCY_US = 2_000_000_000


class CpuLatencyRequest:
    """Keeps every CPU out of idle states slower to leave than a bound, for as long as it is held.

    Linux honours the request written to /dev/cpu_dma_latency (a 32-bit count of microseconds) while the
    file stays open, and withdraws it when the file is closed or the process ends, however it ends: nothing
    is left to undo after a crash. With 0 an idle CPU polls instead of halting, so that a thread woken on it
    starts at once and finds its caches as it left them; on a virtual machine it also spares the
    hypervisor's wake-up of a halted virtual CPU (docs/performance.md measures both). The price: idle CPUs
    stay busy, every CPU of the machine, not only the loop's.
    """

    def __init__(self, device: str = CPU_LATENCY_DEVICE):
        self.device = device
        self._fd: int | None = None
        self.held_us = -1

    def hold(self, latency_us: int) -> list[str]:
        """Request at most ``latency_us`` (>= 0) until :meth:`release`; -1 requests nothing. Returns a warning
        where the request cannot be made (the machine then keeps its own idle states)."""
        if not -1 <= latency_us <= MAX_CPU_LATENCY_US:
            raise ValueError(f"loop.cpu_dma_latency_us: expected -1 or [0, {MAX_CPU_LATENCY_US}], got {latency_us}")
        self.release()
        if latency_us < 0:
            return []
        try:
            fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            return [f"loop.cpu_dma_latency_us: cannot request {latency_us} us at {self.device} ({exc}); the CPUs "
                    "keep their idle states"]
        try:
            os.write(fd, struct.pack("=i", latency_us))
        except OSError as exc:
            os.close(fd)
            return [f"loop.cpu_dma_latency_us: {self.device} refused {latency_us} us ({exc}); the CPUs keep "
                    "their idle states"]
        self._fd, self.held_us = fd, latency_us
        return []

    def release(self) -> None:
        """Withdraw the request (nothing if none is held)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd, self.held_us = None, -1


class Deadlines:
    """Absolute deadlines every ``period_s``: the one schedule of the package's fixed-rate loops.

    :meth:`sleep_until_due` sleeps to the current deadline and returns the cycle's start; a loop
    later than ``stall_s`` there starts its schedule afresh from now (counted in ``resyncs``)
    rather than running the missed cycles back to back. The deadlines that passed meanwhile with
    no cycle are counted in ``skipped``: a stall is missed deadlines, not a quietly lower rate.
    :meth:`finish` moves to the next deadline
    and tells whether the cycle ended after it (a missed deadline). :meth:`restart` anchors the
    schedule at now (a loop paced by something else for a while). ``clock`` and ``sleep``
    (monotonic seconds) are replaceable so the schedule can be tested on a virtual clock.
    """

    def __init__(self, period_s: float, stall_s: float, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.period_s = period_s
        self.stall_s = stall_s
        self._clock = clock
        self._sleep = sleep
        self.deadline = clock()
        self.resyncs = 0
        self.skipped = 0

    def sleep_until_due(self) -> float:
        """Sleep to the current deadline; the time the cycle starts."""
        delay = self.deadline - self._clock()
        if delay > 0:
            self._sleep(delay)
        start = self._clock()
        if start - self.deadline > self.stall_s:
            # the cycle due now would end after deadline + period; those up to start have all passed
            self.skipped += int((start - self.deadline) / self.period_s + 1e-6)  # (a whole number of periods late)
            self.deadline = start
            self.resyncs += 1
        return start

    def finish(self, end: float) -> bool:
        """Move to the next deadline; whether the cycle that ended at ``end`` missed it."""
        self.deadline += self.period_s
        return end > self.deadline

    def restart(self) -> float:
        """Anchor the schedule at now (the next cycle is due at once); now."""
        self.deadline = self._clock()
        return self.deadline


def run_at_rate(period_s: float, cycle: Callable[[], None], keep_going: Callable[[], bool],
                stats: RateStats, *, clock: Callable[[], float] = time.monotonic,
                sleep: Callable[[float], None] = time.sleep) -> None:
    """Call ``cycle`` every ``period_s`` on absolute deadlines while ``keep_going()``; each cycle recorded in stats.

    A cycle is missed when it ends after its deadline (the start of the next period). After a stall
    of more than STALL_PERIODS periods the schedule restarts from now rather than running the missed
    cycles back to back (:class:`Deadlines`). Exceptions from ``cycle`` propagate (the caller decides
    what a failed cycle means).
    """
    deadlines = Deadlines(period_s, STALL_PERIODS * period_s, clock=clock, sleep=sleep)
    while keep_going():
        skipped = deadlines.skipped
        start = deadlines.sleep_until_due()
        cycle()
        end = clock()
        stats.record(start, end - start, deadlines.finish(end), skipped=deadlines.skipped - skipped)


class RateStats:
    """Cycle periods and compute times of a loop: achieved rate, percentiles, deadline misses.

    Keeps a window of recent cycles for the 1 Hz diagnostics and, for the whole run, a
    histogram of the period error |period - nominal| in 1 us bins (up to 20 ms), so the
    run's jitter percentile is exact without storing every cycle.
    """

    _HISTOGRAM_BINS = 20_000

    def __init__(self, period_s: float, window: int = 4096):
        self.period_s = period_s
        self.window = window
        self.compute_us = np.zeros(window)
        self.period_us = np.zeros(window)
        self.count = 0
        self.misses = 0
        self.skipped = 0
        self.total_cycles = 0
        self._last_start: float | None = None
        self._first_start: float | None = None
        self._window_start: float | None = None
        self._window_cycles = 0
        self._jitter_histogram = np.zeros(self._HISTOGRAM_BINS + 1, dtype=np.int64)
        self._period_us_nominal = period_s * 1e6

    def record(self, start_s: float, compute_s: float, missed: bool, skipped: int = 0) -> None:
        """One cycle that started at start_s (monotonic) and computed for compute_s; whether it ended after its
        deadline, and how many deadlines passed with no cycle before it (a schedule restarted after a stall)."""
        i = self.count % self.window
        self.compute_us[i] = compute_s * 1e6
        if self._last_start is None:
            self.period_us[i] = 0.0
            self._first_start = start_s
        else:
            period = (start_s - self._last_start) * 1e6
            self.period_us[i] = period
            self._jitter_histogram[min(int(abs(period - self._period_us_nominal)), self._HISTOGRAM_BINS)] += 1
        self._last_start = start_s
        if self._window_start is None:
            self._window_start = start_s
        self.count += 1
        self.total_cycles += 1
        self._window_cycles += 1
        self.misses += int(missed) + skipped
        self.skipped += skipped

    def summary(self, now_s: float) -> dict[str, float]:
        """Rate since the last summary and compute-time/jitter percentiles over the window; resets the rate.

        The ``*_run`` entries cover every cycle since the start.
        """
        filled = min(self.count, self.window)
        compute = self.compute_us[:filled]
        periods = self.period_us[:filled][self.period_us[:filled] > 0]
        elapsed = now_s - self._window_start if self._window_start is not None else 0.0
        rate = self._window_cycles / elapsed if elapsed > 0 else 0.0
        self._window_start, self._window_cycles = now_s, 0
        out = {"rate_hz": rate, "cycles": float(self.total_cycles), "deadline_misses": float(self.misses)}
        if compute.size:
            out.update(compute_p50_us=float(np.percentile(compute, 50)),
                       compute_p99_us=float(np.percentile(compute, 99)), compute_max_us=float(compute.max()))
        if periods.size:
            jitter = np.abs(periods - self.period_s * 1e6)
            out.update(period_jitter_p99_us=float(np.percentile(jitter, 99)))
        out.update(self.run_summary())
        return out

    def run_summary(self) -> dict[str, float]:
        """Whole-run figures: mean rate, period-error p99 (us, 1 us resolution) and the missed fraction (of
        every deadline, those a stall skipped included)."""
        out: dict[str, float] = {}
        if self.total_cycles > 1 and self._last_start is not None and self._first_start is not None:
            span = self._last_start - self._first_start
            out["rate_hz_run"] = (self.total_cycles - 1) / span if span > 0 else 0.0
            cumulative = np.cumsum(self._jitter_histogram)
            out["period_jitter_p99_us_run"] = float(np.searchsorted(cumulative, 0.99 * cumulative[-1]))
            out["missed_ratio_run"] = self.misses / (self.total_cycles + self.skipped)
        return out

