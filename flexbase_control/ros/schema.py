# SPDX-License-Identifier: BSD-3-Clause
"""The nodes' parameter schemas: one YAML file per node states every parameter once.

A schema is written in the format of generate_parameter_library: a mapping named after the
node whose nested groups end in parameters, each with ``type`` (bool, int, double, string,
bool_array, int_array, double_array, string_array), ``default_value``, ``description``,
``read_only`` (default false: settable at run time) and ``validation``, a mapping of that
library's validators to their arguments: ``gt<>``, ``gt_eq<>``, ``lt<>``, ``lt_eq<>``,
``bounds<>`` (inclusive), ``one_of<>``, ``subset_of<>``, ``fixed_size<>``, ``size_gt<>``,
``size_lt<>``, ``not_empty<>``, ``unique<>``, ``element_bounds<>``, ``lower_element_bounds<>``
and ``upper_element_bounds<>``; the comparisons apply to every element of an array. Added
for what that format has no field for:

- ``unit``: the SI unit of the value (the parameter's name carries it too);
- ``default_value: null`` (or none given): declared with its type but no value, "unset", which
  the description explains (a ``[]`` in a parameter file arrives as unset too);
- ``dynamic_typing: true``: declared without a fixed type, so that a ``double`` also takes an
  integer (``ros2 param set /controller pa.kr_n_per_m 12000``) and a ``double_array`` also a
  single number (one value for every axis); anything else is refused by name here;
- ``only_when: {other: value}``: the parameter is read, and so validated, only when another
  parameter has that value (a cubic spring's hardening, the release scenario's time);
- ``default_from: model``: the default is the loaded model's (its arm joints), so the node
  declares it once the model is loaded (:meth:`NodeSchema.declare_deferred`);
- ``constraints``: the rules that need more than the value (the model, other parameters,
  the file system); they are checked in the node's code and listed here for the docs.

Every double (and every element of a double array) must also be finite.

From a schema come the node's declarations and the validation of its values at start and
at run time (:class:`NodeSchema`), the parameter tables of docs/nodes.md (``python -m
flexbase_control.ros.schema --write-docs``; ``--check`` fails when they differ) and the
invalid values of test/test_parameters.py.
"""

from __future__ import annotations

import argparse
import copy
import difflib
import functools
import importlib.resources
import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from flexbase_control.ros.declarations import NodeStartError, ParamSpec

if TYPE_CHECKING:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

# rclpy is imported only where a node is at hand: the offline tools read these schemas in processes that
# must not load ROS (flexbase_control/ros/declarations.py says why)
#: the schema's type names and the names of the ROS parameter types (rclpy's Parameter.Type) they declare
TYPES: dict[str, str] = {
    "bool": "BOOL", "int": "INTEGER", "double": "DOUBLE", "string": "STRING", "bool_array": "BOOL_ARRAY",
    "int_array": "INTEGER_ARRAY", "double_array": "DOUBLE_ARRAY", "string_array": "STRING_ARRAY",
}
#: validator name: number of arguments
VALIDATORS: dict[str, int] = {
    "gt": 1, "gt_eq": 1, "lt": 1, "lt_eq": 1, "bounds": 2, "one_of": 1, "subset_of": 1, "fixed_size": 1,
    "size_gt": 1, "size_lt": 1, "not_empty": 0, "unique": 0, "element_bounds": 2, "lower_element_bounds": 1,
    "upper_element_bounds": 1,
}
_LEAF_KEYS = {"type", "default_value", "description", "read_only", "validation", "unit", "dynamic_typing",
              "only_when", "default_from", "constraints"}
_DEFAULT_SOURCES = {"model": "the model's"}
#: where each node's schema is: (package, resource inside it)
NODE_SCHEMAS: dict[str, tuple[str, str]] = {
    "controller": ("flexbase_control.ros", "schemas/controller.yaml"),
    "estimator": ("flexbase_control.ros", "schemas/estimator.yaml"),
    "sim_bridge": ("sim_bridge", "schemas/sim_bridge.yaml"),
    "recorder": ("flexbase_control.ros", "schemas/recorder.yaml"),
}


