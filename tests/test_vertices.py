"""Vertex selection and batch fitting on synthetic laser scans (paper IV-B).

Why: the paper's claim is that 16-20 well-placed vertices joined by biarcs
describe a curved obstacle far better than the polygon on the same vertices
and nearly as well as a dense fit. These tests fly the issue's scenario (a
vehicle circling each shape at 45 m standoff, 72 sectors of 5 degrees, range
noise 0.1 m, slowly varying position error 0.5 m) over an ellipse 2:1, a
superellipse of exponent 4, a bean and a peanut, and check the figures the
issue names. Measured, not assumed: with the position error in, the error of
every fit sits at the data's noise floor (~0.25-0.55 m: the navigation error
left after averaging, measured by synth.data_floor, and matched by the fit
within a few per cent), so the ratio to the polygon meets the issue's 0.5x
on only 14 of 40 flights at these sizes (100-160 m across; the polygon's error grows with size,
the floor does not: bench/bench_mapping.py sweeps it); the geometric claim
is checked with the position error switched off, the noisy claim at the
measured level over ten draws of the navigation error (see NOISY_MEAN_RATIO_MAX).
"""

from __future__ import annotations

import numpy as np
import pytest

import synth
from mapping import fit_splinegon, select_vertices
from mapping.vertices import boundary_ring, fit_ring, select_paper

SHAPES = ["ellipse", "superellipse", "bean", "peanut"]
#: the issue's targets: splinegon / polygon on the same vertices
MEAN_RATIO_MAX = 0.5
HAUSDORFF_RATIO_MAX = 0.6
#: splinegon (20 vertices) / dense fit (200 vertices), mean error
DENSE_RATIO_MAX = 1.3
#: independent draws of the navigation error the noisy figures are taken over
NOISY_SEEDS = range(10)
#: with the 0.5 m position error the polygon's error is partly noise too.
#: Measured over seeds 0-9, splinegon / polygon mean error: median 0.67
#: ellipse, 0.66 superellipse, 0.47 bean, 0.45 peanut; worst 0.93 (ellipse,
#: seed 6). The issue's 0.5x is met on 14 of 40 flights.
NOISY_MEAN_RATIO_MEDIAN_MAX = 0.72
NOISY_MEAN_RATIO_MAX = 0.97
#: Hausdorff: the issue's 0.6x holds on 34 of 40 flights (seed 7, the largest
#: navigation error of the ten, and two others exceed it; worst 0.79,
#: superellipse seed 7). With the ring's tangents; the 3-vertex-circle
#: tangents gave worst 0.99.
NOISY_HAUSDORFF_FLIGHTS_MET_MIN = 0.8
NOISY_HAUSDORFF_RATIO_MAX = 0.85
#: with the vertex budget told sigma = 0.5 m (seeds 0-9): 16 vertices on 36
#: of 40 flights (17-19 on the rest), mean error within 1.02-1.09x that of 20
#: vertices; splinegon / polygon mean error median 0.51 ellipse, 0.53
#: superellipse, 0.34 bean, 0.32 peanut, worst 0.77; Hausdorff worst 0.60.
#: (On the map, which also registers the scans, the figures are better:
#: tests/test_obstacle_map.py.)
BUDGET_VS_MAX_VERTICES_MAX = 1.12
BUDGET_MEAN_RATIO_MEDIAN_MAX = 0.56
BUDGET_MEAN_RATIO_MAX = 0.8
BUDGET_HAUSDORFF_RATIO_MAX = 0.62
#: splinegon mean error / the data's floor (synth.data_floor: the navigation
#: error left in a perfectly denoised mean curve), measured 0.97-1.07 over
#: seeds 0-9: the fit is at the floor, there is nothing left to gain by fitting
FLOOR_RATIO_MAX = 1.1
N_VERTICES = 20


def _fit_all(name, seed=0, **kw):
    sh = synth.shape_by_name(name)
    pts = synth.all_points(synth.orbit_scans([sh], seed=seed, **kw))
    sg = fit_splinegon(pts, N_VERTICES)
    v = sg.vertices
    assert np.allclose(v, select_vertices(pts, N_VERTICES))
    dense = fit_splinegon(pts, 200)
    return sh, pts, v, sg, dense


@pytest.mark.parametrize("name", SHAPES)
def test_splinegon_beats_polygon_on_laser_noise(name):
    sh, pts, v, sg, _ = _fit_all(name, pos_sigma=0.0)
    assert 16 <= len(v) <= N_VERTICES
    ms, hs = synth.splinegon_errors(sh, sg)
    mp, hp = synth.polygon_errors(sh, v)
    assert ms <= MEAN_RATIO_MAX * mp, (ms, mp)
    assert hs <= HAUSDORFF_RATIO_MAX * hp, (hs, hp)


