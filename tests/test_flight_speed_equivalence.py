"""The optimised flight code flies exactly what the reference implementation flew.

``tests/data/flight_reference.npz`` is a frozen record of the behaviour of
``autonomy.flight`` / ``autonomy.predict`` as they were before the speed work
(commit 982961c): predict_track tracks of seeded random missions (wind,
climbs and descents steep enough for the altitude slope, sharp corners and
reversals, duplicate waypoints, leg origins behind / ahead / off to the side,
other step sizes) and closed-loop PlaneModel + AutoNavigator runs (take-off
from the ground, DO_JUMP, DO_CHANGE_SPEED, LOITER_TURNS / TIME / UNLIM, RTL,
mode changes, GUIDED reposition, mission replacement, resume_leg,
touchdown, several substeps per step).

The inputs are stored next to the outputs, so the test does not depend on
today's random generator or on the default values of ``UavLimits`` /
``predict_track`` (every argument is passed explicitly).

Regenerate only on purpose (the point of the file is that it does not change):
``python -m tests.test_flight_speed_equivalence --record``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from autonomy.flight import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_JUMP,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    AutoNavigator,
    FlightMode,
    NavItem,
    PlaneModel,
    fly_auto_waypoints,
    simulate_mission,
)
from autonomy.predict import predict_track
from autonomy.scenario import UavLimits, Wind

DATA = Path(__file__).resolve().parent / "data" / "flight_reference.npz"
N_PREDICT = 32
POS_TOL_M = 1e-6

# Two airframes: the dtu-paper one and a slower, less agile one.
_UAVS = (
    (30.0, 42.79513313307794, 8.0, 30.0, 65.0, 25.0, -20.0, 0.75, 15.0, 22.0, 42.79513313307794),
    (18.0, 40.0, 4.0, 20.0, 45.0, 20.0, -15.0, 0.7071, 12.0, 40.0, 40.0),
)


def _uav(row) -> UavLimits:
    return UavLimits(*[float(v) for v in row])


# ---------------------------------------------------------------------------
# Cases
# ---------------------------------------------------------------------------


def _predict_inputs(seed: int) -> dict:
    """A random but reproducible prediction problem (the recorder's source of cases)."""
    rng = np.random.default_rng(1000 + seed)
    uav_row = np.array(_UAVS[seed % 2], float)
    v = uav_row[0]
    wind_speed = rng.uniform(0.0, 10.0) if seed % 5 else 0.0
    wind_to = rng.uniform(0, 2 * math.pi)
    wind = np.array([wind_speed * math.sin(wind_to), wind_speed * math.cos(wind_to), 0.0])
    pos = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(40, 120)])
    hdg = rng.uniform(-math.pi, math.pi)
    airspeed = v * rng.uniform(0.5, 1.25)  # below 0.6 V is clamped by predict_track
    vel = np.array([airspeed * math.cos(hdg), airspeed * math.sin(hdg), rng.uniform(-2, 2)]) + wind
    # Waypoints: a random walk with any turn angle (sharp corners and reversals included).
    m = int(rng.integers(1, 7))
    wps = []
    p = pos.copy()
    course = hdg + rng.uniform(-1.0, 1.0)
    for _ in range(m):
        kind = rng.uniform()
        if kind < 0.08 and wps:
            q = np.array(wps[-1])  # duplicate waypoint
        else:
            course += rng.uniform(-math.pi, math.pi) if kind < 0.6 else rng.choice([-1, 1]) * rng.uniform(2.6, 3.1)
            d = rng.uniform(40.0, 600.0)
            dz = rng.choice([0.0, rng.uniform(-60, 60), rng.uniform(-10, 10)])
            q = np.array([p[0] + d * math.cos(course), p[1] + d * math.sin(course), max(10.0, p[2] + dz)])
        wps.append(q)
        p = q
    wps = np.array(wps)
    o = rng.uniform()
    if o < 0.35:
        origin = np.full(3, np.nan)  # None: the leg starts here
    elif o < 0.6:  # the previous waypoint, behind
        back = hdg + math.pi + rng.uniform(-0.5, 0.5)
        d = rng.uniform(50, 400)
        origin = np.array([pos[0] + d * math.cos(back), pos[1] + d * math.sin(back), pos[2] + rng.uniform(-30, 30)])
    elif o < 0.75:  # ahead of the aircraft, beyond the first waypoint: "Resetting previous waypoint"
        origin = wps[0] + (wps[0] - pos) * rng.uniform(0.2, 1.5)
    elif o < 0.9:  # off to the side (the aircraft is far from the leg, maybe behind its start)
        side = rng.uniform(-math.pi, math.pi)
        d = rng.uniform(100, 600)
        origin = np.array([pos[0] + d * math.cos(side), pos[1] + d * math.sin(side), pos[2]])
    else:  # on the aircraft
        origin = pos.copy()
    dt = (0.1, 0.1, 0.1, 0.05, 0.2)[seed % 5] if seed >= 4 else 0.1
    horizon = (20.0, 25.0, 60.0)[seed % 3]
    wp_radius = float(rng.choice([uav_row[1], 90.0, 20.0, max(uav_row[1], 0.75 * 15.0 * v / math.pi)]))
    target = v * rng.uniform(0.7, 1.3) if rng.uniform() < 0.4 else np.nan
    return dict(uav=uav_row, wind=wind, pos=pos, vel=vel, airspeed=np.array(airspeed), wps=wps, origin=origin,
                horizon=np.array(horizon), dt=np.array(dt), wp_radius=np.array(wp_radius), target=np.array(target))


