"""Obstacle avoidance (paper II-B): a flyable route that keeps every known obstacle at bay.

Given the obstacles known so far (closed rings in ENU metres: the mapper's
splinegons as dense polylines, or any dense ring), each inflated by a
safety ``margin``, plan a Dubins route (curvature <= 1/radius everywhere)
from the current pose through the remaining waypoints, with clearance >=
margin everywhere, by inserting intermediate waypoints that bypass the
obstacles when the direct route is blocked (the paper's "intermediate way
point which will by pass the obstacle").

How:

1. A leg whose straight line keeps the margin is first flown directly
   (free headings chosen jointly along the whole route, route.py).
2. Where a leg is blocked each obstacle is wrapped in a convex K-gon: the
   half-planes of its support function in K directions, pushed out by
   margin + pad. A visibility graph over the K-gons' vertices is searched
   lazily (A*, edges tested only when a node is expanded) for the shortest
   polyline of the leg; its vertices become free-heading waypoints and the
   whole route is re-planned through them. The pad (room for the turns)
   grows, leg by leg, on the legs where the verification finds a fault.
3. Every candidate is verified before it is returned: the route is sampled
   every ``check_step`` m and each sample must lie outside every obstacle
   and at least ``margin + check_step / 2 + CHECK_CUSHION`` from its ring
   (so the path between samples keeps >= margin + CHECK_CUSHION).
   Distances go first against a Douglas-Peucker simplification of the ring
   (within SIMPLIFY_TOL of it, so a sample SIMPLIFY_TOL further out is
   certainly clear), and only the doubtful samples against the full ring.
   Nothing unverified is returned: when no candidate verifies, NoSafePath
   is raised.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from .dubins import check_pose, check_radius
from .route import Route, parse_waypoints, plan_route

__all__ = ["NoSafePath", "plan_safe_path", "prepare_obstacles", "route_clearance", "check_route",
           "PreparedObstacle", "SIMPLIFY_TOL", "CHECK_STEP", "POLYGON_SIDES", "PADS"]

#: Douglas-Peucker tolerance (m) of the rings used for the first distance pass
SIMPLIFY_TOL = 0.25
#: sample spacing (m) of the verification
CHECK_STEP = 1.0
#: extra clearance (m) demanded of every sample beyond margin + step/2, so
#: the continuous path keeps at least margin + CHECK_CUSHION
CHECK_CUSHION = 0.1
#: sides of the convex K-gon around each obstacle for the visibility graph
POLYGON_SIDES = 16
#: pads (in turning radii) tried in turn: room left for the turns at bypass vertices
PADS = (0.15, 0.4, 0.8, 1.5)
#: refinement sweeps of the route's free headings (route.py uses 3 off-line;
#: online one sweep after the joint grid gives nearly the same length)
AVOID_SWEEPS = 1
#: candidate routes verified at most (each leg's pad grows where it failed)
MAX_ATTEMPTS = 8
#: via points left out at most by _unlooped
MAX_UNLOOP = 4
#: spacing (m) of the probe along the straight legs before the direct route
LEG_PROBE_STEP = 2.0
#: samples this far (m) beyond the margin of an obstacle's bounding box are
#: measured too, so the reported clearance is the route's, up to this band
REPORT_BAND = 50.0
#: graph nodes sit this far (m) outside their own K-gon so polygon edges count as clear
NODE_EPS = 1e-3


class NoSafePath(Exception):
    """No flyable route keeps ``margin`` from every obstacle.

    ``reason`` says why (start too close, a waypoint inside a margin, no
    candidate verified); ``details`` holds the numbers.
    """

    def __init__(self, reason: str, **details):
        super().__init__(reason)
        self.reason = reason
        self.details = details


@dataclass
class PreparedObstacle:
    """One obstacle ready for checking: full ring, simplified ring, bounding box (ENU m)."""

    index: int
    ring: np.ndarray
    simple: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    polygon: object  # shapely Polygon (prepared) of the full ring

    def distance(self, pts: np.ndarray, exact: bool = False) -> np.ndarray:
        """(K,) distance (m) from points (K, 2) to the ring (simplified unless ``exact``)."""
        ring = self.ring if exact else self.simple
        return _ring_distance(ring, pts)


def _ring_distance(ring: np.ndarray, pts: np.ndarray, chunk: int = 256) -> np.ndarray:
    a = ring
    b = np.roll(ring, -1, axis=0)
    e = b - a
    ee = np.einsum("ij,ij->i", e, e)
    ee = np.where(ee > 0, ee, 1.0)
    out = np.empty(len(pts))
    for i in range(0, len(pts), chunk):
        p = pts[i:i + chunk]
        w = p[:, None, :] - a[None, :, :]
        t = np.clip(np.einsum("kij,ij->ki", w, e) / ee, 0.0, 1.0)
        d = w - t[:, :, None] * e[None, :, :]
        out[i:i + chunk] = np.sqrt(np.min(np.einsum("kij,kij->ki", d, d), axis=1))
    return out


def prepare_obstacles(obstacles) -> list[PreparedObstacle]:
    """Validate and prepare rings: each (N, 2) ENU m, N >= 3, first point not repeated."""

    out = []
    for k, ring in enumerate(obstacles):
        r = np.asarray(ring, float)
        if r.ndim != 2 or r.shape[1] != 2 or len(r) < 3:
            raise ValueError(f"obstacle {k}: ring must be an (N, 2) array with N >= 3, got shape {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"obstacle {k}: ring contains NaN or inf")
        if np.allclose(r[0], r[-1]):
            r = r[:-1]
        poly = Polygon(r)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        simple = shapely.simplify(shapely.LinearRing(r), SIMPLIFY_TOL, preserve_topology=False)
        s = np.asarray(simple.coords)[:-1] if not simple.is_empty and len(simple.coords) > 3 else r
        shapely.prepare(poly)
        out.append(PreparedObstacle(k, r, s, r.min(axis=0), r.max(axis=0), poly))
    return out


def route_clearance(route_or_pts, obstacles, step: float = CHECK_STEP) -> float:
    """Smallest distance (m) from the route's samples to any obstacle; negative if inside one.

    ``obstacles``: rings or PreparedObstacle; exact against the full rings.
    """

    prep = obstacles if obstacles and isinstance(obstacles[0], PreparedObstacle) else prepare_obstacles(obstacles)
    pts = route_or_pts.sample(step)[:, :2] if hasattr(route_or_pts, "sample") else np.asarray(route_or_pts)[:, :2]
    best = math.inf
    for ob in prep:
        d = ob.distance(pts, exact=True)
        inside = shapely.contains_xy(ob.polygon, pts[:, 0], pts[:, 1])
        d = np.where(inside, -d, d)
        best = min(best, float(d.min()))
    return best


def check_points(pts, prep, need):
    """(ok, worst distance m, obstacle index): every point outside and >= need from every ring."""

    worst, who = math.inf, -1
    for ob in prep:
        band = need + SIMPLIFY_TOL + REPORT_BAND
        near = np.all((pts >= ob.lo - band) & (pts <= ob.hi + band), axis=1)
        if not near.any():
            continue
        q = pts[near]
        if shapely.contains_xy(ob.polygon, q[:, 0], q[:, 1]).any():
            return False, -1.0, ob.index
        d = ob.distance(q) - SIMPLIFY_TOL
        doubt = d < need
        if doubt.any():
            d[doubt] = ob.distance(q[doubt], exact=True)
        m = float(d.min())
        if m < worst:
            worst, who = m, ob.index
        if m < need:
            return False, m, ob.index
    return True, worst, who


def check_route(route: Route, prep, margin: float, step: float = CHECK_STEP):
    """(ok, clearance m, obstacle index) of the route against prepared obstacles.

    ok means every sample (every ``step`` m) is outside every obstacle and
    >= margin + step/2 + CHECK_CUSHION from its ring, so the continuous path
    keeps >= margin + CHECK_CUSHION.
    The clearance is the smallest sample distance within REPORT_BAND of the
    obstacles' margins (inf if the route never comes that close).
    """
    return check_points(route.sample(step)[:, :2], prep, margin + 0.5 * step + CHECK_CUSHION)


# ------------------------------------------------------------ bypass graph

_KGON_U = np.column_stack([np.cos(np.arange(POLYGON_SIDES) * (2 * math.pi / POLYGON_SIDES)),
                           np.sin(np.arange(POLYGON_SIDES) * (2 * math.pi / POLYGON_SIDES))])


def _support(ring: np.ndarray) -> np.ndarray:
    """(K,) support function of a ring (m) in the K-gon's directions."""
    return (ring @ _KGON_U.T).max(axis=0)