#: what rclpy and rcl give every node beside its schema: the clock source and the type description service
ROS_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
#: rclpy's QoS overrides (``qos_overrides./topic.publisher.depth``) are read by rclpy itself
ROS_PARAMETER_PREFIXES = ("qos_overrides.",)
#: the parameter, in every node's schema, that turns the refusal of unknown parameters into a warning
ALLOW_UNKNOWN = "allow_unknown_parameters"
#: the name of the rcl node that reads, beside a node, the parameters a wildcard section (``/**``) gives
_PROBE_NODE = "flexbase_parameter_probe"


class SchemaError(ValueError):
    """A schema file that does not follow the format; the message names the file and the parameter."""


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_sequence(value: Any) -> bool:
    # rclpy hands array parameters over as lists or as array.array
    return (isinstance(value, Sequence) and not isinstance(value, str | bytes)) or hasattr(value, "typecode")


def _fmt(value: Any) -> str:
    """A bound or value as the messages and the docs write it (0.001, not 1e-03; 3000, not 3000.0)."""
    if isinstance(value, float):
        return f"{value:g}"
    if _is_sequence(value):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def _literal(value: Any) -> str:
    """A default as a parameter file writes it (3000.0, "world" as world, [""] as [""])."""
    if isinstance(value, list):
        return "[" + ", ".join(f'"{v}"' if isinstance(v, str) else _literal(v) for v in value) + "]"
    if isinstance(value, bool):
        return str(value).lower()
    if value == "":
        return '""'
    return repr(value) if isinstance(value, float) else str(value)


def _value(value: Any) -> str:
    """A refused value as a message shows it: as Python writes it (-1.0, 'fast', [0.0, nan])."""
    return repr(list(value)) if _is_sequence(value) else repr(value)


