# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-bench``: the performance figures of this machine (flexbase_control.study.bench)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from collections.abc import Sequence

from flexbase_control.study.bench import (
    LOOP_SETTINGS,
    loop_figures,
    loop_floor,
    machine_interruptions,
    offline_step_parts,
    render,
    run,
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-bench``."""
    parser = argparse.ArgumentParser(prog="flexbase-bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--quick", action="store_true", help="shorter runs (loop 10 s)")
    parser.add_argument("--compare-loops", action="store_true",
                        help="only the loop figure, for each loop mode (thread with and without real-time "
                             "priority, rclpy timer)")
    parser.add_argument("--loop-floor", action="store_true",
                        help="only the machine's own floor: the controller's deadline loop with an empty cycle "
                             "and nothing else running (JSON)")
    parser.add_argument("--publish-floor", action="store_true",
                        help="only the middleware's floor: what one publish of the command costs at 3 kHz with 0 to 3 "
                             "reader processes, and what each more reader adds (JSON)")
    parser.add_argument("--interruptions", action="store_true",
                        help="only the machine's interruptions: how often and how long it takes the CPU from a "
                             "thread that only reads the clock, for 10 s on the controller's CPU (JSON)")
    parser.add_argument("--offline-parts", action="store_true",
                        help="only where one offline step goes: each part's time per step, and the bag's share, "
                             "for 3 s of the release scenario with PA on the estimated state (JSON)")
    args = parser.parse_args(argv)
    if args.offline_parts:
        print(json.dumps(offline_step_parts(3.0), indent=2))
        return 0
    if args.interruptions:
        print(json.dumps(machine_interruptions(10.0), indent=2))
        return 0
    if args.publish_floor:
        from flexbase_control.study.publish_floor import measure

        print(json.dumps(measure(duration_s=3.0 if args.quick else 10.0), indent=2))
        return 0
    if args.loop_floor:
        print(json.dumps(loop_floor(10.0 if args.quick else 30.0), indent=2))
        return 0
    if args.compare_loops:
        duration = 10.0 if args.quick else 30.0
        variants = {"thread, SCHED_FIFO, pinned": LOOP_SETTINGS,
                    "thread, normal priority": {"mode": "thread", "cpu": -1, "realtime_priority": 0},
                    "rclpy timer": {"mode": "timer", "cpu": -1, "realtime_priority": 0}}
        figures = {name: loop_figures(duration, settings) for name, settings in variants.items()}
        print(json.dumps(figures, indent=2))
        return 0
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    figures = run(quick=args.quick)
    print(json.dumps(figures, indent=2) if args.json else render(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
