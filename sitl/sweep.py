"""`uav-survey sweep`: parameter sweeps over the closed-loop simulator (filled in by issue 3's sweep work)."""

from __future__ import annotations


def add_sweep_arguments(parser) -> None:
    parser.add_argument("--set-range", dest="ranges", action="append", default=[], metavar="KEY=A:B:STEP",
                        help="the swept key (the contract spells it --set KEY=A:B:STEP)")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("-o", "--out", default="sweep-out")


def run_sweep(args, scenario) -> int:
    from daemon.cli import CliError

    raise CliError("sweep: not built yet", status=1)
