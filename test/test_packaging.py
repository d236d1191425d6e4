# SPDX-License-Identifier: BSD-3-Clause
"""The package builds with colcon as an ament_python package, and ros2 run would find its executables."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")
SKIP = {".venv", ".git", "build", "install", "log", "out", ".pytest_cache", ".ruff_cache", ".hypothesis"}


def _console_scripts() -> list[str]:
    dist = importlib.metadata.distribution("flexbase_control")
    return sorted(ep.name for ep in dist.entry_points if ep.group == "console_scripts")


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    workspace = tmp_path_factory.mktemp("ws")
    shutil.copytree(ROOT, workspace / "src" / "flexbase_control",
                    ignore=lambda d, names: [n for n in names if n in SKIP or n.endswith(".egg-info")])
    result = subprocess.run([str(COLCON), "build", "--base-paths", "src"], cwd=workspace,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / "install"


def test_colcon_installs_every_executable_and_the_index_marker(colcon_install):
    prefix = colcon_install / "flexbase_control"
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "flexbase_control"
    assert marker.is_file()
    scripts = _console_scripts()
    for name in scripts:
        exe = prefix / "lib" / "flexbase_control" / name
        assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} missing"


def test_share_directory_found_through_the_ament_index(colcon_install):
    prefix = colcon_install / "flexbase_control"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    code = ("from ament_index_python.packages import get_package_share_directory as g; "
            "print(g('flexbase_control'))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    share = Path(out.stdout.strip())
    assert share == prefix / "share" / "flexbase_control"
    assert (share / "package.xml").is_file()
    shipped = ROOT / "flexbase_control" / "models"
    models = [*shipped.glob("*.xml"), *shipped.glob("*.urdf")]
    assert {m.suffix for m in models} == {".xml", ".urdf"}
    for model in models:
        assert (share / "models" / model.name).is_file()
    configs = sorted(p.name for pattern in ("*.yaml", "*.xml") for p in (ROOT / "config").glob(pattern))
    assert configs, "the package ships configuration presets"
    for name in configs:
        assert (share / "config" / name).is_file()


def test_the_parameter_schemas_are_installed_and_load(colcon_install):
    """The nodes read their schemas at start: colcon installs them as package data, next to the code."""
    prefix = colcon_install / "flexbase_control"
    [site] = prefix.glob("lib/python3*/site-packages")
    for package in ("flexbase_control/ros", "sim_bridge"):
        shipped = sorted(p.relative_to(ROOT) for p in (ROOT / package / "schemas").glob("*.yaml"))
        assert shipped, f"{package} ships no schema"
        for path in shipped:
            assert (site / path).is_file(), f"{path} not installed"
    code = ("import flexbase_control.ros.schema as s; "
            "print(s.__file__); print(sorted(len(x.parameters) for x in s.all_schemas()))")
    env = dict(os.environ, PYTHONPATH=str(site))
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=colcon_install, capture_output=True, text=True,
                         check=True)
    module, counts = out.stdout.split("\n")[:2]
    assert Path(module).is_relative_to(site), module  # the installed copy, not the source tree
    assert counts.startswith("[") and "0" not in counts.strip("[]").split(", "), counts


def test_every_source_file_names_its_licence():
    """Each Python and YAML file of the repository starts with the package's SPDX licence line (LICENSE)."""
    root = Path(__file__).resolve().parents[1]
    files = subprocess.run(["git", "ls-files", "*.py", "*.yaml"], cwd=root, capture_output=True, text=True,
                           check=True).stdout.split()
    assert files
    missing = [f for f in files if (root / f).is_file()
               and "# SPDX-License-Identifier: BSD-3-Clause" not in (root / f).read_text().splitlines()[:2]]
    assert not missing, f"no SPDX line: {missing}"
    assert "Redistribution and use in source and binary forms" in (root / "LICENSE").read_text()
