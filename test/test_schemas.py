# SPDX-License-Identifier: BSD-3-Clause
"""The nodes' parameter schemas: well formed, written into docs/nodes.md, and in agreement with the core.

The core (flexbase_control/core) validates its own settings offline and cannot read the schemas
(it knows nothing of ROS), so where a schema restates a core table (the gains of
flexbase_control/core/laws/params.py, SafetyConfig, EstimatorConfig, CameraConfig, the scenario
defaults) these tests check that both say the same: the same names and defaults, and the core
refusing exactly the values the schema's bounds refuse.
"""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from pathlib import Path

import pytest
import yaml

from flexbase_control.core.controller import DEFAULT_Q_DESIRED_RAD, EnableCondition, safety_config_from
from flexbase_control.core.estimation import EstimatorConfig, EstimatorConfigError
from flexbase_control.core.laws.params import GAIN_SPECS, LAW_NAMES, LawParameterError, check_gain
from flexbase_control.core.safety import SafetyConfig, SafetyConfigError
from flexbase_control.ros import schema
from flexbase_control.ros.recorder import CONTRACT_TOPIC_TYPES
from sim_bridge.camera import CameraConfig, CameraConfigError
from sim_bridge.scenario import DEFAULTS as SCENARIO_DEFAULTS
from sim_bridge.scenario import SCENARIOS

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "nodes.md"
SCHEMAS = {s.node: s for s in schema.all_schemas()}


def test_every_node_has_a_schema_named_after_it():
    assert set(SCHEMAS) == {"controller", "estimator", "sim_bridge", "recorder"}
    for node, (package, resource) in schema.NODE_SCHEMAS.items():
        path = ROOT / package.replace(".", "/") / resource
        assert path.is_file(), path
        assert SCHEMAS[node].node == node


def test_the_docs_tables_are_the_schemas(tmp_path):
    """docs/nodes.md carries each schema's table as the generator writes it: edit a schema, regenerate."""
    text = DOCS.read_text(encoding="utf-8")
    assert schema.render_docs(text, SCHEMAS.values()) == text, \
        "docs/nodes.md differs from the schemas: run python -m flexbase_control.ros.schema --write-docs"
    assert schema.main(["--check", str(DOCS)]) == 0
    drifted = tmp_path / "nodes.md"
    drifted.write_text(text.replace("| `rate_hz` |", "| `rate_hz_old` |", 1), encoding="utf-8")
    assert schema.main(["--check", str(drifted)]) == 1
    assert schema.main(["--write-docs", str(drifted)]) == 0
    assert drifted.read_text(encoding="utf-8") == text


def test_every_parameter_named_with_a_unit_states_it():
    unit_suffix = re.compile(r"_(s|m|hz|n|rad|mb|m2|sqrt_s|per_\w+)$")
    for node in SCHEMAS.values():
        for p in node.parameters:
            if unit_suffix.search(p.name) and not p.name.endswith("_frame_id"):
                assert p.unit, f"{node.node}: {p.name} has no unit"


def test_a_malformed_schema_is_refused_by_name():
    def parse(leaf: dict) -> None:
        schema.parse({"node": {"x": {"type": "double", "description": "x", **leaf}}}, "test.yaml")

    parse({"default_value": 1.0, "validation": {"gt<>": [0.0]}})  # well formed
    for leaf, message in (({"typo": 1}, "unknown fields"), ({"validation": {"positive<>": []}}, "unknown validator"),
                          ({"validation": {"gt<>": []}}, "takes 1 arguments"),
                          ({"default_value": -1.0, "validation": {"gt<>": [0.0]}}, "breaks its own rules"),
                          ({"only_when": {"y": 1}}, "not a parameter"), ({"type": "float"}, "unknown type")):
        with pytest.raises(schema.SchemaError, match=message):
            parse(leaf)


def test_a_value_is_refused_naming_the_parameter_and_the_rule():
    controller = SCHEMAS["controller"]
    assert controller.problem("rate_hz", 3000.0) == ""
    assert controller.problem("rate_hz", -1.0) == "rate_hz: must be > 0 Hz, got -1.0"
    assert controller.problem("rate_hz", math.nan) == "rate_hz: must be finite, got nan"
    assert controller.problem("law", "PA") == "law: expected one of ci, ivd, lvd, pa, got 'PA'"
    assert controller.problem("pa.kr_n_per_m", 12000) == ""  # dynamically typed: an integer is a number
    assert controller.problem("pa.kr_n_per_m", True) == "pa.kr_n_per_m: expected a number, got True"
    assert controller.problem("loop.realtime_priority", 100) == \
        "loop.realtime_priority: must lie in [0, 99], got 100"
    assert SCHEMAS["estimator"].problem("marker_origin_m", [0.0, 0.6]) == "marker_origin_m: expected 3 values, got 2"
    assert SCHEMAS["estimator"].problem("marker_origin_m", None) == ""  # unset: from the model
    assert SCHEMAS["sim_bridge"].problem("initial.q_m_rad", None) == "initial.q_m_rad: must not be empty"
    assert SCHEMAS["sim_bridge"].problem("stiffness.k_n_per_m", [2260.0, -1.0]) == \
        "stiffness.k_n_per_m: every value must be > 0 N/m, got [2260.0, -1.0]"
    assert SCHEMAS["recorder"].problem("topics", ["/a", "/a"]) == "topics: '/a' is listed twice"


