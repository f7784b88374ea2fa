"""QGroundControl ``.plan`` files: write the uploaded mission, read the operator's route.

Format (QGroundControl developer guide, "Plan File Format"): JSON with
``fileType`` "Plan", ``version`` 1, ``groundStation``, a ``mission``
(version 2, firmwareType = MAV_AUTOPILOT, vehicleType = MAV_TYPE,
cruiseSpeed, hoverSpeed, plannedHomePosition [lat, lon, alt AMSL], items),
a ``geoFence`` (version 2, circles, polygons with ``inclusion`` false for
keep-out zones, each polygon [[lat, lon], ...], version 1) and
``rallyPoints`` (version 2, points). A SimpleItem holds one MAVLink
MISSION_ITEM: autoContinue, command, doJumpId, frame, params[7] =
(param1..4, lat, lon, alt), with QGC's AMSLAltAboveTerrain, Altitude and
AltitudeMode beside them.

QGC writes the float frames (3 = GLOBAL_RELATIVE_ALT, 0 = GLOBAL, 10 =
GLOBAL_TERRAIN_ALT) and degrees; MISSION_ITEM_INT uses the _INT frames (6,
5, 11) and 1e-7 degree integers. The mapping is exact both ways. Home
(ArduPilot's item 0) is not a plan item: it is ``plannedHomePosition``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from service.conventions import deg_to_e7, e7_to_deg
from service.geodesy import enu_to_latlon, latlon_to_enu

from .mission import (MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT,
                      MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MissionItemInt, check_origin)

__all__ = ["Plan", "plan_json", "write_plan", "read_plan", "plan_document", "parse_plan",
           "MAV_AUTOPILOT_ARDUPILOTMEGA", "MAV_AUTOPILOT_PX4", "MAV_TYPE_FIXED_WING"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_FIXED_WING = 1
#: MISSION_ITEM_INT frame -> QGC (MISSION_ITEM) frame, and back
_INT_TO_QGC = {MAV_FRAME_GLOBAL_INT: 0, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: 3, 11: 10, 2: 2, 1: 1}
_QGC_TO_INT = {0: MAV_FRAME_GLOBAL_INT, 3: MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 10: 11, 2: 2, 1: 1,
               5: MAV_FRAME_GLOBAL_INT, 6: MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 11: 11}
#: QGC AltitudeMode per QGC frame: 1 relative, 2 absolute, 4 terrain frame
_ALT_MODE = {3: 1, 0: 2, 10: 4}


@dataclass
class Plan:
    """A plan read from (or about to be written to) a ``.plan`` file.

    ``items``: MissionItemInt (seq from 0, home not included); ``home``:
    (lat, lon, alt AMSL) or None; ``fences``: exclusion polygons, each
    (K, 2) [lat, lon] degrees; ``inclusion_fences`` likewise for
    inclusion polygons; speeds m/s; firmware/vehicle type MAVLink enums.
    """

    items: list
    home: tuple | None = None
    fences: list = field(default_factory=list)
    inclusion_fences: list = field(default_factory=list)
    cruise_speed: float = 18.0
    hover_speed: float = 5.0
    firmware_type: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    vehicle_type: int = MAV_TYPE_FIXED_WING

    def mission_items(self, with_home: bool = False) -> list:
        """The items ready to upload; ``with_home`` puts home first as item 0 (ArduPilot).

        Items are renumbered from 0 with ``current`` = 1 on the first only.
        """

        out = []
        if with_home:
            if self.home is None:
                raise ValueError("plan has no plannedHomePosition to make item 0 from")
            out.append(MissionItemInt(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                                      deg_to_e7(self.home[0]), deg_to_e7(self.home[1]),
                                      float(self.home[2])))
        for it in self.items:
            out.append(replace(it, seq=len(out), current=0))
        if out:
            out[0].current = 1
        return out

    def waypoints_enu(self, origin) -> np.ndarray:
        """(N, 2) ENU m about ``origin`` of the NAV_WAYPOINT items (the route)."""
        origin = check_origin(origin)
        wps = [it for it in self.items if it.command == MAV_CMD_NAV_WAYPOINT]
        if not wps:
            return np.zeros((0, 2))
        return latlon_to_enu([(e7_to_deg(it.x), e7_to_deg(it.y)) for it in wps], origin)

    def fences_enu(self, origin) -> list[np.ndarray]:
        """Exclusion polygons as (K, 2) ENU m arrays about ``origin``."""
        origin = check_origin(origin)
        out = []
        for poly in self.fences:
            out.append(latlon_to_enu(poly, origin))
        return out


def _num(v):
    """JSON number for a float param: NaN becomes null, as QGC writes it."""
    v = float(v)
    return None if math.isnan(v) else v


def plan_document(items, origin, fences=(), home=None, cruise_speed: float = 18.0,
                  hover_speed: float = 5.0, firmware_type: int = MAV_AUTOPILOT_ARDUPILOTMEGA,
                  vehicle_type: int = MAV_TYPE_FIXED_WING, fences_latlon=()) -> dict:
    """The ``.plan`` JSON document (a dict) for ``items``.

    ``items``: MissionItemInt list; if item 0 is a home item (frame
    MAV_FRAME_GLOBAL, as mission_items(home=...) makes it) it becomes
    ``plannedHomePosition`` and is not written as an item. ``origin``:
    (lat, lon, alt AMSL), the home when none is given. ``fences``: keep-out
    rings, (K, 2) ENU m about ``origin`` each; ``fences_latlon``: the same
    already in [lat, lon] degrees.
    """
    lat0, lon0, alt0 = check_origin(origin)
    items = list(items)
    if home is None and items and items[0].seq == 0 and items[0].frame == MAV_FRAME_GLOBAL:
        home = (e7_to_deg(items[0].x), e7_to_deg(items[0].y), items[0].z)
        items = items[1:]
    if home is None:
        home = (lat0, lon0, alt0)
    home = check_origin(home)
    out_items = []
    for k, it in enumerate(items):
        if it.frame not in _INT_TO_QGC and it.frame != MAV_FRAME_GLOBAL:
            raise ValueError(f"item {it.seq}: frame {it.frame} has no QGC equivalent")
        qf = _INT_TO_QGC.get(it.frame, 0)
        lat, lon = e7_to_deg(it.x), e7_to_deg(it.y)
        out_items.append({
            "AMSLAltAboveTerrain": None,
            "Altitude": float(it.z),
            "AltitudeMode": _ALT_MODE.get(qf, 1),
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": k + 1,
            "frame": qf,
            "params": [_num(it.param1), _num(it.param2), _num(it.param3), _num(it.param4), lat, lon, float(it.z)],
            "type": "SimpleItem",
        })
    polys = []
    for ring in fences:
        r = np.asarray(ring, float)
        if r.ndim != 2 or r.shape[1] != 2 or len(r) < 3:
            raise ValueError("each fence must be an (K, 2) ENU ring with K >= 3")
        ll = enu_to_latlon(r, (lat0, lon0, alt0))
        lat, lon = ll[:, 0], ll[:, 1]
        polys.append({"inclusion": False, "polygon": [[float(a), float(b)] for a, b in zip(lat, lon)], "version": 1})
    for poly in fences_latlon:
        polys.append({"inclusion": False, "polygon": [[float(a), float(b)] for a, b in poly], "version": 1})
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": int(firmware_type),
            "vehicleType": int(vehicle_type),
            "cruiseSpeed": float(cruise_speed),
            "hoverSpeed": float(hover_speed),
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [home[0], home[1], home[2]],
            "items": out_items,
        },
        "geoFence": {"version": 2, "circles": [], "polygons": polys},
        "rallyPoints": {"version": 2, "points": []},
    }


def plan_json(items, origin, fences=(), **kw) -> str:
    """The text of a QGroundControl ``.plan`` file (arguments as plan_document:
    MAVLink items, ``fences`` keep-out rings in ENU m about ``origin``)."""
    return json.dumps(plan_document(items, origin, fences, **kw), indent=4, allow_nan=False)


def write_plan(path, items, origin, fences=(), **kw) -> None:
    """Write a QGroundControl ``.plan`` file atomically: a temporary file
    beside it, then a rename over it (arguments as plan_document: MAVLink
    items, keep-out rings in ENU m)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(plan_json(items, origin, fences, **kw), encoding="utf-8")
    os.replace(tmp, path)


