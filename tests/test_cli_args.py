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


@pytest.mark.parametrize("argv, option", [
    (["simulate", "--seed", "-1"], "--seed"),
    (["simulate", "--seed", "1.5"], "--seed"),
    (["feed", "dtu-paper", "--mavlink", "udpin:127.0.0.1:1", "--seed", "-1"], "--seed"),
    (["emulate", "dtu-paper", "--mavlink", "udpout:127.0.0.1:1", "--drop-item", "-1"], "--drop-item"),
    (["emulate", "dtu-paper", "--mavlink", "udpout:127.0.0.1:1", "--nack-item", "x"], "--nack-item"),
    (["sitl", "--instance", "-1"], "--instance"),
    (["sweep", "--set", "planner.milestones=4:6:1", "--runs", "0"], "--runs"),
    (["sweep", "--set", "planner.milestones=4:6:1", "--jobs", "0"], "--jobs"),
    (["sweep", "--set", "planner.milestones=4:6:1", "--jobs", "-2"], "--jobs"),
])
def test_negative_integers_are_refused_before_any_work(capsys, monkeypatch, argv, option):
    import sitl.emulator_cli
    import sitl.feed_cli
    import sitl.run
    import sitl.simulate
    import sitl.sweep

    def no_flight(*a, **kw):  # the old code flew first (exit 1), or ran the whole stack / sweep
        raise AssertionError("the simulation ran before the argument was checked")

    for module, name in ((sitl.simulate, "run_simulation"), (sitl.sweep, "run_jobs"), (sitl.run, "run_sitl"),
                         (sitl.feed_cli, "run_feed"), (sitl.emulator_cli, "run_emulate")):
        monkeypatch.setattr(module, name, no_flight)
    assert main(argv) == 2
    line = _one_line(capsys)
    assert f"{option}: " in line and ("must be >= " in line or "expected an integer" in line)
