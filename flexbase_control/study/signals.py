# SPDX-License-Identifier: BSD-3-Clause
"""Metrics of plain signal arrays, reusable without a bag: settling time, noise, log decrement, RMS.

The definitions are those of flexbase_control.study.analysis (its module docstring).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.signal import find_peaks

#: peaks smaller than this never count for the log decrement (well below camera noise).
NOISE_FLOOR_MIN_M = 1e-5
NOISE_FLOOR_SIGMAS = 5.0


class AnalysisError(ValueError):
    """A bag or an option that does not allow the analysis, with the reason in the message."""


# ---------------------------------------------------------------------------------------------
# signal metrics (plain arrays; reusable without a bag)

#: a base counts as settled only if it then stays in the band for this long before the record
#: ends (about two natural periods of the base): a record that ends while the base swings
#: through the band has not shown that it settled
SETTLE_MIN_DWELL_S = 1.0


def settling_time(t_s: np.ndarray, magnitude: np.ndarray, band: float, t_start_s: float,
                  min_dwell_s: float = SETTLE_MIN_DWELL_S) -> float | None:
    """Time from ``t_start_s`` to the last exit of ``magnitude`` from [0, band], s.

    The exit is interpolated linearly between the last sample outside the band and the next
    one. 0.0 when no sample at or after t_start is outside; None when the last sample is
    still outside, or when the record ends less than ``min_dwell_s`` after the exit (not
    settled within the record).
    """
    t_s, magnitude = np.asarray(t_s, dtype=float), np.asarray(magnitude, dtype=float)
    after = t_s >= t_start_s
    t, mag = t_s[after], magnitude[after]
    if t.size == 0:
        raise AnalysisError(f"t_start_s: no sample at or after {t_start_s} s")
    outside = np.flatnonzero(mag > band)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == mag.size - 1:
        return None
    fraction = (mag[last] - band) / (mag[last] - mag[last + 1])
    settled_at = t[last] + fraction * (t[last + 1] - t[last])
    if t[-1] - settled_at < min_dwell_s:
        return None
    return float(settled_at - t_start_s)


def noise_sigma(x: np.ndarray) -> float:
    """Robust estimate of white measurement noise on a smooth signal, from its second differences.

    For white noise of deviation sigma the second difference has deviation sqrt(6) sigma; the
    median absolute deviation keeps the signal's own (smooth) curvature from dominating at
    high sampling rates.
    """
    x = np.asarray(x, dtype=float)
    if x.size < 5:
        return 0.0
    d2 = np.diff(x, 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _refined_peaks(t: np.ndarray, y: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Peak values and times from a parabola through each peak sample and its neighbours."""
    y0, y1, y2 = y[idx - 1], y[idx], y[idx + 1]
    curvature = y0 - 2.0 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(curvature < 0, 0.5 * (y0 - y2) / curvature, 0.0)
    values = y1 - 0.25 * (y0 - y2) * offset
    half_step = 0.5 * (t[idx + 1] - t[idx - 1])
    return values, t[idx] + offset * half_step


def log_decrement(t_s: np.ndarray, x: np.ndarray, *, noise_floor_m: float | None = None) -> dict[str, Any]:
    """Damping ratio of a decaying oscillation x(t) from the logarithmic decrement of its peaks.

    Returns ``zeta`` (damping ratio), ``delta`` (mean log decrement per damped period),
    ``peak_count`` (peaks above the noise floor, both signs), ``damped_frequency_hz`` (from the
    mean spacing of same-sign peaks) and ``noise_floor_m``; zeta, delta and the frequency are
    None with fewer than two peaks of one sign. See the module docstring for the rule.
    """
    t_s, x = np.asarray(t_s, dtype=float), np.asarray(x, dtype=float)
    floor = (float(noise_floor_m) if noise_floor_m is not None
             else max(NOISE_FLOOR_MIN_M, NOISE_FLOOR_SIGMAS * noise_sigma(x)))
    deltas: list[float] = []
    periods: list[float] = []
    peak_count = 0
    for sign in (1.0, -1.0):
        y = sign * x
        idx, _ = find_peaks(y, height=floor, prominence=2.0 * floor)
        peak_count += idx.size
        if idx.size < 2:
            continue
        values, times = _refined_peaks(t_s, y, idx)
        deltas.extend(np.log(values[:-1] / values[1:]))
        periods.extend(np.diff(times))
    result: dict[str, Any] = {"zeta": None, "delta": None, "peak_count": int(peak_count),
                              "damped_frequency_hz": None, "noise_floor_m": floor}
    if deltas:
        delta = float(np.mean(deltas))
        result.update(delta=delta, zeta=delta / math.sqrt(4.0 * math.pi**2 + delta**2),
                      damped_frequency_hz=1.0 / float(np.mean(periods)))
    return result


def rms(x: np.ndarray) -> float | None:
    """Root mean square of the samples; None when there are none."""
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None
