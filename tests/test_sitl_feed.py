"""sitl.feed: MAVLink pose in, detections out over Zenoh (loopback only)."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from autonomy.scenario import scenario_from_dict
from sensors.feed import DetectionFeed
from sensors.zenoh_config import ZenohSettings
from sitl.feed import MissionClock, Pose, run_sensor_feed
from tests.tomlw import scenario_dict

DTU = scenario_from_dict(scenario_dict("dtu-paper"))
VEHICLE = "sim1"


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle:
    """A pymavlink position source: HEARTBEAT at 1 Hz, GLOBAL_POSITION_INT at 20 Hz, at home on the ground."""

    def __init__(self, url: str, lat: float, lon: float, relative_alt_m: float = 0.0, armed: bool = True,
                 pose_period_s: float = 0.05):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=1)
        self.lat, self.lon, self.alt = lat, lon, relative_alt_m
        self.armed = armed
        self.pose_period_s = pose_period_s
        self.sending = threading.Event()
        self.sending.set()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.thread.join(2.0)
        self.conn.close()

    def _run(self):
        from pymavlink import mavutil

        last_hb = last_pose = -1e9
        while not self._stop.is_set():
            try:
                while self.conn.recv_match(blocking=False) is not None:  # tcpin accepts here; drain requests
                    pass
            except Exception:  # noqa: BLE001 - a feed going away is not this fake's problem
                pass
            if self.sending.is_set():
                now = time.monotonic()
                boot_ms = int((now - self._t0) * 1000)
                if now - last_hb >= 1.0:
                    last_hb = now
                    mode = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                    self.conn.mav.heartbeat_send(
                        mavutil.mavlink.MAV_TYPE_FIXED_WING, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mode, 0, 4
                    )
                if now - last_pose >= self.pose_period_s - 1e-3:
                    last_pose = now
                    self.conn.mav.global_position_int_send(
                        boot_ms, int(self.lat * 1e7), int(self.lon * 1e7), int((DTU.home_alt_amsl_m + self.alt) * 1000),
                        int(self.alt * 1000), 0, 0, 0, 0,
                    )
            self._stop.wait(0.05)


async def collect(feed: DetectionFeed, seconds: float):
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            out.append(await feed.get(timeout_s=left))
        except asyncio.TimeoutError:
            break
    return out


async def test_feed_at_home_publishes_the_two_buildings_at_the_sensor_rate():
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    stop = asyncio.Event()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint), VEHICLE, queue_size=1000) as feed:
        with FakeVehicle(f"udpout:127.0.0.1:{mport}", DTU.home_lat_deg, DTU.home_lon_deg):
            task = asyncio.create_task(
                run_sensor_feed(DTU, f"udpin:127.0.0.1:{mport}", ZenohSettings.connecting_to(endpoint), VEHICLE, seed=1, stop=stop)
            )
            first = await feed.get(timeout_s=10.0)
            msgs = [first] + await collect(feed, 2.0)
            stop.set()
            stats = await asyncio.wait_for(task, 5.0)
        assert feed.stats()["messages_dropped"] == 0  # every message validated (stamps are fresh wall time)
    assert stats.published >= len(msgs)
    truth = {o: DTU.obstacles[i] for i, o in enumerate(("cylinder-0", "cylinder-1"))}
    for m in msgs:
        assert m.sensor == "sitl.truth"
        assert sorted(d.id for d in m.detections) == ["cylinder-0", "cylinder-1"]
        for d in m.detections:
            c = truth[d.id]
            assert d.kind == "cylinder" and d.radius_m == c.radius_m and d.height_m == c.height_m and d.sigma_m == 1.0
            e, n, _ = DTU.frame.to_enu(d.lat_deg, d.lon_deg, 0.0)
            assert np.hypot(e - c.center_enu_m[0], n - c.center_enu_m[1]) < 6.0  # 1 m sigma per axis
    # ~10 Hz: the median spacing of the message stamps is the sensor period (loose: a shared 2-core machine).
    gaps = np.diff([m.stamp_s for m in msgs])
    assert len(msgs) >= 10
    assert 0.07 <= float(np.median(gaps)) <= 0.14


async def test_feed_stops_on_mavlink_silence_and_resumes():
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    stop = asyncio.Event()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint), VEHICLE, queue_size=1000) as feed:
        with FakeVehicle(f"udpout:127.0.0.1:{mport}", DTU.home_lat_deg, DTU.home_lon_deg) as vehicle:
            task = asyncio.create_task(
                run_sensor_feed(
                    DTU, f"udpin:127.0.0.1:{mport}", ZenohSettings.connecting_to(endpoint), VEHICLE, silence_s=0.4, stop=stop
                )
            )
            await feed.get(timeout_s=10.0)
            vehicle.sending.clear()
            await asyncio.sleep(0.8)  # silence detected after 0.4 s
            feed.drain()
            assert await collect(feed, 0.6) == []  # nothing while silent
            vehicle.sending.set()
            assert len(await collect(feed, 1.0)) >= 3  # publishing again
            stop.set()
            stats = await asyncio.wait_for(task, 5.0)
    assert stats.silences == 1


async def test_feed_over_tcp_mavlink():
    zport, mport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    stop = asyncio.Event()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint), VEHICLE) as feed:
        with FakeVehicle(f"tcpin:127.0.0.1:{mport}", DTU.home_lat_deg, DTU.home_lon_deg):
            task = asyncio.create_task(
                run_sensor_feed(DTU, f"tcp:127.0.0.1:{mport}", ZenohSettings.connecting_to(endpoint), VEHICLE, stop=stop)
            )
            msg = await feed.get(timeout_s=10.0)
            stop.set()
            await asyncio.wait_for(task, 5.0)
    assert sorted(d.id for d in msg.detections) == ["cylinder-0", "cylinder-1"]


async def test_feed_senses_the_world_at_its_stamp_between_slow_poses(tmp_path):
    """Poses at 1 Hz, the sensor at 10 Hz: each message shows a passing aircraft where it is at the
    message's stamp (the pose carried forward to now), not where it was at the last pose; and the
    truth log holds the mission clock's anchor for the runner that judges the flight."""
    from sitl.feed import read_truth_log

    d = scenario_dict("dtu-paper")
    home = np.array([0.0, 0.0, 60.0])
    lat, lon, alt = DTU.frame.to_geodetic(np.array([-150.0, 150.0]) + home[0], np.zeros(2), np.full(2, home[2]))
    d["obstacle"] = [{"kind": "sphere", "name": "passer", "radius_m": 5.0, "speed_mps": 15.0, "loop": True,
                      "path": [[float(a), float(b), float(c)] for a, b, c in zip(lat, lon, alt)]}]
    scen = scenario_from_dict(d)
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    stop = asyncio.Event()
    log_path = tmp_path / "truth.jsonl"
    async with DetectionFeed(ZenohSettings.listening_on(endpoint), VEHICLE, queue_size=1000) as feed:
        with FakeVehicle(f"udpout:127.0.0.1:{mport}", DTU.home_lat_deg, DTU.home_lon_deg, pose_period_s=1.0):
            task = asyncio.create_task(
                run_sensor_feed(scen, f"udpin:127.0.0.1:{mport}", ZenohSettings.connecting_to(endpoint), VEHICLE,
                                seed=3, truth_log=log_path, stop=stop)
            )
            msgs = [await feed.get(timeout_s=10.0)] + await collect(feed, 3.5)
            stop.set()
            await asyncio.wait_for(task, 5.0)
    stamps, east = [], []
    for m in msgs:
        for det in m.detections:
            if det.id == "passer":
                stamps.append(m.stamp_s)
                east.append(_east_of(det, scen.frame))
    assert len(stamps) >= 25  # 3.5 s at 10 Hz, over 3 or 4 poses
    stamps, east = np.array(stamps), np.array(east)
    slope, icept = np.polyfit(stamps - stamps[0], east, 1)
    resid = east - (icept + slope * (stamps - stamps[0]))
    # 1 m of noise per axis.  Sensed at the pose's time the aircraft would stand still for 10
    # messages and jump 15 m: a residual of 4.3 m rms about the line, and a slope a tenth off.
    assert slope == pytest.approx(15.0, abs=1.5)
    assert float(np.sqrt(np.mean(resid ** 2))) < 2.0
    anchor, spawns = read_truth_log(log_path)
    assert anchor is not None and anchor >= 0.0 and spawns == {}


