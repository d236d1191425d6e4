# SPDX-License-Identifier: BSD-3-Clause
"""The simulated system on a full ROS 2 install: sim bridge, estimator, controller and recorder.

    ros2 launch flexbase_control flexbase_sim.launch.py scenario:=release law:=pa
    ros2 launch flexbase_control flexbase_sim.launch.py scenario:=disturbance gains:=gains_table1.yaml

The parameter files are the package's presets (config/gains_*.yaml, config/scenario_*.yaml);
``record:=false`` leaves the recorder out, ``bag:=DIR`` chooses where it writes.

The four nodes are managed (lifecycle) nodes: they are started as launch_ros's ``LifecycleNode``
where the install has it (launch then sees their transitions), as a plain ``Node`` otherwise. With
``autostart:=true`` (the default) each configures and activates itself; with ``autostart:=false`` they
wait in *unconfigured* for ``ros2 lifecycle set`` (or ``flexbase-lifecycle set``): configure all, then
activate the recorder, the sim bridge and the estimator, then the controller.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

try:  # a full ROS 2 install; where launch_ros lacks it, the managed nodes start as plain nodes
    from launch_ros.actions import LifecycleNode
except ImportError:  # pragma: no cover - depends on the install
    LifecycleNode = None

PACKAGE = "flexbase_control"


def managed_node(**kwargs):
    """A node of this package as launch_ros's LifecycleNode where there is one (it needs a namespace), else Node."""
    if LifecycleNode is not None:
        return LifecycleNode(namespace="", **kwargs)
    return Node(**kwargs)


def generate_launch_description() -> LaunchDescription:
    """Four nodes with the scenario's parameter files; the bridge publishes /clock, the others follow it."""
    scenario = LaunchConfiguration("scenario")
    gains = LaunchConfiguration("gains")
    config = PathJoinSubstitution([FindPackageShare(PACKAGE), "config"])
    params = [PathJoinSubstitution([config, gains]),
              PathJoinSubstitution([config, ["scenario_", scenario, ".yaml"]])]
    autostart = {"autostart": LaunchConfiguration("autostart")}
    follower = {"use_sim_time": True, **autostart}
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value="release", description="release | disturbance"),
        DeclareLaunchArgument("gains", default_value="gains_table2.yaml",
                              description="gains preset (Table II for release, Table I for disturbance)"),
        DeclareLaunchArgument("law", default_value="pa", description="ci | ivd | lvd | pa"),
        DeclareLaunchArgument("pacing", default_value="realtime", description="realtime | lockstep"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder"),
        DeclareLaunchArgument("bag", default_value="flexbase_bag", description="bag directory (must not exist)"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="the nodes configure and activate themselves (false: they wait)"),
        managed_node(package=PACKAGE, executable="sim_bridge", name="sim_bridge", output="screen",
                     parameters=[*params, {"pacing": LaunchConfiguration("pacing"), **autostart}]),
        managed_node(package=PACKAGE, executable="estimator", name="estimator", output="screen",
                     parameters=[*params, follower]),
        managed_node(package=PACKAGE, executable="controller", name="controller", output="screen",
                     parameters=[*params, follower, {"law": LaunchConfiguration("law")}]),
        managed_node(package=PACKAGE, executable="recorder", name="recorder", output="screen",
                     condition=IfCondition(LaunchConfiguration("record")),
                     parameters=[*params, follower, {"output_dir": LaunchConfiguration("bag")}]),
    ])
