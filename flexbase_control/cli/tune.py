# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-tune``: the command line of the gain tuning studies in flexbase_control.study.tune."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.cli.args import add_scheduler_argument, positive_float
from flexbase_control.cli.errors import add_debug_flag, run_command
from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.experiment import SCENARIOS, ExperimentError, Scenario
from flexbase_control.study.tune import (
    DEFAULT_OBJECTIVES,
    MAX_EFFORT_RATIO,
    MAX_TASK_ERROR_M,
    OBJECTIVES,
    Goals,
    TuneError,
    TuneSpec,
    best_figures_text,
    check_goals,
    check_ranges,
    default_ranges,
    parse_param_range,
    run_tune,
    write_outputs,
)


def _param(text: str):
    try:
        return parse_param_range(text)
    except TuneError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _objectives(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _count(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-tune."""
    parser = argparse.ArgumentParser(
        prog="flexbase-tune",
        description="Tune several gains of one law at once with an Optuna study (TPE, multi-objective, "
                    "constraints), on the nominal plant or robustly over sampled plant variants; resumable. "
                    "Writes DIR/gains.yaml (the best gains as a ROS parameter file), DIR/report.json and "
                    "DIR/report.md (Pareto front, importance of each gain, the best trial's figures).")
    parser.add_argument("--law", choices=LAW_NAMES, required=True)
    parser.add_argument("--scenario", choices=SCENARIOS, default="release")
    parser.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=LOW:HIGH[:log]",
                        help="a gain and its search range (repeatable; default: the law's own gains around the "
                             "scenario's values)")
    parser.add_argument("--trials", type=lambda t: _count(t, 1), required=True, metavar="N",
                        help="completed trials the study should have (a resumed study runs the rest)")
    parser.add_argument("--storage", default=None, metavar="URL",
                        help="an Optuna storage URL shared by several machines (e.g. postgresql://...); "
                             "default: the SQLite file DIR/study.db")
    parser.add_argument("--study", default=None, metavar="NAME", help="the study's name in the storage "
                        "(default: <law>-<scenario>[-robust<N>])")
    parser.add_argument("--jobs", type=lambda t: _count(t, 1), default=os.cpu_count() or 1, metavar="N",
                        help="trials in parallel in local worker processes (default: the number of cores; "
                             "1: in this process)")
    add_scheduler_argument(parser)
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    parser.add_argument("--duration", type=positive_float, default=None, metavar="S",
                        help="simulated seconds per run (default: the scenario preset's)")
    parser.add_argument("--state", choices=("truth", "estimated"), default="truth",
                        help="base state from the simulator's truth (default) or the estimator on the camera model")
    parser.add_argument("--variants", type=lambda t: _count(t, 0), default=0, metavar="N",
                        help="robust tuning: N plant variants sampled per trial (masses +-15 %%, spring +-10 %%, "
                             "guide friction +-50 %%, camera latency 0-3 ms); 0: the nominal plant only")
    parser.add_argument("--quantile", type=float, default=1.0, metavar="Q",
                        help="robust objective: the Q quantile over the runs of a trial (default 1: the worst)")
    parser.add_argument("--objectives", type=_objectives, default=DEFAULT_OBJECTIVES, metavar="A,B",
                        help=f"what to minimise, of {', '.join(OBJECTIVES)} (default: {','.join(DEFAULT_OBJECTIVES)})")
    parser.add_argument("--max-effort-ratio", type=positive_float, default=MAX_EFFORT_RATIO, metavar="R",
                        help=f"constraint: peak |tau_i| / limit_i in every run (default {MAX_EFFORT_RATIO:g})")
    parser.add_argument("--max-task-error", type=positive_float, default=1e3 * MAX_TASK_ERROR_M, metavar="MM",
                        help="constraint: max task position error in every run, mm "
                             f"(default {1e3 * MAX_TASK_ERROR_M:g})")
    parser.add_argument("--seed", type=lambda t: _count(t, 0), default=0, help="seed of the sampler and the variants")
    parser.add_argument("--config", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter files, applied after the preset (repeatable)")
    parser.add_argument("--no-linear", action="store_true", help="drop the stable-linearised-loop constraint")
    add_debug_flag(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-tune``; exit code 2 for a user's mistake, 1 when no trial was feasible."""
    return run_command("flexbase-tune", _main, argv)


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        scenario = Scenario.load(args.scenario, args.config)
        duration = scenario.duration_s(args.duration)
        ranges = check_ranges(args.law, args.param or default_ranges(scenario, args.law))
        goals = check_goals(Goals(tuple(args.objectives), args.quantile, args.max_effort_ratio,
                                  1e-3 * args.max_task_error))
    except (ExperimentError, TuneError) as exc:
        parser.error(str(exc))
    if not math.isfinite(args.quantile):
        parser.error("--quantile: expected a number in (0, 1]")
    spec = TuneSpec(scenario, args.law, ranges, args.trials, args.out, duration, args.state, args.variants, goals,
                    args.storage, args.study, args.seed, not args.no_linear)
    from flexbase_control.study.executor import ExecutorError, open_executor

    try:
        executor = open_executor(args.jobs, args.scheduler)
    except ExecutorError as exc:
        parser.error(str(exc))
    say = lambda line: print(line, flush=True)  # noqa: E731
    say(f"[{args.law}] tuning {', '.join(r.name for r in ranges)} in the {args.scenario} scenario: {args.trials} "
        f"trials of {duration:g} s, {args.variants} plant variants each, {args.state} state, on "
        f"{executor.description}; study {spec.name!r} in {spec.storage_url}")
    try:
        with executor:
            report = run_tune(spec, executor, progress=say)
    except KeyboardInterrupt:
        print(f"flexbase-tune: interrupted; the completed trials are kept in {spec.storage_url}: run the same "
              "command again to resume", file=sys.stderr)
        return 130
    except TuneError as exc:
        print(f"flexbase-tune: error: {exc}", file=sys.stderr)
        return 1
    command = "flexbase-tune " + " ".join(argv)
    written = write_outputs(report, spec, command)
    say(f"{report['trials_completed']} trials completed, {report['trials_feasible']} feasible, "
        f"{report['wall_s_this_run']:.0f} s wall")
    if report["best"] is None:
        print("flexbase-tune: no trial met the constraints", file=sys.stderr)
    else:
        say(f"best: trial {report['best']['number']}: "
            + ", ".join(f"{k} = {v:.5g}" for k, v in report["best"]["params"].items()))
        for line in best_figures_text(report):
            say(f"  {line}")
    say("wrote " + ", ".join(str(p) for p in written))
    return 0 if report["best"] is not None else 1


if __name__ == "__main__":
    sys.exit(main())
