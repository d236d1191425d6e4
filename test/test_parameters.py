# SPDX-License-Identifier: BSD-3-Clause
"""Every kind of invalid value for every parameter of every node, at start-up and at run time.

The table is generated from the nodes' parameter schemas (flexbase_control/ros/schemas/*.yaml,
sim_bridge/schemas/sim_bridge.yaml), from which the nodes declare their parameters. Each parameter
gets the invalid values of its type (wrong type), and those of its schema rules
(flexbase_control.ros.schema.edge_values: non-finite, below and above its bounds, outside its
allowed values, wrong lengths, empty, an entry twice), with the included lower bound as a value
that must start. What a schema cannot say, the rules the nodes check in code (a missing model
file, a spring too weak to carry the robot, joint names, rules between parameters, topic names,
the file system), is listed per parameter in the ``*_MEANING`` tables, next to ``ok`` entries
for the edge values that are valid on purpose (each must start: the exclusion is checked, not
just claimed). A parameter with such code rules, or with no rule at all, must have an entry
there (``test_every_declared_parameter_is_in_the_table``), so a parameter added later is
classified, not forgotten.

Start-up: each case builds the node in this process (parameter_overrides, as a parameter file
gives them) and must raise NodeStartError naming the parameter; a few cases per node run as real
processes with a parameter file and must exit with code 2 and ``[FATAL] cannot start: <name>:``.
Run time: the controller refuses every invalid ``law`` and gain through set_parameters (and over
its service) with the reason, and the law in force, its gains and its law objects stay as they
were; every other parameter of every node is read-only and a change is refused naming it.
"""

from __future__ import annotations

import array
import math
import re
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosutil import BIN, fresh_domain_id, ros_env
from rosutil import test_context as ros_context

from flexbase_control.core.controller import DEFAULT_Q_DESIRED_RAD
from flexbase_control.core.laws.params import GAINS
from flexbase_control.core.model import RobotModel
from flexbase_control.ros import controller as controller_node
from flexbase_control.ros import estimator as estimator_node
from flexbase_control.ros import recorder as recorder_node
from flexbase_control.ros import schema
from flexbase_control.ros.common import NodeStartError
from flexbase_control.ros.recorder import Recorder
from sim_bridge import node as sim_bridge_node

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
T = Parameter.Type
NAN, INF = math.nan, math.inf
ARM = list(RobotModel("miro_flexbase_3d.xml").arm_joint_names)  # the shipped default model of every node
#: the parameters rclpy itself declares on every node
RCLPY_PARAMETERS = {"use_sim_time", "start_type_description_service"}

# ---------------------------------------------------------------------------------------------------------------
# the table: the invalid values of each type, then of each parameter's meaning

#: a dynamically typed number (the controller's gains: ParamSpec.dynamic_typing)
NUMBER = "number"
#: (kind, value) per declared type; None is the sim bridge's dynamically typed spring values (scalar or per axis)
WRONG_TYPES: dict[T | None, tuple[tuple[str, Any], ...]] = {
    T.DOUBLE: (("string for a number", "fast"), ("bool for a number", True), ("list for a scalar", [1.0, 2.0]),
               # rclpy types parameters strictly: a YAML `3` is an integer, which a double parameter refuses
               ("integer for a double", 3)),
    # a gain is dynamically typed: any number (an integer too) is taken, anything else refused by name
    NUMBER: (("string for a number", "fast"), ("bool for a number", True), ("list for a scalar", [1.0, 2.0])),
    T.INTEGER: (("string for a number", "three"), ("bool for a number", True), ("list for a scalar", [1, 2]),
                ("double for an integer", 1.5)),
    T.STRING: (("number for a string", 1.0), ("bool for a string", True), ("list for a scalar", ["a", "b"])),
    T.BOOL: (("string for a bool", "yes"), ("number for a bool", 1), ("list for a scalar", [True, False])),
    T.DOUBLE_ARRAY: (("scalar for a list", 1.0), ("strings for numbers", ["a", "b", "c"]),
                     ("bools for numbers", [True, False, True]), ("integers for doubles", [0, 0, 1])),
    T.STRING_ARRAY: (("scalar for a list", "joint1"), ("numbers for strings", [1.0, 2.0])),
    # dynamic typing: rclpy takes any type, the node must refuse what is not numbers (an integer is a number here)
    None: (("string for a number", "stiff"), ("bool for a number", True), ("strings for numbers", ["a", "b", "c"])),
}
WRONG_TYPE_KINDS = {kind for table in WRONG_TYPES.values() for kind, _ in table}


@dataclass(frozen=True)
class Declared:
    """A parameter as its node declares it: name, type (None: dynamic) and default (None: unset)."""

    name: str
    type: T | str | None
    default: Any
    read_only: bool


