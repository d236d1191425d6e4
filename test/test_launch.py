# SPDX-License-Identifier: BSD-3-Clause
"""The launch file for a full ROS 2 install, imported here with the launch modules stubbed (not on PyPI)."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


class _Recorder:
    """Stands in for a launch class: remembers how it was built."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


@pytest.fixture()
def launch_description(monkeypatch):
    names = {"launch": ["LaunchDescription"], "launch.actions": ["DeclareLaunchArgument"],
             "launch.conditions": ["IfCondition"],
             "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
             "launch_ros.actions": ["Node", "LifecycleNode"], "launch_ros.substitutions": ["FindPackageShare"]}
    for module, classes in names.items():
        stub = types.ModuleType(module)
        for cls in classes:
            setattr(stub, cls, type(cls, (_Recorder,), {}))
        monkeypatch.setitem(sys.modules, module, stub)
    monkeypatch.setitem(sys.modules, "launch_ros", types.ModuleType("launch_ros"))
    spec = importlib.util.spec_from_file_location("flexbase_sim_launch", ROOT / "launch" / "flexbase_sim.launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def test_launch_starts_the_four_nodes_of_this_package(launch_description):
    import importlib.metadata

    entities = launch_description.args[0]
    # managed nodes: launch_ros's LifecycleNode where the install has it (as the stub here does)
    nodes = [e for e in entities if type(e).__name__ == "LifecycleNode"]
    assert len(nodes) == 4
    executables = {n.kwargs["executable"] for n in nodes}
    assert executables == {"sim_bridge", "estimator", "controller", "recorder"}
    scripts = {ep.name for ep in importlib.metadata.distribution("flexbase_control").entry_points
               if ep.group == "console_scripts"}
    assert executables <= scripts, executables - scripts  # ros2 run would find each one
    for node in nodes:
        assert node.kwargs["package"] == "flexbase_control"
        assert node.kwargs["name"] == node.kwargs["executable"]
        params = node.kwargs["parameters"]
        assert len([p for p in params if type(p).__name__ == "PathJoinSubstitution"]) == 2  # gains + scenario
    assert all(n.kwargs["namespace"] == "" for n in nodes)  # LifecycleNode needs one
    followers = [n for n in nodes if n.kwargs["executable"] != "sim_bridge"]
    assert all(any(isinstance(p, dict) and p.get("use_sim_time") is True for p in n.kwargs["parameters"])
               for n in followers)
    assert all(any(isinstance(p, dict) and "autostart" in p for p in n.kwargs["parameters"]) for n in nodes)


def test_launch_arguments_are_declared(launch_description):
    declared = {e.args[0] for e in launch_description.args[0] if type(e).__name__ == "DeclareLaunchArgument"}
    assert {"scenario", "gains", "law", "pacing", "record", "bag", "autostart"} <= declared
