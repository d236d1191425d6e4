# SPDX-License-Identifier: BSD-3-Clause
"""flexbase-sweep: in-memory metrics against the bag pipeline, the linearisation against MuJoCo, the CLI."""

from __future__ import annotations

import dataclasses
import json

import matplotlib.image
import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import expm

from flexbase_control.cli.sweep import main
from flexbase_control.study.analysis import compute_metrics
from flexbase_control.study.experiment import Scenario, run_offline
from flexbase_control.study.linear import closed_loop_matrix, linearize
from flexbase_control.study.sweep import best_point, simulate

COMPARED = ("base_peak_deflection_m", "base_rms_deflection_m", "base_initial_deflection_m",
            "task_position_error_rms_m", "task_position_error_inertial_max_m", "task_orientation_error_rms_rad",
            "max_effort_ratio")


@pytest.fixture(scope="module")
def release() -> Scenario:
    return Scenario.load("release")


def test_in_memory_metrics_equal_those_of_the_bag_of_the_same_run(release, tmp_path):
    """simulate() skips the bag; the metrics must be those compute_metrics reads from run_offline's bag."""
    outcome = simulate(release, "ci", duration_s=1.0, state_source="truth")
    bag = run_offline(release, "ci", tmp_path, duration_s=1.0, state_source="truth").bag
    from_bag = compute_metrics(bag)
    for key in COMPARED:
        assert outcome.metrics[key] == pytest.approx(from_bag[key], rel=1e-7, abs=1e-12), key
    assert outcome.metrics["base_settling_time_s"] == from_bag["base_settling_time_s"]
    per_axis = outcome.metrics["task_error_per_coordinate"]["inertial_frame"]
    for axis, values in from_bag["task_error_per_coordinate"]["inertial_frame"].items():
        assert per_axis[axis]["rms"] == pytest.approx(values["rms"], rel=1e-7, abs=1e-12), axis


def _start_at_gravity_torque(loop) -> None:
    """Begin with the arm's gravity torque applied, as after a long hold: the plant and the guard start at
    zero torque, and the rate limit would let the arm sag and ring for the first cycles."""
    robot = loop.robot
    q = robot.full_q(loop.plant.b, loop.plant.q_m)
    gravity = pin.computeGeneralizedGravity(robot.model, robot.create_data(), q)[robot.nb:]
    loop.core.guard.reset(gravity)
    loop.plant.set_torque(gravity)


def _free_release(scenario: Scenario, offset_m: float, viscous_ns_per_m: float = 0.0) -> Scenario:
    """The guide without stiction (and with the given viscous friction), the base let go at t = 0 from an offset."""
    bridge = {**scenario.bridge, "guide_viscous_ns_per_m": viscous_ns_per_m, "guide_stiction_n": 0.0,
              "initial.base_offset_m": [offset_m], "release.time_s": 0.0}
    return dataclasses.replace(scenario, bridge=bridge)


@pytest.mark.parametrize("law, viscous", [("ci", 0.0), ("ivd", 0.0), ("pa", 0.0), ("ivd", 31.3)])
def test_linearisation_predicts_the_mujoco_response_to_a_small_release(release, law, viscous):
    """x(t) = expm(A t) x(0) of the pinocchio linearisation against the MuJoCo plant under the same law.

    A 2 mm release keeps the loop linear; CI's response beats (two base-arm modes share the
    band), PA's uses the momentum and the transformation T, so both exercise the whole loop;
    IVD once with the guide's viscous friction, which the linearisation includes.
    """
    offset, duration = -0.002, 2.0
    scenario = _free_release(release, offset, viscous)
    outcome = simulate(scenario, law, duration_s=duration, state_source="truth",
                       controller_params={"enable.mode": "always"}, keep_run=True,
                       loop_hook=_start_at_gravity_torque)
    t, deflection = outcome.run.base_t_s, outcome.run.deflection_m[:, 0]
    system = closed_loop_matrix(scenario, law)
    x0 = np.zeros(system.A.shape[0])
    x0[0] = offset
    step = t[1] - t[0]
    transition = expm(system.A * step)
    predicted = np.empty_like(deflection)
    x = x0
    for k in range(t.size):
        predicted[k] = x[0]
        x = transition @ x
    assert np.abs(deflection - predicted).max() < 0.01 * abs(offset)
    assert np.abs(deflection[t > 1.0]).max() > 0.05 * abs(offset)  # still moving: the comparison means something


