# SPDX-License-Identifier: BSD-3-Clause
"""The MuJoCo plant: arm on a translationally flexible base, stepped at the torque-loop rate.

This is the simulated robot behind both transports (the offline experiment calls it
directly, the ROS simulation bridge wraps it). It loads an MJCF model, applies the base
spring -grad psi(b) of a stiffness model as a generalised force on the base slide joints,
holds the last joint torque between control periods (zero-order hold), clamps it to the
model's torque limits and plays scenario events: a base held at a deflection and released
(the rope of the paper's Section VI), and forces on the end-effector site from a time on
(Eq. (26) of Section V). It knows nothing of control laws. Every rigid-body quantity
(mass matrix, bias forces, Jacobians, momentum) comes from MuJoCo.

Physics step layout (per physics substep of length ``control_dt_s / substeps``): the
applied generalised forces are written from the current state, whose positions and
velocities ``mj_step1`` has computed (held torque, spring, end-effector forces, and the
holding force of the rope while held), then ``mj_step2`` (accelerations, constraints,
``implicitfast`` integration), then ``mj_step1`` of the new state, so that everything read
between steps (positions, velocities and what depends on them) is current; ``qacc`` is the
last substep's. Code that writes ``data.qpos`` / ``data.qvel`` itself calls ``mj_forward``
before the next step (``reset`` does). The arm torques enter through ``qfrc_applied``; the model's
motor actuators stay at ``ctrl = 0``.

Guide friction is MuJoCo's: joint ``damping`` (viscous, integrated implicitly) and
``frictionloss`` (Coulomb / stiction). frictionloss is a soft constraint: under a force below
it a joint still creeps slowly (about 9 mm/s under 170 N with the default solref 0.02 s), so
"stuck" means nearly, not exactly, still; a smaller ``solreffriction`` in the MJCF stiffens it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from flexbase_control.core.model import META_BASE_BODY, META_EE_SITE
from flexbase_control.core.stiffness import Stiffness, stiffness_from_config
from flexbase_control.paths import resolve_model
from sim_bridge.checks import finite_number

#: the torque interface of the paper runs at 3 kHz; physics may be finer, never coarser.
MAX_PHYSICS_DT_S = 1.0 / 3000.0
#: time comparisons (release instant, force start) tolerate this much floating-point noise.
_TIME_EPS_S = 1e-9
#: stiffness of the spring of Eq. (26), whose frequency sqrt(k/m) the disturbance excites.
PAPER_DISTURBANCE_STIFFNESS_N_PER_M = 2260.0



def _index(addresses: list[int]) -> slice | np.ndarray:
    """Index of MuJoCo addresses: a slice (a view, and cheaper) when they are consecutive, else an array."""
    if addresses and list(addresses) == list(range(addresses[0], addresses[0] + len(addresses))):
        return slice(int(addresses[0]), int(addresses[0]) + len(addresses))
    return np.array(addresses, dtype=int)

class PlantError(ValueError):
    """A plant that cannot be built or a command it cannot take, with the reason in the message."""


def _finite_float(value: Any, name: str) -> float:
    return finite_number(value, name, PlantError)


def _vector(value: Any, size: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise PlantError(f"{name}: expected {size} numbers, got {value!r}") from None
    if arr.shape != (size,):
        raise PlantError(f"{name}: expected {size} values, got {arr.size}")
    if not np.isfinite(arr).all():
        raise PlantError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class EEForce:
    """A force on the end-effector site from ``start_s`` on (a scenario event).

    f(t) = amplitude_n * sin(omega_rad_s * (t - phase_ref_s) + phase_rad) * direction
    for start_s < t < end_s, zero otherwise. ``direction`` is normalised on construction.
    ``frame="world"`` takes ``direction`` in the world frame; ``frame="ee"`` in the frame
    of the end-effector site, so the force turns with the end-effector. The force acts at
    the site's origin (no moment about it).
    """

    start_s: float
    amplitude_n: float
    omega_rad_s: float
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    phase_ref_s: float = 0.0
    phase_rad: float = 0.0
    end_s: float = math.inf
    frame: str = "world"
    _unit: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("start_s", "amplitude_n", "omega_rad_s", "phase_ref_s", "phase_rad"):
            object.__setattr__(self, name, _finite_float(getattr(self, name), f"EEForce.{name}"))
        end_s = math.inf if self.end_s == math.inf else _finite_float(self.end_s, "EEForce.end_s")
        object.__setattr__(self, "end_s", end_s)
        if not self.end_s > self.start_s:
            raise PlantError(f"EEForce.end_s: must be after start_s = {self.start_s}, got {self.end_s}")
        direction = _vector(self.direction, 3, "EEForce.direction")
        norm = float(np.linalg.norm(direction))
        if norm < 1e-12:
            raise PlantError("EEForce.direction: must not be the zero vector")
        unit = direction / norm
        unit.setflags(write=False)
        object.__setattr__(self, "direction", tuple(float(x) for x in unit))
        object.__setattr__(self, "_unit", unit)
        if self.frame not in ("world", "ee"):
            raise PlantError(f"EEForce.frame: expected 'world' or 'ee', got {self.frame!r}")

    @classmethod
    def paper_disturbance(cls, total_mass_kg: float, *, start_s: float = 5.0, amplitude_n: float = 10.0,
                          stiffness_n_per_m: float = PAPER_DISTURBANCE_STIFFNESS_N_PER_M,
                          direction: Sequence[float] = (0.0, 0.0, 1.0), frame: str = "world") -> EEForce:
        """Eq. (26): d_z(t) = 10 N sin(sqrt(2260 / m) t) for t > 5 s, t measured from 0 (no phase shift)."""
        mass = _finite_float(total_mass_kg, "total_mass_kg")
        stiffness = _finite_float(stiffness_n_per_m, "stiffness_n_per_m")
        if mass <= 0 or stiffness <= 0:
            raise PlantError(f"paper_disturbance: total_mass_kg ({mass}) and stiffness_n_per_m "
                             f"({stiffness}) must be positive")
        return cls(start_s=start_s, amplitude_n=amplitude_n, omega_rad_s=math.sqrt(stiffness / mass),
                   direction=tuple(direction), frame=frame)

    @classmethod
    def constant(cls, start_s: float, force_n: Sequence[float], *, end_s: float = math.inf,
                 frame: str = "world") -> EEForce:
        """A constant force vector ``force_n`` (N) from ``start_s`` to ``end_s``."""
        vec = _vector(force_n, 3, "force_n")
        magnitude = float(np.linalg.norm(vec))
        if magnitude == 0.0:
            raise PlantError("force_n: a constant force must not be zero")
        return cls(start_s=start_s, amplitude_n=magnitude, omega_rad_s=0.0, direction=tuple(vec / magnitude),
                   phase_rad=math.pi / 2, end_s=end_s, frame=frame)

    def is_active(self, t_s: float) -> bool:
        """Whether the force acts at time ``t_s`` (start_s < t < end_s)."""
        return self.start_s + _TIME_EPS_S < t_s < self.end_s

    def magnitude_at(self, t_s: float) -> float:
        """Signed amplitude of the force along ``direction`` at ``t_s``, N."""
        if not self.is_active(t_s):
            return 0.0
        return self.amplitude_n * math.sin(self.omega_rad_s * (t_s - self.phase_ref_s) + self.phase_rad)

    def vector_at(self, t_s: float, ee_rotation: np.ndarray | None = None) -> np.ndarray:
        """Force vector (3,) in the world frame at ``t_s``; ``ee_rotation`` is needed for frame='ee'."""
        unit = self._unit
        if self.frame == "ee":
            if ee_rotation is None:
                raise PlantError("EEForce.vector_at: a force in the 'ee' frame needs the end-effector rotation")
            unit = np.asarray(ee_rotation, dtype=float).reshape(3, 3) @ unit
        return self.magnitude_at(t_s) * unit


def _text_metadata(model: mujoco.MjModel) -> dict[str, str]:
    """The model's <custom><text> entries, read with MuJoCo (name -> data)."""
    meta = {}
    for i in range(model.ntext):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_TEXT, i)
        adr, size = int(model.text_adr[i]), int(model.text_size[i])
        meta[name] = model.text_data[adr: adr + size].split(b"\x00", 1)[0].decode()
    return meta


