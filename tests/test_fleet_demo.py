"""``splinegon demo`` with a fleet of three (issue 12), checked against the world's truth.

Why: the fleet's figures are only true of a real flight: three stubs, three
services and one router on loopback at the default speedup, each service
avoiding the others' obstacles from their maps on zenoh. Checked: the demo
exits 0; every vehicle's map reaches a fleet subscriber (the demo's own and
one more in this test, in another process's session); no obstacle is
circumnavigated by two vehicles, and the one the third vehicle meets after
the first closed it is taken as closed there; every vehicle's true track
keeps the margin from every true obstacle; every vehicle writes its outputs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import free_port
from service.app import TRACE_ENV

pytestmark = pytest.mark.e2e

HERE = Path(__file__).parent
WORLD = HERE / "e2e_worlds" / "fleet3.toml"
#: wall s for the whole fleet (about 50 s at its default 4x on 2 cores when nothing else runs)
FLEET_WALL_S = 180.0
OUTPUTS = ("map.json", "map.geojson", "map.png", "mission.plan", "trajectory.csv", "truth.csv", "summary.json")


def test_a_fleet_of_three_maps_the_world_once_and_keeps_the_margin(tmp_path):
    import zenoh

    from service.bus import make_config, open_session

    port = free_port()
    out = tmp_path / "fleet"
    trace = tmp_path / "missions.jsonl"
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "service", "demo", "--world", str(WORLD), "--out", str(out),
                             "--no-live", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--max-sim-time", "900"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, TRACE_ENV: str(trace)})
    seen: dict = {}
    session = None
    try:
        # a subscriber of this test's own: every vehicle's map arrives at it too
        deadline = time.monotonic() + 30.0
        while session is None and time.monotonic() < deadline:
            try:
                session = open_session(make_config(connect=[f"tcp/127.0.0.1:{port}"], mode="client"))
            except Exception:  # noqa: BLE001 - the router is not up yet
                time.sleep(0.3)
        assert session is not None, "no router"
        sub = session.declare_subscriber("splinegon/*/map", zenoh.handlers.RingChannel(256))
        while proc.poll() is None and time.monotonic() - t0 < FLEET_WALL_S:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.05)
                continue
            doc = json.loads(s.payload.to_bytes())
            seen[doc["vehicle"]] = len(doc["obstacles"])
        stdout, stderr = proc.communicate(timeout=max(5.0, FLEET_WALL_S - (time.monotonic() - t0)))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        if session is not None:
            session.close()
    wall = time.monotonic() - t0
    print(stdout[-3000:])
    assert proc.returncode == 0, stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    names = ["uav1", "uav2", "uav3"]
    assert s["vehicle_names"] == names and not s["failed_vehicles"]
    for name in names:
        for f in OUTPUTS:
            assert (out / name / f).is_file() and (out / name / f).stat().st_size > 0, (name, f)
        assert seen.get(name, 0) >= 1, f"no map of {name} reached this test's subscriber"
    f = s["fleet_figures"]
    print(f"fleet figures: {f}; wall {wall:.1f} s; per vehicle "
          f"{ {n: (r['min_clearance_m'], r['orbited_truth'], r['closed_elsewhere']) for n, r in s['per_vehicle'].items()} }")
    assert f["maps_received"] == 3 and s["checks"]["every_map_reached_subscriber"]
    assert f["obstacles_circumnavigated_twice"] == 0 and f["duplicate_obstacles"] == 0
    # every vehicle's true track, from every true obstacle
    for name, r in s["per_vehicle"].items():
        if not all(c >= s["margin_m"] for c in r["clearance_by_obstacle_m"]):
            # what the vehicle was doing, for reading a CI failure afterwards
            v = json.loads((out / name / "summary.json").read_text())
            print(f"{name} events: {json.dumps(v['events'])[-6000:]}")
            print(f"{name} orbits: {json.dumps(v['orbits'])}")
            for line in trace.read_text().splitlines() if trace.is_file() else ():
                row = json.loads(line)
                if row["vehicle"] == name:
                    print(f"{name} mission: " + json.dumps({k: row[k] for k in ("t0", "t", "kind", "reason", "pose0",
                                                                                "pose", "points", "loiter")}))
        assert all(c >= s["margin_m"] for c in r["clearance_by_obstacle_m"]), (name, r["clearance_by_obstacle_m"])
    # each obstacle was closed by someone; the first vehicle's obstacle, met by
    # the third after it was closed, stood in for the third's own track
    assert s["checks"]["every_obstacle_closed_by_a_vehicle"]
    assert s["per_vehicle"]["uav3"]["closed_elsewhere"] >= 1
    assert s["vehicles"]["uav3"]["peers"]["peers"].keys() >= {"uav1", "uav2"}
