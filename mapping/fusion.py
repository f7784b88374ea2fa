"""The fleet map: several vehicles' maps fused into one (issue 12), ENU metres.

Pure: map documents (docs/architecture.md, Map JSON) in, one fused map
document out; numpy, shapely and pymap3d, no I/O, no clock.

Each vehicle's map is in its own origin. Every obstacle is taken into the
fleet map's origin (the first map's, unless given) point by point on the
WGS84 ellipsoid (``convert``, by default pymap3d's geodetic <-> ENU; the
service passes :func:`service.geodesy.enu_between`): the polyline, each
vertex, and each vertex's tangent (a point one step along the tangent,
converted, gives the new tangent direction). The splinegon is rebuilt from
the converted vertices and tangents; how far the contributor's converted
polyline lies from it is added to its bound (millimetres within a few km).

Then, in the fleet frame:

1. **Association.** Two obstacles of different vehicles are one when their
   splinegons overlap by at least ``ASSOC_OVERLAP`` of the smaller's area, or
   when the smaller's polyline lies, at its median, within ``ASSOC_GATE_M``
   (the obstacle map's own gate) plus both bounds (capped at
   ``ASSOC_BOUND_CAP_M``) of the other's boundary, or when one is open and
   they come within ``OPEN_TOUCH_M`` of each other (open views of opposite
   sides of one obstacle do not overlap). Links are transitive
   (union-find), so each group of obstacles becomes exactly one fleet
   obstacle: no duplicates. Obstacles of one vehicle are never linked to
   each other directly (its own map has already merged what it thought was
   one).
2. **Geometry.** A group of one keeps its splinegon (vertices, tangents,
   biarcs) as converted. A group with closed contributors is refitted:
   :func:`mapping.fit_splinegon` on the closed contributors' boundaries,
   each sampled along its biarcs at a spacing that grows with the square of
   its bound over the best one (inverse-variance weighting by sample
   density; a contributor whose bound is more than ``GEOMETRY_BOUND_RATIO``
   times the best adds only noise and is left out of the fit). An open
   contributor's splinegon is partly extrapolation across what it has not
   seen, so it does not enter the fit. A group of open contributors only
   keeps the splinegon of the one with the most coverage (ties: the smaller
   bound).
3. **Bound** (the contract's claim: the true boundary within ``bound_m`` of
   the polyline along >= 99 % of its length). Each contributor i claims the
   truth lies within b_i of its boundary P_i. If every point of P_i lies
   within H_i of the fused boundary F and every point of F within H_i of
   P_i (H_i the symmetric Hausdorff distance, exact on the arcs), the
   triangle inequality puts the truth within b_i + H_i of F wherever it is
   within b_i of P_i, in both directions. So ``bound_m = min_i (b_i + H_i)``:
   never below the best contributor's own bound (fusion claims no more
   than the evidence gives; the vehicles' navigation errors, which dominate
   the bound, are not taken as independent: GPS receivers close together
   share their atmospheric and ephemeris errors). When the evidence
   conflicts (an open contributor's seen part lies outside what both bounds
   allow from a closed boundary), the bound is the worst contributor's view,
   ``max_i (b_i + H_i)`` (for an open contributor H_i at the quantile of its
   coverage: its seen part), and the obstacle is open.
4. **Closed** when some contributor is closed and every open contributor is
   covered by a closed one: the ``coverage`` quantile of its polyline's
   distance to the closed splinegon within both bounds plus
   ``COVER_GATE_M``.

Ids are the fleet's own and stable: a group keeps the id that any of its
members had in the previous fusion (the smallest one when groups merge);
a new group gets the next free id. Each fleet obstacle lists the vehicles
that saw it (``vehicles``) and their own obstacle ids and bounds
(``sources``); the document lists every vehicle whose map is fused.

Names from the paper (IV-A): vertex, tangent, chord, junction, biarc; the
splinegon is :class:`mapping.Splinegon`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d
import shapely
from shapely.geometry import Polygon

from mapping.mapio import POLYLINE_SPACING_M, SCHEMA
from mapping.splinegon import Splinegon
from mapping.vertices import fit_splinegon

__all__ = ["FleetFusion", "Contribution", "FusedObstacle", "contribution", "associate",
           "fuse_group", "enu_between", "FLEET_VEHICLE", "ASSOC_OVERLAP", "ASSOC_GATE_M",
           "ASSOC_BOUND_CAP_M", "OPEN_TOUCH_M", "GEOMETRY_BOUND_RATIO", "COVER_GATE_M"]

#: the fleet map's ``vehicle`` and the ``<v>`` of its keys
FLEET_VEHICLE = "fleet"
#: two obstacles are one when they overlap by this fraction of the smaller's area ...
ASSOC_OVERLAP = 0.2
#: ... or the smaller's polyline lies, at its median, this close (m) to the
#: other's boundary, plus both bounds (mapping.MapConfig.assoc_gate_m is 6 m too)
ASSOC_GATE_M = 6.0
#: the bounds added to that gate are capped (m): an open boundary's bound is
#: half the obstacle's size, which would reach a neighbour
ASSOC_BOUND_CAP_M = 10.0
#: an open obstacle whose splinegon comes this close (m) to another vehicle's
#: is the same one: two open views of opposite sides are crescents that touch
#: across the unseen middle (measured: 5.9 m apart in a 10-vehicle run), while
#: distinct obstacles stand 1.5 turn radii (45 m and more) apart
OPEN_TOUCH_M = 10.0
#: a closed contributor enters the refit only if its bound is at most this
#: times the best one (its samples then weigh (best / its)^2 of the best's)
GEOMETRY_BOUND_RATIO = 3.0
#: spacing of the best contributor's samples along its biarcs, m
SAMPLE_SPACING_M = 0.5
#: an open contributor is covered by a closed boundary when the quantile of its
#: polyline's distance to it at its coverage is within both bounds plus this, m
COVER_GATE_M = 2.0
#: coverage assumed for an open obstacle whose map says none
DEFAULT_OPEN_COVERAGE = 0.5
#: a point this far (m) along a vertex's tangent gives the tangent in another frame
TANGENT_STEP_M = 1.0
#: origins closer than this (degrees, m) are the same frame
SAME_ORIGIN_DEG, SAME_ORIGIN_ALT_M = 1e-12, 1e-6
#: vertices of a refit (the paper's 16-20, IV-B)
MAX_VERTICES = 20


def enu_between(xy, from_origin, to_origin) -> np.ndarray:
    """(N, 2) ENU m about ``from_origin`` (lat deg, lon deg, alt m) -> the same
    places as ENU m about ``to_origin``, through WGS84 with pymap3d (the same
    conversion as :func:`service.geodesy.enu_between`, which the mapping
    package may not import)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    lat, lon, h = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)), *map(float, from_origin))
    e, n, _ = pymap3d.geodetic2enu(lat, lon, h, *map(float, to_origin))
    return np.column_stack([np.asarray(e, float), np.asarray(n, float)])


