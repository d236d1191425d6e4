# SPDX-License-Identifier: BSD-3-Clause
"""ROS 2 parameter files read without ROS: the same YAML drives the nodes and the offline experiment.

A parameter file maps node names to ``ros__parameters``; ``/**`` applies to every node.
Nested keys flatten to dotted names (``pa: {kp_s_per_kg: 1}`` is ``pa.kp_s_per_kg``), as rcl does.
Several files merge in order, later values winning, as several ``--params-file`` do.

:func:`check_files` checks the files as the nodes would, before anything runs: every section
is a node's, ``/**`` or ``experiment``; every name is in the schema of its node (flexbase_control/
ros/schemas, sim_bridge/schemas, and study/schemas/experiment.yaml for the ``experiment``
section), a ``/**`` name in some node's; every value has its type and keeps its rules.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from flexbase_control.core.laws.params import flatten
from flexbase_control.paths import resolve_config
from flexbase_control.ros import schema

WILDCARD = "/**"
#: the section read by the command lines only, never by a node
EXPERIMENT = "experiment"
#: the record flexbase-tune writes beside the gains it found (its command, trials, figures); no node reads it
PROVENANCE = "tune"
#: the experiment section's parameters, in the nodes' schema format
EXPERIMENT_SCHEMA = schema.load_resource("flexbase_control.study", "schemas/experiment.yaml")


class _Loader(schema.SAFE_LOADER):
    """PyYAML's safe loader (libyaml's parser where there is one), reading ``1e-3`` as a number as rcl does
    (YAML 1.1 wants ``1.0e-3``)."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                              re.compile(r"^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
                              list("-+0123456789."))


class ConfigError(ValueError):
    """A parameter file that cannot be used, with the file and the reason."""


def read_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """{node name: flat parameters} of one ROS 2 parameter file (node names without leading '/')."""
    try:
        resolved = resolve_config(path)
    except FileNotFoundError as exc:
        raise ConfigError(str(exc)) from None
    try:
        tree = yaml.load(resolved.read_text(), Loader=_Loader)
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


def declared_parameters(files: Iterable[str | Path], node: str) -> dict[str, Any]:
    """The parameters ``node`` takes from these files: what its schema declares, as the node reads them.

    An unknown name that :func:`check_files` let pass (``allow_unknown_parameters``) is dropped
    here, as the node ignores it.
    """
    node_schema = _schemas()[node]
    return {name: value for name, value in node_parameters(files, node).items() if name in node_schema}


def _schemas() -> dict[str, schema.NodeSchema]:
    """The schema of every section a file may hold but ``/**``: the nodes' and the experiment's."""
    return {**{node_schema.node: node_schema for node_schema in schema.all_schemas()},
            EXPERIMENT: EXPERIMENT_SCHEMA}


def check_files(files: Iterable[str | Path]) -> list[str]:
    """Check parameter files as the nodes will, before anything runs; the warnings, or ConfigError.

    Refused: a section that is no node's (``controler``), a name its node does not declare
    (``pa.kp_s_per_kgg``, with the closest known name), a ``/**`` name that no node declares,
    a value of the wrong type (``3`` for a double, as rclpy refuses it) or outside its rules.
    With ``allow_unknown_parameters: true`` for a section (or in ``/**``) its unknown names,
    and with it in ``/**`` unknown sections, are warnings instead.
    """
    files = list(files)
    schemas = _schemas()
    shared = schema.known_to_any_node() | set(EXPERIMENT_SCHEMA.names())
    merged = {name: node_parameters(files, name) for name in schemas}
    wildcard_allows = bool(node_parameters(files, WILDCARD).get(schema.ALLOW_UNKNOWN, False))
    warnings: list[str] = []

    def unknown(problem: str, allowed: bool) -> None:
        if not allowed:
            raise ConfigError(f"{problem}; {schema.ALLOW_UNKNOWN}: true makes this a warning")
        warnings.append(f"{problem} (ignored: {schema.ALLOW_UNKNOWN} is true)")

    for path in files:
        resolved = resolve_config(path)
        for section_name, params in read_params_file(path).items():
            where = f"{resolved}: {section_name}"
            if section_name == WILDCARD:
                for name in sorted(params):
                    if name not in shared and not schema.is_ros_parameter(name):
                        unknown(f"{where}: {name}: not a parameter of any flexbase_control node"
                                f"{schema.did_you_mean(name, shared)}", wildcard_allows)
                continue
            if section_name == PROVENANCE:
                continue  # free-form: what a tune recorded about how these gains were found
            node_schema = schemas.get(section_name)
            if node_schema is None:
                known = [WILDCARD, *schemas]
                unknown(f"{resolved}: section `{section_name}`: no node has this name"
                        f"{schema.did_you_mean(section_name, known)} (known: {', '.join(known)})", wildcard_allows)
                continue
            allowed = bool(merged[section_name].get(schema.ALLOW_UNKNOWN, False))
            for problem in schema.unknown_parameter_problems(node_schema, params):
                unknown(f"{where}: {problem}", allowed)
    for name, node_schema in schemas.items():
        values = merged[name]
        with_defaults = {p.name: p.default for p in node_schema.parameters} | values
        for param_name, value in values.items():
            if param_name not in node_schema:
                continue  # unknown: refused or warned of above; a /** name of another node
            param = node_schema[param_name]
            problem = param.type_problem(value) or (param.problem(value) if param.applies(with_defaults) else "")
            if problem:
                raise ConfigError(f"{_file_setting(files, name, param_name)}: {name}: {problem}")
    return warnings


def _file_setting(files: Iterable[str | Path], node: str, name: str) -> Path | None:
    """The file whose value of parameter ``name`` ``node`` gets: the last to set it (own section or /**)."""
    found = None
    for path in files:
        nodes = read_params_file(path)
        if name in nodes.get(node, {}) or name in nodes.get(WILDCARD, {}):
            found = resolve_config(path)
    return found
