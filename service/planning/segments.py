"""Elementary path pieces: circular arcs and straight lines in the ENU plane.

Every flyable path the planner builds (Dubins words, orbits, routes) is a
chain of these. A piece starts at a pose ``(x, y, theta)`` (ENU metres,
radians CCW from east) and has a kind: ``"L"`` (left, CCW arc), ``"R"``
(right, CW arc) or ``"S"`` (straight), a length in metres, and for arcs a
radius in metres. Curvature is ``+1/r`` on L, ``-1/r`` on R, ``0`` on S.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Segment", "propagate", "chain_end", "sample_chain", "wrap_angle"]

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi) radians."""
    return (np.asarray(a, float) + math.pi) % TWO_PI - math.pi


def propagate(x: float, y: float, th: float, kind: str, length: float, radius: float):
    """End pose (x, y, theta) after flying one piece from pose (x, y, th).

    ENU metres and radians CCW from east; ``length`` m along the path,
    ``radius`` m (ignored for ``"S"``). Closed form, no integration error.
    """
    if kind == "S":
        return x + length * math.cos(th), y + length * math.sin(th), th
    v = length / radius
    if kind == "L":
        return (x + radius * (math.sin(th + v) - math.sin(th)),
                y - radius * (math.cos(th + v) - math.cos(th)), th + v)
    if kind == "R":
        return (x - radius * (math.sin(th - v) - math.sin(th)),
                y + radius * (math.cos(th - v) - math.cos(th)), th - v)
    raise ValueError(f"segment kind must be 'L', 'R' or 'S', got {kind!r}")


def _poses_along(x, y, th, kind, radius, s):
    """(K, 3) poses at distances ``s`` (K,) m along one piece (vectorized)."""
    s = np.asarray(s, float)
    if kind == "S":
        return np.stack([x + s * math.cos(th), y + s * math.sin(th), np.full_like(s, th)], 1)
    v = s / radius
    if kind == "L":
        return np.stack([x + radius * (np.sin(th + v) - math.sin(th)),
                         y - radius * (np.cos(th + v) - math.cos(th)), th + v], 1)
    return np.stack([x - radius * (np.sin(th - v) - math.sin(th)),
                     y + radius * (np.cos(th - v) - math.cos(th)), th - v], 1)


@dataclass(frozen=True)
class Segment:
    """One arc or line: starts at ``start`` (x, y, theta) ENU m / rad.

    ``kind`` "L" | "R" | "S"; ``length`` m (>= 0); ``radius`` m (arcs only;
    lines carry ``inf``).
    """

    start: tuple[float, float, float]
    kind: str
    length: float
    radius: float = math.inf

    @property
    def end(self) -> tuple[float, float, float]:
        """Pose (x, y, theta) at the end of the piece."""
        return propagate(*self.start, self.kind, self.length, self.radius)

    @property
    def curvature(self) -> float:
        """Signed curvature (1/m): + for left, - for right, 0 for straight."""
        if self.kind == "S":
            return 0.0
        return (1.0 if self.kind == "L" else -1.0) / self.radius

    @property
    def center(self) -> tuple[float, float] | None:
        """Centre (x, y) of the arc's circle in ENU m; None for a line."""
        if self.kind == "S":
            return None
        x, y, th = self.start
        sgn = 1.0 if self.kind == "L" else -1.0
        return (x - sgn * self.radius * math.sin(th), y + sgn * self.radius * math.cos(th))

    def poses(self, s) -> np.ndarray:
        """(K, 3) poses at distances ``s`` (K,) m from the piece's start."""
        return _poses_along(*self.start, self.kind, self.radius, s)


def chain_end(segments) -> tuple[float, float, float]:
    """End pose of a chain of pieces, each started where the previous ended."""
    seg = list(segments)
    return seg[-1].end


def sample_chain(segments, step: float) -> np.ndarray:
    """(M, 3) poses along a chain of pieces, spacing <= ``step`` m.

    Each piece is sampled uniformly at its own ends, so junctions (where
    curvature changes) are always samples; both ends of the chain included.
    """
    if not step > 0 or not math.isfinite(step):
        raise ValueError(f"sample step must be a positive finite number of metres, got {step!r}")
    out = []
    for i, sg in enumerate(segments):
        if sg.length <= 0.0:
            continue
        n = max(1, int(math.ceil(sg.length / step)))
        s = np.linspace(0.0, sg.length, n + 1)
        pts = sg.poses(s)
        out.append(pts if not out else pts[1:])
    if not out:
        seg = list(segments)
        return np.array([seg[0].start], float)
    return np.vstack(out)


def sample_path(segments, start, goal, step: float) -> np.ndarray:
    """(M, 3) poses of a path from pose ``start`` to pose ``goal`` (ENU m, rad)
    made of ``segments``: :func:`sample_chain` with headings wrapped and the
    ends set exactly to ``start`` and ``goal`` (M >= 2)."""
    pts = sample_chain(segments, step)
    pts[:, 2] = wrap_angle(pts[:, 2])
    pts[0] = start
    if len(pts) == 1:
        pts = np.vstack([pts, [goal]])
    pts[-1] = goal
    return pts
