# SPDX-License-Identifier: BSD-3-Clause
"""The progress of simulated time: a tqdm bar on a terminal, a few plain lines in a log."""

from __future__ import annotations

import io
import re

from flexbase_control.study.progress import SimulatedTime


class Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_line_per_fifth_of_the_run_and_one_at_the_end():
    log = io.StringIO()
    with SimulatedTime(10.0, "[pa]", stream=log) as meter:
        for _ in range(100):
            meter.advance(0.1)
    lines = log.getvalue().splitlines()
    done = [float(re.match(r"\[pa\]: ([0-9.]+) / 10\.0 s simulated, real-time factor [0-9.]+$", line).group(1))
            for line in lines]
    assert done == [2.0, 4.0, 6.0, 8.0, 10.0]
    assert "\r" not in log.getvalue()


def test_a_terminal_gets_one_bar_with_the_real_time_factor():
    terminal = Terminal()
    with SimulatedTime(4.0, "[lvd]", stream=terminal) as meter:
        meter.set(1.0)
        meter.set(4.0)
    text = terminal.getvalue()
    assert "\r" in text  # redrawn in place
    final = text.split("\r")[-1]
    assert final.startswith("[lvd]: 100%") and "4.0/4.0 s simulated" in final and "real-time factor" in final
    assert "\n" not in text.rstrip("\n")  # no plain lines beside the bar


def test_time_never_runs_past_the_total_or_backwards():
    log = io.StringIO()
    meter = SimulatedTime(2.0, "x", stream=log)
    meter.set(1.5)
    meter.set(1.0)  # an older report changes nothing
    meter.advance(5.0)
    assert meter.done_s == 2.0
    meter.close()
    meter.close()
    assert log.getvalue().count("2.0 / 2.0") == 1
