# SPDX-License-Identifier: BSD-3-Clause
"""Camera model: the base marker position as a motion-capture camera delivers it.

Samples the true marker position on a ``rate_hz`` clock (1 kHz in the paper's Section VI),
adds white Gaussian noise per axis, delays delivery by a fixed latency (each sample keeps
its capture stamp), drops samples in random bursts and in scripted windows, and replaces
a fraction of them by outliers. All randomness is seeded: reset() or a new model with the
same config repeats a run exactly.

Random processes (each with its own stream spawned from ``seed``, so switching one on does
not change the others' draws; noise and outlier draws are made for every capture, dropped
or not, so sample k has the same noise whatever the dropout settings):

- noise: N(0, noise_std_m^2) on each axis, independent between samples;
- dropouts: burst onsets form a Poisson process of rate ``dropout_rate_hz`` (expected onsets
  per second); every onset blanks the captures in ``[onset, onset + dropout_burst_s)`` (a
  FIXED burst length). Overlapping bursts merge, so the dropped fraction of captures is
  1 - exp(-rate * burst) and distinct gaps start at rate * exp(-rate * burst) per second;
- outliers: with probability ``outlier_probability`` a sample is displaced by exactly
  ``outlier_magnitude_m`` in a uniformly random direction (on top of its noise) and flagged.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sim_bridge.checks import finite_number

#: capture and delivery instants tolerate this much floating-point noise in the caller's clock.
_TIME_EPS_S = 1e-9


class CameraConfigError(ValueError):
    """An invalid camera configuration or observation, with the parameter named in the message."""


def _number(value: Any, name: str) -> float:
    return finite_number(value, name, CameraConfigError)


@dataclass(frozen=True)
class CameraConfig:
    """Camera parameters (SI units); see the module doc for the noise, dropout and outlier models."""

    rate_hz: float = 1000.0
    noise_std_m: float = 0.5e-3
    latency_s: float = 1e-3
    dropout_rate_hz: float = 0.0
    dropout_burst_s: float = 0.05
    outlier_probability: float = 0.0
    outlier_magnitude_m: float = 0.05
    seed: int = 0
    forced_dropouts: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        checks = {
            "rate_hz": lambda x: x > 0, "noise_std_m": lambda x: x >= 0, "latency_s": lambda x: x >= 0,
            "dropout_rate_hz": lambda x: x >= 0, "dropout_burst_s": lambda x: x > 0,
            "outlier_probability": lambda x: 0 <= x <= 1, "outlier_magnitude_m": lambda x: x >= 0,
        }
        rules = {"rate_hz": "> 0", "noise_std_m": ">= 0", "latency_s": ">= 0", "dropout_rate_hz": ">= 0",
                 "dropout_burst_s": "> 0", "outlier_probability": "in [0, 1]", "outlier_magnitude_m": ">= 0"}
        for name, ok in checks.items():
            value = _number(getattr(self, name), f"camera.{name}")
            if not ok(value):
                raise CameraConfigError(f"camera.{name}: must be {rules[name]}, got {value}")
            object.__setattr__(self, name, value)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise CameraConfigError(f"camera.seed: expected an integer >= 0, got {self.seed!r}")
        windows = []
        try:
            raw = list(self.forced_dropouts)
        except TypeError:
            raise CameraConfigError("camera.forced_dropouts: expected a list of (start_s, end_s) pairs, "
                                    f"got {self.forced_dropouts!r}") from None
        for i, window in enumerate(raw):
            if not isinstance(window, Sequence) or len(window) != 2:
                raise CameraConfigError(f"camera.forced_dropouts[{i}]: expected (start_s, end_s), got {window!r}")
            start = _number(window[0], f"camera.forced_dropouts[{i}].start_s")
            end = _number(window[1], f"camera.forced_dropouts[{i}].end_s")
            if not start < end:
                raise CameraConfigError(f"camera.forced_dropouts[{i}]: start_s {start} must be before end_s {end}")
            windows.append((start, end))
        object.__setattr__(self, "forced_dropouts", tuple(windows))

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any]) -> CameraConfig:
        """A config from a YAML mapping; unknown keys are refused by name."""
        if not isinstance(cfg, Mapping):
            raise CameraConfigError(f"camera: expected a mapping, got {type(cfg).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise CameraConfigError(f"camera: unknown keys {unknown} (known: {sorted(known)})")
        values = dict(cfg)
        if "forced_dropouts" in values:
            values["forced_dropouts"] = tuple(tuple(w) if isinstance(w, Sequence) else w
                                              for w in values["forced_dropouts"] or ())
        return cls(**values)


@dataclass(frozen=True, eq=False)
class MarkerMeasurement:
    """One delivered camera sample: capture time, measured world position (3,) and the outlier flag."""

    stamp_s: float
    position: np.ndarray
    is_outlier: bool

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MarkerMeasurement):
            return NotImplemented
        return (self.stamp_s == other.stamp_s and self.is_outlier == other.is_outlier
                and np.array_equal(self.position, other.position))

    __hash__ = None  # type: ignore[assignment]


class CameraModel:
    """The camera: call observe() once per control step with the true marker position."""

    def __init__(self, config: CameraConfig | None = None):
        self.config = CameraConfig() if config is None else config
        if not isinstance(self.config, CameraConfig):
            raise CameraConfigError(f"config: expected a CameraConfig, got {type(self.config).__name__}")
        self.reset()

    def reset(self) -> None:
        """Back to the seed and an empty pipeline: a rerun gives identical measurements."""
        noise_seed, outlier_seed, dropout_seed = np.random.SeedSequence(int(self.config.seed)).spawn(3)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._outlier_rng = np.random.default_rng(outlier_seed)
        self._dropout_rng = np.random.default_rng(dropout_seed)
        self._origin_s: float | None = None
        self._next_index = 0
        self._last_t_s: float | None = None
        self._next_onset_s = math.inf
        self._burst_until_s = -math.inf
        self._pending: deque[MarkerMeasurement] = deque()
        self.capture_count = 0
        self.dropped_count = 0
        self.outlier_count = 0

    @property
    def pending_count(self) -> int:
        """Samples captured but not yet delivered (still within the latency)."""
        return len(self._pending)

    def observe(self, t_s: float, marker_position: Sequence[float]) -> list[MarkerMeasurement]:
        """Offer the true marker position at ``t_s``; returns the samples delivered by now.

        A sample is captured when ``t_s`` reaches the next instant of the ``rate_hz`` clock
        (which starts at the first call after reset); it is stamped with this ``t_s`` and
        delivered by the first call with ``t_s >= stamp + latency_s``. At most one sample is
        captured per call. ``t_s`` must not go backwards (reset() for a new run).
        """
        cfg = self.config
        t_s = _number(t_s, "t_s")
        if self._last_t_s is not None and t_s < self._last_t_s:
            raise CameraConfigError(f"t_s: time went backwards ({t_s} < {self._last_t_s}); reset() the camera")
        true = np.asarray(marker_position, dtype=float).reshape(-1)
        if true.shape != (3,) or not np.isfinite(true).all():
            raise CameraConfigError(f"marker_position: expected 3 finite values, got {marker_position!r}")
        self._last_t_s = t_s
        if self._origin_s is None:
            self._origin_s = t_s
            if cfg.dropout_rate_hz > 0:
                self._next_onset_s = t_s + self._dropout_rng.exponential(1.0 / cfg.dropout_rate_hz)
        if t_s >= self._origin_s + self._next_index / cfg.rate_hz - _TIME_EPS_S:
            self._capture(t_s, true)
            self._next_index = math.floor((t_s - self._origin_s + _TIME_EPS_S) * cfg.rate_hz) + 1
        delivered = []
        while self._pending and self._pending[0].stamp_s + cfg.latency_s <= t_s + _TIME_EPS_S:
            delivered.append(self._pending.popleft())
        return delivered

    def _capture(self, t_s: float, true: np.ndarray) -> None:
        cfg = self.config
        self.capture_count += 1
        noise = self._noise_rng.normal(0.0, cfg.noise_std_m, 3)
        is_outlier = bool(self._outlier_rng.random() < cfg.outlier_probability)
        direction = self._outlier_rng.normal(size=3)
        while self._next_onset_s <= t_s:
            self._burst_until_s = max(self._burst_until_s, self._next_onset_s + cfg.dropout_burst_s)
            self._next_onset_s += self._dropout_rng.exponential(1.0 / cfg.dropout_rate_hz)
        forced = any(start <= t_s < end for start, end in cfg.forced_dropouts)
        if t_s < self._burst_until_s or forced:
            self.dropped_count += 1
            return
        position = true + noise
        if is_outlier:
            self.outlier_count += 1
            position = position + cfg.outlier_magnitude_m * direction / np.linalg.norm(direction)
        position.setflags(write=False)
        self._pending.append(MarkerMeasurement(stamp_s=t_s, position=position, is_outlier=is_outlier))
