# SPDX-License-Identifier: BSD-3-Clause
"""Closed-loop physics of the laws against the MuJoCo plant (true base state unless said otherwise).

Each test simulates at 3 kHz (zero-order hold, as the real torque interface) and checks what
the paper's analysis promises: convergence, the Lyapunov functions (11) and (19), and the
comparison of the disturbance scenario.
"""

from __future__ import annotations

import numpy as np
import pytest

from flexbase_control.core.laws import ControlState, make_law
from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness
from flexbase_control.study.experiment import OfflineLoop, Scenario
from sim_bridge.plant import Plant

pytestmark = pytest.mark.slow

Q_TASK = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])
TABLE1 = {"task": {"k_pos_n_per_m": 600.0, "k_orient_nm_per_rad": 24.0, "k_elbow_nm_per_rad": 18.0},
          "impedance": {"d_pos_ns_per_m": 100.0, "d_orient_nms_per_rad": 5.0, "d_elbow_nms_per_rad": 0.5},
          "ivd": {"d_b_ns_per_m": 25.0},
          "lvd": {"kb_n_per_m": 8000.0, "kr_n_per_m": 2000.0, "dr_ns_per_m": 542.54, "dn_nms_per_rad": 25.0},
          "pa": {"kr_n_per_m": 10000.0, "dr_ns_per_m": 1100.0, "dn_nms_per_rad": 25.0, "kp_s_per_kg": 0.008}}


def _true_state(plant, robot, spring, t):
    b, db = plant.b, plant.db
    return ControlState(t, plant.q_m, plant.dq_m, b, db, plant.momentum(),
                        robot.weight_on_base() - spring.gradient(b), -spring.hessian(b) @ db)


def _simulate_law(law, plant, robot, spring, duration_s, record=None):
    """Apply the law's torque exactly (the Lyapunov arguments assume it), without the safety layer."""
    plant.effort_limits[:] = 1e6  # no clamping: the analysis is of the unconstrained closed loop
    for k in range(round(duration_s / plant.control_dt_s)):
        state = _true_state(plant, robot, spring, plant.time_s)
        tau = law.compute(state)
        if record is not None:
            record(k, state, law)
        plant.set_torque(tau)
        plant.step()


def _task_error(law, plant):
    law.coords.update(law.robot.full_q(plant.b, plant.q_m), np.zeros(law.robot.nv), with_transform=False)
    e, _ = law.task.error_and_jacobian(law.coords, plant.q_m)
    return np.linalg.norm(e[:3]), np.linalg.norm(e[3:6]), abs(e[6])