@dataclass(frozen=True)
class ParameterSchema:
    """One parameter of a node's schema (see the module docstring for the fields)."""

    name: str
    type: str
    default: Any
    description: str
    read_only: bool = False
    unit: str = ""
    validation: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    dynamic_typing: bool = False
    only_when: Mapping[str, Any] = field(default_factory=dict)
    default_from: str = ""
    constraints: str = ""

    @property
    def ros_type(self) -> Parameter.Type:
        """The ROS parameter type (a dynamically typed parameter takes others too)."""
        from rclpy.parameter import Parameter

        return Parameter.Type[TYPES[self.type]]

    @property
    def is_array(self) -> bool:
        """Whether the value is a list."""
        return self.type.endswith("_array")

    def validator(self, name: str) -> tuple[Any, ...] | None:
        """The arguments of validator ``name`` (``gt`` for ``gt<>``), or None if the parameter has none."""
        return next((args for validator, args in self.validation if validator == name), None)

    def applies(self, values: Mapping[str, Any]) -> bool:
        """Whether the parameter is read with these other values (``only_when``)."""
        return all(values.get(other) == wanted for other, wanted in self.only_when.items())

    def spec(self, default: Any = None) -> ParamSpec:
        """The declaration: its default (or ``default`` for a deferred one), descriptor text and typing."""
        if self.default_from:
            value = default
        elif self.default is None:
            # a typed parameter without a value: "unset"; a dynamic one without a value has no type yet
            value = None if self.dynamic_typing else self.ros_type
        else:
            value = self.default
        text = f"{self.description}, {self.unit}" if self.unit else self.description
        if not self.read_only:
            text += " (run-time)"
        return ParamSpec(self.name, value, text, read_only=self.read_only, dynamic_typing=self.dynamic_typing)

    def type_problem(self, value: Any) -> str:
        """'' when a parameter file's ``value`` has a type the node's declaration takes, else why not.

        What rclpy refuses at start, said without ROS (for the offline checks of the same files):
        a double takes no integer (write 3.0) unless dynamically typed, an array no other element type.
        """
        if value is None or self.dynamic_typing:  # unset; a dynamic one is checked by problem()
            return ""
        element = self.type.removesuffix("_array")
        checks = {"bool": lambda v: isinstance(v, bool),
                  "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
                  "double": lambda v: isinstance(v, float), "string": lambda v: isinstance(v, str)}
        words = {"bool": "true or false", "int": "an integer", "double": "a number with a decimal point (3.0, not 3)",
                 "string": "a string"}
        if self.is_array:
            if not isinstance(value, list):
                return f"{self.name}: expected a list of {element}s, got {value!r}"
            if value and not all(checks[element](v) for v in value):
                return f"{self.name}: expected a list of {element}s, each {words[element]}, got {value!r}"
            return ""
        if not checks[element](value):
            return f"{self.name}: expected {words[element]}, got {value!r}"
        return ""

    def problem(self, value: Any) -> str:
        """'' when ``value`` is valid by the schema, else why not (the message starts with the name)."""
        name, unit = self.name, f" {self.unit}" if self.unit else ""
        if value is None:  # unset, or `[]` in a parameter file
            if self.validator("not_empty") is not None:
                return f"{name}: must not be empty"
            return ""
        if self.dynamic_typing:
            if self.type == "double" and not _is_number(value):
                return f"{name}: expected a number, got {value!r}"
            if self.type == "double_array" and not _is_number(value) and not (
                    _is_sequence(value) and all(_is_number(v) for v in value)):
                return f"{name}: expected a number or a list of numbers, got {value!r}"
        elements = list(value) if _is_sequence(value) else [value]
        numeric = self.type in ("double", "double_array", "int", "int_array")
        if self.type.startswith("double") and not all(math.isfinite(v) for v in elements):
            return f"{name}: values must be finite, got {_value(value)}" if _is_sequence(value) \
                else f"{name}: must be finite, got {_value(value)}"
        every = "every value " if _is_sequence(value) else ""
        for validator, args in self.validation:
            if numeric and validator in ("gt", "gt_eq", "lt", "lt_eq", "bounds", "element_bounds",
                                         "lower_element_bounds", "upper_element_bounds"):
                low, high, low_open, high_open = _interval(validator, args)
                for v in elements:
                    if (low is not None and (v < low or (low_open and v == low))) or (
                            high is not None and (v > high or (high_open and v == high))):
                        return f"{name}: {every}must {_rule(validator, args)}{unit}, got {_value(value)}"
            elif validator == "one_of" and value not in args[0]:
                return f"{name}: expected one of {', '.join(map(str, args[0]))}, got {value!r}"
            elif validator == "subset_of" and any(v not in args[0] for v in elements):
                return f"{name}: every entry must be one of {', '.join(map(str, args[0]))}, got {_value(value)}"
            elif validator in ("fixed_size", "size_gt", "size_lt", "not_empty") and not hasattr(value, "__len__"):
                continue  # a dynamically typed array given as one number: nothing to count
            elif validator == "fixed_size" and len(value) != args[0]:
                return f"{name}: expected {args[0]} values, got {len(value)}"
            elif validator == "size_gt" and not len(value) > args[0]:
                return f"{name}: expected more than {args[0]} values, got {len(value)}"
            elif validator == "size_lt" and not len(value) < args[0]:
                return f"{name}: expected fewer than {args[0]} values, got {len(value)}"
            elif validator == "not_empty" and len(value) == 0:
                return f"{name}: must not be empty"
            elif validator == "unique":
                twice = next((v for i, v in enumerate(elements) if v in elements[:i]), None)
                if twice is not None:
                    return f"{name}: {twice!r} is listed twice"
        return ""

    def rules(self) -> str:
        """The valid values in words, for the docs (what the schema checks, then what the code checks)."""
        parts = []
        validation = list(self.validation)
        lower = next(((v, a) for v, a in validation if v in ("gt", "gt_eq")), None)
        upper = next(((v, a) for v, a in validation if v in ("lt", "lt_eq")), None)
        if lower and upper:  # one interval, (0, 1], rather than "> 0, <= 1"
            validation = [(v, a) for v, a in validation if (v, a) not in (lower, upper)]
            parts.append(f"{'(' if lower[0] == 'gt' else '['}{_fmt(lower[1][0])}, "
                         f"{_fmt(upper[1][0])}{')' if upper[0] == 'lt' else ']'}")
        for validator, args in validation:
            if validator == "one_of":
                parts.append(" \\| ".join(f"`{v}`" for v in args[0]))
            elif validator == "subset_of":
                parts.append("each of " + " \\| ".join(f"`{v}`" for v in args[0]))
            elif validator == "fixed_size":
                parts.append(f"{args[0]} values")
            elif validator == "size_gt":
                parts.append(f"more than {args[0]} values")
            elif validator == "size_lt":
                parts.append(f"fewer than {args[0]} values")
            elif validator == "not_empty":
                parts.append("not empty")
            elif validator == "unique":
                parts.append("no entry twice")
            else:
                parts.append(_rule(validator, args, words=False))
        text = ", ".join(parts)
        if self.only_when:
            when = " and ".join(f"`{k}` is `{_fmt(v)}`" for k, v in self.only_when.items())
            text = f"{text} (read when {when})" if text else f"read when {when}"
        if self.constraints:
            text = f"{text}; {self.constraints}" if text else self.constraints
        return text


