"""Navigation and replay benchmarks (issue 4): throughput against pymavlink's
bare decode of the same file in the same run, where the time goes, the EKF's
per-IMU-step cost, and the accuracy figures (measured, never asserted here).

Run: ``python bench/bench_replay.py`` (``--quick`` for one seed per figure).
Logs come from tests/loggen.py: a fixed-wing at 18 m/s in 4 m/s wind, IMU
100 Hz, ATTITUDE 25 Hz, GPS 5 Hz (1.5 m), OBSTACLE_DISTANCE 10 Hz (72 x 5 deg).

The reference "bare decode" is pymavlink's usual loop,
``mavutil.mavlink_connection(tlog).recv_msg()`` until None, CPU time. Replay
reads with ``read_log``'s fast reader: the tlog framing done in Python, array-
free MAVLink 2 packets unpacked with the message class's own struct (CRC
checked as pymavlink does), the rest through pymavlink's ``MAVLink.decode``;
the same messages, fields and headers (tests/test_replay_reader.py), ~4x less
CPU than mavutil's byte-stream parser (its own bare rate is a row here).

Measured 2026-12-14 (mapping_flight seed 7, 28,513 messages, 194 s, 3
obstacles; best of 4, CPU time), before -> after the speed work:
navigation + mapping 0.21-0.29x -> 0.64x bare decode (34,100 msg/s against
53,600; single runs of the pair range 0.55-0.69x on this shared machine);
navigation only 0.45-0.56x -> 1.22x; the fast reader alone 4.5x; time split
parsing 34 -> 20 %, telemetry conversion 7 -> 13 %, EKF + pipeline 17 -> 37 %,
mapping 42 -> 30 % (ObstacleMap.add_scan in replay 0.72 -> 0.15 ms per scan:
refits deferred to the map's next read, association on cached bin rings with
an exact bounding-box reject and a probe, one bincount per update, leaner
clustering; standalone on the same scans 0.48 -> 0.12 ms). The EKF
(service/navigation/ekf.py, ~4 us per IMU step) is now the largest share.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import loggen  # noqa: E402
from service.navigation.ekf import COV_STEPS, GpsEkf, region_radius  # noqa: E402
from service.navigation.samples import AttitudeSample, ImuSample  # noqa: E402
from service.pipeline import Pipeline  # noqa: E402
from service.replay import read_log  # noqa: E402
from service.telemetry import TelemetryDecoder  # noqa: E402

AREA = "replay"
#: repeats of each timing; the best is reported. Throughput is measured in CPU
#: time of this process (time.process_time): the machine is shared, and other
#: processes' load moved wall-clock ratios by +-30 % between runs.
REPEAT = 4


def _row(what, value, unit, goal="", note=""):
    return {"area": AREA, "what": what, "value": value, "unit": unit, "goal": goal, "note": note}


def _bare_decode(path) -> tuple[int, float]:
    from pymavlink import mavutil

    t0 = time.process_time()
    m = mavutil.mavlink_connection(str(path))
    n = 0
    while m.recv_msg() is not None:
        n += 1
    m.close()
    return n, time.process_time() - t0


def _fast_decode(path) -> tuple[int, float]:
    t0 = time.process_time()
    rep = read_log(path, lambda msg: None)
    return rep.messages, time.process_time() - t0


def _replay(path, origin, mapping=True):
    """Replay with per-stage timers: (messages, wall s, convert s, pipeline s, map s, pipe)."""
    dec = TelemetryDecoder()
    pipe = Pipeline(origin=origin, mapping=mapping)
    pc = time.perf_counter
    acc = {"conv": 0.0, "feed": 0.0, "map": 0.0, "n_map": 0}
    if pipe.map is not None:
        add = pipe.map.add_scan

        def timed_add(*a):
            t = pc()
            r = add(*a)
            acc["map"] += pc() - t
            acc["n_map"] += 1
            return r

        pipe.map.add_scan = timed_add
    convert, feed = dec.convert, pipe.feed

    def sink(msg):
        t0 = pc()
        s = convert(msg)
        t1 = pc()
        if s is not None:
            feed(s)
        acc["conv"] += t1 - t0
        acc["feed"] += pc() - t1

    t0 = pc()
    rep = read_log(path, sink)
    wall = pc() - t0
    pipe.bench_map_calls = acc["n_map"]
    return rep.messages, wall, acc["conv"], acc["feed"] - acc["map"], acc["map"], pipe


def _untimed_replay(path, origin, mapping=True) -> float:
    dec = TelemetryDecoder()
    pipe = Pipeline(origin=origin, mapping=mapping)
    convert, feed = dec.convert, pipe.feed

    def sink(msg):
        s = convert(msg)
        if s is not None:
            feed(s)

    t0 = time.process_time()
    read_log(path, sink)
    return time.process_time() - t0


def _imu_step_cost() -> dict:
    """Microseconds per IMU step of the EKF (levelled, in a turn), and of filterpy's predict."""
    ekf = GpsEkf()
    ekf.attitude(AttitudeSample(0.0, 0.3, 0.04, 1.0))
    ekf.gps(0.0, (0.0, 0.0), (18.0, 0.0), 1.5, 0.15)
    f = np.array([0.1, 0.0, -10.2])
    w = np.array([0.0, 0.1, 0.3])
    n = 20000
    samples = [ImuSample(0.01 * (k + 1), f, w) for k in range(n)]
    atts = [AttitudeSample(0.01 * (k + 1), 0.3, 0.04, 1.0) for k in range(n)]
    t0 = time.perf_counter()
    for k, s in enumerate(samples):
        if k % 4 == 0:
            ekf._att = atts[k]    # keep it levelled without timing the yaw update
        ekf.imu(s)
    step = (time.perf_counter() - t0) / n * 1e6
    m = 5000
    t0 = time.perf_counter()
    for _ in range(m):
        ekf.f.predict()
    predict = (time.perf_counter() - t0) / m * 1e6
    return {"step": step, "predict": predict}


