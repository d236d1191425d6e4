# SPDX-License-Identifier: BSD-3-Clause
"""The four laws: static torque at the equilibrium, parameter validation, and the PA reference (13)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.laws import LAW_NAMES, ControlState, LawParameterError, make_law
from flexbase_control.core.laws.params import GAINS, check_gain, gains_from
from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness

Q_TASK = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])


def _equilibrium_state(robot, spring, q_m=Q_TASK):
    b_rest = spring.rest_point(robot.weight_on_base())
    zeros = np.zeros(robot.nb)
    return ControlState(0.0, q_m.copy(), np.zeros(robot.n), b_rest, zeros.copy(), zeros.copy(),
                        zeros.copy(), zeros.copy())


@pytest.mark.parametrize("law_name", LAW_NAMES)
@pytest.mark.parametrize("spring_kind", ["linear", "cubic"])
def test_equilibrium_torque_is_the_arm_gravity(robot, law_name, spring_kind):
    spring = LinearStiffness(2260.0, robot.nb) if spring_kind == "linear" else CubicStiffness(2260.0, 100.0,
                                                                                             robot.nb)
    law = make_law(law_name, robot, spring, q_desired=Q_TASK)
    state = _equilibrium_state(robot, spring)
    tau = law.compute(state)
    q = robot.full_q(state.b, state.q_m)
    gravity = pin.computeGeneralizedGravity(robot.model, robot.create_data(), q)[robot.nb:]
    np.testing.assert_allclose(tau, gravity, atol=1e-9, rtol=0)


@pytest.mark.parametrize("law_name", LAW_NAMES)
def test_laws_share_one_interface_and_return_finite_torques(robot, law_name):
    spring = LinearStiffness(2260.0, robot.nb)
    law = make_law(law_name, robot, spring, q_desired=Q_TASK)
    rng = np.random.default_rng(4)
    for _ in range(20):
        nb = robot.nb
        state = ControlState(0.0, Q_TASK + rng.normal(size=7) * 0.2, rng.normal(size=7),
                             law.b_rest + rng.normal(size=nb) * 0.05, rng.normal(size=nb) * 0.3,
                             rng.normal(size=nb) * 3, rng.normal(size=nb) * 50, rng.normal(size=nb) * 500)
        tau = law.compute(state)
        assert tau.shape == (robot.n,)
        assert np.all(np.isfinite(tau))


def test_ci_ignores_the_base_state(robot3d):
    robot = robot3d
    spring = LinearStiffness(2260.0, robot.nb)
    law = make_law("ci", robot, spring, q_desired=Q_TASK)
    state = _equilibrium_state(robot, spring, Q_TASK + 0.1)
    state.dq_m = np.full(7, 0.2)
    tau = law.compute(state).copy()
    state.b = state.b + 0.05
    state.db = np.array([0.3, -0.2, 0.1])
    state.p = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(law.compute(state), tau, atol=1e-12)


def test_ci_task_gradient_is_the_gradient_of_the_task_potential(robot3d):
    """J_x^T K_x e is the exact gradient of U = 1/2 e^T K_x e (15), checked by finite differences."""
    robot = robot3d
    spring = LinearStiffness(2260.0, 3)
    law = make_law("ci", robot, spring, q_desired=Q_TASK)
    coords = Coordinates(robot)
    rng = np.random.default_rng(8)
    b = np.zeros(3)

    def potential(q_m):
        coords.update(robot.full_q(b, q_m), np.zeros(10), with_transform=False)
        e, _ = law.task.error_and_jacobian(coords, q_m)
        return 0.5 * e @ law.K_x @ e

    for _ in range(5):
        q_m = Q_TASK + rng.normal(size=7) * 0.3
        coords.update(robot.full_q(b, q_m), np.zeros(10), with_transform=False)
        e, J = law.task.error_and_jacobian(coords, q_m)
        gradient = J.T @ law.K_x @ e
        h = 1e-6
        numeric = np.array([(potential(q_m + h * d) - potential(q_m - h * d)) / (2 * h) for d in np.eye(7)])
        np.testing.assert_allclose(gradient, numeric, atol=1e-6)


def test_ivd_adds_a_base_damper_through_the_coupling_inertia(robot3d):
    """M_2 of the extra torque's acceleration: M_2 M_1^-1 (tau_ivd - tau_ci) = D_b b_dot."""
    robot = robot3d
    spring = LinearStiffness(2260.0, 3)
    ivd = make_law("ivd", robot, spring, q_desired=Q_TASK)
    ci = make_law("ci", robot, spring, q_desired=Q_TASK)
    state = _equilibrium_state(robot, spring, Q_TASK + 0.05)
    state.db = np.array([0.2, -0.1, 0.3])
    extra = ivd.compute(state) - ci.compute(state)
    M = ivd.coords.M
    np.testing.assert_allclose(M[:3, 3:] @ np.linalg.solve(M[3:, 3:], extra),
                               ivd.gains["ivd.d_b_ns_per_m"] * state.db, atol=1e-9)


