# SPDX-License-Identifier: BSD-3-Clause
"""The MuJoCo plant against physics: spring oscillation, equilibrium, momentum balance, hold/release, events."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness
from sim_bridge.plant import EEForce, Plant, PlantError, plant_from_config

ROOT = Path(__file__).resolve().parents[1]
MODEL_3D = "miro_flexbase_3d.xml"
MODEL_GUIDE = "miro_linear_guide.xml"
#: an arm posture well inside the joint ranges, with the wrist off the base axis.
Q0 = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0])
G = 9.81


def _frictionless_guide(**kwargs) -> Plant:
    return Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), guide_viscous_ns_per_m=0.0,
                 guide_stiction_n=0.0, **kwargs)


def _mass_matrix(plant: Plant) -> np.ndarray:
    mass = np.zeros((plant.nv, plant.nv))
    mujoco.mj_fullM(plant.model, plant.data, mass)
    return mass


def _dofs(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    model = plant.model
    base = np.array([model.jnt_dofadr[model.joint(name).id] for name in plant.base_joint_names])
    arm = np.array([model.jnt_dofadr[model.joint(name).id] for name in plant.arm_joint_names])
    return base, arm


def _smooth_forces_without_torque(plant: Plant) -> np.ndarray:
    """Spring + passive - bias on every dof at the plant's current state (MuJoCo's own terms)."""
    base, _ = _dofs(plant)
    forces = plant.data.qfrc_passive - plant.data.qfrc_bias
    forces[base] += plant.base_spring_force()
    return forces


def _locking_torque(plant: Plant) -> np.ndarray:
    """Arm torque making the arm's acceleration zero: the arm moves as one rigid body with the base.

    M [a_b; 0] = r + [0; tau]  =>  a_b = M_bb^-1 r_b,  tau = M_mb a_b - r_m.
    """
    base, arm = _dofs(plant)
    mass = _mass_matrix(plant)
    forces = _smooth_forces_without_torque(plant)
    acc_b = np.linalg.solve(mass[np.ix_(base, base)], forces[base])
    return mass[np.ix_(arm, base)] @ acc_b - forces[arm]


def _symplectic_euler_oscillator(x0: float, omega: float, h: float, steps: int) -> np.ndarray:
    """x'' = -omega^2 x by semi-implicit Euler (v first, then x), MuJoCo's scheme without damping."""
    x, v, out = x0, 0.0, []
    for _ in range(steps):
        v -= h * omega**2 * x
        x += h * v
        out.append(x)
    return np.array(out)


# ----- (a) free oscillation of the base with the arm locked ------------------------------------

def test_base_with_locked_arm_oscillates_as_a_mass_on_the_spring():
    k = np.array([1500.0, 2260.0, 3000.0])
    plant = Plant(MODEL_3D, LinearStiffness(k))
    amplitude = np.array([0.02, -0.03, 0.04])
    plant.reset(Q0, b=plant.b_rest + amplitude)
    omega = np.sqrt(k / 18.4)  # m_b + m_r = 10.2 + 8.2 kg (paper, Table I)
    steps = 3000
    b_log = np.empty((steps, 3))
    times = np.empty(steps)
    for i in range(steps):
        tau = _locking_torque(plant)
        np.testing.assert_allclose(plant.set_torque(tau), tau)  # inside the limits: not clamped
        plant.step()
        b_log[i], times[i] = plant.b, plant.time_s
    np.testing.assert_allclose(plant.q_m, Q0, atol=1e-10)
    deflection = b_log - plant.b_rest
    # closed form; semi-implicit Euler is first order, its error stays below omega h A
    closed = amplitude * np.cos(np.outer(times, omega))
    assert np.all(np.abs(deflection - closed).max(axis=0) < omega * plant.control_dt_s * np.abs(amplitude))
    # and an independent integration of the same scheme agrees to round-off
    for axis in range(3):
        discrete = _symplectic_euler_oscillator(amplitude[axis], omega[axis], plant.control_dt_s, steps)
        np.testing.assert_allclose(deflection[:, axis], discrete, atol=1e-9)


# ----- (b) the spring carries the robot at b_rest ------------------------------------------------

