# SPDX-License-Identifier: BSD-3-Clause
"""argparse types shared by the command lines: law lists and positive numbers, refused with a clear message."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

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


def attach_values(argv: Sequence[str], options: Sequence[str]) -> list[str]:
    """``--values -1,0.1`` as ``--values=-1,0.1``: argparse takes a value that starts with '-' for an option.

    Only for ``options`` whose values are lists of numbers, so that the number's own check says
    what is wrong with it (a negative gain) instead of argparse's "expected one argument".
    """
    out, tokens = [], list(argv)
    i = 0
    while i < len(tokens):
        token = tokens[i]
        if token in options and i + 1 < len(tokens) and tokens[i + 1][:1] == "-" and tokens[i + 1][1:2].isdigit():
            out.append(f"{token}={tokens[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def add_scheduler_argument(parser: argparse.ArgumentParser) -> None:
    """``--scheduler ADDRESS``: run the command's parallel work on a Dask distributed cluster (study.executor)."""
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the parallel work on the Dask distributed cluster of this scheduler "
                             "(e.g. tcp://host:8786; --jobs is then the cluster's worker threads); "
                             "default: --jobs local processes")
