"""MAVLink endpoints (asyncio): tcpin, udpin, udpout; one :class:`Link` per peer.

URLs use pymavlink's syntax: ``tcpin:HOST:PORT`` a TCP server taking any
number of clients, ``udpin:HOST:PORT`` listening and answering every peer it
has heard from, ``udpout:HOST:PORT`` sending to one peer (and reading its
replies). Port 0 binds an ephemeral port (see :attr:`Endpoint.port`).

Each link has its own parser, its own mission-transfer state and its own
faults (packet loss and corruption, each direction), so every client is
served independently. Bytes are only moved here; what they mean is decided by
autopilot.py and its parts.
"""

from __future__ import annotations

import asyncio
import logging
import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["parse_url", "Link", "Endpoint", "open_endpoint"]

log = logging.getLogger(__name__)

#: a link whose peer does not read is not fed past this (bytes queued in the OS/asyncio)
MAX_BACKLOG = 4 * 1024 * 1024
#: the kernel's send buffer of a TCP client socket (bytes). Left to autotuning it grows to
#: megabytes, and every reply then queues behind seconds of telemetry the peer has not read
#: yet (a flight-test client that lost the CPU for 3 s got its COMMAND_ACK after 44k
#: messages): with a small one, a peer that falls behind shows up in asyncio's buffer.
TCP_SNDBUF = 64 * 1024
#: stream messages are skipped on a link while more than this is waiting to be written
#: (bytes), as ArduPilot skips a stream message when its port has no tx space; replies and
#: events are always queued, so they reach the peer after at most this much telemetry.
TX_SPACE = 16 * 1024
#: while a link is receiving a mission (or fence, rally) its streams are sent at
#: most this often (sim s) by the strict stub, as ArduPlane does: measured against ArduPlane SITL
#: 4.7 at 5x (2026-12-17), ATTITUDE, RAW_IMU and GLOBAL_POSITION_INT fell from
#: 50 Hz to 10 Hz on the uploading port during every upload
RECEIVING_STREAM_INTERVAL_S = 0.1
#: datagrams carry whole frames, at most this many bytes
UDP_MTU = 1400
#: mean MAVLink frame length (bytes); turns a per-message corruption rate into a per-byte one
MEAN_FRAME_LEN = 40
#: transfers adapt their re-request interval to this multiple of the link's turnaround
TURNAROUND_FACTOR = 4.0


def parse_url(url: str) -> tuple[str, str, int]:
    """(kind, host, port) from ``tcpin:H:P`` / ``udpin:H:P`` / ``udpout:H:P`` (also ``udp:`` = udpin)."""
    parts = url.split(":")
    if len(parts) != 3:
        raise ValueError(f"bad endpoint {url!r}: expected KIND:HOST:PORT")
    kind, host, port = parts
    kind = {"udp": "udpin", "tcpout": "tcp"}.get(kind, kind)
    if kind not in ("tcpin", "udpin", "udpout", "tcp"):
        raise ValueError(f"bad endpoint {url!r}: kind must be tcpin, udpin or udpout")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad endpoint {url!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"bad endpoint {url!r}: port out of range")
    return kind, host, p


