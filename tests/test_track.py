"""What the autopilot flies (service.guidance.track) and the gate built on it.

The case that made it: against ArduPlane at 5x an orbit re-plan sent the
vehicle to a waypoint behind it; the chords from the vehicle to that
waypoint kept the margin, but ArduPlane turned the shorter way, across the
obstacle beside it (true clearance -52 m).
"""

from __future__ import annotations

import math

import numpy as np

from service.guidance import GuidanceConfig, Guidance, MapObstacle, MissionPlan, Observation
from service.guidance.gate import gate
from service.guidance.track import TrackModel, flown_path, predict

R = 60.0
MODEL = TrackModel(turn_radius=R)


def circle(cx, cy, r, n=64):
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def test_a_line_ahead_is_flown_along_it():
    tr, passed = predict((0.0, 0.0, math.pi / 2), 22.0, [[0.0, 300.0], [0.0, 600.0]], MODEL)
    assert np.max(np.abs(tr[:, 0])) < 1.0
    assert passed >= 1


def test_a_waypoint_behind_is_reached_by_the_shorter_turn_at_the_turn_radius():
    # heading north; the waypoint is behind and a little to the left: a left turn
    tr, _ = predict((0.0, 0.0, math.pi / 2), 22.0, [[-20.0, -200.0]], MODEL)
    assert tr[:, 0].min() < -1.5 * R          # swept out to the left, about 2 R
    assert tr[:, 0].max() < 1.0               # never to the right
    # curvature never beyond the turn radius (3 m steps)
    d = np.diff(tr, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    assert np.max(np.abs(np.diff(h))) <= MODEL.step / R + 1e-6


def test_the_gate_sees_the_turn_that_the_chords_miss():
    # an obstacle to the left of a vehicle flying north, and a mission whose
    # first waypoint is behind it: the chord from the vehicle keeps 40 m, the
    # turn the autopilot makes to get there goes through the obstacle
    ob = MapObstacle(id=1, ring=circle(-90.0, 30.0, 30.0), closed=True, bound_m=0.5)
    pose = (0.0, 0.0, math.pi / 2)
    mission = MissionPlan(points=np.array([[-20.0, -200.0], [-20.0, -500.0]]))
    chords = np.vstack([[pose[:2]], mission.points])
    assert gate(chords, [ob], 20.0).ok
    flown = flown_path(pose, 22.0, mission, 0, MODEL)
    assert not gate(flown, [ob], 20.0).ok
    # and Guidance.check, the gate every upload passes, refuses it
    g = Guidance(GuidanceConfig(turn_radius=R, margin=20.0), route=[[0.0, 1000.0]])
    obs = Observation(t=0.0, pose=pose, velocity=(0.0, 22.0), obstacles=(ob,))
    assert not g.check(mission, obs).ok


def test_the_padding_keeps_the_autopilot_s_current_item_in_the_mission():
    from service.app import _padded
    from service.planning.mission import loiter_unlim, mission_items

    items = mission_items(np.array([[0.0, 0.0], [100.0, 0.0]]), (51.0, -1.0, 100.0), 100.0)
    items.append(loiter_unlim(len(items), 51.0, -1.0, 100.0, 80.0, True))
    out = _padded(items, current=9, old_count=0)
    assert len(out) == 15 and [it.seq for it in out] == list(range(15))
    assert all(it.command == items[-1].command and it.current == 0 for it in out[len(items):])
    assert len(_padded(items, current=2, old_count=0)) == 8      # what it may pass during the upload
    assert len(_padded(items, current=None, old_count=7)) == 8
    assert len(_padded(items, current=None, old_count=70)) == len(items) + 6


def test_a_hold_circle_off_its_start_is_entered_at_the_circle():
    """A hold (or an evasion) is its planned start, where the vehicle will be
    when the upload lands, and a loiter. Sent to the start of a circle two
    radii off, the autopilot flew on to it before turning back (seed 14 of
    the suite: 35 m straight on towards a sliver). Its loiter is the current
    item, and the gate predicts the turn from the vehicle's pose. A circle
    tangent at the start is flown from the start while that is ahead
    (ArduPlane's loiter capture on the tangent line first veers out), from
    the circle once it is behind (an upload that landed late)."""
    from service.guidance.types import Loiter

    g = Guidance(GuidanceConfig(turn_radius=R, margin=20.0), route=[[0.0, 1000.0]])
    pose = (0.0, 0.0, math.pi / 2)
    behind_left = Loiter(center=(-1.5 * R, -R), radius=R, clockwise=False)
    hold = MissionPlan(points=np.array([[0.0, 60.0]]), loiter=behind_left, kind="hold", reason="evade")
    assert g.entry_row(hold, pose) == 1
    at_loiter = flown_path(pose, 22.0, hold, 1, MODEL)
    via_start = flown_path(pose, 22.0, hold, 0, MODEL)
    assert at_loiter[:, 1].max() < via_start[:, 1].max() - 20.0      # turns back sooner
    tangent = MissionPlan(points=np.array([[0.0, 60.0]]), loiter=Loiter(center=(-R, 60.0), radius=R, clockwise=False),
                          kind="hold", reason="evade")
    assert g.entry_row(tangent, pose) == 0
    assert g.entry_row(tangent, (0.0, 80.0, math.pi / 2)) == 1     # landed late: not back to the start
    # a route's waypoints are still flown from the first one not passed
    route = MissionPlan(points=np.array([[0.0, 40.0], [0.0, 400.0]]), loiter=behind_left)
    assert g.entry_row(route, pose) == 0


def test_a_prediction_cut_to_a_length_is_the_start_of_the_whole_one():
    from service.guidance.types import Loiter

    mission = MissionPlan(points=np.array([[0.0, 40.0]]), kind="hold", reason="evade",
                          loiter=Loiter(center=(-2 * R, 40.0), radius=2 * R, clockwise=False))
    whole = flown_path((0.0, 0.0, math.pi / 2), 22.0, mission, 0, MODEL)
    cut = flown_path((0.0, 0.0, math.pi / 2), 22.0, mission, 0, MODEL, length=300.0)
    seg = np.hypot(*np.diff(cut, axis=0).T).sum()
    assert 290.0 <= seg <= 310.0 and len(cut) < len(whole)
    assert np.allclose(cut, whole[:len(cut)])
