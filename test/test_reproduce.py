# SPDX-License-Identifier: BSD-3-Clause
"""flexbase-reproduce: the friction search, the config writer, the claims from a reproduction, the Markdown."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
import yaml

from flexbase_control.cli.reproduce import main
from flexbase_control.paths import resolve_config
from flexbase_control.study.experiment import OfflineLoop, Scenario
from flexbase_control.study.friction import (
    ReproduceError,
    _stiffen_friction,
    friction_comment,
    search_viscous,
    with_guide_friction,
    write_friction_to_config,
)
from flexbase_control.study.reproduce import evaluate_claims
from flexbase_control.study.results_doc import README_BEGIN, README_END, render_results

# ---- the search, on a settling time with the shape the real one has: falling, in steps


def _stepped_settling(viscous: float) -> float | None:
    """A settling time that falls with friction but jumps by half a period (0.28 s) every 7 N s/m."""
    if viscous < 2.0:
        return None  # not settled
    return 4.0 - 0.02 * viscous - 0.28 * math.floor(viscous / 7.0)


def _first_meeting(target: float, lower: float, upper: float) -> float:
    """The smallest viscous value meeting the target, by brute force on a fine grid."""
    grid = np.linspace(lower, upper, 400001)
    settled = [v for v in grid if (s := _stepped_settling(v)) is not None and s <= target]
    return float(settled[0])


@pytest.mark.parametrize("batch", [1, 3])
def test_search_brackets_the_first_viscous_value_that_meets_the_target(batch):
    calls = []

    def settling_of(values):
        calls.append(len(values))
        return [_stepped_settling(v) for v in values]

    search = search_viscous(settling_of, target_s=2.5, lower=0.0, upper=120.0, grid_points=9, tolerance=0.05,
                            batch=batch)
    truth = _first_meeting(2.5, 0.0, 120.0)
    low, high = search.bracket
    assert low <= truth <= high + 1e-9 and high - low <= 0.05
    assert search.settling_s <= 2.5 < search.settling_below_s
    assert calls[0] == 9 and all(n == batch for n in calls[1:])


def test_search_refuses_a_range_that_does_not_cross_the_target():
    with pytest.raises(ReproduceError, match="lower the range"):
        search_viscous(lambda vs: [_stepped_settling(v) for v in vs], target_s=2.5, lower=60.0, upper=120.0)
    with pytest.raises(ReproduceError, match="raise the range"):
        search_viscous(lambda vs: [_stepped_settling(v) for v in vs], target_s=0.1, lower=0.0, upper=10.0)
    with pytest.raises(ReproduceError, match="viscous-range"):
        search_viscous(lambda vs: [], target_s=2.5, lower=5.0, upper=1.0)


# ---- the friction in the plant, and in the config file


def test_guide_friction_and_the_creep_check_reach_the_mujoco_model():
    scenario = with_guide_friction(Scenario.load("release"), 31.25, 2.5)
    loop = OfflineLoop(scenario, "ci", state_source="truth")
    model = loop.plant.model
    dof = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "base_z")]
    assert model.dof_damping[dof] == pytest.approx(31.25) and model.dof_frictionloss[dof] == pytest.approx(2.5)
    _stiffen_friction(loop, 0.002)
    assert model.dof_solref[dof].tolist() == pytest.approx([0.002, 1.0])
    with pytest.raises(ReproduceError, match="stiction_n"):
        with_guide_friction(scenario, 1.0, -1.0)


RECORD = {"stiction_n": 3.0, "viscous_ns_per_m": 31.296, "ci_settling_s": 2.4998, "bracket_ns_per_m": [31.11, 31.296],
          "ci_settling_at_bracket_low_s": 2.5006, "viscous_range_ns_per_m": [0.0, 120.0], "tolerance_ns_per_m": 0.5,
          "duration_s": 8.0, "target_settling_s": 2.5, "band_m": 0.0015, "spring_stiffness_n_per_m": 2260.0,
          "grid_points": 9, "state_source": "truth", "band": "2% of the initial deflection",
          "evaluations": [{"viscous_ns_per_m": 30.0, "ci_settling_s": 2.504},
                          {"viscous_ns_per_m": 31.296, "ci_settling_s": 2.4998}]}


def test_config_writer_changes_only_the_friction_and_its_comment(tmp_path):
    source = resolve_config("scenario_release.yaml")
    target = tmp_path / "scenario_release.yaml"
    target.write_text(source.read_text())
    write_friction_to_config(target, 31.296, 3.0, friction_comment(RECORD))
    before, after = yaml.safe_load(source.read_text()), yaml.safe_load(target.read_text())
    bridge = after["sim_bridge"]["ros__parameters"]
    assert bridge["guide_viscous_ns_per_m"] == pytest.approx(31.30) and bridge["guide_stiction_n"] == 3.0
    for tree in (before, after):
        del tree["sim_bridge"]["ros__parameters"]["guide_viscous_ns_per_m"]
        del tree["sim_bridge"]["ros__parameters"]["guide_stiction_n"]
    assert before == after
    text = target.read_text()
    assert "identify-friction" in text and "31.30 N s/m" in text
    # a second write replaces the block rather than stacking comments
    write_friction_to_config(target, 40.0, 2.0, friction_comment(RECORD))
    assert target.read_text().count("Friction of the guide") == 1


def test_config_writer_refuses_a_file_without_the_friction(tmp_path):
    target = tmp_path / "other.yaml"
    target.write_text("sim_bridge:\n  ros__parameters:\n    scenario: release\n")
    with pytest.raises(ReproduceError, match="guide_viscous_ns_per_m"):
        write_friction_to_config(target, 1.0, 1.0, ["x"])


# ---- claims and Markdown from a synthetic reproduction


def _law_run(settling, peak, rms, z_share):
    metrics = {"base_settling_time_s": settling, "base_peak_deflection_m": peak, "base_rms_deflection_m": rms,
               "diverged": False, "max_effort_ratio": 0.3, "task_position_error_inertial_rms_m": 0.004,
               "task_position_error_inertial_max_m": 0.01}
    return {"metrics": metrics, "base_axis_rms_m": {"base_x": (1 - z_share) * rms, "base_y": 0.0, "base_z": rms},
            "task_position_rms_m": {"x_m": (1 - z_share) * 1e-3, "y_m": 0.0, "z_m": 1e-3}}


def _synthetic_reproduction():
    arm = [{"natural_frequency_rad_s": 12.6, "imag_rad_s": 12.3, "real_per_s": -2.6, "damping_ratio": 0.2}]
    mode = {"real_per_s": -0.5, "imag_rad_s": 10.0}
    return {
        "generated_utc": "2026-01-01T00:00:00+00:00", "git_commit": "abc1234", "laws": ["ci", "ivd", "lvd", "pa"],
        "durations_s": {"release": 8.0, "disturbance": 20.0}, "command": "flexbase-reproduce --out x",
        "friction": {"guide_viscous_ns_per_m": 31.3, "guide_stiction_n": 3.0, "config": "scenario_release.yaml"},
        "release": {"laws": {"ci": _law_run(2.5, 0.075, 0.02, 0.9), "ivd": _law_run(3.8, 0.075, 0.03, 0.9),
                             "lvd": _law_run(1.88, 0.075, 0.015, 0.9), "pa": _law_run(1.4, 0.075, 0.012, 0.9)}},
        "release_truth": {"laws": {law: {"base_settling_time_s": 2.0} for law in ("ci", "ivd", "lvd", "pa")}},
        "disturbance": {"laws": {"ci": _law_run(None, 0.02, 0.01, 0.5), "ivd": _law_run(None, 0.03, 0.012, 0.5),
                                 "lvd": _law_run(None, 0.004, 0.002, 0.99), "pa": _law_run(None, 0.003, 0.0015, 0.99)}},
        "linear": {"release": {law: {"base_modes": {"base_z": mode}} for law in ("ci", "ivd", "lvd", "pa")},
                   "disturbance": {law: {"base_modes": {axis: mode for axis in ("base_x", "base_y", "base_z")}}
                                   for law in ("ci", "ivd", "lvd", "pa")},
                   "disturbance_arm_locked_base": {"modes": arm},
                   "ivd_d_b_scan": {"d_b_ns_per_m": [0.0, 25.0, 100.0], "base_z_decay_rate_per_s": [0.11, 0.07, -0.05],
                                    "total_mass_kg": 18.4, "base_frequency_rad_s": 11.08, "paper_d_b_ns_per_m": 25.0}},
    }


def test_claims_of_a_reproduction():
    verdicts = {c["claim"]: c["held"] for c in evaluate_claims(_synthetic_reproduction())}
    # (d): IVD is slower than CI in this synthetic release, so CI is not the slowest
    assert verdicts == {"a": True, "b": True, "c": True, "d": False, "e": True}


def test_a_claim_without_its_figures_is_not_checked_rather_than_failed():
    reproduction = _synthetic_reproduction()
    del reproduction["disturbance"]["laws"]["lvd"]
    claims = {c["claim"]: c for c in evaluate_claims(reproduction)}
    assert claims["a"]["held"] is None and "lvd" in claims["a"]["explanation"]
    assert claims["d"]["held"] is False


def test_results_markdown_has_the_table_definitions_claims_and_friction():
    reproduction = _synthetic_reproduction()
    reproduction["claims"] = evaluate_claims(reproduction)
    text = render_results(reproduction, {**RECORD, "predictions": None, "alternatives": []})
    assert "| CI | 2.5 s | 2.50 s |" in text
    assert "| PA | less than 1.5 s | 1.40 s |" in text
    assert "qualitative" in text and "2% of the initial deflection" in text
    assert "(d) Section VI: CI settles slowest and PA fastest: **not held**" in text
    assert "31.30 N s/m" in text and "flexbase-reproduce --out x" in text


# ---- the command line


def test_bad_options_exit_with_code_2(tmp_path, capsys):
    for argv in (["--laws", "ci,mpc"], ["--jobs", "0"], ["identify-friction", "--viscous-range", "5,1"],
                 ["identify-friction", "--grid-points", "1"], ["--render-only", str(tmp_path / "missing.json")]):
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--out", str(tmp_path)])
        assert exc.value.code == 2, argv


def test_a_short_run_end_to_end_and_its_rerendering(tmp_path):
    """Two laws, 1 s per scenario (the disturbance moved to 0.3 s by an extra parameter file)."""
    early = tmp_path / "early_disturbance.yaml"
    early.write_text("sim_bridge:\n  ros__parameters:\n    disturbance:\n      start_s: 0.3\n")
    out = tmp_path / "run"
    results = out / "results.md"  # a run writes nothing outside --out
    argv = ["--quick", "--out", str(out), "--laws", "ci,pa", "--release-duration", "1.0", "--disturbance-duration",
            "1.0", "--config", str(early), "--jobs", "1"]
    assert main(argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["early_disturbance.yaml", "run"]
    reproduction = json.loads((out / "reproduction.json").read_text())
    assert set(reproduction["release"]["laws"]) == {"ci", "pa"}
    # the release starts from -7.5 cm; the disturbance run deflects the base, mostly along z
    assert reproduction["release"]["laws"]["ci"]["metrics"]["base_peak_deflection_m"] == pytest.approx(0.075, abs=1e-3)
    axis_rms = reproduction["disturbance"]["laws"]["pa"]["base_axis_rms_m"]
    assert axis_rms["base_z"] > max(axis_rms["base_x"], axis_rms["base_y"])
    assert (out / "release" / "report" / "fig7_base_release.png").is_file()
    # the release runs on the estimated state: the estimate follows the truth through it (within 2 mm RMS)
    estimate = reproduction["release"]["laws"]["pa"]["estimator_errors"]["phases"]
    assert 0 < estimate["whole"]["b"]["rms"] < 2e-3 and estimate["after_start"]["from_s"] == pytest.approx(0.5)
    assert reproduction["disturbance"]["laws"]["pa"]["estimator_errors"] is None  # true state: nothing to judge
    text = results.read_text()
    assert "## The base estimate in the release runs" in text and "| PA |" in text.split("release runs")[1]
    assert "| CI | 2.5 s |" in text and "| PA | less than 1.5 s |" in text
    assert main(argv) == 2  # the bags exist: refused before anything runs, without --overwrite
    # --write-docs: the repository's docs/results.md and README block, from the saved reproduction
    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)
    (repo / "README.md").write_text(f"# x\n\n{README_BEGIN}\nstale block\n{README_END}\n\nafter\n")
    again = tmp_path / "again"
    assert main(["--render-only", str(out / "reproduction.json"), "--out", str(again), "--write-docs", str(repo)]) == 0
    assert (again / "results.md").read_text() == text == (repo / "docs" / "results.md").read_text()
    readme = (repo / "README.md").read_text()
    assert "stale block" not in readme and "| CI | 2.5 s |" in readme and readme.endswith("after\n")