class Link:
    """One peer: parser, faults, outgoing queue, per-link protocol state."""

    def __init__(self, hub, name: str, url: str, write, is_udp: bool):
        self.hub = hub            # the Simulator (or proxy): rng, faults, handle(), signing
        self.name = name
        self.url = url
        self._write = write
        self.is_udp = is_udp
        self.parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser.robust_parsing = True
        hub.setup_parser_signing(self.parser)
        self.loss, self.corruption = hub.link_faults(url)
        self.out: list[bytes] = []
        self._out_bytes = 0
        self.uploads = {}
        #: message id -> sim s between messages (-1: off), from MAV_CMD_SET_MESSAGE_INTERVAL
        self.intervals: dict = {}
        self._last_sent: dict = {}
        #: mission_type -> (last seq, MISSION_ACK result, wall time) of the last finished upload
        self.completed = {}
        #: (due wall time, peer, mission_type) of repeats of a final MISSION_ACK
        self.pending_acks = []
        self.prefers_int = True
        self.request_reboot = False
        self._turnaround = None
        self.closed = False
        self.backlog = lambda: 0
        setup = getattr(hub, "setup_link", None)
        if setup is not None:
            setup(self)
        self.stats = {"rx_bytes": 0, "tx_bytes": 0, "rx_msgs": 0, "tx_msgs": 0, "bad_frames": 0,
                      "dropped_rx": 0, "dropped_tx": 0, "corrupted_tx": 0, "corrupted_rx_bytes": 0,
                      "rejected_unsigned": 0, "backlog_drops": 0, "stream_skips": 0}

    # -- outgoing --
    def send(self, msg) -> None:
        """Queue one message (packed with the hub's encoder: shared sequence numbers)."""
        self.queue(self.hub.pack(msg))

    def queue(self, buf: bytes, stream: bool = False) -> None:
        """Queue one packed frame, through this link's faults; a ``stream`` frame (periodic
        telemetry) is skipped while the peer is behind (see TX_SPACE)."""
        if self.closed or not self.hub.link_up():
            return
        if stream and self._out_bytes + self.backlog() > TX_SPACE:
            self.stats["stream_skips"] += 1
            return
        rng = self.hub.rng
        if self.loss > 0 and rng.random() * 100 < self.loss:
            self.stats["dropped_tx"] += 1
            return
        if self.corruption > 0 and rng.random() * 100 < self.corruption:
            b = bytearray(buf)
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
            buf = bytes(b)
            self.stats["corrupted_tx"] += 1
        self.out.append(buf)
        self._out_bytes += len(buf)

    def wants(self, msg_id: int, t: float, slowed: bool = False) -> bool:
        """Whether a broadcast message ``msg_id`` at sim time ``t`` (s) passes this link's
        interval; ``slowed``: at most every RECEIVING_STREAM_INTERVAL_S while the link
        receives a mission (the stub's strict level)."""
        iv = self.intervals.get(msg_id)
        if iv is not None and iv < 0:
            return False
        if slowed and self.uploads:
            iv = max(iv or 0.0, RECEIVING_STREAM_INTERVAL_S)
        if iv is None:
            return True
        last = self._last_sent.get(msg_id)
        # half a step of slack so that an interval equal to the world's period keeps every message
        if last is not None and t - last < iv - 1e-4:
            return False
        self._last_sent[msg_id] = t
        return True

    def flush(self) -> None:
        """Write everything queued (UDP: datagrams of whole frames)."""
        if not self.out or self.closed:
            self.out.clear()
            self._out_bytes = 0
            return
        if self.backlog() > MAX_BACKLOG:
            self.stats["backlog_drops"] += len(self.out)
            self.out.clear()
            self._out_bytes = 0
            return
        frames, self.out = self.out, []
        self._out_bytes = 0
        self.stats["tx_msgs"] += len(frames)
        try:
            if self.is_udp:
                chunk, size = [], 0
                for f in frames:
                    if size + len(f) > UDP_MTU and chunk:
                        self._write(b"".join(chunk))
                        chunk, size = [], 0
                    chunk.append(f)
                    size += len(f)
                if chunk:
                    self._write(b"".join(chunk))
            else:
                self._write(b"".join(frames))
        except (OSError, RuntimeError) as exc:     # peer went away mid-write
            log.debug("%s: write failed: %s", self.name, exc)
            self.closed = True
        self.stats["tx_bytes"] += sum(len(f) for f in frames)

    # -- incoming --
    def feed(self, data: bytes) -> None:
        """Bytes from the peer: faults, parse, hand each good message to the hub."""
        self.stats["rx_bytes"] += len(data)
        if not self.hub.link_up() or not self.hub.accepting():
            return
        rng = self.hub.rng
        if self.corruption > 0:
            p = self.corruption / 100.0 / MEAN_FRAME_LEN
            flips = rng.random(len(data)) < p
            if flips.any():
                b = bytearray(data)
                for i in flips.nonzero()[0]:
                    b[i] ^= 1 << int(rng.integers(0, 8))
                data = bytes(b)
                self.stats["corrupted_rx_bytes"] += int(flips.sum())
        msgs = self.parser.parse_buffer(data) or []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")):
                    self.stats["rejected_unsigned"] += 1
                    self.hub.count("rejected_unsigned")
                else:
                    self.stats["bad_frames"] += 1
                    self.hub.count("bad_frames")
                continue
            if self.loss > 0 and rng.random() * 100 < self.loss:
                self.stats["dropped_rx"] += 1
                continue
            self.stats["rx_msgs"] += 1
            self.hub.handle(self, m)
        # answer at once rather than at the next sim step: transfers run at wire speed
        self.hub.flush_all()

    # -- transfer pacing --
    def note_turnaround(self, dt: float) -> None:
        """Record how long the peer took to answer one request (wall s)."""
        if dt <= 0:
            return
        self._turnaround = dt if self._turnaround is None else 0.8 * self._turnaround + 0.2 * dt

    def retry_interval(self) -> float:
        """Wall seconds to wait for an item before requesting it again."""
        from sitl_stub.mission_protocol import ITEM_RETRY_MAX_S, ITEM_RETRY_MIN_S
        if self._turnaround is None:
            return ITEM_RETRY_MAX_S
        return min(ITEM_RETRY_MAX_S, max(ITEM_RETRY_MIN_S, TURNAROUND_FACTOR * self._turnaround))


