"""The stub must pass for an autopilot with every real client the project meets.

MAVSDK 4.x (the service's mission protocol), pymavlink by hand (the service's
link) and MAVProxy (a ground station run as a subprocess) connect over real
loopback sockets, read telemetry, and move 300-item missions and fences both
ways; commands are always acknowledged.
"""

from __future__ import annotations

import socket
import time

from pymavlink import mavutil

from stub_helpers import mavproxy, mavsdk_gcs, mission_items, running, same_items, world

N_ITEMS = 300
#: the start pose of the default world, and how far a fix may wander from it in the first seconds (m)
START_TOL_DEG = 0.01
#: float32 resolution of a latitude near 52 deg, in 1e-7 deg units
FLOAT32_DEG_1E7 = 60


def test_mavsdk_telemetry_mission_and_fence_roundtrip():
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("default"), speedup=5, ardupilot_strict=False) as sim:
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            from mavsdk.plugins.telemetry import Telemetry

            tel = Telemetry(system)
            deadline = time.monotonic() + 10
            while (tel.gps_info().num_satellites == 0 or not tel.armed()) and time.monotonic() < deadline:
                time.sleep(0.05)
            pos, gps, hdg = tel.position(), tel.gps_info(), tel.heading()
            lat0, lon0, _ = sim.world.origin
            assert abs(pos.latitude_deg - lat0) < START_TOL_DEG and abs(pos.longitude_deg - lon0) < START_TOL_DEG
            assert abs(pos.relative_altitude_m - sim.world.vehicle.altitude) < 1.0
            assert gps.num_satellites == sim.world.sensors.gps.satellites and int(gps.fix_type) == 3
            assert 0.0 <= hdg.heading_deg < 360.0
            assert tel.armed()

            mr = MissionRaw(system)
            items = mission_items(sim, N_ITEMS)
            mr.upload_mission(items)
            assert same_items(items, mr.download_mission()) == []
            fence = mission_items(sim, 40, mission_type=1)
            mr.upload_geofence(fence)
            assert same_items(fence, mr.download_geofence()) == []
            # the mission is untouched by the fence upload
            assert sim.call(lambda ap: len(ap.missions[0])) == N_ITEMS
        assert sim.stats["uploads"] == 2 and sim.stats["uploads_failed"] == 0


def _download(m, mission_type=0, use_int=True):
    m.mav.mission_request_list_send(1, 1, mission_type)
    c = m.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
    got = []
    for seq in range(c.count):
        for _ in range(5):
            if use_int:
                m.mav.mission_request_int_send(1, 1, seq, mission_type)
                it = m.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=1)
            else:
                m.mav.mission_request_send(1, 1, seq, mission_type)
                it = m.recv_match(type="MISSION_ITEM", blocking=True, timeout=1)
            if it is not None and it.seq == seq:
                got.append(it)
                break
    m.mav.mission_ack_send(1, 1, 0, mission_type)
    return got


def test_pymavlink_and_mavproxy_download_the_mavsdk_mission(tmp_path):
    with running(world("default"), speedup=5, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"]) as sim:
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            items = mission_items(sim, N_ITEMS)
            MissionRaw(system).upload_mission(items)
        # a second client on the second endpoint, by hand
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[1]}", source_system=254)
        try:
            assert m.wait_heartbeat(timeout=5) is not None
            got = _download(m)
            assert [(g.seq, g.x, g.y, g.command) for g in got] == [(i.seq, i.x, i.y, i.command) for i in items]
            got_f = _download(m, use_int=False)      # plain MISSION_REQUEST -> float MISSION_ITEM
            # float32 degrees keep ~4e-6 deg (why MISSION_ITEM_INT exists)
            assert all(abs(g.x * 1e7 - i.x) <= FLOAT32_DEG_1E7 for g, i in zip(got_f, items))
            assert len(got_f) == len(items)
        finally:
            m.close()
        lines, took = mavproxy(sim.ports[1], ["wp save wp.txt"], until="Saved", cwd=tmp_path)
        assert took is not None, "\n".join(lines[-20:])
        rows = (tmp_path / "wp.txt").read_text().splitlines()
        assert rows[0].startswith("QGC WPL 110") and len(rows) == 1 + N_ITEMS
        for row, it in zip(rows[1:], items):
            f = row.split("\t")
            assert int(f[0]) == it.seq and int(f[3]) == it.command
            # the file keeps 6 decimals of a degree
            assert abs(float(f[8]) * 1e7 - it.x) <= 5.5 and abs(float(f[9]) * 1e7 - it.y) <= 5.5


