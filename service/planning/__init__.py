"""Guidance (paper section II): Dubins paths, routes, missions, avoidance.

Pure code: numpy, shapely and pymap3d in, dataclasses out; no sockets,
clocks or globals. All geometry ENU metres about the map origin, headings
radians CCW from east.
"""

from .dubins import DubinsPath, path_lengths, shortest_path

__all__ = ["DubinsPath", "path_lengths", "shortest_path"]
