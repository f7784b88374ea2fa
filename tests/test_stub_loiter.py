"""The stub's loiter law is ArduPlane's (AP_L1_Control::update_loiter): the
L1 capture toward the centre until the circle's own demand turns harder in
the loiter's sense. Heading away from a circle behind it, ArduPlane turns the
shorter way round to the centre, whichever sense the circle is flown in; the
stub's earlier vector field turned in the circle's sense, and the service's
track model (which follows ArduPlane) then mispredicted every hold entered
from the far side (seed 28 of the world suite: the predicted right turn was
flown as a left one, 60 m on toward the obstacle). Pure: the stub's own
vehicle and law, stepped at its rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from service.guidance.track import TrackModel, predict_loiter
from service.guidance.types import Loiter
from sitl_stub.vehicle import FixedWing, l1_loiter
from sitl_stub.world import VehicleParams

DT = 0.02


def fly(params: VehicleParams, center, radius: float, clockwise: bool, seconds: float, wind=(0.0, 0.0)):
    """The stub's vehicle under its loiter law: (N, 3) t, x, y."""
    v = FixedWing(params, wind)
    last = None
    out = []
    for k in range(int(seconds / DT)):
        a, _e, last = l1_loiter((v.s.x, v.s.y), v.velocity, v.s.psi, center, radius, clockwise, last_nu=last)
        v.step(DT, v.bank_for(a))
        out.append((k * DT, v.s.x, v.s.y))
    return np.asarray(out)


@pytest.mark.parametrize("clockwise", [False, True])
def test_heading_away_from_a_circle_behind_it_turns_the_shorter_way(clockwise):
    # 57 m north of the centre, heading 69 deg: the centre lies 156 deg to the right
    p = VehicleParams(start=(2.7, 57.4), heading=1.21, airspeed=21.5, max_bank=math.radians(50.0))
    tr = fly(p, (0.0, 0.0), 1.3 * p.min_turn_radius, clockwise, 6.0)
    h = np.unwrap(np.arctan2(np.diff(tr[:, 2]), np.diff(tr[:, 1])))
    assert h[-1] < h[0] - 1.0                    # a right (clockwise) turn, either sense


@pytest.mark.parametrize("clockwise", [False, True])
@pytest.mark.parametrize("start, heading", [((0.0, 150.0), 0.0), ((120.0, -40.0), 2.5), ((10.0, 70.0), 1.2)])
def test_the_circle_is_captured_in_its_sense_and_held(start, heading, clockwise):
    p = VehicleParams(start=start, heading=heading, airspeed=20.0, max_bank=math.radians(45.0))
    r = 1.5 * p.min_turn_radius
    tr = fly(p, (0.0, 0.0), r, clockwise, 150.0)
    late = tr[tr[:, 0] > 90.0]
    d = np.hypot(late[:, 1], late[:, 2])
    assert np.all(np.abs(d - r) < 3.0)
    turn = np.median(np.diff(np.unwrap(np.arctan2(late[:, 2], late[:, 1]))))
    assert (turn < 0) == clockwise


def test_the_track_model_predicts_the_stubs_loiter_entry():
    """The service's prediction (service.guidance.track, as guidance builds
    it: banked to the vehicle's tightest turn, its roll lagging) of an entry
    from the far side onto an evasion circle (0.85x the 1.3x planning
    radius) stays within a few metres of what the stub flies over 25 s. The
    stub's old vector field: 80.7 m off counter-clockwise; the model banked
    only to the planning radius, without the roll: 16.3 m."""
    p = VehicleParams(start=(2.7, 57.4), heading=1.21, airspeed=21.5, max_bank=math.radians(50.0))
    r = 0.85 * 1.3 * p.min_turn_radius
    for cw in (False, True):
        tr = fly(p, (0.0, 0.0), r, cw, 25.0)
        pred = predict_loiter((2.7, 57.4, 1.21), 21.5, Loiter((0.0, 0.0), r, cw),
                              TrackModel(turn_radius=p.min_turn_radius), 21.5 * 25.0)
        line = LineString(pred)
        dev = max(line.distance(Point(x, y)) for _t, x, y in tr[::25])
        assert dev < 6.0, (cw, dev)


