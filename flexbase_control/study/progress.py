# SPDX-License-Identifier: BSD-3-Clause
"""Progress of simulated time while runs go on: a tqdm bar on a terminal, plain lines in logs.

``with SimulatedTime(total_s, "pa") as meter: ... meter.set(t_s)`` (or ``meter.advance(dt_s)``
as runs finish) shows how many simulated seconds are done and the real-time factor so far
(simulated seconds per wall second). On a terminal that is a tqdm bar; otherwise (a log, CI)
a line each ``line_every_s`` simulated seconds and one at the end, so a log stays short.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO

from tqdm import tqdm


class SimulatedTime:
    """A meter of simulated seconds against a total, with the real-time factor so far."""

    def __init__(self, total_s: float, desc: str, *, stream: TextIO | None = None, line_every_s: float | None = None,
                 enabled: bool = True):
        self.total_s = float(total_s)
        self.desc = desc
        self.stream = stream if stream is not None else sys.stderr
        self.done_s = 0.0
        self._wall0 = time.perf_counter()
        self._terminal = bool(getattr(self.stream, "isatty", lambda: False)())
        self._line_every_s = line_every_s if line_every_s is not None else max(1.0, self.total_s / 5.0)
        self._next_line_s = self._line_every_s
        self._closed = not enabled  # a disabled meter counts but shows nothing
        self._bar = (tqdm(total=self.total_s, desc=desc, unit="s", file=self.stream, leave=True,
                          bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s simulated "
                                     "[{elapsed}<{remaining}{postfix}]")
                     if self._terminal and enabled else None)

    def __enter__(self) -> SimulatedTime:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall second since the meter started."""
        wall = time.perf_counter() - self._wall0
        return self.done_s / wall if wall > 0 else 0.0

    def set(self, t_s: float) -> None:
        """Simulated time done so far, s."""
        self.advance(t_s - self.done_s)

    def advance(self, dt_s: float) -> None:
        """Add ``dt_s`` simulated seconds (a finished run's, or a step's)."""
        if dt_s <= 0:
            return
        self.done_s = min(self.total_s, self.done_s + dt_s)
        if self.total_s - self.done_s < 1e-9 * max(1.0, self.total_s):  # steps summed to the total, up to rounding
            self.done_s = self.total_s
        if self._bar is not None:
            self._bar.update(self.done_s - self._bar.n)
            self._bar.set_postfix_str(f"real-time factor {self.real_time_factor:.2f}", refresh=True)
        elif not self._closed and self._next_line_s - 1e-9 <= self.done_s < self.total_s:
            self._line()
            while self._next_line_s <= self.done_s + 1e-9:
                self._next_line_s += self._line_every_s

    def close(self) -> None:
        """End the bar, or write the final line."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif not self._closed and self.done_s > 0:
            self._line()
        self._closed = True

    def _line(self) -> None:
        print(f"{self.desc}: {self.done_s:.1f} / {self.total_s:.1f} s simulated, real-time factor "
              f"{self.real_time_factor:.2f}", file=self.stream, flush=True)
