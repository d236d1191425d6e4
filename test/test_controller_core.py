# SPDX-License-Identifier: BSD-3-Clause
"""The ROS-free controller cycle: modes, enable condition, run-time changes, and the torque guard."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexbase_control.core.controller import (
    MODE_FALLBACK,
    MODE_HOLD,
    MODE_RUN,
    MODE_SAFE,
    BaseInput,
    ControllerConfigError,
    ControllerCore,
)
from flexbase_control.core.laws import LAW_NAMES, LawParameterError
from flexbase_control.core.laws.params import GAINS
from flexbase_control.core.safety import SafetyConfig, SafetyConfigError, TorqueGuard
from flexbase_control.core.stiffness import LinearStiffness

Q_TASK = np.array([0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0])


def _core(robot, **params):
    return ControllerCore(robot, LinearStiffness(2260.0, robot.nb), {"task.q_desired_rad": Q_TASK, **params})


def _base_at_rest(core, offset=0.0, health="ok"):
    nb = core.robot.nb
    return BaseInput(core.b_rest + offset, np.zeros(nb), np.zeros(nb), np.zeros(nb), np.zeros(nb), health)


def test_modes_follow_input_freshness_and_health(robot3d):
    core = _core(robot3d, law="pa")
    base = _base_at_rest(core)
    core.step(0.0, Q_TASK, np.zeros(7), base)
    assert core.mode == MODE_RUN
    core.step(0.0, Q_TASK, np.zeros(7), base, joint_age_s=0.5)
    assert core.mode == MODE_SAFE
    core.step(0.0, Q_TASK, np.zeros(7), base, joint_age_s=math.nan)
    assert core.mode == MODE_SAFE
    core.step(0.0, Q_TASK, np.zeros(7), base, base_age_s=0.5)
    assert core.mode == MODE_FALLBACK
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core, health="lost"))
    assert core.mode == MODE_FALLBACK
    core.step(0.0, Q_TASK, np.zeros(7), None)
    assert core.mode == MODE_FALLBACK
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core, health="degraded"))
    assert core.mode == MODE_RUN


def test_ci_needs_no_base_state(robot3d):
    core = _core(robot3d, law="ci")
    core.step(0.0, Q_TASK, np.zeros(7), None)
    assert core.mode == MODE_RUN


def test_enable_condition_latches(robot_guide):
    core = _core(robot_guide, law="pa", **{"enable.mode": "base_above", "enable.threshold_m": -0.07})
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core, -0.075))
    assert core.mode == MODE_HOLD
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core, -0.069))
    assert core.mode == MODE_RUN
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core, -0.09))
    assert core.mode == MODE_RUN


def test_safe_mode_is_gravity_compensation_with_damping(robot3d):
    core = _core(robot3d, **{"safety.max_effort_rate_nm_per_s": 1e9})
    dq = np.full(7, 0.1)
    tau = core.step(0.0, Q_TASK, dq, None, joint_age_s=1.0)
    g = pin.computeGeneralizedGravity(robot3d.model, robot3d.create_data(),
                                      robot3d.full_q(core.b_rest, Q_TASK))[3:]
    np.testing.assert_allclose(tau, np.clip(g - 2.0 * dq, -robot3d.effort_limits, robot3d.effort_limits), atol=1e-9)


def test_law_switch_is_validated_and_applied_at_the_next_cycle(robot3d):
    core = _core(robot3d, law="ci")
    core.update_parameters({"law": "pa"})
    assert core.law_name == "ci"  # not before the next cycle
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core))
    assert core.law_name == "pa"
    before = core.gains
    for bad in ({"law": "mpc"}, {"pa.kp_s_per_kg": -1.0}, {"pa.kr_n_per_m": math.nan},
                {"pa.nonsense": 1.0}, {"task.q_desired_rad": [0.0] * 7}, {"rate_hz": 1.0},
                {"law": "ci", "pa.kp_s_per_kg": -1.0}):
        with pytest.raises(LawParameterError):
            core.update_parameters(bad)
        core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core))
        assert core.law_name == "pa" and core.gains == before
    core.update_parameters({"pa.kp_s_per_kg": 0.004})
    core.step(0.0, Q_TASK, np.zeros(7), _base_at_rest(core))
    assert core.gains["pa.kp_s_per_kg"] == 0.004
    assert core.law.gains["pa.kp_s_per_kg"] == 0.004


@pytest.mark.parametrize(("params", "name"), [
    ({"law": "mpc"}, "law"), ({"enable.mode": "sometimes"}, "enable.mode"), ({"enable.axis": 5}, "enable.axis"),
    ({"enable.threshold_m": math.nan}, "enable.threshold_m"), ({"safety.effort_limit_scale": 2.0},
                                                               "safety.effort_limit_scale"),
    ({"safety.max_effort_rate_nm_per_s": -1.0}, "safety.max_effort_rate_nm_per_s"),
    ({"safety.joint_state_timeout_s": 0.0}, "safety.joint_state_timeout_s"),
    ({"safety.bogus": 1.0}, "safety.bogus"), ({"pa.kp_s_per_kg": -1.0}, "pa.kp_s_per_kg"),
    ({"task.q_desired_rad": [0.0] * 3}, "task.q_desired_rad"),
])
def test_invalid_controller_parameters_are_refused_by_name(robot3d, params, name):
    with pytest.raises((ControllerConfigError, LawParameterError, SafetyConfigError), match=rf"^{name}"):
        _core(robot3d, **params)


def test_guard_keeps_torques_finite_within_limits_and_rate():
    limits = np.array([82.0, 82, 45, 45, 28, 10, 10])
    guard = TorqueGuard(limits, SafetyConfig(max_effort_rate_nm_per_s=3000.0), 1 / 3000)
    rng = np.random.default_rng(0)
    previous = np.zeros(7)
    for k in range(2000):
        request = rng.normal(size=7) * 200
        if k % 7 == 0:
            request[rng.integers(7)] = [math.nan, math.inf, -math.inf][k % 3]
        out = guard.apply(request)
        assert np.all(np.isfinite(out))
        assert np.all(np.abs(out) <= limits + 1e-12)
        assert np.all(np.abs(out - previous) <= 1.0 + 1e-12)
        previous = out
    assert guard.rejected > 0 and guard.clamped > 0 and guard.rate_limited > 0


def _gain_strategy():
    return st.fixed_dictionaries({
        spec.name: (st.floats(0.01, 5 * spec.default if spec.default > 0 else 1.0)
                    if spec.strictly_positive else st.floats(0.0, 5 * spec.default if spec.default > 0 else 1.0))
        for spec in GAINS})


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(law=st.sampled_from(LAW_NAMES), gains=_gain_strategy(), data=st.data())
def test_every_guarded_torque_is_safe(robot3d, law, gains, data):
    """Property: random states (near limits and singular poses too), valid gains, any law."""
    core = ControllerCore(robot3d, LinearStiffness(2260.0), {"task.q_desired_rad": Q_TASK, "law": law, **gains})
    limits = robot3d.effort_limits
    max_step = core.safety.max_effort_rate_nm_per_s * core.dt_s
    previous = None  # the first command starts from gravity compensation (checked below)
    lower, upper = robot3d.lower_limits, robot3d.upper_limits
    special = [np.zeros(7), upper - 1e-6, lower + 1e-6, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
               np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0])]  # stretched arm: singular CoM Jacobian
    for _ in range(5):
        if data.draw(st.booleans()):
            q_m = special[data.draw(st.integers(0, len(special) - 1))]
        else:
            q_m = np.array(data.draw(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7)))
            q_m = lower + (q_m + 1.0) / 2.0 * (upper - lower)
        dq_m = np.array(data.draw(st.lists(st.floats(-5.0, 5.0), min_size=7, max_size=7)))
        b = core.b_rest + np.array(data.draw(st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3)))
        vec = lambda scale: np.array(data.draw(st.lists(st.floats(-scale, scale), min_size=3, max_size=3)))  # noqa: E731
        base = BaseInput(b, vec(2.0), vec(20.0), vec(500.0), vec(1e4),
                         data.draw(st.sampled_from(["ok", "degraded", "lost"])))
        tau = core.step(0.0, q_m, dq_m, base, joint_age_s=data.draw(st.sampled_from([0.0, 0.001, 1.0])))
        assert np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= limits + 1e-9)
        if previous is None:
            gravity = pin.computeGeneralizedGravity(robot3d.model, robot3d.create_data(),
                                                    robot3d.full_q(core.b_rest, q_m))[3:]
            previous = np.clip(gravity, -limits, limits)
        assert np.all(np.abs(tau - previous) <= max_step + 1e-9)
        previous = tau


def test_first_command_holds_the_arm_against_gravity(robot_guide):
    """Taking over from the brakes: the first torque is the gravity torque, not a ramp from zero."""
    core = _core(robot_guide, law="ci")
    q = Q_TASK + 0.1
    tau = core.step(0.0, q, np.zeros(7), None)
    g = pin.computeGeneralizedGravity(robot_guide.model, robot_guide.create_data(),
                                      robot_guide.full_q(core.b_rest, q))[1:]
    ci = _core(robot_guide, law="ci", **{"safety.max_effort_rate_nm_per_s": 1e12}).step(0.0, q, np.zeros(7), None)
    max_step = core.safety.max_effort_rate_nm_per_s * core.dt_s
    np.testing.assert_allclose(tau, g + np.clip(ci - g, -max_step, max_step), atol=1e-9)
