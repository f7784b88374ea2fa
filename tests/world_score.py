"""Score one ``splinegon demo`` flight against its world's truth: the figures of issue 10.

The true shapes are read here, on the tests' side, from the world file (through
the stub's own parser); the service never sees them.

Per world (``score_world(world_path, out_dir)``):

- ``min_clearance_m``: the true track's (truth.csv) least signed distance to any
  true obstacle boundary (negative: inside); ``keeps_margin`` and
  ``above_half_margin`` against the margin the flight was flown with.
- for every true obstacle the true track came within laser range of: mapped (a
  map obstacle matches it), closed, mean boundary error <= 1.0 m, ``bound_m``
  covering >= 99 % of its true boundary.
- ``spurious``: map obstacles that match no true obstacle; ``duplicates``: map
  obstacles beyond the first that match the same true obstacle.
- reachable waypoints (outside every true obstacle by at least the margin) and
  whether the true track passed within the demo's reach radius of each.
- whether the flight ended (route complete, or home after a reported give-up)
  within 3x the time the route's Dubins length takes at airspeed.
- exceptions: lines of the demo's log with ``Traceback``, ``Exception`` or the
  word ``error``, and the service's own error list in summary.json.

``totals(results)`` sums a list of them into the issue's table.

    python tests/world_score.py WORLD.toml OUT_DIR [--log FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

__all__ = ["score_world", "totals", "GOALS", "route_budget_s", "world_failures", "LOG_NAME", "run_demo",
           "sim_cap_s", "jsonable"]

#: a true obstacle's figures are judged when the true track came this close, in laser ranges
IN_RANGE_FACTOR = 1.0
MEAN_ERROR_GOAL_M = 1.0
COVERAGE_GOAL = 0.99
CLOSED_GOAL = 0.95
TIME_FACTOR = 3.0
#: a map obstacle matches a true one whose outline lies within max(its bound_m, this) of it, m
MATCH_M = 10.0
#: spacing of the sampled boundaries for the error figures, m (as the demo's summary)
SAMPLE_M = 0.5
#: a flight that gave up is home when the true track comes this close to the start, m
HOME_M = 100.0
#: the demo's log in its output folder (written by bench/bench_worlds.py and the tests)
LOG_NAME = "demo.log"
#: the service's mission trace (service.app.TRACE_ENV) in a flight's output
TRACE_NAME = "missions.jsonl"
GIVE_UP = re.compile(r"give.?up|return.?home|returning.?home|rtl|go.?home", re.I)
EXCEPTION = re.compile(r"Traceback|Exception|\berror\b", re.I)
PY_ERROR = re.compile(r"Traceback|Exception|[A-Z][A-Za-z]*Error\b")
GOALS = {
    "keeps_margin": "100 % of worlds keep the margin (never under half)",
    "mapped": "100 % of obstacles in laser range mapped",
    "closed": ">= 95 % closed",
    "mean_error": "100 % mean boundary error <= 1.0 m",
    "coverage": "100 % bound_m covers >= 99 % of the true boundary",
    "spurious": "0 spurious or duplicate obstacles",
    "waypoints": "100 % of reachable waypoints reached",
    "ends_in_time": "100 % of flights end within 3x the route's Dubins time",
    "exceptions": "0 exceptions in any log",
}


def _world(path):
    from sitl_stub.world import load_world

    return load_world(path)


def _margin_default() -> float:
    import dataclasses

    from service.app import ServiceConfig

    return next(f.default for f in dataclasses.fields(ServiceConfig) if f.name == "margin")


def _to_world_enu(xy, from_origin, world_origin) -> np.ndarray:
    import pymap3d

    xy = np.asarray(xy, float).reshape(-1, 2)
    if not len(xy):
        return xy
    lat, lon, h = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)), *from_origin)
    e, n, _ = pymap3d.geodetic2enu(lat, lon, h, *world_origin)
    return np.column_stack([e, n])


def _read_truth(path) -> np.ndarray:
    """(M, 3) t, x, y of truth.csv (ENU m about the world origin)."""
    rows = []
    with open(path) as f:
        next(f, None)
        for line in f:
            p = line.split(",")
            if len(p) >= 3:
                rows.append((float(p[0]), float(p[1]), float(p[2])))
    return np.asarray(rows, float).reshape(-1, 3)


def route_budget_s(world, factor: float = TIME_FACTOR) -> tuple[float, float]:
    """(Dubins length m of start -> every waypoint, ``factor`` x its time at airspeed s).

    ``world``: a loaded World or a world file's path. The radius is the one
    the demo plans with (``TURN_RADIUS_FACTOR`` x the minimum).
    """
    from service.demo import TURN_RADIUS_FACTOR
    from service.planning import plan_route

    if isinstance(world, (str, Path)):
        world = _world(world)

    v = world.vehicle
    start = (v.start[0], v.start[1], v.heading)
    length = plan_route(start, np.asarray(world.route, float), TURN_RADIUS_FACTOR * v.min_turn_radius).length
    return float(length), factor * float(length) / v.airspeed


def _clearance(shape_poly, track, ts):
    """(signed least distance m of the track to the boundary, sim time of it)."""
    import shapely
    from shapely.geometry import LineString

    ring = shape_poly.exterior
    d = shapely.distance(ring, shapely.points(track))
    inside = shapely.contains_xy(shape_poly, track[:, 0], track[:, 1])
    d = np.where(inside, -d, d)
    k = int(np.argmin(d))
    best = float(d[k])
    if best > 0 and len(track) > 1:
        # between samples (10 Hz, ~2 m apart) the track may pass a little closer
        seg = LineString(track[max(0, k - 1):k + 2])
        best = min(best, float(seg.distance(ring))) if not seg.intersects(shape_poly) else 0.0
    return best, float(ts[k])


def _sample_ring(ring: np.ndarray, step: float = SAMPLE_M) -> np.ndarray:
    from shapely.geometry import LineString

    return np.asarray(LineString(np.vstack([ring, ring[:1]])).segmentize(step).coords)


def _match(true_polys, mapped):
    """Map obstacle index -> true obstacle index (or None: spurious)."""
    import shapely
    from shapely.geometry import Polygon

    out = {}
    for j, m in enumerate(mapped):
        if len(m["ring"]) < 3:
            out[j] = None
            continue
        mp = Polygon(m["ring"]).buffer(0)
        tol = max(MATCH_M, m["bound_m"] if isinstance(m["bound_m"], (int, float)) else 0.0)
        pts = shapely.points(_sample_ring(m["ring"], 2.0))
        best = None
        for i, tp in enumerate(true_polys):
            if mp.distance(tp) > tol:
                continue
            med = float(np.median(shapely.distance(tp.exterior, pts)))
            if best is None or med < best[0]:
                best = (med, i)
        out[j] = None if best is None else best[1]
    return out


def _log_exceptions(out: Path, log_path=None, summary=None) -> list[str]:
    lines = []
    paths = [Path(log_path)] if log_path else []
    paths += [p for p in (out / LOG_NAME,) if p.exists() and p not in paths]
    paths += sorted((out / "state").glob("*.log")) if (out / "state").is_dir() else []
    for p in paths:
        try:
            text = p.read_text(errors="replace")
        except OSError:
            continue
        lines += [f"{p.name}: {ln.strip()}" for ln in text.splitlines() if EXCEPTION.search(ln)]
    if summary is not None:
        # the service's error list: an exception it caught (a Python error type named) counts here;
        # the rest (e.g. a mission upload TIMEOUT) is in service_errors
        lines += [f"summary.service.errors: {e}" for e in (summary.get("service", {}).get("errors") or [])
                  if PY_ERROR.search(str(e))]
    return lines


def score_world(world_path, out_dir, log_path=None, margin: float | None = None) -> dict:
    """The issue-10 figures of one demo flight (see the module's docstring)."""
    import shapely
    from shapely.geometry import LineString, Point, Polygon

    from service.demo import WAYPOINT_REACHED_M

    world = _world(world_path)
    out = Path(out_dir)
    res = {"world": world.name, "world_path": str(world_path), "out": str(out), "problems": []}
    summary = None
    if (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
    else:
        res["problems"].append("no summary.json (the demo did not finish)")
    if margin is None:
        margin = float(summary["margin_m"]) if summary and "margin_m" in summary else _margin_default()
    res["margin_m"] = margin
    laser = world.sensors.laser.max_range
    truth = _read_truth(out / "truth.csv") if (out / "truth.csv").exists() else np.zeros((0, 3))
    ts, track = truth[:, 0], truth[:, 1:3]
    res["sim_time_s"] = float(ts[-1]) if len(ts) else 0.0
    true_polys = [Polygon(s.boundary) for s in world.shapes]
    events = summary.get("events", []) if summary else []

    # -- clearance
    clear = []
    for i, tp in enumerate(true_polys):
        if len(track):
            c, t = _clearance(tp, track, ts)
        else:
            c, t = math.inf, None
        clear.append({"obstacle": i, "clearance_m": c, "t": t})
    worst = min(clear, key=lambda c: c["clearance_m"]) if clear else {"clearance_m": math.inf, "t": None}
    res["min_clearance_m"] = worst["clearance_m"]
    res["min_clearance_obstacle"] = worst.get("obstacle")
    res["min_clearance_t"] = worst["t"]
    res["min_clearance_after_event"] = _last_event(events, worst["t"])
    res["mission_started_t"] = next((e.get("t") for e in events if e.get("kind") == "mission_started"), None)
    res["keeps_margin"] = bool(len(track)) and worst["clearance_m"] >= margin
    res["above_half_margin"] = bool(len(track)) and worst["clearance_m"] >= margin / 2

    # -- the map
    mapped = []
    if (out / "map.json").exists():
        doc = json.loads((out / "map.json").read_text())
        origin = (doc["origin"]["lat"], doc["origin"]["lon"], doc["origin"]["alt"])
        for ob in doc.get("obstacles", []):
            mapped.append({"id": ob.get("id"), "closed": bool(ob.get("closed")), "bound_m": ob.get("bound_m"),
                           "ring": _to_world_enu(ob.get("polyline", []), origin, world.origin)})
    else:
        res["problems"].append("no map.json")
    # home is the map's origin (where the service's navigation started), else the start
    res["home_xy"] = np.asarray(world.vehicle.start, float)
    if (out / "map.json").exists():
        res["home_xy"] = _to_world_enu([[0.0, 0.0]], origin, world.origin)[0]
    match = _match(true_polys, mapped)
    res["map_to_true"] = {str(mapped[j]["id"]): i for j, i in match.items()}
    res["spurious"] = [mapped[j]["id"] for j, i in match.items() if i is None]
    per = []
    dup = 0
    for i, (shape, tp) in enumerate(zip(world.shapes, true_polys)):
        spec = world.shape_specs[i]
        kind = spec.get("name", spec.get("shape"))
        near = float(LineString(track).distance(tp)) if len(track) > 1 else math.inf
        rec = {"obstacle": i, "kind": kind, "closest_m": near, "in_range": near <= IN_RANGE_FACTOR * laser,
               "clearance_m": clear[i]["clearance_m"], "mapped": False, "closed": False,
               "mean_error_m": None, "coverage": None, "bound_m": None, "map_ids": []}
        js = [j for j, k in match.items() if k == i]
        if js:
            dup += len(js) - 1
            # the primary match: the one that overlaps the true shape most
            areas = [Polygon(mapped[j]["ring"]).buffer(0).intersection(tp).area for j in js]
            j = js[int(np.argmax(areas))]
            m = mapped[j]
            ring = m["ring"]
            err = shape.distance(_sample_ring(ring))
            tdense = _sample_ring(np.asarray(tp.exterior.coords)[:-1])
            d_t = shapely.distance(shapely.points(tdense), LineString(np.vstack([ring, ring[:1]])))
            b = m["bound_m"]
            rec.update(mapped=True, closed=m["closed"], map_ids=[mapped[k]["id"] for k in js],
                       mean_error_m=float(np.mean(err)), hausdorff_m=float(max(err.max(), d_t.max())),
                       bound_m=b, coverage=float(np.mean(d_t <= b)) if isinstance(b, (int, float)) else 0.0)
        per.append(rec)
    res["obstacles"] = per
    res["duplicates"] = dup

    # -- waypoints
    wps = []
    for k, wp in enumerate(np.asarray(world.route, float)):
        p = Point(*wp)
        inside = any(tp.contains(p) for tp in true_polys)
        gap = min((tp.exterior.distance(p) for tp in true_polys), default=math.inf)
        reachable = not inside and gap >= margin
        d = float(np.min(np.hypot(*(track - wp).T))) if len(track) else math.inf
        wps.append({"index": k, "xy": wp.tolist(), "reachable": reachable, "inside": inside,
                    "boundary_gap_m": gap, "closest_m": d, "reached": d <= WAYPOINT_REACHED_M})
    res["waypoints"] = wps
    res["service_waypoint_events"] = [e for e in events if "waypoint" in str(e.get("kind", ""))]

    # -- flight end
    length, budget = route_budget_s(world)
    t0 = next((e.get("t") for e in events if e.get("kind") == "mission_started"), None)
    t0 = float(t0) if isinstance(t0, (int, float)) else 0.0
    end, how = None, None
    done = next((e for e in events if e.get("kind") == "route_complete"), None)
    if done is not None and isinstance(done.get("t"), (int, float)):
        end, how = float(done["t"]), "route_complete"
    else:
        gave = next((e for e in events if GIVE_UP.search(str(e.get("kind", "")))), None)
        if gave is not None and isinstance(gave.get("t"), (int, float)) and len(track):
            home = np.hypot(*(track - res["home_xy"]).T) <= HOME_M
            after = np.nonzero(home & (ts >= float(gave["t"])))[0]
            if len(after):
                end, how = float(ts[after[0]]), f"home after {gave['kind']}"
    # room left, at first sight of an obstacle dead ahead, after a downwind turn at the planning radius
    from service.demo import TURN_RADIUS_FACTOR

    v = world.vehicle
    wind = math.hypot(*world.wind)
    res["head_on_room_m"] = laser - margin - TURN_RADIUS_FACTOR * v.min_turn_radius * ((v.airspeed + wind) / v.airspeed) ** 2
    res["route_length_m"] = length
    res["time_budget_s"] = budget
    res["flight_end"] = how
    res["flight_time_s"] = None if end is None else end - t0
    res["ends_in_time"] = end is not None and end - t0 <= budget
    res["route_complete_flag"] = summary.get("route_complete") if summary else None

    # how far behind the service ran (wall ms from scan to map, the speedup the stub kept)
    lat = (summary or {}).get("scan_to_map_latency_ms") or {}
    res["latency_p50_ms"], res["latency_p99_ms"] = lat.get("p50"), lat.get("p99")
    res["speedup_achieved"] = (summary or {}).get("speedup_achieved")

    # -- exceptions
    res["exceptions"] = _log_exceptions(out, log_path, summary)
    res["service_errors"] = list((summary or {}).get("service", {}).get("errors") or [])
    res["events_count"] = _event_counts(events)
    # what guidance was doing at the closest approach: the last orbit's target, as a true obstacle
    orb = [e for e in events if e.get("kind") in ("orbit", "orbit_joint") and isinstance(e.get("t"), (int, float))
           and worst["t"] is not None and e["t"] <= worst["t"]]
    res["orbit_target_at_min_clearance"] = None
    if orb:
        oid = orb[-1].get("obstacle_id")
        res["orbit_target_at_min_clearance"] = {"map_id": oid, "t": orb[-1]["t"],
                                                "true_obstacle": res["map_to_true"].get(str(oid))}
    res["failures"] = world_failures(res)
    return res


def _last_event(events, t):
    if t is None:
        return None
    before = [e for e in events if isinstance(e.get("t"), (int, float)) and e["t"] <= t]
    if not before:
        return None
    e = before[-1]
    return {k: e[k] for k in ("t", "kind", "reason", "obstacle_id") if k in e}


def _event_counts(events) -> dict:
    out: dict = {}
    for e in events:
        k = str(e.get("kind"))
        out[k] = out.get(k, 0) + 1
    return out


def world_failures(r: dict) -> list[str]:
    """The goals this world misses, each as a short reason."""
    f = []
    if not r["keeps_margin"]:
        half = "" if r["above_half_margin"] else ", UNDER HALF"
        ctx = ""
        orb = r.get("orbit_target_at_min_clearance")
        if orb is not None:
            tgt = orb["true_obstacle"]
            ctx = (f", last orbit (t={orb['t']:.0f}) round " +
                   ("this obstacle" if tgt == r["min_clearance_obstacle"] else f"obstacle {tgt}"))
        ev = r.get("min_clearance_after_event")
        if ev:
            ctx += f", last event {ev.get('kind')}" + (f"/{ev['reason']}" if ev.get("reason") else "") \
                + f" at t={ev['t']:.0f}"
        f.append(f"clearance {r['min_clearance_m']:.1f} m < margin {r['margin_m']:.0f} m{half} "
                 + (f"(obstacle {r['min_clearance_obstacle']} at t={r['min_clearance_t']:.0f} s{ctx})"
                    if r["min_clearance_t"] is not None else "(no true track)"))
    for o in r["obstacles"]:
        if not o["in_range"]:
            continue
        tag = f"obstacle {o['obstacle']} ({o['kind']})"
        if not o["mapped"]:
            f.append(f"{tag} not mapped")
            continue
        if not o["closed"]:
            f.append(f"{tag} open")
        if o["mean_error_m"] > MEAN_ERROR_GOAL_M:
            f.append(f"{tag} mean error {o['mean_error_m']:.2f} m")
        if o["coverage"] < COVERAGE_GOAL:
            f.append(f"{tag} bound {o['bound_m']} m covers {o['coverage']:.0%}")
    if r["spurious"]:
        f.append(f"spurious map obstacles {r['spurious']}")
    if r["duplicates"]:
        f.append(f"{r['duplicates']} duplicate map obstacle(s)")
    for w in r["waypoints"]:
        if w["reachable"] and not w["reached"]:
            f.append(f"waypoint {w['index']} not reached (closest {w['closest_m']:.0f} m)")
    if not r["ends_in_time"]:
        ft = r["flight_time_s"]
        f.append(f"flight did not end in time ({'never' if ft is None else f'{ft:.0f} s'} "
                 f"> budget {r['time_budget_s']:.0f} s)")
    if r["exceptions"]:
        f.append(f"{len(r['exceptions'])} exception/error line(s): {r['exceptions'][0][:160]}")
    f += r["problems"]
    return f


def totals(results: list[dict]) -> dict:
    """The issue's table over many worlds: counts and fractions with their goals."""
    n = len(results)
    obs = [o for r in results for o in r["obstacles"] if o["in_range"]]
    no = len(obs)
    reach = [w for r in results for w in r["waypoints"] if w["reachable"]]

    def frac(k, d):
        return k / d if d else None

    t = {
        "worlds": n,
        "keeps_margin": sum(r["keeps_margin"] for r in results),
        "above_half_margin": sum(r["above_half_margin"] for r in results),
        "within_10m": sum(r["min_clearance_m"] < 10.0 for r in results),
        "obstacles_in_range": no,
        "mapped": sum(o["mapped"] for o in obs),
        "closed": sum(o["closed"] for o in obs),
        "mean_error_ok": sum(o["mapped"] and o["mean_error_m"] <= MEAN_ERROR_GOAL_M for o in obs),
        "coverage_ok": sum(o["mapped"] and o["coverage"] >= COVERAGE_GOAL for o in obs),
        "spurious": sum(len(r["spurious"]) for r in results),
        "duplicates": sum(r["duplicates"] for r in results),
        "reachable_waypoints": len(reach),
        "reached": sum(w["reached"] for w in reach),
        "ends_in_time": sum(r["ends_in_time"] for r in results),
        "exceptions": sum(len(r["exceptions"]) for r in results),
        "worlds_with_exceptions": sum(bool(r["exceptions"]) for r in results),
        "service_errors": sum(len(r.get("service_errors", [])) for r in results),
        "worlds_with_service_errors": sum(bool(r.get("service_errors")) for r in results),
        "worlds_all_pass": sum(not r["failures"] for r in results),
    }
    t["fractions"] = {
        "keeps_margin": frac(t["keeps_margin"], n), "mapped": frac(t["mapped"], no),
        "closed": frac(t["closed"], no), "mean_error": frac(t["mean_error_ok"], no),
        "coverage": frac(t["coverage_ok"], no), "waypoints": frac(t["reached"], len(reach)),
        "ends_in_time": frac(t["ends_in_time"], n)}
    t["goals_met"] = {
        "keeps_margin": t["keeps_margin"] == n and t["above_half_margin"] == n,
        "mapped": t["mapped"] == no, "closed": t["closed"] >= CLOSED_GOAL * no,
        "mean_error": t["mean_error_ok"] == no, "coverage": t["coverage_ok"] == no,
        "spurious": t["spurious"] + t["duplicates"] == 0, "waypoints": t["reached"] == len(reach),
        "ends_in_time": t["ends_in_time"] == n, "exceptions": t["exceptions"] == 0}
    return t


def sim_cap_s(world_path) -> float:
    """The sim-time cap for one flight: twice the time goal plus the start-up, 900-2400 s.

    The stub's clock starts with the demo; the service's start-up (wall
    time) took up to ~350 s of it at 20x on a loaded machine. Long enough to
    see whether a late flight still ends; short enough that a vehicle stuck
    in a hold cannot hold up a suite of 40 worlds.
    """
    _length, budget = route_budget_s(world_path)
    return float(min(2400.0, max(900.0, 2.0 * budget + 500.0)))


def run_demo(world_path, out_dir, speedup: float | None = None, max_sim_s: float | None = None,
             wall_timeout_s: float | None = None) -> dict:
    """Run ``splinegon demo --world W --out DIR`` in a child process, its output
    in DIR/demo.log and its uploaded missions in DIR/missions.jsonl.

    The router listens on a free loopback port. Returns {returncode, wall_s,
    timed_out, max_sim_s}; a flight that overruns ``wall_timeout_s`` is
    killed (then there is no summary.json, and the scorer says so).
    """
    import os
    import socket
    import subprocess
    import time

    from service.demo import DEFAULT_SPEEDUP

    root = Path(__file__).resolve().parents[1]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cap = sim_cap_s(world_path) if max_sim_s is None else float(max_sim_s)
    sp = DEFAULT_SPEEDUP if speedup is None else float(speedup)
    if wall_timeout_s is None:
        # a loaded machine may reach a third of the speedup; plus start-up and the outputs
        wall_timeout_s = 3.0 * cap / sp + 120.0
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        zport = so.getsockname()[1]
    cmd = [sys.executable, "-m", "service", "demo", "--world", str(world_path), "--out", str(out),
           "--no-live", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--max-sim-time", str(cap)]
    if speedup is not None:
        cmd += ["--speedup", str(sp)]
    from service.app import TRACE_ENV

    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # every mission the service uploaded, for reading a failed flight afterwards
    env[TRACE_ENV] = str(out / TRACE_NAME)
    (out / TRACE_NAME).unlink(missing_ok=True)
    t0 = time.monotonic()
    timed_out = False
    with open(out / LOG_NAME, "w") as log:
        # its own process group: a stuck demo is stopped with its stub and planner children
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=root, env=env,
                                start_new_session=True)
        try:
            rc = proc.wait(wall_timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            _stop_group(proc)
            rc = proc.wait()
    return {"returncode": rc, "wall_s": time.monotonic() - t0, "timed_out": timed_out, "max_sim_s": cap,
            "speedup": sp}


def _stop_group(proc) -> None:
    import os
    import signal
    import subprocess

    for sig, wait in ((signal.SIGINT, 20.0), (signal.SIGKILL, 10.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            break
        except subprocess.TimeoutExpired:
            continue
    try:
        os.killpg(proc.pid, signal.SIGKILL)   # what the demo left of its group
    except ProcessLookupError:
        pass


def jsonable(x):
    """``x`` with inf/nan as None and numpy scalars as Python ones (for json.dumps)."""
    return _jsonable(x)


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="score a splinegon demo flight against its world (issue 10)")
    ap.add_argument("world")
    ap.add_argument("out")
    ap.add_argument("--log", default=None, help="the demo's stdout/stderr (default OUT/demo.log)")
    a = ap.parse_args(argv)
    r = score_world(a.world, a.out, a.log)
    print(json.dumps(_jsonable(r), indent=2))
    return 0 if not r["failures"] else 1


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
