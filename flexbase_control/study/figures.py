# SPDX-License-Identifier: BSD-3-Clause
"""The per-run figures: base deflection and task errors, drawn from a run's arrays."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flexbase_control.study.analysis import RunData

# ---------------------------------------------------------------------------------------------
# figures (reusable: they draw arrays on given axes)

_MM = 1e3


def plot_base_deflection(ax: Axes, t_s: np.ndarray, deflection_m: np.ndarray, *,
                         axis_names: Sequence[str] | None = None, label: str | None = None,
                         band_m: float | None = None, settled_at_s: float | None = None,
                         show_norm: bool = True) -> None:
    """Draw the base deflection per axis (and its norm) in mm against t_s (s) on ``ax``.

    ``band_m`` draws the settling band, ``settled_at_s`` a marker at the settling instant
    (both on the same time axis as t_s). ``label`` prefixes the legend entries, so several
    runs can share one axes.
    """
    deflection_m = np.atleast_2d(np.asarray(deflection_m, dtype=float).T).T
    count = deflection_m.shape[1]
    names = list(axis_names) if axis_names is not None else [f"axis {j}" for j in range(count)]
    prefix = f"{label}: " if label else ""
    for j, name in enumerate(names):
        ax.plot(t_s, _MM * deflection_m[:, j], lw=1.0, label=f"{prefix}{name}")
    if show_norm and deflection_m.shape[1] > 1:
        ax.plot(t_s, _MM * np.linalg.norm(deflection_m, axis=1), lw=1.0, ls="--", label=f"{prefix}|d|")
    if band_m is not None:
        for sign in (1, -1):
            ax.axhline(sign * _MM * band_m, color="0.5", lw=0.8, ls=":")
    if settled_at_s is not None:
        ax.axvline(settled_at_s, color="0.3", lw=0.8, ls="-.", label=f"{prefix}settled")
    ax.set_ylabel("base deflection b - b_rest (mm)")
    ax.grid(True, alpha=0.3)


def plot_task_errors(axes: Sequence[Axes], t_s: np.ndarray, errors: np.ndarray, *,
                     label: str | None = None) -> None:
    """Draw task errors (k, 7) with TASK_COORDINATES columns on three axes.

    axes[0]: position x, y, z (mm); axes[1]: quaternion error vector alpha, beta, gamma
    (dimensionless); axes[2]: elbow (rad).
    """
    if len(axes) != 3:
        raise ValueError(f"axes: expected 3 axes, got {len(axes)}")
    prefix = f"{label}: " if label else ""
    for j, name in enumerate("xyz"):
        axes[0].plot(t_s, _MM * errors[:, j], lw=1.0, label=f"{prefix}{name}")
    for j, name in enumerate(("alpha", "beta", "gamma")):
        axes[1].plot(t_s, errors[:, 3 + j], lw=1.0, label=f"{prefix}{name}")
    axes[2].plot(t_s, errors[:, 6], lw=1.0, label=f"{prefix}elbow")
    axes[0].set_ylabel("position error (mm)")
    axes[1].set_ylabel("quaternion error (-)")
    axes[2].set_ylabel("elbow error (rad)")
    for ax in axes:
        ax.grid(True, alpha=0.3)


def _time_label(run: RunData) -> str:
    return f"time after t_start = {run.facts.t_start_s:.3f} s (s)"


def figure_base_deflection(run: RunData, metrics: Mapping[str, Any]) -> Figure:
    """Base deflection of one run over time, with its settling band and instant."""
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    t0 = run.facts.t_start_s
    settle = metrics.get("base_settling_time_s")
    plot_base_deflection(ax, run.base_t_s - t0, run.deflection_m, axis_names=run.base_axis_names,
                         band_m=metrics.get("base_settling_band_m"), settled_at_s=settle)
    ax.axvline(0.0, color="k", lw=0.8, label="t_start")
    ax.set_xlabel(_time_label(run))
    ax.set_title(f"{run.name} ({run.facts.scenario}): base deflection from {run.base_topic}")
    ax.legend(loc="upper right", fontsize="small")
    return fig


def figure_task_errors(run: RunData) -> Figure | None:
    """Task errors of one run per coordinate, base frame (left) and inertial frame (right)."""
    if run.task is None:
        return None
    fig = Figure(figsize=(11, 7), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(3, 2, sharex=True)
    t = run.task.t_s - run.facts.t_start_s
    for column, (errors, title) in enumerate(((run.task.base_frame, "relative to the base"),
                                              (run.task.inertial_frame, "inertial frame"))):
        plot_task_errors(list(grid[:, column]), t, errors)
        grid[0, column].set_title(f"task error, {title}")
        grid[2, column].set_xlabel(_time_label(run))
        for ax in grid[:, column]:
            ax.axvline(0.0, color="k", lw=0.8)
            ax.legend(loc="upper right", fontsize="small")
    fig.suptitle(f"{run.name} ({run.facts.scenario})")
    return fig


def _safe_stem(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "run"


def save_run_figures(run: RunData, metrics: Mapping[str, Any], out_dir: str | Path,
                     stem: str | None = None) -> list[Path]:
    """Write the run's figures as PNG into out_dir (<stem>_base_deflection.png, <stem>_task_error.png)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = _safe_stem(stem or run.name)
    written = []
    figures = {"base_deflection": figure_base_deflection(run, metrics), "task_error": figure_task_errors(run)}
    for kind, fig in figures.items():
        if fig is None:
            continue
        target = out_dir / f"{stem}_{kind}.png"
        fig.savefig(target, dpi=120)
        written.append(target)
    return written