def test_pa_reference_follows_the_momentum(robot3d):
    robot = robot3d
    spring = LinearStiffness(2260.0, 3)
    gains = {"pa": {"kp_s_per_kg": 0.01}}
    pa = make_law("pa", robot, spring, gains, q_desired=Q_TASK)
    state = _equilibrium_state(robot, spring)
    state.p, state.dp, state.ddp = np.array([1.0, 2.0, -3.0]), np.array([5.0, 0, 0]), np.array([0, 7.0, 0])
    r_d, r_dot_d, r_ddot_d = pa.reference(state)
    np.testing.assert_allclose(r_d, pa.task.r_desired - 0.01 * state.p)
    np.testing.assert_allclose(r_dot_d, -0.01 * state.dp)
    np.testing.assert_allclose(r_ddot_d, -0.01 * state.ddp)


@pytest.mark.parametrize("spec", GAINS, ids=lambda s: s.name)
@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, "high", None, [1.0, 2.0], True])
def test_invalid_gains_are_refused_naming_the_parameter(robot3d, spec, bad):
    group, name = spec.name.split(".")
    with pytest.raises(LawParameterError, match=rf"^{spec.name}:"):
        make_law("pa", robot3d, LinearStiffness(2260.0), {group: {name: bad}}, q_desired=Q_TASK)


@pytest.mark.parametrize("spec", [s for s in GAINS if s.strictly_positive], ids=lambda s: s.name)
def test_zero_is_refused_where_the_gain_must_be_positive(spec):
    with pytest.raises(LawParameterError, match="must be > 0"):
        check_gain(spec.name, 0.0)


def test_unknown_law_and_unknown_gain_are_refused(robot3d):
    with pytest.raises(LawParameterError, match=r"^law: unknown law 'mpc'"):
        make_law("mpc", robot3d, LinearStiffness(2260.0), q_desired=Q_TASK)
    with pytest.raises(LawParameterError, match=r"^pa\.kp: unknown gain"):
        gains_from({"pa": {"kp": 0.1}})


@pytest.mark.parametrize(("q_desired", "message"), [
    (np.zeros(6), "expected 7 values"),
    (np.full(7, np.nan), "finite"),
    (np.array([0, 3.0, 0, 0, 0, 0, 0]), "outside the joint range"),
])
def test_invalid_task_configuration_is_refused(robot3d, q_desired, message):
    with pytest.raises(LawParameterError, match=rf"^task.q_desired_rad: .*{message}"):
        make_law("ci", robot3d, LinearStiffness(2260.0), q_desired=q_desired)


def test_gain_files_match_the_paper_tables():
    """The presets carry Table I and Table II; checked against the paper's numbers written here."""
    import yaml

    from flexbase_control.paths import config_dir

    table1 = gains_from(yaml.safe_load((config_dir() / "gains_table1.yaml").read_text())
                        ["controller"]["ros__parameters"])
    table2 = gains_from(yaml.safe_load((config_dir() / "gains_table2.yaml").read_text())
                        ["controller"]["ros__parameters"])
    paper1 = {"lvd.kb_n_per_m": 8000, "lvd.kr_n_per_m": 2000, "lvd.dr_ns_per_m": 542.54,
              "lvd.dn_nms_per_rad": 25,
              "impedance.d_pos_ns_per_m": 100, "impedance.d_orient_nms_per_rad": 5,
              "impedance.d_elbow_nms_per_rad": 0.5, "ivd.d_b_ns_per_m": 25, "pa.kr_n_per_m": 10000,
              "pa.dr_ns_per_m": 1100, "pa.dn_nms_per_rad": 25, "pa.kp_s_per_kg": 0.008}
    paper2 = {"lvd.kb_n_per_m": 720, "lvd.kr_n_per_m": 2000, "lvd.dr_ns_per_m": 542.54,
              "lvd.dn_nms_per_rad": 2.5,
              "impedance.d_pos_ns_per_m": 10, "impedance.d_orient_nms_per_rad": 0.5,
              "impedance.d_elbow_nms_per_rad": 0.05, "ivd.d_b_ns_per_m": 25, "pa.kr_n_per_m": 10000,
              "pa.dr_ns_per_m": 1100, "pa.dn_nms_per_rad": 2.5, "pa.kp_s_per_kg": 8e-4}
    task = {"task.k_pos_n_per_m": 600, "task.k_orient_nm_per_rad": 24, "task.k_elbow_nm_per_rad": 18}
    for table, paper in ((table1, paper1), (table2, paper2)):
        for name, value in {**paper, **task}.items():
            assert table[name] == pytest.approx(value), name
