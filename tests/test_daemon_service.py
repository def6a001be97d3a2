"""The daemon against the emulator and a loopback Zenoh peer: status/events schema, every command,
malformed detections, SIGTERM mid-mission, a killed daemon re-attaching to the flying vehicle."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from daemon.config import parse_config
from daemon.service import Daemon, SdNotify
from daemon.status import send_command, validate_event, validate_status
from tests.conftest_emulator import SCENARIO_PATH, async_wait_until, emu_scenario, make_emulator, wait_until  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]


def _tcp_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def plan():
    from autonomy.planner import plan_global
    from autonomy.scenario import load_scenario

    return plan_global(load_scenario(SCENARIO_PATH))


def _raw_cfg(port, zport, state_dir, **kw):
    raw = {"vehicle_id": "t1", "scenario": str(SCENARIO_PATH), "state_dir": str(state_dir), "auto_start": False,
           "clock_scale": 5.0, "status_hz": 5.0,
           "autopilot": {"url": f"udpin://127.0.0.1:{port}", "heartbeat_timeout_s": 2.0, "upload_attempts": 3,
                         "mission_audit_s": 1.0},
           "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{zport}"], "multicast_scouting": False}}
    raw.update(kw)
    return raw


def _client(zport):
    import zenoh

    from sensors.zenoh_config import ZenohSettings, to_zenoh_config

    return zenoh.open(to_zenoh_config(ZenohSettings.connecting_to(f"tcp/127.0.0.1:{zport}")))


class Collector:
    def __init__(self, session, vid):
        self.lock = threading.Lock()
        self.status, self.events = [], []
        self.subs = [session.declare_subscriber(f"uav/{vid}/status", self._cb(self.status)),
                     session.declare_subscriber(f"uav/{vid}/events", self._cb(self.events))]

    def _cb(self, into):
        def cb(sample):
            with self.lock:
                into.append(json.loads(sample.payload.to_bytes()))
        return cb

    def messages(self, kind=None):
        with self.lock:
            return [e["message"] for e in self.events if kind is None or e["kind"] == kind]

    async def told(self, *fragments, timeout_s=5.0):
        """Wait until an event holding every fragment arrived: events reach a subscriber through Zenoh some
        time after the daemon published them (a command's reply can overtake them)."""
        await async_wait_until(lambda: any(all(f in m for f in fragments) for m in self.messages()), timeout_s,
                               f"an event with {fragments!r}")


@pytest.fixture
async def running(make_emulator, emu_scenario, plan, tmp_path):
    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=0.3, mission_timeout_s=1.5)
    em.start()
    zport = _tcp_port()
    cfg = parse_config(_raw_cfg(port, zport, tmp_path / "state"), "test")
    d = Daemon(cfg, emu_scenario, notifier=SdNotify(path=""), plan=plan)
    stop = asyncio.Event()
    task = asyncio.create_task(d.run(stop))
    await async_wait_until(lambda: d.bus is not None, 10.0, "daemon up")
    client = await asyncio.to_thread(_client, zport)
    col = Collector(client, "t1")
    await async_wait_until(lambda: d.state == "ready", 30.0, "mission uploaded")
    yield em, d, client, col
    stop.set()
    t0 = time.monotonic()
    try:
        rc = await asyncio.wait_for(asyncio.shield(task), 5.0)
    except asyncio.TimeoutError:
        # A stop that hangs: what every task and thread was doing, for the failure message.
        import faulthandler
        import io
        import tempfile

        out = io.StringIO()
        for t in asyncio.all_tasks():
            t.print_stack(limit=12, file=out)
        with tempfile.TemporaryFile("w+") as f:
            faulthandler.dump_traceback(f, all_threads=True)
            f.seek(0)
            threads = f.read()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        client.close()
        raise AssertionError(f"the daemon did not stop within 5 s\n--- tasks ---\n{out.getvalue()[-8000:]}"
                             f"\n--- threads ---\n{threads[-8000:]}")
    assert rc == 0 and time.monotonic() - t0 < 5.0
    client.close()


async def _cmd(client, name):
    return await asyncio.to_thread(send_command, client, "t1", name, 10.0)


async def _resume_over_someone_elses_mission(client, d, em, tries: int = 10) -> dict:
    """``resume`` as the daemon tells an operator to: an aircraft where no route starts (turning
    toward the fence, say) is tried again a second later, from elsewhere.  Each refusal must leave
    the autonomy standing by and the vehicle's mission untouched."""
    for _ in range(tries):
        held = em.mission_items()
        r = await asyncio.to_thread(send_command, client, "t1", "resume", 10.0)
        if r["ok"]:
            return r
        assert "try again from elsewhere" in r["error"], r
        assert d.state == "paused" and d._replaced is not None and em.mission_items() == held
        await asyncio.sleep(1.0)
    raise AssertionError(f"resume refused {tries} times in a row: {r}")


class _FlownTrack:
    """The aircraft's positions (ENU, m) as the daemon saw them, sampled every ``every_s`` of
    wall time while the ``async with`` block runs."""

    def __init__(self, d, every_s: float = 0.02):
        self.d, self.every_s, self.points = d, every_s, []

    async def _sample(self):
        while True:
            vs = self.d.vehicle_state(self.d.now_s())
            if vs is not None:
                self.points.append(np.asarray(vs.pos_enu_m, float))
            await asyncio.sleep(self.every_s)

    async def __aenter__(self):
        self._task = asyncio.create_task(self._sample())
        return self

    async def __aexit__(self, *exc):
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)
        self.points = np.array(self.points)


def _flown_over(d, milestones, track: np.ndarray) -> bool:
    """Whether each milestone lies within the camera footprint (and the waypoint radius) of a
    position of ``track``, horizontally, give or take the longest gap between two samples."""
    sc = d.scenario
    slack_m = float(np.max(np.linalg.norm(np.diff(track[:, :2], axis=0), axis=1)))
    for m in milestones:
        p = d.autonomy.plan.all_milestones_m[m]
        dist = np.linalg.norm(track[:, :2] - p[None, :2], axis=1)
        reach = np.minimum(sc.camera.footprint_radius_m(np.maximum(track[:, 2], 0.0)), sc.uav.wp_radius_m)
        if not np.any(dist <= reach + slack_m):
            return False
    return True


