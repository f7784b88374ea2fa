"""The fleet map's fusion (mapping/fusion.py), pure: synthetic obstacles whose
true boundary is known, mapped by two vehicles from different origins.

Why: the fleet map is what a ground station and every other vehicle trust
once several vehicles have seen an obstacle; it must hold one obstacle per
true obstacle, name who saw it, and claim no better bound than the evidence
allows. Each vehicle's "map" here is mapping.fit_splinegon on noisy samples of
the true boundary with a navigation offset, in the vehicle's own ENU frame,
with an honest bound by construction.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mapping import fit_splinegon, map_document
from mapping.fusion import FleetFusion, associate, contribution
from service.geodesy import enu_between, offset_latlon

#: the fleet's origin and two vehicles' origins (their first GPS fixes), about 0.5 km apart
O = (51.6044, -1.6375, 100.0)
OA = (*offset_latlon(O[0], O[1], 300.0, -250.0), 103.0)
OB = (*offset_latlon(O[0], O[1], -420.0, 180.0), 97.0)


def ellipse(c, a, b, rot=0.0, n=2000, start=0.0, stop=2 * np.pi):
    th = np.linspace(start, stop, n, endpoint=False)
    x, y = a * np.cos(th), b * np.sin(th)
    cr, sr = np.cos(rot), np.sin(rot)
    return np.column_stack([c[0] + cr * x - sr * y, c[1] + sr * x + cr * y])


TRUE = {"round": ellipse((50.0, 120.0), 40.0, 40.0),
        "long": ellipse((260.0, -60.0), 70.0, 30.0, 0.5)}


def observe(truth, origin, rng, offset=(0.4, -0.3), noise=0.15, arc=None):
    """A vehicle's noisy samples of ``truth`` (fleet ENU), in its own frame."""
    pts = truth if arc is None else truth[arc]
    local = enu_between(pts, O, origin)
    return local + np.asarray(offset) + rng.normal(0.0, noise, local.shape)


def obstacle(oid, samples, truth_local, closed=True, bound=None):
    sg = fit_splinegon(samples)
    if bound is None:  # honest by construction: the true boundary's worst distance, plus a margin
        bound = float(np.max(sg.distance(truth_local))) + 0.3
    return SimpleNamespace(id=oid, splinegon=sg, closed=closed, bound_m=bound, n_measurements=len(samples),
                           coverage=1.0 if closed else 0.4, center=samples.mean(axis=0))


def vmap(vehicle, origin, obstacles, t=10.0):
    return map_document(obstacles, origin, vehicle=vehicle, t=t)


def true_coverage(doc_ob, truth):
    """Fraction of the true boundary (fleet ENU) within the fused bound of its splinegon."""
    from mapping import Splinegon
    sg = Splinegon.from_vertices(doc_ob["vertices"], doc_ob["tangents"])
    return float(np.mean(sg.distance(truth) <= doc_ob["bound_m"]))


@pytest.fixture
def two_vehicles():
    rng = np.random.default_rng(7)
    ta, tb = (enu_between(TRUE["round"], O, o) for o in (OA, OB))
    a = vmap("uavA", OA, [obstacle(1, observe(TRUE["round"], OA, rng), ta)])
    b = vmap("uavB", OB, [obstacle(4, observe(TRUE["round"], OB, rng, offset=(-0.5, 0.2)), tb)])
    return a, b


def test_frame_change_keeps_the_shape_to_millimetres(two_vehicles):
    a, _ = two_vehicles
    ob = a["obstacles"][0]
    c = contribution("uavA", ob, OA, O, enu_between)
    back = enu_between(ob["polyline"], OA, O)
    assert np.max(c.splinegon.distance(back)) < 0.01
    assert ob["bound_m"] <= c.bound_m < ob["bound_m"] + 0.01


def test_two_vehicles_one_obstacle_listed_with_both_and_an_honest_bound(two_vehicles):
    a, b = two_vehicles
    fus = FleetFusion(convert=enu_between)
    assert fus.update(a) and fus.update(b)
    doc = fus.document()
    assert doc["vehicle"] == "fleet" and doc["vehicles"] == ["uavA", "uavB"]
    assert tuple(doc["origin"].values()) == OA     # the first map's origin
    assert len(doc["obstacles"]) == 1
    ob = doc["obstacles"][0]
    assert ob["vehicles"] == ["uavA", "uavB"] and ob["closed"]
    assert sorted((s["vehicle"], s["id"]) for s in ob["sources"]) == [("uavA", 1), ("uavB", 4)]
    assert 16 <= len(ob["vertices"]) <= 20
    # the truth in the fleet frame (OA's): within bound_m along >= 99 % of its length
    truth = enu_between(TRUE["round"], O, OA)
    assert true_coverage(ob, truth) >= 0.99
    # never better than the best contributor's own claim
    assert ob["bound_m"] >= min(a["obstacles"][0]["bound_m"], b["obstacles"][0]["bound_m"])
    from mapping.mapio import validate_map_document
    validate_map_document(doc)


