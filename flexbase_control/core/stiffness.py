# SPDX-License-Identifier: BSD-3-Clause
"""Base spring models psi(b): potential, gradient, Hessian and the rest point b_d.

Sign convention: b is the base position in its slide-joint coordinates (b = 0 is the
unstretched spring), the spring pushes with -grad psi(b), and gravity pushes the base
coordinates with the weight ``w = S^T m g`` (negative upwards for g = (0, 0, -9.81)).
The rest point b_d solves grad psi(b_d) = w, i.e. F(b_d) = w - grad psi(b_d) = 0, which
is the paper's  m g = grad psi(b_d)  with its upward-pointing g.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.optimize import root

#: rest deflections beyond this are refused: the spring cannot carry the robot sensibly.
DEFAULT_MAX_REST_DEFLECTION_M = 0.5


class StiffnessError(ValueError):
    """A spring model that is not valid, or cannot carry the robot."""


def _positive_vector(value: Any, nb: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(nb, float(arr[0]))
    if arr.shape != (nb,):
        raise StiffnessError(f"{name}: expected a scalar or {nb} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise StiffnessError(f"{name}: values must be finite, got {arr}")
    return arr


class Stiffness(ABC):
    """A base potential psi(b) >= 0 on nb base coordinates."""

    nb: int

    @abstractmethod
    def potential(self, b: np.ndarray) -> float:
        """psi(b), J."""

    @abstractmethod
    def gradient(self, b: np.ndarray) -> np.ndarray:
        """grad psi(b) (nb,), N: the spring force on the base is its negative."""

    @abstractmethod
    def hessian(self, b: np.ndarray) -> np.ndarray:
        """Hess psi(b) (nb, nb), N/m: the local stiffness."""

    def force(self, b: np.ndarray) -> np.ndarray:
        """Spring force on the base coordinates, -grad psi(b)."""
        return -self.gradient(b)

    def rest_point(self, weight: np.ndarray,
                   max_deflection_m: float = DEFAULT_MAX_REST_DEFLECTION_M) -> np.ndarray:
        """b_d with grad psi(b_d) = weight (the gravity force on the base coordinates).

        Raises StiffnessError when no such point exists within ``max_deflection_m``:
        the spring is too weak to carry the robot.
        """
        weight = np.asarray(weight, dtype=float).reshape(self.nb)
        guess = np.linalg.solve(self.hessian(np.zeros(self.nb)), weight)
        sol = root(lambda b: self.gradient(b) - weight, guess, jac=self.hessian, tol=1e-14)
        b_d = sol.x
        # judged by the residual: scipy may report "no progress" once it is already at round-off
        if (not np.all(np.isfinite(b_d))
                or np.abs(self.gradient(b_d) - weight).max() > 1e-9 * max(1.0, np.abs(weight).max())):
            raise StiffnessError(f"the spring cannot carry the robot's weight {weight} N "
                                 "(no rest point found)")
        if np.abs(b_d).max() > max_deflection_m:
            raise StiffnessError(f"the spring is too weak to carry the robot: rest deflection {b_d} m "
                                 f"exceeds {max_deflection_m} m")
        return b_d


class LinearStiffness(Stiffness):
    """psi(b) = 1/2 b^T K b with K symmetric positive definite."""

    def __init__(self, k_n_per_m: Any, nb: int = 3):
        k = np.asarray(k_n_per_m, dtype=float)
        if k.ndim == 2:
            if k.shape != (nb, nb):
                raise StiffnessError(f"k_n_per_m: expected a {nb}x{nb} matrix, got shape {k.shape}")
        else:
            k = np.diag(_positive_vector(k, nb, "k_n_per_m"))
        if not np.all(np.isfinite(k)):
            raise StiffnessError("k_n_per_m: values must be finite")
        if not np.allclose(k, k.T, rtol=0, atol=1e-9 * max(1.0, np.abs(k).max())):
            raise StiffnessError(f"k_n_per_m: the stiffness matrix must be symmetric, got {k.tolist()}")
        if np.linalg.eigvalsh(k).min() <= 0:
            raise StiffnessError(f"k_n_per_m: the stiffness must be positive definite, got {k.tolist()}")
        self.nb = nb
        self.k = 0.5 * (k + k.T)

    def potential(self, b: np.ndarray) -> float:
        """psi(b) = 1/2 b^T K b."""
        return 0.5 * float(b @ self.k @ b)

    def gradient(self, b: np.ndarray) -> np.ndarray:
        """K b."""
        return self.k @ b

    def hessian(self, b: np.ndarray) -> np.ndarray:
        """K."""
        return self.k

    def __repr__(self) -> str:
        return f"LinearStiffness(K={self.k.tolist()})"


class CubicStiffness(Stiffness):
    """Hardening spring per axis: grad psi_i = k_i (b_i + c_i b_i^3), psi_i = k_i (b_i^2/2 + c_i b_i^4/4)."""

    def __init__(self, k_n_per_m: Any, c_per_m2: Any, nb: int = 3):
        self.nb = nb
        self.k = _positive_vector(k_n_per_m, nb, "k_n_per_m")
        self.c = _positive_vector(c_per_m2, nb, "c_per_m2")
        if self.k.min() <= 0:
            raise StiffnessError(f"k_n_per_m: must be positive, got {self.k}")
        if self.c.min() < 0:
            raise StiffnessError(f"c_per_m2: a softening spring (c < 0) is not positive definite, "
                                 f"got {self.c}")

    def potential(self, b: np.ndarray) -> float:
        """Sum of k (b^2/2 + c b^4/4)."""
        return float(np.sum(self.k * (0.5 * b**2 + 0.25 * self.c * b**4)))

    def gradient(self, b: np.ndarray) -> np.ndarray:
        """k (b + c b^3)."""
        return self.k * (b + self.c * b**3)

    def hessian(self, b: np.ndarray) -> np.ndarray:
        """diag(k (1 + 3 c b^2))."""
        return np.diag(self.k * (1.0 + 3.0 * self.c * b**2))

    def __repr__(self) -> str:
        return f"CubicStiffness(k={self.k.tolist()}, c={self.c.tolist()})"


def stiffness_from_config(config: Mapping[str, Any], nb: int) -> Stiffness:
    """Build a spring from its YAML description.

    ``{type: linear, k_n_per_m: 2260}`` (scalar, per-axis list or nb x nb matrix) or
    ``{type: cubic, k_n_per_m: 2260, c_per_m2: 100}``.
    """
    if not isinstance(config, Mapping):
        raise StiffnessError(f"stiffness: expected a mapping, got {config!r}")
    kind = config.get("type", "linear")
    known = {"linear": {"type", "k_n_per_m"}, "cubic": {"type", "k_n_per_m", "c_per_m2"}}
    if kind not in known:
        raise StiffnessError(f"stiffness.type: unknown spring {kind!r} (known: {sorted(known)})")
    unknown = set(config) - known[kind]
    if unknown:
        raise StiffnessError(f"stiffness: unknown keys for a {kind} spring: {sorted(unknown)}")
    for key in known[kind] - {"type"}:
        if key not in config:
            raise StiffnessError(f"stiffness.{key}: missing")
    if kind == "linear":
        return LinearStiffness(config["k_n_per_m"], nb)
    return CubicStiffness(config["k_n_per_m"], config["c_per_m2"], nb)
