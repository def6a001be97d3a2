"""daemon.config: the shipped configs parse; bad configs give one-line errors naming the key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.config import ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_configs_parse():
    raw = tomllib.loads((ROOT / "config" / "default.toml").read_text())
    raw["scenario"] = "dtu-paper"  # the shipped file points at /etc/uav-survey/area.toml
    cfg = parse_config(raw, "default.toml", ROOT / "config")
    assert cfg.vehicle_id == "uav1" and not cfg.auto_start
    assert cfg.failsafe.feed_loss == "loiter" and cfg.autopilot.url.startswith("serial://")
    assert not cfg.zenoh.multicast_scouting
    assert cfg.autopilot.mission_audit_s == 10.0
    sitl = load_config(ROOT / "config" / "sitl.toml")
    assert sitl.auto_start and sitl.autopilot.url == "udpin://127.0.0.1:14550"
    assert sitl.load_scenario().name == "dtu-paper"


def _write(tmp_path, text):
    p = tmp_path / "d.toml"
    p.write_text('vehicle_id = "uav1"\nscenario = "dtu-paper"\nstate_dir = "st"\n' + text)
    return p


@pytest.mark.parametrize("text, key", [
    ("bogus = 1\n", "bogus"),
    ("auto_start = 1\n", "auto_start"),
    ("[autopilot]\nurl = 'http://x'\n", "autopilot.url"),
    ("[autopilot]\ntimeout_s = -1\n", "autopilot.timeout_s"),
    ("[autopilot]\nupload_attempts = 0\n", "autopilot.upload_attempts"),
    ("[autopilot]\nmission_audit_s = -1\n", "autopilot.mission_audit_s"),
    ("[autopilot]\nmission_audit_s = 'often'\n", "autopilot.mission_audit_s"),
    ("[failsafe]\nfeed_loss = 'panic'\n", "failsafe.feed_loss"),
    ("[failsafe]\nwhat = 1\n", "failsafe.what"),
    ("[zenoh]\nmode = 'router'\n", "zenoh.mode"),
    ("[zenoh]\nconnect = 'tcp/127.0.0.1:1'\n", "zenoh.connect"),
    ("[planner]\nno_such_key = 3\n", "planner.no_such_key"),
    ("loop_hz = nan\n", "loop_hz"),
    # Every rate, period and timeout bounded (loop_hz = 1e300 spun the daemon deaf to SIGTERM).
    ("loop_hz = 1e300\n", "loop_hz"), ("loop_hz = 1e4\n", "loop_hz"), ("loop_hz = 100.5\n", "loop_hz"),
    ("loop_hz = 1e-300\n", "loop_hz"), ("loop_hz = 0\n", "loop_hz"),
    ("status_hz = 1e300\n", "status_hz"), ("status_hz = 51\n", "status_hz"), ("status_hz = 1e-9\n", "status_hz"),
    ("clock_scale = 1e300\n", "clock_scale"),
    ("[autopilot]\ntimeout_s = 1e300\n", "autopilot.timeout_s"),
    ("[autopilot]\nheartbeat_timeout_s = 1e300\n", "autopilot.heartbeat_timeout_s"),
    ("[autopilot]\nreconnect_after_s = 1e300\n", "autopilot.reconnect_after_s"),
    ("[autopilot]\nmission_audit_s = 1e300\n", "autopilot.mission_audit_s"),
    ("[autopilot]\nmission_audit_s = 0.001\n", "autopilot.mission_audit_s"),
    ("[autopilot]\nupload_attempts = 1000000\n", "autopilot.upload_attempts"),
    ("[failsafe]\nfeed_timeout_s = 1e300\n", "failsafe.feed_timeout_s"),
])
def test_bad_configs_name_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, text))
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "d.toml") in msg and key in msg
    assert e.value.key == key


def test_missing_and_relative(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('scenario = "dtu-paper"\nstate_dir = "x"\n')
    with pytest.raises(ConfigError, match="vehicle_id: missing"):
        load_config(p)
    p.write_text('vehicle_id = "a/b"\nscenario = "dtu-paper"\nstate_dir = "x"\n')
    with pytest.raises(ConfigError, match="vehicle_id"):
        load_config(p)
    cfg = load_config(_write(tmp_path, "[planner]\nsafety_clearance_m = 12.0\n"))
    assert cfg.state_dir == tmp_path / "st"
    assert cfg.load_scenario().planner.safety_clearance_m == 12.0
    with pytest.raises(ConfigError, match="toml"):
        load_config(_write(tmp_path, "x = = 1\n"))


# -- zenoh ----------------------------------------------------------------------


@pytest.mark.parametrize("line", [
    'multicast_scouting = "no"', 'listen = ["tcp/127.0.0.1:99999"]', 'listen = ["tcp/127.0.0.1"]',
    'connect = ["tcp/127.0.0.1:0"]', 'connect = ["tcp/not a host:7447"]', 'username = 3\npassword = 4',
    'retry_period_init_ms = "x"', 'retry_period_init_ms = 1.5', 'listen = ["tls/127.0.0.1:7448"]',
])
def test_zenoh_mistakes_are_config_errors_naming_the_key(tmp_path, line):
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, f"[zenoh]\n{line}\n"))
    msg = str(e.value)
    assert "\n" not in msg and e.value.key.startswith("zenoh.") and e.value.key[6:] in line, msg


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"])
@pytest.mark.parametrize("key", ["tls_root_ca", "tls_cert", "tls_key"])
def test_zenoh_tls_files_must_exist_whatever_the_endpoints(tmp_path, endpoint, key):
    files = {k: tmp_path / f"{k}.pem" for k in ("tls_root_ca", "tls_cert", "tls_key")}
    for f in files.values():
        f.write_text("-----BEGIN CERTIFICATE-----\n")
    table = f'[zenoh]\nlisten = ["{endpoint}"]\n' + "".join(f'{k} = "{f.name}"\n' for k, f in files.items())
    cfg = load_config(_write(tmp_path, table))  # relative to the config's directory
    assert cfg.zenoh.tls_cert == str(files["tls_cert"])
    files[key].unlink()
    with pytest.raises(ConfigError, match=rf"zenoh\.{key}: .*no such file"):
        load_config(_write(tmp_path, table))
    files[key].mkdir()
    with pytest.raises(ConfigError, match=rf"zenoh\.{key}: .*not a regular file"):
        load_config(_write(tmp_path, table))


def test_zenoh_tls_file_must_be_readable(tmp_path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root reads any file")
    f = tmp_path / "ca.pem"
    f.write_text("x")
    f.chmod(0)
    with pytest.raises(ConfigError, match=r"zenoh\.tls_root_ca: .*cannot read"):
        load_config(_write(tmp_path, f'[zenoh]\ntls_root_ca = "{f}"\n'))


# -- autopilot.url -------------------------------------------------------------
# The forms MAVSDK 4.1 opens and those it refuses (CONNECTION_URL_INVALID, or SOCKET_ERROR for
# a udpin host name), as tried against its add_any_connection.

GOOD_URLS = [
    "udpin://0.0.0.0:14550", "udpin://127.0.0.1:14550", "udpin://0.0.0.0:65535", "udpout://192.168.144.10:14550",
    "udpout://gcs.local:14550", "tcpin://0.0.0.0:5760", "tcpout://127.0.0.1:5760", "tcpout://localhost:5760",
    "udp://:14540", "udp://127.0.0.1:14540", "tcp://:5760", "tcp://127.0.0.1:5760",
    "serial:///dev/ttyAMA0:921600", "serial:///dev/serial/by-id/usb-ArduPilot_fmuv3-if00:57600",
    "serial_flowcontrol:///dev/ttyS0:4000000",
]

BAD_URLS = [
    "udpin://0.0.0.0:99999", "udpin://0.0.0.0:65536", "udpin://0.0.0.0:0", "udpin://0.0.0.0:-5", "udpin://0.0.0.0:+5",
    "udpin://0.0.0.0:", "udpin://0.0.0.0", "udpin://:14550", "udpin://not a host:abc", "udpin://localhost:14550",
    "udpin://[::1]:14550", "udpin://0.0.0.0:14550/", "udpin://0.0.0.0:14550?x", "udpout://0.0.0.0:14550",
    "tcpout://0.0.0.0:5760", "udpout://999.1.1.1:14550", "udpout://-bad-:14550", "udpout://a..b:14550",
    "tcp://127.0.0.1", "tcp://", "serial://", "serial:///dev/ttyS0", "serial:///dev/ttyS0:0",
    "serial:///dev/ttyS0:-1", "serial:///dev/ttyS0:abc", "serial://dev/ttyS0:57600", "serial:///dev/ttyS0:57600:1",
    "udpin:0.0.0.0:14550", "http://127.0.0.1:14550", "udp:/localhost:99",
]


@pytest.mark.parametrize("url", GOOD_URLS)
def test_good_autopilot_urls_load(tmp_path, url):
    assert load_config(_write(tmp_path, f'[autopilot]\nurl = "{url}"\n')).autopilot.url == url


@pytest.mark.parametrize("url", BAD_URLS)
def test_bad_autopilot_urls_are_refused_at_load(tmp_path, url):
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, f'[autopilot]\nurl = "{url}"\n'))
    assert e.value.key == "autopilot.url" and "\n" not in str(e.value)


@settings(max_examples=300, deadline=None)
@given(scheme=st.sampled_from(["udpin", "tcpin", "udpout", "tcpout", "udp", "tcp"]),
       host=st.ip_addresses(v=4).map(str).filter(lambda h: h != "0.0.0.0"), port=st.integers(1, 65535))
def test_every_ipv4_url_passes(scheme, host, port):
    assert parse_config(_raw({"url": f"{scheme}://{host}:{port}"}), "t").autopilot.url == f"{scheme}://{host}:{port}"


@settings(max_examples=300, deadline=None)
@given(scheme=st.sampled_from(["udpin", "tcpin", "udpout", "tcpout", "udp", "tcp"]),
       port=st.one_of(st.integers(max_value=0), st.integers(min_value=65536)))
def test_every_port_out_of_range_is_refused(scheme, port):
    with pytest.raises(ConfigError, match=r"autopilot\.url: .*port"):
        parse_config(_raw({"url": f"{scheme}://127.0.0.1:{port}"}), "t")


@settings(max_examples=300, deadline=None)
@given(baud=st.integers(max_value=0))
def test_every_baud_rate_below_one_is_refused(baud):
    with pytest.raises(ConfigError, match=r"autopilot\.url: .*baud"):
        parse_config(_raw({"url": f"serial:///dev/ttyAMA0:{baud}"}), "t")


@settings(max_examples=500, deadline=None)
@given(url=st.one_of(st.text(max_size=40),
                     st.builds("{}://{}".format, st.sampled_from(["udpin", "udpout", "tcp", "serial"]), st.text(max_size=30))))
def test_any_url_text_loads_or_is_one_config_error(url):
    try:
        cfg = parse_config(_raw({"url": url}), "t")
    except ConfigError as e:
        assert e.key == "autopilot.url" and "\n" not in str(e)
        return
    assert cfg.autopilot.url == url and " " not in url  # only well-formed ones get here
    head, _, tail = url.rpartition(":")
    assert tail.isdigit() and int(tail) > 0


def _raw(autopilot: dict | None = None, **top) -> dict:
    return {"vehicle_id": "uav1", "scenario": "dtu-paper", "state_dir": "st", "autopilot": autopilot or {}, **top}


# -- rates, periods, timeouts --------------------------------------------------



@pytest.mark.parametrize("speedup", [0.01, 0.5, 1.0, 3.0, 10.0, 100.0])
def test_what_sitl_writes_stays_valid(tmp_path, speedup):
    """sitl/run.py writes loop_hz = min(50, 10 * speedup), status_hz = 4 and clock_scale = speedup."""
    cfg = load_config(_write(tmp_path, f"loop_hz = {min(50.0, 10.0 * speedup)}\nstatus_hz = 4.0\n"
                                       f"clock_scale = {speedup}\n[autopilot]\nmission_audit_s = 0\n"))
    assert cfg.loop_hz == min(50.0, 10.0 * speedup) and cfg.status_hz == 4.0 and cfg.autopilot.mission_audit_s == 0


@settings(max_examples=200, deadline=None)
@given(hz=st.floats(min_value=100.0, exclude_min=True, allow_infinity=False))
def test_no_loop_rate_above_100_hz(hz):
    with pytest.raises(ConfigError, match="loop_hz"):
        parse_config(_raw(loop_hz=hz), "t")


# -- state_dir (checked at daemon start, before connecting) ---------------------


def _run(tmp_path, capsys, state_dir) -> tuple[int, str]:
    from daemon.cli import main

    p = tmp_path / "run.toml"
    p.write_text(f'vehicle_id = "uav1"\nscenario = "dtu-paper"\nstate_dir = "{state_dir}"\n'
                 '[zenoh]\nlisten = ["tcp/127.0.0.1:1"]\n[autopilot]\nurl = "udpin://127.0.0.1:1"\n')
    status = main(["run", "--config", str(p)])
    return status, capsys.readouterr().err


@pytest.mark.parametrize("what", ["file", "under-a-file", "in-proc"])
def test_the_daemon_refuses_a_state_dir_it_cannot_use_in_one_line(tmp_path, capsys, what):
    (tmp_path / "afile").write_text("")
    state_dir = {"file": tmp_path / "afile", "under-a-file": tmp_path / "afile" / "st", "in-proc": "/proc/uav"}[what]
    status, err = _run(tmp_path, capsys, state_dir)
    assert status == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and "internal error" not in err, err
    assert f"run.toml: state_dir: {state_dir} is not a writable directory (" in err, err


def test_state_dir_is_created_and_proved_writable(tmp_path):
    from daemon.config import check_state_dir

    d = tmp_path / "a" / "b"
    check_state_dir(d, "c.toml")
    assert d.is_dir() and list(d.iterdir()) == []  # the probe file is gone
    check_state_dir(d, "c.toml")  # an existing, writable one is fine too
    (d / "progress.json").write_text("{}")
    check_state_dir(d, "c.toml")
    assert [f.name for f in d.iterdir()] == ["progress.json"]


def test_state_dir_where_no_file_can_be_made_is_refused_even_when_os_access_says_yes(tmp_path):
    """/sys: os.access(W_OK) is True for root, yet no file can be created in it."""
    import os

    from daemon.config import check_state_dir

    if not os.path.isdir("/sys"):
        pytest.skip("no /sys")
    with pytest.raises(ConfigError, match=r"^c\.toml: state_dir: /sys is not a writable directory \(cannot create a file"):
        check_state_dir("/sys", "c.toml")


def test_read_only_state_dir_of_an_unprivileged_daemon_is_refused(tmp_path):
    """The daemon run as a user that cannot write its state_dir (owned by root, 0755)."""
    import os
    import tempfile

    from daemon.config import check_state_dir

    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir(mode=0o555)
        with pytest.raises(ConfigError, match=r"state_dir: .* is not a writable directory \(cannot create a file"):
            check_state_dir(d, "c.toml")
        return
    d = Path(tempfile.mkdtemp(dir="/tmp", prefix="ro-state-"))
    try:
        d.chmod(0o755)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child, as nobody
            try:
                os.setgid(65534)
                os.setuid(65534)
                try:
                    check_state_dir(d, "c.toml")
                    msg = "accepted"
                except ConfigError as e:
                    msg = str(e)
                os.write(w, msg.encode())
            finally:
                os._exit(0)
        os.close(w)
        with os.fdopen(r) as f:
            msg = f.read()
        os.waitpid(pid, 0)
        assert msg == f"c.toml: state_dir: {d} is not a writable directory (cannot create a file in it: Permission denied)"
    finally:
        d.rmdir()