def test_fleet_origin_given_and_distinct_obstacles_stay_distinct():
    rng = np.random.default_rng(3)
    obs_a, obs_b = [], []
    for i, name in enumerate(("round", "long"), start=1):
        obs_a.append(obstacle(i, observe(TRUE[name], OA, rng), enu_between(TRUE[name], O, OA)))
    obs_b.append(obstacle(9, observe(TRUE["long"], OB, rng), enu_between(TRUE["long"], O, OB)))
    fus = FleetFusion(origin=O, convert=enu_between)
    fus.update(vmap("uavA", OA, obs_a))
    fus.update(vmap("uavB", OB, obs_b))
    doc = fus.document()
    assert len(doc["obstacles"]) == 2
    by_vehicles = {tuple(o["vehicles"]): o for o in doc["obstacles"]}
    assert set(by_vehicles) == {("uavA",), ("uavA", "uavB")}
    assert true_coverage(by_vehicles[("uavA",)], TRUE["round"]) >= 0.99
    assert true_coverage(by_vehicles[("uavA", "uavB")], TRUE["long"]) >= 0.99


def test_open_on_one_closed_on_the_other_is_closed():
    rng = np.random.default_rng(5)
    arc = slice(0, 800)                          # 40 % of the boundary, seen by A
    ta = enu_between(TRUE["round"], O, OA)
    a = vmap("uavA", OA, [obstacle(2, observe(TRUE["round"], OA, rng, arc=arc), ta[arc], closed=False,
                                   bound=20.0)])
    b = vmap("uavB", OB, [obstacle(3, observe(TRUE["round"], OB, rng), enu_between(TRUE["round"], O, OB))])
    fus = FleetFusion(origin=O, convert=enu_between)
    fus.update(a)
    fus.update(b)
    doc = fus.document()
    assert len(doc["obstacles"]) == 1
    ob = doc["obstacles"][0]
    assert ob["closed"] and ob["vehicles"] == ["uavA", "uavB"]
    assert true_coverage(ob, TRUE["round"]) >= 0.99
    assert ob["bound_m"] < 20.0                  # the closed contributor's evidence, not the open one's


def test_open_only_contributors_stay_open_until_a_closed_one_joins_them():
    rng = np.random.default_rng(6)
    t = TRUE["round"]

    def opened(vehicle, origin, oid, arc):
        return vmap(vehicle, origin, [obstacle(oid, observe(t, origin, rng, arc=arc),
                                               enu_between(t, O, origin)[arc], closed=False, bound=20.0)])
    fus = FleetFusion(origin=O, convert=enu_between)
    fus.update(opened("uavA", OA, 1, slice(0, 1200)))     # 60 % each, overlapping
    fus.update(opened("uavB", OB, 1, slice(800, 2000)))
    doc = fus.document()
    assert len(doc["obstacles"]) == 1 and not doc["obstacles"][0]["closed"]
    # two views of opposite sides that do not overlap: one open obstacle too ...
    fus = FleetFusion(origin=O, convert=enu_between)
    fus.update(opened("uavA", OA, 1, slice(0, 800)))
    fus.update(opened("uavB", OB, 1, slice(1000, 1800)))
    assert len(fus.document()["obstacles"]) == 1
    # ... and once a vehicle closes the boundary, one closed obstacle
    fus.update(vmap("uavC", O, [obstacle(2, observe(t, O, rng), t)]))
    doc = fus.document()
    assert len(doc["obstacles"]) == 1
    ob = doc["obstacles"][0]
    assert ob["closed"] and ob["vehicles"] == ["uavA", "uavB", "uavC"]
    assert true_coverage(ob, t) >= 0.99


