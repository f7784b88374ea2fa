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
    along the normal). A return matches when its bin and both neighbours hold
    at least ``min_count`` returns (the neighbours give the tangent) and, if
    ``usable`` (B,) bool is given, all three are usable.
    """
    nb = len(n)
    rel = np.asarray(points, float) - center
    th = np.arctan2(rel[:, 1], rel[:, 0])
    b = np.minimum(((th + np.pi) * (nb / (2 * np.pi))).astype(int), nb - 1)
    bp, bn = (b - 1) % nb, (b + 1) % nb
    good_bin = n >= min_count
    if usable is not None:
        good_bin = good_bin & usable
    ok = good_bin[b] & good_bin[bp] & good_bin[bn]
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx, np.zeros((0, 2)), np.zeros(0)
    b, bp, bn = b[idx], bp[idx], bn[idx]
    mean = np.stack([sx[b] / w[b], sy[b] / w[b]], 1)
    tan = np.stack([sx[bn] / w[bn] - sx[bp] / w[bp], sy[bn] / w[bn] - sy[bp] / w[bp]], 1)
    ln = np.hypot(tan[:, 0], tan[:, 1])
    good = ln > 1e-9
    idx, mean, tan, ln = idx[good], mean[good], tan[good], ln[good]
    normals = np.stack([tan[:, 1], -tan[:, 0]], 1) / ln[:, None]
    resid = np.einsum("ij,ij->i", rel[idx] - mean, normals)
    return idx, normals, resid


def update_offset(d, P, normals, resid, sigma_r: float, gate_m: float = GATE_M,
                  min_matched: int = MIN_MATCHED):
    """One Kalman update of the offset ``d`` (2,) m, covariance ``P`` (2, 2) m^2,
    from matched returns (``normals`` (J, 2), ``resid`` (J,) m, each with
    1-sigma at least ``sigma_r`` m about the map). Returns (d, P, number of
    returns used); unchanged when fewer than ``min_matched`` pass the gate or
    the scan disagrees with the prediction beyond INNOVATION_GATE."""
    pred = resid - normals @ d
    spread = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", normals, P, normals), 0.0))
    use = np.abs(pred) <= gate_m + 4.0 * spread
    k = int(np.count_nonzero(use))
    if k < min_matched:
        return d, P, 0
    nrm, r = normals[use], pred[use]
    A = nrm.T @ nrm
    if np.linalg.cond(A) > 1e8:
        # all normals parallel: keep to the one direction the scan sees
        A = A + 1e-6 * np.trace(A) * np.eye(2)
    x = np.linalg.solve(A, nrm.T @ r)           # the scan alone: least squares
    # a posteriori scale: a scan that does not fit the map's shape (seen from a
    # new side, at long range, through an occlusion) measures less than its
    # laser noise says
    dof = max(k - 2, 1)
    s2 = max(sigma_r * sigma_r, float(np.sum((r - nrm @ x) ** 2)) / dof)
    R = s2 * np.linalg.inv(A)
    S = P + R
    if float(x @ np.linalg.solve(S, x)) > INNOVATION_GATE:
        return d, P, 0
    K = P @ np.linalg.inv(S)
    return d + K @ x, (np.eye(2) - K) @ P, k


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
