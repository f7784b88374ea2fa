"""A fleet demo's stub processes yield the cores to the services (service.demo.StubProcess).

Why: in the fleet-of-three demo on 2 cores, three stubs, three services and
their planners share the cores; with the stubs at the services' priority a
lap's plan took up to 3.6 wall s (24 sim s at 6.7x) and the vehicle evaded
its own lap and flew 16 m from an obstacle (margin 20 m). The aircraft is
other hardware in flight: niced, the simulated world slows when the cores
are short (the achieved speedup says so) instead of the service falling
behind it. Measured, 4 fleet runs each way: plan p50 0.03-0.23 s, max
<= 1.2 s niced, against p50 0.17-0.54 s, max up to 3.6 s.
"""

from __future__ import annotations

import os
import time

from service.demo import STUB_NICE, StubProcess
from pathlib import Path

HERE = Path(__file__).parent


def test_the_stub_runs_niced_below_the_service(tmp_path):
    assert STUB_NICE > 0
    # a fleet's vehicle (its fleet argument: copies None, its name), as service.demo_fleet starts it
    world = str(HERE / "e2e_worlds" / "fleet3.toml")
    sim = StubProcess(world, 1.0, ["tcpin:127.0.0.1:0"], str(tmp_path / "truth.csv"), fleet=(None, "uav2")).start()
    try:
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        deadline = time.monotonic() + 10.0
        while os.getpriority(os.PRIO_PROCESS, sim._proc.pid) == mine and time.monotonic() < deadline:
            time.sleep(0.05)
        assert os.getpriority(os.PRIO_PROCESS, sim._proc.pid) == min(19, mine + STUB_NICE)
        assert sim.is_running() and sim.ports
    finally:
        sim.stop()


def test_one_vehicle_s_stub_is_not_niced(tmp_path):
    from sitl_stub.world import default_world_path

    sim = StubProcess(str(default_world_path()), 1.0, ["tcpin:127.0.0.1:0"], str(tmp_path / "truth.csv")).start()
    try:
        time.sleep(0.3)
        assert os.getpriority(os.PRIO_PROCESS, sim._proc.pid) == os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        sim.stop()


def test_the_planner_workers_nice_comes_from_the_environment_within_0_to_19(monkeypatch):
    from service.planner_worker import PLANNER_NICE, PLANNER_NICE_ENV, planner_nice

    monkeypatch.delenv(PLANNER_NICE_ENV, raising=False)
    assert planner_nice() == PLANNER_NICE == 10
    for raw, want in (("3", 3), ("0", 0), ("40", 19), ("-5", 0), ("fast", PLANNER_NICE), ("", PLANNER_NICE)):
        monkeypatch.setenv(PLANNER_NICE_ENV, raw)
        assert planner_nice() == want, raw
