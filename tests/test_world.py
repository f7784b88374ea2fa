"""World files are the stub's only truth: they must load as docs/architecture.md says and fail loudly otherwise.

A bad file must name the field and the problem in one line and make
``splinegon sitl`` exit 2, before anything is written; the bundled worlds
must be usable by a fixed-wing (obstacles far enough apart to orbit).
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from sitl_stub.world import WorldError, default_world_path, load_world, parse_world
from stub_helpers import WORLDS

#: a fixed-wing orbits each obstacle at this standoff; neighbours must leave room for it (m)
ORBIT_GAP = 250.0
#: how far the default bean's dent lies inside its convex hull, at least (m, radius 50)
BEAN_MIN_DENT = 2.0

BASE = {
    "origin": {"lat": 51.6, "lon": -1.6, "alt": 100.0},
    "vehicle": {"start": [0.0, -400.0]},
}


def _doc(**over):
    d = {k: dict(v) for k, v in BASE.items()}
    for k, v in over.items():
        d[k] = v
    return d


def test_bundled_worlds_load_and_default_is_orbitable():
    for p in sorted(WORLDS.glob("*.toml")):
        w = load_world(p)
        assert w.shapes and len(w.origin) == 3
    w = load_world(default_world_path())
    kinds = {s.kind for s in w.shapes}
    assert {"circle", "ellipse", "superellipse", "bean"} <= kinds and len(w.shapes) >= 4
    assert math.isclose(w.vehicle.min_turn_radius, 47.18, abs_tol=0.05)
    assert np.hypot(*w.wind) > 0
    polys = [s.polygon() for s in w.shapes]
    for i in range(len(polys)):
        for j in range(i):
            assert polys[i].distance(polys[j]) >= ORBIT_GAP
    # the route runs near or through every obstacle (within laser range of its leg)
    from shapely.geometry import LineString
    route = LineString(np.vstack([w.vehicle.start, w.route]))
    for pg in polys:
        assert route.distance(pg) < w.sensors.laser.max_range


def test_headings_and_wind_follow_the_contract_conventions():
    w = parse_world(_doc(vehicle={"start": [0, -400], "heading_deg": 90.0}, wind={"speed": 3.0, "from_deg": 270.0}))
    assert math.isclose(w.vehicle.heading, 0.0, abs_tol=1e-12)      # compass 90 = east = ENU 0
    assert np.allclose(w.wind, (3.0, 0.0))                           # from the west blows east


@pytest.mark.parametrize("over, field, words", [
    ({"obstacle": [{"shape": "blob", "center": [0, 0]}]}, "obstacle[0].shape", "unknown shape"),
    ({"obstacle": [{"shape": "circle", "center": [0, 0], "radius": -5}]}, "obstacle[0].radius", "> 0"),
    ({"obstacle": [{"shape": "circle", "center": [0, 0], "radius": 0}]}, "obstacle[0].radius", "> 0"),
    ({"obstacle": [{"shape": "ellipse", "center": [0, 0], "semi_axes": [10, -1]}]}, "obstacle[0].semi_axes", "> 0"),
    ({"obstacle": [{"shape": "polygon", "points": [[0, 0], [10, 10], [10, 0], [0, 10]]}]},
     "obstacle[0]", "self-intersecting"),
    ({"obstacle": [{"shape": "circle", "center": [0, -400], "radius": 30}]}, "obstacle[0]", "under the start"),
    ({"obstacle": [{"shape": "circle", "center": [0, 0], "radius": 30},
                   {"shape": "circle", "center": [20, 0], "radius": 30}]}, "obstacle[1]", "overlaps"),
    ({"obstacle": [{"shape": "circle", "center": [0, 0], "radius": 30, "colour": "red"}]},
     "obstacle[0].colour", "unknown key"),
    ({"obstacle": [{"shape": "peanut", "center": [0, 0], "radius": 10, "separation": 30}]},
     "obstacle[0].separation", "merge"),
    ({"vehicle": {"start": [0, 0], "max_bank_deg": 0}}, "vehicle.max_bank_deg", "> 0"),
    ({"vehicle": {"heading_deg": 0}}, "vehicle.start", "missing"),
    ({"vehicle": {"start": [0, 0], "airspeed": "fast"}}, "vehicle.airspeed", "number"),
    ({"wind": {"speed": 30}}, "wind.speed", "airspeed"),
    ({"sensors": {"laser": {"sectors": 100}}}, "sensors.laser.sectors", "<= 72"),
    ({"sensors": {"laser": {"increment_deg": 10}}}, "sensors.laser.increment_deg", "360"),
    ({"mission": {"waypoints": [[0, 0], [1]]}}, "mission.waypoints[1]", "[x, y]"),
    ({"faults": {"gps_glitch": {"start": 10}}}, "faults.gps_glitch.duration", "missing"),
    ({"faults": {"packet_loss": 120}}, "faults.packet_loss", "<= 100"),
    ({"origin": {"lat": 95, "lon": 0, "alt": 0}}, "origin.lat", "<= 89"),
    ({"speed": 3}, "speed", "unknown key"),
    ({"sensors": {"imu": {"messages": ["IMU9000"]}}}, "sensors.imu.messages", "non-empty list"),
])
def test_bad_worlds_name_the_field(over, field, words):
    with pytest.raises(WorldError) as ei:
        parse_world(_doc(**over), source="w.toml")
    msg = str(ei.value)
    assert msg.startswith(f"w.toml: {field}: "), msg
    assert words in msg and "\n" not in msg


def test_faults_section_and_extension_shapes(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text("""
[origin]
lat = 1.0
lon = 2.0
alt = 3.0
[vehicle]
start = [0.0, -400.0]
[[obstacle]]
shape = "bean"
center = [0.0, 0.0]
radius = 50.0
[[obstacle]]
shape = "peanut"
center = [400.0, 0.0]
radius = 40.0
separation = 50.0
[faults]
packet_loss = 5.0
[faults.gps_glitch]
start = 10.0
duration = 5.0
offset = [30.0, 0.0]
[faults.reboot]
at = 100.0
[faults.endpoint."tcpin:127.0.0.1:5762"]
corruption = 2.0
""")
    w = load_world(p)
    assert [s.kind for s in w.shapes] == ["bean", "peanut"]
    assert w.faults.gps_glitch.active(12.0) and not w.faults.gps_glitch.active(15.0)
    assert w.faults.reboot_at == 100.0
    assert w.faults.for_endpoint("tcpin:127.0.0.1:5762") == (5.0, 2.0)
    assert w.faults.for_endpoint("tcpin:127.0.0.1:5760") == (5.0, 0.0)
    # the bean is concave: part of its boundary lies well inside its convex hull
    import shapely
    bean = w.shapes[0]
    depth = shapely.distance(bean.polygon().convex_hull.exterior, shapely.points(bean.boundary)).max()
    assert depth > BEAN_MIN_DENT


def test_sitl_with_a_bad_world_exits_2_with_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[origin]\nlat = 1\nlon = 2\nalt = 3\n[vehicle]\nstart = [0, 0]\n'
                 '[[obstacle]]\nshape = "circle"\ncenter = [0, 100]\nradius = -5\n')
    truth = tmp_path / "truth.csv"
    r = subprocess.run([sys.executable, "-m", "service", "sitl", "--world", str(p), "--truth", str(truth),
                        "--mavlink", "tcpin:127.0.0.1:0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "obstacle[0].radius" in lines[0] and "must be > 0" in lines[0]
    assert not truth.exists()
    r = subprocess.run([sys.executable, "-m", "service", "sitl", "--world", str(tmp_path / "none.toml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "service", "sitl", "--world", str(default_world_path()),
                        "--mavlink", "tcpin:127.0.0.1:notaport"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--mavlink" in r.stderr


def test_sitl_cli_runs_for_a_duration_and_writes_truth(tmp_path):
    truth = tmp_path / "truth.csv"
    r = subprocess.run([sys.executable, "-m", "service", "sitl", "--world", str(WORLDS / "calm.toml"),
                        "--mavlink", "tcpin:127.0.0.1:0", "--speedup", "50", "--duration", "4",
                        "--truth", str(truth)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = truth.read_text().splitlines()
    assert rows[0] == "t,x,y,heading,lat,lon"
    t, x, y, hdg, lat, lon = map(float, rows[1].split(","))
    assert (t, x, y) == (0.0, 0.0, -300.0) and math.isclose(hdg, math.pi / 2, abs_tol=1e-4)
    assert float(rows[-1].split(",")[0]) == pytest.approx(4.0, abs=0.11)
