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


class CommandAutopilot:
    """A pymavlink autopilot on tcpin that answers SET_MESSAGE_INTERVAL as
    ArduPlane does (DENIED above ``max_hz``), first sending an ACCEPTED addressed
    to the sender's other component (as MAVSDK's own request's would be), and
    answers parameter reads and writes, PX4-style (integers bytewise) when
    ``autopilot`` is 12."""

    def __init__(self, port, autopilot=3, max_hz=40.0, answer=True, drop_once=()):
        self.port, self.autopilot, self.max_hz, self.answer = port, autopilot, max_hz, answer
        #: message ids whose first SET_MESSAGE_INTERVAL goes unanswered (lost)
        self.drop_once = set(drop_once)
        self.params = {"MIS_TKO_LAND_REQ": (2, 6), "EKF2_GPS_DELAY": (110.0, 9), "SIM_GPS1_LAG_MS": (100, 4),
                       "SCHED_LOOP_RATE": (50, 4)}
        self.intervals = {}
        self.streams = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def _value(self, name):
        import struct

        v, ptype = self.params[name]
        if self.autopilot == 12 and ptype <= 6:
            return struct.unpack("<f", struct.pack("<i", int(v)))[0], ptype
        return float(v), ptype

    def run(self):
        import struct

        from pymavlink.dialects.v20 import ardupilotmega as m2

        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", self.port))
        srv.listen(1)
        srv.settimeout(0.05)
        enc = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        dec = m2.MAVLink(None)
        dec.robust_parsing = True
        sock = None
        last_hb = 0.0
        try:
            while not self.stop.is_set():
                if sock is None:
                    try:
                        sock, _ = srv.accept()
                        sock.settimeout(0.02)
                    except OSError:
                        continue

                def send(msg):
                    sock.sendall(msg.pack(enc))

                if time.monotonic() - last_hb > 0.1:
                    send(enc.heartbeat_encode(1, self.autopilot, 0, 0, 3))
                    last_hb = time.monotonic()
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not data:
                    break
                for m in dec.parse_buffer(data) or []:
                    t = m.get_type()
                    if t == "REQUEST_DATA_STREAM":
                        self.streams[m.req_stream_id] = m.req_message_rate
                    if not self.answer:
                        continue
                    src = (m.get_srcSystem(), m.get_srcComponent())
                    if t == "COMMAND_LONG" and m.command == 511 and int(m.param1) in self.drop_once:
                        self.drop_once.discard(int(m.param1))
                    elif t == "COMMAND_LONG" and m.command == 511:
                        hz = 1e6 / m.param2
                        send(enc.command_ack_encode(511, 0, 0, 0, src[0], 191))   # someone else's
                        ok = hz <= self.max_hz + 1e-6
                        if ok:
                            self.intervals[int(m.param1)] = hz
                        send(enc.command_ack_encode(511, 0 if ok else 2, 0, 0, src[0], src[1]))
                    elif t == "REQUEST_DATA_STREAM":
                        self.streams[m.req_stream_id] = m.req_message_rate
                    elif t == "PARAM_REQUEST_READ" and m.param_id in self.params:
                        v, ptype = self._value(m.param_id)
                        send(enc.param_value_encode(m.param_id.encode(), v, ptype, len(self.params), 0))
                    elif t == "PARAM_SET" and m.param_id in self.params:
                        ptype = self.params[m.param_id][1]
                        v = m.param_value
                        if self.autopilot == 12 and ptype <= 6:
                            v = struct.unpack("<i", struct.pack("<f", v))[0]
                        self.params[m.param_id] = (v, ptype)
                        v, ptype = self._value(m.param_id)
                        send(enc.param_value_encode(m.param_id.encode(), v, ptype, len(self.params), 0))
        finally:
            if sock is not None:
                sock.close()
            srv.close()

    def close(self):
        self.stop.set()
        self.thread.join(5)


async def _linked(peer):
    link = MavLink(f"tcp:127.0.0.1:{peer.port}", with_mavsdk=False)
    for _ in range(50):
        try:
            await link.start()
            break
        except CliError:
            await asyncio.sleep(0.05)
    await link.wait_heartbeat(WAIT_S)
    return link


