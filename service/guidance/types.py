"""The guidance core's vocabulary: what it is told, what it says, the modes.

Frames and units throughout: ENU metres about the map origin, headings
radians counter-clockwise from east, times sim seconds (the telemetry's own
clock). Nothing here knows MAVLink, zenoh or the wall clock.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MapObstacle", "Observation", "GuidanceConfig", "Loiter", "MissionPlan", "PlanRequest", "PlanResult",
    "RouteMode", "OrbitMode", "RejoinMode", "HoldMode", "PausedMode", "DoneMode", "HomeMode", "Mode",
    "PlanAction", "UploadAction", "CommandAction", "EventAction", "WAYPOINT_STATES",
]


#: at most this many obstacles orbited together (their hull): the suite's
#: worlds have up to 5, and a cluster of 5 with 3 in one lap left 4 open
JOINT_MAX = 5

@dataclass(frozen=True, eq=False)
class MapObstacle:
    """One mapped obstacle as guidance sees it: ``ring`` (N, 2) ENU m, closed ring
    (first point not repeated); ``bound_m`` the map's honest bound (m). An open
    one's ``ring`` is, with ``fitted``, the map's splinegon (its own guess
    across the unseen side, densified); without, what the laser touched (the
    map's bin means) in order counter-clockwise about the obstacle's centre,
    the gap across the unseen side its longest edge."""

    id: int
    ring: np.ndarray
    closed: bool
    bound_m: float
    coverage: float = 0.0
    fitted: bool = False
    #: an open one's returns as the map holds them (its bin means, (K, 2) ENU
    #: m): a fitted ring's guess across the gap is no return, and the swept
    #: free region may cut it away; None: ``ring`` is what was touched
    seen: np.ndarray | None = None
    #: a foreign obstacle its vehicle is circumnavigating now: that vehicle's
    #: name ("" for none, and for every own obstacle)
    claimed_by: str = ""

    def bound(self) -> float:
        """Clearance (m) the bound adds: a closed boundary's bound; an open one's
        is the chord across its unseen side, which the laser sees before the
        vehicle gets there (the orbit re-plans as it grows), so 0 here."""
        b = float(self.bound_m)
        return b if self.closed and math.isfinite(b) else 0.0


@dataclass(frozen=True)
class Observation:
    """What guidance knows at sim time ``t``.

    ``pose`` (x, y, heading) or None before the first fix; ``velocity`` (vx, vy)
    m/s; ``autopilot_mode`` a mode name ("AUTO", "RTL", "MANUAL", ...) or None
    when unknown; ``armed``; ``mission_current`` the autopilot's current item
    (our numbering: 0 is the first uploaded waypoint) or None; ``latency_s``
    the sim seconds a plan plus its upload has recently taken;
    ``upload_latency_s`` the sim seconds an evasion's upload alone has
    recently taken (sent to landed), or None before one has been timed;
    ``wind`` (wx, wy) m/s ENU (where the air moves to) and ``airspeed`` m/s as
    estimated (service.navigation.wind), or None while unknown; ``free``
    the swept free region the unseen sides are clipped by; ``uploads`` the
    recent planned (not evasion) uploads as (items, sim s from sent to landed) pairs, the
    newest last (:func:`upload_estimate` reads them).
    """

    t: float
    pose: tuple | None
    velocity: tuple = (0.0, 0.0)
    obstacles: tuple = ()
    autopilot_mode: str | None = None
    armed: bool = True
    mission_current: int | None = None
    latency_s: float = 0.0
    link_ok: bool = True
    upload_latency_s: float | None = None
    wind: tuple | None = None
    airspeed: float | None = None
    #: what the laser has swept and found empty (a shapely geometry, ENU m,
    #: mapping.freespace) and its version, or None
    free: object = None
    free_version: int = 0
    uploads: tuple = ()

    @property
    def speed(self) -> float:
        return float(math.hypot(*self.velocity))


def upload_estimate(uploads, items: int) -> float | None:
    """sim s an upload of ``items`` mission items will take from sent to
    landed, from recent (items, sim s) pairs: a least-squares line
    a + b * items where the pairs span several sizes (a transfer's cost grows
    with its items: PX4 SIH at factor 5 took 2 sim s for 9 and 5.8 for 28),
    else the slowest per-item rate seen times ``items`` (its fixed cost then
    makes it an over-estimate). None before any upload is timed."""
    a = np.asarray(uploads, float).reshape(-1, 2)
    a = a[(a[:, 0] > 0) & np.isfinite(a[:, 1])]
    if not len(a):
        return None
    n, s = a[:, 0], a[:, 1]
    if len(a) >= 3 and np.ptp(n) >= 4:
        b, c = np.polyfit(n, s, 1)
        if b >= 0.0:
            return float(max(0.0, c + b * items, s.min()))
    return float((s / n).max() * items)


@dataclass(frozen=True)
class GuidanceConfig:
    """Distances m, times sim s."""

    #: the planning turn radius: the vehicle's tightest turn times
    #: PLANNING_TURN_FACTOR (wind makes the ground track wider than the air's)
    turn_radius: float = 60.0
    margin: float = 20.0
    standoff: float = 50.0
    laser_range: float = 120.0
    reach_radius: float = 40.0
    sagitta: float = 2.0
    #: what the autopilot's tracking of the sampled chords cuts off (m): planned
    #: paths keep margin + this + the bound; the gate checks margin + the bound
    tracking_allowance: float = 15.0
    #: the vehicle's tightest air-relative turn (m), the bank limit the
    #: track model flies to (it adds the wind itself); None: turn_radius /
    #: PLANNING_TURN_FACTOR. At the planning radius the model turned wider
    #: than the autopilot does (with the roll lag: 13 m p50 off the stub's
    #: track over 12 s of a waypoint intercept, 5 m round a loiter; at this,
    #: 2.7 m both: tests/test_stub_loiter.py)
    vehicle_turn_radius: float | None = None
    #: the autopilot's waypoint tracking (ArduPlane NAVL1_PERIOD s,
    #: NAVL1_DAMPING; the waypoints' acceptance radius m), which the gate
    #: predicts (guidance.track)
    l1_period: float = 15.0
    l1_damping: float = 0.75
    acceptance: float = 15.0
    #: the orbit's standoff stays within this fraction of the laser range
    laser_fraction: float = 0.6
    #: the plan starts where the vehicle will be after this (or the measured latency)
    plan_lead_s: float = 1.5
    plan_lead_max_s: float = 15.0
    #: sim s the vehicle orbits on after the boundary closed (the mapper closes at 90 %
    #: of its angular bins seen; the lap goes on to see the rest) ...
    orbit_after_close_s: float = 15.0
    #: ... or this long after it closed once every bin of every target is seen
    #: (5 s left bounds of 0.5 m over 0.76 m errors in one suite run: seed 2);
    #: then the lap is left where the vehicle heads within this of the next
    #: waypoint (deg), at the latest a lap later (a rejoin that starts heading
    #: away from it flies a loop back)
    orbit_after_full_s: float = 10.0
    rejoin_heading_deg: float = 60.0
    #: laps round one obstacle before closing it is given up
    max_laps: float = 3.0
    #: sim s between checks of the flown path against the growing map
    path_check_period_s: float = 1.0
    orbit_check_period_s: float = 1.5
    #: sim s between two plans after no safe path
    retry_s: float = 3.0
    #: hold escalation, in laps of the hold circle: wider options, skip the next
    #: waypoint, go home
    hold_wide_laps: float = 1.0
    hold_skip_laps: float = 2.0
    hold_home_laps: float = 4.0
    #: a plan refused by the gate is re-planned at most this often before holding
    max_refusals: int = 3

    def orbit_standoffs(self) -> tuple[float, float]:
        """(least, wanted) orbit standoff, m: at least margin + tracking
        allowance; ``standoff`` where that is within ``laser_fraction`` of the
        laser range (the laser's error across the boundary grows with range)."""
        lo = self.margin + self.tracking_allowance
        return lo, max(lo, min(self.standoff, self.laser_fraction * self.laser_range))


#: the planning turn radius over the vehicle's tightest turn (the demo's, and
#: the track model's default back from a given planning radius)
PLANNING_TURN_FACTOR = 1.3


@dataclass(frozen=True)
class Loiter:
    """A loiter circle: centre (x, y) ENU m, radius m, clockwise or not."""

    center: tuple
    radius: float
    clockwise: bool

    def polyline(self, step: float = 5.0) -> np.ndarray:
        """The circle (n + 1, 2), closed, in the sense it is flown (points
        ``step`` m apart at most): the track model follows it in that order."""
        n = max(24, int(math.ceil(2 * math.pi * self.radius / step)))
        a = np.linspace(0.0, -2 * math.pi if self.clockwise else 2 * math.pi, n + 1)
        return np.column_stack([self.center[0] + self.radius * np.cos(a), self.center[1] + self.radius * np.sin(a)])


@dataclass(frozen=True, eq=False)
class MissionPlan:
    """A mission in ENU: ``points`` (M, 2), row 0 the planned start (where the
    vehicle will be when it lands), then the waypoints; every row is uploaded
    and the vehicle is sent to the first one still ahead of it
    (:meth:`Guidance.entry_row`).
    ``loop_from``: after the last waypoint the mission jumps back to waypoint
    row ``loop_from`` (an orbit's lap; None: no loop); ``loiter``: a circle
    flown at the end (None: the mission just ends).
    """

    points: np.ndarray
    loop_from: int | None = None
    loiter: Loiter | None = None
    kind: str = "route"
    reason: str = ""
    targets: tuple = ()
    meta: dict = field(default_factory=dict)

    def flown(self, row: int = 0) -> np.ndarray:
        """The polyline the vehicle flies (M', 2) from waypoint row ``row`` on:
        the waypoints, the loop's lap once more, the loiter circle (entered at
        its nearest point)."""
        pts = np.asarray(self.points, float)
        parts = [pts[row:]]
        if self.loop_from is not None and 1 <= self.loop_from < len(pts):
            parts.append(pts[self.loop_from:])
        elif self.loiter is not None:
            circle = self.loiter.polyline()
            end = pts[-1]
            k = int(np.argmin(np.hypot(circle[:, 0] - end[0], circle[:, 1] - end[1])))
            parts.append(np.roll(circle[:-1], -k, axis=0))
        return np.vstack(parts)


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """One planning job for :func:`service.guidance.solve.solve` (pure, picklable).

    ``kind``: "route" (through ``waypoints``), "orbit" (round the obstacles
    ``targets``), "hold" (a safe loiter near ``start``), "home" (to
    ``waypoints[0]``). ``rings``/``ids``/``extra`` every mapped obstacle: its
    ring, its id and the clearance (m) it needs beyond ``margin`` (its bound).
    ``margin``: the planning margin (m, with the tracking allowance);
    ``gate_margin``: the margin the gate will check (m).
    """

    id: int
    kind: str
    start: tuple
    waypoints: np.ndarray
    rings: tuple
    ids: tuple
    extra: tuple
    radius: float
    margin: float
    sagitta: float
    gate_margin: float = 0.0
    targets: tuple = ()
    standoffs: tuple = (50.0, 50.0)
    laser_range: float = 120.0
    wide: bool = False
    reason: str = ""
    #: radius (m) of a hold's loiter; 0: HOLD_RADIUS_FACTOR turn radii
    loiter_radius: float = 0.0


@dataclass(frozen=True, eq=False)
class PlanResult:
    """What :func:`solve` found: a ``mission``, or ``error`` with ``details``."""

    id: int
    kind: str
    mission: MissionPlan | None = None
    error: str = ""
    details: dict = field(default_factory=dict)
    dropped: tuple = ()

    @property
    def ok(self) -> bool:
        return self.mission is not None


# -- the modes (paper section II: follow the route, circle what is found, rejoin) --

@dataclass(frozen=True)
class RouteMode:
    """Following the route (through the remaining waypoints)."""

    name: str = "route"


@dataclass(frozen=True)
class OrbitMode:
    """Circumnavigating ``targets`` (obstacle ids) since ``since``; ``lap_s`` the
    sim s one lap takes; ``closed_at`` when every target closed."""

    targets: tuple
    since: float
    lap_s: float = math.inf
    closed_at: float | None = None
    name: str = "orbit"


@dataclass(frozen=True)
class RejoinMode:
    """Leaving an orbit of ``targets``: the mission flies on round it to the
    rejoin point, then the route; back to RouteMode once past ``junction``
    (the mission's waypoint row where the orbit ends)."""

    targets: tuple
    junction: int
    name: str = "rejoin"


@dataclass(frozen=True)
class HoldMode:
    """No safe path: loitering clear of everything since ``since``; ``level``
    counts escalations (0 retry, 1 wider options, 2 a waypoint skipped, 3 home)."""

    since: float
    reason: str
    lap_s: float = math.inf
    level: int = 0
    name: str = "hold"


@dataclass(frozen=True)
class PausedMode:
    """The autopilot left AUTO by itself or by a pilot: guidance does not steer."""

    autopilot_mode: str
    resume: object = None
    name: str = "paused"


@dataclass(frozen=True)
class HomeMode:
    """Gave up on the route: going home (the map origin)."""

    reason: str
    name: str = "home"


@dataclass(frozen=True)
class DoneMode:
    """Every reachable waypoint reached."""

    name: str = "done"


Mode = RouteMode | OrbitMode | RejoinMode | HoldMode | PausedMode | HomeMode | DoneMode

#: a route waypoint's state in the summary
WAYPOINT_STATES = ("pending", "reached", "moved", "dropped")


# -- what guidance asks the shell to do --

@dataclass(frozen=True, eq=False)
class PlanAction:
    """Run ``solve(request)`` (off the telemetry loop) and hand the result to ``Guidance.planned``."""

    request: PlanRequest


@dataclass(frozen=True, eq=False)
class UploadAction:
    """Upload ``mission`` (checked by the gate) and make its first waypoint current;
    report the outcome to ``Guidance.uploaded``."""

    mission: MissionPlan


@dataclass(frozen=True)
class CommandAction:
    """An autopilot command by name: "rtl"."""

    name: str


@dataclass(frozen=True)
class EventAction:
    """An event for the bus and the summary: ``{"kind": ..., ...}`` (``t`` added by the core)."""

    event: dict
    text: str | None = None
    severity: int = 6


def replace(obj, **kw):
    return dataclasses.replace(obj, **kw)