def from_schema(node: schema.NodeSchema, deferred: Mapping[str, Any] | None = None) -> list[Declared]:
    """The parameters a schema declares; ``deferred``: the defaults a node takes from its model."""
    out = []
    for p in node.parameters:
        if p.dynamic_typing:
            kind = NUMBER if p.type == "double" else None  # a dynamic array also takes one number
        else:
            kind = p.ros_type
        default = (deferred or {})[p.name] if p.default_from else p.default
        out.append(Declared(p.name, kind, default, p.read_only))
    return out


def from_node(node: Node) -> list[Declared]:
    """Declared parameters of a constructed node (except rclpy's own), from its descriptors."""
    names = sorted(set(node.list_parameters([], 0).names) - RCLPY_PARAMETERS)
    def kind(descriptor) -> T | str:
        declared = T(descriptor.type)
        return NUMBER if descriptor.dynamic_typing and declared is T.DOUBLE else declared

    return [Declared(name, kind(descriptor), node.get_parameter_or(name).value, descriptor.read_only)
            for name, descriptor in zip(names, node.describe_parameters(names), strict=True)]


@dataclass(frozen=True)
class Value:
    """A value of one parameter by what it means: invalid, or (``valid``) an edge that is valid on purpose."""

    kind: str
    value: Any
    #: other overrides without which the parameter is not read (a cubic spring's c, the release's time)
    context: Mapping[str, Any] = field(default_factory=dict)
    #: other names a refusal may give: a check of several parameters together names their group
    also_named: tuple[str, ...] = ()
    valid: bool = False


def bad(kind: str, value: Any, context: Mapping[str, Any] | None = None, *, also_named: tuple[str, ...] = ()) -> Value:
    """An invalid value."""
    return Value(kind, value, context or {}, also_named)


def ok(kind: str, value: Any, context: Mapping[str, Any] | None = None) -> Value:
    """A value that looks suspicious but is valid (the comment or kind says why); the node must accept it."""
    return Value(kind, value, context or {}, valid=True)


@dataclass(frozen=True)
class Case:
    """One value of one parameter, with the other overrides it needs."""

    parameter: str
    kind: str
    value: Any
    context: tuple[tuple[str, Any], ...] = ()
    also_named: tuple[str, ...] = ()
    valid: bool = False

    def overrides(self) -> list[Parameter]:
        """The parameters a parameter file with this case would give the node."""
        return [Parameter(name, value=value) for name, value in (*self.context, (self.parameter, self.value))]

    def named_by(self, text: str) -> bool:
        """Whether a refusal's text names this case's parameter."""
        return any(names_parameter(text, name) for name in (self.parameter, *self.also_named))

    def __str__(self) -> str:
        extra = f" with {dict(self.context)}" if self.context else ""
        return f"{self.parameter}={self.value!r} ({self.kind}){extra}"


def names_parameter(text: str, name: str) -> bool:
    """Whether ``text`` names parameter ``name`` itself (not a longer name that ends with it)."""
    return re.search(rf"(?<![\w.]){re.escape(name)}(?!\w)", text) is not None


def build_table(declared: Sequence[Declared], meaning: Mapping[str, Sequence[Value]],
                node: schema.NodeSchema) -> list[Case]:
    """Every case of every declared parameter: the invalid values of its type and of its schema, then its meaning."""
    cases = []
    for param in declared:
        rules = node[param.name]
        ctx = dict(rules.only_when)  # a parameter read only when another has a value is tried with that value
        values = [bad(kind, value) for kind, value in WRONG_TYPES[param.type]]
        for kind, value, valid in schema.edge_values(rules):
            if valid and value == param.default and not ctx:
                continue  # the default: every baseline starts with it already
            values.append(ok(kind, value) if valid else bad(kind, value))
        values += meaning.get(param.name, ())
        cases += [Case(param.name, v.kind, v.value, tuple({**ctx, **v.context}.items()), v.also_named, v.valid)
                  for v in values]
    return cases


#: on: an unknown parameter is a warning (test/test_user_errors.py runs the unknown names themselves)
ALLOW_UNKNOWN = [ok("on: unknown names are warned of", True)]

#: what loading a model refuses (a missing file ...); the empty name is the schema's (not_empty)
MODEL_FILE = [bad("missing file", "no_such_robot.xml"), bad("missing path", "/nonexistent/robot.xml"),
              bad("a directory", str(ROOT)), bad("not an MJCF file", str(ROOT / "package.xml")),
              ok("the other shipped model", "miro_linear_guide.xml")]
