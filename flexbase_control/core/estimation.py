# SPDX-License-Identifier: BSD-3-Clause
"""Base state and momentum estimation from the camera's base position (paper Section VI-A/B).

The controller needs the base position b, its rate b-dot and, for LVD, IVD and PA, the total
momentum p along the base axes and its derivatives. On the real setup only b is measured (a
camera tracking a marker at 1 kHz); the rest is estimated here by a Kalman filter built on
:mod:`filterpy.kalman`. Nothing in this module knows of ROS: the estimator node and the offline
loop call :class:`BaseEstimator` with plain arrays and times in seconds.

Two process models, chosen by ``EstimatorConfig.kind``:

``"model"`` (model-based, the default)
    The paper's base dynamics written for the total centre of mass along the base axes,
    c = b + (m_r/m) r, which obeys c-dot = p/m exactly (eq. 10 rearranged), while
    p-dot = F(b) = w - grad psi(b) (8c), with b = c - (m_r/m) r. The arm's CoM r (and r-dot)
    come from the joint states as a known input (:meth:`BaseEstimator.set_arm_com`), so the
    spring and the arm's motion both inform the estimate, and the measurement is
    b = c - (m_r/m) r. The state is x = col(c, p, f_ext): f_ext is an external force on the base
    coordinates modelled as a random walk, standing for what (8c) leaves out (guide friction and
    stiction, a push on the end-effector, a spring constant that is a little off). A linear
    spring makes the model linear and the filter is filterpy's ``KalmanFilter``; a nonlinear
    spring (e.g. cubic hardening) is handled by filterpy's ``ExtendedKalmanFilter``, the
    dynamics relinearised with Hess psi(b) at every step.

    Outputs: b, b-dot = (p - m_r r-dot)/m (10), p, and

    * p-dot = F(b) at the estimated b, the paper's (8c): the model force of spring and gravity.
      The estimated external force f_ext is reported beside it (``BaseEstimate.f_ext``), not
      added: it lags a changing push (a random walk cannot follow a 1.8 Hz disturbance), and
      PA fed F(b) + f_ext damped the disturbance scenario worse than PA on the true state
      (24 % higher peak deflection) while PA fed F(b) matched it (test_closed_loop.py).
      F(b) + f_ext, the rate the estimated momentum actually follows, is ``p_dot + f_ext``.
    * p-ddot = -Hess psi(b) b-dot, the paper's definition; the random walk has no mean rate.

``"model_free"``
    A nearly-constant-acceleration model (white jerk) of the same total CoM c, for comparison
    and for a base whose spring is unknown: x = col(c, c-dot, c-ddot), p = m c-dot and
    p-dot = m c-ddot (the total force, as above). It needs no spring; it still uses r from the
    joint states when given (c is smooth where b is not: the arm's motion moves b but not c).
    p-ddot = -Hess psi(b) b-dot when a spring is given; without one the model has no estimate of
    it and reports 0 with an infinite variance.

Timing. Measurements carry their capture stamp. The filter state lives at the time of the
last measurement it used; :meth:`BaseEstimator.estimate` predicts a copy to the time the
controller asks for (latency compensation). A measurement older than the filter state
(out of order, or late) is used at its own time by restoring the stored state from just
before it and re-filtering the later measurements (only then; in-order measurements cost one
predict and one update), or dropped when it is older than ``history_s``. It is never applied
as if it were current. Without accepted measurements the filter predicts only, its covariance
grows, and its health turns ``degraded`` after ``degraded_timeout_s`` and ``lost`` after
``lost_timeout_s``; the first measurement after ``lost`` re-initialises the filter. Outliers
are rejected by a Mahalanobis gate on the innovation; when the camera keeps disagreeing for
``reinit_after_gated_s`` the filter is the one that is wrong (a model error, an arm input
missing) and is re-initialised from the camera rather than locked out. Non-finite or misshaped
input and stamps from the future change nothing and are counted in
:attr:`BaseEstimator.counters`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from filterpy.kalman import predict as kalman_predict
from scipy.linalg import expm
from scipy.stats import chi2

from flexbase_control.core import estimation_imm
from flexbase_control.core import estimation_kernels as kernels
from flexbase_control.core.estimation_imm import IMM_BACKENDS, CompiledImmJump
from flexbase_control.core.estimation_jumps import (
    JUMP_MODELS,
    AdaptiveJump,
    ImmJump,
    ImmSwitching,
    at_rest,
    resting_covariance,
)
from flexbase_control.core.stiffness import LinearStiffness, Stiffness

KINDS = ("model", "model_free")

ACCEPTED = "accepted"
GATED = "gated"
LATE_DROPPED = "late_dropped"
DUPLICATE = "duplicate"
FUTURE = "future"
NON_FINITE = "non_finite"
BAD_SHAPE = "bad_shape"
#: outcomes of :meth:`BaseEstimator.add_measurement`.
MEASUREMENT_OUTCOMES = (ACCEPTED, GATED, LATE_DROPPED, DUPLICATE, FUTURE, NON_FINITE, BAD_SHAPE)
OUT_OF_ORDER = "out_of_order"
#: outcomes of :meth:`BaseEstimator.set_arm_com` (counted with an ``arm_`` prefix).
ARM_OUTCOMES = (ACCEPTED, OUT_OF_ORDER, NON_FINITE, BAD_SHAPE)
_ARM_COUNTER = {outcome: f"arm_{outcome}" for outcome in ARM_OUTCOMES}

HEALTH_OK = "ok"
HEALTH_DEGRADED = "degraded"
HEALTH_LOST = "lost"
HEALTH_UNINITIALISED = "uninitialised"

#: a nonlinear spring is relinearised at least this often while predicting (a linear model's
#: discretisation is exact for any step).
_MAX_NONLINEAR_STEP_S = 2e-3
#: the discretisation of a linear model is cached per step length quantised to this.
_DT_QUANTUM_S = 1e-6
_DT_CACHE_SIZE = 4096
#: finite-difference step for the third derivative of psi in the p-ddot covariance.
_HESSIAN_FD_STEP_M = 1e-6


class EstimatorConfigError(ValueError):
    """An estimator setting that is not valid; the message names it."""


class EstimatorInputError(ValueError):
    """An estimator constructor argument that is not valid; the message names it."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`BaseEstimator`, SI units in the names; validated on construction.

    Process noise is given as the square root of a continuous-time spectral density: a white
    force of ``force_noise_n_sqrt_s`` spreads the momentum by that many N*s per sqrt(s); the
    external force's random walk spreads it by ``external_force_walk_n_per_sqrt_s`` N per sqrt(s);
    the model-free filter's acceleration walks by ``accel_walk_m_per_s2_per_sqrt_s``.
    ``gate_chi2``, when given, overrides the threshold derived from ``gate_probability``
    (the probability that a good measurement passes the gate). Measurements gated without a
    break for ``reinit_after_gated_s`` mean the filter, not the camera, is wrong: the next one
    re-initialises it. ``degraded_timeout_s`` must exceed the camera's period plus its latency.
    """

    kind: str = "model"
    measurement_std_m: float = 0.5e-3
    force_noise_n_sqrt_s: float = 0.5
    external_force_walk_n_per_sqrt_s: float = 5.0
    accel_walk_m_per_s2_per_sqrt_s: float = 15.0
    gate_probability: float = 0.99999
    gate_chi2: float | None = None
    degraded_timeout_s: float = 0.01
    lost_timeout_s: float = 0.25
    reinit_after_gated_s: float = 0.03
    max_future_s: float = 0.002
    history_s: float = 0.05
    initial_std_b_dot_m_per_s: float = 1.0
    initial_std_external_force_n: float = 10.0
    initial_std_accel_m_per_s2: float = 20.0
    jump_model: str = "imm"
    jump_force_walk_n_per_sqrt_s: float = 500.0
    jump_window_s: float = 0.005
    jump_false_alarm_probability: float = 1e-4
    jump_rate_hz: float = 0.001
    jump_dwell_s: float = 0.1
    imm_backend: str = "filterpy"
    static_start_s: float = 0.02

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise EstimatorConfigError(f"kind: unknown filter {self.kind!r} (known: {', '.join(KINDS)})")
        positive = ("measurement_std_m", "degraded_timeout_s", "lost_timeout_s", "reinit_after_gated_s",
                    "initial_std_b_dot_m_per_s", "initial_std_external_force_n",
                    "initial_std_accel_m_per_s2", "jump_force_walk_n_per_sqrt_s", "jump_window_s",
                    "jump_rate_hz", "jump_dwell_s")
        non_negative = ("force_noise_n_sqrt_s", "external_force_walk_n_per_sqrt_s",
                        "accel_walk_m_per_s2_per_sqrt_s", "max_future_s", "history_s", "static_start_s")
        for name in positive + non_negative:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise EstimatorConfigError(f"{name}: expected a finite number, got {value!r}")
            if name in positive and value <= 0:
                raise EstimatorConfigError(f"{name}: must be positive, got {value}")
            if value < 0:
                raise EstimatorConfigError(f"{name}: must not be negative, got {value}")
        if self.jump_model not in JUMP_MODELS:
            raise EstimatorConfigError(f"jump_model: unknown {self.jump_model!r} (known: {', '.join(JUMP_MODELS)})")
        if self.imm_backend not in IMM_BACKENDS:
            raise EstimatorConfigError(f"imm_backend: unknown {self.imm_backend!r} (known: {', '.join(IMM_BACKENDS)})")
        if not (isinstance(self.jump_false_alarm_probability, int | float)
                and 0.0 < self.jump_false_alarm_probability < 1.0):
            raise EstimatorConfigError(f"jump_false_alarm_probability: must lie strictly between 0 and 1, "
                                       f"got {self.jump_false_alarm_probability!r}")
        if not (isinstance(self.gate_probability, int | float) and 0.0 < self.gate_probability < 1.0):
            raise EstimatorConfigError(f"gate_probability: must lie strictly between 0 and 1, "
                                       f"got {self.gate_probability!r}")
        if self.gate_chi2 is not None and (isinstance(self.gate_chi2, bool)
                                           or not isinstance(self.gate_chi2, int | float)
                                           or not math.isfinite(self.gate_chi2) or self.gate_chi2 <= 0):
            raise EstimatorConfigError(f"gate_chi2: must be a positive finite number or None, "
                                       f"got {self.gate_chi2!r}")
        if self.lost_timeout_s <= self.degraded_timeout_s:
            raise EstimatorConfigError(f"lost_timeout_s ({self.lost_timeout_s}) must exceed "
                                       f"degraded_timeout_s ({self.degraded_timeout_s})")
        if self.kind == "model" and self.force_noise_n_sqrt_s == 0 and self.external_force_walk_n_per_sqrt_s == 0:
            raise EstimatorConfigError("force_noise_n_sqrt_s, external_force_walk_n_per_sqrt_s: at least "
                                       "one must be positive (a filter trusting its model blindly stops "
                                       "listening to the camera)")
        if self.kind == "model_free" and self.accel_walk_m_per_s2_per_sqrt_s == 0:
            raise EstimatorConfigError("accel_walk_m_per_s2_per_sqrt_s: must be positive for the "
                                       "model-free filter")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> EstimatorConfig:
        """A config from a mapping (YAML, ROS parameters); unknown keys are refused by name."""
        if not isinstance(values, Mapping):
            raise EstimatorConfigError(f"estimator config: expected a mapping, got {values!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise EstimatorConfigError(f"estimator config: unknown keys {unknown} (known: {sorted(known)})")
        return cls(**dict(values))

    def gate_threshold(self, nb: int) -> float:
        """The Mahalanobis threshold d^2 for an nb-dimensional innovation."""
        if self.gate_chi2 is not None:
            return float(self.gate_chi2)
        return float(chi2.ppf(self.gate_probability, nb))


@dataclass(frozen=True, eq=False)
class BaseEstimate:
    """The base state at ``t_s``: each vector (nb,) in base coordinates, each covariance (nb, nb).

    ``p_dot`` is the model force F(b) (8c) at the estimate (see the module docstring); ``f_ext``
    the estimated external force beyond it (model-based filter only, None otherwise).
    ``t_s`` is the time the estimate refers to: the requested time, or the filter's own time if
    that is later. ``health`` is judged at the requested time.
    """

    t_s: float
    b: np.ndarray
    b_dot: np.ndarray
    p: np.ndarray
    p_dot: np.ndarray
    p_ddot: np.ndarray
    cov_b: np.ndarray
    cov_b_dot: np.ndarray
    cov_p: np.ndarray
    cov_p_dot: np.ndarray
    cov_p_ddot: np.ndarray
    health: str
    f_ext: np.ndarray | None = None
    cov_f_ext: np.ndarray | None = None

    @classmethod
    def _unchecked(cls, **values: Any) -> BaseEstimate:
        """An estimate from every field by name, without the frozen dataclass's per-field ``object.__setattr__``
        (about 2 us of a 1 kHz update); for the estimator's own use, which always passes all fields."""
        estimate = object.__new__(cls)
        estimate.__dict__.update(values)
        return estimate


