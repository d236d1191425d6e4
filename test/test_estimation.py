# SPDX-License-Identifier: BSD-3-Clause
"""Base estimator: closed-form steady state, accuracy against independent truths, timing and bad input.

The truths are built here, independently of the filter: a base oscillating at the natural
frequency (an exact solution of (10) and (8c) for a linear spring with the arm still), and
solve_ivp integrations of db/dt = (p - m_r r-dot)/m (10), dp/dt = w - grad psi(b) (+ a push) (8c)
for a moving arm, a cubic spring and an unmodelled force. The camera samples b at 1 kHz with
N(0, 0.5 mm) noise, each sample arriving 1 ms after its capture stamp; the filter is queried at
3 kHz at the current time, as the controller does. Steady-state references come from
scipy.linalg.expm (Van Loan discretisation) and scipy.linalg.solve_discrete_are.

Run with ``-s`` to see the measured figures (model-based and model-free side by side).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from scipy.integrate import solve_ivp

from flexbase_control.core import estimation
from flexbase_control.core.estimation import (
    BaseEstimator,
    EstimatorConfig,
    EstimatorConfigError,
    EstimatorInputError,
    discretise,
    inverse_1x1,
)
from flexbase_control.core.estimation_imm import CompiledImmJump
from flexbase_control.core.estimation_jumps import ImmJump
from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness, Stiffness

M_B, M_R = 10.2, 8.2
M = M_B + M_R
K_SPRING = 2260.0
G = 9.81
WEIGHT_1D = np.array([-M * G])
OMEGA = math.sqrt(K_SPRING / M)
AMPLITUDE_M = 0.07
CAMERA_RATE_HZ = 1000.0
QUERY_RATE_HZ = 3000.0
LATENCY_S = 1e-3
SIGMA_M = 0.5e-3


# ---------------------------------------------------------------------------- references


def _continuous_model(kind: str, config: EstimatorConfig, k_matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A and Qc of the filter's linear model, written from the physics (not from the module)."""
    nb = k_matrix.shape[0]
    eye, zero = np.eye(nb), np.zeros((nb, nb))
    if kind == "model":  # x = (c, p, f_ext)
        a = np.block([[zero, eye / M, zero], [-k_matrix, zero, eye], [zero, zero, zero]])
        qc = scipy.linalg.block_diag(zero, config.force_noise_n_sqrt_s**2 * eye,
                                     config.external_force_walk_n_per_sqrt_s**2 * eye)
    else:  # x = (c, c-dot, c-ddot)
        a = np.block([[zero, eye, zero], [zero, zero, eye], [zero, zero, zero]])
        qc = scipy.linalg.block_diag(zero, zero, config.accel_walk_m_per_s2_per_sqrt_s**2 * eye)
    return a, qc