@pytest.mark.parametrize(("model_file", "spring", "closed_form_z"), [
    (MODEL_3D, LinearStiffness(2260.0), -18.4 * G / 2260.0),
    (MODEL_GUIDE, LinearStiffness(2260.0, nb=1), -18.4 * G / 2260.0),
    (MODEL_3D, CubicStiffness(2260.0, 100.0),
     float(next(r.real for r in np.roots([2260.0 * 100.0, 0, 2260.0, 18.4 * G]) if abs(r.imag) < 1e-12))),
])
def test_rest_point_is_an_equilibrium_with_gravity_torques(model_file, spring, closed_form_z):
    # no guide friction: stiction could hold a base that is slightly off its equilibrium
    plant = Plant(model_file, spring, guide_viscous_ns_per_m=0.0, guide_stiction_n=0.0)
    assert plant.b_rest[-1] == pytest.approx(closed_form_z, rel=1e-9)
    assert np.allclose(plant.b_rest[:-1], 0.0)
    plant.reset(Q0)
    _, arm = _dofs(plant)
    plant.set_torque(plant.data.qfrc_bias[arm])  # gravity torques: velocities are zero
    for _ in range(3000):
        plant.step()
    np.testing.assert_allclose(plant.b, plant.b_rest, atol=1e-9)
    np.testing.assert_allclose(plant.q_m, Q0, atol=1e-9)
    np.testing.assert_allclose(plant.momentum(), 0.0, atol=1e-8)


def test_without_the_spring_force_the_base_would_fall():
    """The equilibrium above is the spring's doing: the same torques at b = 0 lift the base."""
    plant = _frictionless_guide()
    plant.reset(Q0, b=[0.0])
    _, arm = _dofs(plant)
    plant.set_torque(plant.data.qfrc_bias[arm])
    for _ in range(30):
        plant.step()
    assert plant.db[0] < -0.05  # weight 180 N, spring 0 N at b = 0: falls


# ----- (c) momentum balance p-dot = S^T m g - grad psi(b) -----------------------------------------

def _momentum_run(plant: Plant, steps: int, ee_force: np.ndarray | None = None) -> float:
    """Max |dp/dt - F| (N) along a run with a moving arm; F includes a constant world force on the ee."""
    plant.reset(Q0, b=plant.b_rest + np.array([0.01, 0.02, -0.03])[-plant.nb:])
    _, arm = _dofs(plant)
    weight = plant.base_axes.T @ (plant.total_mass * plant.gravity)
    extra = np.zeros(plant.nb) if ee_force is None else plant.base_axes.T @ ee_force
    momenta, forces = [plant.momentum()], [weight + plant.base_spring_force() + extra]
    for _ in range(steps):
        q_ref = Q0 + 0.4 * np.sin(2 * np.pi * 1.5 * plant.time_s + np.arange(plant.n))
        plant.set_torque(plant.data.qfrc_bias[arm] + 200.0 * (q_ref - plant.q_m) - 10.0 * plant.dq_m)
        plant.step()
        momenta.append(plant.momentum())
        forces.append(weight + plant.base_spring_force() + extra)
    momenta, forces = np.array(momenta), np.array(forces)
    assert np.abs(np.diff(momenta, axis=0)).max() > 1e-3  # the arm really moves the base
    rate = np.diff(momenta, axis=0) / plant.control_dt_s
    return float(np.abs(rate - 0.5 * (forces[1:] + forces[:-1])).max())


def test_momentum_rate_is_gravity_plus_spring_and_the_error_is_integration_error():
    coarse = _momentum_run(Plant(MODEL_3D, LinearStiffness(2260.0)), 3000)
    fine = _momentum_run(Plant(MODEL_3D, LinearStiffness(2260.0), substeps=2), 3000)
    assert coarse < 1.0  # N, against a weight of 180 N and spring forces of up to 280 N
    assert fine < 0.65 * coarse  # first-order integrator: halving the step halves the residual


def test_momentum_is_the_base_rows_of_the_generalised_momentum():
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    rng = np.random.default_rng(4)
    plant.reset(Q0, dq_m=rng.normal(size=7), db=rng.normal(size=3))
    base, _ = _dofs(plant)
    np.testing.assert_allclose(plant.momentum(), (_mass_matrix(plant) @ plant.data.qvel)[base], atol=1e-12)


# ----- (d) torque interface -----------------------------------------------------------------------

