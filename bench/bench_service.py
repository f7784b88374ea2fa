"""Service benchmarks (issue 6): demo wall time and speedup, the service's CPU
share at 1x real time, scan -> zenoh map latency.

Run: ``python bench/bench_service.py [--quick]``. ``run(quick)`` returns rows
``{area, what, value, unit, goal, note}``.

- demo: ``splinegon demo`` on the default world (quick: a small test world)
  at the demo's default speedup and at the e2e tests' speedup; wall time,
  achieved speedup, whether every check passed, and the latency figures the
  service itself measures (wall time from the OBSTACLE_DISTANCE bytes
  arriving on the link to the map that contains them being put on zenoh).
- CPU at 1x: ``splinegon sitl`` and ``splinegon serve`` as two processes
  for a while in real time; CPU seconds of serve (and its planner worker)
  per wall second, from /proc.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from loopback import child_env, free_port  # noqa: E402  (bench/ is on the path)

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "e2e_worlds" / "small_circle_bean.toml"


def _demo(world, speedup, out):
    cmd = [sys.executable, "-m", "service", "demo", "--out", str(out), "--no-live",
           "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    if speedup:
        cmd += ["--speedup", str(speedup)]
    if world:
        cmd += ["--world", str(world)]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, env=child_env(), cwd=ROOT, timeout=900)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-500:])
    return json.loads((Path(out) / "summary.json").read_text()), wall


def _cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` and its live children, s."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    pids = [pid]
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                st = (d / "stat").read_text().rsplit(")", 1)[1].split()
                if int(st[1]) == pid:
                    pids.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    for p in pids:
        try:
            st = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(st[11]) + int(st[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def cpu_share_1x(seconds: float, world=None) -> dict:
    p1 = free_port()
    sitl = subprocess.Popen([sys.executable, "-m", "service", "sitl", "--world", str(world or SMALL),
                             "--mavlink", f"tcpin:127.0.0.1:{p1}", "--speedup", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env(), cwd=ROOT)
    serve = None
    try:
        time.sleep(1.0)
        with tempfile.TemporaryDirectory() as d:
            serve = subprocess.Popen([sys.executable, "-m", "service", "serve", "--mavlink", f"tcp:127.0.0.1:{p1}",
                                      "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--state-dir", d, "--start"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env(), cwd=ROOT)
            time.sleep(5.0)  # start-up (imports, planner worker) is not the steady state
            c0, t0 = _cpu_seconds(serve.pid), time.monotonic()
            time.sleep(seconds)
            c1, t1 = _cpu_seconds(serve.pid), time.monotonic()
            st = json.loads((Path(d) / "state.json").read_text())
    finally:
        for p in (serve, sitl):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    return {"share": (c1 - c0) / (t1 - t0), "wall": t1 - t0, "obstacles": len(st["map"].get("tracks", []))}


def run(quick: bool = False) -> list[dict]:
    rows = []
    from service.demo import DEFAULT_SPEEDUP

    world = SMALL if quick else None
    wname = SMALL.stem if quick else "default"
    for speedup, label in ((None, f"default speedup {DEFAULT_SPEEDUP:g}x"), (20.0, "20x"),
                           (25.0, "25x")):
        with tempfile.TemporaryDirectory() as out:
            s, wall = _demo(world, speedup, out)
        failed = [k for k, v in s["checks"].items() if not v]
        lat = s["scan_to_map_latency_ms"]
        note = f"world {wname}; checks {'all pass' if not failed else 'FAIL: ' + ', '.join(failed)}; " \
               f"min clearance {s['min_clearance_m']:.1f} m (margin {s['margin_m']:.0f} m)"
        rows.append({"area": "service", "what": f"demo wall time, {label}", "value": round(wall, 1), "unit": "s",
                     "goal": "", "note": note})
        rows.append({"area": "service", "what": f"demo achieved speedup, {label}",
                     "value": round(s["speedup_achieved"], 1), "unit": "x",
                     "goal": f">= {0.95 * (speedup or DEFAULT_SPEEDUP):g}x", "note": note})
        rows.append({"area": "service", "what": f"scan -> zenoh map latency p50, {label}",
                     "value": round(lat["p50"], 1) if lat["p50"] is not None else None, "unit": "ms wall",
                     "goal": "", "note": f"n={lat['n']}; maps coalesced to <= 1 per 100 ms wall"})
        rows.append({"area": "service", "what": f"scan -> zenoh map latency p99, {label}",
                     "value": round(lat["p99"], 1) if lat["p99"] is not None else None, "unit": "ms wall",
                     "goal": "", "note": f"n={lat['n']}"})
        if quick:
            break
    c = cpu_share_1x(20.0 if quick else 60.0)
    rows.append({"area": "service", "what": "serve CPU share at 1x real time", "value": round(100 * c["share"], 1),
                 "unit": "% of one core", "goal": "", "note": f"{c['wall']:.0f} s wall, small world, "
                 f"{c['obstacles']} obstacles mapped meanwhile; serve + its planner worker"})
    return rows


if __name__ == "__main__":
    for row in run(quick="--quick" in sys.argv):
        print(f"{row['what']:<50} {row['value']!s:>8} {row['unit']:<14} {row['goal']:<8} {row['note']}")
