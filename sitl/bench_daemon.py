"""Benchmarks of the daemon (issue 6): detection -> changed mission latency, CPU at 10 Hz with 20 tracks.

Both run the real daemon -- ``daemon.service.run_until_signalled`` on a
config file, the code ``uav-survey run`` runs -- in a child process
(``python -m sitl.bench_daemon --child CONFIG``), against the ArduPlane
emulator (:class:`sitl.emulator.ArduPlaneEmulator`, in this process) over
MAVSDK on a free loopback UDP port, and a Zenoh peer the daemon listens on
(tcp/127.0.0.1:<free port>, multicast scouting off) to which this process
connects to publish detections (DESIGN.md schema, ``uav/<id>/detections``).

**Latency** (:func:`bench_latency`).  With the aircraft flying the survey in
AUTO, a building (a cylinder taller than the ceiling) is placed on the
aircraft's predicted flight of its mission, ``ahead_m`` ahead and clear of the
mission's waypoints, the fence edge and other buildings, and detected at
10 Hz like the sensor would.  The tracker confirms a track on its third hit
(``TrackerParams.confirm_hits``), so the clock starts just before ``put`` of
that third message; it stops when the emulator has

* ``ack``: committed the new mission and sent its MISSION_ACK, and
* ``current``: accepted the MAV_CMD_DO_SET_MISSION_CURRENT that follows it
  (the daemon's change is done only then: upload, verify by download, set
  current).  ``current`` is the figure held against the target.

Both stop marks are taken in the emulator's thread (its ``_commit`` and
``_set_current`` wrapped on the instance; behaviour unchanged), every clock
is ``time.monotonic`` (system-wide on Linux, so the child's marks compare).
The child records, with the same clock, when each of its ``Tracker.update``,
``Autonomy.step``, mission upload, verify download and set-current calls ran
(wrapped, behaviour unchanged), which splits a sample into feed (publish ->
tracker updated), wait (-> the autonomy step starts), step (planning),
upload, verify and set_current.  Each flight gives ``per_flight`` samples
(buildings accumulate in the daemon's world: they are never forgotten), then
the stack is restarted.  The emulator runs at ``speedup`` (the daemon's
``clock_scale`` matches); its telemetry then streams faster in real time,
which only loads the daemon more.

**CPU** (:func:`bench_cpu`).  At speedup 1 (the default), the aircraft flying the survey
past the entry, 20 objects (``n_tracks``: half buildings, half aircraft,
300-500 m outside the fence so that none causes a dodge) are detected at
10 Hz; over ``window_s`` the daemon process's utime + stime
(``/proc/<pid>/stat``: every thread of the daemon, Zenoh's and MAVSDK's
included; the emulator and the publisher live in this process and are not
counted) over the wall time is the CPU fraction of one core.  This process
subscribes to the daemon's status and tracks meanwhile, as a ground station
would (the daemon encodes its tracks only while someone listens).
``profile=True`` runs the child under cProfile (every thread) and returns
the top functions by cumulative time; ``timings=True`` splits the window's
CPU into the daemon's parts (:data:`CPU_PARTS`, thread CPU of each call).

**Lossy link** (:func:`bench_lossy_link`, ``link``).  Mission changes alone, through the
vehicle adapter, with a share of every MAVLink message lost either way: the time a verified
change takes there is ArduPilot's mission protocol (a lost item costs its 1 s re-request), not
the daemon's.

**The step's share, in-process** (:func:`bench_step_latency`, ``step-latency``).  The latency
bench's buildings in the in-process closed loop (``sitl.simulate`` on dtu-paper, its hooks
``extra_detections`` and ``step_observer``): the wall time of the autonomy steps from the scan
that confirms a building to the step that commands, with no daemon, link or upload.  20
flights give ~200 samples in ~1.5 min: a change of the step's decisions is judged on its tail
(which samples were answered ahead, which decided anew, and why) on one machine, run to run.

**Where a latency sample's step time goes.**  With ``--timings`` each
``Autonomy.step`` of the child also records the inclusive wall time of its
parts (:data:`STEP_PARTS`: the current mission's prediction, conflict
search, the dodge with its geometry, predicted-flight validation and escape
fan, the global amendment), what the arbiter decided and the conflict it
decided on; a sample reports the parts of its commanding step and why the
steps between the confirmation and that step changed nothing, and, when a
step was still running as the confirming scan was tracked, how much longer
it ran (``busy_ms``) and how long its answer made ahead took
(``busy_speculating_ms``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VEHICLE_ID = "bench"
TARGET_LATENCY_MS = 50.0
TARGET_CPU_FRACTION = 0.05


# ---------------------------------------------------------------------------
# the stack: emulator (here), daemon (child process), detection publisher (here)
# ---------------------------------------------------------------------------


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config_toml(scenario_path: Path, udp_port: int, zport: int, state_dir: Path, clock_scale: float) -> str:
    return "\n".join([
        f'vehicle_id = "{VEHICLE_ID}"',
        f"scenario = {json.dumps(str(scenario_path))}",
        f"state_dir = {json.dumps(str(state_dir))}",
        "auto_start = true",
        f"clock_scale = {float(clock_scale)!r}",
        "[autopilot]",
        f'url = "udpin://127.0.0.1:{udp_port}"',
        "[zenoh]",
        'mode = "peer"',
        f'listen = ["tcp/127.0.0.1:{zport}"]',
        "multicast_scouting = false",
        "",
    ])


class _Stack:
    """Emulator + daemon child + a Zenoh publisher connected to the daemon; ``with``-managed."""

    def __init__(self, workdir: Path, *, speedup: float, timings: bool = False, profile: bool = False,
                 scenario_name: str = "dtu-paper"):
        from autonomy.scenario import builtin_scenario_path, load_scenario

        self.workdir = workdir
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.scenario_path = builtin_scenario_path(scenario_name)
        self.scenario = load_scenario(self.scenario_path)
        self.speedup = float(speedup)
        self.timings_path = workdir / "timings.json" if timings else None
        self.profile_path = workdir / "profile.txt" if profile else None
        self.commits: list[tuple[float, int]] = []  # (monotonic, items) per committed upload (MISSION_ACK)
        self.currents: list[tuple[float, int]] = []  # (monotonic, seq) per accepted set-current
        self.em = None
        self.proc: subprocess.Popen | None = None
        self.session = None
        self.pub = None

    def __enter__(self) -> "_Stack":
        try:
            self._start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _start(self) -> None:
        import zenoh

        from sensors.zenoh_config import ZenohSettings, to_zenoh_config
        from sitl.emulator import ArduPlaneEmulator, EmulatorOptions, free_port

        port, zport = free_port(), _free_tcp_port()
        self.em = em = ArduPlaneEmulator(self.scenario, [f"udpout:127.0.0.1:{port}"], speedup=self.speedup,
                                         options=EmulatorOptions(boot_s=1.0, gps_fix_s=2.0))
        commit, set_current = em._commit, em._set_current

        def commit_marked(up):  # the MISSION_ACK follows at once, in the same thread
            commit(up)
            self.commits.append((time.monotonic(), len(em._mission)))

        def set_current_marked(seq):
            ok = set_current(seq)
            if ok:
                self.currents.append((time.monotonic(), int(seq)))
            return ok

        em._commit, em._set_current = commit_marked, set_current_marked
        em.start()
        cfg = self.workdir / "daemon.toml"
        cfg.write_text(_config_toml(self.scenario_path, port, zport, self.workdir / "state", self.speedup))
        cmd = [sys.executable, "-m", "sitl.bench_daemon", "--child", str(cfg)]
        if self.timings_path:
            cmd += ["--timings", str(self.timings_path)]
        if self.profile_path:
            cmd += ["--profile", str(self.profile_path)]
        self.log = open(self.workdir / "daemon.log", "wb")
        self.proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=self.log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
        settings = ZenohSettings.connecting_to(f"tcp/127.0.0.1:{zport}")
        t_end = time.monotonic() + 30.0
        while self.session is None:  # the daemon's listener comes up after its imports
            try:
                self.session = zenoh.open(to_zenoh_config(settings))
            except zenoh.ZError:
                if time.monotonic() > t_end or self.proc.poll() is not None:
                    raise RuntimeError(f"bench daemon: cannot reach the daemon's Zenoh peer; see {self.log.name}")
                time.sleep(0.3)
        self.pub = self.session.declare_publisher(f"uav/{VEHICLE_ID}/detections")

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if getattr(self, "log", None) is not None:
            self.log.close()
        for ent in (self.pub, self.session):
            if ent is not None:
                try:
                    (ent.undeclare if ent is self.pub else ent.close)()
                except Exception:  # noqa: BLE001 - teardown goes on
                    pass
        if self.em is not None:
            self.em.stop()

    # -- what the emulator shows ------------------------------------------------

    def check(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise RuntimeError(f"bench daemon: the daemon exited ({self.proc.returncode}); see {self.log.name}")
        if self.em.error is not None:
            raise RuntimeError(f"bench daemon: the emulator crashed: {self.em.error!r}")

    def entry_seq(self) -> int | None:
        """The mission seq of the survey's entry, from the daemon's status (``entry_seq``): missions
        start with a run-in ("approach") waypoint before the entry, so the entry is not at a fixed seq."""
        try:
            from daemon.status import query_status

            st = query_status(self.session, VEHICLE_ID, timeout_s=2.0)
        except Exception:  # noqa: BLE001 - not answering yet: asked again
            return None
        seq = st.get("entry_seq") if isinstance(st, dict) else None
        return int(seq) if isinstance(seq, int) and st.get("state") in ("ready", "flying") else None

    def wait_flying(self, timeout_s: float, past_seq: int | None = None) -> int:
        """Until the emulator flies the survey in AUTO past mission item ``past_seq`` (default: past
        the entry, as the daemon's status gives it); returns that seq."""
        t_end = time.monotonic() + timeout_s
        while past_seq is None:
            self.check()
            past_seq = self.entry_seq()
            if past_seq is None:
                if time.monotonic() > t_end:
                    raise RuntimeError(f"bench daemon: the daemon reported no entry seq in {timeout_s:g} s; "
                                       f"see {self.log.name}")
                time.sleep(0.2)
        while not (self.em.armed and self.em.custom_mode == 10 and self.em.current_index > past_seq):
            self.check()
            if time.monotonic() > t_end:
                raise RuntimeError(
                    f"bench daemon: the aircraft did not fly past item {past_seq} (the entry) in {timeout_s:g} s "
                    f"(emulator: armed {self.em.armed}, mode {self.em.custom_mode}, current item "
                    f"{self.em.current_index}); see {self.log.name}")
            time.sleep(0.05)
        return past_seq

    def mission_enu(self) -> tuple[np.ndarray, int]:
        """The stored mission's NAV_WAYPOINTs (ENU m, ...) and the emulator's current index into them."""
        items = self.em.mission_items()
        cur = self.em.current_index
        pts, k_cur = [], None
        for seq, it in enumerate(items):
            if seq >= 2 and it.command == 16:
                if k_cur is None and seq >= cur:
                    k_cur = len(pts)
                pts.append(self.scenario.frame.point_to_enu(it.x / 1e7, it.y / 1e7, it.z))
        return np.array(pts, float).reshape(-1, 3), (len(pts) if k_cur is None else k_cur)

    def position_enu(self) -> np.ndarray:
        with self.em._lock:
            return np.array(self.em.state.pos_enu_m, float)

    def state_enu(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(position [m], ground velocity [m/s], airspeed [m/s], bank [rad]) of the emulated aircraft."""
        with self.em._lock:
            st = self.em.state
            return (np.array(st.pos_enu_m, float), np.array(st.vel_enu_mps, float), float(st.airspeed_mps),
                    float(st.roll_rad))

    def put(self, dets) -> float:
        """Publish one detection message (DESIGN.md schema); returns the monotonic time just before put."""
        from sensors.messages import DetectionMessage, encode_detections

        data = encode_detections(DetectionMessage(1, time.time(), "bench", tuple(dets)))
        t = time.monotonic()
        self.pub.put(data)
        return t


# ---------------------------------------------------------------------------
# latency
# ---------------------------------------------------------------------------


def _place_ahead(stack: _Stack, ahead_m: float, radius_m: float, avoid_xy: list) -> np.ndarray | None:
    """:func:`point_ahead` on the emulator's aircraft and the mission it flies."""
    pts, k = stack.mission_enu()
    pos, vel, airspeed, roll = stack.state_enu()
    return point_ahead(stack.scenario, pts, k, pos, vel, airspeed, roll, ahead_m, radius_m, avoid_xy)


def point_ahead(scenario, pts: np.ndarray, k: int, pos, vel, airspeed_mps: float, roll_rad: float, ahead_m: float,
                radius_m: float, avoid_xy: list) -> np.ndarray | None:
    """A point on the aircraft's predicted flight (autonomy.predict, from ``pos`` / ``vel`` [m, m/s
    ENU], ``airspeed_mps``, ``roll_rad``) of the mission waypoints ``pts`` [m ENU] from index ``k``
    (the one flown to), ``ahead_m`` (or up to 300 m further) ahead, >= radius + 20 m from every
    mission waypoint, 60 m from the fence edge and 70 m from ``avoid_xy`` and the scenario's buildings.

    On the predicted flight, not on the mission's polyline: L1 guidance cuts the corners by
    tens of metres, and a building on the polyline the aircraft is predicted to pass clear of
    asks for no change (the samples would time the flight toward it, not the reaction)."""
    from autonomy.predict import predict_track

    if k >= len(pts):
        return None
    uav = scenario.uav
    speed = uav.cruise_speed_mps
    tr = predict_track(uav, scenario.wind.velocity_enu_mps, pos, vel, airspeed_mps, pts[k:],
                       leg_origin_m=pts[k - 1] if k >= 1 else None, horizon_s=(ahead_m + 300.0) / speed + 1.0,
                       wp_radius_m=uav.wp_radius_m, roll_rad=roll_rad)
    track = tr.pos_m[:, :2]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track, axis=0).T))])
    fence = scenario.fence
    others = [np.asarray(o, float) for o in avoid_xy]
    others += [np.asarray(c.center_enu_m, float)[:2] for c in scenario.cylinders]
    for d in np.arange(ahead_m, ahead_m + 300.0, 10.0):
        if d > cum[-1]:
            return None
        xy = track[min(int(np.searchsorted(cum, d)), len(track) - 1)]
        if np.min(np.hypot(*(pts[:, :2] - xy).T)) < radius_m + 20.0:
            continue
        if not bool(fence.contains_xy(xy)) or float(fence.distance_to_edge_m(xy)) < 60.0:
            continue
        if others and min(float(np.hypot(*(xy - o))) for o in others) < 70.0:
            continue
        return xy
    return None


