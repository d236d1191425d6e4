# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-analyze``: the metrics and figures of recorded bags (flexbase_control.study.analysis)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flexbase_control.bag.reader import check_bag_path
from flexbase_control.cli.errors import add_debug_flag, run_command
from flexbase_control.study.analysis import (
    FACT_KEYS,
    OPTION_KEYS,
    SCENARIOS,
    bag_name,
    load_run,
    metrics_from_run,
    write_metrics_json,
)
from flexbase_control.study.estimator_errors import format_table, run_estimator_errors
from flexbase_control.study.figures import save_run_figures
from flexbase_control.study.outputs import prepare_out
from flexbase_control.study.wording import millimetres, settling

PROG = "flexbase-analyze"
#: what the command writes into --out (what --overwrite removes): the metrics and the figures
OUTPUTS = ("metrics.json", "*.png")

# ---------------------------------------------------------------------------------------------
# command line

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexbase-analyze",
        description="Metrics (DIR/metrics.json, keyed by law) and figures from rosbag2 bags with the "
                    "flexbase_control contract topics. Options supply scenario facts a bag lacks "
                    "(a bag from ros2 bag record on a real robot) and override those it carries.")
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="rosbag2 bag directories (or .mcap/.db3 files)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument("--law", help="name of the law (default: from the bag, else the bag's name)")
    parser.add_argument("--scenario", choices=SCENARIOS)
    parser.add_argument("--model", dest="model_file", metavar="MJCF", help="robot model file or shipped name")
    parser.add_argument("--q-desired", dest="q_desired_rad", metavar="LIST",
                        help="desired arm joint positions, rad (JSON list or comma-separated)")
    parser.add_argument("--b-rest", dest="b_rest_m", metavar="LIST",
                        help="spring rest point b_d, m (nb values)")
    parser.add_argument("--base-axes", dest="base_axes", metavar="JSON", help="base axes S, 3 x nb (JSON)")
    parser.add_argument("--effort-limits", dest="effort_limits_nm", metavar="LIST",
                        help="joint torque limits, N m")
    parser.add_argument("--stiffness", metavar="JSON", help="spring configuration (JSON), for the rest point")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--t-start", dest="t_start_s", type=float, metavar="S",
                       help="excitation start, s, in the bag's header-stamp clock")
    start.add_argument("--t-start-after-first", dest="t_start_after_first_s", type=float, metavar="S",
                       help="excitation start, s after the first base sample (for wall-clock stamps)")
    parser.add_argument("--diverged", choices=("true", "false"))
    parser.add_argument("--noise-floor", dest="noise_floor_m", type=float, metavar="M",
                        help="noise floor for the log-decrement peaks, m (default: estimated)")
    parser.add_argument("--no-figures", action="store_true", help="write metrics.json only")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the metrics and figures of an --out that holds an earlier analysis")
    add_debug_flag(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``flexbase-analyze BAG... --out DIR``: write DIR/metrics.json and per-bag PNG figures."""
    return run_command(PROG, _main, argv)


def _main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    option_keys = FACT_KEYS + OPTION_KEYS
    overrides = {k: v for k, v in vars(args).items() if k in option_keys and v is not None}
    out_dir = Path(args.out)
    # before any metric is computed: every bag is a bag, and --out can take the results
    for bag in args.bags:
        check_bag_path(bag)
    # created with the first result: a bag that turns out unreadable leaves nothing behind
    prepare_out(out_dir, overwrite=args.overwrite, outputs=OUTPUTS, create=False)
    results: dict[str, dict[str, Any]] = {}
    for bag in args.bags:
        run = load_run(bag, overrides)
        metrics = metrics_from_run(run)
        key = run.name
        if key in results:
            key = f"{run.name} ({bag_name(run.bag_path)})"
            metrics["warnings"].append(f"law {run.name!r} appears in several bags; keyed as {key!r}")
        results[key] = metrics
        # the estimate against the truth, per phase, where the bag has both (study/estimator_errors.py)
        metrics["estimator_errors"] = run_estimator_errors(run, metrics)
        if metrics["estimator_errors"] is not None:
            print(f"{key}: estimator errors (RMS)\n{format_table(metrics['estimator_errors'])}")
        if not args.no_figures:
            metrics["figures"] = [p.name for p in save_run_figures(run, metrics, out_dir, key)]
        for warning in metrics["warnings"]:
            print(f"{bag}: warning: {warning}", file=sys.stderr)
        print(f"{key}: settling {settling(metrics['base_settling_time_s'])}, peak deflection "
              f"{millimetres(metrics['base_peak_deflection_m'])}, source {metrics['source_topic']}")
    target = write_metrics_json(results, out_dir / "metrics.json")
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
