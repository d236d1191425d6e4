# SPDX-License-Identifier: BSD-3-Clause
"""Studies: the offline closed loop, metrics, claims, figures, linearisation, sweeps, reproduction."""
