"""The daemon's TOML config, parsed once into frozen dataclasses.

Same discipline as scenarios: unknown keys, wrong types and bad values are
refused with :class:`ConfigError`, one line ``file: key: problem``.  See
``config/default.toml`` for every key with its meaning.
"""

from __future__ import annotations

import ipaddress
import math
import os
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sensors.zenoh_config import (ZenohSettings, ZenohSettingsError, check_files, host_problem, port_problem,
                                  vehicle_id_problem)

FAILSAFES = ("continue", "loiter", "return")
# MAVSDK 4.x connection URLs (its cli_arg.cpp): udp:// and tcp:// are its deprecated forms.
URL_SCHEMES = ("udpin://", "udpout://", "udp://", "tcp://", "tcpin://", "tcpout://", "serial://",
               "serial_flowcontrol://")


class ConfigError(ValueError):
    """A daemon config that breaks the format: ``file: key: problem`` on one line."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = source, key, problem
        super().__init__(f"{source}: {key}: {problem}")


@dataclass(frozen=True)
class AutopilotConfig:
    url: str = "udpin://0.0.0.0:14550"  # MAVSDK connection URL
    timeout_s: float = 5.0  # bound on any single MAVSDK call
    heartbeat_timeout_s: float = 3.0  # no heartbeat for this long: the link is lost
    reconnect_after_s: float = 10.0  # lost this long: tear the MAVSDK instance down and connect anew
    upload_attempts: int = 4  # a mission change is tried this often (backoff doubling from 0.2 s)
    set_wp_radius: bool = True  # set WP_RADIUS at start to what the autonomy predicts with (the L1 distance)
    # In flight, read the vehicle's mission back this often and compare it with the one last
    # verified: another ground station's upload of the same item count is seen no other way. 0: off.
    mission_audit_s: float = 10.0


@dataclass(frozen=True)
class FailsafeConfig:
    feed_loss: str = "continue"  # no detections for feed_timeout_s while flying
    feed_timeout_s: float = 5.0
    daemon_loss: str = "continue"  # what the daemon leaves the aircraft in when it stops


@dataclass(frozen=True)
class DaemonConfig:
    source: str
    vehicle_id: str
    scenario: Path
    state_dir: Path
    auto_start: bool = False
    autopilot: AutopilotConfig = AutopilotConfig()
    zenoh: ZenohSettings = ZenohSettings()
    failsafe: FailsafeConfig = FailsafeConfig()
    planner_overrides: dict = field(default_factory=dict)  # "planner.key" -> value, applied to the scenario
    loop_hz: float = 10.0  # autonomy loop rate (real time)
    status_hz: float = 1.0  # status publishing rate (also on every change)
    clock_scale: float = 1.0  # mission seconds per real second (SITL with a sped-up vehicle only)
    trust_turn_radius: bool = False

    def load_scenario(self):
        """The mission area with the planner overrides applied (raises ScenarioError)."""
        from autonomy.scenario import load_scenario

        return load_scenario(self.scenario, overrides=dict(self.planner_overrides),
                             trust_turn_radius=self.trust_turn_radius)


_TOP = {"vehicle_id", "scenario", "state_dir", "auto_start", "autopilot", "zenoh", "failsafe", "planner", "loop_hz",
        "status_hz", "clock_scale", "trust_turn_radius"}


def _table(src, raw: dict, key: str) -> dict:
    v = raw.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(src, key, "expected a table")
    return v


# Upper bounds of every rate, period and timeout (and lower ones where a tiny value does harm):
# loop_hz = 1e300 spun the daemon at 100% CPU, deaf to SIGTERM; a 1e300 s timeout never ends.
# sitl writes loop_hz = min(50, 10 * speedup), status_hz = 4 and clock_scale = speedup.
LOOP_HZ = (0.1, 100.0)  # a tick at least every 10 s
STATUS_HZ = (0.01, 50.0)  # status is also published on every change
CLOCK_SCALE_MAX = 1000.0
TIMEOUT_MAX_S = 600.0  # autopilot.timeout_s, heartbeat_timeout_s, failsafe.feed_timeout_s
RECONNECT_MAX_S = 3600.0
MISSION_AUDIT_S = (1.0, 3600.0)  # or 0: off
UPLOAD_ATTEMPTS_MAX = 10  # backoff doubling from 0.2 s: the tenth waits 102 s


def _num(src, key: str, v: Any, lo: float = 0.0, strict: bool = True, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(src, key, f"expected a finite number, got {v!r}")
    if (v <= lo) if strict else (v < lo):
        raise ConfigError(src, key, f"must be {'>' if strict else '>='} {lo:g}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(src, key, f"must be <= {hi:g}, got {v!r}")
    return float(v)


def _str(src, key: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(src, key, f"expected a non-empty string, got {v!r}")
    return v


def _bool(src, key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(src, key, f"expected true or false, got {v!r}")
    return v


def mavsdk_url_problem(url: str) -> str | None:
    """None for a MAVSDK 4.x connection URL it can open; else one line saying what is wrong.

    What MAVSDK itself refuses with CONNECTION_URL_INVALID (or SOCKET_ERROR) is refused here:
    ``udpin://IPV4:PORT`` and ``tcpin://IPV4:PORT`` listen on a local IPv4 address (0.0.0.0:
    every interface; not a name), ``udpout://HOST:PORT`` and ``tcpout://HOST:PORT`` send to an
    IPv4 address or a host name (not 0.0.0.0), ``udp://[HOST]:PORT`` and ``tcp://[HOST]:PORT``
    (deprecated; no host: listen on every interface), ports 1-65535, no IPv6;
    ``serial://DEVICE:BAUD`` and ``serial_flowcontrol://DEVICE:BAUD`` with an absolute device
    path (``serial:///dev/ttyAMA0:921600``) and a baud rate, an integer > 0 (MAVSDK needs one).
    """
    scheme, sep, rest = url.partition("://")
    if not sep or scheme + "://" not in URL_SCHEMES:
        return f"expected a MAVSDK URL ({', '.join(URL_SCHEMES)}), got {url!r}"
    if not url.isprintable() or any(c.isspace() for c in url):
        return f"{url!r} contains spaces or control characters"
    head, sep, tail = rest.rpartition(":")
    if scheme.startswith("serial"):
        if not rest:
            return f"{scheme}:// needs a device and a baud rate ({scheme}:///dev/ttyAMA0:921600), got {url!r}"
        if not sep:
            return f"no baud rate in {url!r} (e.g. {scheme}://{rest}:921600)"
        if not (head.startswith("/") and len(head) > 1) or ":" in head:
            return f"the serial device must be an absolute path ({scheme}:///dev/ttyAMA0:921600), got {url!r}"
        if not (tail.isascii() and tail.isdigit()) or int(tail) <= 0:
            return f"the baud rate must be an integer > 0, got {tail!r} in {url!r}"
        return None
    if not sep:
        return f"no port in {url!r} (expected {scheme}://host:port)"
    problem = port_problem(tail)
    if problem:
        return f"{problem} in {url!r}"
    if not head and scheme in ("udp", "tcp"):
        return None  # the deprecated forms' "every interface"
    if head.startswith("[") or ":" in head:
        return f"MAVSDK takes no IPv6 address, got {url!r}"
    problem = host_problem(head)
    if problem:
        return f"{problem} in {url!r}"
    if scheme in ("udpin", "tcpin"):
        try:
            ipaddress.IPv4Address(head)
        except ValueError:
            return f"{scheme}:// listens on a local IPv4 address (0.0.0.0: every interface), not a name, got {url!r}"
    if scheme in ("udpout", "tcpout") and head == "0.0.0.0":
        return f"{scheme}:// needs the address to send to (0.0.0.0 is for listening), got {url!r}"
    return None


# pymavlink-style link URLs: what the project's ArduPlane emulator serves, what the sensor feed opens.
EMULATOR_URL_SCHEMES = ("udpout", "udpin", "udp", "tcpin")
FEED_URL_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")


def pymavlink_url_problem(url: str, schemes: tuple[str, ...], serial_ok: bool = False) -> str | None:
    """None for a pymavlink-style URL ``SCHEME:HOST:PORT`` (port 1-65535; no host: every
    interface) of one of ``schemes``, or, with ``serial_ok``, a serial device path
    (``/dev/ttyUSB0[,BAUD]``); else one line saying what is wrong.  A bare word is no URL:
    pymavlink takes it for a serial device and retries opening it for ever."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme.lower() in schemes:
        host, sep, port = rest.rpartition(":")
        if not sep:
            return f"bad MAVLink URL {url!r}: expected {scheme}:HOST:PORT"
        problem = port_problem(port) or (host_problem(host) if host else None)
        return f"bad MAVLink URL {url!r}: {problem}" if problem else None
    if serial_ok and url.startswith("/"):
        baud = url.partition(",")[2]
        if baud and not (baud.isascii() and baud.isdigit() and int(baud) > 0):
            return f"bad MAVLink URL {url!r}: the baud rate must be an integer > 0"
        return None
    forms = ", ".join(f"{s}:HOST:PORT" for s in schemes) + (" or a serial device (/dev/ttyUSB0[,BAUD])" if serial_ok else "")
    return f"bad MAVLink URL {url!r}: expected {forms}"


def _unknown(src, prefix: str, data: dict, known) -> None:
    bad = sorted(set(data) - set(known))
    if bad:
        raise ConfigError(src, f"{prefix}{bad[0]}", "unknown key")


def parse_config(raw: dict, source: str = "<config>", base_dir: Path | None = None) -> DaemonConfig:
    """A parsed TOML mapping -> DaemonConfig (relative paths resolve against ``base_dir``)."""
    from autonomy.scenario import resolve_scenario_path

    src = source
    _unknown(src, "", raw, _TOP)
    base = base_dir or Path.cwd()
    if "vehicle_id" not in raw:
        raise ConfigError(src, "vehicle_id", "missing")
    vid = _str(src, "vehicle_id", raw["vehicle_id"])
    problem = vehicle_id_problem(vid)
    if problem:
        raise ConfigError(src, "vehicle_id", problem)
    if "scenario" not in raw:
        raise ConfigError(src, "scenario", "missing (a scenario TOML path or a built-in name)")
    sc = _str(src, "scenario", raw["scenario"])
    p = Path(sc)
    if not p.is_absolute() and (base / p).exists():
        p = base / p
    scenario = resolve_scenario_path(str(p)) if p.exists() else resolve_scenario_path(sc)
    if not Path(scenario).exists():
        raise ConfigError(src, "scenario", f"no such file or built-in scenario: {sc!r}")
    if "state_dir" not in raw:
        raise ConfigError(src, "state_dir", "missing")
    sd = Path(_str(src, "state_dir", raw["state_dir"]))
    state_dir = sd if sd.is_absolute() else base / sd

    ap_raw = _table(src, raw, "autopilot")
    _unknown(src, "autopilot.", ap_raw, AutopilotConfig.__dataclass_fields__)
    ap = AutopilotConfig()
    kw: dict[str, Any] = {}
    if "url" in ap_raw:
        url = _str(src, "autopilot.url", ap_raw["url"])
        problem = mavsdk_url_problem(url)
        if problem:
            raise ConfigError(src, "autopilot.url", problem)
        kw["url"] = url
    for k, hi in (("timeout_s", TIMEOUT_MAX_S), ("heartbeat_timeout_s", TIMEOUT_MAX_S),
                  ("reconnect_after_s", RECONNECT_MAX_S)):
        if k in ap_raw:
            kw[k] = _num(src, f"autopilot.{k}", ap_raw[k], hi=hi)
    if "upload_attempts" in ap_raw:
        v = ap_raw["upload_attempts"]
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= UPLOAD_ATTEMPTS_MAX:
            raise ConfigError(src, "autopilot.upload_attempts",
                              f"expected an integer in [1, {UPLOAD_ATTEMPTS_MAX}], got {v!r}")
        kw["upload_attempts"] = v
    if "set_wp_radius" in ap_raw:
        kw["set_wp_radius"] = _bool(src, "autopilot.set_wp_radius", ap_raw["set_wp_radius"])
    if "mission_audit_s" in ap_raw:
        v = _num(src, "autopilot.mission_audit_s", ap_raw["mission_audit_s"], strict=False, hi=MISSION_AUDIT_S[1])
        if 0 < v < MISSION_AUDIT_S[0]:
            raise ConfigError(src, "autopilot.mission_audit_s",
                              f"must be 0 (off) or >= {MISSION_AUDIT_S[0]:g} (a read-back of the mission each time), got {v!r}")
        kw["mission_audit_s"] = v
    ap = AutopilotConfig(**kw)

    fs_raw = _table(src, raw, "failsafe")
    _unknown(src, "failsafe.", fs_raw, FailsafeConfig.__dataclass_fields__)
    fkw: dict[str, Any] = {}
    for k in ("feed_loss", "daemon_loss"):
        if k in fs_raw:
            v = fs_raw[k]
            if v not in FAILSAFES:
                raise ConfigError(src, f"failsafe.{k}", f"must be one of {', '.join(FAILSAFES)}, got {v!r}")
            fkw[k] = v
    if "feed_timeout_s" in fs_raw:
        fkw["feed_timeout_s"] = _num(src, "failsafe.feed_timeout_s", fs_raw["feed_timeout_s"], hi=TIMEOUT_MAX_S)
    fs = FailsafeConfig(**fkw)

    z_raw = dict(_table(src, raw, "zenoh"))
    for k in ("tls_root_ca", "tls_cert", "tls_key"):
        if isinstance(z_raw.get(k), str) and not Path(z_raw[k]).is_absolute():
            z_raw[k] = str(base / z_raw[k])
    try:
        zenoh = ZenohSettings.from_mapping(z_raw)
        check_files(zenoh)  # whatever the endpoints: a file named and missing is a mistake now, not in flight
    except (ZenohSettingsError, TypeError) as e:
        msg = str(e)
        key, _, problem = msg.partition(": ")
        raise ConfigError(src, key if problem else "zenoh", problem or msg) from None
    if zenoh.multicast_scouting:
        pass  # allowed, but the shipped configs keep it off

    planner = _table(src, raw, "planner")
    overrides = {f"planner.{k}": v for k, v in planner.items()}

    return DaemonConfig(
        source=src, vehicle_id=vid, scenario=Path(scenario), state_dir=state_dir,
        auto_start=_bool(src, "auto_start", raw.get("auto_start", False)), autopilot=ap, zenoh=zenoh, failsafe=fs,
        planner_overrides=overrides,
        loop_hz=_num(src, "loop_hz", raw.get("loop_hz", 10.0), LOOP_HZ[0], strict=False, hi=LOOP_HZ[1]),
        status_hz=_num(src, "status_hz", raw.get("status_hz", 1.0), STATUS_HZ[0], strict=False, hi=STATUS_HZ[1]),
        clock_scale=_num(src, "clock_scale", raw.get("clock_scale", 1.0), hi=CLOCK_SCALE_MAX),
        trust_turn_radius=_bool(src, "trust_turn_radius", raw.get("trust_turn_radius", False)),
    )


def check_state_dir(path: str | Path, source: str = "<config>") -> None:
    """At daemon start, before connecting: ``state_dir`` created if missing, and proved writable
    by creating and removing a file in it (not os.access: a read-only mount, an ACL or another
    owner's directory answer it wrongly for root or not at all).  Else ConfigError, one line
    ``FILE: state_dir: PATH is not a writable directory (why)``: a daemon that cannot save its
    progress would lose the re-attach after a restart, and would only log it in flight."""
    p = Path(path)

    def refuse(why: str):
        return ConfigError(source, "state_dir", f"{p} is not a writable directory ({why})")

    try:
        if p.exists() and not p.is_dir():
            raise refuse("it is a file" if p.is_file() else "it exists and is not a directory")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except FileExistsError:  # a component of the path is a file
            raise refuse("a component of the path is not a directory") from None
        except OSError as e:
            raise refuse(f"cannot create it: {e.strerror or e}") from None
        try:
            fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=p)
        except OSError as e:
            raise refuse(f"cannot create a file in it: {e.strerror or e}") from None
        try:
            os.write(fd, b"x")
        except OSError as e:
            raise refuse(f"cannot write a file in it: {e.strerror or e}") from None
        finally:
            os.close(fd)
            try:
                os.unlink(probe)
            except OSError as e:
                raise refuse(f"cannot remove a file from it: {e.strerror or e}") from None
    except ConfigError:
        raise
    except OSError as e:  # stat of a path we may not look into
        raise refuse(e.strerror or str(e)) from None


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate a daemon config file; ConfigError (one line) on any problem."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(str(path), "(file)", f"cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), "(toml)", str(e)) from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "(file)", "not UTF-8 text") from None
    cfg = parse_config(raw, str(path), p.resolve().parent)
    # Planner overrides are checked against the scenario now, not at take-off.
    from autonomy.scenario import ScenarioError

    try:
        cfg.load_scenario()
    except ScenarioError as e:
        key = e.key if e.key.startswith("planner") else "scenario"
        raise ConfigError(str(path), key, str(e)) from None
    return cfg
