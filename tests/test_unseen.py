"""What guidance assumes an open boundary hides (service/guidance/unseen.py):
behind the seen part, away from the vehicle, whichever way the seen part bends."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from shapely.geometry import Point, Polygon

from service.guidance import Guidance, GuidanceConfig, MapObstacle, Observation
from service.guidance.unseen import extrapolated_ring

CAP = 60.0


def ccw_about(pts, centre=(0.0, 0.0)):
    """``pts`` in order counter-clockwise about ``centre``, as the map gives its bin means."""
    pts = np.asarray(pts, float)
    a = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0])
    return pts[np.argsort(a)]


def test_a_convex_face_seen_from_the_east_hides_its_far_side_to_the_west():
    y = np.linspace(-30.0, 30.0, 13)
    face = ccw_about(np.column_stack([40.0 - 0.02 * y * y, y]))
    region = Polygon(extrapolated_ring(face, CAP))
    assert region.bounds[2] <= 40.0 + 1e-6              # nothing towards the vehicle at x = 150
    assert region.contains(Point(-40.0, 0.0))


def test_a_hollow_seen_from_its_mouth_hides_what_lies_behind_it_not_the_vehicle():
    # a kidney's hollow faces the vehicle at (150, 0): the seen face bends away
    # from it. Ordered by the sign of its area, the disc went to the vehicle's
    # side (x up to 166 m, round the vehicle) and nothing covered the back
    y = np.linspace(-30.0, 30.0, 13)
    hollow = ccw_about(np.column_stack([40.0 + 0.02 * y * y, y]))
    region = Polygon(extrapolated_ring(hollow, CAP))
    assert not region.contains(Point(150.0, 0.0))
    assert region.bounds[2] <= 58.0 + 0.2 * CAP + 1e-6   # the disc overlaps the seen part a little only
    assert region.contains(Point(-40.0, 0.0))


def test_most_of_a_circle_seen_gives_that_circle_grown_for_corners():
    a = np.linspace(-2.4, 2.4, 30)
    arc = np.column_stack([50.0 * np.cos(a), 50.0 * np.sin(a)])
    region = Polygon(extrapolated_ring(arc, CAP))
    assert region.contains(Point(-49.0, 0.0))                     # the unseen west side
    assert region.bounds[0] >= -CAP - 1e-6                        # not a cap disc beyond it


def test_a_fitted_open_ring_is_grown_round_its_own_circle_not_beside_some_edge():
    # the map's splinegon of an open track bridges the gap with a curve
    # densified at 0.5 m: no edge of it is the gap
    cfg = GuidanceConfig(turn_radius=40.0, margin=20.0, standoff=50.0, laser_range=2 * CAP)
    g = Guidance(cfg, np.array([[0.0, 800.0]]))
    t = np.linspace(0.0, 2 * math.pi, 900, endpoint=False)
    for r, grown in ((20.0, 1.3 * 20.0), (70.0, 70.0)):
        ring = np.column_stack([r * np.cos(t), r * np.sin(t)])
        ob = MapObstacle(id=1, ring=ring, closed=False, bound_m=r, coverage=0.5, fitted=True)
        o = Observation(t=0.0, pose=(300.0, 0.0, math.pi), velocity=(-18.0, 0.0), obstacles=(ob,),
                        autopilot_mode="AUTO")
        (viewed,) = g.view(o).obstacles
        region = Polygon(viewed.ring)
        assert region.contains(Point(0.0, 0.0).buffer(grown - 0.5))
        assert Point(0.0, 0.0).buffer(grown + 0.5).contains(region)


def test_a_fitted_guess_in_swept_air_is_cut_back_to_the_returns():
    """A needle seen from its west side: the returns lie on a line, and the
    map's splinegon across the gap bulged 40 m west, into air the laser had
    swept, towards the vehicle. Clipped against the splinegon's own hull it
    stayed (seed 14 of the suite: the route beside the needle read as 9 m
    inside it, and no escape was flown). Kept is what touches the returns."""
    cfg = GuidanceConfig(turn_radius=40.0, margin=20.0, standoff=50.0, laser_range=2 * CAP)
    g = Guidance(cfg, np.array([[0.0, 800.0]]))
    y = np.linspace(-50.0, 50.0, 41)
    face = np.column_stack([np.zeros_like(y), y])                      # the returns, x = 0
    t = np.linspace(-math.pi / 2, math.pi / 2, 200)
    bulge = np.column_stack([-40.0 * np.cos(t), 50.0 * np.sin(t)])     # the guess, west of the face
    fitted = np.vstack([face[::-1], bulge[1:-1]])
    free = Polygon([(-200.0, -150.0), (-1.0, -150.0), (-1.0, 150.0), (-200.0, 150.0)])   # swept, west
    ob = MapObstacle(id=1, ring=fitted, closed=False, bound_m=50.0, coverage=0.3, fitted=True, seen=face)
    o = Observation(t=0.0, pose=(-120.0, 0.0, math.pi / 2), velocity=(0.0, 18.0), obstacles=(ob,),
                    autopilot_mode="AUTO", free=free, free_version=1)
    (viewed,) = g.view(o).obstacles
    region = Polygon(viewed.ring)
    assert not region.contains(Point(-20.0, 0.0))                     # the guess in swept air is gone
    assert region.buffer(1.0).contains(Point(0.0, 0.0))                 # the returns stay
    # without the returns the splinegon's hull came back whole
    (old,) = g.view(replace(o, obstacles=(replace(ob, seen=None),), free_version=2)).obstacles
    assert Polygon(old.ring).contains(Point(-20.0, 0.0))


def test_a_stand_in_round_the_vehicle_is_cut_back_short_of_the_returns():
    """The vehicle flies where it is: an open obstacle's stand-in that holds
    it is wrong there (seen at a first sighting: every escape and the flown
    path read 137 m inside, and nothing was flown for 2 s). A disc about the
    vehicle, reaching to FREE_ERODE_M short of the nearest return, is cut."""
    from service.guidance.unseen import FREE_ERODE_M, off_the_vehicle

    face = np.column_stack([np.linspace(-30.0, 30.0, 13), np.full(13, 100.0)])   # returns 100 m north
    huge = np.asarray(Point(0.0, 150.0).buffer(200.0).exterior.coords)[:-1]    # a stand-in round (0, 0)
    ring = off_the_vehicle(huge, face, (0.0, 0.0))
    region = Polygon(ring)
    assert not region.contains(Point(0.0, 0.0))
    assert not region.contains(Point(0.0, 100.0 - FREE_ERODE_M - 2.0))
    assert region.buffer(0.6).contains(Point(0.0, 100.0))                      # the returns stay
    assert region.contains(Point(0.0, 250.0))                                  # the far side stays
    # a stand-in that leaves the vehicle out is not touched
    small = np.asarray(Point(0.0, 150.0).buffer(60.0).exterior.coords)[:-1]
    assert np.array_equal(off_the_vehicle(small, face, (0.0, 0.0)), small)
