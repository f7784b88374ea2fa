"""The stub against what ArduPlane was measured to do (docs/ardupilot-vs-stub.md).

By default: MISSION_REQUEST for uploads, item 0 home on download, NAV_WAYPOINT rounding,
REQUEST_DATA_STREAM per link. With ``ardupilot_strict``: 1 Hz streams until requested,
RAW_IMU/SCALED_IMU2, the GPS fix's lag, the arming delay, RTL at the end of the mission.
Rates are counted on the sim clock (time_boot_ms), never on the wall clock.
"""

from __future__ import annotations

import collections
import time

from pymavlink import mavutil

from sitl_stub.autopilot import ARM_DELAY_S, GPS_LAG_S
from stub_helpers import running, world

M = mavutil.mavlink


def _link(sim, i=0):
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[i]}", source_system=250, source_component=190)
    m.wait_heartbeat(timeout=10)
    return m


def _rates(m, sim_seconds, timeout=60.0, settle=2.0):
    """Messages per sim second by type, over ``sim_seconds`` of the stub's clock, from
    ``settle`` sim seconds on (what was queued before a request does not count)."""
    counts = collections.Counter()
    t0 = t = start = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = m.recv_match(blocking=True, timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "ATTITUDE" or msg.get_type() == "SYSTEM_TIME":
            t = msg.time_boot_ms / 1000.0
            start = t if start is None else start
            if t0 is None and t - start >= settle:
                t0 = t
        if t0 is not None:
            counts[msg.get_type()] += 1
            if t - t0 >= sim_seconds:
                break
    return {k: v / (t - t0) for k, v in counts.items()}


def _upload(m, items):
    """Serve the stub's requests; (request types seen, MISSION_ACK type)."""
    m.mav.mission_count_send(1, 1, len(items), 0)
    seen = set()
    end = time.monotonic() + 20
    while time.monotonic() < end:
        msg = m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=3)
        assert msg is not None
        if msg.get_type() == "MISSION_ACK":
            return seen, msg.type
        seen.add(msg.get_type())
        fr, c, p1, p2, lat, lon, z = items[msg.seq]
        m.mav.mission_item_int_send(1, 1, msg.seq, fr, c, int(msg.seq == 0), 1, p1, p2, 0, 0,
                                    int(round(lat * 1e7)), int(round(lon * 1e7)), z, 0)
    raise AssertionError("upload did not finish")


def _download(m):
    m.mav.mission_request_list_send(1, 1, 0)
    c = m.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
    out = []
    for seq in range(c.count):
        m.mav.mission_request_int_send(1, 1, seq, 0)
        out.append(m.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5))
    m.mav.mission_ack_send(1, 1, 0, 0)
    return out


def _items(sim, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    lat, lon, alt = sim.world.origin
    return [(M.MAV_FRAME_GLOBAL, 16, 0, 0, lat, lon, alt),
            (frame, 16, 2.7, 12.6, lat + 0.003, lon, 80.0),
            (frame, 16, 0.4, 300.4, lat + 0.003, lon + 0.004, 80.0)]


def test_default_uploads_with_mission_request_and_downloads_as_arduplane_stores():
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, ardupilot_strict=False) as sim:
        m = _link(sim)
        try:
            seen, ack = _upload(m, _items(sim))
            assert ack == M.MAV_MISSION_ACCEPTED and seen == {"MISSION_REQUEST"}
            got = _download(m)
        finally:
            m.close()
    home = sim.ap.home_geo
    assert (got[0].frame, got[0].current) == (M.MAV_FRAME_GLOBAL, 0)
    assert abs(got[0].x - home[0] * 1e7) <= 1 and abs(got[0].z - home[2]) < 1e-3
    # no hold time; acceptance radius in whole metres, at most 255 (one byte in ArduPlane)
    assert [(g.param1, g.param2) for g in got[1:]] == [(0.0, 12.0), (0.0, 255.0)]
    # INT frames stay INT unless strict (today's service compares frames)
    assert {g.frame for g in got[1:]} == {M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def test_default_request_data_stream_thins_a_group_on_its_link_only():
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], ardupilot_strict=False) as sim:
        a, b = _link(sim, 0), _link(sim, 1)
        try:
            a.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 2, 1)
            a.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTRA2, 0, 0)
            ra = _rates(a, 10.0)
            rb = _rates(b, 10.0)
        finally:
            a.close()
            b.close()
    assert 1.5 <= ra["GLOBAL_POSITION_INT"] <= 2.5 and "VFR_HUD" not in ra
    assert rb["GLOBAL_POSITION_INT"] >= 9.0 and rb["VFR_HUD"] >= 3.0


