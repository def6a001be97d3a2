"""Coverage raster and interval metrics on hand-computable flights (autonomy.coverage)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from autonomy.coverage import CoverageRaster, count_intervals, finite_or_null, flight_metrics
from autonomy.scenario import Camera, Fence


def _rect(w, h):
    poly = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    return Fence(poly, tuple((0.0, 0.0) for _ in poly), 60.0, 300.0)


@pytest.mark.parametrize("alt_m, y_m", [(120.0, 250.0), (180.0, 250.0), (180.0, 60.0)])
def test_straight_line_covers_a_clipped_strip(alt_m, y_m):
    """A line across a 1000 x 500 m rectangle at height h: the swept strip is 2 r L, clipped at the edges
    (r = h tan(fov/2)); end caps lie outside the fence.  Tolerance: one 5 m cell along each strip edge."""
    fence = _rect(1000.0, 500.0)
    cam = Camera(60.0, alt_m)
    r = alt_m * math.tan(math.radians(30.0))
    n = 101
    track = np.column_stack([np.linspace(-200, 1200, n), np.full(n, y_m), np.full(n, alt_m)])
    t = np.linspace(0.0, 50.0, n)
    sep = np.full(n, 100.0)
    m, raster = flight_metrics(t, track, sep, fence, cam, 3.0)
    band = min(500.0, y_m + r) - max(0.0, y_m - r)
    expected = band * 1000.0 / 500000.0
    tol = 2 * 5.0 * 1000.0 / 500000.0
    assert m.coverage_fraction == pytest.approx(expected, abs=tol)
    assert m.path_length_m == pytest.approx(1400.0)
    assert m.flight_time_s == pytest.approx(50.0)
    assert m.collisions == 0 and m.clearance_violations == 0
    # Half of the track is outside the fence polygon on the x axis: two breaches (before and after).
    assert m.fence_breaches == 2


def test_coverage_does_not_depend_on_sampling():
    fence = _rect(600.0, 400.0)
    cam = Camera(60.0, 150.0)
    fr = []
    for n in (3, 30, 300):
        x = np.linspace(50, 550, n)
        tr = np.column_stack([x, 200 + 100 * np.sin(x / 100), np.full(n, 150.0)])
        ras = CoverageRaster.for_fence(fence)
        ras.sweep_track(tr, cam)
        fr.append(ras.fraction)
    # A straight capsule between samples only approximates the sine; more samples never lose the
    # straight part, and the fractions agree to a few percent.
    assert fr[2] == pytest.approx(fr[1], abs=0.03)


def test_count_intervals():
    assert count_intervals([]) == 0
    assert count_intervals([False, False]) == 0
    assert count_intervals([True]) == 1
    assert count_intervals([True, True, False, True, False, False, True, True]) == 3
    assert count_intervals(np.array([0, 1, 1, 0, 1], bool)) == 2


def test_separation_intervals_are_counted_not_samples():
    fence = _rect(1000.0, 1000.0)
    cam = Camera(60.0, 180.0)
    n = 10
    tr = np.column_stack([np.linspace(100, 900, n), np.full(n, 500.0), np.full(n, 180.0)])
    sep = np.array([10, 2, 1, -1, -2, 5, 2.5, -0.1, 8, 9], float)
    m, _ = flight_metrics(np.arange(n, dtype=float), tr, sep, fence, cam, 3.0)
    assert m.collisions == 2  # samples 3-4 and 7
    assert m.clearance_violations == 2  # samples 1-4 and 6-7
    assert m.min_separation_m == pytest.approx(-2.0)
    assert m.fence_breaches == 0


def test_separations_are_judged_from_take_off_the_rest_from_the_entry():
    """DESIGN.md: separations, collisions and clearance violations over the flight; coverage, path,
    time and breaches after the entry.  A collision on the run-in (outside the fence, before the
    entry) is counted though the after-entry series never sees it."""
    fence = _rect(1000.0, 1000.0)
    cam = Camera(60.0, 180.0)
    n = 10
    tr = np.column_stack([np.linspace(100, 900, n), np.full(n, 500.0), np.full(n, 180.0)])
    after = np.full(n, 20.0)
    whole = np.concatenate([[30.0, 4.0, -1.5, 2.0, 30.0], after])  # the run-in: one collision, one violation
    m, _ = flight_metrics(np.arange(n, dtype=float), tr, after, fence, cam, 3.0, flight_separation_m=whole)
    assert m.collisions == 1 and m.clearance_violations == 1
    assert m.min_separation_m == pytest.approx(-1.5)
    plain, _ = flight_metrics(np.arange(n, dtype=float), tr, after, fence, cam, 3.0)
    assert plain.collisions == 0 and plain.min_separation_m == pytest.approx(20.0)
    assert (m.coverage_fraction, m.path_length_m, m.flight_time_s, m.fence_breaches) == (
        plain.coverage_fraction, plain.path_length_m, plain.flight_time_s, plain.fence_breaches)


def test_the_dtu_paper_plan_as_flown_by_the_autopilot_keeps_its_predicted_coverage():
    """The tour through the 10 medoids, flown through ArduPlane's guidance model from the entry,
    sweeps the fence with the camera (the flight report's coverage, on the prediction): measured
    88.9% when written; this floor catches a planner change that loses coverage (the closed-loop
    issue's 90% is not reached yet)."""
    from autonomy.planner import plan_global, predicted_coverage
    from autonomy.scenario import builtin_scenario_path, load_scenario

    s = load_scenario(builtin_scenario_path("dtu-paper"))
    plan = plan_global(s)
    survey = plan.mission_waypoints_m[[r != "approach" for r in plan.mission_roles]]
    fraction, raster = predicted_coverage(s, survey)
    assert 0.87 <= fraction <= 1.0
    assert raster.resolution_m <= 5.0


def _strict_loads(text: str):
    def refuse(token):
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=20,
)


@given(_json_values)
def test_finite_or_null_keeps_every_finite_value_and_nulls_the_rest(value):
    def expected(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: expected(x) for k, x in v.items()}
        if isinstance(v, list):
            return [expected(x) for x in v]
        return v

    assert finite_or_null(value) == expected(value)
    _strict_loads(json.dumps(finite_or_null(value), allow_nan=False))


def test_the_report_of_a_flight_with_no_obstacle_is_strict_json_and_says_none(tmp_path, capsys):
    """min_separation_m is +inf with nothing to be near: it was written `Infinity` (jq and
    JavaScript refuse the whole report)."""
    from daemon.cli import main

    text = (Path(__file__).parent.parent / "scenarios" / "dtu-paper.toml").read_text()
    bare = tmp_path / "bare.toml"
    bare.write_text(text.split("[[obstacle]]")[0])
    assert main(["simulate", str(bare), "--json"]) == 0
    report = _strict_loads(capsys.readouterr().out)
    assert report["min_separation_m"] is None and report["collisions"] == 0 and report["completed"]
    assert main(["simulate", str(bare)]) == 0
    assert "min separation    none (no obstacle in the scenario)" in capsys.readouterr().out
