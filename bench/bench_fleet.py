"""Fleet benchmark (issue 12): N vehicles at 1x real time on this machine.

Each vehicle is a real ``splinegon sitl`` (its own stub process, its own
world file, ``--lenient``) and a real ``splinegon serve --start`` against it
(distinct ``--vehicle`` names and ports); one ``splinegon router``, one
``splinegon fleet``, and a fleet subscriber in this process (a zenoh client
session of the router). Measured over a window after the start-up:

- CPU share per vehicle: utime + stime of its sitl and serve processes (and
  their children: the planner worker), from /proc, over the window, in % of
  one core; the fuser's and the router's apart; the machine's busy share
  from /proc/stat (other users of the machine included);
- the real-time factor: each vehicle's state ``t`` (sim s, on
  ``splinegon/<v>/state``) gained per wall s over the window (1.0: the sim
  keeps up);
- scan-to-fleet-subscriber map latency: every map a vehicle publishes
  carries ``stamp.scan_rx_unix`` (service/app.py: the wall time the service
  received the scan that changed it); the latency of that stamp is the
  arrival here of the first fleet map whose ``stamp.vehicles[v]`` is at
  least it (a map coalesced by the fuser counts until the fusion that
  contains it arrives); p50 / p99 / max over all vehicles' stamps in the
  window, and how many never reached a fleet map;
- dropped telemetry: the services' link counters (``dropped``,
  ``bad_frames`` on their state key), gained over the window;
- duplicates in the last fleet map: fleet obstacles whose nearest true
  obstacle (the grid below, through pymap3d into the fleet map's origin) is
  another fleet obstacle's too; and how many were seen by two vehicles or
  more, and closed.

The world: one grid of circular obstacles between parallel lanes 150 m
apart, each obstacle 45 m from the two lanes beside it, so every obstacle is
seen by two vehicles and maps change throughout the window; each vehicle's
world file holds only the obstacles near its lane (the fixed world schema).

Run: ``python bench/bench_fleet.py [--n 1 5 10 20] [--window 60]``;
``run(quick)`` returns the rows for bench/run.py (quick: N = 1 and 2,
30 s). Every process it starts is stopped by its own pid (SIGINT, then
SIGKILL of its process group) before it returns, and a watchdog bounds each
run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from loopback import child_env, free_port, wait_listening  # noqa: E402  (bench/ is on the path)

ROOT = Path(__file__).resolve().parents[1]

#: lanes and obstacles (ENU m about the world origin)
LANE_M = 150.0
RADIUS_M = 30.0
ROWS_Y = (250.0, 650.0, 1050.0, 1450.0)
START_Y = -100.0
ORIGIN = {"lat": 51.6044, "lon": -1.6375, "alt": 100.0}
#: s between starting one vehicle and the next (imports of 2 processes each)
STAGGER_S = 1.0
#: s after the last start before the window opens
SETTLE_S = 20.0


def world_toml(i: int) -> str:
    """Vehicle ``i``'s world: its lane at x = 150 i heading north, the obstacles
    between it and its neighbours' lanes."""
    x = LANE_M * i
    obs = []
    for cx in (x - LANE_M / 2, x + LANE_M / 2):
        for cy in ROWS_Y:
            obs.append(f'[[obstacle]]\nshape = "circle"\ncenter = [{cx:.1f}, {cy:.1f}]\nradius = {RADIUS_M}\n')
    return (f'name = "fleet_lane_{i}"\nseed = {100 + i}\n\n[origin]\nlat = {ORIGIN["lat"]}\nlon = {ORIGIN["lon"]}\n'
            f'alt = {ORIGIN["alt"]}\n\n[vehicle]\nstart = [{x:.1f}, {START_Y}]\nheading_deg = 0.0\nairspeed = 18.0\n'
            f'altitude = {100.0 + 10 * i:.1f}\nmax_bank_deg = 35.0\n\n[mission]\n'
            f'waypoints = [[{x:.1f}, 100.0], [{x:.1f}, 1700.0]]\n\n' + "\n".join(obs))


