"""``splinegon replay FILE.tlog --out DIR [--origin LAT,LON,ALT]``.

Reads a recorded MAVLink telemetry log with pymavlink, converts each message
to a sample (``service.telemetry``), runs the pure estimation and mapping
``Pipeline`` over them as fast as the machine allows, and writes in DIR:

- ``map.json``, ``map.geojson``: the obstacle map (docs/architecture.md, Map JSON);
- ``trajectory.csv``: the estimated trajectory, the header in docs/architecture.md, Command line;
- ``estimator.json``: the estimator report (PX4 estimator_status-like:
  fused / rejected per sensor, mean NIS, last innovations and test ratios,
  GPS quality flags, biases, events), the telemetry counters (rejected
  absurd values, duplicates, reboots) and what the decoder skipped;
- ``innovations.csv``: every gated innovation ``t,sensor,nis,test_ratio,fused``.

A truncated or corrupt log is read up to (and past) the damage: pymavlink's
parser skips bytes that do not make a valid packet (they come back as
BAD_DATA, counted); the report gives the bytes not accounted for by good
packets and the undecoded tail of a truncated file. Bad arguments and files
that hold no MAVLink at all raise ``CliError`` before anything is written;
every output file is written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
import struct
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mapping.mapio import atomic_write_text
from service.errors import CliError
from service.pipeline import TRAJECTORY_HEADER, Pipeline
from service.telemetry import TelemetryDecoder

__all__ = ["main", "parse_origin", "read_log", "replay", "DecodeReport"]

#: tlog record header: 8-byte big-endian timestamp before every packet
TLOG_STAMP_BYTES = 8
#: refresh the progress display every this many messages
PROGRESS_EVERY = 4096
#: ... (fast reader) every this many bytes
PROGRESS_BYTES = 1 << 18
#: a resync point must carry a tlog stamp this close to the last good one, s
#: (pymavlink's scan_timestamp uses the same three days)
RESYNC_MAX_DT_S = 3 * 24 * 3600.0
#: reader exceptions in a row at one file position before the rest is given up
MAX_STUCK_ERRORS = 100


@dataclass
class DecodeReport:
    """What the pymavlink reader made of a file (bytes and message counts)."""

    path: str
    file_bytes: int = 0
    messages: int = 0
    bad_data: int = 0
    bad_data_bytes: int = 0
    #: bytes not inside a good packet or its tlog timestamp (damage, resync, tail)
    bytes_skipped: int = 0
    #: bytes left undecoded at the end of the file (a truncated last packet)
    tail_bytes: int = 0
    reader_errors: int = 0
    #: the reader kept failing without moving on: the rest of the file was given up
    stalled: bool = False
    types: dict = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def damaged(self) -> bool:
        return self.bytes_skipped > 0 or self.bad_data > 0 or self.reader_errors > 0 or self.stalled


def parse_origin(text: str | None):
    """``"LAT,LON,ALT"`` (degrees, degrees, m AMSL) -> tuple, or None; CliError if malformed."""
    if text is None:
        return None
    parts = text.split(",")
    if len(parts) != 3:
        raise CliError(f"--origin must be LAT,LON,ALT (three numbers), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise CliError(f"--origin must be LAT,LON,ALT (three numbers), got {text!r}") from None
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise CliError(f"--origin has a non-finite number: {text!r}")
    if not -90.0 <= lat <= 90.0:
        raise CliError(f"--origin latitude {lat} is outside [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise CliError(f"--origin longitude {lon} is outside [-180, 180]")
    return lat, lon, alt


def read_log(path, sink, progress=None, *, reader: str = "fast") -> DecodeReport:
    """Decode every packet of the .tlog at ``path``; call ``sink(msg)`` for each good one.

    ``progress(bytes_read, file_bytes)`` is called now and then. Returns the
    ``DecodeReport``. ``reader``: ``"fast"`` (default) frames the tlog records
    itself and hands each packet to pymavlink's ``MAVLink.decode`` (CRC checked,
    the same message objects); ``"pymavlink"`` reads through
    ``mavutil.mavlink_connection(...).recv_msg`` byte-stream parsing (about 2.5x
    slower; kept for comparison, bench/bench_replay.py).
    """
    if reader == "fast":
        return _read_log_fast(Path(path), sink, progress)
    if reader != "pymavlink":
        raise ValueError(f"read_log: reader must be 'fast' or 'pymavlink', got {reader!r}")
    return _read_log_mavutil(Path(path), sink, progress)


def _v2_dialect():
    from pymavlink import mavutil

    # the MAVLink 2 module of mavutil's dialect decodes MAVLink 1 packets too
    import importlib

    return importlib.import_module(f"pymavlink.dialects.v20.{mavutil.current_dialect}")


def _read_log_fast(path: Path, sink, progress) -> DecodeReport:
    """tlog framing done here: [8-byte big-endian usec][packet], repeated.

    A record whose packet does not decode (bad marker, length, CRC) starts a
    resync: the next offset whose packet decodes and whose timestamp lies
    within ``RESYNC_MAX_DT_S`` of the last good one (pymavlink's
    scan_timestamp rule) is taken; the bytes in between count as one run of
    bad data. The per-byte state machine, the per-message bookkeeping of
    mavutil (copies of every instanced message, timestamps from the wall
    clock) and the index mavmmaplog builds of the whole file first are what
    this saves.
    """
    dialect = _v2_dialect()
    mav = dialect.MAVLink(None)
    decode = mav.decode
    MAVError = dialect.MAVError
    quick = _QuickDecoder(dialect)
    quick_decode = quick.decode
    rep = DecodeReport(str(path), file_bytes=path.stat().st_size)
    t0 = time.perf_counter()
    data = path.read_bytes()
    size = len(data)
    types: Counter = Counter()
    n = 0
    good_bytes = 0
    last_stamp = None
    next_progress = PROGRESS_BYTES

    def packet_at(ofs):
        """(message, end offset) of the record at ``ofs``, or None if it is not a good one."""
        p = ofs + TLOG_STAMP_BYTES
        if p + 1 >= size:
            return None
        mk = data[p]
        if mk == 0xFD:
            if p + 10 > size:
                return None
            end = p + data[p + 1] + 12 + (13 if data[p + 2] & 1 else 0)
            if end <= size:
                m = quick_decode(data, p, end)
                if m is not None:
                    return m, end
        elif mk == 0xFE:
            end = p + data[p + 1] + 8
        else:
            return None
        if end > size:
            return None
        try:
            return decode(bytearray(data[p:end])), end
        except (MAVError, ValueError, TypeError, IndexError, struct.error):
            return None

    ofs = 0
    while ofs + TLOG_STAMP_BYTES < size:
        got = packet_at(ofs)
        if got is None:
            # resync: the next record start that decodes with a plausible stamp
            q = ofs + 1
            while True:
                i1 = data.find(b"\xfd", q + TLOG_STAMP_BYTES)
                i2 = data.find(b"\xfe", q + TLOG_STAMP_BYTES)
                cands = [i for i in (i1, i2) if i >= 0]
                if not cands:
                    break
                q = min(cands) - TLOG_STAMP_BYTES
                if last_stamp is None or abs(_stamp(data, q) - last_stamp) <= RESYNC_MAX_DT_S:
                    got = packet_at(q)
                    if got is not None:
                        break
                q += 1
            if got is None:
                # nothing decodable after ``ofs``: a truncated last packet or junk
                rep.tail_bytes = size - ofs
                break
            rep.bad_data += 1
            rep.bad_data_bytes += q - ofs
            ofs = q
        msg, end = got
        last_stamp = _stamp(data, ofs)
        msg._timestamp = last_stamp
        good_bytes += end - ofs
        ofs = end
        if msg.get_type() == "BAD_DATA":
            continue
        n += 1
        types[msg.get_type()] += 1
        sink(msg)
        if progress is not None and ofs >= next_progress:
            progress(ofs, size)
            next_progress = ofs + PROGRESS_BYTES
    if 0 < size - ofs <= TLOG_STAMP_BYTES:
        rep.tail_bytes = size - ofs
    return _finish(rep, n, types, good_bytes, t0, progress)


def _finish(rep, n, types, good_bytes, t0, progress):
    """Fill in the report's totals at the end of a read (both readers)."""
    rep.messages = n
    rep.types = dict(types)
    rep.bytes_skipped = max(0, rep.file_bytes - good_bytes)
    rep.wall_s = time.perf_counter() - t0
    if progress is not None:
        progress(rep.file_bytes, rep.file_bytes)
    return rep