def test_streams_asked_down_the_ladder_and_acks_told_apart():
    """ArduPlane denies 50 Hz and accepts 40; an ACCEPTED addressed to the
    other component (MAVSDK's, which shares our ids) is not taken for ours."""
    from service.streams import MSG_IDS, request_streams

    async def main():
        peer = CommandAutopilot(free_port(), max_hz=40.0)
        link = await _linked(peer)
        try:
            rep = await request_streams(link, "ardupilot")
            assert rep["method"] == "SET_MESSAGE_INTERVAL"
            assert rep["granted"]["RAW_IMU"] == 40.0 and rep["granted"]["ATTITUDE"] == 40.0
            assert rep["granted"]["GPS_RAW_INT"] == 10.0 and not rep["refused"]
            assert peer.intervals[MSG_IDS["RAW_IMU"]] == 40.0
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


def test_a_stream_request_lost_once_is_asked_again():
    """PX4 once left the first request (HIGHRES_IMU) unanswered at start-up:
    it is asked once more when the autopilot answered the others."""
    from service.streams import MSG_IDS, request_streams

    async def main():
        peer = CommandAutopilot(free_port(), autopilot=12, max_hz=40.0, drop_once={MSG_IDS["HIGHRES_IMU"]})
        link = await _linked(peer)
        try:
            rep = await request_streams(link, "px4", timeout=0.3)
            assert rep["granted"]["HIGHRES_IMU"] == 25.0 and not rep["refused"]
            assert peer.intervals[MSG_IDS["HIGHRES_IMU"]] == 25.0
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


def test_streams_fall_back_to_request_data_stream():
    """No answer to SET_MESSAGE_INTERVAL: the ArduPilot stream groups instead."""
    from service.streams import request_streams

    async def main():
        peer = CommandAutopilot(free_port(), answer=False)
        link = await _linked(peer)
        try:
            rep = await request_streams(link, "ardupilot", timeout=0.3)
            assert rep["method"] == "REQUEST_DATA_STREAM"
            end = time.monotonic() + WAIT_S
            while len(peer.streams) < 5 and time.monotonic() < end:
                await asyncio.sleep(0.05)
            # RAW_SENSORS (RAW_IMU), EXTENDED_STATUS (GPS), POSITION, EXTRA1 (ATTITUDE), EXTRA2 (VFR_HUD)
            assert peer.streams == {1: 50, 2: 10, 6: 50, 10: 50, 11: 4}
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


def test_px4_parameters_are_bytewise():
    """PX4 puts an INT32's bits in the float: MIS_TKO_LAND_REQ 2 reads as 2, and
    is set to 0; a float parameter reads as itself."""
    from service.streams import get_param, gps_latency, set_param

    async def main():
        peer = CommandAutopilot(free_port(), autopilot=12)
        link = await _linked(peer)
        try:
            assert await get_param(link, "MIS_TKO_LAND_REQ", "px4") == (2, 6)
            assert await set_param(link, "MIS_TKO_LAND_REQ", 0, "px4")
            assert peer.params["MIS_TKO_LAND_REQ"][0] == 0
            assert await gps_latency(link, "px4") == pytest.approx(0.110)
            assert await get_param(link, "NO_SUCH_PARAM", "px4", timeout=0.2, tries=1) == (None, None)
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


def test_ardupilot_sitl_gps_latency_from_its_lag_parameter():
    from service.streams import gps_latency

    async def main():
        peer = CommandAutopilot(free_port(), autopilot=3)
        link = await _linked(peer)
        try:
            # SIM_GPS1_LAG_MS 100 plus half a 50 Hz loop
            assert await gps_latency(link, "ardupilot") == pytest.approx(0.110)
        finally:
            await link.close()
            peer.close()

    asyncio.run(main())


