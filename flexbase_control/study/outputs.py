# SPDX-License-Identifier: BSD-3-Clause
"""The output directory of a command (``--out``): checked before anything runs, so that nothing is lost.

An ``--out`` that holds files is refused unless the user says what to do with them:
``--overwrite`` removes what the command writes there (its own file names, nothing else), and
``--resume`` (flexbase-experiment) keeps it and adds to it. A directory that cannot be created or
written is refused before the first step, not after the results are computed.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path


class OutputError(ValueError):
    """An output directory that cannot be used, with the option, the path and why."""


def check_writable(out: Path, option: str = "--out") -> None:
    """Refuse ``out`` if it cannot be created or written; creates nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{option}: {out} is a file, not a directory")
    parent = out
    while not parent.exists():  # the nearest existing ancestor is where the directory will be made
        if parent.parent == parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{option}: cannot create {out}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option}: cannot write to {out}: {parent} is not writable")


def holds_files(out: Path) -> bool:
    """Whether ``out`` exists and is not empty."""
    return Path(out).is_dir() and any(Path(out).iterdir())


def prepare_out(out: Path, *, overwrite: bool, outputs: Iterable[str], resume: bool = False,
                option: str = "--out", hint: str = "", create: bool = True) -> None:
    """Check ``out`` before anything runs, then create it (unless not ``create``: its writer will).

    An ``out`` that holds files is refused unless ``overwrite`` (then the entries matching
    ``outputs``, glob patterns of what the command writes, are removed first) or ``resume``
    (kept as it is). ``hint`` is added to the refusal (the other options the command has).
    """
    out = Path(out)
    check_writable(out, option)
    if holds_files(out) and not resume:
        if not overwrite:
            raise OutputError(f"{option}: {out} exists and holds files (an earlier run?): nothing was run; "
                              f"give --overwrite to replace it{hint}, or a new {option}")
        for pattern in outputs:
            for entry in sorted(out.glob(pattern)):
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
    if not create:
        return
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{option}: cannot create {out}: {exc.strerror}") from None
