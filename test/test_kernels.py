# SPDX-License-Identifier: BSD-3-Clause
"""The compiled per-cycle core (flexbase_control/core/kernels.py) against the numpy reference.

Every law is run on both implementations on the same states: 10,000 random states per law over
both shipped models and both spring models, a third of them within 2 % of a joint limit and a
third near the stretched arm, plus random walks on which the null-space basis is carried from
cycle to cycle. The torques must agree to 1e-10 relative to their size (or to cond * eps where IVD's
own singularity makes its inverse ill-conditioned, see _conditioning). The guard, log3 and the
transformation's own identities are checked on the compiled path too.
"""

from __future__ import annotations

import os

import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core import kernels
from flexbase_control.core.controller import DEFAULT_Q_DESIRED_RAD
from flexbase_control.core.coordinates import Coordinates
from flexbase_control.core.laws import LAW_NAMES, ControlState, make_law
from flexbase_control.core.model import RobotModel
from flexbase_control.core.safety import SafetyConfig, TorqueGuard
from flexbase_control.core.stiffness import CubicStiffness, LinearStiffness

RTOL = 1e-10
STATES_PER_LAW = 10_000
CASES = [(model, spring) for model in ("miro_linear_guide.xml", "miro_flexbase_3d.xml")
         for spring in ("linear", "cubic")]


@pytest.fixture(scope="module")
def robots():
    return {name: RobotModel(name) for name in ("miro_linear_guide.xml", "miro_flexbase_3d.xml")}


def _spring(kind: str, nb: int):
    return LinearStiffness(2260.0, nb) if kind == "linear" else CubicStiffness(2260.0, 150.0, nb)


def _random_states(robot: RobotModel, count: int, rng: np.random.Generator):
    """Random arm states: uniform in the joint range, within 2 % of a limit, and near the stretched arm."""
    lower, upper = robot.lower_limits, robot.upper_limits
    span = upper - lower
    for i in range(count):
        kind = i % 3
        if kind == 0:
            q = rng.uniform(lower, upper)
        elif kind == 1:
            q = rng.uniform(lower, upper)
            at_limit = rng.random(robot.n) < 0.5
            near_upper = rng.random(robot.n) < 0.5
            edge = np.where(near_upper, upper - 0.02 * span * rng.random(robot.n),
                            lower + 0.02 * span * rng.random(robot.n))
            q = np.where(at_limit, edge, q)
        else:
            q = rng.normal(scale=0.05, size=robot.n)  # all joints near zero: the arm stretched out straight
            q = np.clip(q, lower, upper)
        nb = robot.nb
        yield ControlState(0.0, q, rng.normal(scale=1.0, size=robot.n), rng.normal(scale=0.05, size=nb),
                           rng.normal(scale=0.3, size=nb), rng.normal(scale=2.0, size=nb),
                           rng.normal(scale=20.0, size=nb), rng.normal(scale=300.0, size=nb))


def _compare(compiled, reference, state) -> float:
    """The difference of the two laws' torques at ``state``, relative to their size and to the round-off the
    state's conditioning allows (see _conditioning); <= 1 passes."""
    try:
        expected = reference.compute(state)
    except np.linalg.LinAlgError:
        with pytest.raises(np.linalg.LinAlgError):
            compiled.compute(state)
        return 0.0
    got = compiled.compute(state)
    relative = float(np.abs(got - expected).max() / max(np.abs(expected).max(), 1.0))
    return relative / max(RTOL, _conditioning(reference) * np.finfo(float).eps)


def _conditioning(law) -> float:
    """How much the law's own algebra amplifies round-off at the state it was last computed at.

    IVD inverts M_2 M_2^T (24), which loses rank where the arm cannot move the base's mass (the arm stretched
    out along a base axis: IVD's own singularity, cond 1e6-1e9 in the stretched-arm samples); any two
    implementations differ there by up to cond * eps. The other laws' systems stay well conditioned.
    """
    if law.name != "ivd":
        return 1.0
    nb = law.robot.nb
    M2 = law.coords.M[:nb, nb:]
    return float(np.linalg.cond(M2 @ M2.T))


