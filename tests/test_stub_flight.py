"""Armed and in AUTO, the stub must fly a mission the way ArduPlane does.

The service's plans are only as good as the vehicle that flies them: items in
order with MISSION_ITEM_REACHED for each, straight legs tracked to within a
few metres once settled, turns never tighter than the minimum radius, and a
mission accepted mid-flight continued from the current item.
"""

from __future__ import annotations

import math
import time

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from stub_helpers import running, world
from sitl_stub.world import GRAVITY

M = mavutil.mavlink
#: cross-track error allowed on a straight leg once settled (m)
XTRACK_TOL = 5.0
#: a leg counts as settled from this fraction of its length, up to the acceptance radius before its end
SETTLED_FROM = 0.35
#: numerical slack on the turn radius from the truth's finite differences (fraction)
RADIUS_SLACK = 0.02
#: time to settle onto a new loiter circle (s)
SETTLE_S = 60.0
#: radial error allowed on a settled loiter circle (m)
LOITER_TOL = 3.0


#: wall s a reply may wait behind the telemetry backlog (see _cmd)
BACKLOG_S = 30.0
#: sim/wall of the flight tests. Free-running (0) the sim thread held the GIL
#: so much that the client parsed ~370 msg/s: replies waited behind seconds of
#: telemetry, and the stub cancelled an upload answered too late (1 file run in 6)
FLIGHT_SPEEDUP = 40.0


def _cmd(m, c, *p):
    p = list(p) + [0] * (7 - len(p))
    m.mav.command_long_send(1, 1, c, 0, *p)
    # the ack can sit behind seconds of telemetry streamed before _connect's
    # QUIET took effect (a free-running sim streams ~10,000 msg/s; the client,
    # sharing the GIL with it, parses a few hundred a second): CI once waited > 5 s
    deadline = time.monotonic() + BACKLOG_S
    while time.monotonic() < deadline:
        a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if a is not None and a.command == c:
            return a.result
    raise AssertionError(f"no ack for {c}")


#: streams a flight test's client does not read: switched off for it (per link, as ArduPilot
#: does), so that a free-running sim does not bury its acks under telemetry
QUIET = ("HIGHRES_IMU", "ATTITUDE", "OBSTACLE_DISTANCE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "VFR_HUD",
         "SYS_STATUS", "SYSTEM_TIME", "EXTENDED_SYS_STATE", "HOME_POSITION")


def _connect(sim):
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
    m.wait_heartbeat(timeout=5)
    for name in QUIET:
        m.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"), -1, 0, 0, 0, 0, 0)
    return m


def _upload(m, sim, items, alt=80.0):
    """Serve the stub's item requests (re-requests included) until MISSION_ACK; items (x, y, cmd, p1, p3)."""
    m.mav.mission_count_send(1, 1, len(items), 0)
    deadline = time.monotonic() + 20 + BACKLOG_S
    while time.monotonic() < deadline:
        msg = m.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True,
                           timeout=BACKLOG_S)
        assert msg is not None
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        x, y, c, p1, p3 = items[msg.seq]
        lat, lon, _ = sim.ap.to_geo(x, y)
        m.mav.mission_item_int_send(1, 1, msg.seq, 6, c, int(msg.seq == 0), 1, p1, 0, p3, 0,
                                    int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0)
    raise AssertionError("upload did not finish")


def _reached(m, sim, n, timeout=60):
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        r = m.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=1)
        if r is not None:
            out.append((r.seq, sim.t))
    return out


