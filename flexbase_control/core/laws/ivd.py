# SPDX-License-Identifier: BSD-3-Clause
"""Inertial vibration damping (IVD), eq. (24): CI plus an arm inertial force against the base velocity."""

from __future__ import annotations

import numpy as np

from flexbase_control.core import kernels
from flexbase_control.core.laws.base import ControlState
from flexbase_control.core.laws.ci import CartesianImpedance


class InertialVibrationDamping(CartesianImpedance):
    """tau = tau_imp + M_1 M_2^+ D_b b_dot.

    M_1 is the arm block of M and M_2 the base-arm coupling block: the arm accelerates by
    M_2^+ D_b b_dot, which pushes the base with -M_2 M_2^+ D_b b_dot = -D_b b_dot (a damper),
    as long as the bandwidths of base and arm stay apart (paper, Section IV-B).
    """

    name = "ivd"
    cycle_kernel = staticmethod(kernels.ivd_cycle)
    uses_base_state = True
    needs_transform = False

    def configure(self) -> None:
        """D_x as CI, plus D_b."""
        super().configure()
        self.D_b = self.gains["ivd.d_b_ns_per_m"]

    def write_gains(self, c: np.ndarray) -> None:
        """K_x, D_x and D_b (C_GAIN_1) into the compiled constants."""
        super().write_gains(c)
        c[kernels.C_GAIN_1] = self.D_b

    def compute_reference(self, state: ControlState) -> np.ndarray:
        """Joint torques of (24), in numpy."""
        self._update(state)
        nb = self.robot.nb
        M = self.coords.M
        M1, M2 = M[nb:, nb:], M[:nb, nb:]
        M2_pinv = M2.T @ np.linalg.inv(M2 @ M2.T)
        return self.impedance_torque(state) + M1 @ (M2_pinv @ (self.D_b * state.db))
