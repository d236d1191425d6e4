# SPDX-License-Identifier: BSD-3-Clause
"""Build script of the flexbase_control ament_python package.

The Python dependencies are declared here, once, as extras: on a full ROS 2 install
rclpy and the message packages come from the ROS distribution and `colcon build`
needs none of them, while `make setup` installs everything into a virtualenv with
`pip install -e .[runtime,test]`.  The floors are the versions the test suite ran on.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "flexbase_control"

RUNTIME_REQUIRES = [
    "ros-jazzy-rclpy[fastrtps]>=7.1.6",
    "ros-jazzy-common-interfaces>=5.3.6",
    "pin>=4.1.0",
    "mujoco>=4.0.1",
    "filterpy>=1.4.5",
    "numpy>=2.0",
    "scipy>=1.13",
    "rosbags>=0.11.9",
    "matplotlib>=3.9",
    "PyYAML>=6.0",
    "numba>=0.68",
    "tqdm>=4.66",
    "optuna>=5.1",
    "dask[distributed]>=2026.11.0",
]

TEST_REQUIRES = [
    "pytest>=8.0",
    "pytest-timeout>=2.3",
    "hypothesis>=6.100",
    "ruff>=0.6",
    "colcon-core>=0.17",
    "colcon-ros>=0.5.0",
    "colcon-python-setup-py>=0.2.8",
    "ros-jazzy-ament-package>=0.16.4",
]

CONSOLE_SCRIPTS = [
    "flexbase-simplified = flexbase_control.cli.simplified:main",
    "flexbase-analyze = flexbase_control.cli.analyze:main",
    "flexbase-experiment = flexbase_control.cli.experiment:main",
    "flexbase-sweep = flexbase_control.cli.sweep:main",
    "flexbase-tune = flexbase_control.cli.tune:main",
    "flexbase-reproduce = flexbase_control.cli.reproduce:main",
    "flexbase-bench = flexbase_control.cli.bench:main",
    "flexbase-recover-bag = flexbase_control.cli.recover_bag:main",
    "flexbase-lifecycle = flexbase_control.cli.lifecycle:main",
    "controller = flexbase_control.ros.controller:main",
    "estimator = flexbase_control.ros.estimator:main",
    "recorder = flexbase_control.ros.recorder:main",
    "sim_bridge = sim_bridge.node:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "sim_bridge", "sim_bridge.*"]),
    # the nodes' parameter schemas are read at start (flexbase_control/ros/schema.py), the experiment
    # section's by the offline checks of the parameter files (flexbase_control/study/config.py)
    package_data={PACKAGE: ["models/*.xml", "models/*.urdf", "ros/schemas/*.yaml", "study/schemas/*.yaml"],
                  "sim_bridge": ["schemas/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/models", glob(f"{PACKAGE}/models/*.xml") + glob(f"{PACKAGE}/models/*.urdf")),
    ],
    install_requires=["setuptools"],
    extras_require={"runtime": RUNTIME_REQUIRES, "test": TEST_REQUIRES},
    python_requires=">=3.11",
    zip_safe=True,
    maintainer="flexbase_control maintainers",
    maintainer_email="flexbase@example.com",
    description="Vibration damping torque control for manipulators on a translationally flexible base.",
    license="BSD-3-Clause",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
