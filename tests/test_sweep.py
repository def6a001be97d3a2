"""sweep: --set parsing, the job list, CSV and figures from synthetic rows (no simulation here)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from autonomy.scenario import ScenarioError
from sitl.sweep import REPORT_FIELDS, SERIES_FIELDS, mean_separation_series, parse_sweep_sets, sweep_jobs, write_csv, write_figures


def test_range_and_plain_overrides():
    spec = parse_sweep_sets(["planner.collision_risk_threshold=0.2:0.8:0.1", "planner.samples=500"])
    assert spec.key == "planner.collision_risk_threshold"
    assert spec.values == pytest.approx((0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8))
    assert dict(spec.overrides) == {"planner.samples": 500}
    assert parse_sweep_sets(["planner.milestones=4:16:4"]).values == (4, 8, 12, 16)


@pytest.mark.parametrize("sets", [[], ["a=1"], ["a=1:2:1", "b=1:2:1"], ["a=2:1:1"], ["a=1:2:0"]])
def test_bad_sweeps_are_rejected(sets):
    with pytest.raises(ScenarioError):
        parse_sweep_sets(sets)


def test_jobs_cover_values_times_runs_with_distinct_seeds():
    spec = parse_sweep_sets(["planner.milestones=4:8:2"])
    jobs = sweep_jobs("dtu-paper", spec, runs=2, base_seed=1)
    assert len(jobs) == 6
    assert {(j["value"], j["seed"]) for j in jobs} == {(v, s) for v in (4, 6, 8) for s in (1, 2)}
    assert all(j["overrides"]["planner.milestones"] == j["value"] for j in jobs)


def _rows(key, values):
    rows = []
    for v in values:
        for r in range(2):
            row = {k: 1.0 for k in REPORT_FIELDS}
            row.update(key=key, value=v, run=r, seed=r, error="", coverage_fraction=0.5 + 0.1 * v,
                       path_length_m=1000.0 * v, min_separation_m=10.0 - v)
            if r == 0:
                row["times_s"] = np.arange(10.0)
                row["separation_m"] = np.linspace(50, 10, 10)
            rows.append(row)
    rows.append({"key": key, "value": values[0], "run": 2, "seed": 2, "error": "NoPathError: boxed in"})
    return rows


def test_csv_has_one_row_per_run(tmp_path):
    rows = _rows("planner.collision_risk_threshold", [0.2, 0.5])
    write_csv(tmp_path / "s.csv", rows)
    with open(tmp_path / "s.csv") as fh:
        got = list(csv.DictReader(fh))
    assert len(got) == len(rows)
    assert set(REPORT_FIELDS) | set(SERIES_FIELDS) <= set(got[0])
    assert got[-1]["error"].startswith("NoPathError")


@pytest.mark.parametrize("key, names", [
    ("planner.collision_risk_threshold", {"area-vs-threshold.png", "separation-vs-time.png"}),
    ("planner.milestones", {"milestones.png", "tradeoff.png"}),
    ("wind.speed_mps", {"area-vs-speed_mps.png"}),
])
def test_figures_are_written(tmp_path, key, names):
    files = write_figures(tmp_path, key, _rows(key, [0.2, 0.5, 0.8]))
    assert {f.name for f in files} == names
    assert all(f.stat().st_size > 1000 for f in files)


def test_the_separation_over_time_is_the_mean_of_the_runs_still_flying():
    """The paper's figure: per threshold the separation averaged over its runs, on a common time
    grid since each run's entry; a run that has ended no longer counts, and the curve stops
    where fewer than half the runs fly."""
    rows = [{"times_s": np.arange(50.0, 60.01, 0.5), "separation_m": np.full(21, 10.0)},
            {"times_s": np.arange(20.0, 30.01, 0.5), "separation_m": np.full(21, 20.0)},
            {"times_s": np.arange(0.0, 5.01, 0.5), "separation_m": np.linspace(30.0, 40.0, 11)},
            {"error": "NoPathError: boxed in"}]
    t, mean, n = mean_separation_series(rows, dt_s=0.5)
    assert n == 3 and t[0] == 0.0 and t[-1] == pytest.approx(10.0)
    assert mean[0] == pytest.approx((10.0 + 20.0 + 30.0) / 3)
    assert mean[t.tolist().index(2.5)] == pytest.approx((10.0 + 20.0 + 35.0) / 3)
    assert mean[-1] == pytest.approx(15.0)  # the third run ended at 5 s: two of three still count
    assert mean_separation_series([{"error": "x"}])[2] == 0


def test_the_trend_is_a_slope_with_its_interval_and_a_rank_correlation():
    import numpy as np

    from sitl.sweep import trend

    rng = np.random.default_rng(1)
    rows = [{"value": v, "run": r, "falls": 90.0 - 5.0 * v + rng.normal(0.0, 0.5), "flat": rng.normal(10.0, 1.0)}
            for v in (0.2, 0.4, 0.6, 0.8) for r in range(10)]
    t = trend(rows, "falls")
    assert t["slope"] == pytest.approx(-5.0, abs=0.8) and t["slope_hi"] < 0 and t["spearman"] < -0.8
    assert t["p_value"] < 1e-6 and t["runs"] == 40
    flat = trend(rows, "flat")
    assert flat["slope_lo"] < 0 < flat["slope_hi"]  # no trend: the interval holds 0
    rows.append({"value": 0.5, "run": 0, "falls": float("nan"), "flat": 1.0, "error": "boom"})
    assert trend(rows, "falls")["runs"] == 40  # a failed run counts for nothing
    assert trend(rows[:10], "falls") is None  # one swept value: no trend to speak of
    as_read = [{k: ("" if k == "falls" and r["run"] == 0 else str(v)) for k, v in r.items()} for r in rows]
    assert trend(as_read, "falls")["runs"] == 36  # read back from sweep.csv: strings, empty where absent