def _origin(doc) -> tuple[float, float, float]:
    o = doc["origin"]
    return float(o["lat"]), float(o["lon"]), float(o["alt"])


def _same_origin(a, b) -> bool:
    return (abs(a[0] - b[0]) <= SAME_ORIGIN_DEG and abs(a[1] - b[1]) <= SAME_ORIGIN_DEG
            and abs(a[2] - b[2]) <= SAME_ORIGIN_ALT_M)


@dataclass
class Contribution:
    """One vehicle's obstacle in the fleet frame (ENU m about the fleet origin).

    ``bound_m`` is the vehicle's own bound plus the frame change's error;
    ``polyline`` (M, 2) the splinegon densified at 1 m.
    """

    vehicle: str
    id: int
    closed: bool
    splinegon: Splinegon
    polyline: np.ndarray
    bound_m: float
    n_measurements: int
    coverage: float | None
    digest: int = 0
    _polygon: Polygon | None = field(default=None, repr=False)

    @property
    def key(self) -> tuple[str, int]:
        return (self.vehicle, self.id)

    @property
    def polygon(self) -> Polygon:
        """The splinegon's interior as a shapely polygon (valid)."""
        if self._polygon is None:
            p = Polygon(self.polyline)
            if not p.is_valid:
                p = shapely.make_valid(p).buffer(0)
            self._polygon = p
        return self._polygon

    @property
    def seen_fraction(self) -> float:
        """The fraction of the boundary the vehicle has seen: 1 when closed."""
        if self.closed:
            return 1.0
        c = self.coverage
        return float(c) if isinstance(c, (int, float)) and math.isfinite(c) and 0 < c <= 1 \
            else DEFAULT_OPEN_COVERAGE


