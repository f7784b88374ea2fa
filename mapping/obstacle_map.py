"""The incremental obstacle map: scans in, splinegons with honest bounds out.

Pure (numpy and dataclasses, no clock): every call gets its time from the caller.
Frame: ENU metres about the map origin.

Each obstacle is a *track* with bounded memory (the paper's point, IV-B: a
constant number of vertices however long the mission): ``n_bins`` angular bins
about a reference centre, each holding only running sums of the returns that
fell in it (count, 1/sigma^2-weighted position, sigma^2). A bin's weighted mean
point is the denoised boundary in that direction (returns taken while the
navigation was poor, an EKF still converging, give way to better ones); the
bins in angular order are the ordered ring that
:func:`mapping.vertices.fit_ring` turns into 16-20 vertices, as few as the
data's error allows (the vertex budget). When the
centre moves (more of the obstacle seen), the bins are re-binned about the new
centre, still in O(n_bins).

Registration (``MapConfig.register``, :mod:`mapping.registration`): every
return of a scan carries the same navigation error, so before its returns are
binned a scan is aligned (a translation, Kalman-filtered through time) with
the part of the track it overlaps. That removes the deformation a slowly
varying navigation error writes into the bins (each holding the error of the
moments it was seen); the track keeps one translation, its frame's, and is
reported at its frame plus the estimated mean of the registered offsets,
which leaves the navigation error averaged over the whole observation span.

Data association (per scan): returns are split into clusters where
consecutive returns (by bearing from the sensor) jump further than a gap that
grows with range; a cluster within the gate of a known obstacle joins it (one
touching two obstacles merges them, and so do two whose bin means came within
the gate of each other: pieces of one obstacle seen apart, a star's lobes
across valleys no scan sees into, grow together); any other cluster of
enough returns starts a new obstacle, reported once ``confirm_scans`` scans
have seen it (a stray return or a navigation glitch is not an obstacle;
unconfirmed tracks are forgotten). Bins assume the boundary is star-shaped
about the centre (true of the convex and mildly concave shapes tested:
ellipse, superellipse, bean, peanut); a deeply folded boundary would need
the batch :func:`mapping.fit_splinegon`, which detects folds.

``bound_m`` (docs/architecture.md, Map JSON: the true boundary within it of the polyline along
99 % of its length) on all but 1 - ``bound_confidence`` of flights. With
registration the navigation error left is one 2-D translation, the error
averaged over the span T (variance at most that of the plain mean, sigma^2
(2/x - 2 (1 - e^-x) / x^2), x = T / ``pos_corr_time_s``, per axis), whose
length bounds the error along the whole boundary: the bound is its Rayleigh
quantile sqrt(-2 ln(1 - confidence)) times the root sum of that variance,
what the registration itself left (its mean covariance), the laser noise
left in the bin means and the fit residual. The data cannot reveal the
translation's realized size, so the bound follows its claimed sigma, not
the draw: per flight it may be many times the realized mean error (a flight
whose average error happens to be near zero), and against the mean over
flights a translation bound at 99.5 % can be no tighter than 4.08x (4.35x
with the plain mean's variance). Without registration the error left is a
field along the boundary with one independent 2-D draw per correlation time
of the span, k = 1 + span / correlation time, and the bound is its sup at
``bound_confidence``: sigma sqrt(2 ln(k / (1 - confidence))) (a union over k
Rayleigh tails), sigma the claimed 1-sigma of the returns less the part seen
to vary between the scans of one bin. An open boundary claims at least half
the obstacle's size.

Refit is lazy twice over: an obstacle's splinegon is due for a rebuild when it
has gathered new data for ``refit_every`` scans, when its coverage grew
markedly, or when it closes (``obstacle_updated`` is reported then); the fit
itself, most of the map's cost, is done when the map is next read
(``obstacles``, ``refit``), on the data as it is then. Association tests
returns against the ring of bin means (never the splinegon), so the map does
not depend on when it is read. A replay, which reads the map once at the end,
pays for one fit per obstacle; a reader after every scan pays for the fits
that fell due.

The figures behind the constants and choices here are in bench/RESULTS.md,
"Mapping: measurements behind the constants".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapping.biarc import roll as _roll
from mapping.splinegon import Splinegon
from mapping.glimpses import Glimpses
from mapping.registration import (HOLD_OUT, MAX_BIN_SIGMA_RATIO, MIN_SIGMA2, REFILL, Registration,
                                  bin_normals, placement_variance)
from mapping.vertices import DETAIL_FRACTION, fit_ring

__all__ = ["MapConfig", "Obstacle", "MapEvent", "ObstacleMap"]

#: two-sided 99 % quantile of a normal distribution (kept for reference: a
#: bound at Z99 sigma covers 99 % of the length only on average over flights)
Z99 = 2.576
#: the shared (non-averaging) part of the claimed variance is taken as at
#: least this fraction of it, whatever the scatter says
SHARED_FLOOR = 0.1
#: bins need this many returns (since the last re-binning) to measure scatter ...
SCATTER_MIN_RETURNS = 5
#: ... and this fraction of all bins must, else the bound assumes no averaging
SCATTER_MIN_BINS = 0.3
#: scans between checks of whether an obstacle's bins need re-centring
RECENTRE_EVERY = 5
#: returns whose spread across their main line is below this fraction of the
#: spread along it are "on a line": the bins' centre is moved behind them
THIN_RATIO = 0.15
#: the layer gate's multiple of the returns' claimed 1-sigma (MapConfig.layer_gate_m)
LAYER_SIGMAS = 2.0
#: summed look directions shorter than this fraction of their count come from
#: all sides: the returns' mean is then inside what they saw
LOOK_COHERENCE = 0.5
#: association first tries every this many returns of a cluster against a ring
ASSOC_PROBE_STRIDE = 8
#: pieces each bin's content is split into when the bins are re-centred
REBIN_SPLIT = 8
#: a track with this fraction of its bin means inside another's closed ring is part of it
OVERLAP_FRACTION = 0.2
#: second-layer bins with this many returns count in bound_m
LAYER2_MIN_RETURNS = 3
#: a glimpse unseen for this many scans is forgotten (1 s at 10 Hz)
GLIMPSE_FORGET_SCANS = 10
#: ... but not along a chord to a neighbour longer than this multiple of the
#: ring's median half-spacing
REBIN_MAX_STRETCH = 4.0
#: when re-binned, pieces from old bins this many occupied bins apart along
#: the old ring count as one run of it (one part of the boundary)
REBIN_RUN = 2
#: 1-sigma of a return about the map's bin means in registration, as a
#: multiple of the laser's (the bin means and the tangents between them add some)
REG_SIGMA_FACTOR = 1.5
#: For any stationary navigation error, E[variance of the registered offsets
#: about their mean] = sigma^2 - Var(their mean), and the model expects
#: sigma^2 - placement_variance. Offsets that vary less than this ratio of
#: that betray an error slower than modelled (at worst a constant bias, which
#: the model alone under-claims): the map then takes Var(mean) >= sigma^2 -
#: variation / ratio (sigma^2 at none, the model's at this ratio). Set just
#: under what flights that follow the model show, far above what a bias shows
SLOW_ERROR_RATIO = 0.3
#: the fit residual's quantile, by length, that bound_m covers (the coverage asked)
CORNER_QUANTILE = 0.99


@dataclass(frozen=True)
class MapConfig:
    """Tuning of the obstacle map (distances in m, angles in degrees)."""

    n_bins: int = 144                 # angular bins per obstacle (2.5 deg)
    max_vertices: int = 20
    min_vertices: int | None = None   # the vertex budget's floor; None: 16 (the paper's 16-20), see mapping.vertices
    method: str = "curvature"         # vertex selection, see mapping.vertices
    assoc_gate_m: float = 6.0         # a cluster this close to a known ring joins it (+ 3 sigma)
    cluster_gap_m: float = 5.0        # consecutive returns further apart split a cluster ...
    cluster_gap_per_m: float = 0.15   # ... plus this much per metre of range (5 deg rays at grazing incidence)
    min_new_points: int = 3           # smallest cluster that starts an obstacle
    confirm_scans: int = 3            # scans that must see a new obstacle before it is reported
    # a smaller cluster this far from every track is a glimpse (mapping.glimpses),
    # kept for guidance, not mapped, once seen in glimpse_confirm_scans scans
    glimpse_isolation_m: float = 60.0
    glimpse_confirm_scans: int = 3
    forget_scans: int = 100           # an unconfirmed one not seen for this many scans is dropped
    min_fit_bins: int = 8             # bins needed before a splinegon is fitted
    refit_every: int = 10             # scans with new data between refits
    refit_coverage_step: float = 0.05 # ... or when coverage grew by this much
    rebin_shift: float = 0.1          # re-bin when the centre moved this fraction of the mean radius
    closed_coverage: float = 0.9      # fraction of bins observed to call the boundary closed
    closed_max_gap_deg: float = 15.0  # ... and no unobserved gap wider than this
    laser_sigma_m: float = 0.1        # range noise, 1-sigma (enters bound_m)
    pos_corr_time_s: float = 20.0     # correlation time of the navigation error (enters bound_m)
    bound_confidence: float = 0.995   # fraction of flights whose bound_m covers 99 % of the length
    register: bool = True             # register each scan against the map (mapping.registration)
    layer_gate_m: float = 3.0         # a return this far (+ 2 sigma) from what its bin holds is another part

    def __post_init__(self):
        if int(self.n_bins) != self.n_bins or self.n_bins < 16:
            raise ValueError(f"MapConfig.n_bins must be an integer >= 16, got {self.n_bins!r}")
        if int(self.max_vertices) != self.max_vertices or not 3 <= self.max_vertices <= self.n_bins:
            raise ValueError(f"MapConfig.max_vertices must be an integer in [3, n_bins], got {self.max_vertices!r}")
        if self.min_vertices is not None and (int(self.min_vertices) != self.min_vertices
                                              or not 3 <= self.min_vertices <= self.max_vertices):
            raise ValueError(f"MapConfig.min_vertices must be an integer in [3, max_vertices], "
                             f"got {self.min_vertices!r}")
        if self.method not in ("curvature", "paper"):
            raise ValueError(f"MapConfig.method must be 'curvature' or 'paper', got {self.method!r}")
        for k in ("assoc_gate_m", "cluster_gap_m", "laser_sigma_m", "cluster_gap_per_m", "rebin_shift",
                  "refit_coverage_step", "layer_gate_m", "glimpse_isolation_m"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"MapConfig.{k} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.pos_corr_time_s, (int, float)) and np.isfinite(self.pos_corr_time_s)
                and self.pos_corr_time_s > 0):
            raise ValueError(f"MapConfig.pos_corr_time_s must be a finite number > 0, got {self.pos_corr_time_s!r}")
        if int(self.glimpse_confirm_scans) != self.glimpse_confirm_scans or self.glimpse_confirm_scans < 1:
            raise ValueError(f"MapConfig.glimpse_confirm_scans must be an integer >= 1, "
                             f"got {self.glimpse_confirm_scans!r}")
        if not 0 < self.bound_confidence < 1:
            raise ValueError(f"MapConfig.bound_confidence must be in (0, 1), got {self.bound_confidence!r}")
        if not 0 < self.closed_coverage <= 1:
            raise ValueError(f"MapConfig.closed_coverage must be in (0, 1], got {self.closed_coverage!r}")


@dataclass(frozen=True)
class MapEvent:
    """Something the map reports: ``kind`` is "obstacle_found", "boundary_closed",
    "obstacle_updated" or "obstacle_merged" (then ``merged_id`` is the id that
    disappeared into ``obstacle_id``); ``t`` s as given to ``add_scan``."""

    kind: str
    obstacle_id: int
    t: float
    merged_id: int | None = None


@dataclass(frozen=True, eq=False)
class Obstacle:
    """One mapped obstacle (ENU m). ``splinegon`` is None until enough of it is seen.

    ``bound_m``: the true boundary lies within this distance of ``ring()`` along
    at least 99 % of its length, on all but 1 - ``MapConfig.bound_confidence``
    of flights (for an open boundary, a generous bound: the
    unseen side is a guess). ``coverage``: fraction (0..1) of the angular bins
    about ``center`` that have returns.
    """

    id: int
    closed: bool
    splinegon: Splinegon | None
    bound_m: float
    n_measurements: int
    coverage: float
    center: tuple[float, float]
    samples: np.ndarray = field(repr=False)     # (M, 2) bin mean points, ordered CCW

    def ring(self, max_spacing: float = 0.5) -> np.ndarray:
        """Closed ring (M, 2) for the planner: the splinegon densified at
        ``max_spacing`` m, or the bin mean points before a splinegon exists."""
        if self.splinegon is not None:
            return self.splinegon.polyline(max_spacing)
        return self.samples


class _Track:
    """Bounded-memory state of one obstacle (arrays of n_bins)."""

    def __init__(self, tid: int, center, nb: int):
        self.id = tid
        self.center = np.asarray(center, float).copy()
        self.n = np.zeros(nb)
        # returns are weighted by 1 / sigma^2: those taken while the navigation
        # was poor (an EKF converging, a glitch) give way to better ones
        self.w = np.zeros(nb)        # sums of weights
        self.sx = np.zeros(nb)       # weighted sums of positions relative to the centre
        self.sy = np.zeros(nb)
        self.ss = np.zeros(nb)       # sums of sigma^2
        # per-bin moments of (u, rho): u the angle from the bin's middle, rho the
        # range from the centre. A line rho(u) per bin leaves the scatter of the
        # returns across the boundary, which tells how much of the position
        # error varied between the scans of one bin (and so averaged out)
        # (reset when the bins move: they describe the current bins only)
        self.mom = np.zeros((6, nb))  # count, su, suu, sr, srr, sur
        # the second layer: returns that fell in a bin holding another part of
        # the boundary (a ray from the centre that crosses it twice: a kidney's
        # hollow, a peanut's neck seen before the centre settled). Averaged into
        # the bin they would pull its mean across the hollow; kept apart they are
        # re-binned with the rest when the centre moves, join association, and
        # whatever no centre can represent enters bound_m (count, weight, two
        # weighted sums relative to the centre, sigma^2)
        self.layer2 = np.zeros((5, nb))
        self.n_meas = 0
        self.look = np.zeros(2)      # sum of unit vectors sensor -> return
        self.n_seen = 0              # scans that contributed returns
        self.last_seen = 0           # ObstacleMap.n_scans when it last did
        self.t_first = None          # times (s, the caller's clock) of the first and last
        self.t_last = None           # scans that contributed: the span enters bound_m
        self.closed = False
        self.splinegon: Splinegon | None = None
        self.bound = float("inf")
        self.scans_since_fit = 0
        self.coverage_at_fit = 0.0
        self.dirty = False
        self.fit_due = False         # a refit was called for; done when the map is read
        self._ring = None            # cached samples(); None when the bins changed
        self._ring_r = None          # (ring, its bounding box) for association
        self._l2_version = 0         # bumped when the second layer changes
        # the bins are in the track's frame; the obstacle is reported at bins
        # + reg.offset() (mapping.registration)
        self.reg = Registration()

    # -- bins --------------------------------------------------------------
    def bin_of(self, pts):
        nb = len(self.n)
        rel = pts - self.center
        th = np.arctan2(rel[:, 1], rel[:, 0])
        return np.minimum(((th + np.pi) * (nb / (2 * np.pi))).astype(int), nb - 1), rel

    def add(self, pts, sig2, gate_m: float = np.inf):
        nb = len(self.n)
        rel = pts - self.center
        th = np.arctan2(rel[:, 1], rel[:, 0])
        b = np.minimum(((th + np.pi) * (nb / (2 * np.pi))).astype(int), nb - 1)
        if np.isfinite(gate_m) and self.n.any():
            other = self.off_layer(rel, b, gate_m)
            if other.any():
                self.add_layer2(rel[other], b[other], sig2[other])
                keep = ~other
                pts, sig2, rel, th, b = pts[keep], sig2[keep], rel[keep], th[keep], b[keep]
        u = th - (-np.pi + (b + 0.5) * (2 * np.pi / nb))
        r = np.hypot(rel[:, 0], rel[:, 1])
        k = len(b)
        wt = 1.0 / np.maximum(sig2, MIN_SIGMA2)
        # all eleven per-bin sums in one bincount: row i of w goes to bins i * nb + b
        w = np.empty((11, k))
        w[0] = 1.0
        w[1], w[2], w[3] = rel[:, 0] * wt, rel[:, 1] * wt, sig2
        w[4] = 1.0
        w[5], w[6], w[7], w[8], w[9] = u, u * u, r, r * r, u * r
        w[10] = wt
        idx = (b[None, :] + (nb * np.arange(11))[:, None]).ravel()
        sums = np.bincount(idx, weights=w.ravel(), minlength=11 * nb).reshape(11, nb)
        self.n += sums[0]
        self.sx += sums[1]
        self.sy += sums[2]
        self.ss += sums[3]
        self.mom += sums[4:10]
        self.w += sums[10]
        self.n_meas += len(pts)
        self.dirty = True
        self._ring = None

    def off_layer(self, rel, b, gate_m: float) -> np.ndarray:
        """Which returns (``rel`` (K, 2) relative to the centre, in bins ``b``)
        lie further than ``gate_m`` from the part of the boundary their bin
        holds: the polyline through its mean and its occupied neighbours'
        (a face seen edge-on from the centre spans many metres of range in
        one bin, so a range test would split it), or the mean alone."""
        nb = len(self.n)
        occ = self.n > 0
        hit = occ[b]
        if not hit.any():
            return hit
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = self.sx / self.w, self.sy / self.w
        bi = b[hit]
        p = rel[hit]
        m = np.stack([mx[bi], my[bi]], 1)
        d = np.hypot(*(p - m).T)
        cap = self.stretch_cap()
        for nbr in ((bi - 1) % nb, (bi + 1) % nb):
            ok = occ[nbr]
            if ok.any():
                # the bin's own stretch: half way to the neighbour, and no
                # further than the ring's usual spacing allows (see rebin)
                q = 0.5 * (np.stack([mx[nbr[ok]], my[nbr[ok]]], 1) - m[ok])
                ln = np.hypot(*q.T)
                q *= np.minimum(1.0, cap / np.maximum(ln, 1e-12))[:, None]
                d[ok] = np.minimum(d[ok], _seg_dist(p[ok], m[ok], m[ok] + q))
        out = np.zeros(len(b), bool)
        out[np.flatnonzero(hit)] = d > gate_m
        return out

    def stretch_cap(self) -> float:
        """m: the longest half-chord to a neighbouring bin that counts as one
        stretch of boundary (REBIN_MAX_STRETCH times the ring's median)."""
        s = self.samples()
        if len(s) < 3:
            return np.inf
        nb = len(self.n)
        idx = np.flatnonzero(self.n > 0)
        adj = (np.roll(idx, -1) - idx) % nb == 1
        if not adj.any():
            return np.inf
        half = 0.5 * np.hypot(*(np.roll(s, -1, axis=0) - s)[adj].T)
        return REBIN_MAX_STRETCH * float(np.median(half))

    def add_layer2(self, rel, b, sig2):
        nb = len(self.n)
        wt = 1.0 / np.maximum(sig2, MIN_SIGMA2)
        for row, val in enumerate((np.ones(len(b)), wt, rel[:, 0] * wt, rel[:, 1] * wt, sig2)):
            self.layer2[row] += np.bincount(b, weights=val, minlength=nb)
        self.n_meas += len(b)
        self._l2_version += 1

    def layer_gate(self, cfg: MapConfig) -> float:
        """m: how far content may lie from what a bin holds and still be the
        same part of the boundary (the gate plus 3 sigma of the returns the
        bins hold, their harmonic mean)."""
        sig2 = float(self.n.sum() / max(self.w.sum(), 1e-12)) if self.w.any() else 0.0
        return cfg.layer_gate_m + LAYER_SIGMAS * float(np.sqrt(sig2))

    def layer2_bound(self, sg: Splinegon, spare: float) -> float:
        """m: how far the splinegon ``sg`` (world frame) may be from the
        boundary the second layer saw and the ring leaves out (a part no
        centre represents, or a glitch's copy), counting each of its bins
        with ``LAYER2_MIN_RETURNS`` returns as one bin of boundary: the
        distance that all but a ``spare`` fraction of the bins lie within."""
        sup = self.layer2[0] >= LAYER2_MIN_RETURNS
        if not sup.any():
            return 0.0
        n, w, sx, sy, _ = self.layer2[:, sup]
        d = np.sort(sg.distance(self.center + self.reg.offset() + np.stack([sx / w, sy / w], 1)))[::-1]
        allowed = int(spare * max(int(np.count_nonzero(self.n)) + len(d), 1))
        return float(d[allowed]) if allowed < len(d) else 0.0

    def add_layer2_content(self, rel, b, cnt, w, ss):
        nb = len(self.n)
        for row, val in enumerate((cnt, w, rel[:, 0] * w, rel[:, 1] * w, ss)):
            self.layer2[row] += np.bincount(b, weights=val, minlength=nb)
        self._l2_version += 1

    def layer2_from_bins(self, bins) -> np.ndarray:
        """(5, nb) the main content of ``bins``, removed from them, as second-layer sums."""
        out = np.zeros((5, len(self.n)))
        for row, arr in enumerate((self.n, self.w, self.sx, self.sy, self.ss)):
            out[row, bins] = arr[bins]
            arr[bins] = 0.0
        self._ring = None
        self._l2_version += 1
        return out

    def layer2_points(self) -> np.ndarray:
        """(L, 2) the second layer's weighted mean points (track frame, ENU m)."""
        ok = self.layer2[0] > 0
        n, w, sx, sy, _ = self.layer2[:, ok]
        return self.center + np.stack([sx / w, sy / w], 1)

    def register(self, pts, sig, t, cfg: MapConfig):
        """The returns ``pts`` (K, 2) of one scan moved into the track's frame
        by the offset registration estimates (ENU m), or None when the scan
        contradicts the map and is kept out of it; ``sig`` (K,) m their
        claimed 1-sigma, ``t`` s the scan's time."""
        s = float(np.sqrt(np.mean(sig * sig)))
        dt = self.reg.predict(t, s, cfg.pos_corr_time_s, self.t_last)
        lim2 = (MAX_BIN_SIGMA_RATIO * s) ** 2
        usable = self.n <= lim2 * self.w          # the bins' harmonic-mean variance
        idx, nrm, res, bins = bin_normals(pts, self.center, self.n, self.w, self.sx, self.sy, usable=usable)
        sr = REG_SIGMA_FACTOR * max(cfg.laser_sigma_m, 0.01)
        verdict = self.reg.update(nrm, res, s, sr, dt, cfg.pos_corr_time_s)
        if verdict == HOLD_OUT:
            return None
        if verdict == REFILL:
            hit = np.unique(bins)
            for arr in (self.n, self.w, self.sx, self.sy, self.ss):
                arr[hit] = 0.0
            self.mom[:, hit] = 0.0
            self._ring = None
        return pts - self.reg.d

    def scatter_var(self):
        """Variance (m^2) of single returns across the boundary about their bin's
        line rho(u): the median over bins with enough returns (robust to bins
        that straddle a corner or an occlusion edge), or None if too few bins
        have been filled since the last re-binning."""
        c, su, suu, sr, srr, sur = self.mom
        ok = c >= SCATTER_MIN_RETURNS
        if ok.sum() < SCATTER_MIN_BINS * len(c):
            return None
        c, su, suu, sr, srr, sur = (m[ok] for m in self.mom)
        sxx = suu - su * su / c
        sxy = sur - su * sr / c
        syy = srr - sr * sr / c
        good = sxx > 1e-12
        beta = np.where(good, sxy / np.where(good, sxx, 1.0), 0.0)
        rss = np.maximum(syy - np.where(good, beta * sxy, 0.0), 0.0)
        # radial scatter -> scatter along the normal: cos^2 of the angle
        # between radius and normal, tan = (drho/du) / rho
        rho = sr / c
        var = rss / (c - 2) / (1.0 + (beta / np.maximum(rho, 1e-9)) ** 2)
        return float(np.median(var))

    def samples(self):
        # cached: association reads every track's ring for every cluster
        if self._ring is None:
            ok = self.n > 0
            r = np.empty((int(np.count_nonzero(ok)), 2))
            wk = self.w[ok]
            r[:, 0] = self.center[0] + self.sx[ok] / wk
            r[:, 1] = self.center[1] + self.sy[ok] / wk
            r.flags.writeable = False
            self._ring = r
        return self._ring

    def extent(self):
        """(points (M, 2), x0, y0, x1, y1): the bin means of both layers and
        their bounding box, cached with the samples (association and the
        neighbour merge read it for every track on every scan)."""
        s = self.samples()
        if self._ring_r is None or self._ring_r[0] is not s or self._ring_r[5] != self._l2_version:
            a = np.vstack([s, self.layer2_points()]) if self.layer2[0].any() else s
            if len(a):
                self._ring_r = (s, *a.min(axis=0).tolist(), *a.max(axis=0).tolist(), self._l2_version, a)
            else:
                self._ring_r = (s, np.inf, np.inf, -np.inf, -np.inf, self._l2_version, a)
        return self._ring_r[6], *self._ring_r[1:5]

    def coverage(self):
        return float(np.count_nonzero(self.n) / len(self.n))

    def max_gap_bins(self):
        occ = self.n > 0
        if not occ.any():
            return len(occ)
        # longest circular run of empty bins
        k = int(np.argmax(occ))
        o = _roll(occ, -k)
        idx = np.flatnonzero(o)
        gaps = np.diff(np.concatenate([idx, [idx[0] + len(o)]])) - 1
        return int(gaps.max())

    def rebin(self, new_center, gate_m: float = np.inf):
        """Move the bins' reference centre in O(n_bins).

        A bin's returns are not kept, only their mean; to keep the angular
        resolution, each occupied bin's content is spread over the ring between
        the midpoints to its occupied neighbours (REBIN_SPLIT pieces) before it
        is binned about the new centre. Unobserved gaps stay unobserved.
        Pieces of parts of the ring that are not neighbours along it but share
        a bin about the new centre (a ray from it crosses the boundary twice)
        are not averaged: the best supported part keeps the bin, the others
        (unless within ``gate_m`` of it) go to the second layer, and the
        second layer's points rejoin the bins wherever they now fit.
        """
        nb = len(self.n)
        self.mom[:] = 0.0
        occ = self.n > 0
        l2 = self.layer2[:, self.layer2[0] > 0]
        l2_pts = self.layer2_points()
        self.layer2 = np.zeros((5, nb))
        self._l2_version += 1
        if not occ.any():
            self.center = np.asarray(new_center, float).copy()
            self._ring = None
            if len(l2_pts):
                self._place(l2_pts, l2[0], l2[1], l2[4], gate_m)
            return
        pos = np.full((nb, 2), np.nan)
        pos[occ] = self.samples()
        prev = _roll(pos, 1)
        nxt = _roll(pos, -1)
        a = np.where(np.isfinite(prev), 0.5 * (prev + pos), pos)[occ]
        b = np.where(np.isfinite(nxt), 0.5 * (nxt + pos), pos)[occ]
        p = pos[occ]
        # no spreading along a chord much longer than the ring's usual spacing:
        # neighbours about the old centre that are far apart (a face seen
        # edge-on from it, a hollow's bottom next to its horn) are no one
        # stretch of boundary, and pieces on the chord between them would be
        # boundary nobody saw
        la, lb = np.hypot(*(a - p).T), np.hypot(*(b - p).T)
        both = np.concatenate([la[la > 0], lb[lb > 0]])
        if len(both):
            cap = max(REBIN_MAX_STRETCH * float(np.median(both)), gate_m if np.isfinite(gate_m) else np.inf)
            a[la > cap] = p[la > cap]
            b[lb > cap] = p[lb > cap]
        h = REBIN_SPLIT // 2
        f = (np.arange(h) + 0.5) / h
        sub = np.concatenate([a[:, None, :] + (p - a)[:, None, :] * f[None, :, None],
                              p[:, None, :] + (b - p)[:, None, :] * f[None, :, None]], 1)
        # shift the pieces so each bin keeps its exact mean
        sub += (p - sub.mean(axis=1))[:, None, :]
        cnt = np.repeat(self.n[occ] / (2 * h), 2 * h)
        w = np.repeat(self.w[occ] / (2 * h), 2 * h)
        ws = np.repeat(self.ss[occ] / (2 * h), 2 * h)
        sub = sub.reshape(-1, 2)
        m = int(np.count_nonzero(occ))
        rank = np.repeat(np.arange(m), 2 * h)
        self.center = np.asarray(new_center, float).copy()
        bi, rel = self.bin_of(sub)
        # each new bin keeps the run of the old ring that weighs most in it
        per = np.bincount(bi * m + rank, weights=w, minlength=nb * m).reshape(nb, m)
        dom = np.argmax(per, axis=1)[bi]
        dr = np.abs(rank - dom)
        main = np.minimum(dr, m - dr) <= REBIN_RUN
        if main.all() and not len(l2_pts):
            bi_m, rel_m, cnt_m, w_m, ws_m = bi, rel, cnt, w, ws
        else:
            bi_m, rel_m, cnt_m, w_m, ws_m = bi[main], rel[main], cnt[main], w[main], ws[main]
        self.n = np.bincount(bi_m, weights=cnt_m, minlength=nb)
        self.w = np.bincount(bi_m, weights=w_m, minlength=nb)
        self.sx = np.bincount(bi_m, weights=rel_m[:, 0] * w_m, minlength=nb)
        self.sy = np.bincount(bi_m, weights=rel_m[:, 1] * w_m, minlength=nb)
        self.ss = np.bincount(bi_m, weights=ws_m, minlength=nb)
        self._ring = None
        rest = ~main
        if rest.any() or len(l2_pts):
            self._place(np.vstack([sub[rest], l2_pts]), np.concatenate([cnt[rest], l2[0]]),
                        np.concatenate([w[rest], l2[1]]), np.concatenate([ws[rest], l2[4]]), gate_m)

    def _place(self, pts, cnt, w, ws, gate_m: float):
        """Pieces of content (world points ``pts`` (K, 2) m with their counts,
        weights and sigma^2 sums) into the bins where they fit the boundary
        the bin holds (or it holds none), else into the second layer."""
        nb = len(self.n)
        bi, rel = self.bin_of(pts)
        other = self.off_layer(rel, bi, gate_m) if np.isfinite(gate_m) else np.zeros(len(bi), bool)
        for sel, arrs in ((~other, (self.n, self.w, self.sx, self.sy, self.ss)), (other, self.layer2)):
            if not sel.any():
                continue
            b, r, ww = bi[sel], rel[sel], w[sel]
            for arr, val in zip(arrs, (cnt[sel], ww, r[:, 0] * ww, r[:, 1] * ww, ws[sel])):
                arr += np.bincount(b, weights=val, minlength=nb)
        self._ring = None
        self._l2_version += 1

    def absorb(self, other: "_Track", conflict_m: float = np.inf):
        """Add another track's bins to these (a merge). Where both hold the
        same direction more than ``conflict_m`` apart, the two cannot both be
        this bin's boundary (one is, say, a navigation glitch's copy of it, or
        the far side of a hollow): the better supported (larger weight) keeps
        the bin and the other goes to the second layer (bound_m answers for
        it wherever the fit leaves it out)."""
        ok = other.n > 0
        # the other's bins are in its own frame
        shift = other.reg.offset() - self.reg.offset()
        pts = other.samples() + shift
        n, w, ss = other.n[ok], other.w[ok], other.ss[ok]
        b, rel = self.bin_of(pts)
        nb = len(self.n)
        if np.isfinite(conflict_m):
            far = self.off_layer(rel, b, conflict_m)
            theirs = far & (w > self.w[b])
            if theirs.any():
                # their better-supported content replaces mine, which is kept apart
                tb = np.unique(b[theirs])
                mine = self.layer2_from_bins(tb)
                self.layer2 += mine
            lose = far & ~theirs
            if lose.any():
                self.add_layer2_content(rel[lose], b[lose], n[lose], w[lose], ss[lose])
            keep = ~far | theirs
            pts, n, w, ss, b, rel = pts[keep], n[keep], w[keep], ss[keep], b[keep], rel[keep]
        self.n += np.bincount(b, weights=n, minlength=nb)
        self.w += np.bincount(b, weights=w, minlength=nb)
        self.sx += np.bincount(b, weights=rel[:, 0] * w, minlength=nb)
        self.sy += np.bincount(b, weights=rel[:, 1] * w, minlength=nb)
        self.ss += np.bincount(b, weights=ss, minlength=nb)
        l2 = other.layer2[:, other.layer2[0] > 0]
        if l2.shape[1]:
            self._place(other.layer2_points() + shift, l2[0], l2[1], l2[4], conflict_m)
        self.mom[:] = 0.0
        self._ring = None
        self.n_meas += other.n_meas
        self.n_seen += other.n_seen
        self.look += other.look
        ts = [t for t in (self.t_first, self.t_last, other.t_first, other.t_last) if t is not None]
        if ts:
            self.t_first, self.t_last = min(ts), max(ts)
        self.reg.span = max(self.reg.span, other.reg.span)
        self.dirty = True

    def recentre(self, cfg: MapConfig):
        s = self.samples()
        if len(s) < 3:
            return
        if self.coverage() <= 0.5:
            c = _behind(s, self.look, deepest=False)
        else:
            # area centroid of the ring: the mean of the bin points leans
            # towards the side the bins crowd on
            c = s.mean(axis=0)
            x, y = s[:, 0] - c[0], s[:, 1] - c[1]
            cr = x * _roll(y, -1) - _roll(x, -1) * y
            a = cr.sum() / 2
            if abs(a) > 0:
                c = c + np.array([((x + _roll(x, -1)) * cr).sum(),
                                  ((y + _roll(y, -1)) * cr).sum()]) / (6 * a)
        r = float(np.mean(np.hypot(*(s - c).T)))
        if np.hypot(*(c - self.center)) > cfg.rebin_shift * max(r, 1e-9):
            self.rebin(c, self.layer_gate(cfg))

    def bound_factor(self, cfg: MapConfig) -> float:
        """Multiple of the bin means' 1-sigma (per axis) that bounds their error
        along the whole boundary at ``cfg.bound_confidence``: k independent 2-D
        Gaussian draws (one per correlation time of the observation span), each
        beyond K sigma with probability exp(-K^2 / 2) (Rayleigh), union bound."""
        span = 0.0 if self.t_first is None else max(self.t_last - self.t_first, 0.0)
        k = 1.0 + span / cfg.pos_corr_time_s
        return float(np.sqrt(2.0 * np.log(k / (1.0 - cfg.bound_confidence))))

    # -- fit ---------------------------------------------------------------
    def fit(self, cfg: MapConfig):
        self.scans_since_fit = 0
        self.coverage_at_fit = self.coverage()
        self.dirty = False
        self.fit_splinegon(cfg)

    def fit_splinegon(self, cfg: MapConfig):
        """The splinegon and bound from the bins as they are now (no cadence bookkeeping)."""
        ok = self.n > 0
        ring = self.samples() + self.reg.offset()
        self.fit_due = False
        if len(ring) < cfg.min_fit_bins:
            return
        # the returns' claimed variance as the weighted bins hold it (harmonic mean)
        sig2 = float(self.n.sum() / max(self.w.sum(), 1e-12)) + cfg.laser_sigma_m ** 2
        # The claimed variance of one return (EKF + laser) splits into what
        # varied between the scans of a bin (seen as scatter across the
        # boundary; it averages out in the bin's mean) and what they shared
        # (it does not). Var(e) = E[Var within a bin] + Var(bin mean).
        sc = self.scatter_var()
        shared = sig2 if sc is None else max(sig2 - sc, SHARED_FLOOR * sig2)
        try:
            # the vertex budget: no vertex for detail finer than the shared
            # error lets the bin means place (mapping.vertices.DETAIL_FRACTION).
            # Closed boundaries only: on an open one the edge across the unseen
            # gap dominates the fit, and fewer vertices there pull the
            # service's orbit circles in towards the obstacle
            detail = DETAIL_FRACTION * float(np.sqrt(shared)) if self.closed else None
            sg = fit_ring(ring, cfg.max_vertices, cfg.method, min_vertices=cfg.min_vertices,
                          detail_m=detail)
        except ValueError:
            return           # e.g. all returns on one straight line so far
        self.splinegon = sg
        w = self.n[ok]
        rd = sg.distance(ring)
        resid2 = float(np.sum(w * rd ** 2) / w.sum())
        if cfg.register and self.reg.count:
            # registered: the map holds one translation, the navigation error
            # averaged over the span (mapping.registration), one 2-D draw whose
            # length bounds the error along the whole boundary; plus what the
            # registration itself left (its mean offset covariance) and the fit
            # That average's variance is the Gauss-Markov model's (pos_corr_time_s)
            # unless the offsets varied far less than the model expects (see
            # SLOW_ERROR_RATIO): the error is then slower than modelled, at
            # worst a constant bias, and more of it is left in the map
            nav_sig2 = sig2 - cfg.laser_sigma_m ** 2
            nav = placement_variance(np.sqrt(nav_sig2), self.reg.span, cfg.pos_corr_time_s)
            nav = max(nav, nav_sig2 - self.reg.variation() / SLOW_ERROR_RATIO)
            rest = self.reg.own_variance() + cfg.laser_sigma_m ** 2 / max(w.mean(), 1.0)
            z = np.sqrt(-2.0 * np.log(1.0 - cfg.bound_confidence))
            # The fit's residual is no noise that averages out: where the
            # splinegon rounds a corner it is the error itself, along that
            # stretch, which an RMS over the whole boundary dilutes. It enters
            # at its length quantile CORNER_QUANTILE when that beats z times its RMS
            b = float(np.sqrt(z * z * (nav + rest) + max(_length_quantile(rd, ring, CORNER_QUANTILE) ** 2,
                                                          z * z * resid2)))
        else:
            # bound_m: the shared error and the fit residual, independent, at the
            # sup of the error field over the boundary at bound_confidence
            b = self.bound_factor(cfg) * np.sqrt(shared + resid2)
        b = max(b, self.layer2_bound(sg, 1.0 - CORNER_QUANTILE))
        if not self.closed:
            # the unseen side is only the chord across the gap: claim no more
            # than the obstacle's own size
            b = max(b, 0.5 * float(np.ptp(ring, axis=0).max()))
        self.bound = float(b)


class ObstacleMap:
    """Obstacles grown scan by scan from world-frame laser returns (ENU m)."""

    def __init__(self, config: MapConfig | None = None):
        self.config = config or MapConfig()
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1
        self.version = 0
        self.n_scans = 0
        #: returns kept out of the map because their scan contradicted it (registration)
        self.rejected_returns = 0
        self._cache: tuple[int, list[Obstacle]] | None = None
        cfg = self.config
        self._glimpses = Glimpses(cfg.assoc_gate_m, cfg.glimpse_isolation_m, cfg.glimpse_confirm_scans,
                                  GLIMPSE_FORGET_SCANS)

    # -- input -------------------------------------------------------------
    def add_scan(self, t: float, sensor_xy, points, sigma) -> list[MapEvent]:
        """Add one scan's returns.

        ``t`` s (the messages' clock); ``sensor_xy`` (2,) ENU m where the laser
        was; ``points`` (K, 2) ENU m of the returns (only real hits; K may be 0);
        ``sigma`` (K,) or scalar, 1-sigma horizontal position uncertainty of each
        return (m). Returns the events this scan caused.
        """
        cfg = self.config
        pts = np.asarray(points, float).reshape(-1, 2)
        sig = np.asarray(sigma, float)
        if sig.shape != (len(pts),):
            sig = np.broadcast_to(sig, (len(pts),))
        good = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(sig)
        if not good.all():
            pts, sig = pts[good], sig[good]
        self.n_scans += 1
        events: list[MapEvent] = []
        touched: set[int] = set()
        if len(pts):
            s = np.asarray(sensor_xy, float)
            for idx in _clusters(pts, s, cfg):
                cp, cs = pts[idx], sig[idx]
                hits = self._associate(cp, cs)
                if not hits:
                    if len(cp) < cfg.min_new_points:
                        self._glimpses.add(self.n_scans, cp, self._extents())
                        continue
                    tr = _Track(self._next_id, _behind(cp, _unit(cp - s).sum(axis=0)), cfg.n_bins)
                    self._next_id += 1
                    self._tracks[tr.id] = tr
                    hits = [tr.id]
                keep = self._survivor(hits)
                for other in sorted(hits):
                    if other != keep:
                        events += self._merge(keep, other, t)
                        touched.discard(other)
                if cfg.register:
                    cp = self._tracks[keep].register(cp, cs, t, cfg)
                    if cp is None:
                        self.rejected_returns += len(cs)
                        continue
                self._tracks[keep].add(cp, cs * cs, cfg.layer_gate_m + LAYER_SIGMAS * float(np.sqrt(np.mean(cs * cs))))
                self._tracks[keep].look += _unit(cp - s).sum(axis=0)
                touched.add(keep)
        events.extend(self._merge_neighbours(touched, t))
        for tid in sorted(touched):
            tr = self._tracks[tid]
            before = self._confirmed(tid)
            tr.n_seen += 1
            tr.last_seen = self.n_scans
            tr.t_first = t if tr.t_first is None else min(tr.t_first, t)
            tr.t_last = t if tr.t_last is None else max(tr.t_last, t)
            if self._confirmed(tid) and not before:
                events.append(MapEvent("obstacle_found", tid, t))
            events.extend(self._update(tid, t))
        # specks (a stray return, a navigation glitch) that never became obstacles
        stale = [tid for tid, tr in self._tracks.items() if not self._confirmed(tid)
                 and self.n_scans - tr.last_seen > cfg.forget_scans]
        for tid in stale:
            del self._tracks[tid]
        if len(self._glimpses):
            # held until the map reports what they were
            self._glimpses.prune(self.n_scans, self._extents(confirmed=True))
        for tr in self._tracks.values():
            if tr.id not in touched and tr.dirty:
                tr.scans_since_fit += 1
        if touched:
            self.version += 1
        return events

    def _extents(self, confirmed: bool = False) -> list[np.ndarray]:
        return [tr.extent()[0] for tid, tr in self._tracks.items() if not confirmed or self._confirmed(tid)]

    @property
    def glimpses(self) -> list[np.ndarray]:
        """Returns (K, 2) ENU m of each glimpse: a ray or two on something far
        from every track, seen in ``glimpse_confirm_scans`` scans, not mapped
        (mapping.glimpses). Not saved by :meth:`to_dict`: they last seconds."""
        return self._glimpses.confirmed()

    def _confirmed(self, tid: int) -> bool:
        return self._tracks[tid].n_seen >= self.config.confirm_scans

    def _associate(self, cp, cs) -> list[int]:
        cfg = self.config
        gate = cfg.assoc_gate_m + 3.0 * float(np.max(cs))
        hits = []
        x0, y0 = cp.min(axis=0).tolist()
        x1, y1 = cp.max(axis=0).tolist()
        for tr in self._tracks.values():
            s, sx0, sy0, sx1, sy1 = tr.extent()
            if len(s) == 0:
                continue
            # cheap (and exact) reject: bounding boxes further apart than the gate
            if x0 - sx1 > gate or sx0 - x1 > gate or y0 - sy1 > gate or sy0 - y1 > gate:
                continue
            # a probe of every few returns settles most hits at a fraction of
            # the cost (which track is nearest does not matter, only which are hit)
            d2 = _min_d2(cp[::ASSOC_PROBE_STRIDE], s)
            if d2 > gate * gate and len(cp) > 1:
                d2 = _min_d2(cp, s)
            # returns inside the ring of bin means belong to it however far from it
            # (the ring, not the splinegon: association must not depend on when
            # the map was last read, see ``fit_due``)
            ring = tr.samples()
            if d2 <= gate * gate or (len(ring) >= 3 and _in_ring(cp, ring).any()):
                hits.append((d2, tr.id))
        return [tid for _, tid in hits]

    def _merge_neighbours(self, touched: set, t: float) -> list[MapEvent]:
        """Merge each touched track with any other whose bin means came within
        the association gate of its own: two pieces of one obstacle seen apart
        (a star's lobes across valleys no scan sees into) that grew together."""
        gate = self.config.assoc_gate_m
        events = []
        for tid in sorted(touched):
            for oid in sorted(self._tracks):
                if tid not in self._tracks:
                    break
                if oid == tid or oid not in self._tracks or not _overlap(
                        self._tracks[tid], self._tracks[oid], gate):
                    continue
                keep = self._survivor((tid, oid))
                other = oid if keep == tid else tid
                events += self._merge(keep, other, t)
                touched.discard(other)
                touched.add(keep)
        return events

    def _survivor(self, ids) -> int:
        """Which of the track ``ids`` a merge keeps: the oldest reported one, so
        that ids others know stay valid."""
        known = [h for h in ids if self._confirmed(h)]
        return min(known) if known else min(ids)

    def _merge(self, keep: int, other: int, t: float) -> list[MapEvent]:
        """Track ``other`` into ``keep``; the merge event if ``other`` had been reported."""
        was_known = self._confirmed(other)
        a, b = self._tracks[keep], self._tracks.pop(other)
        sa, sb = a.samples(), b.samples()
        c = np.vstack([sa, sb]).mean(axis=0)
        a.rebin(c, a.layer_gate(self.config))
        a.absorb(b, conflict_m=self.config.assoc_gate_m)
        a.closed = False
        return [MapEvent("obstacle_merged", keep, t, merged_id=other)] if was_known else []

    def _update(self, tid: int, t: float) -> list[MapEvent]:
        cfg = self.config
        tr = self._tracks[tid]
        # the centre drifts slowly; checking it every few scans is enough
        if tr.n_seen % RECENTRE_EVERY == 1 or tr.n_seen < RECENTRE_EVERY:
            tr.recentre(cfg)
        tr.scans_since_fit += 1
        ev = []
        was_closed = tr.closed
        cov = tr.coverage()
        # once seen all the way round it stays closed (a re-binning may thin a
        # bin or two; the boundary was still observed)
        tr.closed = tr.closed or (cov >= cfg.closed_coverage and
                                  tr.max_gap_bins() * 360.0 / cfg.n_bins <= cfg.closed_max_gap_deg)
        if ((tr.splinegon is None and not tr.fit_due) or tr.scans_since_fit >= cfg.refit_every
                or cov - tr.coverage_at_fit >= cfg.refit_coverage_step
                or tr.closed != was_closed):
            # lazy refit: the cadence is kept here, the fit itself (most of the
            # map's cost) waits until someone reads the map (``obstacles``,
            # ``refit``); a replay reads it once, at the end
            tr.scans_since_fit = 0
            tr.coverage_at_fit = cov
            tr.dirty = False
            if len(tr.samples()) >= cfg.min_fit_bins:
                tr.fit_due = True
                ev.append(MapEvent("obstacle_updated", tid, t))
        if tr.closed and not was_closed:
            ev.append(MapEvent("boundary_closed", tid, t))
        return ev

    def refit(self) -> None:
        """Refit every obstacle with unfitted data now (e.g. at the end of a flight)."""
        changed = False
        for tr in self._tracks.values():
            if tr.dirty or tr.fit_due:
                tr.fit(self.config)
                changed = True
        if changed:
            self.version += 1

    # -- output ------------------------------------------------------------
    @property
    def obstacles(self) -> list[Obstacle]:
        """Snapshot of the confirmed obstacles (seen in ``confirm_scans`` scans),
        by id; cached until the next change."""
        if self._cache is not None and self._cache[0] == self.version:
            return self._cache[1]
        for tr in self._tracks.values():
            if tr.fit_due and tr.n_seen >= self.config.confirm_scans:
                tr.fit_splinegon(self.config)
        out = [Obstacle(tr.id, tr.closed, tr.splinegon, tr.bound, tr.n_meas, tr.coverage(),
                        tuple(float(c) for c in tr.center + tr.reg.offset()),
                        _frozen(tr.samples() + tr.reg.offset()))
               for tr in sorted(self._tracks.values(), key=lambda x: x.id)
               if tr.n_seen >= self.config.confirm_scans]
        self._cache = (self.version, out)
        return out

    def memory_floats(self) -> int:
        """Number of floats held by all tracks, reported or not (bounded:
        16 n_bins + 2 + the registration state per obstacle)."""
        return sum(5 * len(tr.n) + tr.mom.size + tr.layer2.size + 2 + tr.reg.floats
                   for tr in self._tracks.values())

    def to_dict(self) -> dict:
        """JSON-able state (restores with :meth:`from_dict`)."""
        return {
            "schema": "splinegon.obstacle_map/1",
            "next_id": self._next_id,
            "version": self.version,
            "n_scans": self.n_scans,
            "config": {k: getattr(self.config, k) for k in self.config.__dataclass_fields__},
            "tracks": [{
                "id": tr.id, "center": tr.center.tolist(), "n": tr.n.tolist(), "w": tr.w.tolist(),
                "sx": tr.sx.tolist(), "sy": tr.sy.tolist(), "ss": tr.ss.tolist(),
                "mom": tr.mom.tolist(), "layer2": tr.layer2.tolist(),
                "n_meas": tr.n_meas, "closed": tr.closed, "n_seen": tr.n_seen,
                "look": tr.look.tolist(),
                "last_seen": tr.last_seen,
                "t_first": tr.t_first, "t_last": tr.t_last, "reg_span": tr.reg.span,
                "reg": tr.reg.to_dict(),
            } for tr in self._tracks.values()],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ObstacleMap":
        """Restore a map saved with :meth:`to_dict`; ValueError if it is not one."""
        if not isinstance(d, dict) or d.get("schema") != "splinegon.obstacle_map/1":
            raise ValueError("not an obstacle map state (schema 'splinegon.obstacle_map/1' expected)")
        try:
            cfg = MapConfig(**d.get("config", {}))
            om = cls(cfg)
            om._next_id = int(d["next_id"])
            om.version = int(d["version"])
            om.n_scans = int(d.get("n_scans", 0))
            for td in d["tracks"]:
                tr = _Track(int(td["id"]), td["center"], cfg.n_bins)
                for k in ("n", "sx", "sy", "ss"):
                    arr = np.asarray(td[k], float)
                    if arr.shape != (cfg.n_bins,):
                        raise ValueError(f"track {tr.id}: '{k}' must have {cfg.n_bins} bins")
                    setattr(tr, k, arr)
                # a state saved before the bins were weighted: its sums are plain
                tr.w = np.asarray(td["w"], float) if "w" in td else tr.n.copy()
                if tr.w.shape != (cfg.n_bins,):
                    raise ValueError(f"track {tr.id}: 'w' must have {cfg.n_bins} bins")
                reg = td.get("reg")
                if reg is not None:
                    tr.reg = Registration.from_dict(reg)
                tr._ring = None
                mom = np.asarray(td.get("mom", np.zeros((6, cfg.n_bins))), float)
                if mom.shape != (6, cfg.n_bins):
                    raise ValueError(f"track {tr.id}: 'mom' must be 6 x {cfg.n_bins} bins")
                tr.mom = mom
                # a state saved before the second layer was kept has none
                l2 = np.asarray(td.get("layer2", np.zeros((5, cfg.n_bins))), float)
                if l2.shape != (5, cfg.n_bins):
                    raise ValueError(f"track {tr.id}: 'layer2' must be 5 x {cfg.n_bins} bins")
                tr.layer2 = l2
                tr.n_meas = int(td["n_meas"])
                tr.closed = bool(td["closed"])
                tr.n_seen = int(td.get("n_seen", cfg.confirm_scans))
                tr.look = np.asarray(td.get("look", [0.0, 0.0]), float).reshape(2)
                tr.last_seen = int(td.get("last_seen", om.n_scans))
                tf, tl = td.get("t_first"), td.get("t_last")
                tr.t_first = None if tf is None else float(tf)
                tr.t_last = None if tl is None else float(tl)
                # a state saved before the span was kept: the time between first and last
                tr.reg.span = float(td.get("reg_span", 0.0 if tf is None or tl is None
                                           else max(float(tl) - float(tf), 0.0)))
                tr.fit(cfg)
                om._tracks[tr.id] = tr
        except (KeyError, TypeError) as exc:
            raise ValueError(f"obstacle map state is malformed: {exc!r}") from exc
        return om


def _length_quantile(values, ring, q: float) -> float:
    """The ``q`` quantile of ``values`` (K,) at the vertices of the closed
    ``ring`` (K, 2) m, each weighted by the length of boundary it stands for."""
    seg = np.hypot(*(np.roll(ring, -1, axis=0) - ring).T)
    seg = 0.5 * (seg + np.roll(seg, 1))
    order = np.argsort(values)
    cum = np.cumsum(seg[order])
    k = int(np.searchsorted(cum, q * cum[-1]))
    return float(values[order][min(k, len(values) - 1)])


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _unit(v) -> np.ndarray:
    return v / np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-12)[:, None]


def _within(ea, eb, gate: float) -> bool:
    """Whether two tracks' bin means come within ``gate`` m (``ea``, ``eb``: their
    ``_Track.extent()``)."""
    a, ax0, ay0, ax1, ay1 = ea
    b, bx0, by0, bx1, by1 = eb
    if len(a) == 0 or len(b) == 0:
        return False
    if ax0 - bx1 > gate or bx0 - ax1 > gate or ay0 - by1 > gate or by0 - ay1 > gate:
        return False
    return _min_d2(a, b) <= gate * gate


def _overlap(ta: "_Track", tb: "_Track", gate: float) -> bool:
    """Whether two tracks are one obstacle: their bin means (either layer)
    come within ``gate`` m, or bin means of one lie inside the other's closed
    ring (two overlapping tracks of one concave obstacle, each seen from a
    side, whose bins never came that close; an open ring's chord may enclose
    a neighbour in its hollow, so only a closed one counts)."""
    ea, eb = ta.extent(), tb.extent()
    if _within(ea, eb, gate):
        return True
    _, ax0, ay0, ax1, ay1 = ea
    _, bx0, by0, bx1, by1 = eb
    if ax0 > bx1 or bx0 > ax1 or ay0 > by1 or by0 > ay1:
        return False
    for inner, outer in ((ta, tb), (tb, ta)):
        ring = outer.samples()
        if outer.closed and len(ring) >= 3 and len(inner.samples()):
            pts = inner.samples() + (inner.reg.offset() - outer.reg.offset())
            if np.mean(_in_ring(pts, ring)) >= OVERLAP_FRACTION:
                return True
    return False


def _seg_dist(p, a, b) -> np.ndarray:
    """(K,) distance (m) from points ``p`` (K, 2) to the segments ``a`` -> ``b`` (K, 2)."""
    ab = b - a
    l2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / l2, 0.0, 1.0)
    return np.hypot(*(p - a - t[:, None] * ab).T)


