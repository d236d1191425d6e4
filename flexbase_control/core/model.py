# SPDX-License-Identifier: BSD-3-Clause
"""Robot description for the controller: an MJCF file loaded into pinocchio with q = col(b, q_m).

The same MJCF file is loaded by MuJoCo in the simulator; this module reads it for the
controller side, checks that it describes what the laws need (a translational base of
slide joints, then a chain of revolute arm joints with ranges and torque limits, an
end-effector site and a named elbow joint) and refuses it otherwise, naming what is wrong.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from flexbase_control.paths import resolve_model

#: names of the <custom><text> entries that mark the parts the laws need.
META_BASE_BODY = "flexbase_base_body"
META_EE_SITE = "flexbase_ee_site"
META_ELBOW_JOINT = "flexbase_elbow_joint"


class ModelError(ValueError):
    """A robot model file that cannot be used, with the reason in the message."""


def _parse_mjcf(path: Path) -> ET.Element:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"{path}: malformed XML ({exc})") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot be read ({exc.strerror})") from None
    if root.tag != "mujoco":
        raise ModelError(f"{path}: not an MJCF file (root element <{root.tag}>, expected <mujoco>)")
    return root


def _metadata(root: ET.Element, path: Path) -> dict[str, str]:
    meta = {t.get("name"): t.get("data", "") for t in root.iter("text")}
    missing = [key for key in (META_BASE_BODY, META_EE_SITE, META_ELBOW_JOINT) if not meta.get(key)]
    if missing:
        raise ModelError(f"{path}: missing <custom><text name=...> entries: {', '.join(missing)}")
    return meta


def _floats(text: str | None, count: int, what: str, path: Path) -> np.ndarray | None:
    if text is None:
        return None
    try:
        values = np.array([float(x) for x in text.split()])
    except ValueError:
        raise ModelError(f"{path}: {what} is not numeric: {text!r}") from None
    if values.size != count or not np.all(np.isfinite(values)):
        raise ModelError(f"{path}: {what} needs {count} finite numbers, got {text!r}")
    return values


class RobotModel:
    """The flexible-base manipulator as the controller sees it.

    Attributes are read from the model file: ``nb`` base translations (1 or 3), ``n`` arm
    joints, the base axes ``base_axes`` (3 x nb, world frame), the masses ``m_b`` (base),
    ``m_r`` (arm without base) and ``m``, the arm's joint names and limits, the
    end-effector frame and the index of the elbow joint among the arm joints.
    """

    def __init__(self, model_file: str | Path):
        try:
            path = resolve_model(model_file)
        except FileNotFoundError as exc:
            raise ModelError(str(exc)) from None
        self.path = path
        root = _parse_mjcf(path)
        meta = _metadata(root, path)
        self.base_body_name = meta[META_BASE_BODY]
        self.ee_frame_name = meta[META_EE_SITE]
        self.elbow_joint_name = meta[META_ELBOW_JOINT]

        bodies = {b.get("name"): b for b in root.iter("body")}
        base = bodies.get(self.base_body_name)
        if base is None:
            raise ModelError(f"{path}: base body {self.base_body_name!r} not found")
        self.base_joint_names = [j.get("name") for j in base.findall("joint")]
        if not 1 <= len(self.base_joint_names) <= 3:
            raise ModelError(f"{path}: base body {self.base_body_name!r} needs 1 to 3 slide joints, "
                             f"has {len(self.base_joint_names)}")
        for joint in base.findall("joint"):
            if joint.get("type") != "slide":
                raise ModelError(f"{path}: base joint {joint.get('name')!r} must be type=\"slide\" "
                                 "(the base translates only)")
        if not any(s.get("name") == self.ee_frame_name for s in root.iter("site")):
            raise ModelError(f"{path}: end-effector site {self.ee_frame_name!r} not found")

        arm_joints = [j for j in root.iter("joint") if j not in base.findall("joint")]
        if not arm_joints:
            raise ModelError(f"{path}: no arm joints found")
        self.arm_joint_names = [j.get("name") for j in arm_joints]
        if None in self.arm_joint_names:
            raise ModelError(f"{path}: every arm joint needs a name")
        lower, upper, effort = [], [], []
        for joint in arm_joints:
            name = joint.get("name")
            if joint.get("type", "hinge") != "hinge":
                raise ModelError(f"{path}: arm joint {name!r} must be a hinge")
            rng = _floats(joint.get("range"), 2, f"range of joint {name!r}", path)
            frc = _floats(joint.get("actuatorfrcrange"), 2, f"actuatorfrcrange of joint {name!r}", path)
            if rng is None:
                raise ModelError(f"{path}: arm joint {name!r} has no range (joint limits)")
            if frc is None:
                raise ModelError(f"{path}: arm joint {name!r} has no actuatorfrcrange (torque limit)")
            if not rng[0] < rng[1]:
                raise ModelError(f"{path}: range of joint {name!r} is empty: {rng}")
            if not (frc[0] < 0 < frc[1] and np.isclose(-frc[0], frc[1])):
                raise ModelError(f"{path}: actuatorfrcrange of joint {name!r} must be symmetric about 0")
            lower.append(rng[0])
            upper.append(rng[1])
            effort.append(frc[1])
        if self.elbow_joint_name not in self.arm_joint_names:
            raise ModelError(f"{path}: elbow joint {self.elbow_joint_name!r} is not an arm joint")

        try:
            self.model = pin.buildModelFromMJCF(str(path))
        except Exception as exc:  # pinocchio raises bare std::exception translations
            raise ModelError(f"{path}: pinocchio cannot load it: {exc}") from None

        self.nb = len(self.base_joint_names)
        self.n = len(self.arm_joint_names)
        self.nv = self.model.nv
        if self.model.nq != self.nv or self.nv != self.nb + self.n:
            raise ModelError(f"{path}: expected nq = nv = {self.nb} + {self.n}, pinocchio built "
                             f"nq = {self.model.nq}, nv = {self.model.nv}")
        pin_arm = [self.model.names[j] for j in range(1, self.model.njoints)][-self.n:]
        if pin_arm != self.arm_joint_names:
            raise ModelError(f"{path}: the base joints must come first and the arm joints after them, "
                             f"in chain order (pinocchio order: {pin_arm})")

        self.lower_limits = np.array(lower)
        self.upper_limits = np.array(upper)
        self.effort_limits = np.array(effort)
        self.elbow_index = self.arm_joint_names.index(self.elbow_joint_name)
        self.ee_frame_id = self.model.getFrameId(self.ee_frame_name)
        self.base_frame_id = self.model.getFrameId(self.base_body_name)
        self.gravity = np.array(self.model.gravity.linear)

        base_joint_ids = [j for j in range(1, self.model.njoints) if self.model.idx_vs[j] < self.nb]
        self.m_b = float(sum(self.model.inertias[j].mass for j in base_joint_ids))
        self.m_r = float(sum(self.model.inertias[j].mass for j in range(1, self.model.njoints)
                             if j not in base_joint_ids))
        self.m = self.m_b + self.m_r
        if self.m_b <= 0 or self.m_r <= 0:
            raise ModelError(f"{path}: base mass {self.m_b} kg and arm mass {self.m_r} kg must be positive")
        self.base_axes = self._base_axes()

    def _base_axes(self) -> np.ndarray:
        data = self.model.createData()
        q = pin.neutral(self.model)
        jac = pin.computeFrameJacobian(self.model, data, q, self.base_frame_id,
                                       pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        axes = jac[:3, : self.nb]
        if np.abs(jac[3:, : self.nb]).max() > 1e-12 or not np.allclose(axes.T @ axes, np.eye(self.nb)):
            raise ModelError(f"{self.path}: base joints must be orthonormal translations")
        if np.abs(jac[:, self.nb:]).max() > 1e-12:
            raise ModelError(f"{self.path}: the base body {self.base_body_name!r} must not move with the arm")
        return np.ascontiguousarray(axes)

    def create_data(self) -> pin.Data:
        """A fresh pinocchio Data for this model (one per thread or per user)."""
        return self.model.createData()

    def full_q(self, b: np.ndarray, q_m: np.ndarray) -> np.ndarray:
        """q = col(b, q_m)."""
        return np.concatenate([np.asarray(b, dtype=float).ravel(), np.asarray(q_m, dtype=float).ravel()])

    def split(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(b, q_m) from q = col(b, q_m), as views."""
        return q[: self.nb], q[self.nb:]

    def weight_on_base(self) -> np.ndarray:
        """Gravity force m g on the base coordinates (nb,), in N: what the spring must carry."""
        return self.base_axes.T @ (self.m * self.gravity)

    def __repr__(self) -> str:
        return (f"RobotModel({self.path.name}: nb={self.nb}, n={self.n}, m_b={self.m_b:.3f} kg, "
                f"m_r={self.m_r:.3f} kg)")
