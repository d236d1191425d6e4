# SPDX-License-Identifier: BSD-3-Clause
"""What the bag writer, the reader and the ROS wire code share: message type names and definitions."""

from __future__ import annotations

from functools import lru_cache

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

NS_PER_S = 1_000_000_000


class BagError(ValueError):
    """A bag that cannot be written or read as asked, with the reason in the message."""


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """The ROS 2 Jazzy message definitions (shared, read-only)."""
    return get_typestore(Stores.ROS2_JAZZY)