#: the shipped MJCF's rotor inertia (armature), which a URDF run is given as robot.rotor_inertia_kgm2
ROTOR = [0.05, 0.05, 0.03, 0.03, 0.02, 0.01, 0.01]
URDF_TEXT = (ROOT / "flexbase_control" / "models" / "miro_flexbase_3d.urdf").read_text()
#: the URDF and the parameters that name a robot's parts, for the controller and the estimator alike
ROBOT = {
    "model_file": [*MODEL_FILE, ok("the shipped URDF, with its rotor inertia", "miro_flexbase_3d.urdf",
                                   {"robot.rotor_inertia_kgm2": ROTOR}),
                   bad("a URDF without its rotor inertia", "miro_flexbase_3d.urdf",
                       also_named=("robot.rotor_inertia_kgm2",))],
    "robot_description": [ok("the shipped URDF's text, with its rotor inertia", URDF_TEXT,
                             {"robot.rotor_inertia_kgm2": ROTOR}),
                          bad("a URDF without its rotor inertia", URDF_TEXT, also_named=("robot.rotor_inertia_kgm2",)),
                          bad("an MJCF's text", (ROOT / "flexbase_control" / "models" / "miro_flexbase_3d.xml")
                              .read_text()),
                          bad("malformed XML", "<robot"),
                          bad("xacro", '<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:arg '
                                       'name="a"/></robot>')],
    "robot.base_joints": [bad("unknown name", ["base_x", "base_y", "base_w"]), bad("a revolute joint", ["joint1"]),
                          bad("out of chain order", ["base_y", "base_x", "base_z"]),
                          ok("the model's own", ["base_x", "base_y", "base_z"]), ok("empty list: the model's", None)],
    "robot.arm_joints": [bad("unknown name", [*ARM[:6], "joint8"]), bad("out of chain order", ARM[::-1]),
                         bad("a base joint too", ["base_z", *ARM]), ok("the model's own", ARM),
                         ok("empty list: the model's", None)],
    "robot.ee_frame": [bad("unknown frame", "tool0"), bad("a frame that does not move with the arm", "base"),
                       ok("a link of the arm", "link7")],
    "robot.elbow_joint": [bad("unknown joint", "joint9"), bad("a base joint", "base_z"),
                          ok("another arm joint", "joint4")],
    "robot.rotor_inertia_kgm2": [bad("too short", ROTOR[:6]), bad("too long", [*ROTOR, 0.01]),
                                 bad("a negative element", [-0.01, *ROTOR[1:]]), bad("nan element", [NAN, *ROTOR[1:]]),
                                 ok("zeros: drives without rotor inertia", [0.0] * 7),
                                 ok("empty list: the MJCF's armature", None)],
}


def spring(*, carries_the_robot: bool = True) -> dict[str, list[Value]]:
    """The spring's values; ``carries_the_robot``: the node checks that the spring can hold the robot up."""
    weak = 10.0  # N/m: the 18 kg robot would hang 18 m below the base's origin
    return {
        "stiffness.type": [ok("cubic", "cubic", {"stiffness.c_per_m2": 100.0})],
        "stiffness.k_n_per_m": [bad("too weak to carry the robot", weak, also_named=("stiffness",))
                                if carries_the_robot else ok("too weak to carry the robot: needs no rest point", weak)],
    }


