# SPDX-License-Identifier: BSD-3-Clause
"""The camera model: capture rate, latency, noise statistics, seeding, dropouts and outliers."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_bridge.camera import CameraConfig, CameraConfigError, CameraModel, MarkerMeasurement

CALL_RATE_HZ = 3000.0  # the torque loop calls the camera once per control step


def _marker(t_s: float) -> np.ndarray:
    """A moving true marker, so that a sample taken at the wrong time shows."""
    return np.array([0.1 * math.sin(3.0 * t_s), -0.2 + 0.05 * t_s, 0.52 + 0.075 * math.cos(11.0 * t_s)])


def _run(config: CameraConfig, duration_s: float, call_rate_hz: float = CALL_RATE_HZ,
         t0_s: float = 0.0) -> list[tuple[float, MarkerMeasurement]]:
    """(delivery time, measurement) of every sample delivered over the run."""
    camera = CameraModel(config)
    out = []
    for k in range(round(duration_s * call_rate_hz)):
        t = t0_s + k / call_rate_hz
        out.extend((t, m) for m in camera.observe(t, _marker(t)))
    return out


def _quiet(**kwargs) -> CameraConfig:
    return CameraConfig(**({"noise_std_m": 0.0, "latency_s": 0.0} | kwargs))


@pytest.mark.parametrize(("rate_hz", "t0_s"), [(1000.0, 0.0), (700.0, 0.0), (1000.0, 12.345), (250.0, 3.0)])
def test_capture_rate(rate_hz, t0_s):
    delivered = _run(_quiet(rate_hz=rate_hz), 1.0, t0_s=t0_s)
    assert abs(len(delivered) - rate_hz) <= 1
    stamps = np.array([m.stamp_s for _, m in delivered])
    gaps = np.diff(stamps)
    # each sample is taken at the first call at or after its clock instant
    assert gaps.min() >= 1.0 / rate_hz - 1.0 / CALL_RATE_HZ - 1e-9
    assert gaps.max() <= 1.0 / rate_hz + 1.0 / CALL_RATE_HZ + 1e-9


def test_at_most_one_capture_per_call_and_no_catching_up_after_a_pause():
    camera = CameraModel(_quiet(rate_hz=5000.0))  # faster than the calls: one sample per call
    assert sum(len(camera.observe(k / CALL_RATE_HZ, _marker(0.0))) for k in range(300)) == 300
    camera = CameraModel(_quiet())
    for k in range(100):
        camera.observe(k / 1000, _marker(0.0))
    after_pause = [camera.observe(1.0 + k / CALL_RATE_HZ, _marker(0.0)) for k in range(300)]
    assert sum(map(len, after_pause)) == 100  # the 1 kHz clock goes on, missed instants are lost
    assert all(len(after_pause[k]) == (k % 3 == 0) for k in range(300))


def test_noise_free_sample_is_the_true_position_at_its_stamp():
    for _, measurement in _run(_quiet(latency_s=2e-3), 0.2):
        np.testing.assert_allclose(measurement.position, _marker(measurement.stamp_s), atol=1e-15)
        assert not measurement.is_outlier


@pytest.mark.parametrize("latency_s", [0.0, 1e-3, 2.5e-3, 0.02])
def test_latency(latency_s):
    delivered = _run(_quiet(latency_s=latency_s), 0.5)
    delays = np.array([t - m.stamp_s for t, m in delivered])
    assert delays.min() >= latency_s - 1e-9
    assert delays.max() < latency_s + 1.0 / CALL_RATE_HZ  # within one call period
    assert abs(len(delivered) - (0.5 - latency_s) * 1000) <= 1  # the rest is still in flight


def test_noise_is_white_gaussian_with_the_configured_std():
    sigma = 0.5e-3
    delivered = _run(CameraConfig(noise_std_m=sigma, latency_s=0.0), 20.0, call_rate_hz=1000.0)
    errors = np.array([m.position - _marker(m.stamp_s) for _, m in delivered])
    n = len(errors)
    assert n == 20000
    # the sample std of n normal draws has a relative standard error 1/sqrt(2n) = 0.5 %
    np.testing.assert_allclose(errors.std(axis=0), sigma, rtol=4.0 / math.sqrt(2 * n))
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=4.0 * sigma / math.sqrt(n))
    correlation = np.corrcoef(errors.T)
    np.testing.assert_allclose(correlation, np.eye(3), atol=4.0 / math.sqrt(n))  # axes independent
    for axis in range(3):  # white: no correlation between successive samples
        lag1 = np.corrcoef(errors[1:, axis], errors[:-1, axis])[0, 1]
        assert abs(lag1) < 4.0 / math.sqrt(n)
    kurtosis = np.mean((errors / sigma) ** 4, axis=0)
    np.testing.assert_allclose(kurtosis, 3.0, atol=0.25)  # Gaussian tails (std error ~0.04)


def _as_arrays(delivered):
    return (np.array([m.stamp_s for _, m in delivered]), np.array([m.position for _, m in delivered]),
            np.array([m.is_outlier for _, m in delivered]))


def test_same_seed_repeats_and_another_seed_differs():
    config = CameraConfig(dropout_rate_hz=5.0, outlier_probability=0.05, seed=7)
    first, again = _run(config, 1.0), _run(config, 1.0)
    assert [m for _, m in first] == [m for _, m in again]
    other = _run(dataclasses.replace(config, seed=8), 1.0)
    stamps, positions, _ = _as_arrays(first)
    other_stamps, other_positions, _ = _as_arrays(other)
    assert len(stamps) != len(other_stamps) or not np.array_equal(positions, other_positions)


def test_reset_goes_back_to_the_seed():
    camera = CameraModel(CameraConfig(dropout_rate_hz=5.0, outlier_probability=0.05, seed=3))
    runs = []
    for _ in range(2):
        camera.reset()
        runs.append([m for k in range(3000) for m in camera.observe(k / 3000, _marker(k / 3000))])
    assert runs[0] == runs[1] and len(runs[0]) > 500  # about 1 - exp(-0.25) = 22 % dropped


def test_noise_of_a_sample_does_not_depend_on_the_dropout_settings():
    plain = {m.stamp_s: m.position for _, m in _run(CameraConfig(seed=5), 1.0)}
    gappy = {m.stamp_s: m.position for _, m in _run(CameraConfig(seed=5, dropout_rate_hz=10.0), 1.0)}
    assert 0 < len(gappy) < len(plain)
    for stamp, position in gappy.items():
        np.testing.assert_array_equal(position, plain[stamp])


def test_forced_dropout_windows_deliver_nothing():
    windows = ((0.2, 0.3), (0.55, 0.56))
    stamps, _, _ = _as_arrays(_run(_quiet(forced_dropouts=windows), 1.0))
    for start, end in windows:
        assert not np.any((stamps >= start) & (stamps < end))
        assert np.any((stamps >= start - 0.005) & (stamps < start))  # samples right before and after
        assert np.any((stamps >= end) & (stamps < end + 0.005))
    assert abs(len(stamps) - (1000 - 100 - 10)) <= 1


def test_random_dropouts_follow_the_burst_model():
    rate_hz, burst_s, duration_s = 2.0, 0.05, 100.0
    camera = CameraModel(_quiet(dropout_rate_hz=rate_hz, dropout_burst_s=burst_s, seed=11))
    received = np.array([bool(camera.observe(k / 1000, _marker(k / 1000))) for k in range(int(duration_s * 1000))])
    missing = ~received
    # Poisson onsets of rate r, each blanking a burst of length L: dropped fraction 1 - exp(-r L),
    # distinct gaps start at r exp(-r L) per second (an onset within L of the last one merges)
    expected_fraction = 1.0 - math.exp(-rate_hz * burst_s)
    expected_gaps = rate_hz * duration_s * math.exp(-rate_hz * burst_s)
    starts = np.flatnonzero(missing[1:] & ~missing[:-1]) + 1
    ends = np.flatnonzero(~missing[1:] & missing[:-1]) + 1
    lengths = ends - starts[: len(ends)]
    assert abs(len(starts) - expected_gaps) < 4.0 * math.sqrt(expected_gaps)
    assert abs(missing.mean() - expected_fraction) < 0.03
    assert lengths.min() == round(burst_s * 1000)  # a gap is at least one (fixed-length) burst
    assert camera.dropped_count == missing.sum() and camera.capture_count == missing.size


def test_outliers_are_flagged_and_of_the_configured_size():
    probability, magnitude = 0.1, 0.05
    delivered = _run(_quiet(outlier_probability=probability, outlier_magnitude_m=magnitude), 10.0,
                     call_rate_hz=1000.0)
    stamps, positions, flags = _as_arrays(delivered)
    offsets = positions - np.array([_marker(t) for t in stamps])
    distance = np.linalg.norm(offsets, axis=1)
    n = len(flags)
    assert abs(flags.mean() - probability) < 4.0 * math.sqrt(probability * (1 - probability) / n)
    np.testing.assert_allclose(distance[flags], magnitude, rtol=1e-9)
    np.testing.assert_allclose(distance[~flags], 0.0, atol=1e-15)
    directions = offsets[flags] / magnitude
    np.testing.assert_allclose(directions.mean(axis=0), 0.0, atol=4.0 / math.sqrt(3 * flags.sum()))


def test_noisy_outlier_is_the_noisy_sample_moved_by_the_magnitude():
    sigma, magnitude = 0.5e-3, 0.05
    delivered = _run(CameraConfig(noise_std_m=sigma, latency_s=0.0, outlier_probability=0.5), 1.0)
    stamps, positions, flags = _as_arrays(delivered)
    distance = np.linalg.norm(positions - np.array([_marker(t) for t in stamps]), axis=1)
    assert np.all(np.abs(distance[flags] - magnitude) < 6 * sigma)
    assert np.all(distance[~flags] < 6 * sigma)


def test_time_must_not_go_backwards():
    camera = CameraModel()
    camera.observe(1.0, _marker(1.0))
    with pytest.raises(CameraConfigError, match="t_s"):
        camera.observe(0.5, _marker(0.5))
    with pytest.raises(CameraConfigError, match="marker_position"):
        camera.observe(1.1, [0.0, np.nan, 0.0])


@pytest.mark.parametrize(("field", "value"), [
    ("rate_hz", 0.0), ("rate_hz", math.inf), ("noise_std_m", -1e-3), ("latency_s", -1.0),
    ("dropout_rate_hz", -1.0), ("dropout_burst_s", 0.0), ("outlier_probability", 1.5),
    ("outlier_probability", math.nan), ("outlier_magnitude_m", -0.1), ("seed", -1), ("seed", 1.5),
    ("forced_dropouts", ((0.3, 0.2),)), ("forced_dropouts", ((0.1,),)), ("noise_std_m", "x"),
])
def test_invalid_config_is_refused_by_name(field, value):
    with pytest.raises(CameraConfigError, match=field):
        CameraConfig(**{field: value})


def test_config_from_mapping():
    config = CameraConfig.from_mapping({"rate_hz": 500, "forced_dropouts": [[1.0, 2.0]], "seed": 4})
    assert config.rate_hz == 500.0 and config.forced_dropouts == ((1.0, 2.0),) and config.seed == 4
    with pytest.raises(CameraConfigError, match="noise_sigma"):
        CameraConfig.from_mapping({"noise_sigma": 1e-3})
