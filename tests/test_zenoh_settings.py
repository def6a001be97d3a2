"""sensors.zenoh_config.ZenohSettings: every field's type and every endpoint checked when the
settings are made (at config load), one line naming the key -- nothing left for Zenoh to refuse
at run time, and nothing a string could turn on (``bool("no")`` is True)."""

from __future__ import annotations

import ipaddress
import re

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sensors.zenoh_config import ZenohSettings, ZenohSettingsError, config_items, endpoint_problem

TCP = ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize("value", ["no", "false", "off", "", 0, 1, None, [False]])
def test_multicast_scouting_must_be_a_boolean(value):
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.multicast_scouting: expected true or false"):
        ZenohSettings(connect=TCP, multicast_scouting=value)


def test_multicast_scouting_booleans_pass_through():
    assert config_items(ZenohSettings(connect=TCP))["scouting/multicast/enabled"] is False
    assert config_items(ZenohSettings(connect=TCP, multicast_scouting=False))["scouting/multicast/enabled"] is False
    assert config_items(ZenohSettings(connect=TCP, multicast_scouting=True))["scouting/multicast/enabled"] is True


@pytest.mark.parametrize("kw, key", [
    ({"username": 3, "password": 4}, "zenoh.username"),
    ({"username": "u", "password": 4}, "zenoh.password"),
    ({"username": "", "password": "p"}, "zenoh.username"),
    ({"tls_root_ca": 5}, "zenoh.tls_root_ca"),
    ({"tls_cert": ["c.pem"], "tls_key": "k.pem"}, "zenoh.tls_cert"),
    ({"tls_cert": "c.pem", "tls_key": ""}, "zenoh.tls_key"),
    ({"retry_period_init_ms": "x"}, "zenoh.retry_period_init_ms"),
    ({"retry_period_init_ms": 1.5}, "zenoh.retry_period_init_ms"),
    ({"retry_period_init_ms": 200.0}, "zenoh.retry_period_init_ms"),
    ({"retry_period_init_ms": True}, "zenoh.retry_period_init_ms"),
    ({"retry_period_init_ms": 0}, "zenoh.retry_period_init_ms"),
    ({"retry_period_max_ms": "2000"}, "zenoh.retry_period_max_ms"),
    ({"retry_period_max_ms": 10**18}, "zenoh.retry_period_max_ms"),
    ({"retry_period_init_ms": 3000, "retry_period_max_ms": 2000}, "zenoh.retry_period_init_ms"),
    ({"mode": 1}, "zenoh.mode"),
    ({"mode": ["peer"]}, "zenoh.mode"),
    ({"connect": 5}, "zenoh.connect"),
    ({"listen": "tcp/127.0.0.1:7447"}, "zenoh.listen"),
    ({"connect": [7447]}, "zenoh.connect"),
])
def test_wrong_types_name_the_key(kw, key):
    kw = {"connect": TCP, **kw}
    with pytest.raises(ZenohSettingsError) as e:
        ZenohSettings(**kw)
    msg = str(e.value)
    assert msg.startswith(key + ": ") and "\n" not in msg


def test_from_mapping_checks_types_too():
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.multicast_scouting: "):
        ZenohSettings.from_mapping({"connect": list(TCP), "multicast_scouting": "no"})
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.retry_period_init_ms: "):
        ZenohSettings.from_mapping({"connect": list(TCP), "retry_period_init_ms": "x"})


GOOD_ENDPOINTS = [
    "tcp/127.0.0.1:7447", "tcp/192.168.144.10:65535", "tcp/0.0.0.0:1", "tcp/localhost:7447",
    "tcp/ground-station.local:7447", "tcp/[::1]:7447", "tcp/[::]:7447", "tcp/[fe80::1%eth0]:7447",
    "udp/127.0.0.1:7447", "ws/127.0.0.1:7447", "tls/localhost:7447", "quic/127.0.0.1:7447",
    "tcp/127.0.0.1:7447?iface=lo", "tcp/127.0.0.1:7447#so_sndbuf=65000", "unixsock-stream//tmp/zenoh.sock",
]


@pytest.mark.parametrize("ep", GOOD_ENDPOINTS)
def test_good_endpoints_pass(ep):
    assert ZenohSettings(connect=(ep,)).connect == (ep,)
    assert ZenohSettings(listen=(ep,), tls_cert="c.pem", tls_key="k.pem").listen == (ep,)


BAD_ENDPOINTS = [
    "tcp/127.0.0.1:99999", "tcp/127.0.0.1:65536", "tcp/127.0.0.1:0", "tcp/127.0.0.1:-1", "tcp/127.0.0.1:abc",
    "tcp/127.0.0.1:", "tcp/127.0.0.1", "tcp/:7447", "tcp/", "tcp/not a host:7447", "tcp/::1:7447",
    "tcp/[::1:7447", "tcp/[zz::q]:7447", "tcp/999.1.1.1:7447", "tcp/-bad-:7447", "tcp/a..b:7447",
    "tcp/127.0.0.1:7447 ", "tcp/127.0.0.1:7_447", "tcp/127.0.0.1:٧٤٤٧", "http/127.0.0.1:7447",
    "vsock/-1:1234", "serial//dev/ttyS0", "unixsock-stream/", "127.0.0.1:7447",
]


