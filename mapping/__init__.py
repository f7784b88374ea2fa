"""Mapping curved obstacles with 2D splinegons (paper section IV). Pure: numpy in, numpy out.

Frame everywhere: ENU metres about the map origin, angles radians CCW from east.
"""

from mapping.splinegon import Biarc, Splinegon
from mapping.vertices import fit_splinegon, select_vertices
from mapping.obstacle_map import MapConfig, MapEvent, Obstacle, ObstacleMap
from mapping.mapio import (atomic_write_text, map_document, read_map_json, write_map_geojson,
                           write_map_json)

__all__ = [
    "Splinegon", "Biarc", "fit_splinegon", "select_vertices",
    "ObstacleMap", "MapConfig", "Obstacle", "MapEvent",
    "map_document", "write_map_json", "write_map_geojson", "read_map_json", "atomic_write_text",
]
