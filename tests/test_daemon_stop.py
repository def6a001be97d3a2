"""The daemon's stop deadline: SIGTERM ends the process within STOP_BUDGET_S even when the clean stop hangs.

The child runs ``daemon.service.run_until_signalled`` (the code of ``uav-survey run``) with the
Daemon replaced by one whose stop hangs in the two ways a real one could: a blocking call on the
event loop thread (nothing asynchronous can end it) and a task that never ends on cancellation.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import asyncio, sys, time
import daemon.service as service

HANG = sys.argv[1]

class StuckDaemon:
    def __init__(self, config, scenario=None):
        pass

    async def run(self, stop):
        print("ready", flush=True)
        await stop.wait()
        if HANG == "loop":
            time.sleep(60.0)  # a native call that never returns, on the loop thread
        elif HANG == "task":
            async def deaf():
                while True:
                    try:
                        await asyncio.sleep(60.0)
                    except asyncio.CancelledError:
                        pass  # swallows every cancellation
            t = asyncio.create_task(deaf())
            await asyncio.sleep(0)
            t.cancel()
            await t
        return 0

service.Daemon = StuckDaemon
service.STOP_BUDGET_S = float(sys.argv[2])
try:
    rc = asyncio.run(service.run_until_signalled(None))
finally:
    service.end_stop_deadline()
if HANG == "none":
    time.sleep(float(sys.argv[2]) + 1.0)  # after the clean stop the deadline is off: no forced exit
print("clean exit", flush=True)
sys.exit(rc)
"""


def _child(hang: str, budget_s: float) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-c", CHILD, hang, str(budget_s)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env, cwd=ROOT)
    assert p.stdout.readline().strip() == b"ready"
    return p


@pytest.mark.parametrize("hang", ["loop", "task"])
def test_a_stop_that_hangs_ends_at_the_deadline_with_a_stack_dump(hang):
    p = _child(hang, 1.0)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        out, err = p.communicate(timeout=10.0)
    finally:
        if p.poll() is None:
            p.kill()
    took = time.monotonic() - t0
    assert p.returncode == 1, err.decode()
    assert 0.9 <= took < 8.0  # the deadline (1 s), not the 60 s hang; not a speed target
    assert b"clean exit" not in out
    text = err.decode()
    assert "Timeout (0:00:01)!" in text  # faulthandler's dump: every thread's stack
    assert "in run" in text  # the frame the stop hung in
    if hang == "task":  # the loop still runs: the awaits that do not end are named before the deadline
        assert "the stop has not ended; pending tasks" in text and "in deaf" in text


def test_a_clean_stop_is_not_cut_short_and_leaves_no_deadline_behind():
    p = _child("none", 1.0)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10.0)
    assert p.returncode == 0, err.decode()
    assert b"clean exit" in out
    assert b"Timeout" not in err


def test_sigusr1_dumps_the_stacks_of_a_running_daemon_without_stopping_it():
    p = _child("none", 1.0)
    try:
        p.send_signal(signal.SIGUSR1)
        time.sleep(0.5)
        assert p.poll() is None
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=10.0)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0
    assert b"Current thread" in err or b"Thread 0x" in err


def test_the_daemon_logs_at_info_by_default_and_stops_on_sigterm_while_connecting(tmp_path):
    """Under systemd the journal is the flight's record: `uav-survey run` logs its states and
    events at INFO without -v (warnings alone left no trace of what it decided), starting with
    where it looks for the autopilot; SIGTERM while no autopilot answers stops it cleanly."""
    import socket
    import time

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        udp = s.getsockname()[1]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        tcp = s.getsockname()[1]
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f'vehicle_id = "u1"\nscenario = "dtu-paper"\nstate_dir = "{tmp_path / "state"}"\n'
                   f'[autopilot]\nurl = "udpin://127.0.0.1:{udp}"\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{tcp}"]\nmulticast_scouting = false\n')
    p = subprocess.Popen([sys.executable, "-m", "daemon.cli", "run", "--config", str(cfg)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, cwd=ROOT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "connecting to the autopilot" in line:
                break
        want = f"INFO daemon.service: vehicle u1: connecting to the autopilot at udpin://127.0.0.1:{udp}; Zenoh peer, " \
               f"listening on tcp/127.0.0.1:{tcp}\n"
        assert want in lines, lines
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
        assert p.returncode == 0, err
        assert "INFO daemon.service: state: connecting -> stopped" in err
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
