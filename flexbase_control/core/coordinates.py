# SPDX-License-Identifier: BSD-3-Clause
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

from flexbase_control.core import kernels
from flexbase_control.core.model import RobotModel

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

    Two implementations share the pinocchio calls (:meth:`update_terms`): :meth:`update` does the
    algebra in numpy and is the readable reference; :meth:`update_compiled` does the same in one
    compiled kernel (:mod:`flexbase_control.core.kernels`) and leaves its results in ``self.work``. The
    two carry their null-space bases separately, so one object may serve both in a test.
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
        # the base axes are, in practice, world axes: S^T x is then a row selection, not a product
        rows = np.argmax(np.abs(self.S), axis=0)
        self._axis_rows = rows if np.array_equal(self.S, np.eye(3)[:, rows]) else None
        if self._axis_rows is not None and np.array_equal(rows, np.arange(rows[0], rows[0] + nb)):
            self._axis_rows = slice(int(rows[0]), int(rows[0]) + nb)  # a view, not a fancy-index copy
        self._base_joints = [j for j in range(1, self.model.njoints)
                             if self.model.idx_vs[j] < nb and self.model.inertias[j].mass > 0]
        self.Z: np.ndarray | None = None  # (k, n)
        self.q = np.zeros(nv)
        self.dq = np.zeros(nv)
        self.T = np.zeros((nv, nv))
        self.dT = np.zeros((nv, nv))
        self._eye = np.eye(nv)
        self._eye_k_3_2 = 1.5 * np.eye(self.k)
        self._minus_weight = -robot.m * robot.gravity
        self._inputs = np.zeros(nv)
        self._inv_m = 1.0 / robot.m
        self._lambda: np.ndarray | None = None
        # (m_b / m_r) times the base CoM offset from the base origin, fixed since the base only translates
        data = self.data
        pin.forwardKinematics(self.model, data, pin.neutral(self.model))
        pin.updateFramePlacements(self.model, data)
        offset = sum(self.model.inertias[j].mass * data.oMi[j].act(self.model.inertias[j].lever)
                     for j in self._base_joints) / robot.m_b - data.oMf[robot.base_frame_id].translation
        self.base_com_term = (robot.m_b / robot.m_r) * offset
        self._r_offset = self.along_base(self.base_com_term)
        self._com_ratio = robot.m / robot.m_r
        self._weight_on_base = robot.weight_on_base()
        # pinocchio's results live in ``data`` and its accessors return views of them: taken once here (each
        # access costs about a microsecond), they show every later update
        ee, base_frame = data.oMf[robot.ee_frame_id], data.oMf[robot.base_frame_id]
        self.M, self.C, self.Jc = data.M, data.C, data.Jcom
        self.ee_position, self.ee_rotation = ee.translation, ee.rotation
        self.base_position, self.base_rotation = base_frame.translation, base_frame.rotation
        # along world-aligned base axes (a slice) the base rows are views too; for other axes None (computed)
        self._base_rows = None
        if isinstance(self._axis_rows, slice):
            rows = self._axis_rows
            self._base_rows = (data.Ag[:3][rows], data.dAg[:3][rows], data.com[0][rows], base_frame.translation[rows])
        self.transform_valid = False
        # the compiled path's results and constants (see kernels.py for the slots)
        self.work = kernels.Workspace(nb, n)
        self._work_seeded = False
        self.constants = np.zeros(kernels.N_CONSTANTS)
        c = self.constants
        c[kernels.C_M], c[kernels.C_INV_M] = robot.m, 1.0 / robot.m
        c[kernels.C_M_R], c[kernels.C_INV_M_R] = robot.m_r, 1.0 / robot.m_r
        c[kernels.C_COM_RATIO], c[kernels.C_DRIFT] = self._com_ratio, self._RESEED_DRIFT
        c[kernels.C_MINUS_WEIGHT:kernels.C_MINUS_WEIGHT + 3] = self._minus_weight
        axes = np.zeros((3, 3))
        axes[:, :nb] = self.S
        c[kernels.C_S:kernels.C_S + 9] = axes.ravel()
        c[kernels.C_R_OFFSET:kernels.C_R_OFFSET + nb] = self._r_offset
        c[kernels.C_WEIGHT_ON_BASE:kernels.C_WEIGHT_ON_BASE + nb] = self._weight_on_base
        self._Ag, self._dAg, self._com = data.Ag, data.dAg, data.com[0]

    def along_base(self, x: np.ndarray) -> np.ndarray:
        """S^T x: a world vector (3,) or matrix (3, k) expressed along the base axes."""
        return x[self._axis_rows] if self._axis_rows is not None else self.S.T @ x

    # ------------------------------------------------------------------ per-cycle update
    def update_terms(self, q: np.ndarray, dq: np.ndarray, *, with_transform: bool = True) -> None:
        """pinocchio's terms of this cycle at (q, dq): M, the frames, the end-effector Jacobian; with the transform
        also C and the centroidal map Ag with its rate (whose linear rows are m J_c), without it J_c. Both
        implementations start here."""
        model, data = self.model, self.data
        # the caller's arrays are used as they are (no copy): they must not change until the next update
        self.q, self.dq = q, dq
        # only the algorithms whose results are used (computeAllTerms would add the nonlinear effects, the
        # energies and the composite inertias, about a third of the cycle's pinocchio time); each leaves the
        # joint placements and Jacobians (data.oMi, data.J) that the frame calls below read
        pin.crba(model, data, q)
        if with_transform:
            pin.computeCoriolisMatrix(model, data, q, dq)
            # dccrba, not computeCentroidalMapTimeVariation: that one reads the CoM velocity data.vcom, which
            # only centerOfMass(q, v) or computeAllTerms sets, and without it returns a wrong dAg
            pin.dccrba(model, data, q, dq)
        else:
            pin.jacobianCenterOfMass(model, data, q)
        pin.updateFramePlacements(model, data)
        self.J_ee_local = pin.getFrameJacobian(model, data, self.robot.ee_frame_id, _LOCAL)
        self.transform_valid = False
        self._lambda = None

    def update_compiled(self, q: np.ndarray, dq: np.ndarray) -> None:
        """The transformation of this cycle by the compiled kernel, into ``self.work`` (see kernels.transform)."""
        self.update_terms(q, dq, with_transform=True)
        work = self.work
        args = (work.mats, work.nulls, work.vecs, self.constants, self.M, self.C, self._Ag, self._dAg, self._com,
                self.base_position, dq, self.nb)
        self.run_kernel(kernels.transform, args)

    def cycle_arguments(self, constants: np.ndarray, q: np.ndarray, dq: np.ndarray, momentum: np.ndarray,
                        elbow: int) -> tuple:
        """The arguments of a law's cycle kernel (kernels.pa_cycle and its siblings) that stay the same from
        cycle to cycle: the workspace, pinocchio's result arrays, the law's constants and state buffers."""
        work = self.work
        return (work.mats, work.nulls, work.vecs, constants, self.M, self.C, self._Ag, self._dAg, self._com,
                self.base_position, self.Jc, self.ee_position, self.ee_rotation, q, dq, momentum, elbow, self.nb)

    def run_cycle(self, kernel, arguments: tuple, with_transform: bool) -> np.ndarray | None:
        """Run a law's cycle kernel on this cycle's pinocchio terms: the torque (a view of the workspace), or
        None when it is not finite. Raises LinAlgError when the transformation is singular."""
        J_local = self.J_ee_local
        if not with_transform:  # the impedance laws: no basis to carry
            return None if kernel(*arguments, J_local, False) == kernels.NON_FINITE else self.work.tau
        return self.run_kernel(kernel, (*arguments, J_local))

    def run_kernel(self, kernel, arguments: tuple) -> np.ndarray | None:
        """``kernel(*arguments, seeded)``, a transform kernel, with the null-space basis carried (seeded=True) or
        seeded anew where it must be; the torque (None when not finite). Raises LinAlgError for a singular
        transformation. (The kernel and its arguments rather than a closure: no function object per cycle.)"""
        try:
            status = kernel(*arguments, True) if self._work_seeded else kernels.NEEDS_SEED
            if status == kernels.NEEDS_SEED:
                self._seed_work_basis()
                status = kernel(*arguments, False)
        except np.linalg.LinAlgError:
            status = kernels.SINGULAR
        return self._check_status(status)

    def _seed_work_basis(self) -> None:
        # a fresh basis, as the reference seeds it (first cycle, or the configuration jumped)
        nb = self.nb
        self.work.Z[:] = np.linalg.svd(self.along_base(self._Ag[:3])[:, nb:] * (1.0 / self.robot.m_r))[2][nb:]

    def _check_status(self, status: int) -> np.ndarray | None:
        self._work_seeded = status in (kernels.OK, kernels.NON_FINITE)
        if status == kernels.SINGULAR:
            raise np.linalg.LinAlgError("singular matrix in the coordinate transformation "
                                        "(J_r,m lost rank: Assumption 1 of the paper violated)")
        return None if status == kernels.NON_FINITE else self.work.tau

    def update(self, q: np.ndarray, dq: np.ndarray, *, with_transform: bool = True) -> None:
        """Compute every term of this cycle at (q, dq) in numpy (the reference); the transform only if asked."""
        robot = self.robot
        nb = self.nb
        self.update_terms(q, dq, with_transform=with_transform)
        data = self.data
        # g(q) = -(m J_c)^T g_vec for any tree: the gradient of the potential energy -m g^T c. With the transform
        # m J_c is the linear rows of the centroidal map (data.Jcom is then not computed)
        if not with_transform:
            self.g = self._minus_weight @ self.Jc
            return
        self.g = (self._minus_weight @ data.Ag[:3]) * self._inv_m

        C = self.C
        T, dT = self.T, self.dT
        # J_p = m S^T J_c: the linear rows of the centroidal map Ag are m J_c (and of dAg, m J_c_dot)
        if self._base_rows is not None:
            Ag_base, dAg_base, com, origin = self._base_rows
        else:
            Ag_base, dAg_base = self.along_base(data.Ag[:3]), self.along_base(data.dAg[:3])
            com, origin = self.along_base(data.com[0]), self.along_base(self.base_position)
        T[:nb] = Ag_base
        dT[:nb] = dAg_base
        # J_r = S^T (m J_c - m [S, 0]) / m_r: no base block, and its arm block is J_p,m / m_r
        inv_m_r = 1.0 / robot.m_r
        self.J_rm = T[nb:2 * nb, nb:] = T[:nb, nb:] * inv_m_r
        self.dJ_rm = dT[nb:2 * nb, nb:] = dT[:nb, nb:] * inv_m_r
        self.J_p = T[:nb]
        # arm CoM relative to the base origin: c_arm = (m c - m_b c_b) / m_r, c_b a fixed offset from it
        self.r = self._com_ratio * (com - origin) - self._r_offset
        self._update_null_space()

        # N_r,m = (Z M_m Z^T)^-1 Z M_m (27).  M_m (the arm block with the base replaced by the CoM) is
        # M_mm - M_mb M_bm / m, and M_bm Z^T = m S^T J_c,m Z^T = 0, so Z M_m = Z M_mm: the Schur
        # complement cancels and the plain arm block gives the same N (and its derivative).
        M_mm = self.M[nb:, nb:]
        C_mm = C[nb:, nb:]
        Z, dZ = self.Z, self.dZ
        ZM = Z @ M_mm
        A = ZM @ Z.T
        ZMdot = Z @ (C_mm + C_mm.T)  # passivity: M_dot = C + C^T
        dZM = dZ @ M_mm + ZMdot
        dA = dZM @ Z.T + ZM @ dZ.T
        # one LAPACK call for N and its rate: A [N, N_dot] = [ZM, dZM - dA N] needs N first, so two
        self.N_rm = T[2 * nb:, nb:] = _solve(A, ZM)
        self.dN_rm = dT[2 * nb:, nb:] = _solve(A, dZM - dA @ self.N_rm)
        T_inv = self.T_inv = _solve(T, self._eye)
        self.xi = T @ dq
        self.Gamma = T_inv.T @ (C - self.M @ (T_inv @ dT)) @ T_inv
        self.Gamma_r = self.Gamma[nb:2 * nb]
        self.Gamma_v = self.Gamma[2 * nb:]
        self.transform_valid = True

    @property
    def Lambda(self) -> np.ndarray:
        """T^-T M T^-1 = blockdiag(I/m, Lambda_r, Lambda_v), computed when first asked for in a cycle."""
        if self._lambda is None:
            self._lambda = self.T_inv.T @ self.M @ self.T_inv
        return self._lambda

    @property
    def Lambda_r(self) -> np.ndarray:
        """The CoM block of the transformed inertia (nb, nb)."""
        nb = self.nb
        if self._lambda is not None:
            return self._lambda[nb:2 * nb, nb:2 * nb]
        cols = self.T_inv[:, nb:2 * nb]
        return cols.T @ self.M @ cols

    @property
    def Lambda_v(self) -> np.ndarray:
        """The null-space block of the transformed inertia (k, k)."""
        return self.Lambda[2 * self.nb:, 2 * self.nb:]

    def _update_null_space(self) -> None:
        """Carry Z (k x n, orthonormal rows, J_r,m Z^T = 0) to this cycle, and its rate Z_dot."""
        J = self.J_rm
        # minus the transpose of the pseudo-inverse, -(J^T (J J^T)^-1)^T (one division on a 1-DoF base)
        minus_pinv_T = J * (-1.0 / (J[0] @ J[0])) if self.nb == 1 else -_solve(J @ J.T, J)
        Z = self.Z
        if Z is not None:
            Z = Z + (Z @ J.T) @ minus_pinv_T  # project the previous basis onto the new null space
            gram = Z @ Z.T
            # one Newton-Schulz step towards the polar factor, (3/2 I - 1/2 Z Z^T) Z: orthonormal again to
            # O(drift^2); the drift of one 3 kHz step is tiny, a large one means the configuration jumped
            if abs(gram.trace() - self.k) < self._RESEED_DRIFT:
                Z = (self._eye_k_3_2 - 0.5 * gram) @ Z
            else:
                Z = None
        if Z is None:
            Z = np.linalg.svd(J)[2][self.nb:]
        self.Z = Z
        # The rate of the carried basis: no rotation within the null space, only what keeps
        # J Z^T = 0 (d/dt: dJ Z^T + J dZ^T = 0, dZ^T in the row space of J).
        self.dZ = (Z @ self.dJ_rm.T) @ minus_pinv_T

    def reset_null_space(self) -> None:
        """Forget the carried basis (after a jump in q); the next update seeds a new one."""
        self.Z = None
        self._work_seeded = False

    # ------------------------------------------------------------------ quantities
    def force(self, b: np.ndarray, stiffness) -> np.ndarray:
        """F(b) = S^T m g - grad psi(b) (8c): the sum of external forces on the system along the base axes."""
        return self._weight_on_base - stiffness.gradient(b)

    def torque(self, F: np.ndarray, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Joint torques from the new-coordinate inputs, (17)/(29) with B_m = I.

        tau = J_c,m^T F + J_r,m^T f + N_r,m^T u + g_m, i.e. the arm rows of
        T^T col(F/m, f, u) + g.
        """
        nb = self.nb
        inputs = self._inputs
        inputs[:nb] = F * self._inv_m
        inputs[nb:2 * nb] = f
        inputs[2 * nb:] = u
        return inputs @ self.T[:, nb:] + self.g[nb:]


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
        self._along_base = reference.along_base
        self._offset = reference.along_base(self._ratio * reference.base_position + reference.base_com_term)
        # views of pinocchio's results along the base axes (see Coordinates), or None for general axes
        rows = reference._axis_rows
        self._com_view = self.data.com[0][rows] if isinstance(rows, slice) else None
        self._vcom_view = self.data.vcom[0][rows] if isinstance(rows, slice) else None

    def __call__(self, q_m: np.ndarray, dq_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, r_dot) for the arm at q_m moving with dq_m."""
        nb = self.robot.nb
        self._q[nb:] = q_m
        self._v[nb:] = dq_m
        pin.centerOfMass(self.model, self.data, self._q, self._v)
        if self._com_view is not None:
            com, vcom = self._com_view, self._vcom_view
        else:
            com, vcom = self._along_base(self.data.com[0]), self._along_base(self.data.vcom[0])
        return self._ratio * com - self._offset, self._ratio * vcom
