"""Output paths of the subcommands, checked before any work: a run that plans or flies for
minutes and then cannot write its result has thrown the work away (one line, exit 2, instead)."""

from __future__ import annotations

import os
from pathlib import Path


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_dir(path, option: str) -> Path:
    """A directory to write into, made (with its parents) later: refused when it, or the nearest
    of its parents that exists, is no directory, or that one cannot be written to."""
    from daemon.cli import CliError

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"{option} {out}: exists and is not a directory")
    base = _nearest_existing(out)
    if not base.is_dir():
        raise CliError(f"{option} {out}: {base} is not a directory")
    if not os.access(base, os.W_OK | os.X_OK):
        raise CliError(f"{option} {out}: {base} is not writable")
    return out
