"""MAVLink message -> telemetry sample: the inbound link boundary.

Every MAVLink message the service reads is converted here (NED, yaw
clockwise from north, lat/lon in 1e7 degrees, cm, mm, milli-g,
milli-rad/s, UINT16_MAX "unknown"), with the enums, scalings and heading
conversions of ``service.conventions``; what leaves is a sample of
``service.navigation.samples`` in SI units and ENU angles.

Time: every sample's ``t`` is the message's own timestamp (``time_usec`` or
``time_boot_ms``, seconds since the autopilot booted), made continuous over
autopilot reboots (``time_boot_ms`` falling back to about zero): the decoder
keeps one timeline per system and, when the boot clock jumps back by more
than ``REBOOT_BACKJUMP_S``, shifts everything after the jump so that time
continues from where it stopped. The wall clock is never read. A
``time_usec`` that is a UNIX epoch time (GPS_RAW_INT may carry one) is
mapped onto the boot clock through SYSTEM_TIME, or, without one, through the
boot time of the last message seen.

Scaling assumptions, stated once:

- SCALED_IMU, SCALED_IMU2, SCALED_IMU3: milli-g and milli-rad/s, body FRD
  (MAVLink spec).
- RAW_IMU: the spec calls the values "raw" with no unit. ArduPilot, the only
  autopilot that streams it, fills it with the same scaling as SCALED_IMU
  (``accel * 1000 / GRAVITY_MSS`` and ``gyro * 1000``, see GCS_Common.cpp
  ``send_raw_imu``); we assume that scaling (``RAW_IMU_ASSUMED_SCALE``).
  A sender with real ADC counts would be rejected as absurd or mis-scaled.
- One gravity: ``G0`` = 9.80665 m/s^2, as ArduPilot's GRAVITY_MSS.

Several IMU streams (ArduPilot sends RAW_IMU for IMU 0 and SCALED_IMU2/3
for the others) are not mixed: the decoder passes on the best stream heard
within ``IMU_SOURCE_TIMEOUT_S`` (HIGHRES_IMU > SCALED_IMU > RAW_IMU >
SCALED_IMU2 > SCALED_IMU3) and counts the others as ``imu_secondary``.

Absurd values (NaN, inf, beyond what the sensor can report) are rejected and
counted in ``TelemetryDecoder.counters`` as ``"<TYPE>:<reason>"``; they never
reach the filter. Per-component clock offsets (a laser on a companion
computer stamping with its own clock) are not estimated: all components of
the autopilot's system are assumed to share its boot clock.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from service.conventions import (MAV_AUTOPILOT_INVALID, MAV_FRAME_BODY_FRD, MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED,
                                 cdeg_heading_to_enu, e7_to_deg, yaw_ned_to_enu)
from service.navigation.samples import (
    AirspeedSample,
    AttitudeSample,
    GlobalPositionSample,
    GpsSample,
    ImuSample,
    ScanSample,
)

__all__ = ["TelemetryDecoder", "G0", "RAW_IMU_ASSUMED_SCALE", "IMU_PRIORITY"]

#: an airspeed above this (m/s) is no fixed wing's: rejected and counted
MAX_AIRSPEED_MPS = 150.0

#: standard gravity, m/s^2 (ArduPilot's GRAVITY_MSS)
G0 = 9.80665
#: milli-g -> m/s^2, milli-rad/s -> rad/s
MG_TO_MS2 = G0 / 1000.0
MRAD_TO_RAD = 1e-3
#: RAW_IMU assumed in ArduPilot's SCALED_IMU units: (accel factor, gyro factor) to SI
RAW_IMU_ASSUMED_SCALE = (MG_TO_MS2, MRAD_TO_RAD)
#: the boot clock jumping back by more than this means the autopilot rebooted (s);
#: late samples are at most a fraction of a second old
REBOOT_BACKJUMP_S = 3.0
#: the timeline after a reboot continues this long after the last time seen (s)
REBOOT_GAP_S = 1e-3
#: a time_usec above this is a UNIX epoch time (year 2001), not a boot time (us)
EPOCH_USEC_MIN = 1_000_000_000_000_000
#: an IMU stream not heard for this long loses its place as the primary (s)
IMU_SOURCE_TIMEOUT_S = 1.0
#: preferred IMU streams, best first
IMU_PRIORITY = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3")
#: beyond what a flight IMU reports: 16 g per axis, 2000 deg/s = 35 rad/s
MAX_ACCEL_MS2 = 16.0 * G0
MAX_GYRO_RADS = 35.0
#: GPS: horizontal accuracy beyond this is not a fix (m); speed beyond this is absurd (m/s)
MAX_GPS_ACC_M = 1000.0
MAX_GPS_SPEED_MS = 300.0
#: sigma (m) = HDOP * this when a GPS gives eph but no h_acc: a user-equivalent
#: range error for a single-frequency receiver (assumption, stated)
EPH_UERE_M = 2.0
#: when a GPS gives no accuracy at all (m, m/s)
DEFAULT_H_ACC_M = 5.0
DEFAULT_VEL_ACC_MS = 0.5
UINT16_MAX = 65535
UINT8_MAX = 255
#: MAV_SENSOR_ORIENTATION 0..7: yaw 0, 45, ..., 315 deg (clockwise from forward)
HORIZONTAL_ORIENTATIONS = 8
#: stream rates are measured over windows of this much autopilot time (s)
RATE_WINDOW_S = 5.0


def _finite(*vals) -> bool:
    for v in vals:
        if not math.isfinite(v):
            return False
    return True


class _Clock:
    """One system's boot clock made continuous over reboots (seconds)."""

    __slots__ = ("offset", "last_raw", "reboots", "epoch_offset")

    def __init__(self) -> None:
        self.offset = 0.0
        self.last_raw: float | None = None
        self.reboots = 0
        #: UNIX epoch seconds minus boot seconds, once known
        self.epoch_offset: float | None = None

    def map(self, raw: float) -> tuple[float, bool]:
        """Boot seconds -> continuous timeline seconds, and whether a reboot was seen."""
        last = self.last_raw
        if last is None or raw > last:
            self.last_raw = raw
            return raw + self.offset, False
        if raw < last - REBOOT_BACKJUMP_S:
            self.offset += last - raw + REBOOT_GAP_S
            self.last_raw = raw
            self.reboots += 1
            return raw + self.offset, True
        return raw + self.offset, False


