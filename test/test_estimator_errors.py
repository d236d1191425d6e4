# SPDX-License-Identifier: BSD-3-Clause
"""Estimator errors per phase against the truth (study/estimator_errors.py), and the jump-following filter.

The first tests check the computation on made-up signals whose errors are known. The scenario
tests then run it, through ``flexbase-analyze`` on the bags of offline runs, on the release
scenario, the disturbance scenario (its onset moved to 1 s to keep the run short), a steady
oscillation and a plant whose masses and spring differ from the filter's model, each with the
default filter (the IMM of flexbase_control/core/estimation_jumps.py with the static start) and with
the filter without either (jump_model none, static_start_s 0). The targets are those of
docs/estimator.md. Run with ``-s`` for the tables.
"""

from __future__ import annotations

import copy
import json

import mujoco
import numpy as np
import pytest

from flexbase_control.cli import analyze
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.study import estimator_errors as ee
from flexbase_control.study import experiment
from flexbase_control.study.experiment import Scenario, run_offline

#: the filter before jump models and the static start
PLAIN = {"jump_model": "none", "static_start_s": 0.0}
#: targets (docs/estimator.md): release scenario, estimated state, against the truth
HOLD_B_DOT_MAX = 5e-3
AFTER_START_B_MAX, AFTER_START_B_DOT_MAX = 1.0e-3, 40e-3
WHOLE_B_MAX, WHOLE_B_DOT_MAX = 0.3e-3, 12e-3
MISMATCH_B_MAX, MISMATCH_B_DOT_MAX = 0.5e-3, 20e-3
MASS_SCALE, SPRING_SCALE = 1.15, 1.10
#: the plant's excitation onset and the run length of the shortened disturbance scenario
DISTURBANCE_START_S, DISTURBANCE_RUN_S = 1.0, 3.0
RELEASE_RUN_S = 4.0


# ---------------------------------------------------------------------------- the computation


def test_phase_windows_follow_the_definitions():
    w = ee.phase_windows(0.0, 4.0, 0.5, 1.2)
    assert w["hold"] == (ee.START_UP_S, 0.5)
    assert w["after_start"] == (0.5, 0.5 + ee.AFTER_START_S)
    assert w["settling"] == (0.5 + ee.AFTER_START_S, 1.7)
    assert w["steady"] == (1.7, 4.0)
    assert w["whole"] == (ee.START_UP_S, 4.0)
    unsettled = ee.phase_windows(0.0, 4.0, 0.5, None)
    assert unsettled["steady"] is None and unsettled["settling"] == (0.5 + ee.AFTER_START_S, 4.0)
    # settled within the first 200 ms: no settling phase, steady from the end of the transient
    quick = ee.phase_windows(0.0, 4.0, 0.5, 0.1)
    assert quick["settling"] is None and quick["steady"] == (0.5 + ee.AFTER_START_S, 4.0)
    assert ee.phase_windows(0.0, 4.0, 0.0, None)["hold"] is None  # starts at once: no hold


def test_phase_errors_recover_known_errors():
    """An estimate off by a known amount per phase, the truth sampled at other stamps (interpolated exactly:
    linear in t), gives that amount back as rms, max and mean."""
    t_truth = np.arange(0.0, 2.0005, 1e-3)
    t_est = np.arange(0.0002, 2.0, 1e-3)
    slope = np.array([0.01, -0.02])
    truth = {"b": np.outer(t_truth, slope), "b_dot": np.tile(slope, (t_truth.size, 1))}
    offsets = {"hold": np.array([1e-3, 0.0]), "after_start": np.array([0.0, -2e-3]),
               "settling": np.array([3e-4, 4e-4]), "steady": np.array([-1e-4, 0.0])}
    windows = ee.phase_windows(float(t_est[0]), float(t_est[-1]), 0.5, 0.8)
    error = np.zeros((t_est.size, 2))
    for name, offset in offsets.items():
        lo, hi = windows[name]
        error[(t_est >= lo) & ((t_est < hi) | ((name == "steady") & (t_est <= hi)))] = offset  # the last: closed
    estimate = {"b": np.outer(t_est, slope) + error, "b_dot": np.tile(slope, (t_est.size, 1))}
    phases = ee.phase_errors(t_est, estimate, t_truth, truth, windows)
    for name, offset in offsets.items():
        b = phases[name]["b"]
        assert b["rms"] == pytest.approx(np.linalg.norm(offset), abs=1e-12), name
        assert b["max"] == pytest.approx(np.linalg.norm(offset), abs=1e-12), name
        np.testing.assert_allclose(b["mean"], offset, atol=1e-12, err_msg=name)
        assert phases[name]["b_dot"]["rms"] == pytest.approx(0.0, abs=1e-12)
    whole = phases["whole"]
    assert whole["samples"] == np.count_nonzero(t_est >= windows["whole"][0])
    assert "p" not in whole  # neither side has it