def test_no_duplicates_and_stable_ids_under_repeated_updates(two_vehicles):
    a, b = two_vehicles
    rng = np.random.default_rng(11)
    fus = FleetFusion(convert=enu_between)
    ids = set()
    for k in range(6):
        fus.update(a)
        doc = fus.document()
        ids |= {o["id"] for o in doc["obstacles"]}
        # B's next map: the same obstacle refitted on new data, and now a second one
        obs = [obstacle(4, observe(TRUE["round"], OB, rng), enu_between(TRUE["round"], O, OB))]
        if k >= 3:
            obs.append(obstacle(5, observe(TRUE["long"], OB, rng), enu_between(TRUE["long"], O, OB)))
        b = vmap("uavB", OB, obs, t=10.0 + k)
        fus.update(b)
        doc = fus.document()
        assert len(doc["obstacles"]) == (1 if k < 3 else 2)
        ids |= {o["id"] for o in doc["obstacles"]}
        assert doc["t"] == 10.0 + k
    assert ids == {1, 2}                         # the shared obstacle kept its id throughout
    assert fus.counts["fusions"] < 2 * 6 + 3     # unchanged groups are not fused again


def test_refuses_fleet_maps_and_unknown_origins():
    fus = FleetFusion()
    assert not fus.update({"vehicle": "fleet", "origin": {"lat": 1, "lon": 1, "alt": 0}, "obstacles": []})
    assert not fus.update({"schema": "x"})
    assert fus.update({"vehicle": "uav9", "t": 0.0, "origin": {"lat": 0.0, "lon": 0.0, "alt": 0.0},
                       "obstacles": []})
    assert fus.origin is None and fus.document()["obstacles"] == []


def test_associate_links_only_other_vehicles(two_vehicles):
    a, b = two_vehicles
    ca = contribution("uavA", a["obstacles"][0], OA, O, enu_between)
    cb = contribution("uavB", b["obstacles"][0], OB, O, enu_between)
    ca2 = contribution("uavA", {**a["obstacles"][0], "id": 7}, OA, O, enu_between)
    assert associate([ca, cb]) == [[0, 1]]
    assert associate([ca, ca2]) == [[0], [1]]    # one vehicle's own map is not re-merged here


def test_fused_geometry_averages_what_the_bound_does_not_claim():
    """On pairs with independent offsets the fused splinegon is nearer the truth
    than the contributors on average, and its bound still covers the truth."""
    from mapping import Splinegon
    fused, contrib = [], []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        tr = TRUE["long"]
        ta, tb = (enu_between(tr, O, o) for o in (OA, OB))
        a = vmap("uavA", OA, [obstacle(1, observe(tr, OA, rng, offset=rng.normal(0, 0.5, 2)), ta)])
        b = vmap("uavB", OB, [obstacle(4, observe(tr, OB, rng, offset=rng.normal(0, 0.5, 2)), tb)])
        fus = FleetFusion(origin=O, convert=enu_between)
        fus.update(a)
        fus.update(b)
        ob = fus.document()["obstacles"][0]
        assert true_coverage(ob, tr) >= 0.99
        fused.append(Splinegon.from_vertices(ob["vertices"], ob["tangents"]).distance(tr).mean())
        for d, t in ((a, ta), (b, tb)):
            o = d["obstacles"][0]
            contrib.append(Splinegon.from_vertices(o["vertices"], o["tangents"]).distance(t).mean())
    assert np.mean(fused) < np.mean(contrib)


def test_nearby_distinct_open_obstacles_stay_distinct():
    """Two obstacles 45 m apart (1.5 turn radii, the closest gap tests/worldgen.py
    makes), each seen open by another vehicle from the side facing the other."""
    rng = np.random.default_rng(8)
    left, right = ellipse((0.0, 0.0), 40.0, 40.0), ellipse((125.0, 0.0), 40.0, 40.0)
    # left's east side (-70..70 deg) by A, right's west side (110..250 deg) by B
    ia = np.r_[1611:2000, 0:389]
    ib = np.arange(611, 1389)
    a = vmap("uavA", OA, [obstacle(1, observe(left, OA, rng, arc=ia), enu_between(left, O, OA)[ia],
                                   closed=False, bound=20.0)])
    b = vmap("uavB", OB, [obstacle(1, observe(right, OB, rng, arc=ib), enu_between(right, O, OB)[ib],
                                   closed=False, bound=20.0)])
    fus = FleetFusion(origin=O, convert=enu_between)
    fus.update(a)
    fus.update(b)
    assert len(fus.document()["obstacles"]) == 2