def test_torque_is_clamped_held_and_applied():
    plant = _frictionless_guide()
    _, arm = _dofs(plant)
    command = np.array([100.0, -100.0, 10.0, -50.0, 1.0, 11.0, -3.0])
    expected = np.array([82.0, -82.0, 10.0, -45.0, 1.0, 10.0, -3.0])
    np.testing.assert_array_equal(plant.effort_limits, [82, 82, 45, 45, 28, 10, 10])
    np.testing.assert_array_equal(plant.set_torque(command), expected)
    np.testing.assert_array_equal(plant.applied_torque, expected)
    for _ in range(5):  # zero-order hold: no new command, the same torque at every step
        plant.step()
        np.testing.assert_array_equal(plant.data.qfrc_applied[arm], expected)
        np.testing.assert_array_equal(plant.applied_torque, expected)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0, 0, 0, 0], [np.inf, 0, 0, 0, 0, 0, 0], [1.0] * 6, "x"])
def test_bad_torque_is_rejected_and_the_held_torque_kept(bad):
    plant = _frictionless_guide()
    held = plant.set_torque(np.ones(7))
    with pytest.raises(ValueError, match="tau"):
        plant.set_torque(bad)
    np.testing.assert_array_equal(plant.applied_torque, held)


# ----- (e) hold and release --------------------------------------------------------------------------

def test_held_base_stays_put_while_the_arm_moves_as_on_a_fixed_base():
    plant = _frictionless_guide()
    hold = plant.b_rest - 0.075
    plant.reset(Q0, b=hold, hold_base=True)
    _, arm = _dofs(plant)
    mass = _mass_matrix(plant)
    tau = plant.data.qfrc_bias[arm] + np.array([3.0, 5.0, 1.0, -4.0, 0.5, 0.5, 0.2])
    forces = _smooth_forces_without_torque(plant)
    forces[arm] += tau
    fixed_base = np.linalg.solve(mass[np.ix_(arm, arm)], forces[arm])
    free_base = np.linalg.solve(mass, forces)[arm]
    assert np.abs(fixed_base - free_base).max() > 0.1 * np.abs(fixed_base).max()  # the test can tell
    plant.set_torque(tau)
    plant.step()
    np.testing.assert_allclose(plant.dq_m, plant.control_dt_s * fixed_base, rtol=1e-9, atol=1e-12)
    for _ in range(600):
        plant.step()
        assert plant.b[0] == hold[0] and plant.db[0] == 0.0
    assert np.abs(plant.q_m - Q0).max() > 0.05
    assert plant.held


def test_release_lets_the_spring_push_the_base_up():
    plant = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), guide_viscous_ns_per_m=0.0, guide_stiction_n=3.0)
    hold = plant.b_rest - 0.075
    plant.reset(Q0, b=hold, hold_base=True)
    _, arm = _dofs(plant)
    plant.set_torque(plant.data.qfrc_bias[arm])
    plant.schedule_release(0.1)
    while plant.time_s < 0.1 - 1e-12:
        plant.step()
        assert plant.b[0] == hold[0]
    assert plant.held
    plant.step()
    assert not plant.held and plant.released_at_s == pytest.approx(0.1)
    acceleration = plant.db[0] / plant.control_dt_s
    net_force = 2260.0 * 0.075 - 3.0  # spring beyond the weight, minus stiction
    # the compliant arm lags: the base accelerates as if between m_b and m_b + m_r
    assert net_force / 18.4 < acceleration < net_force / 10.2
    speeds = []
    for _ in range(60):
        plant.step()
        speeds.append(plant.db[0])
    assert np.all(np.diff(speeds) > 0) and plant.b[0] > hold[0]


def test_release_base_now():
    plant = _frictionless_guide()
    plant.reset(Q0, b=plant.b_rest - 0.05, hold_base=True)
    plant.step()
    plant.release_base()
    plant.step()
    assert plant.db[0] > 0 and plant.released_at_s == pytest.approx(plant.control_dt_s)


# ----- (f) end-effector force ----------------------------------------------------------------------

def test_paper_disturbance_follows_eq_26():
    force = EEForce.paper_disturbance(18.4)
    omega = math.sqrt(2260.0 / 18.4)
    assert force.omega_rad_s == pytest.approx(omega)
    for t in (0.0, 4.9, 5.0):
        np.testing.assert_array_equal(force.vector_at(t), 0.0)
    for t in (5.01, 6.3, 17.0):
        np.testing.assert_allclose(force.vector_at(t), [0.0, 0.0, 10.0 * math.sin(omega * t)], atol=1e-12)


