"""``splinegon serve``: the service against a live autopilot, one asyncio loop.

telemetry (link) -> TelemetryDecoder -> Pipeline (EKF + ObstacleMap) ->
guidance (service.guidance: a pure core that says what to fly) -> planning
jobs in a worker process -> the safety gate -> MissionRaw upload + set
current -> exclusion fences for the mapped obstacles; map/state/mission/events
on zenoh; the map and the route progress persisted atomically in
``--state-dir``.

This module is the wiring only: link, bus, persistence, the uploader. What
to fly, and whether a path is safe to send, is decided in service.guidance.

Times: the service's clock is the messages' own (sim seconds when the
autopilot is the stub); only link-loss detection, throttles and latency
figures use the wall clock (``time.monotonic``).

What never stalls the loop: telemetry comes from the link's bounded queue
(drop-oldest, counted), zenoh puts drop under congestion, MAVSDK calls run in
its executor (no MAVSDK subscription is used: MAVSDK's asyncio subscriptions
queue without bound; mission progress comes from pymavlink's MISSION_CURRENT),
planning runs in a worker process, and state files are written at most every
``PERSIST_INTERVAL_S`` wall seconds except on structural map events.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures as cf
import contextlib
import copy
import dataclasses
import faulthandler
import json
import logging
import math
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import numpy as np

from mapping import ObstacleMap, atomic_write_text, map_document
from mapping.mapio import MapRenderer
from service import planner_worker, planning
from service.bringup import BringupError, get_airborne
from service.bus import Bus, dumps, make_config
from service.conventions import (MAV_CMD_NAV_WAYPOINT, MAV_SEVERITY_INFO, MAV_SEVERITY_NOTICE, MAV_SEVERITY_WARNING,
                                 NAV_COMMANDS, e7_to_deg)
from service.errors import CliError
from service.geodesy import enu_to_latlon, latlon_to_enu
from service.guidance import (CommandAction, EventAction, Guidance, GuidanceConfig, MapObstacle, Observation,
                              OrbitMode, PlanAction, PlanResult, UploadAction)
from service.link import MavLink, check_url
from service.missions import AUTOPILOT_ERRORS, MissionClient, from_mavsdk, items_equal, mode_name, route_from_items, to_mavsdk
from service.guidance.peers import is_foreign, resolve_peers
from service.peers import ForeignIds, PeerMaps, foreign_obstacles
from service.pipeline import Pipeline
from service.signing import SigningKeyError, read_signing_key
from service.planning.mission import do_jump, loiter_unlim
from service.streams import prepare_telemetry, request_streams
from service.telemetry import TelemetryDecoder

__all__ = ["main", "extend_parser", "Service", "ServiceConfig", "config_from_args"]

log = logging.getLogger(__name__)

#: wall s between two map publications when the map changes on every scan
MAP_INTERVAL_S = 0.1
#: wall s between two state files when nothing structural changed
PERSIST_INTERVAL_S = 0.5
#: sim s between two state publications (>= 5 Hz: docs/architecture.md, Zenoh keys)
STATE_PERIOD_S = 0.1
#: messages handled per loop turn before zenoh and the planner get their turn
DRAIN_BATCH = 4000
#: vertices per exclusion polygon (each one fence-protocol item)
FENCE_MAX_VERTICES = 8
#: wall s between the end of one transfer and the start of the next: the stub
#: (as a peer on a lossy link may) repeats its final MISSION_ACK about 0.04 s
#: and 0.12 s after an upload, and MAVSDK takes a late ACK of the previous
#: transfer arriving during the next one for a protocol error (seen: uploads
#: 0.1 s apart failed with PROTOCOL_ERROR and held the link for seconds). Past
#: the first repeat is enough: the stub drops the second once the next
#: MISSION_COUNT arrives (0.15 s cost an evasion 1.5 sim s at 10x)
ACK_SETTLE_S = 0.08
#: the same before a geofence transfer, which is never urgent: past the stub's
#: last repeat (0.12 s) with room for a busy loop (geofence uploads answered
#: ERROR in 2 of about 60 suite worlds with the 0.08 s settle)
FENCE_SETTLE_S = 0.3
#: sim s a geofence transfer is assumed to hold the link before one is timed
FENCE_BUSY_MIN_S = 1.0
#: sim s between two guidance ticks: each one snapshots the map (refitting
#: every splinegon that changed) and may check the flown path; at 20x the
#: loop wakes for every few messages, tens of times per sim second
GUIDE_PERIOD_S = 0.2
#: wall s after a MISSION_SET_CURRENT sent unconfirmed before it is checked
SET_CURRENT_CHECK_S = 1.5
#: wall s between two looks at MISSION_CURRENT while it is checked
SET_CURRENT_POLL_S = 0.05
#: uploads whose phases the summary lists
UPLOAD_LOG_MAX = 200
#: recent uploads whose (items, sim s) guidance estimates the next one's time from
UPLOAD_TIMES_KEPT = 12
#: scan ages kept for the timing summary (the newest)
SCAN_AGE_KEEP = 20000
#: environment variable naming a file for one JSON line per uploaded mission
TRACE_ENV = "SPLINEGON_TRACE"
#: ring spacing (m) of the obstacles guidance plans against
RING_SPACING_M = 1.0
#: DO_JUMP repeats of an orbit's lap (the service re-plans long before)
ORBIT_REPEATS = 10
STATE_SCHEMA = "splinegon.state/1"
#: the telemetry that ends the loop's wait at once (service.link.MavLink
#: wake_on): a scan, for the scan -> map latency; the rest (the IMU at 100 Hz
#: in tens of bursts a second) waits for LOOP_WAIT_S or WAKE_BATCH messages
WAKE_ON = frozenset({"OBSTACLE_DISTANCE", "DISTANCE_SENSOR"})
#: wall s the service waits, when it stops, for its tasks to take their cancellation
TASK_CLOSE_S = 5.0
#: wall s the loop waits for telemetry before its turn comes anyway
LOOP_WAIT_S = 0.05
#: wall s between two looks at the other vehicles' maps (each look parses and
#: converts only what changed)
PEER_REFRESH_S = 0.25


#: a shutdown step slower than this (wall s) is logged
SLOW_STEP_S = 1.0
#: how long the service waits at exit for a plan already running in the
#: worker before it stops the worker: the unit's TimeoutStopSec is 10 s, and
#: a niced orbit plan on a busy 2-core machine outlasted it (20 s allowed
#: before, and test_deploy's stop timed out)
POOL_GRACE_S = 2.0
#: ... and for the stopped worker's manager thread after that
POOL_CLOSE_S = 5.0


async def _cancel_all(tasks, timeout_s: float = TASK_CLOSE_S) -> None:
    """Cancel ``tasks`` and wait for them, at most ``timeout_s`` wall s all
    told: a done route ends the process even when a task does not take its
    cancellation (a fleet e2e in CI: a vehicle's service, its route complete,
    sat for 10 minutes with its link still open after leaving its loop)."""
    tasks = [t for t in tasks if not t.done()]
    for task in tasks:
        task.cancel()
    if not tasks:
        return
    _done, stuck = await asyncio.wait(tasks, timeout=timeout_s)
    for task in stuck:
        log.warning("task %s did not stop within %.0f s of its cancellation", task.get_coro(), timeout_s)


@contextlib.contextmanager
def _slow_step(what: str):
    """Log a warning when a shutdown step takes over SLOW_STEP_S wall s: the
    unit gives the whole stop TimeoutStopSec (10 s)."""
    t0 = time.monotonic()
    try:
        yield
    finally:
        took = time.monotonic() - t0
        if took > SLOW_STEP_S:
            log.warning("shutdown: %s took %.1f s", what, took)


async def _close_pool(pool) -> None:
    """Shut the planner's worker down and wait for its manager thread.

    shutdown(wait=False) leaves the manager thread closing its wake-up pipe
    while the interpreter's exit hook writes to it (CPython 3.11: "Exception
    ignored in: <module 'threading'> ... OSError: [Errno 9] Bad file
    descriptor" at exit, seen in a PX4 run); waiting for it closes that race.
    A plan already running is let finish for POOL_GRACE_S, then its worker
    is terminated (what it would return is for a flight that is over)."""
    closing = asyncio.ensure_future(asyncio.to_thread(pool.shutdown, True, cancel_futures=True))
    try:
        await asyncio.wait_for(asyncio.shield(closing), POOL_GRACE_S)
        return
    except TimeoutError:
        pass
    # the executor has no public way to stop a running job before 3.14
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()
    try:
        await asyncio.wait_for(closing, POOL_CLOSE_S)
    except TimeoutError:
        log.warning("the planner worker did not stop within %.0f s", POOL_GRACE_S + POOL_CLOSE_S)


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
    vehicle_turn_radius: float | None = None   # m, the vehicle's tightest turn; None: turn_radius / 1.3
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
    tlog: str | None = None            # append every inbound MAVLink message to this .tlog
    signing_key: str | None = None     # MAVLink 2 signing key file: sign every frame sent
    setup_signing: bool = False        # install that key on the autopilot (SETUP_SIGNING) at connect
    #: the fleet: other vehicles' maps (splinegon/*/map) are avoided, and an
    #: obstacle another vehicle closed is not orbited again when its bound is at
    #: most peer_bound_factor x our typical closed bound (the median of ours, or
    #: peer_typical_bound_m before we closed any)
    ignore_peers: bool = False
    peer_bound_factor: float = 2.0
    peer_typical_bound_m: float = 2.5


#: serve's own flags: (flag, ServiceConfig field, help); type and default come from the field
SERVE_FLAGS = (
    ("--link-timeout", "link_timeout", "wall seconds without an autopilot HEARTBEAT before the link counts as lost"),
    ("--turn-radius", "turn_radius", "planning turn radius, m"),
    ("--vehicle-turn-radius", "vehicle_turn_radius",
     "the vehicle's tightest turn at its bank limit, m, which guidance predicts it flies "
     "(default: the planning radius / 1.3)"),
    ("--margin", "margin", "safety margin around obstacles, m"),
    ("--standoff", "standoff", "orbit distance from a boundary, m"),
    ("--laser-range", "laser_range", "laser maximum range, m"),
    ("--altitude", "altitude", "mission altitude above home, m (default: the route's)"),
    ("--start", "start", "arm the vehicle and start the mission (off: the operator does)"),
    ("--exit-when-done", "exit_when_done", "exit once the route is flown"),
    ("--ignore-peers", "ignore_peers", "do not subscribe to the other vehicles' maps (splinegon/*/map)"),
    ("--peer-bound-factor", "peer_bound_factor",
     "an obstacle another vehicle closed is not orbited again while its bound is at most this times ours"),
)


def extend_parser(p) -> None:
    fields = {f.name: f for f in dataclasses.fields(ServiceConfig)}
    for flag, name, help_ in SERVE_FLAGS:
        default = fields[name].default
        if isinstance(default, bool):
            p.add_argument(flag, dest=name, action="store_true", help=help_)
        else:
            shown = "" if default is None else " (default %(default)s)"
            p.add_argument(flag, dest=name, type=float, default=default, help=help_ + shown)
    p.add_argument("--tlog", metavar="FILE", default=None,
                   help="append every MAVLink message the service receives to FILE (a .tlog that "
                        "`splinegon replay` reads)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key (64 hex digits or a passphrase): sign every frame sent, "
                        "MAVSDK's mission protocol and commands included")
    p.add_argument("--setup-signing", action="store_true",
                   help="install --signing-key on the autopilot with SETUP_SIGNING once connected "
                        "(ArduPilot stores it and then refuses unsigned writes)")


#: serve's numeric flags that may be 0 (the rest must be > 0)
NONNEGATIVE_FIELDS = ("margin",)


def check_numbers(cfg: ServiceConfig) -> None:
    """CliError naming the flag when a number of SERVE_FLAGS is not finite or
    not > 0 (>= 0 for NONNEGATIVE_FIELDS); None leaves the default rule."""
    for flag, name, _h in SERVE_FLAGS:
        v = getattr(cfg, name)
        if v is None or isinstance(v, bool):
            continue
        ok = math.isfinite(v) and (v >= 0.0 if name in NONNEGATIVE_FIELDS else v > 0.0)
        if not ok:
            rule = ">= 0" if name in NONNEGATIVE_FIELDS else "> 0"
            raise CliError(f"{flag} must be a finite number {rule}, got {v!r}")


def config_from_args(args) -> ServiceConfig:
    """A :class:`ServiceConfig` from parsed ``serve`` arguments (a flag not
    parsed keeps the dataclass's default)."""
    own = {name: getattr(args, name) for _flag, name, _h in SERVE_FLAGS if hasattr(args, name)}
    return ServiceConfig(
        mavlink=args.mavlink, plan=args.plan, zenoh_config=args.zenoh_config,
        zenoh_connect=list(args.zenoh_connect or []), zenoh_listen=list(args.zenoh_listen or []),
        vehicle=args.vehicle, state_dir=args.state_dir, tlog=getattr(args, "tlog", None),
        signing_key=getattr(args, "signing_key", None), setup_signing=bool(getattr(args, "setup_signing", False)),
        **own)


def main(args) -> int:
    cfg = config_from_args(args)
    svc = Service(cfg)
    svc.prepare()
    # `kill -USR1 <pid>` writes every thread's stack to stderr: what a
    # service that does not stop is doing
    if hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    return asyncio.run(_serve(svc))


async def _serve(svc: "Service") -> int:
    """``svc.run()``, stopped cleanly by SIGINT (the unit's KillSignal) or
    SIGTERM: the loop ends at its next turn and the service saves its state,
    closes its link, session and worker, and exits 0. Installed whatever the
    process inherited: a shell's background job starts with SIGINT ignored,
    and the service then ignored the unit's stop until systemd killed it
    (test_deploy, run so, timed out). Before the loop runs (connecting,
    taking off) the stop cancels what is awaited."""
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()

    def stop(sig):
        log.info("%s: stopping", signal.Signals(sig).name)
        svc.stop_requested = True
        if not svc.looping:
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop, sig)
        except (NotImplementedError, RuntimeError, ValueError):   # not the main thread, or no such signal here
            pass
    try:
        return await svc.run()
    except asyncio.CancelledError:
        if svc.stop_requested:
            return 0
        raise


