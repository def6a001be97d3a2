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

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

MODES = ("peer", "client")
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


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
        # Accept lists from config parsers, store tuples (hashable, immutable).
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        if self.mode not in MODES:
            raise ZenohSettingsError(f"zenoh.mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        for key in ("connect", "listen"):
            for ep in getattr(self, key):
                _check_endpoint(key, ep)
        if self.mode == "client" and not self.connect:
            raise ZenohSettingsError("zenoh.connect: client mode needs at least one endpoint to connect to")
        if self.mode == "client" and self.listen:
            raise ZenohSettingsError("zenoh.listen: a client does not listen; use mode = 'peer'")
        if (self.username is None) != (self.password is None):
            raise ZenohSettingsError("zenoh.username/password: give both or neither")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ZenohSettingsError("zenoh.tls_cert/tls_key: give both or neither")
        if not (0 < self.retry_period_init_ms <= self.retry_period_max_ms):
            raise ZenohSettingsError("zenoh.retry_period_*_ms: need 0 < init <= max")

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
        kw = dict(data)
        for key in ("connect", "listen"):
            if key in kw:
                v = kw[key]
                if isinstance(v, str) or not isinstance(v, Iterable):
                    raise ZenohSettingsError(f"zenoh.{key}: expected a list of endpoints")
                kw[key] = tuple(v)
        return ZenohSettings(**kw)


def _check_endpoint(key: str, ep: Any) -> None:
    if not isinstance(ep, str) or "/" not in ep:
        raise ZenohSettingsError(f"zenoh.{key}: endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}")
    proto = ep.split("/", 1)[0]
    if proto not in _PROTOCOLS:
        raise ZenohSettingsError(f"zenoh.{key}: unknown protocol {proto!r} in {ep!r}")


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
