# SPDX-License-Identifier: BSD-3-Clause
"""The IMM of the base estimator's jump model (core.estimation_jumps) in compiled (numba) steps.

``EstimatorConfig.imm_backend`` chooses who runs the interacting-multiple-model filter of
``jump_model: imm``: ``"filterpy"`` (the default) runs filterpy's ``IMMEstimator`` over two
filterpy ``KalmanFilter`` objects (:class:`~flexbase_control.core.estimation_jumps.ImmJump`);
``"compiled"`` runs :class:`CompiledImmJump`, the same equations in the same order as filterpy's
``IMMEstimator.predict``/``update`` and ``KalmanFilter.predict``/``update`` (filterpy 1.4.5), on
arrays the object owns:

- predict: mixing probabilities cbar = mu M, omega_ij = M_ij mu_i / cbar_j; each model's mixed
  start x0_j = sum_i omega_ij x_i, P0_j = sum_i omega_ij ((x_i - x0_j)(x_i - x0_j)^T + P_i);
  x_j = F x0_j + B u, P_j = F P0_j F^T + Q_j; the mixture x = sum_j mu_j x_j,
  P = sum_j mu_j ((x_j - x)(x_j - x)^T + P_j);
- update: for each model with H = [I 0]: y = z - H x, S = H P H^T + R, K = P H^T S^-1,
  x += K y, P = (I - K H) P (I - K H)^T + K R K^T (Joseph form), likelihood the Gaussian density
  of y (never below the smallest float, as filterpy's); mu = cbar * likelihood normalised; then
  the mixing probabilities and the mixture again.

filterpy's objects are the reference: ``test_estimation.py`` checks the two backends against each
other on random single steps and through whole estimator runs. filterpy's predict and update of the
two models are dozens of numpy calls per marker (about 30 of ``dot`` and 8 of ``outer`` among them,
cProfile) of about a microsecond each on the 3 x 3 state; here each is one compiled call.

No ROS here.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit

from flexbase_control.core.estimation_jumps import IMM_INITIAL_JUMP_PROBABILITY, ImmSwitching
from flexbase_control.core.kernels import matmul, matmul_bt, matvec

#: values of ``EstimatorConfig.imm_backend``
IMM_BACKENDS = ("filterpy", "compiled")
#: filterpy's floor of a likelihood (so that the mode probabilities stay defined)
_LIKELIHOOD_FLOOR = sys.float_info.min


@njit(cache=True, nogil=True)
def _mixing(mu, switching, cbar, omega):  # pragma: no cover - compiled
    """cbar = mu M and omega_ij = M_ij mu_i / cbar_j into cbar, omega (IMMEstimator._compute_mixing_probabilities)."""
    models = mu.shape[0]
    for j in range(models):
        total = 0.0
        for i in range(models):
            total += mu[i] * switching[i, j]
        cbar[j] = total
    for i in range(models):
        for j in range(models):
            omega[i, j] = (switching[i, j] * mu[i]) / cbar[j]


@njit(cache=True, nogil=True)
def _mixture(mu, xs, covs, x, cov):  # pragma: no cover - compiled
    """The mixture of the models weighted by mu into x, cov: the state estimate with the mode probabilities
    (IMMEstimator._compute_state_estimate), a model's mixed start with a column of omega (its predict)."""
    models, n = xs.shape
    x[:] = 0.0
    for i in range(models):
        for a in range(n):
            x[a] += xs[i, a] * mu[i]
    cov[:, :] = 0.0
    y = np.empty(n)
    for i in range(models):
        for a in range(n):
            y[a] = xs[i, a] - x[a]
        for a in range(n):
            for b in range(n):
                cov[a, b] += mu[i] * (y[a] * y[b] + covs[i, a, b])


@njit(cache=True, nogil=True)
def mix(mu, switching, xs, covs, cbar, omega, x, cov):  # pragma: no cover - compiled
    """The mixing probabilities and the mixture of the models as they are (after a start or a restore)."""
    _mixing(mu, switching, cbar, omega)
    _mixture(mu, xs, covs, x, cov)


