"""MAVLink 2 signing against the real ArduPlane SITL (issue 12, Security).

Why: the stub's signing is ours; ArduPlane's is the one a vehicle flies with.
The service's link installs the key with SETUP_SIGNING (``serve
--setup-signing``), then flies signed: its stream requests, the bring-up
mission through MAVSDK, ARM and AUTO, until the aircraft climbs. A plain
pymavlink client (unsigned) and one signing with another key, both on
another port, then try to write a mission, clear it and change the mode:
ArduPlane itself refuses every one (no MISSION_REQUEST, no ACK, the mission
and mode unchanged), while their reads of its (signed) telemetry go on.

ArduPilot's rules, from its GCS_Signing.cpp: once a key is stored (in its
storage, so it survives a reboot; ``-w`` wipes it) every port signs what it
sends and refuses unsigned or wrongly signed frames except RADIO_STATUS and
RADIO, and except on SERIAL0 (taken as the secure USB port): the clients
here use SERIAL1 and SERIAL2.

Skips, with the reason, where ../shared/ardupilot/arduplane is absent.
"""

from __future__ import annotations

import asyncio
import time

import pytest

from autopilot_sitl import ArduPlane, find_arduplane
from service.bringup import get_airborne
from service.link import MavLink
from service.missions import MissionClient
from service.streams import request_streams

BINARY, WHY = find_arduplane()
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(BINARY is None, reason=WHY)]

KEY = bytes(range(101, 133))
WRONG = bytes(range(1, 33))
#: sim/wall: the arming delay (20-25 sim s) and the climb pass in a few wall s
SPEEDUP = 20.0
#: the bring-up climbs to this, m above home
ALTITUDE = 60.0
HOME = (47.3977, 8.5456, 488.0, 0.0)
WAIT_S = 30.0


def _foreign_writes(port: int, key, control: bool = False) -> dict:
    """A pymavlink client on ``port`` (signing with ``key``, or unsigned) tries a
    command, a 3-item mission upload, a mission clear and MANUAL mode; what came
    back (``control``: the command only, before the key is set: answered)."""
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250, source_component=190)
    try:
        if key is not None:
            c.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *a: True)
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S)
        assert hb is not None, "no heartbeat on the foreign client's port"
        out = {"reads_signed": bool(hb.get_header().incompat_flags & 1)}
        m = c.mav
        m.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)   # REQUEST_MESSAGE AUTOPILOT_VERSION
        out["command"] = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0)
        if control:
            return out
        m.mission_count_send(1, 1, 3, 0)
        out["upload"] = c.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"],
                                     blocking=True, timeout=3.0)
        m.mission_clear_all_send(1, 1, 0)
        out["clear"] = c.recv_match(type="MISSION_ACK", blocking=True, timeout=3.0)
        m.command_long_send(1, 1, 176, 0, 1, 0, 0, 0, 0, 0, 0)     # DO_SET_MODE MANUAL
        out["mode"] = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0)
        out["still_reads"] = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
        return out
    finally:
        c.close()


def test_setup_signing_then_fly_signed_and_arduplane_refuses_the_unsigned(tmp_path):
    wall0 = time.monotonic()
    with ArduPlane(BINARY, tmp_path / "arduplane", HOME, speedup=SPEEDUP) as ap:
        # the control: before SETUP_SIGNING an unsigned client's command is answered
        before = _foreign_writes(ap.port(2), None, control=True)
        assert before["command"] is not None and not before["reads_signed"], before

        async def signed_flight():
            link = MavLink(f"tcp:127.0.0.1:{ap.port(1)}", signing_key=KEY)
            await link.start()
            try:
                info = await link.wait_heartbeat(WAIT_S)
                assert info.family == "ardupilot"
                assert link.stats.signed_in == 0          # no key on ArduPlane yet
                assert await link.setup_signing()         # its frames verify with our key
                client = MissionClient(await link.autopilot(WAIT_S), info)
                await request_streams(link, "ardupilot")
                report = await get_airborne(link, client, ALTITUDE, timeout=120.0,
                                            intake=lambda: link.drain())
                items = await client.download()
                return report, items, link.stats.as_dict(), link.signing_problem(), link.signer
            finally:
                await link.close()

        report, items, stats, problem, signer = asyncio.run(signed_flight())
        flown = time.monotonic()
        assert report["took_off"], report
        assert problem is None and signer.frames_unsignable == 0
        assert stats["signatures_good"] > 100 and stats["signatures_bad"] == 0
        assert stats["signed_out"] > 20
        n_items = len(items)
        assert n_items >= 3      # home, NAV_TAKEOFF, LOITER_UNLIM

        refused = {name: _foreign_writes(ap.port(2), key) for name, key in (("unsigned", None),
                                                                           ("wrong key", WRONG))}

        async def check():
            link = MavLink(f"tcp:127.0.0.1:{ap.port(1)}", signing_key=KEY)
            await link.start()
            try:
                info = await link.wait_heartbeat(WAIT_S)
                client = MissionClient(await link.autopilot(WAIT_S), info)
                return await client.download(), link.heartbeat
            finally:
                await link.close()

        after, hb = asyncio.run(check())
    print(f"\nArduPlane signed: bring-up {report['arm_attempts']} ARM attempts, {stats['signed_out']} frames "
          f"signed, {stats['signatures_good']} verified; flown in {flown - wall0:.1f} s wall; "
          f"refused: {refused}; total {time.monotonic() - wall0:.1f} s wall")
    for name, r in refused.items():
        assert r["reads_signed"] and r["still_reads"], (name, r)
        assert r["command"] is None and r["upload"] is None and r["clear"] is None and r["mode"] is None, (name, r)
    assert len(after) == n_items
    assert hb.armed and hb.custom_mode == 10        # still AUTO
