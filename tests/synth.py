"""Synthetic laser scans for the mapping tests: a vehicle circling true shapes.

Truth comes from sitl_stub.shapes (exact ray casting). The vehicle flies the
offset curve of the target at ``standoff`` m (30-60 m in the issue), at
``speed`` m/s, scanning ``sectors`` rays of ``increment_deg`` all round at
``rate_hz``. Each range gets Gaussian noise (``range_sigma``); the position the
mapper believes has a slowly varying error (first-order Gauss-Markov, sigma
``pos_sigma``, correlation time ``pos_tau`` s), the same for all returns of one
scan, as an EKF's error is. Frame: ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from sitl_stub.shapes import make_bean, make_ellipse, make_peanut, make_superellipse

__all__ = ["Scan", "orbit_scans", "test_shapes", "shape_by_name", "boundary_errors"]


@dataclass(frozen=True)
class Scan:
    t: float
    sensor_xy: np.ndarray      # (2,) believed sensor position, ENU m
    points: np.ndarray         # (K, 2) believed world positions of the returns
    sigma: np.ndarray          # (K,) 1-sigma position uncertainty claimed for each return


def test_shapes(center=(0.0, 0.0), scale: float = 1.0):
    """The issue's four shapes, each about 100-170 m across (times ``scale``)."""
    c = np.asarray(center, float)
    k = float(scale)
    return {
        "ellipse": make_ellipse(c, (80.0 * k, 40.0 * k), rotation=0.5),
        "superellipse": make_superellipse(c, (50.0 * k, 50.0 * k), 4.0, rotation=0.2),
        "bean": make_bean(c, 60.0 * k, dent=0.35, width=0.6, rotation=0.3),
        "peanut": make_peanut(c, 35.0 * k, 45.0 * k, rotation=-0.4),
    }


def shape_by_name(name, center=(0.0, 0.0), scale: float = 1.0):
    return test_shapes(center, scale)[name]


def position_errors(shape, seed=0, **kw):
    """(n_scans, 2) m: the position error each scan of ``orbit_scans([shape],
    seed=seed, **kw)`` carries (the same scans flown without it share every
    other random draw)."""
    a = orbit_scans([shape], seed=seed, **kw)
    b = orbit_scans([shape], seed=seed, **{**kw, "pos_sigma": 0.0})
    return np.array([x.sensor_xy - y.sensor_xy for x, y in zip(a, b)])


