# SPDX-License-Identifier: BSD-3-Clause
"""Compiled (numba) per-marker arithmetic around the Kalman filter of :mod:`flexbase_control.core.estimation`.

The filter step itself -- predict to the marker's stamp and the measurement update -- stays
filterpy's (``filterpy.kalman.predict`` and ``KalmanFilter.update``). What these kernels do is
what surrounds it for the linear spring model, which on a 3 x 3 state is dozens of numpy calls
of about a microsecond each: interpolating the arm's CoM input, the step's known input, the
latency-compensating prediction of a copy of the state to the query time, and the momentum
outputs with their covariances. Each kernel writes into an array the caller gives it (numba
returns a tuple of arrays only at several microseconds). The plain numpy path in
``estimation`` is the reference; ``test_estimation.py`` checks that both give the same numbers
to round-off on a trajectory with a moving arm, outliers, gaps and late markers.

No ROS here, and no state: the estimator owns every array.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flexbase_control.core.kernels import matmul, matmul_bt, matvec

#: rows of the output block of :func:`query_linear_spring`: six vectors (nb,), then six (nb, nb) covariances
OUT_B, OUT_B_DOT, OUT_P, OUT_P_DOT, OUT_P_DDOT, OUT_F_EXT = range(6)
OUT_VECTORS = 6
#: covariance blocks after the vectors, in this order: cov_b, cov_b_dot, cov_p, cov_p_dot, cov_p_ddot, cov_f_ext
OUT_COVARIANCES = 6


def output_rows(nb: int) -> int:
    """Rows of the (rows, nb) output block of :func:`query_linear_spring`."""
    return OUT_VECTORS + OUT_COVARIANCES * nb


@njit(cache=True, nogil=True)
def _arm_at(arm_t, arm_rows, count, t, nb, r, r_dot):  # pragma: no cover - compiled
    """(r, r-dot) at t into r, r_dot, exactly as ``_ArmComBuffer.at``: linear between samples, first-order
    extrapolation past the last, the first sample before it, zero without samples."""
    if count == 0:
        for i in range(nb):
            r[i] = 0.0
            r_dot[i] = 0.0
        return
    last_t = arm_t[count - 1]
    if t >= last_t:
        for i in range(nb):
            rd = arm_rows[count - 1, nb + i]
            r[i] = arm_rows[count - 1, i] + rd * (t - last_t)
            r_dot[i] = rd
        return
    if t <= arm_t[0]:
        for i in range(nb):
            r[i] = arm_rows[0, i]
            r_dot[i] = arm_rows[0, nb + i]
        return
    # the first sample later than t (searchsorted side="right"); the recent end is the usual case
    if t >= arm_t[count - 2]:
        j = count - 1
    else:
        lo, hi = 0, count - 1
        while lo < hi:
            mid = (lo + hi) // 2
            if arm_t[mid] <= t:
                lo = mid + 1
            else:
                hi = mid
        j = lo
    t0 = arm_t[j - 1]
    frac = (t - t0) / (arm_t[j] - t0)
    for i in range(nb):
        before = arm_rows[j - 1, i]
        r[i] = before + frac * (arm_rows[j, i] - before)
        before = arm_rows[j - 1, nb + i]
        r_dot[i] = before + frac * (arm_rows[j, nb + i] - before)


@njit(cache=True, nogil=True)
def _linear_input(x, r, nb, weight, k, mu, u):  # pragma: no cover - compiled
    """u = w - K (c - mu r) + K c into u: the known input of the linear spring model, in the reference's order
    (``_SpringMomentumModel.affine_input``)."""
    for i in range(nb):
        spring = 0.0
        kc = 0.0
        for j in range(nb):
            spring += k[i, j] * (x[j] - mu * r[j])
            kc += k[i, j] * x[j]
        u[i] = (weight[i] - spring) + kc


@njit(cache=True, nogil=True)
def measurement_inputs(arm_t, arm_rows, count, stamp, t_mid, z, x, weight, k, mu, out):  # pragma: no cover
    """For a marker z at ``stamp``: out[0] = z + mu r(stamp) (the measured total CoM), out[1] = r-dot(stamp),
    out[2] = the known input u of the step to it, evaluated with r at ``t_mid`` and the filter state x."""
    nb = z.shape[0]
    r = np.empty(nb)
    _arm_at(arm_t, arm_rows, count, stamp, nb, r, out[1])
    for i in range(nb):
        out[0, i] = z[i] + mu * r[i]
    _arm_at(arm_t, arm_rows, count, t_mid, nb, r, out[2])  # out[2] is scratch for r-dot here
    _linear_input(x, r, nb, weight, k, mu, out[2])


@njit(cache=True, nogil=True)
def query_linear_spring(x, cov, phi, qd, gamma_b, step, arm_t, arm_rows, count, t_mid, t_eval,
                        weight, k, m, m_r, out):  # pragma: no cover - compiled
    """The outputs of the linear spring model at t_eval into out (see ``output_rows``).

    With ``step`` the state (x, cov) at the filter's time is first predicted over one step
    (Phi, Qd, Gamma B; the known input with r at ``t_mid``), as filterpy's ``predict`` does:
    x' = Phi x + Gamma B u, P' = Phi P Phi^T + Qd; without it (t_eval is the filter's time) it is used as
    it is. Then, with r, r-dot at t_eval: b = c - mu r, b-dot = (p - m_r r-dot)/m, p, p-dot = w - K b,
    p-ddot = -K b-dot, f_ext, and their covariances (``_SpringMomentumModel.outputs``).
    """
    nb = weight.shape[0]
    mu = m_r / m
    r = np.empty(nb)
    r_dot = np.empty(nb)
    if step:
        u = np.empty(nb)
        _arm_at(arm_t, arm_rows, count, t_mid, nb, r, r_dot)
        _linear_input(x, r, nb, weight, k, mu, u)
        xs = matvec(phi, x) + matvec(gamma_b, u)  # filterpy's predict: x' = Phi x + Gamma B u
        ps = matmul_bt(matmul(phi, cov), phi) + qd
    else:
        xs = x
        ps = cov
    _arm_at(arm_t, arm_rows, count, t_eval, nb, r, r_dot)
    b = out[OUT_B]
    b_dot = out[OUT_B_DOT]
    for i in range(nb):
        b[i] = xs[i] - mu * r[i]
        p = xs[nb + i]
        out[OUT_P, i] = p
        b_dot[i] = (p - m_r * r_dot[i]) / m
        out[OUT_F_EXT, i] = xs[2 * nb + i]
    for i in range(nb):
        kb = 0.0
        kv = 0.0
        for j in range(nb):
            kb += k[i, j] * b[j]
            kv += k[i, j] * b_dot[j]
        out[OUT_P_DOT, i] = weight[i] - kb
        out[OUT_P_DDOT, i] = -kv
    base = OUT_VECTORS
    m2 = m * m
    for i in range(nb):
        for j in range(nb):
            out[base + i, j] = ps[i, j]  # cov_b
            pp = ps[nb + i, nb + j]
            out[base + nb + i, j] = pp / m2  # cov_b_dot
            out[base + 2 * nb + i, j] = pp  # cov_p
            out[base + 5 * nb + i, j] = ps[2 * nb + i, 2 * nb + j]  # cov_f_ext
    # cov_p_dot = K cov_cc K^T and cov_p_ddot = K cov_pp K^T / m^2: J cov J^T of the reference, whose
    # Jacobians J = [-K, 0, 0] and [0, -K/m, 0] have zeros elsewhere (the linear spring's Hessian is K)
    for i in range(nb):
        for j in range(nb):
            sc = 0.0
            sp = 0.0
            for a in range(nb):
                rc = 0.0
                rp = 0.0
                for c in range(nb):
                    rc += -k[i, c] * ps[c, a]
                    rp += (k[i, c] / -m) * ps[nb + c, nb + a]
                sc += rc * -k[j, a]
                sp += rp * (k[j, a] / -m)
            out[base + 3 * nb + i, j] = sc
            out[base + 4 * nb + i, j] = sp


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel once, so that no marker pays for it."""
    for nb in (1, 3):
        n = 3 * nb
        arm_t = np.array([0.0, 1.0])
        arm_rows = np.zeros((2, 2 * nb))
        eye = np.eye(n)
        measurement_inputs(arm_t, arm_rows, 2, 0.5, 0.25, np.zeros(nb), np.zeros(n), np.zeros(nb), np.eye(nb),
                           0.5, np.empty((3, nb)))
        query_linear_spring(np.zeros(n), eye, eye, eye, np.zeros((n, nb)), True, arm_t, arm_rows, 2, 0.5, 0.75,
                            np.zeros(nb), np.eye(nb), 2.0, 1.0, np.empty((output_rows(nb), nb)))
