"""``splinegon demo``: the SITL stub, an embedded zenoh router and the service in one process.

The stub runs in its own thread (``sitl_stub.sim.Simulator``), the router is
a zenoh session in router mode listening on ``--zenoh-listen`` (so other
processes can subscribe), and the service is the same :class:`service.app.Service`
that ``serve`` runs, connected to the stub over loopback TCP like any
autopilot. The demo is the harness: it may read the world file (the truth)
to score the result; the service never sees it.

Outputs in ``--out`` (docs/architecture.md, Command line): map.json, map.geojson, map.png,
mission.plan, trajectory.csv, truth.csv, summary.json.

A fleet world (``[[vehicle]]``) or ``--vehicles N`` runs service.demo_fleet
instead: one stub and one service per vehicle, this one router.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from service.errors import CliError
from service.guidance.types import PLANNING_TURN_FACTOR
from service.planner_worker import env_nice

__all__ = ["main", "extend_parser", "run_demo", "score", "fly", "write_outputs", "connect_endpoint", "load_demo_world",
           "read_truth", "to_world_enu", "with_link_cut", "demo_speedup", "demo_signing_key", "make_out_dir",
           "StubProcess", "DEFAULT_SPEEDUP"]

log = logging.getLogger(__name__)

#: default sim/wall ratio. The machine sustains ~24x (stub in a child process,
#: nothing dropped), but the service's reaction costs wall time: on 2 cores at
#: 20x a plan took 2.6-5.4 sim s and an upload 1.7-3 sim s (p50; p90 twice
#: that), 60-170 m flown before a new obstacle's evasion landed, about what
#: the laser's reach leaves. Measured on seeds 0-11 of the world suite
#: (tests/worldgen.py, the same code): the true track kept the margin on
#: 5/12 worlds at 20x (three runs: 5, 5, 5) and 8-9/12 at 10x (two runs).
#: On a slower day of the same machine (24 Dec 2026: mission transfers 0.35-0.5
#: sim s p50 at 10x, up to 4.9 s) the suite kept the margin on 37/40 and
#: 34/40 worlds at 10x; the eight worlds that had failed at 10x kept it on
#: 7/8 at 5x (the eighth, a single obstacle outgrowing its unseen-side guess,
#: failed at both). So the demo runs at 5x; ``--speedup 10`` still works.
DEFAULT_SPEEDUP = 5.0
#: a route waypoint counts as reached when the true track passes this close, m
#: (the stub's default WP_RADIUS is 30 m; the service's reach radius is 40 m)
WAYPOINT_REACHED_M = 40.0
#: the demo gives up after this much sim time, s (a default-world flight is ~900 s)
DEFAULT_MAX_SIM_S = 3600.0
#: boundary-error goal (issue 6), m
MEAN_ERROR_GOAL_M = 1.0
VERTEX_RANGE = (16, 20)
#: spacing of the sampled boundaries used for the error figures, m
ERROR_SAMPLE_M = 0.5
#: turn radius the service plans with, as a multiple of the vehicle's minimum
#: (wind makes the ground-track radius larger than the air-relative one)
TURN_RADIUS_FACTOR = PLANNING_TURN_FACTOR


def extend_parser(p) -> None:
    from service.app import ServiceConfig  # its defaults are serve's: one place for both

    p.add_argument("--max-sim-time", type=float, default=DEFAULT_MAX_SIM_S,
                   help="give up after this many simulated seconds")
    p.add_argument("--margin", type=float, default=ServiceConfig.margin, help="safety margin, m")
    p.add_argument("--standoff", type=float, default=ServiceConfig.standoff, help="orbit standoff from a boundary, m")
    p.add_argument("--vehicle", default="uav1", help="vehicle name in zenoh keys")
    p.add_argument("--no-live", action="store_true", help="plain progress lines instead of a live display")
    p.add_argument("--tlog", action="store_true",
                   help="keep what the service receives as OUT/serve.tlog (for `splinegon replay`)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key (64 hex digits or a passphrase): the stub requires it on every "
                        "write and the service signs every frame with it")
    p.add_argument("--stub-thread", action="store_true",
                   help="run the stub in a thread of this process instead of a child process")
    p.add_argument("--link-cut", type=float, nargs=2, metavar=("START", "DURATION"), default=None,
                   help="cut the MAVLink link for DURATION sim seconds at sim time START")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help="fly N copies of the (one-vehicle) world's vehicle, their routes turned round the "
                        "world, names uav1..uavN, altitudes 25 m apart (outputs in OUT/<name>/)")



def main(args) -> int:
    summary = asyncio.run(run_demo(args))
    if summary is None:
        return 2
    # a fleet whose vehicle ended without its outputs
    return 1 if summary.get("failed_vehicles") else 0


# ----------------------------------------------------------------------------

def load_demo_world(path):
    from sitl_stub.world import WorldError, default_world_path, load_world

    try:
        return load_world(path or default_world_path())
    except WorldError as exc:
        raise CliError(str(exc)) from None


#: a fleet's stubs' niceness above their services'. The aircraft and their
#: autopilots are other hardware in flight; here they share the cores with
#: every vehicle's service: when the cores are short, the simulated world
#: runs slower (the speedup achieved says so) rather than the services and
#: their planners falling behind their aircraft (tests/test_demo_stub.py has
#: the figures). One vehicle's three processes fit the two cores: its stub is
#: not niced (a world-suite run with it niced, 35/40 worlds passing, was
#: within the spread of runs without, 35-38/40: no evidence either way)
STUB_NICE = env_nice("SPLINEGON_STUB_NICE", 5)


class StubProcess:
    """The SITL stub (``sitl_stub.sim.Simulator``, its Python API) in a child process.

    Why not a thread of this process: stub, service and router in one
    process share one GIL, and on this 2-core machine the demo then sustains
    about 10x before MAVSDK's mission transfers start timing out (measured:
    all checks pass at 10x in-thread, uploads time out and the vehicle
    reacts late at 25x). A child process gives the stub its own core.
    Exposes what the demo reads of a Simulator: ``t``, ``ports``, ``stats``,
    ``truth`` (rows t, x, y, heading from truth.csv), ``stop()``, ``is_running()``.
    """

    def __init__(self, world_path: str, speedup: float, endpoints, truth_path: str, link_cut=None,
                 signing_key: bytes | None = None, fleet=None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._t = ctx.Value("d", 0.0)
        self._parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_stub_child, name="sitl-stub",
                                 args=(world_path, speedup, list(endpoints), truth_path, link_cut, child, self._t,
                                       signing_key, fleet),
                                 daemon=True)
        self.truth_path = truth_path
        self.stats: dict = {}
        self.ports: list[int] = []
        self.truth: list = []

    def start(self, timeout: float = 60.0) -> "StubProcess":
        self._proc.start()
        if not self._parent.poll(timeout):
            raise RuntimeError("SITL stub process did not start")
        kind, val = self._parent.recv()
        if kind == "error":
            raise CliError(f"cannot start the SITL stub: {val}")
        self.ports = list(val)
        return self

    @property
    def t(self) -> float:
        return float(self._t.value)

    def is_running(self) -> bool:
        return self._proc.is_alive()

    def stop(self, timeout: float = 20.0) -> None:
        if self._proc.is_alive():
            try:
                self._parent.send("stop")
                if self._parent.poll(timeout):
                    kind, val = self._parent.recv()
                    if kind == "stats":
                        self.stats = val
            except (OSError, EOFError):
                pass
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)
        self.truth = read_truth(self.truth_path)


def read_truth(path) -> list:
    rows = []
    try:
        with open(path) as f:
            next(f, None)
            for line in f:
                p = line.split(",")
                if len(p) >= 4:
                    rows.append((float(p[0]), float(p[1]), float(p[2]), float(p[3])))
    except OSError:
        pass
    return rows


def _stub_child(world_path, speedup, endpoints, truth_path, link_cut, conn, tval,
                signing_key=None, fleet=None):  # pragma: no cover - child
    import threading

    from service.cli import GIL_SWITCH_S
    from sitl_stub.sim import Simulator

    sys.setswitchinterval(GIL_SWITCH_S)
    if STUB_NICE and fleet is not None:
        try:
            os.nice(STUB_NICE)
        except OSError:
            pass
    try:
        world = load_demo_world(world_path)
        if fleet is not None:
            # (copies or None, vehicle name): that vehicle's one-vehicle world
            from service.demo_fleet import vehicle_world
            world = vehicle_world(world, *fleet)
        if link_cut:
            world = with_link_cut(world, *link_cut)
        sim = Simulator(world, speedup=speedup, endpoints=endpoints, truth_path=truth_path,
                        signing_key=signing_key).start()
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        conn.send(("error", str(exc)))
        return
    conn.send(("ports", sim.ports))
    done = threading.Event()

    def tick():
        while not done.is_set():
            tval.value = sim.t
            done.wait(0.05)

    threading.Thread(target=tick, daemon=True).start()
    try:
        conn.recv()
    except (EOFError, OSError):
        pass
    sim.stop()
    done.set()
    tval.value = sim.t
    stats = {k: v for k, v in sim.stats.items() if isinstance(v, (int, float, str, bool))}
    try:
        conn.send(("stats", stats))
    except (OSError, BrokenPipeError):
        pass


def _service_config(world, args, port, router_ep, state_dir, speedup, vehicle=None):
    from service.app import ServiceConfig

    v = world.vehicle
    return ServiceConfig(
        mavlink=f"tcp:127.0.0.1:{port}", zenoh_connect=[router_ep], vehicle=vehicle or args.vehicle,
        state_dir=str(state_dir), turn_radius=TURN_RADIUS_FACTOR * v.min_turn_radius,
        vehicle_turn_radius=v.min_turn_radius,
        margin=args.margin, standoff=args.standoff, laser_range=world.sensors.laser.max_range,
        altitude=v.altitude, start=True, exit_when_done=True, max_sim_time=args.max_sim_time,
        # heartbeats come at 1 Hz sim: 3 sim seconds of silence, but never under
        # 0.5 s wall, which a busy 2-core machine can stall for
        link_timeout=max(0.5, 3.0 / speedup),
        tlog=str(Path(state_dir).parent / "serve.tlog") if getattr(args, "tlog", False) else None,
        signing_key=getattr(args, "signing_key", None))


async def run_demo(args) -> dict:
    """Run the demo described by ``args`` (the ``demo`` flags); returns the summary dict."""
    from service.bus import make_config, open_session

    world = load_demo_world(args.world)
    n = getattr(args, "vehicles", None)
    if world.is_fleet or (n is not None and n != 1):
        from service.demo_fleet import run_fleet

        return await run_fleet(args, world)
    if args.link_cut:
        world = with_link_cut(world, *args.link_cut)
    speedup = demo_speedup(args)
    key = demo_signing_key(args)
    out = make_out_dir(args.out)
    router = open_session(make_config(listen=[args.zenoh_listen], mode="router"))
    try:
        summary, _svc = await fly(args, world, out, connect_endpoint(args.zenoh_listen), speedup, key)
        _print_summary(summary)
        return summary
    finally:
        router.close()


def demo_speedup(args) -> float:
    speedup = float(args.speedup) if args.speedup else DEFAULT_SPEEDUP
    if not speedup > 0:
        raise CliError(f"--speedup must be > 0, got {args.speedup}")
    return speedup


def demo_signing_key(args) -> bytes | None:
    if not getattr(args, "signing_key", None):
        return None
    from service.signing import SigningKeyError, read_signing_key
    try:
        return read_signing_key(args.signing_key)
    except SigningKeyError as exc:
        raise CliError(f"--signing-key: {exc}") from None


def make_out_dir(path) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {out}: {exc.strerror}") from None
    return out


async def fly(args, world, out: Path, router_ep: str, speedup: float, key, fleet=None, vehicle=None,
               label: str = "demo"):
    """One vehicle: its stub, its service (connected to the router at
    ``router_ep``), flown until done; its outputs written in ``out``.
    ``fleet``: (copies or None, name) for the stub child to pick that vehicle
    of a fleet world; ``vehicle``: the service's name. Returns (summary, service)."""
    from service.app import Service
    from sitl_stub.sim import Simulator

    state_dir = out / "state"
    if (state_dir / "state.json").exists():
        (state_dir / "state.json").unlink()  # a demo starts from an empty map
    wall0 = time.monotonic()
    sim = None
    try:
        endpoints = ["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"]
        if args.stub_thread:
            try:
                sim = Simulator(world, speedup=speedup, endpoints=endpoints,
                                truth_path=str(out / "truth.csv"), keep_truth=True, signing_key=key).start()
            except OSError as exc:
                raise CliError(f"cannot start the SITL stub: {exc}") from None
        else:
            from sitl_stub.world import default_world_path

            sim = StubProcess(str(args.world or default_world_path()), speedup, endpoints,
                              str(out / "truth.csv"), link_cut=args.link_cut, signing_key=key, fleet=fleet).start()
        cfg = _service_config(world, args, sim.ports[0], router_ep, state_dir, speedup, vehicle=vehicle)
        progress = _Progress(world, sim, live=not args.no_live, label=label)
        svc = Service(cfg)
        svc.prepare()
        progress.svc = svc
        ptask = asyncio.create_task(progress.run())
        try:
            await svc.run()
        finally:
            ptask.cancel()
            try:
                await ptask
            except asyncio.CancelledError:
                pass
            progress.close()
        sim.stop()
        wall = time.monotonic() - wall0
        summary = write_outputs(out, world, sim, svc, wall, speedup)
        summary["second_endpoint_port"] = sim.ports[1]
        return summary, svc
    finally:
        if sim is not None and sim.is_running():
            sim.stop()


