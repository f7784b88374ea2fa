"""Synthetic flight logs for the navigation and replay tests (and benchmarks).

A fixed-wing at constant altitude and airspeed, in coordinated turns, in a
steady wind, flown by a simple lateral guidance (go to a point, orbit a
centre a given number of laps in either direction, fly straight). Sensors,
each with its own seeded noise:

- IMU at ``imu_rate`` Hz: body FRD specific force (gravity included, the
  centripetal acceleration appearing through the bank, as a real IMU in a
  coordinated turn reports it) and body rates, each averaged over its sample
  interval (a sample is the midpoint value, stamped at the interval's end),
  with constant biases and white noise; written as HIGHRES_IMU (SI units),
  or ArduPilot-style as SCALED_IMU (form "scaled") or as RAW_IMU plus a
  second IMU on SCALED_IMU2 (form "ardupilot"), in milli-g and milli-rad/s.
- ATTITUDE at ``att_rate`` Hz: the true roll, pitch and yaw with noise,
  and on request a slow roll/pitch error (first-order Gauss-Markov,
  ``att_drift`` rad sd, ``att_drift_tau`` s), as an AHRS's tilt error.
- GPS_RAW_INT at ``gps_rate`` Hz: position noise ``gps_noise`` m per axis,
  velocity noise ``gps_vel_noise`` m/s, h_acc / vel_acc as reported
  accuracies; glitches (position offsets) and outages (fix_type 1) on
  request; sent ``gps_latency`` s after its fix time, as a receiver does.
- GLOBAL_POSITION_INT (the autopilot's own estimate: truth plus noise).
- OBSTACLE_DISTANCE at ``laser_rate`` Hz: 72 sectors of ``increment_deg``
  clockwise from the nose (MAV_FRAME_BODY_FRD, increment_f and angle_offset
  set), ray cast with ``sitl_stub.shapes.raycast`` against the given shapes.

Written through pymavlink's MAVLink 2 encoder as a real .tlog (8-byte
big-endian microsecond timestamp before every packet). Times in the
messages are seconds since a simulated boot at ``boot_offset`` s before the
flight starts; the .tlog record time is a fixed epoch plus flight time.

Everything geometric is ENU metres about ``origin``; headings radians CCW
from east, except in what is written to MAVLink.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.shapes import Shape, raycast

G = 9.80665
#: tlog record time of the flight's start (UNIX us): any fixed value works
TLOG_EPOCH_US = 1_765_000_000_000_000
#: roll dynamics of the simulated autopilot: time constant s, rate limit rad/s
ROLL_TAU_S = 0.5
ROLL_RATE_MAX = math.radians(45.0)
#: guidance: course error gain 1/s, orbit capture length m
COURSE_GAIN = 0.6
ORBIT_CAPTURE_M = 40.0
#: a goto leg ends within this distance of its point, m
GOTO_REACHED_M = 30.0
#: ray-cast against rings this coarse: 1024 chords on a 100 m shape have a
#: sagitta of 0.5 mm, far below the laser noise, at a quarter of the cost
RING_DECIMATE = 4


@dataclass
class FlightSpec:
    """What to fly and what the sensors are like (see the module docstring)."""

    origin: tuple[float, float, float] = (51.6044, -1.6375, 100.0)
    start: tuple[float, float] = (0.0, -300.0)
    heading: float = math.pi / 2          # ENU rad
    airspeed: float = 18.0                # m/s
    altitude: float = 100.0               # m above origin
    max_bank_deg: float = 35.0
    pitch: float = 0.04                   # rad, trim angle of attack
    wind_speed: float = 4.0               # m/s
    wind_from_deg: float = 250.0          # compass
    #: ("goto", (x, y)) | ("orbit", (cx, cy), radius, laps, +1 CCW / -1 CW) | ("straight", seconds)
    legs: list = field(default_factory=lambda: [("straight", 10.0)])
    duration: float | None = None         # s; default: until the legs are done
    imu_rate: float = 100.0
    att_rate: float = 25.0
    gps_rate: float = 5.0
    gpi_rate: float = 5.0
    laser_rate: float = 10.0
    imu_form: str = "highres"             # "highres" | "scaled" | "ardupilot"
    accel_bias: tuple = (0.08, -0.06, 0.03)   # body FRD m/s^2
    gyro_bias: tuple = (0.002, -0.002, 0.004)  # body FRD rad/s
    accel_noise: float = 0.06             # m/s^2 per sample
    gyro_noise: float = 0.003             # rad/s per sample
    att_noise: float = 0.004              # rad, roll and pitch
    att_drift: float = 0.0                # rad sd of the slow tilt error (roll and pitch)
    att_drift_tau: float = 3.0            # s, its correlation time
    yaw_noise: float = 0.015              # rad
    #: a constant error of the autopilot's yaw (NED sense, rad): a magnetometer's
    yaw_offset: float = 0.0
    gps_noise: float = 1.5                # m per axis
    gps_vel_noise: float = 0.15           # m/s per axis
    #: GPS_RAW_INT leaves this long after its fix time (time_usec), s: receiver latency
    gps_latency: float = 0.0
    #: (t_start, duration, (dx, dy)) position offsets, m
    glitches: list = field(default_factory=list)
    #: (t_start, duration) no fix
    outages: list = field(default_factory=list)
    #: (t_start, duration) the link is cut: no message of any kind is logged
    link_cuts: list = field(default_factory=list)
    shapes: list = field(default_factory=list)
    laser_sectors: int = 72
    laser_increment_deg: float = 5.0
    laser_angle_offset_deg: float = 0.0
    laser_max_range: float = 120.0
    laser_min_range: float = 0.2
    laser_noise: float = 0.1
    boot_offset: float = 30.0             # s of boot time before the flight starts
    #: flight time at which the autopilot's boot clock starts again at ``reboot_boot_s``
    reboot_at: float | None = None
    reboot_boot_s: float = 0.5
    seed: int = 1
    system_id: int = 1


@dataclass
class GeneratedLog:
    """The .tlog written and the truth behind it (ENU m, rad, s on the log's clock)."""

    path: Path
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    gps_t: np.ndarray
    gps_xy: np.ndarray       # (N, 2) what the GPS reported (nan during outages)
    gps_flag: np.ndarray     # 0 good, 1 glitch, 2 outage
    n_messages: int
    spec: FlightSpec

    def truth_at(self, t) -> np.ndarray:
        """(K, 2) true ENU position at times ``t`` (interpolated at the IMU rate)."""
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.t, self.x), np.interp(t, self.t, self.y)], axis=1)


