"""The ArduPlane emulator with a bare pymavlink (MAVLink 2) client: mission exchange, commands, faults."""

from __future__ import annotations

import math
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from tests.conftest_emulator import emu_scenario, make_emulator, mission_geo, wait_until  # noqa: F401

GCS = (255, 190)


class Client:
    """A minimal GCS over UDP: listens on the port the emulator sends to (udpout)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.peer = None
        self.texts: list[str] = []
        self.seen: set[str] = set()

    def close(self):
        self.sock.close()

    def drain(self):
        """Throw away whatever is queued in the socket."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(0.05)

    def send(self, msg):
        assert self.peer is not None, "no heartbeat yet"
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def recv(self, types=None, timeout_s: float = 3.0, cond=None):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.peer = addr
            for m in self.parser.parse_buffer(data) or []:
                t = m.get_type()
                self.seen.add(t)
                if t == "STATUSTEXT":
                    self.texts.append(m.text)
                if (types is None or t in types) and (cond is None or cond(m)):
                    return m
        return None

    def text(self, pred, timeout_s: float = 3.0):
        """A STATUSTEXT matching ``pred``: already received (while waiting for something else) or
        arriving within the timeout."""
        seen = next((t for t in self.texts if pred(t)), None)
        if seen is not None:
            return seen
        m = self.recv({"STATUSTEXT"}, timeout_s, cond=lambda m: pred(m.text))
        return m.text if m is not None else None

    def command(self, cmd, *params, timeout_s=3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        ack = self.recv({"COMMAND_ACK"}, timeout_s, cond=lambda m: m.command == cmd)
        assert ack is not None, f"no COMMAND_ACK for {cmd}"
        return ack.result

    def upload(self, items, timeout_s=5.0, partial=None):
        """items: list of MISSION_ITEM_INT field tuples (frame, cmd, p1..p4, x, y, z). Returns (ack type, requested seqs)."""
        if partial is None:
            self.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
            offset = 0
        else:
            start, end = partial
            self.send(M.MAVLink_mission_write_partial_list_message(1, 1, start, end, 0))
            offset = start
        requested = []
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            m = self.recv({"MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"}, 0.5)
            if m is None:
                continue
            if m.get_type() == "MISSION_ACK":
                return m.type, requested
            requested.append((m.get_type(), m.seq))
            frame, cmd, p1, p2, p3, p4, x, y, z = items[m.seq - offset]
            self.send(M.MAVLink_mission_item_int_message(1, 1, m.seq, frame, cmd, 0, 1, p1, p2, p3, p4, x, y, z, 0))
        raise AssertionError("upload: no MISSION_ACK")

    def download(self, use_int=True):
        self.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        cnt = self.recv({"MISSION_COUNT"})
        assert cnt is not None
        out = []
        for seq in range(cnt.count):
            if use_int:
                self.send(M.MAVLink_mission_request_int_message(1, 1, seq, 0))
                it = self.recv({"MISSION_ITEM_INT"}, cond=lambda m, s=seq: m.seq == s)
            else:
                self.send(M.MAVLink_mission_request_message(1, 1, seq, 0))
                it = self.recv({"MISSION_ITEM"}, cond=lambda m, s=seq: m.seq == s)
            assert it is not None, f"no item {seq}"
            out.append(it)
        self.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, 0))
        return out


def _mission(scenario, legs_m=400.0, alt=60.0):
    """home (junk), takeoff (frame 6), 2 waypoints (frame 6), DO_JUMP (frame 2, no repeat), RTL."""
    (lat1, lon1, _), (lat2, lon2, _) = mission_geo(scenario, [(0.0, legs_m, alt), (legs_m, legs_m, alt)])
    f6 = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return [
        (f6, 16, 0, 0, 0, 0, 123, 456, 7.0),
        (f6, 22, 10, 0, 0, 0, 0, 0, alt),
        (f6, 16, 0, 0, 0, 0, int(lat1 * 1e7), int(lon1 * 1e7), alt),
        (f6, 16, 0, 0, 0, 0, int(lat2 * 1e7), int(lon2 * 1e7), alt),
        (M.MAV_FRAME_MISSION, 177, 2, 0, 0, 0, 0, 0, 0.0),
        (f6, 20, 0, 0, 0, 0, 0, 0, 0.0),
    ]