def _run_predict(c: dict):
    origin = None if np.isnan(c["origin"]).any() else c["origin"]
    target = None if np.isnan(c["target"]) else float(c["target"])
    return predict_track(
        _uav(c["uav"]), c["wind"], c["pos"], c["vel"], float(c["airspeed"]), c["wps"], leg_origin_m=origin,
        horizon_s=float(c["horizon"]), dt_s=float(c["dt"]), wp_radius_m=float(c["wp_radius"]),
        airspeed_target_mps=target,
    )


def _state_row(s, nav) -> list[float]:
    o = nav.nav_output
    return [s.t_s, *map(float, s.pos_enu_m), *map(float, s.vel_enu_mps), s.airspeed_mps, s.heading_rad, s.course_rad,
            s.roll_rad, s.flight_path_angle_rad, float(s.on_ground), float(s.armed), float(nav.current_index),
            float(int(nav.mode)), o.nav_roll_deg, o.nav_pitch_deg, o.nav_bearing_deg, o.target_bearing_deg, o.wp_dist_m,
            o.alt_error_m, o.aspd_error_mps, o.xtrack_error_m]


# Columns of a simulation record that are positions [m] (compared at POS_TOL_M).
_POS_COLS = [1, 2, 3]


def _thin(rows: list, every: int) -> np.ndarray:
    """Every ``every``-th row and the last one (keeps the frozen file small; a divergence does not heal)."""
    a = np.array(rows)
    return np.vstack([a[::every], a[-1:]])