def test_truth_signals_follow_the_model():
    """p = m b-dot + m_r r-dot (10), p-dot = F(b) = w - K b (8c), p-ddot = -K b-dot."""
    k, m, m_r, w = 2260.0, 18.0, 10.0, np.array([-176.0])
    b, b_dot, r_dot = np.array([[-0.07], [-0.08]]), np.array([[0.5], [-0.1]]), np.array([[0.2], [0.0]])
    truth = ee.truth_signals(b, b_dot, r_dot, m=m, m_r=m_r, weight=w, stiffness=LinearStiffness(k, nb=1))
    np.testing.assert_allclose(truth["p"], m * b_dot + m_r * r_dot)
    np.testing.assert_allclose(truth["p_dot"], w - k * b)
    np.testing.assert_allclose(truth["p_ddot"], -k * b_dot)
    assert set(ee.truth_signals(b, b_dot, None, m=m, m_r=m_r, weight=w, stiffness=None)) == {"b", "b_dot"}


# ---------------------------------------------------------------------------- scenarios


def _extra_config(tmp_path, name: str, estimator: dict, bridge: dict | None = None) -> list:
    """A parameter file with the estimator's (and the sim bridge's) overrides, for Scenario.load."""
    sections = {"estimator": {"ros__parameters": estimator}}
    if bridge:
        sections["sim_bridge"] = {"ros__parameters": bridge}
    path = tmp_path / f"{name}.yaml"
    path.write_text(json.dumps(sections))  # JSON is YAML
    return [path]


def _mismatched_plant(build):
    """build_plant's plant with every body's mass and inertia scaled by MASS_SCALE and the spring by
    SPRING_SCALE: the filter and the controller keep the nominal model."""

    def plant_for(scenario):
        stiff = copy.deepcopy(scenario)
        stiff.bridge["stiffness.k_n_per_m"] = SPRING_SCALE * float(scenario.bridge["stiffness.k_n_per_m"])
        plant = build(stiff)
        model = plant.model
        model.body_mass[:] *= MASS_SCALE
        model.body_inertia[:] *= MASS_SCALE
        mujoco.mj_setConst(model, plant.data)  # the subtree masses
        plant.total_mass = float(model.body_subtreemass[0])
        plant.b_rest = plant.stiffness.rest_point(plant.base_axes.T @ (plant.total_mass * plant.gravity))
        offset = np.asarray(stiff.bridge.get("initial.base_offset_m") or np.zeros(plant.nb), dtype=float)
        plant.reset(np.asarray(stiff.bridge["initial.q_m_rad"], dtype=float), b=plant.b_rest + offset,
                    hold_base=stiff.name == "release")
        if stiff.name == "release":
            plant.schedule_release(float(stiff.bridge["release.time_s"]))
        return plant

    return plant_for


