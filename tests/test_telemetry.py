"""MAVLink -> sample conversion: every unit and convention at the link boundary.

Why: a wrong sign or scale here (NED vs ENU, clockwise sectors, milli-g,
cm, UINT16_MAX) corrupts everything downstream silently. Each message is
built with pymavlink's MAVLink 2 encoder and parsed back by a real parser
before conversion, so these are the bytes a link or a .tlog delivers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from service.navigation.samples import AttitudeSample, GpsSample, ImuSample, ScanSample
from service.telemetry import G0, TelemetryDecoder

#: float32 fields on the wire: relative tolerance
F32 = 1e-6
#: boot time used by the messages, s
T0 = 100.0


class Link:
    """Encode with one MAVLink instance, decode with another (real bytes in between)."""

    def __init__(self, system=1):
        self.tx = mavlink2.MAVLink(None, srcSystem=system, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True

    def __call__(self, name, *args):
        msg = getattr(self.tx, name + "_encode")(*args)
        out = self.rx.parse_buffer(msg.pack(self.tx))
        assert out and len(out) == 1
        return out[0]


@pytest.fixture
def link():
    return Link()


def _highres(link, t, acc=(0.1, -0.2, -9.8), gyro=(0.01, 0.02, -0.03)):
    return link("highres_imu", int(t * 1e6), *acc, *gyro, 0, 0, 0, 1000.0, 0.0, 0.0, 20.0, 0x3F, 0)


def test_highres_imu_si_and_time(link):
    dec = TelemetryDecoder()
    s = dec.convert(_highres(link, T0))
    assert isinstance(s, ImuSample)
    assert s.t == pytest.approx(T0)
    np.testing.assert_allclose(s.accel_frd, [0.1, -0.2, -9.8], rtol=F32)
    np.testing.assert_allclose(s.gyro_frd, [0.01, 0.02, -0.03], rtol=F32)


def test_scaled_and_raw_imu_milli_units(link):
    dec = TelemetryDecoder()
    s = dec.convert(link("scaled_imu", int(T0 * 1000), 100, -200, -1000, 10, 20, -30, 0, 0, 0, 0))
    np.testing.assert_allclose(s.accel_frd, np.array([0.1, -0.2, -1.0]) * G0, rtol=1e-12)
    np.testing.assert_allclose(s.gyro_frd, [0.01, 0.02, -0.03], rtol=1e-12)
    dec = TelemetryDecoder()
    s = dec.convert(link("raw_imu", int(T0 * 1e6), 100, -200, -1000, 10, 20, -30, 0, 0, 0, 0, 0))
    # RAW_IMU in ArduPilot's SCALED_IMU units (the documented assumption)
    np.testing.assert_allclose(s.accel_frd, np.array([0.1, -0.2, -1.0]) * G0, rtol=1e-12)
    assert s.source == "RAW_IMU"


def test_only_the_best_imu_stream_passes(link):
    dec = TelemetryDecoder()
    got = []
    for k in range(20):
        t = T0 + 0.01 * k
        got.append(dec.convert(link("raw_imu", int(t * 1e6), 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0, 0)))
        got.append(dec.convert(link("scaled_imu2", int(t * 1000) + 1, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0)))
    assert [s.source for s in got if s is not None] == ["RAW_IMU"] * 20
    assert dec.counters["imu_secondary"] == 20
    # the primary goes quiet: the secondary takes over after the timeout
    t = T0 + 2.0
    s = dec.convert(link("scaled_imu2", int(t * 1000), 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0))
    assert s is not None and s.source == "SCALED_IMU2"


def test_attitude_yaw_to_enu(link):
    dec = TelemetryDecoder()
    # yaw 0 (north) -> pi/2 ENU; yaw 90 deg (east) -> 0
    a = dec.convert(link("attitude", int(T0 * 1000), 0.1, -0.05, 0.0, 0, 0, 0))
    assert isinstance(a, AttitudeSample)
    assert a.yaw == pytest.approx(math.pi / 2, rel=F32)
    assert (a.roll, a.pitch) == pytest.approx((0.1, -0.05), rel=F32)
    b = dec.convert(link("attitude", int(T0 * 1000) + 20, 0.0, 0.0, math.pi / 2, 0, 0, 0))
    assert b.yaw == pytest.approx(0.0, abs=1e-6)


def _gps(link, t, fix=3, lat=51.6044, lon=-1.6375, eph=120, vel=1800, cog=9000, h_acc=1500,
         vel_acc=200, usec=None):
    return link("gps_raw_int", usec if usec is not None else int(t * 1e6), fix, int(lat * 1e7),
                int(lon * 1e7), 150000, eph, 200, vel, cog, 11, 0, h_acc, 3000, vel_acc, 0, 0)


def test_gps_raw_int_units(link):
    dec = TelemetryDecoder()
    g = dec.convert(_gps(link, T0))
    assert isinstance(g, GpsSample)
    assert (g.lat, g.lon, g.alt) == pytest.approx((51.6044, -1.6375, 150.0), abs=1e-7)
    assert g.h_acc == pytest.approx(1.5) and g.v_acc == pytest.approx(0.2)
    assert g.speed == pytest.approx(18.0)
    assert g.course == pytest.approx(0.0, abs=1e-12)   # cog 90 deg = east
    assert g.fix_type == 3 and g.satellites == 11
    # no h_acc: HDOP * UERE; no course: nan
    g2 = dec.convert(_gps(link, T0 + 0.2, h_acc=0, cog=65535))
    assert g2.h_acc == pytest.approx(1.2 * 2.0)
    assert math.isnan(g2.course)
    # no fix passes through (the EKF ignores it), absurd position is rejected
    assert dec.convert(_gps(link, T0 + 0.4, fix=1, lat=0, lon=0)).fix_type == 1
    assert dec.convert(_gps(link, T0 + 0.6, lat=0.0, lon=0.0)) is None
    assert dec.counters["GPS_RAW_INT:absurd"] == 1


def test_gps_epoch_time_mapped_to_boot_clock(link):
    dec = TelemetryDecoder()
    unix_boot = 1_765_000_000.0
    dec.convert(link("heartbeat", 1, 3, 0, 0, 0, 3))
    dec.convert(link("system_time", int((unix_boot + T0) * 1e6), int(T0 * 1000)))
    dec.convert(_highres(link, T0))
    g = dec.convert(_gps(link, 0, usec=int((unix_boot + T0 + 0.5) * 1e6)))
    assert g.t == pytest.approx(T0 + 0.5, abs=1e-3)


def _obstacle(link, t, distances, increment=5, increment_f=5.0, offset=0.0, frame=12,
              dmin=20, dmax=12000):
    d = list(distances) + [65535] * (72 - len(distances))
    return link("obstacle_distance", int(t * 1e6), 0, d, increment, dmin, dmax, increment_f, offset, frame)


def test_obstacle_distance_sectors_and_special_values(link):
    dec = TelemetryDecoder()
    s = dec.convert(_obstacle(link, T0, [1000, 0, 12001, 65535, 10, 5000], increment=9,
                              increment_f=2.5, offset=-5.0))
    assert isinstance(s, ScanSample) and not s.absolute
    # increment_f (2.5) wins over increment (9); clockwise FRD angle a -> bearing -a
    np.testing.assert_allclose(s.bearings[:6], -np.radians([-5.0, -2.5, 0.0, 2.5, 5.0, 7.5]), atol=1e-12)
    r = s.ranges
    assert r[0] == pytest.approx(10.0)
    assert r[1] == 0.0               # 0: touching
    assert r[2] == math.inf          # max + 1: nothing seen
    assert math.isnan(r[3])          # UINT16_MAX: no reading
    assert math.isnan(r[4])          # below min_distance: no reading
    assert r[5] == pytest.approx(50.0)
    assert np.all(np.isnan(r[6:]))
    assert (s.max_range, s.min_range) == (120.0, 0.2)
    # increment_f 0: the integer increment is used
    s2 = dec.convert(_obstacle(link, T0 + 0.1, [1000, 1000], increment=10, increment_f=0.0))
    assert s2.bearings[1] == pytest.approx(-math.radians(10.0))


def test_obstacle_distance_north_aligned_is_absolute(link):
    dec = TelemetryDecoder()
    s = dec.convert(_obstacle(link, T0, [1000, 1000], offset=90.0, frame=0))
    assert s.absolute
    assert s.bearings[0] == pytest.approx(0.0, abs=1e-12)   # compass 90 = east
    assert dec.convert(_obstacle(link, T0 + 0.1, [1000], frame=8)) is None  # MAV_FRAME_BODY_NED: refused
    assert dec.counters["OBSTACLE_DISTANCE:frame"] == 1


def test_distance_sensor(link):
    dec = TelemetryDecoder()
    q = [1.0, 0.0, 0.0, 0.0]
    s = dec.convert(link("distance_sensor", int(T0 * 1000), 10, 4000, 1234, 0, 3, 2, 16, 0, 0, q, 0))
    assert s.bearings[0] == pytest.approx(-math.pi / 2)   # yaw 90: to the right
    assert s.ranges[0] == pytest.approx(12.34)
    assert s.range_sigma == pytest.approx(0.04)
    assert dec.convert(link("distance_sensor", int(T0 * 1000) + 10, 10, 4000, 1234, 0, 3, 25, 0, 0, 0, q, 0)) is None
    assert dec.counters["DISTANCE_SENSOR:not_horizontal"] == 1


def test_nonfinite_and_absurd_values_are_counted_not_passed(link):
    dec = TelemetryDecoder()
    assert dec.convert(_highres(link, T0, acc=(math.nan, 0.0, -9.8))) is None
    assert dec.convert(_highres(link, T0 + 0.01, gyro=(math.inf, 0.0, 0.0))) is None
    assert dec.convert(_highres(link, T0 + 0.02, acc=(0.0, 0.0, -500.0))) is None
    assert dec.convert(link("attitude", int(T0 * 1000), math.nan, 0.0, 0.0, 0, 0, 0)) is None
    assert dec.counters["HIGHRES_IMU:nonfinite"] == 2
    assert dec.counters["HIGHRES_IMU:absurd"] == 1
    assert dec.counters["ATTITUDE:nonfinite"] == 1
    assert dec.convert(_highres(link, T0 + 0.03)) is not None


def test_reboot_keeps_time_continuous(link):
    dec = TelemetryDecoder()
    ts = [dec.convert(_highres(link, T0 + 0.01 * k)).t for k in range(10)]
    # the autopilot reboots: time_boot_ms starts again near zero
    after = [dec.convert(_highres(link, 0.5 + 0.01 * k)).t for k in range(10)]
    allt = np.array(ts + after)
    assert np.all(np.diff(allt) > 0)
    assert after[0] - ts[-1] < 0.01
    np.testing.assert_allclose(np.diff(after), 0.01, atol=1e-9)
    assert dec.reboots == 1
    assert [e["kind"] for e in dec.events] == ["autopilot_reboot"]


def test_duplicates_dropped_late_samples_keep_their_time(link):
    dec = TelemetryDecoder()
    a = dec.convert(_highres(link, T0))
    assert dec.convert(_highres(link, T0)) is None
    assert dec.counters["HIGHRES_IMU:duplicate"] == 1
    g1 = dec.convert(_gps(link, T0 + 0.4))
    late = dec.convert(_gps(link, T0 + 0.2))     # out of order, but not a reboot
    assert late.t == pytest.approx(T0 + 0.2) and g1.t > late.t
    assert dec.reboots == 0 and a is not None


def test_other_systems_are_ignored(link):
    dec = TelemetryDecoder()
    gcs = Link(system=255)
    assert dec.convert(gcs("heartbeat", 6, 8, 0, 0, 0, 3)) is None   # a GCS heartbeat: no lock
    dec.convert(link("heartbeat", 1, 3, 0, 0, 0, 3))
    assert dec.system_id == 1
    other = Link(system=2)
    assert dec.convert(_highres(other, T0)) is None
    assert dec.counters["other_system"] == 1


def test_gps_latency_stamps_the_fix_with_its_own_time(link):
    """ArduPilot stamps GPS_RAW_INT when its driver parsed the fix; the position
    is older by the receiver's latency (ArduPlane SITL: 0.11 s)."""
    dec = TelemetryDecoder(gps_latency_s=0.11)
    g = dec.convert(_gps(link, T0))
    assert g.t == pytest.approx(T0 - 0.11)