async def test_commands_status_and_events(running):
    em, d, client, col = running
    assert (await _cmd(client, "resume"))["ok"] is False  # not paused yet
    r = await _cmd(client, "start")
    assert r == {"ok": True, "error": ""}
    assert em.armed and em.custom_mode == 10
    assert (await _cmd(client, "start"))["ok"] is False
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    assert (await _cmd(client, "pause"))["ok"] and d.state == "paused"
    await async_wait_until(lambda: em.custom_mode == 12, 5.0, "LOITER")
    assert (await _cmd(client, "resume"))["ok"] and em.custom_mode == 10
    r = await _cmd(client, "replan")
    assert set(r) == {"ok", "error"} and (r["ok"] or r["error"].startswith("replan"))
    assert (await _cmd(client, "return"))["ok"] and em.custom_mode == 11
    assert d.state == "returning"
    # A pause during the return holds the aircraft; resume goes on with the return, not the survey
    # (it went back to AUTO and the survey before).
    assert (await _cmd(client, "pause"))["ok"] and em.custom_mode == 12 and d.state == "paused"
    assert (await _cmd(client, "resume"))["ok"] and em.custom_mode == 11 and d.state == "returning"
    from daemon.status import query_status

    st = await asyncio.to_thread(query_status, client, "t1")
    assert validate_status(st) == [] and st["vehicle_id"] == "t1" and st["events_dropped"] == 0
    for junk in (b"{]", b"[" * 100_000 + b"]" * 100_000, json.dumps({"command": "x" * 1_000_000}).encode()):
        bad = await asyncio.to_thread(lambda: list(client.get("uav/t1/command", payload=junk, timeout=5)))
        reply = json.loads(bad[0].ok.payload.to_bytes())  # an answer to each (nesting too deep got none)
        assert reply["ok"] is False and len(reply["error"]) < 200
    await asyncio.sleep(0.5)
    with col.lock:
        statuses, events = list(col.status), list(col.events)
    assert len(statuses) >= 3 and all(validate_status(s) == [] for s in statuses)
    assert events and all(validate_event(e) == [] for e in events)
    kinds = {e["kind"] for e in events}
    assert {"state", "command"} <= kinds
    event_states = {e["state"] for e in events if e["kind"] == "state"}
    assert event_states >= {"flying", "paused", "returning"}  # every commanded transition is an event
    # "ready" comes before the collector's subscription may have matched (Zenoh drops what is put
    # before that), so it is checked where the daemon announced it for certain: its sd_notify STATUS.
    assert any(m.startswith("STATUS=ready") for m in d.notify.sent)
    assert "flying" in {s["state"] for s in statuses}


async def test_start_is_refused_while_the_aircraft_faces_a_building_then_flies_once_turned(running):
    import math

    from autonomy.takeoff import fly_climb_out
    from autonomy.world import World
    from sitl.truth import runway_heading_rad

    em, d, client, col = running
    sc = d.autonomy.scenario
    world = World.known_from(sc)
    # The compass bearing whose climb-out runs deepest into a known building of dtu-paper.
    blocked = min(range(0, 360, 5), key=lambda b: fly_climb_out(sc, world, math.pi / 2 - math.radians(b)).clearance_m)
    em.turn_on_ground(blocked)
    await async_wait_until(lambda: d.vehicle.snapshot.heading_deg is not None
                           and abs((d.vehicle.snapshot.heading_deg - blocked + 180) % 360 - 180) < 1.0, 10.0, "turned")
    r = await _cmd(client, "start")
    assert r["ok"] is False and f"climb-out on heading {blocked} deg passes" in r["error"], r
    assert "(clear headings: " in r["error"] and "130-340" in r["error"]
    assert not em.armed and d.state == "ready"
    runway = math.degrees(math.pi / 2 - runway_heading_rad(sc)) % 360.0
    em.turn_on_ground(runway)
    await async_wait_until(lambda: abs((d.vehicle.snapshot.heading_deg - runway + 180) % 360 - 180) < 1.0, 10.0,
                           "turned back")
    r = await _cmd(client, "start")
    assert r == {"ok": True, "error": ""}
    assert em.armed and em.custom_mode == 10
    await col.told("take-off climb-out on heading", "clear of the known buildings")


async def test_a_pilot_taking_over_stands_the_autonomy_by_and_auto_brings_it_back(running):
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    steps = []
    real_step = d.autonomy.step
    d.autonomy.step = lambda *a, **k: (steps.append(1), real_step(*a, **k))[1]
    assert em.pilot_mode(5)  # FBWA on the pilot's switch
    await async_wait_until(lambda: d.state == "paused", 5.0, "standing by")
    n = len(steps)
    await asyncio.sleep(1.0)
    assert len(steps) == n  # no autonomy step (so no mission or speed command) while the pilot flies
    assert em.custom_mode == 5  # and the daemon did not switch back
    assert em.pilot_mode(10)  # AUTO again
    await async_wait_until(lambda: d.state == "flying", 5.0, "flying again")
    await async_wait_until(lambda: len(steps) > n, 5.0, "stepping again")

    await col.told("switched to FBWA")  # both changes told on the bus
    await col.told("AUTO again")


def _foreign_mission(emu_scenario, n_waypoints):
    """Another ground station's mission: a box of ``n_waypoints`` waypoints near the entry."""
    import numpy as np

    from daemon.vehicle import raw_items

    ring = [(150.0 * np.cos(k * 2 * np.pi / n_waypoints), 150.0 * np.sin(k * 2 * np.pi / n_waypoints), 180.0)
            for k in range(n_waypoints)]
    return raw_items(emu_scenario, np.array(ring), takeoff=False)


async def test_a_mission_uploaded_by_another_ground_station_in_flight_stands_the_autonomy_by(running):
    """The autonomy counts its progress on its own mission's items: flying someone else's, it would
    mark milestones visited that were never flown and amend a mission that is gone.  It stands by
    until resume, which plans the rest of the survey from where the aircraft is."""
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    async with _FlownTrack(d) as track:
        visited = set(d.autonomy.visited)
        # The operator cuts the last two items off in a ground station: same airspace, another mission.
        foreign = list(d.vehicle.last_good)[:-2]
        assert len(foreign) > em.current_index + 3
        em.other_gcs_upload(foreign)
        await async_wait_until(lambda: d.state == "paused", 10.0, "standing by")
        changes = d.mission_changes
        held = em.mission_items()
        await asyncio.sleep(1.5)
    assert d.mission_changes == changes and em.mission_items() == held  # nothing written over it
    # No progress counted on someone else's items: only on milestones the aircraft was over.
    assert _flown_over(d, d.autonomy.visited - visited, track.points)
    assert any("changed by someone else" in e["message"] for e in d.events)  # (the bus: tested elsewhere)
    await _resume_over_someone_elses_mission(client, d, em)
    await async_wait_until(lambda: d.state == "flying", 10.0, "flying the survey again")
    assert d.mission_changes == changes + 1 and em.mission_items() != held
    assert len(em.mission_items()) == len(d.vehicle.last_good) and d._replaced is None


