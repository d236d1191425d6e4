# SPDX-License-Identifier: BSD-3-Clause
"""The compiled IMM (core.estimation_imm) against filterpy's IMMEstimator (core.estimation_jumps.ImmJump).

Each case starts both from the same random state (two models with their own means and positive-definite
covariances, random mode probabilities), then makes the same steps: a predict over a random step with a
random stable Phi, process noises and input, the gate's distance of a marker near the prediction or far
from it (an outlier), an update, and a pack/unpack round trip. Every number must agree to round-off
(1e-10 relative); the filterpy objects are the reference. Whole estimator runs with either backend are
compared in test_estimation.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from flexbase_control.core.estimation import BaseEstimator, EstimatorConfig, EstimatorConfigError
from flexbase_control.core.estimation_imm import CompiledImmJump
from flexbase_control.core.estimation_jumps import ImmJump
from flexbase_control.core.stiffness import LinearStiffness

CASES_PER_AXIS_COUNT = {1: 10_000, 3: 1_000}
RTOL = 1e-10


def _spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """A random symmetric positive-definite matrix with eigenvalues over four decades."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return scale * (q * 10.0 ** rng.uniform(-2.0, 2.0, size=n)) @ q.T


def _pair(nb: int, rng: np.random.Generator) -> tuple[ImmJump, CompiledImmJump]:
    n = 3 * nb
    h = np.hstack([np.eye(nb), np.zeros((nb, n - nb))])
    r = _spd(rng, nb, 1e-6)
    settings = (n, nb, h, r, rng.uniform(0.1, 10.0), rng.uniform(50.0, 2000.0), rng.uniform(1e-3, 10.0),
                rng.uniform(0.01, 1.0))
    return ImmJump(*settings), CompiledImmJump(*settings)


def _close(got, want, what: str) -> None:
    want = np.asarray(want)
    # relative, and near zero relative to the quantity's scale (covariances have off-diagonal zeros)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL * 1e-3 * max(np.abs(want).max(), 1e-300),
                               err_msg=what)


def _same_state(ref: ImmJump, fast: CompiledImmJump, what: str) -> None:
    _close(fast.x, ref.x, f"{what}: mixture mean")
    _close(fast.P, ref.P, f"{what}: mixture covariance")
    _close(fast.mu, ref.imm.mu, f"{what}: mode probabilities")
    for k, kf in enumerate(ref.filters):
        _close(fast.xs[k], kf.x, f"{what}: mean of model {k}")
        _close(fast.covs[k], kf.P, f"{what}: covariance of model {k}")
    assert fast.jump_probability == pytest.approx(ref.jump_probability, rel=RTOL, abs=1e-300)


@pytest.mark.parametrize("nb", [1, 3])
def test_random_steps_give_filterpys_numbers(nb):
    rng = np.random.default_rng(20261222 + nb)
    n = 3 * nb
    outliers = 0
    for case in range(CASES_PER_AXIS_COUNT[nb]):
        ref, fast = _pair(nb, rng)
        x = rng.normal(scale=[0.05] * nb + [2.0] * nb + [50.0] * nb)
        cov = _spd(rng, n, 1e-3)
        for imm in (ref, fast):
            imm.start(x, cov)
        # different models and probabilities, as after a jump: restored through each one's packed state
        mu = rng.dirichlet([1.0, 1.0])
        x_jump = x + rng.normal(scale=0.01, size=n)
        cov_jump = _spd(rng, n, 1e-3)
        ref.unpack(np.concatenate((mu, x, cov.ravel(), x_jump, cov_jump.ravel())))
        fast.unpack(np.concatenate((mu, x, x_jump, cov.ravel(), cov_jump.ravel())))
        _same_state(ref, fast, f"case {case}, restored")
        dt = rng.uniform(2e-4, 5e-3)
        a = rng.normal(size=(n, n))
        a -= (np.abs(np.linalg.eigvals(a)).max() + 0.5) * np.eye(n)  # stable continuous dynamics
        phi = scipy.linalg.expm(a * dt)
        qd, qd_unit = _spd(rng, n, 1e-6), _spd(rng, n, 1e-8)
        with_input = case % 4 != 0
        gamma_b, u = (rng.normal(size=(n, nb)) * dt, rng.normal(size=nb)) if with_input else (0.0, 0.0)
        for imm in (ref, fast):
            imm.predict(phi, qd, qd_unit, gamma_b, u, dt)
        _same_state(ref, fast, f"case {case}, predicted")
        spread = np.sqrt(np.diag(ref.P)[:nb])
        far = case % 10 == 0
        z = ref.x[:nb] + spread * rng.normal(size=nb) * (30.0 if far else 1.0)
        d2 = ref.mahalanobis2(z)
        assert fast.mahalanobis2(z) == pytest.approx(d2, rel=RTOL), f"case {case}: gate distance"
        outliers += d2 > 100.0
        for imm in (ref, fast):
            imm.update(z)
        _same_state(ref, fast, f"case {case}, updated")
    assert outliers > 0.05 * CASES_PER_AXIS_COUNT[nb]  # the far markers drive the mode probabilities hard


def test_the_estimator_runs_the_backend_it_is_given():
    def estimator(backend: str) -> BaseEstimator:
        return BaseEstimator(EstimatorConfig(imm_backend=backend), nb=1, m_b=60.0, m_r=20.0,
                             weight=np.array([-80.0 * 9.81]), stiffness=LinearStiffness(2260.0, nb=1))

    assert isinstance(estimator("filterpy")._jump, ImmJump)
    assert estimator("filterpy").filter_name == "IMMEstimator of 2 KalmanFilter"
    assert isinstance(estimator("compiled")._jump, CompiledImmJump)
    assert estimator("compiled").filter_name == "compiled IMM of 2 KalmanFilter"
    assert estimator("compiled").model_count == 2
    with pytest.raises(EstimatorConfigError, match="imm_backend"):
        EstimatorConfig(imm_backend="numba")


def test_the_compiled_imm_needs_the_position_measurement():
    h = np.array([[0.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match="H = \\[I 0\\]"):
        CompiledImmJump(3, 1, h, np.eye(1), 1.0, 2.0, 1.0, 0.1)
