"""Biarcs and circular-arc primitives, vectorized (paper section IV-A, eqs. 5-10).

An edge v_s -> v_f with absolute tangent angles a0 (at v_s) and a1 (at v_f) is
replaced by two circular arcs that meet at a junction J with a common tangent
psi. With the chord angle phi and the chord-relative tangents t0 = wrap(a0 - phi),
t1 = wrap(a1 - phi), the junction tangent is chosen as

    psi = phi - (t0 + t1) / 2                      (reproduces a circle exactly)

(the paper's eqs. 5-7 tie the two chord-to-arc angles to psi; this psi is the
member of that one-parameter family with equal arc chords)

and then the two arc chords are equal (the paper's sine rule, eq. 9, reduces to
it for this psi):

    L1 = L2 = c / (2 cos((t0 - t1) / 4)),   J = v_s + L1 u(phi + (t0 - t1) / 4)

with signed sweeps (turning angles) d1 = psi - a0, d2 = a1 - psi and curvatures
(eq. 10 written with the sweep instead of the paper's chord-to-arc angle)

    k = 2 sin(d / 2) / L.

Parallel tangents (t0 = t1) give L = c/2 and an S-curve or a straight line,
never a singular system. Tangents that point backwards along the chord, or that
would make an arc turn more than half a turn, are "inconsistent" (paper eq. 8):
they are pulled towards the chord (see :func:`biarc_edges`).

Every arc is kept as (start point p0, start heading a, signed curvature k,
signed sweep d, length s, end point p1). All formulas below stay finite as
k -> 0 (a straight segment is an arc with k = 0), so no straight/curved branch
is needed. Frame: any Cartesian frame in metres (the project uses ENU).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wrap",
    "roll",
    "biarc_edges",
    "arc_points",
    "arc_distance",
    "arc_distance_paired",
    "arc_winding",
    "arc_segment_area",
    "circle_tangents",
]

#: a chord-relative vertex tangent is capped at this angle (rad) so that the
#: biarc chord c / (2 cos((t0 - t1)/4)) stays finite (<= 6.4 c)
MAX_TANGENT_CHORD = 0.95 * np.pi
#: no arc of a biarc sweeps more than this (rad); beyond it the tangents are
#: inconsistent (eq. 8) and are scaled towards the chord
MAX_SWEEP = np.pi
#: points per chunk when evaluating distances (bounds temporary memory)
CHUNK = 8192


def roll(a, shift: int):
    """np.roll(a, shift, axis=0) for a 1-D or 2-D array, without np.roll's
    generic overhead (it dominated a scan update)."""
    n = len(a)
    if n == 0:
        return a.copy()
    k = shift % n
    if k == 0:
        return a.copy()
    return np.concatenate([a[-k:], a[:-k]])


def wrap(a):
    """Angles (rad) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)


def _sinc(x):
    """sin(x)/x, exact 1 at 0."""
    return np.sinc(np.asarray(x) / np.pi)


def circle_tangents(v: np.ndarray) -> np.ndarray:
    """(N,) tangent angles (rad) of a closed polygon v (N, 2), in its order.

    The tangent at v_i is that of the circle through v_{i-1}, v_i, v_{i+1}
    (docs/architecture.md, Paper equations); collinear neighbours give the chord direction. With chords
    a = v_i - v_{i-1}, b = v_{i+1} - v_i and turn delta, the chord a subtends
    half an arc angle alpha1 with tan(alpha1) = |a| sin(delta) / (|b| + |a| cos(delta))
    (sine rule on the inscribed triangle), and the tangent is heading(a) + alpha1.
    """
    a = v - roll(v, 1)
    b = roll(v, -1) - v
    la = np.hypot(a[:, 0], a[:, 1])
    lb = np.hypot(b[:, 0], b[:, 1])
    ha = np.arctan2(a[:, 1], a[:, 0])
    delta = wrap(np.arctan2(b[:, 1], b[:, 0]) - ha)
    alpha1 = np.arctan2(la * np.sin(delta), lb + la * np.cos(delta))
    return wrap(ha + alpha1)


