"""Where the laser has looked and seen nothing: the free space swept so far.

A 2D laser at constant altitude that returns nothing along a ray (or a
return at r) proves the plane empty along that ray up to its range (or up
to r). An obstacle first seen on one face may still hide anything behind
it, but not in the space the laser has already swept. Guidance's stand-in
for an open boundary's unseen side (service.guidance.unseen) is clipped by
this region, so that a newly found obstacle does not fill the air the
vehicle has just looked through (seed 5 of the world suite: every escape
scored within 7.4 m of a disc drawn over such air, and the one flown came
to 15 m of the obstacle).

Each scan gives a star polygon about the sensor: one vertex per ray at its
free range, taken as the least of the ray and its two neighbours so that the
chord between two vertices is inside both wedges; a ray with no reading
gives no free space. Stars are merged into the swept region a batch at a
time (shapely's unary_union) and simplified. ENU metres. Pure.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon

__all__ = ["FreeSpace", "star_polygon"]

#: stars merged into the region per union (fewer unions, same region)
BATCH = 10
#: the region is simplified by this (m) after each union: it is eroded by
#: more than this before use
SIMPLIFY_M = 0.5
#: rays nearer than this (m) give no wedge
MIN_FREE_M = 1.0


def star_polygon(sensor_xy, bearings, free_ranges) -> Polygon | None:
    """The polygon (ENU m) a scan proves free: ``bearings`` (M,) rad ENU in
    order round the sensor, ``free_ranges`` (M,) m (0 where the ray says
    nothing). None when the scan proves nothing."""
    b = np.asarray(bearings, float).reshape(-1)
    r = np.asarray(free_ranges, float).reshape(-1)
    if len(b) < 3:
        return None
    order = np.argsort(np.mod(b, 2 * math.pi))
    b, r = b[order], r[order]
    r = np.where(np.isfinite(r) & (r > MIN_FREE_M), r, 0.0)
    # a full circle of rays wraps round; a sector does not
    span = float(np.mod(b[-1] - b[0], 2 * math.pi))
    step = span / max(len(b) - 1, 1)
    wraps = span + 1.5 * step >= 2 * math.pi
    if wraps:
        lo = np.minimum(np.minimum(r, np.roll(r, 1)), np.roll(r, -1))
    else:
        pad = np.concatenate([[0.0], r, [0.0]])
        lo = np.minimum(np.minimum(pad[1:-1], pad[:-2]), pad[2:])
    if not np.any(lo > 0):
        return None
    sx, sy = float(sensor_xy[0]), float(sensor_xy[1])
    pts = np.column_stack([sx + lo * np.cos(b), sy + lo * np.sin(b)])
    if not wraps:
        pts = np.vstack([[sx, sy], pts])
    poly = shapely.make_valid(Polygon(pts))
    if poly.is_empty or poly.area <= 0.0:
        return None
    if poly.geom_type != "Polygon":
        parts = [g for g in getattr(poly, "geoms", []) if g.geom_type == "Polygon"]
        poly = shapely.unary_union(parts) if parts else None
    return poly


class FreeSpace:
    """The swept free region (a shapely geometry, ENU m). :meth:`add_scan`
    takes one scan; :attr:`region` merges what is waiting and returns it
    (None before any scan); :attr:`version` changes when it grows."""

    def __init__(self, batch: int = BATCH) -> None:
        self.batch = int(batch)
        self._region = None
        self._pending: list = []
        self.version = 0
        self.scans = 0

    def add_scan(self, sensor_xy, bearings, ranges, max_range: float) -> None:
        """One scan from ``sensor_xy`` (ENU m): ``bearings`` (M,) rad ENU,
        ``ranges`` (M,) m (inf nothing within ``max_range``, nan no reading)."""
        r = np.asarray(ranges, float)
        free = np.where(np.isinf(r), float(max_range), np.where(np.isnan(r), 0.0, r))
        star = star_polygon(sensor_xy, bearings, free)
        if star is None:
            return
        self.scans += 1
        self._pending.append(star)
        if len(self._pending) >= self.batch:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        parts = self._pending if self._region is None else [self._region, *self._pending]
        self._pending = []
        self._region = shapely.unary_union(parts).simplify(SIMPLIFY_M, preserve_topology=True)
        self.version += 1

    @property
    def region(self):
        self._merge()
        return self._region
