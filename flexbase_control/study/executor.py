# SPDX-License-Identifier: BSD-3-Clause
"""One executor for every parallel run: the standard library's process pool, or a Dask distributed cluster.

Every study that runs many independent offline runs (``flexbase-sweep``, ``flexbase-reproduce``,
``flexbase-tune``, ``flexbase-experiment --jobs``, the benchmark) hands them to an :class:`Executor`
from :func:`open_executor`:

- ``open_executor(1)``: in the calling process, one task after the other;
- ``open_executor(N)``: a :class:`concurrent.futures.ProcessPoolExecutor` of N processes on this
  machine (forked where that is safe, see :func:`worker_start_method`);
- ``open_executor(scheduler="tcp://host:8786")``: the workers of a Dask distributed cluster, through
  ``distributed.Client.get_executor``, on as many machines as the cluster has.

All three give ``submit(function, item)`` returning a :class:`concurrent.futures.Future` (so
``concurrent.futures.wait`` and ``as_completed`` serve them alike) and an ordered ``map``. The
functions and their arguments must be picklable (module-level functions, dataclasses of plain
values): a Dask worker on another machine imports ``flexbase_control`` itself, so it needs the
package installed there. The offline loop is deterministic, so where a run executes does not
change its result (tested).
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

#: prctl's option that asks for a signal when the parent process dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1

# ---------------------------------------------------------------------------------------------
# the interface


class Executor:
    """Where independent tasks run; a context manager. ``jobs``: how many run at once."""

    jobs: int = 1
    #: how the executor is described in a command's output ("3 local processes", ...)
    description: str = "this process"

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def submit(self, function: Callable[[Any], Any], item: Any) -> concurrent.futures.Future:
        """Start ``function(item)``; its future."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the workers (the tasks still running are waited for)."""

    def map(self, function: Callable[[Any], Any], items: Sequence[Any],
            progress: Callable[[Any], None] | None = None) -> list[Any]:
        """[function(item) for item in items], in parallel where there are workers; ``progress(result)`` as each ends.

        The results come in the order of the items; ``progress`` sees them as they finish. An
        exception of a task is raised here, after the others have been cancelled or finished.
        """
        items = list(items)
        if self.jobs == 1 or len(items) < 2:
            return self._map_here(function, items, progress)
        futures = [self.submit(function, item) for item in items]
        try:
            for future in concurrent.futures.as_completed(futures):
                result = future.result()
                if progress is not None:
                    progress(result)
        except BaseException:
            for future in futures:
                future.cancel()
            raise
        return [future.result() for future in futures]

    def _map_here(self, function: Callable[[Any], Any], items: Sequence[Any],
                  progress: Callable[[Any], None] | None) -> list[Any]:
        results = []
        for item in items:
            results.append(self.submit(function, item).result())
            if progress is not None:
                progress(results[-1])
        return results


class InlineExecutor(Executor):
    """Runs each task in the calling process when it is submitted (``jobs`` = 1)."""

    def submit(self, function: Callable[[Any], Any], item: Any) -> concurrent.futures.Future:
        """Run ``function(item)`` now; a future that is already done (with its result or exception)."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(function(item))
        except Exception as exc:  # the caller gets it from future.result(), as from a worker
            future.set_exception(exc)
        return future


class LocalProcessExecutor(Executor):
    """``jobs`` worker processes of the standard library's ProcessPoolExecutor on this machine.

    Workers are forked where that is safe (see :func:`worker_start_method`): they start with the
    package already imported and its compiled kernels loaded, which saves each about half a
    second; otherwise spawned, each importing the package afresh.
    """

    def __init__(self, jobs: int):
        self.jobs = check_jobs(jobs)
        method = worker_start_method()
        if method == "fork":
            # the compiled kernels, loaded here once, are inherited by every forked worker (each would
            # otherwise load numba's cache itself, about half a second, inside its first run)
            from flexbase_control.core.controller import compile_kernels

            compile_kernels()
        self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=self.jobs,
                                                            mp_context=multiprocessing.get_context(method),
                                                            initializer=_worker_start, initargs=(os.getpid(),))
        self.description = f"{self.jobs} local processes ({method})"

    def submit(self, function: Callable[[Any], Any], item: Any) -> concurrent.futures.Future:
        """Queue ``function(item)`` for a worker process."""
        return self._pool.submit(function, item)

    def close(self) -> None:
        """Shut the pool down (waits for the tasks already running; queued ones are cancelled)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


def _worker_start(parent: int) -> None:
    """Set a worker up: it leaves Ctrl-C to the process that started it, and ends when that process dies.

    Ctrl-C reaches the whole process group; the parent stops the study and shuts the pool down. A
    parent killed outright (SIGKILL) cannot shut the pool down: on Linux the kernel then sends the
    worker SIGTERM (PR_SET_PDEATHSIG), so no idle worker outlives it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):
            return
        if os.getppid() != parent:  # the parent died before the request was in place
            os._exit(1)


class DaskExecutor(Executor):
    """The workers of a Dask distributed cluster (``distributed.Client(scheduler)``).

    ``jobs`` is the number of worker threads the cluster has when connected (at least 1): how
    many tasks a study keeps in flight. Tasks are submitted as impure (``pure=False``), so two
    runs of the same arguments both run rather than share one result.
    """

    def __init__(self, scheduler: str, *, timeout_s: float = 30.0):
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise ExecutorError(f"--scheduler: Dask distributed is not installed ({exc})") from None
        try:
            self._client = Client(scheduler, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ExecutorError(f"--scheduler: cannot connect to the Dask scheduler at {scheduler!r}: {exc}") from None
        threads = sum(self._client.nthreads().values())
        self.jobs = max(1, threads)
        self._executor = self._client.get_executor(pure=False)
        self.scheduler = scheduler
        self.description = f"Dask cluster at {scheduler} ({len(self._client.nthreads())} workers, {threads} threads)"

    def submit(self, function: Callable[[Any], Any], item: Any) -> concurrent.futures.Future:
        """Send ``function(item)`` to the cluster."""
        return self._executor.submit(function, item)

    def close(self) -> None:
        """Wait for the submitted tasks, then disconnect from the cluster (the cluster keeps running)."""
        try:
            self._executor.shutdown(wait=True)
        finally:
            self._client.close()


class ExecutorError(ValueError):
    """An executor that cannot be had as asked; the message names the option."""


# ---------------------------------------------------------------------------------------------
# choosing one

def open_executor(jobs: int = 1, scheduler: str | None = None) -> Executor:
    """The executor for ``jobs`` local processes (1: this process), or the Dask cluster at ``scheduler``.

    With a scheduler ``jobs`` is not used: the cluster's worker threads decide how many tasks run.
    """
    if scheduler:
        return DaskExecutor(scheduler)
    jobs = check_jobs(jobs)
    return InlineExecutor() if jobs == 1 else LocalProcessExecutor(jobs)


def worker_start_method() -> str:
    """"fork" on Linux when this process has no ROS middleware loaded, else "spawn".

    A forked child inherits only the forking thread: the DDS threads of an rclpy process would be
    missing there with their locks possibly held, so such a process spawns its workers.
    """
    if sys.platform.startswith("linux") and "rclpy" not in sys.modules:
        return "fork"
    return "spawn"


def check_jobs(jobs: Any) -> int:
    """The number of worker processes, refusing anything but an integer >= 1."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ExecutorError(f"--jobs: expected an integer >= 1, got {jobs!r}")
    return jobs
