"""Output paths of the subcommands, checked before any work: a run that plans or flies for
minutes and then cannot write its result has thrown the work away (one line, exit 2, instead)."""

from __future__ import annotations

from pathlib import Path


def _write_probe(path: Path, directory: bool) -> str | None:
    """Why nothing can be written at ``path`` (None: it can), found by writing: permission bits do
    not tell for root, nor on a read-only mount or a pseudo file system (/proc), and those fail only
    at the write, after the work.  A directory is probed with a temporary file in it, a file by
    opening it for appending (an existing one is not changed) or creating it and removing it."""
    import tempfile

    try:
        if directory:
            with tempfile.NamedTemporaryFile(dir=path, prefix=".uav-survey-probe-"):
                pass
        elif path.exists():
            with open(path, "ab"):
                pass
        else:
            with open(path, "xb"):
                pass
            path.unlink()
    except OSError as e:
        return e.strerror or type(e).__name__
    return None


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
    why = _write_probe(base, directory=True)
    if why:
        raise CliError(f"{option} {out}: {base} is not writable ({why})")
    return out


def check_output_file(path, option: str) -> Path:
    """A file to write: its directory must exist (nothing here makes it) and be writable, and the
    path must not be a directory."""
    from daemon.cli import CliError

    out = Path(path)
    if out.is_dir():
        raise CliError(f"{option} {out}: is a directory")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise CliError(f"{option} {out}: {'no directory' if not parent.exists() else 'not a directory:'} {parent}")
    why = _write_probe(out, directory=False)
    if why:
        raise CliError(f"{option} {out}: not writable ({why})")
    return out


def check_figure_file(path, option: str) -> Path:
    """``check_output_file``, and a file type matplotlib writes (it tells only when saving, after
    the work); no suffix is fine (matplotlib then writes PNG)."""
    from daemon.cli import CliError

    out = check_output_file(path, option)
    kind = out.suffix[1:].lower()
    if kind:
        from matplotlib.figure import Figure

        known = Figure().canvas.get_supported_filetypes()
        if kind not in known:
            raise CliError(f"{option} {out}: matplotlib cannot write .{kind} files (it writes {', '.join(sorted(known))})")
    return out


def check_file_name(name: str, what: str) -> str:
    """``name`` used as a file name inside an output directory: one path component."""
    from daemon.cli import CliError

    if not name or name in (".", "..") or "/" in name or "\0" in name:
        raise CliError(f"{what} {name!r}: cannot be a file name (it names the output files); set another name")
    return name
