"""MAVLink 2 signing end to end, against the SITL stub (issue 12, Security).

Why: ``serve --signing-key`` must sign every frame it sends, MAVSDK's mission
protocol and commands included, and a stub holding the key must take them;
with a wrong key or none the stub must refuse every write while the service
says why on its events key and keeps running. Everything here is real: the
stub's sockets on loopback, MAVSDK 4.x over the service's one pymavlink
link, ``splinegon serve`` as a subprocess, a zenoh subscriber on its events.

The figure (issue 12): "signed link: unsigned or wrongly signed writes
accepted by the stub" is counted by the stub itself, which checks the
signature of every write it takes once more, apart from pymavlink's parser
(``unsigned_writes_accepted``), and by what it did (uploads, mode, arming).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from service.bus import make_config, open_session
from service.link import MavLink
from service.missions import AUTOPILOT_ERRORS, MissionClient, RawItem
from service.signing import (SigningKeyError, Signer, read_signing_key, sign_frame, signature_valid)
from sitl_stub import sim as stub_sim
from sitl_stub.sim import UNSIGNED_READS, WRITE_MESSAGES, Simulator

from conftest import free_port, wait_listening
from stub_helpers import world

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(1, 33))
WRONG = bytes(range(2, 34))
#: wall s allowed for an autopilot to be found / an event to arrive on loopback
WAIT_S = 20.0
#: sim/wall of the stub here: fast, and light on a shared 2-core machine
SPEEDUP = 10.0
#: wall s one write through MAVSDK is given here (a refused one then counts as failed)
OP_TIMEOUT_S = 8.0
#: refused writes summed over every wrong-key and no-key run of this module (the figure)
ACCEPTED_BAD = {"writes": 0, "runs": 0}


def _stub(key=KEY, **kw):
    """A stub holding ``key`` on one ephemeral tcpin port: lenient (full-rate streams
    from the start, so a refused stream request changes nothing), on the ground disarmed."""
    kw.setdefault("armed", False)
    return Simulator(world("calm"), speedup=SPEEDUP, endpoints=["tcpin:127.0.0.1:0"], signing_key=key,
                     ardupilot_strict=False, **kw).start()


def _items(n, lat0=47.3977, lon0=8.5456):
    return [RawItem(i, 6, 16, 1 if i == 0 else 0, 1, 0.0, 0.0, 0.0, float("nan"),
                    int(round((lat0 + 1e-4 * i) * 1e7)), int(round(lon0 * 1e7)), 80.0 + i)
            for i in range(n)]


def _fence():
    return [[(47.401, 8.545), (47.401, 8.547), (47.402, 8.547), (47.402, 8.545)]]


# -- the key file and the signature ---------------------------------------------


def test_one_key_reader_for_the_service_and_the_stub(tmp_path):
    assert stub_sim.read_signing_key is read_signing_key
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex() + "\n")
    assert read_signing_key(hexfile) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("  correct horse battery staple\n")
    assert read_signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    raw = tmp_path / "raw.key"
    raw.write_bytes(b"\xff" * 32)
    assert read_signing_key(raw) == b"\xff" * 32
    bad = {"missing.key": None, "empty.key": "  \n", "nothex.key": "g" * 64, "zero.key": "0" * 64}
    for name, text in bad.items():
        p = tmp_path / name
        if text is not None:
            p.write_text(text)
        with pytest.raises(SigningKeyError, match=name):
            read_signing_key(p)


def test_frames_are_signed_byte_for_byte_as_pymavlink_signs_them():
    # pymavlink packs and signs at one timestamp; ours signs pymavlink's unsigned frame
    plain_enc = mav2.MAVLink(None, srcSystem=245, srcComponent=191)
    signed_enc = mav2.MAVLink(None, srcSystem=245, srcComponent=191)
    signed_enc.signing.secret_key, signed_enc.signing.sign_outgoing = KEY, True
    signed_enc.signing.link_id, signed_enc.signing.timestamp = 3, 123456789
    args = (1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    plain = plain_enc.command_long_encode(*args).pack(plain_enc)
    signed = signed_enc.command_long_encode(*args).pack(signed_enc)
    assert sign_frame(plain, KEY, 3, 123456789) == signed
    assert signature_valid(signed, KEY) and not signature_valid(signed, WRONG) and not signature_valid(plain, KEY)
    # a MAVLink 1 frame becomes a signed MAVLink 2 frame with its sequence and ids
    enc1 = mav1.MAVLink(None, srcSystem=245, srcComponent=191)
    enc1.seq = 9
    v2 = sign_frame(enc1.heartbeat_encode(6, 8, 0, 0, 4).pack(enc1), KEY, 0, 5)
    dec = mav2.MAVLink(None)
    dec.signing.secret_key = KEY
    (hb,) = dec.parse_buffer(v2)
    assert hb.get_type() == "HEARTBEAT" and hb.get_signed() and hb.get_seq() == 9
    assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type) == (245, 191, 6)
    # a byte stream cut anywhere: whole frames out, on rising timestamps
    s = Signer(KEY)
    out = s.sign_stream(plain[:5]) + s.sign_stream(plain[5:] + plain + plain[:3]) + s.sign_stream(plain[3:])
    dec = mav2.MAVLink(None)
    dec.signing.secret_key = KEY
    assert len(dec.parse_buffer(out)) == 3 and dec.signing.goodsig_count == 3 and dec.signing.badsig_count == 0


def test_every_write_mavsdk_makes_is_a_listed_write():
    assert not UNSIGNED_READS & WRITE_MESSAGES
    for name in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
                 "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "FENCE_POINT", "SETUP_SIGNING"):
        assert name in WRITE_MESSAGES


# -- the service's link against the stub ---------------------------------------------


class TapStub(Simulator):
    """The stub, noting the type of every message it takes (a tap, not a mock)."""

    seen: set
    parsers: list

    def setup_parser_signing(self, parser):
        self.parsers.append(parser)
        super().setup_parser_signing(parser)

    def handle(self, link, m):
        self.seen.add(m.get_type())
        super().handle(link, m)


async def _writes(client, refused: bool):
    """The writes the service makes through MAVSDK; name -> None or the error.

    Where they are refused, set-current and the fence are left out: MAVSDK
    4.1 waits for ever on those (service.missions bounds the service's own
    calls, but the blocked MAVSDK thread stays), so a plain pymavlink client
    sends them instead (:func:`_raw_writes`)."""
    ops = [("clear", lambda: client.mission.clear_mission()),
           ("upload", lambda: client.upload(_items(6)))]
    if not refused:
        ops += [("set_current", lambda: client.set_current(2)),
                ("fence", lambda: client.upload_fences(_fence()))]
    ops += [("arm", client.arm), ("auto", client.start_mission)]
    out = {}
    for name, op in ops:
        try:
            await asyncio.wait_for(op(), OP_TIMEOUT_S)
            out[name] = None
        except AUTOPILOT_ERRORS as exc:
            out[name] = str(exc).split(";")[0] or type(exc).__name__
    return out


def _raw_writes(port, key) -> dict:
    """Set-current (both ways), fence upload and clear, mode, parameter from a plain
    pymavlink client signing with ``key`` (or not); name -> the stub's answer or None."""
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=246, source_component=190)
    try:
        if key is not None:
            c.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *a: True)
        c.wait_heartbeat(timeout=WAIT_S)
        m = c.mav
        sends = {
            "MISSION_SET_CURRENT": lambda: m.mission_set_current_send(1, 1, 2),
            "DO_SET_MISSION_CURRENT": lambda: m.command_long_send(1, 1, 224, 0, 2, 0, 0, 0, 0, 0, 0),
            "fence MISSION_COUNT": lambda: m.mission_count_send(1, 1, 4, 1),
            "fence MISSION_CLEAR_ALL": lambda: m.mission_clear_all_send(1, 1, 1),
            "SET_MODE": lambda: m.set_mode_send(1, 1, 10),
            "PARAM_SET": lambda: m.param_set_send(1, 1, b"WP_RADIUS", 55.0, 9),
        }
        out = {}
        for name, send in sends.items():
            send()
            out[name] = c.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
                                           "COMMAND_ACK", "PARAM_VALUE"], blocking=True, timeout=1.0)
        return out
    finally:
        c.close()


