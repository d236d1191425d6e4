# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-recover-bag BAG_DIR [BAG_DIR ...]``: make the bags of a killed recorder readable again."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from flexbase_control.bag import BagError
from flexbase_control.bag.recovery import recover_bag


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of :func:`recover_bag`: ``flexbase-recover-bag BAG_DIR [BAG_DIR ...]``."""
    parser = argparse.ArgumentParser(prog="flexbase-recover-bag",
                                     description="Make rosbag2 MCAP bags of a killed recorder readable again.")
    parser.add_argument("bags", nargs="+", type=Path, help="bag directories")
    options = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    code = 0
    for bag in options.bags:
        try:
            print(recover_bag(bag))
        except (BagError, OSError) as exc:
            print(f"flexbase-recover-bag: error: {exc}", file=sys.stderr)
            code = 1
    return code


if __name__ == "__main__":
    sys.exit(main())
