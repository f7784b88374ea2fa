"""``splinegon watch`` in its own process: a late joiner gets the latest map by
``get`` at once, then prints the updates as the service publishes them.

The publisher is the service's own :class:`service.bus.Bus`, through a real
zenoh router in this process on an ephemeral loopback port.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

from service.bus import Bus, make_config, open_session

from conftest import free_port

#: s wall the watcher may take to start, connect and receive
WAIT_S = 30.0


def test_watch_gets_latest_then_updates():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = open_session(make_config(listen=[ep], mode="router"))
    bus = Bus("uavw", make_config(connect=[ep]))
    proc = None
    try:
        bus.publish_map({"schema": "splinegon.map/1", "t": 1.0, "obstacles": [
            {"id": 1, "closed": True, "vertices": [[0, 0]] * 18, "bound_m": 1.2}]})
        proc = subprocess.Popen(
            [sys.executable, "-m", "service", "watch", "--zenoh-connect", ep, "--vehicle", "uavw",
             "--json", "--count", "2", "--duration", str(WAIT_S)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()
        end = time.monotonic() + WAIT_S
        while not lines and proc.poll() is None and time.monotonic() < end:
            time.sleep(0.05)  # its get is answered before any update exists
        t = 2.0
        while proc.poll() is None and time.monotonic() < end:
            bus.publish_map({"schema": "splinegon.map/1", "t": t, "obstacles": []})
            t += 1.0
            time.sleep(0.2)
        proc.wait(timeout=WAIT_S)
        reader.join(WAIT_S)
        assert proc.returncode == 0, proc.stderr.read()
        lines = [json.loads(x) for x in lines if x.strip()]
        assert lines[0]["source"] == "latest" and lines[0]["map"]["t"] == 1.0
        ups = [x for x in lines if x["source"] == "update"]
        assert len(ups) == 2 and ups[0]["map"]["t"] < ups[1]["map"]["t"]
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        bus.close()
        router.close()


def test_watch_human_output_and_bad_config(tmp_path):
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: ")
    r = subprocess.run([sys.executable, "-m", "service", "watch", "--zenoh-config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "z.json5" in r.stderr


def test_summarize_line():
    from service.watch import summarize

    line = summarize({"t": 12.34, "obstacles": [{"id": 3, "closed": True, "vertices": [[0, 0]] * 17,
                                                 "bound_m": 0.9}, {"id": 4, "closed": False}]})
    assert line.startswith("map t=12.3 s obstacles=2 closed=1")
    assert "#3: 17 v, closed, bound 0.90 m" in line and "#4: 0 v, open" in line
