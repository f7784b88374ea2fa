"""True obstacle shapes and exact ray casting against them (ENU metres).

The stub alone knows these shapes; the service never imports this module.
Tests may use it to generate synthetic truth (the mapper is checked against it).

Every shape is kept twice: analytically where that is cheap (circle, ellipse:
ray casting solves a quadratic, exact to rounding) and as a dense closed
counter-clockwise ring (``boundary``) for the rest, whose chords deviate from
the true curve by far less than a laser's noise (sagitta below ~1 mm for the
sizes a world holds).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Shape",
    "make_circle",
    "make_ellipse",
    "make_superellipse",
    "make_polygon",
    "make_bean",
    "make_peanut",
    "raycast",
]

#: samples on a dense ring; sagitta of a chord of a 100 m circle is ~5e-3 m at 4096
DENSE_SAMPLES = 4096
#: rays shorter than this hit the sensor itself: ignore (m)
MIN_HIT = 1e-6


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _ccw(ring: np.ndarray) -> np.ndarray:
    x, y = ring[:, 0], ring[:, 1]
    area2 = np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)
    return ring if area2 > 0 else ring[::-1].copy()


@dataclass(frozen=True)
class Shape:
    """One true obstacle: a closed curve in ENU metres.

    ``kind`` is "circle" or "ellipse" for the analytic ones (then ``center``,
    ``semi_axes`` and ``rotation`` (rad, CCW from east) describe it exactly),
    otherwise the dense ring ``boundary`` (N, 2), CCW, first point not
    repeated, is the shape.
    """

    kind: str
    boundary: np.ndarray
    center: np.ndarray
    semi_axes: tuple[float, float] = (0.0, 0.0)
    rotation: float = 0.0
    #: radius of a circle about ``center`` that contains the whole shape (m)
    extent: float = field(default=0.0)

    # -- geometry -------------------------------------------------------
    def polygon(self):
        """The shape as a shapely Polygon (dense ring)."""
        from shapely.geometry import Polygon

        return Polygon(self.boundary)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: ENU points (K, 2) strictly inside the shape."""
        import shapely

        pts = np.atleast_2d(np.asarray(points, float))
        return shapely.contains_xy(self.polygon(), pts[:, 0], pts[:, 1])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(K,) unsigned distance (m) from ENU points to the true boundary."""
        import shapely

        pts = np.atleast_2d(np.asarray(points, float))
        ring = self.polygon().exterior
        return shapely.distance(ring, shapely.points(pts))

    def raycast(self, origin, angles, max_range: float) -> np.ndarray:
        """Distances (m) along rays from ``origin`` at ENU ``angles`` (rad).

        Returns (M,) with ``inf`` where the ray meets nothing within
        ``max_range``. A ray that starts inside the shape reports its exit
        point (it cannot happen to a vehicle that has not crashed).
        """
        o = np.asarray(origin, float)
        ang = np.atleast_1d(np.asarray(angles, float))
        out = np.full(ang.shape, np.inf)
        if np.hypot(*(o - self.center)) - self.extent > max_range:
            return out
        d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        if self.kind in ("circle", "ellipse"):
            r = _rot(-self.rotation)
            a, b = self.semi_axes
            p = (o - self.center) @ r.T
            q = d @ r.T
            # ray p + t q on (x/a)^2 + (y/b)^2 = 1
            A = (q[:, 0] / a) ** 2 + (q[:, 1] / b) ** 2
            B = 2 * (p[0] * q[:, 0] / a**2 + p[1] * q[:, 1] / b**2)
            C = (p[0] / a) ** 2 + (p[1] / b) ** 2 - 1.0
            disc = B * B - 4 * A * C
            ok = disc >= 0
            sq = np.sqrt(np.where(ok, disc, 0.0))
            t1 = (-B - sq) / (2 * A)
            t2 = (-B + sq) / (2 * A)
            t = np.where(t1 > MIN_HIT, t1, np.where(t2 > MIN_HIT, t2, np.inf))
            t = np.where(ok, t, np.inf)
        else:
            t = _raycast_ring(self.boundary, o, d)
        out = np.where(t <= max_range, t, np.inf)
        return out


def _raycast_ring(ring: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Nearest positive hit of rays o + t d (M, 2) on the ring's edges."""
    a = ring
    b = np.roll(ring, -1, axis=0)
    e = b - a  # (E, 2)
    w = a - o  # (E, 2)
    # solve o + t d = a + s e  ->  t d - s e = w
    den = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])  # (M, E)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * (-e[None, :, 1]) - w[None, :, 1] * (-e[None, :, 0])) / den
        s = (d[:, None, 0] * w[None, :, 1] - d[:, None, 1] * w[None, :, 0]) / den
    hit = (np.abs(den) > 1e-15) & (s >= 0) & (s < 1) & (t > MIN_HIT)
    t = np.where(hit, t, np.inf)
    return t.min(axis=1)


def _dense(fn, n: int = DENSE_SAMPLES) -> np.ndarray:
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return fn(th)


def _finish(kind, ring, center, semi_axes=(0.0, 0.0), rotation=0.0) -> Shape:
    ring = _ccw(np.asarray(ring, float))
    center = np.asarray(center, float)
    extent = float(np.max(np.hypot(*(ring - center).T)))
    return Shape(kind, ring, center, tuple(map(float, semi_axes)), float(rotation), extent)


