# SPDX-License-Identifier: BSD-3-Clause
"""Inputs stamped by other machines' clocks, without ROS: the offset measured from arrivals, the stamp checks.

Under the wall clock the nodes judge an input's age by its arrival, check its stamp against the arrival
within a tolerated clock offset, keep the stamps for ordering and duplicates, and measure each
sender's offset as the running largest ``stamp - arrival`` (the latency's floor is nearly constant).
Every case here is deterministic: arrivals are given, not measured.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexbase_control.core.inputs import ArrivalGuard, ClockOffset, InputFault, StampGuard


def _feed(clock: ClockOffset, offset_s: float, seconds: float, rate_hz: float = 1000.0, seed: int = 0,
          start_s: float = 0.0, floor_s: float = 50e-6) -> None:
    """Messages from a sender whose clock is offset_s ahead, with a latency of floor_s plus exponential jitter."""
    rng = np.random.default_rng(seed)
    for k in range(int(seconds * rate_hz)):
        t = start_s + k / rate_hz
        latency = floor_s + rng.exponential(300e-6)
        clock.add(offset_s - latency, t + latency)


@pytest.mark.parametrize("offset_s", [-0.05, 0.0, 0.05, 12.5])
def test_the_offset_is_the_senders_clock_less_the_latency_floor(offset_s):
    clock = ClockOffset()
    assert clock.offset_s is None
    _feed(clock, offset_s, 1.0)
    assert clock.offset_s == pytest.approx(offset_s - 50e-6, abs=20e-6)


def test_a_wrong_stamp_in_one_block_does_not_move_the_offset():
    clock = ClockOffset()
    _feed(clock, 0.02, 1.0)
    settled = clock.offset_s
    clock.add(0.08, 1.0005)  # one message stamped 60 ms ahead of the rest
    _feed(clock, 0.02, 0.3, start_s=1.001, seed=1)
    assert clock.offset_s == pytest.approx(settled, abs=20e-6)


def test_the_offset_follows_a_clock_that_steps_within_a_few_blocks():
    clock = ClockOffset()
    _feed(clock, 0.0, 1.0)
    _feed(clock, 0.03, 0.5, start_s=1.0, seed=2)  # the sender's clock stepped 30 ms ahead
    assert clock.offset_s == pytest.approx(0.03 - 50e-6, abs=20e-6)
    _feed(clock, -0.01, 0.5, start_s=1.5, seed=3)  # and back, to 10 ms behind
    assert clock.offset_s == pytest.approx(-0.01 - 50e-6, abs=20e-6)


def test_a_gap_longer_than_a_block_starts_afresh():
    clock = ClockOffset()
    clock.add(-0.001, 0.0)
    clock.add(-0.002, 10.0)
    # the old block is closed and the estimate is its largest sample until the new one closes
    assert clock.offset_s == pytest.approx(-0.001)
    clock.add(-0.002, 10.2)
    assert clock.offset_s == pytest.approx(-0.0015)  # the median of the two blocks'
    clock.reset()
    assert clock.offset_s is None


def _arrivals(guard: ArrivalGuard, offset_s: float, seconds: float, start_s: float = 100.0,
              latency_s: float = 200e-6, rate_hz: float = 1000.0) -> list[float]:
    """Stamp, check and return the capture times the guard answers for a steady sender."""
    times = []
    for k in range(int(seconds * rate_hz)):
        capture = start_s + k / rate_hz
        arrival = capture + latency_s + (50e-6 if k % 7 else 0.0)
        times.append(guard.check(capture + offset_s, arrival, arrival - 90.0))
    return times


@pytest.mark.parametrize("offset_s", [-0.05, 0.05])
def test_stamps_off_by_less_than_the_tolerance_are_taken_at_their_capture_time(offset_s):
    guard = ArrivalGuard(0.1)
    times = _arrivals(guard, offset_s, 0.5)
    assert guard.offset_s == pytest.approx(offset_s - 200e-6, abs=1e-9)
    # capture times in the receiver's clock: the latency floor is not known, so they come that much late
    captured = 100.0 + np.arange(len(times)) / 1000.0
    np.testing.assert_allclose(np.array(times)[10:], captured[10:] + 200e-6, atol=1e-9)
    assert np.all(np.diff(times) > 0)


def test_a_known_latency_is_added_back():
    guard = ArrivalGuard(0.1, latency_s=200e-6)
    times = _arrivals(guard, 0.05, 0.5)
    assert guard.offset_s == pytest.approx(0.05, abs=1e-9)
    np.testing.assert_allclose(times[10:], 100.0 + np.arange(10, len(times)) / 1000.0, atol=1e-9)


def test_a_node_held_up_does_not_measure_its_delay_as_an_offset():
    """Messages received promptly but taken 2-5 ms late, in bursts every 5-40 ms (a node short of CPU, woken
    late): judged by when they were taken, the offset (the largest stamp - arrival of a block) comes out
    late by at least the shortest delay, and every capture time with it (2 ms is 1 mm of a base moving at
    0.5 m/s); judged by their reception, it is the clock's, and so are the capture times."""
    rng = np.random.default_rng(4)
    offset_s, latency_s = 0.03, 200e-6
    by_reception, by_take = ArrivalGuard(0.1), ArrivalGuard(0.1)
    captured, times = [], []
    received = 100.0 + latency_s + np.arange(2000) / 1000.0
    wake, k = 100.0, 0
    while k < received.size:
        wake += rng.uniform(0.005, 0.04)
        taken = wake + rng.uniform(0.002, 0.005)  # the node gets the CPU late; it reads its clock after taking
        while k < received.size and received[k] <= wake:
            capture = received[k] - latency_s
            captured.append(capture)
            times.append(by_reception.check_taken(capture + offset_s, taken, taken - 90.0, received[k]))
            by_take.check_taken(capture + offset_s, taken, taken - 90.0)  # the middleware says nothing
            k += 1
    assert by_reception.offset_s == pytest.approx(offset_s - latency_s, abs=1e-9)
    assert by_take.offset_s < offset_s - latency_s - 2e-3  # what the same messages give without receptions
    np.testing.assert_allclose(times[200:], np.array(captured[200:]) + latency_s, atol=1e-9)
    # a reception after the take (clocks that disagree) or none at all: the take is the arrival
    guard = ArrivalGuard(0.1)
    assert guard.check_taken(10.0, 10.001, 5.0, 10.5) == pytest.approx(10.001)
    assert guard.offset_s == pytest.approx(-0.001)


