"""A ``JSBSim`` executable for ArduPilot SITL, backed by the ``jsbsim`` package from PyPI.

ArduPilot's SIM_JSBSim starts a program named ``JSBSim`` and passes
``--nice=0.00000001`` (plus ``--suspend``, ``--simulation-rate=N``,
``--logdirectivefile=F``, ``--script=F``), and the command line of the pip
package refuses that ``--nice`` value.  This shim takes whatever ArduPilot
passes, drops the ``--nice`` option (its only effect is to yield the CPU
between frames, which the pip build does not need to stay in lock-step with
ArduPilot's socket protocol) and runs the package's own ``JSBSim`` entry point
with the rest, exit status passed through.

Target, in order: the command in ``$UAV_SURVEY_JSBSIM_TARGET`` (split like a
shell word list; used by the tests), the ``JSBSim`` console script of the
installed ``jsbsim`` distribution, a ``JSBSim`` on PATH that is not this shim.

Run as ``python -m sitl.jsbsim_shim ARGS``; :func:`write_wrapper` writes the
small ``JSBSim`` script that ArduPilot finds first on its PATH.
"""

from __future__ import annotations

import os
import shlex
import shutil
import stat
import subprocess
import sys
from pathlib import Path

TARGET_ENV = "UAV_SURVEY_JSBSIM_TARGET"
SHIM_MARK = "uav-survey JSBSim shim"
EXIT_NO_JSBSIM = 127


def filter_args(argv: list[str]) -> list[str]:
    """ArduPilot's JSBSim arguments -> those the pip JSBSim accepts (``--nice`` / ``--nice=X`` / ``--nice X`` removed)."""
    out: list[str] = []
    skip = False
    for i, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a == "--nice":
            # A separate numeric value belongs to it.
            nxt = argv[i + 1] if i + 1 < len(argv) else ""
            skip = _is_number(nxt)
            continue
        if a.startswith("--nice="):
            continue
        out.append(a)
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _entry_point():
    """The ``JSBSim`` console script of the installed jsbsim distribution, or None."""
    try:
        from importlib.metadata import entry_points
    except ImportError:  # pragma: no cover
        return None
    for ep in entry_points(group="console_scripts"):
        dist = getattr(ep, "dist", None)
        if ep.name == "JSBSim" and (dist is None or dist.metadata["Name"].lower() == "jsbsim"):
            return ep
    return None


def _other_jsbsim_on_path() -> str | None:
    here = os.environ.get("UAV_SURVEY_SHIM_DIR", "")
    path = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep) if p and p != here)
    exe = shutil.which("JSBSim", path=path)
    if exe is None:
        return None
    try:
        if SHIM_MARK in Path(exe).read_text(errors="ignore")[:400]:
            return None
    except OSError:
        pass
    return exe


def main(argv: list[str] | None = None) -> int:
    args = filter_args(list(sys.argv[1:] if argv is None else argv))
    target = os.environ.get(TARGET_ENV)
    if target:
        return subprocess.call([*shlex.split(target), *args])
    ep = _entry_point()
    if ep is not None:
        fn = ep.load()
        sys.argv = ["JSBSim", *args]
        try:
            rc = fn()
        except SystemExit as exc:
            rc = exc.code
        return int(rc or 0) if not isinstance(rc, str) else 1
    exe = _other_jsbsim_on_path()
    if exe is not None:
        return subprocess.call([exe, *args])
    print("JSBSim shim: no JSBSim found; install it with `pip install jsbsim` "
          "(the uav-survey `jsbsim` extra)", file=sys.stderr)
    return EXIT_NO_JSBSIM


def write_wrapper(directory: str | Path, python: str | None = None) -> Path:
    """Write an executable ``JSBSim`` in ``directory`` that runs this shim with ``python``; returns its path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    repo = Path(__file__).resolve().parents[1]
    exe = d / "JSBSim"
    exe.write_text(
        "#!/bin/sh\n"
        f"# {SHIM_MARK}: accepts ArduPilot's JSBSim arguments, runs the pip jsbsim package\n"
        f"UAV_SURVEY_SHIM_DIR={shlex.quote(str(d))}; export UAV_SURVEY_SHIM_DIR\n"
        f"PYTHONPATH={shlex.quote(str(repo))}${{PYTHONPATH:+:$PYTHONPATH}}; export PYTHONPATH\n"
        f"exec {shlex.quote(python or sys.executable)} -m sitl.jsbsim_shim \"$@\"\n"
    )
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return exe


if __name__ == "__main__":
    sys.exit(main())
