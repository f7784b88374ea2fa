"""The messages the autopilot streams, encoded from its state.

MAVLink's conventions are applied here and nowhere else in the stub: NED and
FRD frames, yaw clockwise from north, lat/lon as 1e7 integers, cm, mm, cdeg,
milli-g. The stub's own state is ENU metres and radians counter-clockwise
from east (see sitl_stub.vehicle).

The module functions encode given values; :class:`Telemetry` owns the
sensors and samples them from the vehicle's true state.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.modes import GUIDED_FLAG_MODES
from sitl_stub.sensors import Gps, Imu, Laser, ned_yaw
from sitl_stub.world import GRAVITY

__all__ = ["BootClock", "Telemetry", "heartbeat", "mission_current", "statustext",
           "GPS_LAG_S", "STRICT_IMU_MESSAGES", "UINT16_MAX"]

M = mavlink
UINT16_MAX = 65535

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
#: strict: GPS_RAW_INT carries the fix of this long ago, stamped with its own time (measured
#: median 0.156 s behind ATTITUDE.time_boot_ms)
GPS_LAG_S = 0.15
#: strict: the IMU messages ArduPlane sends (HIGHRES_IMU only when asked for)
STRICT_IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU2", "HIGHRES_IMU")
#: MISSION_CURRENT.mission_mode: flying the mission, or it is suspended (another mode)
MISSION_MODE_ACTIVE = 1
MISSION_MODE_SUSPENDED = 2


@dataclass
class BootClock:
    """The autopilot's clock: sim time ``t`` (s) and the sim time of its last boot."""

    t: float = 0.0
    boot_t: float = 0.0

    def boot_ms(self) -> int:
        """Sim time since the autopilot's boot (ms), MAVLink ``time_boot_ms``."""
        return int(round((self.t - self.boot_t) * 1000))

    def boot_us(self) -> int:
        """Sim time since the autopilot's boot (us), MAVLink ``time_usec``."""
        return int(round((self.t - self.boot_t) * 1e6))


# -- the autopilot's state -----------------------------------------------------
def heartbeat(mav, mode: int, armed: bool):
    """HEARTBEAT: fixed wing, ArduPilot, ArduPlane custom ``mode`` number, armed flag."""
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    if mode in GUIDED_FLAG_MODES:
        base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    return mav.heartbeat_encode(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                int(mode), M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY)


def mission_current(mav, seq: int, n_items: int, state: int, active: bool):
    """MISSION_CURRENT: item ``seq`` of a plan of ``n_items`` (home included), MISSION_STATE
    ``state``; ``active``: AUTO is flying it."""
    total = n_items - 1 if n_items > 1 else UINT16_MAX
    return mav.mission_current_encode(seq, total, state,
                                      MISSION_MODE_ACTIVE if active else MISSION_MODE_SUSPENDED)


def statustext(mav, text: str, severity: int = M.MAV_SEVERITY_INFO):
    """STATUSTEXT of ``text`` cut to the 50 characters the message holds."""
    return mav.statustext_encode(severity, text.encode()[:50])


def sys_status(mav, gps_ok: bool, bad_frames: int):
    """SYS_STATUS; GPS health off during an outage; errors_comm = bad frames received."""
    health = SYS_SENSORS if gps_ok else SYS_SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS
    errs = min(bad_frames, UINT16_MAX)
    return mav.sys_status_encode(SYS_SENSORS, SYS_SENSORS, health, 250, 12600, 800, 80, 0,
                                 errs, 0, 0, 0, 0)


def home_position(mav, home_enu, home_geo, time_usec: int):
    """HOME_POSITION (1e7 deg, mm AMSL; local x north, y east, m) of home at ``home_enu``
    (ENU m) = ``home_geo`` (lat, lon deg, alt m AMSL)."""
    lat, lon, alt = home_geo
    return mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                    home_enu[1], home_enu[0], 0.0, [1.0, 0.0, 0.0, 0.0],
                                    0.0, 0.0, 0.0, time_usec)


