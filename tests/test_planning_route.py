"""Routes through waypoints: exact chaining, and free headings chosen jointly.

Why: the mission the vehicle flies is a Dubins route through the operator's
waypoints (and the avoidance's bypass points), most with a free heading. The
route must chain exactly (each leg starts where the last ended), pass every
waypoint, stay flyable, and its free headings must be better than choosing
them one at a time: here they are checked against a fine brute-force grid
(one free heading), a coordinate-wise fine grid search and the usual
heuristics (heading towards the next waypoint, the bisector), and the
dynamic programme alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.planning import path_lengths, plan_route, shortest_path

R = 40.0
#: the joint optimum may lose this much (relative) to a fine 1-D search that found another basin
BASIN_TOL = 1e-4
#: length comparisons (m): the refinement stops at ~1e-5 rad, and minima
#: over a heading are often kinks where the length grows like r * dtheta
TOL = 1e-4


def _random_wps(rng, n):
    steps = rng.uniform(60, 400, n)
    ang = np.cumsum(rng.uniform(-2.0, 2.0, n))
    return np.column_stack([np.cumsum(steps * np.cos(ang)), np.cumsum(steps * np.sin(ang))])


def _length(start, wp, heads, r=R):
    poses = np.vstack([np.array(start)[None], np.column_stack([wp, heads])])
    return float(path_lengths(poses[:-1], poses[1:], r).sum())


def _lengths_many(start, wp, heads):
    """(H,) route lengths for H heading vectors (H, N), vectorized."""
    h, n = heads.shape
    pos = np.vstack([np.asarray(start[:2])[None], wp])
    th = np.column_stack([np.full(h, start[2]), heads])
    poses = np.concatenate([np.broadcast_to(pos, (h, n + 1, 2)), th[:, :, None]], axis=2)
    a = poses[:, :-1].reshape(-1, 3)
    b = poses[:, 1:].reshape(-1, 3)
    return path_lengths(a, b, R).reshape(h, n).sum(axis=1)


def test_fixed_headings_chain_exactly():
    rng = np.random.default_rng(1)
    for _ in range(20):
        wp = _random_wps(rng, 5)
        heads = rng.uniform(-math.pi, math.pi, 5)
        route = plan_route((0, 0, 0.3), np.column_stack([wp, heads]), R)
        assert np.allclose(route.poses[1:, 2], heads)
        ref = sum(shortest_path(a, b, R).length for a, b in zip(route.poses[:-1], route.poses[1:]))
        assert abs(route.length - ref) < TOL
        for a, b in zip(route.paths[:-1], route.paths[1:]):
            assert a.goal == b.start
        for p in route.paths:
            end = p.end_pose()
            assert math.hypot(end[0] - p.goal[0], end[1] - p.goal[1]) < 1e-9 * max(1, p.length)
        assert route.max_curvature() <= 1 / R + 1e-15
        pts = route.sample(2.0)
        assert np.array_equal(pts[0], route.poses[0]) and np.array_equal(pts[-1], route.poses[-1])
        # every waypoint is a sample (junctions are always sampled)
        for w in wp:
            assert np.min(np.hypot(*(pts[:, :2] - w).T)) < 1e-9 * 1e3


def test_one_free_heading_matches_a_fine_grid():
    rng = np.random.default_rng(2)
    grid = np.linspace(-math.pi, math.pi, 7200, endpoint=False)
    for _ in range(30):
        wp = _random_wps(rng, 2)
        start = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        last = rng.uniform(-math.pi, math.pi)
        route = plan_route(start, np.array([[*wp[0], np.nan], [*wp[1], last]]), R)
        n = len(grid)
        mid = np.column_stack([np.full(n, wp[0, 0]), np.full(n, wp[0, 1]), grid])
        tot = path_lengths(np.tile(start, (n, 1)), mid, R) + path_lengths(mid, np.tile([*wp[1], last], (n, 1)), R)
        assert route.length <= tot.min() + TOL


def test_free_headings_beat_independent_choices():
    rng = np.random.default_rng(3)
    grid = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    ours, seq = [], []
    for _ in range(25):
        wp = _random_wps(rng, 6)
        start = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        route = plan_route(start, wp, R)
        dp_only = plan_route(start, wp, R, refine=False)
        assert route.length <= dp_only.length + TOL
        pts = np.vstack([[0.0, 0.0], wp])
        towards = np.arctan2(*(np.diff(pts, axis=0)[:, ::-1].T))
        nxt = np.vstack([np.diff(pts, axis=0)[1:], np.diff(pts, axis=0)[-1:]])
        ahead = np.arctan2(nxt[:, 1], nxt[:, 0])
        bis = np.angle(np.exp(1j * towards) + np.exp(1j * ahead))

        def best_alone(i, base):
            h = np.tile(base, (len(grid), 1))
            h[:, i] = grid
            return grid[int(np.argmin(_lengths_many(start, wp, h)))]

        # each heading on a fine grid with the others at the bisector ...
        independent = np.array([best_alone(i, bis) for i in range(len(wp))])
        # ... and one at a time in order, each seeing the ones before
        sequential = bis.copy()
        for i in range(len(wp)):
            sequential[i] = best_alone(i, sequential)
        for heads in (towards, ahead, bis):
            assert route.length <= _length(start, wp, heads) + TOL
        # a fine one-dimensional search can land in another basin that the
        # 7.5 deg joint grid rated a hair worse: better by centimetres at
        # most, never by more than BASIN_TOL of the route
        for heads in (independent, sequential):
            assert route.length <= _length(start, wp, heads) * (1 + BASIN_TOL)
        ours.append(route.length)
        seq.append(min(_length(start, wp, independent), _length(start, wp, sequential)))
    ours, seq = np.array(ours), np.array(seq)
    print(f"joint vs best one-at-a-time: {np.sum(ours < seq - 1.0)} of {len(ours)} better by > 1 m, "
          f"worst {np.max(ours / seq - 1):.2e} relative, total {ours.sum() / seq.sum() - 1:+.2e}")
    assert np.sum(ours < seq - 1.0) >= 1  # strictly better by a metre on some routes
    assert ours.sum() < seq.sum()


def test_bad_waypoints_are_value_errors():
    with pytest.raises(ValueError, match="waypoints"):
        plan_route((0, 0, 0), np.zeros((0, 2)), R)
    with pytest.raises(ValueError, match="finite"):
        plan_route((0, 0, 0), [[np.nan, 1.0]], R)
    with pytest.raises(ValueError, match="radius"):
        plan_route((0, 0, 0), [[100.0, 1.0]], -1.0)
