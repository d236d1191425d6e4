# SPDX-License-Identifier: BSD-3-Clause
"""flexbase_control: vibration-damping torque control of an arm on a translationally flexible base.

The mathematics (model, stiffness, coordinates, laws, estimation, safety) is plain
Python over numpy and pinocchio and knows nothing of ROS; ``flexbase_control.ros``
holds the thin rclpy adapters.
"""

import os

# OpenBLAS worker threads spin between the many tiny matrix products of a kHz control loop: on a
# small machine they double a node's CPU use for no speed-up. Set before numpy loads; an explicit
# setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _choose_numba_cache_dir() -> None:
    """Point numba's on-disk cache at a writable directory when the package's own folder is read-only.

    numba caches compiled kernels beside their source (``__pycache__``); an install location a user
    cannot write (a system-wide ROS install) falls back to ``$XDG_CACHE_HOME/flexbase_control/numba``
    (default ``~/.cache``). Set before numba loads, which reads the setting once; an explicit
    ``NUMBA_CACHE_DIR`` wins.
    """
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    here = os.path.dirname(os.path.abspath(__file__))
    if os.access(here, os.W_OK):
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    fallback = os.path.join(base, "flexbase_control", "numba")
    try:
        os.makedirs(fallback, exist_ok=True)
    except OSError:
        return  # nothing writable: numba compiles in each process instead (slower start, same results)
    os.environ["NUMBA_CACHE_DIR"] = fallback


_choose_numba_cache_dir()


__version__ = "0.1.0"
