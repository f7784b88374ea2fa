"""``splinegon serve``: the service against a live autopilot, one asyncio loop.

telemetry (link) -> TelemetryDecoder -> Pipeline (EKF + ObstacleMap) ->
planner -> MissionRaw upload in flight + set current -> exclusion fences for
the mapped obstacles; map/state/mission/events on zenoh; the map and the
route progress persisted atomically in ``--state-dir``.

The flight logic, in modes:

- ``route``: a safe Dubins path (service.planning.plan_safe_path, margin +
  tracking allowance + the map's bound) from just ahead of the vehicle
  through the rest of the route, sampled into waypoints and uploaded.
- ``orbit``: an obstacle found and not closed: a NAV_LOITER_UNLIM about the
  mapper's centre of it, radius = farthest mapped point + standoff + a pad
  for the side not yet seen (shrinking with coverage). The autopilot flies
  the circle itself (a 2-item upload, quick even at 10x real time); the
  circle is re-planned when the mapped boundary nears it; after closing,
  ORBIT_AFTER_CLOSE_S more, then back to ``route``.
- ``hold``: no safe path: loiter clear of the nearest obstacle, retry.

A plan is checked again right before upload (the first legs from where the
vehicle is then); a stale one is dropped and re-planned.

Times: the service's clock is the messages' own (sim seconds when the
autopilot is the stub); only link-loss detection, throttles and latency
figures use the wall clock (``time.monotonic``).

What never stalls the loop: telemetry comes from the link's bounded queue
(drop-oldest, counted), zenoh puts drop under congestion, MAVSDK calls run in
its executor (no MAVSDK subscription is used: MAVSDK's asyncio subscriptions
queue without bound; mission progress comes from pymavlink's MISSION_CURRENT),
planning runs in a worker process on copies of the obstacle rings, and state
files are written at most every ``PERSIST_INTERVAL_S`` wall seconds except on
structural map events.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from service.errors import CliError

__all__ = ["main", "extend_parser", "Service", "ServiceConfig", "config_from_args"]

log = logging.getLogger(__name__)

#: wall s between two map publications when the map changes on every scan
MAP_INTERVAL_S = 0.1
#: wall s between two state files when nothing structural changed
PERSIST_INTERVAL_S = 0.5
#: sim s between two state publications (CONTRACT: >= 5 Hz)
STATE_PERIOD_S = 0.1
#: sim s between two checks of the flown mission against the updated map
PATH_CHECK_PERIOD_S = 1.0
#: sim s the vehicle flies between planning and the autopilot taking the new
#: mission; the plan starts that far ahead on the current heading
PLAN_LEAD_S = 1.5
#: and never more than this: a longer projection is a guess, not a plan
PLAN_LEAD_MAX_S = 15.0
#: messages handled per loop turn before zenoh and the planner get their turn
DRAIN_BATCH = 4000
#: laps around one obstacle before the service gives up closing it
MAX_LAPS = 3
#: the orbit circle's radius is at least this many planning turn radii
ORBIT_MIN_RADIUS_FACTOR = 1.5
#: extra orbit radius (m) while none of an obstacle has been seen; shrinks
#: linearly to 0 as its coverage grows to 1 (the unseen side may reach further)
ORBIT_UNSEEN_PAD_M = 80.0
#: below this coverage an obstacle counts as seen from one side only
FIRST_CONTACT_COVERAGE = 0.5
#: sim s between two checks of the orbit circle against the growing map, and
#: the change (m) of centre or radius that makes it worth a new upload
ORBIT_CHECK_PERIOD_S = 1.5
ORBIT_CHANGE_M = 10.0
#: re-plan the orbit when the mapped boundary comes within this fraction of the standoff
ORBIT_MIN_GAP = 0.8
MAV_CMD_NAV_LOITER_UNLIM = 17
#: vertices per exclusion polygon (each one fence-protocol item)
FENCE_MAX_VERTICES = 8
#: m added to the margin when planning: the autopilot flies chords between the
#: sampled points and overshoots their corners (measured: 0.6 m inside a 20 m
#: margin on the default world without it)
TRACKING_ALLOWANCE_M = 15.0
#: wall s between the end of one transfer and the start of the next: the stub
#: (as a peer on a lossy link may) repeats its final MISSION_ACK about 0.04 s
#: and 0.12 s after an upload, and MAVSDK takes a late ACK of the previous
#: transfer arriving during the next one for a protocol error (seen: uploads
#: 0.1 s apart failed with PROTOCOL_ERROR and held the link for seconds)
ACK_SETTLE_S = 0.15
#: sim s the vehicle keeps orbiting an obstacle after its boundary closed
ORBIT_AFTER_CLOSE_S = 15.0
#: sim s before a plan that found no safe path is tried again
NO_PATH_RETRY_S = 3.0
#: leaving an orbit: the new mission keeps the orbit's loiter as its current
#: item and the service releases the vehicle onto the route (a set-current,
#: one small command) only as it passes the point the route was planned from.
#: So the plan-and-upload latency, which is wall time and so grows in sim time
#: with the speedup, can no longer put the vehicle on a first leg planned from
#: somewhere else (measured before: at 10x a rejoin uploaded ~10 sim s late cut
#: 25 m into the ellipse of the default world). Release within this distance
#: of the planned start, m, and with the heading within RELEASE_COS of it.
RELEASE_RADIUS_M = 30.0
RELEASE_COS = 0.7
#: ... and no more than this far short of it along its heading, m (released
#: early, the vehicle would cut the circle's chord towards the obstacle)
RELEASE_AHEAD_M = 8.0
#: sim s a set-current takes to land (at 20x, 100 ms of wall time): the vehicle
#: is released onto the first route point still ahead of where it will be then
RELEASE_LEAD_S = 2.0
#: laps of the held orbit without a release before the rejoin is planned anew
RELEASE_MAX_LAPS = 1.5
#: STATUSTEXT severities (MAV_SEVERITY)
SEV_WARNING, SEV_NOTICE, SEV_INFO = 4, 5, 6
STATE_SCHEMA = "splinegon.state/1"


@dataclasses.dataclass
class ServiceConfig:
    """Everything ``serve`` needs. Distances m, times s (sim unless named wall)."""

    mavlink: str
    plan: str | None = None
    zenoh_config: str | None = None
    zenoh_connect: list = dataclasses.field(default_factory=list)
    zenoh_listen: list = dataclasses.field(default_factory=list)
    vehicle: str = "uav1"
    state_dir: str | None = None
    link_timeout: float = 3.0          # wall s without HEARTBEAT -> link lost
    connect_timeout: float = 15.0      # wall s to find the autopilot at start
    turn_radius: float = 60.0          # m, planning radius (>= the vehicle's minimum)
    margin: float = 20.0               # m, safety margin around every mapped obstacle
    standoff: float = 50.0             # m, orbit distance from the boundary
    laser_range: float = 120.0         # m
    altitude: float | None = None      # m above home; None: from the route
    acceptance: float = 15.0           # m, mission item acceptance radius
    reach_radius: float = 40.0         # m, a route waypoint counts as reached
    sagitta: float = 2.0               # m, mission sampling tolerance
    start: bool = False                # arm and switch to the mission mode
    exit_when_done: bool = False
    max_sim_time: float = 0.0          # s, 0 = no limit
    queue_size: int = 20000


def extend_parser(p) -> None:
    p.add_argument("--link-timeout", type=float, default=3.0,
                   help="wall seconds without an autopilot HEARTBEAT before the link counts as lost")
    p.add_argument("--turn-radius", type=float, default=60.0, help="planning turn radius, m")
    p.add_argument("--margin", type=float, default=20.0, help="safety margin around obstacles, m")
    p.add_argument("--standoff", type=float, default=50.0, help="orbit distance from a boundary, m")
    p.add_argument("--laser-range", type=float, default=120.0, help="laser maximum range, m")
    p.add_argument("--altitude", type=float, default=None, help="mission altitude above home, m")
    p.add_argument("--start", action="store_true",
                   help="arm the vehicle and start the mission (off: the operator does)")
    p.add_argument("--exit-when-done", action="store_true", help="exit once the route is flown")


def config_from_args(args) -> ServiceConfig:
    """A :class:`ServiceConfig` from parsed ``serve`` arguments."""
    return ServiceConfig(
        mavlink=args.mavlink, plan=args.plan, zenoh_config=args.zenoh_config,
        zenoh_connect=list(args.zenoh_connect or []), zenoh_listen=list(args.zenoh_listen or []),
        vehicle=args.vehicle, state_dir=args.state_dir,
        link_timeout=getattr(args, "link_timeout", 3.0),
        turn_radius=getattr(args, "turn_radius", 60.0), margin=getattr(args, "margin", 20.0),
        standoff=getattr(args, "standoff", 50.0), laser_range=getattr(args, "laser_range", 120.0),
        altitude=getattr(args, "altitude", None), start=getattr(args, "start", False),
        exit_when_done=getattr(args, "exit_when_done", False))


def main(args) -> int:
    cfg = config_from_args(args)
    svc = Service(cfg)
    svc.prepare()
    return asyncio.run(svc.run())


# ----------------------------------------------------------------------------
# geodesy (pymap3d) at the origin
# ----------------------------------------------------------------------------

def enu_to_latlon(xy, origin):
    """(N, 2) ENU m about ``origin`` (lat, lon, alt) -> (N, 2) lat, lon degrees."""
    import pymap3d

    xy = np.asarray(xy, float).reshape(-1, 2)
    lat, lon, _ = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)), *origin)
    return np.column_stack([lat, lon])


def latlon_to_enu(ll, origin):
    """(N, 2) lat, lon degrees -> (N, 2) ENU m about ``origin``."""
    import pymap3d

    ll = np.asarray(ll, float).reshape(-1, 2)
    e, n, _ = pymap3d.geodetic2enu(ll[:, 0], ll[:, 1], np.full(len(ll), origin[2]), *origin)
    return np.column_stack([e, n])


# ----------------------------------------------------------------------------
# the service
# ----------------------------------------------------------------------------

class Service:
    """The live service. ``prepare()`` validates inputs (CliError), ``run()`` flies.

    Attributes the demo reads while it runs: ``t`` (sim s), ``counts``,
    ``latencies`` (wall s, scan arrival -> map on zenoh), ``done``,
    ``last_items``/``last_fences`` (the last upload), ``est`` (the Pipeline).
    """

    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.t = 0.0
        self.done = False
        self.stop_requested = False
        self.counts = {"obstacles_found": 0, "boundaries_closed": 0, "replans": 0, "uploads": 0,
                       "upload_errors": 0, "no_safe_path": 0, "link_lost": 0, "link_back": 0,
                       "mission_reuploads": 0, "telemetry_errors": 0, "maps_published": 0,
                       "fence_uploads": 0, "fence_errors": 0}
        self.latencies: list[float] = []
        self.errors: list[str] = []
        self.events_log: list[dict] = []
        self.route_ll: np.ndarray | None = None     # (N, 2) lat, lon of the route
        self.route: np.ndarray | None = None        # (N, 2) ENU m
        self.route_alt: float | None = None
        self.next_wp = 0
        self.reached: list[dict] = []
        self.mode = "route"
        self.orbit_id: int | None = None
        self.orbit_done_ids: set = set()
        self.last_items: list = []
        self.last_points: np.ndarray | None = None
        self.last_fences: list = []
        self.last_fence_key = None
        self.mission_first = 0
        self.plan_reason = "start"
        self.bus = None
        self.link = None
        self.client = None
        self.est = None
        self.decoder = None
        self.restored = False
        self._state_path: Path | None = None
        self._replan = None  # asyncio.Event, made inside the running loop
        self._orbit = None  # (centre, radius, sim t of the first orbit upload)
        self._orbit_cw = True
        #: a rejoin waiting on the orbit for its planned start (see RELEASE_RADIUS_M)
        self._release: dict | None = None
        self._last_orbit_check = -math.inf
        self._retry_at = None
        self._leave_orbit_at = None
        self._plan_time = 0.0
        self._upload_time = 0.0
        self._last_transfer_end = -math.inf
        self._pool = None
        self._ring_cache: dict = {}
        self._fences_wanted = None
        self._urgent = None
        self._planning = False
        self._pending_events: list = []
        self._map_dirty = False
        self._map_pending_rx: float | None = None
        self._last_map_pub = 0.0
        self._persist_dirty = False
        self._persist_now = False
        self._last_persist = 0.0
        self._last_state_t = -math.inf
        self._last_path_check = -math.inf

    # -- inputs ---------------------------------------------------------------

    def prepare(self) -> None:
        """Check the link URL, the plan, the zenoh config, the state dir; CliError on a bad one."""
        from service.bus import make_config
        from service.link import check_url

        check_url(self.cfg.mavlink)
        if self.cfg.plan:
            self.route_ll, alt = _read_route_from_plan(self.cfg.plan)
            self.route_alt = alt
        self._zenoh_cfg = make_config(self.cfg.zenoh_config, self.cfg.zenoh_connect, self.cfg.zenoh_listen)
        if self.cfg.state_dir:
            d = Path(self.cfg.state_dir)
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CliError(f"--state-dir {d}: {exc.strerror}") from None
            self._state_path = d / "state.json"
        self._make_estimator()
        if self._state_path is not None and self._state_path.exists():
            self._restore()

    def _make_estimator(self, origin=None) -> None:
        from service.pipeline import Pipeline
        from service.telemetry import TelemetryDecoder

        self.est = Pipeline(origin=origin)
        self.decoder = TelemetryDecoder()

    def _restore(self) -> None:
        from mapping import ObstacleMap

        try:
            doc = json.loads(self._state_path.read_text())
            if doc.get("schema") != STATE_SCHEMA:
                raise ValueError(f"schema {doc.get('schema')!r}")
            origin = tuple(doc["origin"]) if doc.get("origin") else None
            self._make_estimator(origin)
            if doc.get("map") is not None:
                _set_map(self.est, ObstacleMap.from_dict(doc["map"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CliError(f"state file {self._state_path}: cannot restore: {exc}") from None
        saved_route = doc.get("route_ll")
        if saved_route and (self.route_ll is None or _same_route(self.route_ll, saved_route)):
            self.route_ll = np.asarray(saved_route, float).reshape(-1, 2)
            self.next_wp = int(doc.get("next_wp", 0))
            self.reached = list(doc.get("reached", []))
            # every waypoint may have been passed during an orbit: complete only
            # once it was reached while following the route
            self.done = bool(doc.get("route_complete", False))
        if self.route_alt is None and doc.get("route_alt") is not None:
            self.route_alt = float(doc["route_alt"])
        self.orbit_done_ids = set(doc.get("orbit_done_ids", []))
        self.counts.update({k: v for k, v in doc.get("counts", {}).items() if k in self.counts})
        self.restored = True
        log.info("restored %d obstacles, route progress %d from %s",
                 len(self.est.map.obstacles), self.next_wp, self._state_path)

    # -- run ------------------------------------------------------------------------

    async def run(self) -> int:
        """Connect, then loop until stopped (or the route is done with exit_when_done)."""
        from service.bus import Bus
        from service.link import MavLink

        loop = asyncio.get_running_loop()
        self._replan = asyncio.Event()
        self._transfer = asyncio.Lock()
        self._urgent = asyncio.Event()  # an obstacle was found: orbit before anything else
        self._link_events: asyncio.Queue = asyncio.Queue(maxsize=100)

        def on_link_event(kind, info):
            def put():
                try:
                    self._link_events.put_nowait((kind, info))
                except asyncio.QueueFull:
                    pass
            try:
                loop.call_soon_threadsafe(put)
            except RuntimeError:
                pass

        self.bus = Bus(self.cfg.vehicle, self._zenoh_cfg)
        # planning is pure CPU: a worker process gives it the other core instead
        # of a thread fighting the telemetry loop for the GIL
        import concurrent.futures as cf
        import multiprocessing as mp

        self._pool = cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                                            initializer=_worker_init, initargs=(os.getpid(),))
        warm = loop.run_in_executor(self._pool, _warm_up)
        self.link = MavLink(self.cfg.mavlink, heartbeat_timeout=self.cfg.link_timeout,
                            queue_size=self.cfg.queue_size, on_event=on_link_event)
        try:
            await self.link.start()
            try:
                info = await self.link.wait_heartbeat(self.cfg.connect_timeout)
                system = await self.link.autopilot(self.cfg.connect_timeout)
            except TimeoutError as exc:
                raise CliError(str(exc)) from None
            from service.missions import MissionClient

            self.client = MissionClient(system, info)
            log.info("autopilot family %s, vehicle type %d", info.family, info.vehicle_type)
            if self.restored:
                self._publish_map(force=True)
            await self._initial_route()
            self._fences_wanted = asyncio.Event()
            # one transfer at a time on the link: autopilots (and the stub) run one
            # mission-protocol transfer per link, a second one breaks the first
            tasks = [asyncio.create_task(self._planner()), asyncio.create_task(self._fencer())]
            try:
                await self._loop()
            finally:
                for task in tasks:
                    task.cancel()
                    try:
                        await task
                    except (asyncio.CancelledError, Exception):  # noqa: BLE001
                        pass
            self._persist(force=True)
        finally:
            if self.link is not None:
                await self.link.close()
            if self.bus is not None:
                self.bus.close()
            if not warm.done():
                warm.cancel()
            self._pool.shutdown(wait=False, cancel_futures=True)
        return 0

    async def _initial_route(self) -> None:
        """The route: the --plan file, the saved state, or the mission on the autopilot."""
        from service.missions import route_from_items

        if self.route_ll is None:
            try:
                items = await self.client.download()
            except Exception as exc:  # noqa: BLE001 - MAVSDK raises its own errors
                raise CliError(f"cannot download the mission from {self.cfg.mavlink}: {exc}") from None
            route = route_from_items(items, self.client.info.autopilot)
            if not route:
                raise CliError("no --plan given and the autopilot has no mission to fly")
            self.route_ll = np.array([[r[0], r[1]] for r in route])
            self.route_alt = route[0][2]
            log.info("route: %d waypoints from the autopilot's mission", len(route))
        if self.route_alt is None:
            self.route_alt = 100.0

    # -- the main loop -------------------------------------------------------------

    async def _loop(self) -> None:
        link = self.link
        started = False
        while not self.stop_requested:
            await link.wait_telemetry(0.05)
            self._intake(link.drain(DRAIN_BATCH))
            while not self._link_events.empty():
                kind, info = self._link_events.get_nowait()
                await self._on_link_event(kind, info)
            if self.est.origin is not None and self.route is None:
                self.route = latlon_to_enu(self.route_ll, self.est.origin)
                self._replan.set()
            if self.route is not None:
                self._progress()
                if not started and self.cfg.start and (self.last_items or _planning_missing()):
                    started = await self._start_vehicle()
            self._publish_periodic()
            if self.done and self.cfg.exit_when_done:
                break
            if self.cfg.max_sim_time and self.t >= self.cfg.max_sim_time:
                break
            await asyncio.sleep(0)

    def _intake(self, msgs) -> None:
        est, dec = self.est, self.decoder
        v0 = est.map.version
        scan_rx = None
        for m in msgs:
            try:
                sample = dec.convert(m)
            except Exception as exc:  # noqa: BLE001 - absurd input is counted, never fatal
                self.counts["telemetry_errors"] += 1
                log.debug("telemetry %s rejected: %s", m.get_type(), exc)
                continue
            if sample is None:
                continue
            v_before = est.map.version
            try:
                events = est.feed(sample)
            except Exception as exc:  # noqa: BLE001
                self.counts["telemetry_errors"] += 1
                self._error(f"pipeline rejected {type(sample).__name__}: {exc}")
                continue
            self.t = max(self.t, float(getattr(sample, "t", self.t)))
            if est.map.version != v_before and scan_rx is None:
                scan_rx = getattr(m, "_rx_wall", None)
            for ev in events or []:
                self._on_pipeline_event(ev)
        if est.map.version != v0:
            self._map_dirty = True
            self._persist_dirty = True
            if self._map_pending_rx is None and scan_rx is not None:
                self._map_pending_rx = scan_rx

    def _on_pipeline_event(self, ev: dict) -> None:
        kind = ev.get("kind")
        oid = ev.get("obstacle_id", ev.get("id"))
        if kind == "obstacle_found":
            if self._urgent is not None:
                self._urgent.set()
            self.counts["obstacles_found"] += 1
            self._event(ev, f"splinegon: obstacle {oid} found", SEV_NOTICE)
            self._persist_now = True
            self._replan.set()
        elif kind == "boundary_closed":
            self.counts["boundaries_closed"] += 1
            self._event(ev, f"splinegon: obstacle {oid} boundary closed", SEV_NOTICE)
            self._persist_now = True
            if self.mode == "orbit" and self.orbit_id == oid:
                # a fit right at closing can still be off where the boundary was
                # seen last: fly on around it for a while before leaving it
                self._leave_orbit_at = self.t + ORBIT_AFTER_CLOSE_S
            else:
                self._replan.set()
        elif kind == "obstacle_updated":
            pass  # the map publication carries it
        else:
            self._event(ev)

    def _event(self, ev: dict, text: str | None = None, severity: int = SEV_INFO) -> None:
        ev = dict(ev)
        ev.setdefault("t", self.t)
        self.events_log.append(ev)
        self.bus.publish_event(ev)
        if text and self.link is not None:
            self.link.statustext(text, severity)
        log.info("event %s", ev)

    def _error(self, text: str) -> None:
        # MAVSDK errors append every parameter of the failed call: keep the reason
        text = text.split("; params:")[0]
        self.errors.append(text)
        log.warning("%s", text)

    # -- route progress --------------------------------------------------------------

    def _progress(self) -> None:
        pose = self._pose()
        if pose is None:
            return
        x, y = pose[0], pose[1]
        while self.next_wp < len(self.route):
            wx, wy = self.route[self.next_wp]
            if math.hypot(wx - x, wy - y) > self.cfg.reach_radius:
                break
            self.reached.append({"index": self.next_wp, "t": self.t})
            self._event({"kind": "waypoint_reached", "index": self.next_wp})
            self.next_wp += 1
            self._persist_now = True
        if self.next_wp >= len(self.route) and not self.done and self.mode == "route":
            self.done = True
            self._event({"kind": "route_complete"}, "splinegon: route complete", SEV_NOTICE)
            self._persist_now = True
        if self.mode == "orbit" and self.orbit_id is not None:
            self._check_orbit()
        if self._release is not None:
            self._check_release(pose)
        if self._leave_orbit_at is not None and self.t >= self._leave_orbit_at:
            self._leave_orbit_at = None
            self.plan_reason = "boundary_closed"
            self._replan.set()
        if self._retry_at is not None and self.t >= self._retry_at:
            self._retry_at = None
            self.plan_reason = "retry"
            self._replan.set()
        if self.mode == "route" and self.t - self._last_path_check >= PATH_CHECK_PERIOD_S:
            self._last_path_check = self.t
            if self.last_points is not None and self._path_conflicts(pose):
                self.plan_reason = "map_changed"
                self._replan.set()

    def _check_release(self, pose) -> None:
        """Release a held rejoin once the vehicle passes its planned start."""
        rel = self._release
        if rel.get("sending"):
            return
        x, y, heading = float(pose[0]), float(pose[1]), float(pose[2])
        ex, ey, eh = rel["start"]
        ahead = (ex - x) * math.cos(eh) + (ey - y) * math.sin(eh)
        near = (math.hypot(x - ex, y - ey) < RELEASE_RADIUS_M and ahead < RELEASE_AHEAD_M
                and math.cos(heading - eh) > RELEASE_COS)
        k = self._release_index(rel, pose) if near else None
        if k is not None:
            rel["sending"] = True
            asyncio.ensure_future(self._release_hold(rel, rel["seq"] + k - 1))
            return
        if self.t - rel["t"] > rel["max_wait"] and not self._planning:
            # missed it (or its first leg is no longer clear): plan the rejoin anew
            rel["t"] = self.t
            self.plan_reason = "release_missed"
            self._replan.set()

    def _release_index(self, rel: dict, pose) -> int | None:
        """Index into ``rel["points"]`` (points[0] is the planned start) of the
        route point to release the vehicle onto: the first one still ahead of
        where the vehicle will be when the set-current lands (RELEASE_LEAD_S),
        with the legs from the vehicle to it and on clear of every obstacle;
        None if there is none. Released onto a point it had already passed,
        the autopilot turns back for it: measured once in the default world
        at 20x, a full loop that cut through the circle obstacle."""
        pts = rel["points"]
        x, y, heading = float(pose[0]), float(pose[1]), float(pose[2])
        ch, sh = math.cos(heading), math.sin(heading)
        lead = RELEASE_LEAD_S * max(self._speed(), 1.0)
        px, py = x + lead * ch, y + lead * sh
        for k in range(1, len(pts)):
            if (pts[k][0] - px) * ch + (pts[k][1] - py) * sh > 0.0:
                legs = np.vstack([pts[:1], pts[k:]])
                if self._first_leg_clear(legs, rel["obstacles"], self.cfg.margin):
                    return k
                return None
        return None

    async def _release_hold(self, rel: dict, seq: int | None = None) -> None:
        seq = rel["seq"] if seq is None else int(seq)
        try:
            await self.client.set_current(seq)
        except Exception as exc:  # noqa: BLE001 - try again on the next pass
            rel["sending"] = False
            self._error(f"release onto the route failed: {exc}")
            return
        if self._release is rel:
            self._release = None
            self._orbit = None
            self.counts["releases"] = self.counts.get("releases", 0) + 1
            self._event({"kind": "released", "seq": seq})

    def _obstacle(self, oid):
        return next((o for o in self.est.map.obstacles if o.id == oid), None)

    def orbit_circle(self, o, pose, first_contact: bool = False) -> tuple[np.ndarray, float, bool]:
        """(centre ENU m, radius m, clockwise) of the circle to orbit obstacle ``o`` on.

        Centre: the mapper's centre of the obstacle; radius: its farthest
        mapped point plus the standoff, plus a pad for the side not yet seen,
        never tighter than ORBIT_MIN_RADIUS_FACTOR turn radii; the sense is the
        one the vehicle is already turning in about that centre.
        """
        c = np.asarray(o.center, float)
        ring = np.asarray(o.ring(1.0), float).reshape(-1, 2)
        rmax = float(np.max(np.hypot(ring[:, 0] - c[0], ring[:, 1] - c[1]))) if len(ring) else 0.0
        pad = ORBIT_UNSEEN_PAD_M * (1.0 - float(np.clip(o.coverage, 0.0, 1.0)))
        r = max(ORBIT_MIN_RADIUS_FACTOR * self.cfg.turn_radius, rmax + self.cfg.standoff + pad)
        if first_contact:
            # seen from one side only, the centre estimate sits near the seen arc:
            # put the circle through the vehicle instead, its centre r away along
            # the line of sight, so the far side of the circle lies beyond the
            # part of the obstacle not seen yet
            p = np.asarray(pose[:2], float)
            los = c - p
            d = float(np.hypot(*los))
            if d > 1e-6:
                r = max(r, d)
                c = p + los / d * r
        hx, hy = math.cos(pose[2]), math.sin(pose[2])
        dx, dy = c[0] - pose[0], c[1] - pose[1]
        clockwise = (hx * dy - hy * dx) < 0  # centre on the right of the heading
        return c, r, clockwise

    def _check_orbit(self) -> None:
        if self.t - self._last_orbit_check < ORBIT_CHECK_PERIOD_S:
            return
        self._last_orbit_check = self.t
        o = self._obstacle(self.orbit_id)
        pose = self._pose()
        if o is None or o.closed or pose is None or self._orbit is None:
            return
        c, r, _cw = self.orbit_circle(o, pose)
        c0, r0, t0 = self._orbit
        ring = np.asarray(o.ring(1.0), float).reshape(-1, 2)
        # how close the circle being flown now passes to what is mapped of the obstacle
        gap = float(np.min(np.abs(np.hypot(ring[:, 0] - c0[0], ring[:, 1] - c0[1]) - r0))) if len(ring) else np.inf
        inside = bool(len(ring)) and bool(np.any(np.hypot(ring[:, 0] - c0[0], ring[:, 1] - c0[1]) > r0))
        lap = 2 * math.pi * r / max(1.0, self._speed())
        if self.t - t0 > MAX_LAPS * lap:
            # give up closing it; it stays mapped and avoided
            self.orbit_done_ids.add(self.orbit_id)
            self._event({"kind": "orbit_abandoned", "obstacle_id": self.orbit_id},
                        f"splinegon: obstacle {self.orbit_id} not closed", SEV_WARNING)
            self.plan_reason = "orbit_abandoned"
            self._replan.set()
        elif inside or gap < ORBIT_MIN_GAP * self.cfg.standoff:
            self.plan_reason = "orbit_grew"      # the obstacle reaches towards the circle
            self._replan.set()
        elif float(np.hypot(*(c - c0))) > ORBIT_CHANGE_M or abs(r - r0) > ORBIT_CHANGE_M:
            self.plan_reason = "orbit_refined"   # enough seen for a circle about its centre
            self._replan.set()

    def _speed(self) -> float:
        try:
            st = self.est.state()
            return float(math.hypot(st.get("vx") or 0.0, st.get("vy") or 0.0))
        except Exception:  # noqa: BLE001
            return 0.0

    def _pose(self):
        try:
            p = self.est.pose()
        except Exception:  # noqa: BLE001 - no fix yet
            return None
        if p is None or not np.all(np.isfinite(np.asarray(p[:3], float))):
            return None
        return p

    def _rings(self, closed_only: bool = False) -> list:
        """(N, 2) ENU rings of the mapped obstacles (the mapper's best estimate)."""
        out = []
        cache = {}
        for o in self.est.map.obstacles:
            if closed_only and (not o.closed or o.splinegon is None):
                continue
            key = (o.id, id(o.splinegon)) if o.splinegon is not None else None
            ring = self._ring_cache.get(key) if key is not None else None
            if ring is None:
                ring = np.asarray(o.ring(0.5), float).reshape(-1, 2)
            if key is not None:
                cache[key] = ring
            if len(ring) >= 3:
                out.append((o, ring))
        if not closed_only:
            self._ring_cache = cache
        return out

    def _path_conflicts(self, pose) -> bool:
        """Whether the rest of the flown mission now passes closer than the margin to a mapped obstacle."""
        from shapely.geometry import LineString, Polygon

        pts = self.last_points
        if pts is None or len(pts) < 2:
            return False
        cur = self.link.mission_current
        k = max(0, (cur - self.mission_first) if cur is not None else 0)
        rest = pts[max(0, k):]  # pts[0] is the plan's start, item `first` is pts[1]
        if len(rest) < 2:
            return False
        line = LineString(rest)
        for _o, ring in self._rings():
            if len(ring) >= 3 and line.distance(Polygon(ring)) < 0.9 * self.cfg.margin:
                return True
        return False

    # -- planning and upload ----------------------------------------------------------

    async def _planner(self) -> None:
        if _planning_missing():
            self._error(f"planner unavailable ({_planning_missing()}): flying the autopilot's mission as is")
            return
        while True:
            await self._replan.wait()
            self._replan.clear()
            if self.route is None or self.est.origin is None or self._pose() is None:
                await asyncio.sleep(0.05)
                self._replan.set()
                continue
            if not self.link.connected:
                await asyncio.sleep(0.05)
                self._replan.set()
                continue
            try:
                self._planning = True
                await self._plan_and_upload()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - a failed plan keeps the old mission
                self._error(f"planning/upload failed: {type(exc).__name__}: {exc}")
                log.debug("planner failure", exc_info=True)
                await asyncio.sleep(0.5)
                self._replan.set()
            finally:
                self._planning = False

    def _choose_mode(self):
        """Orbit the nearest obstacle that is found but not closed, else follow the route."""
        pose = self._pose()
        cur = self._obstacle(self.orbit_id) if self.mode == "orbit" else None
        if cur is not None and cur.id not in self.orbit_done_ids and (
                not cur.closed or self._leave_orbit_at is not None):
            return "orbit", cur, None
        best = None
        for o in self.est.map.obstacles:
            if o.closed or o.id in self.orbit_done_ids:
                continue
            ring = np.asarray(o.ring(1.0), float).reshape(-1, 2)
            if len(ring) == 0:
                continue
            d = float(np.min(np.hypot(ring[:, 0] - pose[0], ring[:, 1] - pose[1])))
            if best is None or d < best[0]:
                best = (d, o, ring)
        if best is not None:
            return "orbit", best[1], best[2]
        return "route", None, None

    async def _plan_and_upload(self) -> None:
        planning = PLANNING

        pose = self._pose()
        x, y, heading = float(pose[0]), float(pose[1]), float(pose[2])
        st = self.est.state()
        vx, vy = float(st.get("vx") or 0.0), float(st.get("vy") or 0.0)
        start = self._projected_start(x, y, heading, vx, vy)
        mode, target, _ring = self._choose_mode()
        cfg = self.cfg
        reason = self.plan_reason
        self.plan_reason = "map_changed"
        if mode == "orbit":
            await self._upload_orbit(target, pose, reason)
            return
        left = self.orbit_id if self.mode in ("orbit", "hold") else None
        held = (left is not None or self._release is not None) and self._orbit is not None
        rings = self._rings()
        obstacles = [r for _o, r in rings]
        # the margin is for the true track: add the map's own bound and what the
        # autopilot's tracking of the sampled path may cut off
        bounds = [float(o.bound_m) for o, _r in rings if math.isfinite(o.bound_m) and o.closed]
        plan_margin = cfg.margin + TRACKING_ALLOWANCE_M + (max(bounds) if bounds else 0.0)
        waypoints = self.route[self.next_wp:]
        if len(waypoints) == 0:
            self.mode, self.orbit_id = "route", None
            return

        t_plan = self.t
        self._urgent.clear()
        fut = asyncio.get_running_loop().run_in_executor(
            self._pool, plan_route_job, start, np.asarray(waypoints, float), obstacles,
            cfg.turn_radius, plan_margin, cfg.sagitta)
        urgent = asyncio.ensure_future(self._urgent.wait())
        await asyncio.wait([fut, urgent], return_when=asyncio.FIRST_COMPLETED)
        urgent.cancel()
        if not fut.done():
            # a new obstacle while planning: it is orbited first, this plan is moot
            fut.add_done_callback(lambda f: f.exception() if not f.cancelled() else None)
            return
        try:
            route, points = fut.result()
        except planning.NoSafePath as exc:
            self.counts["no_safe_path"] += 1
            self._event({"kind": "no_safe_path", "reason": str(exc),
                         "details": {k: v for k, v in (getattr(exc, "details", None) or {}).items()
                                     if isinstance(v, (int, float, str))}},
                        "splinegon: no safe path", SEV_WARNING)
            # circle the nearest obstacle clear of it (a loiter keeps the standoff
            # whatever the planner thinks) and try again a little later
            self._retry_at = self.t + NO_PATH_RETRY_S
            near = self._nearest_obstacle(pose)
            if near is not None and not (self.mode == "hold" and self.orbit_id == near.id):
                await self._upload_orbit(near, pose, "no_safe_path", mode="hold")
            return
        self._plan_time = 0.5 * self._plan_time + 0.5 * max(0.0, self.t - t_plan)
        if held:
            await self._upload_held_rejoin(route, points, obstacles, start, left, reason)
            return
        if not self._first_leg_clear(points, obstacles, cfg.margin):
            # the vehicle moved on while we planned: from where it is now the
            # first leg would cut an obstacle; plan again from here
            self.counts["stale_plans"] = self.counts.get("stale_plans", 0) + 1
            self.plan_reason = "stale"
            self._replan.set()
            return
        self.mode, self.orbit_id, self._orbit = "route", None, None
        self._release = None
        if left is not None:
            self._event({"kind": "rejoin_route", "obstacle_id": left})
        self.counts["replans"] += 1
        dropped = (getattr(route, "meta", None) or {}).get("dropped") or []
        for i in dropped:
            self._event({"kind": "waypoint_dropped", "index": int(self.next_wp + i)})
        items = PLANNING.mission_items(points[1:], self.est.origin, self.route_alt,
                                       acceptance_radius=cfg.acceptance, home=self._home())
        if await self._upload(items, points, route, reason,
                              check=lambda: self._first_leg_clear(points, obstacles, cfg.margin)):
            self._fences_wanted.set()

    async def _upload_held_rejoin(self, route, points, obstacles, start, left, reason) -> None:
        """Upload [home], the orbit's loiter (current), then the route planned
        from ``start`` on the orbit; the release happens in ``_check_release``."""
        import dataclasses as dc

        cfg = self.cfg
        c, r, _t0 = self._orbit
        first = 1 if self.client.home_item else 0
        loiter = PLANNING.mission_items(np.asarray(c, float)[None, :], self.est.origin, self.route_alt,
                                        acceptance_radius=cfg.acceptance, home=self._home())[-1]
        loiter = dc.replace(loiter, command=MAV_CMD_NAV_LOITER_UNLIM, param2=0.0,
                            param3=float(r if self._orbit_cw else -r))
        route_items = PLANNING.mission_items(points[1:], self.est.origin, self.route_alt,
                                             acceptance_radius=cfg.acceptance, home=self._home())
        items = list(route_items[:first]) + [loiter] + list(route_items[first:])
        self.mode, self.orbit_id = "route", None
        if left is not None:
            self._event({"kind": "rejoin_route", "obstacle_id": left})
        self.counts["replans"] += 1
        dropped = (getattr(route, "meta", None) or {}).get("dropped") or []
        for i in dropped:
            self._event({"kind": "waypoint_dropped", "index": int(self.next_wp + i)})
        # the loiter item stands at the planned start in the flown geometry
        shown = np.vstack([points[:1], points])
        self._release = None
        if await self._upload(items, shown, route, reason):
            lap = 2 * math.pi * r / max(1.0, self._speed())
            self._release = {"start": tuple(float(v) for v in start), "points": points,
                             "obstacles": obstacles, "seq": first + 1, "t": self.t,
                             "max_wait": RELEASE_MAX_LAPS * lap, "sending": False}
            self._fences_wanted.set()

    def _projected_start(self, x, y, heading, vx, vy):
        """Where the vehicle will be when the plan reaches the autopilot (ENU m, rad).

        Lead time: PLAN_LEAD_S, or 1.2x the recent planning plus upload time
        (sim s; at 25x real time a 30-item upload takes ~8 sim s). On a
        loiter circle the projection follows the circle, else the velocity.
        """
        lead = min(PLAN_LEAD_MAX_S, max(PLAN_LEAD_S, 1.2 * (self._plan_time + self._upload_time)))
        v = math.hypot(vx, vy)
        if (self.mode in ("orbit", "hold") or self._release is not None) and self._orbit is not None and v > 1.0:
            (cx, cy), r, _t0 = self._orbit
            ang = math.atan2(y - cy, x - cx)
            # the sense of the circle from the heading: tangent CCW is ang + pi/2
            ccw = math.cos(heading - (ang + math.pi / 2)) > 0
            d = (v * lead / max(r, 1.0)) * (1 if ccw else -1)
            a2 = ang + d
            return (cx + r * math.cos(a2), cy + r * math.sin(a2), a2 + (math.pi / 2 if ccw else -math.pi / 2))
        return (x + vx * lead, y + vy * lead, heading)

    def _first_leg_clear(self, points, rings, margin) -> bool:
        """Whether the straight legs from the vehicle's position now to the first
        two mission points keep ``margin`` from every mapped obstacle."""
        from shapely.geometry import LineString, Polygon

        pose = self._pose()
        if pose is None or len(points) < 2:
            return True
        legs = LineString(np.vstack([[pose[0], pose[1]], points[1:3]]))
        return all(len(r) < 3 or legs.distance(Polygon(r)) >= margin for r in rings)

    def _home(self):
        """Item 0 for ArduPilot (home: the map origin), None for PX4."""
        o = self.est.origin
        return (o[0], o[1], o[2]) if self.client.home_item else None

    def _nearest_obstacle(self, pose):
        best = None
        for o, ring in self._rings():
            d = float(np.min(np.hypot(ring[:, 0] - pose[0], ring[:, 1] - pose[1])))
            if best is None or d < best[0]:
                best = (d, o)
        return best[1] if best is not None else None

    async def _upload_orbit(self, o, pose, reason: str, mode: str = "orbit") -> None:
        """Circle obstacle ``o`` with a LOITER_UNLIM until its boundary closes
        (``mode="orbit"``) or until a safe route is found (``mode="hold"``)."""
        import dataclasses as dc

        first_orbit = self.mode != mode or self.orbit_id != o.id
        c, r, clockwise = self.orbit_circle(o, pose)
        items = PLANNING.mission_items(c[None, :], self.est.origin, self.route_alt,
                                       acceptance_radius=self.cfg.acceptance, home=self._home())
        # MAV_CMD_NAV_LOITER_UNLIM: param3 radius m, positive clockwise (ArduPilot and PX4)
        items[-1] = dc.replace(items[-1], command=MAV_CMD_NAV_LOITER_UNLIM, param2=0.0,
                               param3=float(r if clockwise else -r))
        ang = np.linspace(0.0, 2 * math.pi, 73)
        circle = np.column_stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)])
        self.mode, self.orbit_id = mode, o.id
        self.counts["replans"] += 1
        ok = await self._upload(items, np.vstack([[pose[0], pose[1]], circle]), None, reason)
        if ok:
            self._orbit = (c, r, self.t if first_orbit or self._orbit is None else self._orbit[2])
            self._orbit_cw = bool(clockwise)
            self._release = None

    async def _upload(self, items, points: np.ndarray, route, reason: str, check=None) -> bool:
        first = 1 if self.client.home_item else 0
        try:
            async with self._transfer:
                if check is not None and not check():
                    # the link was busy and the vehicle flew on: this plan is stale
                    self.counts["stale_plans"] = self.counts.get("stale_plans", 0) + 1
                    self.plan_reason = "stale"
                    self._replan.set()
                    return False
                await self._settle()
                t_up = self.t
                try:
                    await self.client.upload(items)
                finally:
                    self._transfer_done()
                await self.client.set_current(first)
                self._upload_time = 0.5 * self._upload_time + 0.5 * max(0.0, self.t - t_up)
        except Exception as exc:  # noqa: BLE001
            self.counts["upload_errors"] += 1
            self._error(f"mission upload failed: {exc}")
            self._replan.set()
            return False
        self.counts["uploads"] += 1
        self.link.mission_current = None  # the old mission's index means nothing now
        self.last_items = items
        self.last_points = points
        self.mission_first = first
        self._persist_now = True
        kind = "orbit" if self.mode == "orbit" else "replan"
        text = (f"splinegon: orbit obstacle {self.orbit_id}" if self.mode == "orbit"
                else f"splinegon: replan ({reason})")
        self._event({"kind": kind, "reason": reason, "items": len(items), "obstacle_id": self.orbit_id},
                    text, SEV_INFO)
        self.bus.publish_mission(self._mission_doc(items, points, route))
        return True

    def _mission_doc(self, items, points, route) -> dict:
        ll = enu_to_latlon(points, self.est.origin) if len(points) else np.zeros((0, 2))
        paths = []
        for p in getattr(route, "paths", []) or []:
            word = getattr(p, "word", None)
            segs = getattr(p, "segments", None)
            paths.append({"word": word, "segments": list(np.asarray(segs, float).tolist()) if segs is not None else None,
                          "length": float(getattr(p, "length", float("nan")))})
        return {"t": self.t, "vehicle": self.cfg.vehicle, "mode": self.mode, "orbit_id": self.orbit_id,
                "items": [{"seq": i, "command": int(getattr(it, "command", 16)),
                           "lat": int(getattr(it, "x", 0)) * 1e-7, "lon": int(getattr(it, "y", 0)) * 1e-7,
                           "alt": float(getattr(it, "z", 0.0))} for i, it in enumerate(items)],
                "plan": {"points": np.asarray(points).tolist(), "latlon": ll.tolist(),
                         "length": float(getattr(route, "length", float("nan"))), "paths": paths}}

    def fence_rings_enu(self) -> list:
        """Exclusion polygons: each closed obstacle's splinegon inflated by the margin, ENU m."""
        out = []
        for _o, ring in self._rings(closed_only=True):
            out.append(fence_polygon(ring, self.cfg.margin))
        return out

    async def _settle(self) -> None:
        """Inside the transfer lock: let the previous transfer's repeated final
        MISSION_ACKs pass before a new transfer starts (see ACK_SETTLE_S)."""
        wait = self._last_transfer_end + ACK_SETTLE_S - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)

    def _transfer_done(self) -> None:
        self._last_transfer_end = time.monotonic()

    async def _fencer(self) -> None:
        """Fence uploads in their own task: a slow fence never holds up a mission."""
        while True:
            await self._fences_wanted.wait()
            self._fences_wanted.clear()
            # missions first: a fence transfer holds the link for a while, so it
            # waits until no plan is pending and no mapped obstacle is still open
            while (self._replan.is_set() or self._planning or self.mode != "route"
                   or any(not o.closed for o in self.est.map.obstacles)):
                await asyncio.sleep(0.05)
            if self.link.connected and self.est.origin is not None:
                await self._upload_fences()

    async def _upload_fences(self) -> None:
        rings = self.fence_rings_enu()
        key = tuple((len(r), round(float(r[:, 0].sum()), 0), round(float(r[:, 1].sum()), 0)) for r in rings)
        if key == self.last_fence_key or (not rings and self.last_fence_key is None):
            return
        polys = [enu_to_latlon(r, self.est.origin).tolist() for r in rings]
        try:
            async with self._transfer:
                await self._settle()
                try:
                    await self.client.upload_fences(polys)
                finally:
                    self._transfer_done()
        except Exception as exc:  # noqa: BLE001
            self.counts["fence_errors"] += 1
            self._error(f"geofence upload failed: {exc}")
            return
        self.counts["fence_uploads"] += 1
        self.counts["fence_polygons"] = len(rings)
        self.last_fence_key = key
        self.last_fences = rings

    async def _start_vehicle(self) -> bool:
        """Arm and start the mission (``--start``); True once done or not needed."""
        hb = self.link.heartbeat
        try:
            if hb is None or not hb.armed:
                await self.client.arm()
            await self.client.start_mission()
            if self.last_items:
                await self.client.set_current(self.mission_first)
        except Exception as exc:  # noqa: BLE001
            self._error(f"cannot start the mission: {exc}")
            await asyncio.sleep(0.5)
            return False
        self._event({"kind": "mission_started"}, "splinegon: mission started", SEV_NOTICE)
        return True

    # -- link loss --------------------------------------------------------------------

    async def _on_link_event(self, kind: str, info: dict) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self._event({"kind": kind, **info}, None)
        if kind == "link_back":
            self.link.statustext("splinegon: link back", SEV_NOTICE)
            await self._recheck_mission()

    async def _recheck_mission(self) -> None:
        """After a link loss: re-upload the mission if the autopilot's differs from ours."""
        from service.missions import items_equal, to_mavsdk, from_mavsdk

        if not self.last_items:
            return
        try:
            async with self._transfer:
                await self._settle()
                try:
                    theirs = await self.client.download()
                finally:
                    self._transfer_done()
        except Exception as exc:  # noqa: BLE001
            self._error(f"mission re-check failed: {exc}")
            self._replan.set()
            return
        ours = from_mavsdk(to_mavsdk(self.last_items))
        if not items_equal(ours, theirs, self.client.info.autopilot):
            self.counts["mission_reuploads"] += 1
            self._event({"kind": "mission_differs"}, "splinegon: mission differs, re-uploading", SEV_WARNING)
            self.plan_reason = "link_back"
            self._replan.set()
        else:
            # the vehicle flew on while we were away: a fresh plan from where it is
            self.plan_reason = "link_back"
            self._replan.set()

    # -- zenoh and persistence -----------------------------------------------------------

    def map_document(self) -> dict:
        from mapping import map_document

        origin = self.est.origin or (0.0, 0.0, 0.0)
        return map_document(self.est.map.obstacles, origin=tuple(origin), vehicle=self.cfg.vehicle, t=self.t)

    def _publish_map(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (not self._map_dirty or now - self._last_map_pub < MAP_INTERVAL_S):
            return
        self.bus.publish_map(self.map_document())
        self.counts["maps_published"] += 1
        done = time.monotonic()
        if self._map_pending_rx is not None:
            self.latencies.append(done - self._map_pending_rx)
            self._map_pending_rx = None
        self._map_dirty = False
        self._last_map_pub = done

    def _publish_periodic(self) -> None:
        self._publish_map()
        if self.t - self._last_state_t >= STATE_PERIOD_S and self.est.origin is not None:
            self._last_state_t = self.t
            try:
                st = dict(self.est.state())
            except Exception:  # noqa: BLE001 - no estimate yet
                st = None
            if st is not None:
                st.update(mode=self.mode, next_wp=self.next_wp, route_complete=self.done,
                          link=self.link.connected,
                          dropped=self.link.stats.dropped, bad_frames=self.link.stats.bad_frames)
                self.bus.publish_state(st)
        now = time.monotonic()
        if self._persist_now or (self._persist_dirty and now - self._last_persist >= PERSIST_INTERVAL_S):
            self._persist()

    def state_document(self) -> dict:
        return {"schema": STATE_SCHEMA, "t": self.t,
                "origin": list(self.est.origin) if self.est.origin is not None else None,
                "map": self.est.map.to_dict(),
                "route_ll": self.route_ll.tolist() if self.route_ll is not None else None,
                "route_alt": self.route_alt, "next_wp": self.next_wp, "reached": self.reached,
                "route_complete": self.done, "mode": self.mode, "orbit_id": self.orbit_id,
                "orbit_done_ids": sorted(self.orbit_done_ids), "counts": self.counts}

    def _persist(self, force: bool = False) -> None:
        if self._state_path is None:
            return
        from mapping import atomic_write_text
        from service.bus import dumps

        try:
            atomic_write_text(self._state_path, dumps(self.state_document()).decode())
        except OSError as exc:
            self._error(f"cannot write {self._state_path}: {exc}")
        self._persist_now = False
        self._persist_dirty = False
        self._last_persist = time.monotonic()


# ----------------------------------------------------------------------------
# helpers that adapt to the other parts
# ----------------------------------------------------------------------------

def fence_polygon(ring, margin: float, max_vertices: int = FENCE_MAX_VERTICES) -> np.ndarray:
    """An exclusion polygon (K, 2) ENU m, K = ``max_vertices``, containing every
    point within ``margin`` of ``ring`` (an obstacle boundary, ENU m).

    Each fence vertex is one item of the fence transfer and a transfer holds
    the link, so the fence is a K-gon: the half-planes of the ring's support
    function in K evenly spaced directions, each pushed out by ``margin``
    (a K-gon circumscribing the convex hull of the inflated obstacle).
    """
    pts = np.asarray(ring, float).reshape(-1, 2)
    k = int(max_vertices)
    ang = np.arange(k) * (2 * math.pi / k)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    h = (pts @ u.T).max(axis=0) + float(margin)     # support function + margin
    out = np.empty((k, 2))
    for i in range(k):
        j = (i + 1) % k
        a = np.array([u[i], u[j]])
        out[i] = np.linalg.solve(a, [h[i], h[j]])    # corner of half-planes i and i+1
    return out


def _worker_init(parent_pid: int) -> None:
    """Planner worker start-up: die with the service, even when it is SIGKILLed
    (a pool worker otherwise lives on, orphaned, blocked on its queue)."""
    import signal
    import threading

    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(0)
            time.sleep(1.0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm_up() -> bool:
    """Import the planner in the worker process before it is needed."""
    _ = PLANNING.plan_safe_path, PLANNING.sample_route
    return True


def plan_route_job(start, waypoints, obstacles, radius, margin, sagitta):
    """Worker-process job: a safe route and its sampled points (ENU m).

    Returns (route, points (M, 2)); raises NoSafePath like plan_safe_path.
    """
    route = PLANNING.plan_safe_path(start, waypoints, obstacles, radius, margin,
                                    drop_blocked_waypoints=True)
    sampled = PLANNING.sample_route(route, sagitta_tol=sagitta)
    return route, np.asarray(sampled.points, float)


_PLANNING_API = ("plan_safe_path", "sample_route", "mission_items", "NoSafePath")


_PLANNING_HOMES = {"plan_safe_path": "avoid", "NoSafePath": "avoid", "sample_route": "mission",
                   "mission_items": "mission", "orbit": "orbit", "read_plan": "qgc_plan",
                   "write_plan": "qgc_plan", "path_lengths": "dubins"}


class _PlanningApi:
    """``service.planning``'s names, taken from the package or, while its
    ``__init__`` does not export them yet, from the submodule that defines them."""

    def __getattr__(self, name):
        import importlib

        from service import planning

        if hasattr(planning, name):
            return getattr(planning, name)
        sub = _PLANNING_HOMES.get(name)
        if sub is not None:
            try:
                mod = importlib.import_module(f"service.planning.{sub}")
            except ImportError:
                mod = None
            if mod is not None and hasattr(mod, name):
                return getattr(mod, name)
        raise AttributeError(name)


PLANNING = _PlanningApi()


def _planning_missing() -> str:
    """The names the planner does not (yet) provide, comma-separated; "" when complete."""
    return ", ".join(n for n in _PLANNING_API if not hasattr(PLANNING, n))


def _set_map(est, om) -> None:
    """Put a restored ObstacleMap into the Pipeline."""
    if hasattr(est, "set_map"):
        est.set_map(om)
    else:
        est.map = om


def _same_route(a, b, tol_deg: float = 1e-6) -> bool:
    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol_deg))


def _read_route_from_plan(path: str):
    """The route (lat, lon) and altitude of a QGroundControl .plan; CliError when unusable."""
    planning = PLANNING
    from service.missions import NAV_COMMANDS

    p = Path(path)
    if not p.is_file():
        raise CliError(f"--plan {path}: no such file")
    try:
        plan = planning.read_plan(p)
    except CliError:
        raise
    except Exception as exc:  # noqa: BLE001 - read_plan raises ValueError and friends
        raise CliError(f"--plan {path}: {exc}") from None
    items = getattr(plan, "items", plan)
    ll, alts = [], []
    for it in items:
        cmd = int(getattr(it, "command", 16))
        if cmd not in NAV_COMMANDS:
            continue
        lat, lon = int(getattr(it, "x")) * 1e-7, int(getattr(it, "y")) * 1e-7
        if lat == 0 and lon == 0:
            continue
        ll.append((lat, lon))
        alts.append(float(getattr(it, "z", 100.0)))
    if not ll:
        raise CliError(f"--plan {path}: no waypoints in the mission")
    return np.asarray(ll, float), (alts[0] if alts else None)
