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


# -- concave shapes and flight patterns (tests/test_concave_map.py) ----------

CONCAVE_KINDS = ("kidney", "peanut", "dented", "lobed")


def _polar_shape(center, radius_fn, rotation):
    from sitl_stub.shapes import make_polygon

    t = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    r = radius_fn(t)
    c = np.asarray(center, float)
    return make_polygon(c + np.stack([r * np.cos(t + rotation), r * np.sin(t + rotation)], 1))


def make_kidney(center, size: float, bend: float = 3.0, rotation: float = 0.0):
    """A kidney: an ellipse bent round an arc (``bend`` rad of arc along its
    long axis), ``size`` m across. Its hollow is not star-shaped about the
    centroid for bends over about a radian: rays from the centre leave
    through the hollow and meet the horns."""
    from sitl_stub.shapes import make_polygon

    t = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    a, b = 1.0, 0.42
    x, y = a * np.cos(t), b * np.sin(t)
    rb = a / (0.5 * bend)                 # bend radius: the long axis spans ``bend`` rad
    phi = x / rb
    px, py = (rb - y) * np.sin(phi), rb - (rb - y) * np.cos(phi)
    p = np.stack([px, py], 1)
    p -= p.mean(axis=0)
    p *= size / float(np.ptp(p, axis=0).max())
    c, s = np.cos(rotation), np.sin(rotation)
    return make_polygon(np.asarray(center, float) + p @ np.array([[c, s], [-s, c]]))


def make_dented(center, size: float, dent: float = 0.45, width: float = 0.3, rotation: float = 0.0):
    """A round blob ``size`` m across with one deep, narrow dent."""
    def r(t):
        u = np.angle(np.exp(1j * (t - np.pi / 2)))
        return 0.5 * size * (1.0 - dent * np.exp(-((u / width) ** 2)))

    return _polar_shape(center, r, rotation)


def make_lobed(center, size: float, lobes: int = 3, depth: float = 0.3, rotation: float = 0.0):
    """A blob ``size`` m across with ``lobes`` rounded lobes and valleys between."""
    def r(t):
        return 0.5 * size * (1.0 + depth * np.cos(lobes * t)) / (1.0 + depth)

    return _polar_shape(center, r, rotation)


def concave_shape(kind: str, size: float, center=(0.0, 0.0), rotation: float = 0.0):
    """One of CONCAVE_KINDS, about ``size`` m across."""
    from sitl_stub.shapes import make_peanut

    if kind == "kidney":
        return make_kidney(center, size, rotation=rotation)
    if kind == "peanut":
        # two lobes of radius R, 1.5 R apart: size = 3.5 R; a deep neck
        r = size / 3.5
        return make_peanut(center, r, 1.5 * r, rotation=rotation, fillet=0.3 * r)
    if kind == "dented":
        return make_dented(center, size, rotation=rotation)
    if kind == "lobed":
        return make_lobed(center, size, rotation=rotation)
    raise ValueError(f"unknown concave shape {kind!r}")


def circle_path(shape, standoff: float, n: int = 720):
    """(n, 2) closed path: a circle about the shape's centre, ``standoff`` m
    outside its farthest point (the loiter circle about the centre)."""
    b = shape.boundary
    c = b.mean(axis=0)
    r = float(np.hypot(*(b - c).T).max()) + standoff
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return c + r * np.stack([np.cos(t), np.sin(t)], 1)


def contour_path(shape, standoff: float):
    """(n, 2) closed path: the shape's offset curve at ``standoff`` m."""
    ring, _ = _orbit_path([shape], standoff, 1.0)
    return ring[:-1]


def passes_path(shape, offset: float, sides: int = 3, length_factor: float = 3.0, rotation: float = 0.3):
    """(n, 2) open path: ``sides`` straight passes beside the shape, from
    evenly spread directions, each ``offset`` m outside its farthest point
    from the centre, joined end to start."""
    b = shape.boundary
    c = b.mean(axis=0)
    r = float(np.hypot(*(b - c).T).max())
    half = length_factor * r
    legs = []
    for k in range(sides):
        a = rotation + 2 * np.pi * k / sides
        nrm = np.array([np.cos(a), np.sin(a)])
        tan = np.array([-nrm[1], nrm[0]])
        base = c + (r + offset) * nrm
        legs.append(np.stack([base - half * tan, base + half * tan]))
    return np.vstack(legs)


