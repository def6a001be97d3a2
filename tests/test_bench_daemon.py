"""Smoke test of `uav-survey bench daemon` (sitl/bench_daemon.py): short runs, fields only, no timing asserts."""

from __future__ import annotations

import math

import pytest

from sitl.bench import BENCHMARKS


def test_registered():
    assert "daemon" in BENCHMARKS


@pytest.mark.slow
def test_latency_runs_and_reports():
    from sitl.bench_daemon import bench_latency

    r = bench_latency(samples=2, per_flight=2, max_flights=2, speedup=5.0)
    assert {"samples", "flights", "measured", "current_ms", "ack_ms", "phases_ms", "actions", "skipped",
            "target_p99_ms", "ok", "rows"} <= set(r)
    assert r["samples"] >= 1
    for key in ("current_ms", "ack_ms"):
        assert set(r[key]) == {"p50_ms", "p99_ms", "max_ms"} and math.isfinite(r[key]["p99_ms"])
    for row in r["rows"]:
        assert row["current_ms"] >= row["ack_ms"] > 0.0  # set-current follows the acknowledged upload
        # A change the bench can tie to the step that commanded it carries the whole breakdown; one
        # commanded by a step that began before the publish (another conflict) is reported unsplit.
        if "step_ms" in row:
            assert {"feed_ms", "step_ms", "upload_ms", "verify_ms", "action"} <= set(row)


@pytest.mark.slow
def test_cpu_runs_and_reports():
    from sitl.bench_daemon import bench_cpu

    r = bench_cpu(window_s=3.0, speedup=5.0)
    assert {"cpu_fraction", "window_s", "tracks_published", "scans_published", "threads_fraction", "target_fraction",
            "ok"} <= set(r)
    assert 0.0 < r["cpu_fraction"] < 2.0 and r["scans_published"] >= 20
    assert r["daemon_status"].get("state") == "flying"


@pytest.mark.slow
def test_step_latency_probe_runs_and_reports():
    """The in-process probe (no daemon): the latency bench's buildings placed ahead in sitl.simulate.
    Every sample is answered by a command after the confirming scan; one answered ahead is sent by
    the confirming step itself."""
    from sitl.bench_daemon import TARGET_LATENCY_MS, bench_step_latency

    r = bench_step_latency(flights=1)
    assert {"samples", "p50_ms", "p99_ms", "max_ms", "within_50_ms", "answered_ahead", "actions", "skipped",
            "over_target"} <= set(r)
    assert r["samples"] >= 3
    assert r["answered_ahead"] >= 1  # (counted by the note autonomy.core gives such decisions)
    assert sum(r["actions"].values()) == r["samples"] and r["within_50_ms"] <= r["samples"]
    assert all(a in ("dodge_yaw", "dodge_pitch", "global_replan", "skip_milestone", "slow_down") for a in r["actions"])
    assert r["max_ms"] >= r["p99_ms"] >= r["p50_ms"] > 0.0
    assert len(r["over_target"]) == r["samples"] - r["within_50_ms"]
    assert all(row["step_ms"] > TARGET_LATENCY_MS for row in r["over_target"])
    assert len(r["rows"]) == r["samples"] and sum(row["answered_ahead"] for row in r["rows"]) == r["answered_ahead"]
    for row in r["rows"]:
        assert row["steps"] >= 1 and row["step_ms"] > 0.0
        assert not row["answered_ahead"] or row["steps"] == 1