def test_ee_force_generalised_force_is_the_site_jacobian_transpose():
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    plant.add_ee_force(EEForce(start_s=0.01, amplitude_n=7.0, omega_rad_s=3.0, direction=(1.0, -2.0, 2.0)))
    plant.reset(Q0)
    _, arm = _dofs(plant)
    site = plant.model.site(plant.ee_site_name).id
    while plant.time_s < 0.01 - 1e-12:
        np.testing.assert_array_equal(plant.ee_generalized_force(), 0.0)
        np.testing.assert_array_equal(plant.ee_force_now, 0.0)
        plant.set_torque(plant.data.qfrc_bias[arm])
        plant.step()
    for _ in range(20):
        plant.set_torque(plant.data.qfrc_bias[arm])
        plant.step()
        force = 7.0 * math.sin(3.0 * plant.time_s) * np.array([1.0, -2.0, 2.0]) / 3.0
        np.testing.assert_allclose(plant.ee_force_now, force, atol=1e-12)
        jac = np.zeros((3, plant.nv))
        mujoco.mj_jacSite(plant.model, plant.data, jac, None, site)
        np.testing.assert_allclose(plant.ee_generalized_force(), jac.T @ force, atol=1e-12)


def test_ee_force_enters_the_momentum_balance():
    """A constant world force on the end-effector adds S^T f to p-dot: it is applied, in the world frame."""
    force = np.array([3.0, -2.0, 10.0])
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    plant.add_ee_force(EEForce.constant(-1.0, force))
    assert _momentum_run(plant, 1500, ee_force=force) < 1.0
    without = Plant(MODEL_3D, LinearStiffness(2260.0))
    without.add_ee_force(EEForce.constant(-1.0, force))
    assert _momentum_run(without, 1500) > 5.0  # ignoring the force breaks the balance


def test_ee_frame_force_turns_with_the_end_effector():
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    plant.add_ee_force(EEForce.constant(-1.0, (0.0, 0.0, 5.0), frame="ee"))
    plant.reset(Q0)
    _, rotation = plant.ee_pose()
    np.testing.assert_allclose(plant.ee_force_now, rotation @ [0.0, 0.0, 5.0], atol=1e-12)
    assert abs(plant.ee_force_now[0]) > 0.4  # the flange is tilted by 0.1 rad: not the world z


@pytest.mark.parametrize("kwargs", [
    {"direction": (0.0, 0.0, 0.0)}, {"amplitude_n": math.nan}, {"frame": "base"}, {"end_s": 0.5},
])
def test_bad_ee_force_is_refused(kwargs):
    with pytest.raises(PlantError):
        EEForce(**({"start_s": 1.0, "amplitude_n": 1.0, "omega_rad_s": 1.0} | kwargs))


# ----- (g) guide friction -------------------------------------------------------------------------

def test_guide_friction_overrides_land_in_the_model():
    import xml.etree.ElementTree as ET

    mjcf = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1))
    base, _ = _dofs(mjcf)
    joint = next(j for j in ET.parse(mjcf.model_file).getroot().iter("joint") if j.get("name") == "base_z")
    # the MJCF values when not overridden
    assert mjcf.model.dof_damping[base] == pytest.approx(float(joint.get("damping")))
    assert mjcf.model.dof_frictionloss[base] == pytest.approx(float(joint.get("frictionloss")))
    plant = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), guide_viscous_ns_per_m=2.5, guide_stiction_n=0.7)
    assert plant.model.dof_damping[base] == pytest.approx(2.5)
    assert plant.model.dof_frictionloss[base] == pytest.approx(0.7)
    np.testing.assert_array_equal(plant.model.dof_damping[_dofs(plant)[1]], 0.0)  # arm untouched


def _released_motion(stiction_n: float, steps: int) -> tuple[Plant, float]:
    """Release from 7.5 cm below rest with gravity torques; returns the plant and the first-step acceleration."""
    plant = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), guide_viscous_ns_per_m=0.0, guide_stiction_n=stiction_n)
    plant.reset(Q0, b=plant.b_rest - 0.075)
    _, arm = _dofs(plant)
    acceleration = math.nan
    for i in range(steps):
        plant.set_torque(plant.data.qfrc_bias[arm])
        plant.step()
        if i == 0:
            acceleration = plant.db[0] / plant.control_dt_s
    return plant, acceleration


