# SPDX-License-Identifier: BSD-3-Clause
"""A scenario's parameters as a plant and a camera: what the sim bridge simulates, without ROS.

The parameters are the flat, dotted names of the ``sim_bridge:`` section of a scenario file
(config/scenario_release.yaml, config/scenario_disturbance.yaml, after the ``/**`` section):
``scenario``, ``model_file``, ``stiffness.*``, ``guide_*``, ``mass_scale.*``, ``initial.*``, ``release.*``,
``disturbance.*`` and ``camera.*``. The ROS node (sim_bridge.node) and the offline experiment
build the same plant from the same names through :func:`scenario_plant`, so a scenario means
the same thing in both transports. Missing names take the defaults of :data:`DEFAULTS`; names
this module does not know are left alone (they belong to the caller).

- ``release`` (the paper's Section VI): the base starts at b_rest + initial.base_offset_m,
  held by the rope with zero velocity, and is let go at release.time_s;
- ``disturbance`` (Section V): the base starts at b_rest + initial.base_offset_m, free, and
  from disturbance.start_s on a force of disturbance.amplitude_n * sin(omega t) acts on the
  end-effector along disturbance.direction (in the world or end-effector frame), with
  omega = sqrt(2260 N/m / m) as in Eq. (26) unless disturbance.omega_rad_s is given.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flexbase_control.core.stiffness import StiffnessError
from sim_bridge.camera import CameraConfig, CameraConfigError, CameraModel
from sim_bridge.checks import finite_number
from sim_bridge.plant import EEForce, Plant, PlantError

SCENARIOS = ("release", "disturbance")
#: the arm's task pose of the shipped scenario presets (an assumption: the paper does not give it)
DEFAULT_Q_M_RAD = (0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0)

#: defaults of the scenario parameters (None: not set; see the module doc and docs/nodes.md, "sim_bridge")
DEFAULTS: dict[str, Any] = {
    "scenario": "disturbance",
    "model_file": "miro_flexbase_3d.xml",
    "stiffness.type": "linear",
    "stiffness.k_n_per_m": 2260.0,
    "stiffness.c_per_m2": None,
    "guide_viscous_ns_per_m": None,
    "guide_stiction_n": None,
    "mass_scale.base": 1.0,
    "mass_scale.arm": 1.0,
    "rate_hz": 3000.0,
    "substeps": 1,
    "initial.q_m_rad": list(DEFAULT_Q_M_RAD),
    "initial.base_offset_m": None,
    "release.time_s": 0.5,
    "disturbance.start_s": 5.0,
    "disturbance.amplitude_n": 10.0,
    "disturbance.direction": [0.0, 0.0, 1.0],
    "disturbance.omega_rad_s": None,
    "disturbance.frame": "world",
}


class ScenarioError(ValueError):
    """Scenario parameters that make no plant or camera; the message starts with the parameter's name."""


def _get(params: Mapping[str, Any], name: str) -> Any:
    value = params.get(name)
    return DEFAULTS.get(name) if value is None else value


def _number(params: Mapping[str, Any], name: str) -> float:
    return finite_number(_get(params, name), name, ScenarioError)


def _stiffness_mapping(params: Mapping[str, Any]) -> dict[str, Any]:
    """``stiffness.*`` as the mapping of flexbase_control.core.stiffness (unset keys left out)."""
    spring = {key: _get(params, f"stiffness.{key}") for key in ("type", "k_n_per_m", "c_per_m2")}
    spring.update({name[len("stiffness."):]: value for name, value in params.items()
                   if name.startswith("stiffness.") and value is not None})
    return {key: value for key, value in spring.items() if value is not None}


def _is_numbers(value: Any) -> bool:
    """A number or an array of numbers (not bools, not strings)."""
    try:
        return np.asarray(value).dtype.kind in "iuf"
    except ValueError:  # ragged nesting
        return False


def _load_plant(params: Mapping[str, Any]) -> Plant:
    rate_hz = _number(params, "rate_hz")
    if rate_hz <= 0:
        raise ScenarioError(f"rate_hz: must be positive, got {rate_hz}")
    spring = _stiffness_mapping(params)
    for key in ("k_n_per_m", "c_per_m2"):
        # the spring's values are dynamically typed parameters: a string would reach numpy (a ValueError, not a
        # refusal) and a bool would count as 1
        if key in spring and not _is_numbers(spring[key]):
            raise ScenarioError(f"stiffness.{key}: expected a number or one per base axis, got {spring[key]!r}")
    try:
        return Plant(_get(params, "model_file"), spring, control_dt_s=1.0 / rate_hz,
                     substeps=_get(params, "substeps"), guide_viscous_ns_per_m=params.get("guide_viscous_ns_per_m"),
                     guide_stiction_n=params.get("guide_stiction_n"),
                     base_mass_scale=_number(params, "mass_scale.base"),
                     arm_mass_scale=_number(params, "mass_scale.arm"))
    except (PlantError, StiffnessError) as exc:
        message = str(exc)
        if message.startswith(("base_mass_scale", "arm_mass_scale")):
            message = f"mass_scale.{message.replace('_mass_scale', '', 1)}"
        elif message.startswith(("control_dt_s", "substeps")):
            message = f"rate_hz / substeps: {message}"
        elif message.startswith(("k_n_per_m", "c_per_m2", "the spring")):
            message = f"stiffness.{message}" if message[0] in "kc" else f"stiffness: {message}"
        raise ScenarioError(message) from None


