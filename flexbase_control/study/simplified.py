# SPDX-License-Identifier: BSD-3-Clause
"""The paper's simplified case (Section II, Fig. 3): two masses, a nonlinear base spring, control law (2).

The base mass m1 hangs on a spring psi(q1); the "manipulator" mass m2 is driven by an internal force f:

    q1_dot = (p - m2 q2_dot) / m1,   p_dot = -grad psi(q1),   m2 q2_ddot = f                 (1)
    f = -K e - D e_dot + m2 r_d_ddot,   e = q2 - r_d,   r_d = -K_p p + q2d                     (2)

so r_d_dot = -K_p p_dot = K_p grad psi(q1) and r_d_ddot = K_p Hess psi(q1) q1_dot.

The integrated state is the paper's own choice of coordinates, x = (q1, p, q2, q2_dot): p replaces
q1_dot, so (1b) is integrated directly and the base energy E = p^2 / (2 m1) + psi(q1) of eq. (3) is a
function of the state alone.  q1_dot is recovered from (1a) for the samples.

The paper gives no units; SI is assumed throughout (m, kg, s, N), so K is N/m, D is N s/m and K_p,
which maps momentum to metres, is s/kg.

Command line (console script ``flexbase-simplified``)::

    flexbase-simplified --out DIR [--kp K] [--duration S]

writes DIR/simplified.csv (t,q1,q1_dot,q2,q2_dot,p at 1 kHz for the given K_p) and DIR/simplified.png
(Fig. 3: the given K_p solid, K_p = 0 dashed).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.integrate import solve_ivp

from flexbase_control.core.stiffness import CubicStiffness, Stiffness

#: columns of a sampled trajectory, in order (also the CSV header).
COLUMNS = ("t", "q1", "q1_dot", "q2", "q2_dot", "p")
#: integration tolerances of ``simulate``: tight, so that the samples are the exact solution for plotting
#: and for the energy identities (their error is far below anything a figure or a test resolves).
RTOL = 1e-11
ATOL = 1e-12
#: Fig. 3 is saved at this size; the PNG is FIGURE_SIZE_IN * FIGURE_DPI pixels (width, height).
FIGURE_SIZE_IN = (7.0, 7.5)
FIGURE_DPI = 100
#: the CLI refuses longer runs: 1 kHz samples of an hour already make a 3.6e6-row CSV.


class SimplifiedParameterError(ValueError):
    """A parameter of the simplified two-mass case that is out of range."""


def paper_spring() -> CubicStiffness:
    """The spring of Section II-C, grad psi(q1) = 30 (q1 + q1^3), as a one-axis hardening spring."""
    return CubicStiffness(30.0, 1.0, nb=1)


@dataclass(frozen=True)
class SimplifiedParams:
    """Masses, spring, gains of (2), set-point and initial state of the two-mass system (defaults: II-C).

    Attributes (SI units): m1, m2 masses (kg); spring a one-axis Stiffness psi(q1); gain_k = K (N/m) and
    gain_d = D (N s/m) of the tracking loop; gain_kp = K_p (s/kg), the base-damping gain (0: plain PD);
    q2_desired = q2d (m); q1_0, q1_dot_0, q2_0, q2_dot_0 the initial positions (m) and velocities (m/s).
    """

    m1: float = 1.0
    m2: float = 1.0
    spring: Stiffness = field(default_factory=paper_spring)
    gain_k: float = 10.0
    gain_d: float = 5.0
    gain_kp: float = 0.1
    q2_desired: float = 0.0
    q1_0: float = 2.0
    q1_dot_0: float = -1.0
    q2_0: float = -2.0
    q2_dot_0: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "spring":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise SimplifiedParameterError(f"{f.name}: expected a real number, got {value!r}")
            if not math.isfinite(value):
                raise SimplifiedParameterError(f"{f.name}: must be finite, got {value!r}")
            # Normalise numpy scalars and ints so that equality and printing behave like plain floats.
            object.__setattr__(self, f.name, float(value))
        for name in ("m1", "m2"):
            if getattr(self, name) <= 0:
                raise SimplifiedParameterError(f"{name}: a mass must be positive, got {getattr(self, name)}")
        for name, what in (("gain_k", "K"), ("gain_d", "D")):
            if getattr(self, name) <= 0:
                raise SimplifiedParameterError(f"{name}: the tracking gain {what} must be positive, "
                                               f"got {getattr(self, name)}")
        if self.gain_kp < 0:
            raise SimplifiedParameterError(f"gain_kp: K_p must be >= 0 (0 turns base damping off), "
                                           f"got {self.gain_kp}")
        if not isinstance(self.spring, Stiffness) or self.spring.nb != 1:
            raise SimplifiedParameterError(f"spring: expected a one-axis Stiffness (nb = 1), "
                                           f"got {self.spring!r}")

    def initial_state(self) -> np.ndarray:
        """x(0) = (q1, p, q2, q2_dot) with p(0) = m1 q1_dot(0) + m2 q2_dot(0)."""
        p_0 = self.m1 * self.q1_dot_0 + self.m2 * self.q2_dot_0
        return np.array([self.q1_0, p_0, self.q2_0, self.q2_dot_0])


def _closed_loop_terms(params: SimplifiedParams, state: np.ndarray) -> tuple[float, float, float]:
    """(q1_dot, grad psi(q1), f) at x = (q1, p, q2, q2_dot): the pieces both the RHS and the force need."""
    q1, p, q2, q2_dot = state
    b = np.array([q1])
    grad = float(params.spring.gradient(b)[0])
    hess = float(params.spring.hessian(b)[0, 0])
    q1_dot = (p - params.m2 * q2_dot) / params.m1
    r_d = -params.gain_kp * p + params.q2_desired
    r_d_dot = params.gain_kp * grad                # = -K_p p_dot, by (1b)
    r_d_ddot = params.gain_kp * hess * q1_dot
    e, e_dot = q2 - r_d, q2_dot - r_d_dot
    f = -params.gain_k * e - params.gain_d * e_dot + params.m2 * r_d_ddot
    return q1_dot, grad, f


def control_force(params: SimplifiedParams, state: np.ndarray) -> float:
    """The force f of law (2) at x = (q1, p, q2, q2_dot), N."""
    return _closed_loop_terms(params, state)[2]


def closed_loop_rhs(t: float, state: np.ndarray, params: SimplifiedParams) -> np.ndarray:
    """x_dot of the closed loop (1) with (2), for x = (q1, p, q2, q2_dot); t is unused (autonomous)."""
    q1_dot, grad, f = _closed_loop_terms(params, state)
    return np.array([q1_dot, -grad, state[3], f / params.m2])


@dataclass(frozen=True)
class SimplifiedTrajectory:
    """Samples of a closed-loop run at a fixed rate: time (s), positions (m), velocities (m/s), p (kg m/s)."""

    params: SimplifiedParams
    t: np.ndarray
    q1: np.ndarray
    q1_dot: np.ndarray
    q2: np.ndarray
    q2_dot: np.ndarray
    p: np.ndarray

    def as_array(self) -> np.ndarray:
        """The samples as an (N, 6) array with the columns of COLUMNS."""
        return np.column_stack([getattr(self, name) for name in COLUMNS])

    def base_energy(self) -> np.ndarray:
        """E = p^2 / (2 m1) + psi(q1) at every sample, J (eq. 3)."""
        return base_energy(self.params, self.q1, self.p)


def base_energy(params: SimplifiedParams, q1: np.ndarray | float, p: np.ndarray | float) -> np.ndarray:
    """E = p^2 / (2 m1) + psi(q1), the energy of the base subsystem (1a)-(1b) of eq. (3), J."""
    q1_arr = np.atleast_1d(np.asarray(q1, dtype=float))
    p_arr = np.atleast_1d(np.asarray(p, dtype=float))
    psi = np.array([params.spring.potential(np.array([x])) for x in q1_arr])
    return p_arr**2 / (2.0 * params.m1) + psi


def sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
    """t_k = k / rate_hz for k = 0 .. floor(duration_s rate_hz): an exact grid, no accumulated step error."""
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise SimplifiedParameterError(f"duration_s: must be positive and finite, got {duration_s!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise SimplifiedParameterError(f"rate_hz: must be positive and finite, got {rate_hz!r}")
    # The small slack keeps the last sample when duration_s * rate_hz is an integer up to round-off.
    n_steps = math.floor(duration_s * rate_hz + 1e-9)
    return np.arange(n_steps + 1) / rate_hz


def simulate(params: SimplifiedParams, duration_s: float, rate_hz: float = 1000.0) -> SimplifiedTrajectory:
    """Integrate the closed loop (1)+(2) from params' initial state and sample it at exactly rate_hz.

    DOP853 (an explicit 8th-order Runge-Kutta with 7th-order dense output) with rtol 1e-11, atol 1e-12;
    the samples come from its dense output, so the grid does not constrain the steps.
    """
    t = sample_times(duration_s, rate_hz)
    t_end = t[-1] if t.size > 1 else duration_s
    sol = solve_ivp(closed_loop_rhs, (0.0, t_end), params.initial_state(), method="DOP853",
                    t_eval=t, args=(params,), rtol=RTOL, atol=ATOL)
    if not sol.success:
        raise RuntimeError(f"the closed-loop integration failed: {sol.message}")
    q1, p, q2, q2_dot = sol.y
    q1_dot = (p - params.m2 * q2_dot) / params.m1
    return SimplifiedTrajectory(params=params, t=t, q1=q1, q1_dot=q1_dot, q2=q2, q2_dot=q2_dot, p=p)


def write_csv(trajectory: SimplifiedTrajectory, path: str | Path) -> Path:
    """Write the samples to a CSV with header t,q1,q1_dot,q2,q2_dot,p; returns the path."""
    path = Path(path)
    np.savetxt(path, trajectory.as_array(), delimiter=",", header=",".join(COLUMNS), comments="",
               fmt="%.12g")
    return path


def plot_figure3(damped: SimplifiedTrajectory, undamped: SimplifiedTrajectory,
                 path: str | Path | None = None) -> Figure:
    """Fig. 3: q1, q2 and p over time, ``damped`` solid and ``undamped`` (K_p = 0) dashed.

    Saved as PNG to ``path`` when given (FIGURE_SIZE_IN at FIGURE_DPI, Agg canvas, no pyplot state).
    """
    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    panels = (("q1", "base position $q_1$ (m)"), ("q2", "arm position $q_2$ (m)"),
              ("p", "momentum $p$ (kg m/s)"))
    for ax, (name, label) in zip(axes, panels, strict=True):
        ax.plot(damped.t, getattr(damped, name), "-", color="C0",
                label=f"$K_p$ = {damped.params.gain_kp:g} s/kg")
        ax.plot(undamped.t, getattr(undamped, name), "--", color="C1",
                label=f"$K_p$ = {undamped.params.gain_kp:g} s/kg")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[1].axhline(damped.params.q2_desired, color="0.4", lw=0.8, ls=":", label="$q_{2d}$")
    # One legend, in the q2 panel's empty lower right: in the q1 and p panels it would hide the oscillation.
    axes[1].legend(loc="lower right")
    axes[-1].set_xlabel("time $t$ (s)")
    fig.suptitle("Simplified case (Section II, Fig. 3): control law (2)")
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), format="png", dpi=FIGURE_DPI)
    return fig


def figure3(path: str | Path, params: SimplifiedParams | None = None, duration_s: float = 10.0,
            rate_hz: float = 1000.0) -> tuple[SimplifiedTrajectory, SimplifiedTrajectory]:
    """Simulate ``params`` (default: Section II-C) and the same with K_p = 0, save Fig. 3 to ``path``.

    Returns (damped, undamped) so that callers can also tabulate or check them.
    """
    params = SimplifiedParams() if params is None else params
    damped = simulate(params, duration_s, rate_hz)
    undamped = simulate(dataclasses.replace(params, gain_kp=0.0), duration_s, rate_hz)
    plot_figure3(damped, undamped, path)
    return damped, undamped


