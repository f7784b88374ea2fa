"""``splinegon fleet``: the fleet map fuser, one per zenoh network (the ground station's).

Subscribes to every vehicle's map (``splinegon/*/map``, the fleet's own key
excluded), fuses the latest of each with :class:`mapping.fusion.FleetFusion`
and publishes the result on ``splinegon/fleet/map`` (docs/architecture.md,
The fleet map), with a queryable answering the latest for late joiners and
the liveliness token ``splinegon/fleet/alive``: the same :class:`service.bus.Bus`
a vehicle's service uses, under the name ``fleet``.

Threads: zenoh's callback only keeps the newest payload per vehicle and wakes
the fuser thread, so zenoh is never blocked; the fuser takes whatever
arrived meanwhile (maps that arrive while it fuses are coalesced into the
next fusion, never queued), fuses and publishes. At start, and when a
vehicle's liveliness token appears, it ``get``s the vehicles' maps from their
services' queryables, so a fuser started after the vehicles has their maps
at once. ``--out FILE`` also keeps the latest fleet map in a map.json
(for ``splinegon plot``).

Stamps (for the latency figure of bench/bench_fleet.py): a vehicle map's
optional ``stamp.scan_rx_unix`` (the wall time the service received the scan
that changed it) is kept per vehicle; the fused map's ``stamp`` is
``{"scan_rx_unix": newest of them, "vehicles": {v: that vehicle's}, "fused_unix": when published}``.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from mapping.fusion import FLEET_VEHICLE, FleetFusion
from mapping.mapio import write_map_json
from service.bus import Bus, dumps, keys, make_config
from service.errors import CliError
from service.geodesy import enu_between

__all__ = ["FleetService", "main", "extend_parser", "MAPS_KEY", "DEFAULT_CONNECT"]

log = logging.getLogger(__name__)

#: every vehicle's map (the fleet's own is among them and is skipped)
MAPS_KEY = "splinegon/*/map"
ALIVE_KEY = "splinegon/*/alive"
#: the router ``splinegon demo`` and ``splinegon router`` listen on by default
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: s a ``get`` of the vehicles' maps waits for replies
GET_TIMEOUT_S = 2.0
#: s the fuser thread sleeps when nothing arrives (it is woken on arrival)
IDLE_S = 0.5
#: s between writes of ``--out`` (and once at exit)
WRITE_EVERY_S = 1.0


def _vehicle_of(key: str) -> str | None:
    parts = str(key).split("/")
    if len(parts) == 3 and parts[0] == "splinegon" and parts[2] in ("map", "alive"):
        return parts[1]
    return None


def _t(doc) -> float:
    t = doc.get("t")
    return float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else float("-inf")


class FleetService:
    """The fuser: vehicle maps in, the fleet map out on ``splinegon/fleet/map``.

    Parameters
    ----------
    config : zenoh.Config
        from :func:`service.bus.make_config`.
    fusion : FleetFusion or None
        the pure fusion (a new one, converting with :func:`service.geodesy.enu_between`, if None).
    """

    def __init__(self, config, fusion: FleetFusion | None = None, out: str | None = None):
        import zenoh

        self.fusion = fusion or FleetFusion(convert=enu_between)
        self.bus = Bus(FLEET_VEHICLE, config)
        self.keys = keys(FLEET_VEHICLE)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending: dict[str, bytes] = {}
        self._refetch = True
        self.stamps: dict[str, float] = {}
        self._bytes: dict[int, tuple] = {}
        self.out = out
        self._last_doc: dict | None = None
        self._last_write = -float("inf")
        self.counts = {"received": 0, "coalesced": 0, "undecodable": 0, "published": 0, "fetched": 0,
                       "stale": 0}
        self.fuse_s: list[float] = []
        s = self.bus.session
        self._sub = s.declare_subscriber(MAPS_KEY, self._on_map)
        self._alive = s.liveliness().declare_subscriber(ALIVE_KEY, self._on_alive, history=True)
        self._zenoh = zenoh
        self._thread = threading.Thread(target=self._run, name="fleet-fuser", daemon=True)
        self._thread.start()

    # -- zenoh's threads: keep the newest, wake the fuser -----------------------------
    def _take(self, vehicle: str, payload: bytes) -> None:
        with self._lock:
            if vehicle in self._pending:
                self.counts["coalesced"] += 1
            self._pending[vehicle] = payload
            self.counts["received"] += 1
        self._wake.set()

    def _on_map(self, sample) -> None:
        v = _vehicle_of(sample.key_expr)
        if v is None or v == FLEET_VEHICLE:
            return
        self._take(v, sample.payload.to_bytes())

    def _on_alive(self, sample) -> None:
        v = _vehicle_of(sample.key_expr)
        if v is not None and v != FLEET_VEHICLE and sample.kind == self._zenoh.SampleKind.PUT:
            self._refetch = True   # a vehicle (or its router) came back: ask for its map
            self._wake.set()

    # -- the fuser thread ---------------------------------------------------------------
    def _fetch(self) -> None:
        """Ask every vehicle's service for its latest map; the replies arrive on
        zenoh's thread like samples (the fuser thread never waits for them)."""
        try:
            self.bus.session.get(MAPS_KEY, self._on_reply, timeout=GET_TIMEOUT_S)
        except self._zenoh.ZError as exc:  # a session closing under us
            log.debug("fleet: get of the vehicles' maps failed: %s", exc)

    def _on_reply(self, reply) -> None:
        if reply.ok is None:
            return
        v = _vehicle_of(reply.ok.key_expr)
        if v is not None and v != FLEET_VEHICLE:
            self.counts["fetched"] += 1
            self._take(v, reply.ok.payload.to_bytes())

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(IDLE_S)
            self._wake.clear()
            if self._refetch:
                self._refetch = False
                self._fetch()
            with self._lock:
                pending, self._pending = self._pending, {}
            if pending and not self._stop.is_set():
                try:
                    self._fuse(pending)
                except Exception:  # noqa: BLE001 - one bad fusion must not stop the fleet map
                    log.exception("fleet: fusion failed")

    def _fuse(self, pending: dict[str, bytes]) -> None:
        t0 = time.monotonic()
        changed = False
        for v, payload in pending.items():
            try:
                doc = json.loads(payload)
            except ValueError:
                self.counts["undecodable"] += 1
                continue
            if not isinstance(doc, dict) or doc.get("vehicle") != v:
                self.counts["undecodable"] += 1
                continue
            old = self.fusion.maps.get(v)
            if old is not None and _t(doc) < _t(old):
                self.counts["stale"] += 1   # a get's reply older than a sample already fused
                continue
            st = doc.get("stamp")
            if isinstance(st, dict) and isinstance(st.get("scan_rx_unix"), (int, float)):
                self.stamps[v] = float(st["scan_rx_unix"])
            changed |= self.fusion.update(doc)
        if not changed:
            return
        doc = self.fusion.document()
        if self.stamps:
            doc["stamp"] = {"scan_rx_unix": max(self.stamps.values()),
                            "vehicles": dict(sorted(self.stamps.items())), "fused_unix": time.time()}
        self.bus.publish_map(self._serialise(doc))
        self.counts["published"] += 1
        self._last_doc = doc
        if self.out and time.monotonic() - self._last_write >= WRITE_EVERY_S:
            self.write()
        self.fuse_s.append(time.monotonic() - t0)
        del self.fuse_s[:-1000]

    def write(self) -> None:
        """Write the latest fleet map to ``out`` (validated, atomically), if any."""
        if self.out and self._last_doc is not None:
            write_map_json(self.out, self._last_doc)
            self._last_write = time.monotonic()

    def _serialise(self, doc: dict) -> bytes:
        """The fleet map's JSON bytes; an obstacle the fusion left unchanged (the
        same object) keeps its bytes from the previous publication."""
        parts, cache = [], {}
        for ob in doc["obstacles"]:
            hit = self._bytes.get(ob["id"])
            if hit is None or hit[0] is not ob:
                hit = (ob, dumps(ob))
            cache[ob["id"]] = hit
            parts.append(hit[1])
        self._bytes = cache
        head = dumps({**doc, "obstacles": None})
        return head.replace(b'"obstacles":null', b'"obstacles":[' + b",".join(parts) + b"]", 1)

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(5.0)
        try:
            self.write()
        except OSError as exc:  # said, but the session still closes
            log.error("fleet: cannot write %s: %s", self.out, exc)
        for obj in (self._sub, self._alive):
            try:
                obj.undeclare()
            except self._zenoh.ZError:
                pass
        self.bus.close()


