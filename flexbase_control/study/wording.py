# SPDX-License-Identifier: BSD-3-Clause
"""How results are printed: the same words and rounding in every command line.

A settling time is ``1.881 s`` or ``not settled``; a deflection or a task error in millimetres
with two decimals; an effort ratio with two decimals; a number that is missing is ``n/a``.
flexbase-experiment, flexbase-analyze, flexbase-sweep and flexbase-reproduce print their
results through these functions, and docs/results.md uses the same words.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

NOT_SETTLED = "not settled"
MISSING = "n/a"


def _number(value: Any) -> float | None:
    if value is None or isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def settling(value: Any) -> str:
    """A settling time: '1.881 s', or 'not settled' (None: the base did not settle)."""
    number = _number(value)
    return NOT_SETTLED if number is None else f"{number:.3f} s"


def millimetres(value_m: Any) -> str:
    """A length given in metres, in mm with two decimals: '75.00 mm'."""
    number = _number(value_m)
    return MISSING if number is None else f"{number * 1e3:.2f} mm"


def ratio(value: Any) -> str:
    """A ratio (peak effort over the limit): '0.41'."""
    number = _number(value)
    return MISSING if number is None else f"{number:.2f}"


def metrics_line(metrics: Mapping[str, Any]) -> str:
    """One run's headline results: settling, peak and RMS base deflection, peak effort ratio."""
    text = (f"settling {settling(metrics.get('base_settling_time_s'))}, "
            f"peak deflection {millimetres(metrics.get('base_peak_deflection_m'))}, "
            f"RMS deflection {millimetres(metrics.get('base_rms_deflection_m'))}, "
            f"peak effort ratio {ratio(metrics.get('max_effort_ratio'))}")
    if metrics.get("diverged"):
        text += ", DIVERGED"
    return text
