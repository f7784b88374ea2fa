"""Measure what an autopilot does on a spare MAVLink port, for docs/ardupilot-vs-stub.md.

    .venv/bin/python bench/ardupilot_vs_stub.py arduplane   # ../shared/ardupilot/arduplane, -I 7
    .venv/bin/python bench/ardupilot_vs_stub.py stub [--strict]

Both are driven the same way with pymavlink: listen with no request, arm from boot, ask
for streams (REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL), upload and download a mission,
fly it in AUTO (with a DO_SET_MISSION_CURRENT on the way) and watch its end. Rates are in
sim time (from time_boot_ms). Prints one JSON object.
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink import mavutil

M = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]
ARDUPLANE = Path(os.environ.get("ARDUPLANE", ROOT.parent / "shared" / "ardupilot" / "arduplane"))
INSTANCE = 7
SPEEDUP = 5
HOME = (51.6044, -1.6375, 100.0)
STREAMS = ("HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT",
           "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "HIGHRES_IMU", "VFR_HUD", "MISSION_CURRENT",
           "HOME_POSITION", "EXTENDED_SYS_STATE", "OBSTACLE_DISTANCE")


class Watch:
    """A pymavlink link that keeps per-type counts and the sim clock (time_boot_ms)."""

    def __init__(self, url):
        self.m = mavutil.mavlink_connection(url, source_system=250, source_component=190)
        self.counts = collections.Counter()
        self.t_ms = None
        self.last = {}
        self.text = []

    def poll(self, seconds, want=None):
        """Read for ``seconds`` wall; return the first message of a type in ``want`` (or None)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            t = msg.get_type()
            self.counts[t] += 1
            self.last[t] = msg
            if hasattr(msg, "time_boot_ms") and t != "SYSTEM_TIME":
                self.t_ms = msg.time_boot_ms
            if t == "STATUSTEXT":
                self.text.append((self.t_ms, msg.text))
            if want is not None and t in want:
                return msg
        return None

    def rates(self, seconds, only=None):
        """Messages per sim second over ``seconds`` wall, by type."""
        self.poll(0.5)
        self.counts.clear()
        t0 = self.t_ms
        self.poll(seconds)
        dt = (self.t_ms - t0) / 1000.0
        return {k: round(v / dt, 2) for k, v in sorted(self.counts.items()) if only is None or k in only}

    def cmd(self, c, *p, wait=5.0):
        p = list(p) + [0] * (7 - len(p))
        self.m.mav.command_long_send(1, 1, c, 0, *p)
        end = time.monotonic() + wait
        while time.monotonic() < end:
            a = self.poll(0.3, want={"COMMAND_ACK"})
            if a is not None and a.command == c:
                return a.result
        return None


