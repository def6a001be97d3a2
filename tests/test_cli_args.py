"""The CLI's argument contract: bad input is ONE line on stderr and exit 2, found before any
work starts; no traceback.  Argument checks only (fast: nothing plans or flies here)."""

from __future__ import annotations

import json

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


@pytest.fixture
def no_sweep_runs(monkeypatch):
    import sitl.sweep

    def no_runs(*a, **kw):  # the old code started the workers (a bad value: BrokenProcessPool, exit 1)
        raise AssertionError("the sweep ran before its input was checked")

    monkeypatch.setattr(sitl.sweep, "run_jobs", no_runs)


@pytest.mark.parametrize("swept, needle", [
    ("planner.collision_risk_threshold=0.5:2:0.5", "planner.collision_risk_threshold: must be within (0, 1), got 1.0"),
    ("planner.milestones=4:e:1", "planner.milestones: expected A:B:STEP, three numbers"),
    ("planner.milestones=a:b:c", "planner.milestones: expected A:B:STEP, three numbers"),
    ("planner.milestones=0:nan:1", "planner.milestones: A:B:STEP must be finite"),
    ("planner.milestones=1:inf:1", "planner.milestones: A:B:STEP must be finite"),
    ("planner.milestones=6:4:1", "planner.milestones: expected A:B:STEP with A <= B and STEP > 0"),
    ("planner.milestones=4:6:0", "planner.milestones: expected A:B:STEP with A <= B and STEP > 0"),
    ("planner.milestones=0:1e5:1", "planner.milestones: 100001 values x 1 runs"),
    ("planner.milestones=0:1e308:1e-300", "planner.milestones: inf values"),
])
def test_sweep_ranges_and_every_swept_value_are_checked_first(capsys, tmp_path, no_sweep_runs, swept, needle):
    assert main(["sweep", "--set", swept, "-o", str(tmp_path / "out")]) == 2
    line = _one_line(capsys)
    assert needle in line, line
    assert not (tmp_path / "out").exists()


def test_sweep_points_times_runs_are_capped(capsys, tmp_path, no_sweep_runs):
    from sitl.sweep import MAX_SWEEP_RUNS

    assert main(["sweep", "--set", "planner.milestones=1:200:1", "--runs", "10", "-o", str(tmp_path)]) == 2
    assert f"200 values x 10 runs = 2000 runs; at most {MAX_SWEEP_RUNS} in one sweep" in _one_line(capsys)


@pytest.mark.parametrize("out, needle", [("file", "exists and is not a directory"), ("file/sub", "is not a directory"),
                                         ("/proc/sweep", "/proc is not writable")])
def test_sweep_output_that_cannot_be_a_directory_is_refused_first(capsys, tmp_path, no_sweep_runs, out, needle):
    (tmp_path / "file").write_text("")
    assert main(["sweep", "--set", "planner.milestones=4:6:1", "-o", str(tmp_path / out)]) == 2
    line = _one_line(capsys)
    assert line.startswith(f"uav-survey: -o {tmp_path / out}: ") and needle in line


@pytest.mark.parametrize("argv, needle", [
    (["plan", "-o", "{tmp}"], "-o {tmp}: is a directory"),
    (["plan", "-o", "{tmp}/missing/plan.json"], "-o {tmp}/missing/plan.json: no directory {tmp}/missing"),
    (["plan", "--plot", "{tmp}/plan.xyz"], "--plot {tmp}/plan.xyz: matplotlib cannot write .xyz files"),
    (["plan", "--plot", "{tmp}/file/plan.png"], "--plot {tmp}/file/plan.png: not a directory: {tmp}/file"),
    (["plan", "--out-dir", "{tmp}/file"], "--out-dir {tmp}/file: exists and is not a directory"),
    (["plan", "--out-dir", "{tmp}/file/sub"], "--out-dir {tmp}/file/sub: {tmp}/file is not a directory"),
    (["plan", "--set", "name=a/b", "--out-dir", "{tmp}/out"], "--out-dir: the scenario's name 'a/b': cannot be a file name"),
    (["plan", "--set", "name=..", "--out-dir", "{tmp}/out"], "--out-dir: the scenario's name '..': cannot be a file name"),
    (["simulate", "--plot", "{tmp}/flight.xyz"], "--plot {tmp}/flight.xyz: matplotlib cannot write .xyz files"),
    (["simulate", "--plot", "{tmp}/missing/flight.png"], "--plot {tmp}/missing/flight.png: no directory {tmp}/missing"),
    # Where the permission bits may say yes (root) and the write fails: /proc takes no new files.
    (["simulate", "--plot", "/proc/flight.png"], "--plot /proc/flight.png: not writable"),
    (["plan", "-o", "/proc/plan.json"], "-o /proc/plan.json: not writable"),
    (["plan", "--out-dir", "/proc/out"], "--out-dir /proc/out: /proc is not writable"),
])
def test_plan_and_simulate_outputs_are_checked_before_planning(capsys, tmp_path, monkeypatch, argv, needle):
    import sitl.simulate

    def no_work(*a, **kw):  # the old code planned / flew, then failed writing: internal error, exit 1
        raise AssertionError("planned or flew before the output was checked")

    monkeypatch.setattr(sitl.simulate, "plan_for", no_work)
    monkeypatch.setattr(sitl.simulate, "run_simulation", no_work)
    (tmp_path / "file").write_text("")
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    # The name is known once the scenario is loaded: its warnings (dtu-paper has one) come first.
    *warnings, line = err.strip().splitlines()
    assert all(w.startswith("warning: ") for w in warnings) and (not warnings or "name=" in argv[2]), err
    assert line.startswith(f"uav-survey: {needle.format(tmp=tmp_path)}"), line
    assert "Traceback" not in err


