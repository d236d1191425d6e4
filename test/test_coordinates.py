# SPDX-License-Identifier: BSD-3-Clause
"""The change of coordinates: identities that hold to round-off when T(q) is right, checked independently."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.stiffness import LinearStiffness


def _random_state(robot, rng):
    q = np.concatenate([rng.uniform(-0.1, 0.1, robot.nb),
                        rng.uniform(0.9 * robot.lower_limits, 0.9 * robot.upper_limits)])
    dq = rng.uniform(-1.0, 1.0, robot.nv)
    return q, dq


def _states(robot, count=10, seed=7):
    rng = np.random.default_rng(seed)
    return [_random_state(robot, rng) for _ in range(count)]


def test_T_inverse_is_the_dynamically_consistent_pseudo_inverse_and_Z(robot):
    coords = Coordinates(robot)
    nb = robot.nb
    for q, dq in _states(robot):
        coords.reset_null_space()
        coords.update(q, dq)
        M = pin.crba(robot.model, robot.create_data(), q)
        M = np.triu(M) + np.triu(M, 1).T
        J = coords.T[: 2 * nb]
        Minv = np.linalg.inv(M)
        J_M_pinv = Minv @ J.T @ np.linalg.inv(J @ Minv @ J.T)
        Z_full = np.hstack([np.zeros((robot.n - nb, nb)), coords.Z])
        expected = np.hstack([J_M_pinv, Z_full.T])
        np.testing.assert_allclose(coords.T_inv, expected, atol=1e-9)
        np.testing.assert_allclose(coords.T @ coords.T_inv, np.eye(robot.nv), atol=1e-9)
        np.testing.assert_allclose(coords.T_inv @ coords.T, np.eye(robot.nv), atol=1e-9)


def test_inertia_is_block_diagonal_in_the_new_coordinates(robot):
    coords = Coordinates(robot)
    nb = robot.nb
    for q, dq in _states(robot):
        coords.reset_null_space()
        coords.update(q, dq)
        transformed = coords.T_inv.T @ coords.M @ coords.T_inv
        expected = np.zeros_like(transformed)
        expected[:nb, :nb] = np.eye(nb) / robot.m
        expected[nb:2 * nb, nb:2 * nb] = transformed[nb:2 * nb, nb:2 * nb]
        expected[2 * nb:, 2 * nb:] = transformed[2 * nb:, 2 * nb:]
        np.testing.assert_allclose(transformed, expected, atol=1e-9)
        # the diagonal blocks are proper inertias
        assert np.linalg.eigvalsh(coords.Lambda_r).min() > 0
        assert np.linalg.eigvalsh(coords.Lambda_v).min() > 0


def _T_with_basis(robot, q, dq, Z):
    other = Coordinates(robot)
    other.Z = Z.copy()
    other.update(q, dq)
    return other.T


def test_T_dot_matches_a_finite_difference_along_q_dot(robot):
    coords = Coordinates(robot)
    eps = 1e-6
    for q, dq in _states(robot, count=5):
        coords.reset_null_space()
        coords.update(q, dq)
        # the basis Z is carried along the path: start both neighbours from this one
        fd = (_T_with_basis(robot, q + eps * dq, dq, coords.Z)
              - _T_with_basis(robot, q - eps * dq, dq, coords.Z)) / (2 * eps)
        np.testing.assert_allclose(coords.dT, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_lambda_dot_is_gamma_plus_gamma_transposed(robot):
    """Passivity in the new coordinates: d/dt Lambda = Gamma + Gamma^T (from M_dot = C + C^T)."""
    coords = Coordinates(robot)
    eps = 1e-6
    for q, dq in _states(robot, count=5):
        coords.reset_null_space()
        coords.update(q, dq)
        Z0, gamma = coords.Z.copy(), coords.Gamma.copy()

        def lam(qq, Z0=Z0, dq=dq):
            other = Coordinates(robot)
            other.Z = Z0.copy()
            other.update(qq, dq)
            return other.Lambda

        lambda_dot = (lam(q + eps * dq) - lam(q - eps * dq)) / (2 * eps)
        np.testing.assert_allclose(lambda_dot, gamma + gamma.T, atol=1e-5 * max(1.0, np.abs(gamma).max()))


def test_equations_of_motion_in_the_new_coordinates(robot):
    """Torques from (17) make the true dynamics obey (8a): p_dot = F, Lambda_r r_ddot + Gamma_r xi = f, ..."""
    coords = Coordinates(robot)
    spring = LinearStiffness(2260.0, robot.nb)
    nb = robot.nb
    data = robot.create_data()
    rng = np.random.default_rng(11)
    for q, dq in _states(robot, count=8):
        coords.reset_null_space()
        coords.update(q, dq)
        b = q[:nb]
        F = coords.force(b, spring)
        f = rng.normal(size=nb) * 20
        u = rng.normal(size=robot.n - nb) * 5
        tau = coords.torque(F, f, u)
        generalized = np.concatenate([-spring.gradient(b), tau])
        ddq = pin.aba(robot.model, data, q, dq, generalized)
        xi_dot = coords.T @ ddq + coords.dT @ dq
        xi = coords.xi
        np.testing.assert_allclose(xi_dot[:nb], F, atol=1e-8)
        np.testing.assert_allclose(coords.Lambda_r @ xi_dot[nb:2 * nb] + coords.Gamma_r @ xi, f, atol=1e-8)
        np.testing.assert_allclose(coords.Lambda_v @ xi_dot[2 * nb:] + coords.Gamma_v @ xi, u, atol=1e-8)
        # the momentum rows of Gamma vanish: nothing but F drives p
        np.testing.assert_allclose(coords.Gamma[:nb], 0.0, atol=1e-9)


def test_arm_com_and_momentum_agree_with_mujoco(robot):
    mj_model = mujoco.MjModel.from_xml_path(str(robot.path))
    mj_data = mujoco.MjData(mj_model)
    coords = Coordinates(robot)
    link1 = mj_model.body("link1").id
    base = mj_model.body(robot.base_body_name).id
    for q, dq in _states(robot, count=10):
        mj_data.qpos[:] = q
        mj_data.qvel[:] = dq
        mujoco.mj_forward(mj_model, mj_data)
        mujoco.mj_subtreeVel(mj_model, mj_data)
        coords.reset_null_space()
        coords.update(q, dq)
        r_world = mj_data.subtree_com[link1] - mj_data.xpos[base]
        np.testing.assert_allclose(coords.r, robot.base_axes.T @ r_world, atol=1e-9)
        momentum = robot.m * mj_data.subtree_linvel[0]
        np.testing.assert_allclose(coords.xi[:robot.nb], robot.base_axes.T @ momentum, atol=1e-9)


def test_momentum_identity_along_a_free_trajectory(robot):
    """Along a MuJoCo trajectory with spring and gravity (any arm torque), p_dot = F(b) (8c)."""
    mj_model = mujoco.MjModel.from_xml_path(str(robot.path))
    mj_model.dof_damping[:] = 0.0
    mj_model.dof_frictionloss[:] = 0.0
    mj_model.opt.timestep = 1e-4
    mj_model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    mj_data = mujoco.MjData(mj_model)
    spring = LinearStiffness(2260.0, robot.nb)
    coords = Coordinates(robot)
    nb = robot.nb
    mj_data.qpos[:nb] = spring.rest_point(robot.weight_on_base()) + 0.03
    mj_data.qpos[nb:] = [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
    rng = np.random.default_rng(2)
    mj_data.ctrl[:] = rng.uniform(-3, 3, robot.n)  # internal torques do not change p
    dt = mj_model.opt.timestep
    momenta, forces = [], []
    for _ in range(2000):
        mj_data.qfrc_applied[:nb] = -spring.gradient(mj_data.qpos[:nb])
        coords.update(mj_data.qpos.copy(), mj_data.qvel.copy(), with_transform=True)
        momenta.append(coords.xi[:nb].copy())
        forces.append(coords.force(mj_data.qpos[:nb].copy(), spring))
        mujoco.mj_step(mj_model, mj_data)
    momenta, forces = np.array(momenta), np.array(forces)
    p_dot = (momenta[2:] - momenta[:-2]) / (2 * dt)
    scale = np.abs(forces).max()
    assert scale > 10.0  # the spring really works on the base
    np.testing.assert_allclose(p_dot, forces[1:-1], atol=1e-3 * scale)


def test_null_space_basis_is_continuous_along_a_trajectory(robot3d):
    robot = robot3d
    coords = Coordinates(robot)
    q0 = np.concatenate([np.zeros(3), [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]])
    dq = np.concatenate([[0.1, -0.1, 0.05], [0.8, -0.5, 1.2, 0.7, -1.0, 0.9, 1.5]])
    dt = 1 / 3000
    previous = None
    for k in range(3000):
        coords.update(q0 + k * dt * dq, dq)
        Z = coords.Z
        np.testing.assert_allclose(coords.J_rm @ Z.T, 0.0, atol=1e-10)
        np.testing.assert_allclose(Z @ Z.T, np.eye(robot.n - robot.nb), atol=1e-10)
        if previous is not None:
            # moves by about Z_dot dt each cycle: no flips, no jumps
            step = np.abs(Z - previous).max()
            assert step < 10 * dt * max(1.0, np.abs(coords.dZ).max())
        previous = Z.copy()


@pytest.mark.parametrize("nb_model", ["miro_flexbase_3d.xml", "miro_linear_guide.xml"])
def test_z_dot_matches_the_carried_basis(nb_model):
    from flexbase_control.core.model import RobotModel

    robot = RobotModel(nb_model)
    coords = Coordinates(robot)
    q, dq = _states(robot, count=1, seed=5)[0]
    coords.update(q, dq)
    Z0, dZ = coords.Z.copy(), coords.dZ.copy()
    dt = 1e-6
    coords.update(q + dt * dq, dq)
    np.testing.assert_allclose((coords.Z - Z0) / dt, dZ, atol=1e-4)


def test_schur_complement_cancels_in_the_null_space_projector(robot):
    """N uses M_m of (27); Z M_m = Z M_mm because M_bm Z^T = 0, which the implementation relies on."""
    coords = Coordinates(robot)
    nb = robot.nb
    for q, dq in _states(robot, count=5):
        coords.reset_null_space()
        coords.update(q, dq)
        M = coords.M
        M_m = M[nb:, nb:] - M[nb:, :nb] @ np.linalg.solve(M[:nb, :nb], M[:nb, nb:])
        Z = coords.Z
        expected = np.linalg.solve(Z @ M_m @ Z.T, Z @ M_m)
        np.testing.assert_allclose(coords.N_rm, expected, atol=1e-9)


def test_arm_com_from_joint_states_matches_the_transformation(robot):
    from flexbase_control.core.coordinates import ArmCom

    arm_com = ArmCom(robot)
    coords = Coordinates(robot)
    for q, dq in _states(robot, count=5):
        coords.reset_null_space()
        coords.update(q, dq)
        r, r_dot = arm_com(q[robot.nb:], dq[robot.nb:])
        np.testing.assert_allclose(r, coords.r, atol=1e-12)
        np.testing.assert_allclose(r_dot, coords.xi[robot.nb:2 * robot.nb], atol=1e-12)
