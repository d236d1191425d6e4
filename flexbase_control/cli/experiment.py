# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-experiment``: run a scenario of the paper for several laws (flexbase_control.study.experiment)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.cli.args import parse_laws, positive_float
from flexbase_control.cli.errors import RunFailed, UserError, add_debug_flag, run_command
from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.analysis import compute_metrics, write_metrics_json
from flexbase_control.study.executor import open_executor
from flexbase_control.study.experiment import (
    SCENARIOS,
    ExperimentError,
    RunResult,
    Scenario,
    closed_bags,
    run_offline,
    run_offline_task,
)
from flexbase_control.study.outputs import prepare_out
from flexbase_control.study.progress import SimulatedTime
from flexbase_control.study.report import write_report
from flexbase_control.study.ros_runs import check_ros_options, run_ros
from flexbase_control.study.wording import metrics_line

PROG = "flexbase-experiment"
#: what the command writes into --out (what --overwrite removes)
OUTPUTS = (*LAW_NAMES, "metrics.json", "report")


def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-experiment."""
    parser = argparse.ArgumentParser(
        prog="flexbase-experiment",
        description="Run a scenario of the paper for several control laws; write DIR/<law>/bag and DIR/metrics.json. "
                    "Every file and option is checked before the first step.")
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
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true",
                          help="replace the run in an --out that holds one (its laws, metrics and figures)")
    existing.add_argument("--resume", action="store_true",
                          help="keep the laws an --out already holds, run the others and merge metrics.json")
    add_debug_flag(parser)
    return parser


def _report_run(result: RunResult) -> None:
    status = "DIVERGED" if result.diverged else "done"
    print(f"[{result.law}] {status}: {result.simulated_s:.2f} s simulated in {result.wall_s:.1f} s "
          f"(real-time factor {result.real_time_factor:.2f}) -> {result.bag}", flush=True)
    for note in result.notes:
        print(f"[{result.law}] {note}", flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-experiment``: 0, 2 for a mistake found before running, 1 when a run fails."""
    return run_command(PROG, _main, argv)


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # everything that can be known before the first step: the files, the duration, the options, --out
    scenario = Scenario.load(args.scenario, args.config)
    duration = scenario.duration_s(args.duration)
    for warning in scenario.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr, flush=True)
    if args.jobs < 1:
        raise UserError(f"--jobs: expected a positive number of worker processes, got {args.jobs}")
    if args.transport == "ros":
        check_ros_options(args.state, args.pacing)
    out: Path = args.out
    done = closed_bags(out, args.scenario) if args.resume else {}
    prepare_out(out, overwrite=args.overwrite, resume=args.resume, outputs=OUTPUTS,
                hint=", --resume to keep its laws and add others")
    laws = [law for law in args.laws if law not in done]
    for law in laws:  # a law begun but not finished (its bag not closed) is run again
        if (out / law).exists():
            print(f"[{law}] {out / law} holds no closed bag: running it again", flush=True)
            shutil.rmtree(out / law)
    for law in done:
        print(f"[{law}] kept from the earlier run: {done[law]}", flush=True)
    results: list[RunResult] = []
    try:
        results = _run(args, scenario, laws, duration)
    except ExperimentError as exc:
        raise RunFailed() from exc
    metrics = _merged_metrics(out, done)
    metrics.update({result.law: compute_metrics(result.bag) for result in results})
    write_metrics_json(metrics, out / "metrics.json")
    print(f"metrics: {out / 'metrics.json'}")
    for law, m in metrics.items():
        print(f"  {law:4s} {metrics_line(m)}")
    for law, m in metrics.items():
        for warning in m.get("warnings") or ():  # an incomplete bag, say: its figures are not the run's
            print(f"{PROG}: warning: [{law}] {warning}", file=sys.stderr, flush=True)
    if not args.no_report:
        bags = [done[law] for law in done] + [r.bag for r in results]
        for path in write_report(out, bags, scenario=args.scenario):
            print(f"figure: {path}")
    return 0


def _merged_metrics(out: Path, done: dict[str, Path]) -> dict:
    """The metrics of the laws kept by --resume: from the earlier metrics.json, else from their bags."""
    path = out / "metrics.json"
    earlier = json.loads(path.read_text()) if done and path.is_file() else {}
    return {law: earlier.get(law) or compute_metrics(bag) for law, bag in done.items()}


def _run(args: argparse.Namespace, scenario: Scenario, laws: list[str], duration: float) -> list[RunResult]:
    """Run the laws, one after the other or (offline, --jobs) in worker processes."""
    out: Path = args.out
    if args.transport == "offline" and args.jobs > 1 and len(laws) > 1:
        print(f"{len(laws)} laws, {args.scenario} scenario, {duration:.1f} s each, offline transport, "
              f"{args.state} state, {args.jobs} at a time ...", flush=True)
        with open_executor(args.jobs) as workers, SimulatedTime(duration * len(laws), "all laws") as meter:
            tasks = [(args.scenario, tuple(args.config), law, out, duration, args.state) for law in laws]

            def finished(result: RunResult) -> None:
                _report_run(result)
                meter.advance(result.simulated_s)

            return workers.map(run_offline_task, tasks, progress=finished)
    results = []
    for law in laws:
        print(f"[{law}] {args.scenario} scenario, {duration:.1f} s, {args.transport} transport, "
              f"{args.state} state ...", flush=True)
        with SimulatedTime(duration, f"[{law}]") as meter:
            if args.transport == "offline":
                result = run_offline(scenario, law, out, duration_s=duration, state_source=args.state,
                                     progress=meter.set)
            else:
                result = run_ros(scenario, law, out, duration_s=duration, state_source=args.state,
                                 pacing=args.pacing, progress=meter.set)
            meter.set(result.simulated_s)
        results.append(result)
        _report_run(result)
    return results


if __name__ == "__main__":
    sys.exit(main())
