"""zenoh over TLS with mutual authentication, and the ground router's access
control, with the configurations deploy/zenoh ships (issue 12, Security).

Why: a vehicle's map steers other vehicles and is what the ground station
sees; on a shared network nobody without a certificate from the fleet's CA may
join, and a ground station may read every vehicle's keys but forge none.

Real zenoh sessions only: the router is deploy/zenoh/router-tls.json5 opened in
this process on an ephemeral loopback port, the vehicle side is the service's
own :class:`service.bus.Bus` with vehicle-tls.json5, ground clients are
ground-tls.json5 sessions and ``splinegon watch`` processes. Only endpoints and
certificate paths are rewritten (tests/zenoh_tls.py); the certificates are
generated per test into a temporary directory. ``splinegon serve`` itself over
mTLS, against the stub, is in tests/test_deploy.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import zenoh

from service.bus import Bus

from conftest import free_port
from zenoh_tls import load, make_pki, shipped, tls_paths

#: s wall for a sample, a reply or a handshake on loopback
WAIT_S = 10.0
#: s wall a denied sample is waited for after a later allowed one has arrived
QUIET_S = 0.5


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"), clients=("ground", "uav1"))


@pytest.fixture(scope="module")
def rogue(tmp_path_factory):
    """Another CA's material: same common names, not the fleet's CA."""
    return make_pki(tmp_path_factory.mktemp("rogue"), clients=("ground", "uav1"), ca_cn="rogue CA")


@pytest.fixture
def router(pki, tmp_path):
    """router-tls.json5 as shipped (mTLS, access control) on tls/127.0.0.1:<free>."""
    ep = f"tls/127.0.0.1:{free_port()}"
    path = shipped("router-tls.json5", tmp_path, listen=ep, tls=tls_paths(pki, router=True))
    session = zenoh.open(load(path))
    yield ep, path
    session.close()


def _ground(ep, pki, tmp_path, cn="ground"):
    return zenoh.open(load(shipped("ground-tls.json5", tmp_path, connect=ep, tls=tls_paths(pki, cn))))


def _vehicle_cfg(ep, pki, tmp_path, cn="uav1"):
    return load(shipped("vehicle-tls.json5", tmp_path, connect=ep, tls=tls_paths(pki, cn)))


def _recv(sub, pred=lambda s: True, timeout=WAIT_S):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = sub.try_recv()
        if s is not None and pred(s):
            return s
        if s is None:
            time.sleep(0.01)
    return None


def _drain(sub) -> list:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(json.loads(s.payload.to_bytes()))
    return out


def _until_received(put, sub, what, timeout=WAIT_S):
    """Call ``put()`` until ``sub`` has a sample (zenoh routes take a moment to form)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        put()
        if _recv(sub, timeout=0.1) is not None:
            return
    raise AssertionError(f"{what}: nothing received within {timeout} s")


def _wait(pred, what, timeout=WAIT_S):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.02)