@pytest.fixture
def vehicle(make_emulator):
    em, port = make_emulator(speedup=10.0, boot_s=1.0, gps_fix_s=2.0, mission_retry_s=0.2, mission_timeout_s=1.0)
    cli = Client(port)
    em.start()
    assert cli.recv({"HEARTBEAT"}, 5.0) is not None
    yield em, cli
    cli.close()


def _ready(cli):
    hb = cli.recv({"HEARTBEAT"}, 5.0, cond=lambda m: m.custom_mode != 16)
    assert hb is not None
    gps = cli.recv({"GPS_RAW_INT"}, 5.0, cond=lambda m: m.fix_type == 6)
    assert gps is not None


def test_identity_boot_and_streams(vehicle):
    em, cli = vehicle
    hb = cli.recv({"HEARTBEAT"})
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    # Initialising first: arming refused, with a PreArm text.
    if em.custom_mode == 16:
        assert cli.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    _ready(cli)
    hb = cli.recv({"HEARTBEAT"})
    assert hb.custom_mode == 0 and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    sys_status = cli.recv({"SYS_STATUS"}, 3.0, cond=lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)
    assert sys_status is not None
    for _ in range(200):
        cli.recv(timeout_s=0.05)
    for t in ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT",
              "NAV_CONTROLLER_OUTPUT", "HOME_POSITION", "SYSTEM_TIME", "MISSION_CURRENT", "STATUSTEXT"):
        assert t in cli.seen, t
    pos = cli.recv({"GLOBAL_POSITION_INT"})
    sc = em.scenario
    assert abs(pos.lat / 1e7 - sc.home_lat_deg) < 1e-5 and abs(pos.lon / 1e7 - sc.home_lon_deg) < 1e-5
    assert abs(pos.alt / 1000 - sc.home_alt_amsl_m) < 0.5 and abs(pos.relative_alt) < 500


def test_commands_and_params(vehicle):
    em, cli = vehicle
    _ready(cli)
    assert cli.command(31999) == M.MAV_RESULT_UNSUPPORTED
    assert cli.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    av = cli.recv({"AUTOPILOT_VERSION"})
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    assert cli.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == M.MAV_RESULT_ACCEPTED
    assert cli.recv({"AUTOPILOT_VERSION"}) is not None
    # SET_MESSAGE_INTERVAL: turn ATTITUDE off.
    assert cli.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
    cli.recv({"ATTITUDE"}, 0.3)
    assert cli.recv({"ATTITUDE"}, 0.5) is None
    assert cli.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0) == M.MAV_RESULT_ACCEPTED
    assert cli.recv({"ATTITUDE"}, 1.0) is not None
    # Parameters.
    cli.send(M.MAVLink_param_request_read_message(1, 1, b"WP_RADIUS", -1))
    pv = cli.recv({"PARAM_VALUE"})
    assert pv.param_id == "WP_RADIUS" and pv.param_value == 90.0
    cli.send(M.MAVLink_param_request_list_message(1, 1))
    names = set()
    while (pv := cli.recv({"PARAM_VALUE"}, 0.5)) is not None:
        names.add(pv.param_id)
    assert len(names) == pv_count(em) and "SYSID_THISMAV" in names
    # Modes: a denied mode, an unknown mode, then AUTO while disarmed announcing the first item.
    em.deny_mode(12)
    assert cli.command(M.MAV_CMD_DO_SET_MODE, 1, 12) == M.MAV_RESULT_FAILED
    assert cli.command(M.MAV_CMD_DO_SET_MODE, 1, 99) == M.MAV_RESULT_FAILED
    assert cli.upload(_mission(em.scenario))[0] == M.MAV_MISSION_ACCEPTED
    assert cli.command(M.MAV_CMD_DO_SET_MODE, 1, 10) == M.MAV_RESULT_ACCEPTED
    assert cli.recv({"HEARTBEAT"}, 3.0, cond=lambda m: m.custom_mode == 10) is not None
    assert cli.text(lambda t: t.startswith("Mission: 1 Takeoff"), 3.0) is not None
    assert not em.armed
    # Reboot refused while armed, accepted while disarmed.
    assert cli.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_ACCEPTED


