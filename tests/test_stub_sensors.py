"""The stub's sensors must measure the truth the way real ones do, or the mapper is tested against fiction.

Laser: a circle of radius R seen from distance d reads d - R within the
noise, nearer obstacles hide farther ones, sectors run clockwise from the
nose in body FRD, and the fast caster equals the lead's exact one. IMU: body
FRD specific force including gravity, (0, 0, -g / cos(bank)) in a
coordinated turn. Both checked on the wire too (OBSTACLE_DISTANCE, HIGHRES_IMU).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink import mavutil

from sitl_stub import shapes
from sitl_stub.raycast_fast import FastCaster
from sitl_stub.sensors import UINT16_MAX, Laser, body_rates_frd, specific_force_frd
from sitl_stub.world import GRAVITY, LaserParams
from stub_helpers import running, world

#: the fast caster must agree with shapes.raycast to this (m)
CAST_TOL = 1e-9
#: mean of many noisy ranges vs d - R: 4 standard errors of the mean
N_SCANS = 200
#: random sensor positions for the caster comparison (the exact caster takes ~20 ms each)
N_ORIGINS = 80


def test_fast_caster_equals_exact_caster():
    w = world("cluttered")
    fc = FastCaster(w.shapes)
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(N_ORIGINS):
        o = rng.uniform(-160, 160, 2)
        if any(s.contains(o[None])[0] for s in w.shapes):
            continue
        ang = rng.uniform(-math.pi, math.pi) + np.radians(5.0) * np.arange(72)
        a = shapes.raycast(w.shapes, o, ang, 120.0)
        b = fc.cast(o, ang, 120.0)
        assert np.array_equal(np.isfinite(a), np.isfinite(b))
        fin = np.isfinite(a)
        assert np.all(np.abs(a[fin] - b[fin]) <= CAST_TOL)
        checked += int(fin.sum())
    assert checked > 300


@pytest.mark.parametrize("d, R", [(60.0, 10.0), (100.0, 40.0), (130.0, 25.0)])
def test_circle_seen_from_d_reads_d_minus_r(d, R):
    sigma = 0.1
    p = LaserParams(noise=sigma, max_range=120.0)
    circle = shapes.make_circle((d, 0.0), R)
    las = Laser(p, [circle], np.random.default_rng(1))
    # vehicle at the origin heading east (ENU 0): sector 0 (the nose) points at the centre
    scans = np.array([las.scan_cm(0.0, 0.0, 0.0) for _ in range(N_SCANS)], float)
    nose = scans[:, 0] / 100.0
    if d - R > p.max_range:
        assert np.all(scans[:, 0] == las.max_cm + 1)
        return
    assert abs(nose.mean() - (d - R)) < 4 * sigma / math.sqrt(N_SCANS) + 0.005   # + cm rounding
    assert 0.5 * sigma < nose.std() < 1.5 * sigma
    # looking away: nothing within range
    assert np.all(scans[:, 36] == las.max_cm + 1)
    # unused sectors beyond the configured count read "unknown"
    las2 = Laser(dataclasses.replace(p, sectors=36, angle_offset_deg=-87.5), [circle], np.random.default_rng(1))
    s2 = las2.scan_cm(0.0, 0.0, 0.0)
    assert all(v == UINT16_MAX for v in s2[36:])


def test_sectors_clockwise_from_the_nose_and_occlusion():
    p = LaserParams(noise=0.0)
    near = shapes.make_circle((0.0, 40.0), 5.0)     # north
    far = shapes.make_circle((0.0, 80.0), 20.0)     # behind it, much wider
    las = Laser(p, [near, far], np.random.default_rng(0))
    # heading east: north is 90 deg to the LEFT = -90 deg FRD = sector 54 (270 deg clockwise)
    r = las.true_ranges(0.0, 0.0, 0.0)
    assert r[54] == pytest.approx(35.0, abs=1e-6)            # the near circle hides the far one
    # 10 deg off the left wing the near circle (half-angle asin(5/40) = 7.2 deg) no longer covers:
    # the far one shows
    assert r[52] == pytest.approx(far.raycast((0, 0), [math.radians(100)], 120.0)[0], abs=1e-6)
    assert r[52] > 55.0
    assert np.isinf(r[18])                                   # to the right (south): nothing
    # without the near circle, the far one is seen at sector 54
    r2 = Laser(p, [far], np.random.default_rng(0)).true_ranges(0.0, 0.0, 0.0)
    assert r2[54] == pytest.approx(60.0, abs=1e-6)


@pytest.mark.parametrize("bank_deg", [0.0, 20.0, 35.0])
def test_specific_force_in_a_coordinated_turn(bank_deg):
    phi = math.radians(bank_deg)
    v = 18.0
    psi_dot = -GRAVITY * math.tan(phi) / v           # ENU: right bank turns clockwise
    for psi in np.radians([0.0, 73.0, 200.0]):
        a_enu = (-v * math.sin(psi) * psi_dot, v * math.cos(psi) * psi_dot)
        yaw_ned = math.pi / 2 - psi
        f = specific_force_frd(a_enu, phi, 0.0, yaw_ned)
        assert f == pytest.approx((0.0, 0.0, -GRAVITY / math.cos(phi)), abs=1e-9)
        p, q, r = body_rates_frd(phi, 0.0, 0.0, 0.0, -psi_dot)
        # the turn rate shows on the body y and z gyros
        assert math.hypot(q, r) == pytest.approx(abs(psi_dot), abs=1e-12) and p == 0.0


def test_wire_imu_and_laser_match_the_truth():
    w = world("calm")
    w = dataclasses.replace(w, sensors=dataclasses.replace(
        w.sensors, imu=dataclasses.replace(w.sensors.imu, accel_noise=0.0, accel_bias=0.0)))
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(w, speedup=5, ardupilot_strict=False) as sim:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
        try:
            m.wait_heartbeat(timeout=5)
            imu = [m.recv_match(type="HIGHRES_IMU", blocking=True, timeout=3) for _ in range(20)]
            att = m.recv_match(type="ATTITUDE", blocking=True, timeout=3)
            od = m.recv_match(type="OBSTACLE_DISTANCE", blocking=True, timeout=3)
        finally:
            m.close()
    # loitering: steady bank, so |f| = g / cos(bank) and f lies along body z
    bank = att.roll
    assert abs(bank) > math.radians(10)
    for i in imu[-5:]:
        assert i.zacc == pytest.approx(-GRAVITY / math.cos(bank), abs=0.05)
        assert abs(i.xacc) < 0.05 and abs(i.yacc) < 0.05
    assert od.frame == mavutil.mavlink.MAV_FRAME_BODY_FRD and od.increment_f == 5.0
    assert od.max_distance == 12000 and len(od.distances) == 72
    assert all(v == od.max_distance + 1 or od.min_distance <= v <= od.max_distance for v in od.distances)


def test_ardupilot_imu_message_set_in_milli_units():
    w = world("calm")
    w = dataclasses.replace(w, sensors=dataclasses.replace(w.sensors, imu=dataclasses.replace(
        w.sensors.imu, accel_noise=0.0, accel_bias=0.0, gyro_noise=0.0, gyro_bias=0.0,
        messages=("RAW_IMU", "SCALED_IMU2"))))
    with running(w, speedup=5) as sim:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.ports[0]}", source_system=255)
        try:
            m.wait_heartbeat(timeout=5)
            raw = m.recv_match(type="RAW_IMU", blocking=True, timeout=3)
            sc2 = m.recv_match(type="SCALED_IMU2", blocking=True, timeout=3)
            att = m.recv_match(type="ATTITUDE", blocking=True, timeout=3)
            assert m.recv_match(type="HIGHRES_IMU", blocking=True, timeout=0.5) is None
        finally:
            m.close()
    for msg in (raw, sc2):
        # milli-g: about -1000 / cos(bank) on z in the loiter
        assert msg.zacc == pytest.approx(-1000.0 / math.cos(att.roll), abs=15)
        assert abs(msg.xacc) <= 2 and abs(msg.yacc) <= 2
        # milli-rad/s: the turn rate shows on body y and z
        assert math.hypot(msg.ygyro, msg.zgyro) == pytest.approx(
            1000 * GRAVITY * math.tan(abs(att.roll)) / 18.0, rel=0.05)