def connect_endpoint(listen_ep: str) -> str:
    """Where the service connects for a router listening on ``listen_ep``."""
    proto, _, addr = listen_ep.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def with_link_cut(world, start, duration):
    import dataclasses

    from sitl_stub.world import Window

    faults = dataclasses.replace(world.faults, link_cut=Window(float(start), float(duration)))
    return dataclasses.replace(world, faults=faults)


# ----------------------------------------------------------------------------
# progress display
# ----------------------------------------------------------------------------

class _Progress:
    """Live progress: sim time, speedup, obstacles found/closed, waypoints, errors."""

    def __init__(self, world, sim, live: bool, label: str = "demo"):
        self.world = world
        self.label = label
        self.sim = sim
        self.svc = None
        self.live = None
        self.wall0 = time.monotonic()
        self._last_line = 0.0
        if live and sys.stdout.isatty():
            from rich.live import Live

            self.live = Live(self._table(), refresh_per_second=4, transient=False)
            self.live.start()

    def _row(self) -> dict:
        svc = self.svc
        wall = time.monotonic() - self.wall0
        obs = svc.est.map.obstacles if svc is not None and svc.est is not None and svc.est.map is not None else []
        return {"sim": self.sim.t, "wall": wall, "speedup": self.sim.t / wall if wall > 0 else 0.0,
                "found": len(obs), "closed": sum(1 for o in obs if o.closed),
                "truth": len(self.world.shapes),
                "wp": (svc.next_wp if svc is not None else 0), "route": len(self.world.route),
                "mode": svc.mode if svc is not None else "-",
                "errors": len(svc.errors) if svc is not None else 0,
                "dropped": svc.link.stats.dropped if svc is not None and svc.link is not None else 0}

    def _table(self):
        from rich.table import Table

        r = self._row() if self.svc is not None else None
        t = Table(title="splinegon demo", show_header=True)
        for c in ("sim time", "speedup", "obstacles found/closed", "waypoints", "mode", "errors", "dropped"):
            t.add_column(c)
        if r is not None:
            t.add_row(f"{r['sim']:.0f} s", f"{r['speedup']:.1f}x", f"{r['found']}/{r['closed']} (of {r['truth']})",
                      f"{r['wp']}/{r['route']}", r["mode"], str(r["errors"]), str(r["dropped"]))
        return t

    async def run(self):
        while True:
            await asyncio.sleep(0.25)
            if self.svc is None:
                continue
            if self.live is not None:
                self.live.update(self._table())
            elif time.monotonic() - self._last_line >= 5.0:
                self._last_line = time.monotonic()
                r = self._row()
                print(f"{self.label}: sim {r['sim']:.0f} s ({r['speedup']:.1f}x), obstacles {r['found']} found "
                      f"{r['closed']} closed, waypoint {r['wp']}/{r['route']}, mode {r['mode']}, "
                      f"errors {r['errors']}", flush=True)

    def close(self):
        if self.live is not None:
            self.live.update(self._table())
            self.live.stop()


