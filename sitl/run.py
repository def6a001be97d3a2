"""`uav-survey sitl`: the whole stack as separate processes (the daemon engineer fills this in)."""

from __future__ import annotations


def add_sitl_arguments(parser) -> None:
    parser.add_argument("--vehicle", choices=("emulator", "arduplane"), default="emulator")
    parser.add_argument("--speedup", type=float, default=1.0)
    parser.add_argument("--zenoh", default=None, help="Zenoh endpoint the stack's peer listens on (default: a free loopback port)")
    parser.add_argument("--json", action="store_true")


def run_sitl(args, scenario) -> int:
    from daemon.cli import CliError

    raise CliError("sitl: the whole-stack runner is not built yet (issue 6)", status=1)
