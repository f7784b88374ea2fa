"""``--attach``: the stub as a proxy in front of a real autopilot must pass everything and add the laser.

No ArduPilot or PX4 SITL runs here, so a second stub plays the autopilot
(with its own world: the proxy's laser sees only the proxy's obstacles).
Clients through the proxy must see the autopilot as it is (MAVSDK finds it,
uploads and downloads a mission), plus OBSTACLE_DISTANCE frames whose ranges
match the proxy's world from the autopilot's reported pose.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from pymavlink import mavutil

from sitl_stub import shapes
from sitl_stub.proxy import LASER_COMPONENT, Proxy
from sitl_stub.raycast_fast import FastCaster
from stub_helpers import mavsdk_gcs, mission_items, running, same_items, world

#: laser noise of the calm world is 0.05 m; the proxy scans from the last reported pose, as the test does
RANGE_TOL = 0.5
N_ITEMS = 50


def _proxy_world():
    """The autopilot's world (same origin and start) with other obstacles, which only the proxy knows."""
    w = world("calm")
    return dataclasses.replace(w, shapes=[shapes.make_circle((0.0, -200.0), 20.0),
                                          shapes.make_ellipse((-80.0, -300.0), (30.0, 10.0), 0.3)])


def test_proxy_passes_everything_and_adds_the_laser(tmp_path):
    truth = tmp_path / "truth.csv"
    # the lenient stub (world rates from the start, exact frames, no RTL at the end):
    with running(world("calm"), speedup=5, keep_truth=True, ardupilot_strict=False) as ap_sim:
        proxy = Proxy(_proxy_world(), f"tcp:127.0.0.1:{ap_sim.ports[0]}",
                      endpoints=["tcpin:127.0.0.1:0"], truth_path=str(truth), keep_truth=True).start()
        try:
            m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{proxy.ports[0]}", source_system=255)
            try:
                hb = m.wait_heartbeat(timeout=5)
                assert hb.get_srcSystem() == 1 and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                pos = att = None
                scans, own = [], 0
                deadline = time.monotonic() + 10
                while len(scans) < 5 and time.monotonic() < deadline:
                    msg = m.recv_match(type=["GLOBAL_POSITION_INT", "ATTITUDE", "OBSTACLE_DISTANCE"],
                                       blocking=True, timeout=1)
                    if msg is None:
                        continue
                    if msg.get_type() == "GLOBAL_POSITION_INT":
                        pos = msg
                    elif msg.get_type() == "ATTITUDE":
                        att = msg
                    elif msg.get_srcComponent() == LASER_COMPONENT:
                        if pos is not None and att is not None:
                            scans.append((msg, pos, att))
                    else:
                        own += 1
                assert len(scans) == 5
                # the autopilot's own laser frames pass too, from component 1
                assert own > 0
                # set a mode through the proxy: the autopilot acks it
                m.mav.command_long_send(1, 1, 176, 0, 1, 11, 0, 0, 0, 0, 0)
                ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
                assert ack is not None and ack.result == 0
            finally:
                m.close()
            assert ap_sim.call(lambda ap: ap.mode) == 11
            fc = FastCaster(proxy.world.shapes)
            lp = proxy.world.sensors.laser
            lat0, lon0, alt0 = proxy.world.origin
            import pymap3d
            seen = 0
            for od, pos, att in scans:
                assert od.frame == mavutil.mavlink.MAV_FRAME_BODY_FRD and od.increment_f == lp.increment_deg
                e, n, _ = pymap3d.geodetic2enu(pos.lat / 1e7, pos.lon / 1e7, alt0, lat0, lon0, alt0)
                psi = math.pi / 2 - att.yaw
                ang = psi - np.radians(lp.angle_offset_deg + lp.increment_deg * np.arange(lp.sectors))
                exp = fc.cast((e, n), ang, lp.max_range)
                got = np.array(od.distances[: lp.sectors], float)
                hit = np.isfinite(exp)
                assert np.all(np.abs(got[hit] / 100.0 - exp[hit]) < RANGE_TOL)
                assert np.all(got[~hit] == od.max_distance + 1)
                seen += int(hit.sum())
            assert seen > 0      # the proxy world's obstacles lie near the start
            with mavsdk_gcs(f"tcpout://127.0.0.1:{proxy.ports[0]}") as (_, system):
                from mavsdk.plugins.mission_raw import MissionRaw
                mr = MissionRaw(system)
                items = mission_items(ap_sim, N_ITEMS)
                mr.upload_mission(items)
                assert same_items(items, mr.download_mission()) == []
            assert ap_sim.call(lambda ap: len(ap.missions[0])) == N_ITEMS
        finally:
            proxy.stop()
    rows = truth.read_text().splitlines()
    assert rows[0] == "t,x,y,heading,lat,lon" and len(rows) > 5
    t, x, y = map(float, rows[-1].split(",")[:3])
    tr = min(ap_sim.truth, key=lambda r: abs(r[0] - t))
    assert math.hypot(x - tr[1], y - tr[2]) < 1.0


def test_proxy_in_front_of_a_mavsdk_built_autopilot():
    """Another autopilot implementation: MAVSDK's server components, with their own clocks."""
    import socket
    import threading

    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry_server import (AngularVelocityBody, EulerAngle, Heading, Position,
                                                 TelemetryServer, VelocityNed)

    w = _proxy_world()
    lat0, lon0, alt0 = w.origin
    # the autopilot sits 100 m south of the circle at (0, -200), heading north (yaw 0)
    import pymap3d
    lat, lon, _ = pymap3d.enu2geodetic(0.0, -300.0, 0.0, lat0, lon0, alt0)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    md = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    stop = threading.Event()
    try:
        md.add_any_connection(f"tcpin://127.0.0.1:{port}")
        ts = TelemetryServer(md.server_component())

        def publish():
            t0 = time.monotonic()
            while not stop.is_set():
                us = int((time.monotonic() - t0) * 1e6)
                ts.publish_position(Position(float(lat), float(lon), alt0 + 80.0, 80.0),
                                    VelocityNed(18.0, 0.0, 0.0), Heading(0.0))
                ts.publish_attitude(EulerAngle(0.0, 0.0, 0.0, us), AngularVelocityBody(0.0, 0.0, 0.0))
                time.sleep(0.02)

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        proxy = Proxy(w, f"tcp:127.0.0.1:{port}", endpoints=["tcpin:127.0.0.1:0"]).start()
        try:
            m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{proxy.ports[0]}", source_system=255)
            try:
                m.mav.heartbeat_send(6, 8, 0, 0, 0)
                od = m.recv_match(type="OBSTACLE_DISTANCE", blocking=True, timeout=10)
                assert od is not None and od.get_srcComponent() == LASER_COMPONENT
                assert m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5) is not None
            finally:
                m.close()
        finally:
            proxy.stop()
    finally:
        stop.set()
        md.destroy()
    # nose (sector 0) points north at the circle of radius 20 centred 100 m ahead
    assert abs(od.distances[0] / 100.0 - 80.0) < RANGE_TOL
    assert od.distances[36] == od.max_distance + 1
