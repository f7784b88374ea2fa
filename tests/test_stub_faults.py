"""The stub's faults must bite the way a real link and receiver do, and the stub must survive them.

Packet loss must not break a mission upload by the spec's retries; corrupted
bytes are counted and the stub keeps serving; GPS glitch/outage show in
GPS_RAW_INT; a link cut silences every link for its window; a reboot
restarts the clocks and keeps the mission; with signing on, unsigned writes
are refused.
"""

from __future__ import annotations

import os
import time

from pymavlink import mavutil

from stub_helpers import mavsdk_gcs, mission_items, running, same_items, world
from sitl_stub.world import Window

N_ITEMS = 300
LOSS_PCT = 20.0
#: a ground station's whole-upload retries (each MAVSDK attempt fails with p ~ 0.35 at 20% loss)
UPLOAD_ATTEMPTS = 8
M = mavutil.mavlink
#: sim s; at speedup 5 this leaves the MAVSDK upload before it over a second of wall time
REBOOT_AT = 8.0


def _connect(port, **kw):
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, **kw)
    assert m.wait_heartbeat(timeout=10) is not None
    return m


def test_300_item_upload_survives_20_percent_loss():
    """20% of messages lost in each direction.

    MAVSDK counts every re-request of an item against a small retry budget, so
    at this loss about a third of single 300-item uploads give up (measured in
    bench/bench_stub.py); a ground station then uploads again. The stub must
    keep the old mission through a failed attempt and end up exact.
    """
    from mavsdk.plugins.mission_raw import MissionRawError

    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm", packet_loss=LOSS_PCT), speedup=5, ardupilot_strict=False) as sim:
        before = sim.call(lambda ap: list(ap.missions[0]))
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}", timeout=20) as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            mr = MissionRaw(system)
            items = mission_items(sim, N_ITEMS)
            for attempt in range(UPLOAD_ATTEMPTS):
                try:
                    mr.upload_mission(items)
                    break
                except MissionRawError:
                    # a failed upload leaves the old mission intact (or, when only every copy
                    # of the final ACK was lost, the new one complete)
                    now = sim.call(lambda ap: list(ap.missions[0]))
                    assert now == before or [(s.x, s.y) for s in now] == [(i.x, i.y) for i in items]
            else:
                raise AssertionError(f"{UPLOAD_ATTEMPTS} uploads failed at {LOSS_PCT}% loss")
            stored = sim.call(lambda ap: ap.mission_items_for_download(0))
            assert len(stored) == N_ITEMS
            assert [(s.x, s.y, s.command) for s in stored] == [(i.x, i.y, i.command) for i in items]
            lk = sim.links[0]
            dropped = lk.stats["dropped_rx"], lk.stats["dropped_tx"]
            # the loss really happened, both ways, and the stub re-requested what it missed
            assert min(dropped) > 0 and sim.stats["upload_retries"] > 0
            # read it back on a clean link (MAVSDK's download retries at its own, slow pace)
            lk.loss = 0.0
            assert same_items(items, mr.download_mission()) == []