def pv_count(em):
    return len(em.params)


def test_mission_upload_download_rewrites(vehicle):
    em, cli = vehicle
    _ready(cli)
    items = _mission(em.scenario)
    ack, requested = cli.upload(items)
    assert ack == M.MAV_MISSION_ACCEPTED
    assert [r for r in requested] == [("MISSION_REQUEST", i) for i in range(len(items))]  # asks like ArduPilot
    assert cli.recv({"STATUSTEXT"}, 2.0, cond=lambda m: m.text == "Flight plan received") is not None
    mc = cli.recv({"MISSION_CURRENT"}, 3.0)
    assert mc.total == len(items) - 1
    for use_int in (True, False):
        got = cli.download(use_int)
        assert len(got) == len(items)
        home = got[0]
        sc = em.scenario
        scale = 1e7 if use_int else 1.0
        assert home.frame == 0 and abs(home.z - sc.home_alt_amsl_m) < 0.01
        assert abs(home.x / scale - sc.home_lat_deg) < 1e-6 and abs(home.y / scale - sc.home_lon_deg) < 1e-6
        assert [g.frame for g in got[1:]] == [3, 3, 3, 0, 3]
        assert [g.command for g in got] == [it[1] for it in items]
        assert got[2].x == pytest.approx(items[2][6] / 1e7 * scale, abs=1e-6 * scale)
        assert got[4].param1 == 2
    # Partial write: replace item 3 only.
    new3 = list(items[3])
    new3[8] = 80.0
    ack, requested = cli.upload([tuple(new3)], partial=(3, 3))
    assert ack == M.MAV_MISSION_ACCEPTED and requested == [("MISSION_REQUEST", 3)]
    got = cli.download()
    assert len(got) == len(items) and got[3].z == 80.0 and got[2].z == 60.0
    # Set current: command and deprecated message.
    assert cli.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 3) == M.MAV_RESULT_ACCEPTED
    assert cli.recv({"MISSION_CURRENT"}, 2.0, cond=lambda m: m.seq == 3) is not None
    cli.send(M.MAVLink_mission_set_current_message(1, 1, 2))
    assert cli.recv({"MISSION_CURRENT"}, 2.0, cond=lambda m: m.seq == 2) is not None
    assert cli.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 42) == M.MAV_RESULT_FAILED
    # Clear: only home stays.
    cli.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert cli.recv({"MISSION_ACK"}).type == M.MAV_MISSION_ACCEPTED
    got = cli.download()
    assert len(got) == 1 and got[0].frame == 0
    assert cli.recv({"MISSION_CURRENT"}, 2.0, cond=lambda m: m.total == 0) is not None
    # Unsupported frame refused with its code; what came before it stays written (ArduPilot
    # writes each item as it arrives): home and item 1.
    bad = list(items)
    bad[2] = (M.MAV_FRAME_LOCAL_NED,) + tuple(bad[2][1:])
    assert cli.upload(bad)[0] == M.MAV_MISSION_UNSUPPORTED_FRAME
    assert len(em.mission_items()) == 2 and em.mission_items()[1].command == items[1][1]