def test_stiction_below_the_spring_force_slows_the_start_by_its_force():
    start = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1))
    start.reset(Q0, b=start.b_rest - 0.075)
    base, _ = _dofs(start)
    inverse_mass_bb = np.linalg.inv(_mass_matrix(start))[base[0], base[0]]
    _, free = _released_motion(0.0, 1)
    _, rubbing = _released_motion(50.0, 1)
    assert free - rubbing == pytest.approx(50.0 * inverse_mass_bb, rel=1e-3)


def test_stiction_above_the_spring_force_keeps_the_released_base():
    """170 N of net spring force cannot beat 500 N of stiction.

    MuJoCo's frictionloss is a soft constraint: under a force below it the joint creeps slowly
    (about 9 mm/s here with the default solref), so "stuck" means a small fraction of the free motion.
    """
    stuck, _ = _released_motion(500.0, 300)
    free, _ = _released_motion(0.0, 300)
    hold = stuck.b_rest[0] - 0.075
    assert abs(stuck.b[0] - hold) < 0.05 * abs(free.b[0] - hold)


def test_viscous_guide_damps_like_a_damped_oscillator():
    viscous = 40.0
    plant = Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), guide_viscous_ns_per_m=viscous, guide_stiction_n=0.0)
    plant.reset(Q0, b=plant.b_rest + 0.03)
    mass, k = 18.4, 2260.0
    decay, omega_d = viscous / (2 * mass), math.sqrt(k / mass - (viscous / (2 * mass)) ** 2)
    error = 0.0
    for _ in range(3000):
        plant.set_torque(_locking_torque(plant))
        plant.step()
        t = plant.time_s
        closed = 0.03 * math.exp(-decay * t) * (math.cos(omega_d * t) + decay / omega_d * math.sin(omega_d * t))
        error = max(error, abs(plant.b[0] - plant.b_rest[0] - closed))
    assert error < 3e-4  # 1 % of the amplitude; undamped, the envelope would be 0.03 m off by 30 %


@pytest.mark.parametrize("kwargs", [{"guide_viscous_ns_per_m": -1.0}, {"guide_stiction_n": math.inf}])
def test_bad_guide_parameters_are_refused(kwargs):
    with pytest.raises(PlantError, match=next(iter(kwargs))):
        Plant(MODEL_GUIDE, LinearStiffness(2260.0, nb=1), **kwargs)


# ----- (h) timing ---------------------------------------------------------------------------------

def test_physics_step_is_control_period_over_substeps():
    plant = _frictionless_guide(control_dt_s=1e-3, substeps=3)
    assert plant.model.opt.timestep == pytest.approx(1.0 / 3000.0, rel=1e-12)
    plant.reset(Q0, time_s=2.0)
    for i in range(1, 11):
        plant.step()
        assert plant.time_s == pytest.approx(2.0 + i * 1e-3, abs=1e-12)
        assert plant.data.time == pytest.approx(plant.time_s, abs=1e-12)


def test_substeps_keep_the_equilibrium():
    plant = _frictionless_guide(control_dt_s=1e-3, substeps=4)
    plant.reset(Q0)
    _, arm = _dofs(plant)
    plant.set_torque(plant.data.qfrc_bias[arm])
    for _ in range(500):
        plant.step()
    np.testing.assert_allclose(plant.b, plant.b_rest, atol=1e-9)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"control_dt_s": 1e-3}, "substeps"), ({"control_dt_s": 0.0}, "control_dt_s"),
    ({"control_dt_s": math.nan}, "control_dt_s"), ({"substeps": 0}, "substeps"), ({"substeps": 1.5}, "substeps"),
])
def test_bad_timing_is_refused(kwargs, name):
    with pytest.raises(PlantError, match=name):
        _frictionless_guide(**kwargs)


# ----- construction, configuration, state -------------------------------------------------------

def test_plant_reads_the_model_with_mujoco():
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    assert (plant.nb, plant.n) == (3, 7)
    assert plant.base_joint_names == ["base_x", "base_y", "base_z"]
    assert plant.arm_joint_names == [f"joint{i}" for i in range(1, 8)]
    np.testing.assert_allclose(plant.base_axes, np.eye(3))
    assert plant.total_mass == pytest.approx(18.4)
    np.testing.assert_allclose(plant.marker_origin, [0.0, 0.0, 0.6])
    deflection = np.array([0.01, -0.02, 0.03])
    plant.reset(Q0, b=deflection)
    np.testing.assert_allclose(plant.marker_position(), plant.marker_origin + deflection)
    position, rotation = plant.ee_pose()
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert 0.6 < position[2] < 1.8
    np.testing.assert_allclose(plant.base_spring_force(), -2260.0 * deflection)