class TelemetryDecoder:
    """Stateful converter from pymavlink messages to samples.

    ``convert(msg)`` returns one sample (or None for a message that carries
    nothing for the estimator, or that was rejected; see ``counters``).
    ``system_id``: the autopilot to listen to; None locks onto the first
    system that sends an autopilot HEARTBEAT or a navigation message.
    ``events``: list of dicts ``{t, kind, ...}`` (``autopilot_reboot``).
    """

    def __init__(self, system_id: int | None = None, gps_latency_s: float = 0.0) -> None:
        self.system_id = system_id
        #: how much older a GPS_RAW_INT position is than its time stamp (s); see
        #: service.streams.gps_latency. GPS samples are stamped with the
        #: position's own time: ``time_usec - gps_latency_s``
        self.gps_latency_s = float(gps_latency_s)
        self.counters: Counter = Counter()
        self.events: list[dict] = []
        self._clock = _Clock()
        self._last_t: dict[str, float] = {}
        self._imu_primary: str | None = None
        self._imu_primary_t = -math.inf
        self._scan_geom: dict[tuple, np.ndarray] = {}
        self._untimed_gps = None
        self._rate_n: Counter = Counter()
        self._rate_t0: float | None = None
        self._rate_tmax = -math.inf
        self._rates: dict[str, float] = {}
        self._handlers = {
            "HIGHRES_IMU": self._highres_imu,
            "SCALED_IMU": self._scaled_imu,
            "SCALED_IMU2": self._scaled_imu,
            "SCALED_IMU3": self._scaled_imu,
            "RAW_IMU": self._raw_imu,
            "ATTITUDE": self._attitude,
            "GPS_RAW_INT": self._gps_raw_int,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "OBSTACLE_DISTANCE": self._obstacle_distance,
            "DISTANCE_SENSOR": self._distance_sensor,
            "HEARTBEAT": self._heartbeat,
            "SYSTEM_TIME": self._system_time,
            "VFR_HUD": self._vfr_hud,
        }

    @property
    def reboots(self) -> int:
        """Number of autopilot reboots seen (boot clock jumping back)."""
        return self._clock.reboots

    # -- entry point ----------------------------------------------------
    def convert(self, msg):
        """One pymavlink message -> sample or None (see the module docstring)."""
        mtype = msg.get_type()
        handler = self._handlers.get(mtype)
        if handler is None:
            return None
        src = msg.get_srcSystem()
        if self.system_id is None:
            if mtype == "HEARTBEAT":
                if msg.autopilot == MAV_AUTOPILOT_INVALID:
                    return None
            elif mtype == "SYSTEM_TIME":
                return None
            self.system_id = src
        elif src != self.system_id:
            self.counters["other_system"] += 1
            return None
        self.counters[mtype] += 1
        return handler(msg, mtype)

    # -- time -----------------------------------------------------------
    def _time(self, mtype: str, raw_s: float, epoch_usec: int = 0):
        """Raw message time -> timeline seconds, or None (counted) if unusable."""
        if epoch_usec:
            eo = self._clock.epoch_offset
            if eo is None:
                if self._clock.last_raw is None:
                    self.counters[mtype + ":no_time"] += 1
                    return None
                eo = self._clock.epoch_offset = epoch_usec * 1e-6 - self._clock.last_raw
            raw_s = epoch_usec * 1e-6 - eo
        if raw_s <= 0.0:
            # ArduPilot stamps GPS_RAW_INT with 0 before the first fix
            self.counters[mtype + ":no_time"] += 1
            return None
        t, rebooted = self._clock.map(raw_s)
        if rebooted:
            self.events.append({"t": t, "kind": "autopilot_reboot", "reboots": self._clock.reboots})
            self._last_t.clear()
            self._imu_primary = None
        last = self._last_t.get(mtype)
        if last is not None and t == last:
            self.counters[mtype + ":duplicate"] += 1
            return None
        self._last_t[mtype] = t
        self._count_rate(mtype, t)
        return t

    def _count_rate(self, mtype: str, t: float) -> None:
        if t > self._rate_tmax:
            self._rate_tmax = t
        t0 = self._rate_t0
        if t0 is None or t < t0 - REBOOT_BACKJUMP_S:
            self._rate_t0 = t
            self._rate_tmax = t
            self._rate_n.clear()
        elif self._rate_tmax - t0 >= RATE_WINDOW_S:
            span = self._rate_tmax - t0
            self._rates = {k: round(n / span, 2) for k, n in sorted(self._rate_n.items())}
            self._rate_n.clear()
            self._rate_t0 = self._rate_tmax
        self._rate_n[mtype] += 1

    def rates(self) -> dict[str, float]:
        """Message type -> Hz of the autopilot's clock at which new samples of it
        arrived over the last complete window of RATE_WINDOW_S (duplicates, such
        as a GPS fix sent again unchanged, not counted); {} before one window."""
        return dict(self._rates)

    def _usec_time(self, mtype: str, usec: int):
        if usec >= EPOCH_USEC_MIN:
            return self._time(mtype, 0.0, usec)
        return self._time(mtype, usec * 1e-6)

    # -- IMU ------------------------------------------------------------
    def _imu_admit(self, mtype: str, t: float) -> bool:
        """Keep only the best IMU stream heard recently."""
        prim = self._imu_primary
        if prim == mtype:
            self._imu_primary_t = t
            return True
        rank = IMU_PRIORITY.index(mtype)
        stale = t - self._imu_primary_t > IMU_SOURCE_TIMEOUT_S or t < self._imu_primary_t - REBOOT_BACKJUMP_S
        if prim is None or stale or rank < IMU_PRIORITY.index(prim):
            self._imu_primary = mtype
            self._imu_primary_t = t
            return True
        self.counters["imu_secondary"] += 1
        return False

    def _imu(self, mtype, t, ax, ay, az, gx, gy, gz):
        # one isfinite on the sum clears the common case; the sum of finite
        # values can still overflow, so a non-finite sum is checked one by one
        if not math.isfinite(ax + ay + az + gx + gy + gz) and not _finite(ax, ay, az, gx, gy, gz):
            self.counters[mtype + ":nonfinite"] += 1
            return None
        if (abs(ax) > MAX_ACCEL_MS2 or abs(ay) > MAX_ACCEL_MS2 or abs(az) > MAX_ACCEL_MS2
                or abs(gx) > MAX_GYRO_RADS or abs(gy) > MAX_GYRO_RADS or abs(gz) > MAX_GYRO_RADS):
            self.counters[mtype + ":absurd"] += 1
            return None
        if not self._imu_admit(mtype, t):
            return None
        return ImuSample(t, np.array((ax, ay, az)), np.array((gx, gy, gz)), mtype)

    def _highres_imu(self, m, mtype):
        t = self._usec_time(mtype, m.time_usec)
        if t is None:
            return None
        upd = m.fields_updated
        # bits 0-5: x/y/z acc, x/y/z gyro; 0 from senders that never set it
        if upd and (upd & 0x3F) != 0x3F:
            self.counters[mtype + ":not_updated"] += 1
            return None
        return self._imu(mtype, t, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro)

    def _scaled_imu(self, m, mtype):
        t = self._time(mtype, m.time_boot_ms * 1e-3)
        if t is None:
            return None
        return self._imu(mtype, t, m.xacc * MG_TO_MS2, m.yacc * MG_TO_MS2, m.zacc * MG_TO_MS2,
                         m.xgyro * MRAD_TO_RAD, m.ygyro * MRAD_TO_RAD, m.zgyro * MRAD_TO_RAD)

    def _raw_imu(self, m, mtype):
        t = self._usec_time(mtype, m.time_usec)
        if t is None:
            return None
        ka, kg = RAW_IMU_ASSUMED_SCALE
        return self._imu(mtype, t, m.xacc * ka, m.yacc * ka, m.zacc * ka,
                         m.xgyro * kg, m.ygyro * kg, m.zgyro * kg)

    # -- attitude -------------------------------------------------------
    def _attitude(self, m, mtype):
        t = self._time(mtype, m.time_boot_ms * 1e-3)
        if t is None:
            return None
        r, p, y = m.roll, m.pitch, m.yaw
        if not _finite(r, p, y):
            self.counters[mtype + ":nonfinite"] += 1
            return None
        if abs(r) > math.pi + 1e-3 or abs(p) > math.pi / 2 + 1e-3 or abs(y) > 2 * math.pi + 1e-3:
            self.counters[mtype + ":absurd"] += 1
            return None
        return AttitudeSample(t, r, p, yaw_ned_to_enu(y))

    # -- GPS ------------------------------------------------------------
    def _gps_raw_int(self, m, mtype):
        fix = int(m.fix_type)
        if m.time_usec == 0 and fix >= 3 and self._clock.last_raw is not None:
            # PX4 (SIH) sends GPS_RAW_INT with time_usec 0: a new fix (by its
            # content) is stamped with the newest boot time seen
            key = (m.lat, m.lon, m.alt, m.vel, m.cog)
            if key == self._untimed_gps:
                self.counters[mtype + ":duplicate"] += 1
                return None
            self._untimed_gps = key
            self.counters[mtype + ":untimed"] += 1
            t = self._time(mtype, self._clock.last_raw)
        else:
            t = self._usec_time(mtype, m.time_usec)
        if t is None:
            return None
        lat, lon = e7_to_deg(m.lat), e7_to_deg(m.lon)
        alt = m.alt * 1e-3
        if fix >= 3 and (abs(lat) > 90.0 or abs(lon) > 180.0 or (m.lat == 0 and m.lon == 0)):
            self.counters[mtype + ":absurd"] += 1
            return None
        h_acc_mm = getattr(m, "h_acc", 0)
        if h_acc_mm:
            h_acc = h_acc_mm * 1e-3
        elif m.eph != UINT16_MAX and m.eph > 0:
            h_acc = m.eph * 1e-2 * EPH_UERE_M
        else:
            h_acc = DEFAULT_H_ACC_M
        vel_acc_mm = getattr(m, "vel_acc", 0)
        v_acc = vel_acc_mm * 1e-3 if vel_acc_mm else DEFAULT_VEL_ACC_MS
        speed = m.vel * 1e-2 if m.vel != UINT16_MAX else math.nan
        course = cdeg_heading_to_enu(m.cog) if m.cog != UINT16_MAX else math.nan
        if fix >= 3 and (h_acc > MAX_GPS_ACC_M or (speed == speed and speed > MAX_GPS_SPEED_MS)):
            self.counters[mtype + ":absurd"] += 1
            return None
        sats = m.satellites_visible
        if self.gps_latency_s:
            t -= self.gps_latency_s
        return GpsSample(t, lat, lon, alt, fix, h_acc, v_acc, speed, course,
                         -1 if sats == UINT8_MAX else int(sats))

    def _global_position_int(self, m, mtype):
        t = self._time(mtype, m.time_boot_ms * 1e-3)
        if t is None:
            return None
        lat, lon = e7_to_deg(m.lat), e7_to_deg(m.lon)
        if abs(lat) > 90.0 or abs(lon) > 180.0:
            self.counters[mtype + ":absurd"] += 1
            return None
        hdg = cdeg_heading_to_enu(m.hdg) if m.hdg != UINT16_MAX else math.nan
        return GlobalPositionSample(t, lat, lon, m.alt * 1e-3, m.relative_alt * 1e-3,
                                    m.vy * 1e-2, m.vx * 1e-2, -m.vz * 1e-2, hdg)

    # -- laser ----------------------------------------------------------
    def _sector_bearings(self, n, offset_deg, inc_deg, frame) -> np.ndarray:
        key = (n, offset_deg, inc_deg, frame)
        b = self._scan_geom.get(key)
        if b is None:
            a = np.radians(offset_deg + inc_deg * np.arange(n))
            if frame == MAV_FRAME_BODY_FRD:
                b = -a  # clockwise from the nose -> counter-clockwise relative bearing
            else:
                b = np.pi / 2 - a  # clockwise from north -> ENU
            b = np.angle(np.exp(1j * b))
            b.setflags(write=False)
            if len(self._scan_geom) > 64:
                self._scan_geom.clear()
            self._scan_geom[key] = b
        return b

    def _obstacle_distance(self, m, mtype):
        t = self._usec_time(mtype, m.time_usec)
        if t is None:
            return None
        frame = getattr(m, "frame", MAV_FRAME_GLOBAL)
        if frame not in (MAV_FRAME_BODY_FRD, MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED):
            self.counters[mtype + ":frame"] += 1
            return None
        inc_f = getattr(m, "increment_f", 0.0)
        inc = inc_f if inc_f > 0 else float(m.increment)
        offset = getattr(m, "angle_offset", 0.0)
        dmin, dmax = m.min_distance, m.max_distance
        if not (_finite(inc, offset) and inc > 0 and dmax > 0 and dmin <= dmax):
            self.counters[mtype + ":absurd"] += 1
            return None
        d = np.asarray(m.distances, dtype=float)
        n = len(d)
        bearings = self._sector_bearings(n, offset, inc, frame)
        r = d * 0.01
        r[d > dmax] = np.inf            # max_distance + 1: nothing seen
        r[(d < dmin) & (d != 0)] = np.nan  # below the sensor's minimum: no reading
        r[d == UINT16_MAX] = np.nan      # unknown / unused sector
        return ScanSample(t, bearings, r, dmax * 0.01, dmin * 0.01,
                          frame != MAV_FRAME_BODY_FRD, math.nan, mtype)

    def _distance_sensor(self, m, mtype):
        t = self._time(mtype, m.time_boot_ms * 1e-3)
        if t is None:
            return None
        if m.orientation >= HORIZONTAL_ORIENTATIONS:
            self.counters[mtype + ":not_horizontal"] += 1
            return None
        dmin, dmax, d = m.min_distance, m.max_distance, m.current_distance
        if dmax <= 0 or dmin > dmax:
            self.counters[mtype + ":absurd"] += 1
            return None
        if getattr(m, "signal_quality", 0) == 1 or d == UINT16_MAX or (d < dmin and d != 0):
            rng = math.nan
        elif d > dmax:
            rng = math.inf
        else:
            rng = d * 0.01
        cov = m.covariance
        sigma = math.sqrt(cov) * 0.01 if 0 < cov < UINT8_MAX else math.nan
        b = -m.orientation * math.pi / 4
        return ScanSample(t, np.array([math.remainder(b, 2 * math.pi)]), np.array([rng]),
                          dmax * 0.01, dmin * 0.01, False, sigma, f"{mtype}:{m.id}")

    # -- air data -------------------------------------------------------
    def _vfr_hud(self, m, mtype):
        """VFR_HUD's airspeed at the newest time of this link (it has no stamp)."""
        clk = self._clock
        if clk.last_raw is None:
            self.counters[mtype + ":no_time"] += 1
            return None
        va = float(m.airspeed)
        if not math.isfinite(va) or va < 0.0 or va > MAX_AIRSPEED_MPS:
            self.counters[mtype + ":absurd"] += 1
            return None
        return AirspeedSample(clk.last_raw + clk.offset, va)

    # -- bookkeeping ----------------------------------------------------
    def _heartbeat(self, m, mtype):
        return None

    def _system_time(self, m, mtype):
        if m.time_unix_usec and m.time_boot_ms:
            self._clock.epoch_offset = m.time_unix_usec * 1e-6 - m.time_boot_ms * 1e-3
        return None