def _sample_breakdown(rec: dict, t_pub: float, t_ack: float, t_cur: float) -> dict | None:
    """Split one sample using the child's call records (see the module docstring)."""
    def first(name, after, before=math.inf, pred=lambda r: True):
        return next((r for r in rec.get(name, []) if after <= r[0] <= before and pred(r)), None)

    tu = first("tracker", t_pub - 1e-4, t_cur)
    st = first("step", t_pub - 1e-4, t_cur, lambda r: r[2] > 0)  # the step that commanded the change
    if tu is None or st is None:
        return None
    up = first("upload", st[1] - 1e-4, t_cur)
    dl = first("download", up[1] - 1e-4, t_cur) if up else None
    sc = first("set_current", dl[1] - 1e-4, t_cur + 0.05) if dl else None
    out = {"feed_ms": (tu[1] - t_pub) * 1e3, "wait_ms": (st[0] - tu[1]) * 1e3, "step_ms": (st[1] - st[0]) * 1e3,
           "step_cpu_ms": st[4] * 1e3, "action": st[3]}
    if up:
        out["to_upload_ms"] = (up[0] - st[1]) * 1e3
        sm = first("set_mission", st[1] - 1e-4, up[0] + 1e-4)
        if sm:  # to_upload split: the step's result reaching apply(), then the lock and the record
            out["to_set_mission_ms"] = (sm[0] - st[1]) * 1e3
            out["set_mission_to_upload_ms"] = (up[0] - sm[0]) * 1e3
        out["upload_ms"] = (up[1] - up[0]) * 1e3
    if dl:
        out["verify_ms"] = (dl[1] - dl[0]) * 1e3
    if sc:
        out["set_current_ms"] = (sc[1] - sc[0]) * 1e3
    detail = _detail(st)
    if detail:
        out["step_parts_ms"] = {k: round(v[1] * 1e3, 3) for k, v in detail["parts"].items()}
        out["step_part_calls"] = {k: v[0] for k, v in detail["parts"].items()}
        out["conflict"] = detail.get("conflict")
    # An answer made ahead at the building's first sightings (up to 1.5 s before), and what the
    # commanding step did with it ("sent", or why it decided anew; None: none was left to it).
    recent = [(r[0], _detail(r)) for r in rec.get("step", []) if t_pub - 1.5 <= r[0] <= st[0]]
    out["speculated"] = any(d.get("speculated") for t, d in recent if t < t_pub)
    out["speculation"] = detail.get("speculation") if detail else None
    out["speculation_trail"] = [d.get("speculation", "") + ("+made" if d.get("speculated") else "")
                                for _, d in recent if d.get("speculation") or d.get("speculated")]
    # The steps between the confirmation and the commanding step: why they did not change the mission.
    between = [r for r in rec.get("step", []) if tu[1] - 1e-4 <= r[0] < st[0]]
    # The loop's step still running when the confirming scan was tracked: the confirmation waits
    # for it (an answer made ahead at an earlier sighting is a whole step on a copy).
    busy = next((r for r in rec.get("step", []) if r[0] < tu[1] < r[1]), None)
    if busy is not None:
        out["busy_ms"] = (busy[1] - tu[1]) * 1e3
        out["busy_speculating_ms"] = _detail(busy).get("speculate_ms", 0.0)
    nxt = next((r for r in rec.get("step", []) if r[0] >= tu[1] - 1e-4), None)
    if nxt is not None:
        out["react_ms"] = (nxt[0] - tu[1]) * 1e3  # confirmation -> the first step that sees the track
    out["steps_before"] = len(between)
    # From the first step that saw a conflict (the building within the conflict horizon): the
    # latency without the flight toward a building that was confirmed beyond the horizon.
    seen = next((r for r in between + [st] if _detail(r).get("conflict")), st)
    out["from_conflict_ms"] = (t_cur - seen[0]) * 1e3 if math.isfinite(t_cur) else math.nan
    if between:
        why: dict[str, int] = {}
        for r in between:
            key = _step_outcome(_detail(r), r)
            why[key] = why.get(key, 0) + 1
        out["before_outcomes"] = why
        failed = [w for r in between for w in _detail(r).get("amendment_failed", ())]
        if failed:
            out["amendments_failed_because"] = failed
        out["first_conflict"] = _detail(between[0]).get("conflict")
        out["steps_before_ms"] = round(sum(r[1] - r[0] for r in between) * 1e3, 3)
    return out


