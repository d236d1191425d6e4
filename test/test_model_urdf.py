# SPDX-License-Identifier: BSD-3-Clause
"""The robot as ROS describes it: a URDF gives the controller the same model as the MJCF file.

The shipped URDF files are what flexbase_control.core.mjcf_urdf writes from the MJCF files, and
pinocchio builds from them the same inertia, gravity and frames (1e-10) once the rotor inertia
is given; the parameters that name a robot's parts, lock its other joints and give its rotor
inertia are checked by the identities they must keep and by their refusals.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from flexbase_control.core import mjcf_urdf
from flexbase_control.core.model import ModelError, RobotModel
from flexbase_control.paths import models_dir
from flexbase_control.topics import TOPIC_BASE_TRUTH

MODELS = ["miro_flexbase_3d", "miro_linear_guide"]
ATOL = 1e-10


def _armature(name: str) -> list[float]:
    """The MJCF's rotor inertia of the arm joints: what a URDF run is given as robot.rotor_inertia_kgm2."""
    mjcf = RobotModel(f"{name}.xml")
    return [float(a) for a in mjcf.model.armature[mjcf.nb:]]


def _urdf_text(name: str) -> str:
    return (models_dir() / f"{name}.urdf").read_text()


def _states(robot: RobotModel, count: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = np.concatenate([rng.uniform(-0.2, 0.2, robot.nb), rng.uniform(robot.lower_limits, robot.upper_limits)])
        yield q, rng.normal(size=robot.nv)


def _sym(m: np.ndarray) -> np.ndarray:
    return np.triu(m) + np.triu(m, 1).T


def assert_same_dynamics(a: RobotModel, b: RobotModel, frames: list[str] | None = None, seed: int = 3) -> None:
    """M, g, C(q, v) v and the placements of ``frames`` (default: every frame of ``a`` that ``b`` has) agree."""
    da, db = a.create_data(), b.create_data()
    names = frames or [f.name for f in a.model.frames if b.model.existFrame(f.name)]
    for q, v in _states(a, 40, seed):
        for robot, data in ((a, da), (b, db)):
            pin.computeAllTerms(robot.model, data, q, v)
            pin.updateFramePlacements(robot.model, data)
        np.testing.assert_allclose(_sym(da.M), _sym(db.M), atol=ATOL, rtol=0)
        np.testing.assert_allclose(pin.crba(a.model, da, q), pin.crba(b.model, db, q), atol=ATOL, rtol=0)
        np.testing.assert_allclose(da.g, db.g, atol=ATOL, rtol=0)
        np.testing.assert_allclose(da.nle, db.nle, atol=ATOL, rtol=0)
        for name in names:
            np.testing.assert_allclose(da.oMf[a.model.getFrameId(name)].homogeneous,
                                       db.oMf[b.model.getFrameId(name)].homogeneous, atol=ATOL, rtol=0,
                                       err_msg=name)


@pytest.mark.parametrize("name", MODELS)
def test_urdf_and_mjcf_give_the_same_model(name):
    mjcf = RobotModel(f"{name}.xml")
    urdf = RobotModel(f"{name}.urdf", rotor_inertia=_armature(name))
    assert (mjcf.format, urdf.format) == ("mjcf", "urdf")
    # every body, site and arm joint of the MJCF is a frame of the URDF (the base's several joints are one
    # composite joint in pinocchio's MJCF model, so its name is pinocchio's, not the file's)
    frames = [f.name for f in mjcf.model.frames if not f.name.startswith("Composite_")]
    assert all(urdf.model.existFrame(f) for f in frames)
    assert_same_dynamics(mjcf, urdf, frames)
    for attr in ("nb", "n", "base_joint_names", "arm_joint_names", "ee_frame_name", "elbow_index", "base_body_name"):
        assert getattr(urdf, attr) == getattr(mjcf, attr), attr
    for attr in ("lower_limits", "upper_limits", "effort_limits", "base_axes", "gravity"):
        np.testing.assert_array_equal(getattr(urdf, attr), getattr(mjcf, attr), err_msg=attr)
    assert urdf.m_b == pytest.approx(mjcf.m_b, abs=ATOL) and urdf.m_r == pytest.approx(mjcf.m_r, abs=ATOL)
    np.testing.assert_array_equal(urdf.model.armature, mjcf.model.armature)


@pytest.mark.parametrize("name", MODELS)
def test_robot_description_text_is_the_urdf_file(name):
    from_file = RobotModel(f"{name}.urdf", rotor_inertia=_armature(name))
    params = {"model_file": "ignored_when_a_description_is_given.xml", "robot_description": _urdf_text(name),
              "robot.rotor_inertia_kgm2": _armature(name), "robot.base_joints": [""], "robot.arm_joints": None,
              "robot.ee_frame": "", "robot.elbow_joint": ""}
    described = RobotModel.from_parameters(params)
    assert described.path is None and described.source == "robot_description"
    assert_same_dynamics(from_file, described)


def test_the_shipped_urdf_files_are_what_their_mjcf_files_give():
    pairs = mjcf_urdf.shipped_pairs()
    assert [u.name for _, u in pairs] == [f"{n}.urdf" for n in MODELS]
    for mjcf, urdf in pairs:
        assert urdf.read_text() == mjcf_urdf.mjcf_to_urdf(mjcf), f"{urdf.name}: rewrite with --write"
    assert mjcf_urdf.main(["--check"]) == 0


def test_a_urdf_needs_its_rotor_inertia():
    with pytest.raises(ModelError, match=r"robot\.rotor_inertia_kgm2: a URDF cannot hold rotor inertia") as info:
        RobotModel.from_parameters({"model_file": "miro_linear_guide.urdf"})
    assert info.value.parameter == "robot.rotor_inertia_kgm2" and "\n" not in str(info.value)
    with pytest.raises(ModelError, match=r"needs 7 finite values >= 0"):
        RobotModel("miro_linear_guide.urdf", rotor_inertia=[0.01] * 6)
    with pytest.raises(ModelError, match=r"needs 7 finite values >= 0"):
        RobotModel("miro_linear_guide.urdf", rotor_inertia=[-0.01] * 7)


def test_the_rotor_inertia_parameter_adds_to_the_diagonal_of_m():
    """Given for an MJCF, it replaces the file's armature: M changes by the difference on the arm's diagonal."""
    own = RobotModel("miro_flexbase_3d.xml")
    rotor = np.linspace(0.1, 0.4, 7)
    given = RobotModel("miro_flexbase_3d.xml", rotor_inertia=rotor)
    zero = RobotModel("miro_flexbase_3d.urdf", rotor_inertia=[0.0] * 7)
    for q, _ in _states(own, 10, seed=5):
        m_own = _sym(pin.crba(own.model, own.create_data(), q))
        m_given = _sym(pin.crba(given.model, given.create_data(), q))
        m_zero = _sym(pin.crba(zero.model, zero.create_data(), q))
        diff = np.zeros(own.nv)
        diff[own.nb:] = rotor - own.model.armature[own.nb:]
        np.testing.assert_allclose(m_given - m_own, np.diag(diff), atol=ATOL, rtol=0)
        np.testing.assert_allclose(m_own - m_zero, np.diag(own.model.armature), atol=ATOL, rtol=0)


def _renamed(text: str, prefix: str) -> str:
    """The URDF with every arm joint and the end-effector frame renamed (a robot with other names)."""
    for i in range(1, 8):
        text = text.replace(f'"joint{i}"', f'"{prefix}joint{i}"')
    return text.replace('"ee"', f'"{prefix}flange"')


def test_parameters_name_the_parts_of_a_robot_with_other_names():
    reference = RobotModel("miro_linear_guide.urdf", rotor_inertia=_armature("miro_linear_guide"))
    text = _renamed(_urdf_text("miro_linear_guide"), "arm_")
    params = {"robot_description": text, "robot.rotor_inertia_kgm2": _armature("miro_linear_guide"),
              "robot.ee_frame": "arm_flange", "robot.elbow_joint": "arm_joint3"}
    robot = RobotModel.from_parameters(params)
    assert robot.arm_joint_names == [f"arm_joint{i}" for i in range(1, 8)] and robot.elbow_index == 2
    da, db = reference.create_data(), robot.create_data()
    for q, _ in _states(reference, 10, seed=7):
        pin.framesForwardKinematics(reference.model, da, q)
        pin.framesForwardKinematics(robot.model, db, q)
        np.testing.assert_allclose(da.oMf[reference.ee_frame_id].homogeneous, db.oMf[robot.ee_frame_id].homogeneous,
                                   atol=ATOL, rtol=0)
    # unnamed, the shipped names are looked for and the closest existing name is offered
    with pytest.raises(ModelError, match=r"robot\.ee_frame: no frame 'ee' for the end-effector in robot_description"):
        RobotModel.from_parameters({**params, "robot.ee_frame": ""})
    with pytest.raises(ModelError, match=r"robot\.elbow_joint: elbow joint 'joint3' is not an arm joint "
                                         r"\(did you mean 'arm_joint3'\?\)"):
        RobotModel.from_parameters({**params, "robot.elbow_joint": ""})
    with pytest.raises(ModelError, match=r"robot\.arm_joints: no joint 'arm_joint8' in robot_description "
                                         r"\(did you mean 'arm_joint"):
        RobotModel.from_parameters({**params, "robot.arm_joints": [f"arm_joint{i}" for i in range(2, 9)]})


def _with_fingers(text: str) -> str:
    """The URDF with a gripper: two prismatic finger joints on the flange, 0.1 kg each."""
    fingers = "".join(f"""
  <joint name="finger_{side}" type="prismatic">
    <parent link="ee"/><child link="finger_{side}_link"/>
    <origin xyz="0 {0.02 * sign} 0.03" rpy="0 0 0"/><axis xyz="0 {sign} 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <link name="finger_{side}_link">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.1"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
  </link>""" for side, sign in (("left", 1), ("right", -1)))
    return text.replace("</robot>", fingers + "\n</robot>")


def test_joints_of_neither_base_nor_arm_are_locked_at_zero():
    """A gripper's finger joints named by neither list are locked: the model is the arm with rigid fingers."""
    rotor = _armature("miro_flexbase_3d")
    moving = _with_fingers(_urdf_text("miro_flexbase_3d"))
    rigid = moving.replace('type="prismatic">\n    <parent link="ee"/>', 'type="fixed">\n    <parent link="ee"/>')
    assert rigid.count('type="fixed"') == moving.count('type="fixed"') + 2
    arm = [f"joint{i}" for i in range(1, 8)]
    with pytest.raises(ModelError, match=r"arm joint 'finger_left' must be revolute \(a hinge\), not prismatic"):
        RobotModel(robot_description=moving, rotor_inertia=rotor)
    locked = RobotModel(robot_description=moving, rotor_inertia=rotor, arm_joints=arm)
    fixed = RobotModel(robot_description=rigid, rotor_inertia=rotor)
    assert locked.nv == fixed.nv == 10 and locked.m_r == pytest.approx(8.4, abs=1e-6)
    assert_same_dynamics(fixed, locked)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"robot.base_joints": ["joint1"]}, r"robot\.base_joints: base joint 'joint1' is revolute: the base "
                                            r"translates only"),
        ({"robot.base_joints": ["base_y", "base_x", "base_z"]},
         r"robot\.base_joints: the joints must be named in the model's chain order: \['base_x', 'base_y', 'base_z'\]"),
        ({"robot.arm_joints": ["joint2", "joint1", "joint3"]}, r"robot\.arm_joints: the joints must be named in the "
                                                               r"model's chain order"),
        ({"robot.arm_joints": ["base_z", "joint1"]}, r"robot\.arm_joints: joints both of the base and of the arm"),
        ({"robot.arm_joints": ["joint1", "joint1"]}, r"robot\.arm_joints: named more than once: joint1"),
        ({"robot.ee_frame": "tool0"}, r"robot\.ee_frame: no frame 'tool0'"),
        ({"robot.ee_frame": "base"}, r"robot\.ee_frame: frame 'base' does not move with the arm"),
        ({"robot.elbow_joint": "joint9"}, r"robot\.elbow_joint: elbow joint 'joint9' is not an arm joint"),
        ({"robot.base_joints": ["base_x", "base_y"], "robot.arm_joints": [f"joint{i}" for i in range(1, 8)]},
         r"joint 'base_z' is of neither the base nor the arm, but shares its body with 'base_x'"),
    ],
)
def test_bad_names_are_refused_under_their_parameter(params, message):
    with pytest.raises(ModelError, match=message) as info:
        RobotModel.from_parameters({"model_file": "miro_flexbase_3d.xml", **params})
    assert "\n" not in str(info.value)


