# SPDX-License-Identifier: BSD-3-Clause
"""The paper's momentum-based approach (PA), eqs. (13), (14), (16), (17)."""

from __future__ import annotations

import numpy as np

from flexbase_control.core import kernels
from flexbase_control.core.laws.base import ControlState, Law


class MomentumBasedApproach(Law):
    """The arm CoM tracks r_d = -K_p p + r_c (13), so that V_s of (11) decreases as -m_r/m F^T K_p F.

    f = Gamma_r col(p, r_dot_d, v) + Lambda_r r_ddot_d - K_r r~ - D_r r~_dot   (14),
    u = Gamma_v col(p, r_dot, 0) - Z grad U - D_v v                            (16),
    with r_dot_d = -K_p p_dot and r_ddot_d = -K_p p_ddot taken from the momentum estimate
    (p_dot = F(b), p_ddot = -Hess psi(b) b_dot for the model), and torques from (17).
    No feedback linearisation of the CoM and no linear spring are needed.
    """

    name = "pa"
    cycle_kernel = staticmethod(kernels.pa_cycle)
    uses_momentum = True

    def configure(self) -> None:
        """K_r, D_r, D_v, K_p from the gains."""
        g, nb, k = self.gains, self.robot.nb, self.robot.n - self.robot.nb
        # the paper's gains are isotropic: scalars (the matrices are kept for reading)
        self.k_r, self.d_r = g["pa.kr_n_per_m"], g["pa.dr_ns_per_m"]
        self.d_v, self.k_p = g["pa.dn_nms_per_rad"], g["pa.kp_s_per_kg"]
        self.K_r, self.D_r = self.k_r * np.eye(nb), self.d_r * np.eye(nb)
        self.D_v, self.K_p = self.d_v * np.eye(k), self.k_p * np.eye(nb)
        self._xi_f = np.zeros(self.robot.nv)
        self._xi_u = np.zeros(self.robot.nv)

    def write_gains(self, c: np.ndarray) -> None:
        """K_x, then K_r, D_r, D_v, K_p as C_GAIN_1..4, into the compiled constants."""
        super().write_gains(c)
        c[kernels.C_GAIN_1:kernels.C_GAIN_4 + 1] = (self.k_r, self.d_r, self.d_v, self.k_p)

    def reference(self, state: ControlState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r_d, r_dot_d, r_ddot_d) of (13) and its derivatives, from the momentum estimate."""
        k_p = self.k_p
        return self.task.r_desired - k_p * state.p, -k_p * state.dp, -k_p * state.ddp

    def compute_reference(self, state: ControlState) -> np.ndarray:
        """Joint torques of (14), (16) via (17), in numpy."""
        self._update(state)
        c, nb = self.coords, self.robot.nb
        xi = c.xi
        r_dot = xi[nb:2 * nb]
        r_d, r_dot_d, r_ddot_d = self.reference(state)
        xi_f = self._xi_f
        xi_f[:] = xi
        xi_f[nb:2 * nb] = r_dot_d
        f = (c.Gamma_r @ xi_f + c.Lambda_r @ r_ddot_d - self.k_r * (c.r - r_d)
             - self.d_r * (r_dot - r_dot_d))
        e, J_x = self.task.error_and_jacobian(c, state.q_m)
        xi_u = self._xi_u
        xi_u[: 2 * nb] = xi[: 2 * nb]
        u = c.Gamma_v @ xi_u - c.Z @ (J_x.T @ (self.k_x * e)) - self.d_v * xi[2 * nb:]
        return c.torque(c.force(state.b, self.stiffness), f, u)