class Endpoint:
    """One listening or sending endpoint and its links."""

    def __init__(self, hub, url: str):
        self.hub = hub
        self.url = url
        self.kind, self.host, self.port = parse_url(url)
        self.links: dict = {}
        self._server = None
        self._transport = None
        self._n = 0

    @property
    def bound_url(self) -> str:
        """The URL with the port actually bound."""
        return f"{self.kind}:{self.host}:{self.port}"

    async def open(self) -> None:
        """Bind (tcpin, udpin) or connect (tcp, udpout)."""
        loop = asyncio.get_running_loop()
        if self.kind == "tcpin":
            self._server = await asyncio.start_server(self._on_client, self.host, self.port)
            self.port = self._server.sockets[0].getsockname()[1]
        elif self.kind == "tcp":
            reader, writer = await asyncio.open_connection(self.host, self.port)
            asyncio.ensure_future(self._on_client(reader, writer))
        elif self.kind == "udpin":
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(self.host, self.port))
            self.port = self._transport.get_extra_info("sockname")[1]
        else:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), remote_addr=(self.host, self.port))
            peer = (self.host, self.port)
            self._udp_link(peer, lambda data: self._transport.sendto(data))

    def _udp_link(self, addr, write) -> Link:
        link = self.links.get(addr)
        if link is None:
            link = Link(self.hub, f"{self.url}<{addr[0]}:{addr[1]}>", self.url, write, True)
            self.links[addr] = link
        return link

    async def _on_client(self, reader, writer):
        self._n += 1
        key = ("tcp", self._n)
        sock = writer.get_extra_info("socket")
        if sock is not None and TCP_SNDBUF:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, TCP_SNDBUF)
            except OSError:
                pass
        link = Link(self.hub, f"{self.url}#{self._n}", self.url, writer.write, False)
        link.backlog = writer.transport.get_write_buffer_size
        self.links[key] = link
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                link.feed(data)
        except (ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            pass        # the stub is shutting down
        finally:
            link.closed = True
            self.links.pop(key, None)
            try:
                writer.close()
            except RuntimeError:
                pass

    def all_links(self):
        """The endpoint's live links."""
        return list(self.links.values())

    def close(self) -> None:
        """Stop serving and mark every link closed."""
        if self._server is not None:
            self._server.close()
            if hasattr(self._server, "close_clients"):
                self._server.close_clients()
        if self._transport is not None:
            self._transport.close()
        for link in self.links.values():
            link.closed = True


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, ep: Endpoint):
        self.ep = ep

    def datagram_received(self, data, addr):
        ep = self.ep
        if ep.kind == "udpout":
            link = next(iter(ep.links.values()))
        else:
            link = ep._udp_link(addr, lambda d, a=addr: ep._transport.sendto(d, a))
        link.feed(data)

    def error_received(self, exc):   # ICMP port unreachable from a peer that left
        log.debug("%s: %s", self.ep.url, exc)


async def open_endpoint(hub, url: str) -> Endpoint:
    """Open one endpoint for ``hub``; raises ValueError/OSError on a bad or busy URL."""
    ep = Endpoint(hub, url)
    await ep.open()
    return ep


class EndpointHost:
    """What the simulator and the proxy share about their client endpoints.

    The host keeps its opened endpoints in ``self.endpoints``.
    """

    endpoints: list

    def flush_all(self) -> None:
        """Write every client link's queued frames."""
        for lk in self.links:
            lk.flush()

    @property
    def links(self):
        """Every live link of every endpoint."""
        return [lk for ep in self.endpoints for lk in ep.all_links()]

    @property
    def ports(self) -> list[int]:
        """Bound port of each endpoint, in the order given."""
        return [ep.port for ep in self.endpoints]
