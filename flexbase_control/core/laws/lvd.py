# SPDX-License-Identifier: BSD-3-Clause
"""The linear vibration damper (LVD), eqs. (25a-c): feedback-linearised CoM with base-state feedback."""

from __future__ import annotations

import numpy as np

from flexbase_control.core import kernels
from flexbase_control.core.laws.base import ControlState, Law


class LinearVibrationDamper(Law):
    """f = Gamma_r xi + Lambda_r f_r / m_r,  f_r = -K_r (r - r_c) - D_r r_dot + K_b (b - b_d),
    u = Gamma_v col(p, r_dot, 0) - Z grad U - D_v v, applied through the torque map (17).

    It needs the full base state and the rest point b_d, and its stability argument is
    linear (a linear spring), paper Section IV-C.
    """

    name = "lvd"
    cycle_kernel = staticmethod(kernels.lvd_cycle)

    def configure(self) -> None:
        """K_r, D_r, K_b, D_v from the gains."""
        g, nb, k = self.gains, self.robot.nb, self.robot.n - self.robot.nb
        # the paper's gains are isotropic: scalars (the matrices are kept for reading)
        self.k_r, self.d_r = g["lvd.kr_n_per_m"], g["lvd.dr_ns_per_m"]
        self.k_b, self.d_v = g["lvd.kb_n_per_m"], g["lvd.dn_nms_per_rad"]
        self.K_r, self.D_r = self.k_r * np.eye(nb), self.d_r * np.eye(nb)
        self.K_b, self.D_v = self.k_b * np.eye(nb), self.d_v * np.eye(k)
        self._xi_u = np.zeros(self.robot.nv)

    def write_gains(self, c: np.ndarray) -> None:
        """K_x, then K_r, D_r, K_b, D_v as C_GAIN_1..4, into the compiled constants."""
        super().write_gains(c)
        c[kernels.C_GAIN_1:kernels.C_GAIN_4 + 1] = (self.k_r, self.d_r, self.k_b, self.d_v)

    def compute_reference(self, state: ControlState) -> np.ndarray:
        """Joint torques of (25) via (17), in numpy."""
        self._update(state)
        c, nb = self.coords, self.robot.nb
        xi = c.xi
        r_dot, v = xi[nb:2 * nb], xi[2 * nb:]
        f_r = -self.k_r * (c.r - self.task.r_desired) - self.d_r * r_dot + self.k_b * (state.b - self.b_rest)
        f = c.Gamma_r @ xi + c.Lambda_r @ (f_r / self.robot.m_r)
        e, J_x = self.task.error_and_jacobian(c, state.q_m)
        xi_u = self._xi_u
        xi_u[: 2 * nb] = xi[: 2 * nb]
        u = c.Gamma_v @ xi_u - c.Z @ (J_x.T @ (self.k_x * e)) - self.d_v * v
        return c.torque(c.force(state.b, self.stiffness), f, u)
