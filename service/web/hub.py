"""What the live page is told, kept on the asyncio loop's thread.

zenoh delivers samples on its own threads; :class:`Inbox` takes them there
without blocking (newest per key, an older one not yet handed over is
dropped; events kept in a bounded queue) and hands them to the loop with
``loop.call_soon_threadsafe``. :class:`Hub`, on the loop, keeps the latest
sample of every key, each vehicle's recent track, last events and liveness,
and the display frame, so that a page opened late is sent all of it at once;
it queues each new sample for every connected page (:class:`Client`, again
newest per key, so a slow page drops old states rather than lagging).

Messages to the page are JSON text (docs/architecture.md, Live map page):
``{"type": "sample", "kind", "vehicle", "key", "seq", "rx", "source", "data"}``
with ``rx`` the wall time (``time.time()``, s) the sample reached this
process, ``data`` the zenoh payload unchanged; and ``alive``, ``frame``,
``track``, ``bus`` and ``latlon`` messages.

Frame: ENU metres about a reference origin, the fleet map's origin once
``splinegon/fleet/map`` appears, else the first vehicle map's origin seen.
Each vehicle's own ENU (about its own map origin) is moved into it by the
offset of its origin (:func:`service.geodesy.enu_between`, pymap3d): a
translation, which within a few km is right to well under a metre.
"""

from __future__ import annotations

import collections
import itertools
import json
import math
import threading
import time

from service.bus import dumps
from service.geodesy import enu_between, enu_to_latlon

__all__ = ["Inbox", "Hub", "Client", "parse_key", "KINDS", "FLEET"]

#: the per-vehicle keys subscribed to (docs/architecture.md, Zenoh keys)
KINDS = ("map", "state", "mission", "events")
#: the ``<v>`` of the fleet map (issue 9): not a vehicle
FLEET = "fleet"
#: events kept per vehicle for a page opened late
EVENTS_KEPT = 30
#: events the inbox holds between two hand-overs to the loop (older are dropped)
INBOX_EVENTS = 512
#: messages queued for one page before the oldest event is dropped
CLIENT_QUEUE = 256
#: recent track: points kept per vehicle, and the spacing they are kept at, m
TRACK_POINTS = 2000
TRACK_STEP_M = 2.0


