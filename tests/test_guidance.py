"""The guidance core, driven through every transition with synthetic maps and
poses: no MAVLink, no subprocess, no sleeps. Planning runs inline (solve)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.guidance import (CommandAction, DoneMode, EventAction, Guidance, GuidanceConfig, HoldMode, HomeMode,
                              MapObstacle, MissionPlan, Observation, OrbitMode, PausedMode, PlanAction,
                              PlanResult, RejoinMode, RouteMode, UploadAction, gate, solve)
from service.guidance.core import _nearest_on, _polyline_to, _walk
from service.guidance.track import flown_path
from service.guidance.types import Loiter

CFG = GuidanceConfig(turn_radius=40.0, margin=20.0, standoff=50.0, laser_range=120.0)
ROUTE = np.array([[0.0, 800.0], [600.0, 800.0]])


def circle(cx, cy, r, n=180):
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def obst(i, ring, closed=False, bound=1.0):
    return MapObstacle(id=i, ring=ring, closed=closed, bound_m=bound, coverage=1.0 if closed else 0.5)


def obs(t, pose=(0.0, 0.0, math.pi / 2), obstacles=(), mode="AUTO", speed=18.0):
    v = (speed * math.cos(pose[2]), speed * math.sin(pose[2]))
    return Observation(t=t, pose=pose, velocity=v, obstacles=tuple(obstacles), autopilot_mode=mode)


def kinds(acts, cls=EventAction):
    return [a.event["kind"] for a in acts if isinstance(a, cls)]


def plans(acts):
    return [a.request for a in acts if isinstance(a, PlanAction)]


def uploads(acts):
    return [a.mission for a in acts if isinstance(a, UploadAction)]


def fly(g, o, acts):
    """Solve every plan inline and confirm every upload; returns all actions seen."""
    seen = list(acts)
    todo = list(acts)
    while todo:
        a = todo.pop(0)
        if isinstance(a, PlanAction):
            more = g.planned(solve(a.request), o)
        elif isinstance(a, UploadAction):
            more = g.uploaded(a.mission, True, o)
        else:
            more = []
        seen += more
        todo += more
    return seen


def test_start_plans_the_route_and_uploads_a_checked_mission():
    g = Guidance(CFG, ROUTE)
    o = obs(0.0)
    acts = g.tick(o)
    (req,) = plans(acts)
    assert req.kind == "route" and req.reason == "start"
    seen = fly(g, o, acts)
    (m,) = uploads(seen)
    assert m.kind == "route" and m.loiter is not None      # never runs off the mission's end
    assert isinstance(g.mode, RouteMode) and g.flown is m


def test_an_obstacle_found_across_the_path_is_evaded_at_once():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(0.0, 400.0, 60.0), closed=False)
    o = obs(10.0, pose=(0.0, 250.0, math.pi / 2), obstacles=[ob])
    acts = g.tick(o)
    assert "evade" in kinds(acts) and plans(acts) == []      # no wait for the worker
    (m,) = uploads(acts)
    assert m.loiter is not None and gate(m.flown(), [ob], CFG.margin).ok
    fly(g, o, acts)
    assert isinstance(g.mode, RouteMode)                     # the mode stands
    (req,) = plans(g.tick(obs(10.5, pose=(0.0, 255.0, math.pi / 2), obstacles=[ob])))
    assert req.kind == "orbit"


def test_a_glimpse_on_the_path_far_ahead_is_evaded_and_not_orbited():
    # one ray on a narrow end 110 m ahead (mapping.glimpses): nothing to go
    # round yet, but what lies behind it must be kept clear of
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    tip = MapObstacle(id=-1, ring=np.array([[0.0, 360.0]]), closed=False, bound_m=math.inf)
    o = obs(10.0, pose=(0.0, 250.0, math.pi / 2), obstacles=[tip])
    (seen,) = g.view(o).obstacles
    assert len(seen.ring) > 3 and seen.ring[:, 1].max() >= 360.0 + 0.5 * CFG.laser_range
    acts = g.tick(o)
    assert "evade" in kinds(acts) and plans(acts) == []
    (m,) = uploads(acts)
    assert gate(m.flown(), [seen], CFG.margin).ok
    fly(g, o, acts)
    assert all(r.kind != "orbit" for r in plans(g.tick(obs(10.5, pose=(0.0, 255.0, math.pi / 2), obstacles=[tip]))))


def test_found_obstacle_is_orbited_along_its_contour_then_rejoined():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(300.0, 400.0, 60.0), closed=False)   # beside the route, not across it
    o = obs(10.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    acts = g.tick(o)
    (req,) = plans(acts)
    assert req.kind == "orbit" and req.targets == (1,)
    seen = fly(g, o, acts)
    (m,) = uploads(seen)
    assert m.loop_from is not None                          # the lap repeats (DO_JUMP)
    assert isinstance(g.mode, OrbitMode) and g.mode.targets == (1,)
    # the lap keeps at least margin + tracking from the ring, and at most 0.6 laser range
    from shapely.geometry import LinearRing, Polygon

    lap = LinearRing(m.points[m.loop_from - 1:])
    assert lap.distance(Polygon(ob.ring)) >= CFG.margin + CFG.tracking_allowance - 3.0
    # closed: keep orbiting for orbit_after_close_s, then rejoin
    closed = obst(1, ob.ring, closed=True, bound=1.5)
    d = m.points[m.loop_from + 1] - m.points[m.loop_from]
    on_lap = tuple(m.points[m.loop_from]) + (math.atan2(d[1], d[0]),)    # on the lap, along it
    o2 = obs(20.0, pose=on_lap, obstacles=[closed])
    assert plans(g.tick(o2)) == [] and g.mode.closed_at == 20.0
    o3 = obs(20.0 + CFG.orbit_after_close_s + 0.1, pose=on_lap, obstacles=[closed])
    acts = g.tick(o3)
    assert isinstance(g.mode, RejoinMode) and [r.kind for r in plans(acts)] == ["route"]
    seen = fly(g, o3, acts)
    assert "rejoin_route" in kinds(seen) and isinstance(g.mode, RouteMode)
    assert 1 in g.orbit_done


def test_an_orbit_that_never_closes_is_abandoned_after_max_laps():
    g = Guidance(CFG, ROUTE)
    ob = obst(1, circle(300.0, 400.0, 60.0))
    o = obs(0.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    fly(g, o, g.tick(o))
    assert isinstance(g.mode, OrbitMode)
    late = obs(g.mode.since + CFG.max_laps * g.mode.lap_s + 1.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    acts = g.tick(late)
    assert "orbit_abandoned" in kinds(acts) and isinstance(g.mode, RejoinMode)


def test_two_obstacles_too_close_for_a_lap_round_one_are_orbited_together():
    g = Guidance(CFG, ROUTE)
    a = obst(1, circle(300.0, 400.0, 50.0))
    b = obst(2, circle(450.0, 400.0, 50.0), closed=True)   # 50 m gap: no lap between them
    o = obs(0.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[a, b])
    seen = fly(g, o, g.tick(o))
    assert "orbit_joint" in kinds(seen)
    # in the one job: no failed lap round one alone first, a worker round trip lost
    assert [r.kind for r in plans(seen)] == ["orbit"] and "no_safe_path" not in kinds(seen)
    (m,) = uploads(seen)
    assert m.kind == "orbit" and set(m.targets) == {1, 2}
    assert gate(m.flown(), [a, b], CFG.margin).ok


def test_a_refused_upload_is_never_handed_out_and_is_reported():
    g = Guidance(CFG, ROUTE)
    o0 = obs(0.0)
    acts = g.tick(o0)
    (req,) = plans(acts)
    # the map grew while planning: an obstacle now sits across the planned path
    wall = obst(7, circle(0.0, 400.0, 80.0), closed=True)
    o = obs(1.0, obstacles=[wall])
    bad = PlanResult(req.id, "route", MissionPlan(points=np.array([[0.0, 0.0], [0.0, 800.0]]), kind="route"))
    out = g.planned(bad, o)
    assert "upload_refused" in kinds(out) and uploads(out) == []
    assert [r.kind for r in plans(out)] == ["route"]           # planned again from now
    # once too often: hold on a checked loiter
    for _ in range(CFG.max_refusals):
        (req,) = plans(out)
        out = g.planned(PlanResult(req.id, "route", bad.mission), o)
    assert isinstance(g.mode, HoldMode)
    (hreq,) = plans(out)
    assert hreq.kind == "hold"
    seen = fly(g, o, out)
    (m,) = uploads(seen)
    assert m.loiter is not None and gate(m.flown(), [wall], CFG.margin).ok


def test_no_safe_path_holds_and_escalates_to_home_and_rtl():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    o = obs(5.0)
    req = plans(g.tick(obs(5.0, obstacles=[obst(3, circle(300, 300, 10))])))  # nothing to orbit: closed below
    g.pending = None
    failing = obst(3, circle(300.0, 300.0, 10.0), closed=True)
    g._retry_at = 0.0
    acts = g.tick(obs(6.0, obstacles=[failing]))
    (req,) = plans(acts)
    out = g.planned(PlanResult(req.id, "route", error="no candidate route kept the margin"), o)
    assert "no_safe_path" in kinds(out) and isinstance(g.mode, HoldMode)
    fly(g, o, out)
    lap = g.mode.lap_s
    assert math.isfinite(lap)
    ev = []
    t = g.mode.since
    for laps in (1.1, 2.1, 4.1):
        t = g.mode.since + laps * lap if isinstance(g.mode, HoldMode) else t + 1
        a = g.tick(obs(t, obstacles=[failing]))
        ev += kinds(a)
        for r in plans(a):
            if r.kind == "route":
                a2 = g.planned(PlanResult(r.id, "route", error="no candidate route kept the margin"), obs(t))
                ev += kinds(a2)
                fly(g, obs(t), [x for x in a2 if not isinstance(x, EventAction)])
    assert "hold_escalated" in ev and "waypoint_skipped" in ev and "give_up" in ev
    assert isinstance(g.mode, HomeMode) or g.next_wp >= len(ROUTE)
    assert g.wp_state[0] == "dropped"
    # home fails too: RTL
    g.mode = HomeMode(reason="test")
    g.pending = None
    g.flown = None
    a = g.tick(obs(t + 10))
    (r,) = plans(a)
    out = g.planned(PlanResult(r.id, "home", error="nope"), obs(t + 10))
    assert any(isinstance(x, CommandAction) and x.name == "rtl" for x in out)


def test_a_waypoint_inside_an_obstacle_is_moved_clear_or_dropped():
    route = np.array([[0.0, 400.0], [600.0, 800.0]])
    g = Guidance(CFG, route)
    ob = obst(1, circle(0.0, 400.0, 40.0), closed=True)
    acts = g.tick(obs(0.0, pose=(0.0, -300.0, math.pi / 2), obstacles=[ob]))
    assert "waypoint_moved" in kinds(acts)
    q = g.targets[0]
    need = CFG.margin + CFG.tracking_allowance + ob.bound()
    # clear of the planning margin by a quarter turn radius, so that the
    # route to it and on need not hug the margin on both sides
    slack = 0.25 * CFG.turn_radius
    assert 40.0 + need + slack - 0.5 <= math.hypot(q[0], q[1] - 400.0) <= 40.0 + need + slack + 1.0
    assert g.waypoint_report()[0]["moved"]
    # a waypoint deep inside a huge obstacle, nothing safe near: dropped
    g2 = Guidance(CFG, np.array([[0.0, 0.0], [2000.0, 0.0]]))
    huge = obst(2, circle(0.0, 0.0, 900.0), closed=True)
    acts = g2.tick(obs(0.0, pose=(1500.0, 0.0, 0.0), obstacles=[huge]))
    assert "waypoint_dropped" in kinds(acts) and g2.wp_state[0] == "dropped"


def test_a_waypoint_moved_off_what_an_open_boundary_might_hide_is_flown_as_given_once_clear():
    """A waypoint moved off an open obstacle's stand-in (what its unseen side
    might hide) is restored, and the route re-planned to it, once the laser
    has seen that air: moved for good, it was passed 54 m off (seed 7 of the
    suite, under a trial stand-in) though it stood clear of the true obstacle."""
    route = np.array([[0.0, 400.0], [600.0, 800.0]])
    g = Guidance(CFG, route)
    g.orbit_done.add(1)                                 # not orbited: the route stays flown
    big = obst(1, circle(60.0, 400.0, 50.0))            # the stand-in: 10 m from the waypoint
    start = obs(0.0, pose=(0.0, -300.0, math.pi / 2), obstacles=[big])
    seen = fly(g, start, g.tick(start))
    assert "waypoint_moved" in kinds(seen) and g.wp_moved[0] is not None
    # seen since: the obstacle is a 20 m disc 70 m off, clear of the margin
    small = obst(1, circle(70.0, 400.0, 20.0))
    later = obs(10.0, pose=(0.0, -120.0, math.pi / 2), obstacles=[small])
    acts = g.tick(later)
    (req,) = plans(acts)
    assert req.kind == "route" and req.reason == "waypoint_clear"
    seen = fly(g, later, acts)
    assert "waypoint_restored" in kinds(seen)
    assert g.wp_moved[0] is None and np.allclose(g.targets[0], route[0])
    assert not g.waypoint_report()[0]["moved"]


def _headings(g, at, centre):
    """(toward, aside): a heading at ``at`` for the next waypoint, and one square to it
    that points away from ``centre`` (rad ENU)."""
    to = g.targets[g.next_wp] - np.asarray(at)
    toward = math.atan2(to[1], to[0])
    aside = [toward + math.pi / 2, toward - math.pi / 2]
    out = np.asarray(at) - np.asarray(centre)
    aside.sort(key=lambda h: -(math.cos(h) * out[0] + math.sin(h) * out[1]))
    return toward, aside[0]


@pytest.mark.parametrize("coverage, rejoin_after", [(0.95, CFG.orbit_after_close_s), (1.0, CFG.orbit_after_full_s)])
def test_a_closed_boundary_is_left_early_once_every_bin_is_seen_heading_for_the_next_waypoint(coverage, rejoin_after):
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(300.0, 400.0, 60.0), closed=False)
    o = obs(10.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    m = uploads(fly(g, o, g.tick(o)))[-1]
    assert isinstance(g.mode, OrbitMode)
    closed = replace(obst(1, ob.ring, closed=True, bound=1.5), coverage=coverage)
    at = m.points[m.loop_from]
    toward, aside = _headings(g, at, (300.0, 400.0))
    g.tick(obs(20.0, pose=(*at, toward), obstacles=[closed]))
    assert g.mode.closed_at == 20.0
    g.tick(obs(20.0 + rejoin_after - 0.2, pose=(*at, toward), obstacles=[closed]))
    assert isinstance(g.mode, OrbitMode)
    # heading away from the next waypoint: the lap goes on ...
    g.tick(obs(20.0 + rejoin_after + 0.1, pose=(*at, aside), obstacles=[closed]))
    assert isinstance(g.mode, OrbitMode)
    # ... until it heads for it
    acts = g.tick(obs(20.0 + rejoin_after + 0.2, pose=(*at, toward), obstacles=[closed]))
    assert isinstance(g.mode, RejoinMode) and [r.kind for r in plans(acts)] == ["route"]


def test_a_closed_boundary_is_left_a_lap_later_whatever_the_heading():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(300.0, 400.0, 60.0), closed=False)
    o = obs(10.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    m = uploads(fly(g, o, g.tick(o)))[-1]
    closed = obst(1, ob.ring, closed=True, bound=1.5)
    at = m.points[m.loop_from]
    _toward, aside = _headings(g, at, (300.0, 400.0))
    g.tick(obs(20.0, pose=(*at, aside), obstacles=[closed]))
    lap = g.mode.lap_s
    assert math.isfinite(lap)
    g.tick(obs(20.0 + CFG.orbit_after_close_s + lap - 0.2, pose=(*at, aside), obstacles=[closed]))
    assert isinstance(g.mode, OrbitMode)
    acts = g.tick(obs(20.0 + CFG.orbit_after_close_s + lap + 0.1, pose=(*at, aside), obstacles=[closed]))
    assert isinstance(g.mode, RejoinMode) and [r.kind for r in plans(acts)] == ["route"]


def test_a_waypoint_inside_an_orbited_obstacle_is_moved_onto_the_lap_and_reached_there():
    # waypoint 0 stands inside the obstacle found on the way: the lap is the closest
    # safe approach the flight makes, so it is reached on the lap, not by a detour
    # back to it after the boundary closed
    route = np.array([[300.0, 400.0], [600.0, 800.0]])
    g = Guidance(CFG, route)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(300.0, 400.0, 60.0), closed=False)
    o = obs(10.0, pose=(150.0, 250.0, math.pi / 2), obstacles=[ob])
    seen = fly(g, o, g.tick(o))          # across the route: evaded first, then orbited
    o = obs(10.5, pose=(150.0, 255.0, math.pi / 2), obstacles=[ob])
    seen += fly(g, o, g.tick(o))
    m = uploads(seen)[-1]
    assert m.kind == "orbit" and isinstance(g.mode, OrbitMode)
    moved = [a.event for a in seen if isinstance(a, EventAction) and a.event["kind"] == "waypoint_moved"]
    assert [e["index"] for e in moved] == [0] and moved[0]["onto"] == "orbit_lap"
    from shapely.geometry import LinearRing, Point

    lap = LinearRing(m.points[m.loop_from:])
    q = g.targets[0]
    assert lap.distance(Point(*q)) < 1e-6                   # on the lap
    assert lap.distance(Point(300.0, 400.0)) == pytest.approx(math.hypot(q[0] - 300.0, q[1] - 400.0), abs=1e-6)
    assert g.wp_state[0] == "pending" and g.waypoint_report()[0]["moved"]
    # closed, every bin seen, the waypoint still ahead on the lap: the lap goes on
    closed = obst(1, ob.ring, closed=True, bound=1.5)
    far = m.points[m.loop_from + 1]
    far = far if np.hypot(*(far - q)) > 2 * CFG.reach_radius else m.points[m.loop_from]
    g.tick(obs(20.0, pose=(far[0], far[1], 0.0), obstacles=[closed]))
    g.tick(obs(20.0 + CFG.orbit_after_close_s + 1.0, pose=(far[0], far[1], 0.0), obstacles=[closed]))
    assert isinstance(g.mode, OrbitMode)
    # the vehicle passes it on the lap (along the lap): reached, then the rejoin
    lap_pts = np.asarray(m.points[m.loop_from:], float)
    k = int(np.argmin(np.hypot(*(lap_pts - q).T)))
    d = lap_pts[(k + 1) % len(lap_pts)] - lap_pts[k]
    on = obs(20.0 + CFG.orbit_after_close_s + 2.0, pose=(q[0], q[1], math.atan2(d[1], d[0])), obstacles=[closed])
    seen = fly(g, on, g.tick(on))
    assert "waypoint_reached" in kinds(seen)
    assert g.wp_state[0] == "reached" and g.next_wp == 1
    # on along the lap to where it heads for waypoint 1: the rejoin
    tangents = [(lap_pts[(j + 1) % len(lap_pts)] - lap_pts[j], lap_pts[j]) for j in range(len(lap_pts))]
    d, at = max(tangents, key=lambda ta: float(np.dot(ta[0] / np.linalg.norm(ta[0]), g.targets[1] - ta[1])
                                            / np.linalg.norm(g.targets[1] - ta[1])))
    on = obs(20.0 + CFG.orbit_after_close_s + 3.0, pose=(at[0], at[1], math.atan2(d[1], d[0])), obstacles=[closed])
    assert "rejoin_route" in kinds(fly(g, on, g.tick(on)))
    # a waypoint clear of the orbited obstacle is not touched
    g2 = Guidance(CFG, ROUTE)
    fly(g2, obs(0.0), g2.tick(obs(0.0)))
    seen2 = fly(g2, o, g2.tick(o))
    assert "waypoint_moved" not in kinds(seen2) and np.allclose(g2.targets, ROUTE)


def test_modes_the_service_did_not_set_stop_steering_until_auto_returns():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    acts = g.tick(obs(1.0, mode="RTL"))
    assert "steering_stopped" in kinds(acts) and isinstance(g.mode, PausedMode)
    ob = obst(1, circle(0.0, 400.0, 60.0))
    for t, m in ((2.0, "RTL"), (3.0, "MANUAL"), (4.0, "LOITER")):
        a = g.tick(obs(t, pose=(0.0, 250.0, math.pi / 2), obstacles=[ob], mode=m))
        assert plans(a) == [] and uploads(a) == []
    a = g.tick(obs(5.0, mode="AUTO"))
    assert "steering_resumed" in kinds(a) and isinstance(g.mode, RouteMode)
    assert [r.kind for r in plans(a)] == ["route"]            # planned anew from where it is


def test_before_auto_was_ever_seen_the_route_is_uploaded_preflight():
    g = Guidance(CFG, ROUTE)
    a = g.tick(obs(0.0, mode="MANUAL"))
    assert [r.kind for r in plans(a)] == ["route"]


def test_a_route_plan_is_superseded_by_a_newly_found_obstacle():
    g = Guidance(CFG, ROUTE)
    (req,) = plans(g.tick(obs(0.0)))
    ob = obst(1, circle(0.0, 400.0, 60.0))
    o = obs(1.0, pose=(0.0, 250.0, math.pi / 2), obstacles=[ob])
    (oreq,) = plans(g.tick(o))
    assert oreq.kind == "orbit"
    assert g.planned(solve(req), o) == []                     # stale: ignored


def test_every_waypoint_reached_completes_the_route():
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    g.tick(obs(10.0, pose=(0.0, 790.0, 0.0)))
    acts = g.tick(obs(40.0, pose=(595.0, 800.0, 0.0)))
    assert kinds(acts).count("waypoint_reached") == 1 and "route_complete" in kinds(acts)
    assert isinstance(g.mode, DoneMode) and g.route_complete


def test_gate_counts_a_closed_obstacles_bound_and_the_margin():
    ring = circle(0.0, 0.0, 50.0)
    path = np.array([[-200.0, 75.0], [200.0, 75.0]])            # 25 m from the ring
    assert gate(path, [obst(1, ring, closed=True, bound=1.0)], 20.0).ok
    assert not gate(path, [obst(1, ring, closed=True, bound=10.0)], 20.0).ok
    assert gate(path, [obst(1, ring, closed=False, bound=100.0)], 20.0).ok   # open: the ring, re-planned as it grows
    assert not gate(np.array([[-200.0, 0.0], [200.0, 0.0]]), [obst(1, ring, closed=False)], 20.0).ok


def test_the_plan_starts_ahead_of_the_vehicle_along_the_flown_path():
    path = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]])
    k, s, d = _nearest_on(path, (50.0, 3.0))
    assert k == 0 and s == pytest.approx(0.5) and d == pytest.approx(3.0)
    x, y, h = _walk(path, k, s, 80.0)
    assert (x, y) == pytest.approx((100.0, 30.0)) and h == pytest.approx(math.pi / 2)


def test_signed_clearance_tells_a_graze_from_a_crossing():
    from service.guidance.gate import clearances, signed_clearance

    ob = obst(1, circle(0.0, 0.0, 50.0), closed=True, bound=1.0)
    through, graze, clear = ([[-200.0, y], [200.0, y]] for y in (0.0, 45.0, 80.0))
    # clearances says 0 - bound for any crossing; the signed figure goes as deep as the path does
    assert clearances(through, [ob])[0][1] == pytest.approx(clearances(graze, [ob])[0][1])
    assert signed_clearance(through, [ob]) == pytest.approx(-51.0, abs=0.5)
    assert signed_clearance(graze, [ob]) == pytest.approx(-(50.0 - 45.0) - 1.0, abs=0.5)
    assert signed_clearance(clear, [ob]) == pytest.approx(29.0, abs=0.5)
    # only the first ``length`` m count
    assert signed_clearance(through, [ob], length=100.0) == pytest.approx(50.0 - 1.0, abs=1.0)


def test_escape_circles_are_tangent_to_the_heading_on_both_sides():
    from service.guidance.solve import ESCAPE_RADII, escape_loiters

    start = (10.0, 20.0, math.pi / 2)
    los = escape_loiters(start, 40.0)
    assert len(los) == 2 * len(ESCAPE_RADII)
    for lo in los:
        c = np.asarray(lo.center) - np.asarray(start[:2])
        assert float(np.hypot(*c)) == pytest.approx(lo.radius)
        assert abs(c[1]) < 1e-9                                # the centre lies abeam: tangent at start
        assert lo.clockwise == (c[0] > 0)                       # right of a northbound heading: clockwise


def _into_the_wall():
    """A vehicle flying north at a wall of obstacle 60 m ahead, with no loiter
    near it that keeps the margin: only a least-bad escape is left."""
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    wall = np.array([[-400.0, 300.0], [400.0, 300.0], [400.0, 340.0], [-400.0, 340.0]])
    side_l = np.array([[-120.0, 0.0], [-70.0, 0.0], [-70.0, 300.0], [-120.0, 300.0]])
    side_r = np.array([[70.0, 0.0], [120.0, 0.0], [120.0, 300.0], [70.0, 300.0]])
    obstacles = [obst(1, wall, closed=True, bound=0.0), obst(2, side_l, closed=True, bound=0.0),
                 obst(3, side_r, closed=True, bound=0.0)]
    return g, obstacles


def test_an_evasion_is_judged_as_flown_from_where_its_upload_lands():
    """The old mission is flown until the evasion's upload lands, 3.6 sim s
    (65 m) on here. Judged as if the vehicle turned onto it at once, a hold
    circle beside the vehicle now looked clear; flown from the landing it
    meant a turn back past the obstacle ahead (seed 18 of the suite: gated
    31 m from a neighbour's ring, flown 9 m from it). Whatever is uploaded
    keeps the margin as flown from there, or says it does not."""
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    obstacles = [obst(1, circle(-3.6, 188.9, 31.0), closed=True, bound=0.0),
                 obst(2, circle(-100.6, 159.7, 25.4), closed=True, bound=0.0)]
    o = replace(obs(10.0, pose=(0.0, 60.0, math.pi / 2), obstacles=obstacles), upload_latency_s=3.0)
    acts = g.tick(o)
    assert "evade" in kinds(acts), kinds(acts)
    (m,) = uploads(acts)
    lead = g._evade_lead(o)
    assert lead * o.speed > 60.0
    before = g._remaining(g.view(o))          # what is flown until the upload lands
    land = g._projected_start(o, lead=lead, remaining=before)
    flown = np.vstack([_polyline_to(before, o.speed * lead),
                       flown_path(land, o.speed, m, g.entry_row(m, land), g.track_model)[1:]])
    verdict = gate(flown, obstacles, CFG.margin)
    assert verdict.ok or m.meta.get("best_effort"), verdict


def test_with_no_safe_loiter_the_least_deep_escape_is_flown_not_the_wall():
    from service.guidance.gate import signed_clearance

    g, obstacles = _into_the_wall()
    o = obs(10.0, pose=(0.0, 200.0, math.pi / 2), obstacles=obstacles)
    acts = g.tick(o)
    assert "evade_best_effort" in kinds(acts), kinds(acts)
    (m,) = uploads(acts)
    assert m.meta.get("best_effort")
    ev = next(a.event for a in acts if isinstance(a, EventAction) and a.event["kind"] == "evade_best_effort")
    assert ev["clearance_m"] > ev["flown_clearance_m"] + 1.0
    # flying on crosses the 40 m thick wall (20 m deep at its middle)
    assert ev["flown_clearance_m"] < -15.0
    assert signed_clearance(m.flown(), obstacles) > ev["flown_clearance_m"]


def test_a_best_effort_escape_is_not_swapped_for_a_marginally_better_one():
    from service.guidance.core import ESCAPE_GAIN_M, ESCAPE_SWITCH_GAIN_M

    g, _obstacles = _into_the_wall()
    score = -3.0
    # flying a route: a small gain is worth an escape
    assert g._escape_gain(score - 5.0) == ESCAPE_GAIN_M
    # flying an escape already, as good as when it was chosen: 5 m is not worth another upload
    g.flown = MissionPlan(points=np.zeros((1, 2)), kind="hold", reason="evade",
                          meta={"best_effort": True, "score": score})
    assert g._escape_gain(score - 5.0) == ESCAPE_SWITCH_GAIN_M > 5.0
    # ... unless the new one keeps the margin over its first lap and the flown one does not
    assert g._escape_gain(score - 5.0, score=CFG.margin + 0.5) == ESCAPE_GAIN_M
    assert g._escape_gain(CFG.margin + 1.0, score=CFG.margin + 5.0) == ESCAPE_SWITCH_GAIN_M
    # ... but it is once that escape has turned out much worse than it scored
    g.flown = MissionPlan(points=np.zeros((1, 2)), kind="hold", reason="evade",
                          meta={"best_effort": True, "score": score + 20.0})
    assert g._escape_gain(score - 5.0) == ESCAPE_GAIN_M


def test_an_escape_is_not_swapped_for_one_turning_the_same_way_unless_much_better():
    from service.guidance.core import ESCAPE_GAIN_M, ESCAPE_SWITCH_GAIN_M
    from service.guidance.types import Loiter

    g, _obstacles = _into_the_wall()
    left = Loiter(center=np.array([-60.0, 230.0]), radius=34.0, clockwise=False)
    right = Loiter(center=np.array([60.0, 230.0]), radius=34.0, clockwise=True)
    # flying a left escape that has turned out much worse than it scored
    g.flown = MissionPlan(points=np.zeros((1, 2)), loiter=left, kind="hold", reason="evade",
                          meta={"best_effort": True, "score": 30.0})
    like = MissionPlan(points=np.ones((1, 2)), loiter=left, kind="hold", reason="evade")
    other = MissionPlan(points=np.ones((1, 2)), loiter=right, kind="hold", reason="evade")
    assert g._escape_gain(5.0, like) == ESCAPE_SWITCH_GAIN_M      # another left turn, from further on
    assert g._escape_gain(5.0, like, CFG.margin) == ESCAPE_GAIN_M  # ... that keeps the margin
    assert g._escape_gain(5.0, other) == ESCAPE_GAIN_M            # a turn the other way
    # flying a route: any escape that gains a little is worth it
    g.flown = MissionPlan(points=np.zeros((2, 2)), kind="route", reason="start")
    assert g._escape_gain(5.0, like) == ESCAPE_GAIN_M


def test_seed_14s_left_escape_is_kept_while_the_sliver_ahead_is_seen():
    """Seed 14 of the suite (the service's mission trace): orbiting one
    obstacle, a sliver is found 107 m ahead and a least-bad left escape is
    flown. A second later more of the sliver is mapped, that escape scores
    15 m and a like left circle drawn from further on 18 m. Before, it was
    swapped (and so every second for 8 s: the vehicle never began its turn
    and flew into the sliver, true clearance -3.6 m); now it is kept."""
    from service.guidance.types import Loiter

    doc = json.loads((Path(__file__).parent / "data" / "seed14_escape.json").read_text())
    cfg = GuidanceConfig(turn_radius=doc["turn_radius_m"], margin=20.0, standoff=50.0,
                         laser_range=doc["laser_range_m"])
    g = Guidance(cfg, np.array([[0.0, 2000.0]]))
    f = doc["flown"]
    lo = f["loiter"]
    g.flown = MissionPlan(points=np.asarray(f["points"], float), kind="hold", reason="evade", meta=dict(f["meta"]),
                          loiter=Loiter(center=np.asarray(lo["center"], float), radius=lo["radius"],
                                        clockwise=lo["clockwise"]))
    nxt = doc["next"]
    obstacles = [obst(o["id"], np.asarray(o["ring"], float), closed=o["closed"], bound=o["bound_m"])
                 for o in nxt["obstacles"]]
    o = g.view(obs(nxt["t"], pose=tuple(nxt["pose"]), obstacles=obstacles, speed=18.1))
    acts = g._evade(o)
    assert "evade" in kinds(acts)                 # the conflict ahead is still seen...
    # ... and the escape flown is kept, unless one that keeps the margin is found
    assert "evade_best_effort" not in kinds(acts), kinds(acts)
    for m in uploads(acts):
        assert not m.meta.get("best_effort") and g.check(m, o).ok


def test_an_evasion_turns_away_from_a_neighbour_not_into_the_gap():
    """Seed 5 of the suite: orbiting one obstacle (on the vehicle's left), the
    next one is found ahead. Both tangent circles keep the margin from what is
    mapped; the left one turns into the gap between the two, the right one
    into open space. The evasion flies the one that stays farthest out."""
    from service.guidance.gate import signed_clearance

    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    left = obst(1, circle(-170.0, 230.0, 30.0), closed=True, bound=0.0)    # the orbited one, to the left
    ahead = obst(2, circle(-60.0, 380.0, 45.0), closed=True, bound=0.0)    # just found, ahead and left
    o = obs(10.0, pose=(0.0, 200.0, math.pi / 2), obstacles=[left, ahead])
    acts = g.tick(o)
    assert "evade" in kinds(acts), kinds(acts)
    (m,) = uploads(acts)
    assert not m.meta.get("best_effort")
    assert m.loiter is not None and m.loiter.clockwise and m.loiter.center[0] > 0.0   # turns right
    row = g.entry_row(m, o.pose)
    path = flown_path(o.pose, o.speed, m, row, g.track_model)
    assert signed_clearance(path, [left, ahead]) > CFG.margin + 10.0


def test_a_plan_the_guard_would_evade_at_once_is_refused_and_planned_again():
    g = Guidance(CFG, ROUTE)
    o = obs(0.0)
    (req,) = plans(g.tick(o))
    # a closed obstacle whose edge the route passes 24 m off, 150 m ahead:
    # inside the guard's margin + pad (27.5 m), outside the gate's margin (20 m)
    ob = obst(1, circle(74.0, 150.0, 50.0), closed=True, bound=0.0)
    o = obs(0.0, obstacles=[ob])
    mission = MissionPlan(points=np.array([[0.0, 0.0], [0.0, 800.0], [600.0, 800.0]]), kind="route",
                          reason="start")
    assert g.check(mission, o, viewed=False).ok
    acts = g.planned(PlanResult(req.id, "route", mission), o)
    assert uploads(acts) == []
    assert "upload_refused" in kinds(acts)
    (again,) = plans(acts)
    assert again.kind == "route" and again.reason == "refused"


def test_a_geofence_transfer_waits_until_guidance_is_quiet():
    """A fence upload holds the link for seconds: it may start only when no
    plan or upload is out and the flown path stays clear for that long plus the
    evasion horizon (an evasion queued behind one flew into an obstacle)."""
    g = Guidance(CFG, ROUTE)
    o = obs(0.0)
    assert not g.quiet(o, 2.0)                                # nothing flown yet
    fly(g, o, g.tick(o))
    assert g.quiet(o, 2.0)
    # an obstacle whose edge the route passes 10 m off, 300 m ahead
    near = obst(1, circle(-70.0, 300.0, 60.0), closed=True, bound=0.0)
    o2 = obs(1.0, obstacles=[near])
    assert not g.quiet(o2, 10.0)                              # 180 m of transfer + the horizon reach it
    far = obst(1, circle(-70.0, 700.0, 60.0), closed=True, bound=0.0)
    assert g.quiet(obs(1.0, obstacles=[far]), 2.0)            # 36 m + the horizon do not
    g.pending = object()
    assert not g.quiet(o, 2.0)                                # a plan is out


def test_an_evasion_that_keeps_the_margin_is_not_evaded_again():
    """The guard reacts at margin + pad on a route, but an evasion loiter that
    keeps the gate's margin is left alone for the mode's plan: otherwise each
    new one that only just keeps it is replaced as soon as it lands."""
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    # an obstacle 18 m beside a loiter circle (the predicted track, a little
    # inside the circle, passes 21 m from it): inside margin + pad, outside the margin
    lo = Loiter((34.0, 220.0), 34.0, True)          # tangent to the heading at (0, 220), turning right
    g.flown = MissionPlan(points=np.array([[0.0, 220.0]]), loiter=lo, kind="hold", reason="evade")
    ob = obst(1, circle(34.0 + 34.0 + 18.0 + 30.0, 220.0, 30.0), closed=True, bound=0.0)
    o = obs(10.0, pose=(0.0, 200.0, math.pi / 2), obstacles=[ob])
    assert "evade" not in kinds(g.tick(o))
    # the same circle flown as a route would be evaded
    g.flown = replace(g.flown, kind="route", reason="start")
    g._last_guard = -math.inf
    assert "evade" in kinds(g.tick(o))


@pytest.mark.parametrize("clockwise", [True, False])
def test_an_end_loiter_is_predicted_on_its_circle_in_its_sense(clockwise):
    """The autopilot's loiter law, not its drawing tracked as waypoints: the
    predicted track settles on the circle and goes round it the way it is
    flown (a clockwise loiter drawn counter-clockwise was a U-turn)."""
    from service.guidance.track import flown_path

    g = Guidance(CFG, ROUTE)
    side = 1.0 if clockwise else -1.0
    lo = Loiter((side * 34.0, 220.0), 34.0, clockwise)   # tangent to the heading at (0, 220)
    m = MissionPlan(points=np.array([[0.0, 220.0]]), loiter=lo, kind="hold", reason="evade")
    drawn = lo.polyline()
    (ax, ay), (bx, by) = drawn[1] - drawn[0], drawn[2] - drawn[1]
    turn = ax * by - ay * bx
    assert (turn < 0) == clockwise
    for row in (0, 1):                 # flying to its start, and on the loiter already
        p = flown_path((0.0, 200.0, math.pi / 2), 18.0, m, row, g.track_model)
        r = np.hypot(p[:, 0] - lo.center[0], p[:, 1] - lo.center[1])
        assert r.max() < 34.0 + 8.0, r.max()
        settled = r[len(r) // 2:]
        assert np.all(np.abs(settled - 34.0) < 6.0)
        a = np.unwrap(np.arctan2(p[:, 1] - lo.center[1], p[:, 0] - lo.center[0]))
        assert (a[-1] < a[0]) == clockwise


def test_on_the_end_loiter_the_guard_follows_the_circle_not_the_last_waypoint():
    """MISSION_CURRENT on the loiter item (row = the number of waypoints)
    is the circle from where the vehicle is: the last waypoint, behind it,
    is not flown again."""
    g = Guidance(CFG, ROUTE)
    lo = Loiter((34.0, 220.0), 34.0, True)
    g.flown = MissionPlan(points=np.array([[0.0, 220.0]]), loiter=lo, kind="hold", reason="evade")
    # half way round, heading south on the circle's east side
    o = obs(10.0, pose=(68.0, 220.0, -math.pi / 2))
    o = replace(o, mission_current=1)
    assert g._current_row(o) == 1
    p = g._remaining(o)
    # round the circle (the start point, across it, was flown to straight)
    r = np.hypot(p[:, 0] - 34.0, p[:, 1] - 220.0)
    assert np.all(np.abs(r - 34.0) < 6.0), r


def test_a_hold_entered_at_its_circle_is_judged_on_the_circle_before_the_autopilot_says_so():
    """Right after an upload no MISSION_CURRENT has come yet (up to 1 sim s):
    a hold sent with its loiter current, its start behind the vehicle, is
    judged as the loiter it is flown as. Judged as a flight back to the
    start, seed 5 of the suite read it 26 m inside the margin, swapped it for
    a turn into the gap it was leaving, and went 32.8 m into a kidney."""
    g = Guidance(CFG, ROUTE)
    pose = (0.0, 220.0, math.pi / 2)
    lo = Loiter((-60.0, 150.0), 40.0, False)            # off the start, behind to the left
    hold = MissionPlan(points=np.array([[0.0, 200.0]]), loiter=lo, kind="hold", reason="evade")
    assert g.entry_row(hold, pose) == 1
    g.flown = hold
    # an obstacle beyond the start, to the right: back to the start is a
    # right turn towards it, the loiter a left turn away
    ob = obst(1, circle(100.0, 215.0, 30.0), closed=True, bound=0.0)
    o = obs(10.0, pose=pose, obstacles=[ob])
    assert o.mission_current is None
    assert g._current_row(o) == 1
    assert "evade" not in kinds(g.tick(o))
    # what the autopilot reports still wins: flown back to its start, the
    # same hold is evaded
    g2 = Guidance(CFG, ROUTE)
    g2.flown = hold
    assert "evade" in kinds(g2.tick(replace(o, mission_current=0)))


@pytest.mark.parametrize("upload_s, lead_s", [(None, 1.5), (0.5, 1.5), (2.5, 3.0), (9.0, 4.0)])
def test_an_evasion_starts_where_the_vehicle_will_be_when_its_upload_lands(upload_s, lead_s):
    # PX4 at 5x took 2.1-3.7 sim s to take an evasion drawn 1.5 s ahead, and the
    # vehicle flew through a circle: the lead is 1.2x the evasions' own upload
    # time, within 1.5-4 s
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(0.0, 400.0, 60.0), closed=False)
    o = replace(obs(10.0, pose=(0.0, 250.0, math.pi / 2), obstacles=[ob]), upload_latency_s=upload_s)
    (m,) = uploads(g.tick(o))
    ahead = float(np.hypot(*(np.asarray(m.points[0]) - (0.0, 250.0))))
    assert ahead == pytest.approx(18.0 * lead_s, abs=3.0)


def test_no_evasion_says_what_was_weighed():
    """Why: two suite worlds went inside the margin after evade_failed and
    refused evasions, and the log did not say how close the best escape had
    come against flying on. The obstacle here is 0.3 m off, ahead and to the
    right: every escape goes inside, and none is better than flying on by
    the gain."""
    g = Guidance(CFG, ROUTE)
    o = obs(0.0)
    fly(g, o, g.tick(o))
    o = obs(10.0, pose=(0.0, 60.0, math.pi / 2), obstacles=[obst(1, circle(35.0, 80.0, 40.0), closed=True, bound=0.0)])
    acts = g.tick(o)
    (ev,) = [a.event for a in acts if isinstance(a, EventAction) and a.event["kind"] == "evade_failed"]
    assert uploads(acts) == []
    assert ev["conflict_in_m"] == 0.0 and ev["escape_m"] < 0.0 and ev["flown_m"] < 0.0
    assert ev["escape_m"] <= ev["flown_m"] + 1.0           # no better than flying on by the gain: not flown


def _dense(points, step=20.0):
    """The polyline through ``points`` sampled every ``step`` m (a Dubins-sampled mission's many items)."""
    out = [np.asarray(points[0], float)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.hypot(*(b - a)) // step))
        out += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.array(out)


@pytest.mark.parametrize("slow", [False, True])
def test_a_plan_whose_slow_upload_would_land_past_its_turn_is_planned_again_from_farther_ahead(slow):
    # PX4 SIH at factor 5 took 5.8 sim s to take a 28-item route: the vehicle
    # flew on past the route's turn, and turning back to it crossed the bean.
    # Here a route turns east 40 m ahead, beside a closed obstacle that the
    # turn back from 110 m on would cross; recent uploads say how long this one takes
    g = Guidance(CFG, ROUTE)
    fly(g, obs(0.0), g.tick(obs(0.0)))
    ob = obst(1, circle(100.0, 190.0, 30.0), closed=True, bound=0.0)
    times = ((9, 2.0), (28, 5.8), (12, 2.6)) if slow else ((9, 0.2), (28, 0.5), (12, 0.3))
    o = replace(obs(5.0, pose=(0.0, 60.0, math.pi / 2), obstacles=[ob]), uploads=times)
    mission = MissionPlan(points=_dense([[0.0, 100.0], [300.0, 100.0], [600.0, 800.0]], step=40.0), kind="route",
                          reason="start")
    assert g.check(mission, o, viewed=False).ok                   # on time it keeps the margin
    (req,) = plans(g._request(o, "route", "map_changed"))
    acts = g.planned(PlanResult(req.id, "route", mission), o)
    if not slow:
        assert len(uploads(acts)) == 1 and "upload_refused" not in kinds(acts)
        return
    assert uploads(acts) == []
    (ev,) = [a.event for a in acts if isinstance(a, EventAction) and a.event["kind"] == "upload_refused"]
    assert ev["late"] is True and ev["upload_s"] > 4.0
    (again,) = plans(acts)
    assert again.reason == "refused"
    # the re-plan starts where the vehicle will be when a plan that slow lands
    ahead = float(np.hypot(*(np.asarray(again.start[:2]) - (0.0, 60.0))))
    assert ahead >= 18.0 * ev["upload_s"]
    # and a plan after it starts at the usual lead again
    (later,) = plans(g._request(o, "route", "map_changed"))
    assert float(np.hypot(*(np.asarray(later.start[:2]) - (0.0, 60.0)))) < ahead / 2


def test_a_joint_lap_is_not_replanned_for_the_sides_its_targets_face_each_other_with():
    # two wide obstacles side by side: the joint lap goes round both, and the
    # sides they turn to each other lie beyond the laser from it. Re-planning
    # cannot change that (the suite re-planned such laps every check, 479 of
    # its 881 uploads, the same lap each time); a target that grows beyond
    # the laser from the lap it went round is
    a, b = obst(1, circle(-250.0, 400.0, 100.0)), obst(2, circle(250.0, 400.0, 100.0))
    g = Guidance(CFG, ROUTE)
    o = obs(0.0, pose=(0.0, 150.0, 0.0), obstacles=(a, b))
    fly(g, o, g._request(o, "orbit", "joint", targets=(1, 2)))
    lap = g.flown
    assert lap is not None and lap.kind == "orbit" and set(lap.targets) == {1, 2}
    ring = np.asarray(lap.points[lap.loop_from:], float)
    inner = np.array([-150.0, 400.0])
    assert np.min(np.hypot(*(ring - inner).T)) > CFG.laser_range + 10.0   # the case
    g.mode = OrbitMode(targets=(1, 2), since=0.0)
    # as the orbit step sees them: each with its unseen side (Guidance.view)
    assert g._orbit_stale(o, list(g.view(o).obstacles)) is None
    # a lap round one obstacle is, once its boundary is seen to run deeper
    # into it than the laser reaches from the lap (a slot to its middle)
    g = Guidance(CFG, ROUTE)
    o = obs(0.0, pose=(0.0, 150.0, 0.0), obstacles=(obst(1, circle(0.0, 400.0, 100.0)),))
    fly(g, o, g._request(o, "orbit", "found", targets=(1,)))
    assert g.flown is not None and g.flown.kind == "orbit"
    g.mode = OrbitMode(targets=(1,), since=0.0)
    assert g._orbit_stale(o, list(g.view(o).obstacles)) is None
    th = np.linspace(0.0, 2 * math.pi, 180, endpoint=False)
    rad = np.where(np.abs(th - math.pi / 2) < math.radians(6.0), 5.0, 100.0)
    slot = np.column_stack([rad * np.cos(th), 400.0 + rad * np.sin(th)])
    o = obs(0.0, pose=(0.0, 150.0, 0.0), obstacles=(obst(1, slot, closed=True),))
    assert g._orbit_stale(o, list(g.view(o).obstacles)) == "orbit_reach"
