# SPDX-License-Identifier: BSD-3-Clause
"""Base spring models: gradient and Hessian are consistent with the potential, rest points, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from flexbase_control.core.stiffness import (
    CubicStiffness,
    LinearStiffness,
    StiffnessError,
    stiffness_from_config,
)

WEIGHT_3D = np.array([0.0, 0.0, -18.4 * 9.81])


def _numeric_gradient(f, b, h=1e-6):
    return np.array([(f(b + h * e) - f(b - h * e)) / (2 * h) for e in np.eye(b.size)])


@pytest.mark.parametrize("spring", [
    LinearStiffness([[2260.0, 100.0, 0.0], [100.0, 2000.0, 50.0], [0.0, 50.0, 2500.0]]),
    CubicStiffness(2260.0, 100.0),
    CubicStiffness([2000.0, 2260.0, 3000.0], [10.0, 100.0, 50.0]),
])
def test_gradient_and_hessian_match_the_potential(spring):
    rng = np.random.default_rng(3)
    for _ in range(20):
        b = rng.uniform(-0.1, 0.1, 3)
        np.testing.assert_allclose(spring.gradient(b), _numeric_gradient(spring.potential, b),
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(spring.hessian(b), _numeric_gradient(spring.gradient, b).T,
                                   rtol=1e-6, atol=1e-5)
        assert spring.potential(b) > 0


def test_linear_rest_point_is_the_static_deflection():
    spring = LinearStiffness(2260.0)
    b_d = spring.rest_point(WEIGHT_3D)
    np.testing.assert_allclose(b_d, [0.0, 0.0, -18.4 * 9.81 / 2260.0], atol=1e-12)


def test_cubic_rest_point_balances_the_weight():
    spring = CubicStiffness(2260.0, 100.0)
    b_d = spring.rest_point(WEIGHT_3D)
    z = b_d[2]
    assert 2260.0 * (z + 100.0 * z**3) == pytest.approx(WEIGHT_3D[2], rel=1e-12)
    assert -18.4 * 9.81 / 2260.0 < z < 0  # a hardening spring deflects less than its linear part


def test_cubic_rest_point_on_one_axis():
    spring = CubicStiffness(2260.0, 100.0, nb=1)
    z = spring.rest_point(np.array([-180.5]))[0]
    assert 2260.0 * (z + 100.0 * z**3) == pytest.approx(-180.5, rel=1e-12)


def test_one_dof_spring():
    spring = stiffness_from_config({"type": "linear", "k_n_per_m": 2260.0}, nb=1)
    assert spring.rest_point(np.array([-180.5]))[0] == pytest.approx(-180.5 / 2260.0)


@pytest.mark.parametrize(("config", "message"), [
    ({"type": "linear", "k_n_per_m": -1.0}, "positive definite"),
    ({"type": "linear", "k_n_per_m": [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
     "positive definite"),
    ({"type": "linear", "k_n_per_m": [[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, "symmetric"),
    ({"type": "linear", "k_n_per_m": [1.0, 2.0]}, "expected a scalar or 3 values"),
    ({"type": "linear", "k_n_per_m": float("nan")}, "finite"),
    ({"type": "linear"}, "k_n_per_m: missing"),
    ({"type": "cubic", "k_n_per_m": 2260.0, "c_per_m2": -5.0}, "softening"),
    ({"type": "cubic", "k_n_per_m": 0.0, "c_per_m2": 5.0}, "positive"),
    ({"type": "quadratic", "k_n_per_m": 1.0}, "unknown spring"),
    ({"type": "linear", "k_n_per_m": 1.0, "c_per_m2": 3.0}, "unknown keys"),
])
def test_invalid_springs_are_refused(config, message):
    with pytest.raises(StiffnessError, match=message):
        stiffness_from_config(config, nb=3)


def test_spring_too_weak_to_carry_the_robot_is_refused():
    with pytest.raises(StiffnessError, match="too weak"):
        LinearStiffness(100.0).rest_point(WEIGHT_3D)