def biarc_edges(vs: np.ndarray, vf: np.ndarray, a0: np.ndarray, a1: np.ndarray):
    """Biarcs for E edges vs[i] -> vf[i] with end tangents a0[i], a1[i] (rad).

    Returns a dict of arrays: ``junction`` (E, 2), ``psi`` (E,), ``k`` (E, 2),
    ``sweep`` (E, 2), ``length`` (E, 2), ``a_start`` (E,), ``a_end`` (E,) (the end
    tangents actually used, equal to a0, a1 unless they were inconsistent),
    ``fixed`` (E,) bool (tangents were pulled towards the chord).
    """
    ch = vf - vs
    c = np.hypot(ch[:, 0], ch[:, 1])
    phi = np.arctan2(ch[:, 1], ch[:, 0])
    t0 = wrap(a0 - phi)
    t1 = wrap(a1 - phi)
    t0c = np.clip(t0, -MAX_TANGENT_CHORD, MAX_TANGENT_CHORD)
    t1c = np.clip(t1, -MAX_TANGENT_CHORD, MAX_TANGENT_CHORD)
    # eq. 8: each arc must keep its direction; a sweep beyond MAX_SWEEP is a
    # loop the data never asked for, so scale both tangents towards the chord
    m = 0.5 * np.maximum(np.abs(3 * t0c + t1c), np.abs(3 * t1c + t0c))
    lam = np.where(m > MAX_SWEEP, MAX_SWEEP / np.maximum(m, 1e-300), 1.0)
    t0c, t1c = t0c * lam, t1c * lam
    fixed = (t0c != t0) | (t1c != t1)
    tpsi = -0.5 * (t0c + t1c)
    half = 0.25 * (t0c - t1c)
    L = c / (2.0 * np.cos(half))                      # eq. 9 for this psi
    j = vs + L[:, None] * np.stack([np.cos(phi + half), np.sin(phi + half)], 1)
    d1 = tpsi - t0c
    d2 = t1c - tpsi
    k1 = 2.0 * np.sin(0.5 * d1) / np.where(L > 0, L, 1.0)   # eq. 10
    k2 = 2.0 * np.sin(0.5 * d2) / np.where(L > 0, L, 1.0)
    s1 = L / _sinc(0.5 * d1)
    s2 = L / _sinc(0.5 * d2)
    return {
        "junction": j,
        "psi": wrap(phi + tpsi),
        "k": np.stack([k1, k2], 1),
        "sweep": np.stack([d1, d2], 1),
        "length": np.stack([s1, s2], 1),
        "a_start": wrap(phi + t0c),
        "a_end": wrap(phi + t1c),
        "fixed": fixed,
    }


def arc_points(p0, a, k, s, sigma):
    """Points at arc length ``sigma`` (M,) along arcs (p0 (M,2), heading a, curvature k).

    The sub-arc's chord has length sigma * sinc(k sigma / 2) and heading
    a + k sigma / 2, exact for every k including 0.
    """
    h = 0.5 * k * sigma
    r = sigma * _sinc(h)
    return p0 + r[:, None] * np.stack([np.cos(a + h), np.sin(a + h)], 1)


