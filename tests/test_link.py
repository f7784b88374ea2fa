"""The one-link design holds: pymavlink owns the transport and MAVSDK's
MissionRaw rides on it through ``raw://``.

Real peers on 127.0.0.1: a MAVSDK instance configured as an autopilot (UDP)
proves MissionRaw upload, download and set-current over our pymavlink-owned
link; a small pymavlink autopilot (TCP) proves decoding, bad-frame counting,
heartbeat-loss detection and reconnect with backoff.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
from pymavlink import mavutil

from service.errors import CliError
from service.link import MavLink, check_url
from service.missions import MissionClient, RawItem, items_equal

from conftest import free_port

#: s wall allowed for a peer to be found / an event to happen on loopback
WAIT_S = 15.0


def _items(n, lat0=51.6044, lon0=-1.6375):
    return [RawItem(i, 6, 16, 1 if i == 0 else 0, 1, 0.0, 0.0, 0.0, float("nan"),
                    int(round((lat0 + 1e-4 * i) * 1e7)), int(round(lon0 * 1e7)), 100.0 + i)
            for i in range(n)]


async def _mavsdk_autopilot(port):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.mission_raw_server import MissionRawServerAsync

    ap = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    await ap.add_any_connection(f"udpin://127.0.0.1:{port}")
    server = MissionRawServerAsync(await ap.server_component())
    received = []

    async def consume():
        async for _result, plan in server.subscribe_incoming_mission():
            received.append(len(plan.mission_items))

    task = asyncio.create_task(consume())
    return ap, server, received, task


def test_missionraw_upload_download_over_one_pymavlink_link():
    async def main():
        port = free_port(socket.SOCK_DGRAM)
        ap, _server, received, task = await _mavsdk_autopilot(port)
        link = MavLink(f"udpout:127.0.0.1:{port}", heartbeat_timeout=5.0)
        await link.start()
        try:
            # a udpout link must speak first so that the udpin autopilot learns our address
            link.send_heartbeat()
            info = await link.wait_heartbeat(WAIT_S)
            system = await link.autopilot(WAIT_S)
            client = MissionClient(system, info)
            sent = await client.upload(_items(50))
            back = await client.download()
            assert items_equal(sent, back, info.autopilot)
            assert [b.seq for b in back] == list(range(50))
            assert received and received[-1] == 50
            await client.set_current(7)
            # the bytes MAVSDK needed went both ways through pymavlink's socket
            assert link.stats.bytes_in > 0 and link.stats.bytes_out > 0
            assert link.stats.bad_frames == 0
        finally:
            task.cancel()
            await link.close()
            ap.destroy()

    asyncio.run(main())


class PyAutopilot:
    """A minimal pymavlink autopilot on tcpin: heartbeats, GPS, optional garbage."""

    def __init__(self, port):
        self.port = port
        self.stop = threading.Event()
        self.garbage = b""
        self.sent_gps = 0
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        conn = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{self.port}", source_system=1,
                                          source_component=1)
        try:
            t = 0
            while not self.stop.is_set():
                conn.recv()  # accepts the client; discards what it sends
                if conn.port is not None:
                    conn.mav.heartbeat_send(1, 3, 128 | 1, 10, 4)
                    conn.mav.gps_raw_int_send(t * 1000, 3, 516044000, -16375000, 100000,
                                              100, 100, 1800, 9000, 10)
                    self.sent_gps += 1
                    if self.garbage:
                        conn.port.send(self.garbage)
                        self.garbage = b""
                t += 1
                time.sleep(0.02)
        finally:
            conn.close()

    def close(self):
        self.stop.set()
        self.thread.join(5)


def test_decode_bad_frames_loss_and_reconnect():
    async def main():
        port = free_port()
        peer = PyAutopilot(port)
        events = []
        link = MavLink(f"tcp:127.0.0.1:{port}", heartbeat_timeout=0.5, with_mavsdk=False,
                       on_event=lambda kind, info: events.append(kind))
        for _ in range(50):  # the peer's listening socket takes a moment
            try:
                await link.start()
                break
            except CliError:
                await asyncio.sleep(0.05)
        try:
            info = await link.wait_heartbeat(WAIT_S)
            assert info.family == "ardupilot" and info.custom_mode == 10 and info.armed
            # a corrupted frame: valid header, wrong CRC, then random bytes
            good = mavutil.mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3)
            m = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            m.WIRE_PROTOCOL_VERSION = "2.0"
            frame = bytearray(good.pack(m))
            frame[-1] ^= 0xFF
            peer.garbage = bytes(frame) + bytes(range(256))
            end = time.monotonic() + WAIT_S
            while link.stats.bad_frames == 0 and time.monotonic() < end:
                await link.wait_telemetry(0.1)
                link.drain()
            assert link.stats.bad_frames >= 1
            await link.wait_telemetry(1.0)
            msgs = link.drain()
            assert msgs and {m.get_type() for m in msgs} <= {"GPS_RAW_INT", "HEARTBEAT"}
            # the autopilot goes away and comes back on the same port
            peer.close()
            end = time.monotonic() + WAIT_S
            while "link_lost" not in events and time.monotonic() < end:
                await asyncio.sleep(0.05)
            assert "link_lost" in events
            peer2 = PyAutopilot(port)
            try:
                end = time.monotonic() + WAIT_S
                while "link_back" not in events and time.monotonic() < end:
                    await asyncio.sleep(0.05)
                assert events[:2] == ["link_lost", "link_back"]
                assert link.stats.reconnects >= 1 and link.connected
            finally:
                peer2.close()
        finally:
            await link.close()

    asyncio.run(main())


def test_queue_drops_oldest_and_counts():
    async def main():
        port = free_port()
        peer = PyAutopilot(port)
        link = MavLink(f"tcp:127.0.0.1:{port}", queue_size=5, with_mavsdk=False)
        for _ in range(50):
            try:
                await link.start()
                break
            except CliError:
                await asyncio.sleep(0.05)
        try:
            await link.wait_heartbeat(WAIT_S)
            end = time.monotonic() + WAIT_S
            while link.stats.dropped == 0 and time.monotonic() < end:
                await asyncio.sleep(0.1)  # we do not drain: the service "falls behind"
            assert link.stats.dropped > 0
            msgs = link.drain()
            assert len(msgs) == 5
            times = [m.time_usec for m in msgs if m.get_type() == "GPS_RAW_INT"]
            assert times == sorted(times)  # the newest survive, in order
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


@pytest.mark.parametrize("url", ["tcp:127.0.0.1", "udpin:host:port", "tcp::5760", "nonsense", "/dev/ttyS0,fast"])
def test_bad_urls_are_cli_errors(url):
    with pytest.raises(CliError):
        check_url(url)


def test_unreachable_tcp_is_a_cli_error():
    async def main():
        link = MavLink(f"tcp:127.0.0.1:{free_port()}", with_mavsdk=False)
        with pytest.raises(CliError, match="cannot open"):
            await link.start()

    asyncio.run(main())


def test_mode_tables_for_both_families():
    from service.link import AutopilotInfo
    from service.missions import has_home_item, mode_name, mode_number, route_from_items

    plane = AutopilotInfo(1, 1, 3, 1, 129, 10, 4)        # ArduPilot, fixed wing, AUTO
    copter = AutopilotInfo(1, 1, 3, 2, 129, 3, 4)        # ArduPilot, quad, AUTO
    px4 = AutopilotInfo(1, 1, 12, 1, 129, (4 << 16) | (4 << 24), 4)   # PX4 AUTO.MISSION
    assert (plane.family, copter.family, px4.family) == ("ardupilot", "ardupilot", "px4")
    assert mode_name(plane) == "AUTO" and mode_name(copter) == "AUTO" and mode_name(px4) == "AUTO"
    assert mode_number(plane, "RTL") == 11 and mode_number(copter, "RTL") == 6
    assert mode_number(px4, "LOITER") == (4 << 16) | (3 << 24)
    assert has_home_item(3) and not has_home_item(12)
    items = _items(4)
    # ArduPilot: item 0 is home and not part of the route; PX4: every item is
    assert len(route_from_items(items, 3)) == 3 and len(route_from_items(items, 12)) == 4
