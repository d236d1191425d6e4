# SPDX-License-Identifier: BSD-3-Clause
"""sim_bridge: the MuJoCo plant and camera model standing in for the real robot, guide and tracker.

It knows nothing of the control laws, the coordinate transformation or the estimator
(a plant that knows the controller is no test of it): it only reads the model file,
applies the base spring from a stiffness model (the spring is physics) and the scenario
events, and measures the base marker the way a camera would.
"""

# the package's thread limits (flexbase_control/__init__.py) are set before numpy loads
import flexbase_control  # noqa: F401
from sim_bridge.camera import CameraConfig, CameraConfigError, CameraModel, MarkerMeasurement
from sim_bridge.plant import EEForce, Plant, PlantError, plant_from_config
from sim_bridge.scenario import ScenarioError, scenario_camera, scenario_plant

__all__ = [
    "CameraConfig",
    "CameraConfigError",
    "CameraModel",
    "EEForce",
    "MarkerMeasurement",
    "Plant",
    "PlantError",
    "ScenarioError",
    "plant_from_config",
    "scenario_camera",
    "scenario_plant",
]
