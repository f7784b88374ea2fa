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
from dataclasses import dataclass

import numpy as np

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
    import shapely
    from shapely.geometry import Polygon

    poly = Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    if poly.geom_type != "Polygon":
        poly = max(getattr(poly, "geoms", [poly]), key=lambda g: g.area)
    return poly


def _largest(geom):
    if geom.is_empty:
        return None
    if geom.geom_type == "Polygon":
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if g.geom_type == "Polygon"]
    return max(polys, key=lambda g: g.area) if polys else None


def _resample_closed(pts, spacing):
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
    nxt = np.roll(pts, -1, axis=0)
    prv = np.roll(pts, 1, axis=0)
    d = nxt - prv
    return np.column_stack([pts, np.arctan2(d[:, 1], d[:, 0])])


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
    # the legs between curve points cut inside the curve by centimetres:
    # keep the curve a little further out than the margin demands
    curve, used = orbit_curve(ring, r, max(float(standoff), m + ORBIT_PAD), m, spacing)
    from shapely import LinearRing, distance, points as spoints

    ring_line = LinearRing(ring)
    d_curve = distance(ring_line, spoints(curve))
    cover = float(np.max(distance(LinearRing(curve), spoints(ring))))
    if cover > lr:
        raise NoSafePath("orbit cannot keep the whole boundary within laser range",
                         coverage_m=cover, laser_range_m=lr, standoff_m=used)
    prep = prepare_obstacles([ring] + [np.asarray(o, float) for o in obstacles])
    tried = []
    chains = {}
    dirs = (1, -1) if direction is None else (int(direction),)
    for dr in dirs:
        c = curve if dr == 1 else curve[::-1]
        est = _curve_poses(c)
        k = len(est)
        chords = np.hypot(*(np.roll(est[:, :2], -1, axis=0) - est[:, :2]).T)
        lap_est = float(chords.sum())
        want = max(2 * lap_est / k, 0.1 * lap_est) if overlap is None else float(overlap)
        n_over = int(np.searchsorted(np.cumsum(np.tile(chords, 10)), want - 1e-9)) + 1 if want > 0 else 0
        # one open chain over three laps (plus the overlap) from point 0, its
        # headings near the curve's tangents chosen jointly (route.py): the
        # tangents estimated from the points alone can disagree with the
        # chords enough to force a loop at radius r, and so would a coarse
        # grid. From the second lap on, its headings no longer depend on the
        # first (estimated) one; a lap entered at point j is the chain's legs
        # k + j .. 2k + j, so no heading has to close on itself.
        n_legs = 3 * k + n_over
        idx = (1 + np.arange(n_legs)) % k
        chain = plan_route(tuple(est[0]), est[idx, :2], r, candidates=LAP_CANDIDATES,
                           guess=est[idx, 2], spread=LAP_SPREAD, sweeps=LAP_SWEEPS)
        lens_legs = np.array([p.length for p in chain.paths])
        stretch = lens_legs / chords[np.arange(n_legs) % k]
        chains[dr] = (chain, k, n_over, stretch)
        entries = chain.poses[k:2 * k]  # point j (j = 0..k-1) with its second-lap heading
        lens = path_lengths(np.tile(np.array(s), (k, 1)), entries, r)
        for jj in np.argsort(lens)[:ENTRY_CANDIDATES]:
            tried.append((float(lens[jj]), dr, int(jj)))
    tried.sort(key=lambda t: t[0])
    result = None
    too_tight = lap_fail = None
    # every sample of entry and lap must keep margin + VERIFY_STEP / 2 + VERIFY_CUSHION
    need = m + 0.5 * VERIFY_STEP + VERIFY_CUSHION
    failed_dirs = set()
    # the lap first (its geometry is the same whichever point it is entered
    # at): a lap that no entry can save says so, and names the obstacle
    for dr, (chain, k, n_over, _stretch) in chains.items():
        legs = list(chain.paths[k:2 * k])
        lap_probe = Route(paths=legs, poses=np.array([legs[0].start, legs[-1].goal]))
        ok_lap, clr, who = check_points(lap_probe.sample(VERIFY_STEP)[:, :2], prep, need)
        if not ok_lap:
            lap_fail = (clr, who)
            failed_dirs.add(dr)
    if failed_dirs == set(chains):
        raise NoSafePath("the lap passes within the margin of an obstacle", clearance_m=lap_fail[0],
                         obstacle=lap_fail[1], margin_m=m)
    lap_fail = None
    for _, dr, jj in tried:
        if dr in failed_dirs:
            continue
        chain, k, n_over, stretch = chains[dr]
        sel = slice(k + jj, 2 * k + jj + n_over)
        if np.any(stretch[sel] > LEG_STRETCH):
            bad = k + jj + int(np.argmax(stretch[sel]))
            too_tight = (chain.poses[bad, :2].tolist(), float(stretch[bad]))
            continue
        pose_j = chain.poses[k + jj]
        entry = shortest_path(s, pose_j, r)
        probe = Route(paths=[entry], poses=np.array([s, pose_j]))
        ok, _, _ = check_points(probe.sample(VERIFY_STEP)[:, :2], prep, need)
        if ok:
            legs = list(chain.paths[sel])
            lap_probe = Route(paths=legs, poses=np.array([legs[0].start, legs[-1].goal]))
            ok_lap, clr, who = check_points(lap_probe.sample(VERIFY_STEP)[:, :2], prep, need)
            if not ok_lap:
                lap_fail = (clr, who)
                failed_dirs.add(dr)  # the same lap whatever the entry
                continue
            poses = chain.poses[k:2 * k]
            result = (dr, jj, entry, legs, poses)
            break
    if result is None and lap_fail is None:
        # no direct Dubins entry keeps the margin (a start close to the
        # obstacle, turning the wrong way): route round whatever is in the way
        # to the few shortest entries, with the avoidance planner
        for _, dr, jj in tried[:BYPASS_ENTRIES]:
            if dr in failed_dirs:
                continue
            chain, k, n_over, stretch = chains[dr]
            sel = slice(k + jj, 2 * k + jj + n_over)
            if np.any(stretch[sel] > LEG_STRETCH):
                continue
            pose_j = chain.poses[k + jj]
            try:
                way = plan_safe_path(s, np.array([pose_j]), [ring] + [np.asarray(o, float) for o in obstacles],
                                     r, m)
            except NoSafePath:
                continue
            legs = list(chain.paths[sel])
            lap_probe = Route(paths=legs, poses=np.array([legs[0].start, legs[-1].goal]))
            ok_lap, clr, who = check_points(lap_probe.sample(VERIFY_STEP)[:, :2], prep, need)
            if not ok_lap:
                lap_fail = (clr, who)
                failed_dirs.add(dr)
                continue
            result = (dr, jj, way, legs, chain.poses[k:2 * k])
            break
    if result is None and too_tight is not None:
        raise NoSafePath("orbit curve too tight for the turning radius here", at=too_tight[0],
                         stretch=too_tight[1])
    if result is None and lap_fail is not None:
        raise NoSafePath("the lap passes within the margin of an obstacle", clearance_m=lap_fail[0],
                         obstacle=lap_fail[1], margin_m=m)
    if result is None:
        raise NoSafePath("no safe entry into the orbit", standoff_m=used, margin_m=m)
    dr, j, entry, legs, poses = result
    k = len(poses)
    lap = float(sum(p.length for p in legs[:k]))
    extra = float(sum(p.length for p in legs[k:]))
    # the entry: one Dubins path, or a bypass route of several
    entry_paths = list(entry.paths) if isinstance(entry, Route) else [entry]
    paths = entry_paths + legs
    meta = {"standoff_m": used, "margin_m": m, "radius": r, "rejoin": None}
    rejoin_len = 0.0
    if rejoin is not None:
        end = tuple(legs[-1].goal)
        try:
            back = plan_safe_path(end, rejoin, [ring] + list(obstacles), r, m)
            paths.extend(back.paths)
            rejoin_len = back.length
            meta["rejoin"] = "ok"
        except NoSafePath as e:
            meta["rejoin"] = f"failed: {e.reason}"
    poses_out = np.array([s] + [p.goal for p in paths])
    meta["entry_paths"] = len(entry_paths)
    return Orbit(paths=paths, poses=poses_out, meta=meta, curve=np.roll(poses[:, :2], -j, axis=0), direction=dr,
                 entry_length=float(sum(p.length for p in entry_paths)), lap_length=lap, overlap_length=extra, rejoin_length=rejoin_len,
                 standoff_range=(float(d_curve.min()), float(d_curve.max())), coverage_range=cover)