def test_pa_returns_base_and_task_and_its_lyapunov_functions_decrease(robot3d):
    """Base 5 cm off on every axis, arm at its task pose: b -> b_d, x_t -> x_d; V_r (19) and V_s (11) fall.

    D_v = 2.5 N m s/rad (Table II's): with Table I's 25 the slowest null-space pole of this
    MIRO-like arm is at -0.2 /s (linearisation), too slow to reach 1 mrad within 5 s.
    """
    robot = robot3d
    spring = LinearStiffness(2260.0, 3)
    gains = {**TABLE1, "pa": {**TABLE1["pa"], "dn_nms_per_rad": 2.5}}
    law = make_law("pa", robot, spring, gains, q_desired=Q_TASK)
    # physics at 12 kHz under the 3 kHz control: MuJoCo's semi-implicit Euler makes a first-order
    # error in the storage balance (about 1 W at 3 kHz early on), a quarter of it at 12 kHz
    plant = Plant(robot.path, spring, substeps=4)
    plant.reset(Q_TASK, b=plant.b_rest + 0.05)
    m = robot.m
    K_r = law.K_r
    b_rest = law.b_rest
    weight = robot.weight_on_base()
    v_r, v_s, r_err, power, dissipation = [], [], [], [], []

    def record(k, state, law):
        assert law.backend == "compiled"  # the physics is checked on the path the loops run
        c = law.coords.work  # the compiled cycle's r, xi and Lambda_r
        r_d, r_dot_d, _ = law.reference(state)
        r_tilde = c.r - r_d
        r_tilde_dot = c.xi[3:6] - r_dot_d
        v_r.append(0.5 * r_tilde_dot @ c.Lambda_r @ r_tilde_dot + 0.5 * r_tilde @ K_r @ r_tilde)
        p = state.p
        v_s.append(p @ p / (2 * m) + spring.potential(state.b) - weight @ state.b
                   - (spring.potential(b_rest) - weight @ b_rest))
        r_err.append(np.linalg.norm(r_tilde))
        F = weight - spring.gradient(state.b)
        power.append(robot.m_r / m * c.xi[3:6] @ F)  # (12): dV_s/dt = m_r/m r_dot^T F
        dissipation.append(robot.m_r / m * F @ law.K_p @ F)  # (20): -dV_s/dt once r = r_d

    _simulate_law(law, plant, robot, spring, 5.0, record)
    v_r, v_s, r_err, power, dissipation = map(np.array, (v_r, v_s, r_err, power, dissipation))
    np.testing.assert_allclose(plant.b, b_rest, atol=1e-3)
    position, orientation, elbow = _task_error(law, plant)
    assert position < 1e-3 and orientation < 1e-3 and elbow < 1e-3
    # V_r: non-increasing up to the discretisation of a 3 kHz zero-order hold
    assert np.all(np.diff(v_r) <= 1e-6 * v_r.max() + 1e-12), np.diff(v_r).max()
    assert v_r[-1] < 1e-6 * v_r.max()
    # V_s: once r~ has converged (r = r_d), dV_s/dt = -m_r/m F^T K_p F <= 0
    # (r~ starts at zero, grows while the spring pushes the base, then converges)
    peak = int(np.argmax(r_err))
    converged = peak + np.flatnonzero(r_err[peak:] < 1e-3 * r_err[peak])[0]
    assert converged < len(v_s) // 2
    dt = plant.control_dt_s
    # V_s follows the exact storage balance (12) along the whole run (trapezoidal integral) ...
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * dt)])
    np.testing.assert_allclose(v_s - v_s[0], integral, atol=1e-2 * v_s[0])
    # ... and after r~ converged, what it loses is the dissipation (20), -m_r/m F^T K_p F, to 1 %
    lost = v_s[converged] - v_s[-1]
    predicted = np.sum(0.5 * (dissipation[converged + 1:] + dissipation[converged:-1]) * dt)
    assert lost == pytest.approx(predicted, rel=1e-2)
    # so it does not increase beyond the residual of tracking r_d (0.01 % of its value, per 10 ms)
    every_10ms = v_s[converged::30]
    assert np.all(np.diff(every_10ms) <= 1e-4 * every_10ms[0]), np.diff(every_10ms).max()
    assert v_s[-1] < 1e-4 * v_s[converged]


@pytest.fixture(scope="module")
def disturbance_runs():
    """The disturbance scenario (eq. 26 from 0.5 s, 6 s in all) for every law at Table I, true state."""
    scenario = Scenario.load("disturbance")
    scenario.bridge["disturbance.start_s"] = 0.5
    results = {}
    for law in ("ci", "ivd", "lvd", "pa"):
        loop = OfflineLoop(scenario, law, state_source="truth")
        deflection, task = [], []
        for k in range(round(6.0 * loop.rate_hz)):
            record = loop.step()
            assert loop.diverged() is None, f"{law} diverged at {record.t_s:.3f} s"
            if k % 30 == 0 and record.t_s >= 0.5:
                deflection.append(record.b - loop.plant.b_rest)
                law_obj = loop.core.law
                task.append(_task_error(law_obj, loop.plant)[0])
        deflection = np.array(deflection)
        norms = np.linalg.norm(deflection, axis=1)
        results[law] = {"peak": norms.max(), "rms": np.sqrt(np.mean(norms**2)), "task_max": max(task),
                        "xy_peak": np.abs(deflection[:, :2]).max(), "z_peak": np.abs(deflection[:, 2]).max()}
    return results


@pytest.mark.parametrize("law", ["ci", "ivd", "lvd", "pa"])
def test_every_law_keeps_the_task_under_the_disturbance(disturbance_runs, law):
    assert disturbance_runs[law]["task_max"] < 0.05  # 5 cm: the task is held, nothing diverged


@pytest.mark.parametrize("law", ["lvd", "pa"])
def test_pa_and_lvd_keep_the_base_calmer_than_ci(disturbance_runs, law):
    run, ci = disturbance_runs[law], disturbance_runs["ci"]
    assert run["peak"] < ci["peak"]
    assert run["rms"] < ci["rms"]