def autopilot_version(mav):
    """AUTOPILOT_VERSION with the capabilities the stub really has (MISSION_INT, MAVLINK2, ...)."""
    return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0,
                                        [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741, 0x5350_4C4E_4731)


def extended_sys_state(mav):
    """EXTENDED_SYS_STATE: always in the air."""
    return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_IN_AIR)


class Telemetry:
    """Every message the autopilot streams, from the vehicle's true state and its sensors.

    Owns the IMU, GPS and laser (their noise draws from ``rng``). Reads the
    ``navigator`` (mode, arming, home, mission) and ``stats`` (bad frames)
    without changing them. ``to_geo(x, y, up)`` gives (lat, lon deg, alt m
    AMSL) of an ENU point. ``strict``: ArduPlane's IMU messages and GPS lag.
    """

    def __init__(self, mav, world, vehicle, rng, clock: BootClock, to_geo, navigator, stats: dict,
                 strict: bool = False):
        self.mav = mav
        self.vehicle = vehicle
        self.rng = rng
        self.clock = clock
        self.to_geo = to_geo
        self.navigator = navigator
        self.stats = stats
        self.strict = strict
        # built in this order so that their noise draws from rng keep their order
        self.imu = Imu(world.sensors.imu, rng)
        self.gps = Gps(world.sensors.gps, rng)
        self.laser = Laser(world.sensors.laser, world.shapes, rng)
        self.alt0 = world.origin[2]
        #: flight altitude (m above the origin), held constant
        self.alt = world.vehicle.altitude
        #: (sim t, x, y, vx, vy) of the last steps, for the strict GPS lag
        self._hist = deque(maxlen=128)

    def record(self, t: float) -> None:
        """Keep the vehicle's state at sim time ``t`` (s) for the lagged GPS fix (strict only)."""
        if self.strict:
            s = self.vehicle.s
            self._hist.append((t, s.x, s.y) + tuple(self.vehicle.velocity))

    # -- the autopilot's state ---------------------------------------------------
    def heartbeat_msg(self):
        """HEARTBEAT of the current mode and arming."""
        return heartbeat(self.mav, self.navigator.mode, self.navigator.armed)

    def sys_status_msg(self, gps_ok: bool):
        """SYS_STATUS; GPS health off while ``gps_ok`` is False."""
        return sys_status(self.mav, gps_ok, self.stats["bad_frames"])

    def mission_current_msg(self):
        """MISSION_CURRENT of the mission executor."""
        return self.navigator.mission_current_msg()

    def home_msg(self):
        """HOME_POSITION of the current home."""
        nav = self.navigator
        return home_position(self.mav, nav.home, nav.home_geo, self.clock.boot_us())

    def system_time_msg(self, unix_epoch: float):
        """SYSTEM_TIME: unix time = ``unix_epoch`` (s) + sim time; boot time in ms."""
        return self.mav.system_time_encode(int((unix_epoch + self.clock.t) * 1e6), self.clock.boot_ms())

    def autopilot_version_msg(self):
        """AUTOPILOT_VERSION (see :func:`autopilot_version`)."""
        return autopilot_version(self.mav)

    def extended_sys_state_msg(self):
        """EXTENDED_SYS_STATE (see :func:`extended_sys_state`)."""
        return extended_sys_state(self.mav)

    def requested(self, msg_id: int):
        """The message MAV_CMD_REQUEST_MESSAGE asks for by id, or None if the stub does not send it."""
        table = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version_msg,
                 M.MAVLINK_MSG_ID_HOME_POSITION: self.home_msg,
                 M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_msg,
                 M.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat_msg,
                 M.MAVLINK_MSG_ID_MISSION_CURRENT: self.mission_current_msg,
                 M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state_msg,
                 M.MAVLINK_MSG_ID_VFR_HUD: self.vfr_hud_msg}
        fn = table.get(msg_id)
        return fn() if fn else None

    # -- the vehicle's state -------------------------------------------------------
    def attitude_msg(self, noise_rad: float):
        """ATTITUDE (rad, rad/s; NED/FRD): roll = bank, pitch 0, yaw clockwise from north,
        each with Gaussian noise of ``noise_rad`` (1-sigma, rad)."""
        s = self.vehicle.s
        n = self.rng.normal(0.0, noise_rad, 3) if noise_rad > 0 else (0.0, 0.0, 0.0)
        return self.mav.attitude_encode(self.clock.boot_ms(), s.phi + n[0], 0.0 + n[1],
                                        ned_yaw(s.psi + n[2]), s.phi_dot, 0.0, -s.psi_dot)

    def imu_msgs(self) -> list:
        """One IMU sample in each of the world's IMU messages (body FRD, specific force with
        gravity; HIGHRES_IMU SI units, the scaled/raw ones in milli-g and milli-rad/s, as
        ArduPilot sends them)."""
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
                out.append(self.mav.raw_imu_encode(self.clock.boot_us(), *mg, *mr, 200, 0, 400, 0, 2500))
            else:
                enc = {"SCALED_IMU": self.mav.scaled_imu_encode, "SCALED_IMU2": self.mav.scaled_imu2_encode,
                       "SCALED_IMU3": self.mav.scaled_imu3_encode}[name]
                out.append(enc(self.clock.boot_ms(), *mg, *mr, 200, 0, 400, 2500))
        return out

    def _highres(self, a, g):
        alt = self.alt0 + self.alt
        # pressure at altitude from the standard atmosphere (hPa)
        press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        return self.mav.highres_imu_encode(self.clock.boot_us(), a[0], a[1], a[2], g[0], g[1], g[2],
                                           0.2, 0.0, 0.4, press, 0.5 * 1.225 * self.vehicle.airspeed**2 / 100,
                                           alt, 25.0, 0x1FFF, 0)

    def gps_msg(self, dt: float, glitch, outage: bool):
        """GPS_RAW_INT (1e7 deg, mm, cm/s, cdeg): truth + error (+ ``glitch`` offset, ENU m),
        or no fix during an ``outage``; ``dt`` (s) since the last fix drives the error's drift."""
        s = self.vehicle.s
        gp = self.gps.p
        t = self.clock.t
        t_fix, x, y, (vx, vy) = t, s.x, s.y, self.vehicle.velocity
        if self.strict and self._hist:
            # the newest fix is GPS_LAG_S old, and says so in its time_usec
            t_fix, x, y, vx, vy = next((h for h in self._hist if h[0] >= t - GPS_LAG_S - 1e-9),
                                       self._hist[-1])
        usec = max(0, int(round((t_fix - self.clock.boot_t) * 1e6)))   # a fix from before a reboot: 0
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
        return self.mav.global_position_int_encode(self.clock.boot_ms(), int(round(lat * 1e7)),
                                                   int(round(lon * 1e7)), int(round(alt * 1000)),
                                                   int(round(self.alt * 1000)),
                                                   int(round(vy * 100)), int(round(vx * 100)), 0, hdg)

    def vfr_hud_msg(self):
        """VFR_HUD: airspeed, ground speed (m/s), heading (compass deg), altitude AMSL (m)."""
        s = self.vehicle.s
        vx, vy = self.vehicle.velocity
        hdg = int(round(math.degrees(ned_yaw(s.psi)) % 360.0)) % 360
        return self.mav.vfr_hud_encode(self.vehicle.airspeed, math.hypot(vx, vy), hdg, 45,
                                       self.alt0 + self.alt, 0.0)

    def laser_msg(self):
        """OBSTACLE_DISTANCE: one scan from the true pose (cm, body FRD, clockwise sectors)."""
        s = self.vehicle.s
        lp = self.laser.p
        d = self.laser.scan_cm(s.x, s.y, s.psi)
        return self.mav.obstacle_distance_encode(self.clock.boot_us(), M.MAV_DISTANCE_SENSOR_LASER, d,
                                                 int(round(lp.increment_deg)) if lp.increment_deg >= 1 else 1,
                                                 self.laser.min_cm, self.laser.max_cm, lp.increment_deg,
                                                 lp.angle_offset_deg, M.MAV_FRAME_BODY_FRD)