async def test_another_stations_upload_of_the_same_item_count_is_seen_by_the_in_flight_audit(running):
    """MISSION_CURRENT's count cannot tell this upload from ours: the audit's read-back does."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    audits = d.mission_audits
    await async_wait_until(lambda: d.mission_audits >= audits + 1, 5.0, "an audit that agrees")
    assert d.state == "flying"  # our own mission read back: nothing to say
    ours = list(d.vehicle.last_good)
    k = len(ours) - 2  # a waypoint ahead moved ~30 m north: same count, another mission
    foreign = ours[:k] + [dataclasses.replace(ours[k], x=ours[k].x + 2700)] + ours[k + 1:]
    em.other_gcs_upload(foreign)
    await async_wait_until(lambda: d.state == "paused", 5.0, "standing by")
    assert any("read back" in e["message"] and "someone else" in e["message"] for e in d.events)
    changes, held = d.mission_changes, em.mission_items()
    await asyncio.sleep(1.5)
    assert d.mission_changes == changes and em.mission_items() == held  # nothing written over it
    await _resume_over_someone_elses_mission(client, d, em)
    await async_wait_until(lambda: d.state == "flying", 10.0, "flying the survey again")
    assert d.mission_changes == changes + 1 and d._replaced is None and em.mission_items() != held


async def test_a_daemon_restarted_over_someone_elses_mission_stands_by_until_resume(make_emulator, plan, tmp_path):
    """Changed by another ground station while the daemon was down: the restarted daemon treats it
    as it would in flight -- the vehicle's mission untouched, the autonomy standing by on its own
    progress -- and resume plans the rest of its survey from where the aircraft is."""
    import dataclasses

    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=0.3, mission_timeout_s=1.5)
    em.start()
    zport = _tcp_port()
    cfg = parse_config(_raw_cfg(port, zport, tmp_path / "state", auto_start=True), "test")

    async def run_daemon():
        d = Daemon(cfg, None, notifier=SdNotify(path=""), plan=plan)
        stop = asyncio.Event()
        return d, stop, asyncio.create_task(d.run(stop))

    d, stop, task = await run_daemon()
    await async_wait_until(lambda: d.state == "flying" and em.current_index >= 3, 60.0, "flying the survey")
    ours = list(d.vehicle.last_good)
    stop.set()
    assert await asyncio.wait_for(task, 5.0) == 0
    progress = json.loads((tmp_path / "state" / "progress.json").read_text())
    assert progress["own_seq"] >= 2  # (telemetry of the current item lags the emulator a little)
    k = len(ours) - 2
    em.other_gcs_upload(ours[:k] + [dataclasses.replace(ours[k], y=ours[k].y + 3000)] + ours[k + 1:])
    held = em.mission_items()
    d, stop, task = await run_daemon()
    try:
        await async_wait_until(lambda: any("re-attach" in e["message"] and "someone else" in e["message"]
                                           for e in d.events), 30.0, "someone else's mission told")
        await async_wait_until(lambda: d.state == "paused", 5.0, "standing by")
        assert d._replaced == (len(held), progress["own_seq"]) and d.vehicle.last_good == ours
        await asyncio.sleep(1.5)
        assert em.mission_items() == held and d.mission_changes == 0 and em.custom_mode == 10
        client = await asyncio.to_thread(_client, zport)
        try:
            await _resume_over_someone_elses_mission(client, d, em)
        finally:
            client.close()
        await async_wait_until(lambda: d.state == "flying", 10.0, "flying its survey again")
        assert d.mission_changes == 1 and em.mission_items() != held and d._replaced is None
        assert em.reached.count(1) == 1  # never a second take-off
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5.0) == 0


async def test_a_mission_changed_on_the_ground_is_uploaded_again_before_the_take_off(running, emu_scenario):
    em, d, client, col = running
    ours = list(d.vehicle.last_good)
    em.other_gcs_upload(_foreign_mission(emu_scenario, 4))
    assert (await _cmd(client, "start"))["ok"]
    from daemon.vehicle import same_mission

    assert same_mission(await d.vehicle.download(), ours)
    assert any("uploading it again before the take-off" in e["message"] for e in d.events)


def test_the_feed_loss_loiter_does_not_switch_back_to_auto_over_a_pilot():
    import types

    from daemon.service import Daemon

    events, states, modes = [], [], []

    async def set_mode(m):
        modes.append(m)

    snap = types.SimpleNamespace(custom_mode=5, flying=True, mode="FBWA")  # the pilot switched during the LOITER
    d = types.SimpleNamespace(state="paused", _failsafe_paused=True, _feed_seen=True, feed_alive=lambda: True,
                              _feed_outage_told=False, _feed_failsafe_next_mono=None, _feed_resume_next_mono=0.0,
                              _feed_resume_told=None,
                              cfg=types.SimpleNamespace(failsafe=types.SimpleNamespace(feed_loss="loiter")),
                              vehicle=types.SimpleNamespace(snapshot=snap, set_mode=set_mode),
                              event=lambda kind, message, **f: events.append((kind, message)),
                              set_state=lambda st, why="": states.append(st))
    asyncio.run(Daemon._feed_failsafe(d))  # the feed is back
    assert d._failsafe_paused is False and states == [] and events[0][0] == "warning"
    assert modes == []  # not switched back to AUTO over the pilot


async def test_a_mission_verified_on_the_vehicle_is_kept_when_only_its_current_item_is_refused(running):
    from autonomy.core import SetMission

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    a = d.autonomy
    before = a.mission
    changed = tuple(before[:-1])  # one waypoint fewer: a different mission
    em.deny_command(224)
    cmd = SetMission(changed, 3, 3, "test")
    a.mission = changed  # as Autonomy._set_mission leaves it when it returns the command
    a._previous_mission = before
    assert await d.apply(cmd) is False
    assert a.mission == changed  # not reverted: the vehicle holds it
    em.clear_faults()
    await col.told("current item 3 was not set")


async def test_a_refused_speed_change_is_told_and_undone_in_the_autonomy(running):
    """DO_CHANGE_SPEED refused by the vehicle: a warning naming the speed the autonomy now predicts
    with, which is the speed told before (not the refused one)."""
    from autonomy.core import SetSpeed

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    a = d.autonomy
    cruise = a.speed_target_mps
    em.deny_command(178)  # MAV_CMD_DO_CHANGE_SPEED
    # Under the autonomy lock, as a tick holds it: else a tick in between can see the slow speed
    # with no conflict, tell cruise again, and the refusal then undoes that one (a flaky 22.5 m/s).
    async with d._autonomy_lock:
        a._speed_told(0.75 * cruise)  # as Autonomy._act leaves it when it returns the command
        assert await d.apply(SetSpeed(0.75 * cruise, "test")) is False
        assert a.speed_target_mps == cruise
    em.clear_faults()
    await col.told(f"the autonomy predicts the flight at {cruise:.1f} m/s")


async def test_a_replan_whose_current_item_is_refused_says_the_new_mission_flies(running):
    """The operator's replan uploaded and verified, only DO_SET_MISSION_CURRENT refused: the reply
    must say the new mission is on the vehicle (it flies it, from its old target on), not that
    the vehicle refused it and the previous one keeps flying."""
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    em.deny_command(224)
    r = await _cmd(client, "replan")
    if "no safe amendment" in r["error"]:
        pytest.skip(f"no amendment from here: {r['error']}")
    assert r["ok"] is False and "the new mission is on the vehicle" in r["error"], r
    assert "previous one keeps flying" not in r["error"]
    assert len(em.mission_items()) == len(d.vehicle.last_good)


async def test_auto_refused_when_the_feed_is_back_is_told_once_and_asked_again_at_a_bounded_rate(running):
    """feed_loss = loiter: the feed lost, LOITER; the feed back, AUTO refused.  The aircraft stays
    in LOITER, the refusal is one error event (it was a command and an event at every watchdog
    cycle, 0.67 s), and once AUTO is accepted the survey goes on."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, feed_loss="loiter"))
    alive = [False]
    d.feed_alive = lambda: alive[0]  # the feed as the failsafe sees it
    d._feed_seen = True
    await async_wait_until(lambda: d.state == "paused" and em.custom_mode == 12, 10.0, "feed-loss LOITER")
    em.deny_mode(10)
    modes = []
    real_set_mode = d.vehicle.set_mode
    d.vehicle.set_mode = lambda m: (modes.append(m), real_set_mode(m))[1]
    alive[0] = True
    await async_wait_until(lambda: modes, 5.0, "AUTO asked")
    await asyncio.sleep(3.0)
    assert em.custom_mode == 12 and d.state == "paused"
    refused = [m for m in col.messages("error") if m.startswith("resuming after the feed came back failed")]
    assert len(refused) == 1, refused
    assert len(modes) <= 3, modes  # asked again every 2 s, not at every watchdog cycle (0.67 s)
    with em._lock:
        em.faults.denied_modes.clear()
    await async_wait_until(lambda: d.state == "flying" and em.custom_mode == 10, 10.0, "AUTO again")


