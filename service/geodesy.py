"""ENU <-> WGS84 about a map origin, on pymap3d: the service's one geodesy.

``origin`` is (lat deg, lon deg, alt m); ENU is east, north (and up) metres
about it on the WGS84 ellipsoid's tangent plane. Points are (N, 2) arrays
unless named otherwise. The mapping core (mapping/mapio.py, for GeoJSON) and
the stub (its own truth) keep their own pymap3d calls: neither may import the
service.

Pure: numpy and pymap3d.
"""

from __future__ import annotations

import numpy as np
import pymap3d

__all__ = ["enu_to_latlon", "latlon_to_enu", "geodetic_to_enu", "enu_between", "offset_latlon"]


def enu_to_latlon(xy, origin) -> np.ndarray:
    """(N, 2) ENU m about ``origin`` (on its altitude) -> (N, 2) lat, lon degrees."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    lat, lon, _ = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)), *map(float, origin))
    return np.column_stack([np.asarray(lat, float), np.asarray(lon, float)])


def latlon_to_enu(ll, origin) -> np.ndarray:
    """(N, 2) lat, lon degrees (at ``origin``'s altitude) -> (N, 2) ENU m about ``origin``."""
    ll = np.asarray(ll, float).reshape(-1, 2)
    lat0, lon0, alt0 = map(float, origin)
    e, n, _ = pymap3d.geodetic2enu(ll[:, 0], ll[:, 1], np.full(len(ll), alt0), lat0, lon0, alt0)
    return np.column_stack([np.asarray(e, float), np.asarray(n, float)])


def geodetic_to_enu(lat, lon, alt, origin) -> tuple:
    """One point (lat deg, lon deg, alt m) -> (east, north, up) m about ``origin``."""
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *map(float, origin))
    return float(e), float(n), float(u)


def enu_between(xy, from_origin, to_origin) -> np.ndarray:
    """(N, 2) ENU m about ``from_origin`` -> the same places in ENU m about ``to_origin``."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    lat, lon, h = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)), *map(float, from_origin))
    e, n, _ = pymap3d.geodetic2enu(lat, lon, h, *map(float, to_origin))
    return np.column_stack([np.asarray(e, float), np.asarray(n, float)])


def offset_latlon(lat: float, lon: float, east: float, north: float) -> tuple[float, float]:
    """The point ``east``, ``north`` m from (lat, lon) degrees, as (lat, lon) degrees."""
    (la, lo), = enu_to_latlon([[east, north]], (lat, lon, 0.0))
    return float(la), float(lo)
