"""Entry points of `uav-survey run` and `uav-survey status` (the daemon engineer fills these in)."""

from __future__ import annotations


def add_run_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="daemon config TOML")


def run_daemon(args) -> int:
    from daemon.cli import CliError

    raise CliError("run: the daemon is not built yet (issue 6)", status=1)


def add_status_arguments(parser) -> None:
    parser.add_argument("--vehicle", default="uav1")
    parser.add_argument("--zenoh", default="tcp/127.0.0.1:7447")


def run_status(args) -> int:
    from daemon.cli import CliError

    raise CliError("status: not built yet (issue 6)", status=1)
