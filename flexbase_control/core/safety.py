# SPDX-License-Identifier: BSD-3-Clause
"""What stands between a law and the motors: finite values, effort limits, an effort-rate limit, staleness.

Every torque the controller publishes leaves through :class:`TorqueGuard`, whatever
computed it, so the guarantees (finite, within the joint limits, within the rate limit of
the previous output) hold for every law, every mode and every transport.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexbase_control.core import kernels


class SafetyConfigError(ValueError):
    """An invalid safety setting; the message names the parameter."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety layer (parameters ``safety.*`` of the controller).

    effort_limit_scale: fraction of the model's torque limits the guard allows (0, 1];
    max_effort_rate_nm_per_s: the largest change of any joint torque per second;
    joint_state_timeout_s / base_state_timeout_s: ages after which the inputs count as stale;
    safe_mode_damping_nms_per_rad: joint damping of the safe mode (gravity compensation + damping).
    """

    effort_limit_scale: float = 1.0
    max_effort_rate_nm_per_s: float = 2000.0
    joint_state_timeout_s: float = 0.005
    base_state_timeout_s: float = 0.02
    safe_mode_damping_nms_per_rad: float = 2.0

    def __post_init__(self) -> None:
        # name: (value, lowest allowed, is the lowest itself allowed, highest allowed)
        checks = {
            "safety.effort_limit_scale": (self.effort_limit_scale, 0.0, False, 1.0),
            "safety.max_effort_rate_nm_per_s": (self.max_effort_rate_nm_per_s, 0.0, False, None),
            "safety.joint_state_timeout_s": (self.joint_state_timeout_s, 0.0, False, None),
            "safety.base_state_timeout_s": (self.base_state_timeout_s, 0.0, False, None),
            "safety.safe_mode_damping_nms_per_rad": (self.safe_mode_damping_nms_per_rad, 0.0, True, None),
        }
        for name, (value, low, low_allowed, high) in checks.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
                raise SafetyConfigError(f"{name}: expected a finite number, got {value!r}")
            if value < low or (value == low and not low_allowed):
                raise SafetyConfigError(f"{name}: must be {'>=' if low_allowed else '>'} {low}, got {value}")
            if high is not None and value > high:
                raise SafetyConfigError(f"{name}: must be <= {high}, got {value}")


def all_finite(x: np.ndarray) -> bool:
    """Whether every entry of x is finite (the sum first: one cheap reduction on the usual, finite, path)."""
    return math.isfinite(x.sum()) or bool(np.isfinite(x).all())


class TorqueGuard:
    """Makes a torque command safe: finite, within +-limits, and within the rate limit of the last one.

    ``apply`` never returns a non-finite value: a non-finite request is replaced by the
    previous output (held, then rate-limited as usual) and reported through ``rejected``.
    ``apply`` runs the compiled kernel (kernels.guard); ``apply_reference`` is the same in numpy.
    """

    def __init__(self, effort_limits: np.ndarray, config: SafetyConfig, dt_s: float):
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise SafetyConfigError(f"rate_hz: the control period must be positive, got {dt_s} s")
        self.limits = config.effort_limit_scale * np.asarray(effort_limits, dtype=float)
        self.config = config
        self.dt_s = dt_s
        self.max_step = config.max_effort_rate_nm_per_s * dt_s
        self.previous = np.zeros_like(self.limits)
        self._out = np.zeros_like(self.limits)
        self._step = np.zeros_like(self.limits)
        self._lower = -self.limits
        self.rejected = 0
        self.clamped = 0
        self.rate_limited = 0

    def reset(self, tau: np.ndarray | None = None) -> None:
        """Start from ``tau`` (default zero torque, what an idle robot applies)."""
        self.previous[:] = 0.0 if tau is None else np.clip(tau, -self.limits, self.limits)

    def apply(self, tau: np.ndarray) -> np.ndarray:
        """The safe torque for this cycle (a new array); the guard remembers it as the previous one."""
        if tau.shape != self.previous.shape or tau.dtype != np.float64:
            return self.apply_reference(np.asarray(tau, dtype=float) if tau.shape == self.previous.shape else tau)
        out = self._out
        flags = kernels.guard(tau, self.previous, self.limits, self.max_step, out)
        if flags:
            self.rejected += flags & kernels.REJECTED
            self.clamped += (flags & kernels.CLAMPED) >> 1
            self.rate_limited += (flags & kernels.RATE_LIMITED) >> 2
        return out.copy()

    def apply_reference(self, tau: np.ndarray) -> np.ndarray:
        """``apply`` in numpy: the readable reference of the compiled guard."""
        out, previous, limits = self._out, self.previous, self.limits
        # the sum is finite exactly when every entry is (or the entries are huge: then check one by one)
        if tau.shape != previous.shape or not all_finite(tau):
            self.rejected += 1
            out[:] = previous
        else:
            # minimum/maximum with out=: what np.clip does, at half its call overhead on small arrays
            np.minimum(np.maximum(tau, self._lower, out=out), limits, out=out)
            if not (out == tau).all():
                self.clamped += 1
        step, max_step = self._step, self.max_step
        np.subtract(out, previous, out=step)
        if np.abs(step, out=step).max() > max_step:
            self.rate_limited += 1
            np.subtract(out, previous, out=step)
            np.minimum(np.maximum(step, -max_step, out=step), max_step, out=step)
            np.add(previous, step, out=out)
        previous[:] = out
        return out.copy()