async def test_a_feed_loss_failsafe_refused_in_both_modes_is_told_once_and_asked_again_at_a_bounded_rate(running):
    """feed_loss = loiter, LOITER and RTL both refused: the aircraft stays in AUTO (said once, as
    is the feed's silence), both modes are asked again every 2 s, not at every watchdog cycle,
    and once LOITER is accepted the failsafe holds."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, feed_loss="loiter"))
    em.deny_mode(12)
    em.deny_mode(11)
    modes = []
    real_set_mode = d.vehicle.set_mode
    d.vehicle.set_mode = lambda m: (modes.append(m), real_set_mode(m))[1]
    d.feed_alive = lambda: False
    d._feed_seen = True
    await async_wait_until(lambda: modes, 5.0, "the failsafe tried")
    await asyncio.sleep(3.0)
    assert em.custom_mode == 10 and d.state == "flying"
    failed = [m for m in col.messages("error") if m.startswith("sensor feed lost: failsafe loiter failed")]
    # (with no feed in this test, "failsafe continue" was told before the loiter was configured)
    silent = [m for m in col.messages("warning") if m.startswith("sensor feed silent") and m.endswith("failsafe loiter")]
    assert len(failed) == 1 and "stays in AUTO" in failed[0] and len(silent) == 1, (failed, silent)
    assert len(modes) <= 6, modes  # LOITER and RTL every 2 s, not at every watchdog cycle (0.67 s)
    with em._lock:
        em.faults.denied_modes.clear()
    await async_wait_until(lambda: d.state == "paused" and em.custom_mode == 12, 10.0, "LOITER at last")


def test_the_watchdog_is_petted_through_a_slow_mission_change_within_its_bound():
    """A tick awaiting a mission change through a lossy link (10 s at 10% loss) is not a hung loop:
    systemd's watchdog (5 s) would kill the daemon mid-upload and its restart write the mission
    again through the same link.  Beyond the change's own bound it is hung."""
    import types

    from daemon.service import Daemon

    v = types.SimpleNamespace(change_started_mono=None, change_budget_s=60.0)
    d = types.SimpleNamespace(_last_tick_mono=100.0, cfg=types.SimpleNamespace(loop_hz=10.0), vehicle=v)
    assert Daemon._loop_healthy(d, 101.0)
    assert not Daemon._loop_healthy(d, 103.0)  # no tick for 3 s and no change: hung
    v.change_started_mono = 100.0
    assert Daemon._loop_healthy(d, 159.0)  # 59 s into a change bounded at 60 s
    assert not Daemon._loop_healthy(d, 161.0)
    d.vehicle = None
    assert not Daemon._loop_healthy(d, 103.0)


