"""Scan-to-map registration: the navigation error a scan shares, seen against the map.

Pure (numpy). Frame: ENU metres. Every return of one scan carries the same
navigation error (the EKF's error at that instant); laser noise is independent
per return. Against the part of an obstacle the map already holds, the
returns of a scan therefore measure that error's *change* since the map's
frame was set (the scans that first built it): a translation ``d`` with
``n . d = n . (p - m)`` for each return p near bin mean m with boundary
normal n. A Kalman filter follows d through time (first-order Gauss-Markov,
the navigation error's model: it reverts towards the offsets' mean with
correlation time tau and spread sigma), so a scan that sees
only a straight stretch (d known along one normal only) or nothing the map
holds yet keeps the prediction in the directions it cannot see.

What registration removes is the deformation a slowly varying navigation
error writes into the map (each bin holding the error of the moments it was
seen); the map's frame keeps one translation, the error of the moments that
set it. The error is zero-mean over time (an unbiased EKF), so the mean of
d over the scans estimates the frame's offset: the obstacle is placed at
its frame plus that mean, leaving the navigation error averaged over the
whole observation span (:func:`placement_variance`).

:class:`Registration` holds one track's state of both estimates and their steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

__all__ = ["Registration", "ADD", "HOLD_OUT", "REFILL", "bin_normals", "update_offset",
           "placement_variance"]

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
#: floor of a return's claimed variance (m^2) in its weight 1 / sigma^2
MIN_SIGMA2 = 1e-4
#: chi-square (2 dof) beyond which a scan's offset contradicts the prediction
#: (99.9 %): a mis-association or a map not yet fit to register against
INNOVATION_GATE = 13.8

#: what :meth:`Registration.update` tells the track to do with a scan: add its
#: returns (moved by ``Registration.d``) ...
ADD = "add"
#: ... keep them out of the bins (the scan contradicts the map) ...
HOLD_OUT = "hold_out"
#: ... or empty the bins they matched first (the bins are what is wrong), then add them
REFILL = "refill"


def _zeros(*shape):
    return field(default_factory=lambda: np.zeros(shape))


@dataclass(eq=False)
class Registration:
    """One track's registration state. ENU m (offsets), m^2 (covariances), s (times).

    Two estimates share it. A Kalman filter follows ``d``, the current scans'
    offset from the track's frame, through a first-order Gauss-Markov model
    (:meth:`predict`, :meth:`update`). The placement of the frame itself is
    the best linear unbiased estimate of those offsets' mean (:meth:`offset`):
    the track is reported at its bins + ``offset()``. The offsets' moments
    tell how much the navigation error varied while the track was in view
    (:meth:`variation`). Persisted with :meth:`to_dict` / :meth:`from_dict`,
    under the keys the map state has always used.
    """

    d: np.ndarray = _zeros(2)          # m: the current scans' offset from the track's frame
    P: np.ndarray = _zeros(2, 2)       # m^2: its covariance
    t: float | None = None             # s: time of the last scan (None: none yet)
    first: np.ndarray = _zeros(2)      # m: the first registered offset ...
    first_w: float = 0.0               # 1/m^2: ... and its weight
    last: np.ndarray = _zeros(2)       # m: the latest registered offset ...
    last_w: float = 0.0                # 1/m^2: ... and its weight
    inner_sum: np.ndarray = _zeros(2)  # weighted sum of the offsets between the first and the last
    inner_w: float = 0.0               # ... and of their weights
    count: int = 0                     # scans registered
    rejects: int = 0                   # consecutive scans that contradicted the map
    d_sigma: float = 0.0               # m: claimed 1-sigma of the scan that last set d
    P_sum: np.ndarray = _zeros(2, 2)   # m^2: sum of P over the registered scans
    span: float = 0.0                  # s: the time the offsets' mean averages, see predict()
    # sums of the registered offsets and of their squares (xx, xy, yy): how
    # much the navigation error varied while the obstacle was in view
    n_moments: int = 0
    m1: np.ndarray = _zeros(2)
    m2: np.ndarray = _zeros(3)

    @property
    def floats(self) -> int:
        """Number of floats the state holds (every array's size, one per scalar):
        the same whatever the flight."""
        return sum(int(np.size(getattr(self, f.name))) for f in fields(self))

    def predict(self, t: float, sigma: float, tau_s: float, t_last: float | None) -> float:
        """Carry ``d`` and ``P`` to the scan at ``t`` s (claimed 1-sigma ``sigma``
        m, navigation error correlation time ``tau_s`` s) and extend ``span``;
        ``t_last`` s the track's latest scan (None: none). Returns the time
        step (s, >= 0) since the previous call (0 on the first)."""
        dt = 0.0
        if self.t is not None:
            dt = max(float(t) - self.t, 0.0)
            # Gauss-Markov, not a random walk: the offset reverts towards the
            # placement (the offsets' mean) with the claimed sigma as its
            # spread, so it cannot slide along faces the scans do not pin
            a = float(np.exp(-dt / tau_s))
            m = self.offset()
            self.d = m + a * (self.d - m)
            self.P = a * a * self.P + (sigma * sigma * (1.0 - a * a)) * np.eye(2)
        # the span the offsets' mean averages, as the continuous look with the
        # same information (the BLUE's, 1 + sum tanh(dt / 2 tau)): dt while the
        # track is in view, 2 tau (one more independent draw) for a gap much
        # longer than tau however long (a long revisit is one more draw, not
        # gap / tau of them); only time past the latest seen counts (a clock
        # that steps back adds none)
        seen = [x for x in (t_last, self.t) if x is not None]
        ds = max(float(t) - max(seen), 0.0) if seen else 0.0
        self.span += 2.0 * tau_s * float(np.tanh(0.5 * ds / tau_s))
        self.t = float(t)
        return dt

    def update(self, normals, resid, sigma: float, sigma_r: float, dt: float, tau_s: float) -> str:
        """Update ``d`` from one scan's matched returns (``normals`` (J, 2),
        ``resid`` (J,) m, see :func:`bin_normals`; ``sigma_r`` m their 1-sigma
        about the map) and add it to the placement. ``sigma`` m the scan's
        claimed 1-sigma, ``dt`` s the step :meth:`predict` returned, ``tau_s``
        s the navigation error's correlation time. Returns ADD, HOLD_OUT (the
        state is as predicted; the scan is not counted) or REFILL."""
        verdict = ADD
        if len(resid):
            d, P, k = update_offset(self.d, self.P, normals, resid, sigma_r)
            if k < 0:
                # the scan contradicts what the map holds: its returns are kept
                # out of the bins (a glitch of a few scans leaves no trace) until
                # RESET_AFTER_SCANS in a row say the same, then the offset is
                # re-set to what they say
                self.rejects += 1
                if self.rejects < RESET_AFTER_SCANS:
                    return HOLD_OUT
                # what the scans say alone (least squares, no prior)
                d_ls, _, _ = update_offset(self.d, 1e6 * np.eye(2), normals, resid, sigma_r, gate_m=np.inf,
                                           innovation_gate=np.inf)
                if float(np.hypot(*(d_ls - self.d))) > RESET_SIGMAS * np.hypot(sigma, self.d_sigma):
                    # a lasting change beyond what the navigation claims it can
                    # err by, now and when the offset was last set: the bins are
                    # what is wrong (filled by a glitch, or a glitch's copy merged
                    # in); they are to be emptied and refilled
                    verdict = REFILL
                    self.rejects = 0
                    k = 0
                else:
                    # the navigation error changed for good, within its claimed
                    # size: re-set the offset (along a face the scans cannot see,
                    # a straight wall, the prior still holds)
                    P0 = self.P + (RESET_SIGMAS * sigma) ** 2 * np.eye(2)
                    d, P, k = update_offset(self.d, P0, normals, resid, sigma_r, gate_m=np.inf,
                                            innovation_gate=np.inf)
            if k > 0:
                self.rejects = 0
                self.d_sigma = sigma
            self.d, self.P = d, P
        # the frame's placement weighs each scan as its returns weigh in the bins
        wt = 1.0 / max(sigma * sigma, MIN_SIGMA2)
        if self.count == 0:
            self.first, self.first_w = self.d.copy(), wt
        elif self.count >= 2:
            # the previous last offset is now an interior one: weight 1 - a
            # (AR(1) coefficient a over the spacing), see offset()
            u = self.last_w * -np.expm1(-dt / tau_s)
            self.inner_sum += u * self.last
            self.inner_w += u
        self.last, self.last_w = self.d.copy(), wt
        self.count += 1
        self.P_sum += self.P
        dx, dy = self.d
        self.n_moments += 1
        self.m1 += self.d
        self.m2 += (dx * dx, dx * dy, dy * dy)
        return verdict

    def offset(self) -> np.ndarray:
        """(2,) m from the track's frame to the world (ENU).

        The navigation error is zero-mean and first-order Gauss-Markov; the
        registered offsets are it less the frame's own, so their mean places
        the frame. The best linear unbiased estimate of a Gauss-Markov mean
        weighs the first and the last sample 1 and each one between 1 - a
        (a = exp(-dt / tau), continuous limit (x(0) + x(T) + integral x dt /
        tau) / (2 + T / tau), variance 2 sigma^2 / (2 + T / tau)), each also
        times its scan's weight."""
        if self.count == 0:
            return np.zeros(2)
        if self.count == 1:
            return self.first.copy()
        num = self.first_w * self.first + self.last_w * self.last + self.inner_sum
        return num / (self.first_w + self.last_w + self.inner_w)

    def own_variance(self) -> float:
        """Per-axis variance (m^2) the registration itself leaves in an offset:
        the mean of its covariance over the registered scans."""
        return 0.5 * float(np.trace(self.P_sum)) / max(self.count, 1)

    def variation(self) -> float:
        """Per-axis variance (m^2) of the registered offsets about their mean,
        less what the registration's own error adds to it: how much of the
        navigation error varied while the obstacle was in view."""
        c = self.n_moments
        if c < 2:
            return 0.0
        m = self.m1 / c
        var = 0.5 * (self.m2[0] / c - m[0] ** 2 + self.m2[2] / c - m[1] ** 2)
        return max(var - self.own_variance(), 0.0)

    def to_dict(self) -> dict:
        """JSON-able state (m, m^2, s), under the map state's keys. ``span`` is
        not in it (the track saves it beside, as ``reg_span``), nor ``last``
        (restored as ``d``)."""
        return {"d": self.d.tolist(), "P": self.P.tolist(), "t": self.t,
                "first": self.first.tolist(), "first_w": self.first_w,
                "last_w": self.last_w, "sum": self.inner_sum.tolist(), "n": self.inner_w,
                "count": self.count, "Psum": self.P_sum.tolist(), "rejects": self.rejects,
                "d_sigma": self.d_sigma, "mc": self.n_moments, "m1": self.m1.tolist(),
                "m2": self.m2.tolist()}

    @classmethod
    def from_dict(cls, reg: dict) -> "Registration":
        """The state :meth:`to_dict` saved (m, m^2, s); KeyError, TypeError or
        ValueError if it is malformed. ``span`` is left 0 (the caller restores it)."""
        r = cls()
        r.d = np.asarray(reg["d"], float).reshape(2)
        r.P = np.asarray(reg["P"], float).reshape(2, 2)
        r.t = None if reg["t"] is None else float(reg["t"])
        r.first = np.asarray(reg["first"], float).reshape(2)
        r.first_w = float(reg["first_w"])
        r.last = r.d.copy()
        r.last_w = float(reg["last_w"])
        r.inner_sum = np.asarray(reg["sum"], float).reshape(2)
        r.inner_w = float(reg["n"])
        r.count = int(reg["count"])
        r.rejects = int(reg.get("rejects", 0))
        r.d_sigma = float(reg.get("d_sigma", 0.0))
        r.P_sum = np.asarray(reg["Psum"], float).reshape(2, 2)
        # a state saved before the moments were kept starts them afresh
        r.n_moments = int(reg.get("mc", 0))
        r.m1 = np.asarray(reg.get("m1", [0.0, 0.0]), float).reshape(2)
        r.m2 = np.asarray(reg.get("m2", [0.0, 0.0, 0.0]), float).reshape(3)
        return r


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
    error, which the BLUE's variance has no room for."""
    x = max(float(span_s), 0.0) / float(tau_s)
    if x < 1e-6:
        return float(sigma) ** 2
    return float(sigma) ** 2 * (2.0 / x - 2.0 * (1.0 - np.exp(-x)) / (x * x))
