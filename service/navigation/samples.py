"""Telemetry samples: what crosses from the MAVLink boundary into the pure core.

Frozen dataclasses, built by ``service/telemetry.py`` from MAVLink messages
(or directly by tests). Times are seconds on the autopilot's own clock
(``time_usec`` / ``time_boot_ms``, made continuous across reboots by the
telemetry decoder), never the wall clock. Geometry is ENU (x east, y north),
angles radians counter-clockwise from east, except where a field says it
keeps MAVLink's body FRD / NED convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ImuSample",
    "AttitudeSample",
    "GpsSample",
    "ScanSample",
    "GlobalPositionSample",
    "AirspeedSample",
]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading in the body FRD frame.

    ``accel_frd`` (3,) m/s^2: specific force including gravity, as an
    accelerometer measures it (about (0, 0, -9.81) in level flight).
    ``gyro_frd`` (3,) rad/s: body angular rate (p, q, r).
    ``source``: the MAVLink message it came from ("HIGHRES_IMU", "RAW_IMU", ...).
    """

    t: float
    accel_frd: np.ndarray
    gyro_frd: np.ndarray
    source: str = ""


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The autopilot's attitude estimate.

    ``roll``, ``pitch`` rad in MAVLink's FRD/NED convention (roll positive
    right wing down, pitch positive nose up); ``yaw`` rad converted to ENU
    (counter-clockwise from east).
    """

    t: float
    roll: float
    pitch: float
    yaw: float


@dataclass(frozen=True, slots=True)
class GpsSample:
    """One GPS fix (GPS_RAW_INT).

    ``lat``, ``lon`` degrees WGS84, ``alt`` m AMSL; ``fix_type`` as MAVLink's
    GPS_FIX_TYPE (3 = 3D fix); ``h_acc`` m 1-sigma horizontal position (per
    axis), ``v_acc`` m/s 1-sigma horizontal velocity (per axis); ``speed`` m/s
    ground speed, ``course`` rad ENU (counter-clockwise from east), nan when
    unknown; ``satellites`` count or -1 when unknown.
    """

    t: float
    lat: float
    lon: float
    alt: float
    fix_type: int
    h_acc: float
    v_acc: float
    speed: float
    course: float
    satellites: int = -1


@dataclass(frozen=True, slots=True)
class ScanSample:
    """A horizontal laser scan (OBSTACLE_DISTANCE) or a single beam (DISTANCE_SENSOR).

    ``bearings`` (M,) rad counter-clockwise relative to the vehicle heading
    (a FRD clockwise sector angle ``a`` gives ``-a``), or, when ``absolute``
    is true, ENU bearings (the message was north-aligned). ``ranges`` (M,) m:
    ``inf`` = nothing seen within ``max_range``, ``nan`` = no reading.
    ``range_sigma`` m: 1-sigma range noise when the message says it, else nan.
    """

    t: float
    bearings: np.ndarray
    ranges: np.ndarray
    max_range: float
    min_range: float
    absolute: bool = False
    range_sigma: float = float("nan")
    source: str = ""


@dataclass(frozen=True, slots=True)
class GlobalPositionSample:
    """The autopilot's own fused position (GLOBAL_POSITION_INT), for comparison only.

    ``lat``, ``lon`` degrees, ``alt`` m AMSL, ``relative_alt`` m above home;
    ``vx``, ``vy`` m/s ENU (east, north), ``vz`` m/s up; ``heading`` rad ENU
    or nan when unknown. The EKF does not fuse it (it is another filter's
    output: fusing it would count the same GPS twice).
    """

    t: float
    lat: float
    lon: float
    alt: float
    relative_alt: float
    vx: float
    vy: float
    vz: float
    heading: float


@dataclass(frozen=True, slots=True)
class AirspeedSample:
    """The autopilot's airspeed (VFR_HUD), m/s, at ``t`` (the newest time of the
    link's clock: VFR_HUD carries no time stamp of its own). At the few hundred
    metres a mapping flight holds, calibrated and true airspeed differ by a few
    per cent; the wind estimate (:mod:`service.navigation.wind`) takes it as true.
    """

    t: float
    airspeed: float
