# SPDX-License-Identifier: BSD-3-Clause
"""Simplified case (Section II): trajectory vs. an independent integration, convergence, energy, CLI."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from matplotlib.image import imread
from scipy.integrate import cumulative_simpson, solve_ivp

from flexbase_control.cli.simplified import main
from flexbase_control.study import simplified
from flexbase_control.study.simplified import (
    FIGURE_DPI,
    FIGURE_SIZE_IN,
    SimplifiedParameterError,
    SimplifiedParams,
    plot_figure3,
    simulate,
)

PAPER = SimplifiedParams()
UNIT_CASE = dict(m1=2.0, m2=0.5, gain_k=20.0, gain_d=3.0, gain_kp=0.2, q2_desired=0.3)


def grad_psi(q1):
    """The paper's spring force law, written out here independently of the module: 30 (q1 + q1^3)."""
    return 30.0 * (q1 + q1**3)


def hess_psi(q1):
    return 30.0 * (1.0 + 3.0 * q1**2)


def psi(q1):
    return 30.0 * (q1**2 / 2.0 + q1**4 / 4.0)


def reference_trajectory(m1, m2, gain_k, gain_d, gain_kp, q2_desired, x0, t_eval):
    """(1) with (2) in the velocity state (q1, q1_dot, q2, q2_dot), unlike the module's (q1, p, q2, q2_dot).

    From p_dot = m1 q1_ddot + m2 q2_ddot = -grad psi:  q1_ddot = (-grad psi - f) / m1, q2_ddot = f / m2.
    """
    def rhs(_t, x):
        q1, q1_dot, q2, q2_dot = x
        p = m1 * q1_dot + m2 * q2_dot
        r_d = -gain_kp * p + q2_desired
        r_d_dot = gain_kp * grad_psi(q1)
        r_d_ddot = gain_kp * hess_psi(q1) * q1_dot
        f = -gain_k * (q2 - r_d) - gain_d * (q2_dot - r_d_dot) + m2 * r_d_ddot
        return [q1_dot, (-grad_psi(q1) - f) / m1, q2_dot, f / m2]

    sol = solve_ivp(rhs, (t_eval[0], t_eval[-1]), x0, t_eval=t_eval, method="RK45", rtol=1e-11, atol=1e-12)
    assert sol.success
    return sol.y


def _params_tuple(params):
    return (params.m1, params.m2, params.gain_k, params.gain_d, params.gain_kp, params.q2_desired)


@pytest.mark.parametrize("params", [PAPER, dataclasses.replace(PAPER, gain_kp=0.0),
                                    SimplifiedParams(**UNIT_CASE)], ids=["paper", "kp0", "other-masses"])
