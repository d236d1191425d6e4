# SPDX-License-Identifier: BSD-3-Clause
"""The deadline loop and its statistics on a virtual clock: the schedule the controller's thread keeps; the CPU
wake-up latency request it can hold."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest

from flexbase_control.core.realtime import (
    CPU_LATENCY_DEVICE,
    MAX_CPU_LATENCY_US,
    STALL_PERIODS,
    CpuLatencyRequest,
    RateStats,
    run_at_rate,
    tune_thread,
)

PERIOD = 1.0 / 3000.0


class VirtualClock:
    """A monotonic clock that only moves when the loop sleeps or a cycle 'computes'."""

    def __init__(self):
        self.now = 100.0
        self.slept = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.slept.append(seconds)
        self.now += seconds


def run_cycles(compute_s, n: int):
    """Run n cycles whose k-th computes compute_s(k) seconds; the start times and the stats."""
    clock = VirtualClock()
    stats = RateStats(PERIOD)
    starts = []

    def cycle():
        starts.append(clock.now)
        clock.now += compute_s(len(starts) - 1)

    run_at_rate(PERIOD, cycle, lambda: len(starts) < n, stats, clock=clock, sleep=clock.sleep)
    return np.array(starts) - starts[0], stats


def test_cycles_start_on_the_absolute_grid_without_drift():
    starts, stats = run_cycles(lambda k: 0.3 * PERIOD, 3000)
    np.testing.assert_allclose(starts, PERIOD * np.arange(3000), atol=1e-9)
    run = stats.run_summary()
    assert run["missed_ratio_run"] == 0.0
    assert run["rate_hz_run"] == pytest.approx(3000.0, rel=1e-9)
    assert run["period_jitter_p99_us_run"] == 0.0


def test_a_late_cycle_is_missed_and_the_schedule_catches_up_on_the_same_grid():
    late = 50
    starts, stats = run_cycles(lambda k: 3.5 * PERIOD if k == late else 0.1 * PERIOD, 200)
    # it ends 2.5 periods late: the next three cycles run back to back (no sleep) from its end, the first
    # two still past their deadlines, then the loop is back on the grid
    assert stats.misses == 3
    np.testing.assert_allclose(starts[late + 1:late + 4], starts[late] + PERIOD * (3.5 + 0.1 * np.arange(3)),
                               atol=1e-9)
    np.testing.assert_allclose(starts[late + 4:], PERIOD * np.arange(late + 4, 200), atol=1e-9)


def test_a_long_stall_restarts_the_schedule_instead_of_bursting():
    stall = 20
    length = STALL_PERIODS + 5
    starts, stats = run_cycles(lambda k: length * PERIOD if k == stall else 0.1 * PERIOD, 100)
    # every deadline within the stall is missed, as a catching-up schedule would count them: the stalled
    # cycle's own, and those of the length - 1 cycles that never ran (not run, they are not cycles)
    assert stats.misses == length and stats.skipped == length - 1 and stats.total_cycles == 100
    assert stats.run_summary()["missed_ratio_run"] == pytest.approx(length / (100 + length - 1))
    restart = starts[stall] + length * PERIOD
    assert starts[stall + 1] == pytest.approx(restart)  # the next cycle starts at once ...
    np.testing.assert_allclose(np.diff(starts[stall + 1:]), PERIOD, atol=1e-9)  # ... then one per period again


def test_a_stall_shows_as_missed_deadlines_in_the_window_it_lowers_the_rate_of():
    """A loop held up (a sleep that wakes long after its deadline) runs fewer cycles in that diagnostics
    window: the deadlines it skipped are missed ones, so a lower rate never shows without a miss."""
    clock = VirtualClock()
    stats = RateStats(PERIOD)
    cycles = [0]
    late = 40  # periods: far beyond the stall limit

    def held_up_sleep(seconds: float) -> None:
        clock.sleep(seconds + (late * PERIOD if cycles[0] == 1500 else 0.0))

    def cycle():
        cycles[0] += 1
        clock.now += 0.1 * PERIOD
        if cycles[0] in (1000, 2000):
            windows.append(stats.summary(clock.now))

    windows: list[dict] = []
    stats.summary(clock.now)
    run_at_rate(PERIOD, cycle, lambda: cycles[0] < 2000, stats, clock=clock, sleep=held_up_sleep)
    quiet, stalled = windows
    assert quiet["deadline_misses"] == 0 and quiet["rate_hz"] == pytest.approx(3000.0, rel=2e-3)
    # the window with the stall ran 1000 cycles in 1000 + late periods, and every one of those missed
    assert stalled["rate_hz"] == pytest.approx(1000 / ((1000 + late) * PERIOD), rel=2e-3)
    assert stalled["deadline_misses"] == late
    assert stats.run_summary()["missed_ratio_run"] == pytest.approx(late / (2000 + late))


def test_run_statistics_match_a_direct_computation():
    rng = np.random.default_rng(3)
    periods = PERIOD + rng.uniform(-100e-6, 300e-6, 5000)
    starts = np.concatenate([[0.0], np.cumsum(periods)])
    stats = RateStats(PERIOD)
    missed = rng.random(starts.size) < 0.02
    for start, miss in zip(starts, missed, strict=True):
        stats.record(start, 1e-5, bool(miss))
    run = stats.run_summary()
    assert run["rate_hz_run"] == pytest.approx((starts.size - 1) / starts[-1])
    assert run["missed_ratio_run"] == pytest.approx(missed.mean())
    error_us = np.abs(periods - PERIOD) * 1e6
    # 1 us bins: the histogram's p99 lies within one bin of numpy's
    assert abs(run["period_jitter_p99_us_run"] - np.percentile(error_us, 99)) <= 1.0


def test_tuning_an_impossible_cpu_warns_instead_of_failing():
    before = os.sched_getaffinity(0)
    warnings = tune_thread(cpu=100_000, realtime_priority=0)
    assert len(warnings) == 1 and "loop.cpu" in warnings[0]
    assert os.sched_getaffinity(0) == before


def _descriptors_open_on(path) -> int:
    """How many of this process's file descriptors are open on ``path``."""
    fds = "/proc/self/fd"
    return sum(1 for fd in os.listdir(fds) if os.path.realpath(os.path.join(fds, fd)) == os.path.realpath(path))