def _need(obj, key, kind, where):
    if not isinstance(obj, dict) or key not in obj:
        raise ValueError(f"{where}: missing '{key}'")
    v = obj[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}: '{key}' must be a number, got {v!r}")
        return float(v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{where}: '{key}' must be an integer, got {v!r}")
        return v
    if not isinstance(v, kind):
        raise ValueError(f"{where}: '{key}' must be {kind.__name__}, got {type(v).__name__}")
    return v


def _latlon_pair(p, where):
    if not (isinstance(p, list) and len(p) >= 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p[:2])):
        raise ValueError(f"{where}: expected [lat, lon], got {p!r}")
    lat, lon = float(p[0]), float(p[1])
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{where}: latitude/longitude out of range: {p!r}")
    return lat, lon


def parse_plan(doc, where: str = "plan") -> Plan:
    """A Plan from a decoded ``.plan`` document (lat/lon degrees, altitudes m); ValueError naming the problem."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: top level must be a JSON object")
    if doc.get("fileType") != "Plan":
        raise ValueError(f"{where}: fileType must be \"Plan\", got {doc.get('fileType')!r}")
    ver = _need(doc, "version", int, where)
    if ver != 1:
        raise ValueError(f"{where}: unsupported plan version {ver} (expected 1)")
    mission = _need(doc, "mission", dict, where)
    mw = f"{where}: mission"
    mver = _need(mission, "version", int, mw)
    if mver != 2:
        raise ValueError(f"{mw}: unsupported mission version {mver} (expected 2)")
    fw = _need(mission, "firmwareType", int, mw)
    vt = _need(mission, "vehicleType", int, mw)
    cruise = _need(mission, "cruiseSpeed", float, mw) if "cruiseSpeed" in mission else 18.0
    hover = _need(mission, "hoverSpeed", float, mw) if "hoverSpeed" in mission else 5.0
    home = None
    if "plannedHomePosition" in mission:
        hp = mission["plannedHomePosition"]
        if not (isinstance(hp, list) and len(hp) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in hp)):
            raise ValueError(f"{mw}: plannedHomePosition must be [lat, lon, alt], got {hp!r}")
        lat, lon = _latlon_pair(hp, f"{mw}: plannedHomePosition")
        home = (lat, lon, float(hp[2]))
    raw = _need(mission, "items", list, mw)
    items = []
    for k, it in enumerate(raw):
        w = f"{mw}: item {k + 1}"
        typ = _need(it, "type", str, w)
        if typ != "SimpleItem":
            raise ValueError(f"{w}: item type {typ!r} is not supported (only SimpleItem)")
        cmd = _need(it, "command", int, w)
        frame = _need(it, "frame", int, w)
        if frame not in _QGC_TO_INT:
            raise ValueError(f"{w}: unsupported frame {frame}")
        params = _need(it, "params", list, w)
        if len(params) != 7:
            raise ValueError(f"{w}: params must have 7 entries, got {len(params)}")
        vals = []
        for j, v in enumerate(params):
            if v is None:
                vals.append(math.nan)
            elif isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{w}: params[{j}] must be a number or null, got {v!r}")
            else:
                vals.append(float(v))
        lat, lon, alt = vals[4], vals[5], vals[6]
        if math.isnan(lat) or math.isnan(lon):
            lat, lon = 0.0, 0.0  # commands without a position (e.g. DO_*)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError(f"{w}: latitude/longitude out of range ({lat}, {lon})")
        auto = it.get("autoContinue", True)
        if not isinstance(auto, bool):
            raise ValueError(f"{w}: autoContinue must be true or false, got {auto!r}")
        items.append(MissionItemInt(
            seq=k, frame=_QGC_TO_INT[frame], command=cmd, current=1 if k == 0 else 0,
            autocontinue=int(auto), param1=vals[0], param2=vals[1], param3=vals[2], param4=vals[3],
            x=deg_to_e7(lat), y=deg_to_e7(lon), z=0.0 if math.isnan(alt) else alt))
    fences, incl = [], []
    if "geoFence" in doc:
        gf = _need(doc, "geoFence", dict, where)
        gw = f"{where}: geoFence"
        for k, poly in enumerate(gf.get("polygons", [])):
            pw = f"{gw}: polygon {k + 1}"
            pts = _need(poly, "polygon", list, pw)
            if len(pts) < 3:
                raise ValueError(f"{pw}: needs at least 3 vertices, got {len(pts)}")
            arr = np.array([_latlon_pair(p, pw) for p in pts])
            inc = poly.get("inclusion", True)
            if not isinstance(inc, bool):
                raise ValueError(f"{pw}: inclusion must be true or false")
            (incl if inc else fences).append(arr)
        if not isinstance(gf.get("circles", []), list):
            raise ValueError(f"{gw}: circles must be a list")
    return Plan(items=items, home=home, fences=fences, inclusion_fences=incl, cruise_speed=cruise,
                hover_speed=hover, firmware_type=fw, vehicle_type=vt)


def read_plan(path) -> Plan:
    """Read a QGroundControl ``.plan`` file into a Plan (MAVLink items, lat/lon degrees, m).

    Raises ValueError naming the file and the problem for anything
    malformed (not JSON, wrong fileType or version, a bad item, fence or
    home position); OSError if it cannot be read.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text file ({e.reason})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return parse_plan(doc, where=path)
