"""Command-line glue of `uav-survey emulate`: the ArduPlane emulator until SIGINT / SIGTERM."""

from __future__ import annotations

import signal
import sys
import threading
import time

from daemon.argtypes import emulator_url, non_negative_float, non_negative_int


def _mode_number(text: str) -> int:
    from sitl.emulator import MODE_NAMES

    if text.isdigit():
        return int(text)
    names = {v: k for k, v in MODE_NAMES.items()}
    try:
        return names[text.upper()]
    except KeyError:
        raise ValueError(f"unknown ArduPlane mode {text!r}") from None


def _at_duration(text: str) -> tuple[float, float]:
    at, sep, dur = text.partition(":")
    if not sep:
        raise ValueError(f"expected AT:DURATION seconds, got {text!r}")
    return float(at), float(dur)


def add_emulate_arguments(parser) -> None:
    # Checked here, before the scenario loads: opened at start, a bad one was an internal error.
    parser.add_argument("--mavlink", action="append", required=True, metavar="URL", type=emulator_url,
                        help="pymavlink URL to serve (repeatable): udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, tcpin:127.0.0.1:5760")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per real second")
    parser.add_argument("--boot-s", type=non_negative_float, default=3.0, help="simulated seconds of INITIALISING after boot")
    parser.add_argument("--gps-fix-s", type=non_negative_float, default=5.0, help="simulated seconds until the GPS fix")
    parser.add_argument("--drop-item", type=non_negative_int, action="append", default=[], metavar="SEQ",
                        help="fault: lose uploaded mission item SEQ once (repeat the flag to lose it more often)")
    parser.add_argument("--nack-item", type=non_negative_int, action="append", default=[], metavar="SEQ",
                        help="fault: refuse uploaded mission item SEQ with MAV_MISSION_ERROR")
    parser.add_argument("--deny-mode", action="append", default=[], metavar="MODE",
                        help="fault: refuse changes to MODE (number or name, e.g. AUTO)")
    parser.add_argument("--silent", action="append", default=[], metavar="AT:DURATION",
                        help="fault: go silent DURATION real seconds, AT real seconds after start")
    parser.add_argument("--reboot-at", type=non_negative_float, action="append", default=[], metavar="T",
                        help="fault: reboot T real seconds after start")


def run_emulate(args, scenario) -> int:
    from daemon.cli import CliError
    from sitl.emulator import ArduPlaneEmulator, EmulatorOptions

    try:
        silences = [_at_duration(s) for s in args.silent]
        denied = [_mode_number(m) for m in args.deny_mode]
        opts = EmulatorOptions(boot_s=args.boot_s, gps_fix_s=args.gps_fix_s)
        em = ArduPlaneEmulator(scenario, args.mavlink, speedup=args.speedup, options=opts)
    except ValueError as exc:
        raise CliError(f"emulate: {exc}", status=2) from exc
    for seq in args.drop_item:
        em.faults.drop_items[seq] = em.faults.drop_items.get(seq, 0) + 1
    for seq in args.nack_item:
        em.nack_mission_item(seq)
    for m in denied:
        em.deny_mode(m)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    # Handlers first: a SIGTERM arriving as soon as the first heartbeat is out must stop cleanly.
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        em.start()
    except OSError as exc:
        for s, h in old.items():
            signal.signal(s, h)
        raise CliError(f"emulate: cannot open a MAVLink endpoint: {exc}", status=1) from exc
    events = sorted([(at, "silent", dur) for at, dur in silences] + [(at, "reboot", 0.0) for at in args.reboot_at])
    t0 = time.monotonic()
    print(f"emulate: ArduPlane emulator for {scenario.name} on {', '.join(args.mavlink)} "
          f"(speedup {args.speedup:g}); Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.1):
            if em.error is not None:
                raise CliError(f"emulate: emulator crashed: {em.error!r}", status=1)
            now = time.monotonic() - t0
            while events and events[0][0] <= now:
                _, kind, dur = events.pop(0)
                em.go_silent(dur) if kind == "silent" else em.reboot()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        em.stop()
    return 0
