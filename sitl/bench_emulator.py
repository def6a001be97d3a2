"""Benchmarks of the ArduPlane emulator: mission upload latency on loopback, CPU use at 10x speedup."""

from __future__ import annotations

import socket
import statistics
import time

from pymavlink.dialects.v20 import ardupilotmega as M

from autonomy.scenario import builtin_scenario_path, load_scenario
from sitl.emulator import ArduPlaneEmulator, EmulatorOptions, free_port


def _scenario():
    return load_scenario(builtin_scenario_path())


class _Gcs:
    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(2.0)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.peer = None

    def recv(self, types):
        while True:
            data, self.peer = self.sock.recvfrom(65535)
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() in types:
                    return m

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256


def bench_mission_upload(n_items: int = 50, repeats: int = 20) -> dict:
    """MISSION_COUNT -> last MISSION_ACK for an ``n_items`` mission over loopback UDP (pymavlink client).

    Target: <= 20 ms.  The emulator runs at 1x; streams stay on, as on a real link.
    """
    sc = _scenario()
    port = free_port()
    gcs = _Gcs(port)
    em = ArduPlaneEmulator(sc, [f"udpout:127.0.0.1:{port}"], options=EmulatorOptions(boot_s=0.0, gps_fix_s=0.0))
    em.start()
    try:
        gcs.recv({"HEARTBEAT"})
        lat0, lon0 = int(sc.home_lat_deg * 1e7), int(sc.home_lon_deg * 1e7)
        items = [M.MAVLink_mission_item_int_message(1, 1, i, 6, 16, 0, 1, 0, 0, 0, 0, lat0 + 100 * i, lon0, 80.0, 0)
                 for i in range(n_items)]
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            gcs.send(M.MAVLink_mission_count_message(1, 1, n_items, 0))
            while True:
                m = gcs.recv({"MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"})
                if m.get_type() == "MISSION_ACK":
                    break
                gcs.send(items[m.seq])
            times.append(time.perf_counter() - t0)
            if m.type != M.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"upload refused: {m.type}")
    finally:
        em.stop()
        gcs.sock.close()
    ms = [t * 1000 for t in times]
    return {"name": "emulator_mission_upload", "items": n_items, "repeats": repeats,
            "median_ms": statistics.median(ms), "max_ms": max(ms), "target_ms": 20.0,
            "ok": statistics.median(ms) <= 20.0}


def bench_emulator_cpu(speedup: float = 10.0, window_s: float = 5.0) -> dict:
    """process_time of the emulator thread's process over ``window_s`` at ``speedup``, flying a loiter.

    Target: <= 30 % of one core.  A UDP sink drains the streams (like a GCS would).
    """
    sc = _scenario()
    port = free_port()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", port))
    sink.setblocking(False)
    em = ArduPlaneEmulator(sc, [f"udpout:127.0.0.1:{port}"], speedup=speedup,
                           options=EmulatorOptions(boot_s=0.0, gps_fix_s=0.0))
    # In the air, loitering: the navigator's busiest steady case.
    em.state = em.model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    em.nav.set_mode(12)
    em.start()
    n_bytes = 0
    try:
        time.sleep(0.5)
        c0, w0 = time.process_time(), time.perf_counter()
        while time.perf_counter() - w0 < window_s:
            time.sleep(0.02)
            try:
                while True:
                    n_bytes += len(sink.recv(65535))
            except BlockingIOError:
                pass
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        sim = em.sim_time_s
    finally:
        em.stop()
        sink.close()
    frac = cpu / wall
    return {"name": "emulator_cpu", "speedup": speedup, "window_s": round(wall, 2), "cpu_fraction": frac,
            "target_fraction": 0.30, "ok": frac <= 0.30, "link_kbps": n_bytes * 8 / wall / 1000,
            "sim_time_s": sim}


if __name__ == "__main__":
    print(bench_mission_upload())
    print(bench_emulator_cpu())