def _detail(row) -> dict:
    """The instrumentation detail of a ``rec["step"]`` row ({} for a row without one)."""
    return row[5] if len(row) > 5 and isinstance(row[5], dict) else {}


def _step_outcome(detail: dict, row) -> str:
    """What a step that changed nothing did (from its instrumentation record)."""
    if row[2] > 0:
        return f"commanded {row[3]}"
    decided = detail.get("decided")
    if decided is not None:
        c = detail.get("conflict")
        return f"arbiter {decided}" + (" (conflict)" if c else " (no conflict)")
    if "predict_current" in detail.get("parts", {}):
        return "cooldown: conflict not urgent"
    return "cooldown, nothing new (or not surveying)"


def _flight_samples(stack: _Stack, n: int, *, ahead_m: float, radius_m: float, rate_hz: float,
                    timeout_s: float, skips: dict, link_loss: float = 0.0, loss_seed: int = 0) -> list[dict]:
    from sensors.messages import Detection

    stack.wait_flying(timeout_s)
    if link_loss > 0.0:
        # From the survey on (a take-off through a congested link is another test): every MAVLink
        # message either way lost with this probability (ArduPlaneEmulator.lose_messages).
        stack.em.lose_messages(link_loss, seed=loss_seed)
    samples: list[dict] = []
    placed: list[np.ndarray] = []
    attempts = 0
    while len(samples) < n and attempts < 3 * n:
        stack.check()
        attempts += 1
        # Quiet before each sample: no mission change for 1.5 s (cooldown), still surveying.
        quiet_until = time.monotonic() + 1.5
        give_up = time.monotonic() + 20.0  # the daemon changing the mission all the time: end this flight
        while time.monotonic() < quiet_until and time.monotonic() < give_up:
            time.sleep(0.05)
            last = max([c[0] for c in stack.commits] + [0.0])
            if time.monotonic() - last < 1.5:
                quiet_until = last + 1.5
        if time.monotonic() >= give_up:
            skips["never_quiet"] = skips.get("never_quiet", 0) + 1
            break
        pts, k = stack.mission_enu()
        if stack.em.custom_mode != 10 or k >= len(pts) - 2:
            skips["tour_end"] = skips.get("tour_end", 0) + 1
            break  # the tour is ending (RTL next): no more samples in this flight
        xy = _place_ahead(stack, ahead_m, radius_m, placed)
        if xy is None:
            skips["no_place"] = skips.get("no_place", 0) + 1
            time.sleep(0.5)
            continue
        placed.append(xy)
        lat, lon, _ = stack.scenario.frame.enu_to_point(np.array([xy[0], xy[1], 0.0]))
        det = Detection("cylinder", lat, lon, None, radius_m, 400.0, None, 1.0, f"b{len(placed)}")
        n_commits = len(stack.commits)
        pubs = []
        # Through a lossy link a change takes seconds (ArduPilot re-requests a lost item after 1 s):
        # the sample waits for it, and for its set-current, that much longer.
        t_end = time.monotonic() + (3.0 if link_loss == 0.0 else 30.0)
        next_t = time.monotonic()
        while len(stack.commits) == n_commits and time.monotonic() < t_end:
            pubs.append(stack.put([det]))
            next_t += 1.0 / rate_hz
            while time.monotonic() < next_t and len(stack.commits) == n_commits:
                time.sleep(0.0005)
        if len(stack.commits) == n_commits or len(pubs) < 3:
            key = "no_change" if len(stack.commits) == n_commits else "change_before_confirmation"
            skips[key] = skips.get(key, 0) + 1
            continue  # no change (the building was judged clear, or a change came before confirmation)
        t_ack = stack.commits[n_commits][0]
        t_cur_wait = time.monotonic() + (2.0 if link_loss == 0.0 else 30.0)
        cur = None
        while cur is None and time.monotonic() < t_cur_wait:
            cur = next((c for c in stack.currents if c[0] >= t_ack), None)
            time.sleep(0.001)
        t_pub = pubs[2]  # the message that confirms the track
        if t_ack < t_pub:
            skips["change_before_confirmation"] = skips.get("change_before_confirmation", 0) + 1
            continue
        samples.append({"t_pub": t_pub, "t_ack": t_ack, "t_cur": cur[0] if cur else math.nan,
                        "ack_ms": (t_ack - t_pub) * 1e3,
                        "current_ms": (cur[0] - t_pub) * 1e3 if cur else math.nan,
                        "messages": len(pubs)})
    return samples