def test_auto_flies_items_in_order_on_track_within_turn_limits():
    w = world("calm")
    wps = np.vstack([w.route])        # the preloaded mission: home + these
    with running(w, speedup=FLIGHT_SPEEDUP, keep_truth=True) as sim:
        m = _connect(sim)
        try:
            assert _cmd(m, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert _cmd(m, M.MAV_CMD_DO_SET_MODE, 1, 10) == M.MAV_RESULT_ACCEPTED
            on_wire = _reached(m, sim, len(wps))
        finally:
            m.close()
        truth = np.array(sim.truth)
        # the client reads behind a free-running sim: take the times from the stub's own log
        reached = sim.call(lambda ap: list(ap.reached_log))[: len(wps)]
    assert [s for s, _ in on_wire] == list(range(1, len(wps) + 1))
    assert [s for s, _ in reached] == [s for s, _ in on_wire]
    v = w.vehicle
    for i in range(len(wps) - 1):
        a, b = wps[i], wps[i + 1]
        t0, t1 = reached[i][1], reached[i + 1][1]
        seg = truth[(truth[:, 0] > t0) & (truth[:, 0] < t1)]
        u = (b - a) / np.linalg.norm(b - a)
        rel = seg[:, 1:3] - a
        xt = u[0] * rel[:, 1] - u[1] * rel[:, 0]
        along = rel @ u
        length = np.linalg.norm(b - a)
        settled = (along > SETTLED_FROM * length) & (along < length - v.wp_radius)
        assert settled.sum() > 50
        assert np.abs(xt[settled]).max() <= XTRACK_TOL, f"leg {i + 1}->{i + 2}"
    # no wind in this world: the ground track radius is the air radius V^2 / (g tan bank)
    assert np.abs(truth[:, 4]).max() <= v.max_bank + 1e-9
    xy = truth[:, 1:3]
    dpsi = np.diff(np.unwrap(truth[:, 3]))
    ds = np.hypot(*np.diff(xy, axis=0).T)
    turning = np.abs(dpsi) > 1e-4
    radius = ds[turning] / np.abs(dpsi[turning])
    assert radius.min() >= v.min_turn_radius * (1 - RADIUS_SLACK)
    # and the turns do use the bank limit (so the check above is not vacuous)
    assert radius.min() <= v.min_turn_radius * 1.1
    assert math.isclose(v.min_turn_radius, v.airspeed**2 / (GRAVITY * math.tan(v.max_bank)))


def test_mission_uploaded_in_flight_continues_from_the_current_item():
    w = world("calm")
    with running(w, speedup=10, keep_truth=True) as sim:
        m = _connect(sim)
        try:
            _cmd(m, M.MAV_CMD_DO_SET_MODE, 1, 10)
            assert [s for s, _ in _reached(m, sim, 1)] == [1]
            cur_before = sim.call(lambda ap: ap.current)
            assert cur_before == 2
            # replace the mission by one whose item 2 lies elsewhere
            new = [(0.0, -300.0, 16, 0, 0), (0.0, 0.0, 16, 0, 0), (-300.0, 300.0, 16, 0, 0),
                   (-300.0, 900.0, 16, 0, 0)]
            assert _upload(m, sim, new) == M.MAV_MISSION_ACCEPTED
            assert sim.call(lambda ap: (ap.current, ap.nav.point)) == (2, sim.ap.to_enu(
                *(round(v * 1e7) / 1e7 for v in sim.ap.to_geo(-300.0, 300.0)[:2])))
            r = _reached(m, sim, 1)
            assert [s for s, _ in r] == [2]
            s = sim.ap.vehicle.s
            assert math.hypot(s.x + 300.0, s.y - 300.0) <= w.vehicle.wp_radius + 10.0
        finally:
            m.close()


def test_loiter_turns_and_end_of_mission_loiter():
    w = world("calm")
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(w, speedup=FLIGHT_SPEEDUP, keep_truth=True, ardupilot_strict=False) as sim:
        m = _connect(sim)
        try:
            pts = [(0.0, -300.0, 16, 0, 0), (0.0, 0.0, 16, 0, 0), (300.0, 0.0, 18, 2, 80.0)]
            assert _upload(m, sim, pts) == M.MAV_MISSION_ACCEPTED
            _cmd(m, M.MAV_CMD_MISSION_START, 0)
            r = _reached(m, sim, 2)
            assert [s for s, _ in r] == [1, 2]
            log = sim.call(lambda ap: list(ap.reached_log))
            (_, t_start), (_, t_done) = [e for e in log if e[0] in (1, 2)][-2:]
            # two turns of an 80 m circle at 18 m/s take at least 2 * 2 pi 80 / 18 s
            assert t_done - t_start >= 2 * 2 * math.pi * 80.0 / 18.0
            cur = m.recv_match(type="MISSION_CURRENT", blocking=True, timeout=5)
            deadline = time.monotonic() + 5
            while cur.mission_state != M.MISSION_STATE_COMPLETE and time.monotonic() < deadline:
                cur = m.recv_match(type="MISSION_CURRENT", blocking=True, timeout=5)
            assert cur.mission_state == M.MISSION_STATE_COMPLETE
        finally:
            m.close()
        assert sim.wait_sim_time(t_done + SETTLE_S + 30.0)
        truth = np.array(sim.truth)
    late = truth[truth[:, 0] > t_done + SETTLE_S]
    d = np.hypot(late[:, 1] - 300.0, late[:, 2])
    # loitering about the last waypoint at WP_LOITER_RAD once the mission is done
    assert np.all(np.abs(d - w.vehicle.loiter_radius) < LOITER_TOL)


def test_loiter_unlimited_holds_and_rtl_orbits_home():
    w = world("calm")
    with running(w, speedup=FLIGHT_SPEEDUP, keep_truth=True) as sim:
        m = _connect(sim)
        try:
            pts = [(0.0, -300.0, 16, 0, 0), (300.0, 0.0, 17, 0, -70.0)]     # CCW, radius 70
            assert _upload(m, sim, pts) == M.MAV_MISSION_ACCEPTED
            _cmd(m, M.MAV_CMD_MISSION_START, 0)
            t0 = sim.t
        finally:
            m.close()
        assert sim.wait_sim_time(t0 + 300.0)
        assert [s for s, _ in sim.call(lambda ap: list(ap.reached_log))] == []    # never "reached"
        t1 = sim.t
        # a fresh link: the old one would first have to chew through 300 s of telemetry
        m = _connect(sim)
        try:
            assert _cmd(m, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
        finally:
            m.close()
        assert sim.wait_sim_time(t1 + SETTLE_S + 90.0)
        t2 = sim.t
        truth = np.array(sim.truth)
    lo = truth[(truth[:, 0] > t0 + 150.0) & (truth[:, 0] < t1)]
    d = np.hypot(lo[:, 1] - 300.0, lo[:, 2])
    assert np.all(np.abs(d - 70.0) < LOITER_TOL)
    # counter-clockwise: the heading rate is positive (ENU)
    assert np.median(np.diff(np.unwrap(lo[:, 3]))) > 0
    home = w.vehicle.start
    rt = truth[truth[:, 0] > t2 - 60.0]
    d = np.hypot(rt[:, 1] - home[0], rt[:, 2] - home[1])
    assert np.all(np.abs(d - w.vehicle.loiter_radius) < LOITER_TOL)
