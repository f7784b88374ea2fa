"""The seeded world suite (issue 10): ``splinegon demo`` on 8 generated worlds, held to the issue's goals.

The worlds (tests/worldgen.py) were picked so that together they hold every
shape kind (circle, ellipse, superellipse, rounded triangle and rectangle,
kidney, peanut, lobed and dented blob), two tight clusters (gaps under two
turn radii) and a waypoint inside an obstacle, with routes short enough for
a test. Each flies at the demo's default speedup; the figures come from
tests/world_score.py against the world's truth.

Per world: the true track keeps the margin from every true obstacle (and
never comes under half of it); every obstacle the flight passed within laser
range of is mapped, with mean boundary error <= 1.0 m and a ``bound_m``
covering >= 99 % of its true boundary; no spurious or duplicate map
obstacles; every reachable waypoint reached; the flight ends within 3x the
route's Dubins time at airspeed; no exception in any log. Over the suite:
>= 95 % of those obstacles closed.

    .venv/bin/python -m pytest -q tests/test_world_suite.py          # all 8 (a few minutes)
    .venv/bin/python -m pytest -q tests/test_world_suite.py -k 17     # one world
"""

from __future__ import annotations

import json

import pytest

import world_score
import worldgen

#: seeds of the test worlds: 4 rounded triangle with a waypoint inside it; 5 kidney + peanut, gap
#: 1.96 turn radii; 7 peanut; 8 kidney in 5.9 m/s wind; 12 lobed blob; 17 superellipse + circle;
#: 32 rounded rectangle; 37 ellipse + dented blob, gap 1.67 turn radii
SEEDS = (4, 5, 7, 8, 12, 17, 32, 37)

pytestmark = pytest.mark.e2e

_flights: dict = {}


def _sim_cap(world_path) -> float:
    """Sim-time cap of a test flight: the time goal twice over plus the service's start-up.

    The stub's clock runs from the demo's start; the service's start-up (a
    wall-time cost) took up to ~350 s of it at 20x on a loaded machine. A
    flight not done by the cap has failed its time goal already; the cap
    keeps eight worlds within a few minutes.
    """
    _length, budget = world_score.route_budget_s(world_path)
    return min(1200.0, 2.0 * budget + 500.0)


def _flight(seed: int, root) -> dict:
    if seed not in _flights:
        w = worldgen.write(seed, root / f"gen{seed:03d}.toml")
        out = root / f"out{seed:03d}"
        run = world_score.run_demo(w, out, max_sim_s=_sim_cap(w))
        r = world_score.score_world(w, out)
        r["run"] = run
        _flights[seed] = r
    return _flights[seed]


@pytest.fixture(scope="module")
def suite_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("world_suite")


def _brief(r: dict) -> str:
    keep = {k: r[k] for k in ("world", "min_clearance_m", "min_clearance_obstacle", "min_clearance_t",
                              "min_clearance_after_event", "flight_time_s", "time_budget_s", "flight_end",
                              "spurious", "duplicates", "out")}
    keep["obstacles"] = [{k: o[k] for k in ("kind", "in_range", "mapped", "closed", "mean_error_m", "coverage",
                                            "bound_m")} for o in r["obstacles"]]
    keep["waypoints"] = [{k: w[k] for k in ("reachable", "reached", "closest_m")} for w in r["waypoints"]]
    keep["exceptions"] = r["exceptions"][:5]
    keep["run"] = r["run"]
    return json.dumps(world_score.jsonable(keep), indent=1)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("seed", SEEDS)
def test_world(seed, suite_dir):
    r = _flight(seed, suite_dir)
    why = _brief(r)
    assert not r["run"]["timed_out"], f"the demo hung and was killed\n{why}"
    assert r["run"]["returncode"] == 0, f"demo exit status {r['run']['returncode']}\n{why}"
    assert not r["problems"], f"{r['problems']}\n{why}"
    assert not r["exceptions"], f"exceptions in the logs: {r['exceptions'][:5]}\n{why}"
    margin = r["margin_m"]
    assert r["min_clearance_m"] >= margin / 2, f"under half the margin ({margin} m)\n{why}"
    assert r["min_clearance_m"] >= margin, f"true clearance under the margin ({margin} m)\n{why}"
    seen = [o for o in r["obstacles"] if o["in_range"]]
    assert all(o["mapped"] for o in seen), f"an obstacle in laser range was not mapped\n{why}"
    assert all(o["mean_error_m"] <= world_score.MEAN_ERROR_GOAL_M for o in seen), \
        f"mean boundary error over {world_score.MEAN_ERROR_GOAL_M} m\n{why}"
    assert all(o["coverage"] >= world_score.COVERAGE_GOAL for o in seen), \
        f"bound_m covers under {world_score.COVERAGE_GOAL:.0%} of a true boundary\n{why}"
    assert not r["spurious"] and not r["duplicates"], f"spurious or duplicate map obstacles\n{why}"
    assert all(w["reached"] for w in r["waypoints"] if w["reachable"]), f"a reachable waypoint missed\n{why}"
    assert r["ends_in_time"], f"the flight did not end within 3x the route's Dubins time\n{why}"


@pytest.mark.timeout(3600)
def test_suite_closes_obstacles(suite_dir):
    """>= 95 % of the obstacles passed within laser range are closed, over all the test worlds."""
    results = [_flight(s, suite_dir) for s in SEEDS]
    t = world_score.totals(results)
    assert t["obstacles_in_range"] > 0
    assert t["closed"] >= world_score.CLOSED_GOAL * t["obstacles_in_range"], \
        (f"{t['closed']} of {t['obstacles_in_range']} closed",
         [(r["world"], [o["kind"] for o in r["obstacles"] if o["in_range"] and not o["closed"]]) for r in results])