POSE = [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
#: what the model says of an arm pose (its length, the joint range); the empty list is the schema's
ARM_POSE = [bad("too short", POSE[:6]), bad("too long", [*POSE, 0.0]),
            bad("outside the joint range", [*POSE[:6], 100.0])]
#: autostart false: the node is built and waits, unconfigured, for its lifecycle transitions
AUTOSTART = [ok("false: waits in unconfigured", False)]
JOINTS = [bad("too few", ARM[:6]), bad("too many", [*ARM, "joint8"]), bad("unknown name", [*ARM[:6], "joint8"]),
          bad("a joint twice", [*ARM[:6], ARM[0]]), bad("an empty name", [*ARM[:6], ""]),
          ok("another order", ARM[::-1])]

# ---------------------------------------------------------------------------------------------------------------
# controller (the gains' bounds are the schema's, which test_schemas.py holds to the core's gain table)

CONTROLLER_MEANING: dict[str, list[Value]] = {
    "allow_unknown_parameters": ALLOW_UNKNOWN,
    "law": [ok("another law", "lvd")],
    **ROBOT,
    **spring(),
    "task.q_desired_rad": ARM_POSE,
    "enable.axis": [bad("out of range (3 base axes)", 3), ok("the last axis", 2)],
    "enable.threshold_m": [ok("negative: the release experiment's", -0.07)],  # any finite value
    # [] and the default [""] stand for the model's order
    "joints": [*JOINTS, ok("empty list: the model's order", None), ok("the default", [""])],
    "loop.mode": [ok("timer", "timer")],
    "loop.cpu": [ok("a CPU the machine lacks: warned, runs unpinned (docs/nodes.md)", 4096)],
    "base_frame_id": [ok("empty: the frame of the base estimate is not checked", "")],
    "autostart": AUTOSTART,
}

# ---------------------------------------------------------------------------------------------------------------
# estimator (the filter's bounds are the schema's, which test_schemas.py holds to EstimatorConfig's)

ESTIMATOR_MEANING: dict[str, list[Value]] = {
    "allow_unknown_parameters": ALLOW_UNKNOWN,
    **ROBOT,
    # the filter needs no rest point and checks none (the controller and the sim bridge refuse such a spring)
    **spring(carries_the_robot=False),
    "kind": [ok("model_free", "model_free")],
    # zero alone is valid: the other noise keeps the filter listening to the camera; both zero is not
    "force_noise_n_sqrt_s": [bad("zero with no external force walk", 0.0, {"external_force_walk_n_per_sqrt_s": 0.0})],
    # zero is refused by the model-free filter, the one that uses it
    "accel_walk_m_per_s2_per_sqrt_s": [bad("zero for model_free", 0.0, {"kind": "model_free"})],
    "gate_chi2": [ok("a threshold", 30.0)],
    "degraded_timeout_s": [bad("not below lost_timeout_s", 0.5)],
    "lost_timeout_s": [bad("below degraded_timeout_s", 0.005)],
    "jump_model": [ok("adaptive", "adaptive"), ok("none", "none")],
    "marker_frame_id": [ok("empty: markers in any frame (documented)", "")],
    "marker_origin_m": [ok("empty list: the model's origin", None), ok("three values", [0.0, 0.0, 0.6])],
    "inputs.marker_latency_s": [bad("not below inputs.max_clock_offset_s", 0.2), ok("the camera's latency", 0.002)],
    "autostart": AUTOSTART,
}

# ---------------------------------------------------------------------------------------------------------------
# sim bridge

SIM_BRIDGE_MEANING: dict[str, list[Value]] = {
    "allow_unknown_parameters": ALLOW_UNKNOWN,
    "scenario": [ok("release", "release")],
    "model_file": MODEL_FILE,
    **spring(),
    "stiffness.k_n_per_m": [*spring()["stiffness.k_n_per_m"], bad("wrong number of axes", [2260.0, 2260.0]),
                            ok("an integer", 2260), ok("one per axis", [2260.0, 2260.0, 2260.0])],
    "stiffness.c_per_m2": [bad("set for a linear spring", 100.0, {"stiffness.type": "linear"},
                               also_named=("stiffness",))],
    "initial.q_m_rad": ARM_POSE,
    "initial.base_offset_m": [bad("too short", [0.0, 0.0]), bad("too long", [0.0] * 4),
                              bad("nan element", [NAN, 0.0, 0.0]), ok("empty list: at the rest point", None)],
    "disturbance.start_s": [ok("negative: from the start", -1.0)],
    "disturbance.amplitude_n": [ok("negative: half a period of phase", -10.0)],
    "disturbance.omega_rad_s": [ok("zero: no force", 0.0), ok("negative: sin(-w t) = -sin(w t)", -3.0)],
    "disturbance.direction": [bad("zero vector", [0.0, 0.0, 0.0])],
    "disturbance.frame": [ok("ee", "ee")],
    "camera.outlier_probability": [ok("one: the upper bound", 1.0)],
    "camera.forced_dropouts": [bad("odd number of values", [0.1]), bad("end before start", [0.2, 0.1]),
                               bad("empty window", [0.1, 0.1]), bad("nan element", [NAN, 0.1]),
                               ok("empty list: none", None), ok("two windows", [0.1, 0.2, 0.5, 0.6])],
    "rate_hz": [bad("physics slower than 3 kHz", 1000.0)],
    "pacing": [ok("lockstep", "lockstep")],
    "sim_time": [bad("false under lockstep", False, {"pacing": "lockstep"}), ok("false", False)],
    "base_truth_rate_hz": [bad("above rate_hz", 5000.0)],
    "start_on_command": [ok("false", False)],
    "lockstep.wait_for_estimator": [ok("false", False)],
    "joints": [*JOINTS, bad("empty list", None)],
    "autostart": AUTOSTART,
}
SIM_BRIDGE_DECLARED = from_schema(sim_bridge_node.SCHEMA, {"joints": ARM})  # joints: the model's order

# ---------------------------------------------------------------------------------------------------------------
# recorder


def recorder_meaning(tmp: Path) -> dict[str, list[Value]]:
    """The recorder's values need files: an existing directory, a file as the parent, an unwritable parent."""
    (tmp / "exists").mkdir(exist_ok=True)
    (tmp / "a_file").write_text("x")
    unwritable = "/proc/flexbase_parameters_test/bag"  # not even root creates directories in /proc
    return {
        "allow_unknown_parameters": ALLOW_UNKNOWN,
        # empty: ./flexbase_<UTC time> (documented; not started here, it would write into the working directory)
        "output_dir": [bad("exists already", str(tmp / "exists")), bad("parent is a file", str(tmp / "a_file" / "b")),
                       bad("parent not writable", unwritable)],
        "topics": [bad("invalid name", ["/joint_states", "/bad topic"]), bad("empty name", ["/joint_states", ""]),
                   bad("the same topic, once relative", ["joint_states", "/joint_states"]),
                   ok("a relative name", ["joint_states"])],
        "reliable_topics": [bad("invalid name", ["/bad topic"]), ok("empty list: every topic best effort", None),
                            ok("a topic not recorded: changes nothing", ["/not_recorded"])],
        "min_free_space_mb": [bad("more than the disk has", 10**12)],
        "custom_data": [bad("no '='", ["scenario=release", "no equals sign"]), bad("empty key", ["=x"]),
                        bad("a key twice", ["a=1", "a=2"]), bad("the recorder's own key", ["recorder.dds_lost={}"]),
                        ok("empty list: nothing", None), ok("an empty value", ["note="])],
        "autostart": AUTOSTART,
    }


# ---------------------------------------------------------------------------------------------------------------
# start-up


def close(node: Node) -> None:
    """Stop a node's threads and destroy it."""
    stop = getattr(node, "close", None)
    if stop is not None:
        stop()
    node.destroy_node()


def start_problem(factory: Callable[[list[Parameter]], Node], case: Case) -> str:
    """'' when the node refuses an invalid value naming the parameter or starts with a valid one, else the problem."""
    try:
        node = factory(case.overrides())
    except NodeStartError as exc:
        if case.valid:
            return f"refused a valid value: {exc}"
        return "" if case.named_by(str(exc)) else f"refused without naming it: {exc}"
    except Exception as exc:  # the point: nothing but NodeStartError may escape
        return f"crashed instead of refusing: {type(exc).__name__}: {exc}"
    close(node)
    return "" if case.valid else "started"


#: valid values the baseline of a case needs where the parameter has no default: (name, value, when the context
#: has these values); a cubic spring needs its c (and a linear one must not have one)
BASELINE_VALUES = (("stiffness.c_per_m2", 100.0, {"stiffness.type": "cubic"}),)


def check_start_table(factory: Callable[[list[Parameter]], Node], cases: Sequence[Case]) -> None:
    """Every invalid value refused by name, every valid one accepted; an invalid one's context alone starts."""
    baselines = {case.context + tuple((name, value) for name, value, when in BASELINE_VALUES
                                      if name == case.parameter and when.items() <= dict(case.context).items())
                 for case in cases if not case.valid}
    for baseline in baselines:  # else a refusal could come from the context, not from the value
        close(factory([Parameter(name, value=value) for name, value in baseline]))
    problems = [f"{case}: {problem}" for case in cases if (problem := start_problem(factory, case))]
    invalid = sum(not case.valid for case in cases)
    print(f"{len({c.parameter for c in cases})} parameters: {invalid} invalid values, {len(cases) - invalid} valid")
    assert not problems, f"{len(problems)} of {len(cases)} cases wrong:\n" + "\n".join(problems)


@pytest.fixture(scope="module")
def context() -> Iterator[rclpy.context.Context]:
    """One rclpy context of this process for every node of the file."""
    with ros_context(fresh_domain_id()) as ctx:
        yield ctx


def factory_of(cls: type[Node], context: rclpy.context.Context) -> Callable[[list[Parameter]], Node]:
    """Build ``cls`` in ``context`` with these parameter overrides (as a parameter file would give them)."""
    return lambda overrides: cls(context=context, parameter_overrides=overrides)


CONTROLLER_TABLE = build_table(from_schema(controller_node.SCHEMA), CONTROLLER_MEANING, controller_node.SCHEMA)
ESTIMATOR_TABLE = build_table(from_schema(estimator_node.SCHEMA), ESTIMATOR_MEANING, estimator_node.SCHEMA)
SIM_BRIDGE_TABLE = build_table(SIM_BRIDGE_DECLARED, SIM_BRIDGE_MEANING, sim_bridge_node.SCHEMA)


def test_every_declared_parameter_is_in_the_table(context, tmp_path):
    """The nodes declare exactly their schemas' parameters, with the schemas' types, defaults and read-only flags;
    every parameter with rules checked in code (or none at all) has hand-written cases."""
    built = {  # node: (class, overrides, meaning table, schema, defaults taken from the model)
        "controller": (controller_node.ControllerNode, [], CONTROLLER_MEANING, controller_node.SCHEMA, {}),
        "estimator": (estimator_node.EstimatorNode, [], ESTIMATOR_MEANING, estimator_node.SCHEMA, {}),
        "sim_bridge": (sim_bridge_node.SimBridge, [], SIM_BRIDGE_MEANING, sim_bridge_node.SCHEMA, {"joints": ARM}),
        "recorder": (Recorder, [Parameter("output_dir", value=str(tmp_path / "bag"))], recorder_meaning(tmp_path),
                     recorder_node.SCHEMA, {}),
    }
    for name, (cls, overrides, meaning, node_schema, deferred) in built.items():
        node = cls(context=context, parameter_overrides=overrides)
        try:
            declared = {p.name: p for p in from_node(node)}
        finally:
            close(node)
        expected = {p.name: p for p in from_schema(node_schema, deferred)}
        assert set(declared) == set(expected), f"{name}: {sorted(set(declared) ^ set(expected))}"
        for param in expected.values():
            got = declared[param.name]
            if param.type is not None:  # a dynamic type is the value's
                assert got.type == param.type, f"{name}: {param.name} declared as {got.type}"
            assert got.read_only == param.read_only, f"{name}: {param.name} read-only {got.read_only}"
            if param.name not in [p.name for p in overrides]:
                assert repr(list(got.default) if isinstance(got.default, array.array) else got.default) == \
                    repr(param.default), f"{name}: {param.name} = {got.default!r}"
        unclassified = [p.name for p in node_schema.parameters
                        if (p.constraints or not p.validation) and p.name not in meaning]
        assert not unclassified, f"{name}: rules in code (or none) but no hand-written case: {unclassified}"
        assert set(meaning) <= set(expected), f"{name}: no longer declared: {sorted(set(meaning) - set(expected))}"


def test_controller_refuses_every_invalid_value_at_start(context):
    check_start_table(factory_of(controller_node.ControllerNode, context), CONTROLLER_TABLE)


def test_estimator_refuses_every_invalid_value_at_start(context):
    check_start_table(factory_of(estimator_node.EstimatorNode, context), ESTIMATOR_TABLE)


def test_sim_bridge_refuses_every_invalid_value_at_start(context):
    check_start_table(factory_of(sim_bridge_node.SimBridge, context), SIM_BRIDGE_TABLE)


def test_recorder_refuses_every_invalid_value_at_start(context, tmp_path):
    bags = iter(range(10**6))

    def with_output_dir(overrides: list[Parameter]) -> Recorder:
        # a fresh bag directory per case: one that starts must not make the next refuse "exists already"
        if not any(p.name == "output_dir" for p in overrides):
            overrides = [Parameter("output_dir", value=str(tmp_path / f"bag{next(bags)}")), *overrides]
        return Recorder(context=context, parameter_overrides=overrides)

    check_start_table(with_output_dir, build_table(from_schema(recorder_node.SCHEMA), recorder_meaning(tmp_path),
                                                   recorder_node.SCHEMA))


# ---------------------------------------------------------------------------------------------------------------
# real processes: exit code 2 and the [FATAL] line, from a parameter file (wrong types too)

PROCESS_CASES = [  # (console script = node name, bad parameters, the one to be named)
    ("controller", {"rate_hz": "fast"}, "rate_hz"),
    ("controller", {"law": "pid"}, "law"),
    ("estimator", {"measurement_std_m": 1}, "measurement_std_m"),  # an integer for a double
    ("estimator", {"marker_origin_m": [0.0, 0.6]}, "marker_origin_m"),
    ("sim_bridge", {"substeps": 1.5}, "substeps"),
    ("sim_bridge", {"initial.q_m_rad": [*POSE[:6], 100.0]}, "initial.q_m_rad"),
    ("recorder", {"queue_depth": "deep"}, "queue_depth"),
    ("recorder", {"flush_interval_s": -1.0}, "flush_interval_s"),
]


def test_a_refused_start_exits_with_code_2_naming_the_parameter(tmp_path):
    procs = []
    for i, (node, params, named) in enumerate(PROCESS_CASES):
        path = tmp_path / f"case{i}.yaml"
        params = {**params, "output_dir": str(tmp_path / f"bag{i}")} if node == "recorder" else params
        path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}))
        procs.append((named, subprocess.Popen([str(BIN / node), "--ros-args", "--params-file", str(path)],
                                              env=ros_env(fresh_domain_id()), cwd=tmp_path, stdout=subprocess.PIPE,
                                              stderr=subprocess.PIPE, text=True)))
    for named, proc in procs:
        out, err = proc.communicate(timeout=180)  # generous: eight processes start at once on a busy machine
        assert proc.returncode == 2, f"{named}: exit code {proc.returncode}\n{out}\n{err}"
        assert re.search(rf"\[FATAL\] cannot start: {re.escape(named)}:", err), f"{named} not named:\n{err}"
    assert not any(tmp_path.glob("bag*")), "a refused recorder leaves no bag behind"


