"""`uav-survey policy show|train` (the arbiter engineer fills this in)."""

from __future__ import annotations


def add_policy_arguments(parser) -> None:
    parser.add_argument("action", choices=("show", "train"))


def run_policy(args) -> int:
    from daemon.cli import CliError

    raise CliError("policy: the MDP arbiter is not built yet (issue 7)", status=1)
