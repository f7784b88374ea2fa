"""The wind, from the airspeed against the EKF's ground velocity and heading.

A fixed wing in coordinated flight moves through the air along its heading:
ground velocity = airspeed * (cos psi, sin psi) + wind. Each airspeed sample
therefore gives one wind vector, noisy through the airspeed, the heading's
error and sideslip; a first-order low-pass over ``tau`` seconds of them is
the estimate. Guidance uses it to predict what the autopilot flies
(:mod:`service.guidance.track`) and to size its turns: the same bank turns
(1 + W/Va)^2 times wider over the ground downwind than in still air.

ENU m/s, headings radians counter-clockwise from east, times the telemetry's
seconds. Pure.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

__all__ = ["WindEstimator", "WindConfig"]


@dataclass(frozen=True)
class WindConfig:
    """``tau`` s of the low-pass; ``min_samples`` and ``min_span_s`` before the
    estimate is given; ``min_airspeed`` m/s below which the vehicle is not
    flying (on the ground an airspeed sensor reads the breeze or nothing);
    ``max_ratio``: a sample whose wind exceeds this fraction of the airspeed is
    absurd (a fixed wing in such a wind flies backwards), rejected and counted;
    ``max_gap_s``: a pose older than this against the sample is not used."""

    tau: float = 20.0
    min_samples: int = 10
    min_span_s: float = 5.0
    min_airspeed: float = 5.0
    max_ratio: float = 0.9
    max_gap_s: float = 0.5


class WindEstimator:
    """Low-pass wind estimate (see the module docstring).

    :meth:`update` takes one airspeed sample with the vehicle's estimated
    ground velocity and heading at that time; :attr:`wind` is (wx, wy) m/s
    ENU (the air's velocity, where the wind blows to), or None before enough
    samples; :attr:`airspeed` the low-passed airspeed (m/s) or None.
    """

    def __init__(self, config: WindConfig | None = None) -> None:
        self.config = config or WindConfig()
        self.counters: Counter = Counter()
        self._w = None
        self._va = None
        self._t = None
        self._t0 = None
        self._n = 0

    def update(self, t: float, airspeed: float, velocity, heading: float, pose_t: float | None = None) -> bool:
        """One sample at ``t`` s: ``airspeed`` m/s, ``velocity`` (vx, vy) m/s
        ENU over the ground, ``heading`` rad; ``pose_t`` the time of that
        velocity (None: ``t``). Returns whether it was used."""
        c = self.config
        va, t = float(airspeed), float(t)
        vx, vy = float(velocity[0]), float(velocity[1])
        h = float(heading)
        if not all(math.isfinite(v) for v in (va, t, vx, vy, h)):
            self.counters["rejected:not_finite"] += 1
            return False
        if pose_t is not None and abs(float(pose_t) - t) > c.max_gap_s:
            self.counters["rejected:stale_pose"] += 1
            return False
        if va < c.min_airspeed:
            self.counters["rejected:not_flying"] += 1
            return False
        wx, wy = vx - va * math.cos(h), vy - va * math.sin(h)
        if math.hypot(wx, wy) > c.max_ratio * va:
            self.counters["rejected:absurd"] += 1
            return False
        if self._t is not None and t <= self._t:
            self.counters["rejected:late"] += 1
            return False
        if self._w is None:
            self._w, self._va, self._t0 = (wx, wy), va, t
        else:
            # exact first-order step for irregular sample times
            a = 1.0 - math.exp(-(t - self._t) / c.tau)
            self._w = (self._w[0] + a * (wx - self._w[0]), self._w[1] + a * (wy - self._w[1]))
            self._va = self._va + a * (va - self._va)
        self._t = t
        self._n += 1
        self.counters["used"] += 1
        return True

    @property
    def ready(self) -> bool:
        c = self.config
        return self._n >= c.min_samples and self._t is not None and self._t - self._t0 >= c.min_span_s

    @property
    def wind(self) -> tuple[float, float] | None:
        return None if not self.ready else (float(self._w[0]), float(self._w[1]))

    @property
    def airspeed(self) -> float | None:
        return None if not self.ready else float(self._va)