def _east_of(det, frame) -> float:
    return float(frame.to_enu(det.lat_deg, det.lon_deg, det.alt_m or 0.0)[0])


def test_truth_log_round_trip_skips_a_torn_line_and_reads_a_missing_file_as_nothing(tmp_path):
    from sitl.feed import TruthLog, read_truth_log
    from sitl.truth import TruthWorld

    tw = TruthWorld(DTU, seed=0)
    tw.advance(150.0, np.array([10.0, 20.0, 180.0]), np.array([0.0, -30.0, 0.0]))
    log = TruthLog(tmp_path / "t.jsonl")
    log.anchor(4.579)
    log.spawn("sphere-5", tw.spawns["sphere-5"])
    log.close()
    with open(tmp_path / "t.jsonl", "a") as f:
        f.write('{"spawn": "sphere-9", "t_s": 1')  # a feed killed mid-line
    anchor, spawns = read_truth_log(tmp_path / "t.jsonl")
    assert anchor == 4.579 and list(spawns) == ["sphere-5"]
    got, want = spawns["sphere-5"], tw.spawns["sphere-5"]
    assert got.t_s == want.t_s and got.track_rad == want.track_rad
    for k in ("pos_enu_m", "vel_enu_mps", "uav_pos_enu_m"):
        np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
    assert read_truth_log(tmp_path / "missing.jsonl") == (None, {})
    TruthLog(tmp_path / "no" / "such" / "dir.jsonl").anchor(1.0)  # unwritable: a warning, no error