@pytest.mark.parametrize("name", SHAPES)
def test_fit_with_position_error_is_near_the_dense_fit(name):
    mean_ratio, haus_ratio = [], []
    for seed in NOISY_SEEDS:
        sh, pts, v, sg, dense = _fit_all(name, seed=seed)
        ms, hs = synth.splinegon_errors(sh, sg)
        md = synth.boundary_errors(sh, dense.distance, n=1000)[0]   # its mean only: cheaper
        mp, hp = synth.polygon_errors(sh, v)
        assert ms <= DENSE_RATIO_MAX * md, (seed, ms, md)
        mean_ratio.append(ms / mp)
        haus_ratio.append(hs / hp)
    mean_ratio, haus_ratio = np.array(mean_ratio), np.array(haus_ratio)
    assert np.median(mean_ratio) <= NOISY_MEAN_RATIO_MEDIAN_MAX, mean_ratio
    assert mean_ratio.max() <= NOISY_MEAN_RATIO_MAX, mean_ratio
    assert np.mean(haus_ratio <= HAUSDORFF_RATIO_MAX) >= NOISY_HAUSDORFF_FLIGHTS_MET_MIN, haus_ratio
    assert haus_ratio.max() <= NOISY_HAUSDORFF_RATIO_MAX, haus_ratio


@pytest.mark.parametrize("name", SHAPES)
def test_vertex_budget_spends_no_vertex_below_the_navigation_error(name):
    # told the navigation error (sigma, as the map tells it), the fit uses the
    # fewest vertices from 16 whose fit is as good within 0.1 sigma: at the
    # same accuracy as 20 (the data's floor), so the polygon on them is worse
    rows = []
    for seed in NOISY_SEEDS:
        sh, pts, _, sg20, dense = _fit_all(name, seed=seed)
        sg = fit_splinegon(pts, N_VERTICES, sigma=0.5)
        assert np.allclose(sg.vertices, select_vertices(pts, N_VERTICES, sigma=0.5))
        ms, hs = synth.splinegon_errors(sh, sg)
        mp, hp = synth.polygon_errors(sh, sg.vertices)
        md = synth.boundary_errors(sh, dense.distance, n=1000)[0]
        rows.append((len(sg), ms / synth.splinegon_errors(sh, sg20)[0], ms / mp, hs / hp, ms / md))
    nv, vs20, mean_r, haus_r, dense_r = np.array(rows).T
    assert np.all((16 <= nv) & (nv <= 19)) and np.median(nv) == 16, nv
    assert vs20.max() <= BUDGET_VS_MAX_VERTICES_MAX, vs20
    assert dense_r.max() <= DENSE_RATIO_MAX, dense_r
    assert np.median(mean_r) <= BUDGET_MEAN_RATIO_MEDIAN_MAX, mean_r
    assert mean_r.max() <= BUDGET_MEAN_RATIO_MAX, mean_r
    assert haus_r.max() <= BUDGET_HAUSDORFF_RATIO_MAX, haus_r


def test_vertex_budget_keeps_every_vertex_when_the_noise_is_unknown_or_nil():
    sh = synth.shape_by_name("superellipse")
    pts = synth.all_points(synth.orbit_scans([sh], seed=0, pos_sigma=0.0))
    assert len(fit_splinegon(pts, 20)) == 20
    assert len(fit_splinegon(pts, 20, sigma=0.0)) == 20
    # a dense fit stays dense, a small one is not padded
    assert len(fit_splinegon(pts, 200, sigma=0.5)) == 200
    assert len(fit_splinegon(pts, 12, sigma=0.5)) == 12
    assert len(fit_splinegon(pts, 20, sigma=5.0, min_vertices=10)) == 10


@pytest.mark.parametrize("name", SHAPES)
def test_fit_with_position_error_sits_at_the_datas_floor(name):
    # why the noisy ratio to the polygon stays above the 0.5x at these
    # sizes: the splinegon is as close to the truth as the data's mean curve
    # is; what remains is the navigation error, not the fit
    sh, _, _, sg, _ = _fit_all(name)
    floor, _ = synth.data_floor(sh, seed=0)
    ms, _ = synth.splinegon_errors(sh, sg)
    assert ms <= FLOOR_RATIO_MAX * floor, (ms, floor)


def test_curvature_placement_beats_the_papers_rule():
    # measured on all four shapes: the paper's elimination rule leaves long
    # edges where the curvature changes (superellipse corners, peanut waist)
    ours, paper = [], []
    for name in SHAPES:
        sh = synth.shape_by_name(name)
        pts = synth.all_points(synth.orbit_scans([sh], seed=0))
        ring, _ = boundary_ring(pts, 360)
        ours.append(synth.splinegon_errors(sh, fit_splinegon(pts, 20)))
        paper.append(synth.splinegon_errors(sh, fit_ring(ring, 20, method="paper")))
        assert np.allclose(fit_ring(ring, 20, method="paper").vertices, select_paper(ring, 20))
    ours, paper = np.array(ours), np.array(paper)
    assert ours[:, 0].mean() < paper[:, 0].mean()
    assert ours[:, 1].max() < paper[:, 1].max()