def _coarse(shapes: list[Shape]) -> list[Shape]:
    out = []
    for sh in shapes:
        if sh.kind in ("circle", "ellipse"):
            out.append(sh)
        else:
            out.append(dataclasses.replace(sh, boundary=sh.boundary[::RING_DECIMATE]))
    return out


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


class _Guidance:
    """Lateral guidance: ENU heading-rate command from the leg in progress."""

    def __init__(self, legs):
        self.legs = list(legs)
        self.i = 0
        self.leg_t = 0.0
        self.orbit_angle = 0.0
        self.orbit_prev = None

    @property
    def done(self) -> bool:
        return self.i >= len(self.legs)

    def _next(self):
        self.i += 1
        self.leg_t = 0.0
        self.orbit_angle = 0.0
        self.orbit_prev = None

    def rate_cmd(self, x, y, course, vg, dt) -> float:
        if self.done:
            return 0.0
        leg = self.legs[self.i]
        self.leg_t += dt
        kind = leg[0]
        if kind == "straight":
            if self.leg_t >= leg[1]:
                self._next()
            return 0.0
        if kind == "goto":
            gx, gy = leg[1]
            if math.hypot(gx - x, gy - y) < GOTO_REACHED_M:
                self._next()
                return 0.0
            want = math.atan2(gy - y, gx - x)
            return COURSE_GAIN * _wrap(want - course)
        if kind == "orbit":
            (cx, cy), radius, laps, d = leg[1], leg[2], leg[3], leg[4]
            beta = math.atan2(y - cy, x - cx)
            if self.orbit_prev is not None:
                self.orbit_angle += d * _wrap(beta - self.orbit_prev)
            self.orbit_prev = beta
            if self.orbit_angle >= 2 * math.pi * laps:
                self._next()
                return 0.0
            r = math.hypot(x - cx, y - cy)
            want = beta + d * (math.pi / 2 + math.atan((r - radius) / ORBIT_CAPTURE_M))
            return d * vg / max(r, 1.0) + COURSE_GAIN * _wrap(want - course)
        raise ValueError(f"unknown leg {leg!r}")


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def generate(spec: FlightSpec, path) -> GeneratedLog:
    """Fly ``spec`` and write the .tlog at ``path``; return it with the truth."""
    path = Path(path)
    rng = np.random.default_rng(spec.seed)
    mav = mavlink2.MAVLink(None, srcSystem=spec.system_id, srcComponent=1)
    mav.robust_parsing = True
    lat0, lon0, alt0 = spec.origin
    shapes = _coarse(spec.shapes)
    wb = math.radians(spec.wind_from_deg)
    wind = (-spec.wind_speed * math.sin(wb), -spec.wind_speed * math.cos(wb))
    va = spec.airspeed
    max_bank = math.radians(spec.max_bank_deg)
    dt = 1.0 / spec.imu_rate
    ab = np.asarray(spec.accel_bias, float)
    gb = np.asarray(spec.gyro_bias, float)
    ab2 = ab * np.array([-0.7, 1.2, 0.5])   # second IMU of the "ardupilot" form
    gb2 = gb * np.array([1.3, -0.5, 0.8])
    guide = _Guidance(spec.legs)
    x, y = spec.start
    psi = spec.heading
    phi = 0.0
    theta = spec.pitch
    t = 0.0
    out = bytearray()
    n_msgs = 0
    next_att = next_gps = next_gpi = next_laser = next_hb = 0.0
    tr_t, tr_x, tr_y, tr_h, tr_vx, tr_vy = [], [], [], [], [], []
    gps_t, gps_xy, gps_flag = [], [], []
    tlog_t = TLOG_EPOCH_US

    def emit(msg):
        nonlocal n_msgs
        if any(s <= t < s + d for s, d in spec.link_cuts):
            return
        out.extend(struct.pack(">Q", tlog_t))
        out.extend(msg.pack(mav))
        n_msgs += 1

    gps_queue: list = []   # (send time, message): a receiver's latency

    def gps_emit(msg):
        gps_queue.append((t + spec.gps_latency, msg))

    sectors = spec.laser_sectors
    inc = spec.laser_increment_deg
    sector_rad = np.radians(spec.laser_angle_offset_deg + inc * np.arange(sectors))
    max_cm = int(round(spec.laser_max_range * 100))
    min_cm = int(round(spec.laser_min_range * 100))
    sigma_att = spec.att_noise
    drift = rng.normal(0.0, spec.att_drift, 2) if spec.att_drift > 0.0 else np.zeros(2)
    while True:
        if spec.duration is not None:
            if t >= spec.duration:
                break
        elif guide.done:
            break
        vgx = va * math.cos(psi) + wind[0]
        vgy = va * math.sin(psi) + wind[1]
        course = math.atan2(vgy, vgx)
        vg = math.hypot(vgx, vgy)
        rate_c = guide.rate_cmd(x, y, course, vg, dt)
        bank_c = max(-max_bank, min(max_bank, -math.atan(rate_c * va / G)))
        roll_rate = max(-ROLL_RATE_MAX, min(ROLL_RATE_MAX, (bank_c - phi) / ROLL_TAU_S))
        # midpoint of the step: what an averaging IMU reports for it
        phi_m = phi + 0.5 * roll_rate * dt
        psidot = -G * math.tan(phi_m) / va        # ENU heading rate, coordinated turn
        psi_m = psi + 0.5 * psidot * dt
        a_e = -va * psidot * math.sin(psi_m)
        a_n = va * psidot * math.cos(psi_m)
        # NED specific force -> body FRD: f_b = R^T (a_ned - g_ned), R = Rz(yaw) Ry(theta) Rx(phi)
        yaw_ned = math.pi / 2 - psi_m
        cy, sy = math.cos(yaw_ned), math.sin(yaw_ned)
        cp, sp = math.cos(theta), math.sin(theta)
        cr, sr = math.cos(phi_m), math.sin(phi_m)
        fn, fe, fd = a_n, a_e, -G
        # Rz^T
        f1 = cy * fn + sy * fe
        f2 = -sy * fn + cy * fe
        f3 = fd
        # Ry^T
        g1 = cp * f1 - sp * f3
        g3 = sp * f1 + cp * f3
        # Rx^T
        fbx = g1
        fby = cr * f2 + sr * g3
        fbz = -sr * f2 + cr * g3
        ydot_ned = -psidot
        p_r = roll_rate - ydot_ned * sp
        q_r = ydot_ned * sr * cp
        r_r = ydot_ned * cr * cp
        # integrate the truth over the step (midpoint rule)
        x += (va * math.cos(psi_m) + wind[0]) * dt
        y += (va * math.sin(psi_m) + wind[1]) * dt
        psi = _wrap(psi + psidot * dt)
        phi += roll_rate * dt
        t += dt
        tlog_t = TLOG_EPOCH_US + int(t * 1e6)
        if spec.reboot_at is not None and t >= spec.reboot_at:
            boot_us = int(round((t - spec.reboot_at + spec.reboot_boot_s) * 1e6))
        else:
            boot_us = int(round((t + spec.boot_offset) * 1e6))
        boot_ms = boot_us // 1000
        vgx = va * math.cos(psi) + wind[0]
        vgy = va * math.sin(psi) + wind[1]
        tr_t.append(t + spec.boot_offset)
        tr_x.append(x)
        tr_y.append(y)
        tr_h.append(psi)
        tr_vx.append(vgx)
        tr_vy.append(vgy)
        f_true = np.array([fbx, fby, fbz])
        w_true = np.array([p_r, q_r, r_r])
        acc = f_true + ab + rng.normal(0.0, spec.accel_noise, 3)
        gyr = w_true + gb + rng.normal(0.0, spec.gyro_noise, 3)
        if spec.imu_form == "highres":
            emit(mav.highres_imu_encode(boot_us, *acc, *gyr, 0.2, 0.0, 0.4, 1000.0, 0.0,
                                        alt0 + spec.altitude, 25.0, 0x1FFF, 0))
        elif spec.imu_form in ("scaled", "ardupilot"):
            am = [_i16(v * 1000.0 / G) for v in acc]
            gm = [_i16(v * 1000.0) for v in gyr]
            if spec.imu_form == "scaled":
                emit(mav.scaled_imu_encode(boot_ms, *am, *gm, 200, 0, 400, 2500))
            else:
                emit(mav.raw_imu_encode(boot_us, *am, *gm, 200, 0, 400, 0, 2500))
                acc2 = f_true + ab2 + rng.normal(0.0, spec.accel_noise * 1.5, 3)
                gyr2 = w_true + gb2 + rng.normal(0.0, spec.gyro_noise * 1.5, 3)
                emit(mav.scaled_imu2_encode(boot_ms, *[_i16(v * 1000.0 / G) for v in acc2],
                                            *[_i16(v * 1000.0) for v in gyr2], 200, 0, 400, 2500))
        else:
            raise ValueError(f"unknown imu_form {spec.imu_form!r}")
        if t >= next_hb:
            next_hb += 1.0
            emit(mav.heartbeat_encode(1, 3, 0x59, 10, 4, 3))   # FIXED_WING, ARDUPILOTMEGA, AUTO
            emit(mav.system_time_encode(tlog_t, boot_ms))
        if t >= next_att:
            next_att += 1.0 / spec.att_rate
            yaw_m = _wrap(math.pi / 2 - psi + spec.yaw_offset + rng.normal(0.0, spec.yaw_noise))
            if spec.att_drift > 0.0:
                a = math.exp(-1.0 / (spec.att_rate * spec.att_drift_tau))
                drift = a * drift + math.sqrt(1.0 - a * a) * rng.normal(0.0, spec.att_drift, 2)
            emit(mav.attitude_encode(boot_ms, phi + drift[0] + rng.normal(0.0, sigma_att),
                                     theta + drift[1] + rng.normal(0.0, sigma_att), yaw_m,
                                     p_r, q_r, r_r))
        if t >= next_gps:
            next_gps += 1.0 / spec.gps_rate
            out_now = any(s <= t < s + d for s, d in spec.outages)
            gl = [off for s, d, off in spec.glitches if s <= t < s + d]
            if out_now:
                gps_emit(mav.gps_raw_int_encode(boot_us, 1, 0, 0, 0, 9999, 9999, 0, 0, 3,
                                            0, 0, 0, 0, 0, 0))
                gps_t.append(t + spec.boot_offset)
                gps_xy.append((math.nan, math.nan))
                gps_flag.append(2)
            else:
                ex = x + rng.normal(0.0, spec.gps_noise)
                ny = y + rng.normal(0.0, spec.gps_noise)
                flag = 0
                if gl:
                    ex += gl[0][0]
                    ny += gl[0][1]
                    flag = 1
                ve = vgx + rng.normal(0.0, spec.gps_vel_noise)
                vn = vgy + rng.normal(0.0, spec.gps_vel_noise)
                lat, lon, alt = pymap3d.enu2geodetic(ex, ny, spec.altitude, lat0, lon0, alt0)
                spd = math.hypot(ve, vn)
                cog = math.degrees(math.atan2(ve, vn)) % 360.0
                gps_emit(mav.gps_raw_int_encode(
                    boot_us, 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                    100, 150, int(round(spd * 100)), int(round(cog * 100)) % 36000, 12,
                    int(round(alt * 1000)), int(spec.gps_noise * 1000), 2500,
                    int(spec.gps_vel_noise * 1000), 0, 0))
                gps_t.append(t + spec.boot_offset)
                gps_xy.append((ex, ny))
                gps_flag.append(flag)
        while gps_queue and gps_queue[0][0] <= t + 1e-9:
            emit(gps_queue.pop(0)[1])
        if t >= next_gpi:
            next_gpi += 1.0 / spec.gpi_rate
            lat, lon, alt = pymap3d.enu2geodetic(x + rng.normal(0, 0.5), y + rng.normal(0, 0.5),
                                                 spec.altitude, lat0, lon0, alt0)
            hdg = int(round(math.degrees(math.pi / 2 - psi) % 360.0 * 100)) % 36000
            emit(mav.global_position_int_encode(
                boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round(spec.altitude * 1000)), int(round(vgy * 100)), int(round(vgx * 100)), 0, hdg))
        if shapes and t >= next_laser:
            next_laser += 1.0 / spec.laser_rate
            ang = psi - sector_rad            # clockwise sectors from the nose -> ENU
            r = raycast(shapes, (x, y), ang, spec.laser_max_range)
            hit = np.isfinite(r)
            rn = np.where(hit, r + rng.normal(0.0, spec.laser_noise, sectors), 0.0)
            cm = np.where(hit, np.clip(np.round(rn * 100), min_cm, max_cm), max_cm + 1).astype(int)
            dist = cm.tolist() + [65535] * (72 - sectors)
            emit(mav.obstacle_distance_encode(
                boot_us, 0, dist, int(round(inc)), min_cm, max_cm, float(inc),
                float(spec.laser_angle_offset_deg), 12))
    path.write_bytes(bytes(out))
    return GeneratedLog(path, np.array(tr_t), np.array(tr_x), np.array(tr_y), np.array(tr_h),
                        np.array(tr_vx), np.array(tr_vy), np.array(gps_t),
                        np.array(gps_xy, float).reshape(-1, 2), np.array(gps_flag, int),
                        n_msgs, spec)


