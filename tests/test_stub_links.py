"""Per-link behaviour a ground station relies on: answers that are neither late nor lost.

- A client that stops reading for a while (a busy process, a loaded CI machine) must get
  the answer to its next request after a bounded amount of telemetry, not after everything
  the free-running stub produced meanwhile (that made test_stub_flight.py flaky: a
  COMMAND_ACK behind 44k messages of telemetry came after the client's 5 s wait).
- Every client's MISSION_REQUEST_LIST is answered, whatever other clients did before on
  the same endpoint (ArduPilot answers them all).
"""

from __future__ import annotations

import socket
import time

from pymavlink import mavutil

from sitl_stub.endpoints import TCP_SNDBUF, TX_SPACE
from stub_helpers import mavproxy, mavsdk_gcs, mission_items, running, world

M = mavutil.mavlink
#: the least time the slow client reads nothing (s); it goes on reading nothing until the
#: free-running stub has produced far more telemetry than the link can hold
PAUSE_S = 3.0


def test_a_client_that_stopped_reading_gets_its_ack_after_bounded_telemetry():
    w = world("calm")
    with running(w, speedup=0) as sim:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
        try:
            rcvbuf = m.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            bound = 2 * (TX_SPACE + 2 * TCP_SNDBUF + rcvbuf)
            # read nothing until the stub has had more to say than the link can hold: a
            # fixed pause was not enough on a loaded machine, where the free-running stub
            # produces less telemetry per second
            time.sleep(PAUSE_S)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                (st,) = sim.call(lambda ap: [dict(lk.stats) for lk in sim.links])
                if st["stream_skips"] > 0 and st["tx_bytes"] + 40 * st["stream_skips"] > 2 * bound:
                    break
                time.sleep(0.5)
            m.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            before = 0
            ack = None
            deadline = time.monotonic() + 30
            while ack is None and time.monotonic() < deadline:
                msg = m.recv_match(blocking=True, timeout=1)
                if msg is None:
                    continue
                if msg.get_type() == "COMMAND_ACK" and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                    ack = msg
                else:
                    before += len(msg.get_msgbuf())
            (stats,) = sim.call(lambda ap: [dict(lk.stats) for lk in sim.links])
        finally:
            m.close()
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    # what can sit between the stub and the client: the stub's queue, its kernel send
    # buffer (Linux doubles the value set) and the client's receive buffer; twice that for
    # the kernels' own accounting. Without the bound it was all the pause produced (2 MB).
    assert before <= bound, f"the ACK came after {before} bytes of telemetry (bound {bound})"
    # the scenario happened: the stub had more to say than the link could hold
    assert stats["stream_skips"] > 0
    assert stats["tx_bytes"] + 40 * stats["stream_skips"] > bound


def _download_with_pymavlink(port: int) -> int:
    """Download the mission (MISSION_REQUEST_INT), end with MISSION_ACK, disconnect; item count."""
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254, source_component=190)
    try:
        m.wait_heartbeat(timeout=10)
        m.mav.mission_request_list_send(1, 1, 0)
        c = m.recv_match(type="MISSION_COUNT", blocking=True, timeout=10)
        assert c is not None, "pymavlink got no MISSION_COUNT"
        got = {}
        deadline = time.monotonic() + 60
        while len(got) < c.count and time.monotonic() < deadline:
            seq = len(got)
            m.mav.mission_request_int_send(1, 1, seq, 0)
            it = m.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=2)
            if it is not None:
                got[it.seq] = it
        assert len(got) == c.count
        m.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, 0)
        time.sleep(0.2)
        return c.count
    finally:
        m.close()


def test_mavproxy_wp_list_after_mavsdk_upload_and_pymavlink_download(tmp_path):
    w = world("calm")
    with running(w, speedup=1) as sim:
        port = sim.ports[0]
        items = mission_items(sim, 300)
        with mavsdk_gcs(f"tcpout://127.0.0.1:{port}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            MissionRaw(system).upload_mission(items)
        assert sim.call(lambda ap: len(ap.missions[0])) == 300
        assert _download_with_pymavlink(port) == 300
        # MAVProxy prints the count it was sent for each download; the save proves all 300 came
        lines, took = mavproxy(port, ["wp list", "wp save wp.txt"], "Saved 300 waypoints", timeout=60,
                               cwd=tmp_path)
    tail = "\n".join(ln for ln in lines if not ln.startswith("16 "))[-3000:]
    assert sum("Requesting 300 waypoints" in ln for ln in lines) == 2, tail
    assert took is not None, tail
    assert len((tmp_path / "wp.txt").read_text().splitlines()) == 1 + 300
