"""Missions from routes: waypoint sampling and MAVLink MISSION_ITEM_INT items.

This module (with qgc_plan.py) is where planning meets MAVLink conventions:
ENU metres about the map origin go out as WGS84 latitude/longitude in 1e-7
degree integers (through pymap3d) and altitudes in metres relative to home
(MAV_FRAME_GLOBAL_RELATIVE_ALT_INT).

Sampling: a straight piece is flown between its end points, so it costs
one item; an arc of radius r and angle phi is cut into n equal chords, the
fewest for which every chord's sagitta r (1 - cos(phi / 2n)) stays under
the tolerance. Items sit on the path itself. By default chords may also
span several pieces (a greedy farthest-reach pass over the sampled path),
which matters for routes of many short legs such as orbits.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from shapely import LineString, distance, points as spoints

from service.conventions import (MAV_CMD_DO_JUMP, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_TAKEOFF,
                                 MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT,
                                 MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_FRAME_MISSION, MAV_MISSION_TYPE_MISSION,
                                 deg_to_e7, e7_to_deg, loiter_param3)
from service.geodesy import enu_to_latlon

__all__ = [
    "SampledMission",
    "sample_route",
    "MissionItemInt",
    "mission_items",
    "items_as_dicts",
    "polyline_deviation",
    "MAV_FRAME_GLOBAL",
    "MAV_FRAME_GLOBAL_INT",
    "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT",
    "MAV_CMD_NAV_WAYPOINT",
    "MAV_CMD_NAV_TAKEOFF",
    "MAV_MISSION_TYPE_MISSION",
    "DEFAULT_SAGITTA_TOL",
    "DEFAULT_ACCEPTANCE_RADIUS",
]


#: default largest chord sagitta (m) when cutting arcs into items
DEFAULT_SAGITTA_TOL = 2.0
#: default NAV_WAYPOINT acceptance radius (param2, m)
DEFAULT_ACCEPTANCE_RADIUS = 10.0
#: pieces shorter than this (m) add no item
MIN_PIECE = 1e-6
#: sine of the angle under which three items are collinear (middle one dropped)
COLLINEAR_TOL = 1e-9
#: path sampling (m) for merging chords across pieces
MERGE_STEP = 0.5
#: consecutive items closer than this (m) are merged
MERGE_TOL = 1e-6


@dataclass
class SampledMission:
    """Waypoints sampled from a route.

    ``points``: (M, 2) ENU m, row 0 the route's start (the vehicle's
    position; usually not uploaded), the last row its end; ``max_deviation``:
    largest distance (m) between the polyline through ``points`` and the
    route; ``n_items``: M - 1, the waypoints after the start;
    ``route_length`` m.
    """

    points: np.ndarray
    max_deviation: float
    n_items: int
    route_length: float
    sagitta_tol: float

    def report(self) -> dict:
        """Item count and deviation, for logs and the mission event."""
        return {"items": self.n_items, "max_deviation_m": self.max_deviation,
                "route_length_m": self.route_length, "sagitta_tol_m": self.sagitta_tol}


def _arc_chords(angle: float, radius: float, tol: float) -> int:
    """Fewest equal chords of an arc (angle rad, radius m) with sagitta <= tol m."""
    if tol >= radius:
        max_step = math.pi  # sagitta of a half turn is r: any split into >= 2 halves is fine
    else:
        max_step = 2.0 * math.acos(1.0 - tol / radius)
    return max(1, int(math.ceil(angle / max_step - 1e-12)))


def sample_route(route, sagitta_tol: float = DEFAULT_SAGITTA_TOL, merge: bool = True) -> SampledMission:
    """Cut a Route (or anything with ``segments()``, ``poses``, ``sample()``) into waypoints.

    ``sagitta_tol`` m (> 0): the largest allowed distance between the path
    and the polyline through the items. Without ``merge``: lines cost one
    item (their end), arcs the fewest equal chords that keep the sagitta
    under the tolerance. With ``merge`` (default) chords may also span
    several pieces: from each item the next is the farthest point of the
    path (sampled every MERGE_STEP m, junctions included) whose chord keeps
    every path sample in between within the tolerance, less the most the
    path can stray between two samples (MERGE_STEP^2 / 8 r). Routes made of
    many short legs (orbits) need several times fewer items that way.
    """
    tol = float(sagitta_tol)
    if not (tol > 0 and math.isfinite(tol)):
        raise ValueError(f"sagitta_tol must be > 0 m, got {sagitta_tol!r}")
    segs = route.segments()
    if merge and segs:
        return _sample_merged(route, segs, tol)
    start = np.array(route.poses[0][:2], float)
    pts = [start]
    dev = 0.0
    for sg in segs:
        if sg.length < MIN_PIECE:
            continue
        if sg.kind == "S":
            pts.append(np.array(sg.end[:2]))
            continue
        ang = sg.length / sg.radius
        n = _arc_chords(ang, sg.radius, tol)
        s = np.linspace(0.0, sg.length, n + 1)[1:]
        pts.extend(sg.poses(s)[:, :2])
        dev = max(dev, sg.radius * (1.0 - math.cos(ang / (2 * n))))
    out = [pts[0]]
    for p in pts[1:]:
        if math.dist(p, out[-1]) > MERGE_TOL:
            out.append(p)
    if len(out) == 1:
        out.append(np.array(route.end_pose[:2], float))
    # collinear consecutive line items: the middle one is redundant
    arr = np.array(out)
    keep = np.ones(len(arr), bool)
    last = 0
    for i in range(1, len(arr) - 1):
        u, v = arr[i] - arr[last], arr[i + 1] - arr[i]
        if abs(u[0] * v[1] - u[1] * v[0]) <= COLLINEAR_TOL * (np.hypot(*u) * np.hypot(*v)) and float(u @ v) > 0:
            keep[i] = False
        else:
            last = i
    arr = arr[keep]
    return SampledMission(points=arr, max_deviation=float(dev), n_items=len(arr) - 1,
                          route_length=float(route.length), sagitta_tol=tol)


def _chord_error(pts, i, j):
    """Largest distance (m) from pts[i+1:j] to the segment pts[i] -> pts[j]."""
    if j <= i + 1:
        return 0.0
    a, b = pts[i], pts[j]
    q = pts[i + 1:j]
    e = b - a
    ee = float(e @ e)
    if ee <= 0.0:
        return float(np.max(np.hypot(*(q - a).T)))
    t = np.clip((q - a) @ e / ee, 0.0, 1.0)
    d = q - a - t[:, None] * e
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))


def _sample_merged(route, segs, tol):
    r_min = min((sg.radius for sg in segs if sg.kind != "S"), default=math.inf)
    slack = MERGE_STEP ** 2 / (8.0 * r_min) if math.isfinite(r_min) else 0.0
    budget = tol - slack
    pts = route.sample(MERGE_STEP)[:, :2]
    m = len(pts)
    keep = [0]
    worst = 0.0
    i = 0
    while i < m - 1:
        # farthest feasible end: doubling, then bisection between the last
        # feasible and the first infeasible end (every accepted end is checked)
        good, step = i + 1, 1
        bad = None
        while good + step <= m - 1:
            if _chord_error(pts, i, good + step) <= budget:
                good += step
                step *= 2
            else:
                bad = good + step
                break
        if bad is None and good < m - 1:
            bad = m
        if bad is not None:
            lo, hi = good, bad
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if _chord_error(pts, i, mid) <= budget:
                    lo = mid
                else:
                    hi = mid
            good = lo
        worst = max(worst, _chord_error(pts, i, good))
        keep.append(good)
        i = good
    arr = pts[keep]
    return SampledMission(points=arr, max_deviation=float(worst + slack), n_items=len(arr) - 1,
                          route_length=float(route.length), sagitta_tol=tol)


def polyline_deviation(route, points, step: float = 0.25) -> float:
    """Hausdorff distance (m) between a route (sampled every ``step`` m) and a polyline.

    Used to check sample_route's bound independently of its arithmetic.
    """

    path = route.sample(step)[:, :2]
    line = LineString(points)
    d1 = float(np.max(distance(line, spoints(path))))
    poly = LineString(path)
    d2 = float(np.max(distance(poly, spoints(np.asarray(points)))))
    return max(d1, d2)


@dataclass
class MissionItemInt:
    """The fields of MAVLink MISSION_ITEM_INT (#73), in MAVLink units.

    ``x``, ``y``: latitude, longitude in 1e-7 degrees; ``z``: altitude m
    (relative to home in frame 6, AMSL in frames 0/5); ``param2`` of
    NAV_WAYPOINT: acceptance radius m.
    """

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = MAV_MISSION_TYPE_MISSION

    @property
    def lat(self) -> float:
        """Latitude, degrees."""
        return e7_to_deg(self.x)

    @property
    def lon(self) -> float:
        """Longitude, degrees."""
        return e7_to_deg(self.y)


def check_origin(origin):
    try:
        lat0, lon0, alt0 = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise ValueError(f"origin must be (lat deg, lon deg, alt m AMSL), got {origin!r}") from None
    if not (-90 <= lat0 <= 90 and -180 <= lon0 <= 180 and math.isfinite(alt0)):
        raise ValueError(f"origin out of range: {origin!r}")
    return lat0, lon0, alt0


def mission_items(points_enu, origin, altitude: float,
                  acceptance_radius: float = DEFAULT_ACCEPTANCE_RADIUS,
                  home=None, takeoff_altitude: float | None = None) -> list[MissionItemInt]:
    """MISSION_ITEM_INT items flying through ``points_enu`` in order.

    Parameters
    ----------
    points_enu : (M, 2)
        Waypoints, ENU metres about ``origin`` (pass ``sampled.points[1:]``
        to leave out the vehicle's own position).
    origin : (lat, lon, alt)
        Map origin, degrees and metres AMSL.
    altitude : float
        Flight altitude, metres relative to home (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT).
    acceptance_radius : float
        NAV_WAYPOINT param2, metres.
    home : None or (lat, lon, alt)
        ArduPilot: item 0 of a mission is home. Given a home (degrees,
        metres AMSL), item 0 is a NAV_WAYPOINT at home in MAV_FRAME_GLOBAL
        and the route starts at seq 1. None (PX4) starts the route at seq 0.
    takeoff_altitude : float or None
        If given, a NAV_TAKEOFF to that relative altitude (m) precedes the
        waypoints (ArduPlane needs one to leave the ground).

    Items are numbered 0..n-1 with exactly one ``current`` = 1 (the first),
    as MAVSDK's MissionRaw requires.
    """
    check_origin(origin)
    pts = np.asarray(points_enu, float).reshape(-1, 2)
    if not np.all(np.isfinite(pts)):
        raise ValueError("mission points must be finite ENU metres")
    alt = float(altitude)
    acc = float(acceptance_radius)
    if not (math.isfinite(alt) and math.isfinite(acc) and acc >= 0):
        raise ValueError(f"bad altitude {altitude!r} or acceptance_radius {acceptance_radius!r}")
    items: list[MissionItemInt] = []
    if home is not None:
        hlat, hlon, halt = check_origin(home)
        items.append(MissionItemInt(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                                    deg_to_e7(hlat), deg_to_e7(hlon), float(halt)))
    ll = enu_to_latlon(pts, check_origin(origin)) if len(pts) else np.zeros((0, 2))
    lat, lon = ll[:, 0], ll[:, 1]
    if takeoff_altitude is not None:
        x0 = deg_to_e7(lat[0]) if len(pts) else 0
        y0 = deg_to_e7(lon[0]) if len(pts) else 0
        items.append(MissionItemInt(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_TAKEOFF, 0, 1,
                                    0.0, 0.0, 0.0, 0.0, x0, y0, float(takeoff_altitude)))
    for la, lo in zip(lat, lon):
        items.append(MissionItemInt(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT, 0, 1,
                                    0.0, acc, 0.0, 0.0, deg_to_e7(la), deg_to_e7(lo), alt))
    if items:
        items[0].current = 1
    return items


def do_jump(seq: int, target_seq: int, repeats: int) -> MissionItemInt:
    """MAV_CMD_DO_JUMP item ``seq``: jump to item ``target_seq``, ``repeats`` times (-1: forever)."""
    return MissionItemInt(int(seq), MAV_FRAME_MISSION, MAV_CMD_DO_JUMP, 0, 1, float(target_seq), float(repeats),
                          0.0, 0.0, 0, 0, 0.0)


def loiter_unlim(seq: int, lat: float, lon: float, altitude: float, radius: float,
                 clockwise: bool) -> MissionItemInt:
    """MAV_CMD_NAV_LOITER_UNLIM item ``seq`` about (lat, lon) degrees at ``altitude``
    m relative to home; ``radius`` m; param3's sign is the sense (ArduPilot and
    PX4: positive clockwise)."""
    return MissionItemInt(int(seq), MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_LOITER_UNLIM, 0, 1, 0.0, 0.0,
                          loiter_param3(radius, clockwise), 0.0, deg_to_e7(lat), deg_to_e7(lon), float(altitude))


def items_as_dicts(items) -> list[dict]:
    """Items as JSON-able dicts with ``lat``/``lon`` degrees (for the zenoh mission key)."""
    out = []
    for it in items:
        d = asdict(it)
        d["lat"] = e7_to_deg(it.x)
        d["lon"] = e7_to_deg(it.y)
        d["alt"] = it.z
        out.append(d)
    return out
