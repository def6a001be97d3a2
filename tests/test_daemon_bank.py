"""The bank angle the daemon hands the prediction: a coordinated turn at the ground track's turn
rate, from two velocity samples (no attitude stream)."""

import math
import types

import pytest

import daemon.service as service
from autonomy.scenario import builtin_scenario_path, load_scenario


def _bank(samples, monkeypatch, clock_scale=1.0):
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    d = types.SimpleNamespace(scenario=s, _bank_sample=None, cfg=types.SimpleNamespace(clock_scale=clock_scale))
    out = []
    for t, vn, ve in samples:
        monkeypatch.setattr(service.time, "monotonic", lambda t=t: t)
        out.append(service.Daemon._bank_from_turn_rate(d, vn, ve))
    return out, s


@pytest.mark.parametrize("rate_dps", [-20.0, -5.0, 5.0, 20.0])
def test_bank_of_a_steady_turn(monkeypatch, rate_dps):
    v = 30.0
    samples = []
    for k in range(3):
        c = math.radians(rate_dps) * 0.1 * k  # compass course, clockwise positive (a right turn)
        samples.append((100.0 + 0.1 * k, v * math.cos(c), v * math.sin(c)))
    out, _ = _bank(samples, monkeypatch)
    want = math.atan(v * math.radians(rate_dps) / 9.80665)
    assert out[0] == 0.0  # nothing to compare with yet
    assert out[1] == pytest.approx(want, rel=1e-6) and out[2] == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("clock_scale", [2.0, 5.0])
def test_with_a_sped_up_emulator_the_turn_rate_is_the_aircrafts(monkeypatch, clock_scale):
    """At clock_scale X the aircraft turns X times faster per wall second: the same 10 deg/s turn
    flown at X gives the same bank as at 1x (before: the rate from wall time, X times too steep)."""
    v, rate_dps, dt_s = 30.0, 10.0, 0.2  # 0.2 s of the aircraft's time between samples
    samples = []
    for k in range(3):
        c = math.radians(rate_dps) * dt_s * k
        samples.append((100.0 + dt_s * k / clock_scale, v * math.cos(c), v * math.sin(c)))  # wall times
    out, _ = _bank(samples, monkeypatch, clock_scale)
    assert out[1] == pytest.approx(math.atan(v * math.radians(rate_dps) / 9.80665), rel=1e-6)


def test_asked_again_before_a_new_velocity_sample_the_bank_is_the_same(monkeypatch):
    v = 30.0
    c = math.radians(2.0)
    out, _ = _bank([(0.0, v, 0.0), (0.1, v * math.cos(c), v * math.sin(c)), (0.12, v * math.cos(c), v * math.sin(c))],
                   monkeypatch)
    assert out[1] != 0.0 and out[2] == out[1]


def test_bank_is_zero_for_stale_or_slow_samples_and_clipped_to_the_roll_limit(monkeypatch):
    out, s = _bank([(0.0, 30.0, 0.0), (5.0, 0.0, 30.0)], monkeypatch)  # 5 s apart: too old to tell
    assert out == [0.0, 0.0]
    out, _ = _bank([(0.0, 3.0, 0.0), (0.1, 0.0, 3.0)], monkeypatch)  # below 5 m/s: no course
    assert out == [0.0, 0.0]
    out, _ = _bank([(0.0, 30.0, 0.0), (0.1, 0.0, 30.0)], monkeypatch)  # 900 deg/s: clipped
    assert out[1] == pytest.approx(math.radians(s.uav.max_roll_deg))
    # Crossing north (course 359 -> 1 deg) is a 2 deg right turn, not a 358 deg left one.
    a, b = math.radians(-1.0), math.radians(1.0)
    out, _ = _bank([(0.0, 30 * math.cos(a), 30 * math.sin(a)), (0.1, 30 * math.cos(b), 30 * math.sin(b))], monkeypatch)
    assert out[1] == pytest.approx(math.atan(30.0 * math.radians(20.0) / 9.80665), rel=1e-6)
