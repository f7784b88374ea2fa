"""One safety gate before every upload: the path from where the vehicle will be
against every mapped obstacle, open or closed, with its bound.

ENU metres. Pure (shapely).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

__all__ = ["GateResult", "gate", "clearances", "first_conflict", "signed_clearance", "clearance_polygons",
           "ring_polygon"]

#: the chords between sampled points cut inside the planned arcs by up to the
#: sampling sagitta; the gate tolerates that much less than the margin (m)
CHORD_TOLERANCE_M = 2.5


@dataclass(frozen=True)
class GateResult:
    """``ok`` when the path keeps ``margin`` + each obstacle's bound; ``clearance_m``
    the least clearance found beyond the bound, ``obstacle_id`` where."""

    ok: bool
    clearance_m: float
    obstacle_id: int | None = None
    #: the path's row (M, 2) from which the worst leg starts
    leg: int | None = None

    def as_event(self) -> dict:
        return {"clearance_m": round(float(self.clearance_m), 2), "obstacle_id": self.obstacle_id, "leg": self.leg}


def ring_polygon(ring):
    """The area a ring encloses, valid (a self-crossing ring of an open track
    becomes every polygon it makes; lines it leaves over are dropped)."""

    poly = Polygon(np.asarray(ring, float))
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        parts = [g for g in getattr(poly, "geoms", [poly]) if g.geom_type in ("Polygon", "MultiPolygon")]
        poly = shapely.unary_union(parts) if parts else poly
    return poly


def clearances(path_xy, obstacles) -> list[tuple[int, float]]:
    """(obstacle id, distance m from the polyline ``path_xy`` (M, 2) to the
    obstacle's ring, 0 inside or crossing, less its bound) for each obstacle."""

    pts = np.asarray(path_xy, float).reshape(-1, 2)
    geom = LineString(pts) if len(pts) >= 2 else Point(pts[0])
    out = []
    for o in obstacles:
        ring = np.asarray(o.ring, float).reshape(-1, 2)
        if len(ring) < 3:
            continue
        out.append((o.id, float(geom.distance(ring_polygon(ring))) - o.bound()))
    return out


def gate(path_xy, obstacles, margin: float, tolerance: float = CHORD_TOLERANCE_M) -> GateResult:
    """Check a path (M, 2) ENU m against every obstacle (``MapObstacle``).

    The path is what the autopilot flies: straight chords from the vehicle's
    position through each waypoint. It passes when every obstacle's ring,
    grown by its bound, stays at least ``margin - tolerance`` away.
    """
    worst = (math.inf, None)
    for oid, d in clearances(path_xy, obstacles):
        if d < worst[0]:
            worst = (d, oid)
    ok = worst[0] >= float(margin) - tolerance
    leg = None
    if not ok:
        pts = np.asarray(path_xy, float).reshape(-1, 2)
        ring = next(o.ring for o in obstacles if o.id == worst[1])
        ds = _leg_distances(pts, ring_polygon(ring))
        leg = int(np.argmin(ds)) if len(ds) else 0
    return GateResult(ok=ok, clearance_m=worst[0], obstacle_id=worst[1], leg=leg)


def _legs(pts: np.ndarray):
    """The polyline's legs as an array of two-point LineStrings."""

    return shapely.linestrings(np.stack([pts[:-1], pts[1:]], axis=1))


def _leg_distances(pts: np.ndarray, poly) -> np.ndarray:
    """Distance (m) from each leg of the polyline ``pts`` to ``poly``, in one vectorised call."""

    if len(pts) < 2:
        return np.zeros(0)
    return shapely.distance(_legs(pts), poly)


def first_conflict(path_xy, obstacles, margin: float, tolerance: float = CHORD_TOLERANCE_M) -> float:
    """Distance (m) along the polyline ``path_xy`` to the start of its first leg
    that comes within ``margin - tolerance`` of an obstacle grown by its bound;
    inf when none does."""

    pts = np.asarray(path_xy, float).reshape(-1, 2)
    if len(pts) < 2:
        return math.inf
    polys = [(ring_polygon(o.ring), o.bound()) for o in obstacles if len(np.asarray(o.ring).reshape(-1, 2)) >= 3]
    need = float(margin) - tolerance
    # the first leg near any obstacle, all legs against each obstacle at once
    near = np.zeros(len(pts) - 1, bool)
    for p, b in polys:
        near |= _leg_distances(pts, p) - b < need
    if not near.any():
        return math.inf
    i = int(np.argmax(near))
    leg = LineString(pts[i:i + 2])
    hit = math.inf
    for p, b in polys:
        if leg.distance(p) - b < need:
            zone = p.buffer(max(need + b, 0.0), quad_segs=8).intersection(leg)
            cs = [c for g in getattr(zone, "geoms", [zone]) for c in getattr(g, "coords", [])]
            hit = min([hit] + [leg.project(Point(c)) for c in cs]) if cs else min(hit, 0.0)
    s = float(np.sum(np.hypot(*(pts[1:i + 1] - pts[:i]).T))) if i else 0.0
    return s + (hit if math.isfinite(hit) else 0.0)


def clearance_polygons(obstacles, simplify_m: float = 0.0) -> list:
    """(polygon, its boundary, bound m) of each obstacle with a ring, for scoring
    many paths against one map with :func:`signed_clearance` (built once, not
    per path). ``simplify_m`` > 0: each ring simplified by up to that much and
    its bound grown by as much, so that scores stay on the safe side (a 1 m
    ring costs every point distance hundreds of segments)."""
    out = []
    for o in obstacles:
        if len(np.asarray(o.ring).reshape(-1, 2)) < 3:
            continue
        poly = ring_polygon(o.ring)
        if simplify_m > 0:
            poly = poly.simplify(simplify_m, preserve_topology=True)
        out.append((poly, poly.boundary, o.bound() + max(0.0, simplify_m)))
    return out


def signed_clearance(path_xy, obstacles, length: float | None = None, step: float = 3.0,
                     polygons=None) -> float:
    """The least signed distance (m) from the polyline ``path_xy`` (its first
    ``length`` m, all of it when None) to any obstacle grown by its bound:
    the gap where it stays outside, minus the depth where it goes in. Unlike
    :func:`clearances` (0 for any crossing) it tells a path that grazes an
    obstacle from one that flies through it, so that when nothing keeps the
    margin the least bad path can still be chosen. ``polygons``: the
    obstacles from :func:`clearance_polygons`, when already built."""

    pts = np.asarray(path_xy, float).reshape(-1, 2)
    if len(pts) >= 2:
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(cum[-1]) if length is None else min(float(length), float(cum[-1]))
        s = np.linspace(0.0, total, max(2, int(math.ceil(total / step)) + 1))
        pts = np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])])
    if not len(pts):
        return math.inf
    points = shapely.points(pts)
    worst = math.inf
    for poly, edge, bound in (clearance_polygons(obstacles) if polygons is None else polygons):
        d = shapely.distance(points, edge)
        d = np.where(shapely.contains(poly, points), -d, d) - bound
        worst = min(worst, float(d.min()))
    return worst
