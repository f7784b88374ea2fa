"""The laser's swept free space, and the unseen sides it clips.

Seed 5 of the world suite: a kidney first seen 85 m ahead while orbiting a
peanut beside it; the stand-in for its unseen side (a disc of half the laser
range beyond the seen face) covered air the laser had just swept, every
escape scored within 7.4 m of it, and the flight came to 15.3 m of the kidney.
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Point, Polygon, box

from mapping.freespace import FreeSpace, star_polygon
from service.guidance import GuidanceConfig, Guidance, MapObstacle, Observation
from service.guidance.unseen import FREE_ERODE_M, clip_to_unswept, extrapolated_ring

BEARINGS = np.radians(np.arange(72) * 5.0)


def _scan(sensor, obstacle: Polygon, max_range=120.0):
    """Ranges (72,) of a laser at ``sensor`` against ``obstacle``: inf where nothing within max_range."""
    out = np.full(len(BEARINGS), np.inf)
    for i, b in enumerate(BEARINGS):
        ray = np.array([[sensor[0], sensor[1]],
                        [sensor[0] + max_range * math.cos(b), sensor[1] + max_range * math.sin(b)]])
        from shapely.geometry import LineString

        hit = LineString(ray).intersection(obstacle.exterior)
        if not hit.is_empty:
            pts = np.asarray([g.coords[0] for g in getattr(hit, "geoms", [hit])])
            out[i] = float(np.min(np.hypot(pts[:, 0] - sensor[0], pts[:, 1] - sensor[1])))
    return out


def test_a_scan_of_empty_air_is_free_to_its_range_and_no_reading_is_not():
    r = np.full(72, np.inf)
    star = star_polygon((0.0, 0.0), BEARINGS, np.where(np.isinf(r), 100.0, r))
    assert abs(star.area - math.pi * 100.0 ** 2) / (math.pi * 100.0 ** 2) < 0.01
    r[10:20] = np.nan                            # a blind sector: no wedge there
    fs = FreeSpace(batch=1)
    fs.add_scan((0.0, 0.0), BEARINGS, r, 100.0)
    blind = math.radians(np.mean(np.degrees(BEARINGS[10:20])))
    assert not fs.region.contains(Point(60 * math.cos(blind), 60 * math.sin(blind)))
    assert fs.region.contains(Point(60.0, -20.0))


def test_nothing_behind_an_obstacle_is_called_free():
    ob = Point(0.0, 60.0).buffer(20.0)
    fs = FreeSpace(batch=3)
    for x in (-40.0, 0.0, 40.0):
        fs.add_scan((x, -20.0), BEARINGS, _scan((x, -20.0), ob), 120.0)
    free = fs.region
    assert free.intersection(ob).area < 0.05 * ob.area        # the chords cut a sliver at most
    assert not free.contains(Point(0.0, 95.0))                  # the shadow behind it
    assert fs.version >= 1 and fs.scans == 3


def test_the_unseen_side_loses_the_air_the_laser_swept_and_keeps_the_obstacle():
    # an 80 x 16 m block first seen on its south face from y = -20 at long
    # range; an earlier pass along y = 215 swept the air north of it (its
    # laser reached down to y = 95, short of the block)
    ob = box(-40.0, 52.0, 40.0, 68.0)
    fs = FreeSpace(batch=1)
    for x in np.arange(-160.0, 161.0, 20.0):
        fs.add_scan((x, 215.0), BEARINGS, _scan((x, 215.0), ob), 120.0)
    seen = []
    for x in (-30.0, 0.0, 30.0):
        r = _scan((x, -20.0), ob)
        fs.add_scan((x, -20.0), BEARINGS, r, 120.0)
        hit = np.isfinite(r)
        seen += list(zip(x + r[hit] * np.cos(BEARINGS[hit]), -20.0 + r[hit] * np.sin(BEARINGS[hit])))
    seen = np.asarray(seen)
    seen = seen[np.argsort(np.arctan2(seen[:, 1] - 60.0, seen[:, 0]))]
    ring = extrapolated_ring(seen, cap=60.0)
    free = fs.region.buffer(-FREE_ERODE_M)
    clipped = clip_to_unswept(ring, seen, free)
    before, after = Polygon(ring), Polygon(clipped)
    assert after.area < 0.8 * before.area
    # it keeps all of the true obstacle that the stand-in held (the laser never
    # saw through it) and everything it saw
    assert after.buffer(0.5).contains(ob.intersection(before))
    assert all(after.buffer(0.5).contains(Point(p)) for p in seen)
    # and nothing of it lies in air swept more than FREE_ERODE_M clear
    assert after.intersection(free).area < 1.0


def test_without_free_space_the_ring_is_unchanged():
    ring = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert np.array_equal(clip_to_unswept(ring, ring, None), ring)


def test_guidance_plans_round_the_clipped_stand_in():
    # an open obstacle seen on its south face; the swept air covers where its
    # disc would reach back towards the vehicle
    seen = np.array([[-15.0, 50.0], [-8.0, 44.0], [0.0, 42.0], [8.0, 44.0], [15.0, 50.0]])
    ob = MapObstacle(id=1, ring=seen, closed=False, bound_m=math.inf)
    g = Guidance(GuidanceConfig(turn_radius=40.0, laser_range=120.0), route=[[0.0, 1000.0]])
    plain = g.view(Observation(t=1.0, pose=(0.0, -60.0, math.pi / 2), obstacles=(ob,)))
    free = Polygon([(-200, -200), (200, -200), (200, 41), (-200, 41)])   # swept up to just short of it
    clipped = g.view(Observation(t=1.0, pose=(0.0, -60.0, math.pi / 2), obstacles=(ob,), free=free,
                                 free_version=1))
    a0, a1 = Polygon(plain.obstacles[0].ring), Polygon(clipped.obstacles[0].ring)
    assert a1.area <= a0.area
    assert a1.bounds[1] >= 41.0 - FREE_ERODE_M - 1.0      # nothing south of the swept edge less the erosion
