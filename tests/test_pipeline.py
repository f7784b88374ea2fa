"""The pure pipeline: samples -> EKF -> world-frame returns -> obstacle map.

Why: the geometry that turns a laser sector into a map point (heading,
FRD clockwise sectors, the pose at the scan's own time) and the uncertainty
handed to the mapper are easy to get subtly wrong, and the live service and
replay both depend on the state/trajectory outputs having the shape docs/architecture.md gives.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping import ObstacleMap
from service.navigation.ekf import EkfConfig, Pose
from service.navigation.samples import AttitudeSample, GpsSample, ImuSample, ScanSample
from service.pipeline import RANGE_QUANT_SIGMA_M, Pipeline

ORIGIN = (51.6044, -1.6375, 100.0)
G = 9.80665
STATE_KEYS = {"t", "lat", "lon", "x", "y", "heading", "vx", "vy", "sigma_x", "sigma_y", "bound_m"}


def _pose(x=10.0, y=20.0, heading=math.pi / 2, cov=None, hv=0.0, cph=(0.0, 0.0)):
    cov = np.diag([0.04, 0.09]) if cov is None else cov
    return Pose(0.0, x, y, heading, 0.0, 0.0, np.asarray(cov, float), hv, np.asarray(cph, float))


def _scan(bearings, ranges, absolute=False, sigma=float("nan")):
    return ScanSample(1.0, np.asarray(bearings, float), np.asarray(ranges, float), 120.0, 0.2,
                      absolute, sigma, "test")


def test_returns_geometry_relative_and_absolute():
    p = Pipeline(origin=ORIGIN, mapping=False)
    pose = _pose()            # heading north
    # bearing 0: ahead (north); a FRD sector 90 deg clockwise (to the right) = bearing -pi/2 = east
    pts, _ = p.returns(pose, _scan([0.0, -math.pi / 2, 0.3], [10.0, 5.0, math.inf]))
    np.testing.assert_allclose(pts, [[10.0, 30.0], [15.0, 20.0]], atol=1e-12)
    pts, _ = p.returns(pose, _scan([0.0], [10.0], absolute=True))   # ENU bearing 0 = east
    np.testing.assert_allclose(pts, [[20.0, 20.0]], atol=1e-12)
    assert p.returns(pose, _scan([0.0], [math.nan]))[0].shape == (0, 2)


def test_return_sigma_covers_position_range_and_heading():
    p = Pipeline(origin=ORIGIN, mapping=False, range_sigma=0.1)
    # no heading error: along x (bearing east) the largest axis is the position's y (0.3)
    _, s = p.returns(_pose(heading=0.0), _scan([0.0], [50.0]))
    assert s[0] == pytest.approx(0.3, rel=1e-9)
    # heading error 0.01 rad at 50 m: 0.5 m across the ray dominates
    _, s = p.returns(_pose(heading=0.0, cov=np.diag([0.01, 0.01]), hv=1e-4), _scan([0.0], [50.0]))
    assert s[0] == pytest.approx(math.sqrt(0.01 + 0.25), rel=1e-9)
    # with only range noise: laser sigma plus cm quantisation
    _, s = p.returns(_pose(cov=np.zeros((2, 2))), _scan([0.0], [50.0], sigma=0.05))
    assert s[0] == pytest.approx(math.hypot(0.05, RANGE_QUANT_SIGMA_M), rel=1e-9)


def _fly(p, t_end, speed=20.0, heading=0.0, dt=0.01):
    """Straight and level east at ``speed``: IMU, ATTITUDE and GPS samples into ``p``."""
    events = []
    import pymap3d

    f, w = np.array([0.0, 0.0, -G]), np.zeros(3)
    k = 0
    t = 0.0
    while t < t_end:
        t = round(k * dt, 9)
        if k % 4 == 0:
            events += p.feed(AttitudeSample(t, 0.0, 0.0, heading))
        if k % 20 == 0:
            lat, lon, alt = pymap3d.enu2geodetic(speed * t, 0.0, 0.0, *ORIGIN)
            events += p.feed(GpsSample(t, float(lat), float(lon), float(alt), 3, 1.0, 0.1,
                                       speed, heading, 12))
        events += p.feed(ImuSample(t, f, w))
        k += 1
    return events


def test_state_trajectory_and_events_have_contract_shape():
    p = Pipeline(origin=None, mapping=False)
    assert p.state()["t"] is None
    events = _fly(p, 5.0)
    kinds = [e["kind"] for e in events]
    assert kinds[:2] == ["origin_set", "ekf_initialised"]
    assert all({"t", "kind"} <= set(e) for e in events)
    st = p.state()
    assert STATE_KEYS <= set(st)
    assert st["x"] == pytest.approx(100.0, abs=1.0) and st["vx"] == pytest.approx(20.0, abs=0.3)
    assert st["lat"] == pytest.approx(ORIGIN[0], abs=1e-4)
    assert 0 < st["bound_m"] < 5.0
    rows = p.trajectory_rows
    assert len(rows) == pytest.approx(50, abs=1)
    t, lat, lon, x, y, h, sx, sy = rows[-1]
    assert x == pytest.approx(20.0 * t, abs=1.0) and sx > 0 and sy > 0
    x, y, heading, cov = p.pose()
    assert cov.shape == (2, 2)
    assert p.stats["imu"] == 501 and p.stats["ekf:gps_pos:fused"] >= 20


def test_scans_map_at_the_pose_of_their_own_time():
    """A wall north of the track: every return must land on it, whatever the scan's lag.

    The autopilot's yaw is trusted here (no offset to learn): straight and level,
    nothing else makes the heading observable.
    """
    p = Pipeline(origin=ORIGIN, map_config=None, ekf_config=EkfConfig(yaw_offset_init=0.002))
    assert isinstance(p.map, ObstacleMap)
    _fly(p, 3.0)
    wall_y = 40.0
    got = []
    add = p.map.add_scan
    p.map.add_scan = lambda t, s, pts, sig: (got.append((t, np.array(s), np.array(pts))), add(t, s, pts, sig))[1]
    for t_scan in (2.55, 2.9, 2.999):              # inside the window, between history points
        b = np.radians(np.arange(40.0, 141.0, 5.0))   # left of the nose (north side), CCW bearings
        r = wall_y / np.sin(b)
        p.feed(ScanSample(t_scan, b, r, 120.0, 0.2))
    assert len(got) == 3
    for t, sensor, pts in got:
        assert sensor[0] == pytest.approx(20.0 * t, abs=0.5)
        np.testing.assert_allclose(pts[:, 1], wall_y, atol=0.5)
    p.feed(ScanSample(2.0, b, r, 120.0, 0.2))      # older than the last scan of this source
    assert p.stats["scan:late"] == 1


def test_returns_too_uncertain_to_map_are_held_back():
    """Default model: the yaw's offset (2 deg prior) is unobservable in straight flight,
    so returns 100 m out are ~3.5 m uncertain across the ray: not mapped, counted."""
    p = Pipeline(origin=ORIGIN)
    _fly(p, 3.0)
    calls = []
    p.map.add_scan = lambda *a: calls.append(a) or []
    b = np.radians(np.arange(40.0, 141.0, 5.0))
    events = p.feed(ScanSample(2.9, b, 100.0 / np.sin(b), 150.0, 0.2))
    assert events == [] and calls == []
    assert p.stats["returns:too_uncertain"] == len(b)


def test_feed_rejects_what_is_not_a_sample():
    with pytest.raises(TypeError):
        Pipeline(origin=ORIGIN, mapping=False).feed(object())