def test_stamps_beyond_the_tolerance_are_refused_and_not_measured():
    guard = ArrivalGuard(0.1)
    with pytest.raises(InputFault) as fault:
        guard.check(10.2, 10.0, 1.0)
    assert fault.value.kind == "future_stamp" and "0.1 s a clock may be off" in fault.value.detail
    with pytest.raises(InputFault) as fault:
        guard.check(9.8, 10.0, 1.0)
    assert fault.value.kind == "stale_stamp"
    assert guard.offset_s is None and guard.order.last_s is None
    with pytest.raises(InputFault) as fault:
        guard.check(math.nan, 10.0, 1.0)
    assert fault.value.kind == "bad_stamp"


def test_the_stamps_still_order_the_messages():
    guard = ArrivalGuard(0.1)
    guard.check(10.0, 10.0, 1.0)
    with pytest.raises(InputFault) as fault:
        guard.check(10.0, 10.001, 1.001)
    assert fault.value.kind == "duplicate"
    with pytest.raises(InputFault) as fault:
        guard.check(9.999, 10.002, 1.002)
    assert fault.value.kind == "stamp_backwards"
    # backwards first: a stamp drifting back is refused as such even once it is far behind its arrival
    with pytest.raises(InputFault) as fault:
        guard.check(9.5, 10.003, 1.003)
    assert fault.value.kind == "stamp_backwards"
    guard.check(10.004, 10.004, 1.004)


def test_a_sender_clock_stepping_back_further_than_the_reset_is_taken_from_there():
    guard = ArrivalGuard(10.0)
    guard.check(105.0, 100.0, 1.0)  # 5 s ahead
    guard.check(100.0005, 100.001, 1.001)  # the sender's clock set right: 5 s back
    assert guard.order.resets == 1
    assert guard.offset_s == pytest.approx(-0.0005)


def test_the_stamp_guard_in_simulation_time_is_unchanged():
    guard = StampGuard()
    guard.check(1.0, 1.0)
    guard.check(1.004, 1.0)  # within max_future_s
    with pytest.raises(InputFault) as fault:
        guard.check(1.01, 1.0)
    assert fault.value.kind == "future_stamp"
    with pytest.raises(InputFault):
        guard.check(1.004, 1.1)
    guard.check(0.001, 0.002)  # the clock itself went back by more than a second: a restart
    assert guard.resets == 1 and guard.last_s == 0.001
