"""End to end: `uav-survey sitl` on dtu-paper (emulator, feed, daemon as processes) against `simulate`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_sitl_dtu_paper_matches_simulate(tmp_path):
    """The whole stack flies what the in-process simulator flies: completed, no collision, the
    coverage within 3 points, and the detections really reach the daemon (the pop-up building
    at 60 s must be a track: a feed that never arrives flew this test into it once).  The run goes
    on around the hold until 30 s after the head-on aircraft (150 s), which the daemon must dodge
    there: measured 95.4% / 96.6% coverage (simulate 95.4%), min separation 3.1 m, 2-4 local replans.

    Speed-up 2, not 5: at 5x every wall-clock delay of the stack (upload and verify ~25 ms,
    asyncio and process scheduling) is five times longer in simulated time, and a 2 s head-on
    encounter does not survive that.  Measured on a39ac7e + the feed at the simulated sensor
    rate: 5x collided in 1 of 5 runs (the aircraft, -8.3 m); 2x in 0 of 3 (min separation
    2.6-6.1 m, 94.5-95.6% coverage, 94 s a run).  Before the feed kept its rate in simulated
    time (2 Hz of simulated time at 5x), 5x collided with a building after the head-on escape
    in 2 of 5 runs of the previous session's code."""
    env = dict(os.environ, TMPDIR=str(tmp_path))
    run = lambda *a: subprocess.run([sys.executable, "-m", "daemon.cli", *a], cwd=str(ROOT), capture_output=True,  # noqa: E731
                                    text=True, timeout=400, env=env)
    r = run("sitl", "dtu-paper", "--speedup", "2", "--json", "--keep-logs", str(tmp_path / "logs"))
    assert r.returncode == 0, r.stderr[-2000:]
    # Judged against the world the feed realised: its mission clock and its spawn of the aircraft.
    from sitl.feed import read_truth_log

    anchor, spawns = read_truth_log(tmp_path / "logs" / "truth.jsonl")
    assert anchor is not None and list(spawns) == ["sphere-5"] and 150.0 <= spawns["sphere-5"].t_s < 151.0
    assert "feed wrote no mission clock" not in r.stderr
    assert (tmp_path / "logs" / "track.csv").stat().st_size > 0
    rep = json.loads(r.stdout)
    sim = json.loads(run("simulate", "dtu-paper", "--json").stdout)
    assert rep["collisions"] == 0
    assert rep["replans"]["local"] >= 1  # the head-on aircraft, met on the hold circle
    events = [json.loads(line) for line in (tmp_path / "logs" / "events.jsonl").read_text().splitlines()]
    assert sum(e.get("kind") == "replan" for e in events) >= sum(rep["replans"].values())  # every replan, kept
    assert rep["completed"]
    # 10 Hz of detection messages in simulated time for the whole flight (~182 s from take-off)
    assert rep["feed_messages_ok"] > 1500
    assert abs(rep["coverage_fraction"] - sim["coverage_fraction"]) <= 0.03
    assert set(sim) - {"decisions"} <= set(rep) | {"planned_length_m"}
    assert not list(tmp_path.glob("uav-survey-sitl-*"))  # a finished run leaves no directory behind


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _gone(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.slow
def test_sigterm_stops_the_whole_stack(tmp_path):
    """SIGTERM (timeout(1), CI, systemd) stops `uav-survey sitl` as Ctrl-C does: the emulator, feed
    and daemon (sessions of their own, which no signal to the runner reaches) are stopped, the
    exit status is 128 + 15, and the logs stay where the message says (before: the runner died at
    once, silent, and left all three running)."""
    p = subprocess.Popen([sys.executable, "-m", "daemon.cli", "sitl", "dtu-paper", "--speedup", "2"], cwd=str(ROOT),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, TMPDIR=str(tmp_path)))
    try:
        deadline = time.monotonic() + 60.0
        kids: list[int] = []
        while len(kids) < 3 and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.2)
            kids = _children(p.pid)
        assert len(kids) >= 3, "the stack did not start"
        time.sleep(3.0)  # flying or about to
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "the flight did not finish (interrupted by SIGTERM)" in err
    assert all(_gone(k) for k in kids)
    (logs,) = tmp_path.glob("uav-survey-sitl-*")
    assert (logs / "daemon.log").exists() and str(logs) in err


def test_sitl_on_an_endpoint_it_cannot_listen_on_is_one_line_and_exit_2(capsys, tmp_path, monkeypatch):
    """192.0.2.1 (TEST-NET-1) is no address of this machine: binding fails before any process is
    started or packet sent; the error is Zenoh's reason without its Rust source locations, and the
    run's temporary directory is removed."""
    import tempfile

    from daemon.cli import main

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert main(["sitl", "dtu-paper", "--zenoh", "tcp/192.0.2.1:7447"]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(err) == 1 and err[0].startswith("uav-survey: --zenoh tcp/192.0.2.1:7447: cannot listen there (")
    assert ".rs:" not in err[0] and "cargo" not in err[0]
    assert not list(tmp_path.glob("uav-survey-sitl-*"))


def test_zenoh_error_text_drops_the_rust_source_locations():
    from sensors.zenoh_config import zenoh_error_text

    raw = ("Can not create a new TCP listener bound to tcp/8.8.8.8:7447: [8.8.8.8:7447: Cannot assign requested "
           "address (os error 99) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-link-commons/"
           "src/tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-links/zenoh-link-tcp/"
           "src/unicast.rs:338.")
    assert zenoh_error_text(RuntimeError(raw)) == ("Can not create a new TCP listener bound to tcp/8.8.8.8:7447: "
                                                   "8.8.8.8:7447: Cannot assign requested address (os error 99)")
    assert zenoh_error_text(RuntimeError("")) == "RuntimeError"
    # An endpoint's own brackets (IPv6) are not Zenoh's around a cause: kept.
    v6 = "Can not create a new TCP listener bound to tcp/[::2]:7447: [[::2]:7447: Cannot assign requested address at /x/tcp.rs:61.]"
    assert zenoh_error_text(RuntimeError(v6)) == ("Can not create a new TCP listener bound to tcp/[::2]:7447: "
                                                  "[::2]:7447: Cannot assign requested address")