class _QuickDecoder:
    """pymavlink's ``MAVLink.decode`` for the common case, without its per-call
    overheads: an unsigned MAVLink 2 packet of a message without strings
    (IMU, ATTITUDE, GPS, OBSTACLE_DISTANCE, ...). Same CRC check (CRC-16/MCRF4XX with the
    type's crc_extra), the same zero-filling of truncated payloads, the same
    message class and attributes. ``decode`` returns None for anything else,
    and for a bad CRC; the caller then asks pymavlink, which decides."""

    def __init__(self, dialect):
        self._d = dialect
        self._crc = getattr(dialect, "mcrf4xx", None)
        self._plans: dict = {}

    def _plan(self, msgid):
        cls = self._d.mavlink_map.get(msgid)
        if cls is None or self._crc is None or any(c in cls.unpacker.format for c in "sc"):
            return False
        lens = list(cls.lengths)
        if sum(lens) == len(lens):
            order = None if list(cls.orders) == list(range(len(cls.orders))) else tuple(cls.orders)
        else:
            # (length, index in the unpacked tuple) per field in declaration order,
            # as pymavlink's decode walks them; arrays come back as lists
            order = [(lens[o], sum(lens[:o])) for o in cls.orders]
        return cls, bytes((cls.crc_extra,)), cls.unpacker.size, cls.unpacker.unpack, order

    def decode(self, data, p, end):
        """The message in ``data[p:end]`` (a whole MAVLink 2 packet), or None."""
        if data[p + 2] & 1:
            return None
        msgid = data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16)
        plan = self._plans.get(msgid)
        if plan is None:
            plan = self._plans[msgid] = self._plan(msgid)
        if plan is False:
            return None
        cls, extra, csize, unpack, order = plan
        crc = self._crc(extra, self._crc(data[p + 1:end - 2], 0xFFFF))
        if crc != data[end - 2] | (data[end - 1] << 8):
            return None
        payload = data[p + 10:end - 2]
        if len(payload) != csize:
            payload = payload[:csize] if len(payload) > csize else payload + bytes(csize - len(payload))
        t = unpack(payload)
        if order is None:
            m = cls(*t)
        elif type(order) is tuple:
            m = cls(*[t[i] for i in order])
        else:
            m = cls(*[t[i] if n == 1 else list(t[i:i + n]) for n, i in order])
        msgbuf = bytearray(data[p:end])
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-2]
        m._crc = crc
        m._header = self._d.MAVLink_header(msgid, 0, data[p + 3], data[p + 1], data[p + 4],
                                           data[p + 5], data[p + 6])
        return m