def _analysed(bag, out) -> dict:
    """flexbase-analyze's metrics of one bag (with its estimator errors)."""
    assert analyze.main([str(bag), "--out", str(out), "--no-figures"]) == 0
    (metrics,) = json.loads((out / "metrics.json").read_text()).values()
    return metrics


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """flexbase-analyze's metrics of PA's offline runs: {(case, filter): metrics}."""
    out = {}
    mp = pytest.MonkeyPatch()
    try:
        for case, scenario, duration, bridge in (
                ("release", "release", RELEASE_RUN_S, None),
                ("disturbance", "disturbance", DISTURBANCE_RUN_S, {"disturbance.start_s": DISTURBANCE_START_S}),
                ("mismatch", "release", RELEASE_RUN_S, None)):
            for filt, estimator in (("default", {}), ("plain", PLAIN)):
                if case == "mismatch" and filt == "plain":
                    continue  # the target is absolute
                tmp = tmp_path_factory.mktemp(f"{case}_{filt}")
                if case == "mismatch":
                    mp.setattr(experiment, "build_plant", _mismatched_plant(experiment.build_plant))
                loaded = Scenario.load(scenario, _extra_config(tmp, "extra", estimator, bridge))
                result = run_offline(loaded, "pa", tmp, duration_s=duration)
                mp.undo()
                assert not result.diverged
                out[case, filt] = _analysed(result.bag, tmp / "analysis")
    finally:
        mp.undo()
    for key, metrics in out.items():
        print(f"\n{key}: settling {metrics['base_settling_time_s']}\n{ee.format_table(metrics['estimator_errors'])}")
    return out


def _rms(metrics: dict, phase: str, quantity: str) -> float:
    return metrics["estimator_errors"]["phases"][phase][quantity]["rms"]


@pytest.mark.slow
def test_release_meets_the_targets_and_settles_as_before(runs):
    new, plain = runs["release", "default"], runs["release", "plain"]
    assert _rms(new, "hold", "b_dot") <= HOLD_B_DOT_MAX
    assert _rms(new, "after_start", "b") <= AFTER_START_B_MAX
    assert _rms(new, "after_start", "b_dot") <= AFTER_START_B_DOT_MAX
    assert _rms(new, "whole", "b") <= WHOLE_B_MAX
    assert _rms(new, "whole", "b_dot") <= WHOLE_B_DOT_MAX
    # every phase at least as good as the plain filter's, the steady one within 5 %
    for phase in ("hold", "after_start", "settling", "whole"):
        for quantity in ee.QUANTITIES:
            assert _rms(new, phase, quantity) <= _rms(plain, phase, quantity), (phase, quantity)
    for quantity in ee.QUANTITIES:
        assert _rms(new, "steady", quantity) <= 1.05 * _rms(plain, "steady", quantity), quantity
    # the law's settling: the same to a few camera periods (the estimate decides when the law takes over)
    assert new["base_settling_time_s"] <= plain["base_settling_time_s"] + 0.005


@pytest.mark.slow
def test_disturbance_keeps_the_plain_filters_accuracy(runs):
    """A push that builds up smoothly (no jump): the IMM stays on its steady model and is no worse."""
    new, plain = runs["disturbance", "default"], runs["disturbance", "plain"]
    for phase in ("hold", "after_start", "settling", "whole"):
        for quantity in ("b", "b_dot", "p"):
            assert _rms(new, phase, quantity) <= 1.05 * _rms(plain, phase, quantity), (phase, quantity)


@pytest.mark.slow
def test_a_plant_heavier_and_stiffer_than_the_model(runs):
    mismatch = runs["mismatch", "default"]
    assert _rms(mismatch, "whole", "b") <= MISMATCH_B_MAX
    assert _rms(mismatch, "whole", "b_dot") <= MISMATCH_B_DOT_MAX


def test_steady_oscillation_is_as_accurate_as_with_the_plain_filter():
    """The README's oscillation (test_estimation.py): the errors after the warm-up, through the same computation."""
    from test_estimation import OscillationTruth, _estimator, _run, _warm_up_s

    truth = OscillationTruth()
    figures = {}
    for name, config in (("default", {}), ("plain", PLAIN)):
        est = _estimator("model", **config)
        trace = _run(est, truth, t_end=3.0, seed=11)
        t = trace.t
        truth_rows = {q: getattr(truth, q)(t) for q in ee.QUANTITIES}
        estimate = {q: getattr(trace, q) for q in ee.QUANTITIES}
        # no start: the whole run after the warm-up is the "steady" phase
        warm = _warm_up_s("model", est.config)
        figures[name] = ee.run_errors(t, estimate, t, truth_rows, t_start_s=warm - ee.AFTER_START_S,
                                      settling_s=0.0)["steady"]
    print("\noscillation:", {name: {q: round(f[q]["rms"], 6) for q in ee.QUANTITIES} for name, f in figures.items()})
    for quantity in ee.QUANTITIES:
        assert figures["default"][quantity]["rms"] <= 1.05 * figures["plain"][quantity]["rms"], quantity


