"""Circumnavigation: one flyable lap around an obstacle whose boundary is not yet closed.

The orbit is the boundary of the obstacle grown by the standoff, with the
concavities a turn of radius r cannot follow bridged: a morphological
closing by a disc of radius ``r (1 + CURVATURE_SLACK)`` fills every inlet
narrower than that, so the concave parts of the curve turn no tighter than
the vehicle can; an opening by the same disc rounds convex corners tighter
than r (it only matters when the standoff is smaller than r at a sharp
corner, and the standoff is then raised until the margin still holds).

The curve is sampled every ``spacing`` m into poses (point + tangent) and
flown as a chain of short Dubins paths between consecutive poses. It is
entered from the current pose by the shortest Dubins path that keeps the
margin, flown once round plus an overlap, and then (if a route to rejoin is
given) left by plan_safe_path. The service ends the lap early when the
mapper reports the boundary closed.

ENU metres, radians CCW from east throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely import LinearRing, distance, points as spoints
from shapely.geometry import Polygon

from .avoid import NoSafePath, check_points, plan_safe_path, prepare_obstacles
from .dubins import check_pose, check_radius, path_lengths, shortest_path
from .route import Route, plan_route

__all__ = ["Orbit", "orbit", "orbit_curve", "CURVATURE_SLACK"]

#: the curve is shaped for radius r (1 + this): room for sampling and rounding
CURVATURE_SLACK = 0.1
#: shapely buffer segments per quarter circle
QUAD_SEGS = 32
#: at most this many entry candidates are checked for clearance, shortest first
ENTRY_CANDIDATES = 60
#: shortest entries tried with the avoidance planner when no direct one is safe
BYPASS_ENTRIES = 4
#: heading candidates along the lap: the curve's tangent +/- LAP_SPREAD rad
LAP_CANDIDATES = 21
LAP_SPREAD = math.radians(10.0)
#: refinement sweeps of the lap's headings (after the joint grid)
LAP_SWEEPS = 1
#: the curve is shaped at least this far (m) beyond the margin
ORBIT_PAD = 1.0
#: verification of entry and lap: sample spacing (m) and extra clearance (m)
VERIFY_STEP = 0.5
VERIFY_CUSHION = 0.1
#: legs between curve poses may be at most this much longer than their chord
LEG_STRETCH = 1.05


@dataclass
class Orbit(Route):
    """A Route that enters, laps and leaves an orbit.

    ``curve``: (K, 2) the orbit's closed curve, in flying order, ENU m;
    ``direction``: +1 counter-clockwise (obstacle on the left), -1
    clockwise; ``entry_length``, ``lap_length``, ``overlap_length``,
    ``rejoin_length``: m along the route (in that order); ``standoff_range``:
    (min, max) distance (m) from the curve to the obstacle ring;
    ``coverage_range``: largest distance (m) from any ring point to the curve.
    """

    curve: np.ndarray = None
    direction: int = 1
    entry_length: float = 0.0
    lap_length: float = 0.0
    overlap_length: float = 0.0
    rejoin_length: float = 0.0
    standoff_range: tuple = (0.0, 0.0)
    coverage_range: float = 0.0

    def lap_interval(self) -> tuple[float, float]:
        """(s0, s1) m along the route where the full lap starts and ends."""
        return self.entry_length, self.entry_length + self.lap_length


def _polygon(ring):
    """The shapely Polygon of a ring (N, 2) ENU m; a self-crossing ring is repaired and its largest part kept."""
    poly = Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    if poly.geom_type != "Polygon":
        poly = max(getattr(poly, "geoms", [poly]), key=lambda g: g.area)
    return poly


def _largest(geom):
    """The largest Polygon (by area, m^2) of a shapely geometry in ENU m, or None when it has none."""
    if geom.is_empty:
        return None
    if geom.geom_type == "Polygon":
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if g.geom_type == "Polygon"]
    return max(polys, key=lambda g: g.area) if polys else None


def _resample_closed(pts, spacing):
    """(points (n, 2), length m) of the closed curve pts (K, 2) ENU m resampled at equal arc length,
    no more than ``spacing`` m apart (at least 12 points), from pts[0]."""
    closed = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(12, int(math.ceil(s[-1] / spacing)))
    si = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])]), s[-1]


def orbit_curve(obstacle_ring, radius, standoff, margin=None, spacing=None):
    """(K, 2) CCW closed orbit curve about a ring (ENU m), and the standoff used (m).

    ``radius``: turning radius m; ``standoff``: wanted distance m;
    ``margin``: the least distance allowed (default ``standoff``);
    ``spacing``: m between curve points (default radius / 4, within [2, 15]).
    """
    poly = _polygon(np.asarray(obstacle_ring, float))
    r = check_radius(radius)
    s = float(standoff)
    m = s if margin is None else float(margin)
    if not (m >= 0 and s >= m and math.isfinite(s)):
        raise ValueError(f"standoff must be >= margin >= 0 (m), got standoff={standoff!r}, margin={margin!r}")
    rc = r * (1.0 + CURVATURE_SLACK)
    step = min(15.0, max(2.0, r / 4.0)) if spacing is None else float(spacing)
    ring_line = poly.exterior
    for _ in range(6):
        grown = poly.buffer(s, quad_segs=QUAD_SEGS)
        closed = grown.buffer(rc, quad_segs=QUAD_SEGS).buffer(-rc, quad_segs=QUAD_SEGS)
        shaped = _largest(closed.buffer(-rc, quad_segs=QUAD_SEGS).buffer(rc, quad_segs=QUAD_SEGS))
        if shaped is None:
            # smaller than a turn: a circle of radius rc about the grown shape's centre
            c = grown.centroid
            rad = max(rc, max(math.dist((c.x, c.y), p) for p in grown.exterior.coords) + 0.0)
            th = np.linspace(0.0, 2 * math.pi, max(12, int(2 * math.pi * rad / step)), endpoint=False)
            pts = np.column_stack([c.x + rad * np.cos(th), c.y + rad * np.sin(th)])
            return pts, s
        pts = np.asarray(shaped.exterior.coords)[:-1]
        dmin = float(ring_line.distance(shaped.exterior))
        if dmin >= m - 1e-6:
            break
        s += (m - dmin) + 0.5
    else:
        raise NoSafePath("could not shape an orbit that keeps the margin", margin_m=m)
    x, y = pts[:, 0], pts[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:
        pts = pts[::-1]
    pts, _ = _resample_closed(pts, step)
    return pts, s


def _curve_poses(pts):
    """(K, 3) the closed curve's vertices (K, 2) ENU m with an estimated tangent (rad CCW from east) each:
    the direction of the chord from the previous vertex to the next."""
    nxt = np.roll(pts, -1, axis=0)
    prv = np.roll(pts, 1, axis=0)
    d = nxt - prv
    return np.column_stack([pts, np.arctan2(d[:, 1], d[:, 0])])


def _check_arguments(pose, obstacle_ring, radius, standoff, laser_range, margin):
    """orbit's arguments checked: (start pose (x, y, theta) ENU m / rad, radius m, ring (N, 2) ENU m,
    laser range m, margin m). Raises ValueError naming the first bad one."""
    s = check_pose(pose, "pose")
    r = check_radius(radius)
    ring = np.asarray(obstacle_ring, float)
    if ring.ndim != 2 or ring.shape[1] != 2 or len(ring) < 3 or not np.all(np.isfinite(ring)):
        raise ValueError("obstacle_ring must be a finite (N, 2) array with N >= 3")
    lr = float(laser_range)
    m = float(standoff if margin is None else margin)
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"laser_range must be > 0 m, got {laser_range!r}")
    if not (m >= 0 and float(standoff) >= m and math.isfinite(float(standoff))):
        raise ValueError(f"standoff must be >= margin >= 0 (m), got standoff={standoff!r}, margin={margin!r}")
    return s, r, ring, lr, m


def _standoff_and_coverage(ring, curve, laser_range, standoff):
    """((min, max) distance m from the curve's vertices to the ring, largest distance m from any ring
    point to the curve), both ENU m. Raises NoSafePath when that largest distance is beyond
    ``laser_range`` m: part of the boundary would never be seen from the curve shaped at ``standoff`` m."""
    d_curve = distance(LinearRing(ring), spoints(curve))
    cover = float(np.max(distance(LinearRing(curve), spoints(ring))))
    if cover > laser_range:
        raise NoSafePath("orbit cannot keep the whole boundary within laser range",
                         coverage_m=cover, laser_range_m=laser_range, standoff_m=standoff)
    return (float(d_curve.min()), float(d_curve.max())), cover


def _overlap_legs(chords, overlap):
    """How many legs past the lap's start cover ``overlap`` m (default: 10 % of the lap, at least two
    chords), counting the curve's chords (K,) m from vertex 0, round again as often as needed."""
    lap_est = float(chords.sum())
    want = max(2 * lap_est / len(chords), 0.1 * lap_est) if overlap is None else float(overlap)
    return int(np.searchsorted(np.cumsum(np.tile(chords, 10)), want - 1e-9)) + 1 if want > 0 else 0


