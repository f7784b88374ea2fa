"""The simulator shell: sim clock, telemetry schedule, endpoints, truth; one asyncio loop.

Usage (in-process, e.g. from tests or the demo)::

    from sitl_stub.sim import Simulator
    from sitl_stub.world import load_world
    sim = Simulator(load_world(path), speedup=20, endpoints=["tcpin:127.0.0.1:0"],
                    truth_path="truth.csv").start()   # returns once the sockets are bound
    port = sim.ports[0]
    ...
    sim.stop()

Everything (physics, protocol, sockets) runs in one thread with one asyncio
loop, so there is no locking; :meth:`Simulator.call` runs a function in that
thread for a consistent read. All MAVLink timestamps are sim time since the
autopilot's boot; ``speedup`` is sim seconds per wall second (``0`` or
``inf``: as fast as the machine allows).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
import numpy as np

from sitl_stub.autopilot import Autopilot
from sitl_stub.endpoints import EndpointHost, open_endpoint, parse_url
from sitl_stub.faults import FaultState
from sitl_stub.world import World
# the one reader of a key file, shared with the service (pure: hashlib and the dialect)
from service.signing import SIGNING_EPOCH, read_signing_key, signature_valid, signing_timestamp

__all__ = ["Simulator", "DEFAULT_ENDPOINTS", "read_signing_key", "WRITE_MESSAGES", "UNSIGNED_READS",
           "SIGNING_EPOCH"]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINTS = ("tcpin:127.0.0.1:5760", "tcpin:127.0.0.1:5762")
#: one sim loop batch runs at most this long (wall s) before the loop serves the sockets
MAX_BATCH_WALL_S = 0.02
#: a paced clock that falls further behind than this (wall s) drops the backlog instead of
#: catching up in a burst (a burst would flood the clients with old-timestamped data)
MAX_LAG_WALL_S = 0.5
#: truth rows per sim second
TRUTH_RATE_HZ = 10.0
#: sim s of one loop of the paced clock: the steps of a loop are run and their
#: messages written together, as ArduPlane's 50 Hz scheduler (SCHED_LOOP_RATE 50)
#: sends what its sensors sampled since the last loop; each message keeps its own
#: sample's timestamp. At 1x, 50 wake-ups and writes a second instead of one per
#: 100 Hz IMU step (half the stub's and the service's per-burst cost)
LOOP_S = 0.02
#: message rates (Hz, sim time) not set by the world file
RATES = {"heartbeat": 1.0, "sys_status": 1.0, "system_time": 1.0, "mission_current": 1.0,
         "global_position": 10.0, "vfr_hud": 4.0, "home": 0.2, "ext_sys_state": 1.0}
#: with signing on, the only messages taken unsigned or wrongly signed: a
#: peer's heartbeat, RADIO_STATUS (radios do not sign; ArduPilot lets it
#: through too) and reads (downloads, parameter reads, time sync). Everything
#: else, known or not, is refused unless signed with the key (ArduPilot
#: refuses even reads on every port but SERIAL0).
UNSIGNED_READS = frozenset({"HEARTBEAT", "RADIO_STATUS", "RADIO", "MISSION_REQUEST_LIST", "MISSION_REQUEST",
                            "MISSION_REQUEST_INT", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "TIMESYNC",
                            "PING", "AUTOPILOT_VERSION_REQUEST"})
#: the writes a ground station or MAVSDK sends (missions, fences and rally points
#: by the mission protocol, its clear and set-current, commands: arming, modes,
#: message intervals, takeoff; parameters, files, setpoints, RC, home, origin):
#: none of them is in UNSIGNED_READS, so every one is refused unless signed
WRITE_MESSAGES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "COMMAND_CANCEL", "SET_MODE", "MISSION_COUNT", "MISSION_ITEM",
    "MISSION_ITEM_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_WRITE_PARTIAL_LIST",
    "MISSION_ACK", "FENCE_POINT", "RALLY_POINT", "PARAM_SET", "PARAM_EXT_SET", "FILE_TRANSFER_PROTOCOL",
    "SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET",
    "SET_HOME_POSITION", "SET_GPS_GLOBAL_ORIGIN", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL",
    "REQUEST_DATA_STREAM", "SETUP_SIGNING", "LOG_ERASE", "GPS_INJECT_DATA", "GPS_RTCM_DATA",
    "SET_ACTUATOR_CONTROL_TARGET"})
assert not UNSIGNED_READS & WRITE_MESSAGES


class Simulator(EndpointHost):
    """One simulated vehicle + autopilot served on MAVLink endpoints.

    ``world``: a loaded World; ``speedup``: sim/wall time ratio (0 or inf = free
    running); ``endpoints``: URLs (default ``DEFAULT_ENDPOINTS``; port 0 =
    ephemeral, see :attr:`ports`); ``truth_path``: CSV ``t,x,y,heading,lat,lon``
    (ENU m, heading rad ENU, sim s); ``duration``: stop after this many sim s;
    ``signing_key``: 32 bytes to sign with and require on writes;
    ``keep_truth``: keep ``(t, x, y, heading, bank)`` rows in :attr:`truth`;
    ``armed``: the vehicle starts airborne and armed (default) or disarmed;
    ``plain_mission_requests``: ask for upload items with MISSION_REQUEST as ArduPilot does
    (default; False: MISSION_REQUEST_INT to clients that send MISSION_ITEM_INT);
    ``ardupilot_strict``: ArduPlane's measured behaviours (1 Hz streams until requested, RAW_IMU/SCALED_IMU2, GPS lag, arming delay, RTL at
    the end of the mission, ...; docs/ardupilot-vs-stub.md); None: the world's
    ``[autopilot] ardupilot_strict``.
    """

    def __init__(self, world: World, speedup: float = 1.0, endpoints=None, truth_path=None,
                 duration: float | None = None, signing_key: bytes | None = None,
                 keep_truth: bool = False, armed: bool = True, seed: int | None = None,
                 plain_mission_requests: bool = True, ardupilot_strict: bool | None = None):
        self.world = world
        self.speedup = float(speedup) if speedup and math.isfinite(speedup) and speedup > 0 else math.inf
        self.endpoint_urls = list(endpoints) if endpoints else list(DEFAULT_ENDPOINTS)
        for u in self.endpoint_urls:
            parse_url(u)
        self.truth_path = truth_path
        self.duration = duration
        self.signing_key = signing_key
        self.keep_truth = keep_truth
        self.rng = np.random.default_rng(world.seed if seed is None else seed)
        self.t = 0.0
        self.truth: list[tuple] = []
        self.faults = FaultState(world.faults)
        strict = world.ardupilot_strict if ardupilot_strict is None else bool(ardupilot_strict)
        #: streams slowed on a link while it receives a mission (strict)
        self.slow_streams_while_receiving = strict
        self.ap = Autopilot(world, self.rng, broadcast=self._broadcast, armed=armed,
                            plain_requests=plain_mission_requests, strict=strict)
        if signing_key is not None:
            sg = self.ap.mav.signing
            sg.secret_key = signing_key
            sg.sign_outgoing = True
            sg.link_id = 0
            sg.timestamp = signing_timestamp()
        self.endpoints = []
        #: rejected_unsigned: frames refused for their signature (unsigned or wrongly signed);
        #: signed_writes: writes taken, each signature checked again here; unsigned_writes_accepted:
        #: writes taken whose signature does not verify with the key (0 unless the check is broken)
        self.counters = {"bad_frames": 0, "rejected_unsigned": 0, "reboots": 0, "clock_slips": 0,
                         "signed_writes": 0, "unsigned_writes_accepted": 0}
        self.wall_elapsed = 0.0
        self._loop = None
        self._thread = None
        self._stop = None
        self._ready = threading.Event()
        self._error = None
        self._truth_file = None
        self._unix0 = time.time()

    # -- the hub interface the links use ------------------------------------
    def setup_parser_signing(self, parser) -> None:
        """Give a link's parser the key; unsigned writes are refused (WRITE_MESSAGES)."""
        if self.signing_key is None:
            return
        sg = parser.signing
        sg.secret_key = self.signing_key
        sg.sign_outgoing = False
        sg.allow_unsigned_callback = _allow_unsigned

    def setup_link(self, link) -> None:
        """A new link starts with the autopilot's default message intervals."""
        link.intervals.update(self.ap.default_intervals())

    def link_faults(self, url: str) -> tuple[float, float]:
        """(packet loss %, corruption %) for links of endpoint ``url``."""
        return self.world.faults.for_endpoint(url)

    def pack(self, msg) -> bytes:
        """Encode with the autopilot's sequence numbers (and signature: its
        timestamp kept at least at the wall clock, as the spec asks, so a
        client's new-stream check never finds it more than a minute behind)."""
        if self.signing_key is not None:
            sg = self.ap.mav.signing
            now = signing_timestamp()
            if sg.timestamp < now:
                sg.timestamp = now
        return msg.pack(self.ap.mav)

    def link_up(self) -> bool:
        """False during a link cut."""
        return not self.faults.link_cut(self.t)

    def accepting(self) -> bool:
        """False while the autopilot reboots."""
        return self.faults.silent_until is None

    def count(self, name: str) -> None:
        """Bump a counter in :attr:`stats`."""
        self.counters[name] = self.counters.get(name, 0) + 1
        if name in self.ap.stats:
            self.ap.stats[name] += 1

    def handle(self, link, m) -> None:
        """One good message from ``link``: to the autopilot. With signing on,
        a write's signature is checked once more, independently of pymavlink's
        parser, for the count of writes taken unsigned (see :attr:`counters`)."""
        if self.signing_key is not None and m.get_type() not in UNSIGNED_READS:
            ok = signature_valid(bytes(m.get_msgbuf()), self.signing_key)
            self.counters["signed_writes" if ok else "unsigned_writes_accepted"] += 1
        self.ap.handle(link, m)

    # -- public (links, ports, flush_all: EndpointHost) ----------------------

    @property
    def stats(self) -> dict:
        """Counters: bad frames, rejected unsigned, uploads, reboots, achieved speedup, ..."""
        d = dict(self.ap.stats)
        d.update(self.counters)
        d["sim_time"] = self.t
        d["wall_time"] = self.wall_elapsed
        d["achieved_speedup"] = self.t / self.wall_elapsed if self.wall_elapsed > 0 else 0.0
        return d

    def start(self, timeout: float = 10.0) -> "Simulator":
        """Run in a background thread; returns once every endpoint is open (raises if one fails)."""
        self._thread = threading.Thread(target=self._thread_main, name="sitl-stub", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("SITL stub did not start")
        if self._error is not None:
            raise self._error
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the loop and wait for the thread; closes sockets and the truth file."""
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout)

    def is_running(self) -> bool:
        """True while the sim thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def run(self) -> None:
        """Run in this thread until :meth:`stop`, ``duration`` or an error."""
        asyncio.run(self._main())
        if self._error is not None:
            raise self._error

    def call(self, fn, timeout: float = 10.0):
        """Run ``fn(autopilot)`` in the sim thread and return its result."""
        async def _c():
            return fn(self.ap)
        fut = asyncio.run_coroutine_threadsafe(_c(), self._loop)
        return fut.result(timeout)

    def wait_sim_time(self, t: float, timeout: float = 60.0) -> bool:
        """Block until sim time reaches ``t`` s (False on wall timeout)."""
        end = time.monotonic() + timeout
        while self.t < t:
            if time.monotonic() > end or (self._thread is not None and not self._thread.is_alive()):
                return False
            time.sleep(0.005)
        return True

    # -- internals -------------------------------------------------------------
    def _thread_main(self):
        try:
            asyncio.run(self._main())
        except BaseException as exc:       # surfaced to start() / is_running()
            log.exception("SITL stub stopped on an error")
            self._error = exc
            self._ready.set()

    def _stream(self, msg) -> None:
        self._broadcast(msg, stream=True)

    def _broadcast(self, msg, stream: bool = False) -> None:
        """To every link; ``stream``: periodic telemetry, skipped on a link that is behind."""
        if self.faults.silent_until is not None:
            return
        links = self.links
        if not links:
            return
        buf = self.pack(msg)
        mid = msg.get_msgId()
        for lk in links:
            # a link's message intervals rate only the periodic streams: what
            # an event sends (MISSION_CURRENT on a change of item, STATUSTEXT,
            # MISSION_ITEM_REACHED) goes at once, as ArduPilot's send_message
            # does (strict, MISSION_CURRENT's 1 Hz default held every
            # set-current of the service 3-4 sim s at 10x)
            slowed = stream and self.slow_streams_while_receiving
            if stream and (lk.intervals or (slowed and lk.uploads)) and not lk.wants(mid, self.t, slowed):
                continue
            lk.queue(buf, stream)

    async def _main(self):
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            for url in self.endpoint_urls:
                self.endpoints.append(await open_endpoint(self, url))
        except BaseException as exc:
            self._error = exc
            for ep in self.endpoints:
                ep.close()
            self._ready.set()
            return
        if self.truth_path:
            self._truth_file = open(self.truth_path, "w", buffering=1 << 16)
            self._truth_file.write("t,x,y,heading,lat,lon\n")
        self._ready.set()
        try:
            await self._sim_loop()
        finally:
            for ep in self.endpoints:
                ep.close()
            if self._truth_file is not None:
                self._truth_file.close()

    def _periods(self):
        s = self.world.sensors
        hz = s.imu.rate_hz
        per = {k: max(1, round(hz / r)) for k, r in RATES.items()}
        per.update(imu=1, attitude=max(1, round(hz / s.attitude.rate_hz)),
                   gps=max(1, round(hz / s.gps.rate_hz)), laser=max(1, round(hz / s.laser.rate_hz)),
                   truth=max(1, round(hz / TRUTH_RATE_HZ)))
        return hz, per

    async def _sim_loop(self):
        hz, per = self._periods()
        dt = 1.0 / hz
        loop_steps = max(1, int(round(LOOP_S / dt)))
        gps_dt = per["gps"] * dt
        att_noise = math.radians(self.world.sensors.attitude.noise_deg)
        ap = self.ap
        tm = ap.telemetry
        k = 0
        wall0 = wall_start = time.monotonic()
        poll_next = 0.0
        self._write_truth()
        while not self._stop.is_set():
            now = time.monotonic()
            if self.speedup == math.inf:
                target = math.inf
            else:
                lag = (now - wall0) - self.t / self.speedup
                if lag > MAX_LAG_WALL_S:
                    wall0 += lag - MAX_LAG_WALL_S
                    self.counters["clock_slips"] = self.counters.get("clock_slips", 0) + 1
                target = (now - wall0) * self.speedup
            batch_end = now + MAX_BATCH_WALL_S
            stepped = 0
            while self.t + dt <= target + 1e-12:
                k += 1
                self.t = k * dt
                t = self.t
                ap.step(t, dt)
                self._faults_tick(t)
                if self.faults.silent_until is None:
                    out = self._stream
                    for msg in tm.imu_msgs():
                        out(msg)
                    if k % per["attitude"] == 0:
                        out(tm.attitude_msg(att_noise))
                    if k % per["gps"] == 0:
                        out(tm.gps_msg(gps_dt, self.faults.gps_glitch(t), self.faults.gps_outage(t)))
                    if k % per["laser"] == 0:
                        out(tm.laser_msg())
                    if k % per["global_position"] == 0:
                        out(tm.global_position_msg())
                    if k % per["vfr_hud"] == 0:
                        out(tm.vfr_hud_msg())
                    if k % per["heartbeat"] == 0:
                        out(tm.heartbeat_msg())
                        out(tm.sys_status_msg(not self.faults.gps_outage(t)))
                        out(tm.system_time_msg(self._unix0))
                        out(tm.mission_current_msg())
                        out(tm.extended_sys_state_msg())
                    if k % per["home"] == 0:
                        out(tm.home_msg())
                if k % per["truth"] == 0:
                    self._write_truth()
                stepped += 1
                if self.duration is not None and t >= self.duration:
                    self._stop.set()
                    break
                if stepped % 16 == 0 and time.monotonic() > batch_end:
                    break
            for lk in self.links:
                if lk.request_reboot:
                    lk.request_reboot = False
                    self._begin_reboot(self.t, 3.0)
                lk.flush()
            self.wall_elapsed = time.monotonic() - wall_start
            now = time.monotonic()
            if now >= poll_next:
                poll_next = now + 0.01
                for lk in self.links:
                    if lk.uploads or lk.pending_acks:
                        ap.poll_transfers(lk)
                        lk.flush()
            if self.speedup == math.inf:
                await asyncio.sleep(0)
            else:
                # the end of the loop the next step falls in (LOOP_S)
                next_wall = wall0 + ((k // loop_steps + 1) * loop_steps) * dt / self.speedup
                await asyncio.sleep(max(0.0, next_wall - time.monotonic()))
        self.wall_elapsed = time.monotonic() - wall_start

    def _faults_tick(self, t):
        fs = self.faults
        if fs.silent_until is not None:
            if t >= fs.silent_until:
                fs.silent_until = None
                self.ap.reboot(t)
                self.ap.statustext("ArduPlane V4.5.7 (stub) rebooted")
        elif fs.reboot_due(t):
            self._begin_reboot(t, self.world.faults.reboot_duration)

    def _begin_reboot(self, t, duration):
        self.counters["reboots"] += 1
        self.faults.silent_until = t + duration
        for lk in self.links:
            lk.uploads.clear()
            lk.out.clear()
            lk.intervals.clear()      # stream rates are back to the defaults after a boot
            self.setup_link(lk)

    def _write_truth(self):
        s = self.ap.vehicle.s
        if self.keep_truth:
            self.truth.append((self.t, s.x, s.y, s.psi, s.phi))
        if self._truth_file is not None:
            lat, lon, _ = self.ap.to_geo(s.x, s.y, self.ap.alt)
            self._truth_file.write(f"{self.t:.3f},{s.x:.3f},{s.y:.3f},{s.psi:.5f},{lat:.8f},{lon:.8f}\n")


def _allow_unsigned(mav, msg_id) -> bool:
    """pymavlink's question for an unsigned or wrongly signed frame: take it?"""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    cls = mavlink.mavlink_map.get(msg_id)
    return cls is not None and cls.msgname in UNSIGNED_READS