# ---------------------------------------------------------------------------------------------------------------
# run time: the controller

Q_TASK = np.array(DEFAULT_Q_DESIRED_RAD)
#: rclpy checks a parameter's type before any callback of the node runs, and its reason does not name the parameter
RCLPY_TYPE_REFUSAL = re.compile(r"^Wrong parameter type, expected 'Type\.\w+' got 'Type\.\w+'$")
RUNTIME_TABLE = [case for case in CONTROLLER_TABLE if case.parameter in controller_node.RUNTIME_PARAMETERS]


@pytest.fixture(scope="module")
def controller(context) -> Iterator[controller_node.ControllerNode]:
    """A running controller (timer loop: it cycles whenever an executor spins it; no robot needed)."""
    node = controller_node.ControllerNode(context=context, parameter_overrides=[Parameter("loop.mode", value="timer")])
    yield node
    close(node)


def snapshot(node: controller_node.ControllerNode) -> tuple:
    """What a refused change must leave alone, after a cycle (which applies whatever change was queued)."""
    core = node.core
    core.step(time.time(), Q_TASK, np.zeros(len(Q_TASK)), None)
    values = {name: node.get_parameter(name).value for name in controller_node.RUNTIME_PARAMETERS}
    return core.law_name, core.gains, core.law, values


