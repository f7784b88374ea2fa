"""What an open boundary may hide: a conservative stand-in for the unseen side.

An open track's ring is the part the laser has touched, closed by a chord
across the gap. Planning round that chord would fly over the unseen side of
the obstacle. Guidance plans instead round the hull of the seen ring and a
disc that the unseen side plausibly fits inside (see
:func:`extrapolated_ring`). ENU metres. Pure (numpy, shapely).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Point

__all__ = ["extrapolated_ring", "glimpsed_ring", "grown_fitted_ring", "clip_to_unswept", "off_the_vehicle",
           "FREE_ERODE_M"]

#: trust a circle fitted to the seen arc (it underestimates long shapes seen
#: end-on: an 80 x 40 m ellipse's tip fits a 25 m circle)
USE_FIT = True
#: the fitted circle's radius is grown by this for corners not yet seen
CORNER_GROWTH = 1.3
#: the cap disc's centre stands this many radii beyond the chord
BEYOND = 0.8
#: the disc is drawn with this many points
DISC_POINTS = 96
#: the laser's swept free space is shrunk by this (m) before it clips an
#: unseen side: the pose's error at the scan, the gap between two rays'
#: chord and their wedge, the region's simplification
FREE_ERODE_M = 4.0
#: a part of the clipped stand-in this near (m) the seen points is the obstacle's
TOUCH_M = 2.0


def _fit_circle(pts: np.ndarray):
    """Algebraic (Kasa) circle fit: centre (2,), radius; None when degenerate."""
    x, y = pts[:, 0], pts[:, 1]
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    b = x * x + y * y
    try:
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy, c = sol
    r2 = c + cx * cx + cy * cy
    if not (np.isfinite(r2) and r2 > 0):
        return None
    return np.array([cx, cy]), float(math.sqrt(r2))


def extrapolated_ring(ring, cap: float) -> np.ndarray:
    """(K, 2) ring enclosing ``ring`` (the seen part of an open boundary, ENU
    m, in order counter-clockwise about the obstacle's centre, as the map
    gives its bin means) and where the unseen side may lie; ``cap`` m the
    radius assumed for an unseen side whose shape the seen part does not tell.

    The unseen side lies beyond the ring's longest edge (the gap), on the
    side where the bins go on round the centre: the right of that edge in
    the ring's order, whether the seen part spans less than half the way
    round (the centre lies beyond the gap) or more (the centre lies before
    it). A convex seen arc that bends round its own circle (fitted) gives
    that circle, grown for corners; anything else a disc of ``cap`` (or half
    the gap, if larger) beyond the gap's middle. A hollow seen from its
    mouth bends the other way: its disc goes behind it, not towards the
    vehicle (ordering by the sign of the area, as before, put it there).
    The result does not depend on where the vehicle is, so it only grows as
    more is seen.
    """

    pts = np.asarray(ring, float).reshape(-1, 2)
    if len(pts) < 3:
        return pts
    nxt = np.roll(pts, -1, axis=0)
    edges = np.hypot(*(nxt - pts).T)
    k = int(np.argmax(edges))
    a, b = pts[k], nxt[k]
    chord = float(edges[k])
    mid = 0.5 * (a + b)
    u = (b - a) / max(chord, 1e-9)
    back = np.array([u[1], -u[0]])   # right of the gap: the unseen side
    fit = _fit_circle(pts)
    r_cap = max(float(cap), 0.5 * chord)
    convex = float(np.mean((pts - mid) @ back)) < 0.0     # the seen arc bulges away from the unseen side
    if (USE_FIT and convex and fit is not None and fit[1] <= r_cap
            and float((fit[0] - mid) @ back) < 0.25 * fit[1]):
        disc = Point(*fit[0]).buffer(min(r_cap, CORNER_GROWTH * fit[1]), quad_segs=DISC_POINTS // 4)
    else:
        # beyond the gap, overlapping the seen part a little
        disc = Point(*(mid + back * BEYOND * r_cap)).buffer(r_cap, quad_segs=DISC_POINTS // 4)
    return _hull_ring(disc, pts)


def grown_fitted_ring(ring, cap: float) -> np.ndarray:
    """(K, 2) ring enclosing ``ring`` (the map's splinegon of an open
    boundary, ENU m: its own guess across the unseen side) and the circle
    fitted to it, grown by CORNER_GROWTH for corners not yet seen to a radius
    of at most ``cap`` m (never below the fit's own). Its densified curve has
    no edge that is the gap: a disc beyond its "longest edge" stood beside
    any 0.5 m stretch of it, anywhere round it."""
    pts = np.asarray(ring, float).reshape(-1, 2)
    if len(pts) < 3:
        return pts
    fit = _fit_circle(pts)
    if fit is None:
        return pts
    r = max(fit[1], min(float(cap), CORNER_GROWTH * fit[1]))
    return _hull_ring(Point(*fit[0]).buffer(r, quad_segs=DISC_POINTS // 4), pts)


def glimpsed_ring(points, sensor_xy, cap: float) -> np.ndarray:
    """(K, 2) ring enclosing ``points`` (one or two returns of an open track,
    ENU m, too few for a seen side) and a disc of ``cap`` m beyond them, away
    from ``sensor_xy`` (the vehicle, ENU m): what lies behind a narrow end
    seen head-on. It follows the vehicle's line of sight, which changes little
    over the second or two before more of the boundary is seen."""
    pts = np.asarray(points, float).reshape(-1, 2)
    mid = pts.mean(axis=0)
    away = mid - np.asarray(sensor_xy, float)[:2]
    n = float(np.hypot(*away))
    u = away / n if n > 1e-6 else np.array([1.0, 0.0])
    r_cap = max(float(cap), 1.0)
    return _hull_ring(Point(*(mid + u * BEYOND * r_cap)).buffer(r_cap, quad_segs=DISC_POINTS // 4), pts)


def _hull_ring(disc, pts: np.ndarray) -> np.ndarray:
    """(K, 2) ring of the convex hull of ``disc`` (a shapely polygon) and ``pts`` (N, 2)."""
    hull = shapely.unary_union([disc, MultiPoint(pts)]).convex_hull
    return np.asarray(hull.exterior.coords)[:-1]


def clip_to_unswept(ring, seen, free) -> np.ndarray:
    """(K, 2) ``ring`` (a stand-in for an open boundary and its unseen side,
    ENU m) less ``free``, what the laser has swept and found empty (a shapely
    geometry, already shrunk by FREE_ERODE_M; None: nothing known), keeping
    only what is joined to ``seen`` (N, 2), the returns the obstacle gave:
    an obstacle is one piece, so a part cut off from its seen side is empty
    air the laser saw round. ``ring`` unchanged when nothing is cut."""
    pts = np.asarray(ring, float).reshape(-1, 2)
    if free is None or len(pts) < 3 or getattr(free, "is_empty", True):
        return pts
    poly = shapely.make_valid(shapely.polygons(pts))
    if not poly.intersects(free):
        return pts
    return _joined_to_returns(poly.difference(free), pts, seen)


def _joined_to_returns(rest, pts: np.ndarray, seen) -> np.ndarray:
    """(K, 2) ring of what of ``rest`` (a stand-in with a part cut away) stays
    joined to ``seen`` (N, 2), the returns, with their hull: an obstacle is
    one piece. ``pts`` (the uncut ring) when nothing is left."""
    parts = [g for g in getattr(rest, "geoms", [rest]) if g.geom_type == "Polygon" and not g.is_empty]
    if not parts:
        return pts
    seen_mp = MultiPoint(np.asarray(seen, float).reshape(-1, 2))
    keep = [g for g in parts if g.distance(seen_mp) <= TOUCH_M] or parts
    geom = shapely.unary_union(keep + [seen_mp.convex_hull.buffer(0.5)])
    if geom.geom_type != "Polygon":
        geom = geom.convex_hull
    return np.asarray(geom.exterior.coords)[:-1]


def off_the_vehicle(ring, seen, vehicle_xy) -> np.ndarray:
    """(K, 2) ``ring`` (a stand-in for an open boundary, ENU m) less a disc
    about ``vehicle_xy`` reaching to FREE_ERODE_M short of the nearest return
    in ``seen`` (N, 2), when the stand-in holds the vehicle: the vehicle flies
    where it is, so a stand-in round it is wrong there (seen at a first
    sighting: every escape and the flown path read 137 m inside, and nothing
    was flown for 2 s). Only what stays joined to the returns is kept, as in
    :func:`clip_to_unswept`. ``ring`` unchanged when it does not hold the vehicle."""
    pts = np.asarray(ring, float).reshape(-1, 2)
    if len(pts) < 3:
        return pts
    p = Point(float(vehicle_xy[0]), float(vehicle_xy[1]))
    poly = shapely.make_valid(shapely.polygons(pts))
    if not poly.contains(p):
        return pts
    seen_pts = np.asarray(seen, float).reshape(-1, 2)
    near = float(np.min(np.hypot(*(seen_pts - np.asarray(vehicle_xy, float)[:2]).T))) if len(seen_pts) else 0.0
    return _joined_to_returns(poly.difference(p.buffer(max(1.0, near - FREE_ERODE_M), quad_segs=16)), pts, seen_pts)
