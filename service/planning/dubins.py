"""Dubins shortest paths between two poses (paper section II-A, eq. 1).

A pose is ``(x, y, theta)``: ENU metres and radians CCW from east. The
vehicle flies forward at a constant altitude with curvature <= 1/radius;
the shortest path is one of the six words LSL, RSR, RSL, LSR, RLR, LRL
(CLC and CCC; L = left arc, R = right arc, S = straight).

The closed forms are the classical ones in the normalised frame (distance
``d`` in turning radii along the line from start to goal, ``alpha`` and
``beta`` the start and goal headings relative to that line; Shkel and
Lumelsky). Rounding is handled by named tolerances, as OMPL's
DubinsStateSpace does:

* a radicand (CSC) down to ``-RADICAND_TOL`` is taken as 0 and an acos
  argument (CCC) within ``ACOS_TOL`` outside [-1, 1] is clamped: these are
  the tangent circles that touch, computed a hair apart;
* an arc angle within ``ANGLE_SNAP`` of 2 pi is snapped to 0: otherwise
  "goal on the start turning circle" queries return a spurious full loop
  (a 2 pi r detour) for a large share of inputs;
* start and goal circles within ``CENTRE_TOL`` are the same circle;
* poses closer than ``COINCIDENT_TOL`` radii (so the tolerance in metres
  scales with the radius) with headings within ``COINCIDENT_TOL`` rad are
  the same pose (a straight piece of length d). Any goal farther than that
  gets a real path: a goal a hair to the side with the same heading gets
  the near-full loop (~2 pi r) that is its true shortest path;
* poses closer than ``NEAR_D`` radii are solved in the start pose's frame
  (``_near_segments``), where the circle-centre offsets keep their relative
  precision: in the (d, alpha, beta) form they are differences of unit
  cosines, off by ~1e-16 absolute, which for poses 1e-8 radii apart turns
  the line's direction 1e-8 rad wrong and whether an arc is 0 or a full
  turn into a rounding draw (ANGLE_SNAP absorbs only 1e-9).
"""

from __future__ import annotations

import math

import numpy as np

from .segments import Segment, propagate, sample_path, wrap_angle

__all__ = [
    "DubinsPath",
    "shortest_path",
    "path_lengths",
    "path_words",
    "all_words",
    "WORDS",
    "RADICAND_TOL",
    "ACOS_TOL",
    "ANGLE_SNAP",
    "COINCIDENT_TOL",
    "CENTRE_TOL",
    "NEAR_D",
]

#: the six words, in OMPL's order (ties are broken by this order)
WORDS = ("LSL", "RSR", "RSL", "LSR", "RLR", "LRL")
#: radicand (normalised p^2 = (D - 2)(D + 2)) accepted as 0 when it is this
#: little below 0: rounding leaves ~1e-15; OMPL accepts 1e-7, which lets
#: circles that overlap by 2.5e-8 radii pass as touching
RADICAND_TOL = 1e-10
#: acos argument accepted (and clamped) this far outside [-1, 1]
ACOS_TOL = 1e-9
#: arc angles (rad) this close below 2 pi are snapped to 0. OMPL uses 5e-7;
#: a snapped angle leaves the line's heading off by up to this much, so the
#: end misses the goal by up to ANGLE_SNAP times the distance: 1e-9 keeps
#: that within 1e-9 relative and still absorbs rounding noise (~1e-15)
ANGLE_SNAP = 1e-9
#: start and goal circles closer than this (radii) are one circle (LSL, RSR)
CENTRE_TOL = 1e-9
#: distance (in radii) and heading difference (rad) under which poses
#: coincide. The answer is then a straight piece of the distance along the
#: start heading, which misses a goal off to the side or behind by up to
#: twice this (radii). OMPL uses 1e-6: a goal 1.3e-6 m to the side at r =
#: 1.5 m then got a 1.3e-6 m straight line that ends 1.8e-6 m from it,
#: where the true shortest path is a near-full loop. It must not go below
#: 2 ANGLE_SNAP: a goal up to that far behind the start is otherwise
#: "reached" by touching circles whose two arcs (~d / 2 rad each) are both
#: snapped to 0, a path of length 0. 4e-9 keeps the miss within 8e-9 r
COINCIDENT_TOL = 4e-9
#: poses closer than this (radii) are solved by _near_segments (start frame);
#: the (d, alpha, beta) form errs by ~1e-16 / d rad in the line's direction,
#: 1e-12 here, far inside ANGLE_SNAP
NEAR_D = 1e-4

