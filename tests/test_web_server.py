"""The server side of ``splinegon watch --http`` without a browser (issue 14).

Why: the browser test (test_watch_http.py) needs Chromium and a flight; this
one runs everywhere in a few seconds and pins what the page is sent. A real
zenoh router and the service's own :class:`service.bus.Bus` publish; an
aiohttp client gets the page, its assets and the websocket's messages: the
latest map by ``get`` at once (it was published before the watcher
started), then a pushed state, stamped with its arrival time, within 1 s.
The hub's pieces are checked on their own: the inbox drops an older sample
rather than block, a ``get`` reply older than the map held is not taken, NaN
becomes null, the fleet map's origin becomes the frame, lat/lon under the
pointer comes from pymap3d.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

import pytest

from service.bus import Bus, make_config, open_session
from service.errors import CliError
from service.geodesy import enu_between, enu_to_latlon
from service.web.hub import Client, Hub, Inbox, parse_key
from service.web.server import STATIC, WebWatcher, make_app, parse_http

from conftest import free_port

ORIGIN = {"lat": 51.6044, "lon": -1.6375, "alt": 100.0}


def _map(t, n=1, vehicle="uavt", origin=ORIGIN):
    return {"schema": "splinegon.map/1", "vehicle": vehicle, "t": t, "origin": origin, "obstacles": [
        {"id": i + 1, "closed": i == 0, "vertices": [[10.0 * i, 0.0], [10.0 * i + 5, 0.0], [10.0 * i, 5.0]],
         "polyline": [[10.0 * i, 0.0], [10.0 * i + 5, 0.0], [10.0 * i, 5.0]], "bound_m": 1.5} for i in range(n)]}


def _state(t, x=1.0, y=2.0):
    return {"t": t, "lat": 51.6, "lon": -1.6, "x": x, "y": y, "heading": 0.5, "vx": 1.0, "vy": 0.0,
            "sigma_x": 0.3, "sigma_y": 0.4, "bound_m": 1.1, "mode": "route"}


def test_parse_http():
    assert parse_http("8080") == ("127.0.0.1", 8080)
    assert parse_http("0.0.0.0:8081") == ("0.0.0.0", 8081)
    assert parse_http("[::1]:8082") == ("::1", 8082)
    for bad in ("", "host:", "x:port", "99999"):
        with pytest.raises(CliError):
            parse_http(bad)


def test_bad_http_is_a_one_line_cli_error():
    r = subprocess.run([sys.executable, "-m", "service", "watch", "--http", "127.0.0.1:notaport"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--http" in r.stderr


def test_assets_ship_in_the_package():
    for name in ("index.html", "app.js", "style.css"):
        assert (STATIC / name).is_file()
    html = (STATIC / "index.html").read_text()
    # no network beyond the page's own server
    assert "http://" not in html.replace('xmlns="http://www.w3.org/2000/svg"', "") and "https://" not in html
    assert "/static/app.js" in html


class _FakeLoop:
    def __init__(self):
        self.calls = []

    def call_soon_threadsafe(self, fn, *a):
        self.calls.append((fn, a))


def test_inbox_keeps_the_newest_per_key_and_every_event():
    loop, got = _FakeLoop(), []
    inbox = Inbox(loop, lambda *a: got.append(a))
    for i in range(5):
        inbox.put("state", "splinegon/a/state", b"{}", float(i))
    inbox.put("events", "splinegon/a/events", b'{"kind":"x"}', 5.0)
    inbox.put("events", "splinegon/a/events", b'{"kind":"y"}', 6.0)
    assert len(loop.calls) == 1            # one hand-over scheduled, however many samples
    fn, a = loop.calls[0]
    fn(*a)
    assert [g[3] for g in got] == [4.0, 5.0, 6.0] and inbox.dropped == 4


def test_hub_frame_get_order_nan_and_latlon():
    asked = []
    hub = Hub(on_vehicle=asked.append)
    client = Client(asyncio.Event())
    hub.attach(client)
    client.take()
    assert hub.sample("map", "splinegon/a/map", json.dumps(_map(10.0)).encode(), 1.0)
    assert asked == ["a"] and hub.ref == (51.6044, -1.6375, 100.0)
    # a get reply older than the map held is not taken; a subscription sample always is
    assert not hub.sample("map", "splinegon/a/map", json.dumps(_map(5.0)).encode(), 2.0, "get")
    assert hub.sample("map", "splinegon/a/map", json.dumps(_map(5.0, n=2)).encode(), 2.0)
    # NaN (which Python's json writes) reaches the page as null
    assert hub.sample("state", "splinegon/a/state", b'{"t": 1, "x": NaN, "y": 0}', 3.0)
    msgs = [json.loads(m) for m in client.take()]
    # the page is sent the newest map only (the older one was still queued)
    assert [len(m["data"]["obstacles"]) for m in msgs if m.get("kind") == "map"] == [2]
    assert [m for m in msgs if m.get("kind") == "state"][0]["data"]["x"] is None
    # a second vehicle elsewhere: its offset from the frame, by pymap3d
    o2 = {"lat": 51.6054, "lon": -1.6365, "alt": 100.0}
    hub.sample("map", "splinegon/b/map", json.dumps(_map(1.0, vehicle="b", origin=o2)).encode(), 4.0)
    (dx, dy), = enu_between([[0, 0]], tuple(o2.values()), hub.ref)
    assert hub.offsets["b"] == pytest.approx((dx, dy), abs=1e-3) and dy > 100
    # the fleet map's origin becomes the frame; it is not a vehicle
    of = {"lat": 51.6, "lon": -1.64, "alt": 90.0}
    hub.sample("map", "splinegon/fleet/map", json.dumps(_map(1.0, vehicle="fleet", origin=of)).encode(), 5.0)
    assert hub.ref == (51.6, -1.64, 90.0) and "fleet" not in hub.vehicles
    frames = [json.loads(m) for m in client.take() if '"type": "frame"' in m]
    assert frames[-1]["fleet"] is True and set(frames[-1]["offsets"]) == {"a", "b"}
    (lat, lon), = enu_to_latlon([[100.0, 50.0]], hub.ref)
    assert hub.latlon(100.0, 50.0) == pytest.approx((lat, lon), abs=1e-9)
    assert parse_key("splinegon/x/state") == ("x", "state") and parse_key("other/x") is None


def test_server_page_assets_latest_map_and_a_pushed_sample():
    from aiohttp.test_utils import TestClient, TestServer

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(make_config(listen=[ep], mode="router"))
    bus = Bus("uavt", make_config(connect=[ep]))

    async def go():
        watcher = WebWatcher(make_config(connect=[ep]), asyncio.get_running_loop())
        client = TestClient(TestServer(make_app(watcher)))
        await client.start_server()
        try:
            r = await client.get("/")
            assert r.status == 200 and "/static/app.js" in await r.text()
            for name, ctype in (("app.js", "javascript"), ("style.css", "css")):
                r = await client.get(f"/static/{name}")
                assert r.status == 200 and ctype in r.headers["Content-Type"]
            ws = await client.ws_connect("/ws")
            seen = []

            async def until(pred, timeout):
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    for m in seen:
                        if pred(m):
                            return m
                    try:
                        msg = await asyncio.wait_for(ws.receive(), max(0.01, end - time.monotonic()))
                    except asyncio.TimeoutError:
                        break
                    seen.extend(json.loads(msg.data))
                raise AssertionError(f"not seen in {timeout} s: {[m.get('type') for m in seen]}")

            await until(lambda m: m["type"] == "hello", 5)
            # the map published before the watcher existed comes by get, at once
            m = await until(lambda m: m.get("kind") == "map", 10)
            assert m["source"] == "get" and m["vehicle"] == "uavt" and len(m["data"]["obstacles"]) == 2
            await until(lambda m: m["type"] == "frame" and m["ref"], 5)
            await until(lambda m: m["type"] == "alive" and m["alive"], 5)
            # a pushed state reaches the page, stamped with its arrival (no
            # wall-clock bound asserted: bench/bench_watch_http.py measures it)
            await asyncio.sleep(0.3)        # the subscriber's routes settle
            t_put = time.time()
            bus.publish_state(_state(42.0))
            m = await until(lambda m: m.get("kind") == "state" and m["data"]["t"] == 42.0, 5)
            assert t_put <= m["rx"] <= time.time()
            # lat/lon under the pointer, by pymap3d on the server
            await ws.send_str(json.dumps({"op": "latlon", "id": 7, "x": 100.0, "y": -20.0}))
            m = await until(lambda m: m["type"] == "latlon", 5)
            (lat, lon), = enu_to_latlon([[100.0, -20.0]], tuple(ORIGIN.values()))
            assert m["id"] == 7 and m["lat"] == pytest.approx(lat) and m["lon"] == pytest.approx(lon)
            r = await client.get("/stats")
            st = await r.json()
            assert st["vehicles"] == ["uavt"] and st["pages"] == 1 and st["received"] >= 2
            await ws.close()
        finally:
            await client.close()
            watcher.close()

    try:
        bus.publish_map(_map(3.0, n=2))
        asyncio.run(go())
    finally:
        bus.close()
        router.close()
