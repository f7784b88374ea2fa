"""Routes through waypoints as chains of Dubins paths, with free headings chosen jointly.

The paper (II-A) notes that a free heading at one end gives eight CLC
candidates and free headings at both ends sixteen. Along a whole route the
free headings interact (the best heading at waypoint i depends on those at
i-1 and i+1), so they are chosen together: dynamic programming over a grid
of candidate headings at every free waypoint (the route length is a sum of
leg lengths, each depending on two neighbouring headings only: a chain),
then a local refinement of each heading between its two fixed neighbours,
done for all even and then all odd waypoints at once (vectorized).

Everything is ENU metres and radians CCW from east.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .dubins import check_pose, check_radius, path_lengths, shortest_path
from .segments import Segment, sample_chain, wrap_angle

__all__ = ["Route", "plan_route", "route_from_segments", "HEADING_CANDIDATES"]

#: heading grid at a free waypoint for the dynamic programme (every 7.5 deg)
HEADING_CANDIDATES = 48
#: refinement: candidates per round and rounds (the bracket shrinks 8x a round)
REFINE_POINTS = 33
REFINE_ROUNDS = 5
#: red-black sweeps of the refinement
REFINE_SWEEPS = 3
#: each sweep first scans every free heading all round at this many points
ALL_ROUND_POINTS = 96
_ALL_ROUND = np.linspace(-math.pi, math.pi, ALL_ROUND_POINTS, endpoint=False)


@dataclass
class Route:
    """A flyable route: ``paths`` flown one after another.

    ``paths``: DubinsPath, CLCPath or Segment objects (each has
    ``.pieces()`` and ``.length``); ``poses``: (K, 3) the poses the route
    passes through (start, then every waypoint with its heading); ``meta``:
    free-form facts about how it was made (for events and reports).
    """

    paths: list
    poses: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> float:
        """Total length in metres."""
        return float(sum(p.length for p in self.paths))

    def segments(self) -> list[Segment]:
        """Every arc and line, in flying order (zero-length pieces dropped)."""
        out = []
        for p in self.paths:
            for sg in p.pieces():
                if sg.length > 0.0:
                    out.append(sg)
        return out

    @property
    def start(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.poses[0])

    @property
    def end_pose(self) -> tuple[float, float, float]:
        """The last pose of the route (x, y, theta) ENU m / rad."""
        last = self.paths[-1]
        if hasattr(last, "goal"):
            return tuple(last.goal)
        return last.end

    def sample(self, step: float) -> np.ndarray:
        """(M, 3) poses along the whole route, spacing <= ``step`` m, both ends included.

        Every junction between pieces is a sample; interior headings are
        wrapped to [-pi, pi).
        """
        segs = self.segments()
        if not segs:
            return np.array([self.poses[0], self.end_pose], float)
        pts = sample_chain(segs, step)
        pts[:, 2] = wrap_angle(pts[:, 2])
        pts[0] = self.poses[0]
        pts[-1] = self.end_pose
        return pts

    def max_curvature(self) -> float:
        """Largest |curvature| (1/m) over all pieces."""
        return max((abs(s.curvature) for s in self.segments()), default=0.0)


def route_from_segments(segments, meta=None) -> Route:
    """A Route made of already-chained Segments (ENU m, rad): orbits, hand-built paths."""
    segs = list(segments)
    poses = np.array([segs[0].start, segs[-1].end], float)
    return Route(paths=segs, poses=poses, meta=dict(meta or {}))


def parse_waypoints(waypoints):
    wp = np.asarray(waypoints, float)
    if wp.ndim != 2 or wp.shape[1] not in (2, 3) or len(wp) == 0:
        raise ValueError(f"waypoints must be an (N, 2) or (N, 3) array with N >= 1, got shape {wp.shape}")
    if not np.all(np.isfinite(wp[:, :2])):
        raise ValueError("waypoint positions must be finite (NaN or inf found)")
    if wp.shape[1] == 2:
        wp = np.column_stack([wp, np.full(len(wp), np.nan)])
    if np.any(np.isinf(wp[:, 2])):
        raise ValueError("waypoint headings must be finite or NaN (free)")
    return wp


def _leg_cost_grid(pa, ha, pb, hb, r):
    """(len(ha), len(hb)) path lengths from (pa, ha_i) to (pb, hb_j)."""
    na, nb = len(ha), len(hb)
    st = np.column_stack([np.full(na * nb, pa[0]), np.full(na * nb, pa[1]), np.repeat(ha, nb)])
    gl = np.column_stack([np.full(na * nb, pb[0]), np.full(na * nb, pb[1]), np.tile(hb, na)])
    return path_lengths(st, gl, r).reshape(na, nb)


def optimise_headings(start, wp, radius, candidates=HEADING_CANDIDATES, refine=True,
                      guess=None, spread=None, sweeps=REFINE_SWEEPS):
    """Headings (N,) for waypoints ``wp`` (N, 3; NaN = free) minimising the route length.

    ``start``: (x, y, theta); ENU m / rad; ``radius`` m. Joint dynamic
    programme over ``candidates`` headings per free waypoint, then
    refinement. By default the candidates cover the whole circle; with
    ``guess`` (N,) rad and ``spread`` rad they cover guess +/- spread (for
    densely spaced points along a known curve, where a coarse grid would
    force loops: points 10 m apart leave no room for a 4 deg heading error
    at r = 40 m).
    """
    n = len(wp)
    if guess is None:
        grid = np.linspace(-math.pi, math.pi, candidates, endpoint=False)
        opts = [np.array([start[2]])] + [grid if np.isnan(h) else np.array([h]) for h in wp[:, 2]]
        width = 2 * math.pi / candidates
    else:
        offs = np.linspace(-spread, spread, candidates)
        opts = [np.array([start[2]])] + [g + offs if np.isnan(h) else np.array([h])
                                         for g, h in zip(np.asarray(guess, float), wp[:, 2])]
        width = 2 * spread / max(1, candidates - 1)
    pos = [np.asarray(start[:2], float)] + [w[:2] for w in wp]
    cost = np.zeros(1)
    back = []
    for i in range(1, n + 1):
        c = _leg_cost_grid(pos[i - 1], opts[i - 1], pos[i], opts[i], radius)
        tot = cost[:, None] + c
        j = np.argmin(tot, axis=0)
        back.append(j)
        cost = tot[j, np.arange(tot.shape[1])]
    k = int(np.argmin(cost))
    idx = [k]
    for j in reversed(back[1:]):
        k = int(j[k])
        idx.append(k)
    idx.reverse()
    heads = np.array([opts[i + 1][idx[i]] for i in range(n)])
    free = np.flatnonzero(np.isnan(wp[:, 2]))
    if refine and len(free):
        # with a guess the headings are known to lie near it: no all-round scan
        heads = _refine(start, wp, heads, free, radius, width, sweeps, all_round=guess is None)
    return heads


def _refine(start, wp, heads, free, r, width, sweeps=REFINE_SWEEPS, all_round=True):
    """Shrinking-bracket search on each free heading, neighbours held fixed (red-black)."""
    n = len(wp)
    pos = np.vstack([np.asarray(start[:2], float)[None], wp[:, :2]])
    offs = np.linspace(-1.0, 1.0, REFINE_POINTS)
    for _ in range(sweeps):
        for parity in (0, 1):
            sel = free[free % 2 == parity]
            if len(sel) == 0:
                continue
            half = np.full(len(sel), width)
            for rnd in range(0 if all_round else 1, REFINE_ROUNDS + 1):
                full = np.concatenate([[start[2]], heads])
                if rnd == 0:
                    # all round first: another basin may have become the best
                    # now that the neighbours moved off the coarse grid
                    cand = heads[sel][:, None] + np.concatenate([[0.0], _ALL_ROUND])[None, :]
                else:
                    cand = heads[sel][:, None] + half[:, None] * offs[None, :]  # (S, P)
                S, P = cand.shape
                i1 = sel + 1  # index into pos/full for this waypoint
                prev = np.column_stack([pos[i1 - 1], full[i1 - 1]])
                here = np.column_stack([np.repeat(pos[i1], P, axis=0), cand.ravel()])
                has_next = sel < n - 1
                nx = sel[has_next] + 2
                nxt = np.column_stack([pos[nx], full[nx]])
                here_n = here.reshape(S, P, 3)[has_next].reshape(-1, 3)
                # one call for both legs of every selected waypoint
                st = np.vstack([np.repeat(prev, P, axis=0), here_n])
                gl = np.vstack([here, np.repeat(nxt, P, axis=0)])
                both = path_lengths(st, gl, r)
                tot = both[:S * P].reshape(S, P)
                tot[has_next] += both[S * P:].reshape(-1, P)
                best = np.argmin(tot, axis=1)
                heads[sel] = cand[np.arange(S), best]
                if rnd > 0:
                    half = half * 2.0 / (REFINE_POINTS - 1) * 4.0
    return wrap_angle(heads)


def plan_route(start_pose, waypoints, radius, candidates: int = HEADING_CANDIDATES,
               refine: bool = True, guess=None, spread=None, sweeps: int = REFINE_SWEEPS) -> Route:
    """Dubins route from ``start_pose`` through every waypoint, in order.

    Parameters
    ----------
    start_pose : (x, y, theta)
        ENU metres, heading radians CCW from east.
    waypoints : (N, 2) or (N, 3)
        ENU metres; a third column gives the heading to pass with (rad),
        NaN (or a 2-column array) leaves it free: free headings are chosen
        jointly to minimise the total length.
    radius : float
        Minimum turning radius, metres.
    candidates, refine, guess, spread, sweeps
        How free headings are searched (see optimise_headings; fewer
        ``sweeps`` trade a little length for speed).

    Returns
    -------
    Route
        ``paths`` (one DubinsPath per leg), ``poses`` (N + 1, 3) with the
        chosen headings, ``length`` m, ``sample(step)``.
    """
    s = check_pose(start_pose, "start_pose")
    r = check_radius(radius)
    wp = parse_waypoints(waypoints)
    heads = optimise_headings(s, wp, r, candidates, refine, guess, spread, sweeps)
    poses = np.vstack([np.array(s)[None], np.column_stack([wp[:, :2], heads])])
    paths = [shortest_path(poses[i], poses[i + 1], r) for i in range(len(wp))]
    return Route(paths=paths, poses=poses, meta={"radius": r})
