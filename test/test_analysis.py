# SPDX-License-Identifier: BSD-3-Clause
"""Metrics from bags: settling time and damping of a known oscillator, task error, effort, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest
from matplotlib.image import imread
from scipy.integrate import quad
from scipy.optimize import brentq

from flexbase_control.bag import DDS_LOST_KEY, BagWriter
from flexbase_control.cli.analyze import main
from flexbase_control.core.model import RobotModel
from flexbase_control.study.analysis import (
    FACT_KEYS,
    AnalysisError,
    compute_metrics,
    log_decrement,
    settling_time,
)
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_BASE_TRUTH

GUIDE = "miro_linear_guide.xml"
Q_D = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0])
B_REST = -0.08
LIMITS = np.array([82.0, 82.0, 45.0, 45.0, 28.0, 10.0, 10.0])
S_GUIDE = np.array([[0.0], [0.0], [1.0]])

# the damped base oscillation x(tau) = A exp(-zeta w tau) cos(w_d tau - psi), tau = t - t_start
AMPLITUDE = 0.075
ZETA = 0.06
OMEGA = math.sqrt(2260.0 / 18.4)
OMEGA_D = OMEGA * math.sqrt(1.0 - ZETA**2)
SIGMA = ZETA * OMEGA


def oscillation(tau, psi, amplitude=AMPLITUDE):
    return amplitude * np.exp(-SIGMA * tau) * np.cos(OMEGA_D * tau - psi)


def last_exit(psi, band, amplitude=AMPLITUDE):
    """The true last time |x| falls through the band: after the last extremum of x above it, the root
    of |x| = band before the next zero of x (|x| is monotone there)."""
    phase = math.atan(SIGMA / OMEGA_D)  # extrema at w_d tau = psi + k pi - phase, zeros at psi + k pi + pi/2
    k = 0 if psi - phase > 0 else 1
    last = None
    while abs(oscillation((psi + k * math.pi - phase) / OMEGA_D, psi, amplitude)) > band:
        last = k
        k += 1
    start = (psi + last * math.pi - phase) / OMEGA_D
    stop = (psi + last * math.pi + math.pi / 2) / OMEGA_D
    return brentq(lambda tau: abs(oscillation(tau, psi, amplitude)) - band, start, stop, xtol=1e-13)


def facts(**changes):
    values = {"law": "pa", "scenario": "release", "model_file": GUIDE, "b_rest_m": [B_REST],
              "base_axes": S_GUIDE.tolist(), "q_desired_rad": Q_D.tolist(), "effort_limits_nm": LIMITS.tolist(),
              "t_start_s": 0.5, "diverged": "false", "stiffness": {"type": "linear", "k_n_per_m": 2260.0}}
    values.update(changes)
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items() if v is not None}


def write_run(path, t_base, b, *, custom=None, base_topics=(TOPIC_BASE_TRUTH,), t_joint=None, q_m=None,
              t_tau=None, tau=None, joint_effort=None):
    """A bag of a linear-guide run: base b (k,) along z, arm joints q_m (k, 7), commands tau (k, 7)."""
    with BagWriter(path, custom_data=custom) as bag:
        for i, t in enumerate(t_base):
            for topic in base_topics:
                bag.odometry(topic, t, S_GUIDE[:, 0] * b[i], np.zeros(3))
        if t_joint is not None:
            names = [f"joint{j}" for j in range(1, 8)]
            for i, t in enumerate(t_joint):
                bag.joint_state(t, names, q_m[i], np.zeros(7), None if joint_effort is None else joint_effort[i])
        if t_tau is not None:
            for i, t in enumerate(t_tau):
                bag.effort_command(t, tau[i])
    return path


T_START = 0.5
PEAK_TAU = np.array([41.0, -20.0, 9.0, 0.0, 14.0, 9.0, -3.0])  # ratios .5 .24 .2 0 .5 .9 .3


def release_bag(path, *, duration_s=10.0, t0=0.0, custom=None, base_topics=(TOPIC_BASE_TRUTH,)):
    """The base held A below its rest point until t_start, then x = -A e^(-sigma tau) cos(w_d tau); 1 kHz."""
    t = t0 + np.arange(round((T_START + duration_s) * 1000) + 1) * 1e-3
    tau = t - t0 - T_START
    b = B_REST - np.where(tau < 0, AMPLITUDE, oscillation(np.maximum(tau, 0.0), 0.0))
    t_joint = t[::5]                                   # 200 Hz, on base sample instants
    q_m = np.tile(Q_D, (t_joint.size, 1))
    shape = np.sin(np.linspace(0.0, 3.0 * np.pi, t_joint.size))[:, None]
    tau_cmd = PEAK_TAU * shape / np.abs(shape).max()
    return write_run(path, t, b, custom=facts() if custom is None else custom, base_topics=base_topics,
                     t_joint=t_joint, q_m=q_m, t_tau=t_joint, tau=tau_cmd)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    path = release_bag(tmp_path_factory.mktemp("release") / "pa_release")
    return path, compute_metrics(path)


def test_settling_time_of_a_released_oscillator_matches_the_closed_form(release):
    _, m = release
    assert m["source_topic"] == "base_truth" and m["scenario"] == "release"
    assert m["base_initial_deflection_m"] == pytest.approx(AMPLITUDE, rel=1e-12)
    assert m["base_settling_band_m"] == pytest.approx(0.02 * AMPLITUDE, rel=1e-12)
    expected = last_exit(0.0, 0.02 * AMPLITUDE)
    assert 3.0 < expected < 9.0
    assert m["base_settling_time_s"] == pytest.approx(expected, rel=0.01)
    assert m["base_settling_time_1mm_s"] == pytest.approx(last_exit(0.0, 1e-3), rel=0.01)
    assert m["not_settled"] is False and m["not_settled_1mm"] is False
    assert m["base_peak_deflection_m"] == pytest.approx(AMPLITUDE, rel=1e-9)
    mean_square = quad(lambda s: oscillation(s, 0.0) ** 2, 0.0, 10.0, limit=400)[0] / 10.0
    assert m["base_rms_deflection_m"] == pytest.approx(math.sqrt(mean_square), rel=0.01)
    assert m["diverged"] is False and m["t_start_s"] == T_START


def test_log_decrement_recovers_the_damping_ratio(release):
    _, m = release
    assert m["base_damping_ratio_log_decrement"] == pytest.approx(ZETA, rel=0.01)
    assert m["base_damped_frequency_hz"] == pytest.approx(OMEGA_D / (2 * math.pi), rel=0.01)
    assert m["base_damping_peak_count"] >= 10
    assert m["base_dominant_axis"] == "base_z"


def test_task_error_is_zero_relative_to_the_base_and_the_deflection_in_the_inertial_frame(release):
    _, m = release
    assert m["task_position_error_rms_m"] == pytest.approx(0.0, abs=1e-12)
    assert m["task_orientation_error_rms_rad"] == pytest.approx(0.0, abs=1e-7)
    assert m["task_elbow_error_rms_rad"] == 0.0
    inertial = m["task_error_per_coordinate"]["inertial_frame"]
    t_joint = np.arange(0.0, 10.0 + 1e-9, 5e-3)   # joint samples after t_start
    expected = np.sqrt(np.mean(oscillation(t_joint, 0.0) ** 2))
    assert inertial["z_m"]["rms"] == pytest.approx(expected, rel=1e-9)
    assert inertial["x_m"]["max_abs"] == pytest.approx(0.0, abs=1e-12)
    assert m["task_position_error_inertial_rms_m"] == pytest.approx(expected, rel=1e-9)


def test_max_effort_ratio_and_peak_torque_per_joint(release):
    _, m = release
    assert m["effort_topic"] == "/effort_controller/commands"
    assert m["max_effort_ratio"] == pytest.approx(0.9, rel=1e-12)
    assert m["max_effort_ratio_joint"] == "joint6"
    assert list(m["peak_effort_nm"]) == [f"joint{j}" for j in range(1, 8)]
    np.testing.assert_allclose(list(m["peak_effort_nm"].values()), np.abs(PEAK_TAU), rtol=1e-12)


def test_disturbance_band_is_two_percent_of_the_peak_excursion(tmp_path):
    """Base at rest, then x = A e^(-sigma tau) sin(w_d tau): the band follows the peak, not x(t_start) = 0."""
    t = np.arange(9001) * 1e-3
    tau = t - 1.0
    b = B_REST + np.where(tau < 0, 0.0, oscillation(np.maximum(tau, 0.0), math.pi / 2, 0.01))
    path = write_run(tmp_path / "lvd", t, b, custom=facts(law="lvd", scenario="disturbance", t_start_s=1.0))
    m = compute_metrics(path)
    phase = math.atan(SIGMA / OMEGA_D)
    peak = abs(oscillation((math.pi / 2 - phase) / OMEGA_D, math.pi / 2, 0.01))
    # the largest sample, at most (w dt)^2 / 8 below the continuous peak
    assert m["base_peak_deflection_m"] == pytest.approx(peak, rel=1e-4)
    assert m["base_settling_band_m"] == pytest.approx(0.02 * peak, rel=1e-4)
    assert m["base_settling_time_s"] == pytest.approx(last_exit(math.pi / 2, 0.02 * peak, 0.01), rel=0.01)
    # never 1 mm away after the first few swings, and the 1 mm band is left much earlier
    assert m["base_settling_time_1mm_s"] == pytest.approx(last_exit(math.pi / 2, 1e-3, 0.01), rel=0.01)
    assert m["task_position_error_rms_m"] is None     # no joint states in this bag
    assert any("joint_states" in w for w in m["warnings"])


def test_falls_back_to_the_base_estimate_and_says_so(tmp_path):
    path = release_bag(tmp_path / "estimate_only", duration_s=7.0, base_topics=(TOPIC_BASE_STATE,))
    m = compute_metrics(path)
    assert m["source_topic"] == "base_state" and m["base_topic"] == TOPIC_BASE_STATE
    assert any(TOPIC_BASE_TRUTH in w and TOPIC_BASE_STATE in w for w in m["warnings"])
    assert m["base_settling_time_s"] == pytest.approx(last_exit(0.0, 0.02 * AMPLITUDE), rel=0.01)
    # with both topics recorded the truth is used
    both = release_bag(tmp_path / "both", duration_s=1.0, base_topics=(TOPIC_BASE_TRUTH, TOPIC_BASE_STATE))
    assert compute_metrics(both)["source_topic"] == "base_truth"


def test_not_settled_within_the_bag_is_null_and_flagged(tmp_path):
    m = compute_metrics(release_bag(tmp_path / "short", duration_s=2.0))
    assert m["base_settling_time_s"] is None and m["not_settled"] is True
    assert m["base_peak_deflection_m"] == pytest.approx(AMPLITUDE)


def _static_run(tmp_path, name, q_m, b=B_REST, **custom):
    t = np.arange(21) * 1e-3
    write_run(tmp_path / name, t, np.full(t.size, b), custom=facts(t_start_s=0.0, **custom),
              t_joint=t, q_m=np.tile(q_m, (t.size, 1)))
    return compute_metrics(tmp_path / name)


def _means(m, frame):
    return np.array([v["mean"] for v in m["task_error_per_coordinate"][frame].values()])


def test_task_error_of_known_joint_offsets(tmp_path):
    robot = RobotModel(GUIDE)
    data = robot.model.createData()
    q_full_d = robot.full_q([B_REST], Q_D)
    pin.framesForwardKinematics(robot.model, data, q_full_d)
    ee_d = data.oMf[robot.ee_frame_id].translation.copy()
    delta = 0.1

    # base deflected by 1 cm, arm at q_d: nothing relative to the base, the deflection in the world
    m = _static_run(tmp_path, "deflected", Q_D, b=B_REST + 0.01)
    np.testing.assert_allclose(_means(m, "base_frame"), 0.0, atol=1e-12)
    np.testing.assert_allclose(_means(m, "inertial_frame"), [0, 0, 0.01, 0, 0, 0, 0], atol=1e-12)

    # joint7 turns the flange about its own axis, on which the ee site lies: a pure rotation by delta
    m = _static_run(tmp_path, "wrist", Q_D + delta * np.eye(7)[6])
    assert m["task_orientation_error_rms_rad"] == pytest.approx(delta, rel=1e-9)
    assert m["task_position_error_rms_m"] == pytest.approx(0.0, abs=1e-12)
    joint7 = robot.model.getJointId("joint7")
    axis7 = data.oMi[joint7].rotation[:, 2]
    np.testing.assert_allclose(_means(m, "inertial_frame")[3:6], math.sin(delta / 2) * axis7, atol=1e-12)

    # joint2 swings the ee on a circle about the joint2 axis: chord 2 sin(delta/2) r_perp
    q2 = Q_D + delta * np.eye(7)[1]
    m = _static_run(tmp_path, "shoulder", q2)
    joint2 = robot.model.getJointId("joint2")
    origin, axis = data.oMi[joint2].translation, data.oMi[joint2].rotation[:, 1]
    lever = ee_d - origin
    r_perp = np.linalg.norm(lever - (lever @ axis) * axis)
    assert m["task_position_error_rms_m"] == pytest.approx(2 * math.sin(delta / 2) * r_perp, rel=1e-9)
    assert m["task_orientation_error_rms_rad"] == pytest.approx(delta, rel=1e-9)
    pin.framesForwardKinematics(robot.model, data, robot.full_q([B_REST], q2))
    moved = data.oMf[robot.ee_frame_id].translation - ee_d
    np.testing.assert_allclose(_means(m, "base_frame")[:3], moved, atol=1e-12)
    np.testing.assert_allclose(_means(m, "inertial_frame")[:3], moved, atol=1e-12)

    # the elbow coordinate of the task is joint3
    m = _static_run(tmp_path, "elbow", Q_D + delta * np.eye(7)[2], diverged="true")
    assert m["task_elbow_error_rms_rad"] == pytest.approx(delta, rel=1e-12)
    assert m["task_error_per_coordinate"]["base_frame"]["elbow_rad"]["mean"] == pytest.approx(delta)
    assert m["diverged"] is True


def test_a_bag_without_scenario_facts_uses_the_options_and_says_which_were_missing(tmp_path):
    epoch = 1.7e9  # a real robot's wall-clock stamps
    bag = release_bag(tmp_path / "robot_run", duration_s=8.0, t0=epoch, custom={})
    out = tmp_path / "out"
    argv = [str(bag), "--out", str(out), "--model", GUIDE, "--q-desired", ",".join(map(str, Q_D)),
            "--b-rest", str(B_REST), "--effort-limits", json.dumps(LIMITS.tolist()), "--scenario", "release",
            "--t-start-after-first", str(T_START)]
    assert main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())["robot_run"]
    assert m["facts_missing_from_bag"] == list(FACT_KEYS)
    assert m["facts_source"]["b_rest_m"] == "option" and m["facts_source"]["law"] == "derived: bag name"
    assert any("lacks" in w and "taken from options" in w and "t_start_s" in w for w in m["warnings"])
    assert m["t_start_s"] == pytest.approx(epoch + T_START, abs=1e-6)
    assert m["base_settling_time_s"] == pytest.approx(last_exit(0.0, 0.02 * AMPLITUDE), rel=0.01)
    assert m["max_effort_ratio"] == pytest.approx(0.9)
    assert m["task_position_error_rms_m"] == pytest.approx(0.0, abs=1e-12)

    # without options: what can be derived is, with a warning for each
    bare = compute_metrics(bag)
    assert bare["scenario"] == "release" and bare["task_position_error_rms_m"] is None
    # no base axes either: the base is taken along the world axes, z carries the guide
    assert bare["facts"]["base_axes"] == np.eye(3).tolist()
    np.testing.assert_allclose(bare["facts"]["b_rest_m"], [0.0, 0.0, B_REST], atol=5e-4)
    assert any("model_file" in w for w in bare["warnings"])
    assert any("rest point" in w for w in bare["warnings"])
    assert bare["max_effort_ratio"] is None and bare["peak_effort_nm"]["joint_index_5"] == pytest.approx(9.0)

    # with a model and a spring, the rest point is where the spring carries the robot's weight
    sprung = compute_metrics(bag, {"model_file": GUIDE, "stiffness": {"type": "linear", "k_n_per_m": 2260.0}})
    weight = RobotModel(GUIDE).weight_on_base()
    assert sprung["facts"]["b_rest_m"] == pytest.approx(list(weight / 2260.0), rel=1e-9)
    assert sprung["facts_source"]["b_rest_m"].startswith("derived: rest point")
    assert sprung["facts"]["base_axes"] == S_GUIDE.tolist()


def test_cli_writes_metrics_json_keyed_by_law_and_figures(release, tmp_path):
    pa_bag, _ = release
    t = np.arange(3001) * 1e-3
    lvd_bag = write_run(tmp_path / "lvd_bag", t, B_REST - 0.01 * np.exp(-3 * t) * np.cos(OMEGA_D * t),
                        custom=facts(law="lvd", t_start_s=0.0))
    out = tmp_path / "report"
    assert main([str(pa_bag), str(lvd_bag), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"pa", "lvd"}
    required = {"base_settling_time_s", "base_settling_time_1mm_s", "base_peak_deflection_m",
                "task_position_error_rms_m", "task_orientation_error_rms_rad", "max_effort_ratio", "diverged",
                "source_topic", "warnings", "base_damping_ratio_log_decrement", "peak_effort_nm"}
    assert required <= set(metrics["pa"]) and required <= set(metrics["lvd"])
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["lvd_base_deflection.png", "pa_base_deflection.png", "pa_task_error.png"]
    for name in pngs:
        raw = (out / name).read_bytes()
        assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 10_000
        assert imread(out / name)[..., :3].std() > 0.01  # something was drawn


@pytest.mark.parametrize("zeta", [0.02, 0.3])
def test_log_decrement_formula_holds_for_light_and_heavy_damping(zeta):
    """At zeta = 0.3 the exact zeta = delta / sqrt(4 pi^2 + delta^2) and the small-damping
    delta / (2 pi) differ by 5 %: the test tells them apart."""
    omega_d = OMEGA * math.sqrt(1.0 - zeta**2)
    t = np.arange(0.0, 8.0, 1e-3)
    x = 0.05 * np.exp(-zeta * OMEGA * t) * np.cos(omega_d * t + 0.3)
    result = log_decrement(t, x)
    assert result["zeta"] == pytest.approx(zeta, rel=1e-3)
    assert result["damped_frequency_hz"] == pytest.approx(omega_d / (2 * math.pi), rel=1e-3)


def test_signal_helpers_edge_cases():
    t = np.linspace(0.0, 1.0, 101)
    assert settling_time(t, np.full(101, 1e-4), 1e-3, 0.0) == 0.0
    assert settling_time(t, np.full(101, 1.0), 1e-3, 0.0) is None
    ramp = 1.0 - t                                  # leaves the band 0.5 exactly at t = 0.5
    assert settling_time(t, ramp, 0.5, 0.2, min_dwell_s=0.4) == pytest.approx(0.3, abs=1e-12)
    # a record that ends soon after the exit has not shown that the base settled
    assert settling_time(t, ramp, 0.5, 0.2, min_dwell_s=0.6) is None
    overdamped = log_decrement(t, np.exp(-5 * t))
    assert overdamped["zeta"] is None and overdamped["peak_count"] == 0


def test_a_bag_whose_recorder_lost_messages_says_so_in_its_metrics(tmp_path):
    """The recorder node keeps the losses DDS reported in custom_data; metrics of such a bag describe the messages
    kept, not the run, and must say so."""
    whole = compute_metrics(release_bag(tmp_path / "whole", duration_s=1.0))
    assert whole["messages_lost"] == 0 and not any("lost" in w for w in whole["warnings"])
    lost = {"/joint_states": 12, "/flexbase/sim/base_truth": 4, "/diagnostics": 0}
    lossy = release_bag(tmp_path / "lossy", duration_s=1.0, custom={**facts(), DDS_LOST_KEY: json.dumps(lost)})
    m = compute_metrics(lossy)
    assert m["messages_lost"] == 16
    warning = next(w for w in m["warnings"] if "lost" in w)
    assert "16 messages" in warning and "incomplete bag" in warning
    assert "/joint_states" in warning and "/diagnostics" not in warning  # topics that lost none are not named
    garbled = release_bag(tmp_path / "garbled", duration_s=1.0, custom={**facts(), DDS_LOST_KEY: "some"})
    with pytest.raises(AnalysisError, match=DDS_LOST_KEY):
        compute_metrics(garbled)


def test_bad_facts_and_options_are_refused(tmp_path):
    bag = release_bag(tmp_path / "bag", duration_s=1.0)
    with pytest.raises(AnalysisError, match="unknown keys"):
        compute_metrics(bag, {"t_begin": 1.0})
    with pytest.raises(AnalysisError, match="t_start_s"):
        compute_metrics(bag, {"t_start_s": 50.0})
    with pytest.raises(AnalysisError, match="scenario"):
        compute_metrics(bag, {"scenario": "earthquake"})
    with pytest.raises(AnalysisError, match="b_rest_m"):
        compute_metrics(bag, {"b_rest_m": [0.0, 0.0]})
    bad = release_bag(tmp_path / "bad", duration_s=1.0, custom=facts(q_desired_rad="[0.1, oops]"))
    with pytest.raises(AnalysisError, match="q_desired_rad"):
        compute_metrics(bad)
    assert main([str(bag), "--out", str(tmp_path / "o"), "--t-start", "99"]) == 2