def _nav_figures(tmp, seeds) -> list[dict]:
    rows = []
    err_all, bound_all, nees_all, ratios = [], [], [], []
    for seed in seeds:
        g = loggen.generate(loggen.turns_flight(seed=seed), Path(tmp) / f"turns{seed}.tlog")
        _, _, _, _, _, pipe = _replay(g.path, g.spec.origin, mapping=False)
        tr = pipe.trajectory_arrays
        d = np.stack([tr["x"], tr["y"]], 1) - g.truth_at(tr["t"])
        sel = tr["t"] - tr["t"][0] > 10.0
        cov = np.zeros((len(d), 2, 2))
        cov[:, 0, 0], cov[:, 1, 1] = tr["sigma_x"] ** 2, tr["sigma_y"] ** 2
        cov[:, 0, 1] = cov[:, 1, 0] = tr["cov_xy"]
        err = np.hypot(*d.T)[sel]
        bound = np.array([region_radius(c) for c in cov])[sel]
        nees = np.einsum("ki,kij,kj->k", d, np.linalg.inv(cov), d)[sel]
        ok = g.gps_flag == 0
        ge = g.gps_xy[ok] - g.truth_at(g.gps_t[ok])
        ratios.append(math.sqrt(np.mean(err ** 2)) / math.sqrt(np.mean(np.sum(ge ** 2, 1))))
        err_all.append(err)
        bound_all.append(bound)
        nees_all.append(nees)
    err, bound, nees = map(np.concatenate, (err_all, bound_all, nees_all))
    n = f"turns_flight, seeds {list(seeds)}"
    rows.append(_row("position RMS / raw GPS RMS (worst seed)", round(max(ratios), 3), "", "<= 0.7", n))
    rows.append(_row("truth inside 99 % region", round(float(np.mean(err <= bound)), 4), "", ">= 0.97", n))
    rows.append(_row("median region radius / median error", round(float(np.median(bound) / np.median(err)), 2),
                     "", "<= 3", n))
    rows.append(_row("mean position NEES", round(float(np.mean(nees)), 2), "", "1 .. 4", n + " (dim 2)"))
    return rows


