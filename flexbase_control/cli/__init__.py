"""Command-line entry points (argparse only); nothing in the package imports this."""
