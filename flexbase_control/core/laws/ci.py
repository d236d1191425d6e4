# SPDX-License-Identifier: BSD-3-Clause
"""Cartesian impedance control (CI), eq. (23): the task held by a spring-damper in the base frame."""

from __future__ import annotations

import numpy as np

from flexbase_control.core import kernels
from flexbase_control.core.laws.base import ControlState, Law


class CartesianImpedance(Law):
    """tau = g_m - J_x^T (K_x (x_t - x_d) + D_x J_x q_dot_m).

    Formulated relative to the base, so it needs neither the base state nor the momentum:
    the base moves the arm only through the dynamics, and D_x dissipates what it injects.
    """

    name = "ci"
    cycle_kernel = staticmethod(kernels.ci_cycle)
    uses_base_state = False
    needs_transform = False

    def configure(self) -> None:
        """D_x = diag(D_pos I3, D_orient I3, D_elbow)."""
        g = self.gains
        self.d_x = np.array([g["impedance.d_pos_ns_per_m"]] * 3 + [g["impedance.d_orient_nms_per_rad"]] * 3
                            + [g["impedance.d_elbow_nms_per_rad"]])
        self.D_x = np.diag(self.d_x)

    def write_gains(self, c: np.ndarray) -> None:
        """K_x and D_x into the compiled constants."""
        super().write_gains(c)
        c[kernels.C_D_X:kernels.C_D_X + 7] = self.d_x

    def impedance_torque(self, state: ControlState) -> np.ndarray:
        """tau_imp of (23) at the configuration the coordinates were last updated with."""
        e, J_x = self.task.error_and_jacobian(self.coords, state.q_m)
        wrench = self.k_x * e + self.d_x * (J_x @ state.dq_m)
        return self.coords.g[self.robot.nb:] - J_x.T @ wrench

    def compute_reference(self, state: ControlState) -> np.ndarray:
        """Joint torques of (23), in numpy."""
        self._update(state)
        return self.impedance_torque(state)