def test_reset_sets_the_state_and_refuses_bad_input():
    plant = Plant(MODEL_3D, LinearStiffness(2260.0))
    plant.set_torque(np.ones(7))
    plant.reset(Q0, b=[0.0, 0.0, -0.05], dq_m=np.arange(7.0), db=[0.1, 0.2, 0.3], time_s=1.5)
    np.testing.assert_array_equal(plant.q_m, Q0)
    np.testing.assert_array_equal(plant.dq_m, np.arange(7.0))
    np.testing.assert_array_equal(plant.db, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(plant.applied_torque, 0.0)
    assert plant.time_s == 1.5
    with pytest.raises(PlantError, match="outside"):
        plant.reset(np.full(7, 3.0))
    with pytest.raises(PlantError, match="b"):
        plant.reset(Q0, b=[0.0, 0.0])


def test_plant_from_config_builds_and_names_bad_keys():
    cfg = {"model_file": MODEL_GUIDE, "stiffness": {"type": "cubic", "k_n_per_m": 2260.0, "c_per_m2": 50.0},
           "control_dt_s": 1e-3, "substeps": 3, "guide_viscous_ns_per_m": 5.0, "guide_stiction_n": None}
    plant = plant_from_config(cfg)
    assert isinstance(plant.stiffness, CubicStiffness) and plant.substeps == 3
    base, _ = _dofs(plant)
    assert plant.model.dof_damping[base] == 5.0 and plant.model.dof_frictionloss[base] == 3.0
    with pytest.raises(PlantError, match="guide_stiffness"):
        plant_from_config(cfg | {"guide_stiffness": 1.0})
    with pytest.raises(PlantError, match="model_file"):
        plant_from_config({"stiffness": cfg["stiffness"]})
    with pytest.raises(PlantError, match="model_file"):
        plant_from_config(cfg | {"model_file": "no_such_robot.xml"})
    with pytest.raises(PlantError, match=r"miro_linear_guide\.urdf is a URDF; the simulation needs the MJCF"):
        plant_from_config(cfg | {"model_file": "miro_linear_guide.urdf"})
    with pytest.raises(ValueError, match=r"stiffness\.type"):
        plant_from_config(cfg | {"stiffness": {"type": "rubber"}})
    with pytest.raises(PlantError, match="stiffness"):
        Plant(MODEL_GUIDE, LinearStiffness(2260.0))  # 3 coordinates for a 1-DoF guide


def test_sim_bridge_does_not_import_the_controller():
    code = ("import sys, sim_bridge; print(' '.join(m for m in sys.modules if m.startswith('flexbase_control')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    forbidden = {m for m in loaded if m.split(".")[1:2] in (["laws"], ["coordinates"], ["estimation"])}
    assert not forbidden, f"sim_bridge imports {forbidden}"
    assert "flexbase_control.core.stiffness" in loaded


@pytest.mark.parametrize("substeps", [1, 3])
def test_what_is_read_between_steps_is_the_state_mujoco_forward_computes(substeps):
    """After step() every position- and velocity-dependent quantity belongs to the new state: the same as a
    fresh mj_forward of that state gives (the step computes it once, by mj_step1, not by an extra mj_forward)."""
    plant = Plant("miro_linear_guide.xml", LinearStiffness(2260.0, nb=1), substeps=substeps)
    plant.reset(plant.q_m, b=plant.b_rest + 0.02, dq_m=np.full(plant.n, 0.3))
    plant.add_ee_force(EEForce.constant(0.0, [5.0, 0.0, -3.0]))
    for _ in range(7):
        plant.set_torque(np.full(plant.n, 2.0))
        plant.step()
    fresh = mujoco.MjData(plant.model)
    fresh.qpos[:], fresh.qvel[:], fresh.time = plant.data.qpos, plant.data.qvel, plant.data.time
    mujoco.mj_forward(plant.model, fresh)
    for name in ("xpos", "xmat", "site_xpos", "site_xmat", "qfrc_bias", "qfrc_passive", "cvel", "cdof_dot", "M"):
        np.testing.assert_array_equal(getattr(plant.data, name), getattr(fresh, name), err_msg=name)
    momentum = plant.momentum()
    mujoco.mj_subtreeVel(plant.model, fresh)
    np.testing.assert_allclose(momentum, plant.base_axes.T @ (plant.total_mass * fresh.subtree_linvel[0]), rtol=1e-12)