def _link_run(sim, key, refused=False):
    async def main():
        link = MavLink(f"tcp:127.0.0.1:{sim.ports[0]}", signing_key=key)
        await link.start()
        try:
            info = await link.wait_heartbeat(WAIT_S)
            client = MissionClient(await link.autopilot(WAIT_S), info)
            results = await _writes(client, refused)
            return results, link.stats.as_dict(), link.signing_problem(), link.signer
        finally:
            await link.close()
    return asyncio.run(main())


def test_signed_link_every_frame_verifies_and_every_write_is_taken():
    sim = TapStub(world("calm"), speedup=SPEEDUP, endpoints=["tcpin:127.0.0.1:0"], signing_key=KEY,
                  ardupilot_strict=False, armed=False)
    sim.seen, sim.parsers = set(), []
    sim.start()
    try:
        results, stats, problem, signer = _link_run(sim, KEY)
        st = sim.stats
        mode, armed = sim.call(lambda ap: (ap.mode, ap.navigator.armed))
        parsers = [p.signing for p in sim.parsers]
    finally:
        sim.stop()
    assert results == {k: None for k in results}, results
    assert int(mode) == 10 and armed
    assert st["uploads"] >= 1 and st["rejected_unsigned"] == 0 and st["unsigned_writes_accepted"] == 0
    assert st["signed_writes"] >= 20
    # every frame of the service (MAVSDK's and pymavlink's) verified at the stub
    assert parsers and all(p.goodsig_count > 0 and p.badsig_count == 0 and p.unsigned_count == 0 for p in parsers)
    assert stats["signed_out"] >= 20 and signer.frames_unsignable == 0
    assert stats["signatures_good"] == stats["messages"] and stats["signatures_bad"] == 0
    assert problem is None
    # what MAVSDK sent for those writes is on the stub's list of writes
    assert sim.seen - UNSIGNED_READS <= WRITE_MESSAGES, sim.seen - UNSIGNED_READS - WRITE_MESSAGES
    assert {"MISSION_COUNT", "MISSION_ITEM_INT", "COMMAND_LONG"} <= sim.seen