def test_strict_streams_imu_gps_lag_arming_delay_and_rtl_at_the_end():
    w = world("calm")
    with running(w, speedup=10, armed=False, ardupilot_strict=True) as sim:
        m = _link(sim)
        try:
            # arming refused for ARM_DELAY_S after boot, with ArduPlane's result and text
            m.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack, texts = None, []
            while ack is None:
                msg = m.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=5)
                assert msg is not None
                if msg.get_type() == "STATUSTEXT":
                    texts.append(msg.text)
                else:
                    ack = msg
            assert ack.result == M.MAV_RESULT_FAILED and any(t.startswith("Arm: ") for t in texts)
            # ArduPlane's SERIALn defaults: 1 Hz of each, RAW_IMU and SCALED_IMU2, no HIGHRES_IMU
            r = _rates(m, 8.0)
            for n in ("RAW_IMU", "SCALED_IMU2", "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT"):
                assert 0.7 <= r[n] <= 1.3, (n, r)
            assert "HIGHRES_IMU" not in r and "HOME_POSITION" not in r and "SCALED_IMU" not in r
            m.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
            r = _rates(m, 8.0)
            assert 9.0 <= r["RAW_IMU"] <= 11.0 and 9.0 <= r["SCALED_IMU2"] <= 11.0
            # GPS_RAW_INT: time_usec from boot, the fix GPS_LAG_S older than the attitude
            lags = []
            att = None
            while len(lags) < 10:
                msg = m.recv_match(type=["ATTITUDE", "GPS_RAW_INT"], blocking=True, timeout=5)
                if msg.get_type() == "ATTITUDE":
                    att = msg.time_boot_ms / 1000.0
                elif att is not None:
                    lags.append(att - msg.time_usec / 1e6)
            assert all(GPS_LAG_S - 0.11 <= x <= GPS_LAG_S + 0.11 for x in lags), lags
            assert sim.wait_sim_time(ARM_DELAY_S + 1.0)
            m.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            seen, res = _upload(m, _items(sim))
            assert res == M.MAV_MISSION_ACCEPTED
            assert {g.frame for g in _download(m)[1:]} == {M.MAV_FRAME_GLOBAL_RELATIVE_ALT}
            m.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 10, 0, 0, 0, 0, 0)
            # at the end of the mission ArduPlane switches itself to RTL
            mode = None
            end = time.monotonic() + 120
            while mode != 11 and time.monotonic() < end:
                hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
                if hb is not None and hb.get_srcComponent() == 1:
                    mode = hb.custom_mode
            assert mode == 11
            assert [s for s, _ in sim.call(lambda ap: list(ap.reached_log))][-2:] == [1, 2]
        finally:
            m.close()


def test_strict_a_link_receiving_a_mission_gets_its_streams_at_10_hz_as_arduplane_sends_them():
    # measured against ArduPlane 4.7 at 5x: 50 Hz ATTITUDE fell to 10 Hz on the uploading
    # port for the whole transfer. The stub's other link keeps its rate.
    with running(world("calm"), speedup=5, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"],
                 ardupilot_strict=True) as sim:
        a, b = _link(sim, 0), _link(sim, 1)
        try:
            for lk in (a, b):   # strict streams at 1 Hz until asked
                lk.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         M.MAVLINK_MSG_ID_ATTITUDE, 40000, 0, 0, 0, 0, 0)
            before = _rates(a, 3.0)
            # a transfer left open (MISSION_COUNT, then no item) for a few sim seconds
            a.mav.mission_count_send(1, 1, 3, 0)
            during_a, during_b = _rates(a, 3.0, settle=0.5), _rates(b, 3.0, settle=0.5)
            _upload(a, _items(sim))      # MISSION_COUNT again: the same transfer, now served
            after = _rates(a, 3.0)
        finally:
            a.close()
            b.close()
    assert before["ATTITUDE"] >= 20.0, before
    assert 8.0 <= during_a["ATTITUDE"] <= 11.0, during_a
    assert during_b["ATTITUDE"] >= 20.0, during_b
    assert after["ATTITUDE"] >= 20.0, after


def test_strict_mission_current_follows_a_set_current_at_once_whatever_its_stream_rate():
    # ArduPlane answers DO_SET_MISSION_CURRENT with MISSION_CURRENT at once
    # (docs/ardupilot-vs-stub.md), while its stream of MISSION_CURRENT runs at
    # the port's 1 Hz default. Rated like a stream, the answer waited for the
    # next tick, and every set-current of the service took 3-4 sim s at 10x.
    with running(world("calm"), speedup=5, ardupilot_strict=True) as sim:
        m = _link(sim)
        try:
            m.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                    M.MAVLINK_MSG_ID_ATTITUDE, 40000, 0, 0, 0, 0, 0)   # the clock to read
            seen, res = _upload(m, _items(sim) + [(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 0,
                                                    sim.world.origin[0] - 0.003, sim.world.origin[1], 80.0)])
            assert res == M.MAV_MISSION_ACCEPTED
            lags = []
            for seq in (3, 2, 3):
                att = None
                while att is None:
                    msg = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
                    att = msg.time_boot_ms / 1000.0 if msg is not None else None
                m.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MISSION_CURRENT, 0, seq, 0, 0, 0, 0, 0, 0)
                t = None
                end = time.monotonic() + 10
                while time.monotonic() < end:
                    msg = m.recv_match(type=["MISSION_CURRENT", "ATTITUDE"], blocking=True, timeout=2)
                    if msg is None:
                        continue
                    if msg.get_type() == "ATTITUDE":
                        t = msg.time_boot_ms / 1000.0
                    elif msg.seq == seq:
                        break
                lags.append((t or att) - att)
        finally:
            m.close()
    # within a few ATTITUDE periods of the command, not the 1 Hz stream's next tick
    assert max(lags) < 0.5, lags
