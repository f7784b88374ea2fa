"""Benchmarks of the SITL stub: achieved speedup, mission upload times, laser cost, loss robustness.

Run: ``python bench/bench_stub.py [--quick]``; ``run(quick)`` returns the rows.
"""

from __future__ import annotations

import re
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "tests") not in sys.path:
    sys.path.insert(0, str(ROOT / "tests"))

from stub_helpers import mavproxy, mavsdk_gcs, mission_items, running, world  # noqa: E402

from sitl_stub import shapes  # noqa: E402
from sitl_stub.raycast_fast import FastCaster  # noqa: E402

AREA = "stub"
N_ITEMS = 300


def _row(what, value, unit, goal="", note=""):
    return {"area": AREA, "what": what, "value": value, "unit": unit, "goal": goal, "note": note}


def _drain_tcp(port, stop, parse=False):
    """A client that reads everything the stub sends (raw, or decoded by pymavlink)."""
    from pymavlink import mavutil
    if parse:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        while not stop.is_set():
            m.recv_match(blocking=True, timeout=0.2)
        m.close()
        return
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(0.2)
    while not stop.is_set():
        try:
            if not s.recv(1 << 20):
                break
        except socket.timeout:
            pass
    s.close()


def speedup(seconds: float, parse: bool, requested: float = 0.0, start=None) -> float:
    """Sim seconds per wall second with one TCP client reading everything (``start``: ENU m)."""
    w = world("default")
    if start is not None:
        import dataclasses
        w = dataclasses.replace(w, vehicle=dataclasses.replace(w.vehicle, start=tuple(start)))
    with running(w, speedup=requested) as sim:
        stop = threading.Event()
        th = threading.Thread(target=_drain_tcp, args=(sim.ports[0], stop, parse), daemon=True)
        th.start()
        time.sleep(0.5)
        t0, w0 = sim.t, time.monotonic()
        time.sleep(seconds)
        t1, w1 = sim.t, time.monotonic()
        stop.set()
        th.join(2)
    return (t1 - t0) / (w1 - w0)


def mavsdk_upload(reps: int, loss: float = 0.0):
    """(times of successful 300-item MissionRaw uploads, attempts) on one link."""
    from mavsdk.plugins.mission_raw import MissionRaw, MissionRawError
    times, attempts = [], 0
    with running(world("calm", packet_loss=loss), speedup=5) as sim:
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}", timeout=20) as (_, system):
            mr = MissionRaw(system)
            items = mission_items(sim, N_ITEMS)
            for _ in range(reps):
                attempts += 1
                t0 = time.perf_counter()
                try:
                    mr.upload_mission(items)
                except MissionRawError:
                    continue
                times.append(time.perf_counter() - t0)
    return times, attempts


def mavproxy_upload(reps: int):
    """MAVProxy's own 'Loaded N waypoints in X s' for a 300-item ``wp load``."""
    out = []
    with tempfile.TemporaryDirectory() as d, running(world("calm"), speedup=5) as sim:
        lat0, lon0, _ = sim.world.origin
        rows = ["QGC WPL 110"] + ["\t".join(str(v) for v in (
            i, int(i == 0), 0 if i == 0 else 3, 16, 0, 0, 0, 0, f"{lat0 + i * 1e-5:.7f}",
            f"{lon0 - i * 1e-5:.7f}", "100.0", 1)) for i in range(N_ITEMS)]
        Path(d, "up.txt").write_text("\n".join(rows) + "\n")
        for _ in range(reps):
            lines, took = mavproxy(sim.ports[0], ["wp load up.txt"], until="Sent all", cwd=d)
            for ln in lines:
                mm = re.search(r"Loaded \d+ waypoints in ([0-9.]+)s", ln)
                if mm:
                    out.append(float(mm.group(1)))
    return out


def laser_cost(n: int):
    """(fast, exact) seconds per 72-ray scan near the default world's bean."""
    w = world("default")
    fc = FastCaster(w.shapes)
    o = np.array([100.0, 760.0])
    ang = np.radians(5.0) * np.arange(72)
    t0 = time.perf_counter()
    for _ in range(n):
        fc.cast(o, ang, 120.0)
    fast = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(max(5, n // 20)):
        shapes.raycast(w.shapes, o, ang, 120.0)
    exact = (time.perf_counter() - t0) / max(5, n // 20)
    return fast, exact


def run(quick: bool = False) -> list[dict]:
    rows = []
    secs = 3.0 if quick else 10.0
    rows.append(_row("max sustained speedup, 1 vehicle, 1 TCP client reading raw bytes",
                     round(speedup(secs, parse=False), 1), "x", ">= 50",
                     f"free-running, default world, {secs:.0f} s wall"))
    rows.append(_row("max sustained speedup, 1 TCP client decoding every message with pymavlink",
                     round(speedup(secs, parse=True), 1), "x", "",
                     "the client's decoding shares the 2 cores"))
    rows.append(_row("max sustained speedup loitering beside the bean (laser busiest)",
                     round(speedup(secs, parse=False, start=(100.0, 740.0)), 1), "x", ">= 50",
                     "1 TCP client reading raw bytes; every ray within range of the 4096-point ring"))
    rows.append(_row("achieved speedup at --speedup 50", round(speedup(secs, parse=False, requested=50.0), 1),
                     "x", "50", "paced sim clock"))
    fast, exact = laser_cost(200 if quick else 1000)
    rows.append(_row("laser scan (72 rays, 4 shapes), fast caster", round(fast * 1e6, 1), "us", "",
                     f"exact shapes.raycast: {exact * 1e6:.0f} us ({exact / fast:.0f}x slower)"))
    t, _ = mavsdk_upload(3 if quick else 10)
    rows.append(_row("300-item upload, MAVSDK MissionRaw, loopback TCP", round(statistics.median(t) * 1e3, 1),
                     "ms", "", f"median of {len(t)}"))
    mp = mavproxy_upload(1 if quick else 3)
    if mp:
        rows.append(_row("300-item upload, MAVProxy wp load, loopback TCP", round(statistics.median(mp) * 1e3, 1),
                         "ms", "", f"MAVProxy's own timing, median of {len(mp)}"))
    t, n = mavsdk_upload(4 if quick else 12, loss=20.0)
    rows.append(_row("300-item MAVSDK upload attempts succeeding at 20% loss each way",
                     round(100.0 * len(t) / n, 0), "%", "",
                     f"{len(t)}/{n}; median {statistics.median(t):.1f} s when it succeeds" if t else f"0/{n}"))
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['what']:<80} {r['value']:>10} {r['unit']:<4} goal {r['goal'] or '-':<6} {r['note']}")
