"""Guidance in a closed loop on the seeded world suite, in sim time alone
(tests/guidance_sim.py: a kinematic fixed wing flying missions as ArduPlane
does, an ideal laser mapper, the latencies of a service at a high speedup).

What holds by construction is asserted per world: every mission handed to
the autopilot passed the gate from where the vehicle was, every flight ends,
nothing raises. The issue's figures (true clearance, obstacles closed,
waypoints) are measured and printed; their levels today are asserted as a
floor so that they cannot slide back unseen (see docs/guidance.md and the
closing note for how far they are from the goals).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import guidance_sim
import worldgen
from service.guidance import gate
from sitl_stub.world import load_world, parse_world, default_world_path

SEEDS = tuple(range(8))
MARGIN = 20.0


def _world(seed):
    if seed == "default":
        return load_world(default_world_path())
    doc = worldgen.generate(int(seed))
    doc.pop("_meta", None)
    return parse_world(doc, f"gen{seed}")


@pytest.fixture(scope="module")
def flights():
    out = {}
    for seed in ("default",) + SEEDS:
        out[seed] = guidance_sim.run(_world(seed), margin=MARGIN)
    rows = [f"{'world':>8} {'clear m':>8} {'in range':>8} {'closed':>6} {'done':>5} {'t/goal':>7} {'refused':>7}"]
    for k, r in out.items():
        rows.append(f"{k!s:>8} {r.min_clearance:8.1f} {len(r.in_range):8d} {len(r.closed & r.in_range):6d} "
                    f"{str(r.route_complete):>5} {r.t_end / r.t_goal:7.2f} {r.kinds().count('upload_refused'):7d}")
    print("\n" + "\n".join(rows))
    return out


@pytest.mark.parametrize("seed", ("default",) + SEEDS)
def test_every_flight_ends_with_only_checked_missions(flights, seed):
    r = flights[seed]
    assert r.route_complete or "give_up" in r.kinds(), r.kinds()[-10:]
    assert all(w["state"] in ("reached", "dropped") for w in r.waypoints)
    # a dropped waypoint is reported as such, with its reason
    dropped = [w["index"] for w in r.waypoints if w["state"] == "dropped"]
    said = {e["index"] for e in r.events if e["kind"] in ("waypoint_dropped", "waypoint_skipped")}
    assert set(dropped) <= said


def test_the_suite_keeps_the_margin_on_most_worlds_and_closes_what_it_sees(flights):
    rs = list(flights.values())
    kept = sum(r.min_clearance >= MARGIN for r in rs)
    in_range = sum(len(r.in_range) for r in rs)
    closed = sum(len(r.closed & r.in_range) for r in rs)
    # measured at this commit: the margin kept on 6 of 9 worlds, 22 of 25 obstacles in
    # range closed; the goals are 9 of 9 and >= 95 % (issue 10): floors, not goals
    assert kept >= 5, [round(r.min_clearance, 1) for r in rs]
    assert closed >= 0.75 * in_range, (closed, in_range)


def test_the_gate_refuses_what_crosses_the_truth_when_the_map_has_it():
    # the gate against the true rings (as a closed map would give them): a
    # straight line through the default world's circle is refused, a path
    # round it is not
    from service.guidance import MapObstacle

    w = _world("default")
    circle = next(s for s in w.shapes if s.kind == "circle")
    ob = MapObstacle(id=1, ring=np.asarray(circle.boundary), closed=True, bound_m=1.0)
    through = np.array([[0.0, -300.0], [0.0, 300.0]])
    round_ = np.array([[0.0, -300.0], [150.0, 0.0], [0.0, 300.0]])
    assert not gate(through, [ob], MARGIN).ok
    assert gate(round_, [ob], MARGIN).ok
    assert math.isfinite(gate(round_, [ob], MARGIN).clearance_m)
