"""Scan-to-map registration: the navigation error a scan shares, seen against the map.

Pure (numpy). Frame: ENU metres. Every return of one scan carries the same
navigation error (the EKF's error at that instant); laser noise is independent
per return. Against the part of an obstacle the map already holds, the
returns of a scan therefore measure that error's *change* since the map's
frame was set (the scans that first built it): a translation ``d`` with
``n . d = n . (p - m)`` for each return p near bin mean m with boundary
normal n. A Kalman filter follows d through time (a random walk whose rate is
the navigation error's, ``2 sigma^2 / tau`` per second), so a scan that sees
only a straight stretch (d known along one normal only) or nothing the map
holds yet keeps the prediction in the directions it cannot see.

What registration removes is the deformation a slowly varying navigation
error writes into the map (each bin holding the error of the moments it was
seen); the map's frame keeps one translation, the error of the moments that
set it. The error is zero-mean over time (an unbiased EKF), so the mean of
d over the scans estimates the frame's offset: the obstacle is placed at
its frame plus that mean, leaving the navigation error averaged over the
whole observation span (:func:`placement_variance`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bin_normals", "update_offset", "placement_variance"]

#: bins need this many returns before a scan registers against them
MIN_BIN_COUNT = 3
#: a return whose predicted residual exceeds this (m, plus 4 sigma of the
#: prediction) is not on the boundary the map holds (an occlusion edge, a corner
#: seen from a new side, another obstacle) and is left out
GATE_M = 1.0
#: a scan registers only against bins whose returns claimed at most this
#: multiple of its own 1-sigma: a map built while the navigation was poor
#: (an EKF converging) must not pull better scans onto its errors
MAX_BIN_SIGMA_RATIO = 1.5
#: fewest matched returns for a scan to update the offset
MIN_MATCHED = 5
#: consecutive scans that contradict the map before the offset is re-set to
#: what they say (a real, lasting change of the navigation error: an EKF reset)
RESET_AFTER_SCANS = 10
#: ... its covariance first widened by (RESET_SIGMAS x the scans' claimed 1-sigma)^2
RESET_SIGMAS = 3.0
#: chi-square (2 dof) beyond which a scan's offset contradicts the prediction
#: (99.9 %): a mis-association or a map not yet fit to register against
INNOVATION_GATE = 13.8


def bin_normals(points, center, n, w, sx, sy, min_count: int = MIN_BIN_COUNT, usable=None):
    """Match returns to the map's angular bins.

    ``points`` (K, 2) ENU m; ``center`` (2,) the bins' reference; ``n``, ``w``,
    ``sx``, ``sy`` (B,) each bin's count, sum of weights and weighted sums of
    positions relative to ``center``.
    Returns (idx (J,) the matched returns, normals (J, 2) unit boundary normals,
    resid (J,) m the signed distance of each return from its bin's mean point
    along the normal, bins (J,) the bin of each). A return matches when its bin and both neighbours hold
    at least ``min_count`` returns (the neighbours give the tangent) and, if
    ``usable`` (B,) bool is given, all three are usable.
    """
    nb = len(n)
    rel = np.asarray(points, float) - center
    th = np.arctan2(rel[:, 1], rel[:, 0])
    b = np.minimum(((th + np.pi) * (nb / (2 * np.pi))).astype(int), nb - 1)
    good = n >= min_count
    if usable is not None:
        good &= usable
    bp, bn = b - 1, b + 1                  # b - 1 = -1 wraps by numpy indexing
    bn[bn == nb] = 0
    idx = np.flatnonzero(good[b] & good[bp] & good[bn])
    if len(idx) == 0:
        return idx, np.zeros((0, 2)), np.zeros(0), idx
    with np.errstate(divide="ignore", invalid="ignore"):
        mx, my = sx / w, sy / w
    b, bp, bn = b[idx], bp[idx], bn[idx]
    tx, ty = mx[bn] - mx[bp], my[bn] - my[bp]
    ln = np.hypot(tx, ty)
    ok = ln > 1e-9
    if not ok.all():
        idx, b, tx, ty, ln = idx[ok], b[ok], tx[ok], ty[ok], ln[ok]
    nx, ny = ty / ln, -tx / ln
    resid = (rel[idx, 0] - mx[b]) * nx + (rel[idx, 1] - my[b]) * ny
    return idx, np.stack([nx, ny], 1), resid, b


def update_offset(d, P, normals, resid, sigma_r: float, gate_m: float = GATE_M,
                  min_matched: int = MIN_MATCHED, innovation_gate: float = None):
    """One Kalman update of the offset ``d`` (2,) m, covariance ``P`` (2, 2) m^2,
    from matched returns (``normals`` (J, 2), ``resid`` (J,) m, each with
    1-sigma at least ``sigma_r`` m about the map). Returns (d, P, k): k the
    number of returns used; 0 (d, P unchanged) when fewer than ``min_matched``
    returns were matched; -1 (unchanged) when enough were but the scan
    contradicts the map: fewer than ``min_matched`` of them pass the gate, or
    its offset disagrees with the prediction beyond INNOVATION_GATE (a
    navigation glitch the EKF has not caught, or a wrong association).
    (2 x 2 algebra written out: numpy's linalg costs more than the update.)"""
    if len(resid) < min_matched:
        return d, P, 0
    nx, ny = normals[:, 0], normals[:, 1]
    p00, p01, p11 = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
    pred = resid - (nx * d[0] + ny * d[1])
    spread = np.sqrt(np.maximum(nx * nx * p00 + 2.0 * nx * ny * p01 + ny * ny * p11, 0.0))
    use = np.abs(pred) <= gate_m + 4.0 * spread
    k = int(np.count_nonzero(use))
    if k < min_matched:
        return d, P, -1
    nx, ny, r = nx[use], ny[use], pred[use]
    a, b, c = float(nx @ nx), float(nx @ ny), float(ny @ ny)
    gx, gy = float(nx @ r), float(ny @ r)
    tr = a + c
    det = a * c - b * b
    if det <= 1e-8 * tr * tr:
        # all normals parallel: keep to the one direction the scan sees
        a, c = a + 1e-6 * tr, c + 1e-6 * tr
        det = a * c - b * b
    # the scan alone: least squares x = A^-1 g
    x0, x1 = (c * gx - b * gy) / det, (a * gy - b * gx) / det
    # a posteriori scale: a scan that does not fit the map's shape (seen from a
    # new side, at long range, through an occlusion) measures less than its
    # laser noise says
    e = r - (nx * x0 + ny * x1)
    s2 = max(sigma_r * sigma_r, float(e @ e) / max(k - 2, 1))
    # S = P + R, R = s2 A^-1
    s00, s01, s11 = p00 + s2 * c / det, p01 - s2 * b / det, p11 + s2 * a / det
    sdet = s00 * s11 - s01 * s01
    if sdet <= 0:
        return d, P, 0
    i00, i01, i11 = s11 / sdet, -s01 / sdet, s00 / sdet
    gate = INNOVATION_GATE if innovation_gate is None else innovation_gate
    if x0 * (i00 * x0 + i01 * x1) + x1 * (i01 * x0 + i11 * x1) > gate:
        return d, P, -1
    # K = P S^-1; d += K x; P = (I - K) P
    k00, k01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
    k10, k11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
    dn = np.array([d[0] + k00 * x0 + k01 * x1, d[1] + k10 * x0 + k11 * x1])
    q00 = (1 - k00) * p00 - k01 * p01
    q01 = (1 - k00) * p01 - k01 * p11
    q11 = -k10 * p01 + (1 - k11) * p11
    return dn, np.array([[q00, q01], [q01, q11]]), k


def placement_variance(sigma: float, span_s: float, tau_s: float) -> float:
    """Variance (m^2, per axis) left of a first-order Gauss-Markov error
    (1-sigma ``sigma`` m, correlation time ``tau_s``) in an estimate of its
    mean over ``span_s`` seconds: that of the plain mean, sigma^2 (2/x -
    2 (1 - e^-x) / x^2), x = T / tau. The obstacle is placed with the best
    linear unbiased estimate, whose variance 2 sigma^2 / (2 + x) is up to 12 %
    lower; the plain mean's leaves that room for the registration's own
    error (measured: the BLUE's variance let 2 of 120 flights lose coverage,
    tests/test_obstacle_map.py)."""
    x = max(float(span_s), 0.0) / float(tau_s)
    if x < 1e-6:
        return float(sigma) ** 2
    return float(sigma) ** 2 * (2.0 / x - 2.0 * (1.0 - np.exp(-x)) / (x * x))