TWO_PI = 2.0 * math.pi
_INF = math.inf


def _mod2pi(x: float) -> float:
    """x mod 2 pi in [0, 2 pi), snapping values within ANGLE_SNAP of 2 pi to 0."""
    m = x % TWO_PI
    return 0.0 if m > TWO_PI - ANGLE_SNAP else m


def check_pose(p, name: str) -> tuple[float, float, float]:
    try:
        x, y, th = (float(v) for v in p)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pose (x, y, theta), got {p!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
        raise ValueError(f"{name} must be finite (x, y, theta), got {p!r}")
    return x, y, th


def check_radius(radius) -> float:
    try:
        r = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"radius must be a number of metres, got {radius!r}") from None
    if not (r > 0 and math.isfinite(r)):
        raise ValueError(f"radius must be > 0 and finite (m), got {radius!r}")
    return r


def _normalise(start, goal, r):
    dx = goal[0] - start[0]
    dy = goal[1] - start[1]
    d = math.hypot(dx, dy) / r
    phi = math.atan2(dy, dx)
    return d, (start[2] - phi) % TWO_PI, (goal[2] - phi) % TWO_PI


def _words_scalar(d: float, a: float, b: float):
    """Normalised (t, p, q) of each feasible word: list of (total, index, t, p, q)."""
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    cab = ca * cb + sa * sb
    d2 = d * d
    out = []
    # LSL and RSR are always feasible: p is the distance between the two
    # circle centres, taken with hypot rather than as the root of the
    # classical radicand (2 + d^2 - 2 cos(a - b) +- 2 d (sa - sb)), which
    # cancels to rounding noise when the goal lies on the start circle and
    # whose root then turns 1e-16 into 1e-8. When the two circles are one
    # (goal on the start circle) the line's direction is rounding noise and
    # may put a spurious full loop into t + q: fly the circle directly.
    y, x = cb - ca, d + sa - sb
    p = math.hypot(x, y)
    th = math.atan2(y, x) if p >= CENTRE_TOL else a
    t, q = _mod2pi(th - a), _mod2pi(b - th)
    out.append((t + p + q, 0, t, p, q))
    y, x = ca - cb, d - sa + sb
    p = math.hypot(x, y)
    th = math.atan2(y, x) if p >= CENTRE_TOL else a
    t, q = _mod2pi(a - th), _mod2pi(th - b)
    out.append((t + p + q, 1, t, p, q))
    # RSL, LSR: the centres are D apart (normalised) and p^2 = D^2 - 4
    # (inner tangent); (D - 2)(D + 2) keeps the digits that D^2 - 4 loses
    y, x = ca + cb, d - sa - sb
    dc = math.hypot(x, y)
    p2 = (dc - 2.0) * (dc + 2.0)
    if p2 >= -RADICAND_TOL:
        p = math.sqrt(max(p2, 0.0))
        th = math.atan2(y, x) - math.atan2(2.0, p)
        t, q = _mod2pi(a - th), _mod2pi(b - th)
        out.append((t + p + q, 2, t, p, q))
    y, x = -ca - cb, d + sa + sb
    dc = math.hypot(x, y)
    p2 = (dc - 2.0) * (dc + 2.0)
    if p2 >= -RADICAND_TOL:
        p = math.sqrt(max(p2, 0.0))
        th = math.atan2(y, x) - math.atan2(-2.0, p)
        t, q = _mod2pi(th - a), _mod2pi(th - b)
        out.append((t + p + q, 3, t, p, q))
    # RLR
    c = (6.0 - d2 + 2.0 * cab + 2.0 * d * (sa - sb)) * 0.125
    if abs(c) <= 1.0 + ACOS_TOL:
        p = TWO_PI - math.acos(min(1.0, max(-1.0, c)))
        th = math.atan2(ca - cb, d - sa + sb)
        t = _mod2pi(a - th + 0.5 * p)
        q = _mod2pi(a - b - t + p)
        out.append((t + p + q, 4, t, p, q))
    # LRL
    c = (6.0 - d2 + 2.0 * cab - 2.0 * d * (sa - sb)) * 0.125
    if abs(c) <= 1.0 + ACOS_TOL:
        p = TWO_PI - math.acos(min(1.0, max(-1.0, c)))
        th = math.atan2(cb - ca, d + sa - sb)
        t = _mod2pi(th - a + 0.5 * p)
        q = _mod2pi(b - a - t + p)
        out.append((t + p + q, 5, t, p, q))
    return out