class Plant:
    """MuJoCo simulation of the flexible-base manipulator with a torque interface (see module doc).

    Public attributes: ``nb`` base coordinates, ``n`` arm joints, ``nv``, ``arm_joint_names``,
    ``base_joint_names``, ``effort_limits`` (n,), ``base_axes`` S (3, nb), ``total_mass``,
    ``gravity`` (3,), ``b_rest`` (nb,) where the spring carries the weight, ``control_dt_s``,
    ``substeps``, ``physics_dt_s``, ``stiffness``, ``model_file``, and ``model`` / ``data``
    (the MuJoCo objects, for tests and viewers).
    """

    def __init__(self, model_file: str | Path, stiffness: Stiffness | Mapping[str, Any], *,
                 control_dt_s: float = 1.0 / 3000.0, substeps: int = 1,
                 guide_viscous_ns_per_m: float | None = None, guide_stiction_n: float | None = None,
                 base_mass_scale: float = 1.0, arm_mass_scale: float = 1.0):
        """Load ``model_file`` (a path or a shipped model name) and attach the spring ``stiffness``.

        ``stiffness`` is a Stiffness or its YAML mapping (flexbase_control.core.stiffness). The physics
        timestep is ``control_dt_s / substeps`` and must be 1/3000 s or finer. The two guide
        parameters, when given, replace the MJCF ``damping`` (viscous, N s/m) and ``frictionloss``
        (stiction / Coulomb, N) of every base joint. ``base_mass_scale`` and ``arm_mass_scale``
        multiply the mass and the inertia of the base body and of every body it carries (the arm):
        a model error that the controller, which reads the model file, does not know.
        """
        try:
            self.model_file = resolve_model(model_file)
            if self.model_file.suffix == ".urdf":  # MuJoCo would load it, without the metadata and the actuators
                raise PlantError(f"model_file: {self.model_file.name} is a URDF; the simulation needs the MJCF "
                                 "model (the controller and the estimator take either)")
            self.model = mujoco.MjModel.from_xml_path(str(self.model_file))
        except FileNotFoundError as exc:
            raise PlantError(f"model_file: {exc}") from None
        except ValueError as exc:  # MuJoCo reports XML and compile errors as ValueError
            raise PlantError(f"model_file: MuJoCo cannot load {model_file}: {exc}") from None
        self.data = mujoco.MjData(self.model)
        self._read_layout()
        self._set_timing(control_dt_s, substeps)
        self._set_guide(guide_viscous_ns_per_m, guide_stiction_n)
        self._scale_masses(base_mass_scale, arm_mass_scale)

        if isinstance(stiffness, Mapping):
            stiffness = stiffness_from_config(stiffness, self.nb)
        if not isinstance(stiffness, Stiffness):
            raise PlantError(f"stiffness: expected a Stiffness or its mapping, got {type(stiffness).__name__}")
        if stiffness.nb != self.nb:
            raise PlantError(f"stiffness: the spring has {stiffness.nb} coordinates, the model's base "
                             f"has {self.nb} ({self.base_joint_names})")
        self.stiffness = stiffness
        self.gravity = np.array(self.model.opt.gravity, dtype=float)
        self.total_mass = float(self.model.body_subtreemass[0])
        self.b_rest = self.stiffness.rest_point(self.base_axes.T @ (self.total_mass * self.gravity))

        self._ee_forces: list[EEForce] = []
        self._release_at_s: float | None = None
        self._mass_matrix = np.zeros((self.nv, self.nv))
        self._qfrc_ee = np.zeros(self.nv)
        self._jac_buffer = np.zeros((3, self.nv))
        self.reset(self.data.qpos[self._arm_qpos].copy())

    # ----- construction ---------------------------------------------------------------------

    def _read_layout(self) -> None:
        model = self.model
        meta = _text_metadata(model)
        for key in (META_BASE_BODY, META_EE_SITE):
            if not meta.get(key):
                raise PlantError(f"model_file: {self.model_file} lacks the <custom><text name={key!r}> entry")
        self.base_body_name = meta[META_BASE_BODY]
        self.ee_site_name = meta[META_EE_SITE]
        self._base_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.base_body_name)
        if self._base_body < 0:
            raise PlantError(f"model_file: base body {self.base_body_name!r} not found")
        self._ee_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, self.ee_site_name)
        if self._ee_site < 0:
            raise PlantError(f"model_file: end-effector site {self.ee_site_name!r} not found")

        base_joints, arm_joints = [], []
        for j in range(model.njnt):
            (base_joints if model.jnt_bodyid[j] == self._base_body else arm_joints).append(j)
        slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
        if not 1 <= len(base_joints) <= 3 or any(model.jnt_type[j] != slide for j in base_joints):
            raise PlantError(f"model_file: base body {self.base_body_name!r} needs 1 to 3 slide joints")
        if not arm_joints or any(model.jnt_type[j] != hinge for j in arm_joints):
            raise PlantError("model_file: every joint outside the base body must be a hinge (the arm)")
        name = lambda j: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)  # noqa: E731
        self.base_joint_names = [name(j) for j in base_joints]
        self.arm_joint_names = [name(j) for j in arm_joints]
        self.nb, self.n, self.nv = len(base_joints), len(arm_joints), model.nv
        if self.nv != self.nb + self.n:
            raise PlantError(f"model_file: expected {self.nb + self.n} degrees of freedom, MuJoCo has {self.nv}")
        self._base_qpos = _index([model.jnt_qposadr[j] for j in base_joints])
        self._base_dof = _index([model.jnt_dofadr[j] for j in base_joints])
        self._arm_qpos = _index([model.jnt_qposadr[j] for j in arm_joints])
        self._arm_dof = _index([model.jnt_dofadr[j] for j in arm_joints])

        limits = []
        for j in arm_joints:
            low, high = model.jnt_actfrcrange[j]
            if not model.jnt_actfrclimited[j] or not (low < 0 < high and np.isclose(-low, high)):
                raise PlantError(f"model_file: arm joint {name(j)!r} needs a symmetric actuatorfrcrange "
                                 "(its torque limit)")
            limits.append(high)
        self.effort_limits = np.array(limits, dtype=float)
        self._lower_effort = -self.effort_limits
        self._lower = np.where(model.jnt_limited[arm_joints], model.jnt_range[arm_joints, 0], -np.inf)
        self._upper = np.where(model.jnt_limited[arm_joints], model.jnt_range[arm_joints, 1], np.inf)
        # ctrl stays 0, so an actuator acts by itself only through a bias term: refuse those.
        biased = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu)
                  if model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE]
        if biased:
            raise PlantError(f"model_file: actuators with a bias (position/velocity servos) {biased} would "
                             "act on their own; the plant takes joint torques only")

        scratch = mujoco.MjData(model)
        scratch.qpos[self._base_qpos] = 0.0
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        jacp, jacr = np.zeros((3, self.nv)), np.zeros((3, self.nv))
        mujoco.mj_jacBody(model, scratch, jacp, jacr, self._base_body)
        axes = jacp[:, self._base_dof]
        if (np.abs(jacr[:, self._base_dof]).max() > 1e-12 or np.abs(jacp[:, self._arm_dof]).max() > 1e-12
                or np.abs(jacr[:, self._arm_dof]).max() > 1e-12 or not np.allclose(axes.T @ axes, np.eye(self.nb))):
            raise PlantError("model_file: the base joints must be orthonormal translations of the base body, "
                             "which must not move with the arm")
        self.base_axes = np.ascontiguousarray(axes)
        self.marker_origin = scratch.xpos[self._base_body].copy()

    def _set_timing(self, control_dt_s: float, substeps: int) -> None:
        control_dt_s = _finite_float(control_dt_s, "control_dt_s")
        if control_dt_s <= 0:
            raise PlantError(f"control_dt_s: must be positive, got {control_dt_s}")
        if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer) or substeps < 1:
            raise PlantError(f"substeps: expected an integer >= 1, got {substeps!r}")
        physics_dt = control_dt_s / int(substeps)
        if physics_dt > MAX_PHYSICS_DT_S * (1 + 1e-9):
            raise PlantError(f"control_dt_s / substeps = {physics_dt:.6g} s: the physics must step at 3 kHz "
                             f"or faster (at most {MAX_PHYSICS_DT_S:.6g} s); raise substeps")
        self.control_dt_s = control_dt_s
        self.substeps = int(substeps)
        self.physics_dt_s = physics_dt
        self.model.opt.timestep = physics_dt

    def _set_guide(self, viscous: float | None, stiction: float | None) -> None:
        for value, name, target in ((viscous, "guide_viscous_ns_per_m", self.model.dof_damping),
                                    (stiction, "guide_stiction_n", self.model.dof_frictionloss)):
            if value is None:
                continue
            number = _finite_float(value, name)
            if number < 0:
                raise PlantError(f"{name}: must be >= 0, got {number}")
            target[self._base_dof] = number

    def _scale_masses(self, base_scale: float, arm_scale: float) -> None:
        model = self.model
        for value, name in ((base_scale, "base_mass_scale"), (arm_scale, "arm_mass_scale")):
            if _finite_float(value, name) <= 0:
                raise PlantError(f"{name}: must be > 0, got {value}")
        if base_scale == 1.0 and arm_scale == 1.0:
            return
        for body in range(1, model.nbody):
            ancestor = body
            while ancestor not in (0, self._base_body):
                ancestor = int(model.body_parentid[ancestor])
            if ancestor == 0:
                continue  # fixed to the world (a rail, a stand): its mass moves nothing
            scale = float(base_scale if body == self._base_body else arm_scale)
            model.body_mass[body] *= scale
            model.body_inertia[body] *= scale
        mujoco.mj_setConst(model, self.data)  # the subtree masses and the other derived constants

    # ----- scenario and commands ------------------------------------------------------------

    def reset(self, q_m: Sequence[float], *, b: Sequence[float] | None = None,
              dq_m: Sequence[float] | None = None, db: Sequence[float] | None = None,
              hold_base: bool = False, time_s: float = 0.0) -> None:
        """Start a run at (b, q_m, db, dq_m) and ``time_s``; the torque goes back to zero.

        ``b`` defaults to ``b_rest``, the velocities to zero. With ``hold_base`` the base stays at
        ``b`` with zero velocity (the rope) until release_base() or a scheduled release; while held
        the arm moves as on a fixed base. End-effector forces and a scheduled release are kept
        (they are the scenario); clear_events() removes them.
        """
        q_m = _vector(q_m, self.n, "q_m")
        outside = (q_m < self._lower) | (q_m > self._upper)
        if outside.any():
            bad = [self.arm_joint_names[i] for i in np.flatnonzero(outside)]
            raise PlantError(f"q_m: joints {bad} are outside their range")
        b = self.b_rest.copy() if b is None else _vector(b, self.nb, "b")
        dq_m = np.zeros(self.n) if dq_m is None else _vector(dq_m, self.n, "dq_m")
        db = np.zeros(self.nb) if db is None else _vector(db, self.nb, "db")
        time_s = _finite_float(time_s, "time_s")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._base_qpos] = b
        self.data.qpos[self._arm_qpos] = q_m
        self.data.qvel[self._base_dof] = 0.0 if hold_base else db
        self.data.qvel[self._arm_dof] = dq_m
        self.data.time = time_s
        self._time0_s = time_s
        self._steps = 0
        self._torque = np.zeros(self.n)
        self._hold_b = b.copy() if hold_base else None
        self.released_at_s: float | None = None
        mujoco.mj_forward(self.model, self.data)

    def release_base(self) -> None:
        """Let the held base go now (cut the rope); no effect on a free base."""
        if self._hold_b is not None:
            self._hold_b = None
            self.released_at_s = self.time_s

    def schedule_release(self, at_s: float) -> None:
        """Let the held base go at the first physics step starting at or after ``at_s``."""
        self._release_at_s = _finite_float(at_s, "at_s")

    def add_ee_force(self, force: EEForce) -> None:
        """Add a force on the end-effector site (acts from its start time on)."""
        if not isinstance(force, EEForce):
            raise PlantError(f"add_ee_force: expected an EEForce, got {type(force).__name__}")
        self._ee_forces.append(force)

    def clear_events(self) -> None:
        """Remove every end-effector force and a scheduled release."""
        self._ee_forces.clear()
        self._release_at_s = None

    def set_torque(self, tau: Sequence[float]) -> np.ndarray:
        """Command the arm joint torques (n,), N m: clamped to +-effort_limits and held until the next call.

        Returns the torque that will be applied. Non-finite or wrongly sized input raises
        PlantError and leaves the held torque unchanged.
        """
        tau = _vector(tau, self.n, "tau")
        # minimum/maximum: np.clip's result at a third of its call overhead on 7 values
        self._torque = np.minimum(np.maximum(tau, self._lower_effort), self.effort_limits)
        return self._torque.copy()

    def step(self) -> None:
        """Advance one control period: ``substeps`` physics steps under the held torque and the events."""
        model, data = self.model, self.data
        t_start = self.time_s
        for k in range(self.substeps):
            t_sub = t_start + k * self.physics_dt_s  # data.time already (set when this state was made)
            if (self._hold_b is not None and self._release_at_s is not None
                    and t_sub >= self._release_at_s - _TIME_EPS_S):
                self._hold_b = None
                self.released_at_s = t_sub
            # mj_step1 (positions and velocities of this state) ran when the state was made: by reset's
            # mj_forward or at the end of the previous substep
            qfrc = data.qfrc_applied
            qfrc[:] = self._ee_generalized_force(t_sub)
            qfrc[self._arm_dof] += self._torque
            qfrc[self._base_dof] += self.stiffness.force(data.qpos[self._base_qpos])
            if self._hold_b is not None:
                qfrc[self._base_dof] += self._holding_force()
            mujoco.mj_step2(model, data)
            if self._hold_b is not None:
                # the holding force leaves only round-off on the base; remove it
                data.qpos[self._base_qpos] = self._hold_b
                data.qvel[self._base_dof] = 0.0
            data.time = t_start + (k + 1) * self.physics_dt_s
            # the new state's positions and velocities: what the readers between steps (marker, end-effector,
            # momentum, bias forces) and the next substep's forces use. Computed once per state, not once
            # more by an mj_forward; only the accelerations (qacc) are those of the previous state
            mujoco.mj_step1(model, data)
        self._steps += 1
        data.time = self.time_s

    def _holding_force(self) -> np.ndarray:
        """Base force of the rope: makes the base acceleration zero, so the arm moves as on a fixed base.

        With a = M^-1 r and r the smooth forces, a_b = 0 needs a_m = M_mm^-1 r_m and the extra
        base force f = M_bm a_m - r_b (computed after mj_step1, before the constraint solver).
        """
        data = self.data
        mujoco.mj_fullM(self.model, data, self._mass_matrix)
        forces = data.qfrc_applied + data.qfrc_passive - data.qfrc_bias
        mass_mm = self._mass_matrix[self._arm_dof][:, self._arm_dof]
        mass_bm = self._mass_matrix[self._base_dof][:, self._arm_dof]
        acc_m = np.linalg.solve(mass_mm, forces[self._arm_dof])
        return mass_bm @ acc_m - forces[self._base_dof]

    def _ee_generalized_force(self, t_s: float) -> np.ndarray:
        self._qfrc_ee[:] = 0.0
        if not self._ee_forces:
            return self._qfrc_ee
        force = self._ee_force_vector(t_s)
        if np.any(force):
            mujoco.mj_applyFT(self.model, self.data, force, np.zeros(3), self.data.site_xpos[self._ee_site],
                              int(self.model.site_bodyid[self._ee_site]), self._qfrc_ee)
        return self._qfrc_ee

    def _ee_force_vector(self, t_s: float) -> np.ndarray:
        rotation = self.data.site_xmat[self._ee_site].reshape(3, 3)
        total = np.zeros(3)
        for force in self._ee_forces:
            total += force.vector_at(t_s, rotation)
        return total

    # ----- true state (copies) --------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulation time, s (counted in control periods from the reset time)."""
        return self._time0_s + self._steps * self.control_dt_s

    @property
    def held(self) -> bool:
        """Whether the base is held (the rope is intact)."""
        return self._hold_b is not None

    @property
    def ee_forces(self) -> tuple[EEForce, ...]:
        """The end-effector force events."""
        return tuple(self._ee_forces)

    @property
    def q_m(self) -> np.ndarray:
        """Arm joint positions (n,), rad."""
        return self.data.qpos[self._arm_qpos].copy()

    @property
    def dq_m(self) -> np.ndarray:
        """Arm joint velocities (n,), rad/s."""
        return self.data.qvel[self._arm_dof].copy()

    @property
    def b(self) -> np.ndarray:
        """Base position in its slide-joint coordinates (nb,), m (0 = unstretched spring)."""
        return self.data.qpos[self._base_qpos].copy()

    @property
    def db(self) -> np.ndarray:
        """Base velocity (nb,), m/s."""
        return self.data.qvel[self._base_dof].copy()

    @property
    def applied_torque(self) -> np.ndarray:
        """The held (clamped) arm torque (n,), N m."""
        return self._torque.copy()

    @property
    def ee_force_now(self) -> np.ndarray:
        """Sum of the end-effector forces at time_s, world frame (3,), N."""
        return self._ee_force_vector(self.time_s)

    def ee_generalized_force(self) -> np.ndarray:
        """Generalised force (nv,) of the end-effector forces at time_s and the current state."""
        return self._ee_generalized_force(self.time_s).copy()

    def marker_position(self) -> np.ndarray:
        """World position (3,) of the base body origin: where the camera sees the marker."""
        return self.data.xpos[self._base_body].copy()

    def momentum(self) -> np.ndarray:
        """S^T p (nb,), N s: the total linear momentum of the system on the base coordinates (paper's p)."""
        mujoco.mj_subtreeVel(self.model, self.data)
        return self.base_axes.T @ (self.total_mass * self.data.subtree_linvel[0])

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation matrix (3, 3)) of the end-effector site in the world."""
        return (self.data.site_xpos[self._ee_site].copy(),
                self.data.site_xmat[self._ee_site].reshape(3, 3).copy())

    def base_spring_force(self) -> np.ndarray:
        """Spring force -grad psi(b) on the base coordinates (nb,), N."""
        return self.stiffness.force(self.b)

    def __repr__(self) -> str:
        return (f"Plant({self.model_file.name}: nb={self.nb}, n={self.n}, {self.stiffness!r}, "
                f"control_dt={self.control_dt_s:.6g} s x {self.substeps})")


_CONFIG_KEYS = {"model_file", "stiffness", "control_dt_s", "substeps", "guide_viscous_ns_per_m",
                "guide_stiction_n"}


def plant_from_config(cfg: Mapping[str, Any]) -> Plant:
    """Build a Plant from its YAML mapping.

    ``{model_file, stiffness: {type, ...}, control_dt_s, substeps, guide_viscous_ns_per_m,
    guide_stiction_n}``; ``model_file`` and ``stiffness`` are required, the rest default as in
    Plant (a missing or null guide parameter keeps the model file's value).
    """
    if not isinstance(cfg, Mapping):
        raise PlantError(f"plant config: expected a mapping, got {type(cfg).__name__}")
    unknown = sorted(set(cfg) - _CONFIG_KEYS)
    if unknown:
        raise PlantError(f"plant config: unknown keys {unknown} (known: {sorted(_CONFIG_KEYS)})")
    missing = [key for key in ("model_file", "stiffness") if cfg.get(key) is None]
    if missing:
        raise PlantError(f"plant config: missing {missing}")
    if not isinstance(cfg["model_file"], str | Path):
        raise PlantError(f"plant config: model_file must be a path or model name, got {cfg['model_file']!r}")
    if not isinstance(cfg["stiffness"], Mapping):
        raise PlantError(f"plant config: stiffness must be a mapping {{type, ...}}, got {cfg['stiffness']!r}")
    options: dict[str, Any] = {}
    if cfg.get("control_dt_s") is not None:
        options["control_dt_s"] = cfg["control_dt_s"]
    if cfg.get("substeps") is not None:
        options["substeps"] = cfg["substeps"]
    return Plant(cfg["model_file"], cfg["stiffness"], guide_viscous_ns_per_m=cfg.get("guide_viscous_ns_per_m"),
                 guide_stiction_n=cfg.get("guide_stiction_n"), **options)
