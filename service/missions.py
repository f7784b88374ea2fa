"""Missions, fences and actions through MAVSDK over the one link.

Nothing here speaks the mission protocol: MAVSDK's MissionRaw (upload,
download, set current), Geofence (exclusion polygons) and Action (arm) do,
with their own retries and time-outs, over :class:`service.link.MavLink`'s
``raw://`` connection. This module knows the two autopilot families:

- ArduPilot: mission item 0 is home (uploaded as a placeholder, ignored on
  download); its mode numbers depend on the vehicle (plane or copter).
- PX4: no home item; ``custom_mode`` packs main mode (bits 16-23) and sub
  mode (bits 24-31).

Positions are WGS84 degrees and metres; MAVLink's 1e7-degree integers are
produced and consumed here and in ``service/planning/mission.py`` only.
"""

from __future__ import annotations

import asyncio
import logging
import math

from mavsdk.exceptions import MavsdkError

from service.conventions import MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_COMMANDS, e7_to_deg
from service.conventions import FIXED_WING_TYPES, MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4
from service.link import AutopilotInfo
from service.planning.mission import MissionItemInt

__all__ = ["MissionClient", "RawItem", "mode_name", "mode_number", "route_from_items",
           "items_equal", "to_mavsdk", "from_mavsdk", "NAV_COMMANDS"]

log = logging.getLogger(__name__)


#: a mission upload that failed in the protocol is sent again this often, after
#: this long (wall s: the autopilot's final MISSION_ACK repeats pass first)
UPLOAD_TRIES = 2
UPLOAD_RETRY_S = 0.3
_RETRYABLE = ("INVALID_SEQUENCE", "TIMEOUT", "PROTOCOL_ERROR", "TRANSFER_CANCELLED", "BUSY")


#: what a call to the autopilot may raise without a bug in this code: MAVSDK's
#: own errors (MissionRawError, ActionError, GeofenceError, a lost
#: connection), a transfer that timed out, a socket that went away
AUTOPILOT_ERRORS = (MavsdkError, TimeoutError, ConnectionError)

#: wall s a set-current and a geofence upload are given before they count as
#: failed (TimeoutError). MAVSDK 4.1 puts no limit of its own on them: against
#: an autopilot that refuses the writes (MAVLink signing with another key, or
#: none) both waited for ever, holding the service's transfer lock
SET_CURRENT_TIMEOUT_S = 10.0
FENCE_TIMEOUT_S = 30.0


def _retryable(exc) -> bool:
    """A transfer that went wrong on the way (not a mission the autopilot refused)."""
    text = str(exc)
    return any(k in text for k in _RETRYABLE)


#: a downloaded item matches an uploaded one within these (ArduPilot rounds
#: floats on storage, and lat/lon are integers already)
LATLON_TOL_E7 = 2
ALT_TOL_M = 0.05
PARAM_TOL = 1e-3

# ArduPilot mode numbers (ArduPlane's and ArduCopter's mode enums)
ARDUPLANE_MODES = {"MANUAL": 0, "CIRCLE": 1, "STABILIZE": 2, "TRAINING": 3, "ACRO": 4, "FBWA": 5,
                   "FBWB": 6, "CRUISE": 7, "AUTOTUNE": 8, "AUTO": 10, "RTL": 11, "LOITER": 12,
                   "TAKEOFF": 13, "GUIDED": 15}
ARDUCOPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5,
                    "RTL": 6, "CIRCLE": 7, "LAND": 9}
# PX4 main modes and AUTO sub modes (px4_custom_mode.h)
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
#: PX4 names of the modes the service asks for, as (main, sub)
PX4_MODES = {"AUTO": (4, 4), "MISSION": (4, 4), "LOITER": (4, 3), "RTL": (4, 5), "TAKEOFF": (4, 2),
             "MANUAL": (1, 0), "POSCTL": (3, 0), "OFFBOARD": (6, 0)}


#: one MISSION_ITEM_INT as plain values (x, y: 1e7 degrees; z: m): the
#: planner's own item type, so a downloaded mission and a planned one compare
#: field by field (see :func:`items_equal`)
RawItem = MissionItemInt


