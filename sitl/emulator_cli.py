"""Command-line glue of `uav-survey emulate` (the emulator engineer fills this in)."""

from __future__ import annotations


def add_emulate_arguments(parser) -> None:
    parser.add_argument("--mavlink", action="append", required=True, metavar="URL",
                        help="pymavlink URL to serve (repeatable): udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, tcpin:127.0.0.1:5760")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per real second")


def run_emulate(args, scenario) -> int:
    from daemon.cli import CliError

    raise CliError("emulate: the ArduPlane emulator is not built yet (issue 4)", status=1)
