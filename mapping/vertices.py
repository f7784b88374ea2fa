"""Vertex selection and fitting (paper section IV-B), ENU metres.

From noisy, unordered boundary returns of one obstacle:

1. order them round the boundary and denoise: returns are binned by angle about
   their centroid and each bin keeps its mean point (:func:`boundary_ring`).
   That needs a boundary star-shaped about the centroid (convex shapes, a
   bean, a peanut); where bins show returns at two distinct ranges the
   boundary folds back, and the returns are ordered along shapely's concave
   hull instead (:func:`hull_ring`, slower);
2. choose at most ``max_vertices`` vertices on that ring:

   * ``method="paper"``: the paper's rule: eliminate any vertex whose segment
     length or curvature is at or below a threshold, raising the threshold until
     no more than ``max_vertices`` remain (:func:`select_paper`);
   * ``method="curvature"`` (default): vertices placed uniformly in a
     curvature-weighted arc length (after Susca and Bullo), the weight chosen
     for biarcs, which reproduce constant curvature exactly, so it follows the
     change of curvature (:func:`select_weighted`), which is where a biarc's
     error grows (compared with the paper's rule in bench/RESULTS.md).

   How many: the vertex budget. The paper keeps 16-20 vertices, "depending
   upon the size and the curved nature of the obstacle". Told the part of the
   points' error that does not average away (``sigma``), the fit uses the
   fewest vertices from 16 whose splinegon fits the ring within
   DETAIL_FRACTION x sigma of the fit on ``max_vertices``: a vertex is not
   spent on detail the data cannot place. Unknown sigma: ``max_vertices``;
3. :func:`fit_splinegon`: the splinegon through those vertices, each vertex's
   tangent taken from the ring (the chord of the denoised mean curve across
   the vertex, :func:`ring_tangents`) rather than from the circle through it
   and its two neighbouring vertices, which knows nothing of the boundary
   between them.

The figures behind the constants and choices here are in bench/RESULTS.md,
"Mapping: measurements behind the constants".
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry.polygon import orient

from mapping import biarc
from mapping.biarc import roll as _roll
from mapping.splinegon import Splinegon, as_points

__all__ = ["boundary_ring", "select_vertices", "select_paper", "select_weighted",
           "fit_splinegon", "fit_ring", "ring_curvature", "ring_tangents", "DEFAULT_METHOD"]

DEFAULT_METHOD = "curvature"
#: returns per angular bin aimed for when building the ring
POINTS_PER_BIN = 8
#: ring size limits (bins); at least 2 x max_vertices are used
MIN_BINS, MAX_BINS = 24, 360
#: curvature stencil half-width on the ring, as a fraction of the ring size
STENCIL_FRACTION = 1.0 / 48.0
#: placement weight: ds (1 + KP_GAIN |dk/ds| (L / 2pi)^2)^(1/3). A biarc
#: reproduces constant curvature exactly, so its error grows with the change of
#: curvature along an edge (~ |dk/ds| h^3): vertex density ~ |dk/ds|^(1/3).
#: The 1 keeps vertices on stretches of steady curvature; the gain trades the
#: worst error, where curvature changes fastest, against a little of the mean.
KP_GAIN = 1.0
#: box-filter width (ring points) applied to curvature and its derivative
SMOOTH = 7
#: a bin whose returns' ranges spread more than this (m, or this fraction of
#: the median range) holds two stretches of boundary ...
FOLD_STD_M = 2.0
FOLD_STD_REL = 0.05
#: ... and when this fraction of bins does, the shape is ordered by its concave hull
FOLD_FRACTION = 0.01
#: shapely concave_hull ratio used for that ordering (small: follows concavities)
HULL_RATIO = 0.05
#: phases of the vertex comb tried by select_weighted
PHASES = 4
#: the paper's vertex range (IV-B: "limited from sixteen to twenty"): a fit
#: asked for at most PAPER_MAX_VERTICES uses no fewer than MIN_VERTICES
MIN_VERTICES, PAPER_MAX_VERTICES = 16, 20
#: vertex budget: a vertex is spent only on detail the data can see. The
#: fewest vertices (from MIN_VERTICES up) are used whose splinegon fits the
#: denoised ring within DETAIL_FRACTION x the data's 1-sigma (rms, in
#: quadrature) of the fit on max_vertices: it adds at most
#: sqrt(1 + DETAIL_FRACTION^2) - 1 = 0.5 % to the error budget.
DETAIL_FRACTION = 0.1
#: vertex tangents from the ring: the chord between the ring points this
#: fraction of the ring's length before and after the vertex (at least
#: TANGENT_MIN_SPACINGS ring spacings): wide enough to average the ring's
#: noise, narrow enough not to cut across corners and waists.
TANGENT_HALF_FRACTION = 0.01
TANGENT_MIN_SPACINGS = 1.5
#: a ring of fewer than this many points per vertex is sparse: the vertices
#: are ring points themselves, not points on the chords between them (a
#: chord's middle lies inside a convex boundary by its sagitta), and when
#: there are no more ring points than max_vertices they all are, with the
#: splinegon's own tangents (exact on a circle).
SPARSE_POINTS_PER_VERTEX = 4


def boundary_ring(points, nbins: int | None = None, center=None):
    """Order and denoise boundary returns: (M, 2) mean point of each non-empty
    angular bin about ``center`` (default: the points' centroid), counter-clockwise,
    and (M,) the number of returns in each."""
    p = as_points("points", points, min_rows=3)
    c = p.mean(axis=0) if center is None else np.asarray(center, float)
    if nbins is None:
        nbins = int(np.clip(len(p) // POINTS_PER_BIN, MIN_BINS, MAX_BINS))
    rel = p - c
    th = np.arctan2(rel[:, 1], rel[:, 0])
    b = np.minimum((th + np.pi) * (nbins / (2 * np.pi)), nbins - 1).astype(int)
    n = np.bincount(b, minlength=nbins)
    sx = np.bincount(b, weights=rel[:, 0], minlength=nbins)
    sy = np.bincount(b, weights=rel[:, 1], minlength=nbins)
    ok = n > 0
    ring = c + np.stack([sx[ok], sy[ok]], 1) / n[ok, None]
    return ring, n[ok]


def _fold_fraction(p, nbins):
    """Fraction of angular bins about the centroid whose returns lie at clearly
    different ranges: the boundary folds back (not star-shaped), so the angular
    order would cut across the obstacle."""
    c = p.mean(axis=0)
    rel = p - c
    th = np.arctan2(rel[:, 1], rel[:, 0])
    rho = np.hypot(rel[:, 0], rel[:, 1])
    b = np.minimum((th + np.pi) * (nbins / (2 * np.pi)), nbins - 1).astype(int)
    n = np.bincount(b, minlength=nbins)
    m1 = np.bincount(b, weights=rho, minlength=nbins)
    m2 = np.bincount(b, weights=rho * rho, minlength=nbins)
    ok = n >= 3
    if not ok.any():
        return 0.0
    var = m2[ok] / n[ok] - (m1[ok] / n[ok]) ** 2
    lim = max(FOLD_STD_M, FOLD_STD_REL * float(np.median(rho)))
    return float(np.mean(var > lim * lim))


def hull_ring(points, nbins: int):
    """Order and denoise boundary returns of a shape that is not star-shaped:
    each return is located along shapely's concave hull of all of them
    (a ring order that survives deep concavities) and binned by that arc
    length. Returns (M, 2) bin means, counter-clockwise."""

    p = np.asarray(points, float)
    hull = shapely.concave_hull(shapely.multipoints(p), ratio=HULL_RATIO)
    if hull.geom_type != "Polygon" or hull.area <= 0:
        return boundary_ring(p, nbins)[0]

    ext = orient(hull, 1.0).exterior
    # locate each return at its nearest point of the densified hull (a k-d
    # tree: shapely's line_locate_point per return is far slower)
    dense = np.asarray(ext.segmentize(ext.length / (8 * nbins)).coords)[:-1]
    s_dense = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    _, j = cKDTree(dense).query(p)
    t = s_dense[j] / ext.length
    b = np.minimum((t * nbins).astype(int), nbins - 1)
    n = np.bincount(b, minlength=nbins)
    sx = np.bincount(b, weights=p[:, 0], minlength=nbins)
    sy = np.bincount(b, weights=p[:, 1], minlength=nbins)
    ok = n > 0
    return np.stack([sx[ok], sy[ok]], 1) / n[ok, None]


def _cumlen(ring):
    seg = np.hypot(*(_roll(ring, -1) - ring).T)
    return np.concatenate([[0.0], np.cumsum(seg)]), seg


def ring_curvature(ring, h: int | None = None):
    """(M,) signed curvature (1/m) at each ring point: the circle through the
    points h places before and after it (a wide stencil averages the noise)."""
    m = len(ring)
    if h is None:
        h = max(1, int(round(m * STENCIL_FRACTION)))
    a = _roll(ring, h)
    b = _roll(ring, -h)
    u, w = ring - a, b - ring
    cross = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    la, lb = np.hypot(*u.T), np.hypot(*w.T)
    lc = np.hypot(*(b - a).T)
    den = la * lb * lc
    return np.where(den > 0, 2.0 * cross / np.where(den > 0, den, 1.0), 0.0)


def _interp_ring(ring, s, targets):
    closed = np.vstack([ring, ring[:1]])
    return np.stack([np.interp(targets, s, closed[:, 0]), np.interp(targets, s, closed[:, 1])], 1)


def _smooth(x, w=SMOOTH):
    pad = w // 2
    return np.convolve(np.r_[x[-pad:], x, x[:pad]], np.ones(w) / w, "same")[pad:-pad]


def ring_tangents(ring, s_vert):
    """(N,) tangent angles (rad, CCW from east) of an ordered ring (M, 2) at arc
    lengths ``s_vert`` (N,) m from its first point: the direction of the chord
    between the ring points TANGENT_HALF_FRACTION of its length before and after
    (a central difference of the denoised curve)."""
    s, seg = _cumlen(ring)
    total = s[-1]
    half = max(TANGENT_HALF_FRACTION * total, TANGENT_MIN_SPACINGS * float(np.median(seg)))
    sv = np.asarray(s_vert, float)
    d = (_interp_ring(ring, s, np.mod(sv + half, total))
         - _interp_ring(ring, s, np.mod(sv - half, total)))
    return np.arctan2(d[:, 1], d[:, 0])


def _splinegon(v, tangents):
    """The splinegon on vertices v with the ring's tangents, or with estimated
    ones if those cannot be used."""
    if tangents is None:
        return Splinegon.from_vertices(v)
    try:
        return Splinegon.from_vertices(v, tangents)
    except ValueError:
        return Splinegon.from_vertices(v)


def select_weighted(ring, max_vertices: int = 20, gain: float | None = None):
    """At most ``max_vertices`` points on an ordered ring (M, 2), uniform in the
    weighted length w = integral (1 + gain |dk/ds| (L/2pi)^2)^(1/3) ds."""
    return _weighted(ring, max_vertices, gain)[0]


def _weighted(ring, max_vertices, gain=None):
    """select_weighted's vertices (N, 2) and their arc lengths on the ring (N,)."""
    return _comb(ring, _weights(ring, gain), max_vertices)[:2]


def _weights(ring, gain=None):
    """(s, w): arc length (M + 1,) m along the closed ring and the placement
    weight's cumulative length w (M + 1,) at the same points."""
    gain = KP_GAIN if gain is None else gain
    s, seg = _cumlen(ring)
    total = s[-1]
    k = _smooth(ring_curvature(ring))
    kp = _smooth(np.abs(_roll(k, -1) - k) / np.maximum(seg, 1e-12 * total))
    dens = (1.0 + gain * kp * (total / (2 * np.pi)) ** 2) ** (1.0 / 3.0)
    return s, np.concatenate([[0.0], np.cumsum(dens * seg)])


def _comb(ring, sw, n):
    """(vertices (n, 2), their arc lengths (n,), mean squared residual m^2 of the
    ring about their splinegon): n vertices uniform in the weighted length."""
    s, w = sw
    n = min(n, len(ring))
    best, best_cost = None, np.inf
    # the phase of the vertex comb matters (a vertex on or beside a bend):
    # try a few and keep the one whose splinegon fits the ring best
    for j in range(PHASES):
        targets_w = np.mod(w[-1] * (np.arange(n) + j / PHASES) / n, w[-1])
        ts = np.interp(targets_w, w, s)
        v = _interp_ring(ring, s, ts)
        cost = _fit_cost(ring, s, v, ts)
        if cost < best_cost:
            best, best_cost = (v, ts), cost
    if best is None:
        ts = np.interp(w[-1] * np.arange(n) / n, w, s)
        best = (_interp_ring(ring, s, ts), ts)
    return best[0], best[1], best_cost


def _fit_cost(ring, s, v, ts):
    """Mean squared distance (m^2) of the ring's points to the splinegon on
    vertices v at ring arc lengths ts; inf if it cannot be built on all of them."""
    if np.any(np.diff(ts) <= 0):
        return np.inf            # not in ring order (a phase wrapped): the edge lookup needs it
    try:
        sg = _splinegon(v, ring_tangents(ring, ts))
    except ValueError:
        return np.inf
    if len(sg) != len(v):
        return np.inf            # merged duplicates: the edge lookup needs all n
    d = _edge_residuals(sg, ring, s[:-1], ts)
    return float(np.mean(d * d))


def _edge_residuals(sg, ring, s_ring, s_vert):
    """Distance of each ring point to the two arcs of the edge it lies on
    (ring order known), instead of to all 2N arcs: N times cheaper."""
    e = (np.searchsorted(s_vert, s_ring, side="right") - 1) % len(s_vert)
    arcs = sg.arcs()
    out = None
    for j in (0, 1):
        i = 2 * e + j
        d = biarc.arc_distance_paired(ring, arcs["p0"][i], arcs["p1"][i], arcs["a0"][i],
                                      arcs["k"][i], arcs["sweep"][i])
        out = d if out is None else np.minimum(out, d)
    return out


def select_paper(ring, max_vertices: int = 20):
    """The paper's rule (IV-B) on an ordered ring (M, 2): repeatedly eliminate
    vertices whose segment length or curvature is at or below a threshold, the
    threshold raised step by step until at most ``max_vertices`` remain."""
    return ring[_paper_idx(ring, max_vertices)]


def _paper_idx(ring, max_vertices):
    """Indices into the ring of select_paper's vertices."""
    idx = np.arange(len(ring))
    _, seg0 = _cumlen(ring)
    perim = seg0.sum()
    l_ref = perim / max_vertices
    k_ref = 2 * np.pi / perim             # mean |curvature| of a convex closed curve
    f = 0.05
    while len(idx) > max_vertices:
        v = ring[idx]
        seg = np.hypot(*(_roll(v, -1) - v).T)
        # a vertex's segment: the shorter of its two edges
        lmin = np.minimum(seg, _roll(seg, 1))
        k = np.abs(ring_curvature(v, h=1))
        score = np.minimum(lmin / (f * l_ref), k / (f * k_ref))
        cand = np.flatnonzero(score <= 1.0)
        if len(cand) == 0:
            f *= 1.25
            continue
        removed = np.zeros(len(idx), bool)
        blocked = np.zeros(len(idx), bool)
        for i in cand[np.argsort(score[cand])]:
            if blocked[i]:
                continue
            removed[i] = True
            blocked[i] = blocked[(i - 1) % len(idx)] = blocked[(i + 1) % len(idx)] = True
            if len(idx) - removed.sum() <= max_vertices:
                break
        idx = idx[~removed]
    return idx


def select_vertices(points, max_vertices: int = 20, method: str = DEFAULT_METHOD, *,
                    min_vertices: int | None = None, sigma: float | None = None):
    """(N, 2) vertices, ordered counter-clockwise round the boundary, from noisy
    unordered boundary points (K, 2) ENU m of one obstacle.

    N is the fewest in [``min_vertices``, ``max_vertices``] whose splinegon
    fits the data within DETAIL_FRACTION x ``sigma`` (rms, in quadrature) of
    the fit on ``max_vertices`` (the vertex budget: no vertex is spent on
    detail finer than the data can place). ``sigma`` (m): the 1-sigma of the
    part of the points' position error that their number does not average
    away (an EKF's slowly varying error); None: unknown, ``max_vertices`` are
    used. ``min_vertices`` None: the paper's 16 when ``max_vertices`` is at
    most 20, else ``max_vertices`` (a dense fit stays dense).
    ``method``: "curvature" (default, curvature-weighted placement) or "paper"
    (the paper's elimination rule). Raises ValueError for NaN/inf, a wrong
    shape, fewer than 3 points or ``max_vertices`` < 3.
    """
    return _fit_points(points, max_vertices, method, min_vertices, sigma)[0]


def _ring_of(points, max_vertices):
    """Ordered denoised ring (M, 2) of boundary points."""
    p = as_points("points", points, min_rows=3)
    if int(max_vertices) != max_vertices or max_vertices < 3:
        raise ValueError(f"max_vertices must be an integer >= 3, got {max_vertices!r}")
    nb = int(np.clip(len(p) // POINTS_PER_BIN, max(MIN_BINS, 2 * max_vertices),
                     max(MAX_BINS, 2 * max_vertices)))
    ring, _ = boundary_ring(p, nb)
    if _fold_fraction(p, nb) > FOLD_FRACTION:
        ring = hull_ring(p, nb)
    if len(ring) < 3:
        raise ValueError(f"points span fewer than 3 distinct directions about their centroid "
                         f"({len(ring)} bins): not the boundary of an obstacle")
    return ring


def _vertex_range(max_vertices, min_vertices):
    nmax = int(max_vertices)
    if min_vertices is None:
        nmin = min(MIN_VERTICES, nmax) if nmax <= PAPER_MAX_VERTICES else nmax
    else:
        if int(min_vertices) != min_vertices or not 3 <= min_vertices <= nmax:
            raise ValueError(f"min_vertices must be an integer in [3, max_vertices={nmax}], "
                             f"got {min_vertices!r}")
        nmin = int(min_vertices)
    return nmin, nmax


def _select_n(ring, sw, n, method):
    """(vertices, arc lengths, mean squared residual m^2) for exactly n (at most)."""
    if method == "curvature":
        return _comb(ring, sw, n)
    if method == "paper":
        idx = _paper_idx(ring, n)
        v, ts = ring[idx], sw[0][idx]
        return v, ts, _fit_cost(ring, sw[0], v, ts)
    raise ValueError(f"method must be 'curvature' or 'paper', got {method!r}")


def _select(ring, max_vertices, method, min_vertices=None, detail_m=None):
    """Vertices (N, 2) on the ring and their arc lengths along it (N,) m, N
    chosen by the vertex budget (see select_vertices; ``detail_m`` =
    DETAIL_FRACTION x sigma, None: always ``max_vertices``)."""
    nmin, nmax = _vertex_range(max_vertices, min_vertices)
    if _sparse(ring, nmax):
        return _select_sparse(ring, max_vertices, method, min_vertices, detail_m)
    sw = _weights(ring)
    v, ts, cost = _select_n(ring, sw, nmax, method)
    if detail_m is None or not np.isfinite(cost) or nmin >= min(nmax, len(ring)):
        return v, ts
    limit = cost + float(detail_m) ** 2
    for n in range(nmin, nmax):
        cv, cts, c = _select_n(ring, sw, n, method)
        if c <= limit:
            return cv, cts
    return v, ts


def _sparse(ring, nmax) -> bool:
    return len(ring) < SPARSE_POINTS_PER_VERTEX * nmax


def _select_sparse(ring, max_vertices, method, min_vertices, detail_m):
    """_select on a sparse ring: the vertices are ring points (see
    SPARSE_POINTS_PER_VERTEX), those nearest to where the comb puts them."""
    s, _seg = _cumlen(ring)
    if len(ring) <= int(max_vertices):
        return ring.copy(), s[:-1].copy()
    sw = _weights(ring)
    nmin, nmax = _vertex_range(max_vertices, min_vertices)
    _v, ts, _c = _select_n(ring, sw, nmax, method)
    # the nearest ring point along the ring to each placement, once each
    d = np.abs(np.mod(ts[:, None] - s[None, :-1] + 0.5 * s[-1], s[-1]) - 0.5 * s[-1])
    idx = np.unique(np.argmin(d, axis=1))
    return ring[idx], s[idx]


def _tangents(ring, sv, nmax):
    """Vertex tangents from the ring, or None (the splinegon's own estimate)
    when every ring point is a vertex (SPARSE_POINTS_PER_VERTEX)."""
    return None if len(ring) <= nmax else ring_tangents(ring, sv)


def select_from_ring(ring, max_vertices: int = 20, method: str = DEFAULT_METHOD, *,
                     min_vertices: int | None = None, detail_m: float | None = None):
    """Vertices (N, 2) from an already ordered, denoised ring (M, 2) ENU m;
    ``detail_m``: DETAIL_FRACTION x the ring's 1-sigma (None: ``max_vertices``)."""
    return _select(ring, max_vertices, method, min_vertices, detail_m)[0]


def fit_ring(ring, max_vertices: int = 20, method: str = DEFAULT_METHOD, *,
             min_vertices: int | None = None, detail_m: float | None = None) -> Splinegon:
    """Splinegon on the vertices :func:`select_from_ring` picks from an ordered,
    denoised ring (M, 2) ENU m, with the ring's tangents at them."""
    v, sv = _select(ring, max_vertices, method, min_vertices, detail_m)
    return _splinegon(v, _tangents(ring, sv, int(max_vertices)))


def _fit_points(points, max_vertices, method, min_vertices, sigma):
    ring = _ring_of(points, max_vertices)
    if sigma is not None and not (isinstance(sigma, (int, float)) and np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a finite number >= 0 (m), got {sigma!r}")
    detail = None if sigma is None else DETAIL_FRACTION * float(sigma)
    v, sv = _select(ring, int(max_vertices), method, min_vertices, detail)
    return v, sv, ring


def fit_splinegon(points, max_vertices: int = 20, method: str = DEFAULT_METHOD, *,
                  min_vertices: int | None = None, sigma: float | None = None) -> Splinegon:
    """Splinegon (ENU m) fitted to noisy unordered boundary points (K, 2) of one
    obstacle: the vertices of :func:`select_vertices` (same arguments), the
    ring's tangents."""
    v, sv, ring = _fit_points(points, max_vertices, method, min_vertices, sigma)
    return _splinegon(v, _tangents(ring, sv, int(max_vertices)))
