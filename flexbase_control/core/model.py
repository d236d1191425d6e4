# SPDX-License-Identifier: BSD-3-Clause
"""Robot description for the controller: an MJCF or URDF model loaded into pinocchio with q = col(b, q_m).

The MJCF file the simulator's MuJoCo loads, or the URDF a ROS robot is described by (a file,
or the ``robot_description`` text robot_state_publisher is given), is read here for the
controller and the estimator. The model must describe what the laws need: a translational
base of prismatic (slide) joints from the world, then a chain of revolute (hinge) arm joints
with limits and torque limits, an end-effector frame and a named elbow joint; it is refused
otherwise, naming what is wrong.

Which joints are the base's and the arm's, the end-effector frame and the elbow joint come
from the MJCF's ``<custom><text>`` metadata, or from the parameters that name them
(:data:`PARAM_BASE_JOINTS` ...), which override the metadata and are what a URDF, which has
none, is read with; unnamed, a URDF's base is its prismatic joints from the world, its arm
every other joint, and its end-effector frame and elbow joint are the shipped models' ``ee``
and ``joint3``. Joints of neither the base nor the arm (a gripper's fingers) are locked at
zero. The rotor inertia (MJCF ``armature``), which URDF cannot hold, is a parameter: pinocchio
adds it to the diagonal of M as MuJoCo does, so both descriptions give the same M.
"""

from __future__ import annotations

import difflib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from flexbase_control.paths import resolve_model

#: names of the <custom><text> entries that mark the parts the laws need.
META_BASE_BODY = "flexbase_base_body"
META_EE_SITE = "flexbase_ee_site"
META_ELBOW_JOINT = "flexbase_elbow_joint"
#: the nodes' parameters that give the model and name its parts (flexbase_control/ros/schemas/*.yaml)
PARAM_MODEL_FILE = "model_file"
PARAM_DESCRIPTION = "robot_description"
PARAM_BASE_JOINTS = "robot.base_joints"
PARAM_ARM_JOINTS = "robot.arm_joints"
PARAM_EE_FRAME = "robot.ee_frame"
PARAM_ELBOW_JOINT = "robot.elbow_joint"
PARAM_ROTOR_INERTIA = "robot.rotor_inertia_kgm2"
#: what a URDF's unnamed end-effector frame and elbow joint are: the shipped models' names
URDF_DEFAULT_EE_FRAME = "ee"
URDF_DEFAULT_ELBOW_JOINT = "joint3"
_XACRO_NS = "{http://www.ros.org/wiki/xacro}"
#: pinocchio's one-degree-of-freedom joints, by kind
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}


class ModelError(ValueError):
    """A robot model that cannot be used, with the reason in the message (one line).

    ``parameter`` is the parameter the message is about when it is not the model's source
    (a ``robot.*`` name, with which the message then starts).
    """

    def __init__(self, message: str, parameter: str | None = None):
        super().__init__(message)
        self.parameter = parameter


def _did_you_mean(name: str, known: Sequence[str]) -> str:
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _parse_xml(text: str | None, path: Path | None, where: str) -> ET.Element:
    try:
        root = ET.parse(path).getroot() if text is None else ET.fromstring(text)
    except ET.ParseError as exc:
        raise ModelError(f"{where}: malformed XML ({exc})") from None
    except OSError as exc:
        raise ModelError(f"{where}: cannot be read ({exc.strerror})") from None
    if root.tag not in ("mujoco", "robot"):
        expected = "<robot>" if text is not None else "<mujoco> or <robot>"
        kind = "a URDF" if text is not None else "an MJCF or URDF file"
        raise ModelError(f"{where}: not {kind} (root element <{root.tag}>, expected {expected})")
    if text is not None and root.tag != "robot":
        raise ModelError(f"{where}: not a URDF (root element <{root.tag}>, expected <robot>)")
    if root.tag == "robot" and any(str(e.tag).startswith(_XACRO_NS) for e in root.iter()):
        raise ModelError(f"{where}: a xacro file: expand it first (xacro FILE > robot.urdf)")
    return root


