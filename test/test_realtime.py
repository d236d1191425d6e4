# SPDX-License-Identifier: BSD-3-Clause
"""The deadline loop and its statistics on a virtual clock: the schedule the controller's thread keeps."""

import os

import numpy as np
import pytest

from flexbase_control.core.realtime import STALL_PERIODS, RateStats, run_at_rate, tune_thread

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
