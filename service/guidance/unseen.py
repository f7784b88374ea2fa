"""What an open boundary may hide: a conservative stand-in for the unseen side.

An open track's ring is the part the laser has touched, closed by a chord
across the gap. Planning round that chord would fly over the unseen side of
the obstacle. Guidance plans instead round the seen ring together with a
disc that the unseen side plausibly fits inside: the circle through the seen
arc (a least-squares fit) when it bends away from the viewer, else a disc of
``cap`` m beyond the arc. ENU metres. Pure (numpy, shapely).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["extrapolated_ring"]

#: the fitted circle's radius is grown by this for corners not yet seen
CORNER_GROWTH = 1.3
#: the disc is drawn with this many points
DISC_POINTS = 96


def _fit_circle(pts: np.ndarray):
    """Algebraic (Kasa) circle fit: centre (2,), radius; None when degenerate."""
    x, y = pts[:, 0], pts[:, 1]
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    b = x * x + y * y
    try:
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy, c = sol
    r2 = c + cx * cx + cy * cy
    if not (np.isfinite(r2) and r2 > 0):
        return None
    return np.array([cx, cy]), float(math.sqrt(r2))


def extrapolated_ring(ring, viewer, cap: float) -> np.ndarray:
    """(K, 2) ring enclosing ``ring`` (the seen part, ENU m) and where its
    unseen side may lie; ``viewer`` (x, y) a point the ring was seen from
    (outside the obstacle); ``cap`` m the largest radius assumed for the
    unseen side."""
    import shapely
    from shapely.geometry import Point, Polygon

    pts = np.asarray(ring, float).reshape(-1, 2)
    if len(pts) < 3:
        return pts
    mid = pts.mean(axis=0)
    view = np.asarray(viewer, float)
    fit = _fit_circle(pts)
    ext = float(np.ptp(pts, axis=0).max())
    r_cap = max(float(cap), 0.5 * ext)
    away = mid - view
    n_away = float(np.hypot(*away))
    u = away / n_away if n_away > 1e-9 else np.array([1.0, 0.0])
    if fit is not None and fit[1] <= r_cap and float((fit[0] - mid) @ u) > 0:
        # the arc bends away from the viewer: a convex side seen; the circle
        # through it, grown for corners it does not show (a square's reach
        # 1.41x its inscribed circle, a superellipse's 1.19x)
        c, r = fit[0], min(r_cap, CORNER_GROWTH * fit[1])
    else:
        # flat, or hollow towards the viewer: a disc of the cap beyond the arc
        r = r_cap
        c = mid + u * r
    disc = Point(*c).buffer(r, quad_segs=DISC_POINTS // 4)
    seen = Polygon(pts)
    if not seen.is_valid:
        seen = shapely.make_valid(seen)
    hull = shapely.unary_union([seen.buffer(0), disc]).convex_hull
    return np.asarray(hull.exterior.coords)[:-1]