def _kgon(support: np.ndarray, offset: float):
    """Convex K-gon containing ring (+) disc(offset): (normals (K, 2), h (K,), vertices (K, 2)).

    ``support``: the ring's support function (_support), m; ``offset`` m.
    """
    u = _KGON_U
    h = support + offset
    u2 = np.roll(u, -1, axis=0)
    h2 = np.roll(h, -1)
    det = u[:, 0] * u2[:, 1] - u[:, 1] * u2[:, 0]
    vx = (h * u2[:, 1] - h2 * u[:, 1]) / det
    vy = (u[:, 0] * h2 - u2[:, 0] * h) / det
    return u, h, np.column_stack([vx, vy])


class _Graph:
    """Lazy visibility graph over convex polygons given by half-planes.

    ``zones``: per polygon, the obstacle's own margin zone (a shapely
    geometry, made on first use by calling it with the index), against which
    a leg from or to a point inside that polygon is tested instead: such a
    leg must leave its K-gon, but not by crossing the obstacle.
    """

    def __init__(self, polys, zones=None):
        self.zones = zones
        self._zone = {}
        self.U = np.stack([p[0] for p in polys]) if polys else np.zeros((0, POLYGON_SIDES, 2))  # (P, K, 2)
        self.H = np.stack([p[1] for p in polys]) if polys else np.zeros((0, POLYGON_SIDES))
        nodes, owner = [], []
        for j, (_, _, v) in enumerate(polys):
            nodes.append(v)
            owner.extend([j] * len(v))
        self.nodes = np.vstack(nodes) if nodes else np.zeros((0, 2))
        self.owner = np.array(owner, int)
        if len(self.nodes):
            inside = self.inside(self.nodes)
            inside[np.arange(len(self.nodes)), self.owner] = False
            self.ok = ~inside.any(axis=1)
        else:
            self.ok = np.zeros(0, bool)

    def inside(self, pts):
        """(M, P) point strictly inside polygon."""
        s = np.einsum("mi,pki->mpk", pts, self.U) - self.H[None]
        return np.all(s < -1e-9, axis=2)

    def blocked(self, p, qs, ignore=()):
        """(M,) segment p -> qs[m] passes through the interior of some polygon."""
        if len(self.U) == 0:
            return np.zeros(len(qs), bool)
        d = qs - p  # (M, 2)
        up = np.einsum("pki,i->pk", self.U, p) - self.H  # (P, K): <= 0 inside half-plane
        ud = np.einsum("pki,mi->mpk", self.U, d)  # (M, P, K)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -up[None] / ud
        enter = np.where(ud < 0, t, -np.inf).max(axis=2)
        leave = np.where(ud > 0, t, np.inf).min(axis=2)
        parallel_out = np.any((ud == 0) & (up[None] >= 0), axis=2)
        lo = np.maximum(enter, 0.0)
        hi = np.minimum(leave, 1.0)
        hit = (hi - lo > 1e-9) & ~parallel_out
        for j in ignore:
            hit[:, j] = self._crosses_zone(j, p, qs) if self.zones is not None else False
        return hit.any(axis=1)

    def _crosses_zone(self, j, p, qs):
        """(M,) segment p -> qs[m] enters obstacle j's margin zone."""
        if j not in self._zone:
            z = self.zones(j)
            shapely.prepare(z)
            self._zone[j] = z
        segs = shapely.linestrings(np.stack([np.broadcast_to(p, qs.shape), qs], axis=1))
        return shapely.intersects(self._zone[j], segs)

    def containing(self, p):
        return [int(j) for j in np.flatnonzero(self.inside(p[None])[0])]

    def shortest(self, a, b):
        """Polyline a -> b (list of intermediate node points) avoiding the polygons, or None."""
        ia = self.containing(a)
        ib = self.containing(b)
        ign = tuple(set(ia) | set(ib))
        if not self.blocked(a, b[None], ign)[0]:
            return []
        n = len(self.nodes)
        pts = np.vstack([self.nodes, a[None], b[None]])
        A, B = n, n + 1
        g = np.full(n + 2, np.inf)
        g[A] = 0.0
        prev = np.full(n + 2, -1)
        done = np.zeros(n + 2, bool)
        usable = np.concatenate([self.ok, [True, True]])
        heap = [(float(np.hypot(*(b - a))), A)]
        while heap:
            _, i = heapq.heappop(heap)
            if done[i]:
                continue
            done[i] = True
            if i == B:
                break
            cand = np.flatnonzero(usable & ~done)
            cand = cand[cand != i]
            if len(cand) == 0:
                continue
            # a leg may leave a polygon its start lies in and enter one its
            # end lies in (pads are bigger than the margins)
            src_ign = tuple(ia) if i == A else ()
            hit = self.blocked(pts[i], pts[cand], src_ign)
            to_b = cand == B
            if to_b.any() and ib:
                hit[to_b] = self.blocked(pts[i], pts[B][None], tuple(set(src_ign) | set(ib)))
            c = cand[~hit]
            if len(c) == 0:
                continue
            dist = g[i] + np.hypot(*(pts[c] - pts[i]).T)
            better = dist < g[c]
            for j, dj in zip(c[better], dist[better]):
                g[j] = dj
                prev[j] = i
                heapq.heappush(heap, (float(dj + np.hypot(*(b - pts[j]))), int(j)))
        if not np.isfinite(g[B]):
            return None
        path = []
        j = prev[B]
        while j != A and j >= 0:
            path.append(pts[j])
            j = prev[j]
        return path[::-1]


