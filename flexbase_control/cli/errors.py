# SPDX-License-Identifier: BSD-3-Clause
"""How a command line ends on an error: one line for a user's mistake, the stack for a bug.

A mistake (a misspelled parameter, a folder that is not a bag, an ``--out`` that holds a run)
ends in ``<command>: error: <what>: <why>``, with a hint where there is one, and exit code 2
when it is found before anything ran (1 when a run had started). ``--debug``, or the
environment variable ``FLEXBASE_DEBUG=1``, adds the stack. Any other exception is a bug of
the package: its stack is shown and the user is asked to report it.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from collections.abc import Callable, Sequence

from flexbase_control.bag.messages import BagError
from flexbase_control.core.laws.params import LawParameterError
from flexbase_control.study.config import ConfigError
from flexbase_control.study.experiment import ExperimentError
from flexbase_control.study.friction import ReproduceError
from flexbase_control.study.outputs import OutputError
from flexbase_control.study.signals import AnalysisError
from flexbase_control.study.sweep import SweepError

#: the environment variable that shows the stack of every error, as --debug does
DEBUG_ENV = "FLEXBASE_DEBUG"
#: the errors that describe a user's mistake (their messages name the file, option or parameter)
USER_ERRORS: tuple[type[BaseException], ...] = (
    AnalysisError, BagError, ConfigError, ExperimentError, LawParameterError, OutputError, ReproduceError,
    SweepError)
#: the issue tracker a bug is reported to
REPORT_TO = "the flexbase_control maintainers (flexbase@example.com)"


class UserError(Exception):
    """A mistake a command line finds itself; ``code`` is its exit code (2: found before anything ran)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class RunFailed(Exception):
    """A user error raised while a run was under way (exit code 1): the cause is the original error."""


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """The ``--debug`` option every command line has."""
    parser.add_argument("--debug", action="store_true",
                        help=f"show the stack of an error (also: environment variable {DEBUG_ENV}=1)")


def debugging(argv: Sequence[str]) -> bool:
    """Whether the stack of an error is wanted: ``--debug`` on the command line, or FLEXBASE_DEBUG set."""
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def one_line(text: str) -> str:
    """A message on one line (a YAML or rcl error can span several)."""
    return " ".join(str(text).split())


def run_command(prog: str, body: Callable[[list[str]], int], argv: Sequence[str] | None = None) -> int:
    """Run ``body(argv)`` and turn its errors into the command's last line and exit code.

    A user's mistake (:data:`USER_ERRORS`, :class:`UserError`) prints ``prog: error: <message>``
    and returns 2, or 1 if it is wrapped in :class:`RunFailed` (found while running); anything
    else prints its stack and asks for a report (exit code 1). argparse's own exit passes through.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debugging(args)
    try:
        return body(args)
    except (UserError, RunFailed, *USER_ERRORS) as exc:
        code = exc.code if isinstance(exc, UserError) else 1 if isinstance(exc, RunFailed) else 2
        cause = exc.__cause__ if isinstance(exc, RunFailed) and exc.__cause__ is not None else exc
        if debug:
            traceback.print_exception(cause)
        print(f"{prog}: error: {one_line(cause)}", file=sys.stderr, flush=True)
        return code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        return 130
    except Exception as exc:  # a bug: the stack is what a report needs
        traceback.print_exc()
        print(f"{prog}: internal error: {one_line(exc) or type(exc).__name__}. This is a bug of flexbase_control: "
              f"please report it to {REPORT_TO}, with the command line and the lines above.",
              file=sys.stderr, flush=True)
        return 1