async def test_a_change_whose_final_ack_is_lost_is_done_and_its_slowness_told(running):
    """The vehicle stores the new mission but its final MISSION_ACK is lost: MAVSDK gives the upload
    up after its retries (seconds), the read-back shows the mission complete, and the change is
    done -- told as slow (the link loses messages), and counted in the status."""
    from autonomy.core import SetMission

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    a = d.autonomy
    before = a.mission
    changed = tuple(before[:-1])
    a.mission = changed
    a._previous_mission = before
    em.lose_upload_acks(1)
    assert await d.apply(SetMission(changed, 3, 3, "test")) is True
    await col.told("the mission change took")
    link = d.status()["mission_link"]
    assert link["changing_s"] is None  # no change under way now
    assert link["final_acks_lost"] == 1 and link["attempts_failed"] == 0 and link["last_change_s"] > 1.0
    assert d.vehicle.last_good is not None and not d.vehicle.mission_suspect


async def test_the_coverage_is_swept_while_the_tick_awaits_a_slow_mission_change(running):
    """A change the autonomy step commands holds its tick for as long as the change takes (here a
    lost final MISSION_ACK: seconds); the camera's coverage is still swept meanwhile, at its own
    rate, not as one chord from before the change to after it."""
    from autonomy.core import SetMission, StepResult

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 4, 60.0, "past the entry")
    a = d.autonomy
    step = a.step
    before = a.mission
    changed = tuple(before[:-1])

    def step_once(*args, **kw):  # the next step commands the change, as a dodge would
        a.step = step
        a.mission, a._previous_mission = changed, before
        return StepResult((SetMission(changed, 4, 4, "test"),), ())

    swept = []
    sweep = d._sweep

    def sweep_seen(pos_enu_m):
        if d.vehicle.change_started_mono is not None:
            swept.append((time.monotonic(), tuple(pos_enu_m)))
        sweep(pos_enu_m)

    d._sweep = sweep_seen
    em.lose_upload_acks(1)
    a.step = step_once
    await async_wait_until(lambda: d.vehicle.change_started_mono is not None, 10.0, "the change under way")
    t0, ticks, fraction0 = time.monotonic(), d.loop_ticks, d.raster.fraction
    await async_wait_until(lambda: d.vehicle.change_started_mono is None, 60.0, "the change done")
    took_s = time.monotonic() - t0
    assert d.loop_ticks in (ticks, ticks + 1)  # the tick awaited the change
    assert took_s > 1.0
    # Swept at its rate (5 Hz of flight) as the aircraft flew, not once after the change.
    from daemon.service import COVERAGE_HZ

    assert len(swept) >= 0.5 * took_s * min(d.cfg.loop_hz, COVERAGE_HZ * d.cfg.clock_scale), (len(swept), took_s)
    assert len({p for _, p in swept}) >= 0.5 * len(swept)
    assert d.raster.fraction > fraction0
    await col.told("the mission change took")
    assert d.status()["mission_link"]["final_acks_lost"] == 1


async def test_a_failing_autonomy_step_is_survived_and_three_in_a_row_apply_the_daemon_loss_failsafe(running):
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, daemon_loss="loiter"))
    real_step = d.autonomy.step

    def broken(*a, **k):
        raise RuntimeError("boom")

    d.autonomy.step = broken
    await async_wait_until(lambda: em.custom_mode == 12 and d.state == "paused", 10.0, "failsafe LOITER")
    assert d.tick_errors >= 3
    ticks = d.loop_ticks
    await asyncio.sleep(0.5)
    assert d.loop_ticks > ticks  # the loop lives on
    await col.told("autonomy step failed (RuntimeError: boom)")
    assert sum("autonomy step failed (RuntimeError: boom)" in m for m in col.messages("error")) == 1  # once per run
    d.autonomy.step = real_step
    assert (await _cmd(client, "resume"))["ok"] and d.state == "flying"
    errors = d.tick_errors
    await asyncio.sleep(1.0)
    assert d.tick_errors == errors and d.status()["tick_errors"] == errors


async def test_a_refused_rtl_failsafe_falls_back_to_loiter_and_says_so(running):
    """ArduPlane may refuse RTL (a mode denied, no home): the daemon_loss failsafe must then hold
    the aircraft in LOITER, not leave it in AUTO with nobody protecting its mission, and say so --
    for three failed steps in a row as for a stopping daemon; with LOITER refused too, it says
    which mode the aircraft is left in."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, daemon_loss="return"))
    em.deny_mode(11)  # RTL
    real_step = d.autonomy.step

    def broken(*a, **k):
        raise RuntimeError("boom")

    d.autonomy.step = broken
    await async_wait_until(lambda: em.custom_mode == 12 and d.state == "paused", 10.0, "LOITER instead of RTL")
    await col.told("failsafe return refused", "LOITER instead")
    d.autonomy.step = real_step
    assert (await _cmd(client, "resume"))["ok"] and em.custom_mode == 10 and d.state == "flying"
    await d._on_stop()  # the daemon stopping with daemon_loss = return: RTL refused, LOITER
    assert em.custom_mode == 12
    await col.told("daemon stopping: failsafe return refused", "LOITER instead")
    em.pilot_mode(10)
    em.deny_mode(12)  # LOITER too: the aircraft stays in AUTO, and the event says so
    await async_wait_until(lambda: d.vehicle.snapshot.custom_mode == 10, 5.0, "AUTO seen")
    d.state = "flying"  # (the stop above ended it: stopping again from flight)
    await d._on_stop()
    assert em.custom_mode == 10
    await col.told("daemon stopping: failsafe return failed", "the aircraft stays in AUTO")


async def test_the_failsafe_of_failing_steps_is_asked_again_while_both_modes_are_refused(running):
    """Steps failing for good, LOITER and RTL both refused at the third: the failsafe was tried that
    once, and the aircraft flew on in AUTO unprotected however long the defect lasted.  Now it is
    asked again every 2 s, told once, and applied when the autopilot accepts the mode."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, daemon_loss="loiter"))
    em.deny_mode(12)  # LOITER
    em.deny_mode(11)  # RTL

    def broken(*a, **k):
        raise RuntimeError("boom")

    d.autonomy.step = broken
    await col.told("failsafe loiter failed", "the aircraft stays in AUTO")
    await asyncio.sleep(3.0)  # more failing steps, another try or two: refused, not told again
    assert em.custom_mode == 10 and d.state == "flying"
    assert sum("failsafe loiter failed" in m for m in col.messages("error")) == 1
    with em._lock:
        em.faults.denied_modes.clear()
    await async_wait_until(lambda: em.custom_mode == 12 and d.state == "paused", 5.0, "LOITER once accepted")