def _ardu_table(info: AutopilotInfo) -> dict:
    return ARDUPLANE_MODES if info.vehicle_type in FIXED_WING_TYPES else ARDUCOPTER_MODES


def mode_name(info: AutopilotInfo) -> str:
    """The flight mode's name from a HEARTBEAT (``"AUTO"``, ``"RTL"``, ...; ``"MODE<n>"`` if unknown)."""
    if info.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        for name, num in _ardu_table(info).items():
            if num == info.custom_mode:
                return name
        return f"MODE{info.custom_mode}"
    if info.autopilot == MAV_AUTOPILOT_PX4:
        main = (info.custom_mode >> 16) & 0xFF
        sub = (info.custom_mode >> 24) & 0xFF
        for name, (m, s) in PX4_MODES.items():
            if m == main and (s == sub or s == 0):
                return "AUTO" if name == "MISSION" else name
        return f"PX4_{main}_{sub}"
    return f"MODE{info.custom_mode}"


def mode_number(info: AutopilotInfo, name: str) -> int:
    """``custom_mode`` for the mode ``name`` on this autopilot (``KeyError`` if it has none)."""
    if info.autopilot == MAV_AUTOPILOT_PX4:
        main, sub = PX4_MODES[name]
        return (main << 16) | (sub << 24)
    return _ardu_table(info)[name]


def has_home_item(autopilot: int) -> bool:
    """ArduPilot keeps home as mission item 0; PX4 does not."""
    return autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA


def route_from_items(items, autopilot: int) -> list[tuple[float, float, float]]:
    """The route (lat deg, lon deg, alt m) of a downloaded mission: its navigation items.

    On ArduPilot item 0 (home) is skipped.
    """
    start = 1 if has_home_item(autopilot) and items else 0
    out = []
    for it in list(items)[start:]:
        if int(it.command) in NAV_COMMANDS and (it.x or it.y):
            out.append((e7_to_deg(it.x), e7_to_deg(it.y), float(it.z)))
    return out


def _field(it, name, default=0):
    return getattr(it, name, default)


def to_mavsdk(items):
    """Mission items (any objects with MISSION_ITEM_INT's fields) -> MAVSDK MissionItems.

    Items are renumbered 0..n-1 and exactly one has ``current=1`` (the first),
    as MAVSDK insists before an upload.
    """
    from mavsdk.plugins.mission_raw import MissionItem

    out = []
    for i, it in enumerate(items):
        out.append(MissionItem(
            seq=i, frame=int(_field(it, "frame", MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)),
            command=int(_field(it, "command", MAV_CMD_NAV_WAYPOINT)),
            current=1 if i == 0 else 0, autocontinue=int(_field(it, "autocontinue", 1)),
            param1=float(_field(it, "param1", 0.0)), param2=float(_field(it, "param2", 0.0)),
            param3=float(_field(it, "param3", 0.0)), param4=float(_field(it, "param4", 0.0)),
            x=int(_field(it, "x")), y=int(_field(it, "y")), z=float(_field(it, "z", 0.0)),
            mission_type=int(_field(it, "mission_type", 0))))
    return out


def from_mavsdk(items) -> list[RawItem]:
    """MAVSDK MissionItems -> :class:`RawItem` (plain values)."""
    return [RawItem(int(i.seq), int(i.frame), int(i.command), int(i.current), int(i.autocontinue),
                    float(i.param1), float(i.param2), float(i.param3), float(i.param4),
                    int(i.x), int(i.y), float(i.z), int(i.mission_type)) for i in items]


def _close(a: float, b: float, tol: float) -> bool:
    if math.isnan(a) and math.isnan(b):
        return True
    return abs(a - b) <= tol