@njit(cache=True, nogil=True)
def predict(mu, switching, xs, covs, phi, q_steady, q_jump, gamma_b, u, with_input, cbar, omega, x,
            cov):  # pragma: no cover - compiled
    """IMMEstimator.predict: each model from its mixed start through x = Phi x0 + Gamma_B u (with_input),
    P = Phi P0 Phi^T + Q_j; then the mixture. xs, covs, cbar, omega, x, cov are written."""
    models, n = xs.shape
    _mixing(mu, switching, cbar, omega)
    starts = np.empty((models, n))
    start_covs = np.empty((models, n, n))
    for j in range(models):
        _mixture(omega[:, j], xs, covs, starts[j], start_covs[j])
    for j in range(models):
        # filterpy: x = dot(F, x) + dot(B, u); P = dot(dot(F, P), F.T) + Q
        fx = matvec(phi, starts[j])
        if with_input:
            fx = fx + matvec(gamma_b, u)
        xs[j] = fx
        covs[j] = matmul_bt(matmul(phi, start_covs[j]), phi) + (q_steady if j == 0 else q_jump)
    _mixture(mu, xs, covs, x, cov)


@njit(cache=True, nogil=True)
def gate_distance(xs, covs, z, r):  # pragma: no cover - compiled
    """The smallest squared Mahalanobis distance of z from the models' predicted measurements (H = [I 0])."""
    models = xs.shape[0]
    nb = z.shape[0]
    best = np.inf
    for i in range(models):
        y = z - xs[i, :nb]
        s = covs[i, :nb, :nb] + r
        d2 = y[0] * y[0] / s[0, 0] if nb == 1 else np.dot(y, np.linalg.solve(s, y))
        best = min(best, d2)
    return best


@njit(cache=True, nogil=True)
def update(mu, switching, xs, covs, z, r, cbar, omega, x, cov, likelihood):  # pragma: no cover - compiled
    """IMMEstimator.update with z: each KalmanFilter.update (H = [I 0]), the mode probabilities from the
    likelihoods, then the mixing probabilities and the mixture. mu, xs, covs, cbar, omega, x, cov and
    likelihood are written."""
    models, n = xs.shape
    nb = z.shape[0]
    for i in range(models):
        y = z - xs[i, :nb]
        pht = np.ascontiguousarray(covs[i, :, :nb])
        s = pht[:nb, :] + r
        si = np.empty((nb, nb))
        if nb == 1:
            si[0, 0] = 1.0 / s[0, 0]
        else:
            si[:, :] = np.linalg.inv(s)
        gain = matmul(pht, si)
        xs[i] = xs[i] + matvec(gain, y)
        i_kh = np.eye(n)
        i_kh[:, :nb] -= gain
        covs[i] = matmul_bt(matmul(i_kh, covs[i]), i_kh) + matmul_bt(matmul(gain, r), gain)
        if nb == 1:
            log_likelihood = -0.5 * (y[0] * y[0] / s[0, 0] + math.log(2.0 * math.pi * s[0, 0]))
        else:
            _, logdet = np.linalg.slogdet(2.0 * np.pi * s)
            log_likelihood = -0.5 * (np.dot(y, matvec(si, y)) + logdet)
        likelihood[i] = max(math.exp(log_likelihood), _LIKELIHOOD_FLOOR)
    total = 0.0
    for i in range(models):
        mu[i] = cbar[i] * likelihood[i]
        total += mu[i]
    for i in range(models):
        mu[i] /= total
    _mixing(mu, switching, cbar, omega)
    _mixture(mu, xs, covs, x, cov)