def _sim_full_mission():
    """From the ground: take-off, waypoints with climbs, DO_CHANGE_SPEED, DO_JUMP, loiters, pass-by, RTL."""
    uav = _uav(_UAVS[0])
    wind = Wind(6.0, 250.0)
    model = PlaneModel(uav, wind)
    W = MAV_CMD_NAV_WAYPOINT
    items = [
        NavItem(W, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 60.0), param1=12.0),
        NavItem(W, (400.0, 100.0, 60.0)),
        NavItem(MAV_CMD_DO_CHANGE_SPEED, param1=0.0, param2=24.0),
        NavItem(W, (600.0, 500.0, 110.0)),
        NavItem(W, (300.0, 650.0, 110.0), param2=20.0),  # acceptance radius
        NavItem(W, (-100.0, 400.0, 80.0), param3=30.0),  # pass-by
        NavItem(MAV_CMD_DO_JUMP, param1=4.0, param2=1.0),
        NavItem(MAV_CMD_NAV_LOITER_TURNS, (0.0, 0.0, 90.0), param1=1.5, param3=-80.0),
        NavItem(MAV_CMD_DO_CHANGE_SPEED, param1=0.0, param2=-2.0),
        NavItem(MAV_CMD_NAV_LOITER_TIME, (500.0, -200.0, 70.0), param1=25.0, param3=70.0),
        NavItem(W, (520.0, -180.0, 70.0)),  # a sharp reversal right after the loiter
        NavItem(W, (0.0, -400.0, 50.0)),
        NavItem(MAV_CMD_NAV_RETURN_TO_LAUNCH),
    ]
    nav = AutoNavigator(uav, items, wp_radius_m=50.0, rtl_altitude_m=80.0, mode=FlightMode.AUTO)
    nav.set_current(1)
    state = model.state_on_ground((0.0, 0.0, 0.0), 0.3, armed=True)
    rows, events = [], []
    for s, ev in simulate_mission(model, nav, state, 420.0, 0.02):
        rows.append(_state_row(s, nav))
        events.extend(ev)
    return _thin(rows, 25), events