def discretise(a: np.ndarray, qc: np.ndarray, dt: float,
               b_in: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(Phi, Qd, Gamma B) of x-dot = A x + B u + w, E[w w^T] = Qc delta, over dt with u held.

    Phi = exp(A dt), Qd = int_0^dt exp(A s) Qc exp(A s)^T ds and Gamma B = int_0^dt exp(A s) ds B
    (None without B), all from one matrix exponential (Van Loan): exp([[A, Qc, B], [0, -A^T, 0],
    [0, 0, 0]] dt) = [[Phi, Qd Phi^-T, Gamma B], [0, Phi^-T, 0], [0, 0, I]].
    """
    n = a.shape[0]
    m_in = 0 if b_in is None else b_in.shape[1]
    block = np.zeros((2 * n + m_in, 2 * n + m_in))
    block[:n, :n] = a
    block[:n, n:2 * n] = qc
    block[n:2 * n, n:2 * n] = -a.T
    if b_in is not None:
        block[:n, 2 * n:] = b_in
    e = expm(block * dt)
    phi = e[:n, :n]
    qd = e[:n, n:2 * n] @ phi.T
    return phi, 0.5 * (qd + qd.T), (None if b_in is None else e[:n, 2 * n:])


def discretise_with_unit(a: np.ndarray, qc: np.ndarray, qc_unit: np.ndarray, dt: float,
                         b_in: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, Qd, Gamma B, Qd of qc_unit): :func:`discretise` of two noise densities from one matrix exponential.

    Each density's Van Loan block is coupled to A alone, so both sit side by side: exp([[A, Qc, Qu, B],
    [0, -A^T, 0, 0], [0, 0, -A^T, 0], [0, 0, 0, 0]] dt) holds Qd Phi^-T and Qu_d Phi^-T in its first block row.
    """
    n = a.shape[0]
    m_in = b_in.shape[1]
    block = np.zeros((3 * n + m_in, 3 * n + m_in))
    block[:n, :n] = a
    block[:n, n:2 * n] = qc
    block[:n, 2 * n:3 * n] = qc_unit
    block[n:2 * n, n:2 * n] = -a.T
    block[2 * n:3 * n, 2 * n:3 * n] = -a.T
    block[:n, 3 * n:] = b_in
    e = expm(block * dt)
    phi = e[:n, :n]
    qd = e[:n, n:2 * n] @ phi.T
    qd_unit = e[:n, 2 * n:3 * n] @ phi.T
    return phi, 0.5 * (qd + qd.T), e[:n, 3 * n:], 0.5 * (qd_unit + qd_unit.T)


def inverse_1x1(s: np.ndarray) -> np.ndarray:
    """Inverse of a 1 x 1 innovation covariance: filterpy's ``inv`` hook for one base axis, without the
    LAPACK call of np.linalg.inv (a few microseconds per marker at 1 kHz)."""
    return 1.0 / s


class _ArmComBuffer:
    """Arm CoM samples (t, r, r-dot) in time order, interpolated at any time in the past.

    r and r-dot of a sample are stored side by side in one row, so one interpolation gives both.
    """

    def __init__(self, nb: int, capacity: int):
        self._nb = nb
        self._t = np.empty(capacity)
        self._rows = np.empty((capacity, 2 * nb))
        self._count = 0
        self._zero = np.zeros(nb)
        self._last_t: float | None = None

    def clear(self) -> None:
        self._count = 0
        self._last_t = None

    @property
    def last_t(self) -> float | None:
        return self._last_t

    def push(self, t: float, r: np.ndarray, r_dot: np.ndarray) -> None:
        if self._count == self._t.size:
            # drop the oldest half: amortised O(1) and the arrays never move or grow
            half = self._count // 2
            keep = self._count - half
            self._t[:keep] = self._t[half:self._count]
            self._rows[:keep] = self._rows[half:self._count]
            self._count = keep
        i = self._count
        self._t[i] = t
        row = self._rows[i]
        row[:self._nb] = r
        row[self._nb:] = r_dot
        self._count += 1
        self._last_t = float(t)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(r, r-dot) at t: linear between samples, first-order extrapolation past the last."""
        count, nb = self._count, self._nb
        if count == 0:
            return self._zero, self._zero
        if t >= self._last_t:
            row = self._rows[count - 1]
            r_dot = row[nb:]
            return row[:nb] + r_dot * (t - self._last_t), r_dot.copy()
        if t <= self._t[0]:
            row = self._rows[0]
            return row[:nb].copy(), row[nb:].copy()
        j = int(self._t[:count].searchsorted(t, side="right"))
        t0 = self._t[j - 1]
        before = self._rows[j - 1]
        row = before + (t - t0) / (self._t[j] - t0) * (self._rows[j] - before)
        return row[:nb], row[nb:]


class _History:
    """Filter snapshots after each event (measurement or predict-only step), oldest first.

    Preallocated; when full, the oldest half is dropped. A snapshot holds the time, the state
    and covariance after the event, the measurement (NaN for a predict-only step) and the
    bookkeeping that decides how later measurements are treated (last accepted stamp, start of
    the current run of gated measurements).
    """

    def __init__(self, n: int, nb: int, capacity: int, n_extra: int = 0):
        self.t = np.empty(capacity)
        self.x = np.empty((capacity, n))
        self.cov = np.empty((capacity, n, n))
        self.z = np.empty((capacity, nb))
        self.books = np.empty((capacity, 2))
        self.extra = np.empty((capacity, n_extra))  # the jump model's own state (estimation_jumps)
        self.count = 0

    def clear(self) -> None:
        self.count = 0

    def push(self, t: float, x: np.ndarray, cov: np.ndarray, z: np.ndarray | None,
             books: tuple[float, float], extra: np.ndarray | None = None) -> None:
        if self.count == self.t.size:
            half = self.count // 2
            keep = self.count - half
            for arr in (self.t, self.x, self.cov, self.z, self.books, self.extra):
                arr[:keep] = arr[half:self.count]
            self.count = keep
        i = self.count
        self.t[i] = t
        self.x[i] = x
        self.cov[i] = cov
        self.z[i] = np.nan if z is None else z
        self.books[i] = books
        if extra is not None:
            self.extra[i] = extra
        self.count += 1


class _SpringMomentumModel:
    """x = col(c, p, f_ext): c-dot = p/m, p-dot = w - grad psi(c - (m_r/m) r) + f_ext, f_ext-dot = 0 + noise."""

    def __init__(self, config: EstimatorConfig, nb: int, m: float, m_r: float, weight: np.ndarray,
                 stiffness: Stiffness):
        self.nb, self.n = nb, 3 * nb
        self.m, self.m_r, self.mu = m, m_r, m_r / m
        self.weight = weight
        self.stiffness = stiffness
        self.linear = isinstance(stiffness, LinearStiffness)
        eye = np.eye(nb)
        self.input_matrix = np.zeros((self.n, nb))
        self.input_matrix[nb:2 * nb] = eye
        self._a = np.zeros((self.n, self.n))
        self._a[:nb, nb:2 * nb] = eye / m
        self._a[nb:2 * nb, 2 * nb:] = eye
        self.qc = np.zeros((self.n, self.n))
        self.qc[nb:2 * nb, nb:2 * nb] = config.force_noise_n_sqrt_s**2 * eye
        self.qc[2 * nb:, 2 * nb:] = config.external_force_walk_n_per_sqrt_s**2 * eye
        # the external force's walk: its steady density, the jump density and a unit density (estimation_jumps)
        self.walk_steady = config.external_force_walk_n_per_sqrt_s
        self.walk_jump = config.jump_force_walk_n_per_sqrt_s
        self.qc_unit = np.zeros((self.n, self.n))
        self.qc_unit[2 * nb:, 2 * nb:] = eye
        self._initial_cov = np.zeros((self.n, self.n))
        self._initial_cov[:nb, :nb] = config.measurement_std_m**2 * eye
        self._initial_cov[nb:2 * nb, nb:2 * nb] = (m * config.initial_std_b_dot_m_per_s)**2 * eye
        self._initial_cov[2 * nb:, 2 * nb:] = config.initial_std_external_force_n**2 * eye
        self._j_force = np.zeros((nb, self.n))
        self._j_jerk = np.zeros((nb, self.n))
        if self.linear:
            self._set_hessian(stiffness.hessian(np.zeros(nb)))

    def _set_hessian(self, hess: np.ndarray) -> None:
        self._a[self.nb:2 * self.nb, :self.nb] = -hess

    def jacobian(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """A(x) = d x-dot / dx at x (the same array for a linear spring)."""
        if not self.linear:
            self._set_hessian(self.stiffness.hessian(x[:self.nb] - self.mu * r))
        return self._a

    def affine_input(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """u = (f(x) - A x) on the momentum rows: w - grad psi(b) + Hess psi(b) c, with A's Hessian.

        For a linear spring this is the known input w + K (m_r/m) r; for a nonlinear one,
        x + Gamma (f(x) - A x) is the local-linearisation step of the mean (exact for linear).
        """
        nb = self.nb
        c = x[:nb]
        return self.weight - self.stiffness.gradient(c - self.mu * r) - self._a[nb:2 * nb, :nb] @ c

    def initial(self, z_c: np.ndarray, r_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state from a first measurement of c: base at rest, no external force."""
        x = np.concatenate([z_c, self.m_r * r_dot, np.zeros(self.nb)])
        return x, self._initial_cov.copy()

    def static_state(self, b: np.ndarray, z_c: np.ndarray, r_dot: np.ndarray) -> np.ndarray:
        """The state of a base at rest at b: b-dot = 0 and f_ext = -F(b), the force that holds it there."""
        return np.concatenate([z_c, self.m_r * r_dot, self.stiffness.gradient(b) - self.weight])

    def outputs(self, x: np.ndarray, cov: np.ndarray, r: np.ndarray, r_dot: np.ndarray) -> dict[str, Any]:
        nb, m = self.nb, self.m
        sc, sp, sf = slice(0, nb), slice(nb, 2 * nb), slice(2 * nb, 3 * nb)
        b = x[sc] - self.mu * r
        p = x[sp].copy()
        b_dot = (p - self.m_r * r_dot) / m
        hess = self.stiffness.hessian(b)
        f_ext = x[sf].copy()
        j_force, j_jerk = self._j_force, self._j_jerk  # only their products leave this method
        j_force[:, sc] = -hess
        j_jerk[:, sp] = hess / -m
        if not self.linear:
            j_jerk[:, sc] = -_hessian_rate_jacobian(self.stiffness, b, b_dot, hess)
        cov_pp = cov[sp, sp]
        return {
            "b": b, "b_dot": b_dot, "p": p,
            "p_dot": self.weight - self.stiffness.gradient(b), "p_ddot": -hess @ b_dot,
            "cov_b": cov[sc, sc].copy(), "cov_b_dot": cov_pp / m**2, "cov_p": cov_pp.copy(),
            "cov_p_dot": j_force @ cov @ j_force.T, "cov_p_ddot": j_jerk @ cov @ j_jerk.T,
            "f_ext": f_ext, "cov_f_ext": cov[sf, sf].copy(),
        }


class _ConstantAccelerationModel:
    """x = col(c, c-dot, c-ddot) with white jerk: no spring, no masses beyond m and m_r."""

    linear = True
    input_matrix = None

    def __init__(self, config: EstimatorConfig, nb: int, m: float, m_r: float, weight: np.ndarray,
                 stiffness: Stiffness | None):
        self.nb, self.n = nb, 3 * nb
        self.m, self.m_r, self.mu = m, m_r, m_r / m
        self.weight = weight
        self.stiffness = stiffness
        eye = np.eye(nb)
        self._a = np.zeros((self.n, self.n))
        self._a[:nb, nb:2 * nb] = eye
        self._a[nb:2 * nb, 2 * nb:] = eye
        self.qc = np.zeros((self.n, self.n))
        self.qc[2 * nb:, 2 * nb:] = config.accel_walk_m_per_s2_per_sqrt_s**2 * eye
        # the acceleration's walk: a jump of force F is one of acceleration F / m
        self.walk_steady = config.accel_walk_m_per_s2_per_sqrt_s
        self.walk_jump = config.jump_force_walk_n_per_sqrt_s / m
        self.qc_unit = np.zeros((self.n, self.n))
        self.qc_unit[2 * nb:, 2 * nb:] = eye
        self._initial_cov = np.zeros((self.n, self.n))
        self._initial_cov[:nb, :nb] = config.measurement_std_m**2 * eye
        self._initial_cov[nb:2 * nb, nb:2 * nb] = config.initial_std_b_dot_m_per_s**2 * eye
        self._initial_cov[2 * nb:, 2 * nb:] = config.initial_std_accel_m_per_s2**2 * eye

    def jacobian(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        return self._a

    def affine_input(self, x: np.ndarray, r: np.ndarray) -> None:
        return None  # x-dot = A x: no input

    def initial(self, z_c: np.ndarray, r_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state from a first measurement of c: base at rest (c-dot = (m_r/m) r-dot)."""
        x = np.concatenate([z_c, self.mu * r_dot, np.zeros(self.nb)])
        return x, self._initial_cov.copy()

    def static_state(self, b: np.ndarray, z_c: np.ndarray, r_dot: np.ndarray) -> np.ndarray:
        """The state of a base at rest: c-dot = (m_r/m) r-dot, no acceleration."""
        return np.concatenate([z_c, self.mu * r_dot, np.zeros(self.nb)])

    def outputs(self, x: np.ndarray, cov: np.ndarray, r: np.ndarray, r_dot: np.ndarray) -> dict[str, Any]:
        nb, m = self.nb, self.m
        sc, sv, sa = slice(0, nb), slice(nb, 2 * nb), slice(2 * nb, 3 * nb)
        b = x[sc] - self.mu * r
        b_dot = x[sv] - self.mu * r_dot
        if self.stiffness is None:
            p_ddot = np.zeros(nb)
            cov_p_ddot = np.diag(np.full(nb, np.inf))
        else:
            hess = self.stiffness.hessian(b)
            p_ddot = -hess @ b_dot
            j_jerk = np.zeros((nb, self.n))
            j_jerk[:, sv] = -hess
            if not isinstance(self.stiffness, LinearStiffness):
                j_jerk[:, sc] = -_hessian_rate_jacobian(self.stiffness, b, b_dot, hess)
            cov_p_ddot = j_jerk @ cov @ j_jerk.T
        return {
            "b": b, "b_dot": b_dot, "p": m * x[sv], "p_dot": m * x[sa], "p_ddot": p_ddot,
            "cov_b": cov[sc, sc].copy(), "cov_b_dot": cov[sv, sv].copy(), "cov_p": m**2 * cov[sv, sv],
            "cov_p_dot": m**2 * cov[sa, sa], "cov_p_ddot": cov_p_ddot,
        }


def _hessian_rate_jacobian(stiffness: Stiffness, b: np.ndarray, v: np.ndarray, hess: np.ndarray) -> np.ndarray:
    """d (Hess psi(b) v) / db by forward differences (the spring models give no third derivative)."""
    nb = b.size
    jac = np.empty((nb, nb))
    hv = hess @ v
    for i in range(nb):
        shifted = b.copy()
        shifted[i] += _HESSIAN_FD_STEP_M
        jac[:, i] = (stiffness.hessian(shifted) @ v - hv) / _HESSIAN_FD_STEP_M
    return jac


def _as_vector(value: Any, nb: int) -> np.ndarray | None:
    """value as a float (nb,) array (a scalar is accepted for nb = 1), or None when it has another shape."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if arr.shape == (nb,):
        return arr
    if nb == 1 and arr.shape == ():
        return arr.reshape(1)
    return None


def _finite_time(value: Any) -> float | None:
    try:
        t = float(value)
    except (TypeError, ValueError):
        return None
    return t if math.isfinite(t) else None


class BaseEstimator:
    """Kalman filter of the base state and momentum from base position measurements.

    ``nb`` base coordinates, masses ``m_b`` (base) and ``m_r`` (arm without base) in kg,
    ``weight`` the gravity force on the base coordinates (``RobotModel.weight_on_base()``, N) and
    the base spring (``None`` only for the model-free filter). Measurements, arm CoM samples and
    queries use one clock, in seconds. Not thread-safe: call it from one thread.
    """

    def __init__(self, config: EstimatorConfig, *, nb: int, m_b: float, m_r: float,
                 weight: Any, stiffness: Stiffness | None, compiled: bool = True):
        if not isinstance(config, EstimatorConfig):
            raise EstimatorInputError(f"config: expected an EstimatorConfig, got {type(config).__name__}")
        if isinstance(nb, bool) or not isinstance(nb, int | np.integer) or not 1 <= nb <= 3:
            raise EstimatorInputError(f"nb: expected 1, 2 or 3 base coordinates, got {nb!r}")
        nb = int(nb)
        for name, value in (("m_b", m_b), ("m_r", m_r)):
            if not isinstance(value, int | float | np.floating) or not math.isfinite(value) or value <= 0:
                raise EstimatorInputError(f"{name}: expected a positive finite mass in kg, got {value!r}")
        weight_arr = _as_vector(weight, nb)
        if weight_arr is None or not np.all(np.isfinite(weight_arr)):
            raise EstimatorInputError(f"weight: expected {nb} finite values in N, got {weight!r}")
        if stiffness is None and config.kind == "model":
            raise EstimatorInputError("stiffness: the model-based filter needs the base spring "
                                      "(None is allowed only for kind='model_free')")
        if stiffness is not None:
            if not isinstance(stiffness, Stiffness):
                raise EstimatorInputError(f"stiffness: expected a Stiffness, got {type(stiffness).__name__}")
            if stiffness.nb != nb:
                raise EstimatorInputError(f"stiffness: a spring on {stiffness.nb} coordinates does not fit "
                                          f"nb = {nb}")
        self.config = config
        self.nb = nb
        self.m_b, self.m_r = float(m_b), float(m_r)
        self.m = self.m_b + self.m_r
        self.weight = weight_arr.copy()
        self.stiffness = stiffness
        model_class = _SpringMomentumModel if config.kind == "model" else _ConstantAccelerationModel
        self._model = model_class(config, nb, self.m, self.m_r, self.weight, stiffness)
        n = self._model.n
        self._gate = config.gate_threshold(nb)
        self._h = np.zeros((nb, n))
        self._h[:, :nb] = np.eye(nb)
        self._r_meas = config.measurement_std_m**2 * np.eye(nb)
        # how the third state block follows jumps (estimation_jumps): None, AdaptiveJump, or an IMM: ImmJump
        # (filterpy's) or CompiledImmJump (estimation_imm)
        self._jump: AdaptiveJump | ImmJump | CompiledImmJump | None = None
        if config.jump_model == "adaptive":
            self._jump = AdaptiveJump(nb, self._model.walk_steady, self._model.walk_jump, config.jump_window_s,
                                      config.jump_false_alarm_probability)
        elif config.jump_model == "imm":
            imm_class = ImmJump
            if config.imm_backend == "compiled":
                imm_class = CompiledImmJump
                estimation_imm.warm_up()
            self._jump = imm_class(n, nb, self._h, self._r_meas, self._model.walk_steady, self._model.walk_jump,
                                   config.jump_rate_hz, config.jump_dwell_s)
        self._imm = isinstance(self._jump, ImmSwitching)
        self._max_step_s = math.inf if self._model.linear else _MAX_NONLINEAR_STEP_S
        # a linear model's discretisation depends on the step length only
        self._dt_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # the histories must cover history_s at the camera's rate and at the joint states' rate
        self._history = _History(n, nb, max(64, 2 * math.ceil(config.history_s * 2500.0)),
                                 0 if self._jump is None else self._jump.size)
        self._arm = _ArmComBuffer(nb, max(1024, 2 * math.ceil((config.history_s + 0.1) * 10000.0)))
        self._hjac = lambda _x: self._h
        self._hx = lambda x: x[:nb]
        # The compiled path (estimation_kernels) covers the linear spring model, the filter of every scenario;
        # the EKF and the model-free filter, and compiled=False, take the numpy path, which is its reference.
        self._compiled = bool(compiled) and config.kind == "model" and self._model.linear
        if self._compiled:
            kernels.warm_up()
            self._inputs = np.empty((3, nb))  # z_c, r-dot at the stamp, the step's input u
            self._out_rows = kernels.output_rows(nb)
            self._spring_k = np.ascontiguousarray(self.stiffness.hessian(np.zeros(nb)))
        self.reset()

    @property
    def compiled(self) -> bool:
        """Whether the compiled kernels do the arithmetic around the filter (else the numpy reference path)."""
        return self._compiled

    @property
    def model_count(self) -> int:
        """How many filterpy filters each marker updates: 2 with the IMM, else 1."""
        return 2 if self._imm else 1

    @property
    def filter_name(self) -> str:
        """The filterpy classes in use: KalmanFilter (linear model), ExtendedKalmanFilter (nonlinear spring), or
        under ``jump_model: imm`` "IMMEstimator of 2 KalmanFilter" ("compiled IMM of 2 KalmanFilter" with
        ``imm_backend: compiled``), with " (EKF prediction)" for a nonlinear spring (both models step with the
        spring relinearised at the mixture; the single filter then only holds the mixture)."""
        if self._imm:
            extended = "" if self._model.linear else " (EKF prediction)"
            imm = "compiled IMM" if isinstance(self._jump, CompiledImmJump) else "IMMEstimator"
            return f"{imm} of 2 KalmanFilter{extended}"
        return type(self._kf).__name__

    @property
    def filter_time_s(self) -> float | None:
        """Time of the filter state (its last event), None before the first measurement."""
        return self._t

    @property
    def last_accepted_s(self) -> float | None:
        """Capture stamp of the last accepted measurement."""
        return None if self._t is None else self._last_accepted

    def reset(self) -> None:
        """Back to 'uninitialised', as new: state, history, arm samples and counters cleared."""
        n = self._model.n
        if self._model.linear:
            self._kf: KalmanFilter | ExtendedKalmanFilter = KalmanFilter(dim_x=n, dim_z=self.nb)
            self._kf.H = self._h
            if self.nb == 1:
                self._kf.inv = inverse_1x1
        else:
            self._kf = ExtendedKalmanFilter(dim_x=n, dim_z=self.nb)
        self._kf.R = self._r_meas
        self._kf.x = np.zeros(n)
        self._t: float | None = None
        self._last_accepted = -math.inf
        self._gated_since = math.inf  # stamp of the first of the gated measurements since the last accepted
        self._clock = -math.inf
        self._history.clear()
        self._arm.clear()
        if self._jump is not None:
            self._jump.reset()
        # the markers since the last (re)initialisation, while they may still show a base at rest
        self._rest_watch = False
        self._rest_t: list[float] = []
        self._rest_z: list[np.ndarray] = []
        self._static_at = -math.inf  # stamp of the last static start: the history before it is not replayed
        self.counters: dict[str, int] = dict.fromkeys(MEASUREMENT_OUTCOMES, 0)
        self.counters.update(dict.fromkeys(_ARM_COUNTER.values(), 0))
        self.counters.update(reinitialised=0, refiltered=0, static_starts=0)

    # ------------------------------------------------------------------ inputs

    def set_arm_com(self, t_s: float, r: Any, r_dot: Any) -> str:
        """Known input: the arm CoM r relative to the base and r-dot (nb,) at t_s, any rate.

        Returns "accepted", "out_of_order" (older than the last sample), "non_finite" or
        "bad_shape"; only accepted samples change anything. Before the first sample r = 0.
        """
        t = _finite_time(t_s)
        r_arr = _as_vector(r, self.nb)
        r_dot_arr = _as_vector(r_dot, self.nb)
        if r_arr is None or r_dot_arr is None:
            outcome = BAD_SHAPE
        # one sum for both: finite exactly when every entry is (or huge entries overflow it: then look closer)
        elif t is None or not (math.isfinite(r_arr.sum() + r_dot_arr.sum())
                               or (np.isfinite(r_arr).all() and np.isfinite(r_dot_arr).all())):
            outcome = NON_FINITE
        elif self._arm.last_t is not None and t <= self._arm.last_t:
            outcome = OUT_OF_ORDER
        else:
            self._arm.push(t, r_arr, r_dot_arr)
            outcome = ACCEPTED
        self.counters[_ARM_COUNTER[outcome]] += 1
        return outcome

    def add_measurement(self, stamp_s: float, b_measured: Any, now_s: float | None = None) -> str:
        """A base position measurement (nb,) captured at stamp_s; now_s is the receiver's clock.

        Returns "accepted", "gated" (Mahalanobis outlier), "late_dropped" (older than history_s
        or than the stored history), "duplicate" (a stamp already used), "future" (more than
        max_future_s ahead of the clock: now_s, or else the latest time seen), "non_finite" or
        "bad_shape". Only "accepted" and "gated" measurements enter the filter's history (a gated
        one changes no estimate); the others change nothing but their counter.
        """
        outcome = self._classify_and_apply(stamp_s, b_measured, now_s)
        self.counters[outcome] += 1
        return outcome

    def _classify_and_apply(self, stamp_s: Any, b_measured: Any, now_s: Any) -> str:
        z = _as_vector(b_measured, self.nb)
        if z is None:
            return BAD_SHAPE
        stamp = _finite_time(stamp_s)
        now = None if now_s is None else _finite_time(now_s)
        if stamp is None or (now_s is not None and now is None) or not np.isfinite(z).all():
            return NON_FINITE
        clock = self._clock if now is None else max(self._clock, now)
        if clock > -math.inf and stamp > clock + self.config.max_future_s:
            return FUTURE
        self._clock = clock
        if self._t is None or stamp > self._t:
            return self._apply_measurement(stamp, z)
        return self._refilter_with(stamp, z)

    # ------------------------------------------------------------------ filter steps

    def _step_matrices(self, x: np.ndarray, t0: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                           np.ndarray | float,
                                                                           np.ndarray | float]:
        """Phi, Qd, Qd of a unit walk of the third block, and B, u with B u = Gamma (f(x) - A x): one step from
        t0, r at mid-step."""
        r_mid, _ = self._arm.at(t0 + 0.5 * dt)
        a = self._model.jacobian(x, r_mid)
        if self._model.linear:
            phi, qd, b_in, qd_unit = self._linear_discretisation(dt)
        elif self._jump is None:  # the plain filter needs no unit walk
            phi, qd, b_in = discretise(a, self._model.qc, dt, self._model.input_matrix)
            qd_unit = qd
        else:  # the EKF's step: its Jacobian moves with b (the model-free filter is linear)
            phi, qd, b_in, qd_unit = discretise_with_unit(a, self._model.qc, self._model.qc_unit, dt,
                                                          self._model.input_matrix)
        u = self._model.affine_input(x, r_mid)
        return phi, qd, qd_unit, (0.0 if u is None else b_in), (0.0 if u is None else u)

    def _noise(self, qd: np.ndarray, qd_unit: np.ndarray) -> np.ndarray:
        """The step's process noise: the steady Qd plus the adaptive jump's share of the unit walk."""
        jump = self._jump
        if jump is None or jump.scale == 0.0:
            return qd
        return qd + jump.scale * qd_unit

    def _linear_discretisation(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Phi, Qd, Gamma B, Qd of a unit walk of the third block) of a linear model over dt, cached per dt
        quantised to _DT_QUANTUM_S (Qd is linear in Qc: the jump models scale the unit part)."""
        key = round(dt / _DT_QUANTUM_S)
        cached = self._dt_cache.get(key)
        if cached is None:
            if len(self._dt_cache) >= _DT_CACHE_SIZE:
                self._dt_cache.clear()
            # a linear model's Jacobian does not depend on the state or the input
            a = self._model.jacobian(self._kf.x, np.zeros(self.nb))
            cached = (*discretise(a, self._model.qc, key * _DT_QUANTUM_S, self._model.input_matrix),
                      discretise(a, self._model.qc_unit, key * _DT_QUANTUM_S)[1])
            self._dt_cache[key] = cached
        return cached

    def _propagate(self, x: np.ndarray, cov: np.ndarray, t0: float, t1: float) -> tuple[np.ndarray,
                                                                                          np.ndarray]:
        """Mean and covariance predicted from t0 to t1 >= t0 (new arrays; the inputs are not changed)."""
        t = t0
        while t1 - t > 0:
            dt = t1 - t
            if dt > self._max_step_s:
                dt = dt / math.ceil(dt / self._max_step_s)  # equal sub-steps: none is a sliver
            phi, qd, qd_unit, b_in, u = self._step_matrices(x, t, dt)
            x, cov = kalman_predict(x, cov, F=phi, Q=self._noise(qd, qd_unit), u=u, B=b_in)
            t = t1 if t1 - (t + dt) < 1e-12 else t + dt
        return x, cov

    def _predict_filter(self, t1: float) -> None:
        if self._imm:
            # both models step with the same matrices, a nonlinear spring's relinearised at the mixture; the
            # measurement is linear, so filterpy's KalmanFilter update is the EKF's
            t = self._t
            while t1 - t > 0:
                dt = t1 - t
                if dt > self._max_step_s:
                    dt = dt / math.ceil(dt / self._max_step_s)
                phi, qd, qd_unit, b_in, u = self._step_matrices(self._kf.x, t, dt)
                self._jump.predict(phi, qd, qd_unit, b_in, u, dt)
                self._kf.x, self._kf.P = self._jump.x.copy(), self._jump.P.copy()
                t = t1 if t1 - (t + dt) < 1e-12 else t + dt
        else:
            self._kf.x, self._kf.P = self._propagate(self._kf.x, self._kf.P, self._t, t1)
        self._t = t1

    def _apply_measurement(self, stamp: float, z: np.ndarray, replay: bool = False) -> str:
        """Use a measurement newer than the filter state; the state moves to its stamp."""
        if self._compiled:
            return self._apply_measurement_compiled(stamp, z, replay)
        r, r_dot = self._arm.at(stamp)
        z_c = z + self._model.mu * r
        lost = self._t is not None and stamp - self._last_accepted > self.config.lost_timeout_s
        if self._t is None or lost:
            outcome = self._initialise(stamp, z_c, r_dot, count=lost and not replay)
        elif self._imm:
            self._predict_filter(stamp)
            outcome = self._imm_update(stamp, z_c, r_dot, replay)
        else:
            self._predict_filter(stamp)
            kf = self._kf
            x_prior, cov_prior = kf.x.copy(), kf.P.copy()
            if self._model.linear:
                kf.update(z_c)
            else:
                kf.update(z_c, self._hjac, self._hx)
            # filterpy's update has the innovation and its covariance at hand: gate on them and
            # take the update back for an outlier
            outcome = self._judge(stamp, kf.mahalanobis**2, (x_prior, cov_prior), z_c, r_dot, replay)
        return self._record(stamp, z, outcome)

    def _apply_measurement_compiled(self, stamp: float, z: np.ndarray, replay: bool) -> str:
        """_apply_measurement of the linear spring model with the compiled kernels around filterpy's predict and
        update: the same steps and bookkeeping, without the numpy calls around them."""
        kf, arm, model = self._kf, self._arm, self._model
        t0 = stamp if self._t is None else self._t
        inputs = self._inputs
        kernels.measurement_inputs(arm._t, arm._rows, arm._count, stamp, t0 + 0.5 * (stamp - t0), z, kf.x,
                                   model.weight, self._spring_k, model.mu, inputs)
        z_c, r_dot, u = inputs  # views of the scratch rows: filterpy copies z, initial() concatenates
        lost = self._t is not None and stamp - self._last_accepted > self.config.lost_timeout_s
        if self._t is None or lost:
            outcome = self._initialise(stamp, z_c, r_dot, count=lost and not replay)
        elif self._imm:
            if stamp > self._t:  # as _predict_filter, with the kernel's input u
                phi, qd, gamma_b, qd_unit = self._linear_discretisation(stamp - self._t)
                self._jump.predict(phi, qd, qd_unit, gamma_b, u, stamp - self._t)
                self._t = stamp
            outcome = self._imm_update(stamp, z_c, r_dot, replay)
        else:
            if stamp > self._t:  # one step: a linear model's discretisation is exact for any length
                phi, qd, gamma_b, qd_unit = self._linear_discretisation(stamp - self._t)
                kf.x, kf.P = kalman_predict(kf.x, kf.P, F=phi, Q=self._noise(qd, qd_unit), u=u, B=gamma_b)
                self._t = stamp
            # filterpy's update binds new arrays to x and P: the prior needs no copy to be restored
            x_prior, cov_prior = kf.x, kf.P
            # H given: filterpy then skips reshaping z (for one axis a float: its copy of z is then free)
            kf.update(float(z_c[0]) if self.nb == 1 else z_c, H=self._h)
            y = kf.y
            d2 = (y[0] * kf.SI[0, 0]) * y[0] if self.nb == 1 else float(y @ kf.SI @ y)  # = mahalanobis**2
            outcome = self._judge(stamp, d2, (x_prior, cov_prior), z_c, r_dot, replay)
        return self._record(stamp, z, outcome)

    def _imm_update(self, stamp: float, z_c: np.ndarray, r_dot: np.ndarray, replay: bool) -> str:
        """The IMM's update with a marker at the predicted stamp, behind the gate: a marker that neither model
        explains (the smaller distance is the gate's) leaves the prediction, as the single filter's gate does."""
        jump = self._jump
        d2 = jump.mahalanobis2(z_c)
        if d2 <= self._gate:
            jump.update(z_c)
        self._kf.x, self._kf.P = jump.x.copy(), jump.P.copy()
        return self._judge(stamp, d2, (self._kf.x, self._kf.P), z_c, r_dot, replay)

    def _judge(self, stamp: float, d2: float, prior: tuple[np.ndarray, np.ndarray], z_c: np.ndarray,
               r_dot: np.ndarray, replay: bool) -> str:
        """The outcome of an update whose squared Mahalanobis distance is d2: ACCEPTED within the gate; else the
        filter goes back to ``prior`` and the outcome is GATED, or a re-initialisation once gated for long."""
        if isinstance(self._jump, AdaptiveJump):
            # filterpy left this marker's innovation and its covariance: a gated one is evidence of a jump too
            self._jump.observe(stamp, np.reshape(self._kf.y, self.nb), np.reshape(self._kf.S, (self.nb, self.nb)))
        if d2 <= self._gate:
            return ACCEPTED
        self._kf.x, self._kf.P = prior
        self._gated_since = min(self._gated_since, stamp)
        if stamp - self._gated_since >= self.config.reinit_after_gated_s:
            return self._initialise(stamp, z_c, r_dot, count=not replay)
        return GATED

    def _record(self, stamp: float, z: np.ndarray, outcome: str) -> str:
        """Book a measurement's outcome and the filter's state after it in the replay history."""
        if outcome == ACCEPTED:
            self._last_accepted = stamp
            self._gated_since = math.inf
            if self._rest_watch and (not self._rest_t or stamp > self._rest_t[-1]):
                self._watch_rest(stamp, z)
        self._push_history(stamp, z)
        return outcome

    def _push_history(self, t: float, z: np.ndarray | None) -> None:
        self._history.push(t, self._kf.x, self._kf.P, z, (self._last_accepted, self._gated_since),
                           None if self._jump is None else self._jump.pack())

    def _initialise(self, stamp: float, z_c: np.ndarray, r_dot: np.ndarray, count: bool) -> str:
        if count:
            self.counters["reinitialised"] += 1
        self._kf.x, self._kf.P = self._model.initial(z_c, r_dot)
        self._t = stamp
        self._start_jump_model()
        # the markers from this one on may show a base at rest: _watch_rest gathers them (this one in _record)
        self._rest_watch = self.config.static_start_s > 0
        self._rest_t, self._rest_z = [], []
        return ACCEPTED

    def _start_jump_model(self) -> None:
        if self._imm:
            self._jump.start(self._kf.x, self._kf.P)
        elif self._jump is not None:
            self._jump.reset()

    def _watch_rest(self, stamp: float, z: np.ndarray) -> None:
        """Gather the markers since the (re)initialisation; after static_start_s, start from rest if they show it."""
        self._rest_t.append(stamp)
        self._rest_z.append(z.copy())
        if stamp - self._rest_t[0] < self.config.static_start_s:
            return
        t, zs = np.array(self._rest_t), np.array(self._rest_z)
        self._rest_watch, self._rest_t, self._rest_z = False, [], []
        if at_rest(t, zs, self.config.measurement_std_m):
            self._static_start(stamp, zs.mean(axis=0), float(np.median(np.diff(t))))

    def _static_start(self, stamp: float, b: np.ndarray, dt: float) -> None:
        """The state of a base at rest at b (estimation_jumps, "Static start"), at the marker stamp."""
        r, r_dot = self._arm.at(stamp)
        x = self._model.static_state(b, b + self._model.mu * r, r_dot)
        phi, qd, _, _, _ = self._step_matrices(x, stamp, dt)
        self._kf.x, self._kf.P = x, resting_covariance(phi, qd, self._h, self._r_meas)
        self._start_jump_model()
        self._static_at = stamp
        self.counters["static_starts"] += 1

    def _commit_prediction(self, t1: float) -> None:
        """Move the filter state forward without a measurement (kept in the history)."""
        self._predict_filter(t1)
        self._push_history(t1, None)

    def _refilter_with(self, stamp: float, z: np.ndarray) -> str:
        """Use a measurement older than the filter state at its own time, or drop it."""
        hist = self._history
        newest = max(self._clock, self._t)
        if stamp < newest - self.config.history_s or stamp <= self._static_at:
            return LATE_DROPPED  # (the history before a static start would replay without it)
        times = hist.t[:hist.count]
        i = int(np.searchsorted(times, stamp, side="left"))
        if i < hist.count and times[i] == stamp and np.isfinite(hist.z[i, 0]):
            return DUPLICATE
        if i == 0:
            return LATE_DROPPED  # no stored state from before it
        later_t = hist.t[i:hist.count].copy()
        later_z = hist.z[i:hist.count].copy()
        base = i - 1
        self._kf.x = hist.x[base].copy()
        self._kf.P = hist.cov[base].copy()
        self._t = float(hist.t[base])
        self._last_accepted, self._gated_since = (float(v) for v in hist.books[base])
        if self._jump is not None:
            self._jump.unpack(hist.extra[base])
        hist.count = i
        outcome = self._apply_measurement(stamp, z)
        for t_event, z_event in zip(later_t, later_z, strict=True):
            if np.isfinite(z_event[0]):
                self._apply_measurement(float(t_event), z_event, replay=True)
            else:
                self._commit_prediction(float(t_event))
        self.counters["refiltered"] += 1
        return outcome

    # ------------------------------------------------------------------ outputs

    def health(self, t_s: float) -> str:
        """'uninitialised', or by the age of the last accepted measurement at t_s: 'ok', 'degraded', 'lost'."""
        if self._t is None:
            return HEALTH_UNINITIALISED
        age = t_s - self._last_accepted
        if age > self.config.lost_timeout_s:
            return HEALTH_LOST
        if age > self.config.degraded_timeout_s:
            return HEALTH_DEGRADED
        return HEALTH_OK

    def estimate(self, t_s: float) -> BaseEstimate:
        """The base state predicted to t_s (latency compensation), health judged at t_s.

        t_s is the caller's current time (or a little ahead): during a measurement gap longer
        than degraded_timeout_s the prediction is committed to the filter state up to
        t_s - degraded_timeout_s / 2, so the cost of a query stays bounded.
        """
        t = _finite_time(t_s)
        if t is None:
            raise EstimatorInputError(f"t_s: expected a finite time, got {t_s!r}")
        self._clock = max(self._clock, t)
        health = self.health(t)
        if self._t is None:
            return self._uninitialised_estimate(t, health)
        if t - self._t > self.config.degraded_timeout_s:
            self._commit_prediction(t - 0.5 * self.config.degraded_timeout_s)
        t_eval = max(t, self._t)
        if self._compiled:
            return self._estimate_compiled(t_eval, health)
        x, cov = self._propagate(self._kf.x, self._kf.P, self._t, t_eval)
        r, r_dot = self._arm.at(t_eval)
        return BaseEstimate(t_s=t_eval, health=health, **self._model.outputs(x, cov, r, r_dot))

    def _estimate_compiled(self, t_eval: float, health: str) -> BaseEstimate:
        """The linear spring model's estimate at t_eval >= the filter's time: one compiled call predicts a copy of
        the state (with the cached Phi, Qd, Gamma B) and fills one block whose rows the estimate's arrays view."""
        kf, arm, model, nb = self._kf, self._arm, self._model, self.nb
        dt = t_eval - self._t
        if dt > 0:
            phi, qd, gamma_b, qd_unit = self._linear_discretisation(dt)
            qd = self._noise(qd, qd_unit)
        else:  # no step: placeholders of the kernel's argument types
            phi, qd, gamma_b = kf.P, kf.P, model.input_matrix
        out = np.empty((self._out_rows, nb))
        kernels.query_linear_spring(kf.x, kf.P, phi, qd, gamma_b, dt > 0, arm._t, arm._rows, arm._count,
                                    self._t + 0.5 * dt, t_eval, model.weight, self._spring_k, model.m, model.m_r,
                                    out)
        c = kernels.OUT_VECTORS
        return BaseEstimate._unchecked(
            t_s=t_eval, b=out[kernels.OUT_B], b_dot=out[kernels.OUT_B_DOT], p=out[kernels.OUT_P],
            p_dot=out[kernels.OUT_P_DOT], p_ddot=out[kernels.OUT_P_DDOT], cov_b=out[c:c + nb],
            cov_b_dot=out[c + nb:c + 2 * nb], cov_p=out[c + 2 * nb:c + 3 * nb], cov_p_dot=out[c + 3 * nb:c + 4 * nb],
            cov_p_ddot=out[c + 4 * nb:c + 5 * nb], health=health, f_ext=out[kernels.OUT_F_EXT],
            cov_f_ext=out[c + 5 * nb:c + 6 * nb])

    def _uninitialised_estimate(self, t: float, health: str) -> BaseEstimate:
        nb = self.nb
        unknown = np.diag(np.full(nb, np.inf))
        _, r_dot = self._arm.at(t)
        return BaseEstimate(t_s=t, b=np.zeros(nb), b_dot=np.zeros(nb), p=self.m_r * r_dot,
                            p_dot=np.zeros(nb), p_ddot=np.zeros(nb), cov_b=unknown, cov_b_dot=unknown,
                            cov_p=unknown, cov_p_dot=unknown, cov_p_ddot=unknown, health=health)
