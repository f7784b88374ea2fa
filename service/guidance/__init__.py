"""Guidance: a pure core that decides what the vehicle flies (paper section II).

:class:`Guidance` holds the modes and their transitions; :func:`solve` runs
one planning job; :func:`gate` checks every path before it is uploaded.
ENU metres, radians CCW from east, sim seconds.
"""

from .core import AUTO_MODES, Guidance
from .gate import GateResult, gate
from .solve import solve
from .types import (CommandAction, DoneMode, EventAction, GuidanceConfig, HoldMode, HomeMode, Loiter, MapObstacle,
                    MissionPlan, Observation, OrbitMode, PausedMode, PlanAction, PlanRequest, PlanResult,
                    RejoinMode, RouteMode, UploadAction)

__all__ = [
    "AUTO_MODES", "CommandAction", "DoneMode", "EventAction", "GateResult", "Guidance", "GuidanceConfig",
    "HoldMode", "HomeMode", "Loiter", "MapObstacle", "MissionPlan", "Observation", "OrbitMode", "PausedMode",
    "PlanAction", "PlanRequest", "PlanResult", "RejoinMode", "RouteMode", "UploadAction", "gate", "solve",
]
