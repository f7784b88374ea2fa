"""One MAVLink link per autopilot: pymavlink owns the transport, MAVSDK rides on it.

A companion computer usually has one serial port to the flight controller, so
the service opens exactly one link. pymavlink reads the bytes (serial, UDP or
TCP; see :func:`open_transport`) and decodes the telemetry; the same bytes,
unchanged, are handed to a MAVSDK 4.x instance on a ``raw://`` connection
(``pass_received_raw_bytes``), and whatever MAVSDK wants to send
(``subscribe_raw_bytes_to_be_sent``) goes out through pymavlink's transport.
MAVSDK therefore does the mission protocol, the geofence and the commands with
its own retries and time-outs, and nothing here speaks the mission protocol.

Threads: one reader thread (blocking ``select`` on the transport) and MAVSDK's
own threads. The asyncio side sees a bounded queue of decoded telemetry that
drops the oldest message and counts it when the service falls behind, and a
few "latest value" attributes (heartbeat, mission current, reached items)
that are never dropped.

Every byte that crosses the link passes through this module: :meth:`MavLink._on_bytes`
(in), :meth:`MavLink._write` (out).

Signing (``signing_key``, ``serve --signing-key``): every frame that goes out
is MAVLink 2 signed by one :class:`service.signing.Signer` on one rising
timestamp: pymavlink's own sends by pymavlink from the signer's state, and
MAVSDK's frames in :meth:`MavLink._write`, re-framed with the signature
(sequence, system and component kept). Inbound frames are checked against
the key and counted (:class:`LinkStats` ``signatures_good``/``signatures_bad``,
``signed_in``) but all are accepted: the autopilot is the one that refuses,
and :meth:`MavLink.signing_problem` reads from those counts why it would.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import select
import threading
import time
from typing import Callable

from service.conventions import (MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_INVALID, MAV_AUTOPILOT_PX4,
                                 MAV_SEVERITY_INFO, MAV_STATE_ACTIVE, MAV_TYPE_GCS,
                                 use_mavlink2)
from service.errors import CliError
from service.signing import MAVLINK_IFLAG_SIGNED, Signer

__all__ = ["MavLink", "LinkStats", "AutopilotInfo", "open_transport", "check_url",
           "TELEMETRY_TYPES", "MAV_AUTOPILOT_ARDUPILOTMEGA", "MAV_AUTOPILOT_PX4"]

log = logging.getLogger(__name__)


#: our identity on the link: a GCS-range system id, the onboard-computer component
SOURCE_SYSTEM = 245
SOURCE_COMPONENT = 191

#: decoded messages the service consumes as telemetry (queued, may be dropped)
TELEMETRY_TYPES = frozenset({
    "GPS_RAW_INT", "HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU",
    "ATTITUDE", "OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "GLOBAL_POSITION_INT",
    "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SYSTEM_TIME", "VFR_HUD",
})

#: messages stamped with their wall arrival time (``_rx_wall``, monotonic s)
_STAMPED = frozenset({"OBSTACLE_DISTANCE", "DISTANCE_SENSOR"})
#: ``MavLink(wake_on=...)``: with a set of types, a queued message of another
#: type wakes :meth:`MavLink.wait_telemetry` only once this many are waiting
WAKE_BATCH = 256
#: how long one ``select`` waits, s wall: bounds the reader's reaction to stop()
SELECT_TIMEOUT_S = 0.1
#: a read larger than any burst the kernel buffers between two selects
READ_CHUNK = 65536
#: default bound of the telemetry queue (messages); at 25x real time the stub
#: sends ~4000 messages per wall second, so this holds ~5 s of falling behind
DEFAULT_QUEUE = 20000
#: wall s that setup_signing waits for a frame signed with the key, and between two SETUP_SIGNINGs
SETUP_SIGNING_TIMEOUT_S = 10.0
SETUP_SIGNING_RESEND_S = 1.0
#: reconnect backoff for stream transports, s wall
BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 5.0


@dataclasses.dataclass
class LinkStats:
    """Counters of the link (all monotonically increasing)."""

    bytes_in: int = 0
    bytes_out: int = 0
    messages: int = 0
    bad_frames: int = 0
    dropped: int = 0
    reconnects: int = 0
    link_lost: int = 0
    transport_errors: int = 0
    #: inbound frames that carried a signature; of those checked against our
    #: key, how many verified and how many did not (wrong key, stale timestamp)
    signed_in: int = 0
    signatures_good: int = 0
    signatures_bad: int = 0
    #: outbound frames signed
    signed_out: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class AutopilotInfo:
    """What the autopilot's HEARTBEAT says about it.

    ``autopilot`` is MAV_AUTOPILOT (3 ArduPilot, 12 PX4), ``vehicle_type`` MAV_TYPE,
    ``custom_mode`` the family's own mode number, ``base_mode`` MAV_MODE_FLAG bits.
    """

    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def family(self) -> str:
        """``"ardupilot"``, ``"px4"`` or ``"generic"``."""
        if self.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return "ardupilot"
        if self.autopilot == MAV_AUTOPILOT_PX4:
            return "px4"
        return "generic"

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED


_STREAM_PREFIXES = ("tcp:", "tcpin:", "udpin:", "udpout:", "udp:", "udpbcast:")


def check_url(url: str) -> str:
    """Validate a pymavlink link URL or serial device and return it.

    Accepted: ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``udpin:HOST:PORT``,
    ``udpout:HOST:PORT``, ``udp:HOST:PORT``, or a serial device path with an
    optional ``,BAUD`` (``/dev/ttyAMA0,921600``). Raises :class:`CliError`.
    """
    if url.startswith(_STREAM_PREFIXES):
        rest = url.split(":", 1)[1]
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise CliError(f"bad MAVLink URL {url!r}: expected e.g. tcp:127.0.0.1:5760")
        return url
    dev, _, baud = url.partition(",")
    if baud and not baud.isdigit():
        raise CliError(f"bad MAVLink URL {url!r}: baud rate must be an integer")
    if dev.startswith("/") or dev.upper().startswith("COM"):
        return url
    raise CliError(f"bad MAVLink URL {url!r}: expected tcp:/tcpin:/udpin:/udpout:HOST:PORT or a serial device")


def open_transport(url: str, source_system: int = SOURCE_SYSTEM,
                   source_component: int = SOURCE_COMPONENT):
    """Open the pymavlink transport for ``url`` (see :func:`check_url`).

    A TCP client gets a single connection attempt (``retries=0``): reconnecting
    with backoff is :class:`MavLink`'s job, not pymavlink's blocking sleep loop.
    Raises ``OSError`` when the peer cannot be reached.
    """
    dev, _, baud = url.partition(",")
    kwargs = dict(source_system=source_system, source_component=source_component,
                  autoreconnect=False, robust_parsing=True)
    if url.startswith("tcp:"):
        kwargs["retries"] = 0
    if baud:
        kwargs["baud"] = int(baud)
    if url.startswith(_STREAM_PREFIXES):
        dev = url
    mavutil = use_mavlink2()
    conn = mavutil.mavlink_connection(dev, **kwargs)
    conn.mav.robust_parsing = True
    return conn


class MavLink:
    """One MAVLink link: pymavlink transport and decoder, plus a MAVSDK on ``raw://``.

    Parameters
    ----------
    url : str
        pymavlink URL or serial device (see :func:`check_url`).
    heartbeat_timeout : float
        s wall without an autopilot HEARTBEAT before the link counts as lost.
    queue_size : int
        bound of the telemetry queue, messages; the oldest is dropped when full.
    with_mavsdk : bool
        create the MAVSDK instance riding on the link (the service does; a
        telemetry-only tool need not).
    on_event : callable or None
        ``on_event(kind, info_dict)`` called from the reader thread for
        ``"link_lost"`` and ``"link_back"``; keep it short and thread-safe.
    wake_on : set of str or None
        None (default): any queued telemetry ends :meth:`wait_telemetry`. A
        set of message types: only one of those does (or WAKE_BATCH messages
        of any type); the rest waits for the caller's timeout. The service
        wakes on scans only: an autopilot sends its telemetry in tens of
        small bursts a second (the stub one per 20 ms loop, as ArduPlane's
        50 Hz scheduler), and a loop turn per burst was most of its idle cost.
    """

    def __init__(self, url: str, *, heartbeat_timeout: float = 3.0,
                 queue_size: int = DEFAULT_QUEUE, with_mavsdk: bool = True,
                 on_event: Callable[[str, dict], None] | None = None,
                 source_system: int = SOURCE_SYSTEM, source_component: int = SOURCE_COMPONENT,
                 tlog: str | None = None, signing_key: bytes | None = None,
                 wake_on: frozenset | None = None):
        self.url = check_url(url)
        #: signs every outgoing frame (None: nothing is signed)
        self.signer = Signer(signing_key) if signing_key is not None else None
        self._rx_parser = self.signer.parser() if self.signer is not None else None
        #: path of a .tlog that every decoded inbound message is appended to
        #: (8-byte big-endian wall microseconds, then the packet: what
        #: ``splinegon replay`` reads), or None
        self.tlog_path = tlog
        self._tlog = None
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.stats = LinkStats()
        self.source_system = source_system
        self.source_component = source_component
        self._queue: collections.deque = collections.deque(maxlen=int(queue_size))
        self._on_event = on_event
        self._with_mavsdk = with_mavsdk
        self._conn = None
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        #: the future wait_telemetry awaits, None when it does not wait
        self._waiter: asyncio.Future | None = None
        self._wakeup_pending = False
        self.wake_on = frozenset(wake_on) if wake_on is not None else None
        #: a wake_on message (or WAKE_BATCH messages) queued since the last drain
        self._urgent = False
        self.mavsdk = None                 # mavsdk.asyncio.Mavsdk
        self._raw_handle = None
        #: latest autopilot HEARTBEAT (AutopilotInfo), its arrival (monotonic s)
        self.heartbeat: AutopilotInfo | None = None
        self.heartbeat_wall = 0.0
        self.connected = False
        #: latest MISSION_CURRENT.seq, and MISSION_ITEM_REACHED seqs since start
        self.mission_current: int | None = None
        self.mission_reached: list[int] = []
        self.statustexts: collections.deque = collections.deque(maxlen=50)
        self._target: tuple[int, int] | None = None
        self._backoff = BACKOFF_MIN_S
        #: message type -> asyncio queues fed from the reader (see :meth:`watch`)
        self._watchers: dict[str, list[asyncio.Queue]] = {}

    # -- life cycle ---------------------------------------------------------

    async def start(self) -> None:
        """Open the transport, start the reader, bring up MAVSDK on ``raw://``.

        Raises :class:`CliError` if the transport cannot be opened at all.
        """
        self._loop = asyncio.get_running_loop()
        if self.tlog_path:
            # before the transport: a log that cannot be written leaves nothing open
            try:
                self._tlog = open(self.tlog_path, "ab")
            except OSError as exc:
                raise CliError(f"cannot write the telemetry log {self.tlog_path!r}: {exc.strerror or exc}") from None
        try:
            self._conn = await self._loop.run_in_executor(None, self._open)
        except (OSError, ValueError) as exc:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None
            raise CliError(f"cannot open MAVLink link {self.url!r}: {exc}") from None
        if self._with_mavsdk:
            await self._start_mavsdk()
        self._thread = threading.Thread(target=self._reader, name="mavlink-reader", daemon=True)
        self._thread.start()

    def _open(self):
        conn = open_transport(self.url, self.source_system, self.source_component)
        if self.signer is not None:
            self.signer.install(conn.mav)
        return conn

    async def _start_mavsdk(self) -> None:
        from mavsdk import logging as mlog
        from mavsdk.asyncio import Configuration, Mavsdk

        _route_mavsdk_logs(mlog)
        cfg = Configuration.create_manual(self.source_system, self.source_component, True)
        self.mavsdk = Mavsdk(cfg)
        # the sink first: MAVSDK sends its first heartbeat as soon as the raw
        # connection exists, and with no sink it logs "Sending message failed"
        self._raw_handle = self.mavsdk._mavsdk.subscribe_raw_bytes_to_be_sent(self._write)
        await self.mavsdk.add_any_connection("raw://")

    async def close(self) -> None:
        """Stop the reader, destroy MAVSDK, close the transport."""
        self._stop.set()
        if self._thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, 2.0)
        if self.mavsdk is not None:
            self.mavsdk.destroy()
            self.mavsdk = None
        with self._write_lock:
            if self._conn is not None:
                try:
                    self._conn.close()
                except OSError:
                    pass
                self._conn = None
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    async def autopilot(self, timeout: float = 10.0):
        """The MAVSDK ``System`` of the autopilot on this link (asyncio wrapper).

        Raises ``TimeoutError`` if none shows up within ``timeout`` s wall.
        """
        sysm = await self.mavsdk.first_autopilot(timeout_s=timeout)
        if sysm is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout:.0f} s")
        return sysm

    async def wait_heartbeat(self, timeout: float = 10.0) -> AutopilotInfo:
        """Wait for the autopilot's first HEARTBEAT; ``TimeoutError`` after ``timeout`` s wall."""
        end = time.monotonic() + timeout
        while self.heartbeat is None:
            if time.monotonic() > end:
                raise TimeoutError(f"no autopilot heartbeat on {self.url} within {timeout:.0f} s")
            await asyncio.sleep(0.02)
        return self.heartbeat

    # -- telemetry to the asyncio side ----------------------------------------

    def drain(self, max_items: int | None = None) -> list:
        """Take the queued telemetry messages (oldest first); never blocks."""
        out = []
        q = self._queue
        self._urgent = False
        n = len(q) if max_items is None else min(max_items, len(q))
        for _ in range(n):
            try:
                out.append(q.popleft())
            except IndexError:
                break
        if max_items is not None and n == max_items and q:
            self._urgent = True          # more than one batch was waiting: the next wait does not
        return out

    def _ready(self) -> bool:
        return bool(self._queue) and (self.wake_on is None or self._urgent)

    def _wake(self) -> None:
        """On the loop: end the wait of :meth:`wait_telemetry`, if one is waiting."""
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def wait_telemetry(self, timeout: float | None = None) -> None:
        """Wait until telemetry is queued (with ``wake_on``: one of those types,
        or WAKE_BATCH messages) or ``timeout`` s wall passes. One future and
        one timer per wait (no task: this runs tens of times a second)."""
        if self._ready():
            return
        self._wakeup_pending = False
        if self._ready():
            return
        loop = self._loop
        fut = self._waiter = loop.create_future()
        timer = loop.call_later(timeout, self._wake) if timeout is not None else None
        try:
            await fut
        finally:
            self._waiter = None
            if timer is not None:
                timer.cancel()

    def watch(self, *types: str, maxsize: int = 256) -> asyncio.Queue:
        """A queue that receives every message of ``types`` from now on (the
        oldest dropped when it is full); :meth:`unwatch` it when done."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        for t in types:
            self._watchers.setdefault(t, []).append(q)
        return q

    def unwatch(self, q: asyncio.Queue) -> None:
        for lst in self._watchers.values():
            if q in lst:
                lst.remove(q)

    def _feed_watchers(self, m, queues) -> None:
        def put():
            for q in list(queues):
                if q.full():
                    try:
                        q.get_nowait()
                    except asyncio.QueueEmpty:
                        pass
                q.put_nowait(m)
        try:
            self._loop.call_soon_threadsafe(put)
        except RuntimeError:  # loop closed during shutdown
            pass

    # -- sending ----------------------------------------------------------------

    def target(self) -> tuple[int, int]:
        """(system, component) of the autopilot (1, 1 before its first heartbeat)."""
        hb = self.heartbeat
        return (hb.system_id, hb.component_id) if hb is not None else (1, 1)

    def send(self, name: str, *args, src_component: int | None = None) -> bool:
        """Send one message with pymavlink's ``<name>_send(*args)`` (e.g.
        ``"command_long"``); False if the transport is down.

        ``src_component``: send as that component of our system instead. MAVSDK
        rides this link as the same system and component, so an autopilot's
        COMMAND_ACK to one of our own commands can only be told from MAVSDK's
        by the component it is addressed to (seen: MAVSDK's own
        SET_MESSAGE_INTERVAL's ACCEPTED taken for ours, which was DENIED).
        """
        with self._write_lock:
            conn = self._conn
            if conn is None:
                return False
            mav = conn.mav
            old = mav.srcComponent
            if src_component is not None:
                mav.srcComponent = int(src_component)
            try:
                self._pre_send()
                getattr(mav, name + "_send")(*args)
                return True
            except OSError as exc:
                self.stats.transport_errors += 1
                log.debug("%s not sent: %s", name, exc)
                return False
            finally:
                mav.srcComponent = old

    def statustext(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        """Send STATUSTEXT (severity MAV_SEVERITY) to the ground station."""
        if self._conn is None:
            return
        data = text.encode("ascii", "replace")[:50]
        with self._write_lock:
            conn = self._conn
            if conn is None:
                return
            try:
                self._pre_send()
                conn.mav.statustext_send(severity, data)
                self.stats.bytes_out += 60
            except OSError as exc:
                self.stats.transport_errors += 1
                log.debug("statustext not sent: %s", exc)

    def send_heartbeat(self) -> None:
        """Send our HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID)."""
        with self._write_lock:
            if self._conn is not None:
                try:
                    self._pre_send()
                    self._conn.mav.heartbeat_send(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
                except OSError:
                    self.stats.transport_errors += 1

    def _pre_send(self) -> None:
        """Before a pymavlink send (write lock held): its signature's timestamp current."""
        if self.signer is not None:
            self.signer.bump()
            self.stats.signed_out += 1

    def _write(self, buf: bytes) -> None:
        """Outbound bytes (MAVSDK's) through pymavlink's transport, signed with a key."""
        with self._write_lock:
            conn = self._conn
            if conn is None:
                return
            if self.signer is not None:
                n0 = self.signer.frames_signed
                buf = self.signer.sign_stream(buf)
                self.stats.signed_out += self.signer.frames_signed - n0
                if not buf:
                    return
            try:
                conn.write(buf)
                self.stats.bytes_out += len(buf)
            except OSError as exc:
                self.stats.transport_errors += 1
                log.debug("write failed: %s", exc)

    async def setup_signing(self, timeout: float = SETUP_SIGNING_TIMEOUT_S) -> bool:
        """Install our key on the autopilot: SETUP_SIGNING (itself signed) with
        our current timestamp, sent every SETUP_SIGNING_RESEND_S until a frame
        of the autopilot verifies with the key (ArduPilot signs on every port
        at once once it has a key, and sends no acknowledgement); False after
        ``timeout`` s wall. ArduPilot keeps the key in its storage
        (survives a reboot) and from then on refuses unsigned and wrongly
        signed frames except RADIO_STATUS, and anything on its SERIAL0 (the
        USB port, taken as secure)."""
        if self.signer is None:
            raise ValueError("setup_signing needs a signing key")
        end = time.monotonic() + timeout
        good0 = self.stats.signatures_good
        while True:
            sysid, compid = self.target()
            with self._write_lock:
                ts = self.signer.state.timestamp
            self.send("setup_signing", sysid, compid, self.signer.key, ts)
            resend = time.monotonic() + SETUP_SIGNING_RESEND_S
            while time.monotonic() < min(resend, end):
                if self.stats.signatures_good > good0:
                    log.info("signing key installed on %d/%d", sysid, compid)
                    return True
                await asyncio.sleep(0.02)
            if time.monotonic() >= end:
                log.warning("SETUP_SIGNING: no frame signed with our key came back from %d/%d within %.0f s",
                            sysid, compid, timeout)
                return False

    def signing_problem(self) -> str | None:
        """Why the autopilot would refuse our writes because of signing, judged
        from the signatures on its own frames (an autopilot that checks
        signatures signs what it sends: ArduPilot, PX4 and the stub do); None
        when nothing points at signing."""
        st = self.stats
        if self.signer is None:
            if st.signed_in:
                return ("the autopilot signs its frames (MAVLink 2 signing) and this link has no "
                        "--signing-key: it refuses unsigned writes")
            return None
        if st.signatures_bad and not st.signatures_good:
            return ("the autopilot's frames do not verify with --signing-key: it signs with another "
                    "key and refuses ours")
        return None

    # -- the reader thread --------------------------------------------------------

    def _reader(self) -> None:
        while not self._stop.is_set():
            conn = self._conn
            if conn is None:
                self._reconnect()
                continue
            try:
                r, _, _ = select.select([conn.fd], [], [], SELECT_TIMEOUT_S)
            except (OSError, ValueError):
                r = None
            if r is None:
                self._transport_failed("select failed")
                continue
            if r:
                try:
                    data = conn.recv(READ_CHUNK)
                except OSError as exc:
                    self._transport_failed(str(exc))
                    continue
                if not data:
                    self._on_empty_read(conn, data)
                else:
                    self._on_bytes(bytes(data) if not isinstance(data, bytes) else data)
            self._check_heartbeat()

    def _on_empty_read(self, conn, data) -> None:
        """A readable descriptor that gave nothing: EOF on a stream, else nothing."""
        if self.url.startswith("tcp:"):
            self._transport_failed("peer closed the connection")
        elif self.url.startswith("tcpin:") and isinstance(data, bytes) and conn.port is not None:
            # the client went away: pymavlink keeps listening, we drop the dead socket
            conn.port.close()
            conn.port = None
            conn.fd = conn.listen.fileno()
            self._check_heartbeat(force_lost=True)

    def _transport_failed(self, why: str) -> None:
        self.stats.transport_errors += 1
        log.warning("MAVLink transport %s: %s; reconnecting", self.url, why)
        with self._write_lock:
            try:
                if self._conn is not None:
                    self._conn.close()
            except OSError:
                pass
            self._conn = None
        self._check_heartbeat(force_lost=True)

    def _reconnect(self) -> None:
        """Reopen the transport with exponential backoff (stream transports only)."""
        if self._stop.wait(self._backoff):
            return
        try:
            conn = self._open()
        except (OSError, ValueError) as exc:
            log.debug("reconnect to %s failed: %s", self.url, exc)
            self._backoff = min(BACKOFF_MAX_S, self._backoff * 2)
            self._check_heartbeat(force_lost=True)
            return
        with self._write_lock:
            self._conn = conn
        self._backoff = BACKOFF_MIN_S
        self.stats.reconnects += 1
        log.info("MAVLink transport %s reopened", self.url)

    def _on_bytes(self, data: bytes) -> None:
        """Inbound bytes: to MAVSDK unchanged, and through pymavlink's decoder."""
        self.stats.bytes_in += len(data)
        if self.mavsdk is not None:
            self.mavsdk._mavsdk.pass_received_raw_bytes(data)
        conn = self._conn
        if conn is None:
            return
        parser = self._rx_parser if self._rx_parser is not None else conn.mav
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - a decoder bug must not kill the link
            self.stats.bad_frames += 1
            log.debug("undecodable bytes: %s", exc)
            return
        queued = False
        wake_on = self.wake_on
        now = time.monotonic()
        tlog = self._tlog
        stamp = int(time.time() * 1e6).to_bytes(8, "big") if tlog is not None else b""
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                self.stats.bad_frames += 1
                continue
            self.stats.messages += 1
            if m.get_header().incompat_flags & MAVLINK_IFLAG_SIGNED:  # carries one, good or not
                self.stats.signed_in += 1
            if tlog is not None:
                tlog.write(stamp + m.get_msgbuf())
            watchers = self._watchers.get(mtype)
            if watchers:
                self._feed_watchers(m, watchers)
            if mtype in TELEMETRY_TYPES:
                if mtype in _STAMPED:
                    m._rx_wall = now  # for the scan -> map latency figure
                if len(self._queue) == self._queue.maxlen:
                    self.stats.dropped += 1
                self._queue.append(m)
                queued = True
                if wake_on is not None and (mtype in wake_on or len(self._queue) >= WAKE_BATCH):
                    self._urgent = True
            elif mtype == "HEARTBEAT":
                self._on_heartbeat(m)
                self._queue.append(m)  # the decoder keeps its clock and system lock on it
                queued = True
            elif mtype == "MISSION_CURRENT":
                self.mission_current = int(m.seq)
            elif mtype == "MISSION_ITEM_REACHED":
                self.mission_reached.append(int(m.seq))
            elif mtype == "STATUSTEXT":
                self.statustexts.append(m.text)
        if self.signer is not None:
            rx = self.signer.rx
            self.stats.signatures_good = rx.goodsig_count
            self.stats.signatures_bad = rx.badsig_count
            with self._write_lock:
                self.signer.follow()
        if queued and not self._wakeup_pending and self._loop is not None and (wake_on is None or self._urgent):
            self._wakeup_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # loop closed during shutdown
                pass

    def _on_heartbeat(self, m) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if m.type == MAV_TYPE_GCS or m.autopilot == MAV_AUTOPILOT_INVALID:
            return  # another ground station or companion, not the autopilot
        if self._target is None:
            self._target = src
        elif src != self._target:
            return
        self.heartbeat = AutopilotInfo(src[0], src[1], int(m.autopilot), int(m.type),
                                       int(m.base_mode), int(m.custom_mode), int(m.system_status))
        self.heartbeat_wall = time.monotonic()
        if not self.connected:
            self.connected = True
            log.info("autopilot %d/%d (%s) on %s", src[0], src[1], self.heartbeat.family, self.url)
            if self._on_event is not None and self.stats.link_lost:
                self._on_event("link_back", {"url": self.url})

    def _check_heartbeat(self, force_lost: bool = False) -> None:
        if not self.connected:
            return
        if force_lost or time.monotonic() - self.heartbeat_wall > self.heartbeat_timeout:
            self.connected = False
            self.stats.link_lost += 1
            log.warning("MAVLink link %s lost (no heartbeat for %.1f s)", self.url,
                        time.monotonic() - self.heartbeat_wall)
            if self._on_event is not None:
                self._on_event("link_lost", {"url": self.url})


_LOGS_ROUTED = False


def _route_mavsdk_logs(mlog) -> None:
    """Send MAVSDK's own log lines to the logging module instead of stdout."""
    global _LOGS_ROUTED
    if _LOGS_ROUTED:
        return
    mlogger = logging.getLogger("mavsdk")
    levels = {0: logging.DEBUG, 1: logging.DEBUG, 2: logging.INFO, 3: logging.WARNING}

    def handler(level, message, file, line):
        mlogger.log(levels.get(int(level), logging.INFO), "%s", message)
        return True

    mlog.log_subscribe(handler)
    _LOGS_ROUTED = True
