# SPDX-License-Identifier: BSD-3-Clause
"""The claim checks on synthetic figures: each one where the claim holds and where it does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexbase_control.study.claims import (
    OFF_AXIS_BASE_TOLERANCE,
    ClaimInputError,
    claim_a_base_damping,
    claim_b_base_along_z,
    claim_c_task_error_along_z,
    claim_d_release_order,
    claim_e_ivd_tuning,
)

OMEGA = math.sqrt(2260.0 / 18.4)
T = np.linspace(0.0, 15.0, 15001)
#: a whole number of periods, so that the RMS of a unit sinusoid is exactly 1/sqrt(2)
T_PERIODS = np.linspace(0.0, 20 * 2 * math.pi / OMEGA, 20000, endpoint=False)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def _decaying_response(amplitude_m: float, decay_per_s: float) -> np.ndarray:
    """Deflection of a resonantly forced damped oscillator after the onset (envelope -> F / (2 m sigma omega))."""
    return amplitude_m * (1.0 - np.exp(-decay_per_s * T)) * np.sin(OMEGA * T)


def _disturbance_metrics(decay_by_law: dict[str, float]) -> dict[str, dict]:
    """Metrics as compute_metrics names them, from synthetic resonant responses: more damping, less deflection."""
    metrics = {}
    force_over_mass = 10.0 / 18.4
    for law, decay in decay_by_law.items():
        d = _decaying_response(force_over_mass / (2.0 * decay * OMEGA), decay)
        metrics[law] = {"base_peak_deflection_m": float(np.abs(d).max()), "base_rms_deflection_m": _rms(d),
                        "diverged": False}
    return metrics


# ---- (a)

def test_a_holds_when_lvd_and_pa_damp_more():
    result = claim_a_base_damping(_disturbance_metrics({"ci": 0.11, "ivd": 0.07, "lvd": 3.4, "pa": 4.0}))
    assert result.held
    by_law = result.figures["by_law"]
    assert by_law["pa"]["base_rms_deflection_m"] < by_law["ci"]["base_rms_deflection_m"]


def test_a_does_not_hold_when_one_damping_law_is_worse_than_ci():
    result = claim_a_base_damping(_disturbance_metrics({"ci": 0.5, "ivd": 0.3, "lvd": 0.2, "pa": 4.0}))
    assert not result.held
    assert "Not held" in result.explanation


def test_a_counts_a_diverged_run_as_the_worst():
    metrics = _disturbance_metrics({"ci": 0.11, "ivd": 0.07, "lvd": 3.4, "pa": 4.0})
    metrics["ivd"]["diverged"] = True
    assert claim_a_base_damping(metrics).held
    metrics["pa"]["diverged"] = True
    assert not claim_a_base_damping(metrics).held


def test_a_needs_every_law():
    with pytest.raises(ClaimInputError, match="ivd"):
        claim_a_base_damping(_disturbance_metrics({"ci": 0.1, "lvd": 3.0, "pa": 4.0}))


# ---- (b), (c): ratios from synthetic signals against their closed form

def _axis_rms(off_axis_fraction: float, axes: tuple[str, str, str]) -> dict[str, float]:
    """RMS per axis of a motion along z with a fraction of it (in quadrature) along x and y."""
    z = np.sin(OMEGA * T_PERIODS)
    x = off_axis_fraction / math.sqrt(2.0) * np.cos(OMEGA * T_PERIODS)
    y = off_axis_fraction / math.sqrt(2.0) * np.sin(OMEGA * T_PERIODS + 1.0)
    return dict(zip(axes, (_rms(x), _rms(y), _rms(z)), strict=True))


BASE_AXES = ("base_x", "base_y", "base_z")


def test_b_holds_for_a_base_moving_along_z_and_reports_the_closed_form_ratio():
    rms = {"lvd": _axis_rms(0.03, BASE_AXES), "pa": _axis_rms(0.05, BASE_AXES),
           "ci": _axis_rms(0.6, BASE_AXES), "ivd": _axis_rms(0.4, BASE_AXES)}
    result = claim_b_base_along_z(rms)
    assert result.held
    # sqrt(x^2 + y^2) / z RMS of the synthetic motion is the fraction itself (all unit sinusoids)
    assert result.figures["off_axis_ratio"]["pa"] == pytest.approx(0.05, rel=1e-9)
    assert result.figures["others_off_axis"] == {"ci": True, "ivd": True}


def test_b_does_not_hold_when_pa_moves_sideways():
    rms = {"lvd": _axis_rms(0.03, BASE_AXES), "pa": _axis_rms(2.0 * OFF_AXIS_BASE_TOLERANCE, BASE_AXES)}
    result = claim_b_base_along_z(rms)
    assert not result.held
    assert result.figures["off_axis_ratio"]["pa"] == pytest.approx(0.2, rel=1e-9)


TASK_AXES = ("x_m", "y_m", "z_m")


def test_c_holds_when_the_task_error_is_mainly_along_z():
    result = claim_c_task_error_along_z({"lvd": _axis_rms(0.3, TASK_AXES), "pa": _axis_rms(0.2, TASK_AXES),
                                         "ci": _axis_rms(1.5, TASK_AXES)})
    assert result.held
    assert result.figures["others_off_axis"] == {"ci": True}


def test_c_does_not_hold_when_the_error_is_mostly_sideways():
    result = claim_c_task_error_along_z({"lvd": _axis_rms(0.9, TASK_AXES), "pa": _axis_rms(0.2, TASK_AXES)})
    assert not result.held


def test_c_with_no_error_along_z_is_infinitely_off_axis():
    result = claim_c_task_error_along_z({"lvd": {"x_m": 1e-3, "y_m": 0.0, "z_m": 0.0},
                                         "pa": {"x_m": 0.0, "y_m": 0.0, "z_m": 1e-3}})
    assert math.isinf(result.figures["off_axis_ratio"]["lvd"]) and not result.held


# ---- (d)

def test_d_holds_for_the_papers_order():
    result = claim_d_release_order({"ci": 2.5, "ivd": 1.8, "lvd": 1.75, "pa": 1.4})
    assert result.held
    assert result.figures["order_fastest_first"] == ["pa", "lvd", "ivd", "ci"]


def test_d_counts_not_settled_as_slowest():
    assert claim_d_release_order({"ci": None, "ivd": 1.8, "lvd": 1.8, "pa": 1.4}).held


def test_d_does_not_hold_when_pa_is_not_the_fastest():
    result = claim_d_release_order({"ci": 2.5, "ivd": 1.8, "lvd": 1.2, "pa": 1.4})
    assert not result.held
    assert result.figures["ci_slowest"] and not result.figures["pa_fastest"]


def test_d_does_not_hold_on_a_tie_or_when_ci_is_not_the_slowest():
    assert not claim_d_release_order({"ci": None, "ivd": None, "lvd": 1.8, "pa": 1.4}).held
    result = claim_d_release_order({"ci": 2.5, "ivd": 3.1, "lvd": 2.0, "pa": 1.4})
    assert not result.held and "IVD" in result.explanation


def test_d_treats_times_within_the_resolution_as_a_tie():
    times = {"ci": 2.5, "ivd": 1.8, "lvd": 1.8821, "pa": 1.8827}
    result = claim_d_release_order(times, resolution_s=0.05)
    assert not result.figures["pa_fastest"] and "LVD" in result.explanation
    assert claim_d_release_order({**times, "pa": 1.7}, resolution_s=0.05).held


# ---- (e): a two-mass model of base and arm, IVD's term on the arm

M_BASE, M_ARM, K_BASE = 10.2, 8.2, 2260.0
M_TOTAL = M_BASE + M_ARM
D_B = [0.0, 12.5, 25.0, 50.0, 100.0]


def _ivd_two_mass_decay(arm_frequency_rad_s: float, d_b: float) -> float:
    """Decay rate of the base mode of a base on a spring with an arm on an impedance (relative coordinate s).

    M [b, s]'' + D [b, s]' + K [b, s] = [0, D_b b'] with M = [[m, m_a], [m_a, m_a]]: IVD's
    torque M_1 M_2^+ D_b b_dot reduces to D_b b_dot on the arm's coordinate. Of the two
    oscillatory modes, the one that moves the base more (its base share) is the base mode.
    """
    k_arm = M_ARM * arm_frequency_rad_s**2
    d_arm = 2.0 * 0.2 * M_ARM * arm_frequency_rad_s
    M = np.array([[M_TOTAL, M_ARM], [M_ARM, M_ARM]])
    K = np.diag([K_BASE, k_arm])
    D = np.array([[0.0, 0.0], [-d_b, d_arm]])
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(M, K), -np.linalg.solve(M, D)]])
    values, vectors = np.linalg.eig(A)
    upper = values.imag > 0
    shares = np.abs(vectors[0, upper]) ** 2 * M_TOTAL / (np.abs(vectors[0, upper]) ** 2 * M_TOTAL
                                                          + np.abs(vectors[1, upper]) ** 2 * M_ARM)
    candidates = values[upper][shares > 0.3]
    return float(-candidates.real.max())


def _claim_e_for_arm_at(ratio: float):
    base_frequency = math.sqrt(K_BASE / M_TOTAL)
    arm_frequency = ratio * base_frequency
    decay = [_ivd_two_mass_decay(arm_frequency, d_b) for d_b in D_B]
    return claim_e_ivd_tuning(D_B, decay, base_frequency_rad_s=base_frequency,
                              arm_frequencies_rad_s=[arm_frequency], total_mass_kg=M_TOTAL, paper_d_b=25.0)


def test_e_holds_when_the_arm_shares_the_base_band():
    result = _claim_e_for_arm_at(1.0)
    assert result.held
    assert result.figures["shared_band"] and result.figures["hard_to_tune"]
    assert result.figures["paper_efficiency"] < 0.5


def test_e_does_not_hold_when_the_arm_is_far_below_the_base_band():
    """A compliant arm is an inertia at the base frequency: IVD's term then damps the base like D_b."""
    result = _claim_e_for_arm_at(0.1)
    assert not result.figures["shared_band"]
    assert result.figures["monotone"] and result.figures["unstable_from_d_b"] is None
    # the free arm leaves the base mass m_b, so the damper adds D_b / (2 m_b) > D_b / (2 m): efficiency > 1
    assert result.figures["paper_efficiency"] > 1.0
    assert not result.held


