"""Zenoh session settings: our frozen settings -> a ``zenoh.Config`` (Zenoh 1.x).

Only what the daemon and the simulated sensor need is exposed; everything
else keeps Zenoh's defaults, with two deliberate exceptions that keep traffic
where it was asked to go:

* multicast scouting is OFF unless asked for (it would announce the session
  on every interface and auto-connect to whatever answers);
* the listen endpoints are always written, so an empty ``listen`` means
  "listen nowhere" -- Zenoh's peer default is ``tcp/[::]:0``, every
  interface.

The keys written (Zenoh 1.x configuration, see its DEFAULT_CONFIG.json5):
``mode``, ``connect/endpoints``, ``listen/endpoints``, ``connect/retry``,
``scouting/multicast/enabled``, ``transport/auth/usrpwd/{user,password}``
and ``transport/link/tls/{root_ca_certificate, connect_certificate,
connect_private_key, listen_certificate, listen_private_key, enable_mtls}``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

MODES = ("peer", "client")
# The link protocols of the eclipse-zenoh wheel we use (1.x); its vsock, unixpipe and serial
# links are not built in ("Unicast not supported").  tls and quic listen with tls_cert/tls_key.
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_TLS_PROTOCOLS = ("tls", "quic")
RETRY_PERIOD_MAX_MS = 3_600_000  # one hour: the longest back-off between reconnection attempts


class ZenohSettingsError(ValueError):
    """Settings that cannot make a valid Zenoh configuration (one line: key and problem)."""


@dataclass(frozen=True)
class ZenohSettings:
    """How to open a Zenoh session.

    ``connect`` / ``listen`` are Zenoh endpoints (``tcp/127.0.0.1:7447``).
    ``username`` and ``password`` go together (user/password authentication);
    so do ``tls_cert`` and ``tls_key`` (a certificate presented on both
    connect and listen links, which also turns on mutual TLS); ``tls_root_ca``
    alone verifies the other side.  ``retry_period_max_ms`` bounds the
    back-off between reconnection attempts to the ``connect`` endpoints
    (Zenoh retries them forever in peer mode).
    """

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    username: str | None = None
    password: str | None = None
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    retry_period_init_ms: int = 200
    retry_period_max_ms: int = 2000

    def __post_init__(self) -> None:
        # Every field's type first: a string "no" for a boolean, a number for a user name or a
        # float for milliseconds would otherwise reach Zenoh (or ``bool()``) and mean something else.
        if not isinstance(self.mode, str) or self.mode not in MODES:
            raise ZenohSettingsError(f"zenoh.mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        for key in ("connect", "listen"):
            v = getattr(self, key)
            if isinstance(v, (str, bytes)) or not isinstance(v, Iterable):
                raise ZenohSettingsError(f"zenoh.{key}: expected a list of endpoints, got {v!r}")
            # Accept lists from config parsers, store tuples (hashable, immutable).
            object.__setattr__(self, key, tuple(v))
            for ep in getattr(self, key):
                _check_endpoint(key, ep)
        if not isinstance(self.multicast_scouting, bool):
            raise ZenohSettingsError(f"zenoh.multicast_scouting: expected true or false, got {self.multicast_scouting!r}")
        for key in ("username", "password", "tls_root_ca", "tls_cert", "tls_key"):
            v = getattr(self, key)
            if v is not None and (not isinstance(v, str) or not v):
                raise ZenohSettingsError(f"zenoh.{key}: expected a non-empty string, got {v!r}")
        for key in ("retry_period_init_ms", "retry_period_max_ms"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or not (1 <= v <= RETRY_PERIOD_MAX_MS):
                raise ZenohSettingsError(
                    f"zenoh.{key}: expected an integer number of milliseconds in [1, {RETRY_PERIOD_MAX_MS}], got {v!r}")
        if self.retry_period_init_ms > self.retry_period_max_ms:
            raise ZenohSettingsError(f"zenoh.retry_period_init_ms: must be <= retry_period_max_ms "
                                     f"({self.retry_period_max_ms}), got {self.retry_period_init_ms}")
        if self.mode == "client" and not self.connect:
            raise ZenohSettingsError("zenoh.connect: client mode needs at least one endpoint to connect to")
        if self.mode == "client" and self.listen:
            raise ZenohSettingsError("zenoh.listen: a client does not listen; use mode = 'peer'")
        if (self.username is None) != (self.password is None):
            raise ZenohSettingsError("zenoh.username/password: give both or neither")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ZenohSettingsError("zenoh.tls_cert/tls_key: give both or neither")
        for ep in self.listen:
            if ep.split("/", 1)[0] in _TLS_PROTOCOLS and self.tls_cert is None:
                raise ZenohSettingsError(f"zenoh.listen: {ep!r} needs tls_cert and tls_key (the certificate it presents)")

    @staticmethod
    def connecting_to(*endpoints: str, **kw: Any) -> "ZenohSettings":
        """A peer that connects to ``endpoints`` and listens nowhere (the sensor side)."""
        return ZenohSettings(mode=kw.pop("mode", "peer"), connect=tuple(endpoints), **kw)

    @staticmethod
    def listening_on(*endpoints: str, **kw: Any) -> "ZenohSettings":
        """A peer that listens on ``endpoints`` (the daemon side of a loopback pair)."""
        return ZenohSettings(mode="peer", listen=tuple(endpoints), **kw)

    @staticmethod
    def from_mapping(data: Mapping[str, Any]) -> "ZenohSettings":
        """From a parsed TOML table with the field names above; unknown keys are an error."""
        known = {f.name for f in fields(ZenohSettings)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ZenohSettingsError(f"zenoh.{unknown[0]}: unknown key")
        return ZenohSettings(**dict(data))


def _check_endpoint(key: str, ep: Any) -> None:
    problem = endpoint_problem(ep)
    if problem:
        raise ZenohSettingsError(f"zenoh.{key}: {problem}")


_LABEL = re.compile(r"(?!-)[A-Za-z0-9_-]{1,63}(?<!-)")


def host_problem(host: str) -> str | None:
    """None for an IPv4 address, a bracketed IPv6 address or a DNS name; else what is wrong."""
    if not host:
        return "no host"
    if host.startswith("["):
        if not host.endswith("]"):
            return f"unclosed '[' in host {host!r}"
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{host!r} is not an IPv6 address"
        return None
    if ":" in host:
        return f"host {host!r}: an IPv6 address goes in brackets, [addr]:port"
    name = host[:-1] if host.endswith(".") else host
    labels = name.split(".")
    if len(name) > 253 or not all(_LABEL.fullmatch(lb) for lb in labels):
        return f"{host!r} is not a host name or IP address"
    if all(lb.isdigit() for lb in labels):
        try:
            ipaddress.IPv4Address(name)
        except ValueError:
            return f"{host!r} is not an IPv4 address"
    return None


def port_problem(port: str) -> str | None:
    """None for a decimal port number in 1-65535; else what is wrong."""
    if not port:
        return "no port (host:port)"
    if not (port.isascii() and port.isdigit()) or not (1 <= int(port) <= 65535):
        return f"port must be an integer in 1-65535, got {port!r}"
    return None


def endpoint_problem(ep: Any) -> str | None:
    """None for a Zenoh endpoint this build can open (``proto/host:port[?metadata][#config]``,
    ``unixsock-stream/PATH``); else one line saying what is wrong with it."""
    if not isinstance(ep, str) or "/" not in ep:
        return f"endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}"
    if not ep.isprintable() or any(c.isspace() for c in ep):
        return f"endpoint {ep!r} contains spaces or control characters"
    proto, address = ep.split("/", 1)
    if proto not in _PROTOCOLS:
        return f"unknown protocol {proto!r} in {ep!r} (one of {', '.join(_PROTOCOLS)})"
    address = address.split("#", 1)[0].split("?", 1)[0]
    if proto == "unixsock-stream":
        return None if address else f"no socket path in {ep!r}"
    host, sep, port = address.rpartition(":")
    if not sep:
        return f"no port in {ep!r} (expected {proto}/host:port)"
    problem = host_problem(host) or port_problem(port)
    return f"{problem} in {ep!r}" if problem else None


def vehicle_id_problem(vehicle_id: Any) -> str | None:
    """None for a vehicle id that is one chunk of the keys ``uav/<id>/...``; else one line.  One
    rule for the daemon's config, the sensor feed and the status view (the feed took spaces the
    config refuses: a feed or a view with one could reach no daemon)."""
    if not isinstance(vehicle_id, str) or not vehicle_id or any(c in vehicle_id for c in "/*$?# ") \
            or not vehicle_id.isprintable():
        return f"vehicle id {vehicle_id!r} is not a valid Zenoh key chunk (no / * $ ? # or spaces)"
    return None


def check_files(settings: ZenohSettings) -> None:
    """Each TLS file named exists and can be read (whatever the endpoints): ZenohSettingsError."""
    for key in ("tls_root_ca", "tls_cert", "tls_key"):
        path = getattr(settings, key)
        if path is None:
            continue
        if not os.path.exists(path):
            raise ZenohSettingsError(f"zenoh.{key}: {path}: no such file")
        if not os.path.isfile(path):
            raise ZenohSettingsError(f"zenoh.{key}: {path}: not a regular file")
        try:
            with open(path, "rb") as f:
                f.read(1)
        except OSError as e:
            raise ZenohSettingsError(f"zenoh.{key}: {path}: cannot read: {e.strerror or e}") from None


def config_items(settings: ZenohSettings) -> dict[str, Any]:
    """The (key, JSON value) pairs written into the Zenoh config, for logs and tests."""
    items: dict[str, Any] = {
        "mode": settings.mode,
        "connect/endpoints": list(settings.connect),
        "scouting/multicast/enabled": bool(settings.multicast_scouting),
        "connect/retry": {
            "period_init_ms": int(settings.retry_period_init_ms),
            "period_max_ms": int(settings.retry_period_max_ms),
            "period_increase_factor": 2,
        },
    }
    if settings.mode == "peer":
        # Always written: the peer default listens on every interface.
        items["listen/endpoints"] = list(settings.listen)
    if settings.username is not None:
        items["transport/auth/usrpwd/user"] = settings.username
        items["transport/auth/usrpwd/password"] = settings.password
    if settings.tls_root_ca is not None:
        items["transport/link/tls/root_ca_certificate"] = settings.tls_root_ca
    if settings.tls_cert is not None:
        for side in ("connect", "listen"):
            items[f"transport/link/tls/{side}_certificate"] = settings.tls_cert
            items[f"transport/link/tls/{side}_private_key"] = settings.tls_key
        items["transport/link/tls/enable_mtls"] = True
    return items


def to_zenoh_config(settings: ZenohSettings):
    """A ``zenoh.Config`` for these settings (imports zenoh lazily)."""
    import zenoh

    config = zenoh.Config()
    for key, value in config_items(settings).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as e:  # zenoh.ZError is not a subclass of anything more specific
            raise ZenohSettingsError(f"zenoh: cannot set {key} = {value!r}: {e}") from e
    return config


_RUST_AT = r"\s+at\s+/\S+\.rs:\d+(?::\d+)?\.?"
_RUST_SOURCE_AT = re.compile(_RUST_AT)
# "[cause at /...rs:61.]", the cause itself free to hold bracketed text such as an IPv6 address.
_LOCATED_CAUSE = re.compile(r"\[((?:[^\[\]]|\[[^\[\]]*\])*?)" + _RUST_AT + r"\]")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error as one short line: without the Rust source locations (``at /root/.cargo/...rs:95.``)
    and the brackets Zenoh puts round each located cause (an endpoint's own, ``tcp/[::1]:7447``, stay)."""
    text = str(exc).replace("\n", " ")
    while True:
        unwrapped = _LOCATED_CAUSE.sub(r"\1", text)
        if unwrapped == text:
            break
        text = unwrapped
    text = _RUST_SOURCE_AT.sub("", text).strip()
    return re.sub(r"\s{2,}", " ", text).rstrip(".") or type(exc).__name__
