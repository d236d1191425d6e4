# SPDX-License-Identifier: BSD-3-Clause
"""Following jumps of the external force, and the static start, for the base estimator (core.estimation).

The filter's third state block (the external force f_ext of the model-based filter, the
acceleration of the model-free one) is a random walk whose steady density is small, so that
the estimate is smooth. A rope cut, a push or a contact changes that force in one step, faster
than such a walk follows. Two ways of following it, chosen by ``EstimatorConfig.jump_model``:

``"adaptive"`` (innovation-adaptive process noise)
    The normalised innovations e_k = L_k^-1 y_k (S_k = L_k L_k^T) of a right model are white
    with unit variance. Their exponentially weighted mean s (time constant ``jump_window_s``)
    then has variance v = (1 - l)/(1 + l), l = exp(-dt/tau), so D = |s|^2 / v is chi2(nb); a
    force the walk does not follow makes the innovations one-signed and D grows. Above the
    threshold D_th (``jump_false_alarm_probability``), the walk's density is raised to the jump
    density ``jump_force_walk_n_per_sqrt_s`` in proportion to how far D is past it:
    q^2 = q_steady^2 + (q_jump^2 - q_steady^2) min(1, (D - D_th)/D_th). A gated marker's
    innovation counts too: at a jump, they are the first evidence.

``"imm"`` (interacting multiple models)
    filterpy's ``IMMEstimator`` over two Kalman filters that differ only in that density: the
    steady walk and the jump walk. Switching steady -> jump at ``jump_rate_hz`` and back after a
    mean ``jump_dwell_s``; the outputs are the mixture's. Linear models only (filterpy's IMM
    calls ``update(z)`` without the EKF's Jacobians). ``EstimatorConfig.imm_backend: compiled`` runs
    the same IMM as numba kernels instead (core.estimation_imm), filterpy's as their reference.

``"none"``: the steady walk alone.

Static start. While the first markers after an (re)initialisation show a base at rest (their
spread is the camera's and their slope is not significant, over ``static_start_s``), the state
is set from them: b their mean, b-dot = 0, and the third block balancing the model force
(f_ext = -F(b), so p-dot = F(b) + f_ext = 0; the model-free acceleration 0), with the
covariance of a filter that has watched that base at rest for long (the discrete Riccati
equation's fixed point at the markers' rate). Otherwise the filter goes on from its broad prior.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.linalg import solve_discrete_are
from scipy.stats import chi2

JUMP_MODELS = ("none", "adaptive", "imm")
#: at rest, the slope of the markers over the window stays within this many standard deviations
REST_SLOPE_SIGMAS = 3.0
#: at rest, the markers' spread about their mean passes a chi2 test at this probability
REST_SPREAD_PROBABILITY = 0.999
#: the fewest markers a static start is judged on
REST_MIN_MARKERS = 5
#: the IMM's probability of the jump model right after an (re)initialisation
IMM_INITIAL_JUMP_PROBABILITY = 0.01


class AdaptiveJump:
    """Innovation-adaptive density of the third block's random walk (see the module docstring).

    ``scale`` multiplies the unit-density noise added to the steady one: (q^2 - q_steady^2).
    """

    def __init__(self, nb: int, q_steady: float, q_jump: float, window_s: float, false_alarm: float):
        self.nb = nb
        self._extra = max(q_jump**2 - q_steady**2, 0.0)
        self._tau = window_s
        self._threshold = float(chi2.ppf(1.0 - false_alarm, nb))
        self.mean = np.zeros(nb)
        self.variance = 0.0  # of the weighted mean under a right model; 0 before any innovation
        self._t: float | None = None
        self.scale = 0.0

    @property
    def size(self) -> int:
        """Length of :meth:`pack`."""
        return self.nb + 3

    def reset(self) -> None:
        """Forget the innovations (a new start)."""
        self.mean[:] = 0.0
        self.variance = 0.0
        self._t = None
        self.scale = 0.0

    def statistic(self) -> float:
        """D = |s|^2 / v, chi2(nb) under a right model."""
        return 0.0 if self.variance <= 0 else float(self.mean @ self.mean) / self.variance

    def observe(self, t: float, y: np.ndarray, s: np.ndarray) -> None:
        """Add the innovation y with covariance s of a marker at t; the walk's scale follows."""
        if self.nb == 1:
            e = y / math.sqrt(s[0, 0])
        else:
            e = np.linalg.solve(np.linalg.cholesky(s), y)
        dt = 1e-3 if self._t is None else max(t - self._t, 1e-6)
        self._t = t
        lam = math.exp(-dt / self._tau)
        self.mean = lam * self.mean + (1.0 - lam) * e
        # variance of the weighted mean of white unit innovations, carried across uneven steps
        self.variance = lam * lam * self.variance + (1.0 - lam) ** 2
        excess = (self.statistic() - self._threshold) / self._threshold
        self.scale = self._extra * min(1.0, max(0.0, excess))

    def pack(self) -> np.ndarray:
        """The state as a vector (for the replay history)."""
        return np.concatenate([self.mean, [self.variance, -1.0 if self._t is None else self._t, self.scale]])

    def unpack(self, v: np.ndarray) -> None:
        """Restore :meth:`pack`'s state."""
        nb = self.nb
        self.mean = v[:nb].copy()
        self.variance = float(v[nb])
        self._t = None if v[nb + 1] < 0 else float(v[nb + 1])
        self.scale = float(v[nb + 2])


