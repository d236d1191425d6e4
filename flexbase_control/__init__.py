"""flexbase_control: vibration-damping torque control of an arm on a translationally flexible base.

The mathematics (model, stiffness, coordinates, laws, estimation, safety) is plain
Python over numpy and pinocchio and knows nothing of ROS; ``flexbase_control.nodes``
holds the thin rclpy adapters.
"""

import os

# OpenBLAS worker threads spin between the many tiny matrix products of a kHz control loop: on a
# small machine they double a node's CPU use for no speed-up. Set before numpy loads; an explicit
# setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


__version__ = "0.1.0"