def edge_values(param: ParameterSchema) -> list[tuple[str, Any, bool]]:
    """(kind, value, valid) at and beyond each rule of ``param``: the cases test/test_parameters.py runs.

    Below and above every bound, on an excluded bound, at an included lower bound (valid), outside
    ``one_of`` (an unknown value, the empty string, the default in the wrong case), a list one short
    and one long of ``fixed_size``, empty for ``not_empty``, an entry twice for ``unique``, and
    non-finite numbers. An included upper bound is left to the tests written by hand: running a
    node at it can be costly (a 60 s drain, SCHED_FIFO priority 99).
    """
    out: list[tuple[str, Any, bool]] = []
    integer = param.type in ("int", "int_array")
    scalar_numeric = param.type in ("double", "int") or (param.dynamic_typing and param.type == "double_array")
    if param.type.startswith("double"):
        if scalar_numeric:
            out += [("nan", math.nan, False), ("inf", math.inf, False), ("-inf", -math.inf, False)]
        size = param.validator("fixed_size")
        base = param.default if isinstance(param.default, list) else ([0.0] * size[0] if size else None)
        if base:
            out += [(f"{kind} element", [value, *base[1:]], False)
                    for kind, value in (("nan", math.nan), ("inf", math.inf), ("-inf", -math.inf))]

    def step(bound: float) -> float:
        return 1 if integer else (abs(bound) or 1.0)

    for validator, args in param.validation:
        if validator in ("gt", "gt_eq", "lt", "lt_eq", "bounds") and scalar_numeric:
            low, high, low_open, high_open = _interval(validator, args)
            if low is not None:
                out.append((f"below {_fmt(low)}", low - step(low), False))
                out.append((f"{_fmt(low)}: excluded", low, False) if low_open
                           else (f"{_fmt(low)}: the lowest allowed", low, True))
            if high is not None:
                out.append((f"above {_fmt(high)}", high + step(high), False))
                if high_open:
                    out.append((f"{_fmt(high)}: excluded", high, False))
        elif validator == "one_of":
            allowed = list(args[0])
            out.append(("not one of the allowed", "no_such_value", False))
            if "" not in allowed:
                out.append(("empty string", "", False))
            word = param.default if param.default in allowed else allowed[0]
            if isinstance(word, str) and word.upper() not in allowed and word.upper() != word:
                out.append(("wrong case", word.upper(), False))
        elif validator == "fixed_size":
            n = args[0]
            base = param.default if isinstance(param.default, list) else [0 if integer else 0.0] * n
            if n > 1:
                out.append(("too short", base[: n - 1], False))
            out.append(("too long", [*base, base[-1]], False))
        elif validator == "not_empty":
            out.append(("empty", None if param.is_array else "", False))
        elif validator == "unique" and param.default:
            out.append(("an entry twice", [param.default[0], param.default[0]], False))
    return out