def test_streams_that_do_not_arrive_are_asked_again():
    """What arrives is what counts: a granted stream measured below half its
    rate (a lost ACK, an autopilot that rebooted) is asked for again, a few
    times at most; SYSTEM_TIME, which the decoder does not measure, is not."""
    from service.streams import keep_streams

    async def main():
        peer = CommandAutopilot(free_port(), max_hz=40.0)
        link = await _linked(peer)
        report = {"method": "SET_MESSAGE_INTERVAL", "refused": [],
                  "granted": {"RAW_IMU": 40.0, "ATTITUDE": 40.0, "GPS_RAW_INT": 10.0, "SYSTEM_TIME": 1.0}}
        measured = {"RAW_IMU": 1.0, "ATTITUDE": 39.5, "GPS_RAW_INT": 4.9}
        task = asyncio.create_task(keep_streams(link, "ardupilot", lambda: dict(measured), report,
                                                period=0.2, max_asks=2))
        try:
            end = time.monotonic() + WAIT_S
            while report.get("asked_again", {}).get("RAW_IMU", 0) < 2 and time.monotonic() < end:
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
            assert report["asked_again"] == {"RAW_IMU": 2}
            assert report["measured_hz"] == measured
        finally:
            task.cancel()
            await link.close()
            peer.close()

    asyncio.run(main())


def test_streams_are_asked_for_while_the_gps_latency_is_still_being_read():
    """An autopilot without the latency parameters (no SIM_GPS1_LAG_MS, no
    GPS1_DELAY_MS) keeps their lookup waiting ``tries * timeout`` wall
    seconds; the streams must not wait with it (20 sim s of ArduPilot's 1 Hz
    defaults at 10x put a strict stub world's estimator out)."""
    from service.streams import MSG_IDS, prepare_telemetry
    from service.telemetry import TelemetryDecoder

    async def main():
        peer = CommandAutopilot(free_port(), autopilot=3, max_hz=40.0)
        peer.params = {}
        link = await _linked(peer)
        decoder = TelemetryDecoder()
        report: dict = {}
        task = asyncio.create_task(prepare_telemetry(link, "ardupilot", decoder, report))
        try:
            end = time.monotonic() + WAIT_S
            while MSG_IDS["ATTITUDE"] not in peer.intervals and time.monotonic() < end:
                await asyncio.sleep(0.02)
            assert MSG_IDS["ATTITUDE"] in peer.intervals, "no stream asked for"
            assert "gps_latency_s" not in report, "the streams waited for the latency lookup"
            while "gps_latency_s" not in report and time.monotonic() < end:
                await asyncio.sleep(0.05)
            assert report["gps_latency_s"] == 0.0
        finally:
            task.cancel()
            await link.close()
            peer.close()

    asyncio.run(main())


def test_the_link_keeps_what_it_decodes_as_a_tlog_that_replay_reads(tmp_path):
    from service.replay import read_log
    from stub_helpers import running, world

    path = tmp_path / "serve.tlog"

    async def main(port):
        link = MavLink(f"tcp:127.0.0.1:{port}", with_mavsdk=False, tlog=str(path))
        await link.start()
        try:
            await link.wait_heartbeat(WAIT_S)
            end = time.monotonic() + WAIT_S
            while link.stats.messages < 200 and time.monotonic() < end:
                await asyncio.sleep(0.05)
        finally:
            await link.close()
        return link.stats.messages

    with running(world("calm"), speedup=10, ardupilot_strict=False) as sim:
        n = asyncio.run(main(sim.ports[0]))
    types = set()
    rep = read_log(path, lambda m: types.add(m.get_type()))
    assert n >= 200 and rep.messages == n, (n, rep)
    assert {"HEARTBEAT", "ATTITUDE", "GPS_RAW_INT"} <= types, types


def test_an_unwritable_tlog_is_a_cli_error(tmp_path):
    from stub_helpers import running, world

    async def main(port):
        link = MavLink(f"tcp:127.0.0.1:{port}", with_mavsdk=False, tlog=str(tmp_path / "no" / "such.tlog"))
        try:
            with pytest.raises(CliError, match="telemetry log"):
                await link.start()
        finally:
            await link.close()

    with running(world("calm"), speedup=10, ardupilot_strict=False) as sim:
        asyncio.run(main(sim.ports[0]))
