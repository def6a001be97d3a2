"""The CLI's argument contract: bad input is ONE line on stderr and exit 2, found before any
work starts; no traceback.  Argument checks only (fast: nothing plans or flies here)."""

from __future__ import annotations

import pytest

from daemon.cli import build_parser, main


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("argv, sub, needle", [
    (["plan", "--format", "kml"], "plan", "--format: invalid choice"),
    (["simulate", "--reaction-s", "abc"], "simulate", "--reaction-s: invalid float value"),
    (["policy", "nope"], "policy", "invalid choice: 'nope'"),
    (["nope"], "", "invalid choice: 'nope'"),
    ([], "", "required: command"),
    (["plan", "--no-such-option"], "plan", "unrecognized arguments: --no-such-option"),
])
def test_argparse_errors_are_one_line_naming_the_subcommand(capsys, argv, sub, needle):
    assert main(argv) == 2
    line = _one_line(capsys)
    prog = f"uav-survey {sub}".strip()
    assert line.startswith(f"{prog}: ") and needle in line and line.endswith(f"(see {prog} --help)")


@pytest.mark.parametrize("argv", [["plan", "x", "--debug"], ["--debug", "plan", "x"], ["plan", "--debug", "-v", "x"]])
def test_debug_and_verbose_are_accepted_before_and_after_the_subcommand(argv):
    args = build_parser().parse_args(argv)
    assert args.debug is True and args.command == "plan" and args.scenario == "x"


def test_verbose_after_the_subcommand_counts():
    ap = build_parser()
    assert ap.parse_args(["plan", "-vv"]).verbose == 2
    assert ap.parse_args(["-v", "plan"]).verbose == 1
    assert ap.parse_args(["plan"]).verbose == 0 and ap.parse_args(["plan"]).debug is False


def test_help_is_exit_0(capsys):
    assert main(["plan", "--help"]) == 0
    assert "usage: uav-survey plan" in capsys.readouterr().out