def _interval(validator: str, args: tuple[Any, ...]) -> tuple[Any, Any, bool, bool]:
    """(low, high, low excluded, high excluded) of a comparison validator."""
    if validator in ("bounds", "element_bounds"):
        return args[0], args[1], False, False
    if validator in ("gt", "gt_eq", "lower_element_bounds"):
        return args[0], None, validator == "gt", False
    return None, args[0], False, validator == "lt"  # lt, lt_eq, upper_element_bounds


def _rule(validator: str, args: tuple[Any, ...], words: bool = True) -> str:
    """A comparison validator as 'be > 0' (``words``, for messages) or '> 0' (for the docs)."""
    low, high, low_open, high_open = _interval(validator, args)
    if low is not None and high is not None:
        text = f"{'(' if low_open else '['}{_fmt(low)}, {_fmt(high)}{')' if high_open else ']'}"
        return f"lie in {text}" if words else text
    if low is not None:
        text = f"{'>' if low_open else '>='} {_fmt(low)}"
    else:
        text = f"{'<' if high_open else '<='} {_fmt(high)}"
    return f"be {text}" if words else text


@dataclass(frozen=True)
class NodeSchema:
    """The parameters of one node, in declaration order; declares, validates and documents them."""

    node: str
    parameters: tuple[ParameterSchema, ...]
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_name", {p.name: p for p in self.parameters})

    def __getitem__(self, name: str) -> ParameterSchema:
        """The parameter ``name`` (KeyError if the node has none of that name)."""
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        """Whether the node has a parameter ``name``."""
        return name in self._by_name

    def names(self) -> list[str]:
        """Every parameter's name, in declaration order."""
        return [p.name for p in self.parameters]

    def runtime_names(self) -> frozenset[str]:
        """The parameters that can change while the node runs (not read-only)."""
        return frozenset(p.name for p in self.parameters if not p.read_only)

    def specs(self) -> tuple[ParamSpec, ...]:
        """The declarations made at start (a parameter whose default comes from the model waits for it)."""
        return tuple(p.spec() for p in self.parameters if not p.default_from)

    def declare(self, node: Node) -> dict[str, Any]:
        """Declare the parameters, validate their values and return them; NodeStartError names a bad one.

        A parameter the files or overrides give the node that no schema knows is refused
        (:func:`check_unknown_parameters`), a warning with ``allow_unknown_parameters: true``.
        """
        from flexbase_control.ros.common import declare

        values = declare(node, self.specs(), also_known=self.names(), log_ignored=False)
        check_unknown_parameters(node, self, allow=bool(values.get(ALLOW_UNKNOWN, False)))
        self.validate(values)
        return values

    def declare_deferred(self, node: Node, name: str, default: Any) -> Any:
        """Declare a parameter whose default comes from the model (``default_from``), validated; its value."""
        from flexbase_control.ros.common import declare

        spec = self[name].spec(default)
        value = declare(node, [spec], also_known=self.names(), log_ignored=False)[name]
        self.validate({name: value})
        return value

    def problem(self, name: str, value: Any) -> str:
        """'' when ``value`` is valid for parameter ``name`` by the schema, else why not (a run-time change)."""
        if name not in self:
            return f"{name}: not a parameter of the {self.node}"
        return self[name].problem(value)

    def validate(self, values: Mapping[str, Any]) -> None:
        """Raise NodeStartError for the first value the schema refuses (parameters not read are skipped)."""
        for name, value in values.items():
            param = self[name]
            if param.applies(values) and (problem := param.problem(value)):
                raise NodeStartError(problem)

    def markdown_table(self) -> str:
        """The parameter table of docs/nodes.md."""
        rows = ["| name | type | default | unit | valid values | set | description |",
                "|---|---|---|---|---|---|---|"]
        for p in self.parameters:
            kind = p.type + (" (or int)" if p.dynamic_typing and p.type == "double" else "")
            kind += " (or one number)" if p.dynamic_typing and p.type == "double_array" else ""
            if p.default_from:
                default = _DEFAULT_SOURCES[p.default_from]
            elif p.default is None:
                default = "unset"
            else:
                default = f"`{_literal(p.default)}`"
            cells = [f"`{p.name}`", kind, default, p.unit, p.rules(), "start" if p.read_only else "run time",
                     p.description]
            rows.append("| " + " | ".join(c.replace("\n", " ") for c in cells) + " |")
        return "\n".join(rows) + "\n"


