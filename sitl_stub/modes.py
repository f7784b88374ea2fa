"""ArduPlane's flight modes by name, and how the stub groups them.

The numbers are ArduPlane's custom mode numbers (HEARTBEAT.custom_mode,
MAV_CMD_DO_SET_MODE param2), taken from pymavlink's PLANE_MODE enum; the
names are the ones ArduPlane prints and pymavlink's ``mode_mapping_apm``
uses ("FBWA", not "FLY_BY_WIRE_A").
"""

from __future__ import annotations

from enum import IntEnum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["PlaneMode", "PLANE_MODES", "MODE_NAMES", "WINGS_LEVEL_MODES", "ORBIT_MODES",
           "GUIDED_FLAG_MODES", "plane_mode"]

M = mavlink


class PlaneMode(IntEnum):
    """The ArduPlane modes the stub flies."""

    MANUAL = M.PLANE_MODE_MANUAL
    CIRCLE = M.PLANE_MODE_CIRCLE
    STABILIZE = M.PLANE_MODE_STABILIZE
    TRAINING = M.PLANE_MODE_TRAINING
    ACRO = M.PLANE_MODE_ACRO
    FBWA = M.PLANE_MODE_FLY_BY_WIRE_A
    FBWB = M.PLANE_MODE_FLY_BY_WIRE_B
    CRUISE = M.PLANE_MODE_CRUISE
    AUTOTUNE = M.PLANE_MODE_AUTOTUNE
    AUTO = M.PLANE_MODE_AUTO
    RTL = M.PLANE_MODE_RTL
    LOITER = M.PLANE_MODE_LOITER
    TAKEOFF = M.PLANE_MODE_TAKEOFF
    GUIDED = M.PLANE_MODE_GUIDED


#: name -> mode, and mode number -> name (the tables ground-station code usually wants)
PLANE_MODES = {m.name: m for m in PlaneMode}
MODE_NAMES = {m: m.name for m in PlaneMode}

#: the stub has no pilot sticks: every manual or stabilised mode flies wings level
WINGS_LEVEL_MODES = frozenset({PlaneMode.MANUAL, PlaneMode.STABILIZE, PlaneMode.TRAINING,
                               PlaneMode.ACRO, PlaneMode.FBWA, PlaneMode.FBWB, PlaneMode.CRUISE,
                               PlaneMode.AUTOTUNE})
#: modes that circle where they were entered (TAKEOFF too: the stub is always airborne)
ORBIT_MODES = frozenset({PlaneMode.CIRCLE, PlaneMode.LOITER, PlaneMode.TAKEOFF})
#: modes whose HEARTBEAT carries MAV_MODE_FLAG_GUIDED_ENABLED, as ArduPlane sets it
GUIDED_FLAG_MODES = frozenset({PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER, PlaneMode.GUIDED,
                               PlaneMode.CIRCLE})


def plane_mode(number: int) -> PlaneMode | None:
    """The mode of an ArduPlane custom mode number, or None if the stub does not fly it."""
    try:
        return PlaneMode(number)
    except ValueError:
        return None