# ---------------------------------------------------------------------------- the filter's new parts


def _held_estimator(**config):
    """The 1-axis estimator of test_estimation.py, and markers of a base held 7 cm below its rest point."""
    from test_estimation import K_SPRING, SIGMA_M, WEIGHT_1D, _estimator

    est = _estimator("model", **config)
    b_held = LinearStiffness(K_SPRING, nb=1).rest_point(WEIGHT_1D) - 0.07
    rng = np.random.default_rng(3)
    return est, b_held, lambda k: b_held + rng.normal(0.0, SIGMA_M, 1), K_SPRING, WEIGHT_1D


def test_markers_of_a_base_at_rest_start_the_filter_from_rest():
    """After static_start_s of markers of a still base: b-dot = 0, f_ext = -F(b) (the holding force), no broad prior."""
    est, b_held, marker, k, weight = _held_estimator()
    window = round(est.config.static_start_s * 1e3)
    for i in range(window + 1):
        assert est.add_measurement(i * 1e-3, marker(i)) == "accepted"
    assert est.counters["static_starts"] == 1
    e = est.estimate(window * 1e-3)
    holding = k * b_held - weight  # -F(b) = grad psi(b) - w
    sigma_f = k * est.config.measurement_std_m / np.sqrt(window)  # f_ext from the mean of the markers
    assert abs(e.f_ext[0] - holding[0]) < 5 * sigma_f
    assert abs(e.b_dot[0]) < 1e-9  # set to rest at this very marker
    assert np.sqrt(e.cov_f_ext[0, 0]) < est.config.initial_std_external_force_n


def test_a_moving_base_keeps_the_broad_prior():
    from test_estimation import OscillationTruth, _estimator, _run

    est = _estimator("model")
    _run(est, OscillationTruth(), t_end=0.2, seed=4)
    assert est.counters["static_starts"] == 0


def test_one_exponential_gives_both_noise_densities():
    from flexbase_control.core.estimation import discretise, discretise_with_unit

    rng = np.random.default_rng(2)
    a = rng.normal(size=(6, 6))
    qc = np.diag(rng.uniform(0.1, 1.0, 6))
    qu = np.diag([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    b_in = rng.normal(size=(6, 2))
    phi, qd, gamma_b, qd_unit = discretise_with_unit(a, qc, qu, 2e-3, b_in)
    ref_phi, ref_qd, ref_gamma = discretise(a, qc, 2e-3, b_in)
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(qd, ref_qd, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(gamma_b, ref_gamma, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(qd_unit, discretise(a, qu, 2e-3)[1], rtol=1e-10, atol=1e-16)


@pytest.mark.parametrize("dim_z", [1, 3])
def test_the_imms_likelihood_is_filterpys_gaussian_density(dim_z):
    """The closed-form likelihood the IMM reads equals filterpy's own (scipy's multivariate normal)."""
    from filterpy.kalman import KalmanFilter

    from flexbase_control.core.estimation_jumps import _GaussianKF

    rng = np.random.default_rng(dim_z)
    dim_x = 3 * dim_z
    for _ in range(50):
        a = rng.normal(size=(dim_x, dim_x))
        f, q, p = np.eye(dim_x) + 1e-2 * a, np.diag(rng.uniform(1e-6, 1e-2, dim_x)), a @ a.T + np.eye(dim_x)
        h = np.hstack([np.eye(dim_z), np.zeros((dim_z, dim_x - dim_z))])
        r = np.diag(rng.uniform(1e-6, 1e-3, dim_z))
        z, x = rng.normal(size=dim_z), rng.normal(size=dim_x)
        ours, theirs = _GaussianKF(dim_x=dim_x, dim_z=dim_z), KalmanFilter(dim_x=dim_x, dim_z=dim_z)
        for kf in (ours, theirs):
            kf.F, kf.Q, kf.H, kf.R, kf.P, kf.x = f, q, h, r, p.copy(), x.copy()
            kf.predict()
            kf.update(z)
        assert ours.log_likelihood == pytest.approx(theirs.log_likelihood, rel=1e-10, abs=1e-12)
        assert ours.likelihood == pytest.approx(theirs.likelihood, rel=1e-9)
