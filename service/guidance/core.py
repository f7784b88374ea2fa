"""The guidance state machine (paper section II): follow the route, circle each
obstacle found until its boundary closes, rejoin, hold when no safe path
exists, and stop steering when the autopilot is taken elsewhere.

Modes and their transitions, all in :class:`Guidance`:

- RouteMode --obstacle found (open, not given up)--> OrbitMode
- OrbitMode --every target closed, ``orbit_after_close_s`` later (``orbit_after_full_s``
  once every bin is seen), heading for the next waypoint (a lap later at most)--> RejoinMode
- OrbitMode --``max_laps`` laps, or no lap possible--> RejoinMode (given up, event)
- RejoinMode --the rejoin uploaded--> RouteMode
- Route/Rejoin --no safe path--> HoldMode (a checked loiter, or the orbit's lap
  already looping); HoldMode escalates by laps: wider options, skip the next
  waypoint, HomeMode (to the map origin; RTL if even that fails)
- HoldMode --a safe route uploaded--> RouteMode
- any --the autopilot leaves AUTO once steered--> PausedMode --AUTO again--> RouteMode
- RouteMode --every reachable waypoint reached--> DoneMode

The core is pure: :meth:`Guidance.tick` takes an :class:`Observation` and
returns actions (plan this, upload that, send a command, report an event);
:meth:`planned` and :meth:`uploaded` take the shell's outcomes. Every mission
passes :func:`service.guidance.gate.gate` before it is handed out. ENU m, rad,
sim s.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LinearRing, MultiPoint, Point
from shapely.ops import unary_union

from service.conventions import MAV_SEVERITY_INFO, MAV_SEVERITY_NOTICE, MAV_SEVERITY_WARNING
from service.planning.avoid import NoSafePath

from .gate import clearance_polygons, first_conflict, gate, ring_polygon, signed_clearance
from .solve import escape_loiters, lap_ring, plan_hold
from .track import TrackModel, flown_path
from .types import (JOINT_MAX, PLANNING_TURN_FACTOR, CommandAction, DoneMode, EventAction, GuidanceConfig, HoldMode,
                    HomeMode, MapObstacle, MissionPlan, Observation, OrbitMode, PausedMode, PlanAction, PlanRequest,
                    PlanResult, RejoinMode, RouteMode, UploadAction, replace, upload_estimate)
from .unseen import (FREE_ERODE_M, clip_to_unswept, extrapolated_ring, glimpsed_ring, grown_fitted_ring,
                     off_the_vehicle)

__all__ = ["Guidance", "AUTO_MODES"]

#: home counts as reached within this many turn radii (its loiter circle)
HOME_REACHED_RADII = 2.0
#: autopilot mode names in which the mission is flown (ArduPilot AUTO, PX4 AUTO.MISSION)
AUTO_MODES = frozenset({"AUTO", "MISSION", "AUTO.MISSION", "AUTO_MISSION"})
#: a waypoint moved by less than this (m) since its last move is not reported again
MOVE_REPORT_M = 5.0
#: a moved waypoint stands this many turn radii clear of the planning margin
#: (at least 1 m): 1 m clear, the route to it and on had to hug the margin
#: on both sides (world seed 0: 50 s of no safe path, then skipped)
MOVE_SLACK_RADII = 0.25
#: a joint lap's hull is compared with the lap at this fraction of each edge
#: (shapely's densify): the hull's long edges have no vertices between targets
HULL_DENSIFY = 0.05
#: the vehicle counts as on its flown path within this many turn radii of it
ON_PATH_RADII = 2.0
#: a conflict on the flown path closer than this many sim s of flight (or 2x the
#: plan latency) is evaded at once with a loiter computed here, not in the worker
EVADE_HORIZON_S = 8.0
EVADE_LATENCY_FACTOR = 2.0
#: the unseen side of an open obstacle is assumed to fit in a disc of this
#: fraction of the laser range (or half the seen extent, if larger)
UNSEEN_CAP_FRACTION = 0.5
#: orbit plans with no safe entry tried (from a hold loiter between) before giving up
ORBIT_TRIES = 3
#: a hold's reason while it waits to try an orbit's entry again
ORBIT_RETRY = "orbit retry: "
#: m: a loiter this close to a hold's start passes through it (tangent there)
LOITER_ON_START_M = 1.0
#: a plan's start this close (m) to the flown path was projected along it
BRIDGE_TOL_M = 2.0
#: the guard reacts to a path within the margin plus this (m): before the gate would refuse it
GUARD_PAD_M = 7.5
#: the evasion loiter starts this far ahead of the vehicle (sim s): a 2-item upload
EVADE_LEAD_S = 1.5
EVADE_LEAD_MAX_S = 4.0
#: ... at this many of the evasions' own recent upload times
EVADE_UPLOAD_FACTOR = 1.2
#: the evasion loiter turns tighter than planned paths: the planning radius
#: carries a wind allowance over the vehicle's minimum (about 1.3x) that the
#: autopilot's own loiter controller does not need
EVADE_RADIUS_FACTOR = 0.85
#: m an escape inside the margin must gain over flying on to be sent
ESCAPE_GAIN_M = 1.0
#: m, the same when what is flown is itself such an escape
ESCAPE_SWITCH_GAIN_M = 10.0
#: escapes fly this many turn radii straight on before their circle
ESCAPE_STRAIGHT_RADII = (0.0, 1.5, 3.0)
#: the best-scoring escapes, in order, whose predicted track the gate checks
ESCAPE_GATED = 3
#: escapes are scored against rings simplified by this (m, added to the bound)
#: at points this far apart (m): the gate checks the chosen one exactly
ESCAPE_SIMPLIFY_M = 0.5
ESCAPE_STEP_M = 5.0
#: a plan whose upload is estimated to take at least this (sim s) is gated
#: from where the vehicle will be when it lands, too
LATE_CHECK_S = 1.0
#: its re-plan starts this much farther ahead than the estimate says
LATE_LEAD_FACTOR = 1.2
#: items an uploaded mission has besides its waypoints (home, the loop's
#: DO_JUMP or the end loiter)
MISSION_EXTRA_ITEMS = 2


class Guidance:
    """What to fly next, from the map and the vehicle's state.

    ``route``: (N, 2) the operator's waypoints, ENU m; ``home``: (x, y) ENU m
    of home (the map origin). Public state the shell reports: ``mode``,
    ``next_wp``, ``wp_state`` (per waypoint "pending", "reached" or
    "dropped"), ``wp_moved`` (the position a waypoint was moved to, or None),
    ``route_complete``, ``orbit_done`` (ids circled or given up),
    ``orbit_held`` (ids another vehicle circles now), ``flown``
    (the last uploaded mission), ``counts``.
    """

    def __init__(self, cfg: GuidanceConfig, route, home=(0.0, 0.0)):
        self.cfg = cfg
        bank_turn = cfg.vehicle_turn_radius or cfg.turn_radius / PLANNING_TURN_FACTOR
        self.track_model = TrackModel(turn_radius=bank_turn, period=cfg.l1_period, damping=cfg.l1_damping,
                                      acceptance=cfg.acceptance)
        self.route = np.asarray(route, float).reshape(-1, 2)
        self.targets = self.route.copy()
        self.home = (float(home[0]), float(home[1]))
        self.wp_state = ["pending"] * len(self.route)
        self.wp_moved: list = [None] * len(self.route)
        self.wp_reached_t: list = [None] * len(self.route)
        self.mode = RouteMode()
        #: HomeMode got there: the flight is over (a give-up was reported)
        self.home_reached = False
        self.flown: MissionPlan | None = None
        self.pending: PlanRequest | None = None
        #: a mission handed out and not yet confirmed (no new plan meanwhile)
        self.uploading: MissionPlan | None = None
        self.orbit_done: set = set()
        #: own open ids another vehicle circles now (id -> its name; the shell
        #: sets it from service.guidance.peers.PeerView.held): not orbited meanwhile
        self.orbit_held: dict = {}
        self.counts = {"plans": 0, "refused": 0, "no_safe_path": 0, "orbits": 0, "holds": 0,
                       "escalations": 0}
        self._seq = 0
        self._steered = False
        self._last_path_check = -math.inf
        self._last_orbit_check = -math.inf
        self._retry_at: float | None = None
        self._refusals = 0
        self._pending_t = 0.0          # sim s the pending plan was asked for
        self._late_lead: float | None = None   # the next plan's lead after a late one
        self._invalid_reason: str | None = None
        self._known_ids: frozenset = frozenset()
        self._last_guard = -math.inf
        self._evading = False
        self._orbit_tries: dict = {}
        #: (mission, observation) of the last refused plan, for reports
        self.last_refusal = None
        self._unseen: dict = {}
        self._glimpses: set = set()    # ids seen by one or two rays only (view())
        self._on_lap: set = set()      # waypoints moved onto the orbit's lap (_onto_lap)
        self._free_version, self._free_eroded = 0, None
        self.t = 0.0

    # -- reading the route ---------------------------------------------------------

    @property
    def next_wp(self) -> int:
        """Index of the first waypoint still pending (len(route) when none)."""
        return next((i for i, s in enumerate(self.wp_state) if s == "pending"), len(self.route))

    @property
    def route_complete(self) -> bool:
        return isinstance(self.mode, DoneMode)

    def pending_waypoints(self) -> tuple[np.ndarray, list[int]]:
        idx = [i for i, s in enumerate(self.wp_state) if s == "pending"]
        return self.targets[idx], idx

    def waypoint_report(self) -> list[dict]:
        """Every waypoint: its state, where it was moved to, when it was reached."""
        out = []
        for i, s in enumerate(self.wp_state):
            moved = self.wp_moved[i]
            out.append({"index": i, "state": s, "moved": moved is not None,
                        "moved_to": None if moved is None else [float(moved[0]), float(moved[1])],
                        "t": self.wp_reached_t[i]})
        return out

    def restore(self, wp_state, mode_name: str | None = None, orbit_done=()) -> None:
        """Take back persisted route progress (after a restart)."""
        if wp_state and len(wp_state) == len(self.wp_state):
            self.wp_state = [s if s in ("pending", "reached", "dropped") else "pending" for s in wp_state]
        self.orbit_done = set(int(i) for i in orbit_done)
        if mode_name == "done" and self.next_wp >= len(self.route):
            self.mode = DoneMode()

    def invalidate(self, reason: str) -> None:
        """The flown mission is no longer known (a link loss, a mission changed
        behind our back): the next tick plans anew from where the vehicle is."""
        self.flown = None
        self.pending = None
        self.uploading = None
        self._last_path_check = -math.inf
        self._invalid_reason = reason

    # -- the step ------------------------------------------------------------------

    def _air(self, obs: Observation) -> None:
        """The track model in the wind now estimated: what the gate, the guard
        and the escapes predict is flown over the ground (guidance.track)."""
        w, va = obs.wind, obs.airspeed
        if w is None or va is None or not (math.isfinite(va) and va > 0):
            w, va = (0.0, 0.0), 0.0
        w = (round(float(w[0]), 2), round(float(w[1]), 2))
        if (w, va) != (self.track_model.wind, self.track_model.airspeed):
            self.track_model = replace(self.track_model, wind=w, airspeed=float(va))

    def _free(self, obs: Observation):
        """The swept free region shrunk by FREE_ERODE_M, once per version."""
        if obs.free is None:
            self._free_version, self._free_eroded = 0, None
        elif obs.free_version != self._free_version or self._free_eroded is None:
            self._free_version = obs.free_version
            self._free_eroded = obs.free.buffer(-FREE_ERODE_M, quad_segs=2)
        return self._free_eroded

    def view(self, obs: Observation) -> Observation:
        """``obs`` with each open obstacle's ring replaced by the seen ring plus
        where its unseen side may lie (service.guidance.unseen): guidance plans
        and checks against that, never against a chord across a gap."""
        if obs.pose is None:
            return obs
        self._air(obs)

        cap = UNSEEN_CAP_FRACTION * self.cfg.laser_range
        free = self._free(obs)
        out = []
        cache = {}
        self._glimpses = glimpses = set()
        for o in obs.obstacles:
            if o.closed or len(o.ring) == 0:
                out.append(o)
                continue
            if len(o.ring) < 3:
                # a glimpse (one or two rays on a narrow end): where it lies
                # beyond them is told only by where the vehicle looks from
                ring = clip_to_unswept(glimpsed_ring(o.ring, obs.pose[:2], cap), o.ring, free)
                out.append(replace(o, ring=off_the_vehicle(ring, o.ring, obs.pose[:2])))
                glimpses.add(o.id)
                continue
            seen = self._seen(o)
            key = (o.id, o.fitted, len(o.ring), round(float(o.ring[0, 0]), 1), round(float(o.ring[-1, 1]), 1),
                   self._free_version)
            ring = self._unseen.get(key)
            if ring is None:
                # a fitted splinegon bridges the gap with a curve densified at
                # 0.5 m: no edge of it is the gap to draw a disc beyond
                ring = grown_fitted_ring(o.ring, cap) if o.fitted else extrapolated_ring(o.ring, cap)
                # what is kept must touch the returns, not the fit's guess: a
                # needle's splinegon, seen from one side, bulged 40 m into the
                # swept air towards the vehicle, and clipped against its own
                # hull it stayed (seed 14: the route beside it read as 9 m
                # inside, and no escape was flown)
                ring = clip_to_unswept(ring, seen, free)
            cache[key] = ring
            out.append(replace(o, ring=off_the_vehicle(ring, seen, obs.pose[:2])))
        self._unseen = cache
        return replace(obs, obstacles=tuple(out))

    @staticmethod
    def _seen(o: MapObstacle) -> np.ndarray:
        """What the laser touched of an open obstacle: its returns when the map
        gives them, else its ring."""
        return o.ring if o.seen is None or len(o.seen) < 1 else o.seen

    def tick(self, obs: Observation, ready: bool = True) -> list:
        """One step at sim time ``obs.t``. ``ready``: the shell lets guidance
        upload (False while it is still getting the vehicle airborne)."""
        obs = self.view(obs)
        self.t = obs.t
        acts: list = []
        if obs.pose is None:
            return acts
        self._progress(obs, acts)
        if self._autopilot(obs, acts) or not ready:
            return acts
        mode = self.mode
        if self.uploading is not None:
            return acts
        if self._guard_due(obs):
            evade = self._evade(obs)
            if evade:
                return acts + evade
        if self.pending is not None:
            # a plan is out; only a newly found obstacle supersedes a route plan
            if isinstance(mode, (RouteMode, RejoinMode, HoldMode)) and self.pending.kind in ("route", "hold"):
                o = self._orbit_candidate(obs)
                if o is not None:
                    acts += self._request(obs, "orbit", "obstacle_found", targets=(o.id,))
            return acts
        if isinstance(mode, DoneMode):
            if self._path_check_due(obs) and not self._path_clear(obs):
                acts += self._request(obs, "hold", "map_changed")
            return acts
        if isinstance(mode, OrbitMode):
            return acts + self._orbit_step(obs)
        if isinstance(mode, HomeMode):
            d = math.hypot(obs.pose[0] - self.home[0], obs.pose[1] - self.home[1])
            if not self.home_reached and d <= max(self.cfg.reach_radius, HOME_REACHED_RADII * self.cfg.turn_radius):
                # the flight is over: home after a reported give-up (it loiters there)
                self.home_reached = True
                acts.append(EventAction({"kind": "home_reached", "reason": mode.reason},
                                        "splinegon: home, route given up", MAV_SEVERITY_NOTICE))
            if self.flown is None or self.flown.kind != "home":
                acts += self._request(obs, "home", mode.reason)
            elif self._path_check_due(obs) and not self._path_clear(obs):
                acts += self._request(obs, "home", "map_changed")
            return acts
        o = self._orbit_candidate(obs)
        if o is not None and not isinstance(mode, RejoinMode):
            return acts + self._request(obs, "orbit", "obstacle_found", targets=(o.id,))
        if isinstance(mode, HoldMode):
            return acts + self._hold_step(obs)
        if isinstance(mode, RejoinMode):
            if self._retry_at is None or obs.t >= self._retry_at:
                self._retry_at = None
                acts += self._request(obs, "route", "rejoin")
            return acts
        # RouteMode
        if self.next_wp >= len(self.route):
            self.mode = DoneMode()
            return acts + [EventAction({"kind": "route_complete"}, "splinegon: route complete", MAV_SEVERITY_NOTICE)]
        if self.flown is None or (self._retry_at is not None and obs.t >= self._retry_at):
            self._retry_at = None
            reason = self._invalid_reason or ("start" if self.flown is None else "retry")
            self._invalid_reason = None
            return acts + self._request(obs, "route", reason)
        if self._path_check_due(obs):
            if not self._path_clear(obs):
                acts += self._request(obs, "route", "map_changed")
            elif self._moved_waypoint_clear(obs):
                acts += self._request(obs, "route", "waypoint_clear")
        return acts

    def _autopilot(self, obs: Observation, acts: list) -> bool:
        """Modes guidance did not set: True while guidance must not steer."""
        m = obs.autopilot_mode
        if isinstance(self.mode, PausedMode):
            if m in AUTO_MODES:
                self.mode = RouteMode()
                self.pending = None
                self.uploading = None
                self.flown = None   # the autopilot may have flown anywhere: plan anew
                acts.append(EventAction({"kind": "steering_resumed", "autopilot_mode": m},
                                        "splinegon: steering again", MAV_SEVERITY_NOTICE))
                return False
            return True
        if m in AUTO_MODES:
            self._steered = True
            return False
        if m is not None and self._steered:
            self.mode = PausedMode(autopilot_mode=str(m))
            self.pending = None
            acts.append(EventAction({"kind": "steering_stopped", "autopilot_mode": m},
                                    f"splinegon: {m}, not steering", MAV_SEVERITY_WARNING))
            return True
        return False

    def _progress(self, obs: Observation, acts: list) -> None:
        x, y = obs.pose[0], obs.pose[1]
        while True:
            i = self.next_wp
            if i >= len(self.route):
                break
            wx, wy = self.targets[i]
            if math.hypot(wx - x, wy - y) > self.cfg.reach_radius:
                break
            self.wp_state[i] = "reached"
            self.wp_reached_t[i] = obs.t
            acts.append(EventAction({"kind": "waypoint_reached", "index": i}))

    def _guard_due(self, obs: Observation) -> bool:
        """Time to check the flown path: every path_check_period_s, and at once
        when an obstacle appears that guidance has not seen before."""
        ids = frozenset(o.id for o in obs.obstacles)
        new = bool(ids - self._known_ids)
        self._known_ids = ids
        if self.flown is None:
            return False
        if new or obs.t - self._last_guard >= self.cfg.path_check_period_s:
            self._last_guard = obs.t
            return True
        return False

    def _evade(self, obs: Observation) -> list:
        """A conflict close ahead on the flown path: a checked loiter now (no
        worker, no wait), and the mode's own plan after it. [] when the path
        ahead is clear."""
        horizon = self._evade_horizon(obs)
        remaining = self._remaining(obs)
        # an evasion loiter is left to the mode's plan while it keeps the gate's
        # margin: against margin + pad, each one that only just kept the margin
        # was evaded in turn as soon as it landed (seed 1: four in 8 s, each
        # costing 1.5-2.5 sim s of flying on)
        evading = self.flown is not None and self.flown.reason == "evade"
        need = self.cfg.margin if evading else self.cfg.margin + GUARD_PAD_M
        ahead = first_conflict(remaining, obs.obstacles, need)
        if ahead > horizon:
            return []


        self._seq += 1
        obstacles = [o for o in obs.obstacles if len(o.ring) >= 3]
        lead = self._evade_lead(obs)
        start = self._projected_start(obs, lead=lead, remaining=remaining)
        req = PlanRequest(id=self._seq, kind="hold", start=start, waypoints=np.zeros((0, 2)),
                          rings=tuple(o.ring for o in obstacles), ids=tuple(o.id for o in obstacles),
                          extra=tuple(o.bound() for o in obstacles), radius=self.cfg.turn_radius,
                          margin=self.cfg.margin + self.cfg.tracking_allowance, sagitta=self.cfg.sagitta,
                          gate_margin=self.cfg.margin, reason="evade",
                          loiter_radius=EVADE_RADIUS_FACTOR * self.cfg.turn_radius)
        ev = EventAction({"kind": "evade", "conflict_in_m": round(float(ahead), 1), "mode": self.mode.name})
        try:
            held = plan_hold(req).mission
        except NoSafePath:
            held = None
        best = self._escape(obs, start, held, remaining, lead)
        if best is not None and best[3]:
            self.pending = None          # whatever was being planned started from the old path
            self.uploading = best[0]
            self._evading = True
            return [ev, UploadAction(best[0])]
        # nothing keeps the margin: the escape whose first lap stays farthest
        # out (or goes least deep), if that beats flying on
        if best is not None and best[1] > best[2] + self._escape_gain(best[2], best[0], best[1]):
            cand, score, now, _ok, _verdict = best
            cand = replace(cand, meta={**cand.meta, "best_effort": True, "score": score})
            self.pending = None
            self.uploading = cand
            self._evading = True
            return [ev, EventAction({"kind": "evade_best_effort", "clearance_m": round(score, 1),
                                     "flown_clearance_m": round(now, 1)},
                                    "splinegon: evading inside the margin", MAV_SEVERITY_WARNING), UploadAction(cand)]
        # what was weighed, for the log: the best escape's and the flown path's
        # signed clearance over the judged stretch (m)
        weighed = ({} if best is None else {"escape_m": round(float(best[1]), 1), "flown_m": round(float(best[2]), 1)})
        if held is None:
            return [EventAction({"kind": "evade_failed", "conflict_in_m": round(ahead, 1), **weighed},
                                "splinegon: no evasion loiter", MAV_SEVERITY_WARNING)]
        # the gate's verdict on the best escape as flown from the landing
        verdict = best[4]
        self.counts["refused"] += 1
        self.last_refusal = (best[0], obs)
        return [ev, EventAction({"kind": "upload_refused", "plan": "evade", "reason": "evade",
                                 **verdict.as_event(), **weighed}, "splinegon: unsafe plan refused",
                                MAV_SEVERITY_WARNING)]

    def _evade_lead(self, obs: Observation) -> float:
        """sim s ahead of the vehicle an evasion loiter starts: where it will be
        when the upload lands. EVADE_UPLOAD_FACTOR of the evasions' own
        recent upload time (no plan precedes one), or half the plan-and-upload
        latency before one has been timed, within EVADE_LEAD_S..EVADE_LEAD_MAX_S.
        Measured before: PX4 at 5x took 2.1-3.7 sim s to take an evasion while
        the loiter was drawn 1.5 s ahead, and the vehicle flew through a circle."""
        up = obs.upload_latency_s
        lat = EVADE_UPLOAD_FACTOR * up if up is not None else 0.5 * obs.latency_s
        return min(EVADE_LEAD_MAX_S, max(EVADE_LEAD_S, lat))

    def _evade_horizon(self, obs: Observation) -> float:
        """m ahead within which a conflict is evaded at once: EVADE_HORIZON_S
        of flight, or EVADE_LATENCY_FACTOR plan latencies (capped at
        plan_lead_max_s) when a plan would land later than that."""
        lat = min(obs.latency_s, self.cfg.plan_lead_max_s)
        return max(obs.speed, 5.0) * max(EVADE_HORIZON_S, EVADE_LATENCY_FACTOR * lat)

    def _guarded(self, mission: MissionPlan, obs: Observation) -> bool:
        """Whether the guard would evade ``mission`` as soon as it is flown:
        a conflict at margin + GUARD_PAD_M within the evasion horizon."""
        horizon = self._evade_horizon(obs)
        path = flown_path(obs.pose, obs.speed, mission, self.entry_row(mission, obs.pose), self.track_model)
        return first_conflict(path, obs.obstacles, self.cfg.margin + GUARD_PAD_M) <= horizon

    def _escape(self, obs: Observation, start, held, remaining, lead: float):
        """The evasion to fly: of the hold loiter ``held`` (None: none) and the
        circles tangent to the heading at ``start`` (and further straight on),
        scored by :func:`signed_clearance` over their first lap, the best of
        the ESCAPE_GATED best whose predicted track the gate passes, else the
        best of all. (mission, its score, the flown path's score, whether the
        gate passes it, the gate's verdict on it as flown from ``start``);
        None without candidates.

        Scored rather than first-found: a circle that only just keeps the
        margin from an obstacle seen a second ago is inside it a second later
        (the unseen side grows as it is seen), and a hold circle two radii
        away may need a U-turn towards the obstacle first."""

        speed = max(obs.speed, 5.0)
        cands = [] if held is None else [held]
        x, y, h = (float(v) for v in start[:3])
        for k in ESCAPE_STRAIGHT_RADII:
            # straight on for a while first: between two obstacles too close
            # for a circle, the way out may be through the gap
            d = k * self.cfg.turn_radius
            at = (x + d * math.cos(h), y + d * math.sin(h), h)
            pts = np.array([start[:2], at[:2]], float) if d > 0 else np.array([start[:2]], float)
            for lo in escape_loiters(at, self.cfg.turn_radius):
                cands.append(MissionPlan(points=pts, loiter=lo, kind="hold", reason="evade",
                                         meta={"straight_m": d}))
        judged = speed * lead + 2 * math.pi * EVADE_RADIUS_FACTOR * self.cfg.turn_radius
        polys = clearance_polygons(obs.obstacles, ESCAPE_SIMPLIFY_M)
        now = signed_clearance(remaining, obs.obstacles, judged, polygons=polys)
        # the old mission is flown until the upload lands at ``start``: each
        # escape is predicted from there, after that stretch (predicted from
        # the pose now, a hold entered at its circle turned at once in the
        # prediction and 0.5 sim s later in flight: seed 18 of the suite was
        # gated 31 m from a neighbour's ring and flew 9 m from it)
        head = (_polyline_to(remaining, max(obs.speed, 1.0) * lead) if len(remaining) >= 2
                else np.asarray([obs.pose[:2], start[:2]], float))
        head_m = float(np.sum(np.hypot(*np.diff(head, axis=0).T))) if len(head) >= 2 else 0.0

        def escape_path(c, length=None):
            tail = flown_path(start, obs.speed, c, self.entry_row(c, start), self.track_model,
                              length=None if length is None else max(0.0, length - head_m))
            return np.vstack([head, tail[1:]])

        scored = []
        for i, c in enumerate(cands):
            # each on the autopilot's predicted track, as the flown path is,
            # for the stretch judged only (the whole prediction, 20 of them,
            # held the loop for 1.5 sim s at 10x). Scored on their drawings,
            # tangent circles tighter than the vehicle turns downwind looked
            # 9-12 m better than the flown one, the same circle drawn a second
            # earlier: seed 14 swapped its left turn four times in 2.6 s, flying
            # straight on to each new start, then swung 35 m wide of the
            # circle it kept into the sliver it had turned from
            lap = (speed * lead + float(c.meta.get("straight_m", 0.0))
                   + 2 * math.pi * (c.loiter.radius if c.loiter is not None else self.cfg.turn_radius))
            path = escape_path(c, max(judged, lap))
            scored.append((signed_clearance(path, obs.obstacles, max(judged, lap), step=ESCAPE_STEP_M,
                                            polygons=polys), -i, c))
        scored.sort(key=lambda t: t[:2], reverse=True)
        first = None       # the gate's verdict on the best-scored escape
        for sc, _i, c in scored[:ESCAPE_GATED]:
            verdict = gate(escape_path(c), obs.obstacles, self.cfg.margin)
            if verdict.ok:
                return c, sc, now, True, verdict
            first = verdict if first is None else first
        sc, _i, c = scored[0]
        return c, sc, now, False, first

    def _escape_gain(self, now: float, cand: MissionPlan | None = None, score: float | None = None) -> float:
        """m a best-effort escape ``cand`` must beat the flown path by:
        ESCAPE_GAIN_M, or ESCAPE_SWITCH_GAIN_M while an evasion is flown that
        holds about the score it was chosen with, or that turns the same way
        as ``cand``; ESCAPE_GAIN_M again for one whose ``score`` keeps the
        margin while the flown path does not. Each upload costs seconds of
        flying on, and the new circle starts from further ahead: churn
        between near-equal escapes flew seed 11 of the suite straight into an
        obstacle, and seed 14 swapped its left turn every second for a like
        one a few m better, each drawn from further on, for 8 s, until it
        flew straight into a sliver that the first would have cleared."""
        flown = self.flown
        if flown is None or flown.reason != "evade":
            return ESCAPE_GAIN_M
        if score is not None and score >= self.cfg.margin > now:
            # one that keeps the margin over its first lap, against a flown one
            # that does not: no churn between like escapes (seed 14 kept an
            # escape at 12.1 m for one scoring 20.7 m, then flew 15.0 m off)
            return ESCAPE_GAIN_M
        settled = (flown.meta.get("best_effort")
                   and now >= float(flown.meta.get("score", -math.inf)) - ESCAPE_SWITCH_GAIN_M)
        alike = (cand is not None and cand.loiter is not None and flown.loiter is not None
                 and cand.loiter.clockwise == flown.loiter.clockwise)
        return ESCAPE_SWITCH_GAIN_M if settled or alike else ESCAPE_GAIN_M

    def _orbit_candidate(self, obs: Observation):
        best = None
        for o in obs.obstacles:
            if (o.closed or o.id in self.orbit_done or o.id in self.orbit_held or o.id in self._glimpses
                    or len(o.ring) < 3):
                continue      # a glimpse is evaded, not yet orbited: nothing to go round
            d = float(np.min(np.hypot(o.ring[:, 0] - obs.pose[0], o.ring[:, 1] - obs.pose[1])))
            if best is None or d < best[0]:
                best = (d, o)
        return None if best is None else best[1]

    # -- orbit ---------------------------------------------------------------------------

    def _orbit_step(self, obs: Observation) -> list:
        mode: OrbitMode = self.mode
        have = {o.id: o for o in obs.obstacles}
        targets = tuple(i for i in mode.targets if i in have)
        if not targets:
            # merged into another track: that one is found again as open or not
            self.mode = RouteMode()
            return self._request(obs, "route", "orbit_target_merged")
        acts = []
        closed = all(have[i].closed for i in targets)
        held = [i for i in targets if i in self.orbit_held]
        if held and not closed:
            return self._yield_orbit(obs, targets, held)
        if closed:
            if mode.closed_at is None:
                self.mode = mode = replace(mode, closed_at=obs.t, targets=targets)
            after = obs.t - mode.closed_at
            full = all(have[i].coverage >= 1.0 for i in targets)
            # a waypoint on the lap ahead is flown to on the lap (up to a lap more), not
            # by a loop back to it after the rejoin
            late = after >= self.cfg.orbit_after_close_s + mode.lap_s
            on_lap = self.next_wp in self._on_lap and self.wp_state[self.next_wp] == "pending"
            ready = after >= self.cfg.orbit_after_close_s or (full and after >= self.cfg.orbit_after_full_s)
            if late or (ready and not on_lap and self._heading_to_next(obs)):
                self.orbit_done.update(targets)
                self.mode = RejoinMode(targets=targets, junction=0)
                return self._request(obs, "route", "boundary_closed")
        elif obs.t - mode.since > self.cfg.max_laps * mode.lap_s:
            self.orbit_done.update(targets)
            self.mode = RejoinMode(targets=targets, junction=0)
            acts.append(EventAction({"kind": "orbit_abandoned", "obstacle_ids": list(targets),
                                     "laps": self.cfg.max_laps},
                                    f"splinegon: obstacle {targets[0]} not closed", MAV_SEVERITY_WARNING))
            return acts + self._request(obs, "route", "orbit_abandoned")
        if obs.t - self._last_orbit_check >= self.cfg.orbit_check_period_s:
            self._last_orbit_check = obs.t
            reason = self._orbit_stale(obs, [have[i] for i in targets])
            if reason:
                return acts + self._request(obs, "orbit", reason, targets=targets)
        if self._path_check_due(obs) and not self._path_clear(obs):
            acts += self._request(obs, "orbit", "map_changed", targets=targets)
        return acts

    def _yield_orbit(self, obs: Observation, targets: tuple, held: list) -> list:
        """Leave (or never start) the lap round ``targets``: another vehicle
        circles ``held`` of them (service.guidance.peers: the smaller name keeps
        a lap two started). Not orbit_done: a claim that goes frees them."""
        who = self.orbit_held[held[0]]
        acts = [EventAction({"kind": "orbit_yielded", "obstacle_ids": list(targets), "to": who},
                            f"splinegon: obstacle {held[0]} left to {who}", MAV_SEVERITY_INFO)]
        if isinstance(self.mode, OrbitMode):
            self.mode = RejoinMode(targets=tuple(targets), junction=0)
        return acts + self._request(obs, "route", "orbit_yielded")

    def _heading_to_next(self, obs: Observation) -> bool:
        """Whether the vehicle heads within ``rejoin_heading_deg`` of the next
        pending waypoint (home when none is left)."""
        i = self.next_wp
        to = self.targets[i] if i < len(self.route) else self.home
        dx, dy = float(to[0]) - float(obs.pose[0]), float(to[1]) - float(obs.pose[1])
        if math.hypot(dx, dy) < self.cfg.reach_radius:
            return True
        off = math.atan2(dy, dx) - float(obs.pose[2])
        return math.cos(off) >= math.cos(math.radians(self.cfg.rejoin_heading_deg))

    def _orbit_stale(self, obs: Observation, targets) -> str | None:
        """Why the lap being flown no longer fits what is mapped of its targets."""
        if self.flown is None or self.flown.kind != "orbit":
            return "orbit_missing"
        if self.flown.loop_from is None:
            return "orbit_missing"
        lap = np.asarray(self.flown.points[self.flown.loop_from - 1:], float) if self.flown.loop_from else \
            np.asarray(self.flown.points, float)

        lap_line = LinearRing(lap) if len(lap) >= 3 else None
        lo, _hi = self.cfg.orbit_standoffs()
        for o in targets:
            if lap_line is None:
                return "orbit_missing"
            d = float(lap_line.distance(ring_polygon(o.ring)))
            if d < lo - 0.5 * self.cfg.tracking_allowance:
                return "orbit_grew"        # the boundary reaches towards the lap
        # part of what the lap goes round is now beyond the laser from it, or
        # part of the lap beyond the laser from that. A joint lap goes round
        # its targets' hull (the planner's ring): measured to each target's
        # own far side, every joint lap was re-planned at every check, the
        # same lap each time (479 of the suite's 881 uploads)
        rings = [o.ring for o in targets if len(o.ring) >= 3]
        if rings and not self.flown.meta.get("unseen"):
            if len(rings) == 1:
                far = float(lap_line.hausdorff_distance(MultiPoint(rings[0])))
            else:
                hull = LinearRing(lap_ring(rings))
                far = float(shapely.hausdorff_distance(lap_line, hull, densify=HULL_DENSIFY))
            if far > self.cfg.laser_range:
                return "orbit_reach"
        return None

    # -- hold -----------------------------------------------------------------------------

    def _hold_step(self, obs: Observation) -> list:
        mode: HoldMode = self.mode
        acts = []
        laps = (obs.t - mode.since) / mode.lap_s if math.isfinite(mode.lap_s) and mode.lap_s > 0 else 0.0
        want = 0
        if laps >= self.cfg.hold_wide_laps:
            want = 1
        if laps >= self.cfg.hold_skip_laps:
            want = 2
        if self.next_wp >= len(self.route):
            # nothing left to fly to: the hold is where the route ends
            self.mode = DoneMode()
            return acts + [EventAction({"kind": "route_complete"}, "splinegon: route complete", MAV_SEVERITY_NOTICE)]
        if laps >= self.cfg.hold_home_laps:
            want = 3
        if want > mode.level:
            self.counts["escalations"] += 1
            self.mode = mode = replace(mode, level=want)
            if want == 1:
                acts.append(EventAction({"kind": "hold_escalated", "level": 1, "step": "wider_options"}))
            elif want == 2:
                i = self.next_wp
                if i < len(self.route):
                    self.wp_state[i] = "dropped"
                    acts.append(EventAction({"kind": "waypoint_skipped", "index": i, "why": "no safe path"},
                                            f"splinegon: waypoint {i} skipped", MAV_SEVERITY_WARNING))
                acts.append(EventAction({"kind": "hold_escalated", "level": 2, "step": "skip_waypoint"}))
                self._retry_at = obs.t
            elif want == 3:
                self.mode = HomeMode(reason="hold")
                acts.append(EventAction({"kind": "give_up", "step": "return_home"},
                                        "splinegon: giving up, going home", MAV_SEVERITY_WARNING))
                return acts + self._request(obs, "home", "give_up")
        if self._path_check_due(obs) and not self._path_clear(obs):
            return acts + self._request(obs, "hold", "map_changed")
        if self._retry_at is None or obs.t >= self._retry_at:
            self._retry_at = None
            if self.next_wp >= len(self.route):
                self.mode = DoneMode()
                return acts + [EventAction({"kind": "route_complete"}, "splinegon: route complete", MAV_SEVERITY_NOTICE)]
            acts += self._request(obs, "route", "retry", wide=mode.level >= 1)
        return acts

    def _enter_hold(self, obs: Observation, reason: str, acts: list) -> None:
        """No safe path: keep a looping orbit if one is flown, else ask for a loiter.
        The escalation clock runs from the first failure to plan the route (a
        hold between two tries at an orbit's entry does not start it)."""
        lap_s = math.inf
        if self.flown is not None and self.flown.kind in ("orbit", "hold"):
            lap_s = self._lap_s(self.flown, obs)
        held = isinstance(self.mode, HoldMode) and not self.mode.reason.startswith(ORBIT_RETRY)
        since = self.mode.since if held else obs.t
        level = self.mode.level if held else 0
        self.mode = HoldMode(since=since, reason=reason, lap_s=lap_s, level=level)
        self._retry_at = obs.t + self.cfg.retry_s
        # a looping lap or a loiter already flown holds, while the map says it is clear
        keep = (self.flown is not None and self.flown.kind in ("orbit", "hold")
                and first_conflict(self._remaining(obs), obs.obstacles, self.cfg.margin + GUARD_PAD_M) == math.inf)
        if not keep:
            self.counts["holds"] += 1
            acts += self._request(obs, "hold", reason)

    # -- requests and outcomes ----------------------------------------------------------

    def _request(self, obs: Observation, kind: str, reason: str, targets=(), wide: bool = False) -> list:
        acts: list = []
        obstacles = [o for o in obs.obstacles if len(o.ring) >= 3]
        if kind in ("route", "home"):
            self._place_waypoints(obstacles, acts)
            if kind == "route":
                wps, _idx = self.pending_waypoints()
                if len(wps) == 0:
                    self.mode = DoneMode()
                    return acts + [EventAction({"kind": "route_complete"}, "splinegon: route complete", MAV_SEVERITY_NOTICE)]
            else:
                wps = np.array([self.home], float)
        else:
            wps = np.zeros((0, 2))
        self._seq += 1
        self.counts["plans"] += 1
        lo, hi = self.cfg.orbit_standoffs()
        lead, self._late_lead = self._late_lead, None
        req = PlanRequest(
            id=self._seq, kind=kind, start=self._projected_start(obs, lead=lead), waypoints=np.asarray(wps, float),
            rings=tuple(np.asarray(o.ring, float) for o in obstacles), ids=tuple(o.id for o in obstacles),
            extra=tuple(o.bound() for o in obstacles), radius=self.cfg.turn_radius,
            margin=self.cfg.margin + self.cfg.tracking_allowance, sagitta=self.cfg.sagitta,
            gate_margin=self.cfg.margin, targets=tuple(targets), standoffs=(lo, hi),
            laser_range=self.cfg.laser_range, wide=wide, reason=reason)
        self.pending = req
        self._pending_t = obs.t
        return acts + [PlanAction(req)]

    def planned(self, result: PlanResult, obs: Observation) -> list:
        """The outcome of a PlanAction; stale ones (superseded) are ignored."""
        req = self.pending
        if req is None or result.id != req.id or obs.pose is None:
            return []
        obs = self.view(obs)
        self.pending = None
        self.t = obs.t
        acts: list = []
        if req.kind == "orbit" and not isinstance(self.mode, OrbitMode):
            held = [i for i in req.targets if i in self.orbit_held]
            if held:
                return self._yield_orbit(obs, tuple(req.targets), held)
            closed = {o.id for o in obs.obstacles if o.closed}
            if all(i in self.orbit_done or i in closed for i in req.targets):
                # closed meanwhile (another vehicle's map came in while the lap
                # was planned: the fleet e2e flew the lap 4 s after the cover)
                return [EventAction({"kind": "orbit_dropped", "obstacle_ids": list(req.targets)})] + \
                    self._request(obs, "route", "orbit_not_needed")
        if not result.ok:
            return self._failed(req, result, obs)
        if result.dropped and req.kind == "route":
            _wps, idx = self.pending_waypoints()
            for k in result.dropped:
                if 0 <= k < len(idx):
                    self.wp_state[idx[k]] = "dropped"
                    acts.append(EventAction({"kind": "waypoint_dropped", "index": idx[k],
                                             "why": "within the margin of an obstacle"}))
        mission = self._bridged(result.mission, obs)
        if req.kind == "orbit" and len(mission.targets) > len(req.targets):
            # the job found a neighbour in the way and planned the lap round both
            acts.append(EventAction({"kind": "orbit_joint", "obstacle_ids": list(mission.targets)}))
        if mission.meta.get("unseen") and req.kind == "orbit":
            acts.append(EventAction({"kind": "inlet_unseen", "obstacle_ids": list(req.targets)},
                                    "splinegon: part of the boundary is beyond the laser", MAV_SEVERITY_WARNING))
        verdict = self.check(mission, obs)
        if verdict.ok and req.kind in ("route", "orbit") and self._guarded(mission, obs):
            # the guard would evade it the moment it landed (it passes the
            # margin, not the guard's pad): keep flying what is flown and plan
            # again, rather than an orbit entry, an evasion, an orbit entry...
            verdict = replace(verdict, ok=False)
        late = self._late(mission, obs) if verdict.ok else None
        if late is not None:
            verdict, up = late
            # planned from where the vehicle would be had the upload been as
            # quick as the recent ones: again, from where it will be
            self._late_lead = min(self.cfg.plan_lead_max_s, LATE_LEAD_FACTOR * (obs.t - self._pending_t + up))
        if not verdict.ok:
            self.counts["refused"] += 1
            self._refusals += 1
            self.last_refusal = (mission, obs)
            extra = {} if late is None else {"late": True, "upload_s": round(late[1], 2)}
            acts.append(EventAction({"kind": "upload_refused", "plan": req.kind, "reason": req.reason,
                                     **verdict.as_event(), **extra},
                                    "splinegon: unsafe plan refused", MAV_SEVERITY_WARNING))
            if self._refusals <= self.cfg.max_refusals:
                return acts + self._request(obs, req.kind, "refused", targets=req.targets, wide=req.wide)
            self._refusals = 0
            if req.kind == "hold":
                return acts          # keep flying what was checked before
            self._enter_hold(obs, "refused", acts)
            return acts
        self._refusals = 0
        self.uploading = mission
        return acts + [UploadAction(mission)]

    def _bridged(self, mission: MissionPlan, obs: Observation) -> MissionPlan:
        """``mission`` with the flown path's waypoints between the vehicle and
        the planned start put before it: the plan starts ahead of the vehicle
        along what it flies, and a straight chord to that start could cut
        across what the path goes round (an orbit's lap)."""
        if self.flown is None or len(mission.points) == 0:
            return mission
        path = self.flown.flown()
        if len(path) < 2:
            return mission
        kv, _sv, dv = _nearest_on(path, obs.pose[:2])
        if dv > ON_PATH_RADII * self.cfg.turn_radius:
            return mission
        start = np.asarray(mission.points[0], float)
        rest = path[kv:]
        if len(rest) < 2:
            return mission
        ks, _ss, ds = _nearest_on(rest, start)
        if ds > BRIDGE_TOL_M or ks == 0:
            return mission
        prefix = rest[1:ks + 1]
        loop = None if mission.loop_from is None else mission.loop_from + len(prefix)
        return replace(mission, points=np.vstack([prefix, mission.points]), loop_from=loop)

    def entry_row(self, mission: MissionPlan, pose) -> int:
        """The waypoint row of ``mission`` to fly to first from ``pose``: the
        first one the vehicle has not passed yet (its finish line, the normal
        to the leg into it), counting from the planned start. A plan that
        lands late so sends the vehicle neither back nor across.

        A circle drawn from its planned start alone (a hold, an evasion) is
        entered at the circle when the circle does not pass through the start
        (a hold two radii off: sent to the start, the autopilot flew on to it
        before turning back, 35 m towards a sliver in seed 14 of the suite),
        or when the vehicle is past the start (landed late: it turned back to
        it). A circle tangent at a start still ahead is flown from the start:
        ArduPlane's loiter capture, entered on the tangent line, first veers
        out."""
        pts = np.asarray(mission.points, float)
        p = np.asarray(pose[:2], float)
        if len(pts) == 1 and mission.loiter is not None and mission.loop_from is None:
            lo = mission.loiter
            off = abs(float(np.hypot(*(pts[0] - np.asarray(lo.center, float)))) - float(lo.radius))
            ahead = (len(pose) < 3 or float((pts[0] - p) @ np.array([math.cos(pose[2]), math.sin(pose[2])])) > 0.0)
            return 0 if off <= LOITER_ON_START_M and ahead else 1
        j = 0
        near = ON_PATH_RADII * self.cfg.turn_radius
        while j < len(pts) - 1:
            into = pts[j] - pts[j - 1] if j > 0 else pts[1] - pts[0]
            if float(np.hypot(*into)) < 1e-9 or float((p - pts[j]) @ into) <= 0.0:
                break
            if float(np.hypot(*(p - pts[j]))) > near + float(np.hypot(*into)):
                break
            j += 1
        return j

    def _late(self, mission: MissionPlan, obs: Observation):
        """(the gate's verdict, the upload's estimated sim s) for ``mission``
        as flown from where the vehicle will be when its upload lands, when
        that fails; None when it passes or the upload is quick. PX4 SIH took
        5.8 sim s at factor 5 for a 28-item route after a closure: the vehicle
        flew on round the lap past the route's start, and the turn to the
        route's next waypoint crossed the obstacle (-6.6 m)."""
        up = upload_estimate(obs.uploads, len(mission.points) + MISSION_EXTRA_ITEMS)
        if up is None or up < LATE_CHECK_S:
            return None
        verdict = self.check(mission, replace(obs, pose=self._projected_start(obs, lead=up)))
        return None if verdict.ok else (verdict, up)

    def check(self, mission: MissionPlan, obs: Observation, viewed: bool = True):
        """The gate for ``mission`` as flown from where the vehicle is now: its
        position, then the waypoints from :meth:`entry_row` on."""
        if not viewed:
            obs = self.view(obs)
        row = self.entry_row(mission, obs.pose)
        here = flown_path(obs.pose, obs.speed, mission, row, self.track_model)
        return gate(here, obs.obstacles, self.cfg.margin)

    def _failed(self, req: PlanRequest, result: PlanResult, obs: Observation) -> list:
        self.counts["no_safe_path"] += 1
        acts = [EventAction({"kind": "no_safe_path", "plan": req.kind, "reason": result.error,
                             "details": result.details}, "splinegon: no safe path", MAV_SEVERITY_WARNING)]
        if req.kind == "orbit":
            nb = result.details.get("neighbour_id")
            if nb is not None and int(nb) not in req.targets and len(req.targets) < JOINT_MAX:
                targets = tuple(req.targets) + (int(nb),)
                acts.append(EventAction({"kind": "orbit_joint", "obstacle_ids": list(targets)}))
                return acts + self._request(obs, "orbit", "joint", targets=targets)
            key = tuple(sorted(req.targets))
            self._orbit_tries[key] = self._orbit_tries.get(key, 0) + 1
            closed = {o.id for o in obs.obstacles if o.closed}
            if "entry" in result.error and self._orbit_tries[key] < ORBIT_TRIES and not set(req.targets) <= closed:
                # too close to turn onto the lap from here: loiter clear, then again
                self._enter_hold(obs, ORBIT_RETRY + result.error, acts)
                return acts
            self.orbit_done.update(req.targets)
            if not set(req.targets) <= closed:
                acts.append(EventAction({"kind": "orbit_impossible", "obstacle_ids": list(req.targets),
                                         "reason": result.error},
                                        "splinegon: cannot circle obstacle", MAV_SEVERITY_WARNING))
            if isinstance(self.mode, OrbitMode):
                # the lap being flown was checked; leave it for the route
                self.mode = RejoinMode(targets=tuple(req.targets), junction=0)
            return acts + self._request(obs, "route", "orbit_impossible")
        if req.kind == "hold":
            # nothing better: the current mission stays (it passed the gate once)
            self._retry_at = obs.t + self.cfg.retry_s
            if not isinstance(self.mode, HoldMode):
                self.mode = HoldMode(since=obs.t, reason=result.error, lap_s=math.inf)
            return acts
        if req.kind == "home":
            acts.append(EventAction({"kind": "give_up", "step": "rtl"}, "splinegon: RTL", MAV_SEVERITY_WARNING))
            self.mode = PausedMode(autopilot_mode="RTL")
            return acts + [CommandAction("rtl")]
        self._enter_hold(obs, result.error, acts)
        return acts

    def uploaded(self, mission: MissionPlan, ok: bool, obs: Observation) -> list:
        """The outcome of an UploadAction."""
        acts: list = []
        if self.uploading is mission:
            self.uploading = None
        evading, self._evading = self._evading, False
        if not ok:
            # the old mission stays on the autopilot: plan again shortly
            self._retry_at = obs.t + 0.5
            if self.flown is None:
                self._invalid_reason = "upload_failed"
            elif isinstance(self.mode, OrbitMode):
                self._last_orbit_check = -math.inf
            self._last_path_check = -math.inf
            return acts
        self.flown = mission
        # the vehicle flew on while the transfer ran: the guard looks at once
        self._last_guard = -math.inf
        if evading:
            # the mode stands; its own plan starts from the evasion loiter
            self._retry_at = obs.t
            self._last_orbit_check = -math.inf
            self._last_path_check = obs.t
            return acts
        kind = mission.kind
        mode = self.mode
        if kind == "orbit":
            self.counts["orbits"] += 1
            lap_s = self._lap_s(mission, obs)
            if isinstance(mode, OrbitMode) and set(mode.targets) <= set(mission.targets):
                self.mode = replace(mode, targets=mission.targets, lap_s=lap_s)
            else:
                self.mode = OrbitMode(targets=mission.targets, since=obs.t, lap_s=lap_s)
            self._last_orbit_check = obs.t
            self._onto_lap(mission, obs, acts)
        elif kind == "route":
            if isinstance(mode, RejoinMode):
                acts.append(EventAction({"kind": "rejoin_route", "obstacle_ids": list(mode.targets)}))
            elif isinstance(mode, HoldMode):
                acts.append(EventAction({"kind": "hold_released", "level": mode.level}))
            if not isinstance(mode, (DoneMode, PausedMode, HomeMode)):
                self.mode = RouteMode()
        elif kind == "hold":
            lap_s = self._lap_s(mission, obs)
            if isinstance(mode, HoldMode):
                self.mode = replace(mode, lap_s=lap_s)
            elif not isinstance(mode, (DoneMode, PausedMode, HomeMode)):
                self.mode = HoldMode(since=obs.t, reason=mission.reason, lap_s=lap_s)
        self._last_path_check = obs.t
        return acts

    # -- geometry --------------------------------------------------------------------------

    def _lap_s(self, mission: MissionPlan, obs: Observation) -> float:
        v = max(obs.speed, 5.0)
        if mission.kind == "orbit":
            return float(mission.meta.get("lap_m", 0.0)) / v or math.inf
        if mission.loiter is not None:
            return 2 * math.pi * mission.loiter.radius / v
        return math.inf

    def _path_check_due(self, obs: Observation) -> bool:
        if obs.t - self._last_path_check < self.cfg.path_check_period_s:
            return False
        self._last_path_check = obs.t
        return self.flown is not None

    def _remaining(self, obs: Observation) -> np.ndarray:
        """What the vehicle flies of the flown mission from where it is (M, 2):
        its tracking predicted from its pose toward the autopilot's current
        waypoint, then the chords."""
        return flown_path(obs.pose, obs.speed, self.flown, self._current_row(obs), self.track_model)

    def _current_row(self, obs: Observation) -> int:
        """The flown mission's waypoint row the autopilot steers to: what it
        reports, else the one after the nearest leg; for a start point and a
        loiter, the row :meth:`entry_row` sent it to (until the autopilot's
        next MISSION_CURRENT, up to 1 sim s after an upload, row 0 was
        assumed for a hold entered at its circle: the hold, predicted back to
        its start, looked 26 m worse than it was flown, and seed 5 of the suite
        swapped it for a turn into the gap it was leaving, -32.8 m)."""
        n = len(self.flown.points)
        mc = obs.mission_current
        if mc is not None and 0 <= int(mc) < n + (self.flown.loiter is not None):
            return int(mc)
        path = np.asarray(self.flown.points, float)
        if len(path) < 2:
            return self.entry_row(self.flown, obs.pose)
        k, _s, _d = _nearest_on(path, obs.pose[:2])
        return min(k + 1, n - 1)

    def quiet(self, obs: Observation, busy_s: float) -> bool:
        """Whether a transfer that holds the link for ``busy_s`` sim s (a
        geofence) may start now: nothing planned, sent or evaded, and the flown
        path keeps margin + GUARD_PAD_M for that long plus the evasion horizon
        (an evasion behind a fence transfer waited 3 sim s and flew into seed
        4's obstacle)."""
        if (self.flown is None or self.flown.reason == "evade" or self.pending is not None
                or self.uploading is not None or self._evading):
            return False
        obs = self.view(obs)
        reach = max(obs.speed, 5.0) * max(0.0, busy_s) + self._evade_horizon(obs)
        return first_conflict(self._remaining(obs), obs.obstacles, self.cfg.margin + GUARD_PAD_M) > reach

    def _path_clear(self, obs: Observation) -> bool:
        """Whether the flown path ahead keeps margin + GUARD_PAD_M (a re-plan
        comes before the gate would refuse what is flown)."""
        if self.flown is None:
            return True
        return first_conflict(self._remaining(obs), obs.obstacles, self.cfg.margin + GUARD_PAD_M) == math.inf

    def _projected_start(self, obs: Observation, lead: float | None = None, remaining=None) -> tuple:
        """Where the vehicle will be when a plan made now lands (x, y, heading):
        along the flown mission when it follows one, else along its velocity."""
        if lead is None:
            lead = min(self.cfg.plan_lead_max_s, max(self.cfg.plan_lead_s, 1.2 * obs.latency_s))
        x, y, h = float(obs.pose[0]), float(obs.pose[1]), float(obs.pose[2])
        dist = max(obs.speed, 1.0) * lead
        if self.flown is not None and len(self.flown.points):
            path = self._remaining(obs) if remaining is None else remaining
            if len(path) >= 2:
                return _walk(path, 0, 0.0, dist)
        vx, vy = obs.velocity
        return (x + vx * lead, y + vy * lead, h)

    def _onto_lap(self, mission: MissionPlan, obs: Observation, acts: list) -> None:
        """Move each pending waypoint that lies within the planning margin of a
        target of the orbit being flown to the lap's nearest point (ENU m). The
        lap is the closest safe approach the flight makes to it anyway: it is
        reached there, not by a detour back after the boundary closed (seed 4
        flew a 30 s loop back to a waypoint moved after its obstacle's lap)."""
        pts = np.asarray(mission.points, float)
        if mission.loop_from is None or not 1 <= mission.loop_from < len(pts) - 1:
            return
        have = {o.id: o for o in obs.obstacles if len(o.ring) >= 3}
        zones = [g for _o, g in self._margin_zones([have[i] for i in mission.targets if i in have])]
        if not zones:
            return
        lap = LinearRing(pts[mission.loop_from:])
        self._on_lap = set()
        for i, s in enumerate(self.wp_state):
            p = Point(*self.route[i])
            if s != "pending" or not any(z.contains(p) for z in zones):
                continue
            q = lap.interpolate(lap.project(p))
            self._move_waypoint(i, np.array([q.x, q.y]), p.distance(q), acts, onto="orbit_lap")
            self._on_lap.add(i)

    def _place_waypoints(self, obstacles, acts: list) -> None:
        """Move each pending waypoint that lies within the planning margin of an
        obstacle to the nearest point clear of all of them, or drop it."""
        need = self.cfg.margin + self.cfg.tracking_allowance
        polys = self._margin_zones(obstacles)
        self._on_lap = set()

        for i, s in enumerate(self.wp_state):
            if s != "pending":
                continue
            p = Point(*self.route[i])
            hits = [g for _o, g in polys if g.contains(p)]
            if not hits:
                if self.wp_moved[i] is not None:
                    self.targets[i] = self.route[i]
                    self.wp_moved[i] = None
                    acts.append(EventAction({"kind": "waypoint_restored", "index": i},
                                            f"splinegon: waypoint {i} clear again, flown as given",
                                            MAV_SEVERITY_NOTICE))
                continue

            blocked = unary_union([g for _o, g in polys])
            edge = blocked.buffer(max(1.0, MOVE_SLACK_RADII * self.cfg.turn_radius), quad_segs=8)
            geoms = [edge] if edge.geom_type == "Polygon" else list(edge.geoms)
            best = None
            for g in geoms:
                q = g.exterior.interpolate(g.exterior.project(p))
                dd = p.distance(q)
                if not blocked.contains(q) and (best is None or dd < best[0]):
                    best = (dd, q)
            if best is None or best[0] > 3 * need + max(o.bound() for o in obstacles):
                self.wp_state[i] = "dropped"
                acts.append(EventAction({"kind": "waypoint_dropped", "index": i,
                                         "why": "inside an obstacle, no safe point near"},
                                        f"splinegon: waypoint {i} dropped", MAV_SEVERITY_WARNING))
                continue
            self._move_waypoint(i, np.array([best[1].x, best[1].y]), best[0], acts)

    def _moved_waypoint_clear(self, obs: Observation) -> bool:
        """Whether a pending waypoint moved off an obstacle (not onto a lap) now
        stands clear of every obstacle's planning margin where it was given:
        it was moved off what an open boundary might hide, and the laser has
        since seen that air (the route is then planned to it as given)."""
        moved = [i for i, s in enumerate(self.wp_state)
                 if s == "pending" and self.wp_moved[i] is not None and i not in self._on_lap]
        if not moved:
            return False
        zones = [g for _o, g in self._margin_zones([o for o in obs.obstacles if len(o.ring) >= 3])]
        return any(not any(g.contains(Point(*self.route[i])) for g in zones) for i in moved)

    def _margin_zones(self, obstacles) -> list:
        """[(obstacle, its planning margin zone)]: the ring grown by the margin,
        the tracking allowance and its bound (ENU m), which waypoints keep out of."""
        need = self.cfg.margin + self.cfg.tracking_allowance
        return [(o, ring_polygon(o.ring).buffer(need + o.bound(), quad_segs=8)) for o in obstacles]

    def _move_waypoint(self, i: int, q: np.ndarray, by_m: float, acts: list, onto: str | None = None) -> None:
        """Fly to ``q`` (ENU m) for waypoint ``i``; reported when it moved more than MOVE_REPORT_M."""
        old = self.wp_moved[i]
        self.targets[i] = q
        self.wp_moved[i] = q
        if old is None or float(np.hypot(*(q - old))) > MOVE_REPORT_M:
            ev = {"kind": "waypoint_moved", "index": i, "to": [float(q[0]), float(q[1])], "by_m": round(float(by_m), 1)}
            if onto:
                ev["onto"] = onto
            acts.append(EventAction(ev, f"splinegon: waypoint {i} moved" + (" onto the orbit" if onto else ""),
                                    MAV_SEVERITY_NOTICE))


def _nearest_on(path: np.ndarray, p) -> tuple[int, float, float]:
    """(segment index k, fraction s along it, distance m) of the point of the
    polyline ``path`` nearest ``p``."""
    a = path[:-1]
    b = path[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    s = np.clip(np.einsum("ij,ij->i", np.asarray(p, float)[None, :] - a, ab) / L2, 0.0, 1.0)
    q = a + s[:, None] * ab
    d = np.hypot(q[:, 0] - p[0], q[:, 1] - p[1])
    k = int(np.argmin(d))
    return k, float(s[k]), float(d[k])


def _polyline_to(path: np.ndarray, dist: float) -> np.ndarray:
    """The first ``dist`` m of the polyline ``path`` (M, 2), ENU m: its
    points up to there and the point at ``dist`` (all of it when shorter)."""
    pts = np.asarray(path, float).reshape(-1, 2)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    k = int(np.searchsorted(cum, dist, side="right"))
    if k >= len(pts):
        return pts
    return np.vstack([pts[:k], [_walk(pts, 0, 0.0, dist)[:2]]])


def _walk(path: np.ndarray, k: int, s: float, dist: float) -> tuple:
    """The pose ``dist`` m along ``path`` from fraction ``s`` of segment ``k``."""
    x0 = path[k] + s * (path[k + 1] - path[k])
    left = float(dist)
    i = k
    cur = x0
    while True:
        seg = path[i + 1] - cur
        L = float(np.hypot(*seg))
        d = path[i + 1] - path[i]
        h = math.atan2(d[1], d[0])
        if L >= left or i + 2 >= len(path):
            f = min(1.0, left / L) if L > 1e-9 else 0.0
            q = cur + f * seg
            return (float(q[0]), float(q[1]), h)
        left -= L
        cur = path[i + 1]
        i += 1