# ----------------------------------------------------------------------------
# outputs and scoring
# ----------------------------------------------------------------------------

def to_world_enu(xy, from_origin, world_origin):
    """ENU m about ``from_origin`` -> ENU m about ``world_origin`` (through WGS84)."""
    from service.geodesy import enu_between

    xy = np.asarray(xy, float).reshape(-1, 2)
    return xy if not len(xy) else enu_between(xy, from_origin, world_origin)


def score(world, doc: dict, truth_xy: np.ndarray, margin: float, reach_m: float = WAYPOINT_REACHED_M,
          waypoints=None) -> dict:
    """Score a map document and the true track against the world's truth.

    ``doc``: map JSON (ENU about its own origin); ``truth_xy`` (M, 2)
    the true track, ENU m about the world origin. Returns per-obstacle
    figures (world obstacle index order) and the checks of issue 6.
    ``waypoints``: the service's own account of each waypoint
    (``Guidance.waypoint_report``): a dropped one is not counted as reachable,
    a moved one is checked where it was moved to.
    """
    from shapely.geometry import LineString, Polygon

    origin = (doc["origin"]["lat"], doc["origin"]["lon"], doc["origin"]["alt"])
    mapped = []
    for ob in doc["obstacles"]:
        poly = to_world_enu(ob["polyline"], origin, world.origin)
        mapped.append((ob, poly))
    used = set()
    per = []
    for i, shape in enumerate(world.shapes):
        ring = np.asarray(shape.polygon().exterior.coords)[:-1]
        c = ring.mean(axis=0)
        best = None
        for j, (ob, poly) in enumerate(mapped):
            if j in used or len(poly) < 3:
                continue
            d = float(np.hypot(*(poly.mean(axis=0) - c)))
            if best is None or d < best[0]:
                best = (d, j)
        if best is None or not Polygon(ring).intersects(Polygon(mapped[best[1]][1]).buffer(0)):
            per.append({"truth_index": i, "shape": shape.kind, "mapped_id": None, "closed": False})
            continue
        used.add(best[1])
        ob, poly = mapped[best[1]]
        dense = np.asarray(LineString(np.vstack([poly, poly[:1]])).segmentize(ERROR_SAMPLE_M).coords)
        err = shape.distance(dense)
        truth_line = LineString(np.vstack([ring, ring[:1]]))
        tdense = np.asarray(truth_line.segmentize(ERROR_SAMPLE_M).coords)
        import shapely

        d_truth_to_map = shapely.distance(shapely.points(tdense), LineString(np.vstack([poly, poly[:1]])))
        bound = ob.get("bound_m")
        cover = float(np.mean(d_truth_to_map <= bound)) if isinstance(bound, (int, float)) else None
        per.append({
            "truth_index": i, "shape": shape.kind, "mapped_id": ob["id"], "closed": bool(ob["closed"]),
            "vertices": len(ob["vertices"]), "mean_error_m": float(np.mean(err)),
            "hausdorff_m": float(max(np.max(err), np.max(d_truth_to_map))),
            "bound_m": bound, "bound_coverage": cover, "n_measurements": ob.get("n_measurements")})
    extra = [ob["id"] for j, (ob, _p) in enumerate(mapped) if j not in used]
    clear = math.inf
    for shape in world.shapes:
        if len(truth_xy):
            d = shape.distance(truth_xy)
            inside = shape.contains(truth_xy)
            d = np.where(inside, -d, d)
            clear = min(clear, float(np.min(d)))
    reached = []
    plan = list(waypoints or [])
    for i, wp in enumerate(np.asarray(world.route, float)):
        told = plan[i] if i < len(plan) else {}
        state = told.get("state", "pending")
        target = wp
        if told.get("moved_to") is not None:
            target = to_world_enu(np.asarray([told["moved_to"]], float), origin, world.origin)[0]
        d = (float(np.min(np.hypot(truth_xy[:, 0] - target[0], truth_xy[:, 1] - target[1])))
             if len(truth_xy) else math.inf)
        reached.append({"waypoint": wp.tolist(), "state": state, "moved": bool(told.get("moved")),
                        "moved_to": None if told.get("moved_to") is None else np.asarray(target).tolist(),
                        "reachable": state != "dropped", "closest_m": d,
                        "reached": d <= reach_m})
    ok = [p for p in per if p.get("mapped_id") is not None]
    checks = {
        "every_obstacle_closed": len(ok) == len(per) and all(p["closed"] for p in per) and not extra,
        "vertices_16_20": all(VERTEX_RANGE[0] <= p["vertices"] <= VERTEX_RANGE[1] for p in ok) and len(ok) == len(per),
        "mean_error_le_1m": all(p["mean_error_m"] <= MEAN_ERROR_GOAL_M for p in ok) and len(ok) == len(per),
        "clearance_ge_margin": clear >= margin,
        "every_waypoint_reached": all(r["reached"] for r in reached if r["reachable"]),
    }
    return {"obstacles": per, "extra_mapped_ids": extra, "min_clearance_m": clear, "margin_m": margin,
            "waypoints": reached, "checks": checks, "all_checks_pass": all(checks.values())}