def refusal_problem(result, case: Case) -> str:
    """'' for an unsuccessful result whose reason names the parameter (or is rclpy's own type refusal)."""
    if result.successful:
        return "accepted"
    if case.named_by(result.reason):
        return ""
    if case.kind in WRONG_TYPE_KINDS and RCLPY_TYPE_REFUSAL.match(result.reason):
        return ""
    return f"refused without naming it: {result.reason!r}"


def test_controller_refuses_every_invalid_run_time_value_and_keeps_its_law(controller):
    assert {case.parameter for case in RUNTIME_TABLE} == {"law", *(spec.name for spec in GAINS)}
    before = snapshot(controller)
    problems = []
    for case in RUNTIME_TABLE:
        assert not case.context
        [result] = controller.set_parameters([Parameter(case.parameter, value=case.value)])
        if case.valid:
            after = snapshot(controller)
            if not result.successful or after[3][case.parameter] != case.value or (
                    case.parameter in after[1] and after[1][case.parameter] != case.value):
                problems.append(f"{case}: a valid value not applied ({result.reason!r})")
            [restored] = controller.set_parameters([Parameter(case.parameter, value=before[3][case.parameter])])
            assert restored.successful, restored.reason
            before = snapshot(controller)  # the same law and gains, in new law objects
            continue
        problems_of_case = [refusal_problem(result, case)]
        if snapshot(controller) != before:
            problems_of_case.append("the law, its gains or the parameter changed")
        if problem := "; ".join(p for p in problems_of_case if p):
            problems.append(f"{case}: {problem}")
    # atomically: a valid change next to an invalid one is refused as a whole
    result = controller.set_parameters_atomically([Parameter("law", value="ci"),
                                                   Parameter("pa.kr_n_per_m", value=-1.0)])
    assert not result.successful and names_parameter(result.reason, "pa.kr_n_per_m"), result.reason
    assert snapshot(controller) == before
    invalid = sum(not case.valid for case in RUNTIME_TABLE)
    print(f"run time: {len({c.parameter for c in RUNTIME_TABLE})} parameters, {invalid} invalid values, "
          f"{len(RUNTIME_TABLE) - invalid} valid")
    assert not problems, "\n".join(problems)


