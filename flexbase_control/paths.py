# SPDX-License-Identifier: BSD-3-Clause
"""Where the package's models and configuration presets live, on every kind of install."""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = "flexbase_control"
_HERE = Path(__file__).resolve().parent


def models_dir() -> Path:
    """Directory holding the robot models, MJCF (``.xml``) and their URDF twins (shipped inside the Python package)."""
    return _HERE / "models"


def share_dir() -> Path | None:
    """The package's ament share directory, or None when the package is not in an ament index."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(PACKAGE))
    except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: no AMENT_PREFIX_PATH
        return None


def config_dir() -> Path:
    """Directory of the YAML presets: the source tree, then the ament share, then sys.prefix/share."""
    source_tree = _HERE.parent / "config"
    if source_tree.is_dir():
        return source_tree
    candidates = [source_tree]
    share = share_dir()
    if share is not None:
        candidates.append(share / "config")
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "config")
    for candidate in candidates[1:]:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no configuration directory of {PACKAGE} found (looked in {candidates})")


def resolve_model(name_or_path: str | Path) -> Path:
    """A model file given as a path, or as the bare name of one of the shipped models."""
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    shipped = models_dir() / path.name
    if shipped.is_file() and (path.parent == Path(".") or not path.exists()):
        return shipped
    shipped_names = sorted(p.name for suffix in ("*.xml", "*.urdf") for p in models_dir().glob(suffix))
    raise FileNotFoundError(f"robot model file not found: {name_or_path} (shipped models: {shipped_names})")


def resolve_config(name_or_path: str | Path) -> Path:
    """A YAML preset given as a path, or as the name of a file in config_dir()."""
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    shipped = config_dir() / path.name
    if shipped.is_file():
        return shipped
    raise FileNotFoundError(f"configuration file not found: {name_or_path}")