def measure(w_main, w_spare, boot_wall):
    out = {}
    w = w_main
    # mission upload: home, takeoff, two waypoints (fractional p1/p2), back towards home
    lat, lon, alt = HOME
    items = [(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 0, lat, lon, alt),
             (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_TAKEOFF, 15, 0, 0, 0, 100),
             (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 2.7, 12.6, lat + 0.004, lon, 100),
             (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 0.4, 30.4, lat + 0.004, lon + 0.006, 100),
             (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 0, lat, lon + 0.006, 100)]
    w.m.mav.mission_count_send(1, 1, len(items), 0)
    req_types = collections.Counter()
    end = time.monotonic() + 20
    ack = None
    latest = -1
    while time.monotonic() < end:
        msg = w.m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True,
                             timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            ack = msg.type
            break
        req_types[msg.get_type()] += 1
        if msg.seq < latest:
            continue          # a stale re-request read late: answering it breaks the sequence
        latest = msg.seq
        fr, c, p1, p2, la, lo, z = items[msg.seq]
        w.m.mav.mission_item_int_send(1, 1, msg.seq, fr, c, 0, 1, p1, p2, 0, 0, int(la * 1e7), int(lo * 1e7), z, 0)
    out["upload_requests"] = dict(req_types)
    out["upload_ack"] = ack
    # download with MISSION_REQUEST_INT
    w.m.mav.mission_request_list_send(1, 1, 0)
    c = w.m.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
    down = []
    for seq in range(c.count if c else 0):
        w.m.mav.mission_request_int_send(1, 1, seq, 0)
        it = w.m.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=3)
        if it is not None:
            down.append({k: it.to_dict()[k] for k in ("seq", "frame", "command", "current", "param1", "param2", "x", "y", "z")})
    w.m.mav.mission_ack_send(1, 1, 0, 0)
    out["download"] = down
    # arming from boot: retry every second of wall until accepted
    w.poll(0.5)
    tries = []
    while time.monotonic() - boot_wall < 120:
        r = w.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        tries.append((w.t_ms, r))
        if r == M.MAV_RESULT_ACCEPTED:
            break
        w.poll(1.0)
    out["arm_attempts"] = tries[:3] + tries[-2:]
    out["arm_accepted_at_boot_ms"] = tries[-1][0] if tries and tries[-1][1] == 0 else None
    out["arm_refusal_text"] = sorted({t for _, t in w.text if "rm" in t or "PreArm" in t})[:8]
    # streams with no request, on the spare port
    s = w_spare
    out["no_request_rates_hz"] = s.rates(8.0)
    params = {}
    s.m.mav.param_request_list_send(1, 1)
    names = {}
    end = time.monotonic() + 20
    while time.monotonic() < end:
        p = s.poll(1.0, want={"PARAM_VALUE"})
        if p is None:
            break
        if p.param_id.startswith(("SR", "MAV")) or p.param_id in ("SCHED_LOOP_RATE", "GPS_DELAY_MS", "GPS1_DELAY_MS"):
            names[p.param_id] = p.param_value
    out["stream_params"] = names
    for name in ("SR1_RAW_SENS", "SR1_EXT_STAT", "SR1_RC_CHAN", "SR1_POSITION", "SR1_EXTRA1", "SR1_EXTRA2",
                 "SR1_EXTRA3", "SR1_PARAMS", "SR2_RAW_SENS", "SR2_EXTRA1", "SR2_POSITION", "INS_GYRO_FILTER",
                 "WP_RADIUS", "GPS_DELAY_MS", "SCHED_LOOP_RATE"):
        s.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        p = s.poll(2.0, want={"PARAM_VALUE"})
        while p is not None and p.param_id != name:
            p = s.poll(1.0, want={"PARAM_VALUE"})
        params[name] = None if p is None else p.param_value
    out["params"] = params
    # REQUEST_DATA_STREAM: all at 10 Hz on the spare port
    s.m.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
    out["request_data_stream_all_10hz"] = s.rates(6.0)
    # SET_MESSAGE_INTERVAL: ATTITUDE at 50 Hz, HIGHRES_IMU at 10 Hz, RAW_IMU off
    res = {}
    for name, us in (("ATTITUDE", 20000), ("ATTITUDE", 40000), ("HIGHRES_IMU", 100000), ("RAW_IMU", -1)):
        res[f"{name} {us}"] = s.cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(M, f"MAVLINK_MSG_ID_{name}"), us)
    out["set_message_interval_results"] = res
    out["after_set_message_interval"] = s.rates(6.0, only={"ATTITUDE", "HIGHRES_IMU", "RAW_IMU", "SCALED_IMU2"})
    imu = s.last.get("SCALED_IMU2") or s.last.get("RAW_IMU")
    if imu is not None:
        out["imu_sample"] = imu.to_dict()
    # GPS: time base and lag behind ATTITUDE
    lags = []
    end = time.monotonic() + 4
    att = None
    while time.monotonic() < end:
        msg = s.m.recv_match(type=["ATTITUDE", "GPS_RAW_INT"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "ATTITUDE":
            att = msg.time_boot_ms
        elif att is not None:
            lags.append(att - msg.time_usec / 1000.0)
            gps = msg
    if lags:
        out["gps"] = {"time_usec": gps.time_usec, "attitude_ms_at_it": att, "lag_ms_median": sorted(lags)[len(lags) // 2],
                      "fix_type": gps.fix_type, "h_acc": gps.h_acc, "v_acc": gps.v_acc, "eph": gps.eph,
                      "satellites": gps.satellites_visible}
    # HOME_POSITION on request
    w.m.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
    h = w.poll(3.0, want={"HOME_POSITION"})
    out["home_position"] = None if h is None else {k: h.to_dict()[k] for k in ("latitude", "longitude", "altitude")}
    # fly it: AUTO, watch MISSION_CURRENT / MISSION_ITEM_REACHED / mode
    w.counts.clear()
    t_auto = w.t_ms
    out["auto_result"] = w.cmd(M.MAV_CMD_DO_SET_MODE, 1, 10)
    events = []
    mode = None
    set_current_done = False
    end = time.monotonic() + 150
    while time.monotonic() < end:
        msg = w.poll(0.5, want={"MISSION_ITEM_REACHED", "HEARTBEAT", "MISSION_CURRENT"})
        if msg is None:
            continue
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != M.MAV_TYPE_GCS:
            if msg.custom_mode != mode:
                mode = msg.custom_mode
                events.append((w.t_ms, "mode", mode))
                if mode == 11:
                    break
        elif t == "MISSION_ITEM_REACHED":
            events.append((w.t_ms, "reached", msg.seq))
        elif t == "MISSION_CURRENT":
            key = (msg.seq, msg.total, msg.mission_state, msg.mission_mode)
            if not events or events[-1][1] != "current" or events[-1][2] != key:
                events.append((w.t_ms, "current", key))
            if msg.seq == 4 and not set_current_done:
                set_current_done = True
                r = w.cmd(M.MAV_CMD_DO_SET_MISSION_CURRENT, 2, 0)
                events.append((w.t_ms, "set_current(2) result", r))
    out["auto_events"] = events
    dt = (w.t_ms - t_auto) / 1000.0 if w.t_ms and t_auto else None
    out["mission_current_rate_hz"] = round(w.counts["MISSION_CURRENT"] / dt, 2) if dt else None
    out["statustext_in_flight"] = [t for t in w.text if t[0] and t_auto and t[0] >= t_auto][:20]
    return out


def run_arduplane():
    tmp = tempfile.mkdtemp(prefix="ap_measure_")
    parm = ARDUPLANE.parent / "plane.parm"
    cmd = [str(ARDUPLANE), "-w", "--model", "plane", "--speedup", str(SPEEDUP), "--defaults", str(parm),
           f"-I{INSTANCE}", "--home", f"{HOME[0]},{HOME[1]},{HOME[2]},0", "--serial0", "tcp:0"]
    p = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    boot = time.monotonic()
    try:
        base = 5760 + 10 * INSTANCE
        for _ in range(50):
            try:
                main = Watch(f"tcp:127.0.0.1:{base + 2}")
                spare = Watch(f"tcp:127.0.0.1:{base + 3}")
                spare.m.mav.srcSystem = 251
                break
            except OSError:
                time.sleep(0.2)
        main.m.wait_heartbeat(timeout=10)
        return measure(main, spare, boot)
    finally:
        p.terminate()
        p.wait(10)


def run_stub(strict: bool):
    sys.path.insert(0, str(ROOT))
    from sitl_stub.sim import Simulator
    from sitl_stub.world import load_world

    w = load_world(ROOT / "sitl_stub" / "worlds" / "default.toml")
    kw = {"ardupilot_strict": True} if strict else {}
    sim = Simulator(w, speedup=SPEEDUP, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], armed=False,
                    **kw).start()
    boot = time.monotonic()
    try:
        main = Watch(f"tcp:127.0.0.1:{sim.ports[0]}")
        spare = Watch(f"tcp:127.0.0.1:{sim.ports[1]}")
        spare.m.mav.srcSystem = 251
        main.m.wait_heartbeat(timeout=10)
        return measure(main, spare, boot)
    finally:
        sim.stop()


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "arduplane"
    res = run_arduplane() if which == "arduplane" else run_stub("--strict" in sys.argv)
    print(json.dumps(res, indent=1, default=str))
