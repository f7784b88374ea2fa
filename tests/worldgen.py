"""Seeded world generator (issue 10): world files (docs/architecture.md, World files) the project's tests have not been tuned on.

``generate(seed)`` returns the world as a dict (the TOML document), ``write(seed,
path)`` writes it. One seed always gives the same world (numpy ``default_rng``).

What a world holds:

- 1-5 obstacles, 20-150 m across, drawn from circle, ellipse, superellipse,
  rounded triangle, rounded rectangle, kidney bean, peanut, lobed blob and
  dented blob. The last six are ``polygon`` obstacles (dense rings, ~0.5 m
  spacing), so the files use nothing beyond the fixed schema.
- gaps between obstacles from 1.5 turn radii upwards; about a third of the
  gaps are tight (1.5-2.5 turn radii), so clusters a lap cannot go round one
  at a time do occur.
- a route of 2-4 waypoints whose legs pass beside the obstacles, within
  reach of the laser; in about a quarter of the worlds one waypoint lies
  inside an obstacle.
- wind 0-7 m/s, GPS noise 0.5-2.5 m, laser range 90-150 m, minimum turn
  radius 30-60 m (from airspeed and max bank: r = v^2 / (g tan bank)).

The vehicle starts well outside every obstacle (at least the margin plus
three turn radii), pointing at its first waypoint. The first and last legs
are stretched where needed so that the time goal (3x the route's Dubins time)
leaves room for a lap round every obstacle, in the world's wind.

    python tests/worldgen.py OUTDIR [--n 40] [--first 0]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["SHAPES", "generate", "write", "to_toml", "world_stats", "MARGIN_M"]

GRAVITY = 9.80665
#: the safety margin the demo flies with (``splinegon demo --margin`` default)
MARGIN_M = 20.0
SHAPES = ("circle", "ellipse", "superellipse", "rounded_triangle", "rounded_rectangle",
          "kidney", "peanut", "lobed_blob", "dented_blob")
#: ring spacing of the polygon obstacles, m (chords deviate < 2 mm from the curve)
RING_SPACING_M = 0.5
#: a gap is "tight" with this probability: 1.5-2.5 turn radii
TIGHT_GAP_P = 0.35
#: the demo's orbit standoff (``splinegon demo --standoff`` default), m: for the route's length
STANDOFF_M = 50.0
#: a world has a waypoint inside an obstacle with this probability
WAYPOINT_INSIDE_P = 0.25
ORIGIN = {"lat": 51.6044, "lon": -1.6375, "alt": 100.0}


# ---------------------------------------------------------------- shapes
def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _resample(ring: np.ndarray, spacing: float = RING_SPACING_M) -> np.ndarray:
    """A closed ring resampled uniformly in arc length (first point not repeated)."""
    closed = np.vstack([ring, ring[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    n = max(256, int(math.ceil(s[-1] / spacing)))
    si = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])])


def _polar(fn, n: int = 4096) -> np.ndarray:
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = fn(th)
    return np.column_stack([r * np.cos(th), r * np.sin(th)])


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def _diameter(ring: np.ndarray) -> float:
    """Largest distance between two ring points (on the convex hull), m."""
    from shapely.geometry import MultiPoint

    hull = np.asarray(MultiPoint(ring).convex_hull.exterior.coords)
    # a smooth hull has thousands of points; 512 of them miss the diameter by < 0.1 %
    hull = hull[:: max(1, len(hull) // 512)]
    d = hull[:, None, :] - hull[None, :, :]
    return float(np.sqrt((d**2).sum(-1)).max())


def _rounded(rng, corners: np.ndarray) -> np.ndarray:
    from shapely.geometry import Polygon

    poly = Polygon(corners)
    # a fillet below the inradius (~2 area / perimeter) leaves the shape whole
    fillet = rng.uniform(0.25, 0.7) * 2 * poly.area / poly.length
    rounded = poly.buffer(-fillet, join_style="mitre").buffer(fillet, 64)
    return np.asarray(rounded.exterior.coords)[:-1]


def _ring_for(kind: str, rng) -> np.ndarray:
    """An unscaled ring (about the origin) of one shape kind."""
    if kind == "rounded_triangle":
        a = np.sort(rng.uniform(0, 2 * np.pi, 3) if rng.random() < 0.3
                    else np.array([0.0, 2.1, 4.2]) + rng.normal(0, 0.15, 3))
        r = rng.uniform(0.8, 1.0, 3)
        return _rounded(rng, np.column_stack([r * np.cos(a), r * np.sin(a)]))
    if kind == "rounded_rectangle":
        w, h = 1.0, rng.uniform(0.35, 1.0)
        return _rounded(rng, np.array([[-w, -h], [w, -h], [w, h], [-w, h]]))
    if kind == "kidney":
        dent, width = rng.uniform(0.25, 0.45), rng.uniform(0.5, 0.8)
        # an elongated bean: the hollow faces +y
        ring = _polar(lambda t: 1.0 - dent * np.exp(-((_wrap(t - np.pi / 2) / width) ** 2)))
        return ring * np.array([rng.uniform(1.1, 1.5), 1.0])
    if kind == "peanut":
        from shapely.geometry import Point
        from shapely.ops import unary_union

        sep = rng.uniform(1.0, 1.6)
        fil = rng.uniform(0.3, 0.6)
        poly = unary_union([Point(sep / 2, 0).buffer(1.0, 256), Point(-sep / 2, 0).buffer(1.0, 256)])
        poly = poly.buffer(fil, 256).buffer(-fil, 256)
        return np.asarray(poly.exterior.coords)[:-1]
    if kind == "lobed_blob":
        k = int(rng.integers(3, 6))
        amp = rng.uniform(0.12, 0.22)
        ph, ph2, a2 = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.06)
        return _polar(lambda t: 1.0 + amp * np.cos(k * t + ph) + a2 * np.cos(2 * t + ph2))
    if kind == "dented_blob":
        nd = int(rng.integers(1, 3))
        cs = rng.uniform(0, 2 * np.pi, nd)
        ds = rng.uniform(0.15, 0.3, nd)
        ws = rng.uniform(0.25, 0.5, nd)
        a2, ph2 = rng.uniform(0.0, 0.12), rng.uniform(0, 2 * np.pi)

        def r(t):
            out = 1.0 + a2 * np.cos(2 * t + ph2)
            for c, d, w in zip(cs, ds, ws):
                out = out - d * np.exp(-((_wrap(t - c) / w) ** 2))
            return out

        return _polar(r)
    raise ValueError(f"unknown shape kind {kind!r}")


def _obstacle(kind: str, across: float, center, rng) -> tuple[dict, np.ndarray]:
    """(TOML table, dense true ring) of one obstacle ``across`` m at its largest."""
    c = np.asarray(center, float)
    rot = float(rng.uniform(0.0, 360.0))
    if kind == "circle":
        r = across / 2
        th = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
        return ({"shape": "circle", "center": _xy(c), "radius": _r(r)},
                c + r * np.column_stack([np.cos(th), np.sin(th)]))
    if kind in ("ellipse", "superellipse"):
        a = across / 2
        b = a * rng.uniform(0.4, 0.85)
        n = float(rng.uniform(3.0, 6.0)) if kind == "superellipse" else 2.0
        th = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
        ct, st = np.cos(th), np.sin(th)
        x = a * np.sign(ct) * np.abs(ct) ** (2.0 / n)
        y = b * np.sign(st) * np.abs(st) ** (2.0 / n)
        ring = c + np.column_stack([x, y]) @ _rot(math.radians(rot)).T
        # a superellipse's corners reach beyond a: scale to the drawn size
        scale = across / _diameter(ring - c)
        a, b = a * scale, b * scale
        ring = c + (ring - c) * scale
        tbl = {"shape": kind, "center": _xy(c), "semi_axes": [_r(a), _r(b)], "rotation_deg": _r(rot)}
        if kind == "superellipse":
            tbl["exponent"] = _r(n)
        return tbl, ring
    ring = _ring_for(kind, rng)
    ring = ring - ring.mean(axis=0)
    ring = ring * (across / _diameter(ring))
    ring = c + _resample(ring @ _rot(math.radians(rot)).T)
    return {"shape": "polygon", "name": kind, "points": [_xy(p) for p in ring]}, ring


def _xy(p) -> list:
    return [round(float(p[0]), 3), round(float(p[1]), 3)]


def _r(v: float) -> float:
    return round(float(v), 3)


# ---------------------------------------------------------------- layout
def _place(rng, kinds, sizes, turn_r):
    """Centres and rings, each obstacle at a drawn gap from one already placed."""
    import shapely.affinity
    from shapely.geometry import Polygon

    min_gap = 1.5 * turn_r
    placed = []      # (tbl, ring, polygon)
    for kind, across in zip(kinds, sizes):
        for _attempt in range(200):
            if not placed:
                tbl, ring = _obstacle(kind, across, (0.0, 0.0), rng)
                placed.append((tbl, ring, Polygon(ring).simplify(0.2)))
                break
            tight = rng.random() < TIGHT_GAP_P
            gap = rng.uniform(1.5, 2.5) * turn_r if tight else rng.uniform(2.5, 5.0) * turn_r
            anchor = placed[int(rng.integers(len(placed)))]
            ac = np.asarray(anchor[2].centroid.coords[0])
            u = rng.uniform(0, 2 * np.pi)
            d = np.array([math.cos(u), math.sin(u)])
            # draw the shape once at the anchor's centre, then slide it out along d
            tbl0, ring0 = _obstacle(kind, across, (0.0, 0.0), rng)
            # the slide-out search on simplified outlines (0.3 m): 40 distance tests
            coarse0 = Polygon(ring0).simplify(0.3)
            coarse_anchor = anchor[2]
            lo, hi = 0.0, 2000.0
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if shapely.affinity.translate(coarse0, *(ac + d * mid)).distance(coarse_anchor) < gap:
                    lo = mid
                else:
                    hi = mid
            shift = ac + d * hi
            # outlines simplified by 0.2 m: the layout's tests need no more, and run 10x faster
            poly = shapely.affinity.translate(Polygon(ring0).simplify(0.2), *shift)
            if all(poly.distance(p[2]) >= min_gap for p in placed):
                tbl, ring = _shifted(tbl0, ring0, shift)
                placed.append((tbl, ring, poly))
                break
    return placed


def _shifted(tbl: dict, ring: np.ndarray, shift: np.ndarray):
    tbl = dict(tbl)
    if "points" in tbl:
        tbl["points"] = [_xy(p) for p in ring + shift]
    else:
        tbl["center"] = _xy(np.asarray(tbl["center"]) + shift)
    return tbl, ring + shift


def _lengthen(start, wps, placed, turn_r, airspeed, wind):
    """Start and waypoints with the first leg and the last leg stretched so the time goal can be met.

    The goal (issue 10) is a flight within 3x the route's Dubins time at
    airspeed; the flight also laps every obstacle. A lap is estimated as the
    obstacle's outline at the demo's 50 m standoff plus a full turn to enter
    and leave it, slowed by the wind (a round trip at wind w takes
    1/(1 - (w/v)^2) as long). The route is stretched until 3x its length
    leaves 30 % over that estimate.
    """
    fw = 1.0 / (1.0 - (wind / airspeed) ** 2)
    extra = sum(p[2].buffer(STANDOFF_M).exterior.length + 2 * math.pi * 1.3 * turn_r for p in placed)
    length = float(np.sum(np.hypot(*np.diff(np.vstack([start, wps]), axis=0).T)))
    need = 1.3 * fw * extra / (3.0 - 1.3 * fw)
    if length >= need:
        return start, wps
    d = 0.5 * (need - length)
    a = wps[0] - start
    start = start - a / np.hypot(*a) * d
    b = wps[-1] - (wps[-2] if len(wps) > 1 else start)
    wps = wps.copy()
    wps[-1] = wps[-1] + b / np.hypot(*b) * d
    return start, wps


def _route(rng, placed, turn_r, laser, airspeed, wind):
    """Start and 2-4 waypoints whose legs pass beside the obstacles, or None if this draw fails."""
    from shapely.geometry import LineString, Point

    polys = [p[2] for p in placed]
    cents = np.array([p.centroid.coords[0] for p in polys])
    u_ang = rng.uniform(0, 2 * np.pi)
    u = np.array([math.cos(u_ang), math.sin(u_ang)])
    n = np.array([-u[1], u[0]])
    order = np.argsort(cents @ u)
    # more obstacles, more waypoints: the legs must pass near each of them
    n_wp = int(rng.integers(max(2, min(4, len(placed))), 5))
    picks = order[np.round(np.linspace(0, len(order) - 1, n_wp - 1)).astype(int)]
    wps = []
    for k in picks:
        ring = placed[k][1]
        side = n if rng.random() < 0.5 else -n
        ext = float(np.max((ring - cents[k]) @ side))
        off = rng.uniform(MARGIN_M + 15.0, max(MARGIN_M + 20.0, 0.55 * laser))
        wps.append(cents[k] + side * (ext + off) + u * rng.uniform(-30.0, 30.0))
    far = float(np.max([np.max(p[1] @ u) for p in placed]))
    end_lat = float(cents[order[-1]] @ n) + rng.uniform(-0.4, 0.4) * laser
    wps.append(u * (far + MARGIN_M + rng.uniform(2.0, 3.5) * turn_r) + n * end_lat)
    near = float(np.min([np.min(p[1] @ u) for p in placed]))
    start = u * (near - MARGIN_M - rng.uniform(3.0, 5.0) * turn_r) \
        + n * (float(cents[order[0]] @ n) + rng.uniform(-0.5, 0.5) * laser)
    wps = np.array(wps)
    start, wps = _lengthen(start, wps, placed, turn_r, airspeed, wind)

    def fits(wps, inside):
        line = LineString(np.vstack([start, wps]))
        # every obstacle passes within the laser's reach of the nominal route
        if not all(line.distance(p) <= 0.8 * laser for p in polys):
            return False
        # a waypoint not meant to be inside keeps the margin and a turn radius from every obstacle
        return all(min(p.distance(Point(*w)) for p in polys) >= MARGIN_M + turn_r
                   for i, w in enumerate(wps) if i != inside)

    if min(p.distance(Point(*start)) for p in polys) < MARGIN_M + 3.0 * turn_r or not fits(wps, None):
        return None
    inside = None
    if rng.random() < WAYPOINT_INSIDE_P:
        # one of the beside-waypoints moves into its obstacle
        i = int(rng.integers(len(wps) - 1))
        k = picks[i]
        pt = polys[k].centroid
        if rng.random() < 0.5 or not polys[k].contains(pt):
            pt = polys[k].representative_point()
        moved = wps.copy()
        moved[i] = pt.coords[0]
        if fits(moved, i):
            wps, inside = moved, i
    return start, wps, inside


def generate(seed: int) -> dict:
    """The world of ``seed`` as a TOML document (dict), the fixed schema only."""
    rng = np.random.default_rng([10, int(seed)])
    for _attempt in range(200):
        turn_r = float(rng.uniform(30.0, 59.0))
        airspeed = float(rng.uniform(15.0, 24.0))
        bank = math.degrees(math.atan(airspeed**2 / (GRAVITY * turn_r)))
        if not 20.0 <= bank <= 55.0:
            continue
        laser = float(rng.uniform(90.0, 150.0))
        n_obs = int(rng.integers(1, 6))
        wind = float(rng.uniform(0.0, 7.0))
        kinds = [SHAPES[int(rng.integers(len(SHAPES)))] for _ in range(n_obs)]
        sizes = rng.uniform(20.0, 150.0, n_obs)
        placed = _place(rng, kinds, sizes, turn_r)
        if len(placed) < n_obs:
            continue
        for _try in range(40):
            route = _route(rng, placed, turn_r, laser, airspeed, wind)
            if route is not None:
                break
        if route is None:
            continue
        start, wps, inside = route
        first = wps[0] - start
        heading = (math.degrees(math.atan2(first[0], first[1])) + 360.0) % 360.0
        return {
            "name": f"gen{int(seed):03d}",
            "seed": int(seed) + 1,
            "origin": dict(ORIGIN),
            "vehicle": {"start": _xy(start), "heading_deg": _r(heading), "airspeed": _r(airspeed),
                        "altitude": 100.0, "max_bank_deg": _r(bank)},
            "wind": {"speed": _r(wind), "from_deg": _r(rng.uniform(0.0, 360.0))},
            "sensors": {"imu": {"rate_hz": 100}, "gps": {"rate_hz": 5, "noise": _r(rng.uniform(0.5, 2.5))},
                        "laser": {"rate_hz": 10, "sectors": 72, "increment_deg": 5.0,
                                  "max_range": _r(laser), "noise": 0.1}},
            "mission": {"waypoints": [_xy(w) for w in wps]},
            "obstacle": [p[0] for p in placed],
            # not part of the schema: kept out of the file by to_toml, read by world_stats
            "_meta": {"kinds": kinds, "turn_radius_m": turn_r, "waypoint_inside": inside},
        }
    raise RuntimeError(f"worldgen: no valid world for seed {seed} in 200 draws")


# ---------------------------------------------------------------- TOML
def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        if v and isinstance(v[0], list) and len(v) > 4:
            return "[\n" + ",\n".join("  " + _val(x) for x in v) + ",\n]"
        return "[" + ", ".join(_val(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _section(lines, name, tbl):
    subs = {k: v for k, v in tbl.items() if isinstance(v, dict)}
    plain = {k: v for k, v in tbl.items() if not isinstance(v, dict)}
    if plain:
        lines.append(f"[{name}]")
        lines += [f"{k} = {_val(v)}" for k, v in plain.items()]
        lines.append("")
    for k, v in subs.items():
        _section(lines, f"{name}.{k}", v)


def to_toml(doc: dict) -> str:
    """The world document as TOML text (keys starting with ``_`` left out)."""
    meta = doc.get("_meta", {})
    lines = [f"# generated by tests/worldgen.py: {doc['name']}, shapes "
             f"{', '.join(meta.get('kinds', []))}, turn radius {meta.get('turn_radius_m', 0):.1f} m"
             + (f", waypoint {meta['waypoint_inside']} inside an obstacle"
                if meta.get("waypoint_inside") is not None else ""),
             f"name = {_val(doc['name'])}", f"seed = {_val(doc['seed'])}", ""]
    for key in ("origin", "vehicle", "wind", "sensors", "mission"):
        _section(lines, key, doc[key])
    for ob in doc["obstacle"]:
        lines.append("[[obstacle]]")
        lines += [f"{k} = {_val(v)}" for k, v in ob.items()]
        lines.append("")
    return "\n".join(lines)


def write(seed: int, path) -> Path:
    """Write the world of ``seed`` to ``path`` (atomically) and return the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(to_toml(generate(seed)))
    tmp.replace(p)
    return p


def world_stats(doc: dict) -> dict:
    """Facts of a generated world for reports: kinds, sizes, gaps, turn radius."""
    from shapely.geometry import Polygon

    from sitl_stub.world import parse_world

    w = parse_world({k: v for k, v in doc.items() if not k.startswith("_")}, source=doc["name"])
    polys = [Polygon(s.boundary) for s in w.shapes]
    gaps = [polys[i].distance(polys[j]) for i in range(len(polys)) for j in range(i)]
    return {"kinds": doc["_meta"]["kinds"], "across_m": [_diameter(s.boundary) for s in w.shapes],
            "min_gap_m": min(gaps) if gaps else None, "turn_radius_m": w.vehicle.min_turn_radius,
            "waypoint_inside": doc["_meta"]["waypoint_inside"], "laser_m": w.sensors.laser.max_range}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="write seeded splinegon world files")
    ap.add_argument("out", help="folder for gen<seed>.toml")
    ap.add_argument("--n", type=int, default=40, help="how many worlds")
    ap.add_argument("--first", type=int, default=0, help="first seed")
    a = ap.parse_args(argv)
    for s in range(a.first, a.first + a.n):
        print(write(s, Path(a.out) / f"gen{s:03d}.toml"))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