async def test_an_autopilot_rebooted_in_flight_is_told_and_start_flies_the_checked_mission_again(running):
    """ArduPlane rebooted in flight comes back disarmed, INITIALISING then MANUAL, here with its
    mission lost.  The daemon must not go on believing the aircraft flies (it stepped on it, and
    refused start for ever: "state is flying"): an error event, state ready, no step; start
    uploads the last good mission again (the vehicle's is not it) before it arms and flies."""
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    good = list(d.vehicle.last_good)
    em.reboot(lose_mission=True)  # the stored mission erased (a storage fault, a firmware update)
    await async_wait_until(lambda: d.state == "ready", 10.0, "ready after the reboot")
    await col.told("the vehicle disarmed in flight")
    steps = []
    real_step = d.autonomy.step
    d.autonomy.step = lambda *a, **k: (steps.append(1), real_step(*a, **k))[1]
    await async_wait_until(lambda: em.custom_mode == 0, 10.0, "MANUAL after the boot")
    await asyncio.sleep(1.0)
    assert steps == [] and d.state == "ready" and not em.armed  # standing by, nothing commanded
    r = await _cmd(client, "start")
    assert r == {"ok": True, "error": ""}, r
    assert em.armed and em.custom_mode == 10 and d.state == "flying"
    from daemon.vehicle import same_mission

    assert len(em.mission_items()) == len(good)  # the last good mission again, not the lost one
    assert same_mission(d.vehicle.last_good, good)
    await col.told("is not the one this daemon uploaded")
    await async_wait_until(lambda: len(steps) > 0, 5.0, "stepping again")


@pytest.mark.slow
async def test_no_coverage_is_counted_across_a_link_loss(running):
    """The autopilot silent for 8 s (40 s of flight at 5x, over a kilometre): what the camera saw
    meanwhile is unknown, so the coverage sweep starts again where the aircraft is when the link
    is back, instead of counting the straight chord from where it was before as seen."""
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3 and d._entered, 60.0, "past the entry")
    segments = []
    real_sweep = d.raster.sweep
    d.raster.sweep = lambda p0, p1, r0, r1: (segments.append(float(np.hypot(*(np.asarray(p1)[:2] - np.asarray(p0)[:2])))),
                                             real_sweep(p0, p1, r0, r1))[1]
    em.go_silent(8.0)
    await async_wait_until(lambda: not d.vehicle.connected, 10.0, "link lost")
    await async_wait_until(lambda: d.vehicle.connected, 30.0, "link back")
    n = len(segments)
    await async_wait_until(lambda: len(segments) > n + 5, 10.0, "sweeping again")
    assert segments and max(segments) < 200.0, max(segments)  # a tick's flight is ~15 m at 5x


async def test_a_start_retried_while_the_arming_is_refused_tells_each_thing_once(running):
    """The arming refused (a pre-arm check): the start is retried every 2 s until it arms.  The
    refusal is one error event, and the climb-out check that passes at every try one info event,
    not one every 2 s (30 a minute pushed the refusal out of the event log); once armed, it flies."""
    em, d, client, col = running
    em.deny_command(400)  # MAV_CMD_COMPONENT_ARM_DISARM
    r = await _cmd(client, "start")
    assert r["ok"] is False and "did not arm" in r["error"], r
    await asyncio.sleep(2.5)  # another retry or two
    assert not em.armed and d.state == "ready"
    climb = [m for m in (e["message"] for e in d.events) if m.startswith("take-off climb-out")]
    refused = [m for m in (e["message"] for e in d.events) if m.startswith("start failed: arm: refused")]
    assert len(climb) == 1 and len(refused) == 1, (climb, refused)
    with em._lock:
        em.faults.denied_commands.clear()
    await async_wait_until(lambda: d.state == "flying" and em.armed and em.custom_mode == 10, 10.0, "flying")


async def test_a_start_whose_auto_is_refused_disarms_the_aircraft_again(running):
    """Armed, then AUTO refused: the aircraft stood armed on the ground in its old mode, a live
    motor nobody expects, until the next try.  Now disarmed again, said once; AUTO allowed, it flies."""
    em, d, client, col = running
    em.deny_mode(10)  # AUTO
    r = await _cmd(client, "start")
    assert r["ok"] is False, r
    await async_wait_until(lambda: any("disarmed again" in e["message"] for e in d.events), 10.0, "the refusal told")
    await asyncio.sleep(2.5)  # another try: armed and disarmed again, not told again
    assert not em.armed and em.custom_mode != 10 and d.state == "ready"
    told = [e["message"] for e in d.events if e["message"].startswith("start failed")]
    assert len(told) == 1 and "mode AUTO: refused" in told[0] and told[0].endswith("(disarmed again); retrying every 2 s"), told
    with em._lock:
        em.faults.denied_modes.clear()
    await async_wait_until(lambda: d.state == "flying" and em.armed and em.custom_mode == 10, 10.0, "flying")


async def test_no_take_off_without_a_sensor_feed_when_its_loss_has_a_failsafe(running):
    """feed_loss = loiter and no detection message ever (the feed not started, another vehicle id):
    the failsafe guards only a feed lost in flight, and the aircraft took off blind.  Now the start
    is refused, told once while it is retried; once the feed is alive, it flies."""
    import dataclasses

    em, d, client, col = running
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, feed_loss="loiter"))
    r = await _cmd(client, "start")
    assert r["ok"] is False, r
    await asyncio.sleep(2.5)  # a retry: refused again, not told again
    assert not em.armed and d.state == "ready"
    told = [e["message"] for e in d.events if e["message"].startswith("start failed: no sensor feed")]
    assert len(told) == 1 and "does not take off without one" in told[0], told
    d.feed_alive = lambda: True  # the feed's messages arrive (their liveness is the feed tests')
    await async_wait_until(lambda: d.state == "flying" and em.armed and em.custom_mode == 10, 10.0, "flying")


