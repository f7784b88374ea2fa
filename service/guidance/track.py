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

ENU metres, radians CCW from east. Pure (numpy and math).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import MissionPlan

__all__ = ["TrackModel", "predict", "flown_path"]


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


def _targets(mission: MissionPlan, row: int) -> np.ndarray:
    return mission.flown(max(0, min(int(row), len(mission.points) - 1)))


def predict(pose, speed: float, targets, model: TrackModel, prev=None) -> tuple[np.ndarray, int]:
    """The track (K, 2) from ``pose`` (x, y, heading) along ``targets`` (M, 2)
    at ``speed`` m/s, for the model's horizon; and how many targets it has
    passed by then. ``prev`` is the line's start for the first target (the
    vehicle's position when None)."""
    tg = np.asarray(targets, float).reshape(-1, 2)
    x, y, psi = float(pose[0]), float(pose[1]), float(pose[2])
    v = max(float(speed), 8.0)
    l1 = max(model.damping * model.period * v / math.pi, 1.0)
    k_gain = 4.0 * model.damping ** 2
    kmax = 1.0 / max(model.turn_radius, 1.0)
    horizon = max(model.horizon_min_m, model.horizon_radii * model.turn_radius)
    ds = model.step
    ax, ay = (x, y) if prev is None else (float(prev[0]), float(prev[1]))
    j = 0
    out = [(x, y)]
    flown = 0.0
    n = len(tg)
    accept = model.acceptance
    while j < n and flown < horizon:
        bx, by = tg[j]
        ux, uy = bx - ax, by - ay
        ln = math.hypot(ux, uy)
        dx, dy = bx - x, by - y
        if math.hypot(dx, dy) <= accept or (ln > 1e-6 and ux * dx + uy * dy <= 0.0):
            ax, ay = bx, by
            j += 1
            continue
        if ln < 1e-6:
            ux, uy = math.cos(psi), math.sin(psi)
        else:
            ux, uy = ux / ln, uy / ln
        rx, ry = x - ax, y - ay
        xt = ux * ry - uy * rx                          # + left of the line
        hx, hy = math.cos(psi), math.sin(psi)
        nu2 = math.atan2(ux * hy - uy * hx, ux * hx + uy * hy)   # + heading left of the line
        nu1 = max(-math.pi / 4, min(math.pi / 4, math.asin(max(-1.0, min(1.0, xt / l1)))))
        nu = max(-math.pi / 2, min(math.pi / 2, nu1 + nu2))
        # lateral acceleration to the right, as curvature (+ left) bank-limited
        kappa = max(-kmax, min(kmax, -k_gain * math.sin(nu) / l1))
        psi += kappa * ds
        x += ds * math.cos(psi)
        y += ds * math.sin(psi)
        flown += ds
        out.append((x, y))
    return np.asarray(out, float), j


def flown_path(pose, speed: float, mission: MissionPlan, row: int, model: TrackModel) -> np.ndarray:
    """What the autopilot flies of ``mission`` from ``pose`` with waypoint row
    ``row`` current (K, 2): the predicted track, then the chords from the
    first target it has not passed."""
    tg = _targets(mission, row)
    head, passed = predict(pose, speed, tg, model)
    return np.vstack([head, tg[passed:]]) if passed < len(tg) else head
