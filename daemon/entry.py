"""Entry points of `uav-survey run` and `uav-survey status`."""

from __future__ import annotations


def add_run_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="daemon config TOML (see config/default.toml)")


def _leaf(e: BaseException) -> BaseException:
    """The one exception inside (nested) exception groups of one member each; else ``e``."""
    while isinstance(e, BaseExceptionGroup) and len(e.exceptions) == 1:
        e = e.exceptions[0]
    return e


def run_daemon(args) -> int:
    import asyncio

    from autonomy.errors import PlanningError
    from daemon.cli import EXIT_NO_PLAN, CliError
    from daemon.config import ConfigError, check_state_dir, load_config
    from daemon.service import end_stop_deadline, run_until_signalled
    from sensors.feed import FeedError

    try:
        cfg = load_config(args.config)
        check_state_dir(cfg.state_dir, cfg.source)  # created, and proved writable, before connecting
    except ConfigError as e:
        raise CliError(str(e)) from None
    try:
        return asyncio.run(run_until_signalled(cfg))
    except (FeedError, BaseExceptionGroup) as e:
        # A task of the daemon's TaskGroup failed: its own error, one line, not the group's.
        inner = _leaf(e)
        if isinstance(inner, FeedError):
            raise CliError(str(inner), status=1) from None
        if isinstance(inner, PlanningError):
            raise CliError(f"no safe plan: {inner}", status=EXIT_NO_PLAN) from None
        raise inner
    finally:
        end_stop_deadline()


def add_status_arguments(parser) -> None:
    from daemon.argtypes import positive_float, vehicle_id

    # The config's rule ('' was a Zenoh internal error, 'a/b' and 'a*' followed other keys and
    # waited for a status that never came).
    parser.add_argument("--vehicle", default="uav1", type=vehicle_id, help="vehicle id (default uav1)")
    parser.add_argument("--zenoh", default="tcp/127.0.0.1:7447", help="Zenoh endpoint to connect to")
    parser.add_argument("--once", action="store_true", help="query the status once, print it as JSON and exit")
    parser.add_argument("--command", choices=("start", "pause", "resume", "return", "replan"),
                        help="send one command to the vehicle and print the reply")
    parser.add_argument("--duration", type=positive_float, default=None, metavar="S", help="stop the live view after S seconds")


def run_status(args) -> int:
    import json

    from daemon.cli import CliError
    from daemon.status import run_status_view, send_command
    from sensors.zenoh_config import ZenohSettings, ZenohSettingsError, to_zenoh_config

    try:
        settings = ZenohSettings.connecting_to(args.zenoh)
    except ZenohSettingsError as e:
        raise CliError(f"--zenoh: {e}") from None
    if args.command:
        import zenoh

        session = zenoh.open(to_zenoh_config(settings))
        try:
            reply = send_command(session, args.vehicle, args.command, endpoint=args.zenoh)
        finally:
            session.close()
        print(json.dumps(reply))
        return 0 if reply.get("ok") else 1
    return run_status_view(args.vehicle, args.zenoh, once=args.once, duration_s=args.duration)