def _pcts(xs) -> dict:
    a = np.asarray([x for x in xs if math.isfinite(x)], float)
    if a.size == 0:
        return {"p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def bench_latency(samples: int = 50, per_flight: int = 10, *, speedup: float = 3.0, ahead_m: float = 250.0,
                  radius_m: float = 15.0, rate_hz: float = 10.0, timeout_s: float = 120.0,
                  max_flights: int | None = None, link_loss: float = 0.0) -> dict:
    """Detection published -> changed mission acknowledged by the emulator (see the module docstring).

    ``link_loss``: once the survey flies, every MAVLink message either way is lost with this
    probability (a congested radio link; seeded per flight)."""
    rows: list[dict] = []
    skips: dict[str, int] = {}
    flights = 0
    # A flight of dtu-paper gives 3-5 samples before its tour ends (buildings accumulate, the tour is short).
    max_flights = max_flights or (3 * math.ceil(samples / per_flight) + 5)
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp:
        while len(rows) < samples and flights < max_flights:
            flights += 1
            work = Path(tmp) / f"flight{flights}"
            with _Stack(work, speedup=speedup, timings=True) as stack:
                got = _flight_samples(stack, min(per_flight, samples - len(rows)), ahead_m=ahead_m,
                                      radius_m=radius_m, rate_hz=rate_hz, timeout_s=timeout_s, skips=skips,
                                      link_loss=link_loss, loss_seed=flights)
            rec = json.loads(stack.timings_path.read_text()) if stack.timings_path.exists() else {}
            for s in got:
                s.update(_sample_breakdown(rec, s["t_pub"], s["t_ack"], s["t_cur"]) or {})
                s["flight"] = flights
            rows.extend(got)
    cur = _pcts(r["current_ms"] for r in rows)
    from_conflict = _pcts(r["from_conflict_ms"] for r in rows if "from_conflict_ms" in r)
    ack = _pcts(r["ack_ms"] for r in rows)
    phases = {}
    for key in ("feed_ms", "react_ms", "wait_ms", "step_ms", "step_cpu_ms", "to_upload_ms", "to_set_mission_ms",
                "set_mission_to_upload_ms", "upload_ms", "verify_ms", "set_current_ms"):
        vals = [r[key] for r in rows if key in r]
        if vals:
            phases[key] = {"p50": float(np.percentile(vals, 50)), "p99": float(np.percentile(vals, 99)),
                           "max": float(np.max(vals))}
    actions: dict[str, int] = {}
    for r in rows:
        actions[r.get("action", "?")] = actions.get(r.get("action", "?"), 0) + 1
    # The commanding step split into its parts, per action (inclusive times; see STEP_PARTS).
    step_parts: dict[str, dict] = {}
    for act in sorted({r["action"] for r in rows if "step_parts_ms" in r}):
        rs = [r for r in rows if r.get("action") == act and "step_parts_ms" in r]
        parts = {}
        for name in sorted({k for r in rs for k in r["step_parts_ms"]}):
            vals = [r["step_parts_ms"].get(name, 0.0) for r in rs]
            parts[name] = {"p50": float(np.percentile(vals, 50)), "max": float(np.max(vals)),
                           "calls_max": max(r["step_part_calls"].get(name, 0) for r in rs)}
        step_parts[act] = {"n": len(rs), "step_ms_p50": float(np.percentile([r["step_ms"] for r in rs], 50)),
                           "step_ms_max": float(np.max([r["step_ms"] for r in rs])), "parts_ms": parts}
    speculation: dict[str, int] = {}
    for r in rows:
        key = r.get("speculation") or ("made, then dropped" if r.get("speculated") else "none made")
        speculation[key] = speculation.get(key, 0) + 1
    outcomes: dict[str, int] = {}
    for r in rows:
        for k, n in r.get("before_outcomes", {}).items():
            outcomes[k] = outcomes.get(k, 0) + n
    return {
        "name": "daemon_latency", "samples": len(rows), "flights": flights, "speedup": speedup, "link_loss": link_loss,
        "measured": "put of the confirming (3rd) detection -> emulator accepts DO_SET_MISSION_CURRENT after the "
                    "new mission's MISSION_ACK",
        "current_ms": cur, "ack_ms": ack, "from_conflict_ms": from_conflict, "phases_ms": phases,
        "actions": actions, "skipped": skips,
        "step_parts_by_action": step_parts, "steps_before_change": outcomes, "answered_ahead": speculation,
        "target_p99_ms": TARGET_LATENCY_MS, "ok": bool(len(rows) and cur["p99_ms"] <= TARGET_LATENCY_MS),
        "rows": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()
                  if k not in ("t_pub", "t_ack", "t_cur")} for r in rows],
    }


# ---------------------------------------------------------------------------
# the step's share of the latency, in-process (step-latency)
# ---------------------------------------------------------------------------