def _van_loan(a: np.ndarray, qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -a
    block[:n, n:] = qc
    block[n:, n:] = a.T
    e = scipy.linalg.expm(block * dt)
    phi = e[n:, n:].T
    return phi, phi @ e[:n, n:]


@dataclass
class SteadyState:
    prior: np.ndarray
    posterior: np.ndarray
    gain: np.ndarray
    slowest_time_constant_s: float


def _steady_state(kind: str, config: EstimatorConfig, k_matrix: np.ndarray,
                  dt: float = 1.0 / CAMERA_RATE_HZ) -> SteadyState:
    nb = k_matrix.shape[0]
    a, qc = _continuous_model(kind, config, k_matrix)
    phi, qd = _van_loan(a, qc, dt)
    h = np.hstack([np.eye(nb), np.zeros((nb, 2 * nb))])
    r = config.measurement_std_m**2 * np.eye(nb)
    prior = scipy.linalg.solve_discrete_are(phi.T, h.T, qd, r)
    s = h @ prior @ h.T + r
    gain = prior @ h.T @ np.linalg.inv(s)
    posterior = prior - gain @ h @ prior
    error_dynamics = (np.eye(3 * nb) - gain @ h) @ phi
    tau = -dt / np.log(np.abs(np.linalg.eigvals(error_dynamics)))
    return SteadyState(prior, posterior, gain, float(tau.max()))


def _assert_matrix_close(actual: np.ndarray, desired: np.ndarray, rtol: float = 1e-7) -> None:
    """Equal to rtol relative to the matrix's largest entry (tiny off-diagonal terms are round-off)."""
    np.testing.assert_allclose(actual, desired, rtol=0, atol=rtol * np.abs(desired).max())


def _warm_up_s(kind: str, config: EstimatorConfig) -> float:
    """Six slowest time constants of the steady-state filter's error dynamics (linear spring at rest).

    The filter starts with the base assumed at rest, up to 0.8 m/s wrong; after six time
    constants that error has decayed by e^-6 (to about 2 mm/s), well below the targets.
    """
    return 6.0 * _steady_state(kind, config, np.array([[K_SPRING]])).slowest_time_constant_s


# ---------------------------------------------------------------------------- truths


@dataclass
class Arm:
    """Prescribed arm CoM along the base axes: r0 + sum a sin(2 pi f t), vectorised over t."""

    r0: np.ndarray
    amplitudes_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    frequencies_hz: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def r(self, t: np.ndarray) -> np.ndarray:
        phase = 2 * np.pi * np.outer(t, self.frequencies_hz)
        return self.r0 + np.sin(phase) @ self.amplitudes_m

    def r_dot(self, t: np.ndarray) -> np.ndarray:
        phase = 2 * np.pi * np.outer(t, self.frequencies_hz)
        return (np.cos(phase) * (2 * np.pi * self.frequencies_hz)) @ self.amplitudes_m


class OscillationTruth:
    """b = b_d + A sin(omega t) with the arm still: exact for a linear spring (omega = sqrt(k/m))."""

    def __init__(self, amplitude_m: float = AMPLITUDE_M):
        self.spring = LinearStiffness(K_SPRING, nb=1)
        self.b_d = self.spring.rest_point(WEIGHT_1D)
        self.amplitude = amplitude_m
        self.arm = Arm(np.array([0.1]))

    def b(self, t):
        return self.b_d + self.amplitude * np.sin(OMEGA * t)[:, None]

    def b_dot(self, t):
        return self.amplitude * OMEGA * np.cos(OMEGA * t)[:, None]

    def p(self, t):
        return M * self.b_dot(t)

    def p_dot(self, t):
        return -K_SPRING * (self.b(t) - self.b_d)

    def p_ddot(self, t):
        return -K_SPRING * self.b_dot(t)


class IvpTruth:
    """(8c) and (10) integrated by solve_ivp: db/dt = (p - m_r r-dot)/m, dp/dt = w - grad psi(b) + f."""

    def __init__(self, spring: Stiffness, weight: np.ndarray, arm: Arm, b0: np.ndarray, t_end: float,
                 push_n: np.ndarray | None = None, push_start_s: float = math.inf):
        self.spring, self.weight, self.arm = spring, weight, arm
        nb = spring.nb
        self.push = np.zeros(nb) if push_n is None else push_n
        self.push_start = push_start_s
        y0 = np.concatenate([b0, M_R * arm.r_dot(np.array([0.0]))[0]])  # base at rest
        breaks = [0.0] + ([push_start_s] if push_start_s < t_end else []) + [t_end]
        self._pieces = []
        for t0, t1 in itertools.pairwise(breaks):
            sol = solve_ivp(self._rhs, (t0, t1), y0, method="DOP853", rtol=1e-11, atol=1e-13,
                            dense_output=True)
            assert sol.success
            self._pieces.append((t0, t1, sol.sol))
            y0 = sol.y[:, -1]

    def _force(self, t: float) -> np.ndarray:
        return self.push if t >= self.push_start else 0.0 * self.push

    def _rhs(self, t, y):
        nb = self.spring.nb
        b, p = y[:nb], y[nb:]
        r_dot = self.arm.r_dot(np.array([t]))[0]
        return np.concatenate([(p - M_R * r_dot) / M, self.weight - self.spring.gradient(b) + self._force(t)])

    def _state(self, t: np.ndarray) -> np.ndarray:
        out = np.empty((t.size, 2 * self.spring.nb))
        for t0, t1, sol in self._pieces:
            sel = (t >= t0) & (t <= t1)
            if sel.any():
                out[sel] = sol(t[sel]).T
        return out

    def b(self, t):
        return self._state(t)[:, :self.spring.nb]

    def p(self, t):
        return self._state(t)[:, self.spring.nb:]

    def b_dot(self, t):
        return (self.p(t) - M_R * self.arm.r_dot(t)) / M

    def p_dot(self, t):
        forces = np.array([self._force(ti) for ti in t]).reshape(t.size, -1)
        return self.weight - np.array([self.spring.gradient(b) for b in self.b(t)]) + forces

    def p_ddot(self, t):
        b, b_dot = self.b(t), self.b_dot(t)
        return -np.einsum("kij,kj->ki", np.array([self.spring.hessian(bi) for bi in b]), b_dot)


# ---------------------------------------------------------------------------- the loop


@dataclass
class Trace:
    t: np.ndarray
    b: np.ndarray
    b_dot: np.ndarray
    p: np.ndarray
    p_dot: np.ndarray
    p_ddot: np.ndarray
    var_b: np.ndarray
    var_b_dot: np.ndarray
    health: list[str]
    outcomes: dict[float, str]
    update_s: list[float]
    query_s: list[float]
    f_ext: np.ndarray | None = None


def _run(estimator: BaseEstimator, truth, t_end: float, *, seed: int = 0, dropped=(),
         corrupt: dict[int, np.ndarray] | None = None, arrival_delay: dict[int, float] | None = None,
         feed_arm: bool = True) -> Trace:
    """Camera at 1 kHz (sample k captured at k ms, noisy, arriving LATENCY_S later, or later still
    per ``arrival_delay``), joint states and queries at 3 kHz at the current time."""
    nb = estimator.nb
    rng = np.random.default_rng(seed)
    n_cap = round(t_end * CAMERA_RATE_HZ)
    stamps = np.arange(n_cap) / CAMERA_RATE_HZ
    z = truth.b(stamps) + rng.normal(0.0, SIGMA_M, (n_cap, nb))
    for k, offset in (corrupt or {}).items():
        z[k] += offset
    arrival = stamps + LATENCY_S
    for k, delay in (arrival_delay or {}).items():
        arrival[k] = stamps[k] + delay
    keep = np.ones(n_cap, bool)
    keep[list(dropped)] = False
    order = [k for k in np.argsort(arrival, kind="stable") if keep[k]]
    queries = np.arange(round(t_end * QUERY_RATE_HZ)) / QUERY_RATE_HZ
    r, r_dot = truth.arm.r(queries), truth.arm.r_dot(queries)
    rows = {key: [] for key in ("b", "b_dot", "p", "p_dot", "p_ddot", "var_b", "var_b_dot", "f_ext")}
    health, outcomes, update_s, query_s = [], {}, [], []
    i = 0
    for j, t in enumerate(queries):
        if feed_arm:
            estimator.set_arm_com(t, r[j], r_dot[j])
        while i < len(order) and arrival[order[i]] <= t + 1e-9:
            k = order[i]
            start = time.perf_counter()
            outcomes[stamps[k]] = estimator.add_measurement(stamps[k], z[k], now_s=t)
            update_s.append(time.perf_counter() - start)
            i += 1
        start = time.perf_counter()
        est = estimator.estimate(t)
        query_s.append(time.perf_counter() - start)
        for key in ("b", "b_dot", "p", "p_dot", "p_ddot"):
            rows[key].append(getattr(est, key))
        rows["var_b"].append(np.diag(est.cov_b))
        rows["var_b_dot"].append(np.diag(est.cov_b_dot))
        rows["f_ext"].append(est.f_ext if est.f_ext is not None else np.full(nb, np.nan))
        health.append(est.health)
    arrays = {key: np.array(value) for key, value in rows.items()}
    return Trace(t=queries, health=health, outcomes=outcomes, update_s=update_s, query_s=query_s, **arrays)


def _rms(error: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _errors(trace: Trace, truth, t_from: float) -> dict[str, float]:
    sel = trace.t >= t_from
    t = trace.t[sel]
    return {
        "b_mm": 1e3 * _rms(trace.b[sel] - truth.b(t)),
        "b_dot_mm_s": 1e3 * _rms(trace.b_dot[sel] - truth.b_dot(t)),
        "p_kg_m_s": _rms(trace.p[sel] - truth.p(t)),
        "p_dot_n": _rms(trace.p_dot[sel] - truth.p_dot(t)),
        "p_ddot_n_s": _rms(trace.p_ddot[sel] - truth.p_ddot(t)),
    }


def _estimator(kind: str = "model", stiffness: Stiffness | None = None, nb: int = 1,
               weight: np.ndarray = WEIGHT_1D, **config) -> BaseEstimator:
    if stiffness is None and kind == "model":
        stiffness = LinearStiffness(K_SPRING, nb=nb)
    return BaseEstimator(EstimatorConfig(kind=kind, **config), nb=nb, m_b=M_B, m_r=M_R, weight=weight,
                         stiffness=stiffness)


def _report(title: str, figures: dict[str, dict[str, float]]) -> None:
    print(f"\n{title}")
    for name, errs in figures.items():
        print(f"  {name:28s} " + "  ".join(f"{k}={v:.4g}" for k, v in errs.items()))


# ---------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(("settings", "name"), [
    ({"kind": "kalman"}, "kind"),
    ({"measurement_std_m": 0.0}, "measurement_std_m"),
    ({"measurement_std_m": float("nan")}, "measurement_std_m"),
    ({"force_noise_n_sqrt_s": -1.0}, "force_noise_n_sqrt_s"),
    ({"gate_probability": 1.0}, "gate_probability"),
    ({"gate_chi2": -3.0}, "gate_chi2"),
    ({"degraded_timeout_s": 0.3}, "lost_timeout_s"),
    ({"history_s": "long"}, "history_s"),
    ({"force_noise_n_sqrt_s": 0.0, "external_force_walk_n_per_sqrt_s": 0.0}, "force_noise_n_sqrt_s"),
    ({"kind": "model_free", "accel_walk_m_per_s2_per_sqrt_s": 0.0}, "accel_walk_m_per_s2_per_sqrt_s"),
])
def test_bad_settings_are_refused_by_name(settings, name):
    with pytest.raises(EstimatorConfigError, match=name):
        EstimatorConfig(**settings)