def test_untimed_gps_is_stamped_with_the_newest_time_and_deduplicated(link):
    """PX4 SIH sends GPS_RAW_INT with time_usec 0: a new fix takes the newest
    boot time seen, the same fix sent again is a duplicate."""
    dec = TelemetryDecoder()
    dec.convert(link("heartbeat", 1, 12, 0, 0, 0, 3))
    assert dec.convert(_gps(link, 0)) is None          # nothing timed yet
    dec.convert(_highres(link, T0))
    g = dec.convert(_gps(link, 0))
    assert g is not None and g.t == pytest.approx(T0)
    dec.convert(_highres(link, T0 + 0.1))
    assert dec.convert(_gps(link, 0)) is None          # same content: duplicate
    assert dec.convert(_gps(link, 0, lat=51.6045)).t == pytest.approx(T0 + 0.1)
    assert dec.counters["GPS_RAW_INT:untimed"] == 2
    # no fix and no time: not stamped
    assert dec.convert(_gps(link, 0, fix=1, lat=51.6046)) is None


def test_stream_rates_are_measured_on_the_autopilot_clock(link):
    """rates(): Hz of new samples per message type over the last full window of
    autopilot time; a GPS fix repeated unchanged is not a new one."""
    dec = TelemetryDecoder()
    assert dec.rates() == {}
    for k in range(0, 601):            # 6 s of a 50 Hz IMU, GPS_RAW_INT sent at 10 Hz, 5 Hz fixes
        t = T0 + 0.02 * k
        dec.convert(_highres(link, t))
        if k % 5 == 0:
            fix_t = T0 + 0.2 * (k // 10)
            dec.convert(_gps(link, fix_t))
    r = dec.rates()
    assert r["HIGHRES_IMU"] == pytest.approx(50.0, rel=0.03)
    assert r["GPS_RAW_INT"] == pytest.approx(5.0, rel=0.1)