# -- mission clock (pure) ------------------------------------------------------------


def pose(boot_s, armed=None):
    return Pose(boot_s, 0.0, np.zeros(3), np.zeros(3), armed)


def test_mission_clock_start_base_uses_vehicle_time():
    c = MissionClock("start")
    assert c.update(pose(100.0)) == 0.0
    assert c.update(pose(112.5)) == pytest.approx(12.5)
    # A reboot (boot time back to ~0) continues mission time instead of jumping back.
    assert c.update(pose(0.2)) == pytest.approx(12.5)
    assert c.update(pose(2.2)) == pytest.approx(14.5)


def test_mission_clock_armed_base_waits_for_arming():
    c = MissionClock("armed")
    assert c.update(pose(10.0, armed=False)) == 0.0
    assert c.update(pose(50.0, armed=False)) == 0.0 and not c.started
    assert c.update(pose(60.0, armed=True)) == 0.0 and c.started
    assert c.update(pose(75.0, armed=True)) == pytest.approx(15.0)
    assert c.update(pose(80.0, armed=False)) == pytest.approx(20.0)  # disarming does not stop the clock


def test_mission_clock_boot_base_and_bad_base():
    c = MissionClock("boot")
    assert c.update(pose(42.0)) == pytest.approx(42.0)
    assert c.update(pose(41.9)) == pytest.approx(42.0)  # never backwards
    with pytest.raises(ValueError):
        MissionClock("sunrise")


async def test_feed_against_the_emulator_at_home():
    emulator = pytest.importorskip("sitl.emulator")
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    stop = asyncio.Event()
    # Short boot and GPS-fix delays: before the fix the emulator (like ArduPilot) reports lat = lon = 0.
    options = emulator.EmulatorOptions(boot_s=0.2, gps_fix_s=0.5)
    emu = emulator.ArduPlaneEmulator(DTU, [f"udpout:127.0.0.1:{mport}"], options=options).start()
    try:
        async with DetectionFeed(ZenohSettings.listening_on(endpoint), VEHICLE, queue_size=1000) as feed:
            task = asyncio.create_task(
                run_sensor_feed(DTU, f"udpin:127.0.0.1:{mport}", ZenohSettings.connecting_to(endpoint), VEHICLE, stop=stop)
            )
            msgs = [await feed.get(timeout_s=10.0)] + await collect(feed, 1.5)
            stop.set()
            await asyncio.wait_for(task, 5.0)
            assert feed.stats()["messages_dropped"] == 0
    finally:
        await asyncio.to_thread(emu.stop)
    assert len(msgs) >= 8
    assert all(sorted(d.id for d in m.detections) == ["cylinder-0", "cylinder-1"] for m in msgs)
    assert 0.07 <= float(np.median(np.diff([m.stamp_s for m in msgs]))) <= 0.14


