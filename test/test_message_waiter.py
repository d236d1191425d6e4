# SPDX-License-Identifier: BSD-3-Clause
"""nodes.common.MessageWaiter: the loops' way to sleep until a message arrives, without an executor."""

from __future__ import annotations

import time

import pytest
import rclpy
from rosutil import fresh_domain_id
from rosutil import test_context as ros_context
from std_msgs.msg import Float64MultiArray

from flexbase_control.ros.common import QOS_HIGH_RATE, MessageWaiter

pytestmark = pytest.mark.ros


def test_the_waiter_wakes_for_a_message_and_otherwise_sleeps_its_timeout():
    with ros_context(fresh_domain_id()) as context:
        node = rclpy.create_node("waiter_test", context=context, start_parameter_services=False, enable_rosout=False)
        try:
            pub = node.create_publisher(Float64MultiArray, "waiter_test", QOS_HIGH_RATE)
            sub = node.create_subscription(Float64MultiArray, "waiter_test", lambda _m: None, QOS_HIGH_RATE, raw=True)
            waiter = MessageWaiter(sub, context)
            deadline = time.monotonic() + 10.0
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            started = time.monotonic()
            waiter.wait(0.2)
            assert time.monotonic() - started >= 0.2 - 1e-3  # nothing sent: the whole timeout
            assert sub.handle.take_message(Float64MultiArray, True) is None
            pub.publish(Float64MultiArray(data=[1.0, 2.0]))
            started = time.monotonic()
            waiter.wait(30.0)
            woke_after = time.monotonic() - started
            assert woke_after < 5.0, woke_after  # woken by the message, not by the 30 s timeout
            assert sub.handle.take_message(Float64MultiArray, False)[0].data.tolist() == [1.0, 2.0]
            waiter.wait(0.0)  # a zero timeout returns at once
        finally:
            node.destroy_node()


def test_sequence_gaps_count_the_messages_a_full_keep_last_queue_overwrote():
    """A reader 5 deep that takes nothing while 30 messages come: 25 are overwritten, which DDS does not report."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from flexbase_control.ros.common import SequenceGaps, take_all_raw

    qos = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
    with ros_context(fresh_domain_id()) as context:
        node = rclpy.create_node("gaps_test", context=context, start_parameter_services=False, enable_rosout=False)
        try:
            pub = node.create_publisher(Float64MultiArray, "gaps_test", qos)
            sub = node.create_subscription(Float64MultiArray, "gaps_test", lambda _m: None, qos, raw=True)
            deadline = time.monotonic() + 10.0
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            gaps = SequenceGaps()

            def send_and_take(values: range, expected: int) -> list[bytes]:
                for value in values:
                    pub.publish(Float64MultiArray(data=[float(value)]))
                taken: list[bytes] = []
                until = time.monotonic() + 10.0
                while len(taken) < expected and time.monotonic() < until:
                    taken += take_all_raw(sub, Float64MultiArray, gaps)
                    time.sleep(0.01)
                return taken

            assert len(send_and_take(range(1), 1)) == 1 and gaps.lost == 0  # the first message sets the start
            taken = send_and_take(range(1, 31), 5)
            assert len(taken) == 5
            assert gaps.lost == 30 - 5 and gaps.restarts == 0
            assert len(send_and_take(range(31, 33), 2)) == 2 and gaps.lost == 25  # taken in time: none lost
        finally:
            node.destroy_node()


def test_sequence_gaps_restart_their_count_for_a_number_that_goes_back():
    from flexbase_control.ros.common import SequenceGaps

    gaps = SequenceGaps()
    for number in (7, 8, 11, None, 12, 3, 4, 6):
        gaps.see(number)
    assert (gaps.lost, gaps.restarts) == (2 + 1, 1)
