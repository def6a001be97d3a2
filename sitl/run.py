"""`uav-survey sitl`: the whole stack as separate processes, then the flight report.

Processes (all started and stopped here):

* the vehicle: the ArduPlane emulator (``--vehicle emulator``) serving three
  loopback UDP links - the daemon's MAVSDK, the sensor feed, and this
  runner's recorder;
* the simulated sensor feed (``uav-survey feed``), mission time zero at the
  first armed heartbeat (the take-off, as in ``simulate``);
* the daemon (``uav-survey run`` with a generated config: auto-start, the
  SITL speedup as its clock scale, its state directory in a temporary dir).

This process is the one Zenoh peer listening on ENDPOINT (default a free
loopback port); the feed, the daemon and outside tools (``uav-survey status
--zenoh ENDPOINT --vehicle sitl``) connect to it.  It records the flown track
from MAVLink (GLOBAL_POSITION_INT on the vehicle's clock), follows the
daemon's status, and when the daemon reports the tour complete (or the
vehicle is back in RTL past the mission) prints the flight report: the
fields of ``simulate --json``, computed with
:func:`autonomy.coverage.flight_metrics` and :class:`sitl.truth.TruthWorld`
(replayed along the recorded track) for the separations.  The replay takes
the world as the feed realised it (``truth.jsonl``: its mission clock's
anchor and its encounter spawns), so the flight is judged against the
obstacles the aircraft was shown.  ``--keep-logs DIR`` keeps the processes'
logs, ``truth.jsonl``, the recorded track (``track.csv``) and the daemon's
events as received on ``uav/sitl/events`` (``events.jsonl``).

``--vehicle arduplane`` runs ArduPlane SITL (sitl.arduplane) in the
emulator's place: its SERIAL0-2 serve the daemon, the feed and the recorder
(not flown on the project's machine, which has no ArduPlane binary).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from daemon.argtypes import float_within, non_negative_int, zenoh_endpoint
from daemon.config import CLOCK_SCALE_MAX

log = logging.getLogger(__name__)

VEHICLE_ID = "sitl"
MAX_EVENTS_KEPT = 100_000  # --keep-logs: events.jsonl (a flight logs a few hundred)
FIRST_WAYPOINT_SEQ = 2


def add_sitl_arguments(parser) -> None:
    parser.add_argument("--vehicle", choices=("emulator", "arduplane"), default="emulator")
    # The daemon runs at the vehicle's clock (clock_scale = speedup), which its config bounds.
    parser.add_argument("--speedup", type=float_within(0.0, CLOCK_SCALE_MAX), default=1.0)
    parser.add_argument("--zenoh", default=None, type=zenoh_endpoint,
                        help="Zenoh endpoint the stack's peer listens on (default: a free loopback port)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="give up after S wall-clock seconds (default: 1200 s of simulated flight)")
    parser.add_argument("--keep-logs", metavar="DIR", help="write the processes' logs into DIR, with the sensor feed's truth.jsonl, "
                             "the recorded track.csv and the daemon's events.jsonl")
    parser.add_argument("--ardupilot", metavar="PATH", help="--vehicle arduplane: ArduPilot checkout or arduplane binary "
                        "(default: $ARDUPILOT_HOME/build/sitl/bin/arduplane)")
    parser.add_argument("--model", choices=("plane", "jsbsim"), default="plane",
                        help="--vehicle arduplane: SITL's built-in plane physics or JSBSim (Rascal)")
    parser.add_argument("-I", "--instance", type=non_negative_int, default=0, help="--vehicle arduplane: SITL instance (ports 5760 + 10 N)")


def _free_udp_port() -> int:
    from sitl.emulator import free_port

    return free_port()


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Recorder:
    """GLOBAL_POSITION_INT, MISSION_CURRENT and HEARTBEAT from the vehicle, on a thread."""

    def __init__(self, url: str, frame):
        self.url, self.frame = url, frame
        self.samples: list[tuple[float, float, float, float, float, float, float, int]] = []  # t_boot, xyz, v_enu, seq
        self.armed_boot_s: float | None = None
        self.seq = 0
        self.mode = None
        self._boot_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="recorder")

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join(3.0)

    def _run(self):
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(self.url, source_system=252)
        try:
            while not self._stop.is_set():
                m = conn.recv_match(blocking=True, timeout=0.2)
                if m is None:
                    continue
                t = m.get_type()
                if t == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type != 6:
                    self.mode = m.custom_mode
                    if m.base_mode & 128 and self.armed_boot_s is None:
                        self.armed_boot_s = self._boot_s
                elif t == "MISSION_CURRENT":
                    self.seq = int(m.seq)
                elif t == "GLOBAL_POSITION_INT":
                    self._boot_s = m.time_boot_ms / 1000.0
                    if m.lat == 0 and m.lon == 0:
                        continue
                    p = self.frame.point_to_enu(m.lat / 1e7, m.lon / 1e7, m.relative_alt / 1000.0)
                    self.samples.append((self._boot_s, float(p[0]), float(p[1]), float(p[2]),
                                         m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0, self.seq))
        finally:
            conn.close()


def _emulator_main() -> None:
    """The emulator process: ``python -c 'from sitl.run import _emulator_main; _emulator_main()' SCEN SPEEDUP URL...``.

    Applies WP_RADIUS set over MAVLink to the navigator (the emulator reads it only at boot)."""
    from autonomy.scenario import load_scenario
    from sitl.emulator import ArduPlaneEmulator, EmulatorOptions

    path, speedup, trust, *urls = sys.argv[1:]
    sc = load_scenario(path, trust_turn_radius=trust == "1")
    em = ArduPlaneEmulator(sc, urls, speedup=float(speedup), options=EmulatorOptions(boot_s=1.0, gps_fix_s=2.0)).start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    while not stop.wait(0.05):
        with em._lock:
            r = float(em.params["WP_RADIUS"][0])
            if em.nav.wp_radius_m != r:
                em.nav.wp_radius_m = r
    em.stop()


class Signalled(Exception):
    """SIGINT or SIGTERM reached ``uav-survey sitl``: stop what it started, exit 128 + the signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _stop_on_signal(signum, _frame) -> None:
    # Once: a second signal during the stop must not cut the stop short (and leave processes behind).
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise Signalled(signum)


