# SPDX-License-Identifier: BSD-3-Clause
"""The paper's figures from the bags of one experiment, written to ``DIR/report/``.

Fig. 3 (the simplified case), Fig. 5 (base position x, y, z in the disturbance scenario),
Fig. 6 (task-space error in the inertial frame) and Fig. 7 (base position in the release
scenario), each with every law of the run, labelled CI, IVD, LVD, PA and with units.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from flexbase_control.study.analysis import RunData, load_run
from flexbase_control.study.figures import plot_task_errors

_MM = 1e3
LAW_LABELS = {"ci": "CI", "ivd": "IVD", "lvd": "LVD", "pa": "PA"}
LAW_ORDER = ("ci", "ivd", "lvd", "pa")
DPI = 110


def law_label(name: str) -> str:
    """'pa' -> 'PA' (other names unchanged)."""
    return LAW_LABELS.get(name.lower(), name)


def _ordered(runs: Sequence[RunData]) -> list[RunData]:
    rank = {name: i for i, name in enumerate(LAW_ORDER)}
    return sorted(runs, key=lambda run: rank.get(str(run.facts.law or run.name).lower(), len(rank)))


def _name(run: RunData) -> str:
    return law_label(str(run.facts.law or run.name))


def figure_base_position(runs: Sequence[RunData], *, title: str) -> Figure:
    """Base deflection b - b_d per axis (one panel per axis), every law overlaid (Figs. 5 and 7)."""
    runs = _ordered(runs)
    axis_names = runs[0].base_axis_names
    fig = Figure(figsize=(8, 2.4 * len(axis_names) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(axis_names), 1, sharex=True, squeeze=False)[:, 0]
    for run in runs:
        for j, ax in enumerate(axes):
            ax.plot(run.base_t_s, _MM * run.deflection_m[:, j], lw=1.0, label=_name(run))
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"b_{axis_names[j]} - b_d (mm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small", ncol=4)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title)
    return fig


def figure_task_error_inertial(runs: Sequence[RunData], *, title: str) -> Figure | None:
    """Task-space error in the inertial frame (Fig. 6): position (mm), quaternion error, elbow (rad), per law."""
    runs = [run for run in _ordered(runs) if run.task is not None]
    if not runs:
        return None
    fig = Figure(figsize=(3.6 * len(runs) + 1.0, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(3, len(runs), sharex=True, squeeze=False)
    for column, run in enumerate(runs):
        axes = list(grid[:, column])
        plot_task_errors(axes, run.task.t_s, run.task.inertial_frame)
        axes[0].set_title(_name(run))
        axes[2].set_xlabel("time (s)")
        for ax in axes:
            ax.legend(loc="upper right", fontsize="x-small")
    fig.suptitle(title)
    return fig


def write_report(out_dir: str | Path, bags: Sequence[str | Path], *, scenario: str) -> list[Path]:
    """Write the figures of an experiment's bags into ``out_dir/report``; the paths written."""
    from flexbase_control.study.simplified import figure3

    report = Path(out_dir) / "report"
    report.mkdir(parents=True, exist_ok=True)
    runs = [load_run(bag) for bag in bags]
    written: list[Path] = []
    target = report / "fig3_simplified.png"
    figure3(target)
    written.append(target)
    if runs:
        if scenario == "disturbance":
            fig = figure_base_position(runs, title="Fig. 5: base position, disturbance scenario (Section V)")
            target = report / "fig5_base_disturbance.png"
        else:
            fig = figure_base_position(runs, title="Fig. 7: base position, release scenario (Section VI)")
            target = report / "fig7_base_release.png"
        fig.savefig(target, dpi=DPI)
        written.append(target)
        fig = figure_task_error_inertial(runs, title=f"Fig. 6: task-space error in the inertial frame ({scenario})")
        if fig is not None:
            target = report / f"fig6_task_error_{scenario}.png"
            fig.savefig(target, dpi=DPI)
            written.append(target)
    return written
