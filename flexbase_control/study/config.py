# SPDX-License-Identifier: BSD-3-Clause
"""ROS 2 parameter files read without ROS: the same YAML drives the nodes and the offline experiment.

A parameter file maps node names to ``ros__parameters``; ``/**`` applies to every node.
Nested keys flatten to dotted names (``pa: {kp_s_per_kg: 1}`` is ``pa.kp_s_per_kg``), as rcl does.
Several files merge in order, later values winning, as several ``--params-file`` do.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from flexbase_control.core.laws.params import flatten
from flexbase_control.paths import resolve_config

WILDCARD = "/**"


class ConfigError(ValueError):
    """A parameter file that cannot be used, with the file and the reason."""


def read_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """{node name: flat parameters} of one ROS 2 parameter file (node names without leading '/')."""
    try:
        resolved = resolve_config(path)
    except FileNotFoundError as exc:
        raise ConfigError(str(exc)) from None
    try:
        tree = yaml.safe_load(resolved.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{resolved}: not valid YAML ({exc})") from None
    if tree is None:
        return {}
    if not isinstance(tree, Mapping):
        raise ConfigError(f"{resolved}: expected a mapping of node names, got {type(tree).__name__}")
    nodes: dict[str, dict[str, Any]] = {}
    for node, section in tree.items():
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            raise ConfigError(f"{resolved}: node {node!r} has no ros__parameters")
        params = section["ros__parameters"]
        if params is None:
            params = {}
        if not isinstance(params, Mapping):
            raise ConfigError(f"{resolved}: ros__parameters of {node!r} must be a mapping")
        key = node if node == WILDCARD else str(node).strip("/").split("/")[-1]
        nodes.setdefault(key, {}).update(flatten(params))
    return nodes


def node_parameters(files: Iterable[str | Path], node: str) -> dict[str, Any]:
    """The flat parameters ``node`` gets from these files: the wildcard section, then its own."""
    merged: dict[str, Any] = {}
    for path in files:
        nodes = read_params_file(path)
        merged.update(nodes.get(WILDCARD, {}))
        merged.update(nodes.get(node, {}))
    return merged


def section(params: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """The parameters under ``prefix.`` with the prefix removed: section(p, 'camera') -> {'rate_hz': ...}."""
    start = prefix + "."
    return {name[len(start):]: value for name, value in params.items() if name.startswith(start)}


def unflatten(params: Mapping[str, Any]) -> dict[str, Any]:
    """{'a.b': 1} -> {'a': {'b': 1}}: the inverse of flatten, for writing parameter files."""
    tree: dict[str, Any] = {}
    for name, value in params.items():
        node = tree
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree
