"""A fleet of five flown by ``splinegon demo`` (issue 12), one command, one table.

Run: ``python bench/bench_fleet_demo.py [--world FILE] [--speedup X] [--out DIR]``
(default: bench/worlds/fleet5.toml at the demo's default speedup, 10x).
Five stubs, five services and one router on loopback on this machine; prints
per vehicle its true clearance from every obstacle, obstacles mapped/closed
in its own map, orbits, the obstacles it took as closed by another vehicle,
and the fleet figures of issue 12: maps at a fleet subscriber, obstacles
circumnavigated twice, duplicates (mapped and circumnavigated by two), the
least true clearance against the margin. Heavy (about a minute of both cores
at 10x): not part of bench/run.py; run it alone.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORLD = HERE / "worlds" / "fleet5.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_fleet(world: Path, out: Path, speedup: float | None) -> tuple[dict, float, int]:
    cmd = [sys.executable, "-m", "service", "demo", "--world", str(world), "--out", str(out), "--no-live",
           "--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", "--max-sim-time", "1500"]
    if speedup:
        cmd += ["--speedup", str(speedup)]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if not (out / "summary.json").is_file():
        sys.exit(f"bench_fleet_demo: the demo wrote no summary (exit {r.returncode}): {r.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text()), wall, r.returncode


def table(s: dict, wall: float, rc: int) -> str:
    rows = ["| vehicle | alt (m) | min clearance (m) | clearance per obstacle (m) | mapped/closed | orbits "
            "(uploads) | orbited (truth) | closed elsewhere | maps at subscriber | route | sim s | speedup |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in s["per_vehicle"].items():
        if not r["ok"]:
            rows.append(f"| {name} | failed (exit {r['exit_code']}) |" + " |" * 11)
            continue
        v = s["vehicles"][name]
        per = ", ".join(f"{c:.0f}" for c in r["clearance_by_obstacle_m"])
        rows.append(f"| {name} | {r['altitude_m']:.0f} | {r['min_clearance_m']:.1f} | {per} | "
                    f"{r['mapped']}/{r['closed']} | {r['orbits']} | {r['orbited_truth']} | {r['closed_elsewhere']} | "
                    f"{r['map_samples']} | {'complete' if r['route_complete'] else 'not complete'} | "
                    f"{r['sim_time_s']:.0f} | {v.get('speedup_achieved') or 0:.1f}x |")
    f = s["fleet_figures"]
    rows += ["", "| fleet figure | value | goal |", "| --- | --- | --- |",
             f"| every vehicle's map reached a fleet subscriber | {f['maps_received']}/{f['vehicles']} | all |",
             f"| obstacles circumnavigated twice | {f['obstacles_circumnavigated_twice']} "
             f"{f['circumnavigated_twice_truth'] or ''} | 0 |",
             f"| duplicate obstacles (mapped and circumnavigated by two) | {f['duplicate_obstacles']} | 0 |",
             f"| least true clearance, any vehicle from any obstacle | {f['min_clearance_m']:.1f} m | "
             f">= {s['margin_m']:.0f} m |",
             f"| every obstacle closed by a vehicle | {s['checks']['every_obstacle_closed_by_a_vehicle']} | True |",
             f"| demo exit status, wall time | {rc}, {wall:.0f} s | 0 |"]
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", type=Path, default=WORLD)
    p.add_argument("--speedup", type=float, default=None)
    p.add_argument("--out", type=Path, default=None, help="keep the demo's outputs here")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp) / "fleet"
        s, wall, rc = run_fleet(a.world, out, a.speedup)
    print(f"fleet demo of {len(s['vehicle_names'])} on {s['world']}\n")
    print(table(s, wall, rc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