def test_mjcf_metadata_is_overridden_by_the_parameters(tmp_path):
    """An MJCF without metadata loads when the parameters name its parts."""
    text = (models_dir() / "miro_linear_guide.xml").read_text()
    start, end = text.index("<custom>"), text.index("</custom>") + len("</custom>")
    path = tmp_path / "no_metadata.xml"
    path.write_text(text[:start] + text[end:])
    with pytest.raises(ModelError, match=r"model_file: .*flexbase_ee_site \(or robot\.ee_frame\)"):
        RobotModel.from_parameters({"robot_description": "", "model_file": str(path)})
    robot = RobotModel.from_parameters({"model_file": str(path), "robot.base_joints": ["base_z"],
                                        "robot.ee_frame": "ee", "robot.elbow_joint": "joint3"})
    assert_same_dynamics(RobotModel("miro_linear_guide.xml"), robot)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:property name="a" value="1"/></robot>',
         "a xacro file: expand it first"),
        ("<mujoco/>", r"robot_description: not a URDF \(root element <mujoco>"),
        ("<robot", "robot_description: malformed XML"),
        ('<robot name="r"><link name="world"/><link name="world"/></robot>', "pinocchio cannot load it as URDF"),
        ('<robot name="r"><link name="a"/></robot>', r"robot_description: .*no prismatic joints from the world"),
    ],
)
def test_bad_descriptions_are_refused_in_one_line(text, message):
    with pytest.raises(ModelError, match=message) as info:
        RobotModel.from_parameters({"robot_description": text, "robot.rotor_inertia_kgm2": [0.0] * 7})
    assert "\n" not in str(info.value)


