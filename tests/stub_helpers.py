"""Helpers for the SITL stub tests: start a stub in-process, connect real clients."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

from sitl_stub.sim import Simulator
from sitl_stub.world import load_world

WORLDS = Path(__file__).resolve().parents[1] / "sitl_stub" / "worlds"
#: MAVLink 2 stores z as float32: compare with this relative tolerance
Z_REL_TOL = 1e-6


def world(name="default", **faults):
    w = load_world(WORLDS / f"{name}.toml")
    if faults:
        w = dataclasses.replace(w, faults=dataclasses.replace(w.faults, **faults))
    return w


@contextlib.contextmanager
def running(w, **kw):
    """A stub serving one ephemeral tcpin endpoint (unless ``endpoints`` given)."""
    kw.setdefault("endpoints", ["tcpin:127.0.0.1:0"])
    sim = Simulator(w, **kw).start()
    try:
        yield sim
    finally:
        sim.stop()


@contextlib.contextmanager
def mavsdk_gcs(url: str, timeout: float = 10.0):
    """A MAVSDK 4.x ground station connected to ``url``; yields (mavsdk, system)."""
    from mavsdk import ComponentType, Configuration, Mavsdk

    md = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        md.add_any_connection(url)
        system = md.first_autopilot(timeout)
        assert system is not None, f"MAVSDK saw no autopilot on {url}"
        yield md, system
    finally:
        md.destroy()


def mission_items(sim, n: int, mission_type: int = 0, home_first: bool = True):
    """``n`` MAVSDK MissionItem objects: item 0 the stub's home (as ArduPilot stores it), then waypoints."""
    from mavsdk.plugins.mission_raw import MissionItem

    home = sim.call(lambda ap: ap.mission_items_for_download(0)[0]) if sim.call(
        lambda ap: len(ap.missions[0])) else None
    lat0, lon0, _ = sim.world.origin
    out = []
    for i in range(n):
        if i == 0 and home_first and mission_type == 0 and home is not None:
            out.append(MissionItem(0, home.frame, 16, 1, 1, 0.0, 0.0, 0.0, 0.0, home.x, home.y, home.z, 0))
            continue
        cmd = 16 if mission_type == 0 else 5001        # fence: inclusion polygon vertex
        p1 = 0.0 if mission_type == 0 else float(n)
        out.append(MissionItem(i, 6 if mission_type == 0 else 0, cmd, 1 if (i == 0) else 0, 1, p1,
                               float(i % 7), 0.0, 0.0,
                               int(lat0 * 1e7) + 37 * i, int(lon0 * 1e7) - 53 * i,
                               100.0 + 0.25 * (i % 11), mission_type))
    return out


def same_items(a, b) -> list[str]:
    """Differences between two MissionItem lists (z to float32 precision). A mission's item 0
    is home, which ArduPilot gives back as not current whatever was sent."""
    diffs = []
    if len(a) != len(b):
        return [f"length {len(a)} != {len(b)}"]
    for x, y in zip(a, b):
        for f in ("seq", "frame", "command", "current", "autocontinue", "x", "y", "mission_type"):
            if f == "current" and x.seq == 0 and x.mission_type == 0:
                continue
            if getattr(x, f) != getattr(y, f):
                diffs.append(f"item {x.seq}: {f} {getattr(x, f)} != {getattr(y, f)}")
        for f in ("param1", "param2", "param3", "param4", "z"):
            u, v = float(getattr(x, f)), float(getattr(y, f))
            if abs(u - v) > Z_REL_TOL * max(1.0, abs(u)):
                diffs.append(f"item {x.seq}: {f} {u} != {v}")
    return diffs


def mavproxy(port: int, commands, until: str, timeout: float = 40.0, cwd=None):
    """Run MAVProxy against tcp:127.0.0.1:PORT; type ``commands`` once it sees the vehicle.

    Returns (lines, seconds from typing the commands to the line containing ``until``).
    MAVProxy's ``--cmd`` runs before the vehicle is known, so the commands go
    through its stdin, as a person would type them.
    """
    exe = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    p = subprocess.Popen([exe, "--master", f"tcp:127.0.0.1:{port}", "--no-state",
                          "--default-modules", "wp,fence,param"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=cwd)
    lines, t_cmd, took = [], None, None
    got: queue.Queue = queue.Queue()
    # a reader thread, so that a MAVProxy that goes quiet cannot outlast ``timeout``
    reader = threading.Thread(target=lambda: [got.put(ln) for ln in p.stdout] + [got.put(None)], daemon=True)
    reader.start()
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            try:
                line = got.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            lines.append(line.rstrip())
            if t_cmd is None and "online system" in line:
                t_cmd = time.monotonic()
                for c in commands:
                    p.stdin.write(c + "\n")
                p.stdin.flush()
            if t_cmd is not None and until in line:
                took = time.monotonic() - t_cmd
                break
    finally:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    return lines, took
