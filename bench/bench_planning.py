"""Planning benchmarks: Dubins batch and scalar speed against OMPL, avoidance replanning, orbits.

Run: ``python bench/bench_planning.py [--quick]``. Every timing is measured
in this one run, on the same pose pairs, so the ratios are fair on a shared
machine; the absolute figures are only indicative.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from service.planning import (NoSafePath, orbit, path_lengths, plan_route, plan_safe_path,
                              sample_route, shortest_path)

AREA = "planning"


def _ompl_per_pair(st, gl, r, from_numpy=False):
    """Seconds per OMPL distance call in a Python loop; poses from lists (tightest) or numpy rows."""
    from ompl import base as ob

    space = ob.DubinsStateSpace(r)
    a, b = space.allocState(), space.allocState()
    sl, gll = (st, gl) if from_numpy else (st.tolist(), gl.tolist())
    t0 = time.perf_counter()
    for s, g in zip(sl, gll):
        a.setX(s[0]); a.setY(s[1]); a.setYaw(s[2])
        b.setX(g[0]); b.setY(g[1]); b.setYaw(g[2])
        space.distance(a, b)
    return (time.perf_counter() - t0) / len(sl)


def dubins_rows(quick):
    n = 20_000 if quick else 100_000
    n_loop = 20_000 if quick else 50_000
    r = 40.0
    rng = np.random.default_rng(7)
    st = np.column_stack([rng.uniform(-500, 500, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    gl = np.column_stack([rng.uniform(-500, 500, (n, 2)), rng.uniform(-math.pi, math.pi, n)])

    def batch():
        t0 = time.perf_counter()
        path_lengths(st, gl, r)
        return (time.perf_counter() - t0) / n

    def scalar():
        sl, gll = st[:n_loop].tolist(), gl[:n_loop].tolist()
        t0 = time.perf_counter()
        for s, g in zip(sl, gll):
            shortest_path(s, g, r)
        return (time.perf_counter() - t0) / n_loop

    reps = 5 if quick else 7
    # interleaved, best of each: the machine is shared, and a slow moment
    # should not fall on one side of the comparison only
    t_ompl = t_ompl_np = t_batch = t_scalar = math.inf
    for _ in range(reps):
        t_batch = min(t_batch, batch())
        try:
            t_ompl = min(t_ompl, _ompl_per_pair(st[:n_loop], gl[:n_loop], r))
            t_ompl_np = min(t_ompl_np, _ompl_per_pair(st[:n_loop], gl[:n_loop], r, from_numpy=True))
        except ImportError:
            t_ompl = t_ompl_np = math.nan
        t_scalar = min(t_scalar, scalar())
    rows = []
    # near pairs (all within 4 r) exercise the CCC words too
    stn = st.copy()
    gln = np.column_stack([st[:, :2] + rng.uniform(-2 * r, 2 * r, (n, 2)), gl[:, 2]])
    t_near = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        path_lengths(stn, gln, r)
        t_near = min(t_near, (time.perf_counter() - t0) / n)
    note = f"{n} random pairs in a 1 km square, r = {r:g} m; best of {reps}, interleaved with OMPL"
    rows.append(dict(area=AREA, what="path_lengths (numpy batch) per pair", value=t_batch * 1e6, unit="us",
                     goal="", note=note))
    rows.append(dict(area=AREA, what="path_lengths per pair, pairs within 2 r", value=t_near * 1e6, unit="us",
                     goal="", note="CCC words feasible for most"))
    rows.append(dict(area=AREA, what="OMPL DubinsStateSpace.distance per pair, Python loop over lists",
                     value=t_ompl * 1e6, unit="us", goal="", note=f"{n_loop} pairs, state setters + distance"))
    rows.append(dict(area=AREA, what="OMPL per pair, Python loop over numpy rows", value=t_ompl_np * 1e6,
                     unit="us", goal="", note="the same loop indexing (N, 3) arrays"))
    rows.append(dict(area=AREA, what="batch speed-up over OMPL loop (lists)", value=t_ompl / t_batch, unit="x",
                     goal=">= 5", note="the strictest comparison"))
    rows.append(dict(area=AREA, what="batch speed-up over OMPL loop (numpy rows)", value=t_ompl_np / t_batch,
                     unit="x", goal=">= 5", note=""))
    rows.append(dict(area=AREA, what="shortest_path (scalar, full DubinsPath) per call", value=t_scalar * 1e6,
                     unit="us", goal="", note=f"{n_loop} calls"))
    rows.append(dict(area=AREA, what="scalar shortest_path time / OMPL loop time", value=t_scalar / t_ompl,
                     unit="x", goal="<= 10", note=""))
    return rows


# ------------------------------------------------------------ avoidance

def _resample(ring, spacing=0.5):
    closed = np.vstack([ring, ring[:1]])
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    si = np.linspace(0, s[-1], max(8, int(math.ceil(s[-1] / spacing))), endpoint=False)
    return np.column_stack([np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])])


def _scene(rng, n_obs, radius, margin, area=1400.0):
    from sitl_stub.shapes import make_bean, make_circle, make_ellipse, make_peanut, make_superellipse

    def shape(c):
        k = rng.integers(5)
        size = rng.uniform(30, 90)
        rot = rng.uniform(0, math.pi)
        if k == 0:
            return make_circle(c, size)
        if k == 1:
            return make_ellipse(c, (size, size * rng.uniform(0.4, 0.9)), rot)
        if k == 2:
            return make_superellipse(c, (size, size * rng.uniform(0.5, 1)), rng.uniform(2.5, 5), rot)
        if k == 3:
            return make_bean(c, size, rotation=rot)
        return make_peanut(c, size * 0.6, size * 0.7, rot)

    shapes = []
    tries = 0
    while len(shapes) < n_obs and tries < 5000:
        tries += 1
        c = rng.uniform([-area / 2, 100], [area / 2, area])
        sh = shape(c)
        if all(np.hypot(*(c - o.center)) > sh.extent + o.extent + 2 * margin + 0.5 * radius for o in shapes) \
                and np.hypot(*(c - np.array([0.0, -100.0]))) > sh.extent + margin + 3 * radius:
            shapes.append(sh)
    wps = []
    while len(wps) < 3:
        p = rng.uniform([-area / 2, 0], [area / 2, area + 200])
        if all(o.distance(p[None])[0] > margin + radius and not o.contains(p[None])[0] for o in shapes):
            wps.append(p)
    wps.sort(key=lambda p: p[1])
    return shapes, np.array(wps)


def avoidance_rows(quick):
    r, m = 40.0, 20.0
    n = 15 if quick else 60
    rng = np.random.default_rng(11)
    pose = (0.0, -100.0, math.pi / 2)
    times, ratios, bypass, fails, worst = [], [], 0, 0, math.inf
    for _ in range(n):
        shapes, wps = _scene(rng, 10, r, m)
        rings = [_resample(s.boundary) for s in shapes]
        t0 = time.perf_counter()
        try:
            route = plan_safe_path(pose, wps, rings, r, m)
        except NoSafePath:
            fails += 1
            continue
        times.append(time.perf_counter() - t0)
        ratios.append(route.length / plan_route(pose, wps, r).length)
        bypass += route.meta["bypass_points"] > 0
        pts = route.sample(0.5)[:, :2]
        worst = min(worst, min(float(s.distance(pts).min()) for s in shapes))
    times = np.array(times) * 1e3
    note = f"{n} random scenes, 10 obstacles each (5 shape kinds, 0.5 m rings), 3 waypoints, r={r:g} m, margin={m:g} m"
    return [
        dict(area=AREA, what="avoidance replan, 10 obstacles: median", value=float(np.median(times)), unit="ms",
             goal="<= 50", note=note),
        dict(area=AREA, what="avoidance replan, 10 obstacles: 95th percentile", value=float(np.percentile(times, 95)),
             unit="ms", goal="", note=f"{bypass} of {len(times)} needed bypass points; {fails} NoSafePath"),
        dict(area=AREA, what="avoidance: median length / obstacle-free Dubins route", value=float(np.median(ratios)),
             unit="ratio", goal="", note=f"max {np.max(ratios):.3f}"),
        dict(area=AREA, what="avoidance: least true clearance over all scenes", value=worst, unit="m",
             goal=f">= {m:g}", note="against the true shapes, path sampled every 0.5 m"),
    ]


def orbit_rows(quick):
    from sitl_stub.shapes import make_bean

    sh = make_bean((0.0, 320.0), 75.0)
    ring = _resample(sh.boundary)
    reps = 1 if quick else 3
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        o = orbit((0.0, 0.0, math.pi / 2), ring, 40.0, 30.0, 120.0, margin=20.0)
        best = min(best, time.perf_counter() - t0)
    m = sample_route(o, 2.0)
    return [
        dict(area=AREA, what="orbit around a bean (r 75 m), plan time", value=best * 1e3, unit="ms", goal="",
             note=f"lap {o.lap_length:.0f} m, standoff {o.standoff_range[0]:.1f}-{o.standoff_range[1]:.1f} m"),
        dict(area=AREA, what="orbit mission items (sagitta 2 m)", value=m.n_items, unit="items", goal="",
             note=f"max deviation {m.max_deviation:.2f} m over {o.length:.0f} m"),
    ]


def run(quick: bool = False) -> list[dict]:
    """Benchmark rows (see module docstring)."""
    return dubins_rows(quick) + avoidance_rows(quick) + orbit_rows(quick)


if __name__ == "__main__":
    for row in run(quick="--quick" in sys.argv):
        print(f"{row['what']:<58} {row['value']:>10.3f} {row['unit']:<6} {row['goal']:<8} {row['note']}")