def items_equal(a, b, autopilot: int) -> bool:
    """Whether two missions are the same, with ArduPilot's rounding tolerated.

    Home (item 0 on ArduPilot) is not compared: the autopilot rewrites it.
    """
    a, b = list(a), list(b)
    if len(a) != len(b):
        return False
    start = 1 if has_home_item(autopilot) else 0
    for x, y in zip(a[start:], b[start:]):
        if int(x.command) != int(y.command) or int(x.frame) != int(y.frame):
            return False
        if abs(int(x.x) - int(y.x)) > LATLON_TOL_E7 or abs(int(x.y) - int(y.y)) > LATLON_TOL_E7:
            return False
        if not _close(float(x.z), float(y.z), ALT_TOL_M):
            return False
        for p in ("param1", "param2", "param3", "param4"):
            if not _close(float(getattr(x, p)), float(getattr(y, p)), PARAM_TOL):
                return False
    return True


class MissionClient:
    """Mission, fence and action calls for the autopilot on one :class:`MavLink`.

    ``system`` is the MAVSDK asyncio ``System`` (``await link.autopilot()``).
    Every call raises the MAVSDK error (``MissionRawError``, ``GeofenceError``,
    ``ActionError``) carrying the result; callers decide what to do with it.
    """

    def __init__(self, system, info: AutopilotInfo):
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.geofence import GeofenceAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

        self.system = system
        self.info = info
        self.mission = MissionRawAsync(system)
        self.geofence = GeofenceAsync(system)
        self.action = ActionAsync(system)

    @property
    def home_item(self) -> bool:
        return has_home_item(self.info.autopilot)

    async def upload(self, items) -> list[RawItem]:
        """Upload ``items`` (MISSION_ITEM_INT-like; include home as item 0 on ArduPilot).

        Returns what was sent, as :class:`RawItem`.
        """
        mitems = to_mavsdk(items)
        for attempt in range(UPLOAD_TRIES):
            try:
                await self.mission.upload_mission(mitems)
                break
            except AUTOPILOT_ERRORS as exc:  # MissionRawError carries the result
                if attempt + 1 >= UPLOAD_TRIES or not _retryable(exc):
                    raise
                # a failed transfer can leave the autopilot holding part of it
                # (seen on ArduPlane at 5x: INVALID_SEQUENCE, then it held a
                # 3-item mission the service had not published): send it again
                log.warning("mission upload failed (%s): once more", str(exc).split(";")[0])
                await asyncio.sleep(UPLOAD_RETRY_S)
        return from_mavsdk(mitems)

    async def download(self) -> list[RawItem]:
        """The mission on the autopilot."""
        return from_mavsdk(await self.mission.download_mission())

    async def set_current(self, seq: int) -> None:
        """Make item ``seq`` the one the autopilot flies to next (MAV_CMD_DO_SET_MISSION_CURRENT)."""
        try:
            await asyncio.wait_for(self.mission.set_current_mission_item(int(seq)), SET_CURRENT_TIMEOUT_S)
        except asyncio.TimeoutError:
            raise TimeoutError(f"set current item {seq}: no confirmation within {SET_CURRENT_TIMEOUT_S:.0f} s") from None

    async def upload_fences(self, polygons) -> None:
        """Upload exclusion polygons: ``polygons`` is a list of ``[(lat, lon), ...]`` rings, degrees.

        An empty list clears the fence.
        """
        from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceData, Point, Polygon

        if not polygons:
            await self._fence_call(self.geofence.clear_geofence(), "clear")
            return
        data = GeofenceData(polygons=[
            Polygon([Point(float(lat), float(lon)) for lat, lon in ring], FenceType.EXCLUSION)
            for ring in polygons], circles=[])
        await self._fence_call(self.geofence.upload_geofence(data), "upload")

    async def _fence_call(self, coro, what: str) -> None:
        try:
            await asyncio.wait_for(coro, FENCE_TIMEOUT_S)
        except asyncio.TimeoutError:
            raise TimeoutError(f"geofence {what}: no answer within {FENCE_TIMEOUT_S:.0f} s") from None

    async def arm(self) -> None:
        await self.action.arm()

    async def start_mission(self) -> None:
        """Switch to the family's mission mode (ArduPilot AUTO, PX4 AUTO.MISSION)."""
        await self.mission.start_mission()