# ------------------------------------------------------------------------------------------------ unknown names

def is_ros_parameter(name: str) -> bool:
    """Whether rclpy or rcl handles ``name`` on every node (not a schema's business)."""
    return name in ROS_PARAMETERS or name.startswith(ROS_PARAMETER_PREFIXES)


def did_you_mean(name: str, known: Iterable[str], cutoff: float = 0.6) -> str:
    """' (did you mean `x`?)' for the known name closest to ``name``, or '' when none is close."""
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=cutoff)
    return f" (did you mean `{match[0]}`?)" if match else ""


@functools.cache
def known_to_any_node() -> frozenset[str]:
    """Every parameter some node of the package declares: what a shared (``/**``) section may set."""
    return frozenset(name for node_schema in all_schemas() for name in node_schema.names())


def unknown_parameter_problems(schema: NodeSchema, own: Iterable[str], shared: Iterable[str] = ()) -> list[str]:
    """Why each unknown name is refused: ``own`` must be the node's, ``shared`` (``/**``) some node's.

    Each problem is one line that starts with the name and gives the closest known name.
    """
    problems = []
    for name in sorted(set(own)):
        if name not in schema and not is_ros_parameter(name):
            problems.append(f"{name}: not a parameter of the {schema.node}{did_you_mean(name, schema.names())}")
    everyone = known_to_any_node()
    for name in sorted(set(shared)):
        if name not in everyone and not is_ros_parameter(name):
            problems.append(f"{name} (in /**): not a parameter of any flexbase_control node"
                            f"{did_you_mean(name, everyone)}")
    return problems


def near_section_problems(node_name: str, section_names: Iterable[str], source: str) -> list[str]:
    """A section of a parameter file whose name is close to ``node_name`` but is not it (``controler``)."""
    problems = []
    for section in section_names:
        last = str(section).rstrip("/").split("/")[-1]
        if last != node_name and "*" not in last and did_you_mean(last, [node_name], cutoff=0.85):
            problems.append(f"{source}: section `{section}`: no node has this name (did you mean `{node_name}`?)")
    return problems


def _wildcard_names(node: Node) -> set[str]:
    """The parameters that reach ``node`` through wildcard sections (``/**``) and ``-p`` of the command line.

    rcl matches the sections of the parameter files to a node's name without saying which gave
    what; a second rcl node of the same namespace, named as no section names it, gets exactly the
    wildcard ones. It is destroyed at once and has no publisher of its own.
    """
    from rclpy.impl.implementation_singleton import rclpy_implementation as rcl
    from rclpy.parameter import Parameter

    context = node.context
    with context.handle:
        probe = rcl.Node(_PROBE_NODE, node.get_namespace(), context.handle, None, True, False)
    try:
        with probe:
            return set(probe.get_parameters(Parameter))
    finally:
        probe.destroy_when_not_in_use()