def _near_segments(dx, dy, th0, dth, r):
    """Normalised (N, 6, 3) (t, p, q) of every word, inf where infeasible, in the start frame.

    ``dx``, ``dy`` (N,) goal minus start (m), ``th0`` (N,) start heading,
    ``dth`` (N,) goal minus start heading (rad), ``r`` m (scalar or (N,)).
    The same words and tie order as _words_scalar, for any input, but the
    start circle centres are (0, +-1) and every centre offset is formed
    from small quantities (X - sin dth, Y - 2 sin^2(dth / 2), ...) so that
    it keeps its relative precision when the poses nearly coincide. Used
    by the scalar and the vectorized solvers alike (the scalar with N = 1),
    so both return the same numbers there.
    """
    c0, s0 = np.cos(th0), np.sin(th0)
    X = (c0 * dx + s0 * dy) / r
    Y = (c0 * dy - s0 * dx) / r
    sd = np.sin(dth)
    h = np.sin(0.5 * dth)
    s2 = 2.0 * h * h  # 1 - cos(dth), without the cancellation
    out = np.full((len(X), 6, 3), np.inf)
    # LSL, RSR: goal circle centre minus start circle centre. The offset
    # keeps its digits relative to the terms it is formed from (scale m),
    # not to 1, so the circles are one when it is CENTRE_TOL of m (goal on
    # the start circle, offset = rounding of X - sin dth), and its direction
    # is trusted down to there
    lx, ly = X - sd, Y - s2
    rx, ry = X + sd, Y + s2
    m = np.abs(X) + np.abs(Y) + np.abs(sd) + s2
    with np.errstate(invalid="ignore"):
        for k, vx, vy, sgn in ((0, lx, ly, 1.0), (1, rx, ry, -1.0)):
            p = np.hypot(vx, vy)
            psi = np.where(p >= CENTRE_TOL * m, np.arctan2(vy, vx), 0.0)  # one circle: fly it
            out[:, k, 0] = _mod2pi_v(sgn * psi)
            out[:, k, 1] = p
            out[:, k, 2] = _mod2pi_v(sgn * (dth - psi))
        # RSL (centres (0, -1), (X - sin, Y + cos)), LSR ((0, 1), (X + sin, Y - cos)):
        # p^2 = D^2 - 4 = wx^2 + (wy -+ 2)(wy +- 2), wy -+ 2 formed without the 2
        for k, wx, e, wy, two, sgn in ((2, lx, ly, ly + 2.0, 2.0, -1.0),
                                       (3, rx, ry, ry - 2.0, -2.0, 1.0)):
            p2 = wx * wx + e * (e + 2.0 * two)
            ok = p2 >= -RADICAND_TOL
            p = np.sqrt(np.maximum(p2, 0.0))
            psi = np.arctan2(wy, wx) - np.arctan2(two, p)
            out[:, k, 0] = np.where(ok, _mod2pi_v(sgn * psi), np.inf)
            out[:, k, 1] = np.where(ok, p, np.inf)
            out[:, k, 2] = np.where(ok, _mod2pi_v(sgn * (psi - dth)), np.inf)
        # RLR (right centres, offset (rx, ry)), LRL (left centres, (lx, ly)):
        # acos(1 - D^2 / 8) = 2 asin(D / 4), which keeps its digits at small D
        for k, vx, vy, sgn in ((4, rx, ry, -1.0), (5, lx, ly, 1.0)):
            dd = np.hypot(vx, vy)
            ok = dd * dd <= 16.0 + 8.0 * ACOS_TOL
            p = TWO_PI - 2.0 * np.arcsin(np.minimum(0.25 * dd, 1.0))
            t = _mod2pi_v(sgn * np.arctan2(vy, vx) + 0.5 * p)
            q = _mod2pi_v(sgn * dth - t + p)
            out[:, k, 0] = np.where(ok, t, np.inf)
            out[:, k, 1] = np.where(ok, p, np.inf)
            out[:, k, 2] = np.where(ok, q, np.inf)
    return out


