"""``splinegon serve`` as an operator runs it, against ``splinegon sitl``, each in
its own process, on loopback:

- a MAVSDK client on the stub's second endpoint sees the service's mission
  and its exclusion geofence;
- a 10 s (sim) link cut is reported on zenoh (link_lost, link_back) and the
  service carries on;
- SIGKILL of the service mid-flight and a restart on the same --state-dir:
  the map comes back with no obstacle lost or duplicated and mapping carries on,
  and the killed service's planner worker process does not outlive it;
- the route is finished.

One flight covers all four to keep the suite's time budget.
"""

from __future__ import annotations

import pytest

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from service.bus import make_config, open_session

from conftest import free_port, wait_listening

pytestmark = pytest.mark.e2e

WORLD = Path(__file__).with_name("e2e_worlds") / "small_circle_bean.toml"
#: sim/wall: fast, yet slow enough that a 10 s cut lasts 1 s wall (> the link timeout)
SPEEDUP = 10.0
LINK_CUT = (130.0, 10.0)   # sim s: start, duration
#: a real obstacle, orbited, holds thousands of returns (measured 7000-18000)
REAL_TRACK_RETURNS = 1000
#: wall s allowed for the whole flight (about 40 s here)
FLIGHT_WALL_S = 150.0


def _state(d: Path):
    try:
        return json.loads((d / "state.json").read_text())
    except (OSError, ValueError):
        return None


def _ids(state) -> list:
    """Obstacle ids in a saved state (the ObstacleMap's persisted tracks)."""
    m = state["map"]
    return sorted(t["id"] for t in m.get("tracks", m.get("obstacles", [])))


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _meas(state) -> dict:
    """Obstacle id -> number of returns it holds, in a saved state."""
    return {t["id"]: int(t["n_meas"]) for t in state["map"]["tracks"]}