def _stamp(data, ofs) -> float:
    """The tlog record stamp at ``ofs`` (s since the epoch)."""
    return int.from_bytes(data[ofs:ofs + TLOG_STAMP_BYTES], "big") * 1e-6


def _read_log_mavutil(path: Path, sink, progress=None) -> DecodeReport:
    """``read_log`` through mavutil's byte-stream parser (the reference reader)."""
    from service.conventions import use_mavlink2

    mavutil = use_mavlink2()
    path = Path(path)
    rep = DecodeReport(str(path), file_bytes=path.stat().st_size)
    t0 = time.perf_counter()
    mlog = mavutil.mavlink_connection(str(path), robust_parsing=True)
    types: Counter = Counter()
    good_bytes = 0
    n = 0
    stuck_at, stuck = -1, 0
    recv = mlog.recv_msg
    try:
        while True:
            try:
                msg = recv()
            except Exception:  # noqa: BLE001 - a damaged packet must not end the replay
                rep.reader_errors += 1
                pos = mlog.f.tell()
                if pos == stuck_at:
                    stuck += 1
                    if stuck >= MAX_STUCK_ERRORS:
                        rep.stalled = True
                        break
                else:
                    stuck_at, stuck = pos, 0
                continue
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                rep.bad_data += 1
                rep.bad_data_bytes += len(msg.data)
                continue
            n += 1
            types[mtype] += 1
            good_bytes += len(msg.get_msgbuf()) + TLOG_STAMP_BYTES
            sink(msg)
            if progress is not None and n % PROGRESS_EVERY == 0:
                progress(mlog.f.tell(), rep.file_bytes)
        mav = mlog.mav
        rep.tail_bytes = max(0, len(mav.buf) - mav.buf_index) if hasattr(mav, "buf_index") else 0
    finally:
        mlog.close()
    return _finish(rep, n, types, good_bytes, t0, progress)


def _trajectory_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TRAJECTORY_HEADER)
    for t, lat, lon, x, y, h, sx, sy in rows:
        w.writerow((f"{t:.3f}", f"{lat:.8f}", f"{lon:.8f}", f"{x:.3f}", f"{y:.3f}",
                    f"{h:.5f}", f"{sx:.3f}", f"{sy:.3f}"))
    return buf.getvalue()


def _innovations_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(("t", "sensor", "nis", "test_ratio", "fused"))
    for t, sensor, nis, ratio, ok in rows:
        w.writerow((f"{t:.3f}", sensor, f"{nis:.4f}", f"{ratio:.4f}", int(ok)))
    return buf.getvalue()


