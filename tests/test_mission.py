"""Missions sampled from Dubins routes, and the MISSION_ITEM_INT items made of them.

Why: the autopilot flies straight lines between waypoints, so the route it
flies is the polyline through the items. That polyline must stay within the
sagitta tolerance of the planned path on every route (checked here by an
independent Hausdorff measurement with shapely, not by the sampler's own
arithmetic), with as few items as that allows (autopilots hold a few
hundred), and the items must carry MAVLink's conventions exactly: 1e-7
degree integers through pymap3d, the relative-altitude INT frame,
NAV_WAYPOINT with its acceptance radius, seq 0..n-1 with one current item,
and ArduPilot's home at item 0 when asked.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pymap3d
import pytest

from service.planning import items_as_dicts, mission_items, plan_route, polyline_deviation, sample_route
from service.planning.mission import (MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL,
                                      MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _arc_chords)

ORIGIN = (51.6044, -1.6375, 100.0)
#: the Hausdorff check samples the route every HAUSDORFF_STEP m; between
#: samples the path can stray a chord sagitta further: (step/2)^2 / (2 r)
HAUSDORFF_STEP = 0.25
#: lat/lon round trip: 1e-7 deg is ~1.1 cm of latitude
LATLON_TOL_M = 0.02


def _routes(seed, n=20):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        r = rng.uniform(20, 80)
        k = rng.integers(2, 8)
        wp = np.cumsum(rng.uniform(-300, 300, (k, 2)), axis=0)
        yield plan_route((0.0, 0.0, rng.uniform(-3, 3)), wp, r), r


@pytest.mark.parametrize("merge", [False, True])
@pytest.mark.parametrize("tol", [0.5, 2.0, 5.0])
def test_deviation_bound_holds_on_every_route(tol, merge):
    for route, r in _routes(int(tol * 10)):
        m = sample_route(route, tol, merge=merge)
        measured = polyline_deviation(route, m.points, HAUSDORFF_STEP)
        slack = (HAUSDORFF_STEP / 2) ** 2 / (2 * r) + 1e-9
        assert m.max_deviation <= tol + 1e-12
        assert measured <= tol + slack
        # the reported figure is the measured one (up to the measurement's resolution)
        assert abs(measured - m.max_deviation) <= 0.05 * tol + slack
        assert np.allclose(m.points[0], route.poses[0, :2])
        assert np.allclose(m.points[-1], route.end_pose[:2], atol=1e-6)
        assert m.n_items == len(m.points) - 1
        rep = m.report()
        assert rep["items"] == m.n_items and rep["max_deviation_m"] == m.max_deviation


def test_item_count_is_the_fewest_per_arc():
    for route, r in _routes(7):
        m = sample_route(route, 2.0, merge=False)
        expected = 0
        for sg in route.segments():
            if sg.length < 1e-6:
                continue
            if sg.kind == "S":
                expected += 1
                continue
            ang = sg.length / sg.radius
            n = _arc_chords(ang, sg.radius, 2.0)
            expected += n
            # one chord fewer would break the tolerance
            if n > 1:
                assert sg.radius * (1 - math.cos(ang / (2 * (n - 1)))) > 2.0
        # collinear and coincident items are merged, never added
        assert m.n_items <= expected
        # chords across pieces need no more items than chords within them
        assert sample_route(route, 2.0).n_items <= m.n_items


def test_orbits_need_few_items():
    from sitl_stub.shapes import make_bean

    from service.planning import orbit

    o = orbit((0.0, 0.0, math.pi / 2), make_bean((0.0, 320.0), 75.0).boundary, 40.0, 30.0, 120.0, margin=20.0)
    per_piece = sample_route(o, 2.0, merge=False)
    merged = sample_route(o, 2.0)
    assert polyline_deviation(o, merged.points, HAUSDORFF_STEP) <= 2.0 + 1e-3
    # a lap of many short legs: chords of ~2 sqrt(2 r s) = 25-35 m, not one per piece
    assert merged.n_items * 4 < per_piece.n_items
    assert merged.n_items <= o.length / 20.0


def test_straight_route_is_one_item():
    route = plan_route((0, 0, 0), np.array([[500.0, 0.0, 0.0]]), 40.0)
    m = sample_route(route)
    assert m.n_items == 1 and m.max_deviation == 0.0


def test_mission_items_fields_and_geodesy():
    route, _ = next(_routes(3, 1))
    m = sample_route(route, 2.0)
    pts = m.points[1:]
    items = mission_items(pts, ORIGIN, altitude=80.0, acceptance_radius=12.0)
    assert [it.seq for it in items] == list(range(len(pts)))
    assert sum(it.current for it in items) == 1 and items[0].current == 1
    for it, p in zip(items, pts):
        assert it.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and it.command == MAV_CMD_NAV_WAYPOINT
        assert it.param2 == 12.0 and it.z == 80.0 and it.autocontinue == 1 and it.mission_type == 0
        assert isinstance(it.x, int) and isinstance(it.y, int)
        e, n, _ = pymap3d.geodetic2enu(it.x / 1e7, it.y / 1e7, ORIGIN[2], *ORIGIN)
        assert math.hypot(e - p[0], n - p[1]) < LATLON_TOL_M
    json.dumps(items_as_dicts(items))
    d = items_as_dicts(items)[0]
    assert d["lat"] == items[0].x / 1e7 and d["lon"] == items[0].y / 1e7 and d["alt"] == 80.0


def test_ardupilot_home_and_takeoff():
    pts = np.array([[100.0, 0.0], [200.0, 50.0]])
    home = (51.6, -1.6, 95.0)
    items = mission_items(pts, ORIGIN, 60.0, home=home, takeoff_altitude=30.0)
    assert [it.seq for it in items] == [0, 1, 2, 3]
    assert items[0].frame == MAV_FRAME_GLOBAL and items[0].x == 516000000 and items[0].z == 95.0
    assert items[1].command == MAV_CMD_NAV_TAKEOFF and items[1].z == 30.0
    assert [it.command for it in items[2:]] == [MAV_CMD_NAV_WAYPOINT] * 2
    assert sum(it.current for it in items) == 1
    px4 = mission_items(pts, ORIGIN, 60.0)
    assert len(px4) == 2 and px4[0].seq == 0 and px4[0].frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.mark.parametrize("kw", [{"origin": (100.0, 0.0, 0.0)}, {"origin": "x"}, {"altitude": float("nan")},
                                {"acceptance_radius": -1.0}, {"points_enu": [[np.nan, 0.0]]}])
def test_bad_mission_arguments_are_value_errors(kw):
    args = {"points_enu": [[1.0, 2.0]], "origin": ORIGIN, "altitude": 50.0}
    args.update(kw)
    with pytest.raises(ValueError):
        mission_items(**args)


def test_bad_tolerance_is_a_value_error():
    route = plan_route((0, 0, 0), np.array([[500.0, 0.0]]), 40.0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="sagitta"):
            sample_route(route, bad)