async def test_a_feed_never_heard_in_flight_meets_the_feed_loss_failsafe(running):
    """The aircraft flying (here: started with feed_loss = continue), no detection message ever:
    the failsafe applied only to a feed once heard, so a daemon re-attached to a flying aircraft
    without its sensor flew it blind for good.  Now the timeout runs from the daemon's start."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    assert not d._feed_seen
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, feed_loss="loiter"))
    await async_wait_until(lambda: em.custom_mode == 12 and d.state == "paused", 5.0, "the feed-loss LOITER")
    await col.told("sensor feed silent", "failsafe loiter")


async def test_an_initial_upload_refused_over_and_over_is_told_once_and_done_when_accepted(make_emulator, plan, tmp_path):
    """The vehicle NACKs an item of every upload on the ground: the daemon retries (upload_attempts,
    then every 2 s) and says so once, not an error event every 3-4 s; accepted, it is ready."""
    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=0.3, mission_timeout_s=1.5)
    em.nack_mission_item(5)
    em.start()
    cfg = parse_config(_raw_cfg(port, _tcp_port(), tmp_path / "state"), "test")
    d = Daemon(cfg, None, notifier=SdNotify(path=""), plan=plan)
    stop = asyncio.Event()
    task = asyncio.create_task(d.run(stop))
    try:
        await async_wait_until(lambda: d.vehicle is not None and d.vehicle.upload_failures >= 9, 30.0,
                               "three rounds of refused uploads")
        failed = [e["message"] for e in d.events if e["message"].startswith("initial mission upload failed")]
        assert len(failed) == 1 and "PROTOCOL_ERROR" in failed[0], failed
        assert d.state == "planning"
        with em._lock:
            em.faults.nack_items.clear()
        await async_wait_until(lambda: d.state == "ready", 15.0, "uploaded once accepted")
        assert len(em.mission_items()) == len(d.vehicle.last_good)
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5.0) == 0


async def test_a_daemon_stopping_during_a_link_loss_says_its_failsafe_was_not_applied(running):
    """daemon_loss = loiter, stopped while the autopilot is silent: no mode can be commanded, and
    the stop must say so, not that the aircraft stays on its last good mission."""
    import dataclasses

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 3, 60.0, "past the entry")
    d.cfg = dataclasses.replace(d.cfg, failsafe=dataclasses.replace(d.cfg.failsafe, daemon_loss="loiter"))
    em.go_silent(8.0)
    await async_wait_until(lambda: d.state == "link_lost", 10.0, "link lost")
    await d._on_stop()
    await col.told("daemon stopping: failsafe loiter not applied: no autopilot link")
    assert not any("stays on its last good mission" in m for m in col.messages())


async def test_malformed_detections_change_only_drop_counters(running):
    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    await async_wait_until(lambda: em.current_index >= 2, 60.0, "flying")
    mission, tracks_before = d.autonomy.mission, len(d.tracker)
    before = d.feed.stats()
    junk = [b"", b"{", b"null", b"[]", json.dumps({"schema": 1}).encode(), b"\xff\xfe",
            json.dumps({"schema": 1, "stamp": time.time(), "sensor": "x", "detections": [{"kind": "cube"}]}).encode(),
            json.dumps({"schema": 99, "stamp": 0, "detections": []}).encode(), b"9" * 5000]

    def flood():
        import zenoh

        pub = client.declare_publisher("uav/t1/detections", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)  # the subscriber's declaration reaches this session first
        for k in range(5000):
            pub.put(junk[k % len(junk)])
            if k % 500 == 0:
                time.sleep(0.01)
        pub.undeclare()

    await asyncio.to_thread(flood)
    await async_wait_until(lambda: d.feed.stats()["received"] - before["received"] >= 5000, 20.0, "all received")
    after = d.feed.stats()
    assert after["callback_errors"] == 0
    # The message whose only detection is bad is kept, empty (its detection dropped and counted).
    n_kept = sum(1 for k in range(5000) if k % len(junk) == 6)
    assert after["messages_ok"] - before["messages_ok"] == n_kept
    assert after["messages_dropped"] - before["messages_dropped"] >= 5000 - n_kept  # + queue overflow of the empty ones
    assert after["detections_kept"] == before["detections_kept"]
    assert d.autonomy.mission is mission and len(d.tracker) == tracks_before
    assert d.state == "flying" and em.custom_mode == 10


def _spawn_daemon(cfg_path, log):
    return subprocess.Popen([sys.executable, "-m", "daemon.cli", "-v", "run", "--config", str(cfg_path)], cwd=str(ROOT),
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _write_cfg(path, raw):
    from tests.tomlw import dumps

    path.write_text(dumps(raw))


@pytest.mark.slow
def test_a_daemon_that_cannot_plan_says_so_in_one_line_and_exits_3(make_emulator, tmp_path):
    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0)
    em.start()
    cfgp = tmp_path / "d.toml"
    _write_cfg(cfgp, _raw_cfg(port, _tcp_port(), tmp_path / "state", auto_start=True,
                              planner={"collision_risk_threshold": 0.002}))
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "run", "--config", str(cfgp)], cwd=str(ROOT),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("uav-survey: no safe plan: ") and "threshold" in last
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr
    assert not em.armed


def test_a_bad_config_path_is_one_line_exit_2():
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "run", "--config", "/nonexistent/d.toml"], cwd=str(ROOT),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "internal error" not in r.stderr, r.stderr
    assert "/nonexistent/d.toml" in r.stderr


def test_sigterm_mid_mission_then_kill_and_reattach(make_emulator, tmp_path):
    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0)
    em.start()
    zport = _tcp_port()
    cfgp = tmp_path / "d.toml"
    raw = _raw_cfg(port, zport, tmp_path / "state", auto_start=True)
    _write_cfg(cfgp, raw)
    log = open(tmp_path / "daemon.log", "wb")
    p = _spawn_daemon(cfgp, log)
    try:
        wait_until(lambda: em.armed and em.current_index >= 3, 90.0, "flying the survey")
        # SIGTERM mid-mission: a clean stop within 5 s, the aircraft left on its mission (continue).
        seq = em.current_index
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        try:
            rc = p.wait(10.0)
        except subprocess.TimeoutExpired:
            rc = None
        # On failure the log's end says why (a forced stop leaves every thread's stack there).
        assert rc == 0, (tmp_path / "daemon.log").read_bytes()[-6000:].decode(errors="replace")
        assert time.monotonic() - t0 < 5.0
        assert em.armed and em.custom_mode == 10 and em.current_index >= seq
        progress = json.loads((tmp_path / "state" / "progress.json").read_text())
        assert progress["mission"] and progress["vehicle_id"] == "t1"
        # Restart: it re-attaches, then is killed hard and restarted again: never a new take-off.
        for k in range(2):
            p = _spawn_daemon(cfgp, log)
            wait_until(lambda: (tmp_path / "daemon.log").read_bytes().count(b"re-attached") >= k + 1, 60.0,
                       "re-attached")
            seq = em.current_index
            assert seq >= 2 and em.armed and em.custom_mode == 10
            time.sleep(2.0)
            assert em.current_index >= seq  # resumed, not restarted at the take-off
            if k == 0:
                p.kill()
                p.wait(5.0)
        assert em.reached.count(1) == 1  # the take-off was flown once
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.wait(10.0)
        log.close()


@pytest.mark.slow
def test_a_daemon_killed_mid_upload_restores_the_half_written_mission_at_its_restart(make_emulator, tmp_path):
    """ArduPilot writes an upload's items as they arrive: a daemon killed (SIGKILL, a crash, power)
    while an operator replan is being written leaves the vehicle a mission half new, half old.
    The restarted daemon must not take that over: its mission record says a change was under
    way, so it restores the last verified mission (then resumes, never taking off again)."""
    from daemon.vehicle import RawItem, same_mission

    def held():  # the emulator's stored mission in the daemon's item form
        return [RawItem(k, it.frame, it.command, int(k == 0), it.autocontinue, it.param1, it.param2, it.param3,
                        it.param4, it.x, it.y, it.z) for k, it in enumerate(em.mission_items())]

    em, port = make_emulator(speedup=5.0, boot_s=1.0, gps_fix_s=2.0, mission_timeout_s=30.0)
    em.start()
    zport = _tcp_port()
    cfgp = tmp_path / "d.toml"
    _write_cfg(cfgp, _raw_cfg(port, zport, tmp_path / "state", auto_start=True))
    logp = tmp_path / "daemon.log"
    log = open(logp, "wb")
    p = _spawn_daemon(cfgp, log)
    client = None
    try:
        wait_until(lambda: em.armed and em.current_index >= 3, 90.0, "flying the survey")
        good = held()
        record = json.loads((tmp_path / "state" / "mission.json").read_text())
        assert record["pending"] is None and len(record["last_good"]) == len(good)
        # Every item from the one after the current target on is lost: the replan's upload writes
        # the items up to there and stalls (the emulator waits 30 s before giving up).
        first_lost = em.current_index + 2
        for seq in range(first_lost, 400):
            em.drop_mission_item(seq, times=-1)
        client = _client(zport)
        threading.Thread(target=send_command, args=(client, "t1", "replan", 20.0), daemon=True).start()
        wait_until(lambda: json.loads((tmp_path / "state" / "mission.json").read_text())["pending"] is not None,
                   30.0, "the replan's upload under way")
        pending = json.loads((tmp_path / "state" / "mission.json").read_text())["pending"]
        wait_until(lambda: not same_mission(held(), good), 10.0, "items written")
        time.sleep(0.5)
        # A change being written is not an interrupted one: the autonomy waits for it, unannounced.
        assert b"unverified after an interrupted change" not in logp.read_bytes()
        p.kill()
        p.wait(5.0)
        em.clear_faults()
        mixed = held()
        assert not same_mission(mixed, good), "the cut-off upload changed nothing: the test proves nothing"
        assert not same_mission(mixed, [RawItem(*r) for r in pending])
        # Restart: the half-written mission is replaced by the last verified one before any step.
        p = _spawn_daemon(cfgp, log)
        wait_until(lambda: logp.read_bytes().count(b"re-attached") >= 1, 60.0, "re-attached")
        wait_until(lambda: same_mission(held(), good), 20.0, "the last good mission restored")
        text = logp.read_bytes().decode(errors="replace")
        assert "half-written mission" in text
        seq = em.current_index
        time.sleep(2.0)
        assert em.armed and em.custom_mode == 10 and em.current_index >= seq
        assert em.reached.count(1) == 1  # never a second take-off
        rec = json.loads((tmp_path / "state" / "mission.json").read_text())
        assert rec["pending"] is None
    finally:
        if client is not None:
            client.close()
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.wait(10.0)
        log.close()


async def test_a_buildings_first_sighting_wakes_the_loop_whose_step_answers_it_ahead(running):
    """The daemon passes every live track to the step and steps at once on a building's first
    detection: the step answers the tentative track ahead (Autonomy._speculate), and the two
    detections that confirm it change the mission."""
    from autonomy.core import FIRST_WAYPOINT_SEQ
    from sensors.messages import Detection, DetectionMessage, encode_detections

    em, d, client, col = running
    assert (await _cmd(client, "start"))["ok"]
    a = d.autonomy
    await async_wait_until(lambda: em.current_index > a.entry_seq + 1, 90.0, "surveying")
    sc = d.scenario
    xy = None
    while xy is None:
        vs = d.vehicle_state(d.now_s())
        i = vs.mission_seq - FIRST_WAYPOINT_SEQ
        assert i < len(a.mission) - 3, "the tour ended before a building could be placed"
        tr = a._predict(vs, a.mission[i:], a._leg_origin(vs, i), horizon_s=15.0)
        pts = np.array([w.pos_enu_m[:2] for w in a.mission])
        for p in tr.pos_m[tr.t_s >= 6.0, :2]:
            if (np.min(np.hypot(*(pts - p).T)) > 40.0 and sc.fence.contains_xy(p[None, :])[0]
                    and float(sc.fence.distance_to_edge_m(p)) > 60.0
                    and all(np.hypot(*(p - c.center_enu_m[:2])) > 70.0 for c in sc.cylinders)):
                xy = p
                break
        else:
            await asyncio.sleep(0.2)
    lat, lon, _ = sc.frame.enu_to_point(np.array([xy[0], xy[1], 0.0]))
    det = Detection("cylinder", lat, lon, None, 15.0, 400.0, None, 1.0, "b1")
    pub = client.declare_publisher("uav/t1/detections")
    await asyncio.sleep(0.5)  # the subscriber's declaration reaches this session first
    mission = a.mission
    pub.put(encode_detections(DetectionMessage(1, time.time(), "test", (det,))))
    await async_wait_until(lambda: a._speculated, 5.0, "answered ahead on the tentative track")
    assert a.mission is mission and not a._found
    for _ in range(2):
        pub.put(encode_detections(DetectionMessage(1, time.time(), "test", (det,))))
        await asyncio.sleep(0.02)
    await async_wait_until(lambda: a.mission is not mission, 10.0, "the mission changed")
    assert a._found
    pub.undeclare()