def _stat(pid: int):
    try:
        st = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(st[1]), (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None, 0.0


def _tree_cpu(roots) -> dict:
    """{root pid: CPU s of it and its descendants} (one /proc pass)."""
    parent, cpu = {}, {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            pp, c = _stat(int(d.name))
            if pp is not None:
                parent[int(d.name)], cpu[int(d.name)] = pp, c
    out = {r: 0.0 for r in roots}
    for p, c in cpu.items():
        q, hops = p, 0
        while q not in out and q in parent and hops < 8:
            q, hops = parent[q], hops + 1
        if q in out:
            out[q] += c
    return out


def _machine_busy():
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [int(x) for x in f]
    idle = v[3] + v[4]
    return sum(v), idle


class Subscriber:
    """The fleet subscriber: fleet maps' arrival, vehicle maps' stamps, states."""

    def __init__(self, ep: str):
        import zenoh

        from service.bus import make_config, open_session

        self.session = open_session(make_config(connect=[ep]))
        self.lock = threading.Lock()
        self.fleet = []        # (rx unix, {v: stamp}, n obstacles, n vehicles)
        self.stamps = {}       # v -> [stamp unix] as published by the vehicle
        self.vmap_lat = []     # (rx unix, s from the scan to the vehicle's own map arriving here)
        self.last_fleet = None  # the newest fleet map document
        self.state = {}        # v -> [(wall, t, dropped, bad_frames)]
        self.subs = [self.session.declare_subscriber("splinegon/*/map", self._map),
                     self.session.declare_subscriber("splinegon/*/state", self._state)]
        self._zenoh = zenoh

    def _map(self, s):
        rx = time.time()
        v = str(s.key_expr).split("/")[1]
        try:
            doc = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        st = doc.get("stamp") or {}
        with self.lock:
            if v == "fleet":
                self.last_fleet = doc
                self.fleet.append((rx, dict(st.get("vehicles") or {}), len(doc.get("obstacles", [])),
                                   len(doc.get("vehicles", []))))
            elif "scan_rx_unix" in st:
                self.stamps.setdefault(v, []).append(float(st["scan_rx_unix"]))
                self.vmap_lat.append((rx, rx - float(st["scan_rx_unix"])))

    def _state(self, s):
        v = str(s.key_expr).split("/")[1]
        try:
            d = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.state.setdefault(v, []).append((time.monotonic(), d.get("t"), d.get("dropped"),
                                                 d.get("bad_frames")))

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    end = time.monotonic() + 20.0
    for p in procs:
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        # its whole group, always: a serve's planner worker outlives a serve that was killed
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            pass


def run_fleet(n: int, window_s: float = 60.0, log=print, stub_nice: int = 0) -> dict:
    """One run with ``n`` vehicles; the figures of the module docstring.
    ``stub_nice``: each ``splinegon sitl`` runs this much nicer than the rest
    (the demo's fleet default, service.demo.STUB_NICE, is 5; 0 here unless asked)."""
    procs, pairs = [], []
    zp = free_port()
    ep = f"tcp/127.0.0.1:{zp}"
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env(), cwd=ROOT, start_new_session=True)
    py = [sys.executable, "-m", "service"]
    deadline = time.monotonic() + n * STAGGER_S * 3 + SETTLE_S + window_s + 180.0
    watchdog = threading.Timer(max(1.0, deadline - time.monotonic()), lambda: _stop(procs))
    watchdog.daemon = True
    watchdog.start()
    sub = None
    with tempfile.TemporaryDirectory(prefix="bench_fleet.") as tmp:
        tmp = Path(tmp)
        try:
            router = subprocess.Popen(py + ["router", "--zenoh-listen", ep], **quiet)
            procs.append(router)
            wait_listening(zp, timeout=60.0)
            fleet = subprocess.Popen(py + ["fleet", "--zenoh-connect", ep], **quiet)
            procs.append(fleet)
            sub = Subscriber(ep)
            for i in range(n):
                w = tmp / f"w{i}.toml"
                w.write_text(world_toml(i))
                mp = free_port()
                niced = {"preexec_fn": (lambda k=stub_nice: os.nice(k))} if stub_nice else {}
                sitl = subprocess.Popen(py + ["sitl", "--world", str(w), "--mavlink", f"tcpin:127.0.0.1:{mp}",
                                              "--speedup", "1", "--lenient"], **quiet, **niced)
                procs.append(sitl)
                # a niced sitl starts slowly beside tens of busy services
                wait_listening(mp, timeout=60.0 if not stub_nice else 240.0)
                (tmp / f"s{i}").mkdir()
                serve = subprocess.Popen(py + ["serve", "--mavlink", f"tcp:127.0.0.1:{mp}", "--zenoh-connect", ep,
                                               "--vehicle", f"uav{i + 1}", "--state-dir", str(tmp / f"s{i}"),
                                               "--start"], **quiet)
                procs.append(serve)
                pairs.append((f"uav{i + 1}", sitl.pid, serve.pid, tmp / f"s{i}"))
                time.sleep(STAGGER_S)
            log(f"  n={n}: {2 * n + 2} processes started; settling {SETTLE_S:.0f} s")
            time.sleep(SETTLE_S)
            roots = [p for _, a, b, _ in pairs for p in (a, b)] + [fleet.pid, router.pid]
            c0, m0, w0, u0 = _tree_cpu(roots), _machine_busy(), time.monotonic(), time.time()
            time.sleep(window_s)
            c1, m1, w1, u1 = _tree_cpu(roots), _machine_busy(), time.monotonic(), time.time()
            time.sleep(2.0)   # the last stamps of the window reach the fleet map
            with sub.lock:
                fleet_maps = list(sub.fleet)
                stamps = {v: list(x) for v, x in sub.stamps.items()}
                vlat = [d for rx, d in sub.vmap_lat if u0 <= rx <= u1]
                last_fleet = sub.last_fleet
                states = {v: list(x) for v, x in sub.state.items()}
            alive = {name: all(_alive(p) for p in (a, b)) for name, a, b, _ in pairs}
            counts = {}
            for name, _, _, d in pairs:
                try:
                    counts[name] = json.loads((d / "state.json").read_text()).get("counts", {})
                except (OSError, ValueError):
                    counts[name] = {}
        finally:
            watchdog.cancel()
            if sub is not None:
                sub.close()
            _stop(list(reversed(procs)))
    wall = w1 - w0
    per = [(c1[a] - c0[a] + c1[b] - c0[b]) / wall for _, a, b, _ in pairs]
    tot, idle = m1[0] - m0[0], m1[1] - m0[1]
    # real-time factor and drops over the window, per vehicle
    rtf, dropped, bad = [], 0, 0
    for name, *_ in pairs:
        xs = [x for x in states.get(name, []) if w0 <= x[0] <= w1 and x[1] is not None]
        if len(xs) >= 2 and xs[-1][0] > xs[0][0]:
            rtf.append((xs[-1][1] - xs[0][1]) / (xs[-1][0] - xs[0][0]))
            dropped += int((xs[-1][2] or 0) - (xs[0][2] or 0))
            bad += int((xs[-1][3] or 0) - (xs[0][3] or 0))
    lat, missed = _latencies(stamps, fleet_maps, u0, u1)
    dup = duplicates(last_fleet, n)
    maps_in = sum(len([s for s in v if u0 <= s <= u1]) for v in stamps.values())
    fl = [f for f in fleet_maps if u0 <= f[0] <= u1]
    return {
        "n": n, "window_s": wall, "stub_nice": stub_nice,
        "cpu_per_vehicle_pct": 100 * float(np.mean(per)) if per else None,
        "cpu_per_vehicle_max_pct": 100 * float(np.max(per)) if per else None,
        "cpu_fleet_pct": 100 * (c1[fleet.pid] - c0[fleet.pid]) / wall,
        "cpu_router_pct": 100 * (c1[router.pid] - c0[router.pid]) / wall,
        "machine_busy_pct": 100 * (1 - idle / tot) if tot else None,
        "rtf_min": min(rtf) if rtf else None, "rtf_mean": float(np.mean(rtf)) if rtf else None,
        "dropped": dropped, "bad_frames": bad,
        "vehicle_maps": maps_in, "fleet_maps": len(fl),
        "fleet_obstacles": fl[-1][2] if fl else 0, "fleet_vehicles": fl[-1][3] if fl else 0,
        "lat_n": len(lat), "lat_missed": missed,
        "lat_p50_ms": 1e3 * float(np.percentile(lat, 50)) if lat else None,
        "lat_p99_ms": 1e3 * float(np.percentile(lat, 99)) if lat else None,
        "lat_max_ms": 1e3 * float(np.max(lat)) if lat else None,
        "vmap_p50_ms": 1e3 * float(np.percentile(vlat, 50)) if vlat else None,
        "vmap_p99_ms": 1e3 * float(np.percentile(vlat, 99)) if vlat else None,
        "duplicates": dup["duplicates"], "shared": dup["shared"], "closed": dup["closed"],
        "alive": sum(alive.values()),
        "counts": counts,
    }


def true_centres(n: int) -> np.ndarray:
    """(K, 2) ENU m about ORIGIN: the centres of every obstacle of the n lanes' worlds."""
    xs = sorted({LANE_M * i + s * LANE_M / 2 for i in range(n) for s in (-1, 1)})
    return np.array([(x, y) for x in xs for y in ROWS_Y])


def duplicates(doc, n: int) -> dict:
    """Fleet obstacles that are the same true obstacle as another (nearest true
    centre), obstacles seen by two vehicles or more, closed ones, in ``doc``."""
    if not doc or not doc.get("obstacles"):
        return {"duplicates": None, "shared": 0, "closed": 0}
    from service.geodesy import enu_between

    o = doc["origin"]
    tc = enu_between(true_centres(n), (ORIGIN["lat"], ORIGIN["lon"], ORIGIN["alt"]),
                     (o["lat"], o["lon"], o["alt"]))
    nearest = [int(np.argmin(np.hypot(*(tc - np.asarray(ob["polyline"]).mean(axis=0)).T)))
               for ob in doc["obstacles"]]
    return {"duplicates": len(nearest) - len(set(nearest)),
            "shared": sum(len(ob.get("vehicles", [])) >= 2 for ob in doc["obstacles"]),
            "closed": sum(bool(ob["closed"]) for ob in doc["obstacles"])}


def _latencies(stamps, fleet_maps, u0, u1):
    """Per vehicle stamp in [u0, u1]: the first fleet map arrival carrying a
    stamp of that vehicle at least as new, minus the stamp (s)."""
    lat, missed = [], 0
    for v, ss in stamps.items():
        arr = [(rx, st[v]) for rx, st, _, _ in fleet_maps if v in st]
        for s in ss:
            if not u0 <= s <= u1:
                continue
            hit = next((rx for rx, sv in arr if sv >= s - 1e-6), None)
            if hit is None:
                missed += 1
            else:
                lat.append(hit - s)
    return lat, missed


def _alive(pid: int) -> bool:
    try:
        st = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return st[0] != "Z"
    except OSError:
        return False


def _fmt(v, nd=1):
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def table(results) -> str:
    head = ("| N | stub nice | CPU/vehicle % (max) | fuser % | router % | machine busy % | real-time factor min (mean) | "
            "dropped / bad frames | vehicle maps | fleet maps | fleet obstacles (seen by 2+, closed, duplicates) | "
            "scan -> vehicle map p50 / p99 ms | "
            "scan -> fleet map p50 / p99 / max ms | n (missed) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        lines.append(
            f"| {r['n']} | {r.get('stub_nice', 0)} | {_fmt(r['cpu_per_vehicle_pct'])} ({_fmt(r['cpu_per_vehicle_max_pct'])}) | "
            f"{_fmt(r['cpu_fleet_pct'])} | {_fmt(r['cpu_router_pct'])} | {_fmt(r['machine_busy_pct'])} | "
            f"{_fmt(r['rtf_min'], 2)} ({_fmt(r['rtf_mean'], 2)}) | {r['dropped']} / {r['bad_frames']} | "
            f"{r['vehicle_maps']} | {r['fleet_maps']} | {r['fleet_obstacles']} ({r['shared']}, {r['closed']}, "
            f"{_fmt(r['duplicates'])}) | "
            f"{_fmt(r['vmap_p50_ms'])} / {_fmt(r['vmap_p99_ms'])} | "
            f"{_fmt(r['lat_p50_ms'])} / {_fmt(r['lat_p99_ms'])} / {_fmt(r['lat_max_ms'])} | "
            f"{r['lat_n']} ({r['lat_missed']}) |")
    return "\n".join(lines)


def run(quick: bool = False) -> list[dict]:
    """Rows for bench/run.py (area, what, value, unit, goal, note)."""
    ns, window = ((1, 2), 30.0) if quick else ((1, 5, 10, 20), 60.0)
    rows = []
    for n in ns:
        r = run_fleet(n, window, log=lambda *a: print(*a, file=sys.stderr))
        note = f"{r['window_s']:.0f} s window, rtf min {_fmt(r['rtf_min'], 2)}, n={r['lat_n']} missed {r['lat_missed']}"
        rows.append({"area": "fleet", "what": f"CPU per vehicle (sitl + serve), N={n}",
                     "value": round(r["cpu_per_vehicle_pct"] or 0, 1), "unit": "% of one core", "goal": "",
                     "note": note})
        goal = "< 200" if n == 20 else ""
        rows.append({"area": "fleet", "what": f"scan -> fleet subscriber p50 / p99, N={n}",
                     "value": f"{_fmt(r['lat_p50_ms'])} / {_fmt(r['lat_p99_ms'])}", "unit": "ms wall",
                     "goal": goal, "note": note})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1, 5, 10, 20], help="fleet sizes to run")
    ap.add_argument("--window", type=float, default=60.0, help="measurement window, s wall")
    ap.add_argument("--json", metavar="FILE", help="also write the raw results here")
    ap.add_argument("--stub-nice", type=int, default=0,
                    help="run each sitl this much nicer (the demo's fleets use 5): whether the services keep up "
                         "when the simulated aircraft yield the cores")
    a = ap.parse_args(argv)
    results = []
    for n in a.n:
        t0 = time.monotonic()
        r = run_fleet(n, a.window, log=lambda *x: print(*x, file=sys.stderr, flush=True), stub_nice=a.stub_nice)
        print(f"  n={n}: done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
        results.append(r)
        if a.json:
            Path(a.json).write_text(json.dumps(results, indent=1))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