def _jsonable(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if hasattr(o, "item"):
        return _jsonable(o.item())
    return o


def replay(path, out_dir, origin=None, *, progress=None, mapping: bool = True,
           vehicle: str = "uav1") -> dict:
    """Replay the .tlog at ``path`` into ``out_dir``; return the estimator report dict.

    ``origin``: (lat, lon, alt) or None for the first good GPS fix.
    ``progress``: callable(bytes_read, total) or None.
    """
    path = Path(path)
    out_dir = Path(out_dir)
    if not path.exists():
        raise CliError(f"no such file: {path}")
    if not path.is_file():
        raise CliError(f"not a file: {path}")
    decoder = TelemetryDecoder()
    pipe = Pipeline(origin=origin, mapping=mapping)
    convert = decoder.convert
    feed = pipe.feed

    def sink(msg):
        s = convert(msg)
        if s is not None:
            feed(s)

    try:
        rep = read_log(path, sink, progress)
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}") from None
    if rep.messages == 0:
        raise CliError(f"{path}: no MAVLink packets found (not a .tlog?)")
    if pipe.origin is None:
        raise CliError(f"{path}: no good GPS fix in the log to take as origin; give --origin LAT,LON,ALT")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create output directory {out_dir}: {exc.strerror or exc}") from None

    status = pipe.ekf.status()
    events = decoder.events + pipe.events
    events.sort(key=lambda e: e["t"])
    report = {
        "schema": "splinegon.estimator/1",
        "log": asdict(rep) | {"damaged": rep.damaged},
        "origin": dict(zip(("lat", "lon", "alt"), pipe.origin)),
        "telemetry": {"counters": dict(decoder.counters), "reboots": decoder.reboots},
        "pipeline": pipe.stats,
        "estimator": status,
        "state": pipe.state(),
        "events": events,
    }
    t_end = pipe.ekf.t if pipe.ekf.initialized else 0.0
    if pipe.map is not None:
        from mapping import map_document, write_map_geojson, write_map_json

        doc = map_document(pipe.map.obstacles, origin=pipe.origin, vehicle=vehicle, t=t_end)
        write_map_json(out_dir / "map.json", doc)
        write_map_geojson(out_dir / "map.geojson", doc)
        report["map"] = {"obstacles": len(pipe.map.obstacles),
                         "closed": sum(1 for o in pipe.map.obstacles if o.closed)}
    atomic_write_text(out_dir / "trajectory.csv", _trajectory_csv(pipe.trajectory_rows))
    atomic_write_text(out_dir / "innovations.csv", _innovations_csv(pipe.ekf.innovations))
    atomic_write_text(out_dir / "estimator.json", json.dumps(_jsonable(report), indent=1))
    return report


def _print_summary(report: dict, out_dir, file=None) -> None:
    log = report["log"]
    est = report["estimator"]["sensors"]
    lines = [f"replayed {log['messages']} messages in {log['wall_s']:.2f} s "
             f"({log['messages'] / max(log['wall_s'], 1e-9):.0f} msg/s)"]
    if log["damaged"]:
        lines.append(f"damaged log: skipped {log['bytes_skipped']} bytes, {log['bad_data']} bad packets, "
                     f"{log['tail_bytes']} bytes of a truncated last packet")
    for k, v in est.items():
        lines.append(f"{k}: fused {v['fused']}, rejected {v['rejected']}")
    if "map" in report:
        lines.append(f"map: {report['map']['obstacles']} obstacles ({report['map']['closed']} closed)")
    lines.append(f"wrote {out_dir}")
    print("\n".join(lines), file=file if file is not None else sys.stdout)


def main(args) -> int:
    """Entry point for ``splinegon replay`` (args: tlog, out, origin)."""
    origin = parse_origin(getattr(args, "origin", None))
    bar = None
    progress = None
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TaskProgressColumn, TimeRemainingColumn

        # on stderr, the terminal asked about; the summary goes to stdout
        bar = Progress("replay", BarColumn(), TaskProgressColumn(), TimeRemainingColumn(),
                       console=Console(stderr=True, force_terminal=True), transient=True)
        task = bar.add_task("replay", total=None)

        def _advance(done, total):
            bar.update(task, completed=done, total=total)

        progress = _advance
        bar.start()
    try:
        report = replay(args.tlog, args.out, origin, progress=progress)
    finally:
        if bar is not None:
            bar.stop()
    _print_summary(report, args.out)
    return 0