def test_a_latency_request_is_written_as_linux_reads_it_and_withdrawn_by_closing(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    request = CpuLatencyRequest(str(device))
    assert request.hold(-1) == [] and request.held_us == -1 and device.read_bytes() == b""
    assert request.hold(0) == [] and request.held_us == 0
    assert device.read_bytes() == struct.pack("=i", 0)  # a native 32-bit integer, as the kernel reads it
    assert request.hold(20) == [] and request.held_us == 20
    assert device.read_bytes() == struct.pack("=i", 20)
    assert _descriptors_open_on(device) == 1  # the first request closed, the new one held
    request.release()
    assert request.held_us == -1 and _descriptors_open_on(device) == 0
    request.release()  # nothing held: nothing to do


def test_a_latency_request_that_cannot_be_made_warns_and_holds_nothing(tmp_path):
    request = CpuLatencyRequest(str(tmp_path / "no such directory" / "cpu_dma_latency"))
    warnings = request.hold(0)
    assert len(warnings) == 1 and warnings[0].startswith("loop.cpu_dma_latency_us: cannot request 0 us")
    assert request.held_us == -1
    with pytest.raises(ValueError, match=r"loop\.cpu_dma_latency_us"):
        request.hold(-2)
    with pytest.raises(ValueError, match=r"loop\.cpu_dma_latency_us"):
        request.hold(2**31)


def _current_cpu_latency_us() -> int:
    with open(CPU_LATENCY_DEVICE, "rb") as device:
        return struct.unpack("=i", device.read(4))[0]


_needs_the_device = pytest.mark.skipif(not os.access(CPU_LATENCY_DEVICE, os.R_OK | os.W_OK),
                                       reason=f"{CPU_LATENCY_DEVICE} is not writable here (it needs root)")


@_needs_the_device
def test_the_kernel_honours_a_held_request():
    request = CpuLatencyRequest()
    assert request.hold(0) == []
    try:
        # the kernel's value is the smallest request any process holds: 0 while this one is held
        assert _current_cpu_latency_us() == 0
    finally:
        request.release()


@_needs_the_device
def test_a_killed_holder_leaves_no_request_behind():
    if _current_cpu_latency_us() != MAX_CPU_LATENCY_US:
        pytest.skip("another process holds a CPU latency request: the kernel's value cannot show this one's end")
    holder = subprocess.Popen([sys.executable, "-c", "import time\n"
                               "from flexbase_control.core.realtime import CpuLatencyRequest\n"
                               "assert CpuLatencyRequest().hold(3) == []\n"
                               "print('held', flush=True)\ntime.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert _current_cpu_latency_us() == 3
    finally:
        holder.kill()
        holder.wait(10)
        holder.stdout.close()
    assert _current_cpu_latency_us() == MAX_CPU_LATENCY_US
