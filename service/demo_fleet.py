"""``splinegon demo`` for a fleet: one stub and one service per vehicle, one zenoh router.

A fleet world (``[[vehicle]]`` tables, sitl_stub.world) or ``--vehicles N``
(N copies of a one-vehicle world, ``sitl_stub.world.fleet_copies``) runs
here. This process holds the embedded router (``--zenoh-listen``) and a
subscriber of its own on ``splinegon/*/map`` (a fleet subscriber, in its own
session); each vehicle runs in a child process of its own, exactly as the
one-vehicle demo flies (service.demo.fly: its stub in a grandchild, its
service, its planner worker) and writes its outputs in ``OUT/<name>/``. No
vehicle waits for another: each one ends when its route is flown (or its
``--max-sim-time``), and its service subscribes to the others' maps
(service.peers) without ever waiting for one.

``OUT/summary.json`` lists each vehicle's summary and the fleet's figures
(issue 12): every vehicle's map reached the fleet subscriber; obstacles
circumnavigated by two vehicles (orbit events per true obstacle across
vehicles), duplicates (mapped and circumnavigated by two); the true
clearance of every vehicle from every obstacle against the margin.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import multiprocessing as mp
import sys
import threading
import time
from pathlib import Path

import numpy as np

from service.errors import CliError

__all__ = ["run_fleet", "vehicle_world", "fleet_score", "FleetWatcher"]

log = logging.getLogger(__name__)

#: an orbit's centre counts for the nearest true obstacle within this, m
ORBIT_MATCH_M = 100.0
#: wall s the parent waits for a vehicle's process after its last word
CHILD_JOIN_S = 60.0
#: wall s a vehicle's process has to exit after writing its summary
SUMMARY_EXIT_S = 15.0
#: a fleet's default speedup: the one-vehicle demo's times
#: min(1, FLEET_SPEED_SHARE / vehicles). Each vehicle flies its own stub,
#: service and planner on the same cores: at 10x a fleet of five on 2 cores
#: found obstacles 26 and 79 sim s before its orbits landed, and an evasion
#: upload took 16 sim s; a fleet of three at 6.7x (a share of 2) beside other
#: busy processes failed 2 of 10 runs (once at 12.6 m of an obstacle, once an
#: obstacle left open), its plans up to 66 sim s late; at 4x (this share)
#: beside two busy processes 6 of 6 passed
FLEET_SPEED_SHARE = 1.2
#: ... of this speedup (the one-vehicle demo's before it went down to 5x),
#: and never above the one-vehicle demo's
FLEET_BASE_SPEEDUP = 10.0
#: the flags a vehicle's process takes from the parent's
CHILD_FLAGS = ("world", "speedup", "margin", "standoff", "max_sim_time", "no_live", "tlog", "signing_key",
               "stub_thread", "link_cut", "vehicle")


def vehicle_world(world, copies, name):
    """The one-vehicle world that vehicle ``name`` flies: of ``world`` (a
    fleet world), or of ``fleet_copies(world, copies)`` when ``copies``."""
    from sitl_stub.world import fleet_copies

    fleet = fleet_copies(world, copies) if copies else world
    return fleet.for_vehicle(name)


def _fleet_of(world, n):
    from sitl_stub.world import WorldError, fleet_copies

    if world.is_fleet:
        if n:
            raise CliError(f"--vehicles {n}: {world.source} is already a fleet world ([[vehicle]] tables); "
                           "--vehicles makes copies of a one-vehicle world")
        return world
    if n < 1:
        raise CliError(f"--vehicles must be >= 1, got {n}")
    try:
        return fleet_copies(world, n)
    except WorldError as exc:
        raise CliError(str(exc)) from None


class FleetWatcher:
    """A fleet subscriber in its own zenoh session: per vehicle, the map
    samples received on ``splinegon/*/map`` (count, first and last wall time,
    the newest payload). The callback only stores."""

    def __init__(self, connect_ep: str):
        from service.bus import make_config, open_session
        from service.peers import MAP_KEYS

        self._lock = threading.Lock()
        self.seen: dict[str, dict] = {}
        self.session = open_session(make_config(connect=[connect_ep], mode="client"))
        self._sub = self.session.declare_subscriber(MAP_KEYS, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            name = str(sample.key_expr).split("/")[1]
            payload = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001 - never raised into zenoh
            return
        now = time.monotonic()
        with self._lock:
            r = self.seen.setdefault(name, {"n": 0, "first_wall": now, "last_wall": now, "last": b""})
            r["n"] += 1
            r["last_wall"] = now
            r["last"] = payload

    def report(self, wall0: float) -> dict:
        """Per vehicle: samples, first/last arrival (wall s since ``wall0``), the
        newest document's obstacles (closed) and its ids."""
        with self._lock:
            seen = {k: dict(v) for k, v in self.seen.items()}
        out = {}
        for name, r in seen.items():
            try:
                doc = json.loads(r["last"])
            except ValueError:
                doc = {}
            obs = doc.get("obstacles") or []
            out[name] = {"samples": r["n"], "first_s": round(r["first_wall"] - wall0, 2),
                         "last_s": round(r["last_wall"] - wall0, 2), "obstacles": len(obs),
                         "closed": sum(1 for o in obs if o.get("closed")),
                         "ids": sorted((int(o["id"]), bool(o.get("closed"))) for o in obs if "id" in o)}
        return out

    def close(self) -> None:
        for obj in (self._sub, self.session):
            try:
                (obj.undeclare if obj is self._sub else obj.close)()
            except Exception:  # noqa: BLE001 - closing twice is fine
                pass


def _child_args(args) -> dict:
    return {k: getattr(args, k, None) for k in CHILD_FLAGS}


def fleet_speedup(speedup: float, n: int) -> float:
    """The default speedup (sim s per wall s) of a fleet of ``n``:
    FLEET_BASE_SPEEDUP times min(1, FLEET_SPEED_SHARE / n), at most
    ``speedup`` (the one-vehicle demo's; the service's reaction in sim s
    grows with the speedup and with the load, and the load with ``n``)."""
    return min(float(speedup), FLEET_BASE_SPEEDUP * min(1.0, FLEET_SPEED_SHARE / max(int(n), 1)))


async def run_fleet(args, world) -> dict:
    """Fly every vehicle of a fleet world (or ``--vehicles N`` copies); returns the fleet summary."""
    from service.bus import make_config, open_session
    from service.demo import connect_endpoint, make_out_dir, demo_signing_key, demo_speedup

    n = getattr(args, "vehicles", None)
    fleet = _fleet_of(world, n)
    speedup = demo_speedup(args)
    if not args.speedup:
        speedup = fleet_speedup(speedup, len(fleet.vehicle_names))
    demo_signing_key(args)                      # a bad key is said here, before anything starts
    out = make_out_dir(args.out)
    names = fleet.vehicle_names
    for name in names:
        make_out_dir(out / name)
    router = open_session(make_config(listen=[args.zenoh_listen], mode="router"))
    wall0 = time.monotonic()
    watcher = None
    procs: dict = {}
    try:
        watcher = FleetWatcher(connect_endpoint(args.zenoh_listen))
        ctx = mp.get_context("spawn")
        common = _child_args(args)
        common["no_live"] = True            # one terminal: progress lines, labelled by vehicle
        for name in names:
            spec = {"args": common, "copies": None if world.is_fleet else n, "name": name,
                    "out": str(out / name), "router": connect_endpoint(args.zenoh_listen), "speedup": speedup,
                    "verbose": logging.getLogger().level}
            # not a daemon: it has children of its own (the stub, the planner worker)
            p = ctx.Process(target=_vehicle_main, args=(spec,), name=f"vehicle-{name}", daemon=False)
            p.start()
            procs[name] = p
        print(f"fleet demo: {len(names)} vehicles ({', '.join(names)}) on {args.zenoh_listen}", flush=True)
        written: dict = {}
        while any(p.is_alive() for p in procs.values()):
            await asyncio.sleep(0.5)
            _end_the_finished(procs, out, wall0, written)
        wall = time.monotonic() - wall0
        received = watcher.report(wall0)
    finally:
        for p in procs.values():
            if p.is_alive():
                p.terminate()
            p.join(CHILD_JOIN_S)
        if watcher is not None:
            watcher.close()
        router.close()
    vehicles = {}
    for name in names:
        f = out / name / "summary.json"
        vehicles[name] = json.loads(f.read_text()) if f.is_file() else None
    exit_codes = {name: p.exitcode for name, p in procs.items()}
    summary = fleet_score(fleet, vehicles, received, margin=float(args.margin), exit_codes=exit_codes)
    summary.update({"world": fleet.name, "speedup_requested": speedup, "wall_time_s": wall})
    from mapping.mapio import atomic_write_text
    from service.bus import dumps

    atomic_write_text(out / "summary.json", json.dumps(json.loads(dumps(summary)), indent=2) + "\n")
    _print_fleet(summary)
    return summary


def _end_the_finished(procs: dict, out: Path, since: float, written: dict) -> None:
    """Terminate a vehicle's process that wrote its summary (this run's: at or
    after wall ``since``, time.monotonic) SUMMARY_EXIT_S ago and is still there:
    its outputs are written, and a process that does not exit (seen once in
    CI: a task that did not take its cancellation) must not hold the fleet."""
    now = time.monotonic()
    for name, p in procs.items():
        f = out / name / "summary.json"
        if not p.is_alive() or not f.is_file():
            continue
        if f.stat().st_mtime < time.time() - (now - since):
            continue                      # an older run's
        first = written.setdefault(name, now)
        if now - first >= SUMMARY_EXIT_S:
            log.warning("%s wrote its summary %.0f s ago and has not exited: terminated", name, now - first)
            p.terminate()


def _vehicle_main(spec) -> None:  # pragma: no cover - child process
    """One vehicle's process: service.demo.fly for its world, its outputs in spec["out"]."""
    from service.cli import GIL_SWITCH_S

    sys.setswitchinterval(GIL_SWITCH_S)
    logging.basicConfig(level=spec.get("verbose") or logging.WARNING,
                        format=f"%(asctime)s {spec['name']} %(name)s %(levelname)s %(message)s")
    try:
        asyncio.run(_fly_vehicle(spec))
    except CliError as exc:
        print(f"splinegon demo: error: {spec['name']}: {exc}", file=sys.stderr)
        sys.exit(2)


async def _fly_vehicle(spec) -> None:  # pragma: no cover - child process
    from service.demo import fly, load_demo_world, demo_signing_key, with_link_cut

    args = argparse.Namespace(**spec["args"])
    name = spec["name"]
    world = vehicle_world(load_demo_world(args.world), spec["copies"], name)
    if args.link_cut:
        world = with_link_cut(world, *args.link_cut)
    out = Path(spec["out"])
    summary, svc = await fly(args, world, out, spec["router"], spec["speedup"], demo_signing_key(args),
                              fleet=(spec["copies"], name), vehicle=name, label=name)
    summary.update(vehicle_extras(world, svc, out, name))
    from mapping.mapio import atomic_write_text
    from service.bus import dumps

    atomic_write_text(out / "summary.json", json.dumps(json.loads(dumps(summary)), indent=2) + "\n")
    print(f"{name}: done, sim {summary['sim_time_s']:.0f} s, min clearance {summary['min_clearance_m']:.1f} m, "
          f"orbited {summary['orbited_truth']}", flush=True)


def _true_track(out: Path) -> np.ndarray:
    from service.demo import read_truth

    return np.asarray([(r[1], r[2]) for r in read_truth(out / "truth.csv")], float).reshape(-1, 2)


def vehicle_extras(world, svc, out: Path, name: str) -> dict:
    """What the fleet's score needs of one vehicle, beyond its demo summary:
    its orbits (each orbit event's targets matched to the true obstacle
    nearest their centre, world ENU m), its true clearance from each true
    obstacle (m, negative inside), the foreign obstacles that stood in for
    its own tracks, and what its peer subscriber received."""
    from service.demo import to_world_enu

    origin = tuple(svc.est.origin) if svc.est.origin is not None else world.origin
    orbits = []
    for ev in svc.events_log:
        if ev.get("kind") != "orbit":
            continue
        centers = np.asarray(ev.get("centers") or [], float).reshape(-1, 2)
        truth = []
        for c in to_world_enu(centers, origin, world.origin):
            d = [float(sh.distance(c[None, :])[0]) for sh in world.shapes]
            k = int(np.argmin(d)) if d else None
            truth.append(k if k is not None and d[k] <= ORBIT_MATCH_M else None)
        orbits.append({"t": ev.get("t"), "obstacle_ids": ev.get("obstacle_ids"), "truth_indices": truth,
                       "reason": ev.get("reason")})
    track = _true_track(out)
    clear = []
    for sh in world.shapes:
        if not len(track):
            clear.append(None)
            continue
        d = sh.distance(track)
        clear.append(float(np.min(np.where(sh.contains(track), -d, d))))
    return {"vehicle": name, "altitude_m": world.vehicle.altitude,
            "orbits": orbits,
            "orbited_truth": sorted({k for o in orbits for k in o["truth_indices"] if k is not None}),
            "clearance_by_obstacle_m": clear,
            "closed_elsewhere": {str(k): v for k, v in svc.closed_elsewhere.items()},
            "peers": svc.peers.stats() if svc.peers is not None else None}


def fleet_score(fleet, vehicles: dict, received: dict, margin: float, exit_codes: dict | None = None) -> dict:
    """The fleet's figures from each vehicle's summary (``None`` for a vehicle
    that wrote none) and what the fleet subscriber received (FleetWatcher.report).

    Per true obstacle: the vehicles that mapped it (in their own map), closed
    it, and circumnavigated it (orbit events). ``circumnavigated_twice``: true
    obstacles with orbits by two vehicles or more; ``duplicate_obstacles``:
    those mapped and circumnavigated by two or more."""
    exit_codes = exit_codes or {}
    names = list(vehicles)
    per_truth = []
    for i, sh in enumerate(fleet.shapes):
        mapped, closed, orbited = [], [], []
        for name, s in vehicles.items():
            if not s:
                continue
            ob = next((o for o in s.get("obstacles", []) if o.get("truth_index") == i), None)
            if ob is not None and ob.get("mapped_id") is not None:
                mapped.append(name)
                if ob.get("closed"):
                    closed.append(name)
            if i in (s.get("orbited_truth") or []):
                orbited.append(name)
        per_truth.append({"truth_index": i, "shape": sh.kind, "mapped_by": mapped, "closed_by": closed,
                          "orbited_by": orbited})
    twice = [p["truth_index"] for p in per_truth if len(p["orbited_by"]) >= 2]
    dup = [p["truth_index"] for p in per_truth
           if len(set(p["orbited_by"]) & set(p["mapped_by"])) >= 2]
    rows = {}
    for name in names:
        s = vehicles[name]
        rx = received.get(name)
        if not s:
            rows[name] = {"ok": False, "exit_code": exit_codes.get(name), "map_received": bool(rx)}
            continue
        obs = s.get("obstacles", [])
        rows[name] = {
            "ok": True, "exit_code": exit_codes.get(name), "altitude_m": s.get("altitude_m"),
            "min_clearance_m": s.get("min_clearance_m"), "clearance_by_obstacle_m": s.get("clearance_by_obstacle_m"),
            "mapped": sum(1 for o in obs if o.get("mapped_id") is not None),
            "closed": sum(1 for o in obs if o.get("closed")),
            "orbits": len(s.get("orbits") or []), "orbited_truth": s.get("orbited_truth"),
            "closed_elsewhere": len(s.get("closed_elsewhere") or {}),
            "route_complete": s.get("route_complete"), "flight_time_s": s.get("flight_time_s"),
            "sim_time_s": s.get("sim_time_s"), "wall_time_s": s.get("wall_time_s"),
            "map_received": bool(rx and rx["samples"] > 0 and rx["obstacles"] > 0),
            "map_samples": rx["samples"] if rx else 0,
        }
    ok = [r for r in rows.values() if r["ok"]]
    clear = [r["min_clearance_m"] for r in ok if isinstance(r["min_clearance_m"], (int, float))]
    checks = {
        "every_vehicle_flew": len(ok) == len(names),
        "every_map_reached_subscriber": all(r["map_received"] for r in rows.values()),
        "no_obstacle_circumnavigated_twice": not twice,
        "no_duplicate_obstacles": not dup,
        "clearance_ge_margin": len(clear) == len(names) and all(c >= margin for c in clear),
        "every_obstacle_closed_by_a_vehicle": all(p["closed_by"] for p in per_truth),
        "every_route_complete": all(r.get("route_complete") for r in ok) and len(ok) == len(names),
    }
    return {"fleet": True, "vehicle_names": names, "margin_m": margin,
            "fleet_figures": {
                "maps_received": sum(1 for r in rows.values() if r["map_received"]),
                "vehicles": len(names),
                "obstacles_circumnavigated_twice": len(twice), "circumnavigated_twice_truth": twice,
                "duplicate_obstacles": len(dup), "duplicate_truth": dup,
                "min_clearance_m": min(clear) if clear else None},
            "per_vehicle": rows, "per_obstacle": per_truth, "received": received, "checks": checks,
            "all_checks_pass": all(checks.values()),
            "failed_vehicles": [n for n in names if not vehicles[n]],
            "vehicles": vehicles}


def _fmt(v, spec=".1f"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _print_fleet(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title=f"splinegon fleet demo: {s['world']}")
    for c in ("vehicle", "alt (m)", "min clearance (m)", "mapped/closed", "orbits", "orbited (truth)",
              "closed elsewhere", "map at subscriber", "route"):
        t.add_column(c)
    for name, r in s["per_vehicle"].items():
        if not r["ok"]:
            t.add_row(name, "-", "-", "-", "-", "-", "-", "yes" if r["map_received"] else "no",
                      f"failed (exit {r['exit_code']})")
            continue
        t.add_row(name, _fmt(r["altitude_m"], ".0f"), _fmt(r["min_clearance_m"]), f"{r['mapped']}/{r['closed']}",
                  str(r["orbits"]), str(r["orbited_truth"]), str(r["closed_elsewhere"]),
                  f"yes ({r['map_samples']})" if r["map_received"] else "no",
                  "complete" if r["route_complete"] else "not complete")
    con.print(t)
    f = s["fleet_figures"]
    con.print(f"maps at the fleet subscriber {f['maps_received']}/{f['vehicles']}; obstacles circumnavigated "
              f"twice {f['obstacles_circumnavigated_twice']}; duplicates {f['duplicate_obstacles']}; "
              f"min true clearance {_fmt(f['min_clearance_m'])} m (margin {s['margin_m']:.0f} m); "
              f"wall {s['wall_time_s']:.1f} s")
    for k, v in s["checks"].items():
        con.print(f"  {'PASS' if v else 'FAIL'}  {k}")