def _fault_figures(tmp) -> list[dict]:
    rows = []
    g = loggen.generate(loggen.turns_flight(seed=2, glitches=[(60.0, 2.0, (50.0, 0.0))]), Path(tmp) / "gl.tlog")
    _, _, _, _, _, pipe = _replay(g.path, g.spec.origin, mapping=False)
    tr = pipe.trajectory_arrays
    err = np.hypot(tr["x"] - np.interp(tr["t"], g.t, g.x), tr["y"] - np.interp(tr["t"], g.t, g.y))
    sel = tr["t"] - g.spec.boot_offset > 10.0
    rows.append(_row("max error, 50 m GPS glitch for 2 s", round(float(err[sel].max()), 2), "m", "<= 5", ""))
    s0, dur = 45.0, 30.0
    spec = loggen.turns_flight(seed=4, outages=[(s0, dur)], accel_bias=(0.15, -0.12, 0.08),
                               gyro_bias=(0.004, 0.003, -0.006))
    g = loggen.generate(spec, Path(tmp) / "out.tlog")
    _, _, _, _, _, pipe = _replay(g.path, g.spec.origin, mapping=False)
    tr = pipe.trajectory_arrays
    t = tr["t"] - g.spec.boot_offset
    err = np.hypot(tr["x"] - np.interp(tr["t"], g.t, g.x), tr["y"] - np.interp(tr["t"], g.t, g.y))
    k = np.nonzero(t < s0 + dur)[0][-1]
    cov = np.array([[tr["sigma_x"][k] ** 2, tr["cov_xy"][k]], [tr["cov_xy"][k], tr["sigma_y"][k] ** 2]])
    rows.append(_row("error at the end of a 30 s outage (biased IMU)", round(float(err[k]), 2), "m", "<= 15",
                     f"99 % region radius then {region_radius(cov):.2f} m"))
    after = t >= s0 + dur
    back = t[after][np.argmax(err[after] <= 1.5)] - (s0 + dur)
    rows.append(_row("time to error <= 1.5 m after GPS returns", round(float(back), 1), "s", "<= 10", ""))
    return rows


