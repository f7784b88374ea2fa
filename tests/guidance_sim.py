"""A closed loop for the guidance core in sim time alone: a kinematic fixed
wing that flies missions as ArduPlane does (line tracking to each waypoint,
the finish line, DO_JUMP, a loiter at the end), an ideal laser mapper, and
the planning and upload latencies of a service running at a high speedup.

It never looks at the wall clock, so a loaded machine changes nothing but
how long it takes. The true shapes are read here only to play the world:
guidance sees only what the mapper made of them.

ENU metres, radians CCW from east, sim seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.guidance import (EventAction, Guidance, GuidanceConfig, MapObstacle, Observation, PlanAction,
                              UploadAction, solve)

GRAVITY = 9.80665
#: ArduPlane's L1 look-ahead, in seconds of flight
L1_S = 2.0
#: a truth boundary point counts as seen within this of a laser return (m)
SEEN_M = 3.0
#: fraction of the truth boundary seen that closes an obstacle
CLOSE_FRACTION = 0.97
#: bound claimed for a closed obstacle (m): what the real map claims, about
CLOSED_BOUND_M = 1.5


@dataclass
class SimResult:
    trajectory: np.ndarray
    min_clearance: float
    clearance_by_obstacle: list
    in_range: set
    found: set
    closed: set
    route_complete: bool
    t_end: float
    t_goal: float
    events: list = field(default_factory=list)
    waypoints: list = field(default_factory=list)

    def kinds(self) -> list:
        return [e["kind"] for e in self.events]


class _Mapper:
    """An ideal mapper: the true boundary points the laser has touched, in ring order."""

    def __init__(self, shapes, laser_range, sectors=72):
        self.shapes = shapes
        self.range = laser_range
        self.angles = np.arange(sectors) * (2 * math.pi / sectors)
        self.rings = []
        for s in shapes:
            b = np.asarray(s.boundary, float)
            seg = np.hypot(*np.diff(np.vstack([b, b[:1]]), axis=0).T)
            step = max(1, int(round(2.0 / max(np.median(seg), 1e-6))))
            self.rings.append(b[::step])
        self.seen = [np.zeros(len(r), bool) for r in self.rings]

    def scan(self, pos):
        from sitl_stub.shapes import raycast

        d = raycast(self.shapes, np.asarray(pos, float), self.angles, self.range)
        hit = np.isfinite(d) & (d < self.range)
        if not hit.any():
            return
        pts = np.column_stack([pos[0] + d[hit] * np.cos(self.angles[hit]), pos[1] + d[hit] * np.sin(self.angles[hit])])
        # a return stands for the stretch of boundary between it and the next
        # ray's: half the angle between rays at its range either side
        half = 0.5 * (self.angles[1] - self.angles[0]) * d[hit] if len(self.angles) > 1 else np.zeros(hit.sum())
        reach = np.maximum(SEEN_M, half + 1.0)
        for i, ring in enumerate(self.rings):
            dd = np.hypot(ring[:, None, 0] - pts[None, :, 0], ring[:, None, 1] - pts[None, :, 1])
            self.seen[i] |= (dd < reach[None, :]).any(axis=1)

    def obstacles(self):
        out = []
        for i, (ring, seen) in enumerate(zip(self.rings, self.seen)):
            frac = float(seen.mean())
            if seen.sum() < 5:
                continue
            closed = frac >= CLOSE_FRACTION
            r = ring if closed else ring[seen]
            ext = float(np.ptp(r, axis=0).max())
            out.append(MapObstacle(id=i + 1, ring=r, closed=closed,
                                   bound_m=CLOSED_BOUND_M if closed else 0.5 * ext, coverage=frac))
        return out


class _Autopilot:
    """Flies a mission: waypoints tracked along their legs, DO_JUMP, end loiter."""

    def __init__(self, x, y, heading, airspeed, max_bank, wind, acceptance=15.0):
        self.x, self.y, self.h = x, y, heading
        self.v = airspeed
        self.rate = GRAVITY * math.tan(max_bank) / airspeed
        self.wind = np.asarray(wind, float)
        self.acc = acceptance
        self.wps: list = []
        self.loop_from = None
        self.loiter = None
        self.cur = 0
        self.prev = (x, y)

    def load(self, mission, row):
        self.wps = [tuple(p) for p in np.asarray(mission.points, float)]
        self.loop_from = mission.loop_from
        self.loiter = mission.loiter
        self.cur = row
        self.prev = (self.x, self.y)

    def _aim(self):
        L1 = L1_S * self.v
        if self.cur < len(self.wps):
            a = np.array(self.prev)
            b = np.array(self.wps[self.cur])
            ab = b - a
            n = float(np.hypot(*ab))
            p = np.array([self.x, self.y])
            if n < 1e-6:
                return b
            u = ab / n
            s = float(np.clip((p - a) @ u, 0.0, n))
            return a + min(n, s + L1) * u
        if self.loiter is not None:
            c = np.array(self.loiter.center, float)
            R = self.loiter.radius
            ang = math.atan2(self.y - c[1], self.x - c[0])
            sgn = -1.0 if self.loiter.clockwise else 1.0
            return c + R * np.array([math.cos(ang + sgn * L1 / R), math.sin(ang + sgn * L1 / R)])
        return np.array([self.x + math.cos(self.h), self.y + math.sin(self.h)])

    def step(self, dt):
        if self.cur < len(self.wps):
            b = np.array(self.wps[self.cur])
            a = np.array(self.prev)
            p = np.array([self.x, self.y])
            past = float((p - b) @ (b - a)) > 0 if float(np.hypot(*(b - a))) > 1e-6 else True
            if np.hypot(*(p - b)) < self.acc or past:
                self.prev = tuple(b)
                self.cur += 1
                if self.cur >= len(self.wps) and self.loop_from is not None:
                    self.cur = self.loop_from
        aim = self._aim()
        want = math.atan2(aim[1] - self.y, aim[0] - self.x)
        err = (want - self.h + math.pi) % (2 * math.pi) - math.pi
        self.h += float(np.clip(err, -self.rate * dt, self.rate * dt))
        vx = self.v * math.cos(self.h) + self.wind[0]
        vy = self.v * math.sin(self.h) + self.wind[1]
        self.x += vx * dt
        self.y += vy * dt
        return vx, vy


def run(world, plan_latency_s=4.0, upload_latency_s=1.0, dt=0.2, margin=20.0, standoff=50.0,
        turn_radius_factor=1.3, time_factor=3.0) -> SimResult:
    """Fly ``world`` (sitl_stub.world.World) with guidance in the loop."""
    from service.planning import shortest_path

    v = world.vehicle
    cfg = GuidanceConfig(turn_radius=turn_radius_factor * v.min_turn_radius, margin=margin, standoff=standoff,
                         laser_range=world.sensors.laser.max_range)
    g = Guidance(cfg, world.route)
    ap = _Autopilot(v.start[0], v.start[1], v.heading, v.airspeed, v.max_bank, world.wind)
    mapper = _Mapper(world.shapes, world.sensors.laser.max_range)
    # the time goal: 3x the route's Dubins length at airspeed
    pose = (v.start[0], v.start[1], v.heading)
    length = 0.0
    for w in world.route:
        hd = math.atan2(w[1] - pose[1], w[0] - pose[0])
        p = shortest_path(pose, (w[0], w[1], hd), cfg.turn_radius)
        length += p.length
        pose = (w[0], w[1], hd)
    t_goal = time_factor * length / v.airspeed
    t_max = max(t_goal * 1.5, 600.0)
    queue: list = []   # (due t, kind, payload)
    events: list = []
    traj = []
    t = 0.0
    vel = (0.0, 0.0)
    next_scan = 0.0
    latency = plan_latency_s + upload_latency_s
    in_range = set()

    def observe():
        return Observation(t=t, pose=(ap.x, ap.y, ap.h), velocity=vel, obstacles=tuple(mapper.obstacles()),
                           autopilot_mode="AUTO", latency_s=latency, upload_latency_s=upload_latency_s,
                           # the row it flies to, as MISSION_CURRENT tells the service
                           mission_current=ap.cur if ap.wps else None)

    def handle(acts, o):
        for a in acts:
            if isinstance(a, EventAction):
                events.append({"t": t, **a.event})
            elif isinstance(a, PlanAction):
                queue.append((t + plan_latency_s, "plan", solve(a.request)))
            elif isinstance(a, UploadAction):
                queue.append((t + upload_latency_s, "upload", a.mission))

    while t < t_max:
        if t >= next_scan:
            mapper.scan((ap.x, ap.y))
            next_scan = t + 0.5
            for i, s in enumerate(world.shapes):
                if float(s.distance(np.array([[ap.x, ap.y]]))[0]) < world.sensors.laser.max_range:
                    in_range.add(i + 1)
            o = observe()
            handle(g.tick(o), o)
            for item in sorted([q for q in queue if q[0] <= t], key=lambda q: q[0]):
                queue.remove(item)
                o = observe()
                if item[1] == "plan":
                    handle(g.planned(item[2], o), o)
                else:
                    ap.load(item[2], g.entry_row(item[2], (ap.x, ap.y)))
                    handle(g.uploaded(item[2], True, o), o)
            if g.route_complete or g.home_reached:
                break
        vel = ap.step(dt)
        traj.append((ap.x, ap.y))
        t += dt
    tr = np.asarray(traj, float)
    clear = [float(s.distance(tr).min()) if not s.contains(tr).any() else -1.0 for s in world.shapes]
    found = {o.id for o in mapper.obstacles()}
    closed = {o.id for o in mapper.obstacles() if o.closed}
    return SimResult(trajectory=tr, min_clearance=min(clear) if clear else math.inf, clearance_by_obstacle=clear,
                     in_range=in_range, found=found, closed=closed, route_complete=g.route_complete, t_end=t,
                     t_goal=t_goal, events=events, waypoints=g.waypoint_report())