def test_mavproxy_upload_is_what_mavsdk_downloads(tmp_path):
    with running(world("calm"), speedup=5) as sim:
        lat0, lon0, _ = sim.world.origin
        rows = ["QGC WPL 110"]
        for i in range(N_ITEMS):
            frame = 0 if i == 0 else 3
            rows.append("\t".join(str(v) for v in (i, int(i == 0), frame, 16, 0, 0, 0, 0,
                                                    f"{lat0 + i * 1e-5:.7f}", f"{lon0 - i * 1e-5:.7f}",
                                                    f"{100 + i % 5:.6f}", 1)))
        (tmp_path / "up.txt").write_text("\n".join(rows) + "\n")
        lines, took = mavproxy(sim.ports[0], ["wp load up.txt"], until="Sent all", cwd=tmp_path)
        assert took is not None, "\n".join(lines[-20:])
        deadline = time.monotonic() + 10
        while sim.stats["uploads"] < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            got = MissionRaw(system).download_mission()
        assert len(got) == N_ITEMS
        # item 0 is home, as on ArduPilot; the rest as MAVProxy sent them (its float -> 1e7 conversion
        # truncates, so allow one unit)
        for g in got[1:]:
            assert abs(g.x - (lat0 + g.seq * 1e-5) * 1e7) <= 1.01 and abs(g.y - (lon0 - g.seq * 1e-5) * 1e7) <= 1.01


def test_every_command_is_acknowledged_and_modes_change():
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, ardupilot_strict=False) as sim:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
        try:
            m.wait_heartbeat(timeout=5)

            def cmd(c, *p):
                p = list(p) + [0] * (7 - len(p))
                m.mav.command_long_send(1, 1, c, 0, *p)
                while True:
                    a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
                    assert a is not None, f"no COMMAND_ACK for {c}"
                    if a.command == c:
                        return a.result

            M = mavutil.mavlink
            assert cmd(M.MAV_CMD_DO_SET_MODE, 1, 11) == M.MAV_RESULT_ACCEPTED      # RTL
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            deadline = time.monotonic() + 3
            while hb.custom_mode != 11 and time.monotonic() < deadline:
                hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            assert hb.custom_mode == 11 and hb.type == M.MAV_TYPE_FIXED_WING
            assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert cmd(M.MAV_CMD_DO_SET_MODE, 1, 99) == M.MAV_RESULT_FAILED
            assert cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED     # in flight
            assert cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == M.MAV_RESULT_ACCEPTED
            assert cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert cmd(M.MAV_CMD_DO_SET_MISSION_CURRENT, 3) == M.MAV_RESULT_ACCEPTED
            assert cmd(M.MAV_CMD_DO_SET_MISSION_CURRENT, 99) == M.MAV_RESULT_DENIED
            assert cmd(M.MAV_CMD_MISSION_START, 0) == M.MAV_RESULT_ACCEPTED
            assert cmd(M.MAV_CMD_DO_FENCE_ENABLE, 1) == M.MAV_RESULT_UNSUPPORTED
            assert cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
            av = m.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=3)
            assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            m.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12)
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline:
                hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
                if hb.custom_mode == 12:
                    break
            assert hb.custom_mode == 12
            m.mav.param_request_read_send(1, 1, b"WP_RADIUS", -1)
            pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
            assert pv.param_id == "WP_RADIUS" and pv.param_value == sim.world.vehicle.wp_radius
        finally:
            m.close()