def _sample_with_index(route, step):
    """Samples of every path of a route (every <= step m) and the index of the path each belongs to."""
    pts, idx = [], []
    for k, p in enumerate(route.paths):
        q = p.sample(step)[:, :2]
        pts.append(q)
        idx.append(np.full(len(q), k))
    return np.vstack(pts), np.concatenate(idx)


def _violations(pts, prep, need):
    """(bad mask (K,), smallest distance m, its obstacle): samples inside an obstacle or nearer than need."""

    bad = np.zeros(len(pts), bool)
    worst, who = math.inf, -1
    band = need + SIMPLIFY_TOL + REPORT_BAND
    for ob in prep:
        near = np.flatnonzero(np.all((pts >= ob.lo - band) & (pts <= ob.hi + band), axis=1))
        if len(near) == 0:
            continue
        q = pts[near]
        d = ob.distance(q) - SIMPLIFY_TOL
        doubt = d < need
        if doubt.any():
            d[doubt] = ob.distance(q[doubt], exact=True)
        inside = shapely.contains_xy(ob.polygon, q[:, 0], q[:, 1])
        d = np.where(inside, -d, d)
        hit = d < need
        bad[near[hit]] = True
        k = int(np.argmin(d))
        if d[k] < worst:
            worst, who = float(d[k]), ob.index
    return bad, worst, who