def test_pa_settles_with_a_cubic_spring(robot3d):
    robot = robot3d
    spring = CubicStiffness(2260.0, 100.0)
    gains = {**TABLE1, "pa": {**TABLE1["pa"], "dn_nms_per_rad": 2.5}}
    law = make_law("pa", robot, spring, gains, q_desired=Q_TASK)
    plant = Plant(robot.path, spring)
    plant.reset(Q_TASK, b=plant.b_rest + np.array([0.03, -0.03, 0.05]))
    _simulate_law(law, plant, robot, spring, 4.0)
    np.testing.assert_allclose(plant.b, law.b_rest, atol=1e-3)
    assert np.abs(plant.db).max() < 1e-3
    position, orientation, _ = _task_error(law, plant)
    assert position < 2e-3 and orientation < 5e-3


def test_pa_on_the_linear_guide_damps_the_base(robot_guide):
    """The 1-DoF base (Section VI): PA with Table I gains takes energy out of the base and returns it to b_d."""
    robot = robot_guide
    spring = LinearStiffness(2260.0, 1)
    law = make_law("pa", robot, spring, {**TABLE1, "pa": {**TABLE1["pa"], "dn_nms_per_rad": 2.5}},
                   q_desired=Q_TASK)
    plant = Plant(robot.path, spring, guide_viscous_ns_per_m=0.0, guide_stiction_n=0.0)
    plant.reset(Q_TASK, b=plant.b_rest - 0.075)
    _simulate_law(law, plant, robot, spring, 3.0)
    np.testing.assert_allclose(plant.b, law.b_rest, atol=1e-3)


def test_ci_without_damping_from_the_arm_leaves_the_base_oscillating(robot3d):
    """A contrast that keeps the comparison honest: CI barely damps the base (its D_x acts on the task only)."""
    robot = robot3d
    spring = LinearStiffness(2260.0, 3)
    law = make_law("ci", robot, spring, TABLE1, q_desired=Q_TASK)
    plant = Plant(robot.path, spring)
    plant.reset(Q_TASK, b=plant.b_rest + np.array([0.0, 0.0, 0.02]))
    _simulate_law(law, plant, robot, spring, 2.0)
    assert np.abs(plant.b - law.b_rest).max() > 0.005


def _base_deflection_series(scenario, law, source, duration_s):
    loop = OfflineLoop(scenario, law, state_source=source)
    t, d = [], []
    for k in range(round(duration_s * loop.rate_hz)):
        record = loop.step()
        assert loop.diverged() is None
        if k % 3 == 0:
            t.append(record.t_s)
            d.append(np.linalg.norm(record.b - loop.plant.b_rest))
    return np.array(t), np.array(d)


def test_pa_with_the_estimator_settles_like_pa_with_the_true_state():
    """Release scenario: PA fed by the Kalman filter on the camera settles within 10 % of PA on the truth."""
    from flexbase_control.study.analysis import settling_time

    scenario = Scenario.load("release")
    times = {}
    for source in ("truth", "estimated"):
        t, d = _base_deflection_series(scenario, "pa", source, 5.0)
        start = np.searchsorted(t, scenario.start_s)
        times[source] = settling_time(t, d, 0.02 * d[start], scenario.start_s)
    assert times["truth"] is not None and times["estimated"] is not None, times
    assert times["estimated"] == pytest.approx(times["truth"], rel=0.10)


def test_pa_with_the_estimator_rejects_the_disturbance_like_pa_with_the_true_state():
    """Disturbance scenario (eq. 26 keeps acting, so the base never settles): peak and RMS deflection within 10 %."""
    scenario = Scenario.load("disturbance")
    scenario.bridge["disturbance.start_s"] = 0.5
    figures = {}
    for source in ("truth", "estimated"):
        t, d = _base_deflection_series(scenario, "pa", source, 4.0)
        after = d[t >= 0.5]
        figures[source] = (after.max(), np.sqrt(np.mean(after**2)))
    assert figures["estimated"][0] == pytest.approx(figures["truth"][0], rel=0.10)
    assert figures["estimated"][1] == pytest.approx(figures["truth"][1], rel=0.10)
