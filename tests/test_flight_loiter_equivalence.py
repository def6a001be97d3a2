"""fly_auto_waypoints on a NAV_LOITER_UNLIM (the fused hold circle) leaves exactly what the separate
navigator.update + model.step calls leave, step by step, to the last bit.

The hold at the end of a tour is a NAV_LOITER_UNLIM that the autonomy's predictions circle up to
their horizon; these cases cover both directions, the default radius, the crosstrack approach to
a far circle (flown by ordinary steps, then fused), a start inside the circle, a climb and a
descent to the circle's altitude, wind, both step sizes, a speed change and a touchdown.
"""

from __future__ import annotations

import pytest

from autonomy.flight import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    AutoNavigator,
    FlightMode,
    NavItem,
    PlaneModel,
    fly_auto_waypoints,
)
from autonomy.scenario import Wind
from tests.test_flight_speed_equivalence import _UAVS, _snapshot, _uav

W, L = MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM


def _case(kind: int):
    uav = _uav(_UAVS[kind % 2])
    items = [NavItem(W, (0.0, 0.0, 0.0)), NavItem(W, (-100.0, 0.0, 60.0)), NavItem(W, (200.0, 40.0, 60.0))]
    start = ((-50.0, 20.0, 60.0), 0.2)
    if kind == 0:  # clockwise hold after a leg, climbing to it
        items.append(NavItem(L, (350.0, 200.0, 80.0), param3=60.0))
    elif kind == 1:  # counter-clockwise, descending, a speed change before it
        items.append(NavItem(MAV_CMD_DO_CHANGE_SPEED, param1=0.0, param2=uav.cruise_speed_mps * 1.15))
        items.append(NavItem(L, (260.0, 60.0, 45.0), param3=-55.0))
    elif kind == 2:  # far circle: the crosstrack approach first; the default radius
        items.append(NavItem(L, (1400.0, -300.0, 60.0), param3=0.5))
    elif kind == 3:  # starts inside the circle, right after the leg
        items.append(NavItem(L, (210.0, 45.0, 60.0), param3=90.0))
    elif kind == 4:  # a circle below ground: descends to a touchdown
        items.append(NavItem(L, (300.0, 0.0, -40.0), param3=70.0))
    wind = Wind(2.0 + kind, 55.0 * kind)
    return uav, wind, items, start


@pytest.mark.parametrize("kind", range(5))
@pytest.mark.parametrize("dt", [0.1, 0.02])
@pytest.mark.parametrize("chunk", [1, 37, 10_000])
def test_fused_loiter_equals_separate_calls(kind, dt, chunk):
    runs = []
    for fused in (False, True):
        uav, wind, items, (p0, h0) = _case(kind)
        model = PlaneModel(uav, wind, max_substep_s=dt)
        nav = AutoNavigator(uav, items, wp_radius_m=50.0, mode=FlightMode.AUTO)
        nav.resume_leg(2, (-100.0, 0.0, 60.0))
        state = model.state_in_flight(p0, h0, airspeed_mps=0.9 * uav.cruise_speed_mps)
        snaps, events, loiter_fused, points = [], [], 0, {}
        n = int(150.0 / dt)
        k = 0
        while k < n:
            if fused:
                track, seq = [], []
                on_loiter = nav.active_item is not None and nav.active_item.command == L
                state, m = fly_auto_waypoints(model, nav, state, dt, min(chunk, n - k), track, seq)
                assert len(track) == len(seq) == m
                points.update((k + 1 + i, (p, q)) for i, (p, q) in enumerate(zip(track, seq)))
                if m:
                    loiter_fused += m if on_loiter else 0
                    k += m
                    assert track[-1] == tuple(state.pos_enu_m.tolist()) and seq[-1] == nav.current_index
                    snaps.append((k, _snapshot(nav, state)))
                    events.extend(nav.drain_events())
                    if state.on_ground:
                        break
                    continue
            state = model.step(state, nav.update(state, dt), dt)
            k += 1
            points[k] = (tuple(state.pos_enu_m.tolist()), nav.current_index)
            snaps.append((k, _snapshot(nav, state)))
            events.extend(nav.drain_events())
            if state.on_ground:
                break
        runs.append((dict(snaps), events, loiter_fused, k, points))
    (plain, ev_plain, _, k_plain, pts_plain), (fused, ev_fused, n_fused, k_fused, pts_fused) = runs
    assert pts_fused == pts_plain  # every step's position and current item
    assert n_fused > 20  # the fused loop did circle
    assert k_fused == k_plain
    for k, snap in fused.items():
        assert snap == plain[k], k
    assert ev_fused == ev_plain
