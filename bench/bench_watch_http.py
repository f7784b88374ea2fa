"""CPU of ``splinegon watch --http`` at 1x, and sample-to-screen latency in Chromium (issue 14).

    .venv/bin/python bench/bench_watch_http.py [--vehicles 1 5] [--window 30] [--no-browser]

The vehicles are synthetic, published at the service's own rates through the
service's own :class:`service.bus.Bus` (one zenoh session, queryable and
liveliness token per vehicle, as ``splinegon serve`` has): the state at
10 Hz (``STATE_PERIOD_S`` = 0.1 sim s, at 1x 0.1 wall s), the map at 10 Hz
(``MAP_INTERVAL_S`` = 0.1 wall s, the most it is published while the laser
sees an obstacle on every scan), three obstacles of 18 vertices each densified
to 1 m as the service does (`mapping.Splinegon.polyline`), an event every 5 s
and a mission every 20 s. Synthetic rather than 5 serve + sitl pairs: on a
2-core machine ten service processes would take the cores from the process
being measured, and the rates here are the worst the service sends.

Everything goes through a zenoh router in its own process on loopback. The
CPU is the watcher process's own (utime + stime from /proc over the window,
in % of one core), its RSS at the window's start and end; the latency is read from the page (its draw stamps less
the server's arrival stamps, same clock). Prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from mapping import Splinegon
from service.bus import Bus, make_config

from loopback import free_port, wait_listening  # bench/ is on the path

ROOT = Path(__file__).resolve().parents[1]

#: the service's publication periods at 1x, wall s (service/app.py STATE_PERIOD_S, MAP_INTERVAL_S)
STATE_PERIOD_S = 0.1
MAP_PERIOD_S = 0.1
EVENT_PERIOD_S = 5.0
MISSION_PERIOD_S = 20.0
ORIGIN = (51.6044, -1.6375, 100.0)
WARMUP_S = 5.0
ROUTER = ("import signal, sys\n"
          "from service.bus import make_config, open_session\n"
          "s = open_session(make_config(listen=[sys.argv[1]], mode='router'))\n"
          "signal.sigwait({signal.SIGINT, signal.SIGTERM})\n")


def _obstacles(k: int) -> list[dict]:
    out = []
    for i in range(3):
        a = np.linspace(0, 2 * np.pi, 18, endpoint=False)
        r = 50 + 8 * np.sin(3 * a + i)
        c = (300.0 * i + 100.0 * k, 200.0 + 150.0 * k)
        v = np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)])
        sg = Splinegon.from_vertices(v)
        out.append({"id": i + 1, "closed": i < 2, "vertices": sg.vertices.tolist(),
                    "tangents": sg.tangents.tolist(), "polyline": sg.polyline(max_spacing=1.0).tolist(),
                    "bound_m": 1.5 + 0.1 * i, "n_measurements": 5000})
    return out


def _publish(ep: str, n: int, stop: threading.Event, counts: list) -> None:
    buses = [Bus(f"bench{k}", make_config(connect=[ep])) for k in range(n)]
    obstacles = [_obstacles(k) for k in range(n)]
    t0 = time.monotonic()
    next_state = next_map = t0
    next_event = t0 + 1.0
    next_mission = t0 + 0.5
    try:
        while not stop.is_set():
            now = time.monotonic()
            t = now - t0
            if now >= next_state:
                for k, b in enumerate(buses):
                    th = 0.05 * t + k
                    x, y = 100.0 * k + 250 * math.cos(th), 150.0 * k + 250 * math.sin(th)
                    b.publish_state({"t": t, "lat": ORIGIN[0], "lon": ORIGIN[1], "x": x, "y": y,
                                     "heading": th + math.pi / 2, "vx": 0.0, "vy": 0.0, "sigma_x": 0.3,
                                     "sigma_y": 0.3, "bound_m": 0.9, "mode": "orbit", "next_wp": 1,
                                     "route_complete": False, "link": True})
                counts[0] += n
                next_state += STATE_PERIOD_S
            if now >= next_map:
                for k, b in enumerate(buses):
                    b.publish_map({"schema": "splinegon.map/1", "vehicle": b.vehicle, "t": t,
                                   "origin": dict(zip(("lat", "lon", "alt"), ORIGIN)), "obstacles": obstacles[k]})
                counts[1] += n
                next_map += MAP_PERIOD_S
            if now >= next_event:
                for b in buses:
                    b.publish_event({"t": t, "kind": "orbit", "obstacle_id": 1, "obstacle_ids": [1]})
                next_event += EVENT_PERIOD_S
            if now >= next_mission:
                for k, b in enumerate(buses):
                    pts = [[100.0 * k + 250 * math.cos(a), 150.0 * k + 250 * math.sin(a)]
                           for a in np.linspace(0, 2 * np.pi, 40)]
                    b.publish_mission({"t": t, "vehicle": b.vehicle, "mode": "orbit", "orbit_id": 1, "items": [],
                                       "plan": {"kind": "orbit", "reason": "bench", "points": pts, "length": 1570.0}})
                next_mission += MISSION_PERIOD_S
            time.sleep(max(0.0, min(next_state, next_map) - time.monotonic()))
    finally:
        for b in buses:
            b.close()


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,900"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)


def _stats(port: int) -> dict:
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/stats", timeout=5) as r:
        return json.loads(r.read())


def run_case(n: int, window: float, browser: bool) -> dict:
    zep, hp = f"tcp/127.0.0.1:{free_port()}", free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    router = subprocess.Popen([sys.executable, "-c", ROUTER, zep], env=env)
    watch = driver = None
    stop = threading.Event()
    counts = [0, 0]
    pub = None
    try:
        wait_listening(int(zep.rsplit(":", 1)[1]), proc=router)
        pub = threading.Thread(target=_publish, args=(zep, n, stop, counts), daemon=True)
        pub.start()
        watch = subprocess.Popen([sys.executable, "-m", "service", "watch", "--http", f"127.0.0.1:{hp}",
                                  "--zenoh-connect", zep], env=env, stdout=subprocess.DEVNULL)
        wait_listening(hp, proc=watch)
        if browser:
            driver = _browser()
            driver.get(f"http://127.0.0.1:{hp}/")
        time.sleep(WARMUP_S)
        t_wall0 = time.time()
        c0, w0, s0, m0 = _cpu_s(watch.pid), time.monotonic(), _stats(hp), _rss_mb(watch.pid)
        time.sleep(window)
        c1, w1, s1 = _cpu_s(watch.pid), time.monotonic(), _stats(hp)
        row = {"vehicles": n, "page": browser, "window_s": round(w1 - w0, 1),
               "samples_per_s": round((s1["received"] - s0["received"]) / (w1 - w0), 1),
               "cpu_pct": round(100 * (c1 - c0) / (w1 - w0), 1),
               "rss_mb": f"{m0:.0f}->{_rss_mb(watch.pid):.0f}",
               "inbox_dropped": s1["inbox_dropped"] - s0["inbox_dropped"]}
        if driver is not None:
            lat = driver.execute_script(
                "return window.splinegonStats.draws.filter(d => d.rx * 1000 >= arguments[0])"
                ".map(d => d.drawn - d.rx * 1000)", t_wall0 * 1000)
            q = statistics.quantiles(lat, n=100) if len(lat) > 2 else [float("nan")] * 99
            row.update(drawn=len(lat), p50_ms=round(q[49], 1), p99_ms=round(q[98], 1), max_ms=round(max(lat), 1))
        return row
    finally:
        stop.set()
        if driver is not None:
            driver.quit()
        for p in (watch, router):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        if pub is not None:
            pub.join(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--window", type=float, default=30.0, help="measuring window per case, s")
    ap.add_argument("--no-browser", action="store_true", help="no page connected (server side only)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for browser in ([False] if args.no_browser else [False, True]):
        for n in args.vehicles:
            rows.append(run_case(n, args.window, browser))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    cols = ["vehicles", "page", "window_s", "samples_per_s", "cpu_pct", "rss_mb", "inbox_dropped",
            "drawn", "p50_ms", "p99_ms", "max_ms"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r.get(c, "-")) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
