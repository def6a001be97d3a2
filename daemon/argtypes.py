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


non_negative_int = int_at_least(0)
positive_int = int_at_least(1)