@dataclass
class FusedObstacle:
    """One fleet obstacle: its splinegon in the fleet frame, closed, bound, contributors."""

    splinegon: Splinegon
    closed: bool
    bound_m: float
    members: list[Contribution]
    refit: bool

    @property
    def vehicles(self) -> list[str]:
        return sorted({c.vehicle for c in self.members})


def _digest(ob: dict, origin) -> int:
    """A hash of what the fusion reads of one obstacle (64 bits: a collision is
    as likely as never)."""
    return hash((tuple(origin), bool(ob["closed"]), float(ob["bound_m"]), int(ob["n_measurements"]),
                 repr(ob["vertices"]), repr(ob["tangents"]), repr(ob.get("coverage"))))


def contribution(vehicle: str, ob: dict, from_origin, to_origin, convert=enu_between) -> Contribution:
    """One obstacle of a map document (``ob``, ENU m about ``from_origin``) in the
    frame of ``to_origin``: vertices and tangents converted, the splinegon
    rebuilt, its bound grown by the largest distance of the converted polyline
    from the rebuilt splinegon (m)."""
    v = np.asarray(ob["vertices"], float).reshape(-1, 2)
    tg = np.asarray(ob["tangents"], float).reshape(-1)
    pl = np.asarray(ob["polyline"], float).reshape(-1, 2)
    extra = 0.0
    if _same_origin(from_origin, to_origin):
        sg = Splinegon.from_vertices(v, tg)
    else:
        n = len(v)
        step = v + TANGENT_STEP_M * np.column_stack([np.cos(tg), np.sin(tg)])
        pts = convert(np.vstack([v, step, pl]), from_origin, to_origin)
        v2, s2, pl = pts[:n], pts[n:2 * n], pts[2 * n:]
        d = s2 - v2
        sg = Splinegon.from_vertices(v2, np.arctan2(d[:, 1], d[:, 0]))
        if len(pl):
            extra = float(np.max(sg.distance(pl)))
    cov = ob.get("coverage")
    return Contribution(
        vehicle=str(vehicle), id=int(ob["id"]), closed=bool(ob["closed"]), splinegon=sg,
        polyline=sg.polyline(POLYLINE_SPACING_M), bound_m=float(ob["bound_m"]) + extra,
        n_measurements=int(ob["n_measurements"]),
        coverage=float(cov) if isinstance(cov, (int, float)) and not isinstance(cov, bool) else None,
        digest=_digest(ob, from_origin))


# -- 1. association --------------------------------------------------------------

def _linked(a: Contribution, b: Contribution) -> bool:
    pa, pb = a.polygon, b.polygon
    small, other = (a, b) if pa.area <= pb.area else (b, a)
    gate = ASSOC_GATE_M + min(a.bound_m + b.bound_m, ASSOC_BOUND_CAP_M)
    apart = pa.distance(pb)
    if apart > gate:
        return False
    if (not a.closed or not b.closed) and apart <= OPEN_TOUCH_M:
        return True   # an open view touching another view: two sides of one obstacle
    amin = min(pa.area, pb.area)
    if amin > 0 and pa.intersection(pb).area >= ASSOC_OVERLAP * amin:
        return True
    return float(np.median(other.splinegon.distance(small.polyline))) <= gate