@dataclass
class _LapChain:
    """The chain of Dubins legs that flies the orbit curve one way round (ENU m, rad CCW from east).

    ``direction``: +1 counter-clockwise, -1 clockwise; ``route``: one open chain from vertex 0 over
    three laps plus the overlap, one leg per chord; ``k``: vertices on the curve; ``n_over``: legs
    flown past the lap's start; ``stretch``: (3k + n_over,) each leg's length over its chord's.
    A lap entered at vertex j is the chain's legs k + j .. 2k + j (then the overlap).
    """

    direction: int
    route: Route
    k: int
    n_over: int
    stretch: np.ndarray

    def vertices(self) -> np.ndarray:
        """(k, 3) the curve's vertices with their second-lap tangents (ENU m, rad): the entry poses."""
        return self.route.poses[self.k:2 * self.k]

    def entry_pose(self, j) -> np.ndarray:
        """(3,) vertex j with its second-lap tangent, ENU m / rad."""
        return self.route.poses[self.k + j]

    def full_lap(self) -> list:
        """The legs of one lap from vertex 0 back to it, without the overlap (lengths m)."""
        return list(self.route.paths[self.k:2 * self.k])

    def lap(self, j) -> list:
        """The legs of the lap entered at vertex j, the overlap included (lengths m)."""
        return list(self.route.paths[self.k + j:2 * self.k + j + self.n_over])

    def too_stretched(self, j):
        """((x, y) ENU m, stretch) of the most stretched leg of the lap entered at vertex j when one
        is more than LEG_STRETCH times its chord (the curve turns tighter there than radius r), else None."""
        sel = slice(self.k + j, 2 * self.k + j + self.n_over)
        if not np.any(self.stretch[sel] > LEG_STRETCH):
            return None
        bad = self.k + j + int(np.argmax(self.stretch[sel]))
        return self.route.poses[bad, :2].tolist(), float(self.stretch[bad])