# ----------------------------------------------------------------------------
# the service
# ----------------------------------------------------------------------------

class Service:
    """The live service. ``prepare()`` validates inputs (CliError), ``run()`` flies.

    Attributes the demo reads while it runs: ``t`` (sim s), ``counts``,
    ``latencies`` (wall s, scan arrival -> map on zenoh), ``done``, ``mode``,
    ``next_wp``, ``last_items``/``last_fences`` (the last upload), ``est``
    (the Pipeline), ``guidance`` (the core, once the route is known).
    """

    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.t = 0.0
        self.stop_requested = False
        #: the main loop runs (a stop request then ends it at its next turn)
        self.looping = False
        self.counts = {"obstacles_found": 0, "boundaries_closed": 0, "replans": 0, "uploads": 0,
                       "upload_errors": 0, "no_safe_path": 0, "link_lost": 0, "link_back": 0,
                       "mission_reuploads": 0, "telemetry_errors": 0, "maps_published": 0,
                       "fence_uploads": 0, "fence_errors": 0, "upload_refused": 0, "set_current_resent": 0,
                       "link_refused": 0}
        self.latencies: list[float] = []
        self.errors: list[str] = []
        self.events_log: list[dict] = []
        self.route_ll: np.ndarray | None = None     # (N, 2) lat, lon of the route
        self.route: np.ndarray | None = None        # (N, 2) ENU m
        self.route_alt: float | None = None
        self.guidance = None
        self.last_items: list = []
        self.last_points: np.ndarray | None = None
        self.last_fences: list = []
        self.last_fence_key = None
        self.mission_first = 0
        self.bus = None
        self.link = None
        self.client = None
        self.est = None
        self.decoder = None
        self.restored = False
        #: the telemetry streams asked for and what arrives (service.streams)
        self.streams: dict = {}
        self._saved: dict = {}
        self._state_path: Path | None = None
        self._plan_time = 0.0        # sim s, plan issued -> upload landed (EMA)
        self._evade_upload_time = None  # sim s, an evasion's upload sent -> landed (EMA)
        #: (items, sim s sent -> landed) of the recent planned (not evasion)
        #: uploads (Observation.uploads)
        self._upload_times: collections.deque = collections.deque(maxlen=UPLOAD_TIMES_KEPT)
        self._plans: asyncio.Queue | None = None
        self._plan_issued_t = 0.0
        self._guide_t = -math.inf    # sim s of the last guidance tick
        self._guide_now = False      # tick at once (an obstacle found or closed)
        #: (wall s, sim s) each planning job and each upload took: at a speedup
        #: the sim s are what guidance must lead the vehicle by
        #: (scan_age: the newest SCAN_AGE_KEEP only, one per scan would grow without bound in a long flight)
        self.timings: dict = {"plan": [], "upload": [], "transfer": [],
                              "scan_age": collections.deque(maxlen=SCAN_AGE_KEEP)}
        self.upload_log: list = []
        self._last_transfer_end = -math.inf
        self._fence_busy_s = 2.0 * FENCE_BUSY_MIN_S
        self._pool = None
        self._closing = False
        self._ring_cache: dict = {}
        self._fences_wanted = None
        self._map_dirty = False
        #: the map's JSON, each splinegon encoded once (mapping.mapio.MapRenderer)
        self._map_renderer = MapRenderer()
        self._map_pending_rx: float | None = None
        self._last_map_pub = 0.0
        self._persist_dirty = False
        self._persist_now = False
        self._last_persist = 0.0
        self._last_state_t = -math.inf
        #: the other vehicles' maps (service.peers), None with ignore_peers
        self.peers = None
        self._foreign_ids = ForeignIds()
        self._foreign_cache: dict = {}
        self._foreign: list = []
        self._peer_seen = -1
        self._peer_refresh = -math.inf
        self._peer_key = None
        self._peer_view = None
        #: own id -> (vehicle, its id, its bound) of the closed foreign obstacle standing in for it
        self.closed_elsewhere: dict = {}
        #: the ``orbiting`` claim in the last map published
        self._claim_published: tuple = ()

    # -- what the demo and the state report read -------------------------------------

    @property
    def mode(self) -> str:
        return self.guidance.mode.name if self.guidance is not None else "route"

    @property
    def orbit_id(self):
        targets = getattr(self.guidance.mode, "targets", None) if self.guidance is not None else None
        return int(targets[0]) if targets else None

    @property
    def orbiting(self) -> tuple:
        """The own obstacle ids being circumnavigated now, or whose lap is being
        planned (the map's ``orbiting`` claim: other vehicles leave them alone
        meanwhile)."""
        g = self.guidance
        if g is None:
            return ()
        ids = set(g.mode.targets) if isinstance(g.mode, OrbitMode) else set()
        if g.pending is not None and g.pending.kind == "orbit":
            ids.update(g.pending.targets)
        return tuple(sorted(int(i) for i in ids if 0 <= int(i) and not is_foreign(i)))

    @property
    def next_wp(self) -> int:
        return self.guidance.next_wp if self.guidance is not None else int(self._saved.get("next_wp", 0))

    @property
    def done(self) -> bool:
        if self.guidance is None:
            return bool(self._saved.get("route_complete", False))
        return self.guidance.route_complete

    @property
    def reached(self) -> list[dict]:
        if self.guidance is None:
            return list(self._saved.get("reached", []))
        return [{"index": w["index"], "t": w["t"]} for w in self.guidance.waypoint_report()
                if w["state"] == "reached"]

    # -- inputs ---------------------------------------------------------------

    def prepare(self) -> None:
        """Check the link URL, the numbers, the plan, the zenoh config, the state dir; CliError on a bad one."""
        check_url(self.cfg.mavlink)
        check_numbers(self.cfg)
        self._signing_key = None
        if self.cfg.signing_key:
            try:
                self._signing_key = read_signing_key(self.cfg.signing_key)
            except SigningKeyError as exc:
                raise CliError(f"--signing-key: {exc}") from None
        elif self.cfg.setup_signing:
            raise CliError("--setup-signing needs --signing-key FILE")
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
        self.est = Pipeline(origin=origin)
        self.decoder = TelemetryDecoder()

    def _restore(self) -> None:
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
            # every waypoint may have been passed during an orbit: complete only
            # once it was reached while following the route
            self._saved = {"next_wp": int(doc.get("next_wp", 0)), "reached": list(doc.get("reached", [])),
                           "route_complete": bool(doc.get("route_complete", False)),
                           "wp_state": doc.get("waypoint_states"), "mode": doc.get("mode")}
        if self.route_alt is None and doc.get("route_alt") is not None:
            self.route_alt = float(doc["route_alt"])
        self._saved["orbit_done_ids"] = list(doc.get("orbit_done_ids", []))
        self.counts.update({k: v for k, v in doc.get("counts", {}).items() if k in self.counts})
        self.restored = True
        log.info("restored %d obstacles, route progress %d from %s",
                 len(self.est.map.obstacles), self.next_wp, self._state_path)

    def _make_guidance(self) -> None:
        c = self.cfg
        gcfg = GuidanceConfig(turn_radius=c.turn_radius, margin=c.margin, standoff=c.standoff,
                              laser_range=c.laser_range, reach_radius=c.reach_radius, sagitta=c.sagitta,
                              acceptance=c.acceptance, vehicle_turn_radius=c.vehicle_turn_radius)
        self.guidance = Guidance(gcfg, self.route, home=(0.0, 0.0))
        s = self._saved
        if s:
            states = s.get("wp_state")
            if not states:
                # an older state file: the first next_wp waypoints were reached
                states = ["reached" if i < s.get("next_wp", 0) else "pending" for i in range(len(self.route))]
            self.guidance.restore(states, "done" if s.get("route_complete") else s.get("mode"),
                                  s.get("orbit_done_ids", ()))

    # -- run ------------------------------------------------------------------------

    async def run(self) -> int:
        """Connect, then loop until stopped (or the route is done with exit_when_done)."""
        loop = asyncio.get_running_loop()
        self._transfer = asyncio.Lock()
        self._plans = asyncio.Queue()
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
        if not self.cfg.ignore_peers:
            self.peers = PeerMaps(self.bus.session, self.cfg.vehicle)
        # planning is pure CPU: a worker process gives it the other core instead
        # of a thread fighting the telemetry loop for the GIL
        self._pool = cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                                            initializer=planner_worker.init, initargs=(os.getpid(),))
        warm = loop.run_in_executor(self._pool, planner_worker.warm_up)
        self.link = MavLink(self.cfg.mavlink, heartbeat_timeout=self.cfg.link_timeout,
                            queue_size=self.cfg.queue_size, on_event=on_link_event, tlog=self.cfg.tlog,
                            signing_key=self._signing_key, wake_on=WAKE_ON)
        self._tasks: set = set()
        try:
            await self.link.start()
            try:
                info = await self.link.wait_heartbeat(self.cfg.connect_timeout)
                system = await self.link.autopilot(self.cfg.connect_timeout)
            except TimeoutError as exc:
                raise CliError(str(exc)) from None
            self.client = MissionClient(system, info)
            if self.cfg.setup_signing:
                ok = await self.link.setup_signing()
                self._event({"kind": "signing_setup", "ok": ok,
                             **({} if ok else {"reason": "no frame signed with the key came back"})})
            log.info("autopilot family %s, vehicle type %d", info.family, info.vehicle_type)
            if self.restored:
                self._publish_map(force=True)
            await self._initial_route()
            self.streams = {}
            self._tasks.add(asyncio.create_task(prepare_telemetry(self.link, info.family, self.decoder,
                                                                  self.streams)))
            if self.cfg.start:
                try:
                    await get_airborne(self.link, self.client, self.route_alt, event=self._event,
                                       intake=lambda: self._intake(self.link.drain(DRAIN_BATCH)))
                except BringupError as exc:
                    why = self.link.signing_problem()
                    raise CliError(f"{exc}" + (f" ({why})" if why else "")) from None
            self._fences_wanted = asyncio.Event()
            # one transfer at a time on the link: autopilots (and the stub) run one
            # mission-protocol transfer per link, a second one breaks the first
            fencer = asyncio.create_task(self._fencer())
            try:
                await self._loop()
            finally:
                with _slow_step("stopping the tasks"):
                    await _cancel_all([fencer, *self._tasks])
                # also when the loop's task was cancelled
                with _slow_step("saving the state"):
                    self._persist(force=True)
        finally:
            if self.link is not None:
                with _slow_step("closing the link"):
                    await self.link.close()
            if self.peers is not None:
                with _slow_step("closing the peer maps"):
                    self.peers.close()
            if self.bus is not None:
                with _slow_step("closing the zenoh session"):
                    self.bus.close()
            if not warm.done():
                warm.cancel()
            self._closing = True      # a plan cut short at exit is no failure
            with _slow_step("stopping the planner worker"):
                await _close_pool(self._pool)
        return 0

    async def _initial_route(self) -> None:
        """The route: the --plan file, the saved state, or the mission on the autopilot."""
        if self.route_ll is None:
            try:
                items = await self.client.download()
            except AUTOPILOT_ERRORS as exc:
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
        self.looping = True
        while not self.stop_requested:
            wait = LOOP_WAIT_S
            if self._map_dirty:
                # a changed map waiting out MAP_INTERVAL_S goes out when that ends,
                # not at the next scan or LOOP_WAIT_S
                wait = min(wait, max(0.0, self._last_map_pub + MAP_INTERVAL_S - time.monotonic()))
            await link.wait_telemetry(wait)
            self._intake(link.drain(DRAIN_BATCH))
            while not self._link_events.empty():
                kind, info = self._link_events.get_nowait()
                await self._on_link_event(kind, info)
            if self.est.origin is not None and self.route is None:
                self.route = latlon_to_enu(self.route_ll, self.est.origin)
                self._make_guidance()
            if self.guidance is not None:
                self._guide()
                if not started and self.cfg.start and self.last_items:
                    started = await self._start_vehicle()
            self._publish_periodic()
            if self.cfg.exit_when_done and (self.done or (self.guidance is not None and self.guidance.home_reached)):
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
            rx = getattr(m, "_rx_wall", None)
            if rx is not None:
                # how long a scan waited between the socket and the estimator:
                # the vehicle guidance sees is that much older than the real one
                self.timings["scan_age"].append((time.monotonic() - rx, math.nan))
            v_before = est.map.version
            try:
                events = est.feed(sample)
            except Exception as exc:  # noqa: BLE001 - a sample the estimator cannot take is counted, never fatal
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
        if kind in ("obstacle_found", "boundary_closed"):
            self._guide_now = True
        if kind == "obstacle_found":
            self.counts["obstacles_found"] += 1
            self._event(ev, f"splinegon: obstacle {oid} found", MAV_SEVERITY_NOTICE)
            self._persist_now = True
        elif kind == "boundary_closed":
            self.counts["boundaries_closed"] += 1
            self._event(ev, f"splinegon: obstacle {oid} boundary closed", MAV_SEVERITY_NOTICE)
            self._persist_now = True
        elif kind == "obstacle_updated":
            pass  # the map publication carries it
        else:
            self._event(ev)

    def _event(self, ev: dict, text: str | None = None, severity: int = MAV_SEVERITY_INFO) -> None:
        ev = dict(ev)
        ev.setdefault("t", self.t)
        self.events_log.append(ev)
        self.bus.publish_event(ev)
        if text and self.link is not None:
            self.link.statustext(text, severity)
        log.info("event %s", ev)

    def _write_failed(self, op: str, exc) -> None:
        """A write to the autopilot failed (the old state stays): logged, and
        if the autopilot's signatures point at signing as the cause, a
        ``link_refused`` event that says so (the service runs on)."""
        self._error(f"{op} failed: {exc}")
        why = self.link.signing_problem() if self.link is not None else None
        if why is not None:
            self.counts["link_refused"] += 1
            self._event({"kind": "link_refused", "op": op, "reason": why,
                         "error": str(exc).split("; params:")[0]})

    def _error(self, text: str) -> None:
        # MAVSDK errors append every parameter of the failed call: keep the reason
        text = text.split("; params:")[0]
        self.errors.append(text)
        log.warning("%s", text)

    # -- guidance ---------------------------------------------------------------------

    def observation(self):
        """What guidance is told now (service.guidance.Observation)."""
        pose = self._pose()
        vel = (0.0, 0.0)
        if pose is not None and self.est.origin is not None:
            # the velocity of est.state(), without the rest of it (its lat/lon
            # through pymap3d and the EKF's status: 0.3 ms a tick for two floats)
            p = self.est.ekf.pose()
            if p is not None:
                vel = (float(p.vx or 0.0), float(p.vy or 0.0))
        hb = self.link.heartbeat if self.link is not None else None
        cur = self.link.mission_current if self.link is not None else None
        return Observation(
            t=self.t, pose=None if pose is None else (float(pose[0]), float(pose[1]), float(pose[2])),
            velocity=vel, obstacles=tuple(self._map_obstacles()),
            autopilot_mode=mode_name(hb) if hb is not None else None,
            armed=bool(hb.armed) if hb is not None else False,
            mission_current=None if cur is None else int(cur) - self.mission_first,
            latency_s=self._plan_time, link_ok=bool(self.link is not None and self.link.connected),
            upload_latency_s=self._evade_upload_time, uploads=tuple(self._upload_times),
            wind=self.est.wind.wind, airspeed=self.est.wind.airspeed,
            free=self.est.free.region, free_version=self.est.free.version)

    def _guide(self) -> None:
        """One guidance step (at most every GUIDE_PERIOD_S sim s, at once when
        a plan came back or the map changed shape), then the planning results."""
        g = self.guidance
        if (self.t - self._guide_t < GUIDE_PERIOD_S and self._plans.empty()
                and not self._guide_now):
            return
        self._guide_t, self._guide_now = self.t, False
        obs = self.observation()
        # the vehicle is got airborne before this loop starts (service.bringup)
        ready = self.link.connected
        self._execute(g.tick(obs, ready=ready), obs)
        while not self._plans.empty():
            result = self._plans.get_nowait()
            obs = self.observation()
            self._execute(g.planned(result, obs), obs)

    def _execute(self, actions, obs) -> None:
        for a in actions:
            if isinstance(a, EventAction):
                kind = a.event.get("kind")
                if kind in self.counts:
                    self.counts[kind] += 1
                if kind in ("waypoint_reached", "route_complete", "waypoint_moved", "waypoint_dropped",
                            "waypoint_skipped"):
                    self._persist_now = True
                self._event(a.event, a.text, a.severity)
            elif isinstance(a, PlanAction):
                self._plan(a.request)
            elif isinstance(a, UploadAction):
                self._spawn(self._upload(a.mission))
            elif isinstance(a, CommandAction):
                self._spawn(self._command(a.name))

    def timing_summary(self) -> dict:
        """Per kind (plan, upload, transfer, scan_age): count, p50/p90/max wall s and sim s (scan_age: wall only)."""
        out = {}
        for kind, rows in self.timings.items():
            a = np.asarray(rows, float).reshape(-1, 2)
            if not len(a):
                out[kind] = {"n": 0}
                continue
            cols = ((0, "wall_s"), (1, "sim_s")) if np.isfinite(a[:, 1]).all() else ((0, "wall_s"),)
            q = {f"{name}_p50": float(np.percentile(a[:, i], 50)) for i, name in cols}
            q.update({f"{name}_p90": float(np.percentile(a[:, i], 90)) for i, name in cols})
            q.update({f"{name}_max": float(a[:, i].max()) for i, name in cols})
            out[kind] = {"n": int(len(a)), **{k: round(v, 3) for k, v in q.items()}}
        return out

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _plan(self, request) -> None:
        """Run a planning job in the worker; its result comes back through ``_plans``."""
        self._plan_issued_t = self.t
        wall0, sim0 = time.monotonic(), self.t
        fut = asyncio.get_running_loop().run_in_executor(self._pool, planner_worker.solve_job, request)

        def done(f):
            if f.cancelled() or self._closing:
                return
            self.timings["plan"].append((time.monotonic() - wall0, self.t - sim0))
            exc = f.exception()
            if exc is not None:
                self._error(f"planning failed: {type(exc).__name__}: {exc}")
                res = PlanResult(request.id, request.kind, error=f"{type(exc).__name__}: {exc}")
            else:
                res = f.result()
            self._plans.put_nowait(res)

        fut.add_done_callback(done)

    def _items(self, mission) -> list:
        """MISSION_ITEM_INT items for a guidance mission: [home], its waypoints
        (the planned start first), then its loop (DO_JUMP) or its end loiter
        (LOITER_UNLIM)."""
        origin, alt, home = self.est.origin, self.route_alt, self._home()
        pts = np.asarray(mission.points, float)
        items = planning.mission_items(pts, origin, alt, acceptance_radius=self.cfg.acceptance, home=home)
        first = 1 if home is not None else 0
        if mission.loop_from is not None and len(pts):
            items.append(do_jump(len(items), first + mission.loop_from, ORBIT_REPEATS))
        elif mission.loiter is not None:
            lat, lon = enu_to_latlon(np.asarray(mission.loiter.center, float)[None, :], origin)[0]
            items.append(loiter_unlim(len(items), lat, lon, alt, mission.loiter.radius, mission.loiter.clockwise))
        if items:
            for it in items:
                it.current = 0
            items[0].current = 1
        return items

    async def _upload(self, mission) -> None:
        obs0 = self.observation()
        wall0 = time.monotonic()
        # the gate once more, right before sending: the vehicle moved and the map grew
        verdict = self.guidance.check(mission, obs0, viewed=False)
        # a best-effort evasion was weighed against what is flown by the core
        if not verdict.ok and not mission.meta.get("best_effort"):
            self.counts["upload_refused"] += 1
            self._event({"kind": "upload_refused", "plan": mission.kind, "reason": "stale", **verdict.as_event()},
                        "splinegon: unsafe plan refused", MAV_SEVERITY_WARNING)
            self._execute(self.guidance.uploaded(mission, False, obs0), obs0)
            return
        items = _padded(self._items(mission), self.link.mission_current, len(self.last_items or ()))
        first = 1 if self.client.home_item else 0
        row = self.guidance.entry_row(mission, obs0.pose)
        ok = False
        try:
            async with self._transfer:
                sim_lock = self.t
                await self._settle()
                wall1, sim1 = time.monotonic(), self.t
                try:
                    await self.client.upload(items)
                finally:
                    self._transfer_done()
                # the old mission's index means nothing now; the set-current
                # confirmation below is the new one's (reset after it, the
                # guidance guessed the item for up to 1 sim s)
                self.link.mission_current = None
                wall2, sim2 = time.monotonic(), self.t
                self.timings["transfer"].append((wall2 - wall1, sim2 - sim1))
                # to the first waypoint still ahead (the upload took wall time)
                row = self.guidance.entry_row(mission, self.observation().pose)
                await self._set_current(first + row)
            ok = True
        except AUTOPILOT_ERRORS as exc:  # the old mission stays
            self.counts["upload_errors"] += 1
            self._write_failed("mission upload", exc)
        obs = self.observation()
        if ok:
            self.timings["upload"].append((time.monotonic() - wall0, obs.t - obs0.t))
            # where an upload's sim seconds went: the lock, the settle, the
            # transfer, the set-current command
            phases = {"lock_s": round(sim_lock - obs0.t, 2), "settle_s": round(sim1 - sim_lock, 2),
                      "transfer_s": round(sim2 - sim1, 2), "current_s": round(obs.t - sim2, 2)}
            if len(self.upload_log) < UPLOAD_LOG_MAX:
                self.upload_log.append({"t": round(obs0.t, 2), "kind": mission.kind, "reason": mission.reason,
                                        "items": len(items), **phases})
            # sim s from the plan's issue to the upload landing: the next plan
            # starts that far ahead of the vehicle (an evasion is no plan: timed
            # from the last plan's issue it read as tens of seconds, and the
            # guard then evaded conflicts 800 m ahead)
            if mission.reason != "evade":
                self._plan_time = 0.5 * self._plan_time + 0.5 * max(0.0, obs.t - self._plan_issued_t)
                # what a planned mission's upload takes (an evasion's, timed
                # below, lands while the vehicle is busiest: 4 sim s for 12
                # items in the suite, while routes of 20-30 took 0.1-0.4)
                self._upload_times.append((len(items), max(0.0, obs.t - obs0.t)))
            else:
                # an evasion starts this far ahead of the vehicle: its own
                # upload's time, which PX4 makes 2-4 sim s at 5x
                up = max(0.0, obs.t - obs0.t)
                old = self._evade_upload_time
                self._evade_upload_time = up if old is None else 0.5 * old + 0.5 * up
            self.counts["uploads"] += 1
            self.counts["replans"] += 1
            self._trace(mission, obs0, obs)
            self.last_items = items
            self.last_points = np.asarray(mission.points, float)
            self.mission_first = first
            self._persist_now = True
            kind = "orbit" if mission.kind == "orbit" else "replan"
            targets = list(mission.targets)
            text = (f"splinegon: orbit obstacle {targets[0]}" if mission.kind == "orbit" and targets
                    else f"splinegon: {mission.kind} ({mission.reason})")
            extra = {}
            if mission.kind == "orbit":
                # where the targets are (ENU m): the fleet's score counts laps per true obstacle
                rings = {o.id: o.ring for o in obs0.obstacles}
                extra["centers"] = [np.round(np.asarray(rings[i], float).mean(axis=0), 1).tolist()
                                    for i in targets if i in rings and len(rings[i])]
            self._event({"kind": kind, "plan": mission.kind, "reason": mission.reason, "items": len(items),
                         "obstacle_id": targets[0] if targets else None, "obstacle_ids": targets,
                         "sent_t": round(obs0.t, 2), **phases, **extra}, text, MAV_SEVERITY_INFO)
            self.bus.publish_mission(self._mission_doc(items, mission))
            if mission.kind == "route":
                self._fences_wanted.set()
        self._execute(self.guidance.uploaded(mission, ok, obs), obs)

    async def _set_current(self, seq: int) -> None:
        """Item ``seq`` current. On PX4: MISSION_SET_CURRENT sent without
        waiting for the MISSION_CURRENT that confirms it (the vehicle turns to
        the item when the message arrives; PX4 confirms at 1 Hz, and MAVSDK's
        wait held 0.4-4 sim s of every upload at factor 5; PX4 refuses
        MAV_CMD_DO_SET_MISSION_CURRENT), and a check a little later sends it
        again if the item did not change. On ArduPilot by MAVSDK, which waits
        for the confirmation."""
        if self.client.info.family != "px4":
            # ArduPilot confirms at once; without the wait, a MISSION_CURRENT
            # of the old index read after landing misled the guard (suite: 22
            # of 36 worlds kept the margin, against 29 with it)
            await self.client.set_current(seq)
            return
        sysid, compid = self.link.target()
        self.link.send("mission_set_current", sysid, compid, int(seq))
        task = asyncio.create_task(self._confirm_current(seq, self.counts["uploads"]))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _confirm_current(self, seq: int, upload: int) -> None:
        """MISSION_SET_CURRENT ``seq`` once more (by MAVSDK, which waits for the
        confirmation) if no MISSION_CURRENT at or past it came within
        SET_CURRENT_CHECK_S wall and no other mission was uploaded since.
        The first confirmation ends the watch: a lap's DO_JUMP takes the item
        back below ``seq`` later, and that is no reason to send it again."""
        end = time.monotonic() + SET_CURRENT_CHECK_S
        while time.monotonic() < end:
            await asyncio.sleep(SET_CURRENT_POLL_S)
            cur = self.link.mission_current
            if self.counts["uploads"] > upload + 1 or (cur is not None and int(cur) >= seq):
                return
        if self.counts["uploads"] != upload + 1:
            return
        self.counts["set_current_resent"] += 1
        try:
            async with self._transfer:
                if self.counts["uploads"] == upload + 1:
                    await self.client.set_current(seq)
        except AUTOPILOT_ERRORS as exc:
            self._write_failed(f"set current item {seq}", exc)

    def _trace(self, mission, obs0, obs) -> None:
        """One JSON line per uploaded mission (ENU m: the pose when it was sent
        and when it landed, its points and loiter, the rings guidance saw) to
        the file named by SPLINEGON_TRACE; for reading a flight afterwards."""
        path = os.environ.get(TRACE_ENV)
        if not path:
            return
        view = self.guidance.view(obs)
        lo = mission.loiter
        row = {"vehicle": self.cfg.vehicle, "t0": round(obs0.t, 2), "t": round(obs.t, 2), "kind": mission.kind,
               "reason": mission.reason,
               "pose0": [round(float(v), 2) for v in obs0.pose[:3]], "pose": [round(float(v), 2) for v in obs.pose[:3]],
               "points": np.round(np.asarray(mission.points, float), 1).tolist(), "loop_from": mission.loop_from,
               "loiter": None if lo is None else {"center": [float(v) for v in lo.center], "radius": float(lo.radius),
                                                  "clockwise": bool(lo.clockwise)},
               "meta": {k: v for k, v in mission.meta.items() if isinstance(v, (int, float, str, bool))},
               "obstacles": [{"id": o.id, "closed": o.closed, "bound_m": round(o.bound_m, 2),
                              "ring": np.round(o.ring[:: max(1, len(o.ring) // 80)], 1).tolist()}
                             for o in view.obstacles]}
        # one unbuffered write of the whole line: a fleet's services share the file
        with open(path, "ab", buffering=0) as f:
            f.write((json.dumps(row) + "\n").encode())

    async def _command(self, name: str) -> None:
        try:
            if name == "rtl":
                await self.client.action.return_to_launch()
        except AUTOPILOT_ERRORS as exc:
            self._write_failed(f"command {name}", exc)

    def _map_obstacles(self) -> list:
        """The map as guidance sees it (MapObstacle), rings cached per splinegon."""
        out = []
        cache = {}
        for o in self.est.map.obstacles:
            key = (o.id, id(o.splinegon)) if o.splinegon is not None else None
            ring = self._ring_cache.get(key) if key is not None else None
            if ring is None:
                ring = np.asarray(o.ring(RING_SPACING_M), float).reshape(-1, 2)
            if key is not None:
                cache[key] = ring
            out.append(MapObstacle(id=int(o.id), ring=ring, closed=bool(o.closed), bound_m=float(o.bound_m),
                                   coverage=float(o.coverage), fitted=o.splinegon is not None,
                                   seen=None if o.closed else o.samples))
        # glimpses (a ray or two, not mapped yet): negative ids, open, no ring of their own
        for k, pts in enumerate(self.est.map.glimpses):
            out.append(MapObstacle(id=-(k + 1), ring=np.asarray(pts, float).reshape(-1, 2), closed=False,
                                   bound_m=math.inf))
        self._ring_cache = cache
        return self._with_peers(out)

    def _with_peers(self, own: list) -> list:
        """``own`` with the other vehicles' obstacles (service.peers ->
        service.guidance.peers.resolve_peers): each avoided with its vehicle's
        bound; an own open track that a trusted foreign closed one covers handed
        to guidance as closed, and kept out of its orbits (``orbit_done``)."""
        if self.peers is None or self.est.origin is None:
            return own
        now = time.monotonic()
        if self.peers.version != self._peer_seen and now - self._peer_refresh >= PEER_REFRESH_S:
            self._peer_seen, self._peer_refresh = self.peers.version, now
            self._foreign = foreign_obstacles(self.peers.docs(), tuple(self.est.origin), self._foreign_ids,
                                              self._foreign_cache)
            self._peer_key = None
        if not self._foreign:
            if self.guidance is not None:
                self.guidance.orbit_held = {}
            return own
        mine = [o.bound_m for o in own if o.closed and o.id >= 0 and math.isfinite(o.bound_m)]
        typical = float(np.median(mine)) if mine else self.cfg.peer_typical_bound_m
        accept = self.cfg.peer_bound_factor * typical
        circling = self.orbiting
        key = (round(accept, 2), self._peer_seen, circling,
               tuple((o.id, o.closed, id(o.ring), len(o.ring), o.ring[:1].tobytes()) for o in own))
        if key != self._peer_key:
            self._peer_key = key
            self._peer_view = resolve_peers(own, self._foreign, accept, vehicle=self.cfg.vehicle,
                                            orbiting=frozenset(circling))
            self._note_covered(self._peer_view)
        view = self._peer_view
        if self.guidance is not None:
            self.guidance.orbit_done.update(view.no_orbit)
            self.guidance.orbit_held = dict(view.held)
        return list(view.obstacles)

    def _note_covered(self, view) -> None:
        """An event the first time a foreign closed obstacle stands in for an own track."""
        bounds = {o.id: o.bound_m for o in view.obstacles}
        for own_id, fid in view.covered.items():
            if own_id in self.closed_elsewhere:
                continue
            name, their = self._foreign_ids.source(fid) or ("?", -1)
            self.closed_elsewhere[own_id] = {"vehicle": name, "their_id": their,
                                             "bound_m": round(float(bounds.get(own_id, math.nan)), 2)}
            self.counts["closed_elsewhere"] = self.counts.get("closed_elsewhere", 0) + 1
            self._event({"kind": "closed_elsewhere", "obstacle_id": own_id, **self.closed_elsewhere[own_id]},
                        f"splinegon: obstacle {own_id} closed by {name}", MAV_SEVERITY_INFO)

    def _pose(self):
        p = self.est.pose()          # None before the first fix
        if p is None or not np.all(np.isfinite(np.asarray(p[:3], float))):
            return None
        return p

    def _home(self):
        """Item 0 for ArduPilot (home: the map origin), None for PX4."""
        o = self.est.origin
        return (o[0], o[1], o[2]) if self.client.home_item else None

    def _mission_doc(self, items, mission) -> dict:
        points = np.asarray(mission.flown(), float)
        ll = enu_to_latlon(points, self.est.origin) if len(points) else np.zeros((0, 2))
        return {"t": self.t, "vehicle": self.cfg.vehicle, "mode": self.mode, "orbit_id": self.orbit_id,
                "items": [{"seq": i, "command": int(getattr(it, "command", MAV_CMD_NAV_WAYPOINT)),
                           "lat": e7_to_deg(int(getattr(it, "x", 0))), "lon": e7_to_deg(int(getattr(it, "y", 0))),
                           "alt": float(getattr(it, "z", 0.0))} for i, it in enumerate(items)],
                "plan": {"kind": mission.kind, "reason": mission.reason, "points": points.tolist(),
                         "latlon": ll.tolist(), "loop_from": mission.loop_from,
                         "length": float(mission.meta.get("length_m", float("nan")))}}

    def fence_rings_enu(self) -> list:
        """Exclusion polygons: each closed obstacle's splinegon inflated by the margin, ENU m."""
        return [fence_polygon(o.ring, self.cfg.margin) for o in self._map_obstacles() if o.closed]

    async def _settle(self, settle_s: float = ACK_SETTLE_S) -> None:
        """Inside the transfer lock: let the previous transfer's repeated final
        MISSION_ACKs pass before a new transfer starts (see ACK_SETTLE_S)."""
        wait = self._last_transfer_end + settle_s - time.monotonic()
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
            while (self.guidance is None or self.mode != "route"
                   or any(not o.closed for o in self._map_obstacles() if 0 <= o.id and not is_foreign(o.id))
                   or not self.guidance.quiet(self.observation(), self._fence_busy_s)):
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
                await self._settle(FENCE_SETTLE_S)
                if not self.guidance.quiet(self.observation(), self._fence_busy_s):
                    self._fences_wanted.set()     # something came up while waiting: later
                    return
                t0 = self.t
                try:
                    await self.client.upload_fences(polys)
                finally:
                    self._transfer_done()
                    self._fence_busy_s = max(FENCE_BUSY_MIN_S, self.t - t0)
        except AUTOPILOT_ERRORS as exc:  # the old fence stays
            self.counts["fence_errors"] += 1
            self._write_failed("geofence upload", exc)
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
        except AUTOPILOT_ERRORS as exc:  # ActionError: refused, asked again
            self._write_failed("start of the mission", exc)
            await asyncio.sleep(0.5)
            return False
        self._event({"kind": "mission_started"}, "splinegon: mission started", MAV_SEVERITY_NOTICE)
        return True

    # -- link loss --------------------------------------------------------------------

    async def _on_link_event(self, kind: str, info: dict) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self._event({"kind": kind, **info}, None)
        if kind == "link_back":
            self.link.statustext("splinegon: link back", MAV_SEVERITY_NOTICE)
            # an autopilot that rebooted streams its defaults again
            self.streams.update(await request_streams(self.link, self.client.info.family))
            await self._recheck_mission()

    async def _recheck_mission(self) -> None:
        """After a link loss: the vehicle flew on while we were away, and the
        autopilot's mission may differ from ours: plan anew from where it is."""
        if not self.last_items or self.guidance is None:
            return
        try:
            async with self._transfer:
                await self._settle()
                try:
                    theirs = await self.client.download()
                finally:
                    self._transfer_done()
        except AUTOPILOT_ERRORS as exc:  # planned anew
            self._write_failed("mission re-check", exc)
            self.guidance.invalidate("link_back")
            return
        ours = from_mavsdk(to_mavsdk(self.last_items))
        if not items_equal(ours, theirs, self.client.info.autopilot):
            self.counts["mission_reuploads"] += 1
            self._event({"kind": "mission_differs"}, "splinegon: mission differs, re-uploading", MAV_SEVERITY_WARNING)
        self.guidance.invalidate("link_back")

    # -- zenoh and persistence -----------------------------------------------------------

    def map_document(self) -> dict:
        origin = self.est.origin or (0.0, 0.0, 0.0)
        return map_document(self.est.map.obstacles, origin=tuple(origin), vehicle=self.cfg.vehicle, t=self.t)

    def _publish_map(self, force: bool = False) -> None:
        now = time.monotonic()
        circling = self.orbiting
        if not force and (not (self._map_dirty or circling != self._claim_published)
                          or now - self._last_map_pub < MAP_INTERVAL_S):
            return
        extra = {"orbiting": list(circling)}
        if self._map_pending_rx is not None:
            # wall time the scan that changed the map arrived (for the fleet map's latency figure)
            extra["stamp"] = {"scan_rx_unix": round(time.time() - (now - self._map_pending_rx), 6)}
        # the bytes of dumps(self.map_document() + extra), unchanged splinegons not encoded again
        origin = self.est.origin or (0.0, 0.0, 0.0)
        self.bus.publish_map(self._map_renderer.payload(self.est.map.obstacles, tuple(origin), self.cfg.vehicle,
                                                        self.t, extra))
        self.counts["maps_published"] += 1
        done = time.monotonic()
        if self._map_pending_rx is not None:
            self.latencies.append(done - self._map_pending_rx)
            self._map_pending_rx = None
        self._map_dirty = False
        self._claim_published = circling
        self._last_map_pub = done

    def _publish_periodic(self) -> None:
        self._publish_map()
        if self.t - self._last_state_t >= STATE_PERIOD_S and self.est.origin is not None:
            self._last_state_t = self.t
            st = dict(self.est.state())     # its values None before the first estimate
            if st:
                st.update(mode=self.mode, orbit_id=self.orbit_id, next_wp=self.next_wp, route_complete=self.done,
                          link=self.link.connected,
                          dropped=self.link.stats.dropped, bad_frames=self.link.stats.bad_frames)
                self.bus.publish_state(st)
        now = time.monotonic()
        if self._persist_now or (self._persist_dirty and now - self._last_persist >= PERSIST_INTERVAL_S):
            self._persist()

    def state_document(self) -> dict:
        g = self.guidance
        return {"schema": STATE_SCHEMA, "t": self.t,
                "origin": list(self.est.origin) if self.est.origin is not None else None,
                "map": self.est.map.to_dict(),
                "route_ll": self.route_ll.tolist() if self.route_ll is not None else None,
                "route_alt": self.route_alt, "next_wp": self.next_wp, "reached": self.reached,
                "waypoints": g.waypoint_report() if g is not None else None,
                "waypoint_states": list(g.wp_state) if g is not None else self._saved.get("wp_state"),
                "route_complete": self.done, "mode": self.mode, "orbit_id": self.orbit_id,
                "orbit_done_ids": (sorted(i for i in g.orbit_done if not is_foreign(i)) if g is not None
                                   else self._saved.get("orbit_done_ids", [])),
                "streams": self.streams, "counts": self.counts}

    def _persist(self, force: bool = False) -> None:
        if self._state_path is None:
            return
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
    p = Path(path)
    if not p.is_file():
        raise CliError(f"--plan {path}: no such file")
    try:
        plan = planning.read_plan(p)
    except CliError:
        raise
    except (ValueError, OSError) as exc:  # a file that is not a usable plan (JSON errors are ValueErrors)
        raise CliError(f"--plan {path}: {exc}") from None
    items = getattr(plan, "items", plan)
    ll, alts = [], []
    for it in items:
        cmd = int(getattr(it, "command", MAV_CMD_NAV_WAYPOINT))
        if cmd not in NAV_COMMANDS:
            continue
        lat, lon = e7_to_deg(int(getattr(it, "x"))), e7_to_deg(int(getattr(it, "y")))
        if lat == 0 and lon == 0:
            continue
        ll.append((lat, lon))
        alts.append(float(getattr(it, "z", 100.0)))
    if not ll:
        raise CliError(f"--plan {path}: no waypoints in the mission")
    return np.asarray(ll, float), (alts[0] if alts else None)


#: a new mission reaches this many items past the autopilot's current one (_padded)
PAD_AHEAD_ITEMS = 6

def _padded(items: list, current: int | None, old_count: int) -> list:
    """``items`` with copies of their last item (the end loiter, or the lap's
    DO_JUMP) up to PAD_AHEAD_ITEMS past the autopilot's ``current`` item (when
    unknown: past the old mission's ``old_count`` items, at most that many more).

    ArduPlane keeps flying its current item through an upload; when that item
    completes before the new current item is set, the next one must exist:
    with none, the mission is complete and ArduPlane switches itself to RTL
    (seen at 5x: a 3-item hold uploaded over item 9 of an orbit)."""
    # the vehicle may pass several waypoints while the upload runs (seen: three
    # in 0.5 s at 5x), so a few past its current one; padding to the whole old
    # mission instead made evasion uploads ten times longer, and late
    ahead = PAD_AHEAD_ITEMS
    need = int(current) + ahead if current is not None else min(old_count + 1, len(items) + ahead)
    out = list(items)
    while items and len(out) < need:
        pad = copy.copy(items[-1])
        pad.seq = len(out)
        pad.current = 0
        out.append(pad)
    return out