def path_scans(shapes, path, *, closed: bool = True, laps: float = 1.1, speed=18.0, rate_hz=10.0,
               sectors=72, increment_deg=5.0, max_range=120.0, range_sigma=0.1,
               pos_sigma=0.5, pos_tau=20.0, seed=0):
    """Scans (list of :class:`Scan`) of a vehicle flying the polyline ``path``
    (closed: ``laps`` times round; open: once, end to end) past ``shapes``."""
    shapes = tuple(shapes)
    p = np.asarray(path, float)
    key = ("path", tuple(hash(s.boundary.tobytes()) for s in shapes), hash(p.tobytes()), closed, laps,
           speed, rate_hz, sectors, increment_deg, max_range, range_sigma, pos_sigma, pos_tau, seed)
    if key in _CACHE:
        return list(_CACHE[key])
    ring = np.vstack([p, p[:1]]) if closed else p
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(ring, axis=0).T))])
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    total = laps * s[-1] if closed else s[-1]
    n = int(total / (speed * dt))
    si = np.arange(n) * speed * dt
    si = np.mod(si, s[-1]) if closed else np.minimum(si, s[-1])
    at = lambda q: np.stack([np.interp(q, s, ring[:, 0]), np.interp(q, s, ring[:, 1])], 1)  # noqa: E731
    xy = at(si)
    ahead = at(np.mod(si + 1.0, s[-1]) if closed else np.minimum(si + 1.0, s[-1]))
    d = ahead - xy
    back = at(np.maximum(si - 1.0, 0.0))
    d = np.where(np.hypot(*d.T)[:, None] > 1e-9, d, xy - back)
    heading = np.arctan2(d[:, 1], d[:, 0])
    err = _gauss_markov(n, dt, pos_sigma, pos_tau, rng)
    bearings = -np.deg2rad(increment_deg) * np.arange(sectors)
    out = []
    for i in range(n):
        ang = heading[i] + bearings
        r = fan_raycast(shapes, xy[i], heading[i], np.deg2rad(increment_deg), sectors, max_range)
        ok = np.isfinite(r)
        rm = r[ok] + rng.normal(0, range_sigma, ok.sum())
        est = xy[i] + err[i]
        pts = est + rm[:, None] * np.stack([np.cos(ang[ok]), np.sin(ang[ok])], 1)
        out.append(Scan(i * dt, est, pts, np.full(ok.sum(), float(np.hypot(pos_sigma, range_sigma)))))
    _CACHE[key] = tuple(out)
    return out


def map_figures(shapes, obstacles):
    """Per true shape, what the map made of it: dict with ``tracks`` (the
    obstacles whose ring lies mostly within 10 m of it), and for the best of
    them ``closed``, ``mean`` / ``hausdorff`` m (along the true boundary; both
    ways), ``coverage`` (fraction of the true boundary's length within bound_m
    of the ring), ``bound``; plus the list of obstacles near no shape
    (``spurious``)."""
    import shapely

    out, used = [], set()
    for sh in shapes:
        mine = []
        for ob in obstacles:
            ring = ob.ring(0.5)
            if np.mean(sh.distance(ring) <= 10.0) >= 0.5:
                mine.append(ob)
                used.add(ob.id)
        row = {"tracks": len(mine), "closed": False, "mean": np.inf, "hausdorff": np.inf,
               "coverage": 0.0, "bound": np.inf}
        if mine:
            ob = max(mine, key=lambda o: o.n_measurements)
            lr = shapely.LinearRing(ob.ring(0.5))
            m, h, err = boundary_errors(sh, lambda p: shapely.distance(lr, shapely.points(p)))
            h = max(h, float(sh.distance(ob.ring(0.5)).max()))
            row.update(closed=ob.closed, mean=m, hausdorff=h, coverage=float(np.mean(err <= ob.bound_m)),
                       bound=ob.bound_m, id=ob.id)
        out.append(row)
    spurious = [ob for ob in obstacles if ob.id not in used]
    return out, spurious