def turns_flight(**kw) -> FlightSpec:
    """About 150 s: straight, a left orbit, a right orbit, back: turns both ways, wind."""
    legs = [
        ("straight", 8.0),
        ("orbit", (-150.0, -250.0), 120.0, 1.0, +1),
        ("goto", (150.0, -100.0)),
        ("orbit", (250.0, -100.0), 100.0, 1.0, -1),
        ("straight", 10.0),
    ]
    kw.setdefault("legs", legs)
    return FlightSpec(**kw)


if __name__ == "__main__":  # pragma: no cover - a quick look at a generated flight
    import sys
    import time

    t0 = time.perf_counter()
    g = generate(turns_flight(), sys.argv[1] if len(sys.argv) > 1 else "/tmp/turns.tlog")
    print(f"{g.n_messages} messages, {g.t[-1] - g.t[0]:.1f} s flight, "
          f"{time.perf_counter() - t0:.2f} s to generate -> {g.path}")


_CACHE: dict[str, GeneratedLog] = {}


def cached(name: str, spec: FlightSpec, directory) -> GeneratedLog:
    """``generate`` once per test session per ``name`` (logs are deterministic by seed)."""
    g = _CACHE.get(name)
    if g is None:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        g = _CACHE[name] = generate(spec, d / f"{name}.tlog")
    return g