def test_vertices_are_ordered_round_the_boundary_whatever_the_input_order():
    sh = synth.shape_by_name("bean")
    pts = synth.all_points(synth.orbit_scans([sh], seed=0, pos_sigma=0.0))
    rng = np.random.default_rng(5)
    a = select_vertices(pts, 18)
    b = select_vertices(pts[rng.permutation(len(pts))], 18)
    assert np.allclose(a, b)
    assert len(a) == 18
    x, y = a[:, 0], a[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0     # counter-clockwise
    ang = np.unwrap(np.arctan2(*(a - pts.mean(0)).T[::-1]))
    assert np.all(np.diff(ang) > 0)
    assert sh.distance(a).max() < 0.5


@pytest.mark.parametrize("points, kw, message", [
    (np.zeros((2, 2)), {}, "at least 3"),
    (np.array([[0, 0], [1, np.nan], [2, 2]]), {}, "NaN or inf"),
    (np.zeros((5, 3)), {}, "shape"),
    (np.random.default_rng(0).normal(size=(50, 2)), {"max_vertices": 2}, "max_vertices"),
    (np.random.default_rng(0).normal(size=(50, 2)), {"method": "magic"}, "method"),
    (np.random.default_rng(0).normal(size=(50, 2)), {"sigma": -1.0}, "sigma"),
    (np.random.default_rng(0).normal(size=(50, 2)), {"sigma": float("nan")}, "sigma"),
    (np.random.default_rng(0).normal(size=(50, 2)), {"min_vertices": 25}, "min_vertices"),
])
def test_bad_points_raise_a_value_error_that_names_the_problem(points, kw, message):
    with pytest.raises(ValueError, match=message):
        select_vertices(points, **kw)


def test_fan_raycast_matches_the_stubs_ray_casting():
    # the generator's fast ray caster must give the stub's exact answer
    from sitl_stub.shapes import raycast

    shapes = list(synth.test_shapes().values())
    for o, h in [((0.0, -130.0), 0.3), ((120.0, 10.0), 2.0), ((-90.0, 60.0), -1.0)]:
        inc = np.deg2rad(5.0)
        ref = raycast(shapes, o, h - inc * np.arange(72), 120.0)
        got = synth.fan_raycast(shapes, o, h, inc, 72, 120.0)
        assert np.array_equal(np.isfinite(ref), np.isfinite(got))
        ok = np.isfinite(ref)
        assert ok.sum() > 5
        assert np.abs(ref[ok] - got[ok]).max() < 1e-9


def test_a_shape_that_folds_back_is_ordered_along_its_concave_hull():
    # a disc with a deep slot: rays from the centroid cross the boundary
    # several times, so angular order would cut across the slot
    from shapely.geometry import Point, box

    from mapping.vertices import _fold_fraction
    from sitl_stub.shapes import make_polygon

    poly = Point(0, 0).buffer(60, 128).difference(box(-15, 0, 15, 70))
    ext = poly.exterior
    rng = np.random.default_rng(0)
    pts = np.array([ext.interpolate(f, normalized=True).coords[0] for f in rng.uniform(0, 1, 5000)])
    pts += rng.normal(0, 0.2, pts.shape)
    sh = make_polygon(np.asarray(ext.coords)[:-1])
    assert _fold_fraction(pts, 360) > 0.5
    m, h = synth.splinegon_errors(sh, fit_splinegon(pts, 30))
    assert m < 0.3 and h < 3.0          # the slot's square corners cost ~2 m at 30 vertices
    # the shapes are star-shaped about their centroid: no fallback
    for name in SHAPES:
        p = synth.all_points(synth.orbit_scans([synth.shape_by_name(name)], seed=0))
        assert _fold_fraction(p, 360) == 0.0


@pytest.mark.parametrize("n", [3, 4, 7, 12, 20])
def test_few_exact_points_of_a_circle_give_the_circle(n):
    # every point is a vertex (no more of them than max_vertices): the
    # splinegon's own tangents make it the circle, whatever the spacing
    rng = np.random.default_rng(n)
    c, r = np.array([312.0, -87.0]), 41.0
    a = 2 * np.pi * (np.arange(n) + rng.uniform(-0.2, 0.2, n)) / n
    pts = c + r * np.c_[np.cos(a), np.sin(a)]
    sg = fit_splinegon(rng.permutation(pts))
    assert len(sg) == n
    t = np.linspace(0, 2 * np.pi, 2000)
    assert np.abs(sg.distance(c + r * np.c_[np.cos(t), np.sin(t)])).max() <= 1e-9 * r


def test_sparse_points_are_fitted_on_the_points_not_on_their_chords():
    # 80 points (40 ring points, 2 per vertex): vertices on the chords between
    # them sat inside the boundary by the chords' sagitta. Measured mean error
    # over the four shapes 0.32 m that way, 0.15 m on the points (exact and
    # 0.1 m noise, 5 draws each)
    rng = np.random.default_rng(1)
    errs = []
    for sh in synth.test_shapes().values():
        b = sh.boundary
        for _ in range(5):
            idx = rng.choice(len(b), 80, replace=False)
            for noise in (0.0, 0.1):
                errs.append(synth.splinegon_errors(sh, fit_splinegon(b[idx] + rng.normal(0, noise, (80, 2))))[0])
    assert np.mean(errs) <= 0.2, np.mean(errs)
