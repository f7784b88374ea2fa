"""What the aircraft is asked to fly: the flight modes, arming, home and the mission executor.

As ArduPlane does it for what the stub implements:

- MANUAL/STABILIZE/FBWA/FBWB/CRUISE/ACRO/TRAINING/AUTOTUNE fly wings level
  (no pilot); CIRCLE/LOITER/TAKEOFF orbit where the mode was entered; RTL
  orbits home; GUIDED orbits the guided point; AUTO flies the mission.
- AUTO flies NAV_WAYPOINT (acceptance radius param2, else WP_RADIUS, or
  passing the finish line), LOITER_UNLIM, LOITER_TURNS, LOITER_TIME,
  LOITER_TO_ALT, RTL, LAND (circles the point: the stub never lands),
  TAKEOFF (already airborne: done at once) and DO_JUMP; other DO_ and
  CONDITION_ items are skipped. After the last item it orbits the last
  waypoint (the issue asks for loiter there; real ArduPlane switches to RTL,
  which it does when strict).

Positions are ENU metres from the world's origin; the guidance returns a bank
command in radians.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub import telemetry
from sitl_stub.mission_protocol import GLOBAL_FRAMES, Item
from sitl_stub.modes import ORBIT_MODES, PlaneMode, plane_mode
from sitl_stub.vehicle import l1_line, l1_loiter, wrap_pi

__all__ = ["Navigator", "NavTarget", "LOITER_CAPTURE_M"]

M = mavlink

#: an orbit counts as captured (turns and time start) within this of its circle (m)
LOITER_CAPTURE_M = 10.0
#: a mission loiter not yet captured is flown to as a waypoint (the line from
#: the previous one to its centre) while more than this many radii from its
#: centre: ArduPlane's Plane::update_loiter with crosstrack on (in AUTO; it
#: does so in GUIDED too, where the stub's orbit has no previous waypoint)
LOITER_LINE_RADII = 3.0
#: the mission items the executor flies; any other is passed over
NAV_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS,
                M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND,
                M.MAV_CMD_NAV_LOITER_TO_ALT)
#: the items whose position the aircraft circles once the mission is done
LAST_POINT_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM,
                       M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TIME)


class NavTarget:
    """What the guidance is doing: a line to a point, or an orbit (ENU m)."""

    def __init__(self, kind, point, a=None, radius=0.0, clockwise=True, accept=0.0,
                 turns=0.0, time_s=0.0, seq=None):
        self.kind = kind              # "line" | "orbit" | "level"
        self.point = point            # ENU (x, y): line end or orbit centre
        self.a = a                    # line start
        self.radius = radius          # m
        self.clockwise = clockwise
        self.accept = accept          # m (-1: an orbit that ends by turns, time or capture)
        self.turns = turns            # LOITER_TURNS target (0: unlimited, -1: once captured)
        self.time_s = time_s          # LOITER_TIME target (s)
        self.seq = seq                # the mission item flown, None outside AUTO
        self.captured = False
        self.swept = 0.0              # rad flown round the circle since capture
        self.last_angle = None
        self.t_captured = None        # sim s
        self.last_nu = None           # the loiter capture's angle a step before (rad)


class Navigator:
    """Flight mode, arming, home and the mission executor of one aircraft.

    ``mission`` is the flight plan's store (``.items``, item 0 home);
    ``to_geo(x, y, up)`` / ``to_enu(lat, lon)`` convert ENU m to and from
    degrees; ``broadcast(msg)`` sends to every link; ``clock`` is the
    autopilot's sim clock. ``params`` is the autopilot's parameter table,
    read live (WP_RADIUS, WP_LOITER_RAD, RTL_RADIUS, NAVL1_*).
    """

    def __init__(self, vehicle, vehicle_params, params: dict, mission, home, to_geo, to_enu,
                 mav, broadcast, clock, armed: bool = True, strict: bool = False):
        self.vehicle = vehicle
        self.vp = vehicle_params
        self.params = params
        self.mission = mission
        self.to_geo = to_geo
        self.to_enu = to_enu
        self.mav = mav
        self.broadcast = broadcast
        self.clock = clock
        #: strict: RTL at the mission's end, as ArduPlane does
        self.strict = strict
        self.armed = armed
        self.mode = PlaneMode.LOITER
        self.set_home(home)
        self.current = 0
        self.mission_state = M.MISSION_STATE_NO_MISSION
        self.jump_counts = {}
        self.nav: NavTarget | None = None
        self.guided_point = None
        self._last_nav_rtl = False
        #: (seq, sim t) of every MISSION_ITEM_REACHED sent, for tests and the demo
        self.reached_log = []
        self.enter_orbit_here()
        self.update_mission_state()

    @property
    def items(self) -> list[Item]:
        """The stored flight plan (read through: an upload replaces the list)."""
        return self.mission.items

    def set_home(self, xy) -> None:
        """Home (ENU m), where RTL goes; ``home_geo`` is its (lat, lon deg, alt m AMSL)."""
        self.home = xy
        self.home_geo = self.to_geo(*xy, 0.0)

    def statustext(self, text: str) -> None:
        """Broadcast an INFO STATUSTEXT."""
        self.broadcast(telemetry.statustext(self.mav, text))

    # -- modes ---------------------------------------------------------------
    def loiter_radius(self) -> float:
        """WP_LOITER_RAD, never tighter than the aircraft can turn (m)."""
        return max(float(self.params["WP_LOITER_RAD"][0]), self.vp.min_turn_radius)

    def _rtl_radius(self) -> float:
        r = float(self.params["RTL_RADIUS"][0])
        return max(abs(r) if r else self.loiter_radius(), self.vp.min_turn_radius)

    def enter_orbit_here(self, clockwise: bool = True) -> None:
        """Orbit through the current position, tangent to the current heading."""
        s = self.vehicle.s
        r = self.loiter_radius()
        sgn = 1.0 if clockwise else -1.0
        # the centre lies to the right of the heading for a clockwise orbit
        c = (s.x + sgn * r * math.sin(s.psi), s.y - sgn * r * math.cos(s.psi))
        self.nav = NavTarget("orbit", c, radius=r, clockwise=clockwise)

    def set_mode(self, number: int, announce: bool = False) -> bool:
        """Switch to an ArduPlane custom mode number; False if it is not one we fly.

        A change is announced ("Mode X"); ``announce`` says it even when the mode stays.
        """
        mode = plane_mode(number)
        if mode is None:
            return False
        old = self.mode
        self.mode = mode
        if mode == PlaneMode.AUTO:
            if self.current < 1 or self.current >= len(self.items):
                self.current = 1
            self._start_item(self.current)
        elif mode == PlaneMode.RTL:
            self.nav = NavTarget("orbit", self.home, radius=self._rtl_radius(), clockwise=True)
        elif mode == PlaneMode.GUIDED:
            if self.guided_point is None:
                self.enter_orbit_here()
            else:
                self.nav = NavTarget("orbit", self.guided_point, radius=self.loiter_radius())
        elif mode in ORBIT_MODES:
            if old != mode or self.nav is None or self.nav.kind != "orbit":
                self.enter_orbit_here()
        else:   # WINGS_LEVEL_MODES
            self.nav = NavTarget("level", None)
        self.update_mission_state()
        if old != mode or announce:
            self.statustext(f"Mode {mode.name}")
        return True

    def go_to(self, xy) -> None:
        """GUIDED, orbiting ``xy`` (ENU m); announced even if already GUIDED (a new point)."""
        self.guided_point = xy
        self.set_mode(PlaneMode.GUIDED, announce=True)

    def guided_item(self, it: Item) -> None:
        """A guided-mode mission item (MISSION_ITEM with current 2): orbit its position."""
        self.go_to(self.item_xy(it))

    def reboot(self) -> None:
        """The state a fresh boot starts in: LOITER, disarmed, mission kept but not started."""
        self.mode = PlaneMode.LOITER
        self.armed = False
        self.current = 0
        self.jump_counts = {}
        self.mission_state = M.MISSION_STATE_NOT_STARTED
        self.enter_orbit_here()
        self.update_mission_state()

    # -- the mission -----------------------------------------------------------
    def item_xy(self, it: Item) -> tuple[float, float]:
        """ENU (x, y) m of an item; "here" for lat/lon 0,0 (as ArduPilot reads it) and local frames."""
        if it.frame in GLOBAL_FRAMES:
            if it.x == 0 and it.y == 0:
                return (self.vehicle.s.x, self.vehicle.s.y)
            return self.to_enu(it.x / 1e7, it.y / 1e7)
        return (self.vehicle.s.x, self.vehicle.s.y)

    def start_mission(self, first: float) -> bool:
        """MAV_CMD_MISSION_START: AUTO from item ``first`` (param1; < 1: item 1); False without a mission."""
        if len(self.items) <= 1:
            return False
        first = int(first) if first >= 1 else 1
        self.current = min(first, len(self.items) - 1)
        self.mission_state = M.MISSION_STATE_ACTIVE
        self.set_mode(PlaneMode.AUTO)
        return True

    def set_current(self, seq: int) -> bool:
        """Make item ``seq`` the current one (flown at once in AUTO); False if there is none."""
        if not 0 <= seq < len(self.items):
            return False
        self.current = max(seq, 1)
        self.jump_counts = {}
        if self.mission_state == M.MISSION_STATE_COMPLETE:
            self.mission_state = M.MISSION_STATE_ACTIVE if self.mode == PlaneMode.AUTO else \
                M.MISSION_STATE_PAUSED
        if self.mode == PlaneMode.AUTO:
            self._start_item(self.current)
        self.update_mission_state()
        self.broadcast(self.mission_current_msg())
        return True

    def mission_stored(self) -> None:
        """A new plan was uploaded: keep the current item if it still exists, fly on in AUTO."""
        self.jump_counts = {}
        n = len(self.items)
        if n <= 1:
            self.current = 0
            self.mission_state = M.MISSION_STATE_NO_MISSION
            if self.mode == PlaneMode.AUTO:
                self.enter_orbit_here()
        else:
            if not 1 <= self.current < n:
                self.current = 1
            if self.mission_state in (M.MISSION_STATE_COMPLETE, M.MISSION_STATE_NO_MISSION):
                self.mission_state = M.MISSION_STATE_NOT_STARTED
            if self.mode == PlaneMode.AUTO:
                # accepted while flying: carry on with the current item of the new mission
                self.mission_state = M.MISSION_STATE_ACTIVE
                self._start_item(self.current)
            self.update_mission_state()
        self.statustext("Flight plan received")
        self.broadcast(self.mission_current_msg())

    def mission_cleared(self) -> None:
        """The plan was cleared: nothing to fly, AUTO circles where it is."""
        self.current = 0
        self.mission_state = M.MISSION_STATE_NO_MISSION
        if self.mode == PlaneMode.AUTO:
            self.enter_orbit_here()

    def _start_item(self, seq: int, from_here: bool = True) -> None:
        """Make item ``seq`` the active one; skips DO_ items and follows DO_JUMP."""
        items = self.items
        hops = 0
        while True:
            hops += 1
            if seq >= len(items) or hops > len(items) + 2:
                self._mission_complete()
                return
            it = items[seq]
            c = it.command
            if c == M.MAV_CMD_DO_JUMP:
                target, repeat = int(it.param1), int(it.param2)
                done = self.jump_counts.get(seq, 0)
                if repeat < 0 or done < repeat:
                    self.jump_counts[seq] = done + 1
                    seq = max(1, target)
                else:
                    seq += 1
                continue
            if c == M.MAV_CMD_NAV_TAKEOFF:
                self._reached(seq)
                seq += 1
                continue
            if c in NAV_COMMANDS:
                break
            seq += 1   # DO_ / CONDITION_ / unknown: nothing to fly
        self.current = seq
        self._last_nav_rtl = c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH
        s = self.vehicle.s
        here = (s.x, s.y)
        # a leg follows on from the last one's end, so that the track stays on the plan's lines
        prev = self.nav.point if (self.nav is not None and self.nav.kind == "line" and not from_here) else here
        if c == M.MAV_CMD_NAV_WAYPOINT:
            acc = it.param2 if it.param2 > 0 else float(self.params["WP_RADIUS"][0])
            self.nav = NavTarget("line", self.item_xy(it), a=prev, accept=acc, seq=seq)
        elif c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.nav = NavTarget("orbit", self.home, a=prev, radius=self._rtl_radius(), seq=seq, turns=-1)
        else:
            r = it.param3 if c != M.MAV_CMD_NAV_LOITER_TO_ALT else it.param2
            rad = max(abs(r) if r else self.loiter_radius(), self.vp.min_turn_radius)
            turns = it.param1 if c == M.MAV_CMD_NAV_LOITER_TURNS else 0.0
            tsec = it.param1 if c == M.MAV_CMD_NAV_LOITER_TIME else 0.0
            self.nav = NavTarget("orbit", self.item_xy(it), a=prev, radius=rad, clockwise=(r >= 0),
                                 turns=turns, time_s=tsec, seq=seq)
            if c in (M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_TO_ALT):
                self.nav.accept = -1.0   # finishes by turns/time/capture, see _orbit_done
                if c == M.MAV_CMD_NAV_LOITER_TO_ALT:
                    self.nav.turns = -1
        self.update_mission_state()
        self.broadcast(self.mission_current_msg())

    def _mission_complete(self) -> None:
        items = self.items
        last = None
        for it in reversed(items[1:]):
            if it.command in LAST_POINT_COMMANDS:
                last = self.item_xy(it)
                break
        if self._last_nav_rtl:
            last = self.home
        self.current = max(len(items) - 1, 0)
        if last is None:
            self.enter_orbit_here()
        else:
            self.nav = NavTarget("orbit", last, radius=self.loiter_radius())
        self.mission_state = M.MISSION_STATE_COMPLETE
        self.broadcast(self.mission_current_msg())
        if self.strict and self.mode == PlaneMode.AUTO:
            self.set_mode(PlaneMode.RTL)      # ArduPlane at the end of its mission

    def _reached(self, seq: int) -> None:
        self.reached_log.append((seq, self.clock.t))
        self.broadcast(self.mav.mission_item_reached_encode(seq))

    def update_mission_state(self) -> None:
        """MISSION_CURRENT's mission_state from the mode, the plan and the current item."""
        if self.mission_state == M.MISSION_STATE_COMPLETE and self.mode == PlaneMode.AUTO:
            return
        n = len(self.items)
        if n <= 1:
            self.mission_state = M.MISSION_STATE_NO_MISSION
        elif self.mode == PlaneMode.AUTO:
            self.mission_state = M.MISSION_STATE_ACTIVE
        elif self.current > 1:
            self.mission_state = M.MISSION_STATE_PAUSED
        else:
            self.mission_state = M.MISSION_STATE_NOT_STARTED

    def mission_current_msg(self):
        """MISSION_CURRENT of the executor's state."""
        return telemetry.mission_current(self.mav, self.current, len(self.items), self.mission_state,
                                         self.mode == PlaneMode.AUTO)

    # -- guidance --------------------------------------------------------------
    def guidance(self) -> float:
        """Bank command (rad) for this step; advances the mission when an item is done."""
        s = self.vehicle.s
        pos, vel = (s.x, s.y), self.vehicle.velocity
        nav = self.nav
        if nav is None or nav.kind == "level":
            return 0.0
        flying_mission = self.mode == PlaneMode.AUTO and self.armed and nav.seq is not None
        if nav.kind == "line":
            a_lat, _ = l1_line(pos, vel, nav.a, nav.point, float(self.params["NAVL1_PERIOD"][0]),
                               float(self.params["NAVL1_DAMPING"][0]))
            if flying_mission:
                dx, dy = nav.point[0] - pos[0], nav.point[1] - pos[1]
                ux, uy = nav.point[0] - nav.a[0], nav.point[1] - nav.a[1]
                passed = (ux * dx + uy * dy) <= 0 and math.hypot(ux, uy) > 1e-6
                if math.hypot(dx, dy) <= nav.accept or passed:
                    seq = nav.seq
                    self._reached(seq)
                    self._start_item(seq + 1, from_here=False)
            return self.vehicle.bank_for(a_lat)
        if (flying_mission and not nav.captured and nav.a is not None
                and math.hypot(pos[0] - nav.point[0], pos[1] - nav.point[1]) > LOITER_LINE_RADII * nav.radius):
            a_lat, _ = l1_line(pos, vel, nav.a, nav.point, float(self.params["NAVL1_PERIOD"][0]),
                               float(self.params["NAVL1_DAMPING"][0]))
            return self.vehicle.bank_for(a_lat)
        a_lat, e, nav.last_nu = l1_loiter(pos, vel, s.psi, nav.point, nav.radius, nav.clockwise,
                                          float(self.params["NAVL1_PERIOD"][0]),
                                          float(self.params["NAVL1_DAMPING"][0]), nav.last_nu)
        if flying_mission and self._orbit_done(nav, e, pos):
            seq = nav.seq
            self._reached(seq)
            self._start_item(seq + 1, from_here=True)
        return self.vehicle.bank_for(a_lat)

    def _orbit_done(self, nav: NavTarget, e: float, pos) -> bool:
        if abs(e) > LOITER_CAPTURE_M and not nav.captured:
            return False
        ang = math.atan2(pos[1] - nav.point[1], pos[0] - nav.point[0])
        if not nav.captured:
            nav.captured, nav.last_angle, nav.t_captured = True, ang, self.clock.t
            if nav.turns == -1:
                return True       # RTL / LOITER_TO_ALT: done once on the circle
            return False
        nav.swept += abs(wrap_pi(ang - nav.last_angle))
        nav.last_angle = ang
        if nav.turns > 0:
            return nav.swept >= 2 * math.pi * nav.turns
        if nav.time_s > 0:
            return self.clock.t - nav.t_captured >= nav.time_s
        return False      # LOITER_UNLIM
