"""The fleet without flying (issue 12): world files with several vehicles, the
other vehicles' obstacles in our frame, and the rule that an obstacle another
vehicle closed is not circumnavigated again.

Why: a fleet shares one 2D map but not the air, so a world whose vehicles
share an altitude, or a name (their zenoh keys), must fail at once with the
key named; a foreign obstacle converted through the wrong origin would be
avoided in the wrong place; and a vehicle that orbits what another one has
already closed wastes the fleet's time. All pure or on loopback zenoh; no
MAVLink.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from service.geodesy import enu_to_latlon, latlon_to_enu
from service.guidance import EventAction, Guidance, GuidanceConfig, MapObstacle, Observation, PlanAction, solve
from service.guidance.peers import FOREIGN_ID_BASE, is_foreign, resolve_peers
from service.guidance import UploadAction
from service.peers import ForeignIds, foreign_obstacles
from sitl_stub.world import WorldError, default_world_path, fleet_copies, load_world, parse_world

ORIGIN = {"lat": 51.6, "lon": -1.6, "alt": 100.0}
CFG = GuidanceConfig(turn_radius=40.0, margin=20.0, standoff=50.0, laser_range=120.0)
ROUTE = np.array([[0.0, 800.0], [600.0, 800.0]])


def _fleet_doc(*vehicles, **over):
    d = {"origin": dict(ORIGIN), "vehicle": [dict(v) for v in vehicles],
         "obstacle": [{"shape": "circle", "center": [0.0, 200.0], "radius": 40.0}]}
    d.update(over)
    return d


def _v(name, alt, start=(0.0, -400.0), route=((0.0, 600.0),), **kw):
    return {"name": name, "start": list(start), "heading_deg": 0.0, "altitude": alt,
            "route": [list(p) for p in route], **kw}


# -- world files ---------------------------------------------------------------

def test_a_fleet_world_parses_each_vehicle_with_shared_defaults():
    w = parse_world(_fleet_doc(_v("a", 100.0), _v("b", 130.0, start=(300.0, -400.0), airspeed=20.0, loiter_radius=100.0),
                               fleet={"max_bank_deg": 30.0, "airspeed": 16.0}))
    assert w.is_fleet and w.vehicle_names == ["a", "b"]
    a, b = w.vehicles
    assert a.vehicle.airspeed == 16.0 and b.vehicle.airspeed == 20.0          # own value beats the fleet's
    assert math.isclose(a.vehicle.max_bank, math.radians(30.0)) and math.isclose(b.vehicle.max_bank, math.radians(30.0))
    assert w.vehicle is a.vehicle and np.array_equal(w.route, a.route)       # the first one's, for old readers
    one = w.for_vehicle("b")
    assert not one.is_fleet and one.vehicle.start == (300.0, -400.0) and one.vehicle.altitude == 130.0
    assert one.seed == w.seed + 1                                            # no two vehicles draw the same noise
    with pytest.raises(KeyError):
        w.for_vehicle("c")


def test_a_one_vehicle_world_is_unchanged():
    w = load_world(default_world_path())
    assert not w.is_fleet and w.vehicles == () and len(w.route) >= 2


@pytest.mark.parametrize("doc,where", [
    (_fleet_doc({"start": [0.0, -400.0], "altitude": 100.0, "route": [[0.0, 600.0]]}), "vehicle[0].name: missing"),
    (_fleet_doc(_v("a", 100.0), _v("a", 200.0)), "vehicle[1].name: 'a' is already the name of vehicle[0]"),
    (_fleet_doc(_v("a", 100.0), _v("b", 110.0)), "vehicle[1].altitude: 110 m is within 20 m of vehicle[0] (a)"),
    (_fleet_doc(_v("a", 100.0), _v("b", 140.0), fleet={"altitude_separation_m": 50.0}),
     "vehicle[1].altitude: 140 m is within 50 m"),
    (_fleet_doc(_v("fleet", 100.0)), "vehicle[0].name: 'fleet' is reserved"),
    (_fleet_doc(_v("a b", 100.0)), "vehicle[0].name: must be"),
    (_fleet_doc({"name": "a", "start": [0.0, -400.0], "altitude": 100.0}), "vehicle[0].route: missing"),
    (_fleet_doc(_v("a", 100.0), mission={"waypoints": [[0.0, 1.0]]}), "mission.waypoints: a fleet world"),
    (_fleet_doc(_v("a", 100.0, start=(0.0, 200.0))), "obstacle[0]: lies under the start position of vehicle[0] (a)"),
    (_fleet_doc(_v("a", 100.0, speed=3.0)), "vehicle[0].speed: unknown key"),
    ({"origin": dict(ORIGIN), "vehicle": {"start": [0, -400]}, "fleet": {}}, "fleet: only with [[vehicle]]"),
])
def test_a_bad_fleet_world_names_the_key(doc, where):
    with pytest.raises(WorldError) as exc:
        parse_world(doc, source="f.toml")
    msg = str(exc.value)
    assert msg.startswith("f.toml: ") and where in msg and "\n" not in msg


def test_a_bad_fleet_world_is_exit_2_at_the_demo(tmp_path):
    p = tmp_path / "same_alt.toml"
    p.write_text('[origin]\nlat = 51.6\nlon = -1.6\nalt = 100.0\n'
                 '[[vehicle]]\nname = "a"\nstart = [0.0, -400.0]\naltitude = 100.0\nroute = [[0.0, 600.0]]\n'
                 '[[vehicle]]\nname = "b"\nstart = [100.0, -400.0]\naltitude = 105.0\nroute = [[0.0, 600.0]]\n')
    r = subprocess.run([sys.executable, "-m", "service", "demo", "--world", str(p), "--out", str(tmp_path / "o"),
                        "--no-live"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "vehicle[1].altitude" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    r = subprocess.run([sys.executable, "-m", "service", "demo", "--vehicles", "0", "--out", str(tmp_path / "o"),
                        "--zenoh-listen", "tcp/127.0.0.1:1",
                        "--no-live"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--vehicles" in r.stderr


def test_copies_are_spread_round_the_world_apart_in_altitude():
    w = load_world(default_world_path())
    f = fleet_copies(w, 4)
    assert f.vehicle_names == ["uav1", "uav2", "uav3", "uav4"]
    alts = [v.vehicle.altitude for v in f.vehicles]
    assert min(np.diff(sorted(alts))) >= f.altitude_separation_m
    assert f.vehicles[0].vehicle.start == w.vehicle.start and np.allclose(f.vehicles[0].route, w.route)
    starts = np.array([v.vehicle.start for v in f.vehicles])
    c = starts.mean(axis=0)
    ang = np.sort(np.degrees(np.arctan2(*(starts - c).T[::-1])) % 360)
    assert np.all(np.diff(ang) > 45)                      # from different sides
    polys = [s.polygon() for s in w.shapes]
    from shapely.geometry import Point
    for v in f.vehicles:
        assert min(pg.distance(Point(*v.vehicle.start)) for pg in polys) >= 100.0
    assert np.allclose(fleet_copies(w, 4).vehicles[2].route, f.vehicles[2].route)   # deterministic


# -- foreign obstacles in our frame ------------------------------------------------

def _doc(vehicle, origin, obstacles):
    return {"schema": "splinegon.map/1", "vehicle": vehicle, "t": 1.0,
            "origin": {"lat": origin[0], "lon": origin[1], "alt": origin[2]},
            "obstacles": [{"id": i, "closed": c, "polyline": np.asarray(r).tolist(), "bound_m": b,
                           "n_measurements": 100, "coverage": 1.0 if c else 0.5} for i, r, c, b in obstacles]}


def _circle(cx, cy, r, n=360):
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def test_a_foreign_obstacle_lands_where_it_is_through_two_origins():
    ours = (51.6, -1.6, 150.0)
    theirs = (51.603, -1.596, 125.0)          # ~330 m north, ~280 m east of ours
    # a circle at a known place (lat, lon), written in their frame
    center_ll = np.array([[51.6015, -1.5985]])
    c_theirs = latlon_to_enu(center_ll, theirs)[0]
    c_ours = latlon_to_enu(center_ll, ours)[0]
    doc = _doc("uav2", theirs, [(7, _circle(*c_theirs, 40.0), True, 1.8), (8, _circle(*(c_theirs + 300), 30.0), False, None)])
    ids = ForeignIds()
    cache = {}
    out = foreign_obstacles({"uav2": doc}, ours, ids, cache)
    a, b = out
    assert np.allclose(a.ring.mean(axis=0), c_ours, atol=0.05)
    assert np.allclose(np.hypot(*(a.ring - c_ours).T), 40.0, atol=0.05)   # same shape (no flat-earth skew)
    assert a.closed and a.bound_m == 1.8 and not b.closed and math.isinf(b.bound_m)
    # independent check: their ENU point -> lat/lon -> our ENU
    p = enu_to_latlon(_circle(*c_theirs, 40.0)[:1], theirs)
    assert np.allclose(latlon_to_enu(p, ours)[0], a.ring[0], atol=1e-6)
    # ids: disjoint from ours and from glimpses, stable across updates
    assert a.id >= FOREIGN_ID_BASE and is_foreign(a.id) and a.id != b.id
    again = foreign_obstacles({"uav2": doc, "uav3": _doc("uav3", ours, [(7, _circle(0, 0, 20), True, 1.0)])},
                              ours, ids, cache)
    assert [o.id for o in again[:2]] == [a.id, b.id] and again[0].ring is a.ring      # cached, not reconverted
    assert again[2].id not in (a.id, b.id) and ids.source(again[2].id) == ("uav3", 7)


# -- the not-again rule, driving Guidance directly -----------------------------------

def _obs(t, pose, obstacles):
    return Observation(t=t, pose=pose, velocity=(18 * math.cos(pose[2]), 18 * math.sin(pose[2])),
                       obstacles=tuple(obstacles), autopilot_mode="AUTO")


def _fly(g, o, acts):
    seen, todo = list(acts), list(acts)
    while todo:
        a = todo.pop(0)
        more = (g.planned(solve(a.request), o) if isinstance(a, PlanAction)
                else g.uploaded(a.mission, True, o) if isinstance(a, UploadAction) else [])
        seen += more
        todo += more
    return seen


def _guided(foreign, accept=5.0):
    """A vehicle on its route finds an open obstacle beside it; ``foreign``
    are the other vehicles' obstacles (our frame). Returns (guidance, the
    actions of the tick that saw it, the view)."""
    g = Guidance(CFG, ROUTE)
    _fly(g, _obs(0.0, (0.0, 0.0, math.pi / 2), []), g.tick(_obs(0.0, (0.0, 0.0, math.pi / 2), [])))
    own = MapObstacle(id=1, ring=_circle(300.0, 400.0, 60.0, 90)[:40], closed=False, bound_m=math.inf,
                      coverage=0.4)           # the near side only: open
    view = resolve_peers([own], foreign, accept)
    g.orbit_done.update(view.no_orbit)
    g.orbit_held = dict(view.held)
    acts = g.tick(_obs(10.0, (150.0, 250.0, math.pi / 2), view.obstacles))
    return g, acts, view


def _orbits(acts):
    return [a.request for a in acts if isinstance(a, PlanAction) and a.request.kind == "orbit"]


def test_an_obstacle_another_vehicle_closed_is_not_orbited_again():
    theirs = MapObstacle(id=FOREIGN_ID_BASE + 3, ring=_circle(300.5, 399.0, 60.5), closed=True, bound_m=1.9,
                         coverage=1.0, fitted=True)
    g, acts, view = _guided([theirs])
    assert _orbits(acts) == []
    (o,) = view.obstacles                       # ours, closed with their ring and bound (one, not two)
    assert o.id == 1 and o.closed and o.bound_m == 1.9 and view.covered == {1: theirs.id}
    assert {1, theirs.id} <= g.orbit_done
    # and later ticks do not orbit it either
    assert _orbits(g.tick(_obs(12.0, (160.0, 300.0, math.pi / 2), view.obstacles))) == []


def test_without_it_or_with_a_worse_bound_the_vehicle_maps_it_itself():
    _g, acts, _v = _guided([])
    assert [r.targets for r in _orbits(acts)] == [(1,)]
    poor = MapObstacle(id=FOREIGN_ID_BASE + 3, ring=_circle(300.5, 399.0, 60.5), closed=True, bound_m=12.0,
                       coverage=1.0, fitted=True)
    _g, acts, view = _guided([poor], accept=5.0)
    assert [r.targets for r in _orbits(acts)] == [(1,)]
    assert view.covered == {} and {o.id for o in view.obstacles} == {1, poor.id}   # theirs still avoided


def test_foreign_obstacles_elsewhere_are_avoided_never_orbited():
    far_open = MapObstacle(id=FOREIGN_ID_BASE + 9, ring=_circle(0.0, 500.0, 50.0), closed=False, bound_m=math.inf,
                           coverage=0.5, fitted=True)
    g = Guidance(CFG, ROUTE)
    view = resolve_peers([], [far_open], 5.0)
    g.orbit_done.update(view.no_orbit)
    o = _obs(0.0, (0.0, 0.0, math.pi / 2), view.obstacles)
    seen = _fly(g, o, g.tick(o))
    ups = [a.mission for a in seen if isinstance(a, UploadAction)]
    assert ups and all(m.kind != "orbit" for m in ups) and not _orbits(seen)
    # the route keeps the margin from it (it lies across the first leg)
    from shapely.geometry import LineString, Polygon
    assert LineString(ups[-1].flown()).distance(Polygon(far_open.ring)) >= CFG.margin - 1.0


def test_an_own_closed_obstacle_wins_and_open_duplicates_are_left_out():
    mine = MapObstacle(id=2, ring=_circle(0, 0, 50), closed=True, bound_m=1.5, coverage=1.0, fitted=True)
    theirs_closed = MapObstacle(id=FOREIGN_ID_BASE + 1, ring=_circle(0.5, 0, 50), closed=True, bound_m=1.0)
    theirs_open = MapObstacle(id=FOREIGN_ID_BASE + 2, ring=_circle(0, 0.5, 50)[:100], closed=False, bound_m=math.inf)
    view = resolve_peers([mine], [theirs_closed, theirs_open], 5.0)
    assert [o.id for o in view.obstacles] == [2] and view.dropped == {theirs_closed.id, theirs_open.id}


@pytest.fixture
def two_sessions():
    """A router on loopback and two client sessions of it: (ours, the other vehicle's)."""
    from conftest import free_port
    from service.bus import make_config, open_session

    port = free_port()
    router = open_session(make_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router"))
    sessions = []
    try:
        sessions = [open_session(make_config(connect=[f"tcp/127.0.0.1:{port}"])) for _ in range(2)]
        yield tuple(sessions)
    finally:
        for ses in sessions:
            ses.close()
        router.close()


# -- a peer that never comes --------------------------------------------------------

def test_peer_maps_never_wait_and_keep_only_the_others(two_sessions):
    import zenoh

    from service.peers import PeerMaps

    mine, other = two_sessions
    # a peer is a vehicle whose service's liveliness token is up (service.bus.Bus declares it)
    tokens = [other.liveliness().declare_token(f"splinegon/{v}/alive") for v in ("uav2", "fleet")]
    t0 = time.monotonic()
    peers = PeerMaps(mine, "uav1")
    assert time.monotonic() - t0 < 1.0 and peers.docs() == {}     # nobody there: no wait
    doc = _doc("uav2", (51.6, -1.6, 100.0), [(1, _circle(0, 0, 10), True, 1.0)])
    deadline = time.monotonic() + 10.0
    while "uav2" not in peers.docs() and time.monotonic() < deadline:
        for v in ("uav1", "uav2", "fleet"):
            other.put(f"splinegon/{v}/map", json.dumps(doc), encoding=zenoh.Encoding.APPLICATION_JSON)
        time.sleep(0.1)
    assert set(peers.docs()) == {"uav2"}          # not our own, not the fused fleet map
    assert peers.stats()["peers"]["uav2"]["n"] >= 1
    assert set(peers._subs) == {"uav2"}           # the fleet map is not even received
    peers.close()
    for tok in tokens:
        tok.undeclare()


def test_a_service_without_peer_maps_flies_as_alone():
    # the not-again rule with no foreign map at all leaves the own map untouched
    own = [MapObstacle(id=1, ring=_circle(0, 0, 40), closed=False, bound_m=math.inf),
           MapObstacle(id=-1, ring=np.array([[100.0, 0.0]]), closed=False, bound_m=math.inf)]
    view = resolve_peers(own, [], 5.0)
    assert view.obstacles == own and view.no_orbit == frozenset() and view.covered == {}
    assert EventAction  # (imported for symmetry with test_guidance)


def test_a_fleet_shares_the_default_speedup():
    from service.demo_fleet import fleet_speedup

    assert fleet_speedup(10.0, 1) == 10.0 and fleet_speedup(10.0, 2) == pytest.approx(6.0)
    assert fleet_speedup(10.0, 3) == pytest.approx(4.0) and fleet_speedup(10.0, 5) == pytest.approx(2.4)
    # never faster than one vehicle alone: the demo's 5x
    assert fleet_speedup(5.0, 1) == 5.0 and fleet_speedup(5.0, 2) == 5.0 and fleet_speedup(5.0, 3) == pytest.approx(4.0)


class _Sample:
    def __init__(self, key, payload):
        self.key_expr, self.payload = key, type("P", (), {"to_bytes": lambda s, b=payload: b})()


def test_peer_maps_parse_a_payload_once():
    """docs() runs 4 times a second over every peer (19 at 20 vehicles): a
    payload unchanged since the last look is not parsed again (the same
    document comes back), a new one is, a bad one is counted once and left out."""
    from service.peers import PeerMaps

    class _Session:
        def declare_subscriber(self, key, cb, **kw):
            return None

        def liveliness(self):
            return self

        def get(self, *a, **k):
            pass

    pm = PeerMaps(_Session(), "uav1")
    ses = type("S", (), {"cb": staticmethod(pm._on_sample)})
    doc = {"schema": "splinegon.map/1", "vehicle": "uav2", "t": 1.0, "obstacles": []}
    ses.cb(_Sample("splinegon/uav2/map", json.dumps(doc).encode()))
    ses.cb(_Sample("splinegon/uav1/map", json.dumps(doc).encode()))        # our own: ignored
    a = pm.docs()
    assert set(a) == {"uav2"} and a["uav2"] == doc
    assert pm.docs()["uav2"] is a["uav2"]                                   # not parsed again
    ses.cb(_Sample("splinegon/uav2/map", json.dumps({**doc, "t": 2.0}).encode()))
    assert pm.docs()["uav2"]["t"] == 2.0
    ses.cb(_Sample("splinegon/uav3/map", b"{not json"))
    assert set(pm.docs()) == {"uav2"} and set(pm.docs()) == {"uav2"} and pm.bad == 1


# -- a lap another vehicle is flying: the claim --------------------------------------

def _claimed(name="uav1", closed=False):
    return MapObstacle(id=FOREIGN_ID_BASE + 4, ring=_circle(300.5, 399.0, 60.5)[:200], closed=closed,
                       bound_m=1.5 if closed else math.inf, coverage=0.6, fitted=True, claimed_by=name)


def test_a_map_says_which_obstacles_its_vehicle_circles():
    # the ``orbiting`` ids of a document mark those obstacles claimed by its vehicle;
    # junk there is no claim, and a document without the key claims nothing
    doc = _doc("uav2", (51.6, -1.6, 100.0), [(3, _circle(0, 0, 30), False, None), (4, _circle(200, 0, 30), False, None)])
    out = foreign_obstacles({"uav2": {**doc, "orbiting": [3, "x", None]}, "uav3": _doc("uav3", (51.6, -1.6, 100.0),
                            [(3, _circle(0, 300, 30), False, None)])}, (51.6, -1.6, 100.0), ForeignIds())
    assert [o.claimed_by for o in out] == ["uav2", "", ""]


def test_an_obstacle_another_vehicle_is_circling_is_left_to_it_until_the_claim_goes():
    """Why: two vehicles that found one obstacle each flew a lap round it (the
    fleet-of-three e2e, 1 run in 3: uav3 started the lap uav1 was flying)."""
    g, acts, view = _guided([_claimed()])
    # our open track is on the obstacle uav1 circles: held, not orbited, still avoided
    assert view.held == {1: "uav1"} and 1 not in view.no_orbit and _orbits(acts) == []
    assert 1 in {ob.id for ob in view.obstacles}
    # the claim goes (uav1 gave up, or stopped) and it is not closed: ours to map
    g.orbit_held = {}
    assert [r.targets for r in _orbits(g.tick(_obs(11.0, (152.0, 260.0, math.pi / 2), view.obstacles)))] == [(1,)]
    # a closed one covers it instead (the not-again rule), claimed or not
    closed = resolve_peers(view.obstacles[:1], [_claimed(closed=True)], math.inf)
    assert closed.held == {} and closed.covered == {1: FOREIGN_ID_BASE + 4}


def test_two_vehicles_on_one_lap_the_smaller_name_keeps_it():
    own = MapObstacle(id=1, ring=_circle(300.0, 400.0, 60.0, 90)[:40], closed=False, bound_m=math.inf, coverage=0.4)
    # uav1 circles it and sees uav3's claim: uav1 keeps the lap
    assert resolve_peers([own], [_claimed("uav3")], 5.0, vehicle="uav1", orbiting={1}).held == {}
    # uav3 circles it and sees uav1's: uav3 yields; not circling it, it is held either way
    assert resolve_peers([own], [_claimed("uav1")], 5.0, vehicle="uav3", orbiting={1}).held == {1: "uav1"}
    assert resolve_peers([own], [_claimed("uav3")], 5.0, vehicle="uav1").held == {1: "uav3"}
    # the one that yields leaves its lap for the route, and may take it again later
    g = Guidance(CFG, ROUTE)
    o = _obs(0.0, (0.0, 0.0, math.pi / 2), [])
    _fly(g, o, g.tick(o))
    near = _obs(10.0, (150.0, 250.0, math.pi / 2), [own])
    _fly(g, near, g.tick(near))
    assert g.mode.name == "orbit" and g.mode.targets == (1,)
    g.orbit_held = {1: "uav1"}
    acts = _fly(g, near, g.tick(_obs(11.0, (152.0, 260.0, math.pi / 2), [own])))
    ev = [a.event for a in acts if isinstance(a, EventAction) and a.event["kind"] == "orbit_yielded"]
    assert ev == [{"kind": "orbit_yielded", "obstacle_ids": [1], "to": "uav1"}]
    assert g.mode.name in ("rejoin", "route") and 1 not in g.orbit_done


def test_a_peer_that_goes_loses_its_claim_not_its_obstacles(two_sessions):
    import zenoh

    from service.peers import PeerMaps

    mine, other = two_sessions
    token = other.liveliness().declare_token("splinegon/uav2/alive")
    peers = PeerMaps(mine, "uav1")
    doc = {**_doc("uav2", (51.6, -1.6, 100.0), [(1, _circle(0, 0, 10), False, None)]), "orbiting": [1]}
    deadline = time.monotonic() + 10.0
    while "uav2" not in peers.docs() and time.monotonic() < deadline:
        other.put("splinegon/uav2/map", json.dumps(doc), encoding=zenoh.Encoding.APPLICATION_JSON)
        time.sleep(0.1)
    assert peers.docs()["uav2"]["orbiting"] == [1]
    token.undeclare()
    deadline = time.monotonic() + 10.0
    while peers.docs()["uav2"]["orbiting"] and time.monotonic() < deadline:
        time.sleep(0.05)
    got = peers.docs()["uav2"]
    assert got["orbiting"] == [] and len(got["obstacles"]) == 1
    peers.close()


def test_a_lap_planned_while_another_vehicle_closed_it_is_not_flown():
    """Why: the fleet e2e (uav3) found an obstacle 0.26 s before uav1's closed
    map covered it; the lap asked for in between was flown 4 s later anyway."""
    g = Guidance(CFG, ROUTE)
    o = _obs(0.0, (0.0, 0.0, math.pi / 2), [])
    _fly(g, o, g.tick(o))
    own = MapObstacle(id=1, ring=_circle(300.0, 400.0, 60.0, 90)[:40], closed=False, bound_m=math.inf, coverage=0.4)
    near = _obs(10.0, (150.0, 250.0, math.pi / 2), [own])
    (req,) = _orbits(g.tick(near))
    # the cover lands while the job runs
    view = resolve_peers([own], [_claimed(closed=True)], 5.0)
    g.orbit_done.update(view.no_orbit)
    later = _obs(10.5, (152.0, 259.0, math.pi / 2), view.obstacles)
    acts = _fly(g, later, g.planned(solve(req), later))
    assert [a.event["kind"] for a in acts if isinstance(a, EventAction)][:1] == ["orbit_dropped"]
    ups = [a.mission for a in acts if isinstance(a, UploadAction)]
    assert ups and all(m.kind != "orbit" for m in ups) and g.mode.name == "route"