def test_udpin_answers_every_peer_and_udpout_sends():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        gcs_port = s.getsockname()[1]
        s.settimeout(3)
        with running(world("calm"), speedup=5,
                     endpoints=["udpin:127.0.0.1:0", f"udpout:127.0.0.1:{gcs_port}"]) as sim:
            data, _ = s.recvfrom(65536)                 # udpout: the stub talks first
            assert data[0] == 0xFD
            peers = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.ports[0]}", source_system=200 + i)
                     for i in range(2)]
            try:
                for p in peers:
                    p.mav.heartbeat_send(6, 8, 0, 0, 0)
                for p in peers:
                    assert p.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
                    p.mav.mission_request_list_send(1, 1, 0)
                    assert p.recv_match(type="MISSION_COUNT", blocking=True, timeout=5).count == 5
            finally:
                for p in peers:
                    p.close()


def _serve_upload(m, items, mission_type=0, count=None):
    """Answer the stub's item requests from ``items`` {seq: (lat, lon)}; returns the MISSION_ACK type."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        msg = m.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=3)
        assert msg is not None
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        lat, lon = items[msg.seq]
        m.mav.mission_item_int_send(1, 1, msg.seq, 6, 16, int(msg.seq == 0), 1, 0, 0, 0, 0,
                                    lat, lon, 90.0, mission_type)
    raise AssertionError("no MISSION_ACK")


def test_partial_write_clear_set_current_and_a_stalled_upload(monkeypatch):
    import sitl_stub.autopilot as autopilot
    # a stalled upload is given up after this long (wall s) instead of the default 5 s
    monkeypatch.setattr(autopilot, "TRANSFER_GIVE_UP_S", 0.6)
    M = mavutil.mavlink
    with running(world("calm"), speedup=5) as sim:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
        try:
            m.wait_heartbeat(timeout=5)
            before = sim.call(lambda ap: list(ap.missions[0]))
            assert len(before) == 5
            # partial write of items 2..3
            m.mav.mission_write_partial_list_send(1, 1, 2, 3, 0)
            new = {2: (473990000, 85460000), 3: (473991000, 85461000)}
            assert _serve_upload(m, new) == M.MAV_MISSION_ACCEPTED
            after = sim.call(lambda ap: list(ap.missions[0]))
            assert [(a.x, a.y) for a in after[2:4]] == list(new.values())
            assert after[:2] == before[:2] and after[4:] == before[4:]
            # a stalled upload: count, then silence -> re-requests, then OPERATION_CANCELLED, old mission kept
            m.mav.mission_count_send(1, 1, 10, 0)
            seqs, ack = [], None
            deadline = time.monotonic() + 5
            while ack is None and time.monotonic() < deadline:
                msg = m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=1)
                if msg is None:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    ack = msg
                else:
                    seqs.append(msg.seq)
            assert ack is not None and ack.type == M.MAV_MISSION_OPERATION_CANCELLED
            assert len(seqs) >= 2 and set(seqs) == {0}
            assert sim.call(lambda ap: list(ap.missions[0])) == after
            # too many items: refused, nothing changed
            m.mav.mission_count_send(1, 1, 5000, 0)
            assert m.recv_match(type="MISSION_ACK", blocking=True, timeout=3).type == M.MAV_MISSION_NO_SPACE
            # set current (both the message and the command), MISSION_CURRENT follows
            m.mav.mission_set_current_send(1, 1, 3)
            deadline = time.monotonic() + 3
            cur = None
            while time.monotonic() < deadline:
                cur = m.recv_match(type="MISSION_CURRENT", blocking=True, timeout=1)
                if cur is not None and cur.seq == 3:
                    break
            assert cur is not None and cur.seq == 3 and cur.total == 4
            # clear the fence only, then everything
            m.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_FENCE)
            assert m.recv_match(type="MISSION_ACK", blocking=True, timeout=3).type == M.MAV_MISSION_ACCEPTED
            assert sim.call(lambda ap: len(ap.missions[0])) == 5
            m.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_ALL)
            assert m.recv_match(type="MISSION_ACK", blocking=True, timeout=3).type == M.MAV_MISSION_ACCEPTED
            m.mav.mission_request_list_send(1, 1, 0)
            assert m.recv_match(type="MISSION_COUNT", blocking=True, timeout=3).count == 0
        finally:
            m.close()


def test_plain_mission_requests_as_ardupilot_still_serve_mavsdk():
    """ArduPilot asks for items with plain MISSION_REQUEST; MAVSDK answers with MISSION_ITEM_INT."""
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, plain_mission_requests=True, ardupilot_strict=False) as sim:
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            mr = MissionRaw(system)
            items = mission_items(sim, N_ITEMS)
            mr.upload_mission(items)
            assert same_items(items, mr.download_mission()) == []
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=254)
        try:
            m.wait_heartbeat(timeout=5)
            m.mav.mission_count_send(1, 1, 2, 0)
            req = m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT"], blocking=True, timeout=3)
            assert req.get_type() == "MISSION_REQUEST" and req.seq == 0
        finally:
            m.close()


def _next_request(m, seq, timeout=3.0):
    """Wait for the stub to request ``seq`` (its re-requests of earlier items are skipped)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT"], blocking=True, timeout=0.5)
        if r is not None and r.seq == seq:
            return True
    return False