@pytest.mark.parametrize("argv, needle", [
    (["--vehicle", "a/b", "--once"], "uav-survey status: argument --vehicle: vehicle id 'a/b' is not a valid Zenoh key chunk"),
    (["--vehicle", "a*"], "uav-survey status: argument --vehicle: vehicle id 'a*' is not a valid Zenoh key chunk"),
    (["--vehicle", "", "--command", "pause"], "uav-survey status: argument --vehicle: vehicle id '' is not a valid Zenoh key chunk"),
    (["--duration", "nan"], "uav-survey status: argument --duration: must be a finite number > 0, got 'nan'"),
    (["--duration", "-1"], "uav-survey status: argument --duration: must be a finite number > 0, got '-1'"),
    (["--duration", "0"], "uav-survey status: argument --duration: must be a finite number > 0, got '0'"),
])
def test_status_vehicle_and_duration_are_checked_before_connecting(capsys, monkeypatch, argv, needle):
    import daemon.status

    def no_session(*a, **kw):  # the old code followed a key that never comes, or failed inside Zenoh (exit 1)
        raise AssertionError("connected before the arguments were checked")

    monkeypatch.setattr(daemon.status, "run_status_view", no_session)
    monkeypatch.setattr(daemon.status, "send_command", no_session)
    monkeypatch.setattr("zenoh.open", no_session)
    assert main(["status", *argv]) == 2
    assert _one_line(capsys).startswith(needle)


@pytest.mark.parametrize("argv, needle", [
    (["show", "--states", "-1"], "uav-survey policy: argument --states: must be >= 1, got -1"),
    (["show", "--states", "0"], "uav-survey policy: argument --states: must be >= 1, got 0"),
    (["show", "--iterations", "5"], "uav-survey: policy show: --iterations is for policy train only"),
    (["show", "--out", "p.json"], "uav-survey: policy show: --out is for policy train only"),
    (["show", "--workers", "2"], "uav-survey: policy show: --workers is for policy train and compare only"),
    (["compare", "--states", "3"], "uav-survey: policy compare: --states is for policy show only"),
    (["train", "--policy", "p.json"], "uav-survey: policy train: --policy is for policy show and compare only"),
    # Counts and times of train / compare (0 candidates, 0 scenarios, a nan rollout length ran on).
    (["train", "--population", "0"], "uav-survey policy: argument --population: must be >= 1, got 0"),
    (["train", "--train", "0"], "uav-survey policy: argument --train: must be >= 1, got 0"),
    (["train", "--validation", "0"], "uav-survey policy: argument --validation: must be >= 1, got 0"),
    (["train", "--repeats", "0"], "uav-survey policy: argument --repeats: must be >= 1, got 0"),
    (["train", "--iterations", "-1"], "uav-survey policy: argument --iterations: must be >= 0, got -1"),
    (["train", "--seed", "-1"], "uav-survey policy: argument --seed: must be >= 0, got -1"),
    (["train", "--max-time", "nan"], "uav-survey policy: argument --max-time: must be a finite number > 0"),
    (["compare", "--scenarios", "0"], "uav-survey policy: argument --scenarios: must be >= 1, got 0"),
    (["compare", "--workers", "0"], "uav-survey policy: argument --workers: must be >= 1, got 0"),
])
def test_policy_options_are_checked_for_the_action(capsys, monkeypatch, argv, needle):
    import sitl.policy_cli

    def no_work(*a, **kw):  # the old code showed the policy (exit 0) or trained / compared, ignoring the option
        raise AssertionError("the action ran with an option it is not for")

    for name in ("_show", "_train", "_compare"):
        monkeypatch.setattr(sitl.policy_cli, name, no_work)
    assert main(["policy", *argv]) == 2
    assert _one_line(capsys).startswith(needle)


def test_policy_defaults_still_reach_the_action(monkeypatch):
    import sitl.policy_cli

    seen = {}
    monkeypatch.setattr(sitl.policy_cli, "_show", lambda a: seen.update(vars(a)) or 0)
    assert main(["policy", "show", "--all"]) == 0
    assert seen["states"] == 25 and seen["all"] is True and seen["policy"] is None and seen["state_index"] is None