def test_config_from_mapping_refuses_unknown_keys():
    assert EstimatorConfig.from_mapping({"kind": "model_free"}).kind == "model_free"
    with pytest.raises(EstimatorConfigError, match="measurement_sigma"):
        EstimatorConfig.from_mapping({"measurement_sigma": 1e-3})


def test_gate_threshold_is_the_chi2_quantile():
    config = EstimatorConfig(gate_probability=0.9973)
    assert config.gate_threshold(1) == pytest.approx(9.0, rel=1e-3)  # 3 sigma in one dimension
    assert EstimatorConfig(gate_chi2=25.0).gate_threshold(3) == 25.0


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"stiffness": None}, "stiffness"),
    ({"stiffness": LinearStiffness(K_SPRING, nb=3)}, "stiffness"),
    ({"m_b": -1.0}, "m_b"),
    ({"m_r": float("inf")}, "m_r"),
    ({"weight": [1.0, 2.0]}, "weight"),
    ({"nb": 4}, "nb"),
])
def test_bad_constructor_arguments_are_refused_by_name(kwargs, name):
    args = {"nb": 1, "m_b": M_B, "m_r": M_R, "weight": WEIGHT_1D, "stiffness": LinearStiffness(K_SPRING, nb=1)}
    args.update(kwargs)
    with pytest.raises(EstimatorInputError, match=name):
        BaseEstimator(EstimatorConfig(), **args)


# ---------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize(("kind", "dt"), [("model", 1e-3), ("model", 0.5), ("model_free", 0.2)])
def test_discretisation_matches_van_loan(kind, dt):
    k_matrix = np.array([[2260.0, 100.0, 0.0], [100.0, 2000.0, 50.0], [0.0, 50.0, 2500.0]])
    a, qc = _continuous_model(kind, EstimatorConfig(), k_matrix)
    n = a.shape[0]
    phi, qd, gamma = discretise(a, qc, dt, np.eye(n))
    phi_ref, qd_ref = _van_loan(a, qc, dt)
    augmented = np.zeros((2 * n, 2 * n))  # exp([[A, I], [0, 0]] dt) holds Gamma in its top right block
    augmented[:n, :n] = a
    augmented[:n, n:] = np.eye(n)
    gamma_ref = scipy.linalg.expm(augmented * dt)[:n, n:]
    _assert_matrix_close(phi, phi_ref, 1e-10)
    _assert_matrix_close(gamma, gamma_ref, 1e-10)
    _assert_matrix_close(qd, qd_ref, 1e-9)
    # Qd is a covariance
    assert np.allclose(qd, qd.T) and np.linalg.eigvalsh(qd).min() >= -1e-12 * np.abs(qd).max()


class _OpaqueLinearSpring(Stiffness):
    """A linear spring the estimator cannot recognise as linear: it runs its EKF on it."""

    def __init__(self, k_matrix: np.ndarray):
        self.k = k_matrix
        self.nb = k_matrix.shape[0]

    def potential(self, b):
        return 0.5 * float(b @ self.k @ b)

    def gradient(self, b):
        return self.k @ b

    def hessian(self, b):
        return self.k


_K3 = np.array([[2260.0, 100.0, 0.0], [100.0, 2000.0, 50.0], [0.0, 50.0, 2500.0]])


@pytest.mark.parametrize(("jump_model", "filter_name"), [
    ("imm", "IMMEstimator of 2 KalmanFilter"), ("adaptive", "KalmanFilter"), ("none", "KalmanFilter")])
def test_the_filter_name_says_which_filterpy_filters_run(jump_model, filter_name):
    # the node's diagnostics report it: under the IMM the single KalmanFilter only holds the mixture
    est = _estimator(jump_model=jump_model)
    assert est.filter_name == filter_name
    assert (est.filter_name.startswith("IMMEstimator")) == isinstance(est._jump, ImmJump)


