# SPDX-License-Identifier: BSD-3-Clause
"""/joint_states as real robots publish it: every joint of the robot, and other devices in messages of their own.

ros2_control's joint_state_broadcaster publishes every joint it has (gripper fingers, a guide's encoder):
the controller and the estimator take their configured joints by name and ignore the others; a message
that names none of them is skipped, not counted as a fault; one with some but not all stays a fault.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosutil import fresh_domain_id, machine_busy, node_process
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from test_controller_node import Q_HELD, Harness, _torques_of

from flexbase_control.core.inputs import InputFault, JointStateReader
from flexbase_control.core.model import RobotModel
from flexbase_control.core.stiffness import LinearStiffness
from flexbase_control.paths import config_dir

ARM = [f"joint{i}" for i in range(1, 8)]
OTHERS = ["finger_joint_1", "finger_joint_2", "guide_encoder"]


def test_the_reader_takes_the_arms_joints_by_name_among_others():
    reader = JointStateReader(ARM)
    q = np.arange(7) * 0.1
    names = [OTHERS[0], *ARM[:3], OTHERS[2], *ARM[3:], OTHERS[1]]
    position = [0.04, *q[:3], math.nan, *q[3:], 1e6]  # the other joints' values are none of the arm's business
    got = reader.read(names, position, [0.0] * len(names))
    assert got is not None
    np.testing.assert_array_equal(got[0], q)
    assert reader.read(OTHERS[:2], [0.01, 0.01], [0.0, 0.0]) is None  # another device's message: not a fault
    with pytest.raises(InputFault) as fault:
        reader.read([*ARM[:5], *OTHERS], [0.0] * 8, [0.0] * 8)  # some of the arm's joints, not all
    assert fault.value.kind == "missing_joints"
    with pytest.raises(InputFault) as fault:
        reader.read([*ARM, OTHERS[0]], [*q[:6], math.nan, 0.0], [0.0] * 8)  # the arm's own value is checked
    assert fault.value.kind == "non_finite"


class RobotHarness(Harness):
    """The harness's robot as a joint state broadcaster: the arm with two fingers and a guide's encoder in one
    message, and a gripper's own message on the same topic after each."""

    def _templates(self) -> None:
        super()._templates()
        names = [OTHERS[0], *self.robot.arm_joint_names[:4], OTHERS[2], *self.robot.arm_joint_names[4:], OTHERS[1]]
        position = [0.02, *Q_HELD[:4], -0.3, *Q_HELD[4:], 0.02]
        self.joint_bytes = bytearray(serialize_message(JointState(
            name=names, position=position, velocity=[0.0] * len(names), effort=[0.0] * len(names))))
        self.gripper_bytes = bytearray(serialize_message(JointState(
            name=OTHERS[:2], position=[0.02, 0.02], velocity=[0.0, 0.0], effort=[0.0, 0.0])))
        self.gripper_sent = 0

    def publish_joints(self, now: float) -> None:
        super().publish_joints(now)
        self.pub_joints.publish(self._stamped(self.gripper_bytes, now + 1e-5))
        self.gripper_sent += 1


def test_the_law_runs_undisturbed_beside_other_joints_and_other_devices(tmp_path):
    """CI holds the arm with exactly the torque it computes for the arm's joints; no fault is counted."""
    params = tmp_path / "controller.yaml"
    params.write_text("""
controller:
  ros__parameters:
    law: ci
    model_file: miro_linear_guide.xml
    diagnostics_period_s: 0.05
    safety:
      joint_state_timeout_s: 0.05
    task:
      q_desired_rad: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
""")
    args = ["--ros-args", "--params-file", str(config_dir() / "gains_table2.yaml"), "--params-file", str(params)]
    domain = fresh_domain_id()
    robot = RobotModel("miro_linear_guide.xml")
    b_rest = float(LinearStiffness(2260.0, 1).rest_point(robot.weight_on_base())[0])
    with node_process("controller", args, domain, tmp_path / "controller.log") as proc, \
            ros_context(domain) as context:
        h = RobotHarness(context, robot, b_rest)
        try:
            deadline = time.monotonic() + 60
            while not h.commands and time.monotonic() < deadline:
                h.run(0.1)
                assert proc.poll() is None, (tmp_path / "controller.log").read_text()
            expected = _torques_of("ci", h.b)
            assert h.run_until(lambda: np.abs(h.commands[-1][1] - expected).max() < 1e-6
                               and h.latest_diagnostics().get("mode") == "run", 30.0), h.latest_diagnostics()
            before = h.latest_diagnostics()
            h.run(1.0)
            assert h.run_until(lambda: int(h.latest_diagnostics()["cycles_in_run"]) > int(before["cycles_in_run"]),
                               10.0)
            after = h.latest_diagnostics()
            faults = {key: int(count) for key, count in after.items() if key.startswith("fault ")}
            assert sum(faults.values()) == int(after["faults_total"]), after
            # a message held up on its way for longer than a clock may be off (0.1 s) is refused as stale, as it
            # should be. That is a matter of when it arrived, not of the other devices this test is about: beside
            # stress-ng one input of each topic, all of the same moment, was held up for 0.33 s once, and one of
            # each was held up past 0.1 s once on a machine whose load average did not show it busy. Another
            # device's message is stamped like the arm's, so no likelier to be late; a fault of any other kind
            # still fails this test
            late = {key: count for key, count in faults.items() if key.endswith(" stale_stamp")}
            assert after["mode"] == "run" and not set(faults) - set(late), after
            if late:
                warnings.warn(f"inputs delivered late ({'busy' if machine_busy() else 'quiet'} machine), refused "
                              f"as stale: {late}", stacklevel=1)
            assert h.gripper_sent > 1000
            np.testing.assert_allclose(h.commands[-1][1], expected, atol=1e-6)
        finally:
            h.node.destroy_node()
