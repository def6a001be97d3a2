"""Fixtures for the ArduPlane emulator tests (import them into a test module: ``from tests.conftest_emulator import *``)."""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path

import pytest

from autonomy.scenario import load_scenario
from sitl.emulator import ArduPlaneEmulator, EmulatorOptions, free_port

SCENARIO_PATH = Path(__file__).resolve().parents[1] / "scenarios" / "dtu-paper.toml"

__all__ = ["emu_scenario", "make_emulator", "wait_until", "async_wait_until", "mission_geo", "SCENARIO_PATH"]


@pytest.fixture(scope="session")
def emu_scenario():
    return load_scenario(SCENARIO_PATH)


@pytest.fixture
def make_emulator(emu_scenario):
    """Factory: ``make_emulator(speedup=10, **EmulatorOptions fields) -> (emulator, port)``.

    The emulator serves ``udpout:127.0.0.1:PORT`` on a free loopback port (the
    client listens there); every emulator is stopped at teardown.
    """
    started = []

    def make(speedup: float = 10.0, scheme: str = "udpout", **opts):
        port = free_port()
        em = ArduPlaneEmulator(emu_scenario, [f"{scheme}:127.0.0.1:{port}"], speedup=speedup,
                               options=EmulatorOptions(**opts))
        started.append(em)
        return em, port

    yield make
    for em in started:
        em.stop()
        assert em.error is None, f"emulator thread crashed: {em.error!r}"


def wait_until(pred, timeout_s: float, what: str = "condition", poll_s: float = 0.01):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


async def async_wait_until(pred, timeout_s: float, what: str = "condition", poll_s: float = 0.02):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        await asyncio.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def mission_geo(scenario, points_enu):
    """ENU points (m, z above home) -> [(lat_deg, lon_deg, alt_m above home)]."""
    return [scenario.frame.enu_to_point(p) for p in points_enu]


def state_daemon(state_dir, scenario, vehicle_id):
    """A stand-in Daemon with just what its state-file methods use (called unbound on it)."""
    import types

    import daemon.service as service

    d = types.SimpleNamespace(state_dir=state_dir, scenario=scenario, cfg=types.SimpleNamespace(vehicle_id=vehicle_id))
    for name in ("_write_state", "_read_state"):
        setattr(d, name, types.MethodType(getattr(service.Daemon, name), d))
    return d