def associate(contribs: list[Contribution], cache: dict | None = None) -> list[list[int]]:
    """Groups (lists of indices into ``contribs``) of obstacles that are one:
    linked pairs of different vehicles (:data:`ASSOC_OVERLAP`,
    :data:`ASSOC_GATE_M`), closed transitively; every index in exactly one group.

    ``cache``: a dict kept between calls, {pair of (key, digest): linked}; it
    is pruned to the pairs tested in this call."""
    used = {}
    n = len(contribs)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if n > 1:
        polys = [c.polygon for c in contribs]
        tree = shapely.STRtree(polys)
        reach = ASSOC_GATE_M + ASSOC_BOUND_CAP_M
        near = tree.query(polys, predicate="dwithin", distance=reach)
        for i, j in zip(near[0].tolist(), near[1].tolist()):
            c = contribs[i]
            if j <= i or contribs[j].vehicle == c.vehicle or find(i) == find(j):
                continue
            pair = ((c.key, c.digest), (contribs[j].key, contribs[j].digest))
            hit = None if cache is None else cache.get(pair)
            linked = _linked(c, contribs[j]) if hit is None else hit
            used[pair] = linked
            if linked:
                parent[find(j)] = find(i)
    if cache is not None:
        cache.clear()
        cache.update(used)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values())


# -- 2.-4. geometry, bound, closed -------------------------------------------------

def _hausdorff(c: Contribution, sg: Splinegon, f_pl: np.ndarray, quantile: float = 1.0) -> float:
    """Symmetric distance (m) between contributor ``c``'s boundary and ``sg``
    (polyline ``f_pl``), exact on both sets of arcs; at ``quantile`` < 1 the
    contributor's side takes that quantile (its seen part)."""
    d_cf = sg.distance(c.polyline)
    d_fc = c.splinegon.distance(f_pl)
    if quantile >= 1.0:
        return float(max(d_cf.max(), d_fc.max()))
    return float(np.quantile(d_cf, quantile))


def _covered(o: Contribution, closed: list[Contribution]) -> bool:
    """An open contributor's seen part lies along some closed boundary (both bounds + gate)."""
    for c in closed:
        d = np.quantile(c.splinegon.distance(o.polyline), o.seen_fraction)
        if d <= o.bound_m + c.bound_m + COVER_GATE_M:
            return True
    return False


def fuse_group(members: list[Contribution], max_vertices: int = MAX_VERTICES) -> FusedObstacle:
    """One fleet obstacle from the contributions of one group (module docstring, 2-4)."""
    if len(members) == 1:
        c = members[0]
        return FusedObstacle(c.splinegon, c.closed, c.bound_m, list(members), refit=False)
    closed = [c for c in members if c.closed]
    opened = [c for c in members if not c.closed]
    refit = False
    if closed:
        best = min(c.bound_m for c in closed)
        geo = [c for c in closed if c.bound_m <= GEOMETRY_BOUND_RATIO * max(best, 1e-6)]
        if len(geo) == 1:
            sg = geo[0].splinegon
        else:
            # inverse-variance weight as sample density: spacing ~ (b / b_best)^2
            pts = [c.splinegon.polyline(SAMPLE_SPACING_M * (max(c.bound_m, 1e-6) / max(best, 1e-6)) ** 2)
                   for c in geo]
            try:
                sg = fit_splinegon(np.vstack(pts), max_vertices=max_vertices)
                refit = True
            except ValueError:   # a degenerate union: the best closed contributor's own
                sg = min(geo, key=lambda c: c.bound_m).splinegon
        consistent = all(_covered(o, closed) for o in opened)
    else:
        sg = max(opened, key=lambda c: (c.seen_fraction, -c.bound_m)).splinegon
        consistent = True
    f_pl = sg.polyline(POLYLINE_SPACING_M)
    if consistent:
        bound = min(c.bound_m + _hausdorff(c, sg, f_pl) for c in members)
    else:
        bound = max(c.bound_m + _hausdorff(c, sg, f_pl, 1.0 if c.closed else c.seen_fraction)
                    for c in members)
    return FusedObstacle(sg, bool(closed) and consistent, float(bound), list(members), refit=refit)


