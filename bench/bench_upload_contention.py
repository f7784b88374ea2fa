"""Mission uploads over the service's link while its main thread is busy.

The service's one link (service.link) hands every inbound byte to MAVSDK
from pymavlink's reader thread, and MAVSDK's outbound bytes come back
through a callback on MAVSDK's own thread: each round trip of the mission
protocol (MISSION_REQUEST_INT -> MISSION_ITEM_INT) takes the GIL twice.
While the asyncio thread runs pure Python (an evasion's escapes scored, a
scan fitted), a thread waiting for the GIL gets it only when the running one
gives it up, by default every ``sys.getswitchinterval()`` (5 ms).

This runs a real ``splinegon sitl`` (its own process, 1x) and the service's
MavLink + MissionClient against it, and times 10-item uploads (an evasion's
size) with the main thread idle and with a pure-Python load on another
thread, for each switch interval given.

Run: ``python bench/bench_upload_contention.py [--reps 20] [--switch 0.005 0.0005]``.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from loopback import child_env, free_port, wait_listening  # noqa: E402  (bench/ is on the path)

from service.link import MavLink  # noqa: E402
from service.missions import MissionClient, RawItem  # noqa: E402

WORLD = ROOT / "sitl_stub" / "worlds" / "default.toml"
ITEMS = 10


def _items(n: int, lat0: float = 51.6044, lon0: float = -1.6375) -> list:
    # home, then waypoints 50 m apart north of it, at 100 m
    return [RawItem(i, 6 if i else 0, 16, 1 if i == 0 else 0, 1, 0.0, 0.0, 0.0, float("nan"),
                    int(round((lat0 + 4.5e-4 * i) * 1e7)), int(round(lon0 * 1e7)), 100.0)
            for i in range(n)]


def _hog(stop: threading.Event) -> None:
    """Pure Python until told to stop: holds the GIL but for the switch interval."""
    x = 0
    while not stop.is_set():
        for i in range(2000):
            x = (x * 31 + i) % 1000003


async def _uploads(url: str, reps: int, busy: bool, switch: float) -> list[float]:
    link = MavLink(url, heartbeat_timeout=5.0)
    await link.start()
    sys.setswitchinterval(switch)
    stop = threading.Event()
    hog = threading.Thread(target=_hog, args=(stop,), daemon=True)
    try:
        info = await link.wait_heartbeat(10.0)
        system = await link.autopilot(10.0)
        client = MissionClient(system, info)
        await client.upload(_items(ITEMS))        # warm-up
        if busy:
            hog.start()
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            await client.upload(_items(ITEMS))
            times.append(time.perf_counter() - t0)
        return times
    finally:
        stop.set()
        if hog.is_alive():
            hog.join(5)
        await link.close()


def run(reps: int, switches) -> list[dict]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service", "sitl", "--world", str(WORLD),
                             "--mavlink", f"tcpin:127.0.0.1:{port}", "--speedup", "1"],
                            env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = []
    old = sys.getswitchinterval()
    try:
        wait_listening(port, proc)
        for sw in switches:
            for busy in (False, True):
                t = asyncio.run(_uploads(f"tcp:127.0.0.1:{port}", reps, busy, sw))
                rows.append({"switch_ms": sw * 1e3, "busy": busy, "p50_ms": statistics.median(t) * 1e3,
                             "p90_ms": sorted(t)[int(0.9 * (len(t) - 1))] * 1e3, "n": len(t)})
    finally:
        sys.setswitchinterval(old)
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--switch", type=float, nargs="+", default=[0.005, 0.0005], help="GIL switch intervals, s")
    a = ap.parse_args(argv)
    rows = run(a.reps, a.switch)
    print(f"| GIL switch interval ms | main thread | {ITEMS}-item upload p50 ms | p90 ms | n |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['switch_ms']:g} | {'busy (pure Python)' if r['busy'] else 'idle'} | {r['p50_ms']:.1f} | "
              f"{r['p90_ms']:.1f} | {r['n']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