def three_shapes():
    """An ellipse 2:1, a superellipse of exponent 4 and a bean, far enough apart
    that an orbit of one barely sees the others (ENU m)."""
    from sitl_stub.shapes import make_bean, make_ellipse, make_superellipse

    return {
        "ellipse": make_ellipse((0.0, 0.0), (80.0, 40.0), rotation=0.5),
        "superellipse": make_superellipse((450.0, 0.0), (50.0, 50.0), 4.0, rotation=0.2),
        "bean": make_bean((225.0, 420.0), 60.0, dent=0.35, width=0.6, rotation=0.3),
    }


def mapping_flight(**kw) -> FlightSpec:
    """One orbit (a little over a lap, to close the capture) round each of ``three_shapes``
    at a standoff of about 45 m, turning both ways, in wind, after a 20 s run-in
    (the filter's heading settles before the first obstacle, as after a take-off)."""
    sh = three_shapes()
    legs = [
        ("straight", 20.0),
        ("orbit", (0.0, 0.0), 125.0, 1.15, +1),
        ("goto", (330.0, 0.0)),
        ("orbit", (450.0, 0.0), 110.0, 1.15, -1),
        ("goto", (225.0, 300.0)),
        ("orbit", (225.0, 420.0), 105.0, 1.15, +1),
    ]
    kw.setdefault("legs", legs)
    kw.setdefault("shapes", list(sh.values()))
    kw.setdefault("start", (-20.0 * 20.0, -125.0))
    kw.setdefault("heading", 0.0)
    return FlightSpec(**kw)
