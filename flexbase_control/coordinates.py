"""The paper's change of coordinates (7), (27)-(29): T(q) = [J_p; J_r; N], its inverse, Lambda, Gamma.

With q = col(b, q_m) (nb base translations along the axes S, then n arm joints) the new
velocities are xi = col(p, r_dot, v) = T(q) q_dot, where p = S^T (total linear momentum),
r = S^T (arm CoM relative to the base origin) and v = N q_dot the null-space velocity.
In these coordinates the inertia is block diagonal, T^-T M T^-1 = blockdiag(I/m, Lambda_r,
Lambda_v), and the dynamics read (8a): p_dot = F, Lambda_r r_ddot = -Gamma_r xi + f,
Lambda_v v_dot = -Gamma_v xi + u.  The torque map (17)/(29) turns (F, f, u) into joint
torques.  Every rigid-body term comes from pinocchio; this module only combines them.

For a 1-DoF base (the linear guide) the same construction holds with nb = 1: p and r are
the components along the guide and the null space has n - 1 dimensions.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dgesv as _dgesv

from flexbase_control.model import RobotModel

_LOCAL = pin.ReferenceFrame.LOCAL


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b through LAPACK directly (numpy's solve costs several microseconds of checks per call)."""
    _, _, x, info = _dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError("singular matrix in the coordinate transformation "
                                    "(J_r,m lost rank: Assumption 1 of the paper violated)")
    return x