def _arc_dist(P, p0, p1, a0, a1, k, sweep):
    """Distance from P to arcs; all arguments broadcast together (P, p0, p1 end in 2)."""
    q = P - p0
    ux, uy = np.cos(a0), np.sin(a0)
    qu = q[..., 0] * ux + q[..., 1] * uy
    qn = -q[..., 0] * uy + q[..., 1] * ux          # along the left normal n
    qq = q[..., 0] ** 2 + q[..., 1] ** 2
    # |p - c| - R without forming the centre: (k|q|^2 - 2 q.n) / (|k q - n| + 1),
    # exact on the circle and finite (the line distance) as k -> 0
    f = k * qq - 2.0 * qn
    gx = k * q[..., 0] + uy
    gy = k * q[..., 1] - ux
    dcirc = np.abs(f) / (np.hypot(gx, gy) + 1.0)
    r1 = P - p1
    b = r1[..., 0] * np.cos(a1) + r1[..., 1] * np.sin(a1)
    # the normal lines at both ends pass through the centre: the arc's wedge
    # is "ahead of p0 and behind p1" (or the complement of the opposite cone)
    minor = np.abs(sweep) <= np.pi
    inw = np.where(minor, (qu >= 0) & (b <= 0), ~((qu < 0) & (b > 0)))
    dend = np.minimum(np.sqrt(qq), np.hypot(r1[..., 0], r1[..., 1]))
    return np.where(inw, np.minimum(dcirc, dend), dend)


def _arc_dist_chunk(P, p0, p1, a0, a1, k, sweep):
    return _arc_dist(P[:, None, :], p0[None], p1[None], a0[None], a1[None], k[None], sweep[None])


def arc_distance_paired(P, p0, p1, a0, k, sweep):
    """(K,) distance from each point P[i] to its own arc i (all arrays aligned)."""
    return _arc_dist(np.asarray(P, float), p0, p1, a0, a0 + sweep, k, sweep)


def arc_distance(P, p0, p1, a0, k, sweep, reduce=True):
    """Unsigned distance (m) from points P (K, 2) to arcs (A arcs).

    ``reduce``: return the minimum over arcs (K,), else the full (K, A) table.
    """
    a1 = a0 + sweep
    P = np.asarray(P, float)
    if not reduce:
        return _arc_dist_chunk(P, p0, p1, a0, a1, k, sweep)
    out = np.empty(len(P))
    for i in range(0, len(P), CHUNK):
        out[i:i + CHUNK] = _arc_dist_chunk(P[i:i + CHUNK], p0, p1, a0, a1, k, sweep).min(axis=1)
    return out


def _wind_chunk(P, p0, p1, a0, k, sweep):
    px, py = P[:, 0:1], P[:, 1:2]
    ax, ay = p0[None, :, 0], p0[None, :, 1]
    bx, by = p1[None, :, 0], p1[None, :, 1]
    cr = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    up = (ay <= py) & (by > py) & (cr > 0)
    down = (ay > py) & (by <= py) & (cr < 0)
    w = up.sum(1) - down.sum(1)                      # winding of the chord polygon
    # each arc adds +-1 inside the circular segment between it and its chord
    qx, qy = px - ax, py - ay
    ux, uy = np.cos(a0), np.sin(a0)
    f = k * (qx * qx + qy * qy) - 2.0 * (-qx * uy + qy * ux)
    sk = np.sign(k)
    in_disk = f * sk < 0
    arc_side = np.where(np.abs(sweep) <= np.pi, cr * sk < 0, ~(cr * sk > 0))
    seg = in_disk & arc_side & (sk != 0)
    return w + (seg * sk).sum(1).astype(int)


def arc_winding(P, p0, p1, a0, k, sweep):
    """(K,) winding number of the closed chain of arcs around points P (K, 2)."""
    P = np.asarray(P, float)
    out = np.empty(len(P), dtype=int)
    for i in range(0, len(P), CHUNK):
        out[i:i + CHUNK] = _wind_chunk(P[i:i + CHUNK], p0, p1, a0, k, sweep)
    return out


def arc_segment_area(s, sweep):
    """Signed area (m^2) between each arc and its chord: s^2 (d - sin d) / (2 d^2)."""
    d = np.asarray(sweep, float)
    small = np.abs(d) < 1e-3
    ds = np.where(small, 1.0, d)
    g = np.where(small, d / 12.0 - d ** 3 / 240.0, (ds - np.sin(ds)) / (2.0 * ds * ds))
    return s * s * g
