"""Fixed-wing kinematics and ArduPlane-style guidance (ENU metres, radians CCW from east).

The aircraft flies at constant altitude and airspeed through a steady wind.
Turns are coordinated: the bank angle ``phi`` (positive = right wing down,
a clockwise turn seen from above) sets the heading rate
``psi_dot = -g tan(phi) / V``, so the air-relative turn radius is
``V^2 / (g tan|phi|)`` and never below ``V^2 / (g tan(max_bank))``. The bank
follows its command through a first-order lag with a roll-rate limit.

Guidance is the L1 controller ArduPlane uses (Park, Deyst and How 2004) for
straight legs, and a vector-field orbit with a centripetal feed-forward for
loiter circles. Both return a lateral acceleration demand (m/s^2, positive =
right turn) that becomes a bank command ``atan(a / g)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_stub.world import GRAVITY, VehicleParams

__all__ = ["VehicleState", "FixedWing", "l1_line", "l1_loiter", "wrap_pi"]

#: bank response time constant (s) before the roll-rate limit
BANK_TAU = 0.25
#: ArduPlane's NAVL1_PERIOD (s) and NAVL1_DAMPING defaults, tightened a little
L1_PERIOD = 15.0
L1_DAMPING = 0.75
#: ArduPlane limits the L1 intercept angle to 45 degrees
L1_MAX_NU1 = math.radians(45.0)
#: ArduPlane's loiter keeps turning the way it turned while its capture angle
#: Nu stays beyond this (AP_L1_Control::_prevent_indecision), rad
L1_INDECISION_NU = 0.9 * math.pi


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi) (rad)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class VehicleState:
    """True state. ``x, y`` ENU m; ``psi`` heading rad ENU; ``phi`` bank rad (right down +)."""

    x: float
    y: float
    psi: float
    phi: float = 0.0
    phi_dot: float = 0.0
    psi_dot: float = 0.0


class FixedWing:
    """Constant-altitude coordinated-turn fixed-wing in a steady wind."""

    def __init__(self, params: VehicleParams, wind: tuple[float, float]):
        self.p = params
        self.airspeed = params.airspeed
        self.max_bank = params.max_bank
        self.wind = (float(wind[0]), float(wind[1]))
        self.s = VehicleState(params.start[0], params.start[1], params.heading)
        #: last ground-frame acceleration (ENU m/s^2), for the IMU
        self.accel_enu = (0.0, 0.0)

    @property
    def velocity(self) -> tuple[float, float]:
        """Ground velocity (ENU m/s): air velocity plus wind."""
        v = self.airspeed
        return (v * math.cos(self.s.psi) + self.wind[0], v * math.sin(self.s.psi) + self.wind[1])

    def bank_for(self, lat_accel: float) -> float:
        """Bank command (rad) for a lateral acceleration demand (m/s^2, + right), limited."""
        phi = math.atan2(lat_accel, GRAVITY)
        return max(-self.max_bank, min(self.max_bank, phi))

    def step(self, dt: float, phi_cmd: float) -> None:
        """Advance ``dt`` s with bank command ``phi_cmd`` (rad)."""
        s = self.s
        phi_cmd = max(-self.max_bank, min(self.max_bank, phi_cmd))
        rate = (phi_cmd - s.phi) / BANK_TAU
        rmax = self.p.roll_rate
        rate = max(-rmax, min(rmax, rate))
        # do not overshoot the command within one step
        if abs(rate * dt) > abs(phi_cmd - s.phi):
            rate = (phi_cmd - s.phi) / dt
        phi = s.phi + rate * dt
        phi = max(-self.max_bank, min(self.max_bank, phi))
        v = self.airspeed
        psi_dot = -GRAVITY * math.tan(phi) / v
        psi0 = s.psi
        psi1 = psi0 + psi_dot * dt
        # exact integration of the air-relative arc (constant turn rate over the step)
        if abs(psi_dot) > 1e-9:
            dx = v / psi_dot * (math.sin(psi1) - math.sin(psi0))
            dy = -v / psi_dot * (math.cos(psi1) - math.cos(psi0))
        else:
            dx = v * math.cos(psi0) * dt
            dy = v * math.sin(psi0) * dt
        s.x += dx + self.wind[0] * dt
        s.y += dy + self.wind[1] * dt
        s.psi = wrap_pi(psi1)
        s.phi, s.phi_dot, s.psi_dot = phi, rate, psi_dot
        # the wind is steady, so the inertial acceleration is the air-relative one
        self.accel_enu = (-v * math.sin(s.psi) * psi_dot, v * math.cos(s.psi) * psi_dot)


def l1_line(pos, vel, a, b, period: float = L1_PERIOD, damping: float = L1_DAMPING) -> tuple[float, float]:
    """L1 lateral acceleration (m/s^2, + right) to track the line a -> b (ENU m).

    Returns ``(lat_accel, cross_track)``; cross-track in m, + left of the line.
    ArduPlane's AP_L1_Control::update_waypoint in structure (Park et al. 2004):
    L1 = damping * period * Vg / pi, a = K Vg^2 / L1 sin(Nu), K = 4 damping^2.
    """
    vx, vy = vel
    vg = max(math.hypot(vx, vy), 1.0)
    l1 = damping * period * vg / math.pi
    ux, uy = b[0] - a[0], b[1] - a[1]
    ln = math.hypot(ux, uy)
    rx, ry = pos[0] - a[0], pos[1] - a[1]
    if ln < 1e-6:
        ux, uy = vx / vg, vy / vg
    else:
        ux, uy = ux / ln, uy / ln
    xt = ux * ry - uy * rx                      # + left of the track
    along = ux * rx + uy * ry
    dist_a = math.hypot(rx, ry)
    if dist_a > l1 and along / max(dist_a, 1.0) < -0.7071:
        # well behind A: head for A first
        nu = math.atan2(vx * (-ry) - vy * (-rx), vx * (-rx) + vy * (-ry))  # + : A to the left
        nu = -nu
    else:
        nu2 = math.atan2(ux * vy - uy * vx, ux * vx + uy * vy)   # + : velocity left of track
        nu1 = math.asin(max(-1.0, min(1.0, xt / l1)))
        nu1 = max(-L1_MAX_NU1, min(L1_MAX_NU1, nu1))
        nu = nu1 + nu2
    nu = max(-math.pi / 2, min(math.pi / 2, nu))
    k = 4.0 * damping * damping
    return k * vg * vg / l1 * math.sin(nu), xt


def l1_loiter(pos, vel, heading: float, center, radius: float, clockwise: bool, period: float = L1_PERIOD,
              damping: float = L1_DAMPING, last_nu: float | None = None) -> tuple[float, float, float]:
    """Lateral acceleration (m/s^2, + right) to capture and fly a loiter
    circle, ArduPlane's AP_L1_Control::update_loiter: outside the circle the
    L1 capture toward the centre until the circle's own demand (a PD on the
    radial error plus the centripetal term) turns harder in the loiter's
    sense, then that demand. Heading away from the centre, the capture turns
    the shorter way round to it, whichever sense the circle is flown in, and
    keeps turning that way (``last_nu``, its Nu a step before).

    Returns ``(lat_accel, radial_error m, nu)``. ENU m, m/s; ``heading`` rad.
    """
    rx, ry = pos[0] - center[0], pos[1] - center[1]
    d = math.hypot(rx, ry)
    vx, vy = vel
    vg = max(math.hypot(vx, vy), 1.0)
    if d > 0.1:
        ux, uy = rx / d, ry / d
    else:
        ux, uy = vx / vg, vy / vg
    l1 = damping * period * vg / math.pi
    k_l1 = 4.0 * damping * damping
    omega = 2.0 * math.pi / period
    kx, kv = omega * omega, 2.0 * damping * omega
    # ArduPilot works in north-east: its cross product and its turns (+ right)
    # are the ENU ones negated; its loiter_direction is +1 clockwise
    xtrack_cap = -(ux * vy - uy * vx)           # across the radial line
    ltrack_cap = -(vx * ux + vy * uy)           # + toward the centre
    nu = math.atan2(xtrack_cap, ltrack_cap)
    bearing_off = abs(wrap_pi(math.atan2(-ry, -rx) - heading))
    if (last_nu is not None and abs(nu) > L1_INDECISION_NU and abs(last_nu) > L1_INDECISION_NU
            and bearing_off > math.radians(120.0) and nu * last_nu < 0.0):
        nu = last_nu
    nu_lim = max(-math.pi / 2, min(math.pi / 2, nu))
    acc_cap = k_l1 * vg * vg / l1 * math.sin(nu_lim)
    direction = 1.0 if clockwise else -1.0
    err = d - radius
    pd = err * kx + (-ltrack_cap) * kv
    tangent = xtrack_cap * direction
    if ltrack_cap < 0.0 and tangent < 0.0:
        pd = max(pd, 0.0)
    ctr = tangent * tangent / max(0.5 * radius, radius + err)
    acc_circ = direction * (pd + ctr)
    acc = acc_cap if (err > 0.0 and direction * acc_cap < direction * acc_circ) else acc_circ
    return acc, err, nu