def check_unknown_parameters(node: Node, schema: NodeSchema, allow: bool = False) -> list[str]:
    """Refuse (NodeStartError) a parameter given to ``node`` that it does not declare; the problems found.

    A parameter of the node's own section (or of its constructor's overrides) must be in its
    schema; one of a wildcard section (``/**``) in some node's schema, since every node of the
    package reads that section. A section of the command line's parameter files whose name is a
    near miss of the node's (``controler``) is refused too. With ``allow`` (the node's
    ``allow_unknown_parameters``) each problem is logged as a warning instead. Called by
    :meth:`NodeSchema.declare`; a node that declares in stages calls it once all are declared.
    """
    from flexbase_control.ros.common import launch_params_files

    overrides = set(getattr(node, "_parameter_overrides", {}))
    unknown = {name for name in overrides if name not in schema and not is_ros_parameter(name)}
    problems: list[str] = []
    if unknown:
        shared = _wildcard_names(node) & unknown
        problems = unknown_parameter_problems(schema, unknown - shared, shared)
    for path, sections in launch_params_files():
        problems += near_section_problems(node.get_name(), sections, path)
    if problems and not allow:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise NodeStartError(f"{problems[0]}{more}; {ALLOW_UNKNOWN}: true makes this a warning")
    for problem in problems:
        node.get_logger().warning(f"{problem} (ignored: {ALLOW_UNKNOWN} is true)")
    return problems


def _parameter(name: str, leaf: Mapping[str, Any], source: str) -> ParameterSchema:
    where = f"{source}: {name}"
    unknown = set(leaf) - _LEAF_KEYS
    if unknown:
        raise SchemaError(f"{where}: unknown fields {sorted(unknown)}")
    kind = leaf["type"]
    if kind not in TYPES:
        raise SchemaError(f"{where}: unknown type {kind!r} (known: {', '.join(TYPES)})")
    if not leaf.get("description"):
        raise SchemaError(f"{where}: no description")
    validation = []
    for key, args in (leaf.get("validation") or {}).items():
        validator = key.removesuffix("<>")
        if validator not in VALIDATORS or not key.endswith("<>"):
            raise SchemaError(f"{where}: unknown validator {key!r} (known: {', '.join(f'{v}<>' for v in VALIDATORS)})")
        args = tuple(args or ())
        if len(args) != VALIDATORS[validator]:
            raise SchemaError(f"{where}: {key} takes {VALIDATORS[validator]} arguments, got {list(args)}")
        validation.append((validator, args))
    default = leaf.get("default_value")
    if default is not None and kind in ("double", "double_array"):
        # YAML writes 2260 for 2260.0: a double parameter declared with an integer would refuse 2260.0
        default = [float(v) for v in default] if isinstance(default, list) else float(default)
    default_from = leaf.get("default_from", "")
    if default_from and default_from not in _DEFAULT_SOURCES:
        raise SchemaError(f"{where}: default_from {default_from!r} (known: {', '.join(_DEFAULT_SOURCES)})")
    param = ParameterSchema(
        name=name, type=kind, default=default, description=" ".join(str(leaf["description"]).split()),
        read_only=bool(leaf.get("read_only", False)), unit=str(leaf.get("unit", "")), validation=tuple(validation),
        dynamic_typing=bool(leaf.get("dynamic_typing", False)), only_when=dict(leaf.get("only_when") or {}),
        default_from=default_from, constraints=" ".join(str(leaf.get("constraints", "")).split()))
    if default is not None and (problem := param.problem(default)):
        raise SchemaError(f"{source}: the default breaks its own rules: {problem}")
    return param


