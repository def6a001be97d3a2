"""systemd/uav-survey.service: `systemd-analyze verify` and the required settings."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "uav-survey.service"


def _service_section() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            k, _, v = line.partition("=")
            out.setdefault(k, []).append(v)
    return out


def test_unit_has_notify_watchdog_and_hardening():
    s = _service_section()
    assert s["Type"] == ["notify"]
    assert s["Restart"] == ["on-failure"]
    assert s["WatchdogSec"] and s["StateDirectory"] == ["uav-survey"]
    assert s.get("DynamicUser") == ["yes"] or "User" in s
    for k in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert s[k] == ["yes"], k
    assert s["ProtectSystem"] == ["strict"]
    assert s["CapabilityBoundingSet"] == [""]
    fams = s["RestrictAddressFamilies"][0].split()
    assert "AF_UNIX" in fams and "AF_INET" in fams  # sd_notify and Zenoh/MAVLink need them
    assert "uav-survey run --config" in s["ExecStart"][0]


def test_systemd_analyze_verify(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (CI installs systemd)")
    # ExecStart must point at an executable that exists here: this venv's console script.
    script = Path(sys.executable).parent / "uav-survey"
    if not script.exists():
        pytest.skip("the uav-survey console script is not installed in this environment")
    unit = tmp_path / "uav-survey.service"
    unit.write_text(UNIT.read_text().replace("/opt/uav-survey/.venv/bin/uav-survey", str(script)))
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "uav-survey.service" not in r.stderr, r.stderr  # no warnings about our unit