class _GaussianKF(KalmanFilter):
    """filterpy's KalmanFilter whose likelihood is the closed-form Gaussian density of its innovation.

    filterpy's own goes through scipy.stats' multivariate_normal (an eigendecomposition, about a
    quarter of an IMM step); the IMM reads it from both models at every marker.
    """

    @property
    def log_likelihood(self) -> float:
        if self.dim_z == 1:
            # one base axis: the density of a scalar innovation, without numpy's per-call overhead
            y0, s0 = float(self.y.flat[0]), float(self.S.flat[0])
            return -0.5 * (y0 * y0 / s0 + math.log(2.0 * math.pi * s0))
        y = np.reshape(self.y, -1)
        s = np.reshape(self.S, (y.size, y.size))
        _, logdet = np.linalg.slogdet(2.0 * np.pi * s)
        return float(-0.5 * (y @ np.reshape(self.SI, s.shape) @ y + logdet))

    @property
    def likelihood(self) -> float:
        # as filterpy: never exactly zero, so the mode probabilities stay defined
        return max(math.exp(self.log_likelihood), sys.float_info.min)


def _inverse_1x1(s: np.ndarray) -> np.ndarray:
    return 1.0 / s


class ImmSwitching:
    """What both IMM implementations share: the settings, and the switching matrix and noises of a step."""

    def __init__(self, n: int, nb: int, h: np.ndarray, r: np.ndarray, q_steady: float, q_jump: float,
                 rate_hz: float, dwell_s: float):
        self.n, self.nb = n, nb
        self._extra = (0.0, max(q_jump**2 - q_steady**2, 0.0))
        self._rate, self._dwell = rate_hz, dwell_s
        self._h, self._r = h, r
        self.scale = 0.0  # the steady model's: estimate() predicts the mixture with the steady noise
        self._step_cache: dict[tuple[float, int], tuple] = {}

    @property
    def size(self) -> int:
        """Length of :meth:`pack`: the two probabilities, then each model's mean and covariance."""
        return 2 + 2 * (self.n + self.n * self.n)

    def reset(self) -> None:
        """Nothing to forget beyond what ``start`` sets."""

    def _switching(self, qd: np.ndarray, qd_unit: np.ndarray, dt: float) -> tuple[np.ndarray, tuple]:
        """(M, (Qd of the steady model, Qd of the jump model)) of one step of dt: switching steady -> jump at
        the rate, back after the mean dwell."""
        # markers come at a steady rate: the switching matrix and the jump model's noise of one dt (and
        # the same discretisation arrays) are built once, not per marker
        key = (dt, id(qd))
        cached = self._step_cache.get(key)
        if cached is None or cached[0] is not qd:
            on = 1.0 - math.exp(-self._rate * dt)
            off = 1.0 - math.exp(-dt / self._dwell)
            noises = tuple(qd + extra * qd_unit if extra else qd for extra in self._extra)
            if len(self._step_cache) >= 16:
                self._step_cache.clear()
            cached = self._step_cache[key] = (qd, np.array([[1.0 - on, on], [off, 1.0 - off]]), noises)
        return cached[1], cached[2]