def test_controller_read_only_parameters_are_refused_by_name(controller):
    before = snapshot(controller)
    read_only = [spec.name for spec in controller_node.PARAMETERS
                 if spec.name not in controller_node.RUNTIME_PARAMETERS]
    assert len(read_only) == len(controller_node.PARAMETERS) - len(GAINS) - 1
    for name in read_only:
        [result] = controller.set_parameters([controller.get_parameter_or(name)])
        assert not result.successful and names_parameter(result.reason, name), f"{name}: {result.reason!r}"
    assert snapshot(controller) == before


def test_controller_accepts_and_applies_a_valid_change(controller):
    law, gains, _, _ = snapshot(controller)
    new_law = "ci" if law != "ci" else "lvd"
    results = controller.set_parameters([Parameter("law", value=new_law), Parameter("pa.kr_n_per_m", value=12000.0)])
    assert all(r.successful for r in results), [r.reason for r in results]
    law_after, gains_after, law_object, _ = snapshot(controller)
    assert law_after == new_law and law_object is controller.core.law
    assert gains_after == {**gains, "pa.kr_n_per_m": 12000.0}
    controller.set_parameters([Parameter("law", value=law), Parameter("pa.kr_n_per_m", value=gains["pa.kr_n_per_m"])])
    assert snapshot(controller)[:2] == (law, gains)


