# SPDX-License-Identifier: BSD-3-Clause
"""What a node declares and how it refuses to start, without ROS: shared by the nodes (ros.common) and the
offline checks of the same parameter files (ros.schema, study.config).

Kept apart from ros.common so that the offline tools can read the schemas without importing rclpy: a
process that has imported rclpy spawns its worker processes instead of forking them
(study.executor.worker_start_method), and each spawned worker then imports the package afresh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


class NodeStartError(RuntimeError):
    """A node that cannot start (bad parameter, missing file); the message names the cause."""


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: dotted name, default (its type is the parameter's type) and meaning."""

    name: str
    default: Any
    description: str
    read_only: bool = False
    #: accept any type at the ROS level and let the node validate it (so that an integer gain such as
    #: ``ros2 param set /controller pa.kr_n_per_m 12000`` is taken, and a wrong type is refused by name)
    dynamic_typing: bool = False