def test_feed_cli_publishes_at_the_sensor_rate_of_simulated_time(monkeypatch):
    """`feed --speedup X` (what `sitl --speedup X` passes) publishes X times [sensor] rate_hz of wall
    time, so a sped-up vehicle still sees its sensor at rate_hz; a non-positive X is a one-line error."""
    import argparse

    import sitl.feed as feed_mod
    from daemon.cli import CliError
    from sitl.feed import FeedStats
    from sitl.feed_cli import add_feed_arguments, run_feed

    seen = {}

    async def fake_feed(scenario, url, settings, vehicle_id, **kw):
        seen.update(kw)
        return FeedStats()

    monkeypatch.setattr(feed_mod, "run_sensor_feed", fake_feed)
    parser = argparse.ArgumentParser()
    add_feed_arguments(parser)
    assert run_feed(parser.parse_args(["--mavlink", "udpin:127.0.0.1:1", "--speedup", "5"]), DTU) == 0
    assert seen["rate_hz"] == pytest.approx(5 * DTU.sensor.rate_hz)
    assert run_feed(parser.parse_args(["--mavlink", "udpin:127.0.0.1:1"]), DTU) == 0
    assert seen["rate_hz"] == pytest.approx(DTU.sensor.rate_hz)
    with pytest.raises(CliError, match="^--speedup: must be > 0$"):
        run_feed(parser.parse_args(["--mavlink", "udpin:127.0.0.1:1", "--speedup", "0"]), DTU)


_json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["anchor_vehicle_s", "spawn", "t_s", "pos_enu_m", "vel_enu_mps", "uav_pos_enu_m", "track_rad", "x"]),
        inner, max_size=7),
    max_leaves=12)


_vec = st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=2, max_size=4)
_spawn_like = st.fixed_dictionaries(
    {"spawn": st.text(max_size=8) | st.integers(), "t_s": st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=4),
     "pos_enu_m": _vec, "vel_enu_mps": _vec, "uav_pos_enu_m": _vec, "track_rad": st.floats(allow_nan=True)})


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=40), _json_values.map(json.dumps), _spawn_like.map(json.dumps),
                          st.floats(allow_nan=True, allow_infinity=True).map(lambda a: json.dumps({"anchor_vehicle_s": a}))),
                max_size=8))
@example(['{"spawn": "s", "t_s": 1.0, "pos_enu_m": [0, 0, 0], "vel_enu_mps": [0, 0, 0], "uav_pos_enu_m": [0, 0, 0], '
          '"track_rad": NaN}', '{"anchor_vehicle_s": Infinity}'])
def test_a_truth_log_of_any_lines_reads_without_error_and_only_finite_values(tmp_path_factory, lines):
    """Whatever a torn or foreign truth log holds, reading it never raises; what it returns is finite."""
    from sitl.feed import read_truth_log

    path = tmp_path_factory.mktemp("truth") / "t.jsonl"
    path.write_text("\n".join(line.replace("\n", " ") for line in lines), encoding="utf-8")
    anchor, spawns = read_truth_log(path)
    assert anchor is None or math.isfinite(anchor)
    for ident, sp in spawns.items():
        assert isinstance(ident, str) and math.isfinite(sp.t_s) and math.isfinite(sp.track_rad)
        assert all(np.isfinite(getattr(sp, k)).all() and getattr(sp, k).shape == (3,)
                   for k in ("pos_enu_m", "vel_enu_mps", "uav_pos_enu_m"))
