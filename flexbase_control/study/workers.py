# SPDX-License-Identifier: BSD-3-Clause
"""Worker processes for independent offline runs: one pool for every study that runs many."""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

# ---------------------------------------------------------------------------------------------
# worker processes

def worker_start_method() -> str:
    """"fork" on Linux when this process has no ROS middleware loaded, else "spawn".

    A forked child inherits only the forking thread: the DDS threads of an rclpy process would be
    missing there with their locks possibly held, so such a process spawns its workers.
    """
    if sys.platform.startswith("linux") and "rclpy" not in sys.modules:
        return "fork"
    return "spawn"


class Workers:
    """``jobs`` worker processes for independent runs.

    ``jobs == 1`` runs everything in the calling process. Use as a context manager; ``map``
    returns the results in the order of the inputs. Workers are forked where that is safe
    (see :func:`worker_start_method`): they start with the package already imported, which
    saves each about half a second; otherwise spawned, each importing the package afresh.
    """

    def __init__(self, jobs: int):
        self.jobs = check_jobs(jobs)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Workers:
        if self.jobs > 1:
            method = worker_start_method()
            if method == "fork":
                # the compiled kernels, loaded here once, are inherited by every forked worker (each would
                # otherwise load numba's cache itself, about half a second, inside the run)
                from flexbase_control.core.controller import compile_kernels

                compile_kernels()
            context = multiprocessing.get_context(method)
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=context)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def map(self, function: Callable[[Any], Any], items: Sequence[Any],
            progress: Callable[[Any], None] | None = None) -> list[Any]:
        """[function(item) for item in items], in parallel when there are workers."""
        results = []
        iterator = map(function, items) if self._pool is None or len(items) < 2 else self._pool.map(function, items)
        for result in iterator:
            results.append(result)
            if progress is not None:
                progress(result)
        return results


def check_jobs(jobs: Any) -> int:
    """The number of worker processes, refusing anything but an integer >= 1."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"--jobs: expected an integer >= 1, got {jobs!r}")
    return jobs
