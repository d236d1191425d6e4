# SPDX-License-Identifier: BSD-3-Clause
"""The contract topics: the names every node, bag and study uses for the same data.

Topic contract (README.md, "Topics", plus the momentum topic of the estimator):

- ``/joint_states`` sensor_msgs/msg/JointState: arm joint position, velocity, effort;
- ``/effort_controller/commands`` std_msgs/msg/Float64MultiArray: commanded joint torques, N m;
- ``/base_marker/pose`` geometry_msgs/msg/PoseStamped: camera marker on the base, world frame;
- ``/flexbase/base_state`` nav_msgs/msg/Odometry (estimate): pose.position = S b (m),
  twist.linear = S b-dot (m/s);
- ``/flexbase/sim/base_truth`` nav_msgs/msg/Odometry: the same quantities, true (simulation);
- ``/flexbase/momentum`` nav_msgs/msg/Odometry: pose.position = p (kg m/s), twist.linear =
  p-dot (N), twist.angular = p-ddot (N/s), child_frame_id ``momentum``.

b is the base displacement from the unstretched-spring position and S the base axes
(3 x nb), so ``S b`` is that displacement along the world axes.
"""


TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EFFORT_COMMANDS = "/effort_controller/commands"
TOPIC_MARKER_POSE = "/base_marker/pose"
TOPIC_BASE_STATE = "/flexbase/base_state"
TOPIC_BASE_TRUTH = "/flexbase/sim/base_truth"
TOPIC_MOMENTUM = "/flexbase/momentum"