def _map_figures(tmp, seeds) -> list[dict]:
    import shapely
    from shapely.geometry import LinearRing

    from mapping import fit_splinegon

    rows = []
    shapes = loggen.three_shapes()
    for seed in seeds:
        g = loggen.generate(loggen.mapping_flight(seed=seed), Path(tmp) / f"map{seed}.tlog")
        dec = TelemetryDecoder()
        pipe = Pipeline(origin=g.spec.origin)
        seen = []
        add = pipe.map.add_scan
        pipe.map.add_scan = lambda t, s, p, sg: (seen.append(np.asarray(p)), add(t, s, p, sg))[1]

        def sink(msg):
            s = dec.convert(msg)
            if s is not None:
                pipe.feed(s)

        read_log(g.path, sink)
        pts = np.vstack(seen)
        for o in pipe.map.obstacles:
            name, sh = min(shapes.items(), key=lambda kv: np.hypot(*(kv[1].center - np.asarray(o.center))))
            e = shapely.distance(LinearRing(o.splinegon.polyline(0.5)), shapely.points(sh.boundary))
            ev = shapely.distance(LinearRing(o.splinegon.vertices), shapely.points(sh.boundary))
            dense = fit_splinegon(pts[sh.distance(pts) < 10.0], 200)
            ed = shapely.distance(LinearRing(dense.polyline(0.5)), shapely.points(sh.boundary))
            rows.append(_row(f"map seed {seed} {name}: mean boundary error", round(float(e.mean()), 3), "m", "",
                             f"bound {o.bound_m:.3f} m = {o.bound_m / e.mean():.1f}x mean (goal <= 4x); "
                             f"coverage {np.mean(e <= o.bound_m):.4f} (goal >= 0.99); "
                             f"vs polygon mean {e.mean() / ev.mean():.2f} (<= 0.5), "
                             f"Hausdorff {e.max() / ev.max():.2f} (<= 0.6); "
                             f"vs dense 200-vertex fit {e.mean() / ed.mean():.2f} (<= 1.3); closed {o.closed}"))
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        g = loggen.generate(loggen.mapping_flight(seed=7), Path(tmp) / "map.tlog")
        bare, nav, full, fast = [], [], [], []
        for _ in range(1 if quick else REPEAT):
            n, tb = _bare_decode(g.path)
            bare.append(n / tb)
            nf, tf = _fast_decode(g.path)
            fast.append(nf / tf)
            nav.append(n / _untimed_replay(g.path, None, mapping=False))
            full.append(n / _untimed_replay(g.path, None, mapping=True))
        b, v, f = (float(np.max(x)) for x in (bare, nav, full))
        rv, rf = v / b, f / b
        note = (f"{n} messages, {g.t[-1] - g.t[0]:.0f} s of flight, 3 obstacles; best of {len(full)}, "
                f"CPU time")
        rows.append(_row("pymavlink bare decode", round(b), "msg/s", "", note))
        rows.append(_row("read_log fast reader, no sink", round(float(np.max(fast))), "msg/s", "",
                         f"{float(np.max(fast)) / b:.2f}x bare decode (the reader replay uses)"))
        rows.append(_row("replay, navigation only", round(v), "msg/s", "", f"{rv:.2f}x bare decode"))
        rows.append(_row("replay, navigation + mapping", round(f), "msg/s", ">= 0.6x bare decode",
                         f"{rf:.2f}x bare decode"))
        rows.append(_row("replay speed vs bare decode", round(rf, 3), "x", ">= 0.6",
                         f"navigation only: {rv:.3f}x"))
        m, wall, conv, feed, mp, p_full = _replay(g.path, None, mapping=True)
        parse = wall - conv - feed - mp
        rows.append(_row("time split: parsing (read_log: framing + decode)", round(100 * parse / wall, 1), "%", "",
                         "timers add ~0.3 us per message to the other shares"))
        rows.append(_row("time split: telemetry conversion", round(100 * conv / wall, 1), "%", "", ""))
        rows.append(_row("time split: EKF + pipeline", round(100 * feed / wall, 1), "%", "", ""))
        rows.append(_row("time split: mapping (ObstacleMap.add_scan)", round(100 * mp / wall, 1), "%", "",
                         f"{1e3 * mp / max(1, p_full.bench_map_calls):.2f} ms per add_scan call "
                         f"({p_full.bench_map_calls} scans with returns)"))
        import service.navigation.ekf as ekf_mod

        saved = ekf_mod.COV_STEPS
        ekf_mod.COV_STEPS = 1
        try:
            c1 = _imu_step_cost()
        finally:
            ekf_mod.COV_STEPS = saved
        rows.append(_row("EKF cost per IMU step, covariance every sample", round(c1["step"], 2), "us", "",
                         "the alternative not taken"))
        c = _imu_step_cost()
        rows.append(_row("EKF cost per IMU step", round(c["step"], 2), "us", "tens of us",
                         f"mean integrated per sample, covariance every {COV_STEPS} samples"))
        rows.append(_row("filterpy ExtendedKalmanFilter.predict", round(c["predict"], 2), "us", "",
                         "why the covariance step is decimated: at 100 Hz it alone would be "
                         "this much per sample"))
        rows += _nav_figures(tmp, (11,) if quick else (11, 12, 13, 14, 15, 16))
        rows += _fault_figures(tmp)
        rows += _map_figures(tmp, (7,) if quick else (5, 6, 7, 8))
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['what']:<48} {r['value']!s:>10} {r['unit']:<6} goal {r['goal'] or '-':<22} {r['note']}")
