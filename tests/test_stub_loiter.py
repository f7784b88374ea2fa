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
    it: a turn radius 1.3x the vehicle's least, an evasion circle 0.85x that)
    of the same entry from the far side stays within 20 m of what the stub
    flies over 25 s (the stub's old vector field: 80.7 m counter-clockwise,
    12.3 m clockwise; this law 16.3 and 9.0 m: the rest is the roll-in the
    model leaves out)."""
    p = VehicleParams(start=(2.7, 57.4), heading=1.21, airspeed=21.5, max_bank=math.radians(50.0))
    turn = 1.3 * p.min_turn_radius
    r = 0.85 * turn
    for cw in (False, True):
        tr = fly(p, (0.0, 0.0), r, cw, 25.0)
        pred = predict_loiter((2.7, 57.4, 1.21), 21.5, Loiter((0.0, 0.0), r, cw), TrackModel(turn_radius=turn),
                              21.5 * 25.0)
        line = LineString(pred)
        dev = max(line.distance(Point(x, y)) for _t, x, y in tr[::25])
        assert dev < 20.0, (cw, dev)
