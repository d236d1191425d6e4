# SPDX-License-Identifier: BSD-3-Clause
"""The ROS 2 nodes and their transport helpers (thin adapters over flexbase_control.core)."""