def _min_d2(a, b) -> float:
    """Smallest squared distance (m^2) between rows of ``a`` (K, 2) and ``b`` (M, 2)."""
    dx = a[:, 0, None] - b[None, :, 0]
    dy = a[:, 1, None] - b[None, :, 1]
    return float(np.min(dx * dx + dy * dy))


def _in_ring(pts, ring) -> np.ndarray:
    """Which of ``pts`` (K, 2) lie inside the closed polygon ``ring`` (M, 2) (crossing number)."""
    x0, y0 = ring[:, 0], ring[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    px, py = pts[:, 0, None], pts[:, 1, None]
    up = (y0 <= py) != (y1 <= py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(up & (px < xc), axis=1) % 2 == 1


def _behind(pts, look, deepest: bool = True) -> np.ndarray:
    """Reference centre for the angular bins of returns ``pts`` (K, 2).

    Behind the returns, away from the sensor (``look``: summed sensor ->
    return directions): where the rays from the centre meet each part of
    what was seen once. Returns nearly on a line (a wall, or a gently curved
    face seen from one side) have their mean on the boundary itself: the
    centre moves behind them by half their spread along the line. With
    ``deepest`` (a new track: one scan's view), others move behind the
    deepest of them by as much: a hollow seen from its mouth has its mean
    outside the obstacle, in the hollow, and bins about it saw the hollow's
    bottom and its horns along the same rays and averaged them. A view from
    all round (the looks cancel), or without ``deepest`` (a track's many
    views, which recentre() reads once half the obstacle is not yet seen),
    their mean.
    """
    c = pts.mean(axis=0)
    if len(pts) < 3:
        return c
    w, v = np.linalg.eigh(np.cov((pts - c).T))
    if w[1] <= 0:
        return c
    half = 0.5 * np.sqrt(w[1])
    if np.sqrt(max(w[0], 0.0) / w[1]) <= THIN_RATIO:
        n = v[:, 0]
        if np.dot(n, look) < 0:
            n = -n
        return c + n * half
    ln = float(np.hypot(*look))
    if not deepest or ln < LOOK_COHERENCE * len(pts):
        return c
    u = np.asarray(look, float) / ln
    return c + u * (float(np.max((pts - c) @ u)) + half)


def _clusters(pts, sensor, cfg: MapConfig) -> list[np.ndarray]:
    """Index arrays of returns that belong together (split at range-dependent gaps)."""
    rel = pts - sensor
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    order = np.argsort(ang)
    n = len(order)
    if n == 1:
        return [order]
    p = pts[order]
    r = rel[order]
    d = np.empty_like(p)                           # i -> i+1, last -> first
    d[:-1] = p[1:] - p[:-1]
    d[-1] = p[0] - p[-1]
    step = np.hypot(d[:, 0], d[:, 1])
    rng = np.hypot(r[:, 0], r[:, 1])
    rn = np.empty_like(rng)
    rn[:-1] = rng[1:]
    rn[-1] = rng[0]
    gap = cfg.cluster_gap_m + cfg.cluster_gap_per_m * np.maximum(rng, rn)
    brk = step > gap
    # the wrap-around step only joins if the scan really closes the circle there
    if not (ang[order[0]] + 2 * np.pi - ang[order[-1]]) < np.pi / 2:
        brk[-1] = True
    idx = np.flatnonzero(brk).tolist()
    if not idx:
        return [order]
    # rotate so that a break ends the sequence, then split after every break
    k = idx[-1] + 1
    o = order if k == n else np.concatenate([order[k:], order[:k]])
    cuts = [0, *(i - k + n + 1 for i in idx[:-1]), n]
    return [o[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