def write_outputs(out: Path, world, sim, svc, wall: float, speedup: float) -> dict:
    """Write the demo's outputs (docs/architecture.md, Command line) in ``out`` and return the summary."""
    from mapping import write_map_geojson, write_map_json
    from mapping.mapio import atomic_write_text

    doc = svc.map_document()
    write_map_json(out / "map.json", doc)
    write_map_geojson(out / "map.geojson", doc)
    rows = svc.est.trajectory_rows
    lines = ["t,lat,lon,x,y,heading,sigma_x,sigma_y"]
    lines += [",".join(f"{v:.8f}" if k in (1, 2) else f"{v:.4f}" for k, v in enumerate(r)) for r in rows]
    atomic_write_text(out / "trajectory.csv", "\n".join(lines) + "\n")
    _write_plan(out / "mission.plan", svc)
    truth_xy = np.asarray([(r[1], r[2]) for r in sim.truth], float).reshape(-1, 2)
    if getattr(sim, "truth_path", None) is None and (out / "truth.csv").exists() and not len(truth_xy):
        truth_xy = np.asarray([(r[1], r[2]) for r in read_truth(out / "truth.csv")], float).reshape(-1, 2)
    sc = score(world, doc, truth_xy, svc.cfg.margin,
               waypoints=svc.guidance.waypoint_report() if svc.guidance is not None else None)
    _plot(out / "map.png", doc, rows, world, truth_xy)
    started = next((e["t"] for e in svc.events_log if e.get("kind") == "mission_started"), None)
    finished = next((e["t"] for e in svc.events_log if e.get("kind") == "route_complete"), None)
    lat = np.asarray(svc.latencies, float)
    summary = {
        "world": world.name, "speedup_requested": speedup,
        "sim_time_s": sim.t, "wall_time_s": wall, "speedup_achieved": sim.t / wall if wall > 0 else None,
        "flight_time_s": (finished - started) if started is not None and finished is not None else None,
        "route_complete": svc.done,
        **sc,
        # the service's wind estimate (VFR_HUD airspeed against the EKF) beside the world's
        "wind": {"estimated": svc.est.wind.wind, "true": list(world.wind)},
        "scan_to_map_latency_ms": {"p50": float(np.percentile(lat, 50) * 1e3) if len(lat) else None,
                                   "p99": float(np.percentile(lat, 99) * 1e3) if len(lat) else None,
                                   "n": int(len(lat))},
        "service": {"counts": svc.counts, "errors": svc.errors[:50], "link": svc.link.stats.as_dict()
                    if svc.link is not None else None, "pipeline": _jsonable(svc.est.stats),
                    "timing": svc.timing_summary(), "uploads": svc.upload_log},
        "stub": _jsonable({k: v for k, v in sim.stats.items()}),
        "events": [e for e in svc.events_log if e.get("kind") != "waypoint_reached"][:500],
    }
    from service.bus import dumps

    atomic_write_text(out / "summary.json", json.dumps(json.loads(dumps(summary)), indent=2) + "\n")
    return summary


