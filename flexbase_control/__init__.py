"""flexbase_control: vibration-damping torque control of an arm on a translationally flexible base.

The mathematics (model, stiffness, coordinates, laws, estimation, safety) is plain
Python over numpy and pinocchio and knows nothing of ROS; ``flexbase_control.nodes``
holds the thin rclpy adapters.
"""

__version__ = "0.1.0"