def call_set_parameters(node: Node, context: rclpy.context.Context, parameters: Sequence[Parameter]) -> list:
    """Results of /<node>/set_parameters for ``parameters``, the node spun by an executor of this test."""
    client_node = rclpy.create_node("parameters_test_client", context=context, enable_rosout=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(client_node)
    try:
        client = client_node.create_client(SetParameters, f"/{node.get_name()}/set_parameters")
        deadline = time.monotonic() + 10.0
        while not client.service_is_ready() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert client.service_is_ready(), f"/{node.get_name()}/set_parameters never appeared"
        future = client.call_async(SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters]))
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.done(), "no answer from the parameter service"
        return list(future.result().results)
    finally:
        executor.remove_node(node)
        executor.remove_node(client_node)
        client_node.destroy_node()
        executor.shutdown()


def test_controller_parameter_service_refuses_by_name_and_applies_the_valid_change(controller, context):
    law, gains, _, _ = snapshot(controller)
    cycles = controller.stats.total_cycles
    new_law = "lvd" if law != "lvd" else "ci"
    sample = [Case("law", "unknown enum", "pid"), Case("pa.kr_n_per_m", "nan", NAN),
              Case("lvd.kr_n_per_m", "zero", 0.0), Case("ivd.d_b_ns_per_m", "negative", -25.0),
              Case("task.k_pos_n_per_m", "string for a number", "stiff"), Case("rate_hz", "read-only", 1000.0)]
    results = call_set_parameters(controller, context, [Parameter(c.parameter, value=c.value) for c in sample]
                                  + [Parameter("law", value=new_law)])
    assert len(results) == len(sample) + 1
    problems = [f"{case}: {p}" for case, result in zip(sample, results, strict=False)
                if (p := refusal_problem(result, case))]
    assert not problems, problems
    assert results[-1].successful, results[-1].reason
    law_after, gains_after, _, _ = snapshot(controller)
    assert (law_after, gains_after) == (new_law, gains)
    assert controller.stats.total_cycles > cycles, "the control loop stopped"
    controller.set_parameters([Parameter("law", value=law)])


def test_use_sim_time_cannot_change_while_the_loops_run(controller, context):
    """The controller's and the estimator's loops choose their clock at start: a change would go unheeded."""
    estimator = estimator_node.EstimatorNode(context=context)
    try:
        for node in (controller, estimator):
            [result] = node.set_parameters([Parameter("use_sim_time", value=True)])
            assert not result.successful and names_parameter(result.reason, "use_sim_time"), result.reason
            assert node.get_parameter("use_sim_time").value is False
    finally:
        close(estimator)


# ---------------------------------------------------------------------------------------------------------------
# run time: every parameter of the other nodes is read-only


@pytest.mark.parametrize("which", ["estimator", "sim_bridge", "recorder"])
def test_every_parameter_of_the_other_nodes_is_read_only_while_running(context, tmp_path, which):
    if which == "estimator":
        node = estimator_node.EstimatorNode(context=context)
        alive = node._thread.is_alive  # the filter's loop thread
    elif which == "sim_bridge":
        # autostart: configured and active, realtime, held at t = 0 until a command: the loop runs, repeating the
        # initial state
        node = sim_bridge_node.SimBridge(context=context)

        def alive() -> bool:
            return node.running
    else:
        node = Recorder(context=context, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "bag"))])

        def alive() -> bool:
            return node.bag.is_open and not node.failed
    try:
        declared = from_node(node)
        assert declared and all(p.read_only for p in declared), [p.name for p in declared if not p.read_only]
        before = {p.name: node.get_parameter_or(p.name).value for p in declared}
        for param in declared:
            [result] = node.set_parameters([node.get_parameter_or(param.name)])
            assert not result.successful and names_parameter(result.reason, param.name), \
                f"{param.name}: {result.reason!r}"
        over_service = [declared[0].name, declared[-1].name]
        results = call_set_parameters(node, context, [node.get_parameter_or(n) for n in over_service])
        for name, result in zip(over_service, results, strict=True):
            assert not result.successful and names_parameter(result.reason, name), f"{name}: {result.reason!r}"
        assert repr({p.name: node.get_parameter_or(p.name).value for p in declared}) == repr(before)  # nan-safe
        assert alive(), f"{which} stopped running"
    finally:
        close(node)
