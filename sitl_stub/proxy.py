"""``splinegon sitl --attach URL``: a MAVLink proxy in front of a real SITL autopilot that adds the laser.

Everything passes both ways unchanged (the original frames, signatures and
sequence numbers included); the proxy adds OBSTACLE_DISTANCE frames, computed
from the autopilot's own reported position (GLOBAL_POSITION_INT) and heading
(ATTITUDE yaw) against the world file's obstacles, on the stream towards the
clients. They carry the autopilot's system id and component id 196
(MAV_COMP_ID_OBSTACLE_AVOIDANCE), stamped with the autopilot's clock, at the
world's laser rate in the autopilot's time. Works with ArduPilot's and PX4's
message sets: only GLOBAL_POSITION_INT and ATTITUDE are read.

Upstream URL: ``tcp:HOST:PORT`` (ArduPilot SITL: 5760/5762/5763),
``udpin:HOST:PORT`` (listen; PX4 SITL sends to 14550), ``udpout:HOST:PORT``.
Truth output is the autopilot's reported position.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.endpoints import EndpointHost, open_endpoint, parse_url
from sitl_stub.faults import FaultState
from sitl_stub.sensors import Laser
from sitl_stub.sim import DEFAULT_ENDPOINTS, TRUTH_RATE_HZ
from sitl_stub.world import World

__all__ = ["Proxy", "LASER_COMPONENT"]

log = logging.getLogger(__name__)

#: MAV_COMP_ID_OBSTACLE_AVOIDANCE: a separate component, so the autopilot's own sequence stays intact
LASER_COMPONENT = 196
#: give up connecting to the upstream after this long (wall s)
CONNECT_TIMEOUT_S = 10.0


class Proxy(EndpointHost):
    """Proxy between one upstream autopilot and any number of clients; same shape as Simulator."""

    def __init__(self, world: World, upstream: str, endpoints=None, truth_path=None,
                 duration: float | None = None, keep_truth: bool = False):
        self.world = world
        self.upstream_url = upstream
        self.up_kind, self.up_host, self.up_port = parse_url(upstream)
        self.endpoint_urls = list(endpoints) if endpoints else list(DEFAULT_ENDPOINTS)
        self.truth_path = truth_path
        self.duration = duration
        self.keep_truth = keep_truth
        self.rng = np.random.default_rng(world.seed)
        self.laser = Laser(world.sensors.laser, world.shapes, self.rng)
        self.lat0, self.lon0, self.alt0 = world.origin
        self.faults = FaultState(world.faults)
        self.endpoints = []
        self.truth: list[tuple] = []
        self.t = 0.0                 # the autopilot's time (s since its boot)
        self.sysid = None
        self._pos = None             # (x, y) ENU of the last GLOBAL_POSITION_INT
        self._yaw = None             # ENU heading (rad) of the last ATTITUDE
        self._next_scan = None
        self._next_truth = None
        self._have_attitude = False
        self._up_parser = mavlink.MAVLink(None)
        self._up_parser.robust_parsing = True
        self._enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=LASER_COMPONENT)
        self._up_write = None
        self._up_peer = None
        self.counters = {"up_frames": 0, "down_frames": 0, "scans": 0, "bad_frames": 0,
                         "rejected_unsigned": 0}
        self.wall_elapsed = 0.0
        self._wall0 = None
        self._loop = None
        self._stop = None
        self._thread = None
        self._ready = threading.Event()
        self._error = None
        self._truth_file = None

    # -- hub interface for the client links --
    def setup_parser_signing(self, parser) -> None:
        """Signed frames pass unchanged; the autopilot checks them."""

    def link_faults(self, url):
        """(packet loss %, corruption %) for client links of ``url``."""
        return self.world.faults.for_endpoint(url)

    def pack(self, msg) -> bytes:
        """Encode a frame of the proxy's own (the laser component)."""
        return msg.pack(self._enc)

    def link_up(self) -> bool:
        """False during a link cut (on the autopilot's clock)."""
        return not self.faults.link_cut(self.t)

    def accepting(self) -> bool:
        """Always: the proxy does not reboot."""
        return True

    def count(self, name):
        """Bump a counter in :attr:`stats`."""
        self.counters[name] = self.counters.get(name, 0) + 1

    def handle(self, link, m) -> None:
        """A client's message: to the autopilot, byte for byte."""
        if self._up_write is not None:
            self.counters["down_frames"] += 1
            self._up_write(bytes(m.get_msgbuf()))

    @property
    def stats(self):
        """Frames each way, scans, bad frames; ``sim_time`` is the autopilot's clock (s)."""
        d = dict(self.counters)
        d["sim_time"] = self.t
        d["wall_time"] = self.wall_elapsed
        d["achieved_speedup"] = self.t / self.wall_elapsed if self.wall_elapsed > 0 else 0.0
        return d

    # -- upstream --
    def _from_upstream(self, data: bytes) -> None:
        for m in self._up_parser.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                if "unknown MAVLink message ID" in str(getattr(m, "reason", "")):
                    self._to_clients(bytes(m.data))      # not in our dialect: still passes
                else:
                    self.counters["bad_frames"] += 1
                continue
            self.counters["up_frames"] += 1
            self._to_clients(bytes(m.get_msgbuf()))
            self._observe(m)
        self.flush_all()

    def _to_clients(self, buf: bytes) -> None:
        for lk in self.links:
            lk.queue(buf)

    def _observe(self, m) -> None:
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type != mavlink.MAV_TYPE_GCS:
            if self.sysid is None:
                self.sysid = m.get_srcSystem()
                self._enc.srcSystem = self.sysid
            return
        if self.sysid is None or m.get_srcSystem() != self.sysid:
            return
        if t == "GLOBAL_POSITION_INT":
            e, n, _ = pymap3d.geodetic2enu(m.lat / 1e7, m.lon / 1e7, self.alt0, self.lat0, self.lon0, self.alt0)
            self._pos = (float(e), float(n))
            self._truth_tick(m.time_boot_ms / 1000.0, m.lat / 1e7, m.lon / 1e7)
            if not self._have_attitude:
                self._scan_tick(m.time_boot_ms / 1000.0)
        elif t == "ATTITUDE":
            self._yaw = math.pi / 2 - m.yaw
            self._have_attitude = True
            self._scan_tick(m.time_boot_ms / 1000.0)

    # Scans run on the clock of the ATTITUDE stream (the freshest heading; GLOBAL_POSITION_INT's
    # when there is no ATTITUDE): autopilots need not stamp both from one clock (MAVSDK's
    # server does not).
    def _scan_tick(self, t: float) -> None:
        if t + 1.0 < self.t:            # the autopilot rebooted: its clock restarted
            self._next_scan = None
        self.t = t
        if self._pos is None or self._yaw is None:
            return
        period = 1.0 / self.world.sensors.laser.rate_hz
        if self._next_scan is None:
            self._next_scan = t
        if t >= self._next_scan:
            self._next_scan = max(self._next_scan + period, t)
            self._scan(t)
        if self.duration is not None and t >= self.duration:
            self._stop.set()

    def _truth_tick(self, t: float, lat: float, lon: float) -> None:
        if self._next_truth is not None and t + 1.0 < self._next_truth - 1.0 / TRUTH_RATE_HZ:
            self._next_truth = None     # rebooted
        if self._next_truth is None or t >= self._next_truth:
            self._next_truth = t + 1.0 / TRUTH_RATE_HZ
            row = (t, self._pos[0], self._pos[1], self._yaw if self._yaw is not None else float("nan"),
                   lat, lon)
            if self.keep_truth:
                self.truth.append(row)
            if self._truth_file is not None:
                self._truth_file.write("%.3f,%.3f,%.3f,%.5f,%.8f,%.8f\n" % row)

    def _scan(self, t: float) -> None:
        lp = self.laser.p
        d = self.laser.scan_cm(self._pos[0], self._pos[1], self._yaw)
        msg = self._enc.obstacle_distance_encode(int(t * 1e6), mavlink.MAV_DISTANCE_SENSOR_LASER, d,
                                                 max(1, int(round(lp.increment_deg))), self.laser.min_cm,
                                                 self.laser.max_cm, lp.increment_deg, lp.angle_offset_deg,
                                                 mavlink.MAV_FRAME_BODY_FRD)
        self.counters["scans"] += 1
        self._to_clients(self.pack(msg))

    async def _open_upstream(self):
        loop = asyncio.get_running_loop()
        proxy = self
        if self.up_kind in ("tcp", "tcpin"):
            if self.up_kind == "tcpin":
                raise ValueError("--attach: use tcp:HOST:PORT to reach an autopilot's TCP server")
            reader, writer = await asyncio.wait_for(asyncio.open_connection(self.up_host, self.up_port),
                                                    CONNECT_TIMEOUT_S)
            self._up_write = writer.write

            async def pump():
                try:
                    while True:
                        data = await reader.read(65536)
                        if not data:
                            break
                        proxy._from_upstream(data)
                except (ConnectionError, OSError, asyncio.CancelledError):
                    pass
                log.warning("upstream %s closed", proxy.upstream_url)
                proxy._stop.set()
            self._pump = asyncio.ensure_future(pump())
            self._up_close = writer.close
        else:
            class _U(asyncio.DatagramProtocol):
                def datagram_received(self, data, addr):
                    proxy._up_peer = addr
                    proxy._from_upstream(data)

            if self.up_kind == "udpin":
                tr, _ = await loop.create_datagram_endpoint(_U, local_addr=(self.up_host, self.up_port))
                self._up_write = lambda b: tr.sendto(b, self._up_peer) if self._up_peer else None
            else:
                tr, _ = await loop.create_datagram_endpoint(_U, remote_addr=(self.up_host, self.up_port))
                self._up_write = tr.sendto
            self._up_close = tr.close

    # -- lifecycle (as Simulator) --
    def start(self, timeout: float = 15.0) -> "Proxy":
        """Connect upstream, open the endpoints, serve in a background thread."""
        self._thread = threading.Thread(target=self._thread_main, name="sitl-proxy", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("proxy did not start")
        if self._error is not None:
            raise self._error
        return self

    def is_running(self) -> bool:
        """True while the proxy thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop and (unless ``timeout`` is 0) wait for the thread."""
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        if self._thread is not None and timeout:
            self._thread.join(timeout)

    def _thread_main(self):
        try:
            asyncio.run(self._main())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _main(self):
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            await self._open_upstream()
            for url in self.endpoint_urls:
                self.endpoints.append(await open_endpoint(self, url))
        except BaseException as exc:
            self._error = exc if not isinstance(exc, asyncio.TimeoutError) else OSError(
                f"no answer from {self.upstream_url}")
            for ep in self.endpoints:
                ep.close()
            self._ready.set()
            return
        if self.truth_path:
            self._truth_file = open(self.truth_path, "w", buffering=1 << 16)
            self._truth_file.write("t,x,y,heading,lat,lon\n")
        self._wall0 = time.monotonic()
        self._ready.set()
        try:
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(self._stop.wait(), 0.1)
                except asyncio.TimeoutError:
                    pass
                self.wall_elapsed = time.monotonic() - self._wall0
        finally:
            for ep in self.endpoints:
                ep.close()
            self._up_close()
            if self._truth_file is not None:
                self._truth_file.close()
