# SPDX-License-Identifier: BSD-3-Clause
"""The controller's gain parameters: names (a contract: docs/nodes.md, "controller"), defaults, valid ranges.

One table serves the core (laws validate their gains on construction) and the ROS node
(it declares exactly these parameters and validates ``ros2 param set`` with the same
rules), so a value is accepted or refused for the same reason everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

LAW_NAMES = ("ci", "ivd", "lvd", "pa")


class LawParameterError(ValueError):
    """An invalid control-law parameter; the message starts with the parameter's name."""


@dataclass(frozen=True)
class GainSpec:
    """One scalar gain: its dotted parameter name, default, lower bound and meaning."""

    name: str
    default: float
    description: str
    strictly_positive: bool = False  # > 0 rather than >= 0


#: Table I defaults (paper, simulation); Table II lives in config/gains_table2.yaml.
GAINS: tuple[GainSpec, ...] = (
    GainSpec("task.k_pos_n_per_m", 600.0, "K_x position stiffness, N/m", True),
    GainSpec("task.k_orient_nm_per_rad", 24.0, "K_x orientation stiffness, N m/rad", True),
    GainSpec("task.k_elbow_nm_per_rad", 18.0, "K_x elbow stiffness, N m/rad", True),
    GainSpec("impedance.d_pos_ns_per_m", 100.0, "D_x position damping of CI/IVD, N s/m"),
    GainSpec("impedance.d_orient_nms_per_rad", 5.0, "D_x orientation damping of CI/IVD, N m s/rad"),
    GainSpec("impedance.d_elbow_nms_per_rad", 0.5, "D_x elbow damping of CI/IVD, N m s/rad"),
    GainSpec("ivd.d_b_ns_per_m", 25.0, "D_b base damping of IVD (24), N s/m"),
    GainSpec("lvd.kb_n_per_m", 8000.0, "K_b base feedback of LVD (25b), N/m"),
    GainSpec("lvd.kr_n_per_m", 2000.0, "K_r CoM stiffness of LVD (25b), N/m", True),
    GainSpec("lvd.dr_ns_per_m", 542.54, "D_r CoM damping of LVD (25b), N s/m", True),
    GainSpec("lvd.dn_nms_per_rad", 25.0, "D_v null-space damping of LVD (25c), N m s/rad", True),
    GainSpec("pa.kr_n_per_m", 10000.0, "K_r CoM stiffness of PA (14), N/m", True),
    GainSpec("pa.dr_ns_per_m", 1100.0, "D_r CoM damping of PA (14), N s/m", True),
    GainSpec("pa.dn_nms_per_rad", 25.0, "D_v null-space damping of PA (16), N m s/rad", True),
    GainSpec("pa.kp_s_per_kg", 0.008, "K_p momentum-to-CoM gain of PA (13), s/kg"),
)
GAIN_SPECS: dict[str, GainSpec] = {spec.name: spec for spec in GAINS}
GAIN_GROUPS = frozenset(name.split(".", 1)[0] for name in GAIN_SPECS)
#: parameters that live in a gain group but are not scalar gains (validated by their users)
NON_GAIN_PARAMETERS = frozenset({"task.q_desired_rad"})


def check_gain(name: str, value: Any) -> float:
    """The value of gain ``name`` as a float, or LawParameterError saying why it is unsafe."""
    spec = GAIN_SPECS.get(name)
    if spec is None:
        raise LawParameterError(f"{name}: unknown gain (known: {', '.join(GAIN_SPECS)})")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise LawParameterError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise LawParameterError(f"{name}: must be finite, got {value}")
    if spec.strictly_positive and value <= 0.0:
        raise LawParameterError(f"{name}: must be > 0 ({spec.description}), got {value}")
    if value < 0.0:
        raise LawParameterError(f"{name}: must be >= 0 ({spec.description}), got {value}")
    return value


def check_law_name(value: Any) -> str:
    """The law name, or LawParameterError for an unknown one."""
    if not isinstance(value, str) or value not in LAW_NAMES:
        raise LawParameterError(f"law: unknown law {value!r} (known: {', '.join(LAW_NAMES)})")
    return value


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'pa': {'kr_n_per_m': 1}} -> {'pa.kr_n_per_m': 1}, as ROS parameter files nest names."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def gains_from(values: Mapping[str, Any] | None = None) -> dict[str, float]:
    """Every gain, defaults overridden by ``values`` (flat or nested); each one validated.

    Names outside the gain groups (task., impedance., ivd., lvd., pa.) are ignored here:
    they belong to other parts of the controller's configuration.  A name inside a gain
    group that is not a gain (a typo) raises, as does a gain with a bad value.
    """
    flat = flatten(values or {})
    gains = {spec.name: spec.default for spec in GAINS}
    for name, value in flat.items():
        if name.split(".", 1)[0] in GAIN_GROUPS and name not in NON_GAIN_PARAMETERS:
            gains[name] = check_gain(name, value)
    return gains