# -- the fusion's state --------------------------------------------------------------

def _r(x, nd=4) -> list:
    """Rounded to ``nd`` decimals as plain floats (nested lists for arrays)."""
    return np.round(np.asarray(x, float), nd).tolist()


def _obstacle_json(fid: int, f: FusedObstacle) -> dict:
    """One fleet obstacle as the map JSON has it (docs/architecture.md, Map JSON), plus
    ``vehicles`` and ``sources``."""
    sg = f.splinegon
    pl = sg.polyline(POLYLINE_SPACING_M)
    segs = sg.segments
    return {
        "id": int(fid),
        "closed": bool(f.closed),
        "vertices": _r(sg.vertices),
        "tangents": _r(sg.tangents, 9),
        "segments": [{"junction": j, "curvatures": k} for j, k in
                     zip(_r([s.junction for s in segs]), _r([s.curvatures for s in segs], 9))],
        "polyline": _r(pl),
        "bound_m": round(float(f.bound_m), 4),
        "n_measurements": int(sum(c.n_measurements for c in f.members)),
        "coverage": round(1.0 if f.closed else max(c.seen_fraction for c in f.members), 4),
        "center": _r(pl.mean(axis=0)),
        "vehicles": f.vehicles,
        "sources": [{"vehicle": c.vehicle, "id": c.id, "closed": c.closed,
                     "bound_m": round(c.bound_m, 4)} for c in f.members],
    }


