# SPDX-License-Identifier: BSD-3-Clause
"""Shared fixtures: robot models and an isolated ROS environment for tests that start nodes."""

from __future__ import annotations

import os

import pytest

from flexbase_control.core.model import RobotModel

MODEL_FILES = ["miro_flexbase_3d.xml", "miro_linear_guide.xml"]


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the numba kernels once (or load them from the on-disk cache) before any test runs.

    The nodes the tests start load the cache this writes (a fraction of a second); on a fresh
    checkout, without it, each would compile for itself (about half a minute) inside its test's
    start-up deadline.
    """
    from flexbase_control.core.controller import compile_kernels

    compile_kernels(tuple(MODEL_FILES))


@pytest.fixture(scope="session", autouse=True)
def no_shared_memory_left_behind():
    """At the end of the run, remove the Fast DDS segments its killed nodes left in /dev/shm (rosutil)."""
    from rosutil import remove_dead_shm_segments, shm_segments

    present_before = shm_segments()
    yield
    remove_dead_shm_segments(present_before, ending_pid=os.getpid())


@pytest.fixture(autouse=True)
def machine_counters() -> None:
    """Start rosutil.machine_busy()'s window at this test's start: it judges the load of this test alone."""
    from rosutil import mark_test_start

    mark_test_start()


@pytest.fixture(scope="session", params=MODEL_FILES)
def robot(request) -> RobotModel:
    return RobotModel(request.param)


@pytest.fixture(scope="session")
def robot3d() -> RobotModel:
    return RobotModel("miro_flexbase_3d.xml")


@pytest.fixture(scope="session")
def robot_guide() -> RobotModel:
    return RobotModel("miro_linear_guide.xml")


@pytest.fixture()
def ros_env(monkeypatch, worker_domain_id=None) -> dict[str, str]:
    """Environment for ROS processes: localhost discovery and a domain id of this test run's own."""
    domain = str(20 + os.getpid() % 80)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    return dict(os.environ)