@pytest.mark.parametrize("key", [WRONG, None], ids=["wrong-key", "no-key"])
def test_wrongly_signed_or_unsigned_link_has_every_write_refused(key):
    sim = _stub()
    try:
        before = sim.call(lambda ap: (len(ap.missions.mission.items), int(ap.mode), ap.navigator.armed))
        t0 = time.monotonic()
        results, stats, problem, _signer = _link_run(sim, key, refused=True)
        raw = _raw_writes(sim.ports[0], key)
        wall = time.monotonic() - t0
        after = sim.call(lambda ap: (len(ap.missions.mission.items), int(ap.mode), ap.navigator.armed))
        st = sim.stats
    finally:
        sim.stop()
    assert all(err is not None for err in results.values()), results
    assert all(answer is None for answer in raw.values()), raw
    assert after == before
    accepted = st["signed_writes"] + st["unsigned_writes_accepted"]
    ACCEPTED_BAD["writes"] += accepted
    ACCEPTED_BAD["runs"] += 1
    print(f"\n{'wrong key' if key else 'no key'}: {st['rejected_unsigned']} writes refused, {accepted} "
          f"accepted, uploads {st['uploads']}, {wall:.1f} s wall")
    assert accepted == 0 and st["uploads"] == 0 and st["rejected_unsigned"] >= len(results) + len(raw)
    assert stats["signed_in"] == stats["messages"]  # the stub signs all it sends
    assert problem is not None and "sign" in problem
    assert ("another key" in problem) if key else ("no --signing-key" in problem)


def test_a_stalled_or_reconnected_link_keeps_its_timestamps_rising():
    """Two links in a row with one signer state (a reconnect): the stub takes the second."""
    sim = _stub()
    try:
        for _ in range(2):
            results, _stats, _p, _s = _link_run(sim, KEY)
            assert results["upload"] is None
        st = sim.stats
    finally:
        sim.stop()
    assert st["rejected_unsigned"] == 0 and st["unsigned_writes_accepted"] == 0


# -- splinegon serve against the stub: the refusal on the events key ----------------------


def _serve(port, zep, key_file, tmp_path, vehicle):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "service", "serve", "--mavlink", f"tcp:127.0.0.1:{port}",
           "--zenoh-listen", zep, "--vehicle", vehicle, "--state-dir", str(tmp_path / "state")]
    if key_file:
        cmd += ["--signing-key", str(key_file)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "serve.err", "w"),
                            env=env)


