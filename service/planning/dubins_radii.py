"""CLC paths with different start and finish turning radii (paper II-A, Table I, eqs. 2-4).

The paper's construction: the start circle C_s (radius rho_s, centre O_s,
eq. 2a) and the finish circle C_f (rho_f, O_f, eq. 2b) are joined by their
common tangent; psi is the slope of the centre line c = |O_s O_f| and
phi_e = asin((rho_f - rho_s) / c) its correction for unequal radii (eq. 3);
the tangent exit point T_EX on C_s and entry point T_EN on C_f (eq. 4) are
where the line leaves and meets the circles.

Here the same construction is written once for all four CLC words with a
turn sign s = +1 (left) or -1 (right) per circle: with n(a) = (-sin a, cos a)
the unit normal to the left of heading a, a circle's centre is
O = P + s rho n(theta) (eq. 2), the tangent line's heading psi_l solves
(O_f - O_s) . n(psi_l) = s_f rho_f - s_s rho_s (which reduces to psi +/- phi_e
of eq. 3 for equal turn signs), and the tangent points are
T = O - s rho n(psi_l) (eq. 4). As printed, Table I's LL row gives the same
exit angle as its RR row modulo 2 pi; the geometry above gives, for a left
turn, the tangent point at angle psi_l - pi/2 about O_s (pi/2 + psi_l for a
right turn), which is what the tests check by flying the pieces.

Poses are ENU metres and radians CCW from east; radii and lengths metres.
"""

from __future__ import annotations

import math

import numpy as np

from .dubins import ANGLE_SNAP, check_pose, check_radius
from .segments import Segment, sample_path

__all__ = ["CLCPath", "clc_path", "shortest_clc", "CLC_WORDS"]

CLC_WORDS = ("LSL", "RSR", "RSL", "LSR")
TWO_PI = 2.0 * math.pi
#: centre-line lengths (m) below this make two same-radius circles one circle
SAME_CIRCLE_TOL = 1e-9
#: the tangent exists when |k| <= c (1 + this), k = s_f rho_f - s_s rho_s
TANGENT_TOL = 1e-12


def _mod2pi(x: float) -> float:
    m = x % TWO_PI
    return 0.0 if m > TWO_PI - ANGLE_SNAP else m


class CLCPath:
    """Arc (rho_s) - line - arc (rho_f) from ``start`` to ``goal``.

    ``word`` in CLC_WORDS; ``segments``: the three lengths (m); ``radii``:
    (rho_s, rho_f) m; ``exit_point`` T_EX and ``entry_point`` T_EN (ENU m).
    """

    __slots__ = ("start", "goal", "radii", "word", "segments", "length", "exit_point", "entry_point")

    def __init__(self, start, goal, radii, word, segments, exit_point, entry_point):
        self.start = tuple(start)
        self.goal = tuple(goal)
        self.radii = tuple(radii)
        self.word = word
        self.segments = tuple(segments)
        self.length = sum(self.segments)
        self.exit_point = tuple(exit_point)
        self.entry_point = tuple(entry_point)

    def __repr__(self) -> str:
        return f"CLCPath({self.word}, length={self.length:.6g} m, radii={self.radii})"

    def pieces(self) -> list[Segment]:
        """Three Segments chained from ``start``."""
        rs, rf = self.radii
        out = []
        pose = self.start
        for kind, ln, rad in zip(self.word, self.segments, (rs, math.inf, rf)):
            sg = Segment(pose, kind, ln, rad)
            out.append(sg)
            pose = sg.end
        return out

    def sample(self, step: float) -> np.ndarray:
        """(M, 3) poses, spacing <= ``step`` m, first = ``start``, last = ``goal``."""
        return sample_path(self.pieces(), self.start, self.goal, step)


def clc_path(start, goal, rho_s, rho_f, word: str) -> CLCPath | None:
    """The CLC path of ``word`` with start radius ``rho_s`` and finish radius ``rho_f``.

    ``start``, ``goal``: (x, y, theta) ENU m / rad; radii m (> 0). Returns
    None when that word has no common tangent (circles too close for it).
    """
    if word not in CLC_WORDS:
        raise ValueError(f"word must be one of {CLC_WORDS}, got {word!r}")
    xs, ys, ts = check_pose(start, "start")
    xf, yf, tf = check_pose(goal, "goal")
    rs = check_radius(rho_s)
    rf = check_radius(rho_f)
    ss = 1.0 if word[0] == "L" else -1.0
    sf = 1.0 if word[2] == "L" else -1.0
    # eq. 2: circle centres
    ocx, ocy = xs - ss * rs * math.sin(ts), ys + ss * rs * math.cos(ts)
    ofx, ofy = xf - sf * rf * math.sin(tf), yf + sf * rf * math.cos(tf)
    wx, wy = ofx - ocx, ofy - ocy
    c = math.hypot(wx, wy)
    k = sf * rf - ss * rs
    if abs(k) > c * (1.0 + TANGENT_TOL):
        if not (c < SAME_CIRCLE_TOL and abs(k) < SAME_CIRCLE_TOL):
            return None
    if c < SAME_CIRCLE_TOL and abs(k) < SAME_CIRCLE_TOL:
        psi_l = ts  # one circle: fly it, no line
        line = 0.0
    else:
        psi = math.atan2(wy, wx)  # eq. 3: slope of the centre line
        phi = math.asin(max(-1.0, min(1.0, k / c)))
        psi_l = psi - phi
        line = math.sqrt(max(0.0, (c - abs(k)) * (c + abs(k))))
    # eq. 4: tangent exit and entry points
    nx, ny = -math.sin(psi_l), math.cos(psi_l)
    tex = (ocx - ss * rs * nx, ocy - ss * rs * ny)
    ten = (ofx - sf * rf * nx, ofy - sf * rf * ny)
    a1 = _mod2pi(ss * (psi_l - ts))
    a2 = _mod2pi(sf * (tf - psi_l))
    return CLCPath((xs, ys, ts), (xf, yf, tf), (rs, rf), word, (a1 * rs, line, a2 * rf), tex, ten)


def shortest_clc(start, goal, rho_s, rho_f) -> CLCPath:
    """Shortest of the four CLC words with radii ``rho_s`` (start) and ``rho_f`` (finish).

    Poses ENU m / rad, radii m. LSL and RSR always exist when the circles
    do not nest, so a path is found for any poses far enough apart; raises
    ValueError if none exists.
    """
    best = None
    for w in CLC_WORDS:
        p = clc_path(start, goal, rho_s, rho_f, w)
        if p is not None and (best is None or p.length < best.length):
            best = p
    if best is None:
        raise ValueError(f"no CLC path from {start!r} to {goal!r} with radii {rho_s!r}, {rho_f!r}")
    return best