def _lap_chain(curve, direction, radius, overlap) -> _LapChain:
    """The Dubins chain round ``curve`` (K, 2) CCW ENU m, flown counter-clockwise (``direction`` 1)
    or clockwise, at turning ``radius`` m, with ``overlap`` m past the lap's start (None: default)."""
    est = _curve_poses(curve if direction == 1 else curve[::-1])
    k = len(est)
    chords = np.hypot(*(np.roll(est[:, :2], -1, axis=0) - est[:, :2]).T)
    n_over = _overlap_legs(chords, overlap)
    # one open chain over three laps (plus the overlap) from vertex 0, its
    # tangents near the estimated ones chosen jointly (route.py): tangents
    # estimated from the vertices alone can disagree with the chords enough
    # to force a loop at radius r, and so would a coarse grid. From the
    # second lap on the tangents no longer depend on the first (estimated)
    # one, and a lap entered at vertex j is the chain's legs k + j .. 2k + j,
    # so no tangent has to close on itself.
    n_legs = 3 * k + n_over
    idx = (1 + np.arange(n_legs)) % k
    route = plan_route(tuple(est[0]), est[idx, :2], radius, candidates=LAP_CANDIDATES,
                       guess=est[idx, 2], spread=LAP_SPREAD, sweeps=LAP_SWEEPS)
    legs = np.array([p.length for p in route.paths])
    return _LapChain(direction, route, k, n_over, legs / chords[np.arange(n_legs) % k])


def _entry_candidates(start, chains, radius) -> list:
    """(length m, direction, vertex j) of the direct Dubins entries from ``start`` (x, y, theta) ENU
    m / rad onto each chain's vertices: the ENTRY_CANDIDATES shortest per direction, all of them
    sorted shortest first (equal lengths in direction order)."""
    tried = []
    for dr, chain in chains.items():
        lens = path_lengths(np.tile(np.array(start), (chain.k, 1)), chain.vertices(), radius)
        for jj in np.argsort(lens)[:ENTRY_CANDIDATES]:
            tried.append((float(lens[jj]), dr, int(jj)))
    tried.sort(key=lambda t: t[0])
    return tried