def _release_run(tmp_path, name: str, controller: dict) -> dict:
    """The release scenario for PA offline, released at 0.1 s and run to 0.5 s; its bag's messages."""
    import yaml

    from flexbase_control.bag import read_bag
    from flexbase_control.study.experiment import Scenario, run_offline

    config = tmp_path / f"{name}.yaml"
    config.write_text(yaml.safe_dump({"sim_bridge": {"ros__parameters": {"release": {"time_s": 0.1}}},
                                      "controller": {"ros__parameters": controller}}))
    scenario = Scenario.load("release", [config])
    assert scenario.plant_model_file == "miro_linear_guide.xml"  # the simulation stays on the MJCF
    result = run_offline(scenario, "pa", tmp_path / name, duration_s=0.5)
    assert not result.diverged
    return read_bag(result.bag)


def test_a_release_run_on_the_urdf_records_what_the_mjcf_run_records(tmp_path):
    """Controller and estimator on the URDF (rotor inertia as a parameter), the simulation on the MJCF:
    every recorded message equals the all-MJCF run's to round-off."""
    mjcf = _release_run(tmp_path, "mjcf", {"model_file": "miro_linear_guide.xml"})
    urdf = _release_run(tmp_path, "urdf", {"model_file": "miro_linear_guide.urdf",
                                           "robot": {"rotor_inertia_kgm2": _armature("miro_linear_guide")}})
    assert set(mjcf) == set(urdf) and len(mjcf) >= 6
    for topic, a in mjcf.items():
        b = urdf[topic]
        assert len(a) == len(b) > 0, topic
        np.testing.assert_array_equal(a.t_s, b.t_s, err_msg=topic)
        assert set(a.fields) == set(b.fields), topic
        for key, value in a.fields.items():
            if value.dtype.kind in "fc":
                np.testing.assert_allclose(b.fields[key], value, rtol=1e-9, atol=1e-9, err_msg=f"{topic} {key}")
            else:
                np.testing.assert_array_equal(b.fields[key], value, err_msg=f"{topic} {key}")
    # the run did something worth comparing: the base was released and the law commanded torque
    base = mjcf[TOPIC_BASE_TRUTH]["position"][:, 2]
    assert np.ptp(base) > 0.01