class CompiledImmJump(ImmSwitching):
    """The IMM of :class:`~flexbase_control.core.estimation_jumps.ImmJump` in compiled steps (module docstring):
    the same interface, states and numbers to round-off, without filterpy's objects."""

    def __init__(self, n: int, nb: int, h: np.ndarray, r: np.ndarray, q_steady: float, q_jump: float,
                 rate_hz: float, dwell_s: float):
        super().__init__(n, nb, h, r, q_steady, q_jump, rate_hz, dwell_s)
        if not np.array_equal(h, np.hstack([np.eye(nb), np.zeros((nb, n - nb))])):
            raise ValueError("CompiledImmJump: the measurement must be the first nb states (H = [I 0])")
        self._r = np.ascontiguousarray(r, dtype=float)
        # the whole state in one vector (pack's), the probabilities, means and covariances views of it
        self._state = np.zeros(self.size)
        self.mu = self._state[:2]
        self.xs = self._state[2:2 + 2 * n].reshape(2, n)
        self.covs = self._state[2 + 2 * n:].reshape(2, n, n)
        self.mu[:] = (1.0 - IMM_INITIAL_JUMP_PROBABILITY, IMM_INITIAL_JUMP_PROBABILITY)
        self.switching = np.eye(2)  # filterpy's IMMEstimator is built with M = I too
        self._cbar = np.zeros(2)
        self._omega = np.zeros((2, 2))
        self._likelihood = np.zeros(2)
        self._x = np.zeros(n)
        self._cov = np.zeros((n, n))
        self._z = np.zeros(nb)
        self._no_input = (np.zeros((n, nb)), np.zeros(nb))  # placeholders of the kernel's argument types

    def start(self, x: np.ndarray, cov: np.ndarray) -> None:
        """Both models at (x, cov), the steady one the likelier."""
        self.xs[:] = x
        self.covs[:] = cov
        self.mu[:] = (1.0 - IMM_INITIAL_JUMP_PROBABILITY, IMM_INITIAL_JUMP_PROBABILITY)
        mix(self.mu, self.switching, self.xs, self.covs, self._cbar, self._omega, self._x, self._cov)

    def predict(self, phi: np.ndarray, qd: np.ndarray, qd_unit: np.ndarray, gamma_b, u, dt: float) -> None:
        """One step of dt: the switching probabilities of dt, then the mixed prediction of each model."""
        self.switching, noises = self._switching(qd, qd_unit, dt)
        with_input = not isinstance(gamma_b, float)
        # one compiled signature: the discretisation's arrays may be views of a larger block
        gamma_b, u = (np.ascontiguousarray(gamma_b), np.ascontiguousarray(u, dtype=float)) if with_input \
            else self._no_input
        predict(self.mu, self.switching, self.xs, self.covs, np.ascontiguousarray(phi), noises[0], noises[1],
                gamma_b, u, with_input,
                self._cbar, self._omega, self._x, self._cov)

    def mahalanobis2(self, z: np.ndarray) -> float:
        """The smallest squared Mahalanobis distance of z from the models' predictions (the gate's)."""
        self._z[:] = z
        return gate_distance(self.xs, self.covs, self._z, self._r)

    def update(self, z: np.ndarray) -> None:
        """The IMM update with z; the mode probabilities follow the models' likelihoods."""
        self._z[:] = z
        update(self.mu, self.switching, self.xs, self.covs, self._z, self._r, self._cbar, self._omega, self._x,
               self._cov, self._likelihood)

    @property
    def x(self) -> np.ndarray:
        """The mixture's mean (changed in place by the next step: copy to keep)."""
        return self._x

    @property
    def P(self) -> np.ndarray:
        """The mixture's covariance (changed in place by the next step: copy to keep)."""
        return self._cov

    @property
    def jump_probability(self) -> float:
        """The probability of the jump model."""
        return float(self.mu[1])

    def pack(self) -> np.ndarray:
        """The state of both models and their probabilities as a vector: mu, both means, both covariances (the
        object's own array, changed by the next step: the replay history copies it)."""
        return self._state

    def unpack(self, v: np.ndarray) -> None:
        """Restore :meth:`pack`'s state."""
        self._state[:] = v
        mix(self.mu, self.switching, self.xs, self.covs, self._cbar, self._omega, self._x, self._cov)


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels for one and three base axes, so that no marker pays."""
    for nb in (1, 3):
        n = 3 * nb
        h = np.hstack([np.eye(nb), np.zeros((nb, n - nb))])
        imm = CompiledImmJump(n, nb, h, np.eye(nb), 1.0, 2.0, 1.0, 0.1)
        imm.start(np.zeros(n), np.eye(n))
        imm.predict(np.eye(n), np.eye(n), np.eye(n), np.zeros((n, nb)), np.zeros(nb), 1e-3)
        imm.predict(np.eye(n), np.eye(n), np.eye(n), 0.0, 0.0, 1e-3)
        imm.mahalanobis2(np.zeros(nb))
        imm.update(np.zeros(nb))
        imm.unpack(imm.pack())