@pytest.mark.parametrize("law_name", LAW_NAMES)
def test_compiled_laws_match_the_reference_on_random_states(robots, law_name):
    rng = np.random.default_rng(LAW_NAMES.index(law_name))
    worst = 0.0
    for model, spring_kind in CASES:
        robot = robots[model]
        spring = _spring(spring_kind, robot.nb)
        compiled = make_law(law_name, robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD)
        reference = make_law(law_name, robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD, backend="reference")
        assert compiled.backend == "compiled" and reference.backend == "reference"
        for state in _random_states(robot, STATES_PER_LAW // len(CASES), rng):
            compiled.coords.reset_null_space()
            reference.coords.reset_null_space()
            worst = max(worst, _compare(compiled, reference, state))
    assert worst <= 1.0, f"{worst * RTOL:.2e} relative"


@pytest.mark.parametrize("law_name", ["lvd", "pa"])
@pytest.mark.parametrize("model,spring_kind", CASES)
def test_compiled_laws_match_the_reference_with_the_basis_carried(robots, law_name, model, spring_kind):
    """Along random walks the basis is projected and re-orthonormalised each cycle, in both implementations."""
    robot = robots[model]
    spring = _spring(spring_kind, robot.nb)
    compiled = make_law(law_name, robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD)
    reference = make_law(law_name, robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD, backend="reference")
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(5):
        state = next(_random_states(robot, 1, rng))
        compiled.coords.reset_null_space()
        reference.coords.reset_null_space()
        for _ in range(200):
            state.q_m = np.clip(state.q_m + rng.normal(scale=2e-3, size=robot.n), robot.lower_limits,
                                robot.upper_limits)
            worst = max(worst, _compare(compiled, reference, state))
        # the carried bases agree too (the reference's Z is what the compiled one must track)
        np.testing.assert_allclose(compiled.coords.work.Z, reference.coords.Z, rtol=0, atol=1e-10)
    assert worst <= 1.0, f"{worst * RTOL:.2e} relative"


def test_a_jump_in_the_configuration_reseeds_the_basis_in_both(robots):
    robot = robots["miro_flexbase_3d.xml"]
    spring = _spring("linear", robot.nb)
    compiled = make_law("pa", robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD)
    reference = make_law("pa", robot, spring, {}, q_desired=DEFAULT_Q_DESIRED_RAD, backend="reference")
    rng = np.random.default_rng(3)
    states = list(_random_states(robot, 2, rng))
    for state in states:  # the second state is far from the first: the carried basis drifts past the limit
        assert _compare(compiled, reference, state) <= 1.0
    np.testing.assert_allclose(compiled.coords.work.Z, reference.coords.Z, atol=1e-10)


def test_compiled_transformation_block_diagonalises_the_inertia(robots):
    """T^-T M T^-1 = blockdiag(I/m, Lambda_r, Lambda_v) (paper, (8a)) from the compiled kernel's T^-1."""
    rng = np.random.default_rng(11)
    for robot in robots.values():
        coords = Coordinates(robot)
        nb = robot.nb
        for _ in range(50):
            q = np.concatenate([rng.normal(scale=0.05, size=nb), rng.uniform(robot.lower_limits,
                                                                               robot.upper_limits)])
            coords.reset_null_space()
            coords.update_compiled(q, rng.normal(size=robot.nv))
            work = coords.work
            transformed = work.T_inv.T @ coords.M @ work.T_inv
            np.testing.assert_allclose(transformed[:nb, :nb], np.eye(nb) / robot.m, atol=1e-9)
            off = transformed.copy()
            off[:nb, :nb] = off[nb:2 * nb, nb:2 * nb] = off[2 * nb:, 2 * nb:] = 0.0
            np.testing.assert_allclose(off, 0.0, atol=1e-9 * np.abs(transformed).max())
            np.testing.assert_allclose(work.Lambda_r, transformed[nb:2 * nb, nb:2 * nb], rtol=1e-9)
            np.testing.assert_allclose(work.Z @ work.Z.T, np.eye(robot.n - nb), atol=1e-12)
            np.testing.assert_allclose(work.T[nb:2 * nb, nb:] @ work.Z.T, 0.0, atol=1e-12)


def test_log3_matches_pinocchio_over_every_angle():
    rng = np.random.default_rng(5)
    angles = np.concatenate([[0.0, 1e-12, 1e-8, 1e-5, 1e-4, 2e-4, np.pi - 1e-2, np.pi - 1e-9, np.pi],
                             rng.uniform(0, np.pi, 3000), np.pi - rng.uniform(0, 2e-2, 1000)])
    for angle in angles:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.exp3(angle * axis)
        expected = pin.log3(R)
        got = kernels.log3(np.asfortranarray(R))
        if angle > np.pi - 1e-6:
            # at pi the rotation vector's sign is a matter of convention: +-theta axis are the same rotation
            np.testing.assert_allclose(pin.exp3(got), R, atol=1e-10)
            assert abs(np.linalg.norm(got) - np.linalg.norm(expected)) < 1e-8
        else:
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10 * max(1.0, angle))


def test_compiled_guard_matches_the_reference():
    rng = np.random.default_rng(2)
    limits = np.array([82, 82, 45, 45, 28, 10, 10], dtype=float)
    config = SafetyConfig(max_effort_rate_nm_per_s=3000.0)
    compiled, reference = TorqueGuard(limits, config, 1 / 3000), TorqueGuard(limits, config, 1 / 3000)
    for i in range(5000):
        tau = rng.normal(scale=40.0, size=7) * (rng.random() < 0.9) + compiled.previous
        if i % 97 == 0:
            tau[rng.integers(7)] = rng.choice([np.nan, np.inf, -np.inf])
        if i % 13 == 0:
            tau = compiled.previous + rng.normal(scale=0.1, size=7)  # within the rate limit
        got, expected = compiled.apply(tau), reference.apply_reference(tau)
        np.testing.assert_array_equal(got, expected)
    assert (compiled.rejected, compiled.clamped, compiled.rate_limited) == (
        reference.rejected, reference.clamped, reference.rate_limited)
    assert compiled.rejected > 0 and compiled.clamped > 0 and compiled.rate_limited > 0


def test_a_read_only_install_caches_the_kernels_in_a_writable_directory(tmp_path, monkeypatch):
    """The cache directory numba is given at import: the package's folder if writable, else a user cache folder."""
    import flexbase_control

    package_dir = os.path.dirname(os.path.abspath(flexbase_control.__file__))
    real_access = os.access
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    flexbase_control._choose_numba_cache_dir()
    assert "NUMBA_CACHE_DIR" not in os.environ  # writable here: numba's default, __pycache__ beside the module
    # the same package installed where this user cannot write
    monkeypatch.setattr(os, "access", lambda path, mode: (False if os.path.abspath(path) == package_dir
                                                          else real_access(path, mode)))
    flexbase_control._choose_numba_cache_dir()
    fallback = tmp_path / "flexbase_control" / "numba"
    assert os.environ["NUMBA_CACHE_DIR"] == str(fallback) and fallback.is_dir()
    # a directory the user set wins
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    flexbase_control._choose_numba_cache_dir()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "mine")
