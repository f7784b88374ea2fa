"""Obstacle avoidance never returns an unsafe path, and finds one in ordinary scenes.

Why: the service replaces the operator's route with plan_safe_path's
result whenever the map changes; a path that grazes an obstacle crashes the
vehicle, and one that cannot be flown (curvature above 1/r) is not the one
the vehicle flies. On >= 50 random scenes of 5-10 obstacles of the shapes
the mapper handles (circles, ellipses, superellipses, beans, peanuts; given
to the planner as 0.5 m polylines, as the mapper sends them), every
returned path is checked against the true shapes (sitl_stub.shapes, not the
planner's own samples): outside every shape and at least the margin from
it everywhere, curvature <= 1/r, each leg starting where the previous one
ended. The median length ratio to the obstacle-free Dubins route and the
planning time are printed (bench/bench_planning.py reports them too).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from service.planning import NoSafePath, plan_route, plan_safe_path
from sitl_stub.shapes import make_bean, make_circle, make_ellipse, make_peanut, make_superellipse

RADIUS = 40.0
MARGIN = 20.0
#: the check samples every CHECK_STEP m; the path between samples can come
#: at most CHECK_STEP / 2 closer, so samples must keep margin + CHECK_STEP / 2
CHECK_STEP = 0.2
N_SCENES = 50
#: scenes (built with room between obstacles) in which a path must be found
MIN_SUCCESS = 0.9


def resample(ring, spacing=0.5):
    closed = np.vstack([ring, ring[:1]])
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    si = np.linspace(0, s[-1], max(8, int(math.ceil(s[-1] / spacing))), endpoint=False)
    return np.column_stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])])


def random_shape(rng, c):
    k = rng.integers(5)
    size = rng.uniform(30, 90)
    rot = rng.uniform(0, math.pi)
    if k == 0:
        return make_circle(c, size)
    if k == 1:
        return make_ellipse(c, (size, size * rng.uniform(0.4, 0.9)), rot)
    if k == 2:
        return make_superellipse(c, (size, size * rng.uniform(0.5, 1)), rng.uniform(2.5, 5), rot)
    if k == 3:
        return make_bean(c, size, rotation=rot)
    return make_peanut(c, size * 0.6, size * 0.7, rot)


def scene(rng, area=1400.0):
    n = rng.integers(5, 11)
    shapes = []
    tries = 0
    while len(shapes) < n and tries < 5000:
        tries += 1
        c = rng.uniform([-area / 2, 100], [area / 2, area])
        sh = random_shape(rng, c)
        # room to pass between any two, and the start clear of all
        if all(np.hypot(*(c - o.center)) > sh.extent + o.extent + 2 * MARGIN + 0.5 * RADIUS for o in shapes) \
                and np.hypot(*(c - np.array([0.0, -100.0]))) > sh.extent + MARGIN + 3 * RADIUS:
            shapes.append(sh)
    wps = []
    while len(wps) < rng.integers(2, 5):
        p = rng.uniform([-area / 2, 0], [area / 2, area + 200])
        if all(o.distance(p[None])[0] > MARGIN + RADIUS and not o.contains(p[None])[0] for o in shapes):
            wps.append(p)
    wps.sort(key=lambda p: p[1])
    return shapes, np.array(wps)


def true_clearance(route, shapes):
    """Smallest distance (m) from the route to any true shape, -1 if a sample is inside one."""
    pts = route.sample(CHECK_STEP)[:, :2]
    best = math.inf
    for sh in shapes:
        if sh.contains(pts).any():
            return -1.0
        lo = sh.boundary.min(axis=0) - MARGIN - 5
        hi = sh.boundary.max(axis=0) + MARGIN + 5
        near = np.all((pts >= lo) & (pts <= hi), axis=1)
        if near.any():
            best = min(best, float(sh.distance(pts[near]).min()))
    return best


def assert_flyable(route, r=RADIUS):
    assert route.max_curvature() <= 1.0 / r + 1e-15
    for a, b in zip(route.paths[:-1], route.paths[1:]):
        assert np.allclose(a.goal, b.start, atol=0, rtol=0)
    for p in route.paths:
        end = p.end_pose()
        assert math.hypot(end[0] - p.goal[0], end[1] - p.goal[1]) <= 1e-9 * max(1.0, p.length)


def test_random_scenes_are_safe_and_flyable():
    rng = np.random.default_rng(2024)
    ratios, times, fails, detours = [], [], 0, 0
    pose = (0.0, -100.0, math.pi / 2)
    for _ in range(N_SCENES):
        shapes, wps = scene(rng)
        rings = [resample(s.boundary) for s in shapes]
        t0 = time.perf_counter()
        try:
            route = plan_safe_path(pose, wps, rings, RADIUS, MARGIN)
        except NoSafePath:
            fails += 1
            continue
        times.append(time.perf_counter() - t0)
        clr = true_clearance(route, shapes)
        assert clr >= MARGIN + CHECK_STEP / 2, f"unsafe path: clearance {clr:.3f} m < margin {MARGIN} m"
        assert_flyable(route)
        # the route still visits every waypoint, in order
        visits = [int(np.argmin(np.hypot(*(route.poses[:, :2] - w).T))) for w in wps]
        assert visits == sorted(visits) and all(np.min(np.hypot(*(route.poses[:, :2] - w).T)) < 1e-9 for w in wps)
        free = plan_route(pose, wps, RADIUS).length
        ratios.append(route.length / free)
        detours += route.meta["bypass_points"] > 0
    print(f"\navoidance: {N_SCENES - fails}/{N_SCENES} scenes planned, {detours} with bypass points, "
          f"median length ratio {np.median(ratios):.4f} (max {np.max(ratios):.3f}), "
          f"median time {1e3 * np.median(times):.1f} ms (max {1e3 * np.max(times):.1f} ms)")
    assert (N_SCENES - fails) / N_SCENES >= MIN_SUCCESS
    assert detours >= 10  # the scenes do make the planner work
    assert all(r >= 1.0 - 1e-9 for r in ratios)


def test_no_obstacles_is_the_plain_route():
    wps = np.array([[0.0, 500.0], [300.0, 800.0]])
    a = plan_safe_path((0, 0, 0), wps, [], RADIUS, MARGIN)
    b = plan_route((0, 0, 0), wps, RADIUS)
    assert abs(a.length - b.length) < 1e-9


def test_blocked_direct_path_is_bypassed():
    sh = make_circle((0.0, 300.0), 80.0)
    route = plan_safe_path((0, 0, math.pi / 2), np.array([[0.0, 700.0]]), [resample(sh.boundary)], RADIUS, MARGIN)
    assert route.meta["bypass_points"] >= 1
    assert true_clearance(route, [sh]) >= MARGIN + CHECK_STEP / 2
    assert_flyable(route)


def test_start_too_close_raises():
    sh = make_circle((0.0, 100.0), 80.0)
    with pytest.raises(NoSafePath, match="start"):
        plan_safe_path((0, 10.0, 0.0), np.array([[0.0, 700.0]]), [resample(sh.boundary)], RADIUS, MARGIN)


def test_heading_into_a_wall_too_close_to_turn_raises_rather_than_grazes():
    # 25 m from a long wall, flying straight at it: a 40 m turn cannot keep 20 m
    wall = np.array([[-2000.0, 25.0], [2000.0, 25.0], [2000.0, 400.0], [-2000.0, 400.0]])
    ring = resample(wall, 0.5)
    with pytest.raises(NoSafePath):
        plan_safe_path((0.0, 0.0, math.pi / 2), np.array([[0.0, 1000.0]]), [ring], RADIUS, MARGIN)


def test_waypoint_inside_an_obstacle():
    sh = make_circle((0.0, 300.0), 80.0)
    rings = [resample(sh.boundary)]
    wps = np.array([[0.0, 300.0], [0.0, 700.0]])
    with pytest.raises(NoSafePath, match="waypoint 0"):
        plan_safe_path((0, 0, math.pi / 2), wps, rings, RADIUS, MARGIN)
    route = plan_safe_path((0, 0, math.pi / 2), wps, rings, RADIUS, MARGIN, drop_blocked_waypoints=True)
    assert route.meta["dropped"] == [0]
    assert true_clearance(route, [sh]) >= MARGIN + CHECK_STEP / 2


def test_a_leg_between_two_points_hard_by_one_obstacle_goes_round_it():
    # start and waypoint both just outside the margin, on opposite sides:
    # both lie inside the obstacle's padded K-gon, which must not make the
    # planner wave the straight line through the obstacle (it did)
    sh = make_circle((0.0, 0.0), 50.0)
    rings = [resample(sh.boundary)]
    start = (-(50.0 + MARGIN + 2.0), 0.0, math.pi / 2)
    wps = np.array([[50.0 + MARGIN + 2.0, 0.0]])
    route = plan_safe_path(start, wps, rings, RADIUS, MARGIN)
    assert true_clearance(route, [sh]) >= MARGIN + CHECK_STEP / 2
    assert_flyable(route)


def test_a_waypoint_hard_by_an_obstacle_is_passed_along_its_tangent():
    # the waypoint a moved one would be: 1 m outside the margin, on the far
    # side of the obstacle, with the next waypoint back past the start. A
    # free heading there turns back across the obstacle on every pad; the
    # planner passes it along the obstacle's tangent instead, without loops
    sh = make_circle((0.0, 0.0), 50.0)
    rings = [resample(sh.boundary)]
    d = 50.0 + MARGIN + 1.0
    start = (-d - 20.0, -60.0, -math.pi / 4)
    wps = np.array([[d * math.cos(math.pi / 4), d * math.sin(math.pi / 4)], [-250.0, 300.0]])
    route = plan_safe_path(start, wps, rings, RADIUS, MARGIN)
    assert true_clearance(route, [sh]) >= MARGIN + CHECK_STEP / 2
    assert_flyable(route)
    assert any(np.hypot(*(pose[:2] - wps[0])) < 1e-9 for pose in route.poses)
    for k, p in enumerate(route.paths):
        chord = math.dist(route.poses[k][:2], route.poses[k + 1][:2])
        assert p.length - chord <= math.pi * RADIUS, f"leg {k} loops"


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="margin"):
        plan_safe_path((0, 0, 0), [[0.0, 100.0]], [], RADIUS, -1.0)
    with pytest.raises(ValueError, match="obstacle 0"):
        plan_safe_path((0, 0, 0), [[0.0, 100.0]], [np.zeros((2, 2))], RADIUS, 10.0)
    with pytest.raises(ValueError, match="radius"):
        plan_safe_path((0, 0, 0), [[0.0, 100.0]], [], 0.0, 10.0)


def test_crowded_scenes_never_return_an_unsafe_path():
    # obstacles packed with gaps from nothing to two margins and a waypoint
    # in among them: some scenes have no safe path (or none the planner
    # finds); whatever is returned must still be safe
    rng = np.random.default_rng(77)
    returned = raised = 0
    pose = (0.0, -100.0, math.pi / 2)
    for _ in range(25):
        shapes = []
        while len(shapes) < 8:
            c = rng.uniform([-300, 50], [300, 650])
            sh = random_shape(rng, c)
            if all(np.hypot(*(c - o.center)) > sh.extent + o.extent + rng.uniform(0, 2) * MARGIN for o in shapes) \
                    and np.hypot(*(c - np.array(pose[:2]))) > sh.extent + MARGIN + 2 * RADIUS:
                shapes.append(sh)
        while True:
            w = rng.uniform([-250, 150], [250, 550])
            if all(o.distance(w[None])[0] > MARGIN + 2 and not o.contains(w[None])[0] for o in shapes):
                break
        wps = np.array([w, [0.0, 900.0]])
        try:
            route = plan_safe_path(pose, wps, [resample(s.boundary) for s in shapes], RADIUS, MARGIN)
        except NoSafePath:
            raised += 1
            continue
        returned += 1
        assert true_clearance(route, shapes) >= MARGIN + CHECK_STEP / 2
        assert_flyable(route)
    print(f"\ncrowded: {returned} planned, {raised} NoSafePath")
    assert returned >= 5 and raised >= 1


def test_long_routes_grow_pads_leg_by_leg():
    # ten waypoints zig-zagging through the obstacles: only the legs that
    # fail verification get a bigger pad; every returned route is safe
    rng = np.random.default_rng(9)
    planned = 0
    for _ in range(6):
        shapes, _ = scene(rng)
        wps = []
        while len(wps) < 10:
            p = rng.uniform([-700, 0], [700, 1600])
            if all(o.distance(p[None])[0] > MARGIN + RADIUS and not o.contains(p[None])[0] for o in shapes):
                wps.append(p)
        wps = np.array(sorted(wps, key=lambda p: p[1]))
        try:
            route = plan_safe_path((0.0, -100.0, math.pi / 2), wps, [resample(s.boundary) for s in shapes],
                                   RADIUS, MARGIN)
        except NoSafePath:
            continue
        planned += 1
        assert true_clearance(route, shapes) >= MARGIN + CHECK_STEP / 2
        assert_flyable(route)
        assert len(route.meta["pads_m"]) == len(wps)
    assert planned >= 4
