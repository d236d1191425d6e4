# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-experiment``: run a scenario of the paper for several laws (flexbase_control.study.experiment)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.cli.args import parse_laws, positive_float
from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.analysis import compute_metrics, write_metrics_json
from flexbase_control.study.executor import open_executor
from flexbase_control.study.experiment import (
    SCENARIOS,
    ExperimentError,
    RunResult,
    Scenario,
    run_offline,
    run_offline_task,
)
from flexbase_control.study.progress import SimulatedTime
from flexbase_control.study.report import write_report
from flexbase_control.study.ros_runs import run_ros


def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-experiment."""
    parser = argparse.ArgumentParser(
        prog="flexbase-experiment",
        description="Run a scenario of the paper for several control laws; write DIR/<law>/bag and DIR/metrics.json.")
    parser.add_argument("--scenario", choices=SCENARIOS, required=True)
    parser.add_argument("--laws", type=parse_laws, default=list(LAW_NAMES), help="comma-separated, e.g. pa,lvd,ivd,ci")
    parser.add_argument("--transport", choices=("offline", "ros"), default="offline")
    parser.add_argument("--duration", type=positive_float, default=None, metavar="S",
                        help="simulated seconds (default: the scenario preset's)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    parser.add_argument("--config", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter files, applied after the preset (repeatable)")
    parser.add_argument("--state", choices=("truth", "estimated"), default="estimated",
                        help="base and momentum state from the estimator (default) or the simulator's truth")
    parser.add_argument("--pacing", choices=("lockstep", "realtime"), default="lockstep",
                        help="ros transport: the sim bridge waits for every answer (repeatable, default) or runs "
                             "against the wall clock like hardware")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="offline transport: run N laws at a time in worker processes (default 1)")
    parser.add_argument("--no-report", action="store_true", help="skip the figures in DIR/report")
    return parser


def _report_run(result: RunResult) -> None:
    status = "DIVERGED" if result.diverged else "done"
    print(f"[{result.law}] {status}: {result.simulated_s:.2f} s simulated in {result.wall_s:.1f} s "
          f"(real-time factor {result.real_time_factor:.2f}) -> {result.bag}", flush=True)
    for note in result.notes:
        print(f"[{result.law}] {note}", flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-experiment``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        scenario = Scenario.load(args.scenario, args.config)
        duration = scenario.duration_s(args.duration)
    except ExperimentError as exc:
        parser.error(str(exc))
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out: cannot create {out}: {exc.strerror}")
    results: list[RunResult] = []
    if args.jobs < 1:
        parser.error(f"--jobs: expected a positive number of worker processes, got {args.jobs}")
    if args.transport == "offline" and args.jobs > 1 and len(args.laws) > 1:
        print(f"{len(args.laws)} laws, {args.scenario} scenario, {duration:.1f} s each, offline transport, "
              f"{args.state} state, {args.jobs} at a time ...", flush=True)
        try:
            with open_executor(args.jobs) as workers, SimulatedTime(duration * len(args.laws), "all laws") as meter:
                tasks = [(args.scenario, tuple(args.config), law, out, duration, args.state) for law in args.laws]

                def finished(result: RunResult) -> None:
                    _report_run(result)
                    meter.advance(result.simulated_s)

                results = workers.map(run_offline_task, tasks, progress=finished)
        except ExperimentError as exc:
            print(f"flexbase-experiment: error: {exc}", file=sys.stderr)
            return 1
    else:
        for law in args.laws:
            print(f"[{law}] {args.scenario} scenario, {duration:.1f} s, {args.transport} transport, "
                  f"{args.state} state ...", flush=True)
            try:
                with SimulatedTime(duration, f"[{law}]") as meter:
                    if args.transport == "offline":
                        result = run_offline(scenario, law, out, duration_s=duration, state_source=args.state,
                                             progress=meter.set)
                    else:
                        result = run_ros(scenario, law, out, duration_s=duration, state_source=args.state,
                                         pacing=args.pacing, progress=meter.set)
                    meter.set(result.simulated_s)
            except ExperimentError as exc:
                print(f"flexbase-experiment: error: {exc}", file=sys.stderr)
                return 1
            results.append(result)
            _report_run(result)
    metrics = {result.law: compute_metrics(result.bag) for result in results}
    write_metrics_json(metrics, out / "metrics.json")
    print(f"metrics: {out / 'metrics.json'}")
    for law, m in metrics.items():
        settle = m.get("base_settling_time_s")
        print(f"  {law:4s} settling {settle if settle is None else round(settle, 3)} s, peak deflection "
              f"{m.get('base_peak_deflection_m', float('nan')):.4f} m, max effort ratio "
              f"{m.get('max_effort_ratio', float('nan')):.2f}")
    if not args.no_report:
        for path in write_report(out, [r.bag for r in results], scenario=args.scenario):
            print(f"figure: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