class ImmJump(ImmSwitching):
    """filterpy's IMMEstimator over a steady and a jump model of the third block (see the module docstring)."""

    def __init__(self, n: int, nb: int, h: np.ndarray, r: np.ndarray, q_steady: float, q_jump: float,
                 rate_hz: float, dwell_s: float):
        super().__init__(n, nb, h, r, q_steady, q_jump, rate_hz, dwell_s)
        self.filters = []
        for _ in range(2):
            kf = _GaussianKF(dim_x=n, dim_z=nb)
            kf.H, kf.R = h, r
            if nb == 1:
                kf.inv = _inverse_1x1  # no LAPACK call for a 1 x 1 innovation covariance
            kf.x = np.zeros(n)
            self.filters.append(kf)
        self.imm = IMMEstimator(self.filters, [1.0 - IMM_INITIAL_JUMP_PROBABILITY, IMM_INITIAL_JUMP_PROBABILITY],
                                np.eye(2))

    def start(self, x: np.ndarray, cov: np.ndarray) -> None:
        """Both models at (x, cov), the steady one the likelier."""
        for kf in self.filters:
            kf.x, kf.P = x.copy(), cov.copy()
        self.imm.mu = np.array([1.0 - IMM_INITIAL_JUMP_PROBABILITY, IMM_INITIAL_JUMP_PROBABILITY])
        self._mix()

    def _mix(self) -> None:
        # filterpy keeps these consistent after update(); after start() and a changed M they are set here
        self.imm._compute_mixing_probabilities()
        self.imm._compute_state_estimate()

    def predict(self, phi: np.ndarray, qd: np.ndarray, qd_unit: np.ndarray, gamma_b, u, dt: float) -> None:
        """One step of dt: the switching probabilities of dt, then the mixed prediction of each model."""
        self.imm.M, noises = self._switching(qd, qd_unit, dt)
        self.imm._compute_mixing_probabilities()
        b_in = None if isinstance(gamma_b, float) else gamma_b
        for kf, noise in zip(self.filters, noises, strict=True):
            kf.F = phi
            kf.Q = noise
            kf.B = b_in
        self.imm.predict(None if b_in is None else u)

    def mahalanobis2(self, z: np.ndarray) -> float:
        """The smallest squared Mahalanobis distance of z from the models' predictions (the gate's)."""
        best = math.inf
        nb = self.nb
        for kf in self.filters:
            y = z - kf.x[:nb]  # H = [I 0 0]
            s = kf.P[:nb, :nb] + self._r
            best = min(best, float(y[0] * y[0] / s[0, 0]) if nb == 1 else float(y @ np.linalg.solve(s, y)))
        return best

    def update(self, z: np.ndarray) -> None:
        """The IMM update with z; the mode probabilities follow the models' likelihoods."""
        self.imm.update(z)

    @property
    def x(self) -> np.ndarray:
        """The mixture's mean."""
        return self.imm.x

    @property
    def P(self) -> np.ndarray:
        """The mixture's covariance."""
        return self.imm.P

    @property
    def jump_probability(self) -> float:
        """The probability of the jump model."""
        return float(self.imm.mu[1])

    def pack(self) -> np.ndarray:
        """The state of both models and their probabilities as a vector (for the replay history)."""
        parts = [self.imm.mu]
        for kf in self.filters:
            parts += [kf.x, kf.P.ravel()]
        return np.concatenate(parts)

    def unpack(self, v: np.ndarray) -> None:
        """Restore :meth:`pack`'s state."""
        n = self.n
        self.imm.mu = v[:2].copy()
        i = 2
        for kf in self.filters:
            kf.x = v[i:i + n].copy()
            kf.P = v[i + n:i + n + n * n].reshape(n, n).copy()
            i += n + n * n
        self._mix()


def at_rest(t: np.ndarray, z: np.ndarray, sigma: float) -> bool:
    """Whether markers z (k, nb) at t (k,) show a base at rest: no significant slope, the camera's spread."""
    k = t.size
    if k < REST_MIN_MARKERS:
        return False
    tc = t - t.mean()
    stt = float(tc @ tc)
    if stt <= 0:
        return False
    dz = z - z.mean(axis=0)
    slope = tc @ dz / stt
    slope_sigma = sigma / math.sqrt(stt)
    if np.any(np.abs(slope) > REST_SLOPE_SIGMAS * slope_sigma):
        return False
    spread = float(np.sum(dz**2)) / sigma**2
    return spread <= chi2.ppf(REST_SPREAD_PROBABILITY, (k - 1) * z.shape[1])


def resting_covariance(phi: np.ndarray, qd: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The posterior covariance of a filter that has long watched a still base: the Riccati fixed point."""
    prior = solve_discrete_are(phi.T, h.T, qd, r)
    s = h @ prior @ h.T + r
    gain = prior @ h.T @ np.linalg.inv(s)
    post = prior - gain @ h @ prior
    return 0.5 * (post + post.T)
