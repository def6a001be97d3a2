"""argparse value types shared by the subcommands: a bad value is argparse's one-line error
(``argument --seed: must be >= 0``), found before any work starts."""

from __future__ import annotations

import argparse
import math


def int_at_least(lo: int):
    """An integer >= ``lo`` (``--seed``: 0, a count: 1)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    parse.__name__ = f"integer >= {lo}"
    return parse


def positive_float(text: str) -> float:
    """A finite number > 0 (a duration in seconds)."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def float_within(lo: float, hi: float, lo_open: bool = True):
    """A finite number in (lo, hi] (``lo_open``) or [lo, hi]: a speed-up, a time of day in seconds."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
            within = (f"a finite number {'>' if lo_open else '>='} {lo:g}" if math.isinf(hi) else
                      f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]")
            raise argparse.ArgumentTypeError(f"must be {within}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


non_negative_int = int_at_least(0)
positive_int = int_at_least(1)
non_negative_float = float_within(0.0, math.inf, lo_open=False)


def checked_by(problem_of, name: str = "value"):
    """The text as given, refused with the line ``problem_of(text)`` returns unless that is None
    (a URL or an endpoint checked before the scenario loads or anything opens)."""

    def parse(text: str) -> str:
        problem = problem_of(text)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return text

    parse.__name__ = name
    return parse


def emulator_url(text: str) -> str:
    """A link the ArduPlane emulator serves: ``udpout:HOST:PORT``, ``udpin:``, ``udp:``, ``tcpin:``."""
    from daemon.config import EMULATOR_URL_SCHEMES, pymavlink_url_problem

    return checked_by(lambda t: pymavlink_url_problem(t, EMULATOR_URL_SCHEMES), "URL")(text)


def feed_url(text: str) -> str:
    """The sensor feed's link to the vehicle (pymavlink): ``udpin:``, ``udpout:``, ``udp:``,
    ``tcp:``, ``tcpin:HOST:PORT`` or a serial device ``/dev/ttyUSB0[,BAUD]``."""
    from daemon.config import FEED_URL_SCHEMES, pymavlink_url_problem

    return checked_by(lambda t: pymavlink_url_problem(t, FEED_URL_SCHEMES, serial_ok=True), "URL")(text)


def zenoh_endpoint(text: str) -> str:
    """A Zenoh endpoint (``tcp/127.0.0.1:7447``) this build can open."""
    from sensors.zenoh_config import endpoint_problem

    return checked_by(endpoint_problem, "endpoint")(text)


def vehicle_id(text: str) -> str:
    """A vehicle id: one chunk of the keys ``uav/<id>/...`` (the daemon's config rule)."""
    from sensors.zenoh_config import vehicle_id_problem

    return checked_by(vehicle_id_problem, "id")(text)