def _sim_modes():
    """In flight: AUTO, LOITER, GUIDED reposition, MANUAL, FBWA, back to AUTO, set_mission, resume_leg, loiter."""
    uav = _uav(_UAVS[1])
    wind = Wind(4.0, 30.0)
    model = PlaneModel(uav, wind)
    W = MAV_CMD_NAV_WAYPOINT
    items = [NavItem(W, (0.0, 0.0, 0.0))] + [NavItem(W, p) for p in
                                             [(300.0, 0.0, 80.0), (300.0, 300.0, 100.0), (-50.0, 280.0, 60.0),
                                              (-60.0, -200.0, 60.0), (250.0, -220.0, 90.0)]]
    items.append(NavItem(MAV_CMD_NAV_LOITER_UNLIM, (0.0, 0.0, 70.0), param3=0.0))
    nav = AutoNavigator(uav, items, wp_radius_m=40.0, loiter_radius_m=-50.0, mode=FlightMode.AUTO)
    state = model.state_in_flight((-100.0, -50.0, 70.0), 0.4)
    new_items = [NavItem(W, (0.0, 0.0, 0.0)), NavItem(W, (100.0, 100.0, 80.0)), NavItem(W, (-200.0, 150.0, 120.0)),
                 NavItem(W, (-200.0, -150.0, 100.0)), NavItem(MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    actions = {
        40.0: lambda: nav.set_mode(FlightMode.LOITER),
        75.0: lambda: nav.reposition((200.0, 200.0, float("nan"))),
        110.0: lambda: nav.reposition((-100.0, 100.0, 110.0)),
        150.0: lambda: nav.set_mode(FlightMode.MANUAL),
        160.0: lambda: nav.set_mode(FlightMode.FBWA),
        170.0: lambda: nav.set_mode(FlightMode.AUTO),
        200.0: lambda: nav.set_mission(new_items),
        215.0: lambda: nav.set_current(2),
        240.0: lambda: nav.resume_leg(3, (-200.0, 150.0, 120.0)),
    }
    dt = 0.02
    rows, events = [], []
    for k in range(int(round(330.0 / dt))):
        t = round(k * dt, 9)
        if t in actions:
            actions[t]()
        cmd = nav.update(state, dt)
        state = model.step(state, cmd, dt)
        rows.append(_state_row(state, nav))
        events.extend(nav.drain_events())
    return _thin(rows, 25), events


def _sim_substeps_and_touchdown():
    """dt 0.1 s over 0.02 s substeps; RTL at 0 m: the descent touches down; then a disarmed step."""
    uav = _uav(_UAVS[0])
    model = PlaneModel(uav, Wind(3.0, 180.0), max_substep_s=0.02)
    W = MAV_CMD_NAV_WAYPOINT
    items = [NavItem(W, (0.0, 0.0, 0.0)), NavItem(W, (500.0, 0.0, 40.0)), NavItem(W, (500.0, 500.0, 20.0))]
    nav = AutoNavigator(uav, items, wp_radius_m=60.0, rtl_altitude_m=0.0, glide_slope_min_m=5.0, mode=FlightMode.AUTO)
    state = model.state_in_flight((0.0, -100.0, 50.0), 0.0, airspeed_mps=26.0)
    rows, events = [], []
    for s, ev in simulate_mission(model, nav, state, 200.0, 0.1):
        rows.append(_state_row(s, nav))
        events.extend(ev)
        state = s
    # Disarmed on the ground: time passes, nothing moves.
    import dataclasses

    s = dataclasses.replace(state, armed=False, on_ground=True)
    for _ in range(3):
        s = model.step(s, nav.update(s, 0.1), 0.1)
        rows.append(_state_row(s, nav))
    return _thin(rows, 5), events


_SIMS = {"full": _sim_full_mission, "modes": _sim_modes, "touchdown": _sim_substeps_and_touchdown}


# ---------------------------------------------------------------------------
# Recorder
# ---------------------------------------------------------------------------


def record(path: Path = DATA) -> None:
    out = {}
    for i in range(N_PREDICT):
        c = _predict_inputs(i)
        for k, v in c.items():
            out[f"p{i}_in_{k}"] = np.asarray(v, float)
        tr = _run_predict(c)
        out[f"p{i}_t"], out[f"p{i}_pos"], out[f"p{i}_idx"] = tr.t_s, tr.pos_m, tr.index
        out[f"p{i}_done"] = np.array(tr.done)
    for name, fn in _SIMS.items():
        rows, events = fn()
        out[f"s_{name}_rows"] = rows
        out[f"s_{name}_events"] = np.array(["|".join((f"{e.t_s!r}", e.kind, str(e.index), e.text)) for e in events])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)


@pytest.fixture(scope="module")
def ref():
    with np.load(DATA) as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("i", range(N_PREDICT))
def test_predict_track_matches_reference(ref, i):
    c = {k[len(f"p{i}_in_"):]: v for k, v in ref.items() if k.startswith(f"p{i}_in_")}
    tr = _run_predict(c)
    np.testing.assert_array_equal(tr.index, ref[f"p{i}_idx"])
    assert tr.done == bool(ref[f"p{i}_done"])
    np.testing.assert_allclose(tr.t_s, ref[f"p{i}_t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.pos_m, ref[f"p{i}_pos"], rtol=0, atol=POS_TOL_M)


def test_predict_reference_covers_the_interesting_cases(ref):
    """The frozen cases are not all the same flight: some finish, some turn sharply, some slope."""
    done = [bool(ref[f"p{i}_done"]) for i in range(N_PREDICT)]
    assert 3 <= sum(done) <= N_PREDICT - 3
    climbs = [np.ptp(ref[f"p{i}_pos"][:, 2]) > 15.0 for i in range(N_PREDICT)]
    assert sum(climbs) >= 5
    assert len({float(ref[f"p{i}_in_dt"]) for i in range(N_PREDICT)}) == 3


@pytest.mark.parametrize("name", sorted(_SIMS))
def test_closed_loop_matches_reference(ref, name):
    rows, events = _SIMS[name]()
    want = ref[f"s_{name}_rows"]
    assert rows.shape == want.shape
    other = [c for c in range(want.shape[1]) if c not in _POS_COLS]
    np.testing.assert_allclose(rows[:, _POS_COLS], want[:, _POS_COLS], rtol=0, atol=POS_TOL_M)
    np.testing.assert_allclose(rows[:, other], want[:, other], rtol=1e-9, atol=1e-9)
    got = ["|".join((f"{e.t_s!r}", e.kind, str(e.index), e.text)) for e in events]
    assert got == list(ref[f"s_{name}_events"])


def _snapshot(nav, state):
    """Everything the navigator and its controllers hold, and the state, as comparable values."""
    def plain(d):
        return {k: (tuple(v.tolist()) if isinstance(v, np.ndarray) else v) for k, v in d.items()
                if k not in ("l1", "tecs", "_tgt", "_loiter", "mission", "active_item", "limits", "_last_cmd", "events")}
    return (plain(vars(nav)), plain(vars(nav.l1)), plain(vars(nav.tecs)), plain(vars(nav._tgt)),
            plain(vars(nav._loiter)), nav._last_cmd, nav.active_item is not None and nav.active_item.command,
            state.t_s, tuple(state.pos_enu_m.tolist()), tuple(state.vel_enu_mps.tolist()), state.airspeed_mps,
            state.heading_rad, state.course_rad, state.roll_rad, state.flight_path_angle_rad, state.armed,
            state.on_ground)


def _fused_case(kind: int):
    uav = _uav(_UAVS[kind % 2])
    W = MAV_CMD_NAV_WAYPOINT
    pts = {
        0: [(300.0, 50.0, 80.0), (350.0, 300.0, 40.0), (0.0, 320.0, 40.0), (20.0, 330.0, 40.0), (-200.0, 0.0, 90.0)],
        1: [(400.0, 0.0, -60.0), (800.0, 0.0, -60.0)],  # descends into the ground: touchdown
        2: [(250.0, 0.0, 60.0), (250.0, 0.0, 60.0), (250.0, 250.0, 60.0)],  # a zero-length leg
        3: [(300.0, 0.0, 60.0), (-100.0, 10.0, 60.0), (300.0, 20.0, 60.0)],  # reversals
    }[kind]
    items = [NavItem(W, (0.0, 0.0, 0.0)), NavItem(W, (-100.0, 0.0, 60.0))] + [NavItem(W, p) for p in pts[:2]]
    items.append(NavItem(MAV_CMD_DO_CHANGE_SPEED, param1=0.0, param2=uav.cruise_speed_mps * 1.2))
    items += [NavItem(W, p) for p in pts[2:]]
    items.append(NavItem(MAV_CMD_NAV_LOITER_TURNS, (0.0, 0.0, 70.0), param1=1.0, param3=60.0))
    wind = Wind(3.0 + kind, 40.0 * kind)
    return uav, wind, items


@pytest.mark.parametrize("kind", range(4))
@pytest.mark.parametrize("dt", [0.1, 0.02])
def test_fused_loop_equals_separate_calls(kind, dt):
    """fly_auto_waypoints leaves exactly what navigator.update + model.step leave, step by step."""
    runs = []
    for fused in (False, True):
        uav, wind, items = _fused_case(kind)
        model = PlaneModel(uav, wind, max_substep_s=dt)
        nav = AutoNavigator(uav, items, wp_radius_m=50.0, mode=FlightMode.AUTO)
        nav.resume_leg(2, (-100.0, 0.0, 60.0))
        state = model.state_in_flight((-50.0, 20.0, 60.0), 0.2, airspeed_mps=0.9 * uav.cruise_speed_mps)
        snaps, events, fused_steps = [], [], 0
        n = int(60.0 / dt)
        k = 0
        while k < n:
            if fused:
                track, seq = [], []
                state, m = fly_auto_waypoints(model, nav, state, dt, min(37, n - k), track, seq)
                assert len(track) == len(seq) == m
                fused_steps += m
                k += m
                if m:
                    assert track[-1] == tuple(state.pos_enu_m.tolist()) and seq[-1] == nav.current_index
                    snaps.append((k, _snapshot(nav, state)))
                    events.extend(nav.drain_events())
                    continue
            state = model.step(state, nav.update(state, dt), dt)
            k += 1
            snaps.append((k, _snapshot(nav, state)))
            events.extend(nav.drain_events())
        runs.append((dict(snaps), events, fused_steps))
    (plain, ev_plain, _), (fused, ev_fused, n_fused) = runs
    assert n_fused > 100  # the fused loop did fly a good part of it
    for k, snap in fused.items():
        assert snap == plain[k], k
    assert ev_fused == ev_plain


if __name__ == "__main__":
    if "--record" not in sys.argv:
        sys.exit("usage: python -m tests.test_flight_speed_equivalence --record   (overwrites the reference)")
    record()
    print(f"wrote {DATA}")
