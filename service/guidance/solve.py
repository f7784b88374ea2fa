"""Planning jobs for guidance: one pure function, :func:`solve`, run off the
telemetry loop (a worker process in the service, inline in tests).

Every job plans against each mapped obstacle grown by its bound (``extra``)
with the planning margin (margin + tracking allowance), samples the result
into waypoints (sagitta-bounded chords) and says how the mission ends: an
orbit loops its lap (DO_JUMP), a route or a hold ends on a loiter circle that
keeps the margin, so the autopilot never runs off the end of a mission.

ENU metres, radians CCW from east.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from service.planning.avoid import PADS, NoSafePath, plan_safe_path
from service.planning.circumnav import orbit
from service.planning.mission import sample_route
from service.planning.route import Route

from .gate import ring_polygon
from .types import JOINT_MAX, Loiter, MissionPlan, PlanRequest, PlanResult, replace

__all__ = ["solve", "grown_rings", "loiter_clear", "end_loiter", "hold_loiter", "best_loiter",
           "escape_loiters", "HOLD_RADIUS_FACTOR"]

#: loiter circles (route end, hold) have this many planning turn radii
HOLD_RADIUS_FACTOR = 1.2
#: "wider options" after a hold: bypasses further out than the usual pads
WIDE_PADS = PADS + (2.5, 4.0)
#: the lap stands at least this far (m) beyond the planning margin: the chain
#: of short Dubins legs cuts inside its curve by up to about a metre
LAP_PAD_M = 3.0
#: orbit curve points are this many turn radii apart (the mission sampling
#: merges them again; fewer legs plan faster)
ORBIT_SPACING_RADII = 2.5
#: a start closer than the margin (an evasion loiter, an orbit at the least
#: standoff) is planned from with the gate's margin; closer than that, with
#: what it has less this (m)
START_SLACK_M = 1.0


def grown_rings(rings, extra) -> list[np.ndarray]:
    """Each ring (N, 2) grown outward by its ``extra`` m (its bound)."""
    out = []
    for ring, e in zip(rings, extra):
        ring = np.asarray(ring, float).reshape(-1, 2)
        if e > 0 and len(ring) >= 3:
            g = ring_polygon(ring).buffer(float(e), quad_segs=8)
            if g.geom_type != "Polygon":
                g = max(g.geoms, key=lambda p: p.area)
            ring = np.asarray(g.exterior.coords)[:-1]
        out.append(ring)
    return out


def _details(exc: NoSafePath) -> dict:
    return {k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else str(v))
            for k, v in (exc.details or {}).items() if isinstance(v, (int, float, str, np.floating, np.integer))}


def solve(req: PlanRequest) -> PlanResult:
    """Run one planning job; a NoSafePath becomes a result with ``error``."""
    try:
        if req.kind in ("route", "home"):
            return _route(req)
        if req.kind == "orbit":
            return _orbit_joined(req)
        if req.kind == "hold":
            return plan_hold(req)
        raise ValueError(f"unknown plan kind {req.kind!r}")
    except NoSafePath as exc:
        return PlanResult(req.id, req.kind, error=exc.reason, details=_details(exc))


def _orbit_joined(req: PlanRequest) -> PlanResult:
    """:func:`_orbit`; where a neighbour stands in the way of the lap, the lap
    round both (their hull), in this job, up to JOINT_MAX targets. The core
    asked for the joint lap only after the first job failed: a worker round
    trip later (seed 14: 3 sim s between an obstacle found beside the lap and
    the joint job, flown into the gap between the two)."""
    targets = tuple(req.targets)
    while True:
        try:
            return _orbit(replace(req, targets=targets) if targets != tuple(req.targets) else req)
        except NoSafePath as exc:
            nb = exc.details.get("neighbour_id")
            if nb is None or int(nb) in targets or len(targets) >= JOINT_MAX:
                raise
            targets = targets + (int(nb),)


def _start_margin(start, rings, margin: float, floor: float) -> float:
    """The planning margin usable from ``start``: ``margin``, or what the start
    has less START_SLACK_M when it is closer (never under ``floor``)."""

    p = Point(start[0], start[1])
    have = min((p.distance(ring_polygon(r)) for r in rings if len(r) >= 3), default=math.inf)
    if have >= margin:
        return margin
    # closer than the planning margin: the way out may dip to the gate's margin
    return floor if have >= floor else max(0.0, have - START_SLACK_M)


def _route(req: PlanRequest) -> PlanResult:
    rings = grown_rings(req.rings, req.extra)
    margin = _start_margin(req.start, rings, req.margin, req.gate_margin)
    route = plan_safe_path(req.start, np.asarray(req.waypoints, float), rings, req.radius, margin,
                           pads=WIDE_PADS if req.wide else PADS, drop_blocked_waypoints=True)
    pts = np.asarray(sample_route(route, sagitta_tol=req.sagitta).points, float)
    loiter = end_loiter(pts, rings, req.radius, req.gate_margin)
    if loiter is None and len(pts) >= 2:
        # never a mission that just ends (ArduPlane switches to RTL): the
        # circle that stays farthest, and the gate says whether it may fly
        d = pts[-1] - pts[-2]
        loiter = best_loiter((pts[-1, 0], pts[-1, 1], math.atan2(d[1], d[0])), rings,
                             HOLD_RADIUS_FACTOR * req.radius)
    dropped = tuple(int(i) for i in (route.meta.get("dropped") or ()))
    meta = {"length_m": float(route.length), "clearance_m": float(route.meta.get("clearance_m", math.inf)),
            "margin_m": float(margin)}
    return PlanResult(req.id, req.kind, MissionPlan(points=pts, loiter=loiter, kind=req.kind, reason=req.reason,
                                                    meta=meta), dropped=dropped)


def _sampled(paths, start, sagitta) -> np.ndarray:
    r = Route(paths=list(paths), poses=np.array([start, paths[-1].goal], float))
    return np.asarray(sample_route(r, sagitta_tol=sagitta).points, float)


def lap_ring(rings) -> np.ndarray:
    """The ring (N, 2, ENU m) a lap round the obstacles ``rings`` is planned
    round: the one ring, or the convex hull of their union (a joint lap)."""
    rings = [np.asarray(r, float) for r in rings if len(r) >= 3]
    if not rings:
        return np.zeros((0, 2))
    if len(rings) == 1:
        return rings[0]
    hull = shapely.unary_union([ring_polygon(r) for r in rings]).convex_hull
    return np.asarray(hull.exterior.coords)[:-1]


def _orbit(req: PlanRequest) -> PlanResult:
    """A lap round the targets (one ring: their union's hull when several), at
    the largest standoff in ``req.standoffs`` that keeps the whole boundary in
    laser range; with none, the least, and the boundary beyond the laser's
    reach said so (``meta["unseen"]``)."""

    tset = set(req.targets)
    tr = [np.asarray(r, float) for r, i in zip(req.rings, req.ids) if i in tset]
    others = grown_rings([r for r, i in zip(req.rings, req.ids) if i not in tset],
                         [e for e, i in zip(req.extra, req.ids) if i not in tset])
    if not tr:
        raise NoSafePath("no ring for the orbit's targets", targets=str(req.targets))
    ring = lap_ring(tr)
    lo, hi = req.standoffs
    # the sense the vehicle already turns in about the obstacle: one chain to
    # plan instead of two (half the time), and no reversal at the entry
    c = ring.mean(axis=0)
    hx, hy = math.cos(req.start[2]), math.sin(req.start[2])
    direction = 1 if hx * (c[1] - req.start[1]) - hy * (c[0] - req.start[0]) > 0 else -1
    spacing = min(15.0, max(4.0, req.radius / ORBIT_SPACING_RADII))
    tries = [(hi, req.laser_range), (0.5 * (lo + hi), req.laser_range), (lo, req.laser_range), (lo, math.inf)]
    # from a start inside the margin (an evasion loiter near the obstacle) the
    # entry is checked against what the start has
    margin = _start_margin(req.start, [ring] + others, req.margin, req.gate_margin)
    last = None
    for standoff, lr in tries:
        try:
            try:
                orb = orbit(req.start, ring, req.radius, max(standoff, req.margin + LAP_PAD_M), lr, margin=margin,
                            obstacles=others, direction=direction, spacing=spacing)
            except NoSafePath as exc:
                if "entry" not in exc.reason:
                    raise
                # no entry in the sense the vehicle turns: either sense (and the
                # lap's own verdict, which the entry search reports only after)
                orb = orbit(req.start, ring, req.radius, max(standoff, req.margin + LAP_PAD_M), lr, margin=margin,
                            obstacles=others, direction=None, spacing=spacing)
            break
        except NoSafePath as exc:
            last = exc
            if "laser range" not in exc.reason:
                # a neighbour in the way: the core may orbit both together
                if "obstacle" in exc.details:
                    k = int(exc.details["obstacle"]) - 1  # prep index 0 is the target ring
                    rest = [i for i in req.ids if i not in tset]
                    if 0 <= k < len(rest):
                        exc.details["neighbour_id"] = int(rest[k])
                raise
    else:
        raise last
    k = len(orb.curve)
    ne = int(orb.meta.get("entry_paths", 1))
    entry, lap = orb.paths[:ne], orb.paths[ne:ne + k]
    pe = _sampled(entry, req.start, req.sagitta)
    pl = _sampled(lap, tuple(lap[0].start), req.sagitta)
    pts = np.vstack([pe, pl[1:]])
    meta = {"lap_m": float(orb.lap_length), "standoff_m": float(orb.meta.get("standoff_m", standoff)),
            "unseen": not math.isfinite(lr), "coverage_m": float(orb.coverage_range),
            "curve": np.asarray(orb.curve, float)}
    return PlanResult(req.id, req.kind, MissionPlan(points=pts, loop_from=len(pe), kind="orbit",
                                                    reason=req.reason, targets=tuple(req.targets), meta=meta))


def _disc_gaps(centers, radius: float, polys) -> np.ndarray:
    """(K,) the distance (m) from each disc of ``radius`` about ``centers`` (K, 2)
    to the nearest polygon, negative when it reaches in; inf without polygons.
    One vectorised point distance per polygon instead of a circle per call."""

    pts = shapely.points(np.asarray(centers, float).reshape(-1, 2))
    out = np.full(len(pts), math.inf)
    for p in polys:
        out = np.minimum(out, shapely.distance(pts, p) - radius)
    return out


def loiter_clear(lo: Loiter, rings, margin: float) -> bool:
    """Whether the flown circle keeps ``margin`` from every ring (m), a ring
    inside the circle counting as in the way."""
    polys = [ring_polygon(r) for r in rings if len(r) >= 3]
    return bool(_disc_gaps([lo.center], float(lo.radius), polys)[0] >= margin)


def end_loiter(points, rings, radius: float, margin: float) -> Loiter | None:
    """A loiter circle tangent to the path's last leg at its last point, on
    whichever side keeps ``margin``; farther out along the normal if neither does."""
    pts = np.asarray(points, float)
    if len(pts) < 2:
        return None
    d = pts[-1] - pts[-2]
    n = float(np.hypot(*d))
    if n < 1e-9:
        return None
    u = d / n
    left = np.array([-u[1], u[0]])
    rad = HOLD_RADIUS_FACTOR * radius
    for off in (rad, 2 * rad, 3 * rad):
        for side, cw in ((left, False), (-left, True)):
            lo = Loiter(tuple(pts[-1] + off * side), rad, cw)
            if loiter_clear(lo, rings, margin):
                return lo
    return None


def hold_loiter(start, rings, radius: float, margin: float) -> Loiter | None:
    """A safe loiter of ``radius`` m near ``start`` (x, y, heading): the two
    circles tangent to the heading at ``start`` first, then centres further
    out in 16 directions, nearest first, each with a clear chord from
    ``start`` to where it meets the circle. Of the circles equally near, the
    one that stays farthest from every ring: both tangent circles often keep
    the margin from what is mapped so far, and the one turning towards a
    neighbour (an orbit's inside) flew seed 5 of the suite into the gap
    between two obstacles as the second one grew."""

    x, y, h = (float(v) for v in start[:3])
    rad = float(radius)
    cands = [(0.0, lo) for lo in tangent_loiters(start, (rad,))]
    for k in (2, 3, 4, 6):
        for a in np.arange(16) * (2 * math.pi / 16):
            c = (x + k * rad * math.cos(h + a), y + k * rad * math.sin(h + a))
            # a centre to the left of the heading is circled counter-clockwise
            cands.append((k * rad, Loiter(c, rad, bool(math.sin(a) < 0))))
    polys = [ring_polygon(r) for r in rings if len(r) >= 3]
    gaps = _disc_gaps([lo.center for _, lo in cands], rad, polys)
    here = np.array([x, y])
    for cost in sorted({c for c, _ in cands}):
        ring_ = [(g, i) for i, ((c, _lo), g) in enumerate(zip(cands, gaps)) if c == cost and g >= margin]
        for g, i in sorted(ring_, key=lambda t: -t[0]):
            lo = cands[i][1]
            c = np.asarray(lo.center, float)
            d = here - c
            n = float(np.hypot(*d))
            if n <= rad + 1e-6:
                return lo
            meet = c + d / n * rad
            chord = shapely.linestrings([here, meet])
            if all(float(shapely.distance(chord, p)) >= margin for p in polys):
                return lo
    return None


def best_loiter(start, rings, radius: float) -> Loiter:
    """The circle tangent to the heading at ``start`` (either side, ``radius``
    or a little tighter) that stays farthest from every ring: what to turn
    onto when no loiter keeps the margin, because flying on is worse."""

    polys = [ring_polygon(r) for r in rings if len(r) >= 3]
    best = None
    for lo in tangent_loiters(start, (float(radius), 0.85 * float(radius))):
        line = LineString(lo.polyline(step=2.0))
        d = min((line.distance(p) for p in polys), default=math.inf)
        if best is None or d > best[0]:
            best = (d, lo)
    return best[1]


#: escape circles' radii, in turn radii: tight ones turn away soonest, wide
#: ones sweep less far to the side
ESCAPE_RADII = (0.85, 1.2, 2.0)


def tangent_loiters(start, radii) -> list[Loiter]:
    """The circles tangent to the heading at ``start`` (x, y, heading; ENU m,
    rad) of each radius (m), left (counter-clockwise) then right (clockwise)."""
    x, y, h = (float(v) for v in start[:3])
    left = np.array([-math.sin(h), math.cos(h)])
    return [Loiter((x + rad * side[0], y + rad * side[1]), rad, cw)
            for rad in (float(r) for r in radii) for side, cw in ((left, False), (-left, True))]


def escape_loiters(start, turn_radius: float) -> list[Loiter]:
    """The circles tangent to the heading at ``start`` (x, y, heading), either
    side, of ESCAPE_RADII turn radii: what the vehicle can turn onto at once."""
    return tangent_loiters(start, [k * float(turn_radius) for k in ESCAPE_RADII])


def plan_hold(req: PlanRequest) -> PlanResult:
    rings = grown_rings(req.rings, req.extra)
    rad = req.loiter_radius or HOLD_RADIUS_FACTOR * req.radius
    # a loiter with the planning margin leaves room to plan out of it; with
    # the gate's margin only when nothing else is near
    lo = hold_loiter(req.start, rings, rad, req.margin) or hold_loiter(req.start, rings, rad, req.gate_margin)
    if lo is None:
        raise NoSafePath("no loiter circle near the vehicle keeps the margin")
    pts = np.array([req.start[:2]], float)
    return PlanResult(req.id, req.kind, MissionPlan(points=pts, loiter=lo, kind="hold", reason=req.reason))