@pytest.mark.parametrize("ep", BAD_ENDPOINTS)
@pytest.mark.parametrize("key", ["connect", "listen"])
def test_bad_endpoints_are_refused_naming_the_key(ep, key):
    with pytest.raises(ZenohSettingsError) as e:
        ZenohSettings(**{key: (ep,)})
    msg = str(e.value)
    assert msg.startswith(f"zenoh.{key}: ") and "\n" not in msg


def test_tls_listen_needs_a_certificate():
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.listen: .*tls_cert"):
        ZenohSettings(listen=("tls/127.0.0.1:7448",))
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.listen: .*tls_cert"):
        ZenohSettings(listen=("quic/127.0.0.1:7448",), tls_root_ca="ca.pem")
    ZenohSettings(connect=("tls/127.0.0.1:7448",), tls_root_ca="ca.pem")  # a client side verifies only


_hosts = st.one_of(
    st.ip_addresses(v=4).map(str),
    st.ip_addresses(v=6).map(lambda a: f"[{a}]"),
    # A DNS name is at most 253 characters (RFC 1035); longer ones are refused, and tested so.
    st.from_regex(r"\A[a-z][a-z0-9]{0,10}(\.[a-z][a-z0-9-]{0,10}[a-z0-9])*\Z").filter(lambda h: len(h) <= 253),
)


@settings(max_examples=300, deadline=None)
@given(proto=st.sampled_from(["tcp", "udp", "tls", "quic", "ws"]), host=_hosts, port=st.integers(1, 65535))
def test_every_host_port_endpoint_passes(proto, host, port):
    ep = f"{proto}/{host}:{port}"
    assert ZenohSettings(connect=(ep,)).connect == (ep,)


@settings(max_examples=300, deadline=None)
@given(host=_hosts, port=st.one_of(st.integers(max_value=0), st.integers(min_value=65536)))
def test_every_port_out_of_range_is_refused(host, port):
    with pytest.raises(ZenohSettingsError, match=r"^zenoh\.connect: .*port"):
        ZenohSettings(connect=(f"tcp/{host}:{port}",))


def _well_formed(ep: str) -> bool:
    """An oracle written apart from sensors.zenoh_config: ``proto/host:port[?meta][#conf]`` with a
    known protocol, a port 1-65535 in digits, and an IPv4 address, a bracketed IPv6 address or an
    RFC 1123 host name of at most 253 characters (underscores allowed), or ``unixsock-stream/PATH``."""
    if ep.startswith("unixsock-stream/"):
        path = ep[len("unixsock-stream/"):].split("#", 1)[0].split("?", 1)[0]
        return path != "" and ep.isprintable() and not any(c.isspace() for c in ep)
    m = re.fullmatch(r"(tcp|udp|tls|quic|ws)/([^?#\s]+):([0-9]+)([?#]\S*)?", ep)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        return False
    host = m.group(2)
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
            return True
        except ValueError:
            return False
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        pass
    name = host[:-1] if host.endswith(".") else host
    label = r"[A-Za-z0-9_]([A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?"  # RFC 1123, and "_" as resolvers take it
    return (len(name) <= 253 and re.fullmatch(rf"{label}(\.{label})*", name) is not None
            and not all(part.isdigit() for part in name.split(".")))


@settings(max_examples=500, deadline=None)
@given(ep=st.one_of(st.text(max_size=40), st.builds(lambda p, t: f"{p}/{t}", st.sampled_from(["tcp", "udp", "ws"]),
                                                     st.text(max_size=30)),
                    # well-formed ones too, some with metadata, so that the accepted branch is judged
                    st.builds(lambda p, h, n, tail: f"{p}/{h}:{n}{tail}", st.sampled_from(["tcp", "udp", "ws"]),
                              _hosts, st.integers(1, 65535), st.sampled_from(["", "?iface=lo", "#rel=1"]))))
@example(ep="tcp/127.0.0.1:7447")
@example(ep="udp/[::1]:7447?iface=lo")
@example(ep="tcp/127.0.0.1:0")
def test_any_text_is_accepted_or_refused_in_one_line(ep):
    """Arbitrary text: accepted exactly when the oracle calls it well-formed, else refused with
    ZenohSettingsError in one line (never another exception)."""
    try:
        ZenohSettings(connect=(ep,))
        accepted, why = True, ""
    except ZenohSettingsError as e:
        accepted, why = False, str(e)
        assert why.startswith("zenoh.connect: "), why
        assert "\n" not in why, why
    assert accepted == _well_formed(ep), (ep, why)


def test_a_host_name_longer_than_253_characters_is_refused():
    name_253 = ".".join(["a" * 63] * 3 + ["b" * 61])
    assert len(name_253) == 253
    assert endpoint_problem(f"tcp/{name_253}:7447") is None
    assert "is not a host name" in endpoint_problem(f"tcp/{name_253}c:7447")