def fan_raycast(shapes, origin, ang0, increment, sectors, max_range):
    """Nearest hit (m) of a uniform fan of rays ang0 - j * increment, j < sectors.

    Same answer as ``sitl_stub.shapes.raycast`` (checked in a test), but dense
    rings are intersected only with the rays whose angle an edge straddles,
    which makes generating hundreds of scans fast enough for the test budget.
    Dense rings only: an edge may straddle at most one ray (true of the
    4096-point rings of sitl_stub.shapes).
    """
    o = np.asarray(origin, float)
    best = np.full(sectors, np.inf)
    angles = ang0 - increment * np.arange(sectors)
    for sh in shapes:
        if sh.kind in ("circle", "ellipse"):
            best = np.minimum(best, sh.raycast(o, angles, max_range))
            continue
        if np.hypot(*(o - sh.center)) - sh.extent > max_range:
            continue
        rel = sh.boundary - o
        x = np.mod(ang0 - np.arctan2(rel[:, 1], rel[:, 0]), 2 * np.pi) / increment
        xa, xb = x, np.roll(x, -1)
        full = 2 * np.pi / increment
        xb = np.where(xb - xa > full / 2, xb - full, np.where(xa - xb > full / 2, xb + full, xb))
        lo, hi = np.minimum(xa, xb), np.maximum(xa, xb)
        j = np.ceil(lo)
        cand = j <= hi
        ei = np.flatnonzero(cand)
        jj = np.mod(j[cand], full).astype(int)
        ok = jj < sectors
        ei, jj = ei[ok], jj[ok]
        d = np.stack([np.cos(angles[jj]), np.sin(angles[jj])], 1)
        a = rel[ei]
        e = rel[(ei + 1) % len(rel)] - a
        den = d[:, 0] * (-e[:, 1]) + d[:, 1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (a[:, 0] * (-e[:, 1]) + a[:, 1] * e[:, 0]) / den
        t = np.where((np.abs(den) > 1e-15) & (t > 1e-6), t, np.inf)
        hit = np.full(sectors, np.inf)
        np.minimum.at(hit, jj, t)
        best = np.minimum(best, hit)
    return np.where(best <= max_range, best, np.inf)


def _orbit_path(shapes, standoff, step):
    poly = unary_union([Polygon(s.boundary) for s in shapes]).buffer(standoff, 64)
    ring = np.asarray(poly.exterior.coords)
    if Polygon(ring).exterior.is_ccw is False:
        ring = ring[::-1]
    seg = np.hypot(*np.diff(ring, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    return ring, s


def _gauss_markov(n, dt, sigma, tau, rng):
    a = np.exp(-dt / tau)
    e = np.empty((n, 2))
    e[0] = rng.normal(0, sigma, 2)
    w = rng.normal(0, sigma * np.sqrt(1 - a * a), (n, 2))
    for i in range(1, n):
        e[i] = a * e[i - 1] + w[i]
    return e


def orbit_scans(shapes, *, orbit=None, standoff=45.0, speed=18.0, rate_hz=10.0, laps=1.1,
                sectors=72, increment_deg=5.0, max_range=120.0, range_sigma=0.1,
                pos_sigma=0.5, pos_tau=20.0, seed=0):
    """Scans (list of :class:`Scan`) of a vehicle orbiting ``orbit`` shapes (default: all)
    while all ``shapes`` occlude each other."""
    shapes = tuple(shapes)
    orbit = None if orbit is None else tuple(orbit)
    params = (standoff, speed, rate_hz, laps, sectors, increment_deg, max_range, range_sigma,
              pos_sigma, pos_tau, seed)
    key = (tuple(hash(s.boundary.tobytes()) for s in shapes),
           None if orbit is None else tuple(hash(s.boundary.tobytes()) for s in orbit), params)
    if key not in _CACHE:
        _CACHE[key] = _orbit_scans(shapes, orbit, *params)
    return list(_CACHE[key])


#: scans are deterministic given their arguments; several tests reuse them
_CACHE: dict = {}


def _orbit_scans(shapes, orbit, standoff, speed, rate_hz, laps, sectors, increment_deg,
                 max_range, range_sigma, pos_sigma, pos_tau, seed):
    rng = np.random.default_rng(seed)
    ring, s = _orbit_path(orbit or shapes, standoff, speed / rate_hz)
    dt = 1.0 / rate_hz
    n = int(laps * s[-1] / (speed * dt))
    si = np.mod(np.arange(n) * speed * dt, s[-1])
    xy = np.stack([np.interp(si, s, ring[:, 0]), np.interp(si, s, ring[:, 1])], 1)
    ahead = np.stack([np.interp(np.mod(si + 1.0, s[-1]), s, ring[:, 0]),
                      np.interp(np.mod(si + 1.0, s[-1]), s, ring[:, 1])], 1)
    heading = np.arctan2(*(ahead - xy).T[::-1])
    err = _gauss_markov(n, dt, pos_sigma, pos_tau, rng)
    bearings = -np.deg2rad(increment_deg) * np.arange(sectors)   # FRD clockwise -> CCW
    out = []
    for i in range(n):
        ang = heading[i] + bearings
        r = fan_raycast(shapes, xy[i], heading[i], np.deg2rad(increment_deg), sectors, max_range)
        ok = np.isfinite(r)
        rm = r[ok] + rng.normal(0, range_sigma, ok.sum())
        est = xy[i] + err[i]
        pts = est + rm[:, None] * np.stack([np.cos(ang[ok]), np.sin(ang[ok])], 1)
        out.append(Scan(i * dt, est, pts, np.full(ok.sum(), float(np.hypot(pos_sigma, range_sigma)))))
    return tuple(out)


def boundary_errors(shape, curve_distance, n=4000):
    """Errors of an estimated curve against a true shape, m.

    ``curve_distance(points)`` gives the distance from points to the estimate;
    the true boundary is resampled uniformly in arc length (n points), so the
    mean is a mean along the true boundary's length. Returns (mean, hausdorff,
    per-point errors) where hausdorff also includes the estimate's distance
    to the truth (pass ``est_points`` through :func:`hausdorff` for that).
    """
    b = shape.boundary
    closed = np.vstack([b, b[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    si = np.linspace(0, s[-1], n, endpoint=False)
    pts = np.stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])], 1)
    e = curve_distance(pts)
    return float(e.mean()), float(e.max()), e


def splinegon_errors(shape, sg):
    """(mean, hausdorff) m of a splinegon against a true shape: mean along the
    true boundary; Hausdorff over both directions (arcs exact one way, a 0.1 m
    polyline of the splinegon the other)."""
    m, h, _ = boundary_errors(shape, sg.distance)
    return m, max(h, float(shape.distance(sg.polyline(0.1)).max()))


def polygon_errors(shape, vertices):
    """(mean, hausdorff) m of the polygon on ``vertices`` against a true shape."""
    import shapely

    ring = shapely.LinearRing(vertices)
    m, h, _ = boundary_errors(shape, lambda p: shapely.distance(ring, shapely.points(p)))
    dense = np.asarray(ring.segmentize(0.1).coords)
    return m, max(h, float(shape.distance(dense).max()))


def all_points(scans):
    """(K, 2) every return of a list of scans."""
    return np.vstack([s.points for s in scans])


#: half-width (m along the true boundary) over which data_floor averages the
#: position error of the returns: about one 2.5 degree bin of the map
FLOOR_HALF_WIDTH_M = 2.0


def data_floor(shape, seed=0, n=2000, **kw):
    """(mean, per-point) m: the error a perfect denoiser of ``orbit_scans([shape],
    seed=seed, **kw)`` would keep. At each of n points of the true boundary, the
    position error of the returns that hit within FLOOR_HALF_WIDTH_M of it,
    averaged and projected on the normal: what is left in the data's mean
    curve once the laser noise is gone. No fit of those returns can be closer
    to the truth on average without knowing the navigation error."""
    from scipy.spatial import cKDTree

    err = position_errors(shape, seed, **kw)
    clean = orbit_scans([shape], seed=seed, **{**kw, "pos_sigma": 0.0})
    hits = np.vstack([s.points for s in clean])
    e = np.repeat(err, [len(s.points) for s in clean], axis=0)
    b = shape.boundary
    closed = np.vstack([b, b[:1]])
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    si = np.linspace(0, s[-1], n, endpoint=False)
    pts = np.stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])], 1)
    tan = np.roll(pts, -1, 0) - np.roll(pts, 1, 0)
    nor = np.stack([tan[:, 1], -tan[:, 0]], 1) / np.hypot(*tan.T)[:, None]
    _, j = cKDTree(pts).query(hits)
    w = max(1, int(round(FLOOR_HALF_WIDTH_M / (s[-1] / n))))
    box = np.ones(2 * w + 1)

    def window(a):
        return np.convolve(np.r_[a[-w:], a, a[:w]], box, "valid")

    cnt = window(np.bincount(j, minlength=n).astype(float))
    ex = window(np.bincount(j, e[:, 0], n))
    ey = window(np.bincount(j, e[:, 1], n))
    ok = cnt > 0
    en = np.abs(ex * nor[:, 0] + ey * nor[:, 1])[ok] / cnt[ok]
    return float(en.mean()), en
