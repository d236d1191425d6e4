# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-reproduce``: the command line of the paper's reproduction (flexbase_control.study.reproduce)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from flexbase_control.cli.args import add_scheduler_argument, parse_laws, positive_float
from flexbase_control.cli.errors import RunFailed, UserError, add_debug_flag, run_command
from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.paths import resolve_config
from flexbase_control.study.executor import ExecutorError, check_jobs, open_executor
from flexbase_control.study.experiment import ExperimentError, Scenario
from flexbase_control.study.friction import (
    FRICTION_DURATION_S,
    FRICTION_GRID_POINTS,
    FRICTION_STICTION_N,
    FRICTION_TARGET_S,
    FRICTION_TOLERANCE_NS_PER_M,
    FRICTION_VISCOUS_RANGE,
    ReproduceError,
    friction_comment,
    identify_friction,
    write_friction_to_config,
)
from flexbase_control.study.outputs import check_writable
from flexbase_control.study.reproduce import (
    DURATIONS_S,
    QUICK_DURATIONS_S,
    check_reproduction,
    reproduce,
    write_json,
)
from flexbase_control.study.results_doc import README_BEGIN, render_results, update_readme, verdict
from flexbase_control.study.wording import settling

PROG = "flexbase-reproduce"

# ---------------------------------------------------------------------------------------------
# command line

def _parse_laws(text: str) -> list[str]:
    return parse_laws(text)


def _non_negative_list(text: str) -> list[float]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {part!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {part}")
        values.append(value)
    return values


def _range(text: str) -> tuple[float, float]:
    values = _non_negative_list(text)
    if len(values) != 2 or not values[0] < values[1]:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH with 0 <= LOW < HIGH, got {text!r}")
    return values[0], values[1]


def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-reproduce (subcommands run and identify-friction)."""
    parser = argparse.ArgumentParser(
        prog="flexbase-reproduce",
        description="Reproduce the paper's comparison offline into DIR ('run', the default; --write-docs REPO_DIR "
                    "regenerates the repository's docs/results.md and README results block from it), or identify "
                    "the guide friction ('identify-friction').")
    commands = parser.add_subparsers(dest="command")
    run = commands.add_parser("run", help="run both scenarios, the claims and the sweeps; write the results")
    run.add_argument("--out", type=Path, default=Path("out/reproduce"), metavar="DIR")
    run.add_argument("--quick", action="store_true",
                     help=f"short runs ({QUICK_DURATIONS_S['release']:g} s / {QUICK_DURATIONS_S['disturbance']:g} s), "
                          "no sweeps")
    run.add_argument("--write-docs", type=Path, default=None, metavar="REPO_DIR",
                     help="also write REPO_DIR/docs/results.md and the results block of REPO_DIR/README.md (the only "
                          "files written outside DIR); not with --quick")
    run.add_argument("--laws", type=_parse_laws, default=list(LAW_NAMES), help="comma-separated (default: all four)")
    run.add_argument("--release-duration", type=positive_float, default=None, metavar="S")
    run.add_argument("--disturbance-duration", type=positive_float, default=None, metavar="S")
    run.add_argument("--no-sweeps", action="store_true")
    run.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N")
    run.add_argument("--config", action="append", default=[], metavar="YAML",
                     help="extra ROS parameter files for both scenarios (repeatable)")
    run.add_argument("--friction-record", type=Path, default=None, metavar="JSON",
                     help="the identification record to summarise (default: DIR/friction.json if present)")
    run.add_argument("--overwrite", action="store_true", help="replace the bags of an earlier run in DIR")
    run.add_argument("--render-only", type=Path, default=None, metavar="JSON",
                     help="rewrite the Markdown from a saved DIR/reproduction.json without running anything")
    add_scheduler_argument(run)
    add_debug_flag(run)
    ident = commands.add_parser("identify-friction", help="identify the guide friction from CI's settling time")
    ident.add_argument("--out", type=Path, default=Path("out/reproduce"), metavar="DIR")
    ident.add_argument("--stiction", type=float, default=FRICTION_STICTION_N, metavar="N",
                       help=f"the fixed stiction, N (default {FRICTION_STICTION_N:g})")
    ident.add_argument("--alternatives", type=_non_negative_list, default=[], metavar="N1,N2",
                       help="other stictions to identify the viscous friction for (identifiability study)")
    ident.add_argument("--viscous-range", type=_range, default=FRICTION_VISCOUS_RANGE, metavar="LOW,HIGH")
    ident.add_argument("--target", type=positive_float, default=FRICTION_TARGET_S, metavar="S")
    ident.add_argument("--grid-points", type=int, default=FRICTION_GRID_POINTS)
    ident.add_argument("--tolerance", type=positive_float, default=FRICTION_TOLERANCE_NS_PER_M, metavar="NS_PER_M")
    ident.add_argument("--duration", type=positive_float, default=FRICTION_DURATION_S, metavar="S")
    ident.add_argument("--no-predict", action="store_true", help="skip the other laws' settling times")
    ident.add_argument("--no-sensitivity", action="store_true")
    ident.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N")
    ident.add_argument("--config", action="append", default=[], metavar="YAML")
    ident.add_argument("--write-config", action="store_true",
                       help="write the identified friction into config/scenario_release.yaml (or --config-file)")
    ident.add_argument("--from-record", type=Path, default=None, metavar="JSON",
                       help="take an earlier DIR/friction.json instead of searching (with --write-config)")
    ident.add_argument("--config-file", type=Path, default=None, metavar="YAML",
                       help="the scenario file --write-config rewrites (default: the package's scenario_release.yaml)")
    add_scheduler_argument(ident)
    add_debug_flag(ident)
    return parser


def _command_line(argv: Sequence[str]) -> str:
    return "flexbase-reproduce " + " ".join(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-reproduce``; exit code 2 for a mistake found before running, 1 when a step fails."""
    return run_command(PROG, _main, argv)


def _main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("run", "identify-friction", "-h", "--help"):
        argv = ["run", *argv]
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_jobs(args.jobs)
    except ValueError as exc:
        parser.error(str(exc))
    say = lambda line: print(line, flush=True)  # noqa: E731
    if args.command == "identify-friction":
        return _main_identify(parser, args, argv, say)
    return _main_run(parser, args, argv, say)


def _main_identify(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str],
                   say: Callable[[str], None]) -> int:
    if args.grid_points < 2:
        parser.error(f"--grid-points: expected at least 2, got {args.grid_points}")
    if not (math.isfinite(args.stiction) and args.stiction >= 0):
        parser.error(f"--stiction: expected a finite number >= 0, got {args.stiction}")
    scenario = Scenario.load("release", args.config)
    scenario.duration_s(args.duration)
    check_writable(args.out)
    if args.from_record is not None:
        if not args.from_record.is_file():
            parser.error(f"--from-record: {args.from_record} not found")
        record = json.loads(args.from_record.read_text())
    else:
        say(f"identifying the guide friction: stiction {args.stiction:g} N fixed, viscous in "
            f"{list(args.viscous_range)} N s/m, CI's settling target {args.target:g} s")
        try:
            workers = open_executor(args.jobs, args.scheduler)
        except ExecutorError as exc:
            parser.error(str(exc))
        with workers:
            record = identify_friction(scenario, stiction_n=args.stiction, target_s=args.target,
                                       viscous_range=args.viscous_range, grid_points=args.grid_points,
                                       tolerance=args.tolerance, duration_s=args.duration,
                                       alternatives=args.alternatives, predict=not args.no_predict,
                                       sensitivity=not args.no_sensitivity, workers=workers, progress=say)
        record["command"] = _command_line(argv)
        say(f"wrote {write_json(record, args.out / 'friction.json')}")
    if "error" in record:
        raise UserError(f"identify-friction: {record['error']}", code=1)
    say(f"identified: viscous {record['viscous_ns_per_m']:.2f} N s/m at stiction {record['stiction_n']:g} N "
        f"(CI settling {settling(record['ci_settling_s'])})")
    if args.write_config:
        path = args.config_file or resolve_config("scenario_release.yaml")
        write_friction_to_config(path, record["viscous_ns_per_m"], record["stiction_n"], friction_comment(record))
        say(f"wrote the friction into {path}")
    return 0


