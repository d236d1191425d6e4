# SPDX-License-Identifier: BSD-3-Clause
"""flexbase-bench's pieces on short inputs: the JSON's keys, the machine it names, the figures' sanity.

The timings themselves are the benchmark's to measure (a unit test on a shared machine cannot judge
them); these tests check that every figure is produced, positive and ordered as percentiles are.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from flexbase_control.core.laws import LAW_NAMES
from flexbase_control.study import bench


@pytest.fixture(scope="module")
def trajectory():
    return bench._trajectory("release", 600)


def test_machine_names_the_cpu_and_its_cores():
    figures = bench.machine_figures()
    assert isinstance(figures["cpu"], str) and figures["cpu"]
    assert isinstance(figures["cores"], int) and figures["cores"] >= 1
    json.dumps(figures)


def test_the_kernel_floor_is_a_median_and_its_tail():
    median, p99 = bench.kernel_floor_percentiles(repeats=500)
    assert 0 < median <= p99


def test_law_and_estimator_figures_are_percentiles_of_real_cycles(trajectory):
    states, origin = trajectory
    laws = bench.law_cycle_times(states, "release")
    assert set(laws) == set(LAW_NAMES)
    for figures in laws.values():
        assert 0 < figures["p50_us"] <= figures["p99_us"] <= figures["max_us"]
        # an identity of the two statistics: when the p99 lies within 10 us of the median, every slowed cycle is
        # among those above the p99, at most 1 % of them (and one more for np.percentile's interpolation)
        if figures["p99_us"] < figures["p50_us"] + bench.SLOWED_BY_US:
            assert figures["slowed_share"] <= (0.01 * (len(states) - 1) + 1) / len(states)
        else:  # and some cycle reaches the p99, so at least one was slowed
            assert figures["slowed_share"] >= 1 / len(states)
    estimator = bench.estimator_update_times(states, "release", origin)
    assert 0 < estimator["p50_us"] <= estimator["p99_us"]
    compiled = bench.estimator_update_times(states, "release", origin, imm_backend="compiled")
    assert 0 < compiled["p50_us"] <= compiled["p99_us"]


def test_the_loop_floor_runs_the_deadline_loop():
    floor = bench.loop_floor(0.3)
    assert set(floor) == {"rate_hz", "period_jitter_p99_us", "missed_ratio"}
    # an empty cycle can never run faster than its deadlines, and the 0.3 s run has ~900 cycles
    assert 0 < floor["rate_hz"] <= bench.CONTROL_RATE_HZ * 1.001
    assert 0.0 <= floor["missed_ratio"] <= 1.0 and floor["period_jitter_p99_us"] >= 0


def test_the_slowed_share_counts_the_cycles_10_us_or_more_over_the_median():
    cycles = np.array([10.0] * 96 + [19.9, 20.0, 35.0, 400.0])
    assert bench.slowed_share(cycles) == pytest.approx(0.03)
    assert bench.slowed_share(np.full(50, 12.0)) == 0.0


def test_spin_gaps_finds_exactly_the_gaps_longer_than_the_threshold():
    # a clock read every 0.2 us, taken away twice: for 12 us, and for exactly the threshold (not a gap)
    readings, now = [], 0
    for step in range(60):
        now += 12_000 if step == 10 else 5_000 if step == 30 else 200
        readings.append(now)
    clock = iter([0, *readings]).__next__
    gaps, elapsed = bench.spin_gaps(readings[-1] / 1e9, threshold_us=5.0, clock=clock)
    assert gaps.tolist() == [12.0]
    assert elapsed == pytest.approx(readings[-1] / 1e9)


def test_the_interruption_figures_count_rate_length_and_time_lost():
    figures = bench.interruption_figures(np.array([10.0, 20.0, 30.0, 40.0]), 0.5)
    assert figures["per_s"] == pytest.approx(8.0)
    assert figures["p50_us"] == pytest.approx(25.0) and 30.0 < figures["p99_us"] <= 40.0
    assert figures["lost_ratio"] == pytest.approx(100e-6 / 0.5)
    # eight a second: one cycle in a hundred meets one when it lasts 1/800 s
    assert figures["cycle_hit_in_1_percent_us"] == pytest.approx(1250.0)
    quiet = bench.interruption_figures(np.array([]), 1.0)
    assert quiet["per_s"] == 0.0 and quiet["lost_ratio"] == 0.0 and quiet["cycle_hit_in_1_percent_us"] is None
    json.dumps(quiet)
    with pytest.raises(ValueError, match="elapsed_s"):
        bench.interruption_figures(np.array([10.0]), 0.0)


def test_the_machine_interruptions_are_measured_on_a_spinning_thread():
    figures = bench.machine_interruptions(0.2)
    assert figures["per_s"] >= 0 and 0.0 <= figures["lost_ratio"] < 1.0
    assert 0.0 <= figures["p50_us"] <= figures["p99_us"]
    if figures["per_s"] > 0:  # a gap is longer than the threshold by definition
        assert figures["p50_us"] > bench.INTERRUPTION_THRESHOLD_US
    json.dumps(figures)


def test_the_interruptions_command_prints_the_figures_as_json(monkeypatch, capsys):
    from flexbase_control.cli import bench as cli

    asked = []
    monkeypatch.setattr(cli, "machine_interruptions",
                        lambda duration_s: asked.append(duration_s) or bench.interruption_figures(np.array([9.0]), 1.0))
    assert cli.main(["--interruptions"]) == 0
    assert asked == [10.0] and json.loads(capsys.readouterr().out)["per_s"] == 1.0


def test_the_offline_step_parts_are_disjoint_shares_of_real_steps():
    figures = bench.offline_step_parts(0.1)
    parts = figures["parts_us_per_step"]
    assert figures["steps"] == 300 and set(parts) == {*bench.OFFLINE_STEP_PARTS, "rest"}
    # every part ran in every step (the estimator on the markers' steps), and the timed parts are
    # disjoint intervals inside the step: what is left of the step's time cannot be negative
    assert all(parts[part] > 0 for part in bench.OFFLINE_STEP_PARTS), parts
    assert parts["rest"] >= 0 and sum(parts.values()) == pytest.approx(figures["step_us"])
    assert figures["with_bag_us_per_step"] > 0 and 0.0 <= figures["bag_share"] < 1.0
    json.dumps(figures)


def test_render_shows_every_figure():
    laws = {law: {"p50_us": 10.0, "p99_us": 20.0, "max_us": 30.0, "ratio_to_floor": 2.0, "slowed_share": 0.0125}
            for law in LAW_NAMES}
    figures = {"kernel_floor_us": 10.0, "kernel_floor_p99_us": 12.5, "laws": laws,
               "estimator": {"p50_us": 1.0, "p99_us": 2.0},
               "estimator_compiled_imm": {"p50_us": 0.5, "p99_us": 0.75},
               "loop": {"rate_hz": 2999.0, "period_jitter_p99_us": 50.0, "missed_ratio": 0.001,
                        "cpu_percent": {"controller": 40.0},
                        "mode_shares": {"run": 0.9, "fallback": 0.05, "hold": 0.05, "safe": 0.0},
                        "estimates_per_marker": 0.5, "bridge_real_time_factor": 0.8},
               "loop_floor": {"rate_hz": 3000.0, "period_jitter_p99_us": 14.0, "missed_ratio": 0.0001},
               "lockstep_rtf": 0.5, "offline_rtf": 3.0,
               "machine": {**bench.machine_figures(), "interruptions": {
                   "per_s": 500.0, "p50_us": 30.0, "p99_us": 80.0, "lost_ratio": 0.016,
                   "cycle_hit_in_1_percent_us": 20.0}}}
    text = bench.render(figures)
    for piece in ("PA cycle", "loop floor", "14 us", "its own p99 12.5 us, 1.25 x",
                  "500 /s, 30 / 80 us, 1.60 % (they set the p99 of any cycle longer than 20 us)",
                  "(2.0 x floor at p99; 1.25 % of cycles slowed by 10 us or more)",
                  "compiled`, p50 / p99 | 0.5 / 0.8 us",
                  "lockstep real-time factor | 0.50", "2999.0 Hz", "fallback / hold / safe | 90.0 / 5.0 / 5.0 / 0.0 %",
                  "estimates published per marker | 0.50", "bridge real-time factor | 0.80"):
        assert piece in text, piece


@pytest.mark.ros
def test_the_loop_figures_say_what_the_realtime_system_did():
    """Beside the deadlines: the controller's modes, the estimator's answers per marker and the bridge's pace, as
    counted by the nodes over the same run (shares of every cycle; never more answers than markers)."""
    figures = bench.loop_figures(2.0)
    shares = figures["mode_shares"]
    assert set(shares) >= {"run", "fallback", "hold", "safe"}
    assert all(0.0 <= share <= 1.0 for share in shares.values()) and sum(shares.values()) == pytest.approx(1.0)
    assert 0.0 < figures["estimates_per_marker"] <= 1.0
    assert 0.0 < figures["bridge_real_time_factor"] <= 1.05  # realtime pacing: never ahead of the wall clock
    assert set(figures["cpu_percent"]) == {"controller", "estimator", "sim_bridge", "recorder"}
    json.dumps(figures)


@pytest.mark.ros
def test_the_publish_floor_publishes_to_reader_processes_that_take_the_messages():
    from flexbase_control.study.publish_floor import measure

    figures = measure((0, 1), 1.0)
    assert set(figures["readers"]) == {"0", "1"}
    for count, row in figures["readers"].items():
        assert row["matched"] == int(count)
        assert len(row["taken"]) == int(count)
        assert 0 < row["p50_us"] <= row["p90_us"] <= row["p99_us"]
    # the reader process really received what was published (best effort, keep last 1: some may be overwritten)
    assert 0 < figures["readers"]["1"]["taken"][0] <= figures["readers"]["1"]["published"]
    assert "per_reader_p50_us" in figures