def stop_on_signals() -> dict:
    """SIGINT and SIGTERM raise ``Signalled`` from here on, so that the ``finally`` / ``__exit__``
    that stops the children runs (SIGTERM's default kills this process alone and leaves them, in
    sessions of their own, running).  The old handlers, to put back; none off the main thread
    (signal handlers are the main thread's)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, _stop_on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}


def restore_signals(handlers: dict) -> None:
    """Put back what ``stop_on_signals`` replaced."""
    for sig, h in handlers.items():
        signal.signal(sig, h)


def truth_as_sensed(scenario, feed_spawns: dict):
    """A TruthWorld of ``scenario`` holding the sensor feed's encounter spawns (ids it does not
    know are warned about and left out: the feed ran another scenario)."""
    from sitl.truth import TruthWorld

    truth = TruthWorld(scenario, seed=0)
    for ident, sp in feed_spawns.items():
        try:
            truth.adopt_spawn(ident, sp)
        except ValueError as e:
            print(f"warning: sitl: the sensor feed's truth log: {e}", file=sys.stderr)
    return truth


def run_sitl(args, scenario) -> int:
    from autonomy.coverage import flight_metrics, flight_report, flight_report_json
    from autonomy.scenario import resolve_scenario_path
    from daemon.cli import CliError
    from sensors.zenoh_config import ZenohSettings, to_zenoh_config, zenoh_error_text
    from sitl.feed import read_truth_log

    import zenoh

    sitl_vehicle = None
    if args.vehicle == "arduplane":
        from sitl.arduplane import ArduPlaneSitl, SitlPorts, find_arduplane_binary

        if find_arduplane_binary(args.ardupilot) is None:
            raise CliError("sitl --vehicle arduplane: no ArduPlane SITL binary (pass --ardupilot PATH or set ARDUPILOT_HOME "
                           "to an ArduPilot checkout built with ./waf configure --board sitl && ./waf plane)")
    scen_path = str(Path(resolve_scenario_path(args.scenario)).resolve())
    overrides = [s for s in (args.set or [])]
    endpoint = args.zenoh or f"tcp/127.0.0.1:{_free_tcp_port()}"
    ports = [_free_udp_port() for _ in range(3)]
    tmp = Path(tempfile.mkdtemp(prefix="uav-survey-sitl-"))
    logdir = Path(args.keep_logs) if args.keep_logs else tmp
    logdir.mkdir(parents=True, exist_ok=True)
    planner = {}
    for s in overrides:
        k, _, v = s.partition("=")
        if not k.startswith("planner."):
            print(f"warning: --set {k}: only planner.* overrides reach the daemon", file=sys.stderr)
            continue
        planner[k.split(".", 1)[1]] = v
    autopilot_url = f"udpin://127.0.0.1:{ports[0]}"
    feed_url = f"udpin:127.0.0.1:{ports[1]}"
    recorder_url = f"udpin:127.0.0.1:{ports[2]}"
    if args.vehicle == "arduplane":
        # Real SITL: SERIAL0 (it waits for its first client there) for the daemon, SERIAL1 for the
        # sensor feed, SERIAL2 for the track recorder.
        sp = SitlPorts.for_instance(args.instance)
        autopilot_url = f"tcp://127.0.0.1:{sp.serial0}"
        feed_url = f"tcp:127.0.0.1:{sp.serial1}"
        recorder_url = f"tcp:127.0.0.1:{sp.serial2}"
    cfg = [f'vehicle_id = "{VEHICLE_ID}"', f"scenario = {json.dumps(scen_path)}", f"state_dir = {json.dumps(str(tmp / 'state'))}",
           "auto_start = true", f"clock_scale = {float(args.speedup)}",
           f"trust_turn_radius = {'true' if args.trust_turn_radius else 'false'}",
           f"loop_hz = {min(50.0, 10.0 * float(args.speedup))}", "status_hz = 4.0",
           "[autopilot]", f'url = "{autopilot_url}"',
           "[failsafe]", 'feed_loss = "continue"', 'daemon_loss = "continue"',
           # A client of this runner's peer: Zenoh peers do not route between two other peers, so
           # as a peer beside the feed's peer the daemon would never see a detection.
           "[zenoh]", 'mode = "client"', f'connect = ["{endpoint}"]', "multicast_scouting = false", "[planner]"]
    cfg += [f"{k} = {v}" for k, v in planner.items()]
    (tmp / "daemon.toml").write_text("\n".join(cfg) + "\n")

    try:
        session = zenoh.open(to_zenoh_config(ZenohSettings.listening_on(endpoint)))
    except zenoh.ZError as e:  # an endpoint this machine cannot listen on: bad input, nothing started yet
        shutil.rmtree(tmp, ignore_errors=True)  # this run's own (--keep-logs writes elsewhere), as at its end
        raise CliError(f"--zenoh {endpoint}: cannot listen there ({zenoh_error_text(e)})") from None
    status: dict = {}
    lock = threading.Lock()

    def on_status(sample):
        try:
            v = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with lock:
            status.update(v)

    sub = session.declare_subscriber(f"uav/{VEHICLE_ID}/status", on_status)
    # The daemon's events (every decision, replan, warning), for --keep-logs: events.jsonl.
    events: list[bytes] = []

    def on_event(sample):
        if len(events) < MAX_EVENTS_KEPT:
            events.append(sample.payload.to_bytes())

    events_sub = session.declare_subscriber(f"uav/{VEHICLE_ID}/events", on_event) if args.keep_logs else None
    if args.vehicle == "arduplane":
        sitl_vehicle = ArduPlaneSitl(scenario, ardupilot=args.ardupilot, model=args.model, instance=args.instance,
                                     speedup=args.speedup, workdir=logdir / "arduplane")
        sitl_vehicle.start()
    rec = Recorder(recorder_url, scenario.frame).start()
    py = sys.executable
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    trust = ["--trust-turn-radius"] if args.trust_turn_radius else []
    sets = sum((["--set", s] for s in overrides), [])
    cmds = {
        "emulator": [py, "-c", "from sitl.run import _emulator_main; _emulator_main()", scen_path, str(args.speedup),
                     "1" if args.trust_turn_radius else "0"] + [f"udpout:127.0.0.1:{p}" for p in ports],
        "feed": [py, "-m", "daemon.cli", "feed", scen_path, *trust, *sets, "--mavlink", feed_url,
                 "--zenoh", endpoint, "--vehicle-id", VEHICLE_ID, "--time-base", "armed", "--speedup", str(args.speedup),
                 "--truth-log", str(logdir / "truth.jsonl")],
        "daemon": [py, "-m", "daemon.cli", "run", "--config", str(tmp / "daemon.toml")],
    }
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    cwd = str(Path(__file__).resolve().parents[1])
    timeout_s = args.timeout or 1200.0 / args.speedup + 60.0
    result = "timeout"
    # SIGTERM (timeout(1), CI, systemd) stops the stack as SIGINT does.
    handlers = stop_on_signals()
    signalled = None
    try:
        for name in ("emulator", "feed", "daemon"):
            if name == "emulator" and sitl_vehicle is not None:
                continue  # real ArduPilot SITL stands in for the emulator
            logs[name] = open(logdir / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(cmds[name], stdout=logs[name], stderr=subprocess.STDOUT, env=env, cwd=cwd,
                                           start_new_session=True)
        t_end = time.monotonic() + timeout_s
        from sitl.simulate import SimConfig, events_end_s

        hold_until_s = events_end_s(scenario) + SimConfig().hold_after_events_s
        while time.monotonic() < t_end:
            time.sleep(0.1)
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                result = f"{dead[0]} exited with status {procs[dead[0]].returncode}"
                break
            with lock:
                st = status.get("state")
            if st == "complete":
                # As in `simulate`: the aircraft circles its hold (in AUTO, the daemon still
                # stepping) until 30 s after the scenario's last scheduled event, so what the
                # scenario throws at it then (dtu-paper's head-on aircraft at 150 s) meets the
                # whole stack too.  Out of AUTO (an RTL, a mission without hold) it ends at once.
                since_arm = rec._boot_s - rec.armed_boot_s if rec.armed_boot_s is not None else 0.0
                if rec.mode != 10 or since_arm >= hold_until_s:
                    result = "complete"
                    break
            if rec.mode == 11 and rec.seq > FIRST_WAYPOINT_SEQ and st in ("returning",):
                result = "returning"
                break
    except (KeyboardInterrupt, Signalled) as e:
        signalled = e.signum if isinstance(e, Signalled) else signal.SIGINT
        result = f"interrupted by {signal.Signals(signalled).name}"
    finally:
        if handlers:  # a signal now (the run ended first) must not cut the stop short either
            for sig in handlers:
                signal.signal(sig, signal.SIG_IGN)
        for name in ("daemon", "feed", "emulator"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in procs.items():
            try:
                p.wait(8.0)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(2.0)
        rec.stop()
        if sitl_vehicle is not None:
            sitl_vehicle.stop()
        with lock:
            final = dict(status)
        try:
            sub.undeclare()
            if events_sub is not None:
                events_sub.undeclare()
            session.close()
        except Exception:  # noqa: BLE001
            pass
        for f in logs.values():
            f.close()
        restore_signals(handlers)
        if args.keep_logs:
            try:
                (logdir / "events.jsonl").write_bytes(b"".join(e.rstrip(b"\n") + b"\n" for e in events))
            except OSError as e:
                print(f"warning: sitl: {logdir / 'events.jsonl'}: {e}", file=sys.stderr)
    if result not in ("complete", "returning"):
        tail = ""
        for name in ("daemon", "feed", "emulator"):
            try:
                lines = (logdir / f"{name}.log").read_text(errors="replace").strip().splitlines()
                tail += f"\n--- {name} ---\n" + "\n".join(lines[-8:])
            except OSError:
                pass
        raise CliError(f"sitl: the flight did not finish ({result}); logs in {logdir}{tail}",
                       status=1 if signalled is None else 128 + int(signalled))

    s = np.array(rec.samples, float).reshape(-1, 8)
    if args.keep_logs:
        try:
            np.savetxt(logdir / "track.csv", s, delimiter=",", fmt="%.3f",
                       header=f"armed heartbeat after the sample at t_boot_s = {rec.armed_boot_s}\n"
                              "t_boot_s,east_m,north_m,up_m,v_east_mps,v_north_mps,v_up_mps,mission_seq")
        except OSError as e:
            print(f"warning: sitl: {logdir / 'track.csv'}: {e}", file=sys.stderr)
    # Judge the flight against the world the sensor realised: the feed's mission clock and its
    # encounter spawns (sitl.feed.TruthLog), not ones recomputed from this recorder's samples.
    anchor_s, feed_spawns = read_truth_log(logdir / "truth.jsonl")
    if anchor_s is None:
        print("warning: sitl: the sensor feed wrote no mission clock; the flight is judged on the recorder's",
              file=sys.stderr)
    t0 = anchor_s if anchor_s is not None else (rec.armed_boot_s or (s[0, 0] if len(s) else 0.0))
    s = s[s[:, 0] >= t0]
    with lock:
        entry_seq = int(status.get("entry_seq", FIRST_WAYPOINT_SEQ))  # past a run-in "approach" item
    entered = np.nonzero(s[:, 7] > entry_seq)[0]
    truth = truth_as_sensed(scenario, feed_spawns)
    seps = np.empty(len(s))
    seps_b = np.empty(len(s))
    for k in range(len(s)):
        t = s[k, 0] - t0
        truth.advance(t, s[k, 1:4], s[k, 4:7])
        seps_b[k], sep_a = truth.separation_by_kind_m(t, s[k, 1:4])
        seps[k] = min(seps_b[k], sep_a)
    # Separations over the whole flight from take-off (the report's definition); the rest from the entry.
    flight_seps = seps.copy()
    if len(entered):
        s, seps = s[entered[0]:], seps[entered[0]:]
    metrics, _ = flight_metrics(s[:, 0] - t0, s[:, 1:4], seps, scenario.fence, scenario.camera,
                                scenario.planner.safety_clearance_m, flight_separation_m=flight_seps)
    report = flight_report(
        scenario.name, result == "complete", metrics, final.get("replans", {}), final.get("plan_time_s", 0.0),
        milestones_visited=final.get("milestones_visited", 0),
        milestones_unsafe=final.get("milestones_unsafe", 0),
        milestones_total=final.get("mission", {}).get("milestones_total", 0),
        min_building_separation_m=float(seps_b.min()) if len(seps_b) and np.isfinite(seps_b.min()) else None,
        speedup=args.speedup,
        samples=int(len(s)),
        feed_drops=final.get("feed", {}).get("messages_dropped", None),
        feed_messages_ok=final.get("feed", {}).get("messages_ok", 0),  # detections the daemon received
    )
    if args.json:
        print(flight_report_json(report))
    else:
        from sitl.simulate import format_report

        print(format_report(report))
    # A finished run leaves nothing behind (its config, state and, without --keep-logs, its logs);
    # one that did not finish keeps them for the message above.
    shutil.rmtree(tmp, ignore_errors=True)
    return 0
