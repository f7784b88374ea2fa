"""Getting a fixed wing airborne in SITL (``serve --start``): the service's own job.

On the ground the autopilot gets a mission of its own that leaves the
ground and waits: [home (ArduPilot)], NAV_TAKEOFF to the route's altitude,
NAV_LOITER_UNLIM. Then ARM, retried through the refusals of a
starting autopilot, then the mission mode (ArduPilot AUTO, PX4
AUTO.MISSION), and this returns once the vehicle is up. The service's
planner then replaces the mission with the route.

What each autopilot does that this handles (seen on the builds in
``../shared``):

- ArduPlane refuses a mission upload for a second or so after boot
  (MISSION_ACK NO_SPACE, "Only 0 items are supported") and refuses to arm for
  20-25 s ("System not initialised", "Accels inconsistent", "AHRS: waiting
  for home"); it leaves the ground only through NAV_TAKEOFF in AUTO, and
  holds its course while climbing (the takeoff item's lat/lon is ignored).
- PX4 refuses a fixed-wing mission without a landing unless the INT32
  parameter MIS_TKO_LAND_REQ is 0; it has no home item; it arms at once
  when ready. It climbs towards the takeoff item's position, so that is put
  ahead of the vehicle on its heading.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

from service.conventions import (MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL,
                                 MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, deg_to_e7, e7_to_deg)
from service.geodesy import offset_latlon
from service.missions import AUTOPILOT_ERRORS
from service.planning.mission import MissionItemInt

__all__ = ["get_airborne", "takeoff_items", "BringupError"]

log = logging.getLogger(__name__)

#: takeoff pitch, deg (NAV_TAKEOFF param1; ArduPlane's autotest uses 15)
TAKEOFF_PITCH_DEG = 15.0
#: where the takeoff item and the loiter are put ahead of the vehicle, m
TAKEOFF_AHEAD_M = 300.0
#: below this height above home the vehicle is on the ground, m
ON_GROUND_M = 5.0
#: airborne once within this of the takeoff altitude, m
AIRBORNE_MARGIN_M = 15.0
#: wall s between two ARM (or mode) attempts (ArduPilot's README: every 2 s)
RETRY_S = 2.0
#: wall s between two refused mission uploads
UPLOAD_RETRY_S = 1.0
#: wall s allowed for the whole bring-up (boot refusals last 20-25 s of sim
#: time, i.e. less wall time at a speedup)
DEFAULT_TIMEOUT_S = 180.0


class BringupError(RuntimeError):
    """The vehicle could not be got airborne."""


def takeoff_items(lat: float, lon: float, alt_amsl: float, heading_ned_rad: float,
                  altitude: float, home_item: bool) -> list[MissionItemInt]:
    """The bring-up mission: [home], NAV_TAKEOFF, NAV_LOITER_UNLIM.

    ``lat``, ``lon`` degrees and ``alt_amsl`` m: where the vehicle stands;
    ``heading_ned_rad``: its heading, clockwise from north; ``altitude``: m
    above home. The takeoff and loiter points lie TAKEOFF_AHEAD_M ahead.
    """
    dn = TAKEOFF_AHEAD_M * math.cos(heading_ned_rad)
    de = TAKEOFF_AHEAD_M * math.sin(heading_ned_rad)
    tlat, tlon = offset_latlon(lat, lon, de, dn)
    x, y = deg_to_e7(tlat), deg_to_e7(tlon)
    items = []
    if home_item:
        items.append(MissionItemInt(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                                    deg_to_e7(lat), deg_to_e7(lon), float(alt_amsl)))
    items.append(MissionItemInt(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_TAKEOFF, 0, 1,
                                TAKEOFF_PITCH_DEG, 0.0, 0.0, math.nan, x, y, float(altitude)))
    items.append(MissionItemInt(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_LOITER_UNLIM, 0, 1,
                                0.0, 0.0, 0.0, math.nan, x, y, float(altitude)))
    items[0].current = 1
    return items


class _Latest:
    """The newest GLOBAL_POSITION_INT and ATTITUDE, taken off a link watch."""

    def __init__(self, link):
        self.link = link
        self.q = link.watch("GLOBAL_POSITION_INT", "ATTITUDE", "STATUSTEXT")
        self.gpi = None
        self.att = None
        self.texts: list[str] = []

    def pump(self) -> None:
        while not self.q.empty():
            m = self.q.get_nowait()
            t = m.get_type()
            if t == "GLOBAL_POSITION_INT":
                self.gpi = m
            elif t == "ATTITUDE":
                self.att = m
            else:
                self.texts.append(str(m.text))

    def close(self) -> None:
        self.link.unwatch(self.q)

    @property
    def height(self) -> float | None:
        return None if self.gpi is None else self.gpi.relative_alt * 1e-3


async def get_airborne(link, client, altitude: float, *, intake=None, event=None,
                       timeout: float = DEFAULT_TIMEOUT_S) -> dict:
    """Take off and climb to ``altitude`` m above home; return what was done.

    ``link``: the service's MavLink; ``client``: its MissionClient;
    ``intake()``: called while waiting, so the caller's telemetry keeps
    flowing into its estimator; ``event(ev_dict, text)``: the service's event
    publisher. Raises :class:`BringupError` after ``timeout`` wall seconds.
    Already in the air (armed and above ON_GROUND_M): nothing is done.
    """
    from service.streams import set_param

    family = client.info.family
    latest = _Latest(link)
    end = time.monotonic() + timeout
    report = {"took_off": False, "arm_attempts": 0, "upload_attempts": 0, "refusals": []}

    def say(kind, text=None, **kw):
        if event is not None:
            event({"kind": kind, **kw}, text)

    async def tick(dt=0.05):
        await asyncio.sleep(dt)
        if intake is not None:
            intake()
        latest.pump()
        if time.monotonic() > end:
            raise BringupError(f"not airborne within {timeout:.0f} s: {report}; last texts "
                               f"{latest.texts[-5:]}")

    try:
        while latest.gpi is None or latest.att is None:
            await tick()
        hb = link.heartbeat
        if hb is not None and hb.armed and latest.height > ON_GROUND_M:
            report["already_airborne"] = True
            return report
        if family == "px4":
            # a fixed-wing mission without a landing is refused otherwise
            if not await set_param(link, "MIS_TKO_LAND_REQ", 0, family):
                log.warning("could not set MIS_TKO_LAND_REQ=0; PX4 may refuse the missions")
        g = latest.gpi
        items = takeoff_items(e7_to_deg(g.lat), e7_to_deg(g.lon), g.alt * 1e-3, latest.att.yaw, altitude,
                              client.home_item)
        while True:
            report["upload_attempts"] += 1
            try:
                await client.upload(items)
                break
            except AUTOPILOT_ERRORS as exc:  # MissionRawError: refused at boot
                report["refusals"].append(f"upload: {exc}".split("; params:")[0][:120])
                await tick(UPLOAD_RETRY_S)
        say("takeoff_mission", "splinegon: takeoff mission uploaded", items=len(items))
        while not (link.heartbeat is not None and link.heartbeat.armed):
            report["arm_attempts"] += 1
            try:
                await client.arm()
            except AUTOPILOT_ERRORS as exc:  # ActionError: refused until the EKF is ready
                report["refusals"].append(f"arm: {exc}".split("; params:")[0][:120])
                t_retry = time.monotonic() + RETRY_S
                while time.monotonic() < t_retry:
                    await tick()
                continue
            t_armed = time.monotonic() + RETRY_S
            while time.monotonic() < t_armed and not link.heartbeat.armed:
                await tick()
        say("armed", "splinegon: armed")
        started = False
        while not started:
            try:
                await client.start_mission()
                started = True
            except AUTOPILOT_ERRORS as exc:  # ActionError: refused until ready
                report["refusals"].append(f"mode: {exc}".split("; params:")[0][:120])
                await tick(RETRY_S)
        say("takeoff", "splinegon: taking off")
        while latest.height is None or latest.height < altitude - AIRBORNE_MARGIN_M:
            await tick()
            if link.heartbeat is not None and not link.heartbeat.armed:
                raise BringupError(f"disarmed during the takeoff; last texts {latest.texts[-5:]}")
        report["took_off"] = True
        say("airborne", "splinegon: airborne", height=latest.height)
        return report
    finally:
        latest.close()
