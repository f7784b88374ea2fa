"""The service's zenoh side works with a real second session through a real router:
map updates arrive, a late joiner gets the latest map by ``get``, the liveliness
token is visible, a router restart is survived, and bad configs are one-line
errors.

The router runs in this process on an ephemeral loopback port; multicast
scouting is off so that nothing else on the machine joins in.
"""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from service.bus import Bus, make_config, open_session
from service.errors import CliError

from conftest import free_port

#: s wall allowed for zenoh to deliver or reconnect on loopback
WAIT_S = 10.0


def _router(port):
    cfg = make_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router")
    return open_session(cfg)


def _client(port, mode="peer"):
    return open_session(make_config(connect=[f"tcp/127.0.0.1:{port}"], mode=mode))


def _recv(sub, timeout=WAIT_S):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.01)
    return None


def _get_map(session, key, timeout=WAIT_S):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        time.sleep(0.1)
    return None


def _wait_subscribed(bus, sub, probe):
    """Publish ``probe`` events until the subscriber has one: zenoh routes need a moment."""
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        bus.publish_event(probe)
        if sub.try_recv() is not None:
            return True
        time.sleep(0.05)
    return False


def test_map_updates_latest_by_get_and_liveliness():
    port = free_port()
    router = _router(port)
    bus = Bus("uavt", make_config(connect=[f"tcp/127.0.0.1:{port}"]))
    watcher = _client(port)
    try:
        ev = watcher.declare_subscriber("splinegon/uavt/events", zenoh.handlers.RingChannel(8))
        sub = watcher.declare_subscriber("splinegon/uavt/map", zenoh.handlers.RingChannel(8))
        assert _wait_subscribed(bus, ev, {"t": 0.0, "kind": "probe"})
        doc = {"schema": "splinegon.map/1", "vehicle": "uavt", "t": 1.5, "obstacles": [{"id": 1, "bound_m": float("nan")}]}
        bus.publish_map(doc)
        s = _recv(sub)
        assert s is not None and str(s.encoding).startswith("application/json")
        got = json.loads(s.payload.to_bytes())
        assert got["t"] == 1.5 and got["obstacles"][0]["bound_m"] is None  # NaN is not JSON
        doc2 = dict(doc, t=2.5)
        bus.publish_map(doc2)
        # a late joiner in its own session
        late = _client(port)
        try:
            latest = _get_map(late, "splinegon/uavt/map")
            assert latest is not None and latest["t"] == 2.5
            alive = [r.ok.key_expr for r in late.liveliness().get("splinegon/uavt/alive", timeout=2.0)
                     if r.ok is not None]
            assert [str(k) for k in alive] == ["splinegon/uavt/alive"]
        finally:
            late.close()
    finally:
        watcher.close()
        bus.close()
        router.close()


def test_survives_router_restart():
    port = free_port()
    router = _router(port)
    bus = Bus("uavr", make_config(connect=[f"tcp/127.0.0.1:{port}"]))
    watcher = _client(port)
    try:
        sub = watcher.declare_subscriber("splinegon/uavr/events", zenoh.handlers.RingChannel(64))
        assert _wait_subscribed(bus, sub, {"t": 0.0, "kind": "before"})
        router.close()
        t0 = time.monotonic()
        for i in range(200):  # nothing listens: every put must return at once
            bus.publish_state({"t": float(i)})
        blocked = time.monotonic() - t0
        router = _router(port)
        assert _wait_subscribed(bus, sub, {"t": 1.0, "kind": "after"})
        bus.publish_map({"t": 9.0, "obstacles": []})
        assert _get_map(watcher, "splinegon/uavr/map")["t"] == 9.0
        assert bus.published["state"] == 200
        # generous: 200 puts with no router must not have waited on the network
        assert blocked < 0.5 * WAIT_S
    finally:
        watcher.close()
        bus.close()
        router.close()


def test_service_starts_while_router_is_down():
    port = free_port()
    bus = Bus("uavd", make_config(connect=[f"tcp/127.0.0.1:{port}"]))
    router = None
    try:
        bus.publish_map({"t": 3.0, "obstacles": []})
        router = _router(port)
        watcher = _client(port)
        try:
            assert _get_map(watcher, "splinegon/uavd/map")["t"] == 3.0
        finally:
            watcher.close()
    finally:
        bus.close()
        if router is not None:
            router.close()


def test_bad_configs_are_cli_errors(tmp_path):
    with pytest.raises(CliError, match="no such file"):
        make_config(config_file=str(tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', connect: { endpoints: [ }")
    with pytest.raises(CliError, match="bad.json5"):
        make_config(config_file=str(bad))
    wrong = tmp_path / "wrong.json5"
    wrong.write_text("{ mode: 'nonsense' }")
    with pytest.raises(CliError):
        open_session(make_config(config_file=str(wrong)))
    with pytest.raises(CliError):
        open_session(make_config(listen=["nosuchproto/127.0.0.1:1"]))


def test_config_file_is_used(tmp_path):
    port = free_port()
    cfg = tmp_path / "z.json5"
    cfg.write_text("{\n  // a JSON5 comment\n  mode: 'router',\n"
                   f"  listen: {{ endpoints: ['tcp/127.0.0.1:{port}'] }},\n"
                   "  scouting: { multicast: { enabled: false } },\n}\n")
    router = open_session(make_config(config_file=str(cfg)))
    try:
        bus = Bus("uavc", make_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            bus.publish_map({"t": 4.0, "obstacles": []})
            s = _client(port)
            try:
                assert _get_map(s, "splinegon/uavc/map")["t"] == 4.0
            finally:
                s.close()
        finally:
            bus.close()
    finally:
        router.close()