def test_clients_are_served_independently():
    """An upload in progress on one link does not disturb another link's download, and a
    client on a second endpoint can upload at the same time."""
    M = mavutil.mavlink
    with running(world("calm"), speedup=5, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"]) as sim:
        a = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=250)
        b = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[1]}", source_system=251)
        c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=252)
        try:
            for m in (a, b, c):
                m.wait_heartbeat(timeout=5)
            # a: start an upload of 3 items, answer only item 0
            a.mav.mission_count_send(1, 1, 3, 0)
            req = a.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT"], blocking=True, timeout=3)
            assert req.seq == 0 and req.target_system == 250
            a.mav.mission_item_int_send(1, 1, 0, 6, 16, 1, 1, 0, 0, 0, 0, 473977000, 85456000, 80.0, 0)
            assert _next_request(a, 1)
            # b (other endpoint) downloads meanwhile: the old mission, whole
            assert len(_download(b)) == 5
            # c (same endpoint as a, another client) uploads 2 items to completion
            c.mav.mission_count_send(1, 1, 2, 0)
            assert _serve_upload(c, {0: (473977000, 85456000), 1: (473980000, 85456000)}) == M.MAV_MISSION_ACCEPTED
            assert len(_download(b)) == 2
            # a finishes its own upload, untouched by c's
            a.mav.mission_item_int_send(1, 1, 1, 6, 16, 0, 1, 0, 0, 0, 0, 473990000, 85456000, 80.0, 0)
            assert _next_request(a, 2)
            a.mav.mission_item_int_send(1, 1, 2, 6, 16, 0, 1, 0, 0, 0, 0, 473991000, 85456000, 80.0, 0)
            ack = a.recv_match(type="MISSION_ACK", blocking=True, timeout=3)
            assert ack.type == M.MAV_MISSION_ACCEPTED and ack.target_system == 250
            got = _download(b)
            assert [g.x for g in got[1:]] == [473990000, 473991000]
        finally:
            for m in (a, b, c):
                m.close()


def test_set_message_interval_thins_one_link_only():
    M = mavutil.mavlink
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], ardupilot_strict=False) as sim:
        a = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=250)
        b = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[1]}", source_system=251)
        try:
            for m in (a, b):
                m.wait_heartbeat(timeout=5)
            a.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_ATTITUDE,
                                    200_000, 0, 0, 0, 0, 0)                     # 5 Hz
            a.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_HIGHRES_IMU,
                                    -1, 0, 0, 0, 0, 0)                          # off
            ack = [a.recv_match(type="COMMAND_ACK", blocking=True, timeout=3) for _ in range(2)]
            assert all(x is not None and x.result == M.MAV_RESULT_ACCEPTED for x in ack)

            def times(m, n_sec):
                att, imu = [], 0
                t_end = None
                while True:
                    x = m.recv_match(type=["ATTITUDE", "HIGHRES_IMU"], blocking=True, timeout=3)
                    assert x is not None
                    if x.get_type() == "HIGHRES_IMU":
                        imu += 1
                        continue
                    t = x.time_boot_ms / 1000
                    t_end = t_end or t + n_sec
                    if t >= t_end:
                        return att, imu
                    att.append(t)

            att_a, imu_a = times(a, 2.0)
            att_b, imu_b = times(b, 2.0)
        finally:
            a.close()
            b.close()
    assert imu_a == 0 and imu_b > 100
    assert 9 <= len(att_a) <= 11                       # 5 Hz over 2 s
    assert len(att_b) >= 45                           # the world's 25 Hz, untouched
