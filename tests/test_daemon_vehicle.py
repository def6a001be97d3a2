"""daemon.vehicle against the ArduPlane emulator on loopback: verified mission changes, faults, link loss."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses

import numpy as np
import pytest

from daemon.vehicle import (
    LinkLost,
    MissionUploadError,
    RawItem,
    VehicleError,
    VehicleLink,
    check_layout,
    normalised,
    raw_items,
    same_mission,
    waypoints_from_items,
)
from tests.conftest_emulator import async_wait_until, emu_scenario, make_emulator  # noqa: F401

T = 20.0


def _pts(*xy, alt=60.0):
    return np.array([(x, y, alt) for x, y in xy], float)


@contextlib.asynccontextmanager
async def _link_to(make_emulator, *, mission_retry_s: float, mission_timeout_s: float, timeout_s: float,
                   upload_attempts: int):
    """A connected link to a fresh emulator with these mission-protocol timers (real seconds)."""
    em, port = make_emulator(speedup=10.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=mission_retry_s,
                             mission_timeout_s=mission_timeout_s)
    em.start()
    async with VehicleLink(f"udpin://127.0.0.1:{port}", timeout_s=timeout_s, heartbeat_timeout_s=2.0,
                           reconnect_after_s=30.0, upload_attempts=upload_attempts, backoff_s=0.05) as v:
        await v.wait_connected(T)
        await v.wait_position(T)
        yield em, v


@pytest.fixture
async def link(make_emulator):
    async with _link_to(make_emulator, mission_retry_s=0.3, mission_timeout_s=1.5, timeout_s=3.0,
                        upload_attempts=3) as em_v:
        yield em_v


def test_normalisation_folds_ardupilot_rewrites():
    a = [RawItem(0, 6, 16, 1, 1, 0, 0, 0, 0, 1, 2, 3.0), RawItem(1, 6, 16, 0, 1, 0, 0, 0, 0, 10, 20, 50.004),
         RawItem(2, 2, 178, 0, 1, 0, 20.0, -1, 0, 0, 0, 0.0)]
    b = [RawItem(0, 0, 16, 1, 1, 0, 0, 0, 0, 99, 98, 120.0), RawItem(1, 3, 16, 0, 1, 0, 0, 0, 0, 10, 20, 50.0),
         RawItem(2, 0, 178, 0, 1, 0, 20.0, -1, 0, 0, 0, 0.0)]
    assert same_mission(a, b)
    assert not same_mission(a, b[:2])
    assert not same_mission(a, [b[0], RawItem(1, 3, 16, 0, 1, 0, 0, 0, 0, 11, 20, 50.0), b[2]])
    assert normalised(a)[0] == (0,)
    with pytest.raises(ValueError):
        check_layout([RawItem(0, 0, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)])  # no current item


async def test_round_trip_and_layout(link, emu_scenario):
    em, v = link
    items = raw_items(emu_scenario, _pts((0, 300), (300, 300), (300, 0)))
    assert [i.command for i in items] == [16, 22, 16, 16, 16, 20] and items[0].current == 1
    await v.set_mission(items, None)
    got = await v.download()
    assert same_mission(got, items) and v.last_good == items
    np.testing.assert_allclose(waypoints_from_items(emu_scenario, got), _pts((0, 300), (300, 300), (300, 0)), atol=0.05)
    assert len(em.mission_items()) == len(items)


async def test_nack_drop_and_silence_leave_no_partial_mission(link, emu_scenario):
    em, v = link
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    await v.set_mission(good, None)
    before = em.mission_items()
    # One lost item: re-requested or retried, the change goes through.
    em.drop_mission_item(3, times=1)
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    await v.set_mission(new, None)
    assert same_mission(await v.download(), new)
    before = em.mission_items()
    # Refused on every attempt: typed error.  ArduPilot keeps what it wrote before the refusal
    # (truncated to the new count, item 1 new); the restore upload is refused too, so the link
    # says the mission is unverified until the vehicle takes the last good one again.
    em.nack_mission_item(2)
    with pytest.raises(MissionUploadError):
        await v.set_mission(raw_items(emu_scenario, _pts((10, 10))), None)
    assert em.mission_items() != before and v.mission_suspect
    em.clear_faults()
    await async_wait_until(lambda: not v.mission_suspect, 10.0, "restored")  # the link's background retry
    assert await v.restore_mission() is False  # nothing left to restore
    assert em.mission_items() == before and not v.mission_suspect and v.mission_restores == 1
    # An item lost for good: the vehicle times the upload out, half-written, and it is restored
    # at once where the fault lets the restore through (here: the old mission is shorter).
    em.drop_mission_item(6, times=-1)
    with pytest.raises(MissionUploadError):
        await v.set_mission(raw_items(emu_scenario, _pts((20, 20), (40, 40), (60, 60), (80, 80))), None)
    assert em.mission_items() == before and not v.mission_suspect and v.mission_restores == 2
    em.clear_faults()
    # Silence: the call is refused (or times out), the mission is untouched.
    em.go_silent(3.0)
    await async_wait_until(lambda: not v.connected, 5.0, "link lost")
    with pytest.raises(VehicleError):
        await v.set_mission(raw_items(emu_scenario, _pts((30, 30))), None)
    assert em.mission_items() == before
    with pytest.raises(LinkLost):
        await v.set_current(2)


async def test_a_change_cut_off_by_link_loss_ends_at_once_and_is_undone_when_the_link_is_back(link, emu_scenario):
    import time

    em, v = link
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    await v.set_mission(good, None)
    before = em.mission_items()
    # The upload stalls at item 4 (items 1-3 already written on the vehicle), then the link goes.
    em.drop_mission_item(4, times=-1)
    change = asyncio.create_task(v.set_mission(raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0), (0, 0))),
                                               None))
    await async_wait_until(lambda: em.mission_items() != before, 5.0, "the upload under way")
    em.go_silent(5.0)
    t0 = time.monotonic()
    with pytest.raises(MissionUploadError, match="lost"):
        await change
    # Ended by the link loss (heartbeat timeout 2 s), not by the upload's 9 s timeout.
    assert time.monotonic() - t0 < 7.0  # well before the 9 s upload timeout: a behaviour, not a speed target
    assert v.mission_suspect and em.mission_items() != before  # half new, half old on the vehicle
    em.clear_faults()
    await async_wait_until(lambda: v.connected, 15.0, "link back")
    await async_wait_until(lambda: not v.mission_suspect, 10.0, "restored")
    assert em.mission_items() == before and v.mission_restores == 1
    assert same_mission(await v.download(), good)


async def test_a_congested_link_never_leaves_a_half_written_mission(link, emu_scenario):
    """20% of every MAVLink message lost, both ways, over five mission changes: each either is
    verified on the vehicle or fails with a typed error; once the link is clean again the vehicle
    flies the last verified mission, never a mix of two."""
    em, v = link
    first = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    await v.set_mission(first, None)
    em.lose_messages(0.2, seed=7)
    done = failed = 0
    for k in range(5):
        new = raw_items(emu_scenario, _pts((0, 100 + 20 * k), (200, 200 + 10 * k), (300, 20 * k)))
        try:
            await v.set_mission(new, None)
        except VehicleError:
            failed += 1
            continue
        done += 1
        assert v.last_good == new
    em.lose_messages(0.0)
    await async_wait_until(lambda: not v.mission_suspect and v.connected, 15.0, "the link settled")
    await v.restore_mission()
    assert done >= 1, (done, failed)
    assert same_mission(await v.download(), v.last_good)  # read back over the clean link
    print(f"congested link: {done} changes verified, {failed} failed with a typed error")


async def test_an_upload_whose_final_ack_is_lost_is_read_back_and_done_without_a_second_upload(link, emu_scenario):
    """MAVSDK sends nothing after the last item and waits for the final MISSION_ACK: with that ACK
    lost it ends the upload as a TIMEOUT, though the vehicle stored and flies the whole mission.
    The read-back shows it: the change is done, not uploaded again (which under a lossy link is
    another chance to fail, and writes the mission half-new meanwhile)."""
    import time

    em, v = link
    await v.set_mission(raw_items(emu_scenario, _pts((0, 300), (300, 300))), None)
    commits = []
    real_commit = em._commit
    em._commit = lambda up: (commits.append(len(up.items)), real_commit(up))
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    em.lose_upload_acks(1)
    change = asyncio.create_task(v.set_mission(new, 3))
    await async_wait_until(lambda: commits, 5.0, "the mission stored")
    started = v.change_started_mono
    assert started is not None and not change.done()  # MAVSDK still waits for the lost ACK
    await change
    assert v.change_started_mono is None and time.monotonic() - started < v.change_budget_s
    assert commits == [len(new)]  # one upload, stored once
    assert v.upload_acks_lost == 1 and v.upload_failures == 0
    assert v.last_good == new and not v.mission_suspect and em.current_index == 3
    assert same_mission(await v.download(), new)


async def test_a_change_cut_off_mid_upload_is_undone_at_once_though_the_vehicle_is_still_receiving(
        make_emulator, emu_scenario):
    """An upload MAVSDK gives up before the last item leaves the vehicle receiving it (ArduPilot
    ends its side only after 8 s of silence) and refusing every read-back meanwhile.  The last
    good mission is uploaded again at once (a new MISSION_COUNT restarts the vehicle's receive),
    not read back first: the half-written mission does not fly for those seconds."""
    import time

    async with _link_to(make_emulator, mission_retry_s=0.7, mission_timeout_s=30.0, timeout_s=10.0,
                        upload_attempts=1) as (em, v):
        good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
        await v.set_mission(good, None)
        before = em.mission_items()
        em.drop_mission_item(2, times=-1)  # until MAVSDK gives the upload up
        restore = v._restore_last_good

        async def restore_over_a_clean_link(**kw):
            em.clear_faults()
            return await restore(**kw)

        v._restore_last_good = restore_over_a_clean_link
        with pytest.raises(MissionUploadError, match="TIMEOUT"):
            await v.set_mission(raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0))), None)
        t0 = time.monotonic()
        await async_wait_until(lambda: not v.mission_suspect, 2.0, "the last good mission restored")
        assert time.monotonic() - t0 < 2.0 and v.mission_restores == 1
        assert em.mission_items() == before and v.last_good == good


@pytest.mark.timeout(60)  # without the fix the event loop's end waits on the blocked upload thread for ever
async def test_an_upload_still_running_at_close_is_cancelled_before_mavsdk_goes(make_emulator, emu_scenario):
    """A stop in the middle of an upload over a bad link (here one item never arrives, and the
    vehicle re-requests it each second as ArduPilot does, so MAVSDK's upload runs on for seconds):
    close cancels the upload and is done within its budget, no thread left blocked in MAVSDK.
    (Seen under 10% message loss: the daemon's stop ran past its deadline, exit 1.)"""
    import time

    async with _link_to(make_emulator, mission_retry_s=1.0, mission_timeout_s=30.0, timeout_s=10.0,
                        upload_attempts=1) as (em, v):
        before = em.mission_items()
        em.drop_mission_item(2, times=-1)
        change = asyncio.create_task(v.set_mission(raw_items(emu_scenario, _pts((0, 200), (200, 200))), None))
        await async_wait_until(lambda: em.mission_items() != before, 5.0, "the upload under way")
        change.cancel()  # the daemon's stop cancels its tasks first
        with pytest.raises(asyncio.CancelledError):
            await change
        assert v._inflight  # MAVSDK's upload runs on in its thread
        t0 = time.monotonic()
    assert not v._inflight and time.monotonic() - t0 < 3.5


@pytest.mark.timeout(60)  # without the fix the event loop's end waits on the blocked thread for ever
async def test_a_read_back_still_running_at_close_is_ended_before_mavsdk_goes(make_emulator, emu_scenario):
    """A download that outlived its caller's timeout (the vehicle answers no item request) still
    runs in its executor thread: close cancels it and waits for it before destroying MAVSDK, so no
    thread is left blocked in MAVSDK for the event loop's end to wait on (a CI run hung there,
    its audit's read-back pending at the daemon's stop)."""
    import time

    async with _link_to(make_emulator, mission_retry_s=0.3, mission_timeout_s=1.5, timeout_s=3.0,
                        upload_attempts=3) as (em, v):
        await v.set_mission(raw_items(emu_scenario, _pts((0, 300), (300, 300))), None)
        em.stall_downloads(-1)
        with pytest.raises(VehicleError):
            await v._call("mission download", v.mission_raw.download_mission, 0.3)
        assert v._inflight  # the abandoned read-back runs on
        t0 = time.monotonic()
    assert not v._inflight and time.monotonic() - t0 < 3.5


async def test_a_refused_current_item_leaves_the_verified_new_mission_as_the_last_good_one(link, emu_scenario):
    em, v = link
    await v.set_mission(raw_items(emu_scenario, _pts((0, 300), (300, 300))), None)
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    em.deny_command(224)  # MAV_CMD_DO_SET_MISSION_CURRENT
    uploads = []
    handlers = dict(em._HANDLERS)
    count = handlers["MISSION_COUNT"]
    handlers["MISSION_COUNT"] = lambda self, *a: (uploads.append(1), count(self, *a))[1]
    em._HANDLERS = handlers
    with pytest.raises(MissionUploadError, match="DENIED|refused"):
        await v.set_mission(new, 3)
    assert v.last_good == new and not v.mission_suspect  # the new mission is on the vehicle, verified
    # Uploaded once: only the refused set-current is tried again, not the whole upload each time.
    assert len(uploads) == 1 and v.upload_failures == 3
    assert same_mission(await v.download(), new)


async def test_the_mission_audit_sees_another_upload_and_never_holds_a_change_for_a_stalled_read_back(link, emu_scenario):
    import time

    em, v = link
    ours = raw_items(emu_scenario, _pts((0, 300), (300, 300), (300, 0)))
    await v.set_mission(ours, None)
    assert await v.audit_mission() is None  # our own mission read back
    # A read-back that stalls (item requests lost): a change asked for meanwhile preempts it.
    em.stall_downloads(-1)
    audit = asyncio.create_task(v.audit_mission())
    await asyncio.sleep(0.3)
    assert v.mission_changing and not audit.done()  # the audit holds the lock, waiting for items
    em.clear_faults()
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    t0 = time.monotonic()
    await v.set_mission(new, 3)
    took = time.monotonic() - t0
    assert await audit is None and v.audits_preempted == 1  # the change waited its grace, then preempted
    assert took < 1.5, took  # and MAVSDK's transfer queue did not hold the upload behind the read-back
    assert v.last_good == new and not v.mission_suspect and same_mission(await v.download(), new)
    # Another station's upload of the same item count: seen.
    moved = new[:3] + [dataclasses.replace(new[3], x=new[3].x + 2700)] + new[4:]
    em.other_gcs_upload(moved)
    got = await v.audit_mission()
    assert got is not None and same_mission(got, moved) and v.last_good == new


async def test_ten_seconds_of_silence_then_reconnection(link, emu_scenario):
    em, v = link
    await v.set_mission(raw_items(emu_scenario, _pts((0, 300), (300, 300))), None)
    em.go_silent(10.0)
    await async_wait_until(lambda: not v.connected, 5.0, "link lost")
    await async_wait_until(lambda: v.connected, 20.0, "link back")
    # Resumption: commands and mission changes work again.
    await v.set_param("WP_RADIUS", 45)
    assert em.params["WP_RADIUS"][0] == 45
    new = raw_items(emu_scenario, _pts((0, 100), (100, 100)))
    await v.set_mission(new, None)
    assert same_mission(await v.download(), new)


async def test_the_wind_estimate_comes_from_ardupilots_wind_message(link, emu_scenario):
    """ArduPilot reports its wind in WIND (#168, ardupilotmega: where it blows from, speed, vertical
    speed), not in the WIND_COV that MAVSDK's telemetry wind reads; the emulator streams it as
    ArduPlane does, and the snapshot carries the air mass's velocity (NED) the autonomy predicts in
    (before: always (0, 0, 0), a still-air prediction)."""
    _, v = link
    want = emu_scenario.wind.velocity_enu_mps  # (east, north, up)
    assert float(np.hypot(want[0], want[1])) > 1.0  # the scenario has wind
    await async_wait_until(lambda: v.snapshot.wind_ned_mps != (0.0, 0.0, 0.0), T)
    n, e, d = v.snapshot.wind_ned_mps
    assert n == pytest.approx(want[1], abs=1e-3) and e == pytest.approx(want[0], abs=1e-3) and d == pytest.approx(0.0)


async def test_the_link_asks_for_the_wind_stream_where_the_autopilot_does_not_send_it(make_emulator, emu_scenario):
    """ArduPilot streams WIND only on links whose SRn_EXTRA3 rate is set: the link asks for it at
    1 Hz (SET_MESSAGE_INTERVAL) when it comes up, so the snapshot carries a wind estimate and its
    arrival time (before: an autopilot that did not stream WIND left every prediction in still air)."""
    from sitl.emulator import DEFAULT_STREAMS_HZ

    streams = {k: v for k, v in DEFAULT_STREAMS_HZ.items() if k != 168}
    em, port = make_emulator(speedup=10.0, boot_s=1.0, gps_fix_s=2.0, streams_hz=streams)
    em.start()
    async with VehicleLink(f"udpin://127.0.0.1:{port}", timeout_s=3.0, heartbeat_timeout_s=2.0) as v:
        await v.wait_connected(T)
        await async_wait_until(lambda: v.snapshot.wind_mono_s is not None, T, "a wind estimate")
        assert em.options.streams_hz.get(168) == pytest.approx(1.0)
        n, e, _ = v.snapshot.wind_ned_mps
        want = emu_scenario.wind.velocity_enu_mps
        assert n == pytest.approx(want[1], abs=1e-3) and e == pytest.approx(want[0], abs=1e-3)


def test_an_unverified_mission_stops_the_autonomy_steps_and_each_change_is_told():
    """Daemon._mission_unverified: no step while the link's mission is suspect; an error event
    when it becomes so, a warning when the link has restored it, nothing in between."""
    import types

    import daemon.service as service

    events = []
    d = types.SimpleNamespace(_told_unverified=False, event=lambda kind, message, **f: events.append((kind, message)))
    assert service.Daemon._mission_unverified(d, False) is False and events == []
    assert service.Daemon._mission_unverified(d, True) is True
    assert service.Daemon._mission_unverified(d, True) is True  # still: told once
    assert events[-1][0] == "error" and "unverified" in events[-1][1]
    assert service.Daemon._mission_unverified(d, False) is False
    assert [k for k, _ in events] == ["error", "warning"] and "undone" in events[-1][1]


async def test_a_refused_restore_is_retried_in_the_background_until_it_holds(link, emu_scenario):
    em, v = link
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    await v.set_mission(good, None)
    before = em.mission_items()
    em.nack_mission_item(2)  # every upload refused at item 2, the restore's too
    with pytest.raises(MissionUploadError):
        await v.set_mission(raw_items(emu_scenario, _pts((10, 10))), None)
    await asyncio.sleep(0.5)
    assert v.mission_suspect and em.mission_items() != before  # retried, still refused
    em.clear_faults()
    await async_wait_until(lambda: not v.mission_suspect, 10.0, "restored in the background")
    assert em.mission_items() == before and v.mission_restores == 1


async def test_every_change_is_recorded_pending_until_done_and_a_cut_off_one_until_restored(link, emu_scenario):
    """VehicleLink.on_mission_record: what a daemon killed at any moment finds at its restart."""
    em, v = link
    rec = []
    v.on_mission_record = lambda good, pending: rec.append((good, pending))
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    await v.set_mission(good, 2)
    assert rec == [(None, good), (good, None)]  # pending from the first item to the set-current
    rec.clear()
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    em.nack_mission_item(3)  # refused half-way (items 1-2 written), the restore's upload too
    with pytest.raises(MissionUploadError):
        await v.set_mission(new, None)
    assert rec[0] == (good, new) and all(g == good and p in (new, good) for g, p in rec)
    assert v.mission_suspect  # a restart now would find a change under way (pending), not "nothing"
    em.clear_faults()
    await async_wait_until(lambda: not v.mission_suspect, 10.0, "restored in the background")
    assert rec[-1] == (good, None)  # restored: nothing pending
    rec.clear()
    v.on_mission_record = lambda good, pending: 1 / 0  # a failing recorder does not stop a change
    await v.set_mission(new, None)
    assert v.last_good == new


def _reattach_daemon(record, tmp_path):
    import types

    import daemon.service as service

    events, saved, restored = [], [], []
    vehicle = types.SimpleNamespace(last_good=None, begin_restore=lambda good: restored.append(list(good)))
    vehicle.adopt_mission = lambda items: setattr(vehicle, "last_good", list(items))
    d = types.SimpleNamespace(vehicle=vehicle, _mission_record=record, _replaced=None, _own_seq=5,
                              _save_mission_record=lambda g, p: saved.append((g, p)),
                              event=lambda kind, message, **f: events.append((kind, message)),
                              set_state=lambda st, why="": events.append(("state", st)))
    d._stand_by_for_foreign_mission = lambda n, how: service.Daemon._stand_by_for_foreign_mission(d, n, how)
    judge = (lambda items: service.Daemon._vehicle_mission_on_reattach(d, items))
    judge.daemon = d
    return judge, vehicle, events, saved, restored


def test_a_restarted_daemon_judges_the_vehicles_mission_by_the_record_of_the_last_run(emu_scenario, tmp_path):
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    new = raw_items(emu_scenario, _pts((0, 200), (200, 200), (200, 0)))
    mixed = new[:3] + good[3:]
    # The last verified mission: taken over, nothing to finish.
    judge, vehicle, events, saved, restored = _reattach_daemon((good, None), tmp_path)
    assert judge(list(good)) == (good, False) and vehicle.last_good == good and not restored and not events
    # The change under way reached the vehicle whole: taken over, its current item set again.
    judge, vehicle, events, saved, restored = _reattach_daemon((good, new), tmp_path)
    assert judge(list(new)) == (new, True) and vehicle.last_good == new and not saved  # pending until then
    assert events[0][0] == "warning" and "whole" in events[0][1]
    # Cut off half-written: the last verified one is restored, and is what the autonomy flies.
    judge, vehicle, events, saved, restored = _reattach_daemon((good, new), tmp_path)
    assert judge(list(mixed)) == (good, False) and restored == [good]
    assert events[0][0] == "error" and "half-written" in events[0][1]
    # No change under way, yet another mission: someone else's.  As in flight, the autonomy stands
    # by on its own mission (the vehicle's is left alone) until resume / replan; said so.
    judge, vehicle, events, saved, restored = _reattach_daemon((good, None), tmp_path)
    assert judge(list(new)) == (good, False) and not restored and vehicle.last_good == good and not saved
    assert judge.daemon._replaced == (len(new), 5)  # plans on from its own item 5 on resume
    assert events[0][0] == "warning" and "someone else" in events[0][1] and ("state", "paused") in events
    # No record (a first run on this state directory): as found.
    judge, vehicle, events, saved, restored = _reattach_daemon(None, tmp_path)
    assert judge(list(mixed)) == (mixed, False) and not restored and not events


def test_a_mission_record_that_does_not_parse_is_ignored_with_a_log_line(emu_scenario, tmp_path, caplog):
    import daemon.service as service
    from tests.conftest_emulator import state_daemon

    d = state_daemon(tmp_path, emu_scenario, "t1")
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    service.Daemon._save_mission_record(d, good, None)
    assert service.Daemon._load_mission_record(d) == (good, None)  # the round trip
    for bad in ("{not json", '{"scenario": "%s", "vehicle_id": "t1", "last_good": [[1, 2]], "pending": null}'
                % emu_scenario.name, '[]'):
        (tmp_path / service.MISSION_FILE).write_text(bad)
        assert service.Daemon._load_mission_record(d) is None
    assert "ignoring the mission record" in caplog.text
    d.cfg.vehicle_id = "another"  # another vehicle's record is not this one's
    service.Daemon._save_mission_record(state_daemon(tmp_path, emu_scenario, "t1"), good, None)
    assert service.Daemon._load_mission_record(d) is None


def test_the_mission_record_is_on_the_disk_before_the_upload_the_progress_need_not_be(emu_scenario, tmp_path,
                                                                                      monkeypatch):
    """A record lost to a power cut mid-upload would make the restarted daemon take the half-written
    mission for someone else's and fly it: the file and its rename are fsynced; the progress file
    (coverage, rewritten every few seconds) is not worth an fsync each time."""
    import os

    import daemon.service as service
    from tests.conftest_emulator import state_daemon

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(service.os, "fsync", lambda fd: (synced.append(os.path.basename(os.readlink(
        f"/proc/self/fd/{fd}"))), real_fsync(fd))[1])
    d = state_daemon(tmp_path, emu_scenario, "t1")
    good = raw_items(emu_scenario, _pts((0, 300), (300, 300)))
    service.Daemon._save_mission_record(d, good, good[:2])
    assert synced == [service.MISSION_FILE + ".tmp", tmp_path.name]  # the data, then the directory's rename
    assert service.Daemon._load_mission_record(d) == (good, good[:2])
    synced.clear()
    service.Daemon._write_state(d, service.PROGRESS_FILE, {"visited": []})
    assert synced == []


def test_someone_elses_mission_is_judged_on_two_reports_and_the_first_holds_the_steps():
    """Daemon._mission_replaced: one MISSION_CURRENT count that disagrees with the verified mission
    holds the steps (no progress counted on items that may be someone else's) without a word; the
    next agreeing one lets them go on; two that disagree stand the autonomy by, told once."""
    import types

    import daemon.service as service

    events, states = [], []
    v = types.SimpleNamespace(last_good=[0] * 10, last_good_mono_s=100.0, mission_changing=False, mission_suspect=False)
    d = types.SimpleNamespace(_replaced=None, _replaced_reports=set(), _own_seq=7, vehicle=v,
                              event=lambda kind, message, **f: events.append((kind, message)),
                              set_state=lambda st, why="": states.append(st))
    d._stand_by_for_foreign_mission = lambda n, how: service.Daemon._stand_by_for_foreign_mission(d, n, how)

    def report(n, at, flying=True):
        v.snapshot = types.SimpleNamespace(mission_count_reported=n, mission_count_mono_s=at, flying=flying)
        return service.Daemon._mission_replaced(d, v)

    assert report(10, 101.0) is False  # agrees
    assert report(8, 99.0) is False  # sent before the verification: about the mission before it
    assert report(8, 102.0) is True and not events  # one disagrees: steps held, nothing said
    assert report(10, 103.0) is False and not d._replaced_reports  # the next agrees: going on
    v.mission_changing = True
    assert report(8, 104.0) is False  # our own change being written
    v.mission_changing = False
    assert report(8, 105.0) is True and report(8, 105.0) is True and not events  # the same report twice is one
    assert report(8, 106.0) is True and d._replaced == (8, 7) and states == ["paused"]
    assert events[0][0] == "warning" and "someone else" in events[0][1]
    assert report(10, 107.0) is True and len(events) == 1  # standing by until resume / replan



async def test_another_aircrafts_heartbeats_on_the_same_link_are_not_this_vehicles(make_emulator, emu_scenario):
    """Two aircraft on one radio network (system ids 7 and 8): only the autopilot MAVSDK found
    is this vehicle (MAVSDK's MavlinkDirect delivers only its messages): the other's HEARTBEATs
    must neither change the mode seen nor keep a link whose autopilot fell silent looking alive."""
    from sitl.emulator import ArduPlaneEmulator, EmulatorOptions

    em, port = make_emulator(speedup=10.0, boot_s=1.0, gps_fix_s=2.0, sysid=7)
    em.start()
    async with VehicleLink(f"udpin://127.0.0.1:{port}", timeout_s=3.0, heartbeat_timeout_s=2.0,
                           reconnect_after_s=30.0, upload_attempts=2, backoff_s=0.05) as v:
        await v.wait_connected(T)
        await v.wait_position(T)
        assert em.pilot_mode(5) and not em.armed  # this one: FBWA, disarmed
        await async_wait_until(lambda: v.snapshot.custom_mode == 5, 5.0, "FBWA seen")
        other = ArduPlaneEmulator(emu_scenario, [f"udpout:127.0.0.1:{port}"], speedup=10.0,
                                  options=EmulatorOptions(boot_s=1.0, gps_fix_s=2.0, sysid=8))
        other.start()
        try:
            await async_wait_until(lambda: other.custom_mode == 0, 10.0, "the other booted")  # MANUAL
            modes = set()
            for _ in range(40):
                modes.add(v.snapshot.custom_mode)
                await asyncio.sleep(0.05)
            assert modes == {5}, modes  # never the other aircraft's MANUAL or INITIALISING
            em.go_silent(5.0)
            await async_wait_until(lambda: not v.connected, 5.0, "this autopilot's silence seen")
        finally:
            other.stop()