# ---------------------------------------------------------------------------------------------------------------
# agreement with the core's own tables


def test_the_controller_gains_are_the_core_gain_table():
    controller = SCHEMAS["controller"]
    assert controller.runtime_names() == {"law", *GAIN_SPECS}
    assert tuple(controller["law"].validator("one_of")[0]) == LAW_NAMES
    for name, spec in GAIN_SPECS.items():
        p = controller[name]
        assert p.type == "double" and p.dynamic_typing and not p.read_only, name
        assert p.default == spec.default, name
        assert f"{p.description}, {p.unit}" == spec.description, name
        assert [v for v, _ in p.validation] == ["gt" if spec.strictly_positive else "gt_eq"], name
        assert p.validation[0][1] == (0.0,), name


def _core_refuses(check, name: str, value) -> bool:
    try:
        check(name, value)
    except (LawParameterError, SafetyConfigError, EstimatorConfigError, CameraConfigError, ValueError):
        return True
    return False


def _agree(node: schema.NodeSchema, names, check) -> list[str]:
    """Disagreements between the schema and a core check over the schema's own edge values."""
    problems = []
    for name in names:
        for kind, value, valid in schema.edge_values(node[name]):
            if _core_refuses(check, name, value) == valid:
                problems.append(f"{name}={value!r} ({kind}): the schema says {'valid' if valid else 'invalid'}")
    return problems


def test_the_core_refuses_the_gains_the_schema_refuses():
    assert not _agree(SCHEMAS["controller"], GAIN_SPECS, check_gain)


def test_the_safety_settings_are_the_core_safety_config():
    controller = SCHEMAS["controller"]
    names = [f"safety.{f.name}" for f in dataclasses.fields(SafetyConfig)]
    assert {n for n in controller.names() if n.startswith("safety.")} == set(names)
    assert {n: controller[n].default for n in names} == {
        f"safety.{f.name}": getattr(SafetyConfig(), f.name) for f in dataclasses.fields(SafetyConfig)}
    assert not _agree(controller, names, lambda name, value: safety_config_from({name: value}))


def test_the_controller_task_and_enable_defaults_are_the_core_defaults():
    controller = SCHEMAS["controller"]
    assert controller["task.q_desired_rad"].default == list(DEFAULT_Q_DESIRED_RAD)
    enable = EnableCondition()
    assert (controller["enable.mode"].default, controller["enable.axis"].default,
            controller["enable.threshold_m"].default) == (enable.mode, enable.axis, enable.threshold_m)


def test_the_filter_settings_are_the_core_estimator_config():
    estimator = SCHEMAS["estimator"]
    defaults = EstimatorConfig()
    for f in dataclasses.fields(EstimatorConfig):
        assert estimator[f.name].default == getattr(defaults, f.name), f.name
    assert tuple(estimator["kind"].validator("one_of")[0]) == ("model", "model_free")
    names = [f.name for f in dataclasses.fields(EstimatorConfig) if f.name != "kind"]
    assert not _agree(estimator, names, lambda name, value: EstimatorConfig(**{name: value}))


def test_the_camera_settings_are_the_camera_config():
    bridge = SCHEMAS["sim_bridge"]
    defaults = CameraConfig()
    fields = [f.name for f in dataclasses.fields(CameraConfig)]
    assert {n for n in bridge.names() if n.startswith("camera.")} == {f"camera.{n}" for n in fields}
    for name in fields:
        expected = getattr(defaults, name)
        assert bridge[f"camera.{name}"].default == (None if expected == () else expected), name
    names = [f"camera.{n}" for n in fields if n != "forced_dropouts"]
    assert not _agree(bridge, names, lambda name, value: CameraConfig(**{name.split(".", 1)[1]: value}))


def test_the_scenario_parameters_are_the_scenario_defaults():
    bridge = SCHEMAS["sim_bridge"]
    for name, default in SCENARIO_DEFAULTS.items():
        assert bridge[name].default == default, name
    assert tuple(bridge["scenario"].validator("one_of")[0]) == SCENARIOS


def test_the_recorder_records_the_contract_topics_by_default():
    assert SCHEMAS["recorder"]["topics"].default == list(CONTRACT_TOPIC_TYPES)


def test_the_presets_set_only_parameters_of_the_schemas():
    """Every name a preset in config/ sets for a node is in that node's schema (``/**``: in one of them)."""
    for path in sorted((ROOT / "config").glob("*.yaml")):
        for section, body in yaml.safe_load(path.read_text()).items():
            names = set(_flatten(body["ros__parameters"])) - {"use_sim_time"}
            if section == "/**":
                known = set().union(*(s.names() for s in SCHEMAS.values()))
            elif section.strip("/") in SCHEMAS:
                known = set(SCHEMAS[section.strip("/")].names())
            else:
                continue  # a section for a command, not a node (the offline experiment's)
            assert names <= known, f"{path.name} [{section}]: {sorted(names - known)}"


def _flatten(tree: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def test_the_docs_generator_needs_its_markers(tmp_path):
    with pytest.raises(schema.SchemaError, match="params:recorder"):
        schema.render_docs("# nodes\n", [SCHEMAS["recorder"]])
    copy = tmp_path / "nodes.md"
    shutil.copy(DOCS, copy)
    assert schema.main(["--check", str(copy)]) == 0
