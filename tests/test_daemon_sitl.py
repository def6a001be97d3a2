"""End to end: `uav-survey sitl` on dtu-paper (emulator, feed, daemon as processes) against `simulate`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_sitl_dtu_paper_matches_simulate():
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
    run = lambda *a: subprocess.run([sys.executable, "-m", "daemon.cli", *a], cwd=str(ROOT), capture_output=True,  # noqa: E731
                                    text=True, timeout=400)
    r = run("sitl", "dtu-paper", "--speedup", "2", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    sim = json.loads(run("simulate", "dtu-paper", "--json").stdout)
    assert rep["collisions"] == 0
    assert rep["replans"]["local"] >= 1  # the head-on aircraft, met on the hold circle
    assert rep["completed"]
    # 10 Hz of detection messages in simulated time for the whole flight (~182 s from take-off)
    assert rep["feed_messages_ok"] > 1500
    assert abs(rep["coverage_fraction"] - sim["coverage_fraction"]) <= 0.03
    assert set(sim) - {"decisions"} <= set(rep) | {"planned_length_m"}
