"""The service's MAVLink conventions, in one place.

Everything inside the service is ENU metres about the map origin, headings
radians counter-clockwise from east, seconds of the messages' own clocks.
MAVLink is NED, yaw clockwise from north, latitude/longitude in 1e-7 degree
integers, centi-degrees and centimetres; the commands, frames and mission
types are pymavlink's own enums (the dialect module, imported for its
numbers only: no connection, no environment). The link (service/link.py)
calls :func:`use_mavlink2` once before it opens a connection; nothing sets
pymavlink up at import.

Pure: math and numpy (and the dialect's constants).
"""

from __future__ import annotations

import math
import os

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as _mav

__all__ = [
    "MAV_CMD_NAV_WAYPOINT", "MAV_CMD_NAV_LOITER_UNLIM", "MAV_CMD_NAV_LOITER_TURNS", "MAV_CMD_NAV_LOITER_TIME",
    "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_NAV_LOITER_TO_ALT", "MAV_CMD_DO_JUMP", "MAV_CMD_SET_MESSAGE_INTERVAL",
    "MAV_FRAME_GLOBAL", "MAV_FRAME_LOCAL_NED", "MAV_FRAME_MISSION", "MAV_FRAME_GLOBAL_INT",
    "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT", "MAV_FRAME_BODY_FRD", "MAV_MISSION_TYPE_MISSION",
    "NAV_COMMANDS", "deg_to_e7", "e7_to_deg", "yaw_ned_to_enu", "cdeg_heading_to_enu",
    "loiter_param3", "use_mavlink2",
    "MAV_AUTOPILOT_ARDUPILOTMEGA", "MAV_AUTOPILOT_PX4", "MAV_AUTOPILOT_INVALID", "MAV_TYPE_GCS",
    "MAV_STATE_ACTIVE", "FIXED_WING_TYPES",
    "MAV_SEVERITY_WARNING", "MAV_SEVERITY_NOTICE", "MAV_SEVERITY_INFO",
]

MAV_CMD_NAV_WAYPOINT = _mav.MAV_CMD_NAV_WAYPOINT
MAV_CMD_NAV_LOITER_UNLIM = _mav.MAV_CMD_NAV_LOITER_UNLIM
MAV_CMD_NAV_LOITER_TURNS = _mav.MAV_CMD_NAV_LOITER_TURNS
MAV_CMD_NAV_LOITER_TIME = _mav.MAV_CMD_NAV_LOITER_TIME
MAV_CMD_NAV_TAKEOFF = _mav.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LOITER_TO_ALT = _mav.MAV_CMD_NAV_LOITER_TO_ALT
MAV_CMD_DO_JUMP = _mav.MAV_CMD_DO_JUMP
MAV_CMD_SET_MESSAGE_INTERVAL = _mav.MAV_CMD_SET_MESSAGE_INTERVAL

MAV_FRAME_GLOBAL = _mav.MAV_FRAME_GLOBAL
MAV_FRAME_LOCAL_NED = _mav.MAV_FRAME_LOCAL_NED
MAV_FRAME_MISSION = _mav.MAV_FRAME_MISSION
MAV_FRAME_GLOBAL_INT = _mav.MAV_FRAME_GLOBAL_INT
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = _mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
MAV_FRAME_BODY_FRD = _mav.MAV_FRAME_BODY_FRD

MAV_MISSION_TYPE_MISSION = _mav.MAV_MISSION_TYPE_MISSION

MAV_AUTOPILOT_ARDUPILOTMEGA = _mav.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_PX4 = _mav.MAV_AUTOPILOT_PX4
#: a heartbeat from a ground station or companion, not an autopilot
MAV_AUTOPILOT_INVALID = _mav.MAV_AUTOPILOT_INVALID
MAV_TYPE_GCS = _mav.MAV_TYPE_GCS
MAV_STATE_ACTIVE = _mav.MAV_STATE_ACTIVE
#: MAV_TYPEs flown with fixed-wing modes: fixed and flapping wings, the VTOLs
FIXED_WING_TYPES = frozenset({_mav.MAV_TYPE_FIXED_WING, _mav.MAV_TYPE_FLAPPING_WING, _mav.MAV_TYPE_VTOL_DUOROTOR,
                              _mav.MAV_TYPE_VTOL_QUADROTOR, _mav.MAV_TYPE_VTOL_TILTROTOR,
                              _mav.MAV_TYPE_VTOL_RESERVED2, _mav.MAV_TYPE_VTOL_RESERVED3,
                              _mav.MAV_TYPE_VTOL_RESERVED4, _mav.MAV_TYPE_VTOL_RESERVED5})

#: STATUSTEXT severities for what a pilot should see
MAV_SEVERITY_WARNING = _mav.MAV_SEVERITY_WARNING
MAV_SEVERITY_NOTICE = _mav.MAV_SEVERITY_NOTICE
MAV_SEVERITY_INFO = _mav.MAV_SEVERITY_INFO

#: commands whose x/y are a place the vehicle flies to (a route's points)
NAV_COMMANDS = frozenset({MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS,
                          MAV_CMD_NAV_LOITER_TIME, MAV_CMD_NAV_LOITER_TO_ALT})

#: MAVLink's latitude/longitude integers per degree
E7 = 1e7


def deg_to_e7(deg) -> int:
    """Degrees -> MAVLink's 1e-7 degree integer (rounded)."""
    return int(round(float(deg) * E7))


def e7_to_deg(v):
    """MAVLink's 1e-7 degree integer(s) -> degrees (float, or an array for an array)."""
    if isinstance(v, np.ndarray):
        return v.astype(float) / E7
    return float(v) / E7


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """A heading clockwise from north (rad) -> counter-clockwise from east (rad, -pi..pi)."""
    return math.remainder(math.pi / 2 - float(yaw_ned), 2 * math.pi)


def cdeg_heading_to_enu(cdeg: float) -> float:
    """A MAVLink heading in centi-degrees clockwise from north -> rad ENU."""
    return yaw_ned_to_enu(math.radians(float(cdeg) * 1e-2))


def loiter_param3(radius: float, clockwise: bool) -> float:
    """NAV_LOITER_* param3: the radius (m), positive for a clockwise circle
    (ArduPilot and PX4 both)."""
    r = abs(float(radius))
    return r if clockwise else -r


def use_mavlink2():
    """Set pymavlink up for MAVLink 2 framing (STATUSTEXT, MISSION_*_INT and
    COMMAND_ACK's target fields need it) and return ``mavutil``. pymavlink
    reads MAVLINK20 when it loads its dialect, so a pymavlink imported before
    this call is switched over here."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil
