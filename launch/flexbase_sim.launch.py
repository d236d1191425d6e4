# SPDX-License-Identifier: BSD-3-Clause
"""The simulated system on a full ROS 2 install: sim bridge, estimator, controller and recorder.

    ros2 launch flexbase_control flexbase_sim.launch.py scenario:=release law:=pa
    ros2 launch flexbase_control flexbase_sim.launch.py scenario:=disturbance gains:=gains_table1.yaml

The parameter files are the package's presets (config/gains_*.yaml, config/scenario_*.yaml);
``record:=false`` leaves the recorder out, ``bag:=DIR`` chooses where it writes.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "flexbase_control"


def generate_launch_description() -> LaunchDescription:
    """Four nodes with the scenario's parameter files; the bridge publishes /clock, the others follow it."""
    scenario = LaunchConfiguration("scenario")
    gains = LaunchConfiguration("gains")
    config = PathJoinSubstitution([FindPackageShare(PACKAGE), "config"])
    params = [PathJoinSubstitution([config, gains]),
              PathJoinSubstitution([config, ["scenario_", scenario, ".yaml"]])]
    follower = {"use_sim_time": True}
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value="release", description="release | disturbance"),
        DeclareLaunchArgument("gains", default_value="gains_table2.yaml",
                              description="gains preset (Table II for release, Table I for disturbance)"),
        DeclareLaunchArgument("law", default_value="pa", description="ci | ivd | lvd | pa"),
        DeclareLaunchArgument("pacing", default_value="realtime", description="realtime | lockstep"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder"),
        DeclareLaunchArgument("bag", default_value="flexbase_bag", description="bag directory (must not exist)"),
        Node(package=PACKAGE, executable="sim_bridge", name="sim_bridge", output="screen",
             parameters=[*params, {"pacing": LaunchConfiguration("pacing")}]),
        Node(package=PACKAGE, executable="estimator", name="estimator", output="screen",
             parameters=[*params, follower]),
        Node(package=PACKAGE, executable="controller", name="controller", output="screen",
             parameters=[*params, follower, {"law": LaunchConfiguration("law")}]),
        Node(package=PACKAGE, executable="recorder", name="recorder", output="screen",
             condition=IfCondition(LaunchConfiguration("record")),
             parameters=[*params, follower, {"output_dir": LaunchConfiguration("bag")}]),
    ])