class FleetFusion:
    """The latest map of every vehicle, fused on demand into the fleet map.

    Parameters
    ----------
    origin : (lat deg, lon deg, alt m) or None
        the fleet map's origin; None: the first map's with a known origin.
    convert : callable
        ``convert(xy, from_origin, to_origin) -> xy``, ENU m to ENU m through
        WGS84 (default :func:`enu_between`).
    max_vertices : int
        vertex budget of a refitted splinegon (the paper's 16-20).
    """

    def __init__(self, origin=None, convert=enu_between, max_vertices: int = MAX_VERTICES):
        self.origin = None if origin is None else tuple(float(v) for v in origin)
        self.convert = convert
        self.max_vertices = int(max_vertices)
        self.maps: dict[str, dict] = {}
        self._contribs: dict[tuple, Contribution] = {}   # (vehicle, id) -> in the fleet frame
        self._fused: dict[frozenset, FusedObstacle] = {}  # group digests -> its fusion
        self._ids: dict[tuple, int] = {}                  # (vehicle, id) -> fleet id
        self._links: dict[tuple, bool] = {}               # pair of (key, digest) -> linked
        self._json: dict[int, tuple] = {}                 # fleet id -> (fused obstacle, its JSON)
        self._taken: dict[str, tuple] = {}                # vehicle -> (its map, its contributions)
        self._next_id = 1
        self.counts = {"maps": 0, "refused": 0, "fusions": 0, "refits": 0}

    def update(self, doc: dict) -> bool:
        """Take a vehicle's map document (the latest replaces its previous one).

        Refused (False): the fleet's own map, a document without a vehicle or
        obstacles, or one whose origin is not known yet (0, 0) while it has
        obstacles. Raises nothing for a malformed obstacle: the map is refused.
        """
        try:
            vehicle = doc["vehicle"]
            if not isinstance(vehicle, str) or vehicle == FLEET_VEHICLE or not isinstance(doc["obstacles"], list):
                raise ValueError(vehicle)
            origin = _origin(doc)
        except (KeyError, TypeError, ValueError):
            self.counts["refused"] += 1
            return False
        if origin[0] == 0.0 and origin[1] == 0.0:
            if doc["obstacles"]:
                self.counts["refused"] += 1
                return False
        elif self.origin is None:
            self.origin = origin
        self.maps[vehicle] = doc
        self.counts["maps"] += 1
        return True

    def _contributions(self) -> list[Contribution]:
        out, keep = [], set()
        for vehicle, doc in sorted(self.maps.items()):
            last = self._taken.get(vehicle)
            if last is not None and last[0] is doc:   # the same map as last time: nothing to convert
                out += last[1]
                keep.update(c.key for c in last[1])
                continue
            origin = _origin(doc)
            mine = []
            for ob in doc["obstacles"]:
                try:
                    key = (vehicle, int(ob["id"]))
                    c = self._contribs.get(key)
                    if c is None or c.digest != _digest(ob, origin):
                        c = contribution(vehicle, ob, origin, self.origin, self.convert)
                        self._contribs[key] = c
                except (KeyError, TypeError, ValueError):
                    continue  # one bad obstacle does not stop the fleet map
                keep.add(key)
                mine.append(c)
            self._taken[vehicle] = (doc, mine)
            out += mine
        for k in set(self._contribs) - keep:
            del self._contribs[k]
        return out

    def obstacles(self) -> list[tuple[int, FusedObstacle]]:
        """(fleet id, fused obstacle) for every group, by id."""
        if self.origin is None:
            return []
        contribs = self._contributions()
        groups = [[contribs[i] for i in g] for g in associate(contribs, self._links)]
        fused, cache = [], {}
        for g in groups:
            gkey = frozenset((c.key, c.digest) for c in g)
            f = self._fused.get(gkey)
            if f is None:
                f = fuse_group(g, self.max_vertices)
                self.counts["fusions"] += 1
                self.counts["refits"] += int(f.refit)
            cache[gkey] = f
            fused.append(f)
        self._fused = cache
        # stable ids: a group keeps the smallest id any member had, new groups the next
        taken, out = set(), []
        order = sorted(range(len(fused)), key=lambda i: min(
            (self._ids.get(c.key, math.inf) for c in fused[i].members), default=math.inf))
        for i in order:
            f = fused[i]
            old = sorted({self._ids[c.key] for c in f.members if c.key in self._ids} - taken)
            fid = old[0] if old else self._next_id
            self._next_id = max(self._next_id, fid + 1)
            taken.add(fid)
            for c in f.members:
                self._ids[c.key] = fid
            out.append((fid, f))
        return sorted(out, key=lambda x: x[0])

    def document(self) -> dict:
        """The fleet map: the map JSON schema with ``vehicle`` "fleet", the
        ``vehicles`` whose maps are fused, and per obstacle ``vehicles`` and
        ``sources`` ([{vehicle, id, closed, bound_m}]); ``t`` the newest of
        the vehicles' own clocks (s), ``vehicle_t`` each of them."""
        obs, cache = [], {}
        for fid, f in self.obstacles():
            # an unchanged fleet obstacle keeps its JSON (the same object: a
            # serialiser may keep its bytes too)
            hit = self._json.get(fid)
            ob = hit[1] if hit is not None and hit[0] is f else _obstacle_json(fid, f)
            cache[fid] = (f, ob)
            obs.append(ob)
        self._json = cache
        vt = {}
        for v, d in self.maps.items():
            t = d.get("t")
            if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t):
                vt[v] = float(t)
        lat, lon, alt = self.origin or (0.0, 0.0, 0.0)
        self.counts["documents"] = self.counts.get("documents", 0) + 1
        return {"schema": SCHEMA, "vehicle": FLEET_VEHICLE, "t": max(vt.values(), default=0.0),
                "origin": {"lat": lat, "lon": lon, "alt": alt}, "obstacles": obs,
                "vehicles": sorted(self.maps), "vehicle_t": dict(sorted(vt.items()))}