def _legs_clear(legs, prep, need):
    """(ok, worst distance m, obstacle index) of the legs (Dubins paths, ENU m) sampled every
    VERIFY_STEP m: ok when every sample is outside and at least ``need`` m from every obstacle."""
    probe = Route(paths=legs, poses=np.array([legs[0].start, legs[-1].goal]))
    return check_points(probe.sample(VERIFY_STEP)[:, :2], prep, need)


@dataclass
class _EntrySearch:
    """The search for an entry and a lap that keep the margin, and what it has ruled out (ENU m).

    ``start``: the vehicle's pose (x, y, theta) ENU m / rad; ``radius``, ``margin``: m; ``prep``: the
    prepared obstacles (index 0 the target); ``chains``: direction -> _LapChain; ``failed``: the
    directions whose lap passes within the margin whatever the entry; ``lap_fail``: (clearance m,
    obstacle index) of the last such lap; ``too_tight``: ((x, y) ENU m, stretch) of the last lap
    whose leg was too long for its chord.
    """

    start: tuple
    radius: float
    margin: float
    prep: list
    chains: dict
    failed: set = field(default_factory=set)
    lap_fail: tuple | None = None
    too_tight: tuple | None = None

    @property
    def need(self) -> float:
        """Clearance (m) every verified sample must keep: the margin, plus VERIFY_STEP / 2 because the
        path between two samples may come that much closer, plus VERIFY_CUSHION."""
        return self.margin + 0.5 * VERIFY_STEP + VERIFY_CUSHION

    def _lap_clear(self, chain, legs) -> bool:
        """Whether the lap's legs keep ``need``; if not, the chain's direction is ruled out and why is kept."""
        ok, clr, who = _legs_clear(legs, self.prep, self.need)
        if not ok:
            self.lap_fail = (clr, who)
            self.failed.add(chain.direction)
        return ok

    def rule_out_laps(self):
        """Checks each direction's full lap once: its geometry is the same whichever vertex it is
        entered at, so a lap that no entry can save says so, and names the obstacle (NoSafePath)."""
        for chain in self.chains.values():
            self._lap_clear(chain, chain.full_lap())
        if self.failed == set(self.chains):
            raise NoSafePath("the lap passes within the margin of an obstacle", clearance_m=self.lap_fail[0],
                             obstacle=self.lap_fail[1], margin_m=self.margin)
        self.lap_fail = None

    def direct(self, tried):
        """(chain, j, DubinsPath entry, lap legs) of the first of ``tried`` (from _entry_candidates)
        whose direct Dubins entry and lap with its overlap keep ``need`` m, or None."""
        for _, dr, j in tried:
            if dr in self.failed:
                continue
            chain = self.chains[dr]
            tight = chain.too_stretched(j)
            if tight is not None:
                self.too_tight = tight
                continue
            entry = shortest_path(self.start, chain.entry_pose(j), self.radius)
            if not _legs_clear([entry], self.prep, self.need)[0]:
                continue
            legs = chain.lap(j)
            if self._lap_clear(chain, legs):
                return chain, j, entry, legs
        return None

    def bypass(self, tried, ring, obstacles):
        """(chain, j, Route entry, lap legs) as ``direct``, the entry planned by plan_safe_path round
        ``ring`` and ``obstacles`` (ENU m) to the vertex; or None. For when no direct Dubins entry
        keeps the margin: a start close to the obstacle, turning the wrong way."""
        for _, dr, j in tried:
            if dr in self.failed:
                continue
            chain = self.chains[dr]
            if chain.too_stretched(j) is not None:
                continue
            try:
                way = plan_safe_path(self.start, np.array([chain.entry_pose(j)]),
                                     [ring] + [np.asarray(o, float) for o in obstacles], self.radius, self.margin)
            except NoSafePath:
                continue
            legs = chain.lap(j)
            if self._lap_clear(chain, legs):
                return chain, j, way, legs
        return None

    def fail(self, standoff):
        """Raises the NoSafePath that says why no entry was found, the likeliest cause first: a curve
        too tight for the radius, a lap within the margin, else no safe entry (``standoff`` m)."""
        if self.too_tight is not None:
            raise NoSafePath("orbit curve too tight for the turning radius here", at=self.too_tight[0],
                             stretch=self.too_tight[1])
        if self.lap_fail is not None:
            raise NoSafePath("the lap passes within the margin of an obstacle", clearance_m=self.lap_fail[0],
                             obstacle=self.lap_fail[1], margin_m=self.margin)
        raise NoSafePath("no safe entry into the orbit", standoff_m=standoff, margin_m=self.margin)