def _turn(th0, th1):
    """Heading change th1 - th0 (rad), scalars or arrays.

    The plain difference keeps every digit of a small turn; only where it
    overflows (headings ~1e308 of opposite signs) the difference of the
    headings mod 2 pi is taken instead.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        d = th1 - th0
        return np.where(np.isfinite(d), d, np.mod(th1, TWO_PI) - np.mod(th0, TWO_PI))


def _is_near(dx, dy, r):
    """Whether the poses are closer than NEAR_D radii (squares only, as _coincident)."""
    lim = NEAR_D * r
    return dx * dx + dy * dy < lim * lim


def _words(start, goal, r):
    """Every feasible word of one pose pair: list of normalised (total, index, t, p, q)."""
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    if _is_near(dx, dy, r):
        seg = _near_segments(np.array([dx]), np.array([dy]), np.array([start[2]]),
                             _turn(np.array([start[2]]), np.array([goal[2]])), r)[0].tolist()
        return [(t + p + q, i, t, p, q) for i, (t, p, q) in enumerate(seg) if t + p + q < _INF]
    return _words_scalar(*_normalise(start, goal, r))


class DubinsPath:
    """A Dubins path: ``start`` -> ``goal`` poses with turning ``radius`` m.

    ``word`` is one of WORDS, ``segments`` the three piece lengths in
    metres (0 where one vanishes), ``length`` their sum (m).
    """

    __slots__ = ("start", "goal", "radius", "word", "segments", "length")

    def __init__(self, start, goal, radius, word, segments):
        self.start = tuple(start)
        self.goal = tuple(goal)
        self.radius = radius
        self.word = word
        self.segments = tuple(segments)
        self.length = self.segments[0] + self.segments[1] + self.segments[2]

    def __repr__(self) -> str:
        s = ", ".join(f"{v:.6g}" for v in self.segments)
        return f"DubinsPath({self.word}, length={self.length:.6g} m, segments=({s}), r={self.radius:g})"

    def pieces(self) -> list[Segment]:
        """The three pieces as Segments chained from ``start`` (zero-length kept)."""
        out = []
        pose = self.start
        for kind, ln in zip(self.word, self.segments):
            sg = Segment(pose, kind, ln, self.radius if kind != "S" else math.inf)
            out.append(sg)
            pose = sg.end
        return out

    def end_pose(self) -> tuple[float, float, float]:
        """Pose reached by flying the pieces (closed form): equals ``goal`` to rounding."""
        pose = self.start
        for kind, ln in zip(self.word, self.segments):
            pose = propagate(*pose, kind, ln, self.radius)
        return pose

    def pose_at(self, s) -> np.ndarray:
        """(K, 3) poses at path distances ``s`` (K,) m, clipped to [0, length]."""
        s = np.clip(np.atleast_1d(np.asarray(s, float)), 0.0, self.length)
        out = np.empty((len(s), 3))
        s0 = 0.0
        for i, sg in enumerate(self.pieces()):
            last = i == 2
            m = (s >= s0) & ((s <= s0 + sg.length) if last else (s < s0 + sg.length))
            if np.any(m):
                out[m] = sg.poses(s[m] - s0)
            s0 += sg.length
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    def sample(self, step: float) -> np.ndarray:
        """(M, 3) poses (x, y, theta) ENU m / rad, spacing <= ``step`` m.

        The first row is exactly ``start`` and the last exactly ``goal``;
        every junction between pieces is a sample; interior headings are
        wrapped to [-pi, pi).
        """
        return sample_path(self.pieces(), self.start, self.goal, step)


def _coincident(dx, dy, dth, r):
    """Whether a goal offset ``dx``, ``dy`` m and turn ``dth`` rad is the start pose.

    Scalars or arrays. Compared as squares of the raw offsets (no root, no
    division, no atan2), so the scalar and the vectorized solvers, given the
    same doubles, decide the same way (the answer jumps from d to ~2 pi r).
    """
    lim = COINCIDENT_TOL * r
    return (dx * dx + dy * dy < lim * lim) & (np.abs(wrap_angle(dth)) < COINCIDENT_TOL)


def _solve(start, goal, r):
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    if _is_near(dx, dy, r) and _coincident(dx, dy, _turn(start[2], goal[2]), r):
        return 0, (0.0, math.hypot(dx, dy) / r, 0.0)
    best = min(_words(start, goal, r))  # (total, index) orders ties as WORDS
    _, i, t, p, q = best
    return i, (t, p, q)


def shortest_path(start, goal, radius) -> DubinsPath:
    """Shortest Dubins path from pose ``start`` to pose ``goal``.

    Parameters
    ----------
    start, goal : (x, y, theta)
        ENU metres, heading radians CCW from east.
    radius : float
        Minimum turning radius, metres (> 0).

    Returns
    -------
    DubinsPath
        ``length`` (m), ``word``, ``segments`` (three lengths, m), ``sample(step)``.

    Raises
    ------
    ValueError
        radius <= 0 or not finite, a pose not three finite numbers.

    >>> shortest_path((0, 0, 0), (10, 0, 0), 5.0).word
    'LSL'
    """
    s = check_pose(start, "start")
    g = check_pose(goal, "goal")
    r = check_radius(radius)
    i, (t, p, q) = _solve(s, g, r)
    return DubinsPath(s, g, r, WORDS[i], (t * r, p * r, q * r))


def all_words(start, goal, radius) -> dict[str, DubinsPath]:
    """Every feasible word from ``start`` to ``goal`` (ENU m / rad, radius m), by word."""
    s = check_pose(start, "start")
    g = check_pose(goal, "goal")
    r = check_radius(radius)
    return {WORDS[i]: DubinsPath(s, g, r, WORDS[i], (t * r, p * r, q * r))
            for _, i, t, p, q in _words(s, g, r)}


# ---------------------------------------------------------------- vectorized

def _mod2pi_v(x):
    m = np.mod(x, TWO_PI)
    return np.where(m > TWO_PI - ANGLE_SNAP, 0.0, m)


def _check_pairs(starts, goals, radius):
    """Validated (N, 3) starts, goals (ENU m, rad) and radius (m, scalar or (N,))."""
    st = np.asarray(starts, float)
    gl = np.asarray(goals, float)
    if st.ndim != 2 or st.shape[1] != 3 or gl.shape != st.shape:
        raise ValueError(f"starts and goals must both be (N, 3) arrays, got {st.shape} and {gl.shape}")
    r = np.asarray(radius, float)
    if r.ndim > 1 or (r.ndim == 1 and r.shape[0] != st.shape[0]):
        raise ValueError(f"radius must be a scalar or (N,), got shape {r.shape}")
    if not np.all(np.isfinite(r) & (r > 0)):
        raise ValueError("radius must be > 0 and finite (m)")
    if not (np.all(np.isfinite(st)) and np.all(np.isfinite(gl))):
        raise ValueError("starts and goals must be finite (NaN or inf found)")
    return st, gl, r


def _batch(starts, goals, radius):
    """Normalised (N, 6, 3) segment lengths of all words (inf where infeasible)."""
    st, gl, r = _check_pairs(starts, goals, radius)
    dx = gl[:, 0] - st[:, 0]
    dy = gl[:, 1] - st[:, 1]
    d = np.hypot(dx, dy) / r
    phi = np.arctan2(dy, dx)
    a = np.mod(st[:, 2] - phi, TWO_PI)
    b = np.mod(gl[:, 2] - phi, TWO_PI)
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    cab = ca * cb + sa * sb
    d2 = d * d
    n = len(d)
    out = np.full((n, 6, 3), np.inf)
    with np.errstate(invalid="ignore"):
        # LSL, RSR: p = distance between centres (see _words_scalar)
        dsd = 2.0 * d * (sa - sb)
        for k, y, x, sgn in ((0, cb - ca, d + sa - sb, 1.0), (1, ca - cb, d - sa + sb, -1.0)):
            p = np.hypot(x, y)
            th = np.where(p >= CENTRE_TOL, np.arctan2(y, x), a)
            out[:, k, 0] = _mod2pi_v(sgn * (th - a))
            out[:, k, 1] = p
            out[:, k, 2] = _mod2pi_v(sgn * (b - th))
        # RSL, LSR: p^2 = (D - 2)(D + 2), D the distance between centres
        for k, y, x, two, sgn in (
            (2, ca + cb, d - sa - sb, 2.0, -1.0),
            (3, -ca - cb, d + sa + sb, -2.0, 1.0),
        ):
            dc = np.hypot(x, y)
            p2 = (dc - 2.0) * (dc + 2.0)
            ok = p2 >= -RADICAND_TOL
            p = np.sqrt(np.maximum(p2, 0.0))
            th = np.arctan2(y, x) - np.arctan2(two, p)
            out[:, k, 0] = np.where(ok, _mod2pi_v(sgn * (th - a)), np.inf)
            out[:, k, 1] = np.where(ok, p, np.inf)
            out[:, k, 2] = np.where(ok, _mod2pi_v(sgn * (th - b)), np.inf)
        # RLR, LRL
        base = 6.0 - d2 + 2.0 * cab
        for k, c, th, sgn in (
            (4, (base + dsd) * 0.125, np.arctan2(ca - cb, d - sa + sb), -1.0),
            (5, (base - dsd) * 0.125, np.arctan2(cb - ca, d + sa - sb), 1.0),
        ):
            ok = np.abs(c) <= 1.0 + ACOS_TOL
            p = TWO_PI - np.arccos(np.clip(c, -1.0, 1.0))
            t = _mod2pi_v(sgn * (th - a) + 0.5 * p)
            q = _mod2pi_v(sgn * (b - a) - t + p)
            out[:, k, 0] = np.where(ok, t, np.inf)
            out[:, k, 1] = np.where(ok, p, np.inf)
            out[:, k, 2] = np.where(ok, q, np.inf)
    near = np.flatnonzero(_is_near(dx, dy, r))
    if len(near):
        out[near] = _near_segments(dx[near], dy[near], st[near, 2], _turn(st[near, 2], gl[near, 2]),
                                   r if r.ndim == 0 else r[near])
    same = np.zeros(len(d), bool)
    same[near] = _coincident(dx[near], dy[near], _turn(st[near, 2], gl[near, 2]),
                             r if r.ndim == 0 else r[near])
    if np.any(same):
        out[same] = np.inf
        out[same, 0, 0] = 0.0
        out[same, 0, 1] = d[same]
        out[same, 0, 2] = 0.0
    return out, np.broadcast_to(r, d.shape)


def path_words(starts, goals, radius):
    """Shortest word of each pair, vectorized.

    ``starts``, ``goals``: (N, 3) poses (ENU m, rad); ``radius`` m, scalar or (N,).
    Returns ``(lengths (N,) m, word_index (N,) into WORDS, segments (N, 3) m)``.
    """
    seg, r = _batch(starts, goals, radius)
    tot = seg.sum(axis=2)
    k = np.argmin(tot, axis=1)
    idx = np.arange(len(k))
    return tot[idx, k] * r, k, seg[idx, k] * r[:, None]


#: pairs per chunk in path_lengths: temporaries stay in cache (measured:
#: 8192 is ~1.7x faster per pair than one pass over 100,000)
CHUNK = 8192
#: CCC needs same-direction centres <= 4 radii apart, so d <= 6 radii
CCC_MAX_D = 6.0 + 1e-6
_LIM = TWO_PI - ANGLE_SNAP
_INV = 1.0 / TWO_PI


def _m_inplace(x):
    """x mod 2 pi, in place, snapping within ANGLE_SNAP of 2 pi to 0."""
    y = x * _INV
    np.floor(y, out=y)
    y *= -TWO_PI
    x += y
    np.copyto(x, 0.0, where=x > _LIM)  # exactly 0, as _mod2pi (not -1e-10)
    return x


def _cos_sin(x):
    """cos and sin of x (rad) from one tangent of the half angle.

    numpy's float64 tan is vectorized (SIMD) and its cos and sin are not:
    measured here 1.6 ns against 8.9 ns an element, so this is ~4x cheaper
    than np.cos and np.sin, with errors of a few units in the last place
    (absolute; tan(x/2) at x = pi is 1.6e16, whose square still fits).
    """
    t = np.tan(0.5 * x)
    t2 = t * t
    inv = 1.0 / (1.0 + t2)
    return (1.0 - t2) * inv, 2.0 * t * inv


def _lengths_chunk(st, gl, r):
    """Normalised shortest lengths of one chunk; same formulas as _words_scalar."""
    dx = gl[:, 0] - st[:, 0]
    dy = gl[:, 1] - st[:, 1]
    d = np.sqrt(dx * dx + dy * dy)
    d /= r
    phi = np.arctan2(dy, dx)
    a = st[:, 2] - phi
    a -= TWO_PI * np.floor(a * _INV)
    b = gl[:, 2] - phi
    b -= TWO_PI * np.floor(b * _INV)
    ca, sa = _cos_sin(a)
    cb, sb = _cos_sin(b)
    smd = sa - sb
    best = None
    y = cb - ca
    for x, y, left in ((d + smd, y, True), (d - smd, -y, False)):  # LSL, RSR
        p = np.sqrt(x * x + y * y)
        th = np.arctan2(y, x)
        one = p < CENTRE_TOL
        if one.any():
            th[one] = a[one]
        L = _m_inplace(th - a) if left else _m_inplace(a - th)
        L += _m_inplace(b - th) if left else _m_inplace(th - b)
        L += p
        best = L if best is None else np.minimum(best, L, out=best)
    sps = sa + sb
    cpc = ca + cb
    for x, y, two, left in ((d - sps, cpc, 2.0, False), (d + sps, -cpc, -2.0, True)):  # RSL, LSR
        dc = np.sqrt(x * x + y * y)
        p2 = (dc - 2.0) * (dc + 2.0)
        p = np.sqrt(np.maximum(p2, 0.0))
        th = np.arctan2(y, x)
        th -= np.arctan2(two, p)
        L = _m_inplace(th - a) if left else _m_inplace(a - th)
        L += _m_inplace(th - b) if left else _m_inplace(b - th)
        L += p
        L[p2 < -RADICAND_TOL] = np.inf
        np.minimum(best, L, out=best)
    near = np.flatnonzero(d <= CCC_MAX_D)
    if len(near):
        if len(near) < len(d):
            dn, an, bn, ca, sa, cb, sb, smd = (v[near] for v in (d, a, b, ca, sa, cb, sb, smd))
        else:
            dn, an, bn = d, a, b
        sub = np.full(len(near), np.inf)
        base = 6.0 - dn * dn + 2.0 * (ca * cb + sa * sb)
        dsd = 2.0 * dn * smd
        for c, y, x, sgn in (((base + dsd) * 0.125, ca - cb, dn - smd, -1.0),   # RLR
                             ((base - dsd) * 0.125, cb - ca, dn + smd, 1.0)):   # LRL
            ok = np.abs(c) <= 1.0 + ACOS_TOL
            if not ok.any():
                continue
            p = TWO_PI - np.arccos(np.clip(c, -1.0, 1.0))
            th = np.arctan2(y, x)
            t = _m_inplace(sgn * (th - an) + 0.5 * p)
            q = _m_inplace(sgn * (bn - an) - t + p)
            L = t + p + q
            L[~ok] = np.inf
            np.minimum(sub, L, out=sub)
        best[near] = np.minimum(best[near], sub)
    close = np.flatnonzero(d < 2.0 * NEAR_D)  # a superset of _is_near's
    if len(close):
        rc = r if np.ndim(r) == 0 else r[close]
        dxc, dyc, dth = dx[close], dy[close], _turn(st[close, 2], gl[close, 2])
        m = _is_near(dxc, dyc, rc)
        if m.any():
            seg = _near_segments(dxc[m], dyc[m], st[close[m], 2], dth[m], rc if np.ndim(rc) == 0 else rc[m])
            best[close[m]] = (seg[:, :, 0] + seg[:, :, 1] + seg[:, :, 2]).min(axis=1)
        m = _coincident(dxc, dyc, dth, rc)
        best[close[m]] = d[close[m]]
    return best


def path_lengths(starts, goals, radius) -> np.ndarray:
    """(N,) shortest Dubins path lengths (m) for N pose pairs, vectorized.

    ``starts``, ``goals``: (N, 3) arrays of (x, y, theta), ENU metres and
    radians CCW from east; ``radius``: turning radius in metres, a scalar
    or (N,). No Python loop over pairs (only over chunks of CHUNK pairs).

    >>> path_lengths([[0, 0, 0]], [[10, 0, 0]], 5.0)
    array([10.])
    """
    st, gl, r = _check_pairs(starts, goals, radius)
    n = len(st)
    out = np.empty(n)
    for i in range(0, n, CHUNK):
        j = min(n, i + CHUNK)
        rr = r if r.ndim == 0 else r[i:j]
        out[i:j] = _lengths_chunk(st[i:j], gl[i:j], rr) * rr
    return out
