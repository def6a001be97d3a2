"""Command-line glue of `uav-survey feed SCENARIO --mavlink URL [--zenoh ENDPOINT] [--vehicle-id ID]`."""

from __future__ import annotations

import asyncio
import logging
import sys

from daemon.argtypes import feed_url, non_negative_int, vehicle_id

DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_VEHICLE_ID = "uav1"

log = logging.getLogger(__name__)


def add_feed_arguments(parser) -> None:
    # A bare word went to pymavlink as a serial device, reopened every second for ever.
    parser.add_argument("--mavlink", required=True, metavar="URL", type=feed_url,
                        help="pymavlink URL of the vehicle: udpin:127.0.0.1:14551, tcp:127.0.0.1:5762")
    parser.add_argument("--zenoh", default=DEFAULT_ZENOH_ENDPOINT, metavar="ENDPOINT",
                        help=f"Zenoh endpoint to connect to (default {DEFAULT_ZENOH_ENDPOINT}); multicast scouting stays off")
    parser.add_argument("--vehicle-id", default=DEFAULT_VEHICLE_ID, metavar="ID", type=vehicle_id,
                        help=f"publish on uav/ID/detections (default {DEFAULT_VEHICLE_ID})")
    parser.add_argument("--time-base", choices=("start", "armed", "boot"), default="start",
                        help="mission time zero for pop-ups and encounters: first pose received (default), "
                             "first armed heartbeat, or vehicle boot (all measured on the vehicle's time_boot_ms)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="sensor noise seed")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="X",
                        help="the vehicle runs X times faster than real time (a sped-up emulator): publish at "
                             "X times [sensor] rate_hz of wall time, so the sensor keeps its rate in simulated time")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S wall-clock seconds")
    parser.add_argument("--silence", type=float, default=2.0, metavar="S",
                        help="stop publishing when no pose arrived for S seconds (default 2)")
    parser.add_argument("--truth-log", default=None, metavar="PATH",
                        help="write the world as sensed (mission clock anchor, encounter spawns) to PATH as JSON "
                             "lines, for judging the flight against it")


def run_feed(args, scenario) -> int:
    from daemon.cli import CliError
    from sensors.feed import FeedError
    from sensors.zenoh_config import ZenohSettings, ZenohSettingsError

    from .feed import run_sensor_feed

    if not args.speedup > 0:
        raise CliError("--speedup: must be > 0")
    try:
        settings = ZenohSettings.connecting_to(args.zenoh)
    except ZenohSettingsError as e:
        raise CliError(f"--zenoh: {e}") from None
    try:
        stats = asyncio.run(
            run_sensor_feed(
                scenario, args.mavlink, settings, args.vehicle_id, time_base=args.time_base, seed=args.seed,
                silence_s=args.silence, duration_s=args.duration,
                rate_hz=scenario.sensor.rate_hz * args.speedup, speedup=args.speedup, truth_log=args.truth_log,
            )
        )
    except KeyboardInterrupt:
        return 0
    except ValueError as e:  # bad vehicle id or time base
        raise CliError(str(e)) from None
    except FeedError as e:
        raise CliError(str(e), status=1) from None
    print(
        f"feed: published {stats.published} messages, mission time {stats.last_t_s:.1f} s, "
        f"{stats.silences} MAVLink silences",
        file=sys.stderr,
    )
    return 0
