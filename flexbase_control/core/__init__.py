# SPDX-License-Identifier: BSD-3-Clause
"""The mathematics: model, stiffness, coordinates, laws, estimation, safety and the controller core; no ROS."""