def test_trajectory_matches_an_independent_integration(params):
    traj = simulate(params, 10.0)
    x0 = [params.q1_0, params.q1_dot_0, params.q2_0, params.q2_dot_0]
    q1, q1_dot, q2, q2_dot = reference_trajectory(*_params_tuple(params), x0, traj.t)
    for got, want in ((traj.q1, q1), (traj.q1_dot, q1_dot), (traj.q2, q2), (traj.q2_dot, q2_dot),
                      (traj.p, params.m1 * q1_dot + params.m2 * q2_dot)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_samples_are_exactly_at_the_rate():
    traj = simulate(PAPER, 2.5, rate_hz=1000)
    assert traj.t.shape == (2501,)
    assert traj.t[0] == 0.0 and traj.t[-1] == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(np.diff(traj.t), 1e-3, rtol=0, atol=1e-12)
    assert traj.as_array().shape == (2501, 6)
    assert traj.q1[0] == PAPER.q1_0 and traj.q2_dot[0] == PAPER.q2_dot_0


def test_with_base_damping_both_masses_come_to_rest_and_without_they_do_not():
    # Horizon from the linearised closed loop: the tracking error obeys s^2 + (D/m2) s + K/m2 = s^2 + 5 s + 10
    # (poles at -2.5 +- 1.9i), and once e = 0 the base obeys m1 s^2 + m2 K_p psi''(0) s + psi''(0)
    # = s^2 + 3 s + 30 (poles at -1.5 +- 5.3i).  The slowest decay, 1.5 /s, shrinks the state by
    # e^-45 in 30 s: any residual above 1e-8 means the law does not converge.  (Far from the origin
    # the hardening spring raises the damping m2 K_p psi''(q1), so the nonlinear phase is faster still.)
    horizon_s = 30.0
    traj = simulate(PAPER, horizon_s, rate_hz=100)
    for name, value in (("q1", traj.q1[-1]), ("q1_dot", traj.q1_dot[-1]), ("p", traj.p[-1]),
                        ("q2 - q2d", traj.q2[-1] - PAPER.q2_desired), ("q2_dot", traj.q2_dot[-1])):
        assert abs(value) < 1e-8, f"{name} = {value} at t = {horizon_s} s"
    energy = traj.base_energy()
    assert energy[-1] < 1e-12 * energy[0]
    # Plain PD (K_p = 0) stops the arm but the base keeps oscillating on its spring.
    undamped = simulate(dataclasses.replace(PAPER, gain_kp=0.0), horizon_s, rate_hz=100)
    assert abs(undamped.q2[-1]) < 1e-8
    assert undamped.base_energy()[-1] > 100.0


def test_base_energy_obeys_eq_3_exactly():
    # E_dot = (-p/m1 + q1_dot) grad psi = -(m2/m1) q2_dot grad psi(q1) holds for any input f, so the
    # energy change equals the integral of the right side along the module's trajectory.
    for params in (PAPER, dataclasses.replace(PAPER, gain_kp=0.0), SimplifiedParams(**UNIT_CASE)):
        traj = simulate(params, 10.0)
        energy_change = traj.base_energy() - traj.base_energy()[0]
        power = -(params.m2 / params.m1) * traj.q2_dot * grad_psi(traj.q1)
        expected = cumulative_simpson(power, x=traj.t, initial=0.0)
        np.testing.assert_allclose(energy_change, expected, rtol=0, atol=1e-5 * traj.base_energy()[0])
        np.testing.assert_allclose(traj.base_energy(), traj.p**2 / (2 * params.m1) + psi(traj.q1), rtol=1e-12)


def test_without_base_damping_the_base_energy_is_conserved_once_the_arm_has_settled():
    # With K_p = 0, E_dot = -(m2/m1) q2_dot grad psi: the arm's PD transient (q2 goes from -2 to 0 with
    # e_dot decaying like e^-2.5t) moves E by ~60 % over the first second, so E is conserved only after it.
    # From t = 5 s on, q2_dot ~ 1e-5 and E must stay constant over 10 s.
    traj = simulate(dataclasses.replace(PAPER, gain_kp=0.0), 15.0)
    energy = traj.base_energy()[traj.t >= 5.0]
    assert np.ptp(energy) < 0.01 * energy[0]
    # ... while the damped law drains it over the same window.
    damped = simulate(PAPER, 15.0).base_energy()[traj.t >= 5.0]
    assert damped[-1] < 0.01 * damped[0]


def test_energy_decays_as_minus_m2_over_m1_kp_grad_psi_squared_once_tracking_holds():
    # If e(0) = e_dot(0) = 0, (4c) keeps e = 0 for all t, so q2_dot = r_d_dot = K_p grad psi(q1) and (3)
    # becomes E_dot = -(m2/m1) K_p grad psi(q1)^2 <= 0 exactly: E is then non-increasing everywhere.
    # (From the paper's initial state E is not monotone: e_dot(0) = 1 - 0.1 * 300 = -29 m/s, and the
    # tracking transient pushes energy back into the base for a while.)
    m1, m2, kp, q2d = UNIT_CASE["m1"], UNIT_CASE["m2"], UNIT_CASE["gain_kp"], UNIT_CASE["q2_desired"]
    q1_0, q1_dot_0 = 1.5, -1.0
    q2_dot_0 = kp * grad_psi(q1_0)                 # e_dot(0) = 0
    p_0 = m1 * q1_dot_0 + m2 * q2_dot_0
    q2_0 = -kp * p_0 + q2d                         # e(0) = 0
    params = SimplifiedParams(**UNIT_CASE, q1_0=q1_0, q1_dot_0=q1_dot_0, q2_0=q2_0, q2_dot_0=q2_dot_0)
    traj = simulate(params, 10.0)

    e = traj.q2 - (-kp * traj.p + q2d)
    e_dot = traj.q2_dot - kp * grad_psi(traj.q1)
    assert np.abs(e).max() < 1e-8 and np.abs(e_dot).max() < 1e-7

    energy = traj.base_energy()
    expected = energy[0] + cumulative_simpson(-(m2 / m1) * kp * grad_psi(traj.q1) ** 2, x=traj.t, initial=0.0)
    np.testing.assert_allclose(energy, expected, rtol=0, atol=1e-6 * energy[0])
    assert np.diff(energy).max() <= 1e-9 * energy[0]
    assert energy[-1] < 1e-3 * energy[0]


@pytest.mark.parametrize(("change", "name"), [
    ({"m1": 0.0}, "m1"), ({"m2": -1.0}, "m2"), ({"gain_k": 0.0}, "gain_k"), ({"gain_d": -5.0}, "gain_d"),
    ({"gain_kp": -0.1}, "gain_kp"), ({"gain_kp": math.nan}, "gain_kp"), ({"q1_0": math.inf}, "q1_0"),
    ({"q2_desired": "0"}, "q2_desired"), ({"spring": None}, "spring"),
])
def test_bad_parameters_are_refused_by_name(change, name):
    with pytest.raises(SimplifiedParameterError, match=name):
        SimplifiedParams(**change)


def test_kp_zero_is_a_valid_parameter():
    assert SimplifiedParams(gain_kp=0).gain_kp == 0.0


@pytest.mark.parametrize(("duration_s", "rate_hz"), [(0.0, 1000), (-1.0, 1000), (math.nan, 1000), (1.0, 0.0)])
def test_simulate_refuses_bad_horizons(duration_s, rate_hz):
    with pytest.raises(SimplifiedParameterError, match=r"duration_s|rate_hz"):
        simulate(PAPER, duration_s, rate_hz)


def test_figure_draws_the_damped_run_solid_and_kp0_dashed():
    damped = simulate(PAPER, 1.0, rate_hz=100)
    undamped = simulate(dataclasses.replace(PAPER, gain_kp=0.0), 1.0, rate_hz=100)
    fig = plot_figure3(damped, undamped)
    assert len(fig.axes) == 3
    for ax in fig.axes:
        styles = [line.get_linestyle() for line in ax.lines]
        assert styles[:2] == ["-", "--"]
        assert "(" in ax.get_ylabel() and ")" in ax.get_ylabel()
    np.testing.assert_array_equal(fig.axes[0].lines[1].get_ydata(), undamped.q1)
    assert fig.axes[-1].get_xlabel() == "time $t$ (s)"
    assert fig.axes[1].get_legend() is not None


@pytest.fixture(scope="module")
def cli_output(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "new" / "dir"
    assert main(["--out", str(out), "--kp", "0.05"]) == 0
    return out


def test_cli_writes_a_1khz_csv_of_the_given_kp(cli_output):
    csv = cli_output / "simplified.csv"
    assert csv.read_text().splitlines()[0] == "t,q1,q1_dot,q2,q2_dot,p"
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    t = data[:, 0]
    assert data.shape == (10001, 6)                     # default duration 10 s at 1 kHz
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=0, atol=1e-9)
    x0 = [PAPER.q1_0, PAPER.q1_dot_0, PAPER.q2_0, PAPER.q2_dot_0]
    ref = reference_trajectory(PAPER.m1, PAPER.m2, PAPER.gain_k, PAPER.gain_d, 0.05, PAPER.q2_desired, x0, t)
    np.testing.assert_allclose(data[:, 1:5], ref.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(data[:, 5], data[:, 2] + data[:, 4], atol=1e-9)   # p with m1 = m2 = 1


def test_cli_writes_the_figure(cli_output):
    image = imread(cli_output / "simplified.png")
    width, height = (round(size * FIGURE_DPI) for size in FIGURE_SIZE_IN)
    assert image.shape[:2] == (height, width)
    assert image[..., :3].std() > 0.05               # not a blank canvas


@pytest.mark.parametrize("argv", [
    ["--duration", "0"], ["--duration", "-1"], ["--duration", "nan"], ["--duration", "1e9"],
    ["--kp", "nan"], ["--kp", "inf"], ["--kp", "-0.1"], ["--kp", "abc"],
])
def test_cli_rejects_bad_arguments(tmp_path, capsys, argv):
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path), *argv])
    assert exit_info.value.code == 2
    assert argv[0] in capsys.readouterr().err
    assert not (tmp_path / "simplified.csv").exists()


def test_cli_rejects_an_unwritable_directory_and_a_missing_out(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(blocker / "sub"), "--duration", "0.1"])
    assert exit_info.value.code == 2
    assert "--out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2


def test_module_exposes_the_figure_for_the_analysis_module(tmp_path):
    damped, undamped = simplified.figure3(tmp_path / "fig3.png", duration_s=1.0, rate_hz=200)
    assert (tmp_path / "fig3.png").stat().st_size > 0
    assert damped.params.gain_kp == 0.1 and undamped.params.gain_kp == 0.0
