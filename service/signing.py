"""MAVLink 2 message signing: the key file, and the signature on a packed frame.

The MAVLink 2 signing scheme (https://mavlink.io/en/guide/message_signing.html):
a signed frame has bit 0x01 (MAVLINK_IFLAG_SIGNED) of its incompatibility
flags set, a CRC computed over that header, and 13 bytes after the CRC:

    link id (1) | timestamp (6, little-endian) | signature (6)

where the timestamp counts 10 us units since 2015-01-01 00:00 UTC and rises
on every frame of a (link id, system, component) stream, and the signature
is the first 6 bytes of SHA-256(secret key || the frame from its start byte
up to and including the timestamp). A receiver refuses a stream's frame
whose timestamp is not above the last one, and a new stream more than a
minute behind its own clock.

Two users, one reader of the key file:

- the service (service/link.py): pymavlink signs its own sends from a
  :class:`Signer`'s state, and the same signer signs the frames MAVSDK
  hands over raw (:meth:`Signer.sign_stream`), so both go out on one
  strictly rising timestamp;
- the SITL stub (sitl_stub/sim.py), which checks signatures with pymavlink
  and reads its ``--signing-key`` through :func:`read_signing_key`.

Pure: hashlib, struct, time and pymavlink's dialect (CRC seeds only); no
connection, nothing of the mapper.
"""

from __future__ import annotations

import hashlib
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as _mav
from pymavlink.generator.mavcrc import x25crc

__all__ = ["read_signing_key", "SigningKeyError", "Signer", "sign_frame", "signature_valid",
           "signing_timestamp", "SIGNING_EPOCH", "KEY_LEN", "SIGNATURE_LEN", "MAVLINK_IFLAG_SIGNED"]

#: 2015-01-01 00:00 UTC in Unix seconds: the origin of signing timestamps
SIGNING_EPOCH = 1420070400
#: signing timestamps per second (10 us units)
TICKS_PER_S = 100_000
#: bytes of a secret key
KEY_LEN = 32
#: link id + timestamp + signature, appended after the CRC
SIGNATURE_LEN = 13
MAVLINK_IFLAG_SIGNED = 0x01
STX_V2 = 0xFD
STX_V1 = 0xFE
#: header bytes including the start byte
HEADER_V2 = 10
HEADER_V1 = 6


class SigningKeyError(ValueError):
    """The key file cannot be read or holds no usable key; the message names the file."""


