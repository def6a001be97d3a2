"""End to end: `uav-survey sitl` on dtu-paper (emulator, feed, daemon as processes) against `simulate`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.xfail(reason="measured: `uav-survey sitl dtu-paper --speedup 5` completes with 91.5% coverage but one "
                          "collision (min separation -14.0 m) that the in-process flight does not have; issue 6 open",
                   strict=False)
def test_sitl_dtu_paper_matches_simulate():
    run = lambda *a: subprocess.run([sys.executable, "-m", "daemon.cli", *a], cwd=str(ROOT), capture_output=True,  # noqa: E731
                                    text=True, timeout=240)
    r = run("sitl", "dtu-paper", "--speedup", "5", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    sim = json.loads(run("simulate", "dtu-paper", "--json").stdout)
    assert rep["collisions"] == 0
    assert rep["completed"]
    assert abs(rep["coverage_fraction"] - sim["coverage_fraction"]) <= 0.03
    assert set(sim) - {"decisions"} <= set(rep) | {"planned_length_m"}