def _jsonable(d):
    out = {}
    for k, v in dict(d).items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            out[str(k)] = v
        elif isinstance(v, dict):
            out[str(k)] = _jsonable(v)
    return out


def _write_plan(path: Path, svc) -> None:
    from service import planning

    if not svc.last_items:
        return
    fences = [np.asarray(r) for r in svc.last_fences]
    planning.write_plan(path, svc.last_items, svc.est.origin, fences)


def _plot(path: Path, doc, rows, world, truth_xy) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from service.plot import plot_map, save_png

    origin = (doc["origin"]["lat"], doc["origin"]["lon"], doc["origin"]["alt"])
    truth_rings = [to_world_enu(np.asarray(s.polygon().exterior.coords)[:-1], world.origin, origin)
                   for s in world.shapes]
    traj = np.asarray([(r[3], r[4]) for r in rows], float).reshape(-1, 2)
    fig, ax = plt.subplots(figsize=(9, 9))
    plot_map(doc, ax=ax, trajectory=traj, truth=truth_rings)
    tr = to_world_enu(truth_xy, world.origin, origin)
    if len(tr):
        ax.plot(tr[:, 0], tr[:, 1], ":", color="tab:orange", lw=0.8, label="true track")
    save_png(fig, path)
    plt.close(fig)


