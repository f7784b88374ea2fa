"""Splinegon construction and exact geometry (paper IV-A, eqs. 5-10).

Why: every map, bound and avoidance check rests on these arcs being right.
Circles must come back exactly (the biarc's defining property), the queries
must be exact on the arcs (checked against analytic circles and against
shapely on a very dense polyline), and degenerate input must either work
(collinear vertices, S-curves, inconsistent tangents, duplicates) or fail
with a ValueError that names the problem.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from mapping import Splinegon
from mapping.biarc import MAX_SWEEP, wrap

#: circle reproduction, as a fraction of the radius (the issue's figure)
CIRCLE_TOL_REL = 1e-9
#: agreement with shapely on a polyline whose sagitta is below this (m)
DENSE_TOL = 1e-5


def _circle(center, radius, angles):
    return np.asarray(center) + radius * np.stack([np.cos(angles), np.sin(angles)], 1)


@st.composite
def circle_cases(draw):
    n = draw(st.integers(4, 40))
    # gaps between consecutive vertices: no edge spans more than ~300 degrees
    gaps = np.array(draw(st.lists(st.floats(0.2, 1.0), min_size=n, max_size=n)))
    th0 = draw(st.floats(-np.pi, np.pi))
    th = th0 + np.cumsum(gaps) / gaps.sum() * 2 * np.pi
    cx = draw(st.floats(-1e4, 1e4))
    cy = draw(st.floats(-1e4, 1e4))
    r = draw(st.floats(0.05, 2e3))
    ccw = draw(st.booleans())
    return (cx, cy), r, th if ccw else th[::-1]


@settings(max_examples=60, deadline=None)
@given(circle_cases())
def test_circle_vertices_give_back_the_circle(case):
    c, r, th = case
    sg = Splinegon.from_vertices(_circle(c, r, th))
    pl = sg.polyline(max_spacing=r / 20)
    assert np.abs(np.hypot(*(pl - c).T) - r).max() <= CIRCLE_TOL_REL * r
    # curvature comes from short chords: far from the origin it keeps fewer digits
    assert np.allclose(np.abs(sg.curvatures), 1.0 / r, rtol=1e-6)
    assert sg.length == pytest.approx(2 * np.pi * r, rel=1e-9)
    assert sg.area == pytest.approx(np.pi * r * r, rel=1e-8)
    rng = np.random.default_rng(0)
    q = _circle(c, r, rng.uniform(0, 7, 500)) * 0 + np.asarray(c) + \
        r * rng.uniform(0.0, 2.0, (500, 1)) * np.stack([np.cos(a := rng.uniform(0, 7, 500)), np.sin(a)], 1)
    rr = np.hypot(*(q - c).T)
    assert np.abs(sg.distance(q) - np.abs(rr - r)).max() <= CIRCLE_TOL_REL * r
    far = np.abs(rr - r) > 1e-6 * r
    assert np.array_equal(sg.contains(q)[far], (rr < r)[far])


def test_orientation_and_shared_tangents():
    rng = np.random.default_rng(3)
    th = np.sort(rng.uniform(0, 2 * np.pi, 12))
    v = _circle((5, -3), 40, th) * (1 + 0.1 * rng.standard_normal((12, 1)))
    a, b = Splinegon.from_vertices(v), Splinegon.from_vertices(v[::-1])
    assert a.orientation == -b.orientation
    assert a.area == pytest.approx(b.area, rel=1e-12)
    assert a.length == pytest.approx(b.length, rel=1e-12)
    # C1 ("C2 contact" in the paper): each arc ends where the next starts, same heading
    for sg in (a, b):
        arcs = sg.arcs()
        p1 = arcs["p1"]
        p0n = np.roll(arcs["p0"], -1, axis=0)
        assert np.abs(p1 - p0n).max() < 1e-9
        h1 = arcs["a0"] + arcs["sweep"]
        assert np.abs(wrap(h1 - np.roll(arcs["a0"], -1))).max() < 1e-9


def test_queries_agree_with_shapely_on_a_dense_polyline():
    v = np.array([[0, 0], [40, -5], [70, 10], [60, 45], [30, 30], [5, 40], [-10, 20]], float)
    sg = Splinegon.from_vertices(v)
    dense = sg.polyline(0.01)
    ring = shapely.LinearRing(dense)
    poly = shapely.Polygon(dense)
    rng = np.random.default_rng(1)
    q = rng.uniform([-30, -30], [100, 80], (3000, 2))
    d_ref = shapely.distance(ring, shapely.points(q))
    assert np.abs(sg.distance(q) - d_ref).max() < DENSE_TOL
    inside = shapely.contains_xy(poly, q[:, 0], q[:, 1])
    clear = d_ref > 1e-3
    assert np.array_equal(sg.contains(q)[clear], inside[clear])
    assert sg.area == pytest.approx(poly.area, rel=1e-6)
    assert sg.length == pytest.approx(ring.length, rel=1e-6)
    # every vertex and junction is on the boundary
    assert sg.distance(sg.vertices).max() < 1e-9
    assert sg.distance(sg.junctions).max() < 1e-9


def test_polyline_spacing_and_closure():
    sg = Splinegon.from_vertices(np.array([[0, 0], [10, 0], [12, 8], [3, 10]], float))
    for h in (0.5, 1.0, 3.0):
        pl = sg.polyline(h)
        steps = np.hypot(*np.diff(np.vstack([pl, pl[:1]]), axis=0).T)
        assert steps.max() <= h + 1e-12
        assert not np.allclose(pl[0], pl[-1])
    with pytest.raises(ValueError, match="max_spacing"):
        sg.polyline(0)


def test_collinear_vertices_give_straight_edges():
    v = np.array([[0, 0], [10, 0], [20, 0], [30, 0], [15, 20]], float)
    sg = Splinegon.from_vertices(v)
    assert np.allclose(sg.curvatures[1], 0.0, atol=1e-15)
    assert np.allclose(sg.junctions[1], [15, 0], atol=1e-12)
    assert np.allclose(sg.tangents[1:3], 0.0, atol=1e-15)
    # points on the straight stretch are at distance zero, just above it at their height
    q = np.array([[12.0, 0.0], [18.0, 0.5]])
    assert np.allclose(sg.distance(q), [0.0, 0.5], atol=1e-12)


def test_parallel_tangents_make_an_s_curve():
    v = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    t = np.array([0.3, 0.3, 0.75 * np.pi, 1.5 * np.pi])
    sg = Splinegon.from_vertices(v, t)
    # the first edge's tangents are both 0.3 rad off its chord: equal chords, opposite curvatures
    k1, k2 = sg.curvatures[0]
    assert k1 == pytest.approx(-k2, rel=1e-12) and k1 != 0
    assert np.allclose(sg.junctions[0], [5, 0], atol=1e-12)
    assert not sg.tangent_fixed.any()


def test_inconsistent_tangents_are_pulled_towards_the_chord():
    v = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    # tangents pointing backwards along the polygon (eq. 8 violated)
    t = np.array([np.pi, np.pi, -np.pi / 2, 0.0]) + 0.2
    sg = Splinegon.from_vertices(v, t)
    assert sg.tangent_fixed.any()
    assert np.abs(sg.arcs()["sweep"]).max() <= MAX_SWEEP + 1e-12
    assert np.isfinite(sg.length) and sg.area > 0
    assert sg.distance(v).max() < 1e-9


def test_duplicate_and_near_duplicate_vertices_are_merged():
    base = _circle((1, 2), 10, np.linspace(0, 2 * np.pi, 8, endpoint=False))
    dup = np.insert(base, [3, 5], [base[2], base[4] + 1e-10], axis=0)
    dup = np.vstack([dup, base[:1]])            # closing point repeated
    a, b = Splinegon.from_vertices(base), Splinegon.from_vertices(dup)
    assert len(b) == 8
    assert np.allclose(a.vertices, b.vertices)
    assert a.length == pytest.approx(b.length, rel=1e-12)


@pytest.mark.parametrize("vertices, message", [
    ([[0, 0], [1, 0]], "at least 3 distinct"),
    ([[0, 0], [1, 0], [1, 0], [1e-12, 0]], "at least 3 distinct"),
    ([[0, 0], [1, 0], [np.nan, 1]], "NaN or inf"),
    ([[0, 0], [1, 0], [np.inf, 1]], "NaN or inf"),
    ([[0, 0], [1, 1], [2, 2], [3, 3]], "collinear"),
    ([0, 1, 2, 3], "shape"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "shape"),
    ("abc", "numeric"),
])
def test_bad_vertices_raise_a_value_error_that_names_the_problem(vertices, message):
    with pytest.raises(ValueError, match=message):
        Splinegon.from_vertices(vertices)


def test_bad_tangents_and_points():
    v = [[0, 0], [1, 0], [0, 1]]
    with pytest.raises(ValueError, match="tangents must have shape"):
        Splinegon.from_vertices(v, [0.0, 1.0])
    with pytest.raises(ValueError, match="tangents contain NaN"):
        Splinegon.from_vertices(v, [0.0, np.nan, 1.0])
    sg = Splinegon.from_vertices(v)
    with pytest.raises(ValueError, match="shape"):
        sg.distance(np.zeros((3, 3)))
    assert sg.distance([0.0, 0.0]).shape == (1,)


def test_segments_describe_each_edge():
    v = np.array([[0, 0], [10, 0], [12, 8], [3, 10]], float)
    sg = Splinegon.from_vertices(v)
    assert len(sg.segments) == 4
    s = sg.segments[1]
    assert s.start == tuple(v[1]) and s.end == tuple(v[2])
    assert np.allclose(s.junction, sg.junctions[1])
    assert s.curvatures == tuple(sg.curvatures[1])


@st.composite
def star_polygons(draw):
    n = draw(st.integers(5, 24))
    gaps = np.array(draw(st.lists(st.floats(0.3, 1.0), min_size=n, max_size=n)))
    th = np.cumsum(gaps) / gaps.sum() * 2 * np.pi
    r = 30.0 * (1 + 0.25 * np.array(draw(st.lists(st.floats(-1, 1), min_size=n, max_size=n))))
    v = np.stack([r * np.cos(th), r * np.sin(th)], 1) + draw(st.tuples(st.floats(-500, 500), st.floats(-500, 500)))
    return v if draw(st.booleans()) else v[::-1]


@settings(max_examples=40, deadline=None)
@given(star_polygons())
def test_random_splinegons_are_closed_smooth_and_exact(v):
    from hypothesis import assume

    sg = Splinegon.from_vertices(v)
    arcs = sg.arcs()
    # positions and headings continuous at every vertex and junction
    assert np.abs(arcs["p1"] - np.roll(arcs["p0"], -1, axis=0)).max() < 1e-9
    if not sg.tangent_fixed.any():
        assert np.abs(wrap(arcs["a0"] + arcs["sweep"] - np.roll(arcs["a0"], -1))).max() < 1e-9
    assert sg.distance(sg.vertices).max() < 1e-9
    dense = sg.polyline(0.02)
    poly = shapely.Polygon(dense)
    assume(poly.is_valid)                      # a self-crossing curve has no even-odd interior to compare
    assert sg.area == pytest.approx(poly.area, rel=1e-5)
    rng = np.random.default_rng(0)
    lo, hi = dense.min(0) - 5, dense.max(0) + 5
    q = rng.uniform(lo, hi, (800, 2))
    d_ref = shapely.distance(poly.exterior, shapely.points(q))
    assert np.abs(sg.distance(q) - d_ref).max() < 1e-4
    clear = d_ref > 1e-3
    assert np.array_equal(sg.contains(q)[clear], shapely.contains_xy(poly, q[clear, 0], q[clear, 1]))