def _main_run(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str],
              say: Callable[[str], None]) -> int:
    results = args.out / "results.md"
    friction_path = args.friction_record or (args.out / "friction.json")
    # everything that can be known before the first run
    if args.friction_record is not None and not args.friction_record.is_file():
        parser.error(f"--friction-record: {args.friction_record} not found")
    if args.write_docs is not None:
        if args.quick:
            parser.error("--write-docs: the repository's results come from a full run, not --quick")
        _check_repository(args.write_docs)
    check_writable(args.out)
    friction_record = json.loads(friction_path.read_text()) if friction_path.is_file() else None
    if args.render_only is not None:
        if not args.render_only.is_file():
            parser.error(f"--render-only: {args.render_only} not found")
        reproduction = json.loads(args.render_only.read_text())
    else:
        durations = dict(QUICK_DURATIONS_S if args.quick else DURATIONS_S)
        if args.release_duration is not None:
            durations["release"] = args.release_duration
        if args.disturbance_duration is not None:
            durations["disturbance"] = args.disturbance_duration
        for scenario in check_reproduction(args.out, laws=args.laws, durations=durations, extra_config=args.config,
                                           overwrite=args.overwrite):
            for warning in scenario.warnings:
                print(f"{PROG}: warning: {warning}", file=sys.stderr, flush=True)
        try:
            reproduction = reproduce(args.out, laws=args.laws, durations=durations,
                                     sweeps=not (args.quick or args.no_sweeps), jobs=args.jobs,
                                     extra_config=args.config, overwrite=args.overwrite, progress=say,
                                     scheduler=args.scheduler)
        except ExecutorError as exc:
            raise UserError(str(exc)) from None
        except (ExperimentError, ReproduceError) as exc:
            raise RunFailed() from exc
        reproduction["command"] = _command_line(argv)
        say(f"wrote {write_json(reproduction, args.out / 'reproduction.json')}")
    for claim in reproduction["claims"]:
        say(f"claim ({claim['claim']}): {verdict(claim['held']).strip('*')}: {claim['explanation']}")
    args.out.mkdir(parents=True, exist_ok=True)
    rendered = render_results(reproduction, friction_record)
    results.write_text(rendered, encoding="utf-8")
    say(f"wrote {results}")
    if args.write_docs is not None:
        target = args.write_docs / "docs" / "results.md"
        target.write_text(rendered, encoding="utf-8")
        say(f"wrote {target}")
        update_readme(args.write_docs / "README.md", rendered)
        say(f"updated the results section of {args.write_docs / 'README.md'}")
    return 0


def _check_repository(repo: Path) -> None:
    """Refuse a --write-docs directory that is not a flexbase_control checkout (docs/, README.md's results block)."""
    readme = repo / "README.md"
    if not (repo / "docs").is_dir() or not readme.is_file() or README_BEGIN not in readme.read_text(encoding="utf-8"):
        raise UserError(f"--write-docs: {repo} is not a flexbase_control repository (expected docs/ and a README.md "
                        f"with the {README_BEGIN} block)")


if __name__ == "__main__":
    sys.exit(main())