def parse_key(key: str):
    """``splinegon/<v>/<kind>`` -> (v, kind), or None for any other key."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != "splinegon" or not parts[1]:
        return None
    return parts[1], parts[2]


def _reject(name):
    raise ValueError(f"{name} in JSON")


def _json_text(payload: bytes):
    """(document, JSON text the browser can parse) of a payload, or (None, None).
    NaN and infinities (Python's json writes them, JSON has none) become null."""
    try:
        doc = json.loads(payload, parse_constant=_reject)
        return doc, payload.decode()
    except UnicodeDecodeError:
        return None, None
    except ValueError:
        try:
            doc = json.loads(payload)
        except ValueError:
            return None, None
        return doc, dumps(doc).decode()


def _origin(doc) -> tuple | None:
    """A map document's origin (lat, lon, alt), or None while it has none (the
    service writes 0, 0, 0 before its first GPS fix)."""
    o = doc.get("origin") if isinstance(doc, dict) else None
    if not isinstance(o, dict):
        return None
    try:
        lat, lon, alt = float(o["lat"]), float(o["lon"]), float(o.get("alt") or 0.0)
    except (KeyError, TypeError, ValueError):
        return None
    if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
        return None
    return (lat, lon, alt)


class Inbox:
    """Samples from zenoh's threads to the asyncio loop, never blocking.

    Parameters
    ----------
    loop : asyncio.AbstractEventLoop
        the loop that runs ``deliver``.
    deliver : callable
        ``deliver(kind, key, payload, rx, source)`` on the loop's thread.
    """

    def __init__(self, loop, deliver):
        self._loop = loop
        self._deliver = deliver
        self._lock = threading.Lock()
        self._latest: dict = {}
        self._events: collections.deque = collections.deque(maxlen=INBOX_EVENTS)
        self._scheduled = False
        self.received = 0
        self.dropped = 0

    def put(self, kind: str, key: str, payload: bytes, rx: float, source: str = "sub") -> None:
        """From any thread: queue one sample (``rx`` wall s of its arrival)."""
        item = (kind, key, payload, rx, source)
        with self._lock:
            self.received += 1
            if kind == "events":
                if len(self._events) == self._events.maxlen:
                    self.dropped += 1
                self._events.append(item)
            else:
                if self._latest.pop(key, None) is not None:
                    self.dropped += 1       # an older one the loop had not taken yet
                self._latest[key] = item
            if self._scheduled:
                return
            self._scheduled = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: the watcher is stopping
            pass

    def _drain(self) -> None:
        with self._lock:
            items = sorted([*self._latest.values(), *self._events], key=lambda it: it[3])
            self._latest.clear()
            self._events.clear()
            self._scheduled = False
        for it in items:
            self._deliver(*it)


class Client:
    """What is queued for one page: the newest message per key (events all,
    up to :data:`CLIENT_QUEUE`), and an event set when there is something."""

    def __init__(self, wake):
        self.wake = wake
        self._pending: collections.OrderedDict = collections.OrderedDict()
        self.dropped = 0

    def offer(self, slot: str, text: str) -> None:
        if self._pending.pop(slot, None) is not None:
            self.dropped += 1
        self._pending[slot] = text
        while len(self._pending) > CLIENT_QUEUE:
            self._pending.popitem(last=False)
            self.dropped += 1
        self.wake.set()

    def take(self) -> list[str]:
        out = list(self._pending.values())
        self._pending.clear()
        return out


class _Vehicle:
    def __init__(self, name: str):
        self.name = name
        self.alive: bool | None = None
        self.origin: tuple | None = None
        self.map_t: float | None = None
        self.track: collections.deque = collections.deque(maxlen=TRACK_POINTS)
        self.events: collections.deque = collections.deque(maxlen=EVENTS_KEPT)


class Hub:
    """The latest of everything, and the pages to tell.

    Parameters
    ----------
    on_vehicle : callable or None
        ``on_vehicle(name)`` when a vehicle is first seen and when its
        liveliness token comes back (a restarted service): the server then
        asks for its map.
    """

    def __init__(self, on_vehicle=None):
        self.on_vehicle = on_vehicle
        self.latest: dict[str, str] = {}            # key -> sample message
        self.vehicles: dict[str, _Vehicle] = {}
        self.ref: tuple | None = None
        self._ref_is_fleet = False
        self.offsets: dict[str, tuple] = {}
        self.bus_text: str | None = None
        self._bus_routers = -1
        self.clients: set[Client] = set()
        self._seq = itertools.count(1)
        self.counts = collections.Counter()

    # -- from zenoh (through the Inbox) -------------------------------------------

    def sample(self, kind: str, key: str, payload: bytes, rx: float, source: str = "sub") -> bool:
        """One sample of ``key``; False if it was not taken (not ours, bad JSON,
        or a ``get`` reply older than the map already held)."""
        vk = parse_key(key)
        if vk is None or vk[1] != kind:
            return False
        vehicle, kind = vk
        doc, text = _json_text(payload)
        if doc is None:
            self.counts["bad_json"] += 1
            return False
        if vehicle == FLEET:
            if kind != "map":
                return False
            self._fleet_origin(_origin(doc))
        else:
            v = self._vehicle(vehicle)
            if kind == "map":
                t = doc.get("t") if isinstance(doc, dict) else None
                if (source == "get" and v.map_t is not None and isinstance(t, (int, float))
                        and t < v.map_t):
                    return False
                v.map_t = t if isinstance(t, (int, float)) else v.map_t
                self._vehicle_origin(v, _origin(doc))
            elif kind == "state" and isinstance(doc, dict):
                self._track(v, doc)
        seq = next(self._seq)
        msg = (f'{{"type":"sample","kind":{json.dumps(kind)},"vehicle":{json.dumps(vehicle)},'
               f'"key":{json.dumps(key)},"seq":{seq},"rx":{rx:.6f},"source":"{source}","data":{text}}}')
        self.counts[kind] += 1
        if kind == "events":
            if vehicle != FLEET:
                self.vehicles[vehicle].events.append(msg)
            self._broadcast(f"{key}#{seq}", msg)
        else:
            self.latest[key] = msg
            self._broadcast(key, msg)
        return True

    def alive(self, vehicle: str, is_alive: bool, rx: float) -> None:
        """The liveliness token ``splinegon/<vehicle>/alive`` appeared or went."""
        if vehicle == FLEET:
            return
        v = self.vehicles.get(vehicle)
        came_back = is_alive and (v is None or v.alive is False)
        v = self._vehicle(vehicle)
        v.alive = bool(is_alive)
        self._broadcast(f"alive/{vehicle}", self._alive_msg(v, rx))
        if came_back and self.on_vehicle is not None:
            self.on_vehicle(vehicle)

    def bus(self, routers: int, connected: bool) -> None:
        """The watcher's own zenoh session: routers it is connected to."""
        if self.bus_text is not None and routers == self._bus_routers:
            return
        self._bus_routers = routers
        self.bus_text = json.dumps({"type": "bus", "routers": int(routers), "connected": bool(connected),
                                    "rx": time.time()})
        self._broadcast("bus", self.bus_text)

    # -- for the pages ----------------------------------------------------------

    def attach(self, client: Client) -> None:
        """A new page: queue everything held, then keep it told."""
        self.clients.add(client)
        client.offer("hello", json.dumps({"type": "hello", "server_t": time.time()}))
        if self.bus_text is not None:
            client.offer("bus", self.bus_text)
        client.offer("frame", self._frame_msg())
        for v in self.vehicles.values():
            if v.alive is not None:
                client.offer(f"alive/{v.name}", self._alive_msg(v, time.time()))
            if v.track:
                client.offer(f"track/{v.name}", json.dumps(
                    {"type": "track", "vehicle": v.name, "points": list(v.track)}))
            for i, e in enumerate(v.events):
                client.offer(f"events/{v.name}#{i}", e)
        for key, msg in self.latest.items():
            client.offer(key, msg)

    def detach(self, client: Client) -> None:
        self.clients.discard(client)

    def latlon(self, x: float, y: float):
        """(lat, lon) degrees of the point ``x``, ``y`` ENU m in the display frame
        (pymap3d through service.geodesy), or None while there is no frame."""
        if self.ref is None or not (math.isfinite(x) and math.isfinite(y)):
            return None
        (lat, lon), = enu_to_latlon([[x, y]], self.ref)
        return float(lat), float(lon)

    # -- inside ---------------------------------------------------------------------

    def _vehicle(self, name: str) -> _Vehicle:
        v = self.vehicles.get(name)
        if v is None:
            v = self.vehicles[name] = _Vehicle(name)
            if self.on_vehicle is not None:
                self.on_vehicle(name)
        return v

    def _broadcast(self, slot: str, text: str) -> None:
        for c in self.clients:
            c.offer(slot, text)

    def _alive_msg(self, v: _Vehicle, rx: float) -> str:
        return json.dumps({"type": "alive", "vehicle": v.name, "alive": v.alive, "rx": rx})

    def _frame_msg(self) -> str:
        ref = None if self.ref is None else dict(zip(("lat", "lon", "alt"), self.ref))
        return json.dumps({"type": "frame", "ref": ref, "fleet": self._ref_is_fleet,
                           "offsets": {k: list(v) for k, v in self.offsets.items()}})

    def _fleet_origin(self, origin) -> None:
        if origin is None or (self._ref_is_fleet and origin == self.ref):
            return
        self.ref, self._ref_is_fleet = origin, True
        self._reframe()

    def _vehicle_origin(self, v: _Vehicle, origin) -> None:
        if origin is None or origin == v.origin:
            return
        v.origin = origin
        if self.ref is None:
            self.ref = origin
        self._reframe()

    def _reframe(self) -> None:
        self.offsets = {}
        for v in self.vehicles.values():
            if v.origin is not None:
                (dx, dy), = enu_between([[0.0, 0.0]], v.origin, self.ref)
                self.offsets[v.name] = (round(float(dx), 3), round(float(dy), 3))
        self._broadcast("frame", self._frame_msg())

    def _track(self, v: _Vehicle, st: dict) -> None:
        x, y = st.get("x"), st.get("y")
        if not (isinstance(x, (int, float)) and isinstance(y, (int, float))):
            return
        if v.track:
            px, py = v.track[-1]
            if math.hypot(x - px, y - py) < TRACK_STEP_M:
                return
        v.track.append((round(float(x), 2), round(float(y), 2)))
