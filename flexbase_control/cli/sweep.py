# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-sweep``: the command line of the gain sweeps in flexbase_control.study.sweep."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.cli.args import add_scheduler_argument, attach_values
from flexbase_control.cli.errors import UserError, add_debug_flag, run_command
from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.analysis import jsonable
from flexbase_control.study.executor import ExecutorError, check_jobs
from flexbase_control.study.experiment import SCENARIOS, Scenario
from flexbase_control.study.outputs import prepare_out
from flexbase_control.study.sweep import check_sweep_param, check_values, figure_sweep, run_sweep
from flexbase_control.study.wording import millimetres, ratio, settling

PROG = "flexbase-sweep"
#: what the command writes into --out (what --overwrite removes)
OUTPUTS = ("sweep.json", "sweep.png", "bags")


def parse_values(text: str) -> list[float]:
    """'0,1e-3, 2e-3' -> [0.0, 0.001, 0.002]; a clear error for anything that is not a number."""
    parts = [part.strip() for part in text.split(",")]
    if not any(parts):
        raise argparse.ArgumentTypeError("expected comma-separated numbers, got nothing")
    values = []
    for part in parts:
        if not part:
            raise argparse.ArgumentTypeError(f"empty entry in {text!r}")
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {part!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"not a finite number: {part!r}")
        values.append(value)
    return values


# ---------------------------------------------------------------------------------------------
# command line

def build_parser() -> argparse.ArgumentParser:
    """The command line of flexbase-sweep."""
    parser = argparse.ArgumentParser(
        prog="flexbase-sweep",
        description="Run the offline experiment over a range of one gain of one law (in parallel) and plot "
                    "settling time, peak effort ratio and task error against it: DIR/sweep.json, DIR/sweep.png.")
    parser.add_argument("--law", choices=LAW_NAMES, required=True)
    parser.add_argument("--param", required=True, metavar="NAME",
                        help="dotted gain name, e.g. pa.kp_s_per_kg, lvd.kb_n_per_m, ivd.d_b_ns_per_m")
    parser.add_argument("--values", type=parse_values, required=True, metavar="V1,V2,...")
    parser.add_argument("--scenario", choices=SCENARIOS, default="release")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds per run (default: the scenario preset's)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default: out/sweep-<law>-<param>)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                        help="worker processes (default: the number of cores)")
    parser.add_argument("--state", choices=("truth", "estimated"), default="truth",
                        help="base state from the simulator's truth (default) or the estimator")
    parser.add_argument("--config", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter files, applied after the preset (repeatable)")
    parser.add_argument("--no-linear", action="store_true", help="skip the linearised base-mode eigenvalues")
    parser.add_argument("--keep-bags", action="store_true", help="write a bag per value under DIR/bags")
    parser.add_argument("--overwrite", action="store_true", help="replace the sweep in an --out that holds one")
    add_scheduler_argument(parser)
    add_debug_flag(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``flexbase-sweep``; exit code 2 for a mistake found before running, 1 when nothing could run."""
    return run_command(PROG, _main, argv)


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(attach_values(argv, ("--values",)))
    try:
        check_sweep_param(args.law, args.param)
        values = check_values(args.param, args.values)
        check_jobs(args.jobs)
    except ValueError as exc:
        parser.error(str(exc))
    # everything that can be known before the first run: the files, the duration, --out
    scenario = Scenario.load(args.scenario, args.config)
    duration = scenario.duration_s(args.duration)
    for warning in scenario.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr, flush=True)
    out: Path = args.out or Path("out") / f"sweep-{args.law}-{args.param.replace('.', '-')}"
    prepare_out(out, overwrite=args.overwrite, outputs=OUTPUTS)
    print(f"[{args.law}] sweeping {args.param} over {values} in the {args.scenario} scenario, {duration:g} s each, "
          f"{args.state} state, {min(args.jobs, len(values))} process(es)", flush=True)
    try:
        result = run_sweep(scenario, args.law, args.param, values, duration_s=duration, state_source=args.state,
                           jobs=args.jobs, linear=not args.no_linear, bag_dir=out / "bags" if args.keep_bags else None,
                           progress=lambda line: print(line, flush=True), meter=f"[{args.law}] {args.param}",
                           scheduler=args.scheduler)
    except ExecutorError as exc:
        raise UserError(str(exc)) from None
    result["command"] = "flexbase-sweep " + " ".join(argv)
    target = out / "sweep.json"
    target.write_text(json.dumps(jsonable(result), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    figure = out / "sweep.png"
    figure_sweep(result).savefig(figure, dpi=110)
    best = result["best"]
    if best is None:
        print("no value was usable (every run diverged, reached a torque limit or did not settle)")
    else:
        print(f"best {args.param} = {best['value']:g}: settling {settling(best.get('base_settling_time_s'))}, "
              f"RMS deflection {millimetres(best.get('base_rms_deflection_m'))}, "
              f"peak effort ratio {ratio(best.get('max_effort_ratio'))}")
    print(f"wrote {target} and {figure}")
    errors = [p for p in result["points"] if p.get("error")]
    if len(errors) == len(result["points"]):
        raise UserError(f"no value could run: {errors[0]['error']}", code=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