def _wait(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


async def _mavsdk_view(port):
    """Mission and geofence as an independent MAVSDK ground station sees them."""
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

    gcs = Mavsdk(Configuration.create_manual(250, 190, True))
    try:
        await gcs.add_any_connection(f"tcpout://127.0.0.1:{port}")
        system = await gcs.first_autopilot(timeout_s=20.0)
        assert system is not None
        items = await MissionRawAsync(system).download_mission()
        fence = await GeofenceAsync(system).download_geofence()
        return items, fence
    finally:
        gcs.destroy()


def test_serve_against_sitl_cut_kill_restart(tmp_path):
    p1, p2, zp = free_port(), free_port(), free_port()
    zep = f"tcp/127.0.0.1:{zp}"
    state = tmp_path / "state"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    sitl = subprocess.Popen(
        [sys.executable, "-m", "service", "sitl", "--world", str(WORLD), "--speedup", str(SPEEDUP),
         "--mavlink", f"tcpin:127.0.0.1:{p1}", "--mavlink", f"tcpin:127.0.0.1:{p2}",
         "--link-cut", f"{LINK_CUT[0]},{LINK_CUT[1]}", "--truth", str(tmp_path / "truth.csv")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    serve_cmd = [sys.executable, "-m", "service", "serve", "--mavlink", f"tcp:127.0.0.1:{p1}",
                 "--zenoh-listen", zep, "--state-dir", str(state), "--vehicle", "uave2e",
                 "--start", "--link-timeout", "0.5", "--turn-radius", "61"]
    serve = None
    watcher = None
    try:
        wait_listening(p1, proc=sitl)  # the stub binds its ports
        wait_listening(p2, proc=sitl)
        serve = subprocess.Popen(serve_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        # our own zenoh session, connected to the service's listener
        watcher = open_session(make_config(connect=[zep]))
        events = watcher.declare_subscriber("splinegon/uave2e/events", zenoh.handlers.RingChannel(4096))
        seen = []

        def drain():
            while (s := events.try_recv()) is not None:
                seen.append(json.loads(s.payload.to_bytes()))
            return seen

        # 1. an obstacle closed and fenced: the second endpoint shows mission and fence
        _wait(lambda: (s := _state(state)) and s["counts"].get("fence_polygons", 0) >= 1 and s,
                   FLIGHT_WALL_S, "a closed obstacle with its fence")
        items, fence = asyncio.run(_mavsdk_view(p2))
        assert len(items) >= 2 and items[0].seq == 0
        assert len(fence.polygons) >= 1 and all(len(p.points) >= 3 for p in fence.polygons)
        # 2. the link cut is reported and survived
        _wait(lambda: any(e["kind"] == "link_back" for e in drain()), FLIGHT_WALL_S, "link_back event")
        kinds = [e["kind"] for e in seen]
        assert kinds.index("link_lost") < kinds.index("link_back")
        # 3. SIGKILL mid-flight, after the cut
        before = _wait(lambda: (s := _state(state)) and s["t"] > LINK_CUT[0] + LINK_CUT[1] + 5 and s,
                       FLIGHT_WALL_S, "flight past the link cut")
        ids_before = _ids(before)
        workers = _children(serve.pid)
        assert workers, "serve runs its planner in a worker process"
        os.kill(serve.pid, signal.SIGKILL)
        serve.wait(10)
        # the planner worker goes with it (no orphan left behind)
        _wait(lambda: not any(_alive(w) for w in workers), 15, "the planner worker to exit")
        saved = _state(state)
        serve = subprocess.Popen(serve_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        saved_total = sum(_meas(saved).values())
        # the restarted service carries on from the saved map (whether the
        # vehicle still sees a saved obstacle after the kill depends on where
        # the kill fell, so growth is checked over the whole map at the end)
        after = _wait(lambda: (s := _state(state)) and s["t"] > saved["t"] + 5 and sum(
            n for i, n in _meas(s).items() if i in _meas(saved)) >= saved_total and s,
            FLIGHT_WALL_S, "the restarted service carrying on")
        ids_saved, ids_after = _ids(saved), _ids(after)
        assert ids_saved and set(ids_before) <= set(ids_saved)
        # nothing lost: a saved obstacle is gone only if the mapper merged it
        # into another (an obstacle_merged event after the restart)
        merges = sum(1 for e in drain() if e["kind"] == "obstacle_merged" and e["t"] > saved["t"])
        assert len(set(ids_saved) - set(ids_after)) <= merges
        assert len(ids_after) == len(set(ids_after))
        # mapping carried on from the restored tracks (no fresh copy of any of them)
        meas_saved, meas_after = _meas(saved), _meas(after)
        kept = set(ids_saved) & set(ids_after)
        assert kept and all(meas_after[i] >= meas_saved[i] for i in kept)
        assert after["next_wp"] >= saved["next_wp"]
        assert after["counts"]["obstacles_found"] >= saved["counts"]["obstacles_found"]
        # 4. the route is finished
        # (all waypoints may be passed during an orbit; the route is complete
        # once the last is reached while following it)
        done = _wait(lambda: (s := _state(state)) and s.get("route_complete") and s,
                     FLIGHT_WALL_S, "the route complete")
        assert done["next_wp"] >= len(done["route_ll"])
        # the world has two obstacles: both closed, each once. (The mapper may
        # also keep a small spurious track of a few dozen returns near a real
        # obstacle; a restart duplicate would be mapped as fully as the original.)
        closed = [t["id"] for t in done["map"]["tracks"] if t["closed"] and t["n_meas"] >= REAL_TRACK_RETURNS]
        assert len(closed) == 2, ([(t["id"], t["closed"], t["n_meas"]) for t in done["map"]["tracks"]],
                                  [(e["kind"], e.get("obstacle_id"), round(e["t"])) for e in drain()],
                                  saved["t"])
        # every saved obstacle is still there (or merged), none lost its returns
        meas_done = _meas(done)
        assert all(meas_done.get(i, 0) >= meas_saved[i] for i in kept if i in meas_done)
        assert sum(meas_done.values()) >= saved_total
    finally:
        if watcher is not None:
            watcher.close()
        for proc in (serve, sitl):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