@pytest.mark.parametrize(("kind", "nb", "spring", "filter_name"), [
    ("model", 1, LinearStiffness(K_SPRING, nb=1), "KalmanFilter"),
    ("model", 3, LinearStiffness(_K3, nb=3), "KalmanFilter"),
    ("model", 1, _OpaqueLinearSpring(np.array([[K_SPRING]])), "ExtendedKalmanFilter"),
    ("model_free", 1, None, "KalmanFilter"),
    ("model_free", 3, None, "KalmanFilter"),
], ids=["model-1d", "model-3d-coupled", "model-ekf", "model_free-1d", "model_free-3d"])
def test_steady_state_covariance_and_gain_match_the_dare(kind, nb, spring, filter_name):
    k_matrix = _K3 if nb == 3 else np.array([[K_SPRING]])
    weight = np.zeros(nb)
    weight[-1] = -M * G
    config = EstimatorConfig(kind=kind, jump_model="none")  # the one Kalman filter the DARE describes
    est = BaseEstimator(config, nb=nb, m_b=M_B, m_r=M_R, weight=weight, stiffness=spring)
    assert est.filter_name == filter_name
    ref = _steady_state(kind, config, k_matrix)
    rng = np.random.default_rng(5)
    b_rest = np.linalg.solve(k_matrix, weight) if kind == "model" else np.zeros(nb)
    steps = int(40 * ref.slowest_time_constant_s * CAMERA_RATE_HZ)  # Riccati converged to round-off
    for k in range(steps):
        assert est.add_measurement(k / CAMERA_RATE_HZ, b_rest + rng.normal(0, SIGMA_M, nb)) == "accepted"
    t_last = (steps - 1) / CAMERA_RATE_HZ
    post = est.estimate(t_last)
    cc, pp, ff = slice(0, nb), slice(nb, 2 * nb), slice(2 * nb, 3 * nb)
    p_scale = 1.0 if kind == "model" else M  # model-free carries c-dot, p = m c-dot
    _assert_matrix_close(post.cov_b, ref.posterior[cc, cc])
    _assert_matrix_close(post.cov_p, p_scale**2 * ref.posterior[pp, pp])
    if kind == "model":
        jac = np.hstack([-k_matrix, np.zeros((nb, nb)), np.zeros((nb, nb))])  # p-dot = F(b) = w - K b
        _assert_matrix_close(post.cov_p_dot, jac @ ref.posterior @ jac.T)
        _assert_matrix_close(post.cov_f_ext, ref.posterior[ff, ff])
    else:
        _assert_matrix_close(post.cov_p_dot, M**2 * ref.posterior[ff, ff])
    # the gain: one more measurement off the prediction by delta moves the state by K delta
    t_next = t_last + 1.0 / CAMERA_RATE_HZ
    prior = est.estimate(t_next)
    _assert_matrix_close(prior.cov_b, ref.prior[cc, cc])
    delta = np.linspace(0.5, 1.0, nb) * 1e-3
    assert est.add_measurement(t_next, prior.b + delta) == "accepted"
    after = est.estimate(t_next)
    np.testing.assert_allclose(after.b - prior.b, ref.gain[cc] @ delta, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(after.p - prior.p, p_scale * ref.gain[pp] @ delta, rtol=1e-6, atol=1e-10)


# ---------------------------------------------------------------------------- accuracy targets


def test_oscillation_at_the_natural_frequency_meets_the_targets():
    truth = OscillationTruth()
    figures = {}
    for kind in ("model", "model_free"):
        est = _estimator(kind)
        trace = _run(est, truth, t_end=3.0, seed=11)
        figures[kind] = _errors(trace, truth, _warm_up_s(kind, est.config))
        assert est.counters["accepted"] == 2999 and est.counters["gated"] == 0
    _report("oscillation 7 cm at sqrt(k/m), sigma 0.5 mm, 1 ms latency, 3 kHz queries (RMS errors)", figures)
    model, free = figures["model"], figures["model_free"]
    assert model["b_mm"] <= 0.25
    assert model["b_dot_mm_s"] <= 10.0
    # momentum and its derivatives, the quantities LVD/IVD/PA consume: p = m b-dot here,
    # p-dot = -k (b - b_d) and p-ddot = -k b-dot; bounds from the b and b-dot targets times m and k
    assert model["p_kg_m_s"] <= M * 10e-3
    assert model["p_dot_n"] <= K_SPRING * 0.25e-3 + 1.0
    assert model["p_ddot_n_s"] <= K_SPRING * 10e-3
    # the model-free filter: finite and better than the raw camera, not held to the targets
    assert all(math.isfinite(v) for v in free.values())
    assert free["b_mm"] < 1e3 * SIGMA_M
    assert free["b_dot_mm_s"] < 100.0
    assert model["b_dot_mm_s"] < free["b_dot_mm_s"]  # the spring model pays


def test_moving_arm_is_an_input_the_model_uses():
    """A moving arm (prescribed r(t)) shakes the base; the filter knows r from the joint states."""
    spring = LinearStiffness(K_SPRING, nb=1)
    b_d = spring.rest_point(WEIGHT_1D)
    arm = Arm(np.array([0.1]), amplitudes_m=np.array([[0.05], [0.02]]), frequencies_hz=np.array([1.5, 4.0]))
    truth = IvpTruth(spring, WEIGHT_1D, arm, b0=b_d - AMPLITUDE_M, t_end=3.0)
    figures = {}
    for name, kind, feed_arm in (("model", "model", True), ("model, arm not fed", "model", False),
                                 ("model_free", "model_free", True)):
        est = _estimator(kind)
        trace = _run(est, truth, t_end=3.0, seed=12, feed_arm=feed_arm)
        figures[name] = _errors(trace, truth, _warm_up_s(kind, est.config))
    _report("moving arm (5 cm at 1.5 Hz + 2 cm at 4 Hz), solve_ivp truth (RMS errors)", figures)
    assert figures["model"]["b_mm"] <= 0.25
    assert figures["model"]["b_dot_mm_s"] <= 10.0
    assert figures["model"]["p_dot_n"] <= 2.0
    # without r the model must explain the arm's reaction force by its external-force state
    assert figures["model, arm not fed"]["b_dot_mm_s"] > 1.5 * figures["model"]["b_dot_mm_s"]
    assert math.isfinite(figures["model_free"]["b_dot_mm_s"]) and figures["model_free"]["b_dot_mm_s"] < 100.0


def test_one_axis_filters_invert_the_innovation_without_lapack_and_agree_with_it():
    """The 1 x 1 inverse hook is what the DARE test above exercises for one axis; it must equal LAPACK's."""
    s = np.array([[3.7e-6]])
    np.testing.assert_allclose(inverse_1x1(s), np.linalg.inv(s), rtol=1e-15)
    assert _estimator(nb=1)._kf.inv is inverse_1x1
    assert _estimator(nb=3, weight=np.zeros(3))._kf.inv is not inverse_1x1  # a 3 x 3 innovation needs LAPACK


def test_cubic_spring_uses_the_ekf():
    """A hardening spring (k = 2260 N/m, c = 100 /m^2) released 7 cm below its rest point."""
    spring = CubicStiffness(K_SPRING, 100.0, nb=1)
    b_d = spring.rest_point(WEIGHT_1D)
    truth = IvpTruth(spring, WEIGHT_1D, Arm(np.array([0.1])), b0=b_d - AMPLITUDE_M, t_end=3.0)
    linearised = LinearStiffness(spring.hessian(b_d), nb=1)  # the spring's tangent at rest
    figures = {}
    for name, kind, model_spring in (("model (EKF)", "model", spring),
                                     ("model, linearised spring", "model", linearised),
                                     ("model_free", "model_free", None)):
        est = _estimator(kind, stiffness=model_spring)
        if name == "model (EKF)":
            # the IMM (the default) steps both models with the spring relinearised, as the EKF does
            assert est.filter_name == "IMMEstimator of 2 KalmanFilter (EKF prediction)"
            assert _estimator(kind, stiffness=model_spring, jump_model="none").filter_name == "ExtendedKalmanFilter"
        if model_spring is linearised:
            # its own weight balance sits at the true rest point: same b_d, wrong curvature
            est = BaseEstimator(est.config, nb=1, m_b=M_B, m_r=M_R,
                                weight=WEIGHT_1D - spring.gradient(b_d) + linearised.gradient(b_d),
                                stiffness=linearised)
        trace = _run(est, truth, t_end=3.0, seed=13)
        figures[name] = _errors(trace, truth, _warm_up_s(kind, est.config))
    _report("cubic spring released from b_d - 7 cm, solve_ivp truth (RMS errors)", figures)
    ekf = figures["model (EKF)"]
    assert ekf["b_mm"] <= 0.25
    assert ekf["b_dot_mm_s"] <= 10.0
    assert ekf["p_ddot_n_s"] < figures["model, linearised spring"]["p_ddot_n_s"]
    assert ekf["b_dot_mm_s"] < figures["model, linearised spring"]["b_dot_mm_s"]


def test_external_force_state_absorbs_an_unmodelled_push():
    """A 10 N push on the base from t = 1 s (friction, a hand): f_ext learns it, p-dot stays the model F(b)."""
    spring = LinearStiffness(K_SPRING, nb=1)
    b_d = spring.rest_point(WEIGHT_1D)
    truth = IvpTruth(spring, WEIGHT_1D, Arm(np.array([0.1])), b0=b_d - AMPLITUDE_M, t_end=3.0,
                     push_n=np.array([10.0]), push_start_s=1.0)
    est = _estimator("model")
    trace = _run(est, truth, t_end=3.0, seed=14)
    settled = trace.t >= 2.0
    assert np.abs(trace.f_ext[settled, 0].mean() - 10.0) < 1.0
    errors = _errors(trace, truth, 1.5)
    _report("10 N push from t = 1 s (RMS errors from 1.5 s)", {"model": errors})
    assert errors["b_mm"] <= 0.25 and errors["b_dot_mm_s"] <= 10.0
    # p-dot is the model force F(b) (8c) at the estimate: the true total force minus the push ...
    sel = trace.t >= 1.5
    push = np.where(trace.t[sel] >= 1.0, 10.0, 0.0)[:, None]
    model_force = truth.p_dot(trace.t[sel]) - push
    assert np.sqrt(np.mean((trace.p_dot[sel] - model_force) ** 2)) < 2.0
    # ... and p-dot + f_ext the total force the momentum really follows
    total = trace.p_dot[sel] + trace.f_ext[sel]
    assert np.sqrt(np.mean((total - truth.p_dot(trace.t[sel])) ** 2)) < 2.0


def test_three_dof_base_with_coupled_spring():
    weight = np.array([0.0, 0.0, -M * G])
    spring = LinearStiffness(_K3, nb=3)
    b_d = spring.rest_point(weight)
    arm = Arm(np.array([0.05, 0.0, 0.1]), amplitudes_m=np.array([[0.03, 0.0, 0.01], [0.0, 0.02, 0.02]]),
              frequencies_hz=np.array([1.0, 2.5]))
    truth = IvpTruth(spring, weight, arm, b0=b_d + np.array([0.02, -0.03, -0.05]), t_end=2.0)
    est = _estimator("model", stiffness=spring, nb=3, weight=weight)
    trace = _run(est, truth, t_end=2.0, seed=15)
    errors = _errors(trace, truth, _warm_up_s("model", est.config))
    errors.update(update_us=1e6 * float(np.median(trace.update_s)), query_us=1e6 * float(np.median(trace.query_s)))
    _report("3-DoF base, coupled K, moving arm (RMS of the error norm)", {"model": errors})
    assert errors["b_mm"] <= 0.25 * math.sqrt(3)
    assert errors["b_dot_mm_s"] <= 10.0 * math.sqrt(3)


# ---------------------------------------------------------------------------- dropout, outliers, order


def test_marker_dropout_of_200_ms():
    truth = OscillationTruth()
    gap_start, gap_end = 1.5, 1.7  # capture stamps of the first missing and the first returning sample
    dropped = range(int(gap_start * CAMERA_RATE_HZ), int(gap_end * CAMERA_RATE_HZ))
    figures = {}
    for kind in ("model", "model_free"):
        trace = _run(_estimator(kind), truth, t_end=2.5, seed=21, dropped=dropped)
        window = (trace.t >= gap_start) & (trace.t <= gap_end + 0.05)
        t = trace.t[window]
        sigma = np.sqrt(trace.var_b[window, 0])
        ratio = np.abs(trace.b[window, 0] - truth.b(t)[:, 0]) / sigma
        health = np.array(trace.health)
        degraded = trace.t[(health != "ok") & (trace.t >= gap_start)]
        ok_again = trace.t[(health == "ok") & (trace.t >= gap_end)]
        figures[kind] = {"max_error_over_sigma": float(ratio.max()),
                         "max_error_mm": 1e3 * float(np.abs(trace.b[window, 0] - truth.b(t)[:, 0]).max()),
                         "sigma_at_gap_end_mm": 1e3 * float(sigma[t <= gap_end].max()),
                         "degraded_after_s": float(degraded[0] - gap_start),
                         "ok_after_s": float(ok_again[0] - gap_end)}
        if kind == "model":
            assert ratio.max() <= 3.0
            assert np.all(health[(trace.t > 0.1) & (trace.t < gap_start)] == "ok")
            assert degraded[0] - gap_start <= 0.020
            assert "lost" not in set(health[window])
            assert set(health[(trace.t > gap_start + 0.020) & (trace.t < gap_end)]) == {"degraded"}
            assert ok_again[0] - gap_end <= 0.020
            assert np.all(health[trace.t >= ok_again[0]] == "ok")
    _report("200 ms marker dropout during the oscillation", figures)


def test_a_5_cm_outlier_is_gated():
    truth = OscillationTruth()
    outlier_k = 1200
    clean = _run(_estimator(), truth, t_end=1.6, seed=31)
    est = _estimator()
    dirty = _run(est, truth, t_end=1.6, seed=31, corrupt={outlier_k: np.array([0.05])})
    assert dirty.outcomes[outlier_k / CAMERA_RATE_HZ] == "gated"
    delivered = len(dirty.outcomes)  # the last capture arrives after the last query
    assert est.counters["gated"] == 1 and est.counters["accepted"] == delivered - 1
    moved = np.abs(dirty.b - clean.b).max()
    print(f"\n5 cm outlier: largest change of the estimate {1e3 * moved:.4f} mm")
    assert moved < 0.5e-3


def test_out_of_order_and_late_measurements_are_used_at_their_own_time():
    truth = OscillationTruth()
    in_order = _run(_estimator(), truth, t_end=1.5, seed=41)
    # pairs swapped in arrival, and some 30 ms late (where the base moves ~20 mm): applied as
    # current they would be gated or pull the estimate; used at their stamp they change nothing
    delays = {k: 2.5e-3 for k in range(500, 1400, 7)}
    delays.update({k: 30e-3 for k in range(503, 1400, 50)})
    est = _estimator()
    shuffled = _run(est, truth, t_end=1.5, seed=41, arrival_delay=delays)
    assert set(shuffled.outcomes.values()) == {"accepted"}
    # every measurement that arrived after one with a later stamp had to be re-filtered
    arrival_order = sorted(shuffled.outcomes, key=lambda stamp: (stamp + delays.get(round(stamp * 1e3), 1e-3),
                                                                 stamp))
    out_of_order = sum(stamp < max(arrival_order[:i], default=-1.0) for i, stamp in enumerate(arrival_order))
    assert out_of_order > 100
    assert est.counters["refiltered"] == out_of_order
    settled = shuffled.t >= 1.45  # after the last late one arrived
    np.testing.assert_allclose(shuffled.b[settled], in_order.b[settled], rtol=0, atol=1e-12)
    np.testing.assert_allclose(shuffled.b_dot[settled], in_order.b_dot[settled], rtol=0, atol=1e-10)
    np.testing.assert_allclose(shuffled.var_b[settled], in_order.var_b[settled], rtol=1e-9)
    # older than history_s: dropped, counted, and nothing changes
    t_now = shuffled.t[-1]
    before = est.estimate(t_now)
    assert est.add_measurement(t_now - 0.2, truth.b(np.array([t_now - 0.2]))[0], now_s=t_now) == "late_dropped"
    assert est.counters["late_dropped"] == 1
    # a stamp already used: not applied twice
    used = (int(t_now * CAMERA_RATE_HZ) - 10) / CAMERA_RATE_HZ
    assert est.add_measurement(used, truth.b(np.array([used]))[0], now_s=t_now) == "duplicate"
    assert est.counters["duplicate"] == 1
    _assert_same_estimate(est.estimate(t_now), before)


def test_a_late_measurement_inside_a_predicted_gap_is_used_at_its_own_time():
    """Queries during a gap commit predictions; a measurement from inside the gap arriving late
    rewinds to the stored state before its stamp, exactly as if it had arrived on time."""
    truth = OscillationTruth()
    gap = range(1000, 1050)  # 50 ms without camera: predictions are committed from ~1.01 s
    dropped = [k for k in gap if k != 1020]
    on_time = _run(_estimator(), truth, t_end=1.3, seed=42, dropped=dropped)
    est = _estimator()
    late = _run(est, truth, t_end=1.3, seed=42, dropped=dropped, arrival_delay={1020: 0.045})
    assert late.outcomes[1.02] == "accepted" and est.counters["refiltered"] == 1
    after = late.t >= 1.066
    np.testing.assert_allclose(late.b[after], on_time.b[after], rtol=0, atol=1e-9)
    np.testing.assert_allclose(late.b_dot[after], on_time.b_dot[after], rtol=0, atol=1e-7)
    np.testing.assert_allclose(late.var_b[after], on_time.var_b[after], rtol=1e-6)
    # and it mattered: without it the estimate differs by far more than the tolerance above
    without = _run(_estimator(), truth, t_end=1.3, seed=42, dropped=list(gap))
    assert np.abs(without.b_dot[after] - late.b_dot[after]).max() > 100 * 1e-7


def test_a_camera_that_keeps_disagreeing_reinitialises_the_filter():
    """A single outlier is gated; a lasting jump (marker moved, or the filter wrong) is followed
    after reinit_after_gated_s of gated measurements."""
    truth = OscillationTruth()
    jump = {k: np.array([0.05]) for k in range(1000, 1500)}
    est = _estimator()
    trace = _run(est, truth, t_end=1.5, seed=43, corrupt=jump)
    gated = sorted(stamp for stamp, outcome in trace.outcomes.items() if outcome == "gated")
    assert gated[0] == 1.0 and gated[-1] < 1.0 + est.config.reinit_after_gated_s
    assert est.counters["reinitialised"] == 1
    follows = trace.t >= 1.2
    assert np.abs(trace.b[follows] - truth.b(trace.t[follows]) - 0.05).max() < 1e-3
    assert np.array(trace.health)[follows].tolist() == ["ok"] * int(follows.sum())


def test_a_query_behind_the_filter_returns_the_filter_state():
    est = _estimator()
    for k in range(20):
        est.add_measurement(k / CAMERA_RATE_HZ, [-0.08])
    behind = est.estimate(0.0185)
    assert behind.t_s == est.filter_time_s == 0.019
    _assert_same_estimate(behind, est.estimate(0.019))


def _assert_same_estimate(a, b):
    for name in ("t_s", "b", "b_dot", "p", "p_dot", "p_ddot", "cov_b", "cov_b_dot", "cov_p", "cov_p_dot",
                 "cov_p_ddot", "health", "f_ext"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("kind", ["model", "model_free"])
def test_bad_inputs_change_nothing_and_are_counted(kind):
    truth = OscillationTruth()
    est = _estimator(kind)
    _run(est, truth, t_end=0.3, seed=51)
    t_now = 0.3
    before = est.estimate(t_now)
    history = est._history.count
    counters = dict(est.counters)
    bad = [
        ((0.2995, [np.nan]), "non_finite"),
        ((0.2995, [np.inf]), "non_finite"),
        ((np.nan, [-0.08]), "non_finite"),
        ((0.2995, [-0.08], np.nan), "non_finite"),
        ((0.2995, [-0.08, 0.0]), "bad_shape"),
        ((0.2995, [[-0.08]]), "bad_shape"),
        ((0.2995, "marker"), "bad_shape"),
        ((t_now + 0.1, [-0.08], t_now), "future"),
        ((t_now + 0.1, [-0.08]), "future"),  # no now_s: judged against the latest query time
    ]
    for args, outcome in bad:
        assert est.add_measurement(*args) == outcome
    assert est.set_arm_com(t_now, [np.nan], [0.0]) == "non_finite"
    assert est.set_arm_com(t_now, [0.1, 0.1], [0.0]) == "bad_shape"
    assert est.set_arm_com(0.1, [0.2], [0.0]) == "out_of_order"
    expected = dict(counters, non_finite=4, bad_shape=3, future=2, arm_non_finite=1, arm_bad_shape=1,
                    arm_out_of_order=1)
    assert est.counters == expected
    assert est._history.count == history
    _assert_same_estimate(est.estimate(t_now), before)


def test_lost_after_the_timeout_with_growing_covariance_then_reacquired():
    truth = OscillationTruth()
    est = _estimator()
    trace = _run(est, truth, t_end=1.0, seed=61)
    assert trace.health[-1] == "ok"
    last = est.last_accepted_s
    queries = trace.t[-1] + np.arange(1, int(2.0 * QUERY_RATE_HZ)) / QUERY_RATE_HZ  # 2 s without camera
    estimates = [est.estimate(t) for t in queries]
    health = np.array([e.health for e in estimates])
    var_b = np.array([e.cov_b[0, 0] for e in estimates])
    first_lost = queries[health == "lost"][0]
    assert est.config.lost_timeout_s < first_lost - last <= est.config.lost_timeout_s + 1.0 / QUERY_RATE_HZ
    assert np.all(health[queries >= first_lost] == "lost")
    assert set(health[(queries - last > est.config.degraded_timeout_s) & (queries < first_lost)]) == {"degraded"}
    # predicting only: the uncertainty never drops below where it started and keeps growing
    assert var_b.min() >= var_b[0] * (1 - 1e-9)
    assert var_b[-1] > 100 * var_b[0]
    window = int(0.5 * QUERY_RATE_HZ)
    assert np.all(np.diff([var_b[i:i + window].max() for i in range(0, var_b.size - window, window)]) > 0)
    # still a 3-sigma-honest prediction of the (exactly modelled) oscillation
    errors = np.abs(np.array([e.b[0] for e in estimates]) - truth.b(queries)[:, 0])
    assert np.all(errors <= 3 * np.sqrt(var_b))
    # the camera comes back: the first measurement re-initialises the filter
    t_back = queries[-1] + 1e-3
    assert est.add_measurement(t_back, truth.b(np.array([t_back]))[0], now_s=t_back) == "accepted"
    assert est.counters["reinitialised"] == 1
    assert est.health(t_back) == "ok"


@pytest.mark.parametrize("kind", ["model", "model_free"])
def test_uninitialised_until_the_first_measurement(kind):
    est = _estimator(kind)
    first = est.estimate(0.0)
    assert first.health == "uninitialised"
    assert np.all(np.isinf(np.diag(first.cov_b)))
    assert est.add_measurement(0.0, [-0.08]) == "accepted"
    assert est.health(0.001) == "ok"
    second = est.estimate(0.001)
    assert np.all(np.isfinite(second.cov_b)) and second.b[0] == pytest.approx(-0.08, abs=1e-6)
    est.reset()
    assert est.estimate(0.002).health == "uninitialised" and est.counters["accepted"] == 0


def test_model_free_p_ddot_needs_a_spring():
    truth = OscillationTruth()
    without = _estimator("model_free")
    trace = _run(without, truth, t_end=0.5, seed=71)
    assert np.all(trace.p_ddot == 0.0) and np.isinf(without.estimate(0.5).cov_p_ddot[0, 0])
    with_spring = _estimator("model_free", stiffness=LinearStiffness(K_SPRING, nb=1))
    trace = _run(with_spring, truth, t_end=0.5, seed=71)
    np.testing.assert_allclose(trace.p_ddot, -K_SPRING * trace.b_dot, rtol=1e-12)


def test_update_and_query_cost(monkeypatch):
    """The estimator shares 2 cores with a 3 kHz controller: an update and a query must stay cheap.

    Counted, not timed (a unit test must not depend on how busy the machine is): the costly steps per
    call -- matrix exponentials (discretisations), filterpy predicts and updates, re-filtering of the
    history -- for 1 s of camera at 1 kHz and queries at 3 kHz. Each call does at most one predict and
    a marker one update; the linear filters discretise each distinct step length once (a handful in
    all, however long the run); the EKF at most once per predict (its Jacobian moves with b).
    """
    calls: dict[str, int] = {}

    def counted(owner, name: str, key: str) -> None:
        original = getattr(owner, name)

        def wrapper(*args, **kwargs):
            calls[key] = calls.get(key, 0) + 1
            return original(*args, **kwargs)
        monkeypatch.setattr(owner, name, wrapper)

    counted(estimation, "expm", "expm")
    counted(estimation, "kalman_predict", "predict")
    counted(KalmanFilter, "predict", "predict")
    counted(ExtendedKalmanFilter, "predict", "predict")
    counted(KalmanFilter, "update", "update")
    counted(ExtendedKalmanFilter, "update", "update")
    truth = OscillationTruth()
    cost = {}
    for kind, spring in (("model", None), ("model_free", None), ("model", CubicStiffness(K_SPRING, 100.0, nb=1))):
        calls.clear()
        estimator = _estimator(kind, stiffness=spring)
        trace = _run(estimator, truth, t_end=1.0, seed=81)
        name = kind if spring is None else "model (EKF)"
        updates, queries = len(trace.update_s), len(trace.query_s)
        cost[name] = {**calls, "updates": updates, "queries": queries,
                      "refiltered": estimator.counters["refiltered"]}
        assert updates >= 990 and queries == 3000, cost[name]  # the run did what it says
        # the IMM (the default jump model) predicts and updates each of its models once per marker
        models = estimator.model_count
        assert calls.get("update", 0) <= models * updates, cost[name]
        assert calls.get("predict", 0) <= models * updates + queries, cost[name]
        assert estimator.counters["refiltered"] == 0, cost[name]  # the markers arrive in order
        most_expm = updates + queries if name == "model (EKF)" else 10
        assert calls.get("expm", 0) <= most_expm, cost[name]
    _report("costly steps in 1 s (1 kHz camera, 3 kHz queries)", cost)


# ---------------------------------------------------------------------------- compiled path against the reference

_ESTIMATE_FIELDS = ("b", "b_dot", "p", "p_dot", "p_ddot", "cov_b", "cov_b_dot", "cov_p", "cov_p_dot", "cov_p_ddot",
                    "f_ext", "cov_f_ext")


def _replay_all(estimator: BaseEstimator, truth, t_end: float, *, seed: int, dropped=(), corrupt=None,
                arrival_delay=None) -> tuple[list, list, dict]:
    """Every estimate (all fields) and outcome of _run's camera and queries, for comparing two estimators."""
    estimates, outcomes = [], []

    class Recording:
        """Passes every call on to the estimator and keeps what it returns."""

        nb = estimator.nb

        def set_arm_com(self, *args):
            return estimator.set_arm_com(*args)

        def add_measurement(self, *args, **kwargs):
            outcomes.append(estimator.add_measurement(*args, **kwargs))
            return outcomes[-1]

        def estimate(self, t):
            estimates.append(estimator.estimate(t))
            return estimates[-1]

    _run(Recording(), truth, t_end, seed=seed, dropped=dropped, corrupt=corrupt, arrival_delay=arrival_delay)
    return estimates, outcomes, dict(estimator.counters)


@pytest.mark.parametrize(("nb", "jump_model", "imm_backend", "cubic"), [
    (1, "imm", "filterpy", False), (1, "adaptive", "filterpy", False), (1, "none", "filterpy", False),
    (3, "imm", "filterpy", False), (1, "imm", "compiled", False), (3, "imm", "compiled", False),
    (1, "imm", "compiled", True)], ids=["imm-1d", "adaptive-1d", "none-1d", "imm-3d", "compiled-imm-1d",
                                        "compiled-imm-3d", "compiled-imm-ekf-1d"])
def test_the_compiled_path_gives_the_reference_numbers(nb, jump_model, imm_backend, cubic):
    """The numba kernels around filterpy (linear spring model), and the compiled IMM (imm_backend: compiled, also
    over the EKF's prediction of a cubic spring), against the numpy path and filterpy's IMMEstimator they
    replace, on a moving arm with outliers, a lasting jump (re-initialisation), a gap long enough to lose the
    estimate, and late and out-of-order markers: the same outcomes and counters, every output equal to
    round-off."""
    if nb == 1:
        spring = CubicStiffness(K_SPRING, 2e4, nb=1) if cubic else LinearStiffness(K_SPRING, nb=1)
        weight = WEIGHT_1D
        arm = Arm(np.array([0.1]), amplitudes_m=np.array([[0.05], [0.02]]), frequencies_hz=np.array([1.5, 4.0]))
        offset = np.array([-AMPLITUDE_M])
    else:
        weight = np.array([0.0, 0.0, -M * G])
        spring = LinearStiffness(_K3, nb=3)
        arm = Arm(np.array([0.05, 0.0, 0.1]), amplitudes_m=np.array([[0.03, 0.0, 0.01], [0.0, 0.02, 0.02]]),
                  frequencies_hz=np.array([1.0, 2.5]))
        offset = np.array([0.02, -0.03, -0.05])
    truth = IvpTruth(spring, weight, arm, b0=spring.rest_point(weight) + offset, t_end=2.0)
    corrupt = {k: np.full(nb, 0.05) for k in (300, 301, 700)}
    corrupt.update({k: np.full(nb, 0.03) for k in range(1600, 1700)})  # gated, then followed
    delays = {k: 2.5e-3 for k in range(100, 600, 9)}
    delays.update({k: 20e-3 for k in range(110, 600, 40)})
    dropped = range(900, 1300)  # 400 ms without markers: degraded, lost, re-initialised
    runs = {}
    for compiled in (True, False):
        config = EstimatorConfig(jump_model=jump_model, imm_backend=imm_backend if compiled else "filterpy")
        est = BaseEstimator(config, nb=nb, m_b=M_B, m_r=M_R, weight=weight, stiffness=spring, compiled=compiled)
        assert est.compiled is (compiled and not cubic)
        assert isinstance(est._jump, CompiledImmJump) is (compiled and imm_backend == "compiled")
        runs[compiled] = _replay_all(est, truth, 2.0, seed=91, dropped=dropped, corrupt=corrupt,
                                     arrival_delay=delays)
    (fast, fast_outcomes, fast_counters), (ref, ref_outcomes, ref_counters) = runs[True], runs[False]
    assert fast_outcomes == ref_outcomes and fast_counters == ref_counters
    assert {"accepted", "gated"} <= set(ref_outcomes)
    assert ref_counters["reinitialised"] >= 2 and ref_counters["refiltered"] > 10
    assert [e.health for e in fast] == [e.health for e in ref]
    assert {"ok", "degraded", "lost"} <= {e.health for e in ref}
    np.testing.assert_array_equal([e.t_s for e in fast], [e.t_s for e in ref])
    # before the first marker both return the same shared "unknown" estimate (infinite variances, no f_ext)
    known = [i for i, e in enumerate(ref) if e.health != "uninitialised"]
    assert len(known) > 0.9 * len(ref)
    for name in _ESTIMATE_FIELDS:
        got = np.array([getattr(fast[i], name) for i in known])
        want = np.array([getattr(ref[i], name) for i in known])
        assert got.shape == want.shape, name
        # round-off: relative, and near zero relative to the field's scale (off-diagonal covariances cross zero)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13 * np.abs(want).max(), err_msg=name)


def test_the_compiled_path_covers_the_linear_spring_model_only():
    """The EKF (nonlinear spring) and the model-free filter take the numpy path; so does compiled=False."""
    assert _estimator().compiled
    assert not _estimator(stiffness=CubicStiffness(K_SPRING, 100.0, nb=1)).compiled
    assert not _estimator("model_free").compiled
    assert not BaseEstimator(EstimatorConfig(), nb=1, m_b=M_B, m_r=M_R, weight=WEIGHT_1D,
                             stiffness=LinearStiffness(K_SPRING, nb=1), compiled=False).compiled