def test_corruption_is_counted_and_the_stub_keeps_serving():
    with running(world("calm", corruption=10.0), speedup=5) as sim:
        m = _connect(sim.ports[0], robust_parsing=True)
        try:
            # and garbage straight onto the wire
            m.write(os.urandom(2000) + b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00" + os.urandom(64))
            for _ in range(200):
                m.mav.heartbeat_send(6, 8, 0, 0, 0)
            got = 0
            deadline = time.monotonic() + 10
            while got < 5 and time.monotonic() < deadline:
                m.mav.mission_request_list_send(1, 1, 0)
                if m.recv_match(type="MISSION_COUNT", blocking=True, timeout=0.5) is not None:
                    got += 1
            assert got == 5
        finally:
            m.close()
        st = sim.stats
        assert st["bad_frames"] > 0
        # and a client sees the count in SYS_STATUS.errors_comm
        m = _connect(sim.ports[0], robust_parsing=True)
        try:
            ss = m.recv_match(type="SYS_STATUS", blocking=True, timeout=5)
            assert ss is not None and ss.errors_comm > 0
        finally:
            m.close()


def test_gps_glitch_and_outage_show_in_gps_raw_int():
    glitch = Window(4.0, 2.0, (200.0, 0.0))
    outage = Window(8.0, 2.0)
    w = world("calm", gps_glitch=glitch, gps_outage=outage)
    with running(w, speedup=10, keep_truth=True) as sim:
        m = _connect(sim.ports[0])
        try:
            seen = {"glitch": 0, "outage": 0, "normal": 0}
            deadline = time.monotonic() + 20
            while sim.t < 11.0 and time.monotonic() < deadline:
                g = m.recv_match(type="GPS_RAW_INT", blocking=True, timeout=1)
                if g is None:
                    continue
                t = g.time_usec / 1e6
                if outage.active(t):
                    assert g.fix_type < 2
                    seen["outage"] += 1
                    continue
                assert g.fix_type == 3
                x, y = sim.ap.to_enu(g.lat / 1e7, g.lon / 1e7)
                tt = min(sim.truth, key=lambda r: abs(r[0] - t))
                err = ((x - tt[1]) ** 2 + (y - tt[2]) ** 2) ** 0.5
                if glitch.active(t):
                    assert abs(err - 200.0) < 10.0
                    seen["glitch"] += 1
                elif t > 0.5:
                    assert err < 10.0
                    seen["normal"] += 1
            assert min(seen.values()) > 0, seen
        finally:
            m.close()


def test_link_cut_silences_then_resumes():
    cut = Window(5.0, 2.0)
    with running(world("calm", link_cut=cut), speedup=5) as sim:
        m = _connect(sim.ports[0])
        try:
            times = []
            deadline = time.monotonic() + 15
            while sim.t < 8.0 and time.monotonic() < deadline:
                a = m.recv_match(type="ATTITUDE", blocking=True, timeout=1)
                if a is not None:
                    times.append(a.time_boot_ms / 1000)
            assert times and any(t < cut.start for t in times) and any(t > cut.start + cut.duration for t in times)
            assert not any(cut.active(t) for t in times)
        finally:
            m.close()


def test_reboot_restarts_clocks_and_keeps_the_mission():
    w = world("calm")
    w = type(w)(**{**w.__dict__, "faults": type(w.faults)(reboot_at=REBOOT_AT, reboot_duration=1.0)})
    with running(w, speedup=5) as sim:
        with mavsdk_gcs(f"tcpout://127.0.0.1:{sim.ports[0]}") as (_, system):
            from mavsdk.plugins.mission_raw import MissionRaw
            items = mission_items(sim, 20)
            MissionRaw(system).upload_mission(items)
        assert sim.wait_sim_time(REBOOT_AT + 2.5, timeout=20)
        m = _connect(sim.ports[0])
        try:
            a = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
            # boot time restarted at the end of the reboot (sim t = REBOOT_AT + 1 s)
            assert a.time_boot_ms / 1000 < sim.t - REBOOT_AT
            m.mav.mission_request_list_send(1, 1, 0)
            assert m.recv_match(type="MISSION_COUNT", blocking=True, timeout=5).count == 20
        finally:
            m.close()
        assert sim.stats["reboots"] == 1


def test_signing_refuses_unsigned_writes(tmp_path):
    key = bytes(range(32))
    with running(world("calm"), speedup=5, signing_key=key) as sim:
        plain = _connect(sim.ports[0])
        try:
            plain.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 11, 0, 0, 0, 0, 0)
            assert plain.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
            plain.mav.mission_request_list_send(1, 1, 0)     # a read: still answered
            assert plain.recv_match(type="MISSION_COUNT", blocking=True, timeout=3) is not None
        finally:
            plain.close()
        assert sim.stats["rejected_unsigned"] >= 1
        signed = _connect(sim.ports[0])
        try:
            signed.setup_signing(key, sign_outgoing=True)
            signed.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 11, 0, 0, 0, 0, 0)
            ack = signed.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            hb = signed.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            assert hb.get_signed()
        finally:
            signed.close()
        assert sim.call(lambda ap: ap.mode) == 11