def _gets(session, key) -> list:
    """Every queryable's answer (not only the best-matching one, unconsolidated)."""
    replies = session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=2.0)
    return [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def test_mtls_vehicle_to_ground_allowed(router, pki, tmp_path):
    """CN=uav1 publishes its map and state, CN=ground receives both, gets the
    latest map, sees the liveliness token; ``splinegon watch`` does the same
    from its own process."""
    ep, _ = router
    bus = Bus("uav1", _vehicle_cfg(ep, pki, tmp_path))
    ground = _ground(ep, pki, tmp_path)
    watch = None
    try:
        maps = ground.declare_subscriber("splinegon/uav1/map", zenoh.handlers.RingChannel(16))
        state = ground.declare_subscriber("splinegon/uav1/state", zenoh.handlers.RingChannel(16))
        _until_received(lambda: bus.publish_state({"t": 0.0, "x": 1.0}), state, "state over mTLS")
        bus.publish_map({"schema": "splinegon.map/1", "vehicle": "uav1", "t": 1.0, "obstacles": []})
        s = _recv(maps)
        assert s is not None and json.loads(s.payload.to_bytes())["t"] == 1.0
        assert _gets(ground, "splinegon/uav1/map") == [json.loads(bus._latest_map)]
        alive = [str(r.ok.key_expr) for r in ground.liveliness().get("splinegon/**", timeout=2.0) if r.ok]
        assert alive == ["splinegon/uav1/alive"]
        # the CLI subscriber, over the same shipped ground config
        watch = subprocess.run(
            [sys.executable, "-m", "service", "watch", "--zenoh-config", str(tmp_path / "ground-tls.json5"),
             "--vehicle", "uav1", "--json", "--count", "1", "--duration", "0.1"],
            capture_output=True, text=True, timeout=60)
        lines = [json.loads(x) for x in watch.stdout.splitlines() if x.strip()]
        assert lines and lines[0]["source"] == "latest" and lines[0]["map"]["t"] == 1.0, watch.stderr
    finally:
        bus.close()
        ground.close()


def _no_cert(tmp_path, ep, pki):
    """ground-tls.json5 without its client certificate: trusts the CA, presents nothing."""
    p = shipped("ground-tls.json5", tmp_path, connect=ep, tls={"root_ca_certificate": pki.ca})
    text = p.read_text()
    for key in ("connect_certificate", "connect_private_key"):
        text = "\n".join(x for x in text.splitlines() if key not in x)
    p.write_text(text.replace("enable_mtls: true", "enable_mtls: false"))
    return p


def test_without_certificate_or_right_ca_no_session(router, pki, rogue, tmp_path):
    """A client without a certificate, one that does not trust the router's CA,
    and one whose certificate another CA signed cannot open a session; the
    ``splinegon watch`` without a certificate ends with a one-line error, exit 2."""
    ep, _ = router
    cases = {
        "no client certificate": _no_cert(tmp_path / "a", ep, pki),
        "the rogue CA trusted": shipped("ground-tls.json5", tmp_path / "b", connect=ep,
                                        tls={**tls_paths(pki, "ground"), "root_ca_certificate": rogue.ca}),
        "a rogue-CA certificate": shipped("ground-tls.json5", tmp_path / "c", connect=ep,
                                          tls={**tls_paths(rogue, "ground"), "root_ca_certificate": pki.ca}),
    }
    for what, path in cases.items():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(load(path)).close()
            pytest.fail(f"{what}: session opened")
    r = subprocess.run([sys.executable, "-m", "service", "watch", "--zenoh-config", str(cases["no client certificate"])],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cannot open zenoh session" in r.stderr
    # the control: the shipped file with the right material connects
    _ground(ep, pki, tmp_path / "d").close()


@pytest.fixture(params=["rogue CA trusted", "rogue certificate"])
def rogue_vehicle_cfg(request, router, pki, rogue, tmp_path):
    ep, _ = router
    tls = ({**tls_paths(pki, "uav1"), "root_ca_certificate": rogue.ca} if request.param == "rogue CA trusted"
           else {**tls_paths(rogue, "uav1"), "root_ca_certificate": pki.ca})
    return load(shipped("vehicle-tls.json5", tmp_path, connect=ep, tls=tls))


def test_peer_with_wrong_ca_gets_no_samples(router, pki, rogue_vehicle_cfg, tmp_path):
    """A peer (vehicle-tls.json5 keeps retrying and never exits) whose
    certificates do not match the fleet's CA opens a session that reaches no
    router and receives nothing, while a certified subscriber beside it does."""
    ep, _ = router
    bus = Bus("uav1", _vehicle_cfg(ep, pki, tmp_path / "v"))
    ground = _ground(ep, pki, tmp_path)
    outsider = zenoh.open(rogue_vehicle_cfg)
    try:
        ok = ground.declare_subscriber("splinegon/uav1/state", zenoh.handlers.RingChannel(64))
        bad = outsider.declare_subscriber("splinegon/uav1/state", zenoh.handlers.RingChannel(64))
        _until_received(lambda: bus.publish_state({"t": 0.0}), ok, "certified subscriber")
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            bus.publish_state({"t": 1.0})
            time.sleep(0.05)
        assert _drain(ok) and _drain(bad) == []
        assert list(outsider.info.routers_zid()) == [] and list(outsider.info.peers_zid()) == []
    finally:
        outsider.close()
        bus.close()
        ground.close()


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "control-acl-off"])
def test_acl_ground_reads_but_cannot_write_vehicle_keys(acl, pki, tmp_path):
    """CN=ground's put, delete, liveliness token and answering queryable on
    splinegon/uav1/... never reach another subscriber or querier, while the
    vehicle's own do; CN=uav1 cannot write on another vehicle's keys. The
    control run (access control switched off in an otherwise identical router)
    shows the forged put would have arrived."""
    ep = f"tls/127.0.0.1:{free_port()}"
    path = shipped("router-tls.json5", tmp_path, listen=ep, tls=tls_paths(pki, router=True))
    cfg = load(path)
    if not acl:
        cfg.insert_json5("access_control/enabled", "false")
    router = zenoh.open(cfg)
    bus = Bus("uav1", _vehicle_cfg(ep, pki, tmp_path))
    forger = _ground(ep, pki, tmp_path)
    reader = _ground(ep, pki, tmp_path)
    try:
        sub = reader.declare_subscriber("splinegon/**", zenoh.handlers.RingChannel(256))
        own = bus.session.declare_subscriber("splinegon/uav1/map", zenoh.handlers.RingChannel(64))
        _until_received(lambda: bus.publish_event({"t": 0.0, "kind": "probe"}), sub, "vehicle event")
        bus.publish_map({"t": 1.0, "who": "vehicle"})
        assert _recv(own, timeout=WAIT_S) is not None  # the vehicle hears its own map...
        _drain(own)
        forged = json.dumps({"t": 9.0, "who": "forged"})
        spoof = forger.declare_queryable("splinegon/uav1/map",
                                         lambda q: q.reply("splinegon/uav1/map", forged))
        token = forger.liveliness().declare_token("splinegon/uav2/alive")
        # the forger's writes first, once it knows of the subscribers (the router
        # tells it either way), then the vehicle's marker through the same router
        pubs = [forger.declare_publisher(f"splinegon/uav1/{k}") for k in ("map", "state", "mission")]
        pubs.append(bus.session.declare_publisher("splinegon/uav2/map"))
        _wait(lambda: all(p.matching_status.matching for p in pubs), "publishers matched")
        for _ in range(5):
            pubs[0].put(forged)
            pubs[1].put(forged)
            pubs[2].delete()
            pubs[3].put(json.dumps({"who": "uav1 as uav2"}))
            time.sleep(0.05)
        bus.publish_map({"t": 2.0, "who": "vehicle"})
        seen = []  # every sample the reader gets, until the marker and QUIET_S after it
        end, quiet = time.monotonic() + WAIT_S, None
        while time.monotonic() < (quiet or end):
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)
                continue
            seen.append((str(s.key_expr), str(s.kind), s.payload.to_bytes()))
            if quiet is None and b'"t":2.0' in seen[-1][2]:
                quiet = time.monotonic() + QUIET_S
        assert quiet is not None, "the vehicle's marker never arrived"
        heard = _drain(own)
        answers = _gets(reader, "splinegon/uav1/map")
        alive = sorted(str(r.ok.key_expr) for r in reader.liveliness().get("splinegon/**", timeout=2.0) if r.ok)
        forged_seen = [x for x in seen if b"forged" in x[2] or "DELETE" in x[1] or x[0] == "splinegon/uav2/map"]
        if acl:
            assert forged_seen == [], forged_seen
            assert all(m.get("who") == "vehicle" for m in heard), heard
            assert answers == [{"t": 2.0, "who": "vehicle"}]
            assert alive == ["splinegon/uav1/alive"]
        else:
            # the same writes without access control: they would have arrived
            assert any(k == "splinegon/uav1/map" and b"forged" in p for k, _kind, p in forged_seen)
            assert {"t": 9.0, "who": "forged"} in heard
            assert {"t": 9.0, "who": "forged"} in answers and "splinegon/uav2/alive" in alive
        spoof.undeclare()
        token.undeclare()
        for p in pubs:
            p.undeclare()
    finally:
        bus.close()
        forger.close()
        reader.close()
        router.close()
