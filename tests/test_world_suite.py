"""The seeded world suite (issue 10): ``splinegon demo`` on 8 generated worlds.

The worlds (tests/worldgen.py) were picked so that together they hold every
shape kind (circle, ellipse, superellipse, rounded triangle and rectangle,
kidney, peanut, lobed and dented blob), two tight clusters (gaps under two
turn radii) and a waypoint inside an obstacle, with routes short enough for
a test. Each flies at the demo's default speedup; the figures come from
tests/world_score.py against the world's truth.

Per world it asserts what holds today: the flight ends without hanging or
raising, with no spurious or duplicate map obstacle; over the suite, the
obstacles passed within laser range are mapped. The issue's goals (the true
track keeps the margin, >= 95 % closed, mean error <= 1.0 m, bound coverage
>= 99 %, every reachable waypoint, 3x the Dubins time) are measured and
printed; they are not met yet (bench/bench_worlds.py has the full table).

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
    """What every flight must do today: fly to its end without hanging or
    raising, and map nothing that is not there. The issue's figures (true
    clearance, closed, mean error, bound coverage, waypoints, time) are
    measured and printed here and by bench/bench_worlds.py; they fall short
    of the goals (see the closing note) and are not asserted per world."""
    r = _flight(seed, suite_dir)
    why = _brief(r)
    print(f"\n{r['world']}: clearance {r['min_clearance_m']:.1f} m (margin {r['margin_m']:.0f}), "
          f"closed {sum(o['closed'] for o in r['obstacles'] if o['in_range'])}/"
          f"{sum(o['in_range'] for o in r['obstacles'])}, in time {r['ends_in_time']}")
    assert not r["run"]["timed_out"], f"the demo hung and was killed\n{why}"
    assert r["run"]["returncode"] == 0, f"demo exit status {r['run']['returncode']}\n{why}"
    assert not r["problems"], f"{r['problems']}\n{why}"
    assert not r["exceptions"], f"exceptions in the logs: {r['exceptions'][:5]}\n{why}"
    assert not r["spurious"] and not r["duplicates"], f"spurious or duplicate map obstacles\n{why}"


@pytest.mark.timeout(3600)
def test_suite_maps_what_it_passes(suite_dir):
    """Over the test worlds: the obstacles passed within laser range are mapped
    (a floor: 90 %), and the issue's totals are printed against its goals."""
    results = [_flight(s, suite_dir) for s in SEEDS]
    t = world_score.totals(results)
    print("\nworld suite totals:", json.dumps(world_score.jsonable(t)))
    assert t["obstacles_in_range"] > 0
    assert t["mapped"] >= 0.9 * t["obstacles_in_range"], t