def test_policy_train_json_prints_the_validation_table_as_json_alone(capsys, monkeypatch, tmp_path):
    """train --json was accepted (its help: 'compare/train: print the comparison as JSON') and
    ignored: the rich table was printed.  Now stdout is one JSON object, the other lines on stderr."""
    import sitl.policy_train
    from autonomy.mdp import load_policy

    run = {"collisions": 0, "clearance_violations": 0, "coverage_fraction": 0.9, "path_length_m": 2000.0,
           "completed": True, "score": 1.0}
    result = sitl.policy_train.TrainResult(policy=load_policy(None), validation={"rules": [run], "mdp": [run]})
    monkeypatch.setattr(sitl.policy_train, "train", lambda cfg, progress=None, log=None: result)
    out = tmp_path / "p.json"
    assert main(["policy", "train", "--json", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("{")  # the JSON alone: the progress bar is on stderr
    doc = json.loads(captured.out)
    assert [r["arbiter"] for r in doc["table"]] == ["rules", "mdp"] and doc["policy"] == str(out)
    assert f"policy: {out}" in captured.err and out.exists()


@pytest.mark.parametrize("argv, needle", [
    # Opened at start, a bad URL was an internal error (ValueError; OverflowError for the port).
    (["emulate", "dtu-paper", "--mavlink", "bogus"], "uav-survey emulate: argument --mavlink: bad MAVLink URL 'bogus'"),
    (["emulate", "dtu-paper", "--mavlink", "udpout:127.0.0.1:99999"], "uav-survey emulate: argument --mavlink: bad MAVLink URL"),
    (["emulate", "dtu-paper", "--mavlink", "udpout:127.0.0.1:1", "--reboot-at", "-1"], "uav-survey emulate: argument --reboot-at"),
    (["emulate", "dtu-paper", "--mavlink", "udpout:127.0.0.1:1", "--boot-s", "nan"], "uav-survey emulate: argument --boot-s"),
    # pymavlink took a bare word for a serial device and retried opening it every second, for ever.
    (["feed", "dtu-paper", "--mavlink", "bogus"], "uav-survey feed: argument --mavlink: bad MAVLink URL 'bogus'"),
    (["feed", "dtu-paper", "--mavlink", "tcp:localhost:0"], "uav-survey feed: argument --mavlink: bad MAVLink URL"),
    # The daemon's config refuses a space in its id: a feed publishing under one reached no daemon.
    (["feed", "dtu-paper", "--mavlink", "udpin:127.0.0.1:1", "--vehicle-id", "uav 1"],
     "uav-survey feed: argument --vehicle-id: vehicle id 'uav 1' is not a valid Zenoh key chunk"),
    # The daemon's config refuses clock_scale > 1000: the stack started, then failed (exit 1).
    (["sitl", "--speedup", "1e9"], "uav-survey sitl: argument --speedup: must be a number in (0, 1000]"),
    (["sitl", "--zenoh", "bogus"], "uav-survey sitl: argument --zenoh: endpoint must look like"),  # was internal ZenohSettingsError
])
def test_link_urls_and_speedups_are_checked_before_anything_opens(capsys, monkeypatch, argv, needle):
    import sitl.emulator
    import sitl.feed

    def nothing_opens(*a, **kw):
        raise AssertionError("a link, a session or the stack was opened before the argument was checked")

    monkeypatch.setattr(sitl.emulator, "ArduPlaneEmulator", nothing_opens)
    monkeypatch.setattr(sitl.feed, "run_sensor_feed", nothing_opens)
    monkeypatch.setattr("zenoh.open", nothing_opens)
    assert main(argv) == 2
    assert _one_line(capsys).startswith(needle)


def test_a_serial_device_is_a_feed_url_not_an_emulator_one():
    from daemon.config import EMULATOR_URL_SCHEMES, FEED_URL_SCHEMES, pymavlink_url_problem

    assert pymavlink_url_problem("/dev/ttyUSB0", FEED_URL_SCHEMES, serial_ok=True) is None
    assert pymavlink_url_problem("/dev/ttyUSB0,57600", FEED_URL_SCHEMES, serial_ok=True) is None
    assert "baud" in pymavlink_url_problem("/dev/ttyUSB0,fast", FEED_URL_SCHEMES, serial_ok=True)
    assert pymavlink_url_problem("udpin::14550", EMULATOR_URL_SCHEMES) is None
    assert pymavlink_url_problem("udpout:localhost:14550", EMULATOR_URL_SCHEMES) is None
    assert "bad MAVLink URL" in pymavlink_url_problem("/dev/ttyUSB0", EMULATOR_URL_SCHEMES)  # it serves no serial port


def test_the_write_probe_leaves_no_file_and_changes_no_existing_one(tmp_path):
    """Outputs are probed by writing (daemon.outputs._write_probe): a new path is created and
    removed, an existing file opened for appending keeps its bytes and its modification time."""
    import os

    from daemon.outputs import check_output_dir, check_output_file

    check_output_file(tmp_path / "new.json", "-o")
    assert not (tmp_path / "new.json").exists()
    old = tmp_path / "old.json"
    old.write_text("kept")
    os.utime(old, (1_000_000_000, 1_000_000_000))
    check_output_file(old, "-o")
    assert old.read_text() == "kept" and old.stat().st_mtime == 1_000_000_000
    check_output_dir(tmp_path / "a" / "b", "-o")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]