def test_e_does_not_hold_for_an_ideal_damper_even_in_a_shared_band():
    decay = [0.1 + d_b / (2.0 * M_TOTAL) for d_b in D_B]
    result = claim_e_ivd_tuning(D_B, decay, base_frequency_rad_s=11.0, arm_frequencies_rad_s=[12.0],
                                total_mass_kg=M_TOTAL, paper_d_b=25.0)
    assert result.figures["shared_band"] and result.figures["paper_efficiency"] == pytest.approx(1.0)
    assert not result.held


def test_e_refuses_inputs_it_cannot_judge():
    with pytest.raises(ClaimInputError, match="start at 0"):
        claim_e_ivd_tuning([5.0, 25.0], [0.1, 0.2], base_frequency_rad_s=11.0, arm_frequencies_rad_s=[12.0],
                           total_mass_kg=18.4, paper_d_b=25.0)
    with pytest.raises(ClaimInputError, match="paper_d_b"):
        claim_e_ivd_tuning([0.0, 20.0], [0.1, 0.2], base_frequency_rad_s=11.0, arm_frequencies_rad_s=[12.0],
                           total_mass_kg=18.4, paper_d_b=25.0)
    with pytest.raises(ClaimInputError, match="arm_frequencies"):
        claim_e_ivd_tuning([0.0, 25.0], [0.1, 0.2], base_frequency_rad_s=11.0, arm_frequencies_rad_s=[],
                           total_mass_kg=18.4, paper_d_b=25.0)


def test_results_are_json_ready():
    import json

    result = claim_d_release_order({"ci": None, "ivd": 1.8, "lvd": 1.8, "pa": 1.4})
    text = json.dumps(result.to_json(), allow_nan=False)
    assert '"held": true' in text
