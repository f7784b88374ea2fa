"""The autopilot: an ArduPlane-like MAVLink peer built from the stub's parts.

Every byte the stub sends or accepts is decided under this module (the
endpoints only move bytes). The parts:

- :mod:`sitl_stub.modes`: ArduPlane's mode numbers by name (:class:`PlaneMode`);
- :mod:`sitl_stub.navigator`: what each mode flies, arming, home and the
  mission executor;
- :mod:`sitl_stub.mission_protocol`: the mission, fence and rally stores and
  their transfers (upload, partial write, download, clear);
- :mod:`sitl_stub.telemetry`: the streamed messages, encoded from the
  vehicle's state and its sensors.

This class wires them to one vehicle and answers the commands and the
parameter protocol. HEARTBEAT says MAV_TYPE_FIXED_WING,
MAV_AUTOPILOT_ARDUPILOTMEGA, system 1 component 1.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pymap3d

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub import telemetry
from sitl_stub.mission_protocol import (ACK_REPEATS_S, GLOBAL_FRAMES, ITEM_RETRY_MAX_S, ITEM_RETRY_MIN_S,
                                        TRANSFER_GIVE_UP_S, Item, MissionProtocols, MissionUpload,
                                        item_from_msg, route_items, targets_us)
from sitl_stub.modes import MODE_NAMES, ORBIT_MODES, PLANE_MODES, WINGS_LEVEL_MODES, PlaneMode
from sitl_stub.navigator import LOITER_CAPTURE_M, Navigator, NavTarget
from sitl_stub.telemetry import GPS_LAG_S, STRICT_IMU_MESSAGES, UINT16_MAX, BootClock, Telemetry
from sitl_stub.vehicle import FixedWing
from sitl_stub.world import World

__all__ = ["Autopilot", "Item", "PLANE_MODES", "PlaneMode", "MissionUpload",
           # moved to the part modules, still importable from here
           "MODE_NAMES", "WINGS_LEVEL_MODES", "ORBIT_MODES", "GLOBAL_FRAMES", "ITEM_RETRY_MAX_S",
           "ITEM_RETRY_MIN_S", "TRANSFER_GIVE_UP_S", "ACK_REPEATS_S", "GPS_LAG_S",
           "STRICT_IMU_MESSAGES", "UINT16_MAX", "LOITER_CAPTURE_M", "NavTarget", "item_from_msg",
           "ARM_DELAY_S", "FORCE_DISARM_MAGIC"]

M = mavlink

#: ArduPlane refuses to disarm in flight unless param2 carries this magic number
FORCE_DISARM_MAGIC = 21196

# ArduPlane as measured (bench/ardupilot_vs_stub.py, docs/ardupilot-vs-stub.md); the
# ``strict`` ones with ``ardupilot_strict`` (the default; off: the lenient stub).
#: strict: arming is refused this long after boot (sim s; measured 25.0-26.0 s: EKF, GPS, home)
ARM_DELAY_S = 25.0
ARM_REFUSAL_TEXT = "Arm: AHRS: waiting for home"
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


class Autopilot:
    """The simulated autopilot: one vehicle, its navigator, mission stores and telemetry.

    ``broadcast(msg)`` (to every link) is supplied by the shell (sim.py);
    replies go to ``link.send(msg)``; ``now()`` gives the wall clock (s) for
    protocol timeouts. ``plain_requests``: ask for upload items with plain
    MISSION_REQUEST, as ArduPilot does. ``strict``: ArduPlane's behaviours
    that today's service does not cope with yet (see the constants).
    """

    def __init__(self, world: World, rng: np.random.Generator, broadcast, now=time.monotonic,
                 armed: bool = True, plain_requests: bool = True, strict: bool = False):
        self.w = world
        self.plain_requests = plain_requests
        self.strict = strict
        self.rng = rng
        self.broadcast = broadcast
        self.now = now
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.vehicle = FixedWing(world.vehicle, world.wind)
        self.lat0, self.lon0, self.alt0 = world.origin
        #: flight altitude (m above the origin), held constant
        self.alt = world.vehicle.altitude
        self.clock = BootClock()
        self.params = self._default_params()
        self.stats = {"rx_messages": 0, "bad_frames": 0, "rejected_unsigned": 0, "uploads": 0,
                      "upload_retries": 0, "uploads_failed": 0, "commands": 0}
        # the give-up is read here rather than at import so that a test can shorten it
        self.missions = MissionProtocols(self.mav, now, self.stats, self.params,
                                         give_up_s=TRANSFER_GIVE_UP_S, plain_requests=plain_requests,
                                         strict=strict)
        home = (world.vehicle.start[0], world.vehicle.start[1])
        if world.preload_mission and len(world.route):
            self.missions.mission.items = route_items(self.to_geo(*home, 0.0), world.route,
                                                      self.to_geo, self.alt)
        self.navigator = Navigator(self.vehicle, world.vehicle, self.params, self.missions.mission, home,
                                   self.to_geo, self.to_enu, self.mav, broadcast, self.clock,
                                   armed=armed, strict=strict)
        self.missions.mission.executor = self.navigator
        self.telemetry = Telemetry(self.mav, world, self.vehicle, rng, self.clock, self.to_geo,
                                   self.navigator, self.stats, strict=strict)

    # -- the navigator's state, as tests and the demo read it -------------------
    @property
    def mode(self) -> PlaneMode:
        """The flight mode."""
        return self.navigator.mode

    @property
    def current(self) -> int:
        """The mission item being flown (MISSION_CURRENT.seq)."""
        return self.navigator.current

    @property
    def nav(self) -> NavTarget | None:
        """What the guidance is flying (ENU m)."""
        return self.navigator.nav

    @property
    def reached_log(self) -> list:
        """(seq, sim t s) of every MISSION_ITEM_REACHED sent."""
        return self.navigator.reached_log

    @property
    def home_geo(self) -> tuple[float, float, float]:
        """Home (lat deg, lon deg, alt m AMSL)."""
        return self.navigator.home_geo

    # -- geodesy -----------------------------------------------------------
    def to_geo(self, x: float, y: float, up: float = 0.0) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of an ENU point (m from the world's origin)."""
        lat, lon, alt = pymap3d.enu2geodetic(x, y, up, self.lat0, self.lon0, self.alt0)
        return float(lat), float(lon), float(alt)

    def to_enu(self, lat: float, lon: float) -> tuple[float, float]:
        """ENU (x, y) m of a lat/lon (deg) at the origin's altitude."""
        e, n, _ = pymap3d.geodetic2enu(lat, lon, self.alt0, self.lat0, self.lon0, self.alt0)
        return float(e), float(n)

    # -- the step, the clock, reboots -------------------------------------------
    def step(self, t: float, dt: float) -> None:
        """Advance the vehicle to sim time ``t`` (s) by ``dt`` (s)."""
        self.clock.t = t
        self.vehicle.step(dt, self.navigator.guidance())
        self.telemetry.record(t)

    def reboot(self, t: float) -> None:
        """Restart the autopilot software at sim time ``t`` (s): clocks from 0, mission kept."""
        self.clock.boot_t = t
        self.mav.seq = 0
        self.navigator.reboot()

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        """Broadcast a STATUSTEXT (at most 50 characters)."""
        self.broadcast(telemetry.statustext(self.mav, text, severity))

    # -- missions ----------------------------------------------------------------
    def mission_items_for_download(self, mtype: int) -> list[Item]:
        """The stored items of MAV_MISSION_TYPE ``mtype`` as a download returns them
        (for the mission: item 0 the current home, ArduPlane's rounding)."""
        return self.missions.items_for_download(mtype)

    def poll_transfers(self, link) -> None:
        """Re-request overdue items on ``link``; give a stalled upload up (wall clock)."""
        self.missions.poll(link)

    # -- incoming messages --------------------------------------------------
    def handle(self, link, m) -> None:
        """Act on one message from ``link`` (replies go to that link only)."""
        self.stats["rx_messages"] += 1
        if self.missions.handle(link, m):
            return
        fn = getattr(self, "_on_" + m.get_type(), None)
        if fn is not None:
            fn(link, m)

    def _on_COMMAND_LONG(self, link, m):
        if not targets_us(m):
            return
        self._command(link, m, m.command, [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7],
                      is_int=False)

    def _on_COMMAND_INT(self, link, m):
        if not targets_us(m):
            return
        self._command(link, m, m.command, [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z], is_int=True)

    def _command(self, link, m, cmd, p, is_int):
        """One MAV_CMD with params ``p`` (p[4], p[5]: lat, lon as 1e7 ints if ``is_int``, else
        degrees); answered with COMMAND_ACK, then any message it asked for."""
        self.stats["commands"] += 1
        nav = self.navigator
        res = M.MAV_RESULT_ACCEPTED
        after = None
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5 and not nav.armed and self.strict and self.clock.t - self.clock.boot_t < ARM_DELAY_S:
                self.statustext(ARM_REFUSAL_TEXT, M.MAV_SEVERITY_CRITICAL)
                res = M.MAV_RESULT_FAILED        # ArduPlane's pre-arm checks, until EKF and GPS settle
            elif p[0] >= 0.5:
                nav.armed = True
            elif int(p[1]) == FORCE_DISARM_MAGIC:
                nav.armed = False
            else:
                res = M.MAV_RESULT_FAILED      # in flight: refuses, as ArduPlane does
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if not nav.set_mode(int(p[1])):
                res = M.MAV_RESULT_FAILED
        elif cmd == M.MAV_CMD_MISSION_START:
            if not nav.start_mission(p[0]):
                res = M.MAV_RESULT_FAILED
        elif cmd == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not nav.set_current(int(p[0])):
                res = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            nav.set_mode(PlaneMode.RTL)
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            nav.set_mode(PlaneMode.LOITER)
        elif cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = int(p[0]) if cmd == M.MAV_CMD_REQUEST_MESSAGE else M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            after = self.telemetry.requested(mid)
            if after is None:
                res = M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            after = self.telemetry.home_msg()
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(link, int(p[0]), p[1])
        elif cmd == M.MAV_CMD_DO_SET_HOME:
            if p[0] >= 0.5:
                nav.set_home((self.vehicle.s.x, self.vehicle.s.y))
            else:
                lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
                nav.set_home(self.to_enu(lat, lon))
            after = self.telemetry.home_msg()
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            lat, lon = (p[4] / 1e7, p[5] / 1e7) if is_int else (p[4], p[5])
            if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
                res = M.MAV_RESULT_DENIED
            else:
                nav.go_to(self.to_enu(lat, lon))
        elif cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 1:
                link.request_reboot = True
            else:
                res = M.MAV_RESULT_UNSUPPORTED
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            res = M.MAV_RESULT_ACCEPTED if p[1] <= 0 else M.MAV_RESULT_UNSUPPORTED
        else:
            res = M.MAV_RESULT_UNSUPPORTED
        link.send(self.mav.command_ack_encode(cmd, res, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        if after is not None:
            link.send(after)

    def _set_interval(self, link, mid: int, us: float) -> int:
        # per link, as ArduPilot does; only ever slower than the world's rate (or off):
        # the world file sets the sensors, a client may thin its own stream
        if self.strict and 0 < us < MIN_INTERVAL_S * 1e6:
            link.send(telemetry.statustext(self.mav, f"Requested rate for message ID {mid} too fast.",
                                           M.MAV_SEVERITY_WARNING))
            return M.MAV_RESULT_DENIED
        if us == 0:
            # back to the port's default: ArduPlane's MAVn_ rate when strict, else the world's
            if self.strict and mid in STRICT_DEFAULT_INTERVALS:
                link.intervals[mid] = STRICT_DEFAULT_INTERVALS[mid]
            else:
                link.intervals.pop(mid, None)
        else:
            link.intervals[mid] = -1.0 if us < 0 else us / 1e6
        return M.MAV_RESULT_ACCEPTED

    def default_intervals(self) -> dict:
        """A new link's message intervals (s, -1 off): ArduPlane's port defaults when strict,
        else none (every stream at the world's rate)."""
        return dict(STRICT_DEFAULT_INTERVALS) if self.strict else {}

    def _on_REQUEST_DATA_STREAM(self, link, m):
        """ArduPilot's stream groups at ``req_message_rate`` Hz on this link (0 or stop: off).
        The world's sensor rate stays the ceiling."""
        if not targets_us(m):
            return
        names = STREAM_GROUPS.get(m.req_stream_id)
        if names is None:
            return
        off = m.start_stop == 0 or m.req_message_rate == 0
        for n in names:
            link.intervals[getattr(M, f"MAVLINK_MSG_ID_{n}")] = -1.0 if off else 1.0 / m.req_message_rate

    def _on_SET_MODE(self, link, m):
        if m.target_system in (0, 1):
            self.navigator.set_mode(int(m.custom_mode))

    def _on_MISSION_SET_CURRENT(self, link, m):
        if targets_us(m) and not self.navigator.set_current(int(m.seq)):
            link.send(telemetry.statustext(self.mav, "Mission set current: bad seq", M.MAV_SEVERITY_WARNING))

    def _on_TIMESYNC(self, link, m):
        if m.tc1 == 0:
            link.send(self.mav.timesync_encode(int(self.clock.boot_us() * 1000), m.ts1))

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

    def _on_PARAM_REQUEST_LIST(self, link, m):
        if targets_us(m):
            for name in self.params:
                link.send(self._param_value_msg(name))

    def _on_PARAM_REQUEST_READ(self, link, m):
        if not targets_us(m):
            return
        names = list(self.params)
        pid = _param_id(m)
        if m.param_index >= 0:
            if m.param_index < len(names):
                link.send(self._param_value_msg(names[m.param_index]))
        elif pid in self.params:
            link.send(self._param_value_msg(pid))

    def _on_PARAM_SET(self, link, m):
        if not targets_us(m):
            return
        pid = _param_id(m)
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


def _param_id(m) -> str:
    """A PARAM_* message's param_id as text (pymavlink gives str or NUL-padded bytes)."""
    pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
    return pid.rstrip("\x00")