def _print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title=f"splinegon demo: {s['world']}")
    for c in ("obstacle", "shape", "closed", "vertices", "mean err (m)", "Hausdorff (m)", "bound (m)", "coverage"):
        t.add_column(c)
    for p in s["obstacles"]:
        if p.get("mapped_id") is None:
            t.add_row(str(p["truth_index"]), p["shape"], "not mapped", "-", "-", "-", "-", "-")
            continue
        cov = p.get("bound_coverage")
        t.add_row(f"#{p['mapped_id']}", p["shape"], "yes" if p["closed"] else "no", str(p["vertices"]),
                  f"{p['mean_error_m']:.2f}", f"{p['hausdorff_m']:.2f}",
                  f"{p['bound_m']:.2f}" if isinstance(p["bound_m"], (int, float)) else "-",
                  f"{cov:.0%}" if cov is not None else "-")
    con.print(t)
    lat = s["scan_to_map_latency_ms"]
    ft = s["flight_time_s"]
    con.print(f"sim {s['sim_time_s']:.0f} s in {s['wall_time_s']:.1f} s wall ({s['speedup_achieved']:.1f}x); "
              f"flight time {ft:.0f} s; " if ft is not None else
              f"sim {s['sim_time_s']:.0f} s in {s['wall_time_s']:.1f} s wall ({s['speedup_achieved']:.1f}x); ",
              end="")
    con.print(f"min clearance {s['min_clearance_m']:.1f} m (margin {s['margin_m']:.0f} m); "
              f"scan->map latency p50 {lat['p50'] or float('nan'):.1f} ms, p99 {lat['p99'] or float('nan'):.1f} ms")
    for i, w in enumerate(s.get("waypoints", [])):
        if w.get("state") == "dropped" or w.get("moved"):
            what = "dropped (unreachable)" if w["state"] == "dropped" else f"moved to {w['moved_to']}"
            con.print(f"  waypoint {i}: {what}")
    for k, v in s["checks"].items():
        con.print(f"  {'PASS' if v else 'FAIL'}  {k}")
