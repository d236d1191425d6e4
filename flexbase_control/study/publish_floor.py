# SPDX-License-Identifier: BSD-3-Clause
"""What one publish costs on this machine, per matched reader: the middleware's floor beside the loop's.

``flexbase-bench --publish-floor`` publishes the controller's command (std_msgs/Float64MultiArray of 7
torques, as bytes, the QoS of the command topic) at 3 kHz from one process to 0, 1, 2 and 3 reader
processes that take every message as the nodes do (an rcl wait set, raw takes), and times each
``publish`` call. Nothing else of the package runs. Every node of the package publishes this way, so
the difference between two reader counts is what one more reader of a 3 kHz topic costs its writer,
whatever the writer computes (docs/performance.md).

The readers run as ``python -m flexbase_control.study.publish_floor reader SECONDS`` in a ROS domain of
the measurement's own.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

#: the topic of the measurement (not a contract topic: nothing of a running system listens to it)
TOPIC = "/flexbase_bench/publish_floor"
#: how long the writer waits for its readers to be matched, s
MATCH_WAIT_S = 20.0
RATE_HZ = 3000.0
#: a reader that took messages and then none for this long ends: the writer has stopped
READER_IDLE_END_S = 1.0


def _qos():
    from flexbase_control.ros.common import QOS_HIGH_RATE

    return QOS_HIGH_RATE


def reader_main(seconds: float) -> int:
    """A reader process: say ``ready`` once it has matched the writer, then take every message on TOPIC until the
    writer stops (or ``seconds``); print how many it took."""
    import rclpy
    from std_msgs.msg import Float64MultiArray

    from flexbase_control.ros.common import MessageWaiter

    rclpy.init()
    node = rclpy.create_node(f"publish_floor_reader_{os.getpid()}", enable_rosout=False,
                             start_parameter_services=False)
    sub = node.create_subscription(Float64MultiArray, TOPIC, lambda _msg: None, _qos(), raw=True)
    waiter = MessageWaiter(sub, node.context)
    take = sub.handle.take_message
    taken = 0
    now = time.monotonic()
    end, last = now + seconds, None
    while sub.get_publisher_count() < 1 and time.monotonic() < end:
        time.sleep(0.01)
    # the writer starts once every reader has matched it on its side too (a reader that never did says so)
    print("ready" if sub.get_publisher_count() >= 1 else "unmatched", flush=True)
    while now < end:
        waiter.wait(0.05)
        before = taken
        while take(Float64MultiArray, True) is not None:
            taken += 1
        now = time.monotonic()
        if taken > before:
            last = now
        elif last is not None and now - last > READER_IDLE_END_S:
            break
    print(taken, flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def _publish_times(node, procs: list[subprocess.Popen], duration_s: float) -> tuple[np.ndarray, int]:
    """(publish call times in us, matched readers) of one writer at RATE_HZ for duration_s, to the reader
    processes ``procs``."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from flexbase_control.core.realtime import RateStats, run_at_rate

    publisher = node.create_publisher(Float64MultiArray, TOPIC, _qos())
    try:
        deadline = time.monotonic() + MATCH_WAIT_S
        while publisher.get_subscription_count() < len(procs) and time.monotonic() < deadline:
            time.sleep(0.05)
        matched = publisher.get_subscription_count()
        for proc in procs:  # each reader's side of the match (discovery takes seconds on a busy machine)
            ready = select.select([proc.stdout], [], [], max(deadline - time.monotonic(), 0.0))[0]
            if not ready or proc.stdout.readline().strip() != "ready":
                raise RuntimeError(f"publish floor: a reader did not match the writer within {MATCH_WAIT_S:g} s")
        raw = bytes(serialize_message(Float64MultiArray(data=[0.1] * 7)))
        clock = time.perf_counter_ns
        samples: list[int] = []
        count = round(duration_s * RATE_HZ)

        def publish_one() -> None:
            start = clock()
            publisher.publish(raw)
            samples.append(clock() - start)

        # the controller's own deadline loop, so the publishes come as its commands do
        run_at_rate(1.0 / RATE_HZ, publish_one, lambda: len(samples) < count, RateStats(1.0 / RATE_HZ))
        return np.array(samples) / 1e3, matched
    finally:
        node.destroy_publisher(publisher)


def measure(reader_counts: Sequence[int] = (0, 1, 2, 3), duration_s: float = 5.0) -> dict[str, Any]:
    """Per reader count: the publish call's p50 / p90 / p99 (us), the messages sent and each reader's takes.

    Also ``per_reader_p50_us``: the least-squares slope of the p50 over the reader counts, what one more
    reader adds to a publish.
    """
    import rclpy

    from flexbase_control.study.processes import ros_environment

    env = ros_environment(150 - os.getpid() % 40 if "ROS_DOMAIN_ID" not in os.environ else None)
    previous_range = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]  # read by rclpy.init
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=int(env["ROS_DOMAIN_ID"]),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("publish_floor_writer", context=context, enable_rosout=False,
                             start_parameter_services=False)
    out: dict[str, Any] = {"rate_hz": RATE_HZ, "readers": {}}
    try:
        for count in reader_counts:
            reader_seconds = MATCH_WAIT_S + duration_s + 2.0
            procs = [subprocess.Popen([sys.executable, "-m", __name__, "reader", f"{reader_seconds:g}"], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                     for _ in range(count)]
            try:
                times, matched = _publish_times(node, procs, duration_s)
                # each reader ends READER_IDLE_END_S after the last message and prints what it took
                taken = [int(proc.communicate(timeout=reader_seconds + 10.0)[0].split()[-1]) for proc in procs]
            finally:
                for proc in procs:
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
            p50, p90, p99 = np.percentile(times, [50, 90, 99])
            out["readers"][str(count)] = {"matched": matched, "published": int(times.size), "taken": taken,
                                          "p50_us": float(p50), "p90_us": float(p90), "p99_us": float(p99)}
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
        if previous_range is None:
            os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = previous_range
    counts = np.array([int(c) for c in out["readers"]], dtype=float)
    medians = np.array([v["p50_us"] for v in out["readers"].values()])
    if counts.size >= 2 and np.ptp(counts) > 0:
        out["per_reader_p50_us"] = float(np.polyfit(counts, medians, 1)[0])
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "reader":
        sys.exit(reader_main(float(sys.argv[2])))
    sys.exit("usage: python -m flexbase_control.study.publish_floor reader SECONDS")
