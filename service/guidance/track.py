"""What the autopilot will fly: its waypoint tracking predicted from the
vehicle's pose, so that the gate checks the turns it makes and not only the
chords between waypoints.

An autopilot flies a waypoint mission with a line-tracking law (ArduPlane's
L1, PX4's NPFG are of one family, Park, Deyst and How 2004): it turns, at up
to its bank limit, onto the line from the previous waypoint to the current
one, and takes the next one when inside its acceptance distance or past the
current one's finish line. Two things the chords alone do not show follow
from that: a waypoint behind the vehicle is reached by a turn in whichever
sense is shorter, which may sweep across an obstacle, and the turn onto each
new line starts early. :func:`predict` simulates that law over the first few
hundred metres; beyond them the chords are what it flies.

In a wind the law steers the ground velocity (ArduPlane's L1 works on the
GPS ground speed vector) while the bank limit binds the turn through the air:
the heading turns at most at airspeed / turn radius, and downwind the ground
track of that turn is (1 + W/Va)^2 times wider. The model's ``wind`` and
``airspeed`` (the service's estimate, service.navigation.wind) carry that;
with no wind the prediction is the still-air one.

ENU metres, radians CCW from east. Pure (numpy and math).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import MissionPlan

#: standard gravity, m/s^2
GRAVITY_M_S2 = 9.80665
#: a loiter not yet circled is flown to as a waypoint while more than this
#: many radii from its centre (ArduPlane's Plane::update_loiter)
LOITER_LINE_RADII = 3.0

__all__ = ["TrackModel", "predict", "predict_loiter", "flown_path", "air_heading"]


@dataclass(frozen=True)
class TrackModel:
    """The autopilot's waypoint tracking. ``turn_radius`` m (its tightest
    turn), ``period`` s and ``damping`` its L1 law's (ArduPlane NAVL1_PERIOD,
    NAVL1_DAMPING), ``acceptance`` m the waypoints' acceptance radius (the
    service sends it as NAV_WAYPOINT param2, which ArduPlane then takes instead
    of its turn distance from WP_RADIUS)."""

    turn_radius: float = 60.0
    period: float = 15.0
    damping: float = 0.75
    acceptance: float = 15.0
    #: m flown per integration step
    step: float = 3.0
    #: m predicted before the chords take over (at least this many turn radii)
    horizon_radii: float = 8.0
    horizon_min_m: float = 400.0
    #: (wx, wy) m/s ENU, where the air moves to; ``airspeed`` m/s (0: the
    #: speed given to :func:`predict` is the airspeed, in still air)
    wind: tuple = (0.0, 0.0)
    airspeed: float = 0.0
    #: the bank follows its command with this time constant (s) at no more
    #: than this rate (rad/s), from wings level: a turn begins about a second
    #: after it is asked for (the stub's roll, like ArduPlane's roll loop;
    #: instantaneous, a loiter entered from the far side was predicted 20-90 m
    #: tighter than the stub flew it)
    roll_tau: float = 0.25
    roll_rate: float = math.radians(60.0)

    def air(self, speed: float) -> tuple[float, float, float]:
        """(airspeed m/s, wind x, wind y) for a vehicle at ground ``speed`` m/s."""
        wx, wy = float(self.wind[0]), float(self.wind[1])
        if self.airspeed > 0.0:
            return max(float(self.airspeed), 5.0), wx, wy
        return max(float(speed), 8.0), 0.0, 0.0


class _Roll:
    """The bank (+ left, rad) lagging its command: a first-order lag of
    ``tau`` s, rate-limited to ``rate`` rad/s, within the bank limit."""

    __slots__ = ("phi", "tau", "rate", "limit")

    def __init__(self, model: TrackModel, amax: float):
        self.phi = 0.0
        self.tau = max(float(model.roll_tau), 1e-3)
        self.rate = float(model.roll_rate)
        self.limit = math.atan2(amax, GRAVITY_M_S2)

    def accel(self, acc_cmd: float, dt: float) -> float:
        """The lateral acceleration (m/s^2, + left) flown over the next ``dt`` s."""
        cmd = max(-self.limit, min(self.limit, math.atan2(acc_cmd, GRAVITY_M_S2)))
        want = (cmd - self.phi) * (1.0 - math.exp(-dt / self.tau))
        step = self.rate * dt
        self.phi += max(-step, min(step, want))
        return GRAVITY_M_S2 * math.tan(self.phi)


def _ground(psi: float, va: float, wx: float, wy: float) -> tuple[float, float, float]:
    """Ground velocity (gx, gy) m/s and speed of air heading ``psi`` rad."""
    gx, gy = va * math.cos(psi) + wx, va * math.sin(psi) + wy
    return gx, gy, max(math.hypot(gx, gy), 1.0)


def air_heading(course: float, va: float, wx: float, wy: float) -> float:
    """The air heading (rad) whose ground velocity runs along ``course`` (rad)
    at airspeed ``va`` in the wind (wx, wy) m/s: the crab into a cross wind."""
    cross = -wx * math.sin(course) + wy * math.cos(course)      # wind left of the course
    return course - math.asin(max(-1.0, min(1.0, cross / max(va, 1e-6))))


def _line_accel(x: float, y: float, psi: float, ax: float, ay: float, ux: float, uy: float, va: float, wx: float,
                wy: float, lk: float, k_gain: float) -> tuple[float, float]:
    """The L1 law's lateral acceleration (m/s^2, + left, not yet bank-limited)
    onto the line from (``ax``, ``ay``) along the unit vector (``ux``, ``uy``)
    (ENU m) at (``x``, ``y``), air heading ``psi``, and the ground speed
    (m/s); ``lk`` s the L1 distance per m/s of ground speed, ``k_gain`` its
    gain."""
    xt = ux * (y - ay) - uy * (x - ax)              # + left of the line
    gx, gy, vg = _ground(psi, va, wx, wy)
    hx, hy = gx / vg, gy / vg
    l1 = max(lk * vg, 1.0)
    nu2 = math.atan2(ux * hy - uy * hx, ux * hx + uy * hy)   # + course left of the line
    nu1 = max(-math.pi / 4, min(math.pi / 4, math.asin(max(-1.0, min(1.0, xt / l1)))))
    nu = max(-math.pi / 2, min(math.pi / 2, nu1 + nu2))
    return -k_gain * vg * vg * math.sin(nu) / l1, vg


def _unit(ax: float, ay: float, bx: float, by: float, psi: float) -> tuple[float, float]:
    """The unit vector from a to b (the heading ``psi``'s when they coincide)."""
    ux, uy = bx - ax, by - ay
    ln = math.hypot(ux, uy)
    return (math.cos(psi), math.sin(psi)) if ln < 1e-6 else (ux / ln, uy / ln)


def predict(pose, speed: float, targets, model: TrackModel, prev=None) -> tuple[np.ndarray, int]:
    """The track (K, 2) from ``pose`` (x, y, heading) along ``targets`` (M, 2)
    at ``speed`` m/s, for the model's horizon; and how many targets it has
    passed by then. ``prev`` is the line's start for the first target (the
    vehicle's position when None)."""
    tg = np.asarray(targets, float).reshape(-1, 2)
    x, y, psi = float(pose[0]), float(pose[1]), float(pose[2])
    va, wx, wy = model.air(speed)
    k_gain = 4.0 * model.damping ** 2
    amax = va * va / max(model.turn_radius, 1.0)     # the bank limit, m/s^2
    lk = model.damping * model.period / math.pi
    horizon = max(model.horizon_min_m, model.horizon_radii * model.turn_radius)
    ds = model.step
    ax, ay = (x, y) if prev is None else (float(prev[0]), float(prev[1]))
    j = 0
    out = [(x, y)]
    flown = 0.0
    n = len(tg)
    accept = model.acceptance
    roll = _Roll(model, amax)
    while j < n and flown < horizon:
        bx, by = tg[j]
        ux, uy = bx - ax, by - ay
        ln = math.hypot(ux, uy)
        dx, dy = bx - x, by - y
        if math.hypot(dx, dy) <= accept or (ln > 1e-6 and ux * dx + uy * dy <= 0.0):
            ax, ay = bx, by
            j += 1
            continue
        ux, uy = (math.cos(psi), math.sin(psi)) if ln < 1e-6 else (ux / ln, uy / ln)
        acc_cmd, vg = _line_accel(x, y, psi, ax, ay, ux, uy, va, wx, wy, lk, k_gain)
        # lateral acceleration (+ left), bank-limited; it turns the heading
        # through the air, the ground velocity follows with the wind
        dt = ds / vg
        acc = roll.accel(max(-amax, min(amax, acc_cmd)), dt)
        psi += acc / va * dt
        gx, gy, vg = _ground(psi, va, wx, wy)
        x += gx * dt
        y += gy * dt
        flown += ds
        out.append((x, y))
    return np.asarray(out, float), j


def predict_loiter(pose, speed: float, loiter, model: TrackModel, length: float, prev=None) -> np.ndarray:
    """The track (K, 2) from ``pose`` (x, y, heading) onto and round
    ``loiter`` for ``length`` m: ArduPlane's L1 loiter law (AP_L1_Control
    update_loiter), capture toward the centre until the circle's own
    demand turns harder, then the circle with a PD on the radial error.
    Until that first happens, more than LOITER_LINE_RADII radii from the
    centre it is flown to as a waypoint, on the line from ``prev`` (ENU m;
    the vehicle's position when None) to the centre (Plane::update_loiter).
    Bank-limited at the tighter of the model's turn and the loiter's radius:
    the service commands loiters the vehicle can fly."""
    cx, cy = float(loiter.center[0]), float(loiter.center[1])
    R = float(loiter.radius)
    ccw = -1.0 if loiter.clockwise else 1.0
    x, y, psi = float(pose[0]), float(pose[1]), float(pose[2])
    va, wx, wy = model.air(speed)
    lk = model.damping * model.period / math.pi
    k_gain = 4.0 * model.damping ** 2
    omega = 2.0 * math.pi / model.period
    kx, kv = omega * omega, 2.0 * model.damping * omega
    amax = va * va / max(min(model.turn_radius, R), 1.0)
    ds = model.step
    out = [(x, y)]
    flown = 0.0
    roll = _Roll(model, amax)
    lx, ly = (x, y) if prev is None else (float(prev[0]), float(prev[1]))
    lux, luy = _unit(lx, ly, cx, cy, psi)
    circling = False
    while flown < length:
        rx, ry = x - cx, y - cy
        dist = max(math.hypot(rx, ry), 1e-6)
        if not circling and dist > LOITER_LINE_RADII * R:
            acc, v = _line_accel(x, y, psi, lx, ly, lux, luy, va, wx, wy, lk, k_gain)
        else:
            ux, uy = rx / dist, ry / dist
            vx, vy, v = _ground(psi, va, wx, wy)
            l1 = max(lk * v, 1.0)
            xtrack_vel = ux * vy - uy * vx              # + moving CCW round the centre
            ltrack_vel = -(vx * ux + vy * uy)           # + moving toward the centre
            nu = max(-math.pi / 2, min(math.pi / 2, math.atan2(xtrack_vel, ltrack_vel)))
            acc_cap = k_gain * v * v / l1 * math.sin(nu)     # + left
            err = dist - R
            pd = err * kx + (-ltrack_vel) * kv
            tangent = xtrack_vel * ccw
            if ltrack_vel < 0.0 and tangent < 0.0:
                pd = max(pd, 0.0)
            acc_circ = ccw * (pd + tangent * tangent / max(0.5 * R, R + err))
            capturing = err > 0.0 and ccw * acc_cap < ccw * acc_circ
            circling = circling or not capturing
            acc = acc_cap if capturing else acc_circ
        dt = ds / v
        acc = roll.accel(max(-amax, min(amax, acc)), dt)
        psi += acc / va * dt
        vx, vy, v = _ground(psi, va, wx, wy)
        x += vx * dt
        y += vy * dt
        flown += ds
        out.append((x, y))
    return np.asarray(out, float)


def flown_path(pose, speed: float, mission: MissionPlan, row: int, model: TrackModel,
               length: float | None = None) -> np.ndarray:
    """What the autopilot flies of ``mission`` from ``pose`` with waypoint row
    ``row`` current (K, 2; ``row`` = the number of waypoints: on the end
    loiter): the predicted track, then the chords from the first target it
    has not passed; an end loiter by :func:`predict_loiter` for one lap past
    the model's horizon (its drawing tracked as waypoints swung the
    prediction 30 m outside a circle tighter than the L1 distance), or, given
    ``length`` m, only until that much is predicted in all."""
    n = len(mission.points)
    row = max(0, int(row))
    if mission.loiter is None or mission.loop_from is not None:
        tg = mission.flown(min(row, n - 1))
        head, passed = predict(pose, speed, tg, model)
        return np.vstack([head, tg[passed:]]) if passed < len(tg) else head
    wps = np.asarray(mission.points, float)[min(row, n):]
    head = np.asarray([pose[:2]], float)
    at = tuple(float(c) for c in pose[:3])
    if len(wps):
        head, passed = predict(pose, speed, wps, model)
        if passed < len(wps):
            return np.vstack([head, wps[passed:], mission.loiter.polyline()])
        d = head[-1] - head[-2] if len(head) >= 2 else np.zeros(2)
        psi = at[2]
        if float(np.hypot(*d)) > 1e-9:
            va, wx, wy = model.air(speed)
            psi = air_heading(math.atan2(d[1], d[0]), va, wx, wy)
        at = (float(head[-1][0]), float(head[-1][1]), psi)
        prev = wps[-1]
    else:
        prev = None
    if length is None:
        length = max(model.horizon_min_m, model.horizon_radii * model.turn_radius) + 2 * math.pi * mission.loiter.radius
    else:
        length = max(0.0, float(length) - model.step * (len(head) - 1))
    return np.vstack([head, predict_loiter(at, speed, mission.loiter, model, length, prev)[1:]])