def test_mission_faults(vehicle):
    em, cli = vehicle
    _ready(cli)
    items = _mission(em.scenario)
    # A lost item is re-requested, the upload still completes.
    em.drop_mission_item(2, times=1)
    ack, requested = cli.upload(items)
    assert ack == M.MAV_MISSION_ACCEPTED
    assert [s for _, s in requested].count(2) == 2
    assert len(em.mission_items()) == len(items)
    # A refused item: the client sees the error code.  Like ArduPilot, the vehicle truncated its
    # mission to the new count at MISSION_COUNT and kept the items written before the refusal.
    before = em.mission_items()
    em.clear_faults()
    em.nack_mission_item(3, M.MAV_MISSION_INVALID_PARAM7)
    shorter = [items[0], items[2], items[1], items[3]]
    ack, _ = cli.upload(shorter)
    assert ack == M.MAV_MISSION_INVALID_PARAM7
    assert em.mission_items() == [before[0], before[2], before[1], before[3]]  # items 1-2 new, 3 old, 4- gone
    # An item lost for good: the upload times out with OPERATION_CANCELLED, item 1 never written.
    em.clear_faults()
    em.drop_mission_item(2, times=-1)
    ack, requested = cli.upload(items, timeout_s=5.0)
    assert ack == M.MAV_MISSION_OPERATION_CANCELLED
    assert len([s for _, s in requested if s == 2]) >= 3  # re-requested until the timeout
    assert em.mission_items() == [before[0], before[1], before[1], before[3]]
    # With atomic_upload (PX4's way) a failed upload leaves the old mission whole.
    em.options.atomic_upload = True
    ack, _ = cli.upload(shorter, timeout_s=5.0)
    assert ack == M.MAV_MISSION_OPERATION_CANCELLED
    assert em.mission_items() == [before[0], before[1], before[1], before[3]]
    em.options.atomic_upload = False
    em.clear_faults()
    # Silence: nothing for the duration, then the heartbeat comes back.
    em.go_silent(0.6)
    t0 = time.monotonic()
    time.sleep(0.05)
    cli.drain()
    assert cli.recv(timeout_s=0.4) is None
    assert cli.recv({"HEARTBEAT"}, 3.0) is not None
    assert time.monotonic() - t0 >= 0.55
    # Reboot: initialising again, disarmed, the mission kept (EEPROM).
    kept = em.mission_items()
    em.reboot()
    time.sleep(0.05)
    cli.drain()
    hb = cli.recv({"HEARTBEAT"}, 3.0)
    assert hb.custom_mode == 16
    _ready(cli)
    assert len(cli.download()) == len(kept) and em.mission_items() == kept


@pytest.mark.slow
def test_flies_mission_with_pymavlink(make_emulator):
    em, port = make_emulator(speedup=20.0, boot_s=1.0, gps_fix_s=1.5)
    cli = Client(port)
    em.start()
    try:
        _ready(cli)
        items = _mission(em.scenario, legs_m=500.0)
        assert cli.upload(items)[0] == M.MAV_MISSION_ACCEPTED
        assert cli.command(M.MAV_CMD_DO_SET_MODE, 1, 10) == M.MAV_RESULT_ACCEPTED
        assert cli.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        reached = []
        t_end = time.monotonic() + 20.0
        while time.monotonic() < t_end and 3 not in reached:
            m = cli.recv({"MISSION_ITEM_REACHED"}, 1.0)
            if m is not None:
                reached.append(m.seq)
        assert reached == [1, 2, 3], reached  # an exhausted DO_JUMP is skipped without a report, then RTL
        hb = cli.recv({"HEARTBEAT"}, 5.0, cond=lambda m: m.custom_mode == 11)
        assert hb is not None and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert any(t.startswith("Reached waypoint #2") for t in cli.texts)
        nco = cli.recv({"NAV_CONTROLLER_OUTPUT"})
        assert nco is not None
    finally:
        cli.close()


def test_cli_emulate_answers_and_stops_on_sigterm(tmp_path):
    import signal
    import subprocess
    import sys

    from sitl.emulator import free_port
    from tests.conftest_emulator import SCENARIO_PATH

    port = free_port()
    cli = Client(port)
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from daemon.cli import main; sys.exit(main(sys.argv[1:]))",
         "emulate", str(SCENARIO_PATH), "--mavlink", f"udpout:127.0.0.1:{port}", "--speedup", "5"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        hb = cli.recv({"HEARTBEAT"}, 5.0)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert cli.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        cli.close()