class _StepLatencyProbe:
    """The latency bench's buildings in the in-process closed loop (sitl.simulate): after a quiet
    spell (no command for ``quiet_s``, drawn per sample), a building is placed ``ahead_m`` ahead on
    the predicted flight (:func:`point_ahead`) and added to every sensor scan until a command
    answers it (or ``give_up_s``).  A sample is the wall time of the autonomy steps from the scan
    that confirms the track (the tracker's confirm_hits-th) to the step that commands."""

    def __init__(self, scenario, *, ahead_m: float, radius_m: float, quiet_s: tuple[float, float], seed: int,
                 give_up_s: float = 3.0):
        from sensors.tracker import TrackerParams

        self.scenario, self.ahead_m, self.radius_m = scenario, ahead_m, radius_m
        self.quiet_s, self.give_up_s = quiet_s, give_up_s
        self.confirm_hits = TrackerParams().confirm_hits
        self.rng = np.random.default_rng(seed)
        self.quiet = float(self.rng.uniform(*quiet_s))
        self.last_command_s = 0.0
        self.placed: list[np.ndarray] = []
        self.active: dict | None = None
        self.samples: list[dict] = []
        self.skips: dict[str, int] = {}
        self.autonomy = None

    def detections(self, t_s, state, autonomy):
        self.autonomy = autonomy  # (a scan comes before the step of its tick: observe places on its mission)
        if self.active is None:
            return ()
        self.active["scans"] += 1
        if self.active["scans"] == self.confirm_hits:
            self.active["confirmed_s"] = t_s
        return (self.active["detection"],)

    def _skip(self, why: str) -> None:
        self.skips[why] = self.skips.get(why, 0) + 1

    def observe(self, t_s, vehicle, res, wall_s) -> None:
        from autonomy.core import ANSWERED_AHEAD_NOTE, FIRST_WAYPOINT_SEQ

        act = self.active
        if act is not None:
            act["steps"].append((t_s, wall_s * 1e3))
        if res.commands:
            self.last_command_s = t_s
            if act is not None:
                if "confirmed_s" not in act:
                    self._skip("change_before_confirmation")
                else:
                    after = [ms for ts, ms in act["steps"] if ts >= act["confirmed_s"] - 1e-9]
                    reasons = [d.reason for d in res.decisions]
                    self.samples.append({
                        "t_s": round(act["placed_s"], 2), "step_ms": sum(after), "steps": len(after),
                        "action": res.decisions[-1].action if res.decisions else "?",
                        "answered_ahead": any(ANSWERED_AHEAD_NOTE in r for r in reasons),
                        "reason": reasons[-1] if reasons else ""})
                self.active = None
                self.quiet = float(self.rng.uniform(*self.quiet_s))
            return
        if act is not None:
            if t_s - act["placed_s"] > self.give_up_s:
                self._skip("no_change")
                self.active = None
            return
        autonomy = self.autonomy
        k = vehicle.mission_seq - FIRST_WAYPOINT_SEQ
        if t_s - self.last_command_s < self.quiet or vehicle.mission_seq <= autonomy.entry_seq or k >= len(autonomy.mission) - 2:
            return
        pts = np.array([w.pos_enu_m for w in autonomy.mission])
        xy = point_ahead(self.scenario, pts, k, vehicle.pos_enu_m, vehicle.vel_enu_mps, vehicle.airspeed_mps,
                         vehicle.roll_rad, self.ahead_m, self.radius_m, self.placed)
        if xy is None:
            self._skip("no_place")
            self.last_command_s = t_s  # look again after another quiet spell
            return
        from sensors.messages import Detection

        self.placed.append(xy)
        lat, lon, _ = self.scenario.frame.enu_to_point(np.array([xy[0], xy[1], 0.0]))
        self.active = {"placed_s": t_s, "scans": 0, "steps": [],
                       "detection": Detection("cylinder", lat, lon, None, self.radius_m, 400.0, None, 1.0,
                                              f"b{len(self.placed)}")}


def bench_step_latency(flights: int = 6, *, ahead_m: float = 250.0, radius_m: float = 15.0,
                       quiet_s: tuple[float, float] = (1.5, 4.5), seed: int = 0) -> dict:
    """The autonomy's share of the latency bench's reaction, in-process and deterministic but for
    the wall clock: dtu-paper flown in sitl.simulate (sensor seed = flight), the latency bench's
    buildings placed ahead (:class:`_StepLatencyProbe`); per sample the wall time of the steps
    from the confirming scan to the commanding one.  No daemon, link or upload: what a change of
    the step's decisions does to the tail, A/B on one machine, in a minute or two per flight."""
    from autonomy.scenario import builtin_scenario_path, load_scenario
    from sitl.simulate import SimConfig, run_simulation

    scenario = load_scenario(builtin_scenario_path("dtu-paper"))
    rows: list[dict] = []
    skips: dict[str, int] = {}
    for f in range(flights):
        probe = _StepLatencyProbe(scenario, ahead_m=ahead_m, radius_m=radius_m, quiet_s=quiet_s, seed=seed + f)

        run_simulation(scenario, config=SimConfig(seed=seed + f), extra_detections=probe.detections,
                       step_observer=probe.observe)
        for r in probe.samples:
            r["flight"] = f
        rows.extend(probe.samples)
        for k, n in probe.skips.items():
            skips[k] = skips.get(k, 0) + n
    ms = [r["step_ms"] for r in rows]
    slow = sorted((r for r in rows if r["step_ms"] > TARGET_LATENCY_MS), key=lambda r: -r["step_ms"])
    return {"name": "step_latency", "samples": len(rows), "flights": flights, "ahead_m": ahead_m, "radius_m": radius_m,
            "measured": "wall time of the autonomy steps from the scan confirming the building to the step commanding",
            **_pcts(ms), "within_50_ms": sum(1 for x in ms if x <= TARGET_LATENCY_MS),
            "answered_ahead": sum(1 for r in rows if r["answered_ahead"]),
            "actions": {a: sum(1 for r in rows if r["action"] == a) for a in sorted({r["action"] for r in rows})},
            "skipped": skips, "over_target": [_rounded(r) for r in slow],
            "rows": [{k: v for k, v in _rounded(r).items() if k != "reason"} for r in rows]}


def _rounded(row: dict) -> dict:
    return {k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}


