# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-simplified``: the paper's simplified two-mass case (Fig. 3) as a CSV and a figure."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.study.simplified import SimplifiedParameterError, SimplifiedParams, figure3, write_csv

MAX_CLI_DURATION_S = 3600.0
CSV_NAME = "simplified.csv"
PNG_NAME = "simplified.png"
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexbase-simplified",
        description="Simulate the paper's simplified two-mass case (Section II) and draw Fig. 3.")
    parser.add_argument("--out", required=True, type=Path, help="output directory (created if needed)")
    parser.add_argument("--kp", type=float, default=0.1, help="base-damping gain K_p in s/kg (default 0.1)")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated time in s (default 10)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console script: write OUT/simplified.csv (1 kHz, given K_p) and OUT/simplified.png (Fig. 3)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and 0 < args.duration <= MAX_CLI_DURATION_S):
        parser.error(f"--duration: must be positive, finite and at most {MAX_CLI_DURATION_S:g} s, "
                     f"got {args.duration}")
    if not math.isfinite(args.kp):
        parser.error(f"--kp: must be finite, got {args.kp}")
    try:
        params = SimplifiedParams(gain_kp=args.kp)
    except SimplifiedParameterError as err:
        parser.error(f"--kp: {err}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        csv_path, png_path = args.out / CSV_NAME, args.out / PNG_NAME
        # Fail on an unwritable directory before spending time on the simulation.
        with open(csv_path, "w"):
            pass
    except OSError as err:
        parser.error(f"--out: cannot write to {args.out}: {err}")
    damped, _ = figure3(png_path, params, args.duration)
    write_csv(damped, csv_path)
    print(f"wrote {csv_path} and {png_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
