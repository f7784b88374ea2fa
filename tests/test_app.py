"""``splinegon serve`` refuses bad input with a one-line error and exit status 2,
and its pure helpers (fence polygons, orbit circle, route from a .plan) do
what the loop relies on.

Bad input: a bad .plan, an unreachable MAVLink link, a bad zenoh config, a bad
URL. Each is run as the real console command in a subprocess.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from service.app import fence_polygon, FENCE_MAX_VERTICES

from conftest import free_port

#: wall s a refused start may take (imports, one TCP connect attempt)
REFUSE_S = 60


def serve(*args):
    return subprocess.run([sys.executable, "-m", "service", "serve", *args],
                          capture_output=True, text=True, timeout=REFUSE_S)


def _one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [x for x in r.stderr.strip().splitlines() if x.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("splinegon serve: error:")
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_plan_file(tmp_path):
    bad = tmp_path / "bad.plan"
    bad.write_text("{ this is not json")
    r = serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", "--plan", str(bad))
    _one_line_error(r, "bad.plan")
    r = serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", "--plan", str(tmp_path / "missing.plan"))
    _one_line_error(r, "missing.plan")


def test_unreachable_link():
    r = serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}")
    _one_line_error(r, "cannot open MAVLink link")


def test_bad_url_and_bad_zenoh_config(tmp_path):
    _one_line_error(serve("--mavlink", "nonsense"), "bad MAVLink URL")
    cfg = tmp_path / "z.json5"
    cfg.write_text("{ mode: 'peer', listen: ")
    _one_line_error(serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", "--zenoh-config", str(cfg)), "z.json5")


def test_bad_numbers():
    """A length, time or factor that is not a finite positive number is refused by name."""
    for flag, value in (("--vehicle-turn-radius", "-5"), ("--turn-radius", "0"), ("--margin", "nan"),
                        ("--laser-range", "inf")):
        _one_line_error(serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", flag, value), flag, "finite number")


def test_bad_state_file(tmp_path):
    (tmp_path / "state.json").write_text(json.dumps({"schema": "something/else"}))
    r = serve("--mavlink", f"tcp:127.0.0.1:{free_port()}", "--state-dir", str(tmp_path))
    _one_line_error(r, "state.json")


@pytest.mark.parametrize("margin", [5.0, 20.0, 40.0])
def test_fence_polygon_contains_the_inflated_obstacle(margin):
    # a concave ring (a bean-like dent) and a thin ellipse
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    bean = np.column_stack([(60 + 20 * np.cos(2 * t)) * np.cos(t), (60 + 20 * np.cos(2 * t)) * np.sin(t)])
    ellipse = np.column_stack([90 * np.cos(t), 20 * np.sin(t)])
    for ring in (bean, ellipse):
        fence = fence_polygon(ring, margin)
        assert 3 <= len(fence) <= FENCE_MAX_VERTICES
        inflated = Polygon(ring).buffer(margin)
        # every point within the margin of the obstacle is inside the fence
        assert Polygon(fence).buffer(1e-6).contains(inflated)
        assert not Polygon(fence).contains(Point(0, 0).buffer(1000))


def test_serve_flies_the_track_model_at_the_vehicles_own_turn_radius():
    """``serve --vehicle-turn-radius``: the tightest turn guidance predicts the
    autopilot flies (the bank limit), apart from the planning radius; by
    default the planning radius over PLANNING_TURN_FACTOR."""
    from service.app import Service, config_from_args
    from service.cli import build_parser
    from service.guidance.types import PLANNING_TURN_FACTOR

    p = build_parser()
    for extra, want in ((["--vehicle-turn-radius", "38"], 38.0), ([], 65.0 / PLANNING_TURN_FACTOR)):
        cfg = config_from_args(p.parse_args(["serve", "--mavlink", "tcp:127.0.0.1:5760", "--turn-radius", "65",
                                             *extra]))
        svc = Service(cfg)
        svc.route = np.array([[0.0, 500.0]])
        svc._make_guidance()
        assert svc.guidance.cfg.turn_radius == 65.0
        assert svc.guidance.track_model.turn_radius == pytest.approx(want)
