# SPDX-License-Identifier: BSD-3-Clause
"""Checks of configuration values shared by the sim bridge's modules, each raising the caller's own error class."""

from __future__ import annotations

import math
from typing import Any


def finite_number(value: Any, name: str, error: type[Exception]) -> float:
    """``value`` as a finite float, or ``error`` naming ``name`` (a bool is not a number here)."""
    if isinstance(value, bool):
        raise error(f"{name}: expected a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise error(f"{name}: must be finite, got {number}")
    return number