def _densify(poly, step):
    """Points every <= step m along a polyline (K, 2), ends included."""
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:]):
        n = max(1, int(math.ceil(math.dist(a, b) / step)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.vstack(out)


def plan_safe_path(pose, waypoints, obstacles, radius, margin, check_step: float = CHECK_STEP,
                   pads=PADS, drop_blocked_waypoints: bool = False) -> Route:
    """A flyable route from ``pose`` through ``waypoints`` keeping ``margin`` from every obstacle.

    Parameters
    ----------
    pose : (x, y, theta)
        Current pose, ENU m / rad CCW from east.
    waypoints : (N, 2) or (N, 3)
        Remaining route, ENU m (third column heading rad, NaN = free).
    obstacles : sequence of (M, 2)
        Closed rings, ENU m (first point not repeated), the mapper's best
        estimate; inflated here by ``margin``.
    radius : float
        Minimum turning radius, m.
    margin : float
        Clearance to keep from every obstacle, m (>= 0).
    drop_blocked_waypoints : bool
        Skip waypoints that lie within ``margin`` of an obstacle instead of
        raising NoSafePath (their indices go to ``route.meta["dropped"]``).

    Returns
    -------
    Route
        Verified: curvature <= 1/radius everywhere and clearance >= margin
        (``route.meta``: "clearance_m", "bypass_points", "pad_m", "attempts").

    Raises
    ------
    NoSafePath
        Start within margin, a waypoint within margin, or no candidate verified.
    ValueError
        Malformed arguments.
    """
    s = check_pose(pose, "pose")
    r = check_radius(radius)
    m = float(margin)
    if not (m >= 0 and math.isfinite(m)):
        raise ValueError(f"margin must be >= 0 m, got {margin!r}")
    wp = parse_waypoints(waypoints)
    prep = prepare_obstacles(obstacles)
    start_xy = np.array(s[:2])
    if prep:
        ok0, c0, _ = check_points(start_xy[None], prep, m)
        if not ok0:
            raise NoSafePath("start within margin of an obstacle", clearance_m=c0, margin_m=m)
        dropped = []
        keep = []
        for i, w in enumerate(wp):
            okw, cw, _ = check_points(w[None, :2], prep, m + 0.5 * check_step + CHECK_CUSHION)
            if not okw:
                if not drop_blocked_waypoints:
                    raise NoSafePath(f"waypoint {i} within margin of an obstacle", waypoint=i,
                                     clearance_m=cw, margin_m=m)
                dropped.append(i)
            else:
                keep.append(i)
        wp = wp[keep]
        if len(wp) == 0:
            raise NoSafePath("every waypoint lies within margin of an obstacle", dropped=dropped)
    else:
        dropped = []
    if not prep:
        route = plan_route(s, wp, r, sweeps=AVOID_SWEEPS)
        route.meta.update(clearance_m=math.inf, bypass_points=0, pad_m=0.0, attempts=1, dropped=dropped)
        return route
    need = m + 0.5 * check_step + CHECK_CUSHION
    supports = [_support(ob.ring) for ob in prep]
    graphs = {}

    def zone(j):
        # the margin less what the samples may lack, so a leg that the
        # verification would pass is never refused here
        return prep[j].polygon.buffer(max(0.0, m - check_step), quad_segs=8)

    def graph(level):
        if level not in graphs:
            offset = m + pads[level] * r
            graphs[level] = _Graph([(u, h, _kgon(h0, offset + NODE_EPS)[2])
                                    for h0 in supports for (u, h, _) in [_kgon(h0, offset)]], zones=zone)
        return graphs[level]

    try:
        return _verified(s, wp, prep, r, m, need, graph, pads, check_step, dropped)
    except NoSafePath as first:
        # a waypoint hard by an obstacle (one moved out of it) is flown along
        # the obstacle's tangent there, towards the next waypoint, or else
        # the other way: a free heading there turns back across the obstacle
        for flip in (False, True):
            tangent = _tangent_rows(wp, start_xy, prep, r, m, need, flip)
            if tangent is None:
                break
            try:
                return _verified(s, tangent[0], prep, r, m, need, graph, pads, check_step, dropped, via=tangent[1])
            except NoSafePath:
                continue
        raise first


def _tangent_rows(wp, start_xy, prep, r, m, need, flip):
    """(waypoints (N', 3), which of them are only via points): each waypoint
    nearer than ``m + r`` to an obstacle replaced by a point ``r`` before it
    on the obstacle's tangent, itself (heading along the tangent) and a
    point ``r`` after it; None when no waypoint is that near. ``flip``: the
    other way along every tangent."""
    rows, via, tight = [], [], False
    for i, w in enumerate(wp):
        p = w[:2]
        best = None
        for ob in prep:
            d = float(ob.distance(p[None], exact=True)[0])
            if d < m + r and (best is None or d < best[0]):
                best = (d, ob)
        if best is None:
            rows.append(list(w))
            via.append(False)
            continue
        ring = shapely.LinearRing(best[1].ring)
        q = np.asarray(ring.interpolate(ring.project(shapely.Point(*p))).coords[0])
        n = p - q
        n = n / max(float(np.hypot(*n)), 1e-9)
        t = np.array([-n[1], n[0]])
        toward = (wp[i + 1, :2] - p) if i + 1 < len(wp) else (p - (wp[i - 1, :2] if i else start_xy))
        if (float(t @ toward) < 0) != flip:
            t = -t
        tight = True
        for k, point in ((-1, p - r * t), (0, p), (1, p + r * t)):
            if k == 0:
                rows.append([p[0], p[1], math.atan2(t[1], t[0])])
                via.append(False)
            elif check_points(point[None], prep, need)[0]:
                rows.append([point[0], point[1], np.nan])
                via.append(True)
    return (np.array(rows, float), via) if tight else None


def _unlooped(s, rows, free, route, clr, prep, r, need, check_step):
    """(route, clearance m) with via points left out, one at a time, where a
    leg beside them loops (is longer than its chord by more than pi r) and
    the route without them is shorter and still verifies. Bypass points a
    turn radius apart, or one just before a waypoint's fixed heading, make
    the Dubins chain fly a full circle between them."""
    rows = [list(x) for x in rows]
    free = list(free)
    for _ in range(MAX_UNLOOP):
        poses = route.poses
        loopy = [k for k, p in enumerate(route.paths)
                 if p.length - math.dist(poses[k][:2], poses[k + 1][:2]) > math.pi * r]
        cands = sorted({j for k in loopy for j in (k - 1, k) if 0 <= j < len(rows) and free[j]})
        better = None
        for j in cands:
            trial = rows[:j] + rows[j + 1:]
            alt = plan_route(s, np.array(trial, float), r, sweeps=AVOID_SWEEPS)
            if alt.length >= route.length - 1e-6 or (better and alt.length >= better[1].length):
                continue
            pts, _ = _sample_with_index(alt, check_step)
            bad, c, _who = _violations(pts, prep, need)
            if not bad.any():
                better = (j, alt, c)
        if better is None:
            break
        j, route, clr = better
        del rows[j], free[j]
    return route, clr


def _verified(s, wp, prep, r, m, need, graph, pads, check_step, dropped, via=None) -> Route:
    """The first candidate route through ``wp`` (N, 3) that verifies, the
    pad growing on each leg where it failed, with its loops taken out
    (_unlooped); NoSafePath when none does. ``via``: which rows of ``wp``
    are only via points (may be left out)."""
    via = [False] * len(wp) if via is None else list(via)
    start_xy = np.array(s[:2])
    ends = [start_xy] + [w[:2] for w in wp]
    n = len(wp)
    # per leg: -1 flies it directly, k >= 0 bypasses with pads[k]. A leg
    # starts direct when its straight line keeps the margin (the Dubins
    # route through the same points hugs it), and each leg on which the
    # verification finds a violation moves to the next pad.
    level = [-1 if check_points(_densify(np.array([ends[i], ends[i + 1]]), LEG_PROBE_STEP), prep, m)[0]
             else 0 for i in range(n)]
    mids = [None] * n

    def bypass(i):
        while level[i] >= 0:
            mid = graph(level[i]).shortest(ends[i], ends[i + 1])
            if mid is not None:
                return mid
            if level[i] + 1 >= len(pads):
                return None
            level[i] += 1
        return []

    attempts = 0
    last = (math.nan, None)
    for i in range(n):
        mids[i] = bypass(i)
    while attempts < MAX_ATTEMPTS:
        if any(x is None for x in mids):
            break
        rows, leg_of_path, free = [], [], []
        for i, (w, mid) in enumerate(zip(wp, mids)):
            rows.extend([[p[0], p[1], np.nan] for p in mid])
            rows.append(list(w))
            leg_of_path.extend([i] * (len(mid) + 1))
            free.extend([True] * len(mid) + [via[i]])
        route = plan_route(s, np.array(rows, float), r, sweeps=AVOID_SWEEPS)
        attempts += 1
        pts, idx = _sample_with_index(route, check_step)
        bad, clr, who = _violations(pts, prep, need)
        if not bad.any():
            route, clr = _unlooped(s, rows, free, route, clr, prep, r, need, check_step)
            route.meta.update(clearance_m=clr, bypass_points=int(sum(len(x) for x in mids)),
                              pad_m=max((pads[k] * r for k in level if k >= 0), default=0.0),
                              attempts=attempts, dropped=dropped, pads_m=[pads[k] * r if k >= 0 else 0.0
                                                                        for k in level])
            return route
        last = (clr, who)
        moved = False
        for i in sorted({leg_of_path[p] for p in np.unique(idx[bad])}):
            if level[i] + 1 < len(pads):
                level[i] += 1
                mids[i] = bypass(i)
                moved = True
        if not moved:
            break
    raise NoSafePath("no candidate route kept the margin", attempts=attempts, worst_clearance_m=last[0],
                     obstacle=last[1], margin_m=m)