def _floats(text: str | None, count: int, what: str, where: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        values = np.array([float(x) for x in text.split()])
    except ValueError:
        raise ModelError(f"{where}: {what} is not numeric: {text!r}") from None
    if values.size != count or not np.all(np.isfinite(values)):
        raise ModelError(f"{where}: {what} needs {count} finite numbers, got {text!r}")
    return values


@dataclass
class _Coordinate:
    """One degree of freedom of the full model: its joint's name, kind and pinocchio joint."""

    name: str
    kind: str  # "prismatic", "revolute" or the pinocchio joint's type (continuous, spherical, ...)
    joint_id: int


def _first_line(exc: Exception) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


class RobotModel:
    """The flexible-base manipulator as the controller sees it.

    Built from ``model_file`` (an MJCF or URDF path, or a shipped model's name) or from
    ``robot_description`` (URDF text), with the parts named by the other arguments where
    given (see the module docstring; :meth:`from_parameters` takes them as the nodes'
    parameters). Attributes: ``nb`` base translations (1 to 3), ``n`` arm joints, the base axes
    ``base_axes`` (3 x nb, world frame), the masses ``m_b`` (base), ``m_r`` (arm without base)
    and ``m``, the arm's joint names and limits, the end-effector frame and the index of the
    elbow joint among the arm joints; ``path`` (None for a ``robot_description``), ``source``
    (the file's name or ``robot_description``) and ``format`` (``mjcf`` or ``urdf``).
    """

    def __init__(self, model_file: str | Path | None = None, *, robot_description: str | None = None,
                 base_joints: Sequence[str] = (), arm_joints: Sequence[str] = (), ee_frame: str = "",
                 elbow_joint: str = "", rotor_inertia: Sequence[float] | None = None):
        if robot_description:
            self.path, self.source, where = None, PARAM_DESCRIPTION, PARAM_DESCRIPTION
            root = _parse_xml(robot_description, None, where)
        else:
            if model_file is None or str(model_file) == "":
                raise ModelError("no robot model: give a model file or a robot_description")
            try:
                path = resolve_model(model_file)
            except FileNotFoundError as exc:
                raise ModelError(str(exc)) from None
            self.path, self.source, where = path, path.name, str(path)
            root = _parse_xml(None, path, where)
        self.format = "mjcf" if root.tag == "mujoco" else "urdf"
        self._where = where
        base_joints = [j for j in base_joints if j]
        arm_joints = [j for j in arm_joints if j]
        if self.format == "mjcf":
            full, coords, limits, defaults = self._load_mjcf(root, base_joints, ee_frame, elbow_joint)
        else:
            full, coords, limits, defaults = self._load_urdf(robot_description, base_joints)
        base_names = base_joints or defaults["base"]
        self.ee_frame_name = ee_frame or defaults["ee"]
        self.elbow_joint_name = elbow_joint or defaults["elbow"]
        names = [c.name for c in coords]
        arm_names = arm_joints or [n for n in names if n not in base_names]
        self._check_names(base_names, arm_names, coords, bool(base_joints), bool(arm_joints))
        self.base_joint_names = list(base_names)
        self.arm_joint_names = list(arm_names)
        self.model = self._reduce(full, coords, set(base_names) | set(arm_names))

        self.nb = len(self.base_joint_names)
        self.n = len(self.arm_joint_names)
        self.nv = self.model.nv
        if self.model.nq != self.nv or self.nv != self.nb + self.n:
            raise ModelError(f"{where}: expected nq = nv = {self.nb} + {self.n}, pinocchio built "
                             f"nq = {self.model.nq}, nv = {self.model.nv}")
        lower, upper, effort = limits(self)
        self.lower_limits = np.array(lower, dtype=float)
        self.upper_limits = np.array(upper, dtype=float)
        self.effort_limits = np.array(effort, dtype=float)
        self._set_rotor_inertia(rotor_inertia)
        if self.elbow_joint_name not in self.arm_joint_names:
            param = PARAM_ELBOW_JOINT if elbow_joint or self.format == "urdf" else None
            hint = _did_you_mean(self.elbow_joint_name, self.arm_joint_names) if param else ""
            raise self._error(f"elbow joint {self.elbow_joint_name!r} is not an arm joint{hint}", param)
        self.elbow_index = self.arm_joint_names.index(self.elbow_joint_name)
        self._find_frames(defaults.get("base_body"), bool(ee_frame) or self.format == "urdf")
        self.gravity = np.array(self.model.gravity.linear)

        base_joint_ids = [j for j in range(1, self.model.njoints) if self.model.idx_vs[j] < self.nb]
        self.m_b = float(sum(self.model.inertias[j].mass for j in base_joint_ids))
        self.m_r = float(sum(self.model.inertias[j].mass for j in range(1, self.model.njoints)
                             if j not in base_joint_ids))
        self.m = self.m_b + self.m_r
        if self.m_b <= 0 or self.m_r <= 0:
            raise ModelError(f"{where}: base mass {self.m_b} kg and arm mass {self.m_r} kg must be positive")
        self.base_axes = self._base_axes()

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> RobotModel:
        """The model a node's parameters give (``model_file``, ``robot_description``, ``robot.*``).

        A non-empty ``robot_description`` is the model and ``model_file`` is not read. The
        error's message starts with the parameter it is about.
        """
        description = values.get(PARAM_DESCRIPTION) or ""
        rotor = values.get(PARAM_ROTOR_INERTIA)
        try:
            return cls(None if description else values.get(PARAM_MODEL_FILE), robot_description=description or None,
                       base_joints=list(values.get(PARAM_BASE_JOINTS) or ()),
                       arm_joints=list(values.get(PARAM_ARM_JOINTS) or ()),
                       ee_frame=values.get(PARAM_EE_FRAME) or "", elbow_joint=values.get(PARAM_ELBOW_JOINT) or "",
                       rotor_inertia=None if rotor is None or len(rotor) == 0 else list(rotor))
        except ModelError as exc:
            if exc.parameter or description:  # the message starts with its parameter already
                raise
            raise ModelError(f"{PARAM_MODEL_FILE}: {exc}") from None

    # ----- the two formats -----

    def _load_mjcf(self, root: ET.Element, base_joints: list[str], ee_frame: str, elbow_joint: str):
        """pinocchio's model of an MJCF file, its coordinates, a limits reader and the metadata's names."""
        where = self._where
        meta = {t.get("name"): t.get("data", "") for t in root.iter("text")}
        needed = [(META_BASE_BODY, base_joints, PARAM_BASE_JOINTS), (META_EE_SITE, ee_frame, PARAM_EE_FRAME),
                  (META_ELBOW_JOINT, elbow_joint, PARAM_ELBOW_JOINT)]
        missing = [f"{key} (or {param})" for key, given, param in needed if not given and not meta.get(key)]
        if missing:
            raise ModelError(f"{where}: missing <custom><text name=...> entries: {', '.join(missing)}")
        worldbody = root.find("worldbody")
        # the bodies' joints only: <default> and <equality> have <joint> elements too
        joints = [] if worldbody is None else list(worldbody.iter("joint"))
        if any(j.get("name") is None for j in joints):
            raise ModelError(f"{where}: every joint needs a name")
        defaults: dict[str, Any] = {"ee": meta.get(META_EE_SITE, ""), "elbow": meta.get(META_ELBOW_JOINT, "")}
        if not base_joints:
            bodies = {b.get("name"): b for b in root.iter("body")}
            base = bodies.get(meta[META_BASE_BODY])
            if base is None:
                raise ModelError(f"{where}: base body {meta[META_BASE_BODY]!r} not found")
            own = base.findall("joint")
            if not 1 <= len(own) <= 3:
                raise ModelError(f"{where}: base body {meta[META_BASE_BODY]!r} needs 1 to 3 slide joints, "
                                 f"has {len(own)}")
            for joint in own:
                if joint.get("type") != "slide":
                    raise ModelError(f"{where}: base joint {joint.get('name')!r} must be type=\"slide\" "
                                     "(the base translates only)")
            defaults["base"] = [j.get("name") for j in own]
            defaults["base_body"] = meta[META_BASE_BODY]
        else:
            defaults["base"] = []
        if not ee_frame and not any(s.get("name") == defaults["ee"] for s in root.iter("site")):
            raise ModelError(f"{where}: end-effector site {defaults['ee']!r} not found")
        by_name = {j.get("name"): j for j in joints}

        def limits(robot: RobotModel):
            lower, upper, effort = [], [], []
            for name in robot.arm_joint_names:
                joint = by_name[name]
                rng = _floats(joint.get("range"), 2, f"range of joint {name!r}", where)
                frc = _floats(joint.get("actuatorfrcrange"), 2, f"actuatorfrcrange of joint {name!r}", where)
                if rng is None:
                    raise ModelError(f"{where}: arm joint {name!r} has no range (joint limits)")
                if frc is None:
                    raise ModelError(f"{where}: arm joint {name!r} has no actuatorfrcrange (torque limit)")
                if not rng[0] < rng[1]:
                    raise ModelError(f"{where}: range of joint {name!r} is empty: {rng}")
                if not (frc[0] < 0 < frc[1] and np.isclose(-frc[0], frc[1])):
                    raise ModelError(f"{where}: actuatorfrcrange of joint {name!r} must be symmetric about 0")
                lower.append(rng[0])
                upper.append(rng[1])
                effort.append(frc[1])
            return lower, upper, effort

        try:
            model = pin.buildModelFromMJCF(str(self.path))
        except Exception as exc:  # pinocchio raises bare std::exception translations
            raise ModelError(f"{where}: pinocchio cannot load it: {_first_line(exc)}") from None
        kinds = {"slide": "prismatic", "hinge": "revolute"}
        # pinocchio keeps MJCF's order (depth first, as written); a body's several joints become one composite
        owner = [j for j in range(1, model.njoints) for _ in range(model.nvs[j])]
        if len(owner) != len(joints):
            raise ModelError(f"{where}: {len(joints)} joints, but pinocchio built {len(owner)} degrees of freedom "
                             "(only hinge and slide joints are supported)")
        coords = [_Coordinate(j.get("name"), kinds.get(j.get("type", "hinge"), j.get("type", "hinge")), owner[i])
                  for i, j in enumerate(joints)]
        return model, coords, limits, defaults

    def _load_urdf(self, text: str | None, base_joints: list[str]):
        """pinocchio's model of a URDF, its coordinates, a limits reader and the default names."""
        where = self._where
        try:
            model = pin.buildModelFromXML(text if text is not None else self.path.read_text())
        except Exception as exc:  # urdfdom prints its reasons to stderr; pinocchio's exception only says it failed
            raise ModelError(f"{where}: pinocchio cannot load it as URDF ({_first_line(exc)}; urdfdom's reason "
                             "is printed before this message)") from None
        coords = []
        for j in range(1, model.njoints):
            kind = model.joints[j].shortname()
            if kind in _PRISMATIC:
                kind = "prismatic"
            elif kind in _REVOLUTE:
                kind = "revolute"
            elif kind.startswith("JointModelRUB"):
                kind = "continuous"
            else:
                kind = kind.removeprefix("JointModel").lower()
            if model.nvs[j] != 1 and kind in ("prismatic", "revolute"):
                raise ModelError(f"{where}: joint {model.names[j]!r}: unexpected {model.nvs[j]} degrees of freedom")
            coords += [_Coordinate(model.names[j], kind, j)] * max(1, model.nvs[j])
        defaults: dict[str, Any] = {"ee": URDF_DEFAULT_EE_FRAME, "elbow": URDF_DEFAULT_ELBOW_JOINT}
        # the base: the prismatic joints the chain starts with, from the world
        base = []
        for coord in coords:
            if coord.kind != "prismatic" or len(base) == 3:
                break
            base.append(coord.name)
        if not base and not base_joints:
            raise ModelError(f"{where}: no prismatic joints from the world: the base's translations must be "
                             f"prismatic joints the chain starts with (name them with {PARAM_BASE_JOINTS})",
                             PARAM_BASE_JOINTS)
        defaults["base"] = base

        def limits(robot: RobotModel):
            lower, upper, effort = [], [], []
            for name in robot.arm_joint_names:
                j = robot.model.getJointId(name)
                lo, hi = robot.model.lowerPositionLimit[robot.model.idx_qs[j]], \
                    robot.model.upperPositionLimit[robot.model.idx_qs[j]]
                tau = robot.model.effortLimit[robot.model.idx_vs[j]]
                if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                    raise ModelError(f"{where}: arm joint {name!r} has no range: <limit lower upper> "
                                     f"gives [{lo:g}, {hi:g}]")
                if not (np.isfinite(tau) and tau > 0):
                    raise ModelError(f"{where}: arm joint {name!r} has no torque limit: <limit effort> "
                                     f"gives {tau:g}")
                lower.append(lo)
                upper.append(hi)
                effort.append(tau)
            return lower, upper, effort

        return model, coords, limits, defaults

    # ----- checks common to both -----

    def _error(self, message: str, parameter: str | None) -> ModelError:
        """A ModelError about a named part: under its parameter when one named it, else under the file."""
        if parameter:
            return ModelError(f"{parameter}: {message}", parameter)
        return ModelError(f"{self._where}: {message}")

    def _check_names(self, base: Sequence[str], arm: Sequence[str], coords: Sequence[_Coordinate],
                     base_given: bool, arm_given: bool) -> None:
        """The base and arm joints exist, each once, of the right kinds, in the model's order (q = col(b, q_m))."""
        names = [c.name for c in coords]
        for group, given, param in ((base, base_given, PARAM_BASE_JOINTS), (arm, arm_given, PARAM_ARM_JOINTS)):
            for name in group:
                if name not in names:
                    raise self._error(f"no joint {name!r} in {self.source}{_did_you_mean(name, names)}",
                                      param if given else None)
            twice = sorted({name for name in group if list(group).count(name) > 1})
            if twice:
                raise self._error(f"named more than once: {', '.join(twice)}", param)
        if not 1 <= len(base) <= 3:
            raise self._error(f"the base needs 1 to 3 prismatic joints, got {list(base)}", PARAM_BASE_JOINTS)
        if not arm:
            raise self._error("no arm joints", PARAM_ARM_JOINTS if arm_given else None)
        both = sorted(set(base) & set(arm))
        if both:
            raise self._error(f"joints both of the base and of the arm: {', '.join(both)}", PARAM_ARM_JOINTS)
        kinds = {c.name: c.kind for c in coords}
        for name in base:
            if kinds[name] != "prismatic":
                raise self._error(f"base joint {name!r} is {kinds[name]}: the base translates only "
                                  "(prismatic joints)", PARAM_BASE_JOINTS if base_given else None)
        for name in arm:
            if kinds[name] != "revolute":
                hint = (" (the laws need its limits: type revolute)" if kinds[name] == "continuous" else
                        "" if arm_given else f" (name the arm's joints with {PARAM_ARM_JOINTS}; others are locked)")
                raise self._error(f"arm joint {name!r} must be revolute (a hinge), not {kinds[name]}{hint}",
                                  PARAM_ARM_JOINTS if arm_given else None)
        kept = [n for n in dict.fromkeys(names) if n in set(base) | set(arm)]
        if kept != [*base, *arm]:
            if sorted(kept[: len(base)]) != sorted(base):
                raise self._error(f"the base joints must come first, from the world, and the arm joints after "
                                  f"them (the model's order: {kept})", PARAM_BASE_JOINTS if base_given else None)
            group, param = (base, PARAM_BASE_JOINTS) if kept[: len(base)] != list(base) else (arm, PARAM_ARM_JOINTS)
            order = [n for n in kept if n in group]
            raise self._error(f"the joints must be named in the model's chain order: {order}", param)

    def _reduce(self, model: pin.Model, coords: Sequence[_Coordinate], keep: set[str]) -> pin.Model:
        """The model with every joint of neither the base nor the arm locked at zero (its neutral position)."""
        lock = sorted({c.joint_id for c in coords if c.name not in keep})
        if not lock:
            return model
        for coord in coords:  # an MJCF body's several joints are one pinocchio joint: all kept or all locked
            kept = next((c.name for c in coords if c.joint_id == coord.joint_id and c.name in keep), None)
            if coord.name not in keep and kept is not None:
                raise ModelError(f"{self._where}: joint {coord.name!r} is of neither the base nor the arm, but shares "
                                 f"its body with {kept!r}: it cannot be locked apart from it")
        return pin.buildReducedModel(model, lock, pin.neutral(model))

    def _set_rotor_inertia(self, rotor_inertia: Sequence[float] | None) -> None:
        """The arm's rotor inertia on M's diagonal: the parameter's, else the MJCF's armature; a URDF needs it."""
        if rotor_inertia is None:
            if self.format == "urdf":
                raise ModelError(f"{PARAM_ROTOR_INERTIA}: a URDF cannot hold rotor inertia (MJCF's armature): "
                                 f"give one value per arm joint in kg m^2 ({self.n} values; 0 where the drives "
                                 "have none)", PARAM_ROTOR_INERTIA)
            return
        values = np.asarray(list(rotor_inertia), dtype=float)
        if values.shape != (self.n,) or not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ModelError(f"{PARAM_ROTOR_INERTIA}: needs {self.n} finite values >= 0 (one per arm joint "
                             f"{', '.join(self.arm_joint_names)}), got {list(rotor_inertia)}", PARAM_ROTOR_INERTIA)
        armature = np.array(self.model.armature)
        armature[self.nb:] = values
        self.model.armature = armature

    def _find_frames(self, base_body: str | None, ee_by_parameter: bool) -> None:
        """The end-effector frame (it must move with the arm) and the base's frame (the base joints' body)."""
        model = self.model
        frames = [f.name for f in model.frames]
        if not model.existFrame(self.ee_frame_name):
            raise self._error(f"no frame {self.ee_frame_name!r} for the end-effector in {self.source}"
                              f"{_did_you_mean(self.ee_frame_name, frames)}", PARAM_EE_FRAME if ee_by_parameter
                              else None)
        self.ee_frame_id = model.getFrameId(self.ee_frame_name)
        if model.idx_vs[model.frames[self.ee_frame_id].parentJoint] < self.nb:
            raise self._error(f"frame {self.ee_frame_name!r} does not move with the arm",
                              PARAM_EE_FRAME if ee_by_parameter else None)
        if base_body is None:  # the first link the last base joint carries
            last = next(j for j in range(1, model.njoints)
                        if model.idx_vs[j] <= self.nb - 1 < model.idx_vs[j] + model.nvs[j])
            base_body = next((f.name for f in model.frames
                              if f.parentJoint == last and f.type == pin.FrameType.BODY), None)
            if base_body is None:
                raise ModelError(f"{self._where}: no link on the last base joint")
        self.base_body_name = base_body
        self.base_frame_id = model.getFrameId(base_body)

    def _base_axes(self) -> np.ndarray:
        data = self.model.createData()
        q = pin.neutral(self.model)
        jac = pin.computeFrameJacobian(self.model, data, q, self.base_frame_id,
                                       pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        axes = jac[:3, : self.nb]
        if np.abs(jac[3:, : self.nb]).max() > 1e-12 or not np.allclose(axes.T @ axes, np.eye(self.nb)):
            raise ModelError(f"{self._where}: base joints must be orthonormal translations")
        if np.abs(jac[:, self.nb:]).max() > 1e-12:
            raise ModelError(f"{self._where}: the base body {self.base_body_name!r} must not move with the arm")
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
        return (f"RobotModel({self.source}: nb={self.nb}, n={self.n}, m_b={self.m_b:.3f} kg, "
                f"m_r={self.m_r:.3f} kg)")
