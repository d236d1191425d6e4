# SPDX-License-Identifier: BSD-3-Clause
"""argparse types shared by the command lines: law lists and positive numbers, refused with a clear message."""

from __future__ import annotations

import argparse
import math

from flexbase_control.core.laws.params import LAW_NAMES


def parse_laws(text: str) -> list[str]:
    """'pa,lvd' -> ['pa', 'lvd'], refusing unknown names and duplicates."""
    laws = [name.strip().lower() for name in text.split(",") if name.strip()]
    unknown = [name for name in laws if name not in LAW_NAMES]
    if not laws or unknown:
        raise argparse.ArgumentTypeError(f"unknown law(s) {unknown} (known: {', '.join(LAW_NAMES)})")
    if len(set(laws)) != len(laws):
        raise argparse.ArgumentTypeError(f"a law is listed twice: {laws}")
    return laws


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_scheduler_argument(parser: argparse.ArgumentParser) -> None:
    """``--scheduler ADDRESS``: run the command's parallel work on a Dask distributed cluster (study.executor)."""
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the parallel work on the Dask distributed cluster of this scheduler "
                             "(e.g. tcp://host:8786; --jobs is then the cluster's worker threads); "
                             "default: --jobs local processes")