class Coordinates:
    """Per-cycle rigid-body terms of one robot and the transformation T(q), computed once per cycle.

    Call :meth:`update` with the full q, q_dot each cycle; ``with_transform=False`` stops
    after the terms the impedance laws need (M, g, the end-effector placement and Jacobian).
    The null-space basis Z is kept continuous between calls: each cycle the previous basis is
    projected onto the new null space of J_r,m and re-orthonormalised, so it never flips or
    spins the way a basis recomputed from scratch can.
    """

    #: a carried basis this far from orthonormal after projection is too stale to carry on (re-seeded)
    _RESEED_DRIFT = 0.25

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.model = robot.model
        self.data = robot.create_data()
        nb, n, nv = robot.nb, robot.n, robot.nv
        self.nb, self.n, self.nv, self.k = nb, n, nv, n - nb
        if self.k < 0:
            raise ValueError(f"the arm needs at least {nb} joints for the transformation, has {n}")
        self.S = robot.base_axes
        self._base_joints = [j for j in range(1, self.model.njoints)
                             if self.model.idx_vs[j] < nb and self.model.inertias[j].mass > 0]
        self.Z: np.ndarray | None = None  # (k, n)
        self.q = np.zeros(nv)
        self.dq = np.zeros(nv)
        self.T = np.zeros((nv, nv))
        self.dT = np.zeros((nv, nv))
        self._eye = np.eye(nv)
        self._eye_k = np.eye(self.k)
        self._minus_weight = -robot.m * robot.gravity
        # (m_b / m_r) times the base CoM offset from the base origin, fixed since the base only translates
        data = self.data
        pin.forwardKinematics(self.model, data, pin.neutral(self.model))
        pin.updateFramePlacements(self.model, data)
        offset = sum(self.model.inertias[j].mass * data.oMi[j].act(self.model.inertias[j].lever)
                     for j in self._base_joints) / robot.m_b - data.oMf[robot.base_frame_id].translation
        self._base_com_term = (robot.m_b / robot.m_r) * offset
        self.base_com_term = self._base_com_term
        self.transform_valid = False

    # ------------------------------------------------------------------ per-cycle update
    def update(self, q: np.ndarray, dq: np.ndarray, *, with_transform: bool = True) -> None:
        """Compute every term of this cycle at (q, dq); the transform only if asked."""
        model, data, robot = self.model, self.data, self.robot
        nb = self.nb
        self.q[:] = q
        self.dq[:] = dq
        pin.computeAllTerms(model, data, self.q, self.dq)
        pin.updateFramePlacements(model, data)
        self.M = data.M
        self.Jc = data.Jcom
        # g(q) = -(m J_c)^T g_vec for any tree: the gradient of the potential energy -m g^T c.
        self.g = self._minus_weight @ self.Jc
        ee = data.oMf[robot.ee_frame_id]
        base = data.oMf[robot.base_frame_id]
        self.ee_position = ee.translation
        self.ee_rotation = ee.rotation
        self.base_position = base.translation
        self.base_rotation = base.rotation
        self.J_ee_local = pin.getFrameJacobian(model, data, robot.ee_frame_id, _LOCAL)
        self.transform_valid = False
        if not with_transform:
            return

        S, ratio = self.S, robot.m / robot.m_r
        C = pin.computeCoriolisMatrix(model, data, self.q, self.dq)
        dJc = pin.computeCentroidalMapTimeVariation(model, data, self.q, self.dq)[:3] / robot.m
        self.C = C
        # Arm CoM relative to the base origin: c_arm = (m c - m_b c_b) / m_r, with the base CoM a fixed
        # offset from the base origin (the base only translates).
        self.r = S.T @ (ratio * (data.com[0] - self.base_position) - self._base_com_term)
        # J_r = S^T (m J_c - m [S, 0]) / m_r: the base block vanishes, the arm block is (m/m_r) S^T J_c,m.
        self.J_rm = ratio * (S.T @ self.Jc[:, nb:])
        self.dJ_rm = ratio * (S.T @ dJc[:, nb:])
        T, dT = self.T, self.dT
        T[:nb] = robot.m * (S.T @ self.Jc)
        dT[:nb] = robot.m * (S.T @ dJc)
        self.J_p = T[:nb]
        T[nb:2 * nb, nb:] = self.J_rm
        dT[nb:2 * nb, nb:] = self.dJ_rm
        self._update_null_space()

        # N_r,m = (Z M_m Z^T)^-1 Z M_m (27).  M_m (the arm block with the base replaced by the CoM) is
        # M_mm - M_mb M_bm / m, and M_bm Z^T = m S^T J_c,m Z^T = 0, so Z M_m = Z M_mm: the Schur
        # complement cancels and the plain arm block gives the same N (and its derivative).
        M_mm = self.M[nb:, nb:]
        dM_mm = C[nb:, nb:] + C[nb:, nb:].T  # passivity: M_dot = C + C^T
        Z, dZ = self.Z, self.dZ
        ZM = Z @ M_mm
        A = ZM @ Z.T
        N_rm = _solve(A, ZM)
        dZM = dZ @ M_mm + Z @ dM_mm
        dA = dZM @ Z.T + ZM @ dZ.T
        T[2 * nb:, nb:] = N_rm
        dT[2 * nb:, nb:] = _solve(A, dZM - dA @ N_rm)
        self.N_rm = T[2 * nb:, nb:]
        self.dN_rm = dT[2 * nb:, nb:]
        T_inv = self.T_inv = _solve(T, self._eye)
        self.xi = T @ self.dq
        self.Lambda = T_inv.T @ self.M @ T_inv
        self.Lambda_r = self.Lambda[nb:2 * nb, nb:2 * nb]
        self.Lambda_v = self.Lambda[2 * nb:, 2 * nb:]
        self.Gamma = T_inv.T @ (C - self.M @ (T_inv @ dT)) @ T_inv
        self.Gamma_r = self.Gamma[nb:2 * nb]
        self.Gamma_v = self.Gamma[2 * nb:]
        self.transform_valid = True

    def _update_null_space(self) -> None:
        """Carry Z (k x n, orthonormal rows, J_r,m Z^T = 0) to this cycle, and its rate Z_dot."""
        J, dJ = self.J_rm, self.dJ_rm
        J_pinv = _solve(J @ J.T, J).T  # J^T (J J^T)^-1
        Z = self.Z
        if Z is not None:
            Z = Z - (Z @ J.T) @ J_pinv.T  # project the previous basis onto the new null space
            gram = Z @ Z.T
            drift = np.abs(gram - self._eye_k).max()
            if drift < self._RESEED_DRIFT:
                # one Newton-Schulz step towards the polar factor: orthonormal again to O(drift^2)
                Z = 1.5 * Z - 0.5 * gram @ Z
            else:
                Z = None
        if Z is None:
            Z = np.linalg.svd(J)[2][self.nb:]
        self.Z = Z
        # The rate of the carried basis: no rotation within the null space, only what keeps
        # J Z^T = 0 (d/dt: dJ Z^T + J dZ^T = 0, dZ^T in the row space of J).
        self.dZ = -(J_pinv @ (dJ @ Z.T)).T

    def reset_null_space(self) -> None:
        """Forget the carried basis (after a jump in q); the next update seeds a new one."""
        self.Z = None

    # ------------------------------------------------------------------ quantities
    def force(self, b: np.ndarray, stiffness) -> np.ndarray:
        """F(b) = S^T m g - grad psi(b) (8c): the sum of external forces on the system along the base axes."""
        return self.robot.weight_on_base() - stiffness.gradient(b)


    def torque(self, F: np.ndarray, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Joint torques from the new-coordinate inputs, (17)/(29) with B_m = I.

        tau = J_c,m^T F + J_r,m^T f + N_r,m^T u + g_m, i.e. the arm rows of
        T^T col(F/m, f, u) + g.
        """
        nb = self.nb
        return (self.J_p[:, nb:].T @ (F / self.robot.m) + self.J_rm.T @ f + self.N_rm.T @ u
                + self.g[nb:])


class ArmCom:
    """r and r_dot (arm CoM relative to the base, along the base axes) from the joint states alone.

    The estimator's known input.  r depends on q_m only, since the base only translates, so it
    is evaluated with the base at b = 0: r = S^T ((m/m_r) c - o), o a constant of the model.
    """

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.model = robot.model
        self.data = robot.create_data()
        self._q = pin.neutral(self.model)
        self._v = np.zeros(robot.nv)
        self._ratio = robot.m / robot.m_r
        reference = Coordinates(robot)
        reference.update(self._q, self._v, with_transform=False)
        self._offset = self._ratio * reference.base_position + reference.base_com_term

    def __call__(self, q_m: np.ndarray, dq_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, r_dot) for the arm at q_m moving with dq_m."""
        nb = self.robot.nb
        self._q[nb:] = q_m
        self._v[nb:] = dq_m
        pin.centerOfMass(self.model, self.data, self._q, self._v)
        S = self.robot.base_axes
        return S.T @ (self._ratio * self.data.com[0] - self._offset), S.T @ (self._ratio * self.data.vcom[0])