def test_locked_base_modes_are_the_limit_of_a_stiff_spring(release):
    """Locking the base must equal the free system on a spring stiff enough to stop it (k = 1e9 N/m)."""
    stiff = dataclasses.replace(release, bridge={**release.bridge, "stiffness.k_n_per_m": 1e9})
    locked = linearize(release, "ci", lock_base=True)
    free = linearize(stiff, "ci")
    locked_eig = [m.eigenvalue for m in locked.modes if m.eigenvalue.imag > 0][:4]
    free_eig = [m.eigenvalue for m in free.modes if 0 < m.eigenvalue.imag < 1000]
    for value in locked_eig:
        assert min(abs(value - other) for other in free_eig) < 1e-3 * abs(value)
    assert locked.base_modes == {} and locked.equilibrium_residual < 1e-9


def test_best_point_excludes_diverged_saturated_unstable_and_unsettled_runs():
    points = [{"value": 1.0, "diverged": True, "base_settling_time_s": 0.5, "max_effort_ratio": 0.5},
              {"value": 2.0, "diverged": False, "base_settling_time_s": 0.6, "max_effort_ratio": 1.0},
              {"value": 3.0, "diverged": False, "base_settling_time_s": None, "max_effort_ratio": 0.2,
               "base_rms_deflection_m": 0.001},
              {"value": 4.0, "diverged": False, "base_settling_time_s": 1.9, "max_effort_ratio": 0.9,
               "base_rms_deflection_m": 0.01},
              {"value": 5.0, "diverged": False, "base_settling_time_s": 2.1, "max_effort_ratio": 0.3,
               "base_rms_deflection_m": 0.005},
              {"value": 6.0, "diverged": False, "base_settling_time_s": 0.2, "max_effort_ratio": 0.3,
               "base_rms_deflection_m": 0.0001, "linear": {"stable": False}}]
    assert best_point(points, "release")["value"] == 4.0
    assert best_point(points, "disturbance")["value"] == 3.0
    assert best_point(points[:2], "release") is None


@pytest.mark.parametrize("argv, message", [
    (["--law", "pa", "--param", "pa.kp", "--values", "1"], "unknown gain"),
    (["--law", "pa", "--param", "lvd.kb_n_per_m", "--values", "1"], "not a gain of pa"),
    (["--law", "ivd", "--param", "ivd.d_b_ns_per_m", "--values", "10,-1"], "must be >= 0"),
    (["--law", "pa", "--param", "pa.kr_n_per_m", "--values", "0"], "must be > 0"),
    (["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0.001,abc"], "not a number"),
    (["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0.001,0.001"], "listed twice"),
    (["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0.001", "--jobs", "0"], "--jobs"),
    (["--law", "mpc", "--param", "pa.kp_s_per_kg", "--values", "0.001"], "invalid choice"),
])
def test_bad_options_exit_with_code_2_and_name_the_problem(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_sweep_of_pa_momentum_gain_in_two_processes(tmp_path):
    """K_p is what damps the base in PA (eq. 20): more of it, less base motion and a faster base mode."""
    out = tmp_path / "sweep"
    assert main(["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0,0.0032", "--duration", "1.2",
                 "--jobs", "2", "--out", str(out)]) == 0
    result = json.loads((out / "sweep.json").read_text())
    assert result["law"] == "pa" and result["param"] == "pa.kp_s_per_kg" and result["scenario"] == "release"
    low, high = sorted(result["points"], key=lambda p: p["value"])
    assert not low["diverged"] and not high["diverged"]
    assert high["base_rms_deflection_m"] < low["base_rms_deflection_m"]
    assert high["linear"]["base_decay_rate_per_s"] > low["linear"]["base_decay_rate_per_s"] + 0.5
    assert result["best"] is None  # 1.2 s: no run has settled and stayed settled
    image = matplotlib.image.imread(out / "sweep.png")
    assert image.shape[0] > 400 and image[..., :3].std() > 0.01
