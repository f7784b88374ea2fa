"""The fleet map over real zenoh sessions on loopback: ``splinegon fleet``,
``splinegon watch --vehicle '*'`` and ``splinegon plot`` with several tracks.

Why: the fused map is only useful if it reaches a subscriber on its key, a
late joiner gets it with ``get``, the watcher shows every vehicle and the
fleet map, and the plot draws each vehicle's track. Two vehicles' maps of
the same obstacle (from different origins, tests/test_fleet_fusion.py's
synthetic shapes) are published by the service's own Bus; the fuser and the
watcher are the real commands in their own processes; the router is a
zenoh session in this process.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mapping.mapio import validate_map_document, write_map_json
from service.bus import Bus, make_config, open_session
from service.cli import main as cli_main
from service.geodesy import enu_between

from conftest import free_port
from test_fleet_fusion import O, OA, OB, TRUE, obstacle, observe, vmap

#: s wall a process may take to start, connect and receive
WAIT_S = 30.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def maps(seed=1):
    rng = np.random.default_rng(seed)
    t = TRUE["round"]
    a = vmap("uavA", OA, [obstacle(1, observe(t, OA, rng), enu_between(t, O, OA))], t=5.0)
    b = vmap("uavB", OB, [obstacle(2, observe(t, OB, rng), enu_between(t, O, OB)),
                          obstacle(3, observe(TRUE["long"], OB, rng), enu_between(TRUE["long"], O, OB))], t=7.0)
    return a, b


@pytest.fixture
def network():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(make_config(listen=[ep], mode="router"))
    buses = {v: Bus(v, make_config(connect=[ep])) for v in ("uavA", "uavB")}
    procs = []
    try:
        yield ep, buses, procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        for b in buses.values():
            b.close()
        router.close()


def _wait_for(fn, timeout=WAIT_S, step=0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(step)
    return fn()


def _fleet_docs(session):
    got = []
    sub = session.declare_subscriber("splinegon/fleet/map", lambda s: got.append(json.loads(s.payload.to_bytes())))
    return sub, got


def test_fleet_command_fuses_publishes_and_answers_a_late_joiner(network, tmp_path):
    ep, buses, procs = network
    out = tmp_path / "fleet-map.json"
    a, b = maps()
    a["stamp"] = {"scan_rx_unix": time.time()}
    buses["uavA"].publish_map(a)             # before the fuser: it gets it from the queryable
    sub_s = open_session(make_config(connect=[ep]))
    sub, got = _fleet_docs(sub_s)
    fleet = subprocess.Popen([sys.executable, "-m", "service", "fleet", "--zenoh-connect", ep,
                              "--duration", str(2 * WAIT_S), "--out", str(out)], stderr=subprocess.PIPE, text=True)
    procs.append(fleet)
    try:
        assert _wait_for(lambda: got), "no fleet map from the fuser's get of uavA's map"
        assert got[-1]["vehicles"] == ["uavA"] and len(got[-1]["obstacles"]) == 1
        b["stamp"] = {"scan_rx_unix": time.time()}
        buses["uavB"].publish_map(b)         # after the fuser: by its subscriber
        doc = _wait_for(lambda: next((d for d in got if d["vehicles"] == ["uavA", "uavB"]), None))
        assert doc is not None, "uavB's map never reached the fleet map"
        validate_map_document(doc)
        assert doc["vehicle"] == "fleet" and doc["origin"] == a["origin"]
        assert len(doc["obstacles"]) == 2    # the round one seen by both is one obstacle
        who = sorted(tuple(o["vehicles"]) for o in doc["obstacles"])
        assert who == [("uavA", "uavB"), ("uavB",)]
        assert doc["stamp"]["scan_rx_unix"] == b["stamp"]["scan_rx_unix"]
        assert set(doc["stamp"]["vehicles"]) == {"uavA", "uavB"}
        # a late joiner gets the latest fleet map by get
        late = open_session(make_config(connect=[ep]))
        try:
            reply = _wait_for(lambda: next((r.ok for r in late.get("splinegon/fleet/map", timeout=2.0)
                                            if r.ok is not None), None))
            assert reply is not None
            assert json.loads(reply.payload.to_bytes())["vehicles"] == ["uavA", "uavB"]
            alive = list(late.liveliness().get("splinegon/fleet/alive", timeout=2.0))
            assert any(r.ok is not None for r in alive)
        finally:
            late.close()
        fleet.send_signal(signal.SIGINT)
        assert fleet.wait(WAIT_S) == 0
        assert "fleet maps published" in fleet.stderr.read()
        from mapping.mapio import read_map_json
        assert read_map_json(out)["vehicles"] == ["uavA", "uavB"]   # --out: the latest, at exit
    finally:
        sub.undeclare()
        sub_s.close()


def test_watch_every_vehicle_and_the_fleet_map(network):
    ep, buses, procs = network
    a, b = maps(2)
    buses["uavA"].publish_map(a)
    buses["uavB"].publish_map(b)
    procs.append(subprocess.Popen([sys.executable, "-m", "service", "fleet", "--zenoh-connect", ep,
                                   "--duration", str(2 * WAIT_S)], stderr=subprocess.DEVNULL))
    s = open_session(make_config(connect=[ep]))
    try:   # the fuser is up once its fleet map answers
        assert _wait_for(lambda: any(r.ok is not None for r in s.get("splinegon/fleet/map", timeout=1.0)))
    finally:
        s.close()
    watch = subprocess.Popen([sys.executable, "-m", "service", "watch", "--zenoh-connect", ep, "--vehicle", "*",
                              "--count", "2", "--duration", str(WAIT_S)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.append(watch)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(watch.stdout), daemon=True)
    reader.start()
    _wait_for(lambda: len(lines) >= 3 or watch.poll() is not None)
    b["t"] = 8.0
    buses["uavB"].publish_map(b)             # one update of uavB, then the fleet map's
    watch.wait(WAIT_S)
    reader.join(WAIT_S)
    assert watch.returncode == 0, watch.stderr.read()
    text = "".join(lines)
    assert "[latest uavA] map t=5.0 s obstacles=1" in text
    assert "[latest uavB] map t=7.0 s obstacles=2" in text
    assert "[latest fleet] map t=7.0 s obstacles=2 closed=2 vehicles=uavA,uavB" in text
    assert "by uavA+uavB" in text
    assert "[update uavB] map t=8.0 s" in text
    assert "[update fleet] map t=8.0 s" in text


def test_plot_fleet_map_with_two_tracks(tmp_path, capsys):
    from mapping.fusion import FleetFusion

    a, b = maps(3)
    fus = FleetFusion(convert=enu_between)
    fus.update(a)
    fus.update(b)
    path = tmp_path / "fleet-map.json"
    write_map_json(path, fus.document())
    for name, x0 in (("uavA", -200.0), ("uavB", 200.0)):
        (tmp_path / name).mkdir()
        rows = ["t,lat,lon,x,y,heading,sigma_x,sigma_y"] + [
            f"{i},0,0,{x0 + i},{-300.0 + 5 * i},0,1,1" for i in range(100)]
        (tmp_path / name / "trajectory.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "fleet.png"
    assert cli_main(["plot", str(path), "-o", str(out), "--trajectory", str(tmp_path / "uavA" / "trajectory.csv"),
                     "--trajectory", str(tmp_path / "uavB" / "trajectory.csv")]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    from service.plot import trajectory_files
    assert [lab for lab, _ in trajectory_files([tmp_path])] == ["uavA", "uavB"]
    out2 = tmp_path / "fleet-dir.png"
    assert cli_main(["plot", str(path), "-o", str(out2), "--trajectory", str(tmp_path)]) == 0
    assert out2.read_bytes()[:8] == PNG_MAGIC
    capsys.readouterr()
    assert cli_main(["plot", str(path), "--trajectory", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_fleet_bad_config_is_a_one_line_error(tmp_path):
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: ")
    r = subprocess.run([sys.executable, "-m", "service", "fleet", "--zenoh-config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "z.json5" in r.stderr
    r = subprocess.run([sys.executable, "-m", "service", "fleet", "--out", str(tmp_path / "no" / "f.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "does not exist" in r.stderr