def parse(tree: Mapping[str, Any], source: str = "<schema>") -> NodeSchema:
    """A NodeSchema from a schema file's contents: ``{node: {group: {parameter: {type: ...}}}}``."""
    if not isinstance(tree, Mapping) or len(tree) != 1:
        raise SchemaError(f"{source}: expected one mapping named after the node")
    [(node, body)] = tree.items()
    params: list[ParameterSchema] = []

    def walk(mapping: Mapping[str, Any], prefix: str) -> None:
        for key, value in mapping.items():
            if not isinstance(value, Mapping):
                raise SchemaError(f"{source}: {prefix}{key}: expected a parameter or a group")
            # a parameter is the mapping whose `type` is a type name; a group may hold a parameter named `type`
            if isinstance(value.get("type"), str):
                params.append(_parameter(f"{prefix}{key}", value, source))
            else:
                walk(value, f"{prefix}{key}.")

    walk(body, "")
    schema = NodeSchema(str(node), tuple(params), source)
    for param in params:
        for other in param.only_when:
            if other not in schema:
                raise SchemaError(f"{source}: {param.name}: only_when names {other!r}, not a parameter")
    return schema


#: libyaml's parser where PyYAML has it (its wheels do): the same documents, several times faster to read
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@functools.cache
def _schema_tree(package: str, resource: str) -> Any:
    path = importlib.resources.files(package).joinpath(resource)
    return yaml.load(path.read_text(encoding="utf-8"), Loader=SAFE_LOADER)


def load_resource(package: str, resource: str) -> NodeSchema:
    """The schema shipped as package data ``resource`` of ``package`` (installed with it, colcon too).

    The file is read once per process (an offline run reads every node's schema several times); each call
    builds its own schema from a copy, so no caller shares a default's list with another."""
    tree = copy.deepcopy(_schema_tree(package, resource))
    return parse(tree, f"{package.replace('.', '/')}/{resource}")


def load(node: str) -> NodeSchema:
    """The schema of node ``node`` (a key of NODE_SCHEMAS)."""
    return load_resource(*NODE_SCHEMAS[node])


# ------------------------------------------------------------------------------------------------ docs/nodes.md

def _markers(node: str) -> tuple[str, str]:
    return f"<!-- params:{node} -->", f"<!-- /params:{node} -->"


def render_docs(text: str, schemas: Iterable[NodeSchema]) -> str:
    """``text`` (docs/nodes.md) with each node's table written between its markers."""
    for schema in schemas:
        start, end = _markers(schema.node)
        pattern = re.compile(rf"{re.escape(start)}\n.*?{re.escape(end)}", re.DOTALL)
        if not pattern.search(text):
            raise SchemaError(f"docs: no '{start}' ... '{end}' section for the {schema.node}")
        table = (f"{start}\n<!-- generated from {schema.source} by `python -m flexbase_control.ros.schema "
                 f"--write-docs`: edit the schema, not this table -->\n\n{schema.markdown_table()}\n{end}")
        text = pattern.sub(lambda _match, table=table: table, text)
    return text


def all_schemas() -> list[NodeSchema]:
    """The schema of every node, in the order of NODE_SCHEMAS."""
    return [load(node) for node in NODE_SCHEMAS]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m flexbase_control.ros.schema --write-docs | --check [docs/nodes.md]``."""
    parser = argparse.ArgumentParser(description="Write (or check) the parameter tables of docs/nodes.md "
                                                 "from the nodes' schemas.")
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write-docs", action="store_true", help="rewrite the tables in place")
    action.add_argument("--check", action="store_true", help="exit 1 if the tables differ from the schemas")
    parser.add_argument("path", nargs="?", type=Path, default=Path("docs/nodes.md"), help="default: %(default)s")
    args = parser.parse_args(argv)
    old = args.path.read_text(encoding="utf-8")
    new = render_docs(old, all_schemas())
    if args.check:
        if new != old:
            print(f"{args.path}: the parameter tables differ from the schemas; run "
                  "python -m flexbase_control.ros.schema --write-docs", file=sys.stderr)
            return 1
        return 0
    if new != old:
        args.path.write_text(new, encoding="utf-8")
        print(f"{args.path}: parameter tables rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main())
