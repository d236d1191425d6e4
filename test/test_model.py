# SPDX-License-Identifier: BSD-3-Clause
"""The shared robot description: pinocchio and MuJoCo agree, and bad files are refused clearly."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core.model import ModelError, RobotModel
from flexbase_control.paths import models_dir


def _random_configurations(robot: RobotModel, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    b = rng.uniform(-0.2, 0.2, (count, robot.nb))
    q_m = rng.uniform(robot.lower_limits, robot.upper_limits, (count, robot.n))
    return np.hstack([b, q_m])


def test_pinocchio_and_mujoco_agree(robot):
    mj_model = mujoco.MjModel.from_xml_path(str(robot.path))
    mj_data = mujoco.MjData(mj_model)
    data = robot.create_data()
    site = mj_model.site(robot.ee_frame_name).id
    m_mj = np.zeros((mj_model.nv, mj_model.nv))
    jacp = np.zeros((3, mj_model.nv))
    jacr = np.zeros((3, mj_model.nv))
    for q in _random_configurations(robot, 50, seed=1):
        mj_data.qpos[:] = q
        mj_data.qvel[:] = 0.0
        mujoco.mj_forward(mj_model, mj_data)
        mujoco.mj_fullM(mj_model, mj_data, m_mj)
        m_pin = pin.crba(robot.model, data, q)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        np.testing.assert_allclose(m_pin, m_mj, atol=1e-9, rtol=0)
        g_pin = pin.computeGeneralizedGravity(robot.model, data, q)
        np.testing.assert_allclose(g_pin, mj_data.qfrc_bias, atol=1e-9, rtol=0)
        com_pin = pin.centerOfMass(robot.model, data, q)
        np.testing.assert_allclose(com_pin, mj_data.subtree_com[0], atol=1e-9, rtol=0)
        pin.framesForwardKinematics(robot.model, data, q)
        np.testing.assert_allclose(data.oMf[robot.ee_frame_id].translation, mj_data.site_xpos[site],
                                   atol=1e-9, rtol=0)
        np.testing.assert_allclose(data.oMf[robot.ee_frame_id].rotation,
                                   mj_data.site_xmat[site].reshape(3, 3), atol=1e-9, rtol=0)
        mujoco.mj_jacSite(mj_model, mj_data, jacp, jacr, site)
        jac = pin.computeFrameJacobian(robot.model, data, q, robot.ee_frame_id,
                                       pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jac[:3], jacp, atol=1e-9, rtol=0)
        np.testing.assert_allclose(jac[3:], jacr, atol=1e-9, rtol=0)


def test_masses_and_structure(robot):
    assert robot.m_b == pytest.approx(10.2, abs=1e-9)
    assert robot.m_r == pytest.approx(8.2, abs=1e-6)
    assert robot.m == pytest.approx(robot.m_b + robot.m_r)
    assert robot.n == 7
    assert robot.arm_joint_names == [f"joint{i}" for i in range(1, 8)]
    assert robot.arm_joint_names[robot.elbow_index] == "joint3"
    assert robot.model.frames[robot.ee_frame_id].name == "ee"


def test_base_variants(robot3d, robot_guide):
    assert robot3d.nb == 3
    np.testing.assert_allclose(robot3d.base_axes, np.eye(3))
    assert robot_guide.nb == 1
    np.testing.assert_allclose(robot_guide.base_axes, [[0.0], [0.0], [1.0]])


def test_limits_are_read_from_the_file(robot):
    mj_model = mujoco.MjModel.from_xml_path(str(robot.path))
    ids = [mj_model.joint(name).id for name in robot.arm_joint_names]
    np.testing.assert_array_equal(robot.lower_limits, mj_model.jnt_range[ids, 0])
    np.testing.assert_array_equal(robot.upper_limits, mj_model.jnt_range[ids, 1])
    np.testing.assert_array_equal(robot.effort_limits, mj_model.jnt_actfrcrange[ids, 1])
    np.testing.assert_array_equal(robot.effort_limits, [82, 82, 45, 45, 28, 10, 10])
    # the actuators enforce the same limits as the joints
    np.testing.assert_array_equal(mj_model.actuator_ctrlrange[:, 1], robot.effort_limits)


def test_arm_identical_in_both_variants(robot3d, robot_guide):
    def arm_description(robot: RobotModel):
        model = robot.model
        first = model.getJointId(robot.arm_joint_names[0])
        joints = range(first, model.njoints)
        return (np.array([model.inertias[j].toDynamicParameters() for j in joints]),
                np.array([model.jointPlacements[j].homogeneous for j in joints][1:]),
                model.armature[robot.nb:], robot.effort_limits, robot.lower_limits, robot.upper_limits)

    for a, b in zip(arm_description(robot3d), arm_description(robot_guide), strict=True):
        np.testing.assert_array_equal(a, b)


def _model_text() -> str:
    return (models_dir() / "miro_flexbase_3d.xml").read_text()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s[: len(s) // 2], "malformed XML"),
        (lambda s: s.replace('<text name="flexbase_ee_site" data="ee"/>', ""), "flexbase_ee_site"),
        (lambda s: s.replace('<text name="flexbase_elbow_joint" data="joint3"/>', ""),
         "flexbase_elbow_joint"),
        (lambda s: s.replace('data="joint3"', 'data="nojoint"'), "elbow joint 'nojoint'"),
        (lambda s: s.replace('name="ee"', 'name="tool"'), "end-effector site 'ee'"),
        (lambda s: s.replace(' actuatorfrcrange="-45 45"', "", 1), "no actuatorfrcrange"),
        (lambda s: s.replace(' range="-2.0944 2.0944"', "", 1), "no range"),
        (lambda s: s.replace('type="slide" axis="0 1 0"', 'type="hinge" axis="0 1 0"'), "slide"),
        (lambda s: s.replace('<mujoco model', '<model model').replace("</mujoco>", "</model>"),
         "not an MJCF or URDF file"),
        (lambda s: s.replace('range="-2.0944 2.0944"', 'range="-2.0944 abc"', 1), "not numeric"),
    ],
)
def test_bad_model_files_are_refused_clearly(tmp_path, edit, message):
    path = tmp_path / "bad.xml"
    path.write_text(edit(_model_text()))
    with pytest.raises(ModelError, match=message):
        RobotModel(path)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        RobotModel(tmp_path / "nothing.xml")