def _vector(params: Mapping[str, Any], name: str, size: int) -> np.ndarray:
    value = _get(params, name)
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name}: expected {size} numbers, got {value!r}") from None
    if arr.shape != (size,):
        raise ScenarioError(f"{name}: expected {size} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


def scenario_plant(params: Mapping[str, Any]) -> Plant:
    """The plant of a scenario, reset to its initial state with its events scheduled (see the module doc).

    ``params`` are flat dotted parameter names (a ``sim_bridge:`` section); ``rate_hz`` is the
    torque-loop rate (the plant's control period is 1 / rate_hz). Raises ScenarioError naming
    the offending parameter.
    """
    if not isinstance(params, Mapping):
        raise ScenarioError(f"parameters: expected a mapping, got {type(params).__name__}")
    name = _get(params, "scenario")
    if name not in SCENARIOS:
        raise ScenarioError(f"scenario: unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    plant = _load_plant(params)
    q_m = _vector(params, "initial.q_m_rad", plant.n)
    offset = (np.zeros(plant.nb) if params.get("initial.base_offset_m") is None
              else _vector(params, "initial.base_offset_m", plant.nb))
    try:
        plant.reset(q_m, b=plant.b_rest + offset, hold_base=name == "release")
    except PlantError as exc:
        raise ScenarioError(f"initial.q_m_rad: {str(exc).removeprefix('q_m: ')}") from None
    if name == "release":
        release_s = _number(params, "release.time_s")
        if release_s < 0:
            raise ScenarioError(f"release.time_s: must be >= 0, got {release_s}")
        plant.schedule_release(release_s)
        return plant
    start_s = _number(params, "disturbance.start_s")
    amplitude = _number(params, "disturbance.amplitude_n")
    direction = tuple(_vector(params, "disturbance.direction", 3))
    frame = _get(params, "disturbance.frame")
    try:
        if params.get("disturbance.omega_rad_s") is None:
            force = EEForce.paper_disturbance(plant.total_mass, start_s=start_s, amplitude_n=amplitude,
                                              direction=direction, frame=frame)
        else:
            force = EEForce(start_s=start_s, amplitude_n=amplitude,
                            omega_rad_s=_number(params, "disturbance.omega_rad_s"), direction=direction,
                            frame=frame)
    except PlantError as exc:
        # EEForce names its fields (EEForce.direction ...): say which parameter they come from
        message = str(exc).replace("EEForce.", "disturbance.")
        if not message.startswith("disturbance."):
            message = f"disturbance: {message}"
        raise ScenarioError(message) from None
    plant.add_ee_force(force)
    return plant


def camera_config(params: Mapping[str, Any]) -> CameraConfig:
    """The camera of a scenario from ``camera.*`` (CameraConfig's fields; unset ones keep its defaults).

    ``camera.forced_dropouts`` may be a list of (start_s, end_s) pairs or, as a ROS parameter
    must be, a flat list [start_0, end_0, start_1, end_1, ...].
    """
    cfg = {name[len("camera."):]: value for name, value in params.items()
           if name.startswith("camera.") and value is not None}
    windows = cfg.get("forced_dropouts")
    if windows is not None:
        try:
            flat = list(windows)
        except TypeError:
            raise ScenarioError(f"camera.forced_dropouts: expected a list, got {windows!r}") from None
        if flat and not isinstance(flat[0], Sequence):
            if len(flat) % 2:
                raise ScenarioError("camera.forced_dropouts: a flat list needs pairs [start_s, end_s, ...], "
                                    f"got {len(flat)} values")
            flat = [flat[i: i + 2] for i in range(0, len(flat), 2)]
        cfg["forced_dropouts"] = flat
    try:
        return CameraConfig.from_mapping(cfg)
    except (CameraConfigError, TypeError) as exc:
        raise ScenarioError(str(exc)) from None


def scenario_camera(params: Mapping[str, Any]) -> CameraModel:
    """The scenario's camera model (seeded: the same parameters give the same measurements)."""
    return CameraModel(camera_config(params))
