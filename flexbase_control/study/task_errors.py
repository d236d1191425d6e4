# SPDX-License-Identifier: BSD-3-Clause
"""The end-effector task error of a run, in the base frame and the inertial frame, with pinocchio.

The definitions are those of flexbase_control.study.analysis (its module docstring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from flexbase_control.core.model import RobotModel
from flexbase_control.study.signals import AnalysisError, rms

# ---------------------------------------------------------------------------------------------
# task errors

#: columns of the task error arrays: position (m), quaternion error vector part, elbow (rad).
TASK_COORDINATES = ("x_m", "y_m", "z_m", "alpha", "beta", "gamma", "elbow_rad")


@dataclass
class TaskErrors:
    """Task-space errors at the joint-state stamps ``t_s``; ``*_frame`` columns are TASK_COORDINATES.

    ``base_frame``: end-effector pose relative to the base (the task x_t of the paper);
    ``inertial_frame``: world pose against the desired world pose with the base at b_rest
    (what the paper's Fig. 6 shows). See the module docstring for the definitions.
    """

    t_s: np.ndarray
    base_frame: np.ndarray
    inertial_frame: np.ndarray
    position_norm_base_m: np.ndarray
    position_norm_inertial_m: np.ndarray
    orientation_angle_rad: np.ndarray


def task_errors(robot: RobotModel, t_s: np.ndarray, q_m: np.ndarray, b: np.ndarray,
                q_desired: np.ndarray, b_rest: np.ndarray) -> TaskErrors:
    """Task errors of the arm configurations q_m (k, n) with the base at b (k, nb)."""
    q_m, b = np.atleast_2d(np.asarray(q_m, dtype=float)), np.atleast_2d(np.asarray(b, dtype=float))
    q_desired, b_rest = np.asarray(q_desired, dtype=float), np.asarray(b_rest, dtype=float)
    if q_m.shape[1] != robot.n or q_desired.shape != (robot.n,):
        raise AnalysisError(f"q_desired_rad / joint positions: expected {robot.n} arm joints, got "
                            f"{q_desired.shape} and {q_m.shape}")
    if b.shape != (q_m.shape[0], robot.nb) or b_rest.shape != (robot.nb,):
        raise AnalysisError(f"b_rest_m / base positions: expected {robot.nb} base coordinates, got "
                            f"{b_rest.shape} and {b.shape}")
    model, data = robot.model, robot.create_data()

    def placements(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pin.forwardKinematics(model, data, q)
        ee = pin.updateFramePlacement(model, data, robot.ee_frame_id)
        base = pin.updateFramePlacement(model, data, robot.base_frame_id)
        return ee.translation.copy(), ee.rotation.copy(), base.translation.copy(), base.rotation.copy()

    p_d, rot_d, base_d, rot_base = placements(robot.full_q(b_rest, q_desired))
    k = q_m.shape[0]
    p_ee, rot_ee, p_base = np.empty((k, 3)), np.empty((k, 3, 3)), np.empty((k, 3))
    for i in range(k):
        p_ee[i], rot_ee[i], p_base[i], _ = placements(robot.full_q(b[i], q_m[i]))

    error_world = p_ee - p_d
    error_base = ((p_ee - p_base) - (p_d - base_d)) @ rot_base  # rows: R_base^T (.)
    rotation_error = Rotation.from_matrix(rot_ee @ rot_d.T)     # R R_d^T, world axes
    quat = rotation_error.as_quat(canonical=True)               # x, y, z, w with w >= 0
    vector_world = quat[:, :3]
    vector_base = vector_world @ rot_base
    elbow = q_m[:, robot.elbow_index] - q_desired[robot.elbow_index]
    return TaskErrors(
        t_s=np.asarray(t_s, dtype=float),
        base_frame=np.column_stack([error_base, vector_base, elbow]),
        inertial_frame=np.column_stack([error_world, vector_world, elbow]),
        position_norm_base_m=np.linalg.norm(error_base, axis=1),
        position_norm_inertial_m=np.linalg.norm(error_world, axis=1),
        orientation_angle_rad=rotation_error.magnitude(),
    )


def coordinate_stats(errors: np.ndarray) -> dict[str, dict[str, float | None]]:
    """RMS, mean and max |.| of each column of a task error array, by coordinate name."""
    if errors.shape[0] == 0:
        return {name: {"rms": None, "mean": None, "max_abs": None} for name in TASK_COORDINATES}
    return {name: {"rms": rms(errors[:, j]), "mean": float(np.mean(errors[:, j])),
                   "max_abs": float(np.max(np.abs(errors[:, j])))}
            for j, name in enumerate(TASK_COORDINATES)}
