"""The autopilot: ArduPlane-like modes, mission execution and every MAVLink exchange.

Every byte the stub sends or accepts is decided here (the endpoints only move
bytes). MAVLink conventions (NED, yaw clockwise from north, 1e7 degrees, cm)
are converted here and nowhere else in the stub.

What it does, as ArduPlane does it for what it implements:

- HEARTBEAT: MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_ARDUPILOTMEGA, ArduPlane
  custom mode numbers, armed flag; system 1 component 1.
- Modes: MANUAL/STABILIZE/FBWA/FBWB/CRUISE/ACRO/TRAINING (wings level),
  CIRCLE/LOITER (orbit where the mode was entered), AUTO (the mission),
  RTL (orbit home), GUIDED (orbit the guided point), TAKEOFF (orbit).
- Missions: item 0 is home (downloads return the current home there); AUTO
  flies NAV_WAYPOINT (acceptance radius param2, else WP_RADIUS, or passing
  the finish line), LOITER_UNLIM, LOITER_TURNS, LOITER_TIME, RTL, TAKEOFF
  (already airborne: done at once), DO_JUMP; other DO_ items are skipped.
  After the last item it orbits the last waypoint (the issue asks for loiter
  there; real ArduPlane would switch to RTL).
- Mission protocol (mission, fence and rally types) per link, by the spec:
  upload (MISSION_COUNT, MISSION_REQUEST_INT or MISSION_REQUEST, items,
  MISSION_ACK), partial write, download (stateless, so retries are
  trivially right), clear, set current, with re-requests and a give-up
  timeout that leaves the old mission intact.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import pymap3d

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.sensors import Gps, Imu, Laser, ned_yaw
from sitl_stub.vehicle import FixedWing, l1_line, orbit, wrap_pi
from sitl_stub.world import GRAVITY, World

__all__ = ["Autopilot", "Item", "PLANE_MODES", "MissionUpload"]

M = mavlink
UINT16_MAX = 65535

#: ArduPlane custom mode numbers
PLANE_MODES = {"MANUAL": 0, "CIRCLE": 1, "STABILIZE": 2, "TRAINING": 3, "ACRO": 4, "FBWA": 5,
               "FBWB": 6, "CRUISE": 7, "AUTOTUNE": 8, "AUTO": 10, "RTL": 11, "LOITER": 12,
               "TAKEOFF": 13, "GUIDED": 15}
MODE_NAMES = {v: k for k, v in PLANE_MODES.items()}
WINGS_LEVEL_MODES = {0, 2, 3, 4, 5, 6, 7, 8}
ORBIT_MODES = {1, 12, 13}

GLOBAL_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
#: largest mission the store takes, per type (ArduPlane with a 32k storage holds ~700)
CAPACITY = {M.MAV_MISSION_TYPE_MISSION: 1000, M.MAV_MISSION_TYPE_FENCE: 500,
            M.MAV_MISSION_TYPE_RALLY: 100}
#: a receiving transfer re-requests an item after this long without it (wall s)
#: The spec's 250 ms per item; on a fast link less is enough, so we adapt to
#: the link's measured turnaround and keep 250 ms as the ceiling.
ITEM_RETRY_MAX_S = 0.25
ITEM_RETRY_MIN_S = 0.03
#: and gives the transfer up after this long without progress (old mission kept)
TRANSFER_GIVE_UP_S = 5.0
#: the final MISSION_ACK of an upload is repeated after these delays (wall s) unless a new
#: transfer starts: a lost final ACK otherwise leaves the sender waiting until it gives up
#: (MAVSDK does not resend the last item), so one lost message would fail a whole upload.
ACK_REPEATS_S = (0.04, 0.12)
#: ArduPlane refuses to disarm in flight unless param2 carries this magic number
FORCE_DISARM_MAGIC = 21196
#: MISSION_ITEM_REACHED / loiter geometry tolerances
LOITER_CAPTURE_M = 10.0
SYS_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
               | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
               | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
               | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS)
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
#: ArduPlane 4.5.7 official
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255

# ArduPlane as measured (bench/ardupilot_vs_stub.py, docs/ardupilot-vs-stub.md); the
# ``strict`` ones only with ``ardupilot_strict`` until the service copes with them.
#: strict: arming is refused this long after boot (sim s; measured 25.0-26.0 s: EKF, GPS, home)
ARM_DELAY_S = 25.0
ARM_REFUSAL_TEXT = "Arm: AHRS: waiting for home"
#: strict: GPS_RAW_INT carries the fix of this long ago, stamped with its own time (measured
#: median 0.156 s behind ATTITUDE.time_boot_ms)
GPS_LAG_S = 0.15
#: strict: the IMU messages ArduPlane sends (HIGHRES_IMU only when asked for)
STRICT_IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU2", "HIGHRES_IMU")
#: strict: each link's rates before any request (MAVn_* all 1 Hz on SERIAL1/2; s, -1 off)
STRICT_DEFAULT_INTERVALS = {
    **{getattr(M, f"MAVLINK_MSG_ID_{n}"): 1.0 for n in (
        "RAW_IMU", "SCALED_IMU2", "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "VFR_HUD",
        "SYS_STATUS", "SYSTEM_TIME", "MISSION_CURRENT")},
    **{getattr(M, f"MAVLINK_MSG_ID_{n}"): -1.0 for n in (
        "HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU3", "EXTENDED_SYS_STATE", "HOME_POSITION")}}
#: strict: the shortest interval ArduPlane grants (SCHED_LOOP_RATE 50: 25 Hz granted, 50 Hz denied)
MIN_INTERVAL_S = 0.04
#: REQUEST_DATA_STREAM groups, as ArduPlane fills them (messages the stub sends)
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME",),
}
STREAM_GROUPS[M.MAV_DATA_STREAM_ALL] = tuple(n for g in list(STREAM_GROUPS.values()) for n in g)
#: strict: on download ArduPilot reports the float frame of an INT frame it was sent
FLOAT_FRAME = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL,
               M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
               M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: M.MAV_FRAME_GLOBAL_TERRAIN_ALT}
#: ArduPlane keeps a NAV_WAYPOINT's acceptance radius and pass-by distance in one byte each
#: (whole metres) and no hold time
WP_BYTE_MAX = 255


@dataclass(frozen=True)
class Item:
    """One stored mission item, as MISSION_ITEM_INT carries it (x, y int 1e7 deg for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


def item_from_msg(m) -> Item:
    """Item from MISSION_ITEM_INT or MISSION_ITEM (float degrees -> 1e7 ints for global frames)."""
    if m.get_type() == "MISSION_ITEM" and m.frame in GLOBAL_FRAMES:
        x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
    else:
        x, y = int(round(m.x)), int(round(m.y))
    return Item(m.seq, m.frame, m.command, m.current, m.autocontinue, m.param1, m.param2,
                m.param3, m.param4, x, y, float(m.z), getattr(m, "mission_type", 0))


@dataclass
class MissionUpload:
    """One transfer into the autopilot on one link."""

    mission_type: int
    count: int
    start: int = 0                       # first seq (partial writes)
    items: dict = None
    next_seq: int = 0
    use_int: bool = True
    last_tx: float = 0.0
    last_progress: float = 0.0
    retries: int = 0
    peer: tuple = (0, 0)                 # (system, component) of the uploading client


class NavTarget:
    """What the guidance is doing: a line to a point, or an orbit."""

    def __init__(self, kind, point, a=None, radius=0.0, clockwise=True, accept=0.0,
                 turns=0.0, time_s=0.0, seq=None):
        self.kind = kind              # "line" | "orbit" | "level"
        self.point = point            # ENU (x, y)
        self.a = a                    # line start
        self.radius = radius
        self.clockwise = clockwise
        self.accept = accept
        self.turns = turns            # LOITER_TURNS target (0: unlimited)
        self.time_s = time_s          # LOITER_TIME target
        self.seq = seq
        self.captured = False
        self.swept = 0.0
        self.last_angle = None
        self.t_captured = None


class Autopilot:
    """The simulated autopilot: owns the vehicle, sensors, mission store and protocol state.

    ``broadcast(msg)`` (to every link) is supplied by the shell (sim.py);
    replies go to ``link.send(msg)``; ``now()`` gives the wall clock for
    protocol timeouts.
    """

    def __init__(self, world: World, rng: np.random.Generator, broadcast, now=time.monotonic,
                 armed: bool = True, plain_requests: bool = True, strict: bool = False):
        self.w = world
        #: ask for upload items with plain MISSION_REQUEST, as ArduPilot does
        self.plain_requests = plain_requests
        #: ArduPlane's behaviours that today's service does not cope with yet (see the constants)
        self.strict = strict
        #: (sim t, x, y, vx, vy) of the last steps, for the strict GPS lag
        self._hist = deque(maxlen=128)
        self.rng = rng
        self.broadcast = broadcast
        self.now = now
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.vehicle = FixedWing(world.vehicle, world.wind)
        self.imu = Imu(world.sensors.imu, rng)
        self.gps = Gps(world.sensors.gps, rng)
        self.laser = Laser(world.sensors.laser, world.shapes, rng)
        self.lat0, self.lon0, self.alt0 = world.origin
        self.alt = world.vehicle.altitude
        self.home = (world.vehicle.start[0], world.vehicle.start[1])
        self.home_geo = self.to_geo(*self.home, 0.0)
        self.armed = armed
        self.mode = PLANE_MODES["LOITER"]
        self.missions = {M.MAV_MISSION_TYPE_MISSION: [], M.MAV_MISSION_TYPE_FENCE: [],
                         M.MAV_MISSION_TYPE_RALLY: []}
        self.current = 0
        self.mission_state = M.MISSION_STATE_NO_MISSION
        self.jump_counts = {}
        self.nav = None
        self.guided_point = None
        self._last_nav_rtl = False
        #: (seq, sim t) of every MISSION_ITEM_REACHED sent, for tests and the demo
        self.reached_log = []
        self.params = self._default_params()
        self.boot_t = 0.0
        self.t = 0.0
        self.stats = {"rx_messages": 0, "bad_frames": 0, "rejected_unsigned": 0, "uploads": 0,
                      "upload_retries": 0, "uploads_failed": 0, "commands": 0}
        if world.preload_mission and len(world.route):
            self.missions[0] = self._route_items(world.route)
        self._enter_orbit_here(initial=True)
        self._update_mission_state()

    # -- geodesy -----------------------------------------------------------
    def to_geo(self, x: float, y: float, up: float = 0.0) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of an ENU point."""
        lat, lon, alt = pymap3d.enu2geodetic(x, y, up, self.lat0, self.lon0, self.alt0)
        return float(lat), float(lon), float(alt)

    def to_enu(self, lat: float, lon: float) -> tuple[float, float]:
        """ENU (x, y) m of a lat/lon (deg) at the origin's altitude."""
        e, n, _ = pymap3d.geodetic2enu(lat, lon, self.alt0, self.lat0, self.lon0, self.alt0)
        return float(e), float(n)

    def _route_items(self, route) -> list[Item]:
        lat, lon, alt = self.home_geo
        items = [Item(0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 0, 0, 0,
                      int(round(lat * 1e7)), int(round(lon * 1e7)), alt)]
        for i, (x, y) in enumerate(route, start=1):
            la, lo, _ = self.to_geo(x, y)
            items.append(Item(i, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                              0, 0, 0, 0, int(round(la * 1e7)), int(round(lo * 1e7)), self.alt))
        return items

    # -- parameters --------------------------------------------------------
    def _default_params(self) -> dict:
        v = self.w.vehicle
        return {  # name -> [value, MAV_PARAM_TYPE]
            "SYSID_THISMAV": [1.0, M.MAV_PARAM_TYPE_INT8],
            "SYSID_MYGCS": [255.0, M.MAV_PARAM_TYPE_INT16],
            "FORMAT_VERSION": [13.0, M.MAV_PARAM_TYPE_INT16],
            "WP_RADIUS": [v.wp_radius, M.MAV_PARAM_TYPE_INT16],
            "WP_LOITER_RAD": [v.loiter_radius, M.MAV_PARAM_TYPE_INT16],
            "RTL_RADIUS": [0.0, M.MAV_PARAM_TYPE_INT16],
            "ROLL_LIMIT_DEG": [math.degrees(v.max_bank), M.MAV_PARAM_TYPE_INT16],
            "AIRSPEED_CRUISE": [v.airspeed, M.MAV_PARAM_TYPE_REAL32],
            "NAVL1_PERIOD": [15.0, M.MAV_PARAM_TYPE_REAL32],
            "NAVL1_DAMPING": [0.75, M.MAV_PARAM_TYPE_REAL32],
            "ARMING_CHECK": [1.0, M.MAV_PARAM_TYPE_INT32],
            "FENCE_ENABLE": [0.0, M.MAV_PARAM_TYPE_INT8],
            "FENCE_TOTAL": [0.0, M.MAV_PARAM_TYPE_INT8],
            "RALLY_TOTAL": [0.0, M.MAV_PARAM_TYPE_INT8],
            "MIS_TOTAL": [0.0, M.MAV_PARAM_TYPE_INT16],
            "Q_ENABLE": [0.0, M.MAV_PARAM_TYPE_INT8],
            "ALT_HOLD_RTL": [v.altitude * 100, M.MAV_PARAM_TYPE_INT32],
            "SR0_EXTRA1": [10.0, M.MAV_PARAM_TYPE_INT16],
            "SR0_POSITION": [10.0, M.MAV_PARAM_TYPE_INT16],
            "BATT_MONITOR": [4.0, M.MAV_PARAM_TYPE_INT8],
        }

    def _param_value_msg(self, name):
        names = list(self.params)
        val, typ = self.params[name]
        return self.mav.param_value_encode(name.encode(), float(val), typ, len(names), names.index(name))

    # -- modes and guidance ------------------------------------------------
    def _loiter_radius(self) -> float:
        return max(float(self.params["WP_LOITER_RAD"][0]), self.w.vehicle.min_turn_radius)

    def _enter_orbit_here(self, initial=False, clockwise=True):
        """Orbit through the current position, tangent to the current heading."""
        s = self.vehicle.s
        r = self._loiter_radius()
        sgn = 1.0 if clockwise else -1.0
        # the centre lies to the right of the heading for a clockwise orbit
        c = (s.x + sgn * r * math.sin(s.psi), s.y - sgn * r * math.cos(s.psi))
        self.nav = NavTarget("orbit", c, radius=r, clockwise=clockwise)

    def set_mode(self, mode: int) -> bool:
        """Switch to an ArduPlane custom mode number; False if it is not one we fly."""
        if mode not in MODE_NAMES:
            return False
        old = self.mode
        self.mode = mode
        if mode == PLANE_MODES["AUTO"]:
            if self.current < 1 or self.current >= len(self.missions[0]):
                self.current = 1
            self._start_item(self.current)
        elif mode == PLANE_MODES["RTL"]:
            self.nav = NavTarget("orbit", self.home, radius=self._rtl_radius(), clockwise=True)
        elif mode == PLANE_MODES["GUIDED"]:
            if self.guided_point is None:
                self._enter_orbit_here()
            else:
                self.nav = NavTarget("orbit", self.guided_point, radius=self._loiter_radius())
        elif mode in ORBIT_MODES:
            if old != mode or self.nav is None or self.nav.kind != "orbit":
                self._enter_orbit_here()
        else:
            self.nav = NavTarget("level", None)
        self._update_mission_state()
        if old != mode:
            self.statustext(f"Mode {MODE_NAMES[mode]}")
        return True

    def _rtl_radius(self) -> float:
        r = float(self.params["RTL_RADIUS"][0])
        return max(abs(r) if r else self._loiter_radius(), self.w.vehicle.min_turn_radius)

    def _item_xy(self, it: Item) -> tuple[float, float]:
        if it.frame in GLOBAL_FRAMES:
            if it.x == 0 and it.y == 0:
                return (self.vehicle.s.x, self.vehicle.s.y)   # "here" as ArduPilot reads 0,0
            return self.to_enu(it.x / 1e7, it.y / 1e7)
        return (self.vehicle.s.x, self.vehicle.s.y)

    def _start_item(self, seq: int, from_here: bool = True) -> None:
        """Make item ``seq`` the active one; skips DO_ items and follows DO_JUMP."""
        items = self.missions[0]
        hops = 0
        while True:
            hops += 1
            if seq >= len(items) or hops > len(items) + 2:
                self._mission_complete()
                return
            it = items[seq]
            c = it.command
            if c == M.MAV_CMD_DO_JUMP:
                target, repeat = int(it.param1), int(it.param2)
                done = self.jump_counts.get(seq, 0)
                if repeat < 0 or done < repeat:
                    self.jump_counts[seq] = done + 1
                    seq = max(1, target)
                else:
                    seq += 1
                continue
            if c == M.MAV_CMD_NAV_TAKEOFF:
                self._reached(seq)
                seq += 1
                continue
            if c in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS,
                     M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND,
                     M.MAV_CMD_NAV_LOITER_TO_ALT):
                break
            seq += 1   # DO_ / CONDITION_ / unknown: nothing to fly
        self.current = seq
        self._last_nav_rtl = c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH
        s = self.vehicle.s
        here = (s.x, s.y)
        prev = self.nav.point if (self.nav is not None and self.nav.kind == "line" and not from_here) else here
        if c == M.MAV_CMD_NAV_WAYPOINT:
            acc = it.param2 if it.param2 > 0 else float(self.params["WP_RADIUS"][0])
            self.nav = NavTarget("line", self._item_xy(it), a=prev, accept=acc, seq=seq)
        elif c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.nav = NavTarget("orbit", self.home, radius=self._rtl_radius(), seq=seq, turns=-1)
        else:
            r = it.param3 if c != M.MAV_CMD_NAV_LOITER_TO_ALT else it.param2
            rad = max(abs(r) if r else self._loiter_radius(), self.w.vehicle.min_turn_radius)
            turns = it.param1 if c == M.MAV_CMD_NAV_LOITER_TURNS else 0.0
            tsec = it.param1 if c == M.MAV_CMD_NAV_LOITER_TIME else 0.0
            self.nav = NavTarget("orbit", self._item_xy(it), radius=rad, clockwise=(r >= 0),
                                 turns=turns if c == M.MAV_CMD_NAV_LOITER_TURNS else 0.0,
                                 time_s=tsec, seq=seq)
            if c in (M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_TO_ALT):
                self.nav.kind = "orbit"
                self.nav.accept = -1.0   # finishes by turns/time/capture, see _orbit_done
                if c == M.MAV_CMD_NAV_LOITER_TO_ALT:
                    self.nav.turns = -1
        self._update_mission_state()
        self.broadcast(self._mission_current_msg())

    def _mission_complete(self):
        items = self.missions[0]
        last = None
        for it in reversed(items[1:]):
            if it.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS,
                              M.MAV_CMD_NAV_LOITER_TIME):
                last = self._item_xy(it)
                break
        if self._last_nav_rtl:
            last = self.home
        self.current = max(len(items) - 1, 0)
        if last is None:
            self._enter_orbit_here()
        else:
            self.nav = NavTarget("orbit", last, radius=self._loiter_radius())
        self.mission_state = M.MISSION_STATE_COMPLETE
        self.broadcast(self._mission_current_msg())
        if self.strict and self.mode == PLANE_MODES["AUTO"]:
            self.set_mode(PLANE_MODES["RTL"])      # ArduPlane at the end of its mission

    def _reached(self, seq: int):
        self.reached_log.append((seq, self.t))
        self.broadcast(self.mav.mission_item_reached_encode(seq))

    def _update_mission_state(self):
        if self.mission_state == M.MISSION_STATE_COMPLETE and self.mode == PLANE_MODES["AUTO"]:
            return
        n = len(self.missions[0])
        if n <= 1:
            self.mission_state = M.MISSION_STATE_NO_MISSION
        elif self.mode == PLANE_MODES["AUTO"]:
            self.mission_state = M.MISSION_STATE_ACTIVE
        elif self.current > 1:
            self.mission_state = M.MISSION_STATE_PAUSED
        else:
            self.mission_state = M.MISSION_STATE_NOT_STARTED

    def _mission_current_msg(self):
        n = len(self.missions[0])
        total = n - 1 if n > 1 else UINT16_MAX
        mm = 1 if self.mode == PLANE_MODES["AUTO"] else 2
        return self.mav.mission_current_encode(self.current, total, self.mission_state, mm)

    def guidance(self, dt: float) -> float:
        """Bank command (rad) for this step; advances the mission when an item is done."""
        s = self.vehicle.s
        pos, vel = (s.x, s.y), self.vehicle.velocity
        nav = self.nav
        if nav is None or nav.kind == "level":
            return 0.0
        if nav.kind == "line":
            a_lat, _ = l1_line(pos, vel, nav.a, nav.point, float(self.params["NAVL1_PERIOD"][0]),
                               float(self.params["NAVL1_DAMPING"][0]))
            if self.mode == PLANE_MODES["AUTO"] and self.armed and nav.seq is not None:
                dx, dy = nav.point[0] - pos[0], nav.point[1] - pos[1]
                ux, uy = nav.point[0] - nav.a[0], nav.point[1] - nav.a[1]
                passed = (ux * dx + uy * dy) <= 0 and math.hypot(ux, uy) > 1e-6
                if math.hypot(dx, dy) <= nav.accept or passed:
                    seq = nav.seq
                    self._reached(seq)
                    self._start_item(seq + 1, from_here=False)
            return self.vehicle.bank_for(a_lat)
        # orbit
        a_lat, e = orbit(pos, vel, nav.point, nav.radius, nav.clockwise)
        if self.mode == PLANE_MODES["AUTO"] and self.armed and nav.seq is not None and self._orbit_done(nav, e, pos):
            seq = nav.seq
            self._reached(seq)
            self._start_item(seq + 1, from_here=True)
        return self.vehicle.bank_for(a_lat)

    def _orbit_done(self, nav, e, pos) -> bool:
        if abs(e) > LOITER_CAPTURE_M and not nav.captured:
            return False
        ang = math.atan2(pos[1] - nav.point[1], pos[0] - nav.point[0])
        if not nav.captured:
            nav.captured, nav.last_angle, nav.t_captured = True, ang, self.t
            if nav.turns == -1:
                return True       # RTL / LOITER_TO_ALT: done once on the circle
            return False
        nav.swept += abs(wrap_pi(ang - nav.last_angle))
        nav.last_angle = ang
        if nav.turns > 0:
            return nav.swept >= 2 * math.pi * nav.turns
        if nav.time_s > 0:
            return self.t - nav.t_captured >= nav.time_s
        return False      # LOITER_UNLIM

    # -- the step ----------------------------------------------------------
    def step(self, t: float, dt: float) -> None:
        """Advance the vehicle to sim time ``t`` (s) by ``dt``."""
        self.t = t
        phi_cmd = self.guidance(dt)
        self.vehicle.step(dt, phi_cmd)
        if self.strict:
            s = self.vehicle.s
            self._hist.append((t, s.x, s.y) + tuple(self.vehicle.velocity))

    # -- telemetry ---------------------------------------------------------
    def boot_ms(self) -> int:
        """Sim time since the autopilot's boot (ms), MAVLink ``time_boot_ms``."""
        return int(round((self.t - self.boot_t) * 1000))

    def boot_us(self) -> int:
        """Sim time since the autopilot's boot (us), MAVLink ``time_usec``."""
        return int(round((self.t - self.boot_t) * 1e6))

    def heartbeat_msg(self):
        """HEARTBEAT: fixed wing, ArduPilot, ArduPlane custom mode, armed flag."""
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode not in (0, 4, 3):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED if self.mode in (10, 11, 12, 15, 1) else 0
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return self.mav.heartbeat_encode(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                         self.mode, M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY)

    def sys_status_msg(self, gps_ok: bool):
        """SYS_STATUS; GPS health off during an outage; errors_comm = bad frames received."""
        health = SYS_SENSORS if gps_ok else SYS_SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS
        errs = min(self.stats["bad_frames"], UINT16_MAX)
        return self.mav.sys_status_encode(SYS_SENSORS, SYS_SENSORS, health, 250, 12600, 800, 80, 0,
                                          errs, 0, 0, 0, 0)

    def attitude_msg(self, noise_rad: float):
        """ATTITUDE (rad, rad/s; NED/FRD): roll = bank, pitch 0, yaw clockwise from north, plus noise."""
        s = self.vehicle.s
        n = self.rng.normal(0.0, noise_rad, 3) if noise_rad > 0 else (0.0, 0.0, 0.0)
        return self.mav.attitude_encode(self.boot_ms(), s.phi + n[0], 0.0 + n[1],
                                        ned_yaw(s.psi + n[2]), s.phi_dot, 0.0, -s.psi_dot)

    def imu_msgs(self) -> list:
        """One IMU sample in each of the world's IMU messages (HIGHRES_IMU SI units; the
        scaled/raw ones in milli-g and milli-rad/s, as ArduPilot sends them)."""
        s = self.vehicle.s
        a, g = self.imu.sample(self.vehicle.accel_enu, s.phi, 0.0, ned_yaw(s.psi), s.phi_dot, -s.psi_dot)
        out = []
        for name in (STRICT_IMU_MESSAGES if self.strict else self.imu.p.messages):
            if name == "HIGHRES_IMU":
                out.append(self._highres(a, g))
                continue
            mg = [max(-32768, min(32767, int(round(v / GRAVITY * 1000.0)))) for v in a]
            mr = [max(-32768, min(32767, int(round(v * 1000.0)))) for v in g]
            if name == "RAW_IMU":
                out.append(self.mav.raw_imu_encode(self.boot_us(), *mg, *mr, 200, 0, 400, 0, 2500))
            else:
                enc = {"SCALED_IMU": self.mav.scaled_imu_encode, "SCALED_IMU2": self.mav.scaled_imu2_encode,
                       "SCALED_IMU3": self.mav.scaled_imu3_encode}[name]
                out.append(enc(self.boot_ms(), *mg, *mr, 200, 0, 400, 2500))
        return out

    def _highres(self, a, g):
        alt = self.alt0 + self.alt
        # pressure at altitude from the standard atmosphere (hPa)
        press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        return self.mav.highres_imu_encode(self.boot_us(), a[0], a[1], a[2], g[0], g[1], g[2],
                                           0.2, 0.0, 0.4, press, 0.5 * 1.225 * self.vehicle.airspeed**2 / 100,
                                           alt, 25.0, 0x1FFF, 0)

    def gps_msg(self, dt: float, glitch, outage: bool):
        """GPS_RAW_INT (1e7 deg, mm, cm/s, cdeg): truth + error (+ glitch offset ENU m), or no fix."""
        s = self.vehicle.s
        gp = self.gps.p
        t_fix, x, y, (vx, vy) = self.t, s.x, s.y, self.vehicle.velocity
        if self.strict and self._hist:
            # the newest fix is GPS_LAG_S old, and says so in its time_usec
            t_fix, x, y, vx, vy = next((h for h in self._hist if h[0] >= self.t - GPS_LAG_S - 1e-9),
                                       self._hist[-1])
        usec = max(0, int(round((t_fix - self.boot_t) * 1e6)))   # a fix from before a reboot: 0
        if outage:
            return self.mav.gps_raw_int_encode(usec, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                               UINT16_MAX, UINT16_MAX, UINT16_MAX, UINT16_MAX, 0,
                                               0, 0, 0, 0, 0, 0)
        ex, ey = self.gps.position_error(dt)
        if glitch is not None:
            ex, ey = ex + glitch[0], ey + glitch[1]
        lat, lon, alt = self.to_geo(x + ex, y + ey, self.alt)
        nx, ny = self.gps.velocity_error()
        vx, vy = vx + nx, vy + ny
        speed = math.hypot(vx, vy)
        cog = (math.degrees(math.atan2(vx, vy)) + 360.0) % 360.0
        h_acc_mm = int(max(gp.noise, 0.3) * 1000)
        return self.mav.gps_raw_int_encode(
            usec, M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 90, 140, int(round(speed * 100)), int(round(cog * 100)) % 36000,
            gp.satellites, int(round(alt * 1000)), h_acc_mm, int(h_acc_mm * 1.5),
            int(max(gp.vel_noise, 0.05) * 1000), 0, 0)

    def global_position_msg(self):
        """GLOBAL_POSITION_INT: the true position (the autopilot's perfect estimate), NED velocity cm/s."""
        s = self.vehicle.s
        lat, lon, alt = self.to_geo(s.x, s.y, self.alt)
        vx, vy = self.vehicle.velocity
        hdg = int(round(math.degrees(ned_yaw(s.psi)) % 360.0 * 100)) % 36000
        return self.mav.global_position_int_encode(self.boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                   int(round(alt * 1000)), int(round(self.alt * 1000)),
                                                   int(round(vy * 100)), int(round(vx * 100)), 0, hdg)

    def vfr_hud_msg(self):
        """VFR_HUD: airspeed, ground speed (m/s), heading (compass deg), altitude AMSL (m)."""
        s = self.vehicle.s
        vx, vy = self.vehicle.velocity
        hdg = int(round(math.degrees(ned_yaw(s.psi)) % 360.0)) % 360
        return self.mav.vfr_hud_encode(self.vehicle.airspeed, math.hypot(vx, vy), hdg, 45,
                                       self.alt0 + self.alt, 0.0)

    def home_msg(self):
        """HOME_POSITION (1e7 deg, mm AMSL; local x north, y east, m)."""
        lat, lon, alt = self.home_geo
        return self.mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                             self.home[1], self.home[0], 0.0, [1.0, 0.0, 0.0, 0.0],
                                             0.0, 0.0, 0.0, self.boot_us())

    def laser_msg(self):
        """OBSTACLE_DISTANCE: one scan from the true pose (cm, body FRD, clockwise sectors)."""
        s = self.vehicle.s
        lp = self.laser.p
        d = self.laser.scan_cm(s.x, s.y, s.psi)
        return self.mav.obstacle_distance_encode(self.boot_us(), M.MAV_DISTANCE_SENSOR_LASER, d,
                                                 int(round(lp.increment_deg)) if lp.increment_deg >= 1 else 1,
                                                 self.laser.min_cm, self.laser.max_cm, lp.increment_deg,
                                                 lp.angle_offset_deg, M.MAV_FRAME_BODY_FRD)

    def system_time_msg(self, unix_epoch: float):
        """SYSTEM_TIME: unix time = ``unix_epoch`` (s) + sim time; boot time in ms."""
        return self.mav.system_time_encode(int((unix_epoch + self.t) * 1e6), self.boot_ms())

    def autopilot_version_msg(self):
        """AUTOPILOT_VERSION with the capabilities the stub really has (MISSION_INT, MAVLINK2, ...)."""
        return self.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0,
                                                 [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741, 0x5350_4C4E_4731)

    def extended_sys_state_msg(self):
        """EXTENDED_SYS_STATE: always in the air."""
        return self.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_IN_AIR)

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO):
        """Broadcast a STATUSTEXT (at most 50 characters)."""
        self.broadcast(self.mav.statustext_encode(severity, text.encode()[:50]))

    # -- reboot --------------------------------------------------------------
    def reboot(self, t: float):
        """Restart the autopilot software at sim time ``t``: clocks from 0, mission kept."""
        self.boot_t = t
        self.mav.seq = 0
        self.mode = PLANE_MODES["LOITER"]
        self.armed = False
        self.current = 0
        self.jump_counts = {}
        self.mission_state = M.MISSION_STATE_NOT_STARTED
        self._enter_orbit_here()
        self._update_mission_state()

    # -- incoming messages --------------------------------------------------
    def handle(self, link, m) -> None:
        """Act on one message from ``link`` (replies go to that link only)."""
        self.stats["rx_messages"] += 1
        t = m.get_type()
        fn = getattr(self, "_on_" + t, None)
        if fn is not None:
            fn(link, m)

    def _targets_us(self, m) -> bool:
        ts = getattr(m, "target_system", 1)
        tc = getattr(m, "target_component", 1)
        return ts in (0, 1) and tc in (0, 1)

    # commands
    def _ack(self, link, m, cmd, result):
        link.send(self.mav.command_ack_encode(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _on_COMMAND_LONG(self, link, m):
        if not self._targets_us(m):
            return
        self._command(link, m, m.command, [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7],
                      is_int=False)

    def _on_COMMAND_INT(self, link, m):
        if not self._targets_us(m):
            return
        self._command(link, m, m.command, [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z], is_int=True)

    def _command(self, link, m, cmd, p, is_int):
        self.stats["commands"] += 1
        R = M
        res = R.MAV_RESULT_ACCEPTED
        after = None
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5 and not self.armed and self.strict and self.t - self.boot_t < ARM_DELAY_S:
                self.statustext(ARM_REFUSAL_TEXT, M.MAV_SEVERITY_CRITICAL)
                res = R.MAV_RESULT_FAILED        # ArduPlane's pre-arm checks, until EKF and GPS settle
            elif p[0] >= 0.5:
                self.armed = True
            elif int(p[1]) == FORCE_DISARM_MAGIC:
                self.armed = False
            else:
                res = R.MAV_RESULT_FAILED      # in flight: refuses, as ArduPlane does
        elif cmd == R.MAV_CMD_DO_SET_MODE:
            if not self.set_mode(int(p[1])):
                res = R.MAV_RESULT_FAILED
        elif cmd == R.MAV_CMD_MISSION_START:
            if len(self.missions[0]) <= 1:
                res = R.MAV_RESULT_FAILED
            else:
                first = int(p[0]) if p[0] >= 1 else 1
                self.current = min(first, len(self.missions[0]) - 1)
                self.mission_state = R.MISSION_STATE_ACTIVE
                self.set_mode(PLANE_MODES["AUTO"])
        elif cmd == R.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not self._set_current(int(p[0])):
                res = R.MAV_RESULT_DENIED
        elif cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.set_mode(PLANE_MODES["RTL"])
        elif cmd == R.MAV_CMD_NAV_LOITER_UNLIM:
            self.set_mode(PLANE_MODES["LOITER"])
        elif cmd in (R.MAV_CMD_REQUEST_MESSAGE, R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = int(p[0]) if cmd == R.MAV_CMD_REQUEST_MESSAGE else R.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            after = self._requested(mid)
            if after is None:
                res = R.MAV_RESULT_UNSUPPORTED
        elif cmd == R.MAV_CMD_GET_HOME_POSITION:
            after = self.home_msg()
        elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            # per link, as ArduPilot does; only ever slower than the world's rate (or off):
            # the world file sets the sensors, a client may thin its own stream
            mid, us = int(p[0]), p[1]
            if self.strict and 0 < us < MIN_INTERVAL_S * 1e6:
                link.send(self.mav.statustext_encode(
                    M.MAV_SEVERITY_WARNING, f"Requested rate for message ID {mid} too fast.".encode()[:50]))
                res = R.MAV_RESULT_DENIED
            elif us == 0:
                # back to the port's default: ArduPlane's MAVn_ rate when strict, else the world's
                if self.strict and mid in STRICT_DEFAULT_INTERVALS:
                    link.intervals[mid] = STRICT_DEFAULT_INTERVALS[mid]
                else:
                    link.intervals.pop(mid, None)
            else:
                link.intervals[mid] = -1.0 if us < 0 else us / 1e6
        elif cmd == R.MAV_CMD_DO_SET_HOME:
            if p[0] >= 0.5:
                self.home = (self.vehicle.s.x, self.vehicle.s.y)
            else:
                lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
                self.home = self.to_enu(lat, lon)
            self.home_geo = self.to_geo(*self.home, 0.0)
            after = self.home_msg()
        elif cmd == R.MAV_CMD_DO_REPOSITION:
            lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
            if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
                res = R.MAV_RESULT_DENIED
            else:
                self.guided_point = self.to_enu(lat, lon)
                self.mode = -1
                self.set_mode(PLANE_MODES["GUIDED"])
        elif cmd == R.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 1:
                link.request_reboot = True
            else:
                res = R.MAV_RESULT_UNSUPPORTED
        elif cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            res = R.MAV_RESULT_ACCEPTED if p[1] <= 0 else R.MAV_RESULT_UNSUPPORTED
        else:
            res = R.MAV_RESULT_UNSUPPORTED
        self._ack(link, m, cmd, res)
        if after is not None:
            link.send(after)

    def _requested(self, mid):
        table = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version_msg,
                 M.MAVLINK_MSG_ID_HOME_POSITION: self.home_msg,
                 M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_msg,
                 M.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat_msg,
                 M.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current_msg,
                 M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state_msg,
                 M.MAVLINK_MSG_ID_VFR_HUD: self.vfr_hud_msg}
        fn = table.get(mid)
        return fn() if fn else None

    def default_intervals(self) -> dict:
        """A new link's message intervals (s, -1 off): ArduPlane's port defaults when strict,
        else none (every stream at the world's rate)."""
        return dict(STRICT_DEFAULT_INTERVALS) if self.strict else {}

    def _on_REQUEST_DATA_STREAM(self, link, m):
        """ArduPilot's stream groups at ``req_message_rate`` Hz on this link (0 or stop: off).
        The world's sensor rate stays the ceiling."""
        if not self._targets_us(m):
            return
        names = STREAM_GROUPS.get(m.req_stream_id)
        if names is None:
            return
        off = m.start_stop == 0 or m.req_message_rate == 0
        for n in names:
            link.intervals[getattr(M, f"MAVLINK_MSG_ID_{n}")] = -1.0 if off else 1.0 / m.req_message_rate

    def _on_SET_MODE(self, link, m):
        if m.target_system in (0, 1):
            self.set_mode(int(m.custom_mode))

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.missions[0]):
            return False
        self.current = max(seq, 1)
        self.jump_counts = {}
        if self.mission_state == M.MISSION_STATE_COMPLETE:
            self.mission_state = M.MISSION_STATE_ACTIVE if self.mode == PLANE_MODES["AUTO"] else \
                M.MISSION_STATE_PAUSED
        if self.mode == PLANE_MODES["AUTO"]:
            self._start_item(self.current)
        self._update_mission_state()
        self.broadcast(self._mission_current_msg())
        return True

    def _on_MISSION_SET_CURRENT(self, link, m):
        if self._targets_us(m) and not self._set_current(int(m.seq)):
            link.send(self.mav.statustext_encode(M.MAV_SEVERITY_WARNING, b"Mission set current: bad seq"))

    def _on_TIMESYNC(self, link, m):
        if m.tc1 == 0:
            link.send(self.mav.timesync_encode(int(self.boot_us() * 1000), m.ts1))

    def _on_PARAM_REQUEST_LIST(self, link, m):
        if self._targets_us(m):
            for name in self.params:
                link.send(self._param_value_msg(name))

    def _on_PARAM_REQUEST_READ(self, link, m):
        if not self._targets_us(m):
            return
        names = list(self.params)
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if m.param_index >= 0:
            if m.param_index < len(names):
                link.send(self._param_value_msg(names[m.param_index]))
        elif pid in self.params:
            link.send(self._param_value_msg(pid))

    def _on_PARAM_SET(self, link, m):
        if not self._targets_us(m):
            return
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if pid not in self.params or pid == "MIS_TOTAL":
            return          # ArduPilot ignores unknown names (the GCS times out)
        val = float(m.param_value)
        if pid == "ROLL_LIMIT_DEG":
            val = min(max(val, 5.0), math.degrees(self.w.vehicle.max_bank))
            self.vehicle.max_bank = math.radians(val)
        if pid == "WP_LOITER_RAD":
            val = max(val, self.w.vehicle.min_turn_radius)
        self.params[pid][0] = val
        link.send(self._param_value_msg(pid))

    # -- mission protocol ----------------------------------------------------
    def mission_items_for_download(self, mtype: int) -> list[Item]:
        """The stored items of one type as ArduPlane gives them back: item 0 is the current
        home (frame GLOBAL, not current); NAV_WAYPOINT without hold time (param1 0), its
        acceptance radius and pass-by distance in whole metres up to 255; strict: INT frames
        reported as their float frames."""
        items = list(self.missions.get(mtype, []))
        if mtype != M.MAV_MISSION_TYPE_MISSION or not items:
            return items
        lat, lon, alt = self.home_geo
        items[0] = replace(items[0], frame=M.MAV_FRAME_GLOBAL, current=0, x=int(round(lat * 1e7)),
                           y=int(round(lon * 1e7)), z=alt)
        for i, it in enumerate(items):
            if it.command == M.MAV_CMD_NAV_WAYPOINT:
                it = replace(it, param1=0.0, param2=_wp_byte(it.param2), param3=_wp_byte(it.param3))
            if self.strict and it.frame in FLOAT_FRAME:
                it = replace(it, frame=FLOAT_FRAME[it.frame])
            items[i] = it
        return items

    def _mack(self, link, m, result, mtype):
        link.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result, mtype))

    def _on_MISSION_REQUEST_LIST(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        if mtype not in self.missions:
            self._mack(link, m, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        # the peer has moved on to another transfer: it had our final ACK
        link.pending_acks = []
        link.send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                len(self.missions[mtype]), mtype))

    def _on_MISSION_REQUEST_PARTIAL_LIST(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        items = self.mission_items_for_download(mtype) if mtype in self.missions else []
        end = len(items) - 1 if m.end_index < 0 else min(m.end_index, len(items) - 1)
        if m.start_index < 0 or m.start_index > end:
            self._mack(link, m, M.MAV_MISSION_ERROR, mtype)
            return
        for seq in range(m.start_index, end + 1):
            link.send(self._item_msg(items[seq], m, True))

    def _item_msg(self, it: Item, m, as_int: bool):
        ts, tc = m.get_srcSystem(), m.get_srcComponent()
        cur = it.current      # as stored: a download gives back what was uploaded
        if as_int:
            return self.mav.mission_item_int_encode(ts, tc, it.seq, it.frame, it.command, cur, it.autocontinue,
                                                    it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                                                    it.z, it.mission_type)
        g = it.frame in GLOBAL_FRAMES
        return self.mav.mission_item_encode(ts, tc, it.seq, it.frame, it.command, cur, it.autocontinue,
                                            it.param1, it.param2, it.param3, it.param4,
                                            it.x / 1e7 if g else float(it.x), it.y / 1e7 if g else float(it.y),
                                            it.z, it.mission_type)

    def _download_request(self, link, m, as_int):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        up = link.uploads.get(mtype)
        if up is not None:
            return     # a request from a peer that is also uploading to us: not ours to answer
        items = self.mission_items_for_download(mtype) if mtype in self.missions else []
        if not 0 <= m.seq < len(items):
            self._mack(link, m, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        link.send(self._item_msg(items[m.seq], m, as_int))

    def _on_MISSION_REQUEST_INT(self, link, m):
        self._download_request(link, m, True)

    def _on_MISSION_REQUEST(self, link, m):
        self._download_request(link, m, False)

    def _on_MISSION_CLEAR_ALL(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        if mtype == M.MAV_MISSION_TYPE_ALL:
            for k in self.missions:
                self.missions[k] = []
        elif mtype in self.missions:
            self.missions[mtype] = []
        else:
            self._mack(link, m, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        link.uploads.pop(mtype, None)
        if mtype in (0, M.MAV_MISSION_TYPE_ALL):
            self.current = 0
            self.mission_state = M.MISSION_STATE_NO_MISSION
            if self.mode == PLANE_MODES["AUTO"]:
                self._enter_orbit_here()
        self._sync_totals()
        self._mack(link, m, M.MAV_MISSION_ACCEPTED, mtype)

    def _sync_totals(self):
        self.params["MIS_TOTAL"][0] = float(len(self.missions[0]))
        self.params["FENCE_TOTAL"][0] = float(len(self.missions[1]))
        self.params["RALLY_TOTAL"][0] = float(len(self.missions[2]))

    def _on_MISSION_COUNT(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        if mtype not in self.missions:
            self._mack(link, m, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        # a new transfer, of any type: the peer had our last final ACK (repeated
        # into the next transfer, a mission ACK broke MAVSDK's geofence upload
        # that followed it within 120 ms: PROTOCOL_ERROR, 1 run in 5)
        link.pending_acks = []
        if m.count > CAPACITY[mtype]:
            self._mack(link, m, M.MAV_MISSION_NO_SPACE, mtype)
            return
        if m.count == 0:
            link.uploads.pop(mtype, None)
            self._commit(link, m, mtype, [], 0)
            return
        now = self.now()
        old = link.uploads.get(mtype)
        if old is not None and old.count == m.count and old.next_seq == 0 and old.start == 0:
            # the peer resent its count: our first request was lost
            self._request_next(link, old, m.get_srcSystem(), m.get_srcComponent())
            return
        up = MissionUpload(mtype, m.count, 0, {}, 0, link.prefers_int and not self.plain_requests, now, now, 0)
        up.peer = (m.get_srcSystem(), m.get_srcComponent())
        link.uploads[mtype] = up
        self._request_next(link, up, *up.peer)

    def _on_MISSION_WRITE_PARTIAL_LIST(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        items = self.missions.get(mtype)
        if items is None:
            self._mack(link, m, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        end = m.end_index if m.end_index >= 0 else m.start_index
        if not (0 <= m.start_index <= end < len(items)):
            self._mack(link, m, M.MAV_MISSION_ERROR, mtype)
            return
        link.pending_acks = []            # a new transfer: see _on_MISSION_COUNT
        now = self.now()
        up = MissionUpload(mtype, end - m.start_index + 1, m.start_index, {}, m.start_index,
                           link.prefers_int and not self.plain_requests, now, now, 0)
        up.peer = (m.get_srcSystem(), m.get_srcComponent())
        link.uploads[mtype] = up
        self._request_next(link, up, *up.peer)

    def _request_next(self, link, up, ts, tc):
        up.last_tx = self.now()
        if up.use_int:
            link.send(self.mav.mission_request_int_encode(ts, tc, up.next_seq, up.mission_type))
        else:
            link.send(self.mav.mission_request_encode(ts, tc, up.next_seq, up.mission_type))

    def _on_MISSION_ITEM_INT(self, link, m):
        self._upload_item(link, m)

    def _on_MISSION_ITEM(self, link, m):
        link.prefers_int = False
        self._upload_item(link, m)

    def _upload_item(self, link, m):
        if not self._targets_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        up = link.uploads.get(mtype)
        if up is None:
            done = link.completed.get(mtype)
            if done is not None and m.seq == done[0] and self.now() - done[2] < TRANSFER_GIVE_UP_S:
                # the peer resent its last item: our MISSION_ACK was lost, say it again
                self._mack(link, m, done[1], mtype)
                return
            if m.current == 2 and mtype == 0:
                self._guided_item(link, m)
            elif m.current == 3 and mtype == 0:
                self._mack(link, m, M.MAV_MISSION_ACCEPTED, mtype)   # alt change: constant-altitude stub
            return
        if m.seq != up.next_seq:
            if m.seq < up.next_seq:
                return        # a duplicate of one we have: our request for the next is on its way
            self._request_next(link, up, *up.peer)
            return
        now = self.now()
        link.note_turnaround(now - up.last_tx)
        up.items[m.seq] = item_from_msg(m)
        up.next_seq += 1
        up.last_progress = now
        up.retries = 0
        if up.next_seq < up.start + up.count:
            self._request_next(link, up, *up.peer)
            return
        del link.uploads[mtype]
        if up.start == 0:
            new = [replace(up.items[i], seq=i, mission_type=mtype) for i in range(up.count)]
        else:
            new = list(self.missions[mtype])
            for i, it in up.items.items():
                new[i] = replace(it, seq=i, mission_type=mtype)
        self._commit(link, m, mtype, new, up.count)

    def _commit(self, link, m, mtype, new, count):
        bad = self._validate(new, mtype)
        link.completed[mtype] = (m.seq if count else -1,
                                 M.MAV_MISSION_ACCEPTED if bad is None else bad, self.now())
        if bad is not None:
            self._mack(link, m, bad, mtype)
            return
        self.missions[mtype] = new
        self._sync_totals()
        self.stats["uploads"] += 1
        self._mack(link, m, M.MAV_MISSION_ACCEPTED, mtype)
        now = self.now()
        link.pending_acks = [p for p in link.pending_acks if p[2] != mtype] + [
            (now + d, (m.get_srcSystem(), m.get_srcComponent()), mtype) for d in ACK_REPEATS_S]
        if mtype == 0:
            self.jump_counts = {}
            n = len(new)
            if n <= 1:
                self.current = 0
                self.mission_state = M.MISSION_STATE_NO_MISSION
                if self.mode == PLANE_MODES["AUTO"]:
                    self._enter_orbit_here()
            else:
                if not 1 <= self.current < n:
                    self.current = 1
                if self.mission_state in (M.MISSION_STATE_COMPLETE, M.MISSION_STATE_NO_MISSION):
                    self.mission_state = M.MISSION_STATE_NOT_STARTED
                if self.mode == PLANE_MODES["AUTO"]:
                    # accepted while flying: carry on with the current item of the new mission
                    self.mission_state = M.MISSION_STATE_ACTIVE
                    self._start_item(self.current)
                self._update_mission_state()
            self.statustext("Flight plan received")
            self.broadcast(self._mission_current_msg())

    def _validate(self, items, mtype):
        for it in items:
            if it.frame in GLOBAL_FRAMES and not (it.x == 0 and it.y == 0):
                if not (-900_000_000 <= it.x <= 900_000_000 and -1_800_000_000 <= it.y <= 1_800_000_000):
                    return M.MAV_MISSION_INVALID_PARAM5_X if abs(it.x) > 900_000_000 else M.MAV_MISSION_INVALID_PARAM6_Y
            if not all(math.isfinite(v) or math.isnan(v) for v in (it.param1, it.param2, it.param3, it.param4)):
                return M.MAV_MISSION_INVALID_PARAM1
            if not math.isfinite(it.z):
                return M.MAV_MISSION_INVALID_PARAM7
        return None

    def _guided_item(self, link, m):
        it = item_from_msg(m)
        self.guided_point = self._item_xy(it)
        self.mode = -1
        self.set_mode(PLANE_MODES["GUIDED"])
        self._mack(link, m, M.MAV_MISSION_ACCEPTED, 0)

    def _on_MISSION_ACK(self, link, m):
        pass   # the end of a download: nothing to release (downloads are stateless)

    def poll_transfers(self, link) -> None:
        """Re-request overdue items on ``link``; give a stalled upload up (wall clock)."""
        now = self.now()
        if link.pending_acks:
            due = [p for p in link.pending_acks if p[0] <= now]
            link.pending_acks = [p for p in link.pending_acks if p[0] > now]
            for _, peer, mtype in due:
                link.send(self.mav.mission_ack_encode(peer[0], peer[1], M.MAV_MISSION_ACCEPTED, mtype))
        for mtype, up in list(link.uploads.items()):
            if now - up.last_progress > TRANSFER_GIVE_UP_S:
                del link.uploads[mtype]
                self.stats["uploads_failed"] += 1
                link.send(self.mav.mission_ack_encode(up.peer[0], up.peer[1],
                                                      M.MAV_MISSION_OPERATION_CANCELLED, mtype))
            elif now - up.last_tx > link.retry_interval():
                up.retries += 1
                self.stats["upload_retries"] += 1
                self._request_next(link, up, *up.peer)


def _wp_byte(v: float) -> float:
    """A NAV_WAYPOINT metre value as ArduPlane stores it: truncated to 0..255."""
    if not math.isfinite(v) or v <= 0:
        return 0.0
    return float(min(WP_BYTE_MAX, int(v)))