def extend_parser(p) -> None:
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help=f"router endpoint, repeatable (default without a config file: {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh 1.x JSON5 config file")
    p.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: no limit)")
    p.add_argument("--out", metavar="FILE.json", default=None,
                   help="also keep the latest fleet map in this map.json (written atomically, at most every "
                        f"{WRITE_EVERY_S:g} s, and at exit), for splinegon plot")


def main(args) -> int:
    """``splinegon fleet``: run the fuser until SIGINT/SIGTERM (or ``--duration``), exit 0."""
    connect = args.zenoh_connect or ([] if args.zenoh_config else [DEFAULT_CONNECT])
    cfg = make_config(args.zenoh_config, connect=connect)
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise CliError(f"{args.out}: directory {Path(args.out).parent} does not exist")
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    fleet = FleetService(cfg, out=args.out)
    try:
        print(f"fleet map on {fleet.keys['map']} (fusing {MAPS_KEY})", file=sys.stderr, flush=True)
        stop.wait(args.duration if args.duration > 0 else None)
    finally:
        fleet.close()
        for s, h in previous.items():
            signal.signal(s, h)
        c = fleet.counts
        print(f"fleet: {c['received']} maps received ({c['coalesced']} coalesced, {c['fetched']} by get), "
              f"{c['published']} fleet maps published", file=sys.stderr, flush=True)
    return 0