def test_the_track_model_predicts_the_stubs_waypoint_intercepts():
    """The same for the L1 line law: from 60 random headings and lines, the
    stub's track over 12 s within 4 m of the prediction on 9 in 10 (banked
    only to the 1.3x planning radius, without the roll: 35 m)."""
    from service.guidance.track import predict
    from sitl_stub.vehicle import l1_line

    rng = np.random.default_rng(2)
    devs = []
    for _k in range(60):
        va, bank, hd = rng.uniform(17, 23), math.radians(rng.uniform(40, 52)), rng.uniform(-math.pi, math.pi)
        p = VehicleParams(start=(0.0, 0.0), heading=hd, airspeed=va, max_bank=bank)
        a, b = (0.0, 0.0), (rng.uniform(150, 400), rng.uniform(-200, 200))
        v = FixedWing(p, (0.0, 0.0))
        tr = []
        for _i in range(int(12.0 / DT)):
            acc, _xt = l1_line((v.s.x, v.s.y), v.velocity, a, b)
            v.step(DT, v.bank_for(acc))
            tr.append((v.s.x, v.s.y))
        model = TrackModel(turn_radius=p.min_turn_radius, horizon_min_m=va * 12.0, horizon_radii=0.1, acceptance=1.0)
        pred, _j = predict((0.0, 0.0, hd), va, np.array([b]), model, prev=a)
        line = LineString(pred)
        devs.append(max(line.distance(Point(x, y)) for x, y in tr[::10]))
    assert np.percentile(devs, 90) < 4.0, np.percentile(devs, 90)



def _far_loiter_flight(line_radii: float, seconds: float = 60.0):
    """The stub's autopilot in AUTO, heading north-ish, sent to a loiter
    1500 m off to its right: (N, 2) its track from the start (x, y, heading),
    the loiter's centre and radius (ENU m)."""
    import sitl_stub.navigator as nav_mod
    from pymavlink.dialects.v20 import ardupilotmega as M

    from sitl_stub.autopilot import Autopilot
    from sitl_stub.mission_protocol import Item
    from sitl_stub.modes import PlaneMode
    from stub_helpers import world

    ap = Autopilot(world(), np.random.default_rng(0), lambda _m: None)
    s = ap.vehicle.s
    start = (s.x, s.y, s.psi)
    centre = (s.x + 1500.0 * math.sin(s.psi), s.y - 1500.0 * math.cos(s.psi))
    r = 1.2 * ap.w.vehicle.min_turn_radius

    def item(seq, cmd, xy, p3=0.0):
        lat, lon, _ = ap.to_geo(*xy)
        return Item(seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, 0.0, 0.0, p3, 0.0,
                    int(round(lat * 1e7)), int(round(lon * 1e7)), 100.0)

    ap.missions.mission.items = [item(0, M.MAV_CMD_NAV_WAYPOINT, (s.x, s.y)),
                                 item(1, M.MAV_CMD_NAV_LOITER_UNLIM, centre, r)]
    old, nav_mod.LOITER_LINE_RADII = nav_mod.LOITER_LINE_RADII, line_radii
    try:
        ap.navigator.set_mode(int(PlaneMode.AUTO))
        ap.navigator.set_current(1)
        out, t = [], 0.0
        for _k in range(int(seconds / DT)):
            t += DT
            ap.step(t, DT)
            out.append((ap.vehicle.s.x, ap.vehicle.s.y))
    finally:
        nav_mod.LOITER_LINE_RADII = old
    return np.asarray(out), start, centre, r


def test_a_far_loiter_is_flown_to_as_a_waypoint_until_three_radii_off_and_the_model_says_so():
    """ArduPlane's Plane::update_loiter: a mission loiter never yet reached,
    more than three radii from its centre, is flown to along the line from the
    previous waypoint (here: where it was made current) to the centre, not by
    the circle's capture, which heads for the centre from wherever the turn
    ends. The stub does so, and the service's track model predicts it."""
    from service.guidance.track import flown_path
    from service.guidance.types import MissionPlan
    from stub_helpers import world

    def off_line(tr, start, centre, r):
        line = LineString([start[:2], centre])
        d = np.hypot(tr[:, 0] - centre[0], tr[:, 1] - centre[1])
        leg = (np.arange(len(tr)) > int(30.0 / DT)) & (d > 3.5 * r)
        assert leg.sum() > 100
        return max(line.distance(Point(*p)) for p in tr[leg][::10])

    tr, start, centre, r = _far_loiter_flight(3.0)
    assert off_line(tr, start, centre, r) < 3.0
    tr0, *_ = _far_loiter_flight(1e9)                     # the capture alone: off the line
    assert off_line(tr0, start, centre, r) > 10.0
    w = world()
    vp = w.vehicle
    mission = MissionPlan(kind="hold", points=np.zeros((0, 2)), loiter=Loiter(centre, r, True))
    model = TrackModel(turn_radius=vp.min_turn_radius, wind=tuple(w.wind), airspeed=vp.airspeed)
    pred = flown_path(start, vp.airspeed, mission, 0, model, length=(vp.airspeed + 3.0) * 60.0)
    pl = LineString(pred)
    dev = max(pl.distance(Point(*p)) for p in tr[::25])
    assert dev < 6.0, dev
