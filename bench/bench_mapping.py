"""Mapping benchmarks: speed of the fit and of one incremental update, and the
accuracy figures of issue 2 (ratios measured in one run, never asserted).

Run: ``python bench/bench_mapping.py`` (``--quick`` for fewer seeds).
Scenario (tests/synth.py): a vehicle circling each shape at 45 m standoff,
18 m/s, 10 Hz, 72 sectors of 5 degrees, range noise 0.1 m, position error
0.5 m (Gauss-Markov, 20 s correlation time).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import synth  # noqa: E402
from mapping import MapConfig, ObstacleMap, fit_splinegon  # noqa: E402
from mapping.vertices import boundary_ring, fit_ring  # noqa: E402

AREA = "mapping"
SHAPES = ["ellipse", "superellipse", "bean", "peanut"]


def _best_ms(fn, repeat):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def _row(what, value, unit, goal="", note=""):
    return {"area": AREA, "what": what, "value": value, "unit": unit, "goal": goal, "note": note}


def speed_rows(quick):
    import shapely

    rows = []
    sh = synth.shape_by_name("ellipse")
    pts = synth.all_points(synth.orbit_scans([sh], seed=0))
    rng = np.random.default_rng(0)
    p5k = pts[rng.choice(len(pts), 5000, replace=False)]
    rep = 10 if quick else 40
    fit_splinegon(p5k)
    t_fit = _best_ms(lambda: fit_splinegon(p5k), rep)
    mp = shapely.multipoints(p5k)
    t_hull = _best_ms(lambda: shapely.concave_hull(mp), rep)
    t_hull3 = _best_ms(lambda: shapely.concave_hull(mp, ratio=0.3), rep)
    rows.append(_row("fit_splinegon, 5000 points, 20 vertices", round(t_fit, 2), "ms", "<= 20",
                     "median"))
    rows.append(_row("shapely concave_hull, same points (ratio=0, default)", round(t_hull, 2), "ms", "",
                     f"fit / hull = {t_fit / t_hull:.2f} (goal <= 1)"))
    rows.append(_row("shapely concave_hull, same points (ratio=0.3)", round(t_hull3, 2), "ms", "",
                     f"fit / hull = {t_fit / t_hull3:.2f}"))
    # one incremental update: a 72-sector scan into the map, over a whole lap.
    # The refit is lazy (done when the map is read): timed here is add_scan
    # plus a read of ``obstacles`` after every scan, the live service's worst
    # case; a replay reads once at the end and pays add_scan alone
    scans = synth.orbit_scans([sh], seed=1, laps=2.2)
    om = ObstacleMap()
    ts, refit, t_add = [], [], []
    for s in scans:
        v = om.obstacles[0].splinegon if om.obstacles else None
        t = time.perf_counter()
        om.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
        t1 = time.perf_counter()
        obs = om.obstacles
        ts.append(time.perf_counter() - t)
        t_add.append(t1 - t)
        refit.append(bool(obs) and obs[0].splinegon is not v)
    ts, refit, t_add = 1e3 * np.array(ts), np.array(refit), 1e3 * np.array(t_add)
    rows.append(_row("ObstacleMap.add_scan, 72-sector scan, mean incl. refits", round(float(ts.mean()), 3),
                     "ms", "<= 1", f"{len(ts)} scans, {int(refit.sum())} refits, map read after each scan"))
    rows.append(_row("ObstacleMap.add_scan alone (refits deferred), mean", round(float(t_add.mean()), 3),
                     "ms", "", "what a replay pays per scan (it reads the map once, at the end)"))
    rows.append(_row("ObstacleMap.add_scan without a refit, median", round(float(np.median(ts[~refit])), 3),
                     "ms", "<= 1", f"p95 {np.percentile(ts[~refit], 95):.3f} ms"))
    rows.append(_row("ObstacleMap.add_scan with a refit, median", round(float(np.median(ts[refit])), 3),
                     "ms", "", "every 10 scans with new data or +5 % coverage"))
    rows.append(_row("obstacle state", om.memory_floats(), "floats", "constant",
                     f"after {len(scans)} scans, {om.obstacles[0].n_measurements} returns"))
    return rows


def accuracy_rows(quick):
    import shapely

    rows = []
    seeds = [0] if quick else [0, 1, 2]
    for name in SHAPES:
        sh = synth.shape_by_name(name)
        acc = {k: [] for k in ("rm", "rh", "rd", "pm", "ph", "pd", "nm", "nh", "fl", "inc",
                               "am", "ah", "apm", "aph")}
        for seed in seeds:
            for pos_sigma in (0.5, 0.0):
                scans = synth.orbit_scans([sh], seed=seed, pos_sigma=pos_sigma)
                pts = synth.all_points(scans)
                sg = fit_splinegon(pts, 20)
                v = sg.vertices
                ms, hs = synth.splinegon_errors(sh, sg)
                mp, hp = synth.polygon_errors(sh, v)
                if pos_sigma == 0.0:
                    acc["nm"].append(ms / mp)
                    acc["nh"].append(hs / hp)
                    continue
                md, _ = synth.splinegon_errors(sh, fit_splinegon(pts, 200))
                ring, _ = boundary_ring(pts, 360)
                sp = fit_ring(ring, 20, method="paper")
                vp = sp.vertices
                pm, ph = synth.splinegon_errors(sh, sp)
                ppm, pph = synth.polygon_errors(sh, vp)
                acc["am"].append(ms)
                acc["ah"].append(hs)
                acc["apm"].append(pm)
                acc["aph"].append(ph)
                acc["rm"].append(ms / mp)
                acc["rh"].append(hs / hp)
                acc["rd"].append(ms / md)
                acc["pm"].append(pm / ppm)
                acc["ph"].append(ph / pph)
                acc["pd"].append(pm / md)
                om = ObstacleMap()
                for s in scans:
                    om.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
                om.refit()
                ob = om.obstacles[0]
                mi, _ = synth.splinegon_errors(sh, ob.splinegon)
                lr = shapely.LinearRing(ob.ring(0.5))
                _, _, err = synth.boundary_errors(sh, lambda p: shapely.distance(lr, shapely.points(p)))
                acc["inc"].append(mi / ms)
                acc["fl"].append(ms / synth.data_floor(sh, seed=seed)[0])
        w = lambda k: round(float(np.max(acc[k])), 3)  # noqa: E731
        n = f"worst of seeds {seeds}"
        mean = lambda k: round(float(np.mean(acc[k])), 3)  # noqa: E731
        rows += [
            _row(f"{name}: splinegon mean / Hausdorff error, curvature placement",
                 f"{mean('am')} / {mean('ah')}", "m", "", f"mean of seeds {seeds}"),
            _row(f"{name}: splinegon mean / Hausdorff error, paper's rule",
                 f"{mean('apm')} / {mean('aph')}", "m", "", f"mean of seeds {seeds}"),
            _row(f"{name}: splinegon/polygon mean error", w("rm"), "ratio", "<= 0.5", n),
            _row(f"{name}: splinegon/polygon Hausdorff", w("rh"), "ratio", "<= 0.6", n),
            _row(f"{name}: splinegon(20)/dense(200) mean error", w("rd"), "ratio", "<= 1.3", n),
            _row(f"{name}: same, no position error: mean / Hausdorff vs polygon",
                 f"{w('nm')} / {w('nh')}", "ratio", "<= 0.5 / 0.6", n),
            _row(f"{name}: paper's rule: splinegon/polygon mean, Hausdorff, /dense",
                 f"{w('pm')} / {w('ph')} / {w('pd')}", "ratio", "", n),
            _row(f"{name}: incremental map / batch fit mean error", w("inc"), "ratio", "~1", n),
            _row(f"{name}: splinegon mean error / data floor (nav error left in the mean curve)",
                 f"{round(float(np.min(acc['fl'])), 3)}-{w('fl')}", "ratio", "", f"seeds {seeds}"),
        ]
    return rows


def bound_rows(quick):
    """What the map reports (registered scans, the vertex budget) against the
    truth over independent draws of the navigation error: the issue's
    splinegon / polygon figures, and bound_m."""
    import shapely

    rows = []
    seeds = list(range(3 if quick else 10))
    n = f"seeds 0-{seeds[-1]}"
    for name in SHAPES:
        sh = synth.shape_by_name(name)
        cov, b, m, rm, rh, nv, m_off = [], [], [], [], [], [], []
        for seed in seeds:
            for register in (True, False):
                om = ObstacleMap(MapConfig(register=register))
                for s in synth.orbit_scans([sh], seed=seed):
                    om.add_scan(s.t, s.sensor_xy, s.points, s.sigma)
                om.refit()
                ob = om.obstacles[0]
                lr = shapely.LinearRing(ob.ring(0.5))
                _, _, err = synth.boundary_errors(sh, lambda p: shapely.distance(lr, shapely.points(p)))
                if not register:
                    m_off.append(float(np.mean(err)))
                    continue
                cov.append(float(np.mean(err <= ob.bound_m)))
                b.append(ob.bound_m)
                m.append(float(np.mean(err)))
                ms, hs = synth.splinegon_errors(sh, ob.splinegon)
                mp, hp = synth.polygon_errors(sh, ob.splinegon.vertices)
                rm.append(ms / mp)
                rh.append(hs / hp)
                nv.append(len(ob.splinegon))
        b, m, rm, rh = np.array(b), np.array(m), np.array(rm), np.array(rh)
        rows += [
            _row(f"{name}: map splinegon/polygon mean error", f"{np.median(rm):.2f} ({rm.max():.2f})",
                 "ratio", "<= 0.5", f"median (worst) of {n}; met on {int((rm <= 0.5).sum())}/{len(rm)}"),
            _row(f"{name}: map splinegon/polygon Hausdorff", f"{np.median(rh):.2f} ({rh.max():.2f})",
                 "ratio", "<= 0.6", f"median (worst) of {n}; met on {int((rh <= 0.6).sum())}/{len(rh)}"),
            _row(f"{name}: map vertices (vertex budget)", f"{min(nv)}-{max(nv)}", "vertices", "16-20", n),
            _row(f"{name}: map mean error, registered / not", f"{m.mean():.3f} / {np.mean(m_off):.3f}",
                 "m", "", f"mean of {n}"),
            _row(f"{name}: bound_m coverage of true boundary, worst flight", round(min(cov), 4),
                 "fraction", ">= 0.99", n),
            _row(f"{name}: bound_m / mean error over flights", round(float(b.mean() / m.mean()), 2),
                 "ratio", "<= 4", f"{n}; bound_m {b.min():.2f}-{b.max():.2f} m; floor 4.08 (BLUE variance) "
                 "- 4.35 (the plain mean's, used) at 99.5 %"),
            _row(f"{name}: bound_m / mean error, per flight", f"{np.min(b / m):.1f}-{np.max(b / m):.1f}",
                 "ratio", "<= 4", f"{n}; mean error {m.min():.2f}-{m.max():.2f} m"),
        ]
    return rows


def size_rows(quick):
    """Splinegon vs polygon as the shapes grow (same sensor, standoff, noise):
    the polygon's error grows with size, the data's floor does not."""
    rows = []
    seeds = [0, 1] if quick else [0, 1, 2, 3]
    for scale in ((1.0, 2.0) if quick else (1.0, 1.5, 2.0)):
        for name in SHAPES:
            sh = synth.shape_by_name(name, scale=scale)
            e = []
            for seed in seeds:
                pts = synth.all_points(synth.orbit_scans([sh], seed=seed))
                sg = fit_splinegon(pts, 20)
                e.append(synth.splinegon_errors(sh, sg) + synth.polygon_errors(sh, sg.vertices))
            ms, hs, mp, hp = np.mean(e, axis=0)
            size = float(np.ptp(sh.boundary, axis=0).max())
            rows.append(_row(f"{name} x{scale} ({size:.0f} m): splinegon/polygon mean, Hausdorff",
                             f"{ms / mp:.2f} / {hs / hp:.2f}", "ratio", "<= 0.5 / 0.6",
                             f"ratio of means, seeds {seeds}; splinegon {ms:.2f} m, polygon {mp:.2f} m"))
    return rows


def run(quick: bool = False) -> list[dict]:
    """Benchmark rows (see module docstring)."""
    return speed_rows(quick) + accuracy_rows(quick) + bound_rows(quick) + size_rows(quick)


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['what']:<66} {r['value']!s:>22} {r['unit']:<9} goal {r['goal']:<12} {r['note']}")