def read_signing_key(path) -> bytes:
    """The 32-byte secret key in file ``path``.

    The file holds 64 hexadecimal digits (the key itself), or a passphrase
    whose SHA-256 is the key (as MAVProxy's ``signing setup PASSPHRASE``
    makes it); surrounding whitespace is ignored. A file that is not text
    and is exactly 32 bytes long is taken as the raw key. Raises
    :class:`SigningKeyError` for a missing or unreadable file, an empty one,
    64 characters that are not all hex digits (a mistyped key would
    otherwise silently become a passphrase), and the all-zero key (which
    SETUP_SIGNING takes as "signing off").
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        if len(raw) != KEY_LEN:
            raise SigningKeyError(f"{path}: neither text nor a raw {KEY_LEN}-byte key") from None
        key = raw
    else:
        if not text:
            raise SigningKeyError(f"{path}: empty (expected 64 hex digits or a passphrase)")
        if len(text) == 2 * KEY_LEN:
            try:
                key = bytes.fromhex(text)
            except ValueError:
                raise SigningKeyError(f"{path}: 64 characters but not all hex digits "
                                      "(a key is 64 hex digits; a passphrase needs another length)") from None
        else:
            key = hashlib.sha256(text.encode()).digest()
    if key == bytes(KEY_LEN):
        raise SigningKeyError(f"{path}: the all-zero key turns signing off")
    return key


def signing_timestamp(unix_s: float | None = None) -> int:
    """Signing timestamp (10 us units since 2015-01-01) of Unix time ``unix_s`` (default now)."""
    t = time.time() if unix_s is None else float(unix_s)
    return max(0, int((t - SIGNING_EPOCH) * TICKS_PER_S))


def _crc(frame_wo_stx: bytes, crc_extra: int) -> int:
    c = x25crc(frame_wo_stx)
    c.accumulate(struct.pack("B", crc_extra))
    return c.crc


def _crc_extra(msgid: int, body: bytes, crc: int) -> int | None:
    """The message's CRC seed: from the dialect, else found from the frame's own CRC."""
    cls = _mav.mavlink_map.get(msgid)
    if cls is not None:
        return cls.crc_extra
    for extra in range(256):   # a message of another dialect: its seed is what makes the CRC match
        if _crc(body, extra) == crc:
            return extra
    return None


def _to_v2(frame: bytes) -> tuple[bytes, bytes, int] | None:
    """(header without STX and flags cleared, payload, msgid) of one packed frame, v1 or v2."""
    if frame[0] == STX_V2:
        plen = frame[1]
        hdr = bytearray(frame[1:HEADER_V2])
        hdr[1] &= ~MAVLINK_IFLAG_SIGNED & 0xFF
        payload = frame[HEADER_V2:HEADER_V2 + plen]
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        return bytes(hdr), payload, msgid
    if frame[0] == STX_V1:
        plen, seq, sysid, compid, msgid = frame[1:HEADER_V1]
        payload = frame[HEADER_V1:HEADER_V1 + plen].rstrip(b"\x00") or frame[HEADER_V1:HEADER_V1 + 1]
        hdr = struct.pack("<BBBBBB", len(payload), 0, 0, seq, sysid, compid) + struct.pack("<I", msgid)[:3]
        return hdr, payload, msgid
    return None


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes | None:
    """``frame`` (one packed MAVLink 1 or 2 frame, signed or not) as a MAVLink 2
    frame signed with ``key`` on ``link_id`` at ``timestamp`` (10 us units).

    Sequence number, system and component are kept; a MAVLink 1 frame is
    re-framed as MAVLink 2 (MAVLink 1 has no signature). None if the frame's
    CRC seed cannot be found (a corrupt frame of an unknown message).
    """
    parts = _to_v2(frame)
    if parts is None:
        return None
    hdr, payload, msgid = parts
    # the original CRC gives the seed of a message the dialect does not know
    if frame[0] == STX_V2:
        end = HEADER_V2 + frame[1]
        old_crc = struct.unpack("<H", frame[end:end + 2])[0]
        old_body = frame[1:end]
    else:
        end = HEADER_V1 + frame[1]
        old_crc = struct.unpack("<H", frame[end:end + 2])[0]
        old_body = frame[1:end]
    extra = _crc_extra(msgid, old_body, old_crc)
    if extra is None:
        return None
    hdr = bytearray(hdr)
    hdr[1] |= MAVLINK_IFLAG_SIGNED
    body = bytes(hdr) + payload
    out = bytes([STX_V2]) + body + struct.pack("<H", _crc(body, extra))
    out += struct.pack("<BQ", int(link_id) & 0xFF, int(timestamp))[:7]
    return out + hashlib.sha256(key + out).digest()[:6]


def signature_valid(frame: bytes, key: bytes) -> bool:
    """Whether the packed MAVLink 2 ``frame`` carries a signature made with ``key``
    (the signature only: the timestamp's freshness is the receiver's affair)."""
    if len(frame) < HEADER_V2 + 2 + SIGNATURE_LEN or frame[0] != STX_V2 or not frame[2] & MAVLINK_IFLAG_SIGNED:
        return False
    return hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def _frame_len(buf, i: int) -> int | None:
    """Length of the frame starting at ``buf[i]`` (a start byte), None if incomplete."""
    if buf[i] == STX_V2:
        if len(buf) - i < 3:
            return None
        n = HEADER_V2 + buf[i + 1] + 2 + (SIGNATURE_LEN if buf[i + 2] & MAVLINK_IFLAG_SIGNED else 0)
    else:
        if len(buf) - i < 2:
            return None
        n = HEADER_V1 + buf[i + 1] + 2
    return n if len(buf) - i >= n else None


class Signer:
    """Signs outgoing frames with one key on one link id and one rising timestamp.

    Two pymavlink ``MAVLinkSigning`` states: :attr:`state` signs (install it
    as the sending ``MAVLink`` object's ``signing``, :meth:`install`, and
    pymavlink signs its own sends from the same timestamp as
    :meth:`sign_stream`), :attr:`rx` checks what the autopilot sends (give it
    to the parser: its counters say how many frames verified, failed, came
    unsigned; every frame is accepted, since the autopilot is the one that
    refuses). Two, because the reader thread parses while the writer signs:
    :meth:`follow` carries the verified frames' timestamp over to the sender
    (the spec's rule; ArduPilot's clock runs ahead of the wall clock when a
    fast SITL sets it from its GPS). Not thread-safe: the caller holds its
    write lock around :meth:`bump` + a pymavlink send, :meth:`sign_stream`
    and :meth:`follow`.
    """

    def __init__(self, key: bytes, link_id: int = 0):
        if len(key) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
        self.key = bytes(key)
        self.state = self._state(link_id)
        self.state.sign_outgoing = True
        self.rx = self._state(link_id)
        self.frames_signed = 0
        self.frames_unsignable = 0
        self._pending = bytearray()

    def _state(self, link_id: int):
        st = _mav.MAVLinkSigning()
        st.secret_key = self.key
        st.link_id = int(link_id)
        st.allow_unsigned_callback = lambda mav, msg_id: True
        st.timestamp = signing_timestamp()
        return st

    def install(self, mav) -> None:
        """Make pymavlink ``MAVLink`` object ``mav`` sign its sends with this signer."""
        mav.signing = self.state

    def parser(self):
        """A pymavlink parser that checks signatures against :attr:`rx` (robust parsing)."""
        p = _mav.MAVLink(None)
        p.robust_parsing = True
        p.signing = self.rx
        return p

    def follow(self) -> None:
        """Raise the sending timestamp to the newest verified inbound one."""
        if self.state.timestamp <= self.rx.timestamp:
            self.state.timestamp = self.rx.timestamp + 1

    def bump(self) -> None:
        """Raise the next timestamp to the wall clock if it lags (call before a pymavlink send)."""
        now = signing_timestamp()
        if self.state.timestamp < now:
            self.state.timestamp = now

    def next_timestamp(self) -> int:
        self.bump()
        ts = self.state.timestamp
        self.state.timestamp = ts + 1
        return ts

    def sign(self, frame: bytes) -> bytes | None:
        """One packed frame, signed (see :func:`sign_frame`)."""
        out = sign_frame(frame, self.key, self.state.link_id, self.next_timestamp())
        if out is None:
            self.frames_unsignable += 1
        else:
            self.frames_signed += 1
        return out

    def sign_stream(self, data: bytes) -> bytes:
        """Bytes of whole or partial frames (MAVSDK's outgoing) -> the complete ones, signed.

        A frame cut at the end of ``data`` waits for the rest; bytes before a
        start byte are dropped, as is a frame that cannot be signed (nothing
        goes out unsigned).
        """
        buf = self._pending
        buf += data
        out = bytearray()
        i = 0
        n_buf = len(buf)
        while i < n_buf:
            if buf[i] not in (STX_V2, STX_V1):
                i += 1
                continue
            n = _frame_len(buf, i)
            if n is None:
                break
            signed = self.sign(bytes(buf[i:i + n]))
            if signed is not None:
                out += signed
            i += n
        del buf[:i]
        return bytes(out)
