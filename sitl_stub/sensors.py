"""Sensor models: IMU (body FRD), GPS, the 2D laser, attitude; error models from the world file.

Frames: the truth is ENU (x east, y north, heading ``psi`` CCW from east,
bank ``phi`` right-wing-down positive). MAVLink wants NED/FRD, so this module
gives body-FRD vectors and NED-style Euler angles (roll, pitch, yaw clockwise
from north) and leaves the byte packing to the autopilot.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_stub.raycast_fast import FastCaster
from sitl_stub.world import GRAVITY, GpsParams, ImuParams, LaserParams

__all__ = ["Imu", "Gps", "Laser", "ned_yaw", "specific_force_frd", "body_rates_frd",
           "UINT16_MAX"]

UINT16_MAX = 65535


def ned_yaw(psi_enu: float) -> float:
    """MAVLink yaw (rad, clockwise from north, [-pi, pi)) from an ENU heading (rad CCW from east)."""
    return (math.pi / 2 - psi_enu + math.pi) % (2 * math.pi) - math.pi


def specific_force_frd(accel_enu, roll: float, pitch: float, yaw_ned: float) -> tuple[float, float, float]:
    """Specific force (m/s^2) in body FRD: R_bn (a - g), a the ENU inertial acceleration.

    In NED gravity is (0, 0, +g), so level unaccelerated flight reads
    (0, 0, -g), and a coordinated turn at bank phi reads (0, 0, -g / cos phi).
    """
    fn, fe, fd = accel_enu[1], accel_enu[0], -GRAVITY   # NED: a - g, with a_down = 0
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw_ned), math.sin(yaw_ned)
    # rows of R_bn = R_nb^T (ZYX Euler)
    bx = cp * cy * fn + cp * sy * fe - sp * fd
    by = (sr * sp * cy - cr * sy) * fn + (sr * sp * sy + cr * cy) * fe + sr * cp * fd
    bz = (cr * sp * cy + sr * sy) * fn + (cr * sp * sy - sr * cy) * fe + cr * cp * fd
    return bx, by, bz


def body_rates_frd(roll: float, pitch: float, roll_dot: float, pitch_dot: float,
                   yaw_dot_ned: float) -> tuple[float, float, float]:
    """Body rates p, q, r (rad/s, FRD) from Euler angle rates (ZYX, NED yaw rate)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    p = roll_dot - yaw_dot_ned * sp
    q = pitch_dot * cr + yaw_dot_ned * sr * cp
    r = -pitch_dot * sr + yaw_dot_ned * cr * cp
    return p, q, r


class Imu:
    """Accelerometer + gyro with constant biases drawn at start and white noise."""

    #: noise is drawn this many samples at a time (one numpy call instead of two per sample)
    BLOCK = 1024

    def __init__(self, params: ImuParams, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.accel_bias = tuple(float(v) for v in rng.normal(0.0, params.accel_bias, 3))
        self.gyro_bias = tuple(float(v) for v in rng.normal(0.0, params.gyro_bias, 3))
        self._noise = []

    def _next_noise(self):
        if not self._noise:
            sd = np.array([self.p.accel_noise] * 3 + [self.p.gyro_noise] * 3)
            self._noise = (self.rng.standard_normal((self.BLOCK, 6)) * sd).tolist()[::-1]
        n = self._noise.pop()
        return n[:3], n[3:]

    def sample(self, accel_enu, roll, pitch, yaw_ned, roll_dot, yaw_dot_ned):
        """Measured (accel_frd m/s^2, gyro_frd rad/s), each a tuple of 3 floats."""
        f = specific_force_frd(accel_enu, roll, pitch, yaw_ned)
        w = body_rates_frd(roll, pitch, roll_dot, 0.0, yaw_dot_ned)
        na, ng = self._next_noise()
        ab, gb = self.accel_bias, self.gyro_bias
        return ((f[0] + ab[0] + na[0], f[1] + ab[1] + na[1], f[2] + ab[2] + na[2]),
                (w[0] + gb[0] + ng[0], w[1] + gb[1] + ng[1], w[2] + gb[2] + ng[2]))


class Gps:
    """Horizontal position error (white, or first-order Gauss-Markov) and velocity noise."""

    def __init__(self, params: GpsParams, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self._err = rng.normal(0.0, params.noise, 2) if params.noise > 0 else np.zeros(2)

    def position_error(self, dt: float) -> tuple[float, float]:
        """ENU position error (m) for a fix ``dt`` s after the last one."""
        p = self.p
        if p.noise <= 0:
            return 0.0, 0.0
        if p.correlation_s <= 0:
            e = self.rng.normal(0.0, p.noise, 2)
        else:
            # stationary Gauss-Markov with standard deviation ``noise``
            phi = math.exp(-dt / p.correlation_s)
            e = phi * self._err + math.sqrt(1 - phi * phi) * self.rng.normal(0.0, p.noise, 2)
        self._err = e
        return float(e[0]), float(e[1])

    def velocity_error(self) -> tuple[float, float]:
        """ENU velocity error (m/s)."""
        if self.p.vel_noise <= 0:
            return 0.0, 0.0
        e = self.rng.normal(0.0, self.p.vel_noise, 2)
        return float(e[0]), float(e[1])


class Laser:
    """2D laser in the horizontal plane, stabilised against bank, sectors clockwise from the nose."""

    def __init__(self, params: LaserParams, shapes, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.caster = FastCaster(shapes)
        #: sector angles, FRD (rad, clockwise from the nose)
        self.sector_frd = np.radians(params.angle_offset_deg + params.increment_deg * np.arange(params.sectors))
        self.max_cm = int(round(params.max_range * 100))
        self.min_cm = int(round(params.min_range * 100))

    def true_ranges(self, x: float, y: float, psi: float) -> np.ndarray:
        """(sectors,) exact ranges (m, ``inf`` = nothing within max_range) from ENU (x, y), heading psi."""
        return self.caster.cast((x, y), psi - self.sector_frd, self.p.max_range)

    def scan_cm(self, x: float, y: float, psi: float) -> list[int]:
        """72 uint16 distances (cm) as OBSTACLE_DISTANCE carries them.

        max_distance + 1 = nothing seen, UINT16_MAX = no reading (dropouts and
        unused sectors).
        """
        r = self.true_ranges(x, y, psi)
        p = self.p
        hit = np.isfinite(r)
        if p.noise > 0:
            r = np.where(hit, r + self.rng.normal(0.0, p.noise, r.shape), r)
        cm = np.where(hit, np.clip(np.round(r * 100.0), self.min_cm, self.max_cm), self.max_cm + 1)
        if p.dropout > 0:
            cm = np.where(self.rng.random(r.shape) < p.dropout, UINT16_MAX, cm)
        out = [UINT16_MAX] * 72
        out[: p.sectors] = [int(v) for v in cm]
        return out