@pytest.mark.parametrize("which", ["right", "wrong", "none"])
def test_serve_signs_or_reports_the_refusal_and_runs_on(which, tmp_path):
    key_file = None
    if which != "none":
        key_file = tmp_path / "k.key"
        key_file.write_text((KEY if which == "right" else WRONG).hex())
    sim = _stub(armed=True)      # airborne, loitering: the service uploads its route at once
    zp = free_port()
    zep = f"tcp/127.0.0.1:{zp}"
    vehicle = f"uavsig{which}"
    serve = _serve(sim.ports[0], zep, key_file, tmp_path, vehicle)
    watcher = None
    seen = []
    try:
        wait_listening(zp, timeout=WAIT_S, proc=serve)
        watcher = open_session(make_config(connect=[zep]))
        sub = watcher.declare_subscriber(f"splinegon/{vehicle}/events", zenoh.handlers.RingChannel(1024))
        want = "replan" if which == "right" else "link_refused"
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(e["kind"] == want for e in seen):
            while (s := sub.try_recv()) is not None:
                seen.append(json.loads(s.payload.to_bytes()))
            assert serve.poll() is None, (tmp_path / "serve.err").read_text()[-2000:]
            time.sleep(0.1)
        kinds = [e["kind"] for e in seen]
        assert want in kinds, (kinds, (tmp_path / "serve.err").read_text()[-2000:])
        time.sleep(2.0)
        assert serve.poll() is None, "serve keeps running after the refusal"
        st = sim.stats
    finally:
        if serve.poll() is None:
            serve.send_signal(signal.SIGINT)
            try:
                serve.wait(20)
            except subprocess.TimeoutExpired:
                serve.kill()
                serve.wait(5)
        if watcher is not None:
            watcher.close()
        sim.stop()
    if which == "right":
        assert st["uploads"] >= 1 and st["signed_writes"] > 0
        assert st["rejected_unsigned"] == 0 and st["unsigned_writes_accepted"] == 0
        assert "link_refused" not in kinds
        return
    ev = next(e for e in seen if e["kind"] == "link_refused")
    assert "sign" in ev["reason"] and ev["op"] and "t" in ev
    accepted = st["signed_writes"] + st["unsigned_writes_accepted"]
    ACCEPTED_BAD["writes"] += accepted
    ACCEPTED_BAD["runs"] += 1
    print(f"\nserve, {which if key_file else 'no'} key: {st['rejected_unsigned']} writes refused, {accepted} accepted; "
          f"event: {ev['op']}: {ev['reason']}")
    assert accepted == 0 and st["uploads"] == 0 and st["rejected_unsigned"] > 0


def test_figure_unsigned_or_wrongly_signed_writes_accepted():
    """The issue's figure, over every wrong-key and no-key run above (run in this module's order)."""
    if not ACCEPTED_BAD["runs"]:
        pytest.skip("the refusal tests did not run in this session")
    print(f"\nsigned link: unsigned or wrongly signed writes accepted by the stub: {ACCEPTED_BAD['writes']} "
          f"(over {ACCEPTED_BAD['runs']} runs)")
    assert ACCEPTED_BAD["writes"] == 0


# -- a bad key file at the command line -------------------------------------------------------


@pytest.mark.parametrize("command", ["serve", "demo", "sitl"])
def test_a_bad_key_file_is_a_one_line_error(command, tmp_path):
    bad = tmp_path / "bad.key"
    bad.write_text("0123456789abcdefXX" + "0" * 46)   # 64 characters, not all hex
    args = {"serve": ["--mavlink", f"tcp:127.0.0.1:{free_port()}"],
            "demo": ["--out", str(tmp_path / "out")],
            "sitl": ["--world", str(ROOT / "sitl_stub" / "worlds" / "calm.toml")]}[command]
    for key in (bad, tmp_path / "missing.key"):
        r = subprocess.run([sys.executable, "-m", "service", command, *args, "--signing-key", str(key)],
                           capture_output=True, text=True, timeout=60,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
        lines = [x for x in r.stderr.strip().splitlines() if x.strip()]
        assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr)
        assert lines[0].startswith(f"splinegon {command}: error: --signing-key") and key.name in lines[0]
    assert not (tmp_path / "out").exists()     # nothing half-written
