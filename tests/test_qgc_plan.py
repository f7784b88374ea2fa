"""QGroundControl .plan files: written so QGC would load them, read back identical, bad ones refused.

Why: the demo's ``mission.plan`` (the last uploaded mission with the mapped
obstacles as exclusion geofences) is opened in QGroundControl, and
``splinegon serve --plan`` reads the operator's route from one. The
document must have the keys and versions of QGC's plan format (developer
guide, "Plan File Format"), survive a write/read round trip exactly, read a
plan as QGC writes it (float frames, null params), and refuse malformed
files with a ValueError that names the problem (the CLI turns it into exit
status 2).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from service.planning import mission_items, plan_document, read_plan, write_plan

ORIGIN = (51.6044, -1.6375, 100.0)


def _items(home=None):
    pts = np.array([[0.0, 300.0], [250.0, 420.0], [500.0, 600.0]])
    return mission_items(pts, ORIGIN, 80.0, acceptance_radius=15.0, home=home)


def _fences():
    th = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    return [np.column_stack([60 * np.cos(th), 200 + 60 * np.sin(th)]),
            np.array([[300.0, 380.0], [380.0, 380.0], [340.0, 450.0]])]


def test_document_has_qgc_keys(tmp_path):
    doc = plan_document(_items(), ORIGIN, _fences())
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and doc["groundStation"] == "QGroundControl"
    m = doc["mission"]
    assert m["version"] == 2 and m["firmwareType"] == 3 and m["vehicleType"] == 1
    assert len(m["plannedHomePosition"]) == 3 and m["cruiseSpeed"] > 0 and "hoverSpeed" in m
    for k, it in enumerate(m["items"]):
        assert set(it) >= {"autoContinue", "command", "doJumpId", "frame", "params", "type",
                           "AMSLAltAboveTerrain", "Altitude", "AltitudeMode"}
        assert it["type"] == "SimpleItem" and it["doJumpId"] == k + 1 and len(it["params"]) == 7
        assert it["frame"] == 3 and it["command"] == 16 and it["AltitudeMode"] == 1
    gf = doc["geoFence"]
    assert gf["version"] == 2 and gf["circles"] == [] and len(gf["polygons"]) == 2
    for p in gf["polygons"]:
        assert p["inclusion"] is False and p["version"] == 1 and all(len(v) == 2 for v in p["polygon"])
    assert doc["rallyPoints"] == {"version": 2, "points": []}
    json.dumps(doc, allow_nan=False)


@pytest.mark.parametrize("home", [None, (51.6040, -1.6380, 98.5)])
def test_round_trip_is_identical(tmp_path, home):
    items = _items(home)
    path = tmp_path / "mission.plan"
    write_plan(path, items, ORIGIN, _fences())
    plan = read_plan(path)
    back = plan.mission_items(with_home=home is not None)
    assert back == items
    if home is not None:
        assert plan.home == home
    fences = plan.fences_enu(ORIGIN)
    for a, b in zip(fences, _fences()):
        assert np.allclose(a, b, atol=0.02)  # lat/lon degrees as JSON floats, back through pymap3d
    # and written again: byte-identical
    path2 = tmp_path / "again.plan"
    write_plan(path2, back, ORIGIN, fences_latlon=plan.fences, fences=())
    assert path.read_text() == path2.read_text()
    assert not list(tmp_path.glob(".plan-*"))  # no temporary left behind


def test_reads_a_plan_as_qgc_writes_it(tmp_path):
    doc = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1, "hoverSpeed": 5,
            "plannedHomePosition": [51.6044, -1.6375, 100.0], "vehicleType": 1, "version": 2,
            "items": [
                {"AMSLAltAboveTerrain": None, "Altitude": 50, "AltitudeMode": 1, "autoContinue": True,
                 "command": 22, "doJumpId": 1, "frame": 3, "params": [15, 0, 0, None, 51.6050, -1.6375, 50],
                 "type": "SimpleItem"},
                {"AMSLAltAboveTerrain": None, "Altitude": 50, "AltitudeMode": 1, "autoContinue": True,
                 "command": 16, "doJumpId": 2, "frame": 3, "params": [0, 0, 0, None, 51.6080, -1.6375, 50],
                 "type": "SimpleItem"},
                {"AMSLAltAboveTerrain": None, "Altitude": 50, "AltitudeMode": 1, "autoContinue": True,
                 "command": 16, "doJumpId": 3, "frame": 3, "params": [0, 0, 0, None, 51.6080, -1.6300, 50],
                 "type": "SimpleItem"},
            ],
        },
    }
    p = tmp_path / "qgc.plan"
    p.write_text(json.dumps(doc))
    plan = read_plan(p)
    assert plan.firmware_type == 12 and len(plan.items) == 3
    assert plan.items[0].command == 22 and math.isnan(plan.items[0].param4)
    assert all(it.frame == 6 for it in plan.items)
    wp = plan.waypoints_enu(ORIGIN)
    assert wp.shape == (2, 2)
    assert abs(wp[0, 0]) < 0.01 and 390 < wp[0, 1] < 401  # 0.0036 deg of latitude north
    assert wp[1, 0] > 500


def _write(tmp_path, text):
    p = tmp_path / "bad.plan"
    p.write_text(text)
    return p


def _good():
    return plan_document(_items(), ORIGIN, _fences())


def _mut(f):
    d = _good()
    f(d)
    return json.dumps(d)


BAD = [
    ("{not json", "not valid JSON"),
    ("[]", "JSON object"),
    (_mut(lambda d: d.update(fileType="Mission")), "fileType"),
    (_mut(lambda d: d.update(version=2)), "version"),
    (_mut(lambda d: d.pop("mission")), "mission"),
    (_mut(lambda d: d["mission"].update(version=1)), "mission version"),
    (_mut(lambda d: d["mission"].update(items={})), "items"),
    (_mut(lambda d: d["mission"]["items"][0].update(type="ComplexItem")), "ComplexItem"),
    (_mut(lambda d: d["mission"]["items"][1]["params"].pop()), "7 entries"),
    (_mut(lambda d: d["mission"]["items"][1]["params"].__setitem__(0, "x")), "params[0]"),
    (_mut(lambda d: d["mission"]["items"][1]["params"].__setitem__(4, 123.0)), "out of range"),
    (_mut(lambda d: d["mission"]["items"][0].update(frame=99)), "frame"),
    (_mut(lambda d: d["mission"]["items"][0].pop("command")), "command"),
    (_mut(lambda d: d["mission"].update(plannedHomePosition=[1, 2])), "plannedHomePosition"),
    (_mut(lambda d: d["geoFence"]["polygons"][0].update(polygon=[[0, 0], [1, 1]])), "3 vertices"),
    (_mut(lambda d: d["geoFence"]["polygons"][1]["polygon"].__setitem__(0, [95.0, 0.0])), "out of range"),
]


@pytest.mark.parametrize("text,needle", BAD)
def test_malformed_plans_are_refused_by_name(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(ValueError) as e:
        read_plan(p)
    assert needle in str(e.value) and str(p) in str(e.value)


def test_bad_fence_writes_nothing(tmp_path):
    path = tmp_path / "m.plan"
    with pytest.raises(ValueError):
        write_plan(path, _items(), ORIGIN, [np.zeros((2, 2))])
    assert not path.exists() and not list(tmp_path.iterdir())