# ---------------------------------------------------------------------------
# CPU
# ---------------------------------------------------------------------------


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of the process (every thread) [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_cpu_s(pid: int) -> dict[str, float]:
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                s = f.read()
        except OSError:
            continue
        name = s[s.index("(") + 1: s.rindex(")")]
        fields = s.rsplit(")", 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _far_objects(stack: _Stack, n: int, t: float, rng_phase: np.ndarray):
    """``n`` detections 300-500 m outside the fence: even ones buildings, odd ones aircraft circling slowly."""
    from sensors.messages import Detection

    poly = stack.scenario.fence.polygon_enu_m
    c = poly.mean(axis=0)
    r0 = float(np.max(np.hypot(*(poly - c).T)))
    out = []
    for k in range(n):
        ang = 2 * math.pi * k / n
        r = r0 + 300.0 + 200.0 * (k % 3) / 2
        if k % 2 == 0:
            xy = c + r * np.array([math.cos(ang), math.sin(ang)])
            lat, lon, _ = stack.scenario.frame.enu_to_point(np.array([xy[0], xy[1], 0.0]))
            out.append(Detection("cylinder", lat, lon, None, 20.0, 400.0, None, 1.0, f"far{k}"))
        else:
            w = 8.0 / 60.0  # 8 m/s on a 60 m circle
            ph = rng_phase[k] + w * t
            xy = c + r * np.array([math.cos(ang), math.sin(ang)]) + 60.0 * np.array([math.cos(ph), math.sin(ph)])
            v = 8.0 * np.array([-math.sin(ph), math.cos(ph)])
            lat, lon, alt = stack.scenario.frame.enu_to_point(np.array([xy[0], xy[1], 180.0]))
            out.append(Detection("sphere", lat, lon, alt, 10.0, None, (float(v[1]), float(v[0]), 0.0), 1.0,
                                 f"far{k}"))
    return out


def bench_cpu(window_s: float = 60.0, n_tracks: int = 20, *, rate_hz: float = 10.0, timeout_s: float = 180.0,
              profile: bool = False, speedup: float = 1.0, timings: bool = False) -> dict:
    """CPU of the daemon process at 10 Hz with ``n_tracks`` tracked objects (see the module docstring).

    ``timings=True`` instruments the child (small overhead) and splits the window's CPU into
    :data:`CPU_PARTS` (thread CPU of those calls; the rest is asyncio, MAVSDK and Zenoh)."""
    with tempfile.TemporaryDirectory(prefix="bench-daemon-cpu-") as tmp:
        stack = _Stack(Path(tmp), speedup=speedup, profile=profile, timings=timings)
        with stack:
            m = _cpu_window(stack, window_s, n_tracks, rate_hz, timeout_s)
        prof_text = stack.profile_path.read_text() if profile and stack.profile_path.exists() else None
        rec = json.loads(stack.timings_path.read_text()) if timings and stack.timings_path.exists() else None
    wall = m["w1"] - m["w0"]
    frac = (m["c1"] - m["c0"]) / wall
    threads = {k: round((m["th1"].get(k, 0.0) - m["th0"].get(k, 0.0)) / wall, 4) for k in m["th1"]}
    threads = dict(sorted(((k, v) for k, v in threads.items() if v > 0), key=lambda kv: -kv[1]))
    out = {"name": "daemon_cpu", "speedup": speedup, "window_s": round(wall, 1), "tracks_published": n_tracks,
           "scans_published": m["n1"] - m["n0"], "cpu_fraction": frac, "threads_fraction": threads,
           "received_per_s": {k: round((m["heard1"][k] - m["heard0"][k]) / wall, 2) for k in m["heard1"]},
           "mission_items_flown": f"{m['seq0']} -> {m['seq1']}", "mode_at_end": m["mode"],
           "daemon_status": m["status"], "target_fraction": TARGET_CPU_FRACTION, "ok": frac <= TARGET_CPU_FRACTION,
           "profiled": profile}
    if prof_text:
        out["profile"] = prof_text.splitlines()[:120]
    if rec is not None:
        parts = {}
        for name in CPU_PARTS:
            rows = [r for r in rec.get(name, []) if m["w0"] <= r[0] <= m["w1"]]
            cpu = sum(float(r[4] if name == "step" else r[-1]) for r in rows)
            parts[name] = {"calls_per_s": round(len(rows) / wall, 1), "fraction": round(cpu / wall, 5),
                           "us_per_call": round(1e6 * cpu / max(1, len(rows)), 1)}
        out["cpu_parts"] = parts
        out["cpu_rest_fraction"] = round(frac - sum(v["fraction"] for v in parts.values()), 5)
    return out


def _cpu_window(stack: _Stack, window_s: float, n_tracks: int, rate_hz: float, timeout_s: float) -> dict:
    stop = threading.Event()
    published = [0]
    phase = np.random.default_rng(0).uniform(0, 2 * math.pi, n_tracks)

    def publish():
        t0 = next_t = time.monotonic()
        while not stop.is_set():
            stack.put(_far_objects(stack, n_tracks, time.monotonic() - t0, phase))
            published[0] += 1
            next_t += 1.0 / rate_hz
            stop.wait(max(0.0, next_t - time.monotonic()))

    pub = threading.Thread(target=publish, name="bench-detections", daemon=True)
    pub.start()
    # A ground station watching: status and tracks subscribed (the daemon publishes its tracks only
    # while someone listens; the figure is held against the target with them published).
    heard = {"status": 0, "tracks": 0}

    def hear(which):
        def cb(_sample):
            heard[which] += 1
        return cb

    subs = [stack.session.declare_subscriber(f"uav/{VEHICLE_ID}/{w}", hear(w)) for w in ("status", "tracks")]
    m: dict = {}
    try:
        stack.wait_flying(timeout_s)
        time.sleep(2.0)  # the tracks confirmed, the world grown
        pid = stack.proc.pid
        m.update(c0=_proc_cpu_s(pid), th0=_thread_cpu_s(pid), w0=time.monotonic(), seq0=stack.em.current_index,
                 n0=published[0], heard0=dict(heard))
        while time.monotonic() - m["w0"] < window_s:
            stack.check()
            time.sleep(0.2)
        m.update(c1=_proc_cpu_s(pid), th1=_thread_cpu_s(pid), w1=time.monotonic(), seq1=stack.em.current_index,
                 n1=published[0], mode=stack.em.custom_mode, heard1=dict(heard))
    finally:
        stop.set()
        pub.join(5.0)
        for sub in subs:
            sub.undeclare()
    m["status"] = _daemon_status(stack)
    return m


def _daemon_status(stack: _Stack) -> dict:
    """The daemon's status as it last published it (tracks, state), from its status queryable."""
    try:
        from daemon.status import query_status

        st = query_status(stack.session, VEHICLE_ID)
        return {"state": st.get("state"), "tracks": st.get("tracks"),
                "replans": st.get("replans"), "mission_changes": st.get("mission_changes")}
    except Exception as e:  # noqa: BLE001 - informational only
        return {"error": str(e)}


def bench_daemon(samples: int = 50, window_s: float = 60.0) -> dict:
    """Both daemon benchmarks (``uav-survey bench daemon``)."""
    return {"latency": bench_latency(samples=samples), "cpu": bench_cpu(window_s=window_s)}


# ---------------------------------------------------------------------------
# the child: the daemon as `uav-survey run` runs it, optionally instrumented / profiled
# ---------------------------------------------------------------------------


# The parts of Autonomy.step timed inside each step (inclusive wall time, summed over calls; the
# names nest: "dodge" contains "dodge_geometry", "validate" and "escape"; "validate" and "escape"
# contain "flight_check"; every part that predicts contains "predict_track").  Wrapped on the
# class or module at run time in the bench's child only (behaviour unchanged).
STEP_PARTS = (
    ("Autonomy", "_predicted", "predict_current"),  # the current mission's predicted flight (cached 0.5 s)
    ("Autonomy", "_conflicts", "conflicts"),  # conflict search on a predicted flight
    ("Autonomy", "_situation", "situation"),  # Situation incl. the dodge attempt
    ("Autonomy", "_try_dodge", "dodge"),  # the paper's dodge + its validation + the escape fan
    ("Autonomy", "_detour", "detour"),  # the detour beside a building (inside "dodge")
    ("Autonomy", "_validated", "validate"),  # predicted-flight validation of one dodge candidate
    ("Autonomy", "_escape", "escape"),  # the escape fan
    ("Autonomy", "_flight_conflicts", "flight_check"),  # predict + conflicts + fence of one candidate
    ("Autonomy", "_global", "global"),  # global amendment (replan_route + its predicted-flight checks)
    ("Autonomy", "_spliced", "splice"),  # splice + turn polygons of a candidate mission
    ("core", "plan_static_dodge", "dodge_geometry"),
    ("core", "plan_dynamic_dodge", "dodge_geometry"),
    ("core", "predict_track", "predict_track"),
    ("core", "replan_route", "replan_route"),
    ("core", "amendment_base", "amendment_base"),  # the roadmap base every try of an amendment shares
    ("Autonomy", "_amendment_flight", "amendment_flight"),  # an amended mission's predicted flight (per try)
)


def _instrument(rec: dict) -> None:
    """Wrap (behaviour unchanged) the calls a latency sample is split into; monotonic (start, end, ...).

    ``rec["step"]`` rows are (start, end, commands, first decision's action, thread CPU s, detail)
    with detail = {"parts": {name: [calls, s]}, "decided": the arbiter's action or None (not asked),
    "conflict": [t_s, miss_m, kind] of the first conflict the Situation was built on, or None,
    "amendment_failed": [why, ...] when the step's amendment failed (absent otherwise)}.
    """
    import functools

    import autonomy.core as core
    from autonomy.arbiter import RuleArbiter
    from autonomy.core import Autonomy
    from autonomy.mdp import MdpArbiter
    from daemon.vehicle import VehicleLink
    from sensors.tracker import Tracker

    tls = threading.local()

    def wrap_sync(cls, attr, name, extra=lambda r: ()):
        orig = getattr(cls, attr)

        @functools.wraps(orig)
        def f(*a, **kw):
            t0, c0 = time.monotonic(), time.thread_time()
            r = orig(*a, **kw)
            rec.setdefault(name, []).append((t0, time.monotonic(), *extra(r), time.thread_time() - c0))
            return r
        setattr(cls, attr, f)

    def wrap_async(cls, attr, name):
        orig = getattr(cls, attr)

        @functools.wraps(orig)
        async def f(*a, **kw):
            t0 = time.monotonic()
            r = await orig(*a, **kw)
            rec.setdefault(name, []).append((t0, time.monotonic()))
            return r
        setattr(cls, attr, f)

    def wrap_part(owner, attr, name):
        orig = getattr(owner, attr)

        @functools.wraps(orig)
        def f(*a, **kw):
            st = getattr(tls, "step", None)
            if st is None:
                return orig(*a, **kw)
            t0 = time.perf_counter()
            try:
                return orig(*a, **kw)
            finally:
                part = st["parts"].setdefault(name, [0, 0.0])
                part[0] += 1
                part[1] += time.perf_counter() - t0
        setattr(owner, attr, f)

    for owner, attr, name in STEP_PARTS:
        wrap_part(Autonomy if owner == "Autonomy" else core, attr, name)

    situation = Autonomy._situation

    @functools.wraps(situation)
    def situation_noted(self, vehicle, i, world, moving, conflicts, *rest):
        st = getattr(tls, "step", None)
        if st is not None and conflicts:
            c = conflicts[0]
            st["conflict"] = [round(float(c.t_s), 2), round(float(c.miss_distance_m), 2), str(c.kind)]
        return situation(self, vehicle, i, world, moving, conflicts, *rest)
    Autonomy._situation = situation_noted

    for cls in (RuleArbiter, MdpArbiter):
        decide = cls.decide

        def decide_noted(self, s, _decide=decide):
            out = _decide(self, s)
            st = getattr(tls, "step", None)
            if st is not None:
                st["decided"] = out[0].value if hasattr(out[0], "value") else str(out[0])
            return out
        cls.decide = decide_noted

    # Answers made ahead on a tentative building track (Autonomy._speculate) and what became of
    # them at the next steps (Autonomy._adopted's why: "sent", or why the step decided anew).
    speculate, adopted = Autonomy._speculate, Autonomy._adopted

    @functools.wraps(speculate)
    def speculate_noted(self, *a, **kw):
        t0 = time.perf_counter()
        out = speculate(self, *a, **kw)
        st = getattr(tls, "step", None)
        if st is not None:
            st["speculate_ms"] = round((time.perf_counter() - t0) * 1e3, 3)  # the copy's step, if one was made
            if out is not None:
                st["speculated"] = True
        return out
    Autonomy._speculate = speculate_noted

    @functools.wraps(adopted)
    def adopted_noted(self, *a, **kw):
        out = adopted(self, *a, **kw)
        st = getattr(tls, "step", None)
        if st is not None and out[2]:
            st["speculation"] = out[2]
        return out
    Autonomy._adopted = adopted_noted

    step = Autonomy.step

    @functools.wraps(step)
    def step_timed(self, *a, **kw):
        tls.step = st = {"parts": {}, "decided": None, "conflict": None}
        t0, c0 = time.monotonic(), time.thread_time()
        try:
            r = step(self, *a, **kw)
        finally:
            tls.step = None
        st["parts"] = {k: [n, round(v, 6)] for k, (n, v) in st["parts"].items()}
        failed = [d.detail["amendment_failed"] for d in r.decisions if "amendment_failed" in d.detail]
        if failed:
            st["amendment_failed"] = failed
        rec.setdefault("step", []).append((t0, time.monotonic(), len(r.commands),
                                           r.decisions[0].action if r.decisions else "",
                                           time.thread_time() - c0, st))
        return r
    Autonomy.step = step_timed

    wrap_sync(Tracker, "update", "tracker", lambda r: (sum(1 for t in r if t.confirmed),))
    wrap_async(VehicleLink, "set_mission", "set_mission")
    wrap_async(VehicleLink, "_upload", "upload")
    wrap_async(VehicleLink, "download", "download")
    wrap_async(VehicleLink, "set_current", "set_current")
    # For the CPU split (CPU_PARTS): thread CPU of the daemon's other Python work.
    import sensors.messages as messages
    from daemon.service import Daemon
    from daemon.status import StatusBus
    from sensors.feed import DetectionFeed

    wrap_sync(Autonomy, "observe", "observe")
    wrap_sync(DetectionFeed, "_on_sample", "feed_parse")  # Zenoh's thread: parse + buffer
    wrap_sync(messages, "encode_tracks", "tracks_encode")
    wrap_sync(Daemon, "status", "status_build")
    wrap_sync(StatusBus, "publish_status", "status_publish")
    wrap_sync(StatusBus, "publish_event", "event_publish")  # encode + enqueue; the put runs on the event pump
    wrap_sync(Daemon, "save_progress", "save_progress")
    wrap_sync(VehicleLink, "_update", "telemetry_fold")


# The CPU bench's split of the daemon's CPU (names of rec rows whose last field is thread CPU [s]).
CPU_PARTS = ("step", "observe", "tracker", "feed_parse", "tracks_encode", "status_build", "status_publish",
             "event_publish", "save_progress", "telemetry_fold")


def _child(config: str, timings: str | None, profile: str | None) -> int:
    import logging

    from daemon.config import load_config
    from daemon.service import end_stop_deadline, run_until_signalled

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = load_config(config)
    rec: dict = {}
    if timings:
        _instrument(rec)
    profiles: list = []
    if profile:
        import cProfile

        # One profiler per Python thread (the event loop, and the thread of every Autonomy call);
        # Zenoh's and MAVSDK's native threads are not seen.
        orig_run = threading.Thread.run

        def run_profiled(self):
            pr = cProfile.Profile()
            profiles.append(pr)
            pr.enable()
            try:
                return orig_run(self)
            finally:
                pr.disable()

        threading.Thread.run = run_profiled
        profiles.append(cProfile.Profile())
        profiles[0].enable()
    try:
        rc = asyncio.run(run_until_signalled(cfg))
    finally:
        end_stop_deadline()  # the profile's write-up below is not part of the stop
        if profiles:
            profiles[0].disable()
            import io
            import pstats

            buf = io.StringIO()
            st = pstats.Stats(profiles[0], stream=buf)
            for pr in profiles[1:]:
                try:
                    st.add(pr)
                except TypeError:  # a thread still running: no stats yet
                    pass
            st.sort_stats("tottime").print_stats(40)
            st.sort_stats("cumulative").print_stats(40)
            Path(profile).write_text(buf.getvalue())
            st.dump_stats(str(profile) + ".pstats")  # for pstats.Stats(...).print_callers(...)
        if timings:
            Path(timings).write_text(json.dumps(rec))
    return rc


# ---------------------------------------------------------------------------
# mission changes through a lossy link
# ---------------------------------------------------------------------------


def bench_lossy_link(losses=(0.01, 0.03, 0.1), changes: int = 20, waypoints: int = 28, seed: int = 3) -> dict:
    """``daemon.vehicle.VehicleLink.set_mission`` (upload, read-back, compare; 4 attempts, as the
    daemon makes them) through a link that loses each MAVLink message either way with each
    probability of ``losses``: the emulator (at 10x, in this process) re-requests a missing item
    after 1 s and gives an upload up after 8 s of silence, as ArduPilot does.  Per loss level,
    ``changes`` changes of a ``waypoints + 3``-item mission: how many were verified, how long each
    took (wall clock), how many attempts failed, how many final ACKs were lost and the read-back
    found the mission complete, how many times the last good mission had to be restored."""
    from autonomy.scenario import builtin_scenario_path, load_scenario
    from daemon.vehicle import VehicleError, VehicleLink, raw_items
    from sitl.emulator import ArduPlaneEmulator, EmulatorOptions, free_port

    scenario = load_scenario(builtin_scenario_path("dtu-paper"))
    rng = np.random.default_rng(seed)

    def mission():
        return raw_items(scenario, np.c_[rng.uniform(-100, 100, (waypoints, 2)), np.full(waypoints, 150.0)])

    async def level(loss: float) -> dict:
        port = free_port()
        em = ArduPlaneEmulator(scenario, [f"udpout:127.0.0.1:{port}"], speedup=10.0,
                               options=EmulatorOptions(boot_s=1.0, gps_fix_s=2.0))
        em.start()
        try:
            async with VehicleLink(f"udpin://127.0.0.1:{port}", timeout_s=5.0, heartbeat_timeout_s=3.0,
                                   reconnect_after_s=30.0, upload_attempts=4, backoff_s=0.2) as v:
                await v.wait_connected(20.0)
                await v.wait_position(20.0)
                await v.set_mission(mission(), None)
                em.lose_messages(loss, seed=seed)
                took, failed = [], 0
                for _ in range(changes):
                    t0 = time.monotonic()
                    try:
                        await v.set_mission(mission(), None)
                        took.append(time.monotonic() - t0)
                    except VehicleError:
                        failed += 1
                em.lose_messages(0.0)
                return {"loss": loss, "items": waypoints + 3, "verified": len(took), "failed": failed,
                        "s_p50": float(np.median(took)) if took else math.nan,
                        "s_max": float(np.max(took)) if took else math.nan,
                        "attempts_failed": v.upload_failures, "final_acks_lost_read_back": v.upload_acks_lost,
                        "restores": v.mission_restores}
        finally:
            em.stop()

    return {"name": "lossy_link_mission_changes", "changes_per_level": changes,
            "levels": [asyncio.run(level(x)) for x in losses]}


def _loss_levels(text: str) -> tuple[float, ...]:
    """``--loss``: comma-separated probabilities in [0, 1] (a bad one: argparse's one-line error)."""
    try:
        levels = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not all(0.0 <= x <= 1.0 for x in levels):
        raise argparse.ArgumentTypeError(f"each loss probability must be in [0, 1]: {text!r}")
    return levels


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child", metavar="CONFIG", help=argparse.SUPPRESS)
    p.add_argument("--timings", help=argparse.SUPPRESS)
    p.add_argument("--profile", help=argparse.SUPPRESS)
    p.add_argument("what", nargs="?", choices=("latency", "cpu", "both", "link", "step-latency"), default="both")
    p.add_argument("--flights", type=int, default=6, help="step-latency: in-process flights of dtu-paper")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--window", type=float, default=60.0)
    p.add_argument("--speedup", type=float, default=3.0)
    p.add_argument("--max-flights", type=int, default=None, help="latency: stop after this many flights")
    p.add_argument("--link-loss", type=float, default=0.0,
                   help="latency: share of MAVLink messages lost either way once the survey flies (0 .. 1)")
    p.add_argument("--loss", type=_loss_levels, default=(0.01, 0.03, 0.1),
                   help="link: comma-separated message-loss probabilities, one run of --samples changes each")
    p.add_argument("--cpu-profile", action="store_true")
    p.add_argument("--cpu-timings", action="store_true", help="split the CPU window into the daemon's parts")
    a = p.parse_args(argv)
    if a.child:
        return _child(a.child, a.timings, a.profile)
    from sitl.run import Signalled, restore_signals, stop_on_signals

    # As `uav-survey bench daemon`: a signal reaches the with/finally that stops the daemon child
    # (in a session of its own, it outlived a SIGTERM of this process).
    handlers = stop_on_signals()
    out = {}
    try:
        if a.what == "link":
            out["link"] = bench_lossy_link(a.loss, changes=a.samples)
        if a.what == "step-latency":
            out["step_latency"] = bench_step_latency(flights=a.flights)
        if a.what in ("latency", "both"):
            out["latency"] = bench_latency(samples=a.samples, speedup=a.speedup, max_flights=a.max_flights,
                                           link_loss=a.link_loss)
        if a.what in ("cpu", "both"):
            out["cpu"] = bench_cpu(window_s=a.window, profile=a.cpu_profile, timings=a.cpu_timings)
    except Signalled as e:
        print(f"sitl.bench_daemon: interrupted by {e}", file=sys.stderr)
        return 128 + e.signum
    finally:
        restore_signals(handlers)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
