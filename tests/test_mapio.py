"""map.json / map.geojson writers and the strict map.json reader (docs/architecture.md, "Map JSON").

Why: ground stations, zenoh subscribers and users' scripts read these files;
they must hold exactly the contract's fields, round-trip the splinegon, put
the obstacles at the right place on the globe, never be seen half-written,
and a malformed file must be rejected with an error that says what is wrong.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pymap3d
import pytest

import synth
from mapping import (ObstacleMap, atomic_write_text, map_document, read_map_json,
                     write_map_geojson, write_map_json)
from mapping.mapio import POLYLINE_SPACING_M, splinegons_from_document

ORIGIN = (51.6044, -1.6375, 100.0)
#: geodetic round trip of ENU metres (pymap3d both ways, 1e-9 deg rounding ~0.1 mm)
GEO_TOL_M = 1e-3


@pytest.fixture(scope="module")
def doc():
    sh = synth.shape_by_name("bean", center=(150.0, -80.0))
    om = ObstacleMap()
    for s in synth.orbit_scans([sh], seed=3):
        om.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
    om.refit()
    return map_document(om.obstacles, ORIGIN, vehicle="uav7", t=41.5)


def test_document_has_the_contract_fields(doc):
    assert doc["schema"] == "splinegon.map/1" and doc["vehicle"] == "uav7" and doc["t"] == 41.5
    assert doc["origin"] == {"lat": ORIGIN[0], "lon": ORIGIN[1], "alt": ORIGIN[2]}
    (ob,) = doc["obstacles"]
    for k in ("id", "closed", "vertices", "tangents", "segments", "polyline", "bound_m", "n_measurements"):
        assert k in ob
    n = len(ob["vertices"])
    assert len(ob["tangents"]) == len(ob["segments"]) == n
    assert set(ob["segments"][0]) == {"junction", "curvatures"}
    pl = np.asarray(ob["polyline"])
    steps = np.hypot(*np.diff(np.vstack([pl, pl[:1]]), axis=0).T)
    assert steps.max() <= POLYLINE_SPACING_M + 1e-3


def test_json_round_trip_rebuilds_the_same_splinegon(doc, tmp_path):
    p = tmp_path / "map.json"
    write_map_json(p, doc)
    back = read_map_json(p)
    assert back == json.loads(json.dumps(doc))
    sg = splinegons_from_document(back)[doc["obstacles"][0]["id"]]
    pl = np.asarray(doc["obstacles"][0]["polyline"])
    # stored to 0.1 mm and 1e-9 rad: the rebuilt arcs pass through the stored polyline
    assert sg.distance(pl).max() < 1e-3
    assert not list(tmp_path.glob(".*.tmp"))


def test_geojson_places_the_obstacle_on_the_globe(doc, tmp_path):
    p = tmp_path / "map.geojson"
    write_map_geojson(p, doc)
    fc = json.loads(p.read_text())
    assert fc["type"] == "FeatureCollection"
    (f,) = fc["features"]
    assert f["geometry"]["type"] == "Polygon"
    ring = np.asarray(f["geometry"]["coordinates"][0])
    assert np.array_equal(ring[0], ring[-1])
    e, n, _ = pymap3d.geodetic2enu(ring[:, 1], ring[:, 0], np.full(len(ring), ORIGIN[2]), *ORIGIN)
    pl = np.asarray(doc["obstacles"][0]["polyline"])
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pl).query(np.stack([e, n], 1))
    assert d.max() < GEO_TOL_M
    assert f["properties"]["bound_m"] == doc["obstacles"][0]["bound_m"]


def _mutate(doc, fn):
    d = json.loads(json.dumps(doc))
    fn(d)
    return d


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(schema="splinegon.map/0"), "schema"),
    (lambda d: d.pop("origin"), "missing key 'origin'"),
    (lambda d: d["origin"].update(lat=123.0), "out of range"),
    (lambda d: d["origin"].update(lon="east"), "origin.lon must be a finite number"),
    (lambda d: d["obstacles"][0].pop("polyline"), "obstacles\\[0\\]: missing key 'polyline'"),
    (lambda d: d["obstacles"][0]["tangents"].pop(), "tangents must be"),
    (lambda d: d["obstacles"][0]["segments"].pop(), "segments must be a list"),
    (lambda d: d["obstacles"][0]["vertices"].__setitem__(0, [1.0]), "vertices must be a list"),
    (lambda d: d["obstacles"][0].update(bound_m=-1.0), "bound_m must be >= 0"),
    (lambda d: d["obstacles"][0].update(closed="yes"), "closed must be"),
    (lambda d: d["obstacles"].append(dict(d["obstacles"][0])), "duplicate id"),
])
def test_reader_rejects_malformed_maps_naming_the_problem(doc, tmp_path, change, message):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(_mutate(doc, change)))
    with pytest.raises(ValueError, match=message):
        read_map_json(p)


def test_reader_rejects_non_json_nan_and_missing_files(doc, tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not JSON.*line 1"):
        read_map_json(p)
    p.write_text(json.dumps(_mutate(doc, lambda d: d["obstacles"][0]["polyline"][0].__setitem__(0, float("nan")))))
    with pytest.raises(ValueError, match="NaN or inf"):
        read_map_json(p)
    with pytest.raises(ValueError, match="cannot read"):
        read_map_json(tmp_path / "missing.json")
    # the writer refuses to put an invalid document on disk at all
    with pytest.raises(ValueError, match="schema"):
        write_map_json(tmp_path / "never.json", {"schema": "x"})
    assert not (tmp_path / "never.json").exists()


def test_atomic_write_replaces_whole_files_only(tmp_path):
    p = tmp_path / "f.txt"
    atomic_write_text(p, "first")
    atomic_write_text(p, "second")
    assert p.read_text() == "second"
    assert os.listdir(tmp_path) == ["f.txt"]
    with pytest.raises(OSError):
        atomic_write_text(tmp_path / "no-such-dir" / "f.txt", "x")


def test_renderer_gives_the_bytes_of_the_document_and_encodes_a_splinegon_once(monkeypatch):
    """The service publishes its map up to 10 times a second with one splinegon
    changing at a time: MapRenderer must give exactly dumps(map_document(...))
    plus the extra keys, re-encode a splinegon only when it was replaced, and
    forget obstacles that left the map."""
    import dataclasses

    from mapping import mapio
    from service.bus import dumps

    shapes = [synth.shape_by_name("bean", center=(150.0, -80.0)), synth.shape_by_name("ellipse", center=(-150.0, 60.0))]
    om = ObstacleMap()
    for s in synth.orbit_scans(shapes[:1], seed=3):
        om.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
    om.refit()
    obs = list(om.obstacles)
    (a,) = obs
    extra = {"stamp": {"scan_rx_unix": 1766561234.123456}}
    r = mapio.MapRenderer()
    calls, real = [], mapio._geometry

    def same(obstacles, extra=None):
        want = map_document(obstacles, ORIGIN, vehicle="uav7", t=41.5)
        want.update(extra or {})
        with monkeypatch.context() as m:
            m.setattr(mapio, "_geometry", lambda sg: calls.append(sg) or real(sg))
            got = r.payload(obstacles, ORIGIN, vehicle="uav7", t=41.5, extra=extra)
        assert got == dumps(want)
        json.loads(got)

    same(obs, extra)
    same(obs)
    assert len(calls) == 1                                   # encoded once for both
    b = dataclasses.replace(a, n_measurements=a.n_measurements + 7, bound_m=float("inf"), coverage=0.5)
    same([b])                                                # same splinegon: not encoded again, inf -> null
    assert len(calls) == 1
    c = dataclasses.replace(a, id=a.id + 1, splinegon=None)
    same([b, c])                                             # no splinegon yet: left out
    other = ObstacleMap()
    for s in synth.orbit_scans(shapes[1:], seed=4):
        other.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
    other.refit()
    d = dataclasses.replace(other.obstacles[0], id=a.id)    # the obstacle's splinegon replaced
    same([d])
    assert len(calls) == 2
    same([])
    assert r._geom == {}