def make_circle(center, radius: float) -> Shape:
    """Circle of ``radius`` m about ENU ``center``."""
    if not radius > 0:
        raise ValueError(f"circle radius must be > 0, got {radius!r}")
    c = np.asarray(center, float)
    ring = _dense(lambda t: c + radius * np.stack([np.cos(t), np.sin(t)], 1))
    return _finish("circle", ring, c, (radius, radius), 0.0)


def make_ellipse(center, semi_axes, rotation: float = 0.0) -> Shape:
    """Ellipse with ``semi_axes`` (a along the rotated x axis, b) m, ``rotation`` rad CCW."""
    a, b = map(float, semi_axes)
    if not (a > 0 and b > 0):
        raise ValueError(f"ellipse semi_axes must be > 0, got {semi_axes!r}")
    c = np.asarray(center, float)
    r = _rot(rotation)
    ring = _dense(lambda t: c + np.stack([a * np.cos(t), b * np.sin(t)], 1) @ r.T)
    return _finish("ellipse", ring, c, (a, b), rotation)


def make_superellipse(center, semi_axes, exponent: float, rotation: float = 0.0) -> Shape:
    """|x/a|^n + |y/b|^n = 1, rotated by ``rotation`` rad CCW about ``center``."""
    a, b = map(float, semi_axes)
    n = float(exponent)
    if not (a > 0 and b > 0):
        raise ValueError(f"superellipse semi_axes must be > 0, got {semi_axes!r}")
    if not n > 0:
        raise ValueError(f"superellipse exponent must be > 0, got {exponent!r}")
    c = np.asarray(center, float)
    r = _rot(rotation)

    def ring(t):
        ct, st = np.cos(t), np.sin(t)
        x = a * np.sign(ct) * np.abs(ct) ** (2.0 / n)
        y = b * np.sign(st) * np.abs(st) ** (2.0 / n)
        return c + np.stack([x, y], 1) @ r.T

    return _finish("superellipse", _dense(ring), c, (a, b), rotation)


def make_bean(center, radius: float, dent: float = 0.35, width: float = 0.6,
              rotation: float = 0.0) -> Shape:
    """A bean: a circle of ``radius`` m with a smooth concave dent.

    Polar r(th) = R (1 - dent exp(-(wrap(th - rotation - pi/2) / width)^2)):
    the dent faces ``rotation + pi/2``. With dent 0.35 the boundary is concave
    over roughly a radian.
    """
    if not radius > 0:
        raise ValueError(f"bean radius must be > 0, got {radius!r}")
    c = np.asarray(center, float)

    def ring(t):
        u = np.angle(np.exp(1j * (t - rotation - np.pi / 2)))
        r = radius * (1.0 - dent * np.exp(-((u / width) ** 2)))
        return c + np.stack([r * np.cos(t), r * np.sin(t)], 1)

    return _finish("bean", _dense(ring), c)


def make_peanut(center, radius: float, separation: float, rotation: float = 0.0,
                fillet: float | None = None) -> Shape:
    """Two merged circles of ``radius`` m, centres ``separation`` m apart.

    The creases where the circles meet are rounded by a fillet (default
    radius/2), so the waist is a smooth concavity.
    """
    from shapely.geometry import Point
    from shapely.ops import unary_union

    if not radius > 0:
        raise ValueError(f"peanut radius must be > 0, got {radius!r}")
    if not 0 < separation < 2 * radius:
        raise ValueError("peanut separation must be in (0, 2 radius) so the circles merge")
    fil = radius / 2 if fillet is None else float(fillet)
    c = np.asarray(center, float)
    u = np.array([np.cos(rotation), np.sin(rotation)]) * separation / 2
    res = 256
    poly = unary_union([Point(*(c + u)).buffer(radius, res), Point(*(c - u)).buffer(radius, res)])
    poly = poly.buffer(fil, res).buffer(-fil, res)
    ring = np.asarray(poly.exterior.coords)[:-1]
    # resample uniformly in arc length so every part of the boundary is dense
    seg = np.hypot(*np.diff(np.vstack([ring, ring[:1]]), axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    si = np.linspace(0, s[-1], DENSE_SAMPLES, endpoint=False)
    closed = np.vstack([ring, ring[:1]])
    ring = np.stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])], 1)
    return _finish("peanut", ring, c)


def make_polygon(points) -> Shape:
    """Any closed curve given as (N, 2) ENU points, either orientation, N >= 3."""
    from shapely.geometry import Polygon

    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise ValueError("polygon points must be an (N, 2) array with N >= 3")
    if not np.all(np.isfinite(pts)):
        raise ValueError("polygon points contain NaN or inf")
    if np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    poly = Polygon(pts)
    if not poly.is_valid:
        raise ValueError("polygon is self-intersecting (not a simple closed curve)")
    if poly.area <= 0:
        raise ValueError("polygon has zero area")
    return _finish("polygon", pts, np.asarray(poly.centroid.coords[0]))


def raycast(shapes, origin, angles, max_range: float) -> np.ndarray:
    """Nearest hit (m) over all ``shapes`` along rays from ENU ``origin``.

    ``angles``: (M,) ENU radians (CCW from east). Occlusion between obstacles
    follows from taking the nearest hit. ``inf`` where nothing is within
    ``max_range``.
    """
    ang = np.atleast_1d(np.asarray(angles, float))
    best = np.full(ang.shape, np.inf)
    for sh in shapes:
        best = np.minimum(best, sh.raycast(origin, ang, max_range))
    return best
