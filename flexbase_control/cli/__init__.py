# SPDX-License-Identifier: BSD-3-Clause
"""Command-line entry points (argparse only); nothing in the package imports this."""
