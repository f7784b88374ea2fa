"""Circumnavigation: one flyable lap that keeps its distance and lets the laser see everything.

Why: the service closes an obstacle's boundary by flying once around it.
The lap must keep at least the margin from the true boundary and never
lose it beyond the laser's range, be flyable at the turning radius (so the
concave dent of a bean is bridged, not followed), and every part of the
boundary must actually be hit by the laser from somewhere on the lap:
checked here by casting the laser's rays (sitl_stub.shapes, the truth)
from poses along the lap.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.planning import NoSafePath, orbit
from sitl_stub.shapes import make_bean, make_circle, make_ellipse, make_peanut, make_polygon

RADIUS = 40.0
MARGIN = 20.0
STANDOFF = 30.0
LASER = 120.0
#: distance checks sample every CHECK_STEP m (the path moves at most half of it between samples)
CHECK_STEP = 0.2
#: rays per scan (the stub's laser: 72 x 5 deg; denser here, 2 deg) and scan spacing (m) along the lap
RAYS = 180
SCAN_EVERY = 8.0
#: a boundary point counts as seen when a laser hit lands within this (m)
SEEN_TOL = 2.0

SHAPES = {
    "circle": make_circle((0.0, 300.0), 60.0),
    "ellipse": make_ellipse((50.0, 320.0), (95.0, 40.0), 0.6),
    "bean": make_bean((0.0, 320.0), 75.0),
    "peanut": make_peanut((0.0, 320.0), 50.0, 60.0, 0.3),
}


def _stations(route, step):
    pts = route.sample(step)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts[:, :2], axis=0).T))])
    return pts, s


@pytest.mark.parametrize("name", list(SHAPES))
def test_orbit_keeps_distance_and_sees_everything(name):
    sh = SHAPES[name]
    o = orbit((0.0, 0.0, math.pi / 2), sh.boundary, RADIUS, STANDOFF, LASER, margin=MARGIN,
              rejoin=np.array([[0.0, 900.0]]))
    assert o.meta["rejoin"] == "ok"
    assert o.max_curvature() <= 1 / RADIUS + 1e-15
    for a, b in zip(o.paths[:-1], o.paths[1:]):
        assert np.array_equal(np.asarray(a.goal), np.asarray(b.start))
    pts, s = _stations(o, CHECK_STEP)
    s0, s1 = o.lap_interval()
    lap = pts[(s >= s0) & (s <= s1 + o.overlap_length)]
    d = sh.distance(lap[:, :2])
    assert not sh.contains(pts[:, :2]).any()
    assert d.min() >= MARGIN + CHECK_STEP / 2
    assert d.max() <= LASER - CHECK_STEP / 2
    assert sh.distance(pts[:, :2]).min() >= MARGIN + CHECK_STEP / 2  # entry and rejoin too
    # the lap closes: it ends where it began (plus the overlap after it)
    assert abs(o.lap_length - (s1 - s0)) < 1e-9
    # laser coverage: rays from the lap (one full lap only) must hit every part
    lap_only = pts[(s >= s0) & (s <= s1)]
    light = make_polygon(sh.boundary[::4]) if sh.kind not in ("circle", "ellipse") else sh
    hits = []
    idx = np.unique(np.searchsorted(np.arange(len(lap_only)) * CHECK_STEP,
                                    np.arange(0.0, len(lap_only) * CHECK_STEP, SCAN_EVERY)))
    ang = np.linspace(0.0, 2 * math.pi, RAYS, endpoint=False)
    for p in lap_only[idx]:
        rng_ = light.raycast(p[:2], ang, LASER)
        ok = np.isfinite(rng_)
        hits.append(p[None, :2] + rng_[ok, None] * np.column_stack([np.cos(ang[ok]), np.sin(ang[ok])]))
    hits = np.vstack(hits)
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(hits).query(sh.boundary[::2])
    assert gap.max() <= SEEN_TOL, f"{name}: a boundary stretch {gap.max():.1f} m from any laser hit"


def test_bean_dent_is_bridged():
    sh = SHAPES["bean"]
    o = orbit((0.0, 0.0, math.pi / 2), sh.boundary, RADIUS, STANDOFF, LASER, margin=MARGIN)
    lo, hi = o.standoff_range
    assert lo >= MARGIN and hi > STANDOFF + 0.5  # the curve leaves the dent's offset
    assert o.coverage_range <= LASER


def test_direction_and_overlap():
    sh = SHAPES["circle"]
    for dr in (1, -1):
        o = orbit((0.0, 0.0, math.pi / 2), sh.boundary, RADIUS, STANDOFF, LASER, direction=dr, overlap=100.0)
        assert o.direction == dr
        assert 100.0 <= o.overlap_length < 100.0 + 20.0
        # the curve turns the way asked: signed area of the flown curve
        c = o.curve
        area = 0.5 * (np.dot(c[:, 0], np.roll(c[:, 1], -1)) - np.dot(np.roll(c[:, 0], -1), c[:, 1]))
        assert np.sign(area) == dr


def test_laser_too_short_raises():
    with pytest.raises(NoSafePath, match="laser range"):
        orbit((0.0, 0.0, math.pi / 2), SHAPES["bean"].boundary, RADIUS, STANDOFF, 25.0, margin=MARGIN)


def test_bad_arguments():
    with pytest.raises(ValueError, match="standoff"):
        orbit((0.0, 0.0, 0.0), SHAPES["circle"].boundary, RADIUS, 10.0, LASER, margin=20.0)
    with pytest.raises(ValueError, match="obstacle_ring"):
        orbit((0.0, 0.0, 0.0), np.zeros((2, 2)), RADIUS, 30.0, LASER)
    with pytest.raises(ValueError, match="laser_range"):
        orbit((0.0, 0.0, 0.0), SHAPES["circle"].boundary, RADIUS, 30.0, 0.0)


def test_random_shapes_and_radii_all_orbit_safely():
    # the five shape kinds, radii up to 1.5x the smaller shapes' curvature
    # radius: every orbit must be found, flyable, and keep the margin
    from sitl_stub.shapes import make_superellipse

    rng = np.random.default_rng(3)
    for _ in range(16):
        k = rng.integers(5)
        size = rng.uniform(30, 90)
        rot = rng.uniform(0, math.pi)
        sh = [lambda: make_circle((0, 0), size),
              lambda: make_ellipse((0, 0), (size, size * rng.uniform(0.4, 0.9)), rot),
              lambda: make_superellipse((0, 0), (size, size * rng.uniform(0.5, 1)), rng.uniform(2.5, 5), rot),
              lambda: make_bean((0, 0), size, rotation=rot),
              lambda: make_peanut((0, 0), size * 0.6, size * 0.7, rot)][k]()
        ang = rng.uniform(-math.pi, math.pi)
        dist = sh.extent + rng.uniform(60, 150)
        pose = (dist * math.cos(ang), dist * math.sin(ang), rng.uniform(-math.pi, math.pi))
        r = rng.uniform(40, 60)
        o = orbit(pose, sh.boundary[::4], r, rng.uniform(30, 50), LASER, margin=MARGIN)
        assert o.max_curvature() <= 1 / r + 1e-15
        pts = o.sample(CHECK_STEP)[:, :2]
        assert not sh.contains(pts).any()
        assert sh.distance(pts).min() >= MARGIN + CHECK_STEP / 2


def test_lap_too_close_to_another_obstacle_is_refused():
    target = SHAPES["circle"]
    # a second obstacle 10 m outside the lap: within the margin of it
    other = make_circle((0.0, 300.0 + 60.0 + STANDOFF + 10.0 + 15.0), 15.0)
    with pytest.raises(NoSafePath, match="lap"):
        orbit((0.0, 0.0, math.pi / 2), target.boundary, RADIUS, STANDOFF, LASER, margin=MARGIN,
              obstacles=[other.boundary])
    # with it far away, the same orbit is fine and clears both
    far = make_circle((400.0, 300.0), 15.0)
    o = orbit((0.0, 0.0, math.pi / 2), target.boundary, RADIUS, STANDOFF, LASER, margin=MARGIN,
              obstacles=[far.boundary])
    pts = o.sample(CHECK_STEP)[:, :2]
    assert min(target.distance(pts).min(), far.distance(pts).min()) >= MARGIN + CHECK_STEP / 2


def test_standoff_equal_to_margin_still_orbits():
    sh = SHAPES["ellipse"]
    o = orbit((0.0, 0.0, math.pi / 2), sh.boundary, RADIUS, MARGIN, LASER)
    pts = o.sample(CHECK_STEP)[:, :2]
    assert sh.distance(pts).min() >= MARGIN + CHECK_STEP / 2
