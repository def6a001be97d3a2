"""SIGTERM / SIGINT stop what a subcommand started: `uav-survey bench daemon` runs the daemon as a
child in a session of its own, which nothing else stops.  The signal comes as soon as the child
is up (a second or two of work, no benchmark runs to its end)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest_emulator import wait_until

ROOT = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _children(ppid: int, needle: str) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(stat[1]) == ppid and needle in cmd:
            found.append(int(d.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("argv, said", [
    (["daemon.cli", "bench", "daemon"], "uav-survey: bench daemon"),
    (["sitl.bench_daemon", "cpu"], "sitl.bench_daemon"),  # run directly, as the README's latency rows are
])
def test_bench_daemon_stops_its_daemon_child_on_a_signal(sig, argv, said):
    proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=str(ROOT),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    kids: list[int] = []
    try:
        kids = wait_until(lambda: _children(proc.pid, "sitl.bench_daemon --child"), 60.0, "the daemon child", 0.2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        # The old code died at once (SIGTERM: -15, the child left running under init).
        assert proc.returncode == 128 + sig, err
        lines = err.decode().strip().splitlines()
        assert lines[-1] == f"{said}: interrupted by {signal.Signals(sig).name}", err
        assert "Traceback" not in err.decode()
        # The parent waited for the child before exiting: it is gone, not orphaned.
        assert not [k for k in kids if _alive(k)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k in kids:  # an orphan of the old code: stop it, by its pid
            if _alive(k):
                os.kill(k, signal.SIGKILL)
