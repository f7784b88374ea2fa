"""Guidance (paper section II): Dubins paths, routes, missions, avoidance, circumnavigation.

Pure code: numpy, shapely and pymap3d in, dataclasses out; no sockets,
clocks or globals. All geometry ENU metres about the map origin, headings
radians CCW from east; MAVLink units appear only in mission.py and
qgc_plan.py.
"""

from .avoid import NoSafePath, check_route, plan_safe_path, prepare_obstacles, route_clearance
from .circumnav import Orbit, orbit
from .dubins import DubinsPath, path_lengths, path_words, shortest_path
from .dubins_radii import CLCPath, clc_path, shortest_clc
from .mission import (MissionItemInt, SampledMission, items_as_dicts, mission_items,
                      polyline_deviation, sample_route)
from .qgc_plan import Plan, parse_plan, plan_document, plan_json, read_plan, write_plan
from .route import Route, plan_route, route_from_segments
from .segments import Segment

__all__ = [
    "CLCPath", "DubinsPath", "MissionItemInt", "NoSafePath", "Orbit", "Plan", "Route",
    "SampledMission", "Segment", "check_route", "clc_path", "items_as_dicts", "mission_items",
    "orbit", "parse_plan", "path_lengths", "path_words", "plan_document", "plan_route",
    "plan_safe_path", "polyline_deviation", "prepare_obstacles", "read_plan", "route_clearance",
    "route_from_segments", "sample_route", "shortest_clc", "shortest_path", "plan_json", "write_plan",
]