def _rejoin(end, rejoin, ring, obstacles, radius, margin):
    """(paths, length m, verdict) of the way from the lap's ``end`` pose (ENU m / rad) back onto the
    ``rejoin`` waypoints (ENU m) by plan_safe_path; verdict None without waypoints, else "ok" or
    "failed: <reason>" (then no paths: the orbit is still flown)."""
    if rejoin is None:
        return [], 0.0, None
    try:
        back = plan_safe_path(end, rejoin, [ring] + list(obstacles), radius, margin)
    except NoSafePath as e:
        return [], 0.0, f"failed: {e.reason}"
    return list(back.paths), back.length, "ok"


def _assemble(start, chain, j, entry, legs, back, back_length, meta, standoff_range, cover) -> Orbit:
    """The Orbit flown from ``start``: the entry (one Dubins path or a bypass Route), the lap's legs
    and overlap, the ``back`` paths; its curve begins at the entry vertex j. Lengths m, ENU m / rad."""
    entry_paths = list(entry.paths) if isinstance(entry, Route) else [entry]
    paths = entry_paths + legs + back
    meta["entry_paths"] = len(entry_paths)
    return Orbit(paths=paths, poses=np.array([start] + [p.goal for p in paths]), meta=meta,
                 curve=np.roll(chain.vertices()[:, :2], -j, axis=0), direction=chain.direction,
                 entry_length=float(sum(p.length for p in entry_paths)),
                 lap_length=float(sum(p.length for p in legs[:chain.k])),
                 overlap_length=float(sum(p.length for p in legs[chain.k:])), rejoin_length=back_length,
                 standoff_range=standoff_range, coverage_range=cover)


def orbit(pose, obstacle_ring, radius, standoff, laser_range, margin=None, direction=None,
          overlap=None, spacing=None, rejoin=None, obstacles=()) -> Orbit:
    """One flyable lap around ``obstacle_ring`` at ``standoff``, entered from ``pose``.

    Parameters
    ----------
    pose : (x, y, theta)
        Current pose, ENU m / rad.
    obstacle_ring : (N, 2)
        The obstacle's current boundary estimate, closed ring, ENU m.
    radius : float
        Minimum turning radius, m.
    standoff : float
        Wanted distance from the boundary, m (>= margin).
    laser_range : float
        The laser's range, m: the whole boundary must stay within it.
    margin : float, optional
        Least clearance allowed anywhere (default: standoff).
    direction : {+1, -1, None}
        +1 counter-clockwise (obstacle on the left), -1 clockwise, None:
        whichever has the shorter safe entry.
    overlap : float, optional
        Metres flown past the lap's start (default: 10% of the lap, >= 2 spacings).
    rejoin : (M, 2) or (M, 3), optional
        Waypoints to rejoin after the lap (planned with plan_safe_path
        against ``obstacles`` plus this one); if that fails the orbit is
        returned without it and ``meta["rejoin"]`` says why.
    obstacles : sequence of (K, 2)
        Other known obstacles (rings) the entry and the lap must also clear.

    Raises
    ------
    NoSafePath
        No safe entry, a lap that would pass within the margin of another
        obstacle, or a boundary that cannot be kept within laser range.
    """
    s, r, ring, lr, m = _check_arguments(pose, obstacle_ring, radius, standoff, laser_range, margin)
    # the legs between curve points cut inside the curve by centimetres:
    # keep the curve a little further out than the margin demands
    curve, used = orbit_curve(ring, r, max(float(standoff), m + ORBIT_PAD), m, spacing)
    standoff_range, cover = _standoff_and_coverage(ring, curve, lr, used)
    prep = prepare_obstacles([ring] + [np.asarray(o, float) for o in obstacles])
    chains = {dr: _lap_chain(curve, dr, r, overlap) for dr in ((1, -1) if direction is None else (int(direction),))}
    tried = _entry_candidates(s, chains, r)
    search = _EntrySearch(s, r, m, prep, chains)
    search.rule_out_laps()
    found = search.direct(tried)
    if found is None and search.lap_fail is None:
        found = search.bypass(tried[:BYPASS_ENTRIES], ring, obstacles)
    if found is None:
        search.fail(used)
    chain, j, entry, legs = found
    back, back_length, verdict = _rejoin(tuple(legs[-1].goal), rejoin, ring, obstacles, r, m)
    meta = {"standoff_m": used, "margin_m": m, "radius": r, "rejoin": verdict}
    return _assemble(s, chain, j, entry, legs, back, back_length, meta, standoff_range, cover)
