"""The ArduPlane emulator as MAVSDK 4.x (mavsdk.asyncio) sees it: identity, telemetry, MissionRaw, flying, faults."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.autopilot import Autopilot
from mavsdk.plugins.mission_raw import MissionItem, MissionRawError, MissionRawResult
from mavsdk.vehicle import Vehicle

from tests.conftest_emulator import async_wait_until, emu_scenario, make_emulator, mission_geo  # noqa: F401

T = 10.0  # seconds: the bound on any single await


class Link:
    def __init__(self, em, mavsdk, system):
        self.em, self.mavsdk, self.system = em, mavsdk, system
        self.mission = MissionRawAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)


@pytest.fixture
async def link(make_emulator):
    em, port = make_emulator(speedup=10.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=0.3, mission_timeout_s=1.5)
    em.start()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await asyncio.wait_for(mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}"), T)
        system = await asyncio.wait_for(mavsdk.first_autopilot(timeout_s=5.0), T)
        assert system is not None, "MAVSDK found no autopilot"
        yield Link(em, mavsdk, system)


async def _ready(link):
    """Until initialised with a GPS fix (home set)."""
    await async_wait_until(lambda: link.em.custom_mode != 16 and link.em.sim_time_s > link.em.options.gps_fix_s + 0.5,
                           T, "boot")


def _items(scenario, points, alt=60.0):
    """Junk home item, takeoff, a waypoint per point (frame 6), DO_CHANGE_SPEED (frame 2), RTL."""
    geo = mission_geo(scenario, [(e, n, alt) for e, n in points])
    out = [MissionItem(0, 6, 16, 1, 1, 0, 0, 0, 0, 1, 2, 3.0, 0), MissionItem(1, 6, 22, 0, 1, 10, 0, 0, 0, 0, 0, alt, 0)]
    for lat, lon, _ in geo:
        out.append(MissionItem(len(out), 6, 16, 0, 1, 0, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0))
    out.append(MissionItem(len(out), 2, 178, 0, 1, 0, 20.0, -1, 0, 0, 0, 0.0, 0))
    out.append(MissionItem(len(out), 6, 20, 0, 1, 0, 0, 0, 0, 0, 0, 0.0, 0))
    return out


async def test_identity_and_telemetry(link):
    assert await link.system.autopilot_type() == Autopilot.ARDUPILOT
    assert await link.system.vehicle_type() == Vehicle.FIXED_WING
    await _ready(link)
    sc = link.em.scenario

    async def position():
        async for p in link.telemetry.subscribe_position():
            if p.latitude_deg != 0.0:
                return p

    p = await asyncio.wait_for(position(), T)
    assert p.latitude_deg == pytest.approx(sc.home_lat_deg, abs=1e-5)
    assert p.absolute_altitude_m == pytest.approx(sc.home_alt_amsl_m, abs=0.5)
    home = await asyncio.wait_for(link.telemetry.home(), T)
    assert home.longitude_deg == pytest.approx(sc.home_lon_deg, abs=1e-6)

    async def armable():
        async for h in link.telemetry.subscribe_health():
            if h.is_armable:
                return h

    h = await asyncio.wait_for(armable(), T)
    assert h.is_global_position_ok and h.is_home_position_ok


async def test_mission_raw_roundtrip_and_clear(link):
    await _ready(link)
    sc = link.em.scenario
    items = _items(sc, [(0.0, 500.0), (500.0, 500.0)])
    await asyncio.wait_for(link.mission.upload_mission(items), T)
    got = await asyncio.wait_for(link.mission.download_mission(), T)
    assert [g.seq for g in got] == list(range(len(items)))
    assert [g.command for g in got] == [i.command for i in items]
    home = got[0]
    assert home.frame == 0 and home.z == pytest.approx(sc.home_alt_amsl_m, abs=0.01)  # home, absolute altitude
    assert (home.x, home.y) == (round(sc.home_lat_deg * 1e7), round(sc.home_lon_deg * 1e7))
    assert [g.frame for g in got[1:]] == [3, 3, 3, 0, 3]  # 6 -> 3, MISSION (2) -> 0
    assert [(g.x, g.y, g.z) for g in got[2:4]] == [(i.x, i.y, i.z) for i in items[2:4]]
    assert got[4].param2 == 20.0
    # MISSION_CURRENT.total excludes home.
    prog = await asyncio.wait_for(link.mission.mission_progress(), T)
    assert prog.total in (len(items) - 1, len(items))  # MAVSDK may add its own offset; the wire value is checked below
    assert link.em._msg_mission_current().total == len(items) - 1
    await asyncio.wait_for(link.mission.clear_mission(), T)
    got = await asyncio.wait_for(link.mission.download_mission(), T)
    assert len(got) == 1 and got[0].frame == 0


async def _arm_and_start(link):
    await asyncio.wait_for(link.action.arm(), T)
    await asyncio.wait_for(link.mission.start_mission(), T)


@pytest.mark.slow
async def test_start_mission_flies_in_order(link):
    await _ready(link)
    sc = link.em.scenario
    items = _items(sc, [(0.0, 500.0), (500.0, 500.0), (500.0, 0.0)])
    await asyncio.wait_for(link.mission.upload_mission(items), T)
    seen = []

    async def progress():
        async for p in link.mission.subscribe_mission_progress():
            if not seen or seen[-1] != p.current:
                seen.append(p.current)
            if p.current >= 6:
                return

    task = asyncio.create_task(progress())
    await _arm_and_start(link)
    await async_wait_until(lambda: link.em.custom_mode == 11, 30.0, "RTL at the end of the mission")
    task.cancel()
    # MISSION_ITEM_REACHED in order: takeoff, the three waypoints, the DO_CHANGE_SPEED.
    assert link.em.reached[:5] == [1, 2, 3, 4, 5]
    assert seen == sorted(seen) and 2 in seen and 4 in seen
    assert await asyncio.wait_for(link.telemetry.armed(), T)


@pytest.mark.slow
async def test_in_flight_replacement_keeps_old_target(link):
    await _ready(link)
    sc = link.em.scenario
    old = _items(sc, [(0.0, 600.0), (800.0, 800.0), (800.0, 0.0)])
    await asyncio.wait_for(link.mission.upload_mission(old), T)
    await _arm_and_start(link)
    await async_wait_until(lambda: link.em.current_index == 3, 40.0, "flying to item 3")
    old_target = link.em.target_enu_m()
    new = _items(sc, [(0.0, 600.0), (-600.0, 900.0), (-600.0, 0.0)])
    await asyncio.wait_for(link.mission.upload_mission(new), T)
    await asyncio.sleep(0.3)
    # Same index, still the old active waypoint.
    assert link.em.current_index == 3
    np.testing.assert_allclose(link.em.target_enu_m()[:2], old_target[:2], atol=1.0)
    await asyncio.wait_for(link.mission.set_current_mission_item(3), T)
    await async_wait_until(lambda: np.linalg.norm(link.em.target_enu_m()[:2] - old_target[:2]) > 100.0, T,
                           "new target after DO_SET_MISSION_CURRENT")
    np.testing.assert_allclose(link.em.target_enu_m()[:2], (-600.0, 900.0), atol=1.0)


async def test_upload_faults(link):
    await _ready(link)
    em = link.em
    items = _items(em.scenario, [(0.0, 500.0)])
    # A lost item: re-requested, the upload succeeds.
    em.drop_mission_item(2, times=1)
    await asyncio.wait_for(link.mission.upload_mission(items), T)
    assert len(em.mission_items()) == len(items)
    # A refused item: MAVSDK reports an error, the old mission stays.
    before = em.mission_items()
    em.clear_faults()
    em.nack_mission_item(1)
    with pytest.raises(MissionRawError):
        await asyncio.wait_for(link.mission.upload_mission(_items(em.scenario, [(100.0, 100.0), (0.0, 0.0)])), T)
    assert em.mission_items() == before
    # An item lost for good: the vehicle gives up, the client fails, nothing half-written.
    em.clear_faults()
    em.drop_mission_item(2, times=-1)
    with pytest.raises(MissionRawError):
        await asyncio.wait_for(link.mission.upload_mission(_items(em.scenario, [(100.0, 100.0), (0.0, 0.0)])), 20.0)
    assert em.mission_items() == before
    em.clear_faults()


async def test_mode_denied_and_prearm(link):
    em = link.em
    await _ready(link)
    await asyncio.wait_for(link.mission.upload_mission(_items(em.scenario, [(0.0, 500.0)])), T)
    em.deny_mode(10)
    with pytest.raises(MissionRawError):
        await asyncio.wait_for(link.mission.start_mission(), T)
    assert em.custom_mode != 10


@pytest.mark.slow
async def test_silence_and_reboot(link):
    em = link.em
    await _ready(link)
    await asyncio.wait_for(link.mission.upload_mission(_items(em.scenario, [(0.0, 500.0)])), T)
    n = len(em.mission_items())
    em.go_silent(4.0)
    await async_wait_until(lambda: not link.system._system.is_connected(), 8.0, "MAVSDK sees the link lost")
    await async_wait_until(lambda: link.system._system.is_connected(), 8.0, "link back")
    em.reboot()
    await async_wait_until(lambda: em.custom_mode == 16, T, "initialising after reboot")
    await _ready(link)
    got = await asyncio.wait_for(link.mission.download_mission(), T)
    assert len(got) == n and not em.armed
