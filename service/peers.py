"""The other vehicles' maps: zenoh subscribers to ``splinegon/<v>/map`` and their obstacles in our frame.

:class:`PeerMaps` is the thin shell. A peer is a vehicle whose liveliness
token ``splinegon/<v>/alive`` is up (every service declares one): when it
appears, the service's loop (at its next :meth:`PeerMaps.docs`) subscribes
to that vehicle's ``splinegon/<v>/map`` and asks its queryable for the
latest. Not one subscriber on ``splinegon/*/map``: that also matches the
fused fleet map, which every service would otherwise receive (the whole
fleet's obstacles, on every vehicle's update) only to drop it. The map
callback (on zenoh's thread) only keeps the newest payload per vehicle,
under a lock; nothing is parsed there and nothing ever waits for a peer. A
``get`` of ``splinegon/*/map`` at start asks for the maps already published
(their queryables answer late joiners), answered through the same callback.
The service's loop reads :meth:`PeerMaps.docs` when it wants them. A peer
whose token goes keeps its obstacles there but loses its ``orbiting`` claim
(no vehicle is circling what a stopped one claimed).

:func:`foreign_obstacles` is pure: map documents (each in ENU metres about
its own origin) -> :class:`~service.guidance.types.MapObstacle` objects in
ENU metres about *our* origin, through WGS84 (service.geodesy, pymap3d),
with stable ids from :class:`ForeignIds`. What guidance then does with them
is service.guidance.peers.

Ignored: our own map, the fused fleet map (``splinegon/fleet/map``: its
obstacles are the vehicles' own, fused, ours among them), documents of
another schema, and obstacles without a polyline.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time

import numpy as np
import zenoh

from service.geodesy import enu_between
from service.guidance import MapObstacle
from service.guidance.peers import FOREIGN_ID_BASE, FOREIGN_ID_STRIDE

__all__ = ["PeerMaps", "ForeignIds", "foreign_obstacles", "MAP_KEYS", "FLEET_VEHICLE", "MAP_SCHEMA"]

log = logging.getLogger(__name__)

#: every vehicle's map (the start-up ``get``)
MAP_KEYS = "splinegon/*/map"
#: every vehicle's liveliness token: a peer is subscribed to when its token appears
ALIVE_KEYS = "splinegon/*/alive"
#: the ``<v>`` of the fused fleet map, never a peer
FLEET_VEHICLE = "fleet"
MAP_SCHEMA = "splinegon.map/1"
#: wall s a start-up ``get`` waits for answers (in zenoh's threads, never ours)
GET_TIMEOUT_S = 5.0
#: two origins closer than this (deg, m) are one: no conversion
SAME_ORIGIN_DEG = 1e-10


def _vehicle_of(key: str, leaf: str = "map") -> str | None:
    parts = str(key).split("/")
    return parts[1] if len(parts) == 3 and parts[0] == "splinegon" and parts[2] == leaf else None


class PeerMaps:
    """The newest map payload of every other vehicle on the zenoh network.

    Parameters
    ----------
    session : zenoh.Session
        an open session (the service's Bus session).
    vehicle : str
        our own name: its map is ignored.
    """

    def __init__(self, session, vehicle: str):
        self.vehicle = vehicle
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        #: name -> (payload, its parsed document or None): a payload is parsed once
        self._parsed: dict[str, tuple] = {}
        self._version = 0
        #: per peer: samples received, the wall time (time.monotonic) of the first and the last
        self.received: dict[str, dict] = {}
        self.bad = 0
        # one subscriber per peer, ``splinegon/<v>/map``, declared when the
        # peer's liveliness token appears, not one on ``splinegon/*/map``: that
        # key also matches the fused fleet map (``splinegon/fleet/map``), the
        # whole fleet's obstacles, which the fuser republishes on every
        # vehicle's update (556 kB at 20 vehicles, tens a second): every
        # service received every one of them only to throw it away
        self._session = session
        self._subs: dict = {}
        self._wanted: set = set()
        #: peers whose liveliness token is gone
        self._gone: set = set()
        self._alive = session.liveliness().declare_subscriber(ALIVE_KEYS, self._on_alive, history=True)
        try:
            # late joiner: the peers' queryables answer with their latest map
            session.get(MAP_KEYS, self._on_sample, timeout=GET_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - a failed get only means: wait for the next put
            log.debug("peer map get failed: %s", exc)

    def _on_alive(self, sample) -> None:
        # zenoh's thread: note the peer; its subscriber is declared on the
        # service's thread (docs), never inside a zenoh callback
        try:
            name = _vehicle_of(str(sample.key_expr), "alive")
            gone = sample.kind == zenoh.SampleKind.DELETE
        except Exception:  # noqa: BLE001 - never raised into zenoh
            return
        if name is None or name == self.vehicle or name == FLEET_VEHICLE:
            return
        with self._lock:
            # a vehicle whose token went (it stopped, or lost the network):
            # its obstacles stand, its claim to be circling one does not
            if gone:
                self._gone.add(name)
            else:
                self._gone.discard(name)
            self._version += 1
            if not gone and name not in self._subs and name not in self._wanted:
                self._wanted.add(name)
                self._version += 1          # the service looks (docs) and subscribes

    def _subscribe_wanted(self) -> None:
        with self._lock:
            names, self._wanted = self._wanted, set()
        for name in sorted(names):
            key = f"splinegon/{name}/map"
            try:
                self._subs[name] = self._session.declare_subscriber(key, self._on_sample)
                # its latest map now (its queryable), not at its next change
                self._session.get(key, self._on_sample, timeout=GET_TIMEOUT_S)
            except Exception as exc:  # noqa: BLE001 - a closing session: no peer, nothing waits
                log.debug("peer %s: subscription failed: %s", name, exc)

    def _on_sample(self, sample) -> None:
        # zenoh's thread: store and return (a reply to get() comes as a Reply)
        sample = getattr(sample, "ok", sample)
        if sample is None:
            return
        try:
            name = _vehicle_of(str(sample.key_expr))
            if name is None or name == self.vehicle or name == FLEET_VEHICLE:
                return
            payload = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001 - counted, never raised into zenoh
            self.bad += 1
            return
        now = time.monotonic()
        with self._lock:
            self._latest[name] = payload
            self._version += 1
            r = self.received.setdefault(name, {"n": 0, "first_wall": now, "last_wall": now})
            r["n"] += 1
            r["last_wall"] = now

    @property
    def version(self) -> int:
        """Rises on every stored sample."""
        return self._version

    def docs(self) -> dict[str, dict]:
        """The newest parsed map document per peer vehicle (bad ones counted and left out).
        A peer's payload is parsed once: an unchanged one gives the same document
        object as at the last call (callers read it, never change it)."""
        if self._wanted:
            self._subscribe_wanted()
        with self._lock:
            raw = dict(self._latest)
            gone = set(self._gone)
        out, parsed = {}, {}
        for name, payload in raw.items():
            hit = self._parsed.get(name)
            if hit is not None and hit[0] is payload:
                doc = hit[1]           # unchanged since the last look: not parsed again
            else:
                try:
                    doc = json.loads(payload)
                except ValueError:
                    self.bad += 1
                    doc = None
                if not (isinstance(doc, dict) and doc.get("schema") == MAP_SCHEMA):
                    doc = None
            parsed[name] = (payload, doc)
            if doc is not None:
                out[name] = {**doc, "orbiting": []} if name in gone and doc.get("orbiting") else doc
        self._parsed = parsed
        return out

    def stats(self) -> dict:
        """Per peer: samples received; for the summary."""
        with self._lock:
            return {"peers": {k: {"n": v["n"]} for k, v in sorted(self.received.items())}, "bad": self.bad}

    def close(self) -> None:
        for sub in [self._alive, *self._subs.values()]:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing a closed session is fine
                pass
        self._subs.clear()


class ForeignIds:
    """Stable ids for other vehicles' obstacles: vehicle slot k (in the order
    first seen) holds ``FOREIGN_ID_BASE + k * FOREIGN_ID_STRIDE + its own id``,
    so one foreign obstacle keeps its id across updates, and no foreign id
    meets an own one (own ids are small) or a glimpse (negative)."""

    def __init__(self):
        self._slots: dict[str, int] = {}

    def __call__(self, vehicle: str, oid: int) -> int:
        k = self._slots.setdefault(vehicle, len(self._slots))
        return FOREIGN_ID_BASE + k * FOREIGN_ID_STRIDE + int(oid) % FOREIGN_ID_STRIDE

    def source(self, fid: int) -> tuple[str, int] | None:
        """(vehicle, its own id) of a foreign id, or None."""
        k, oid = divmod(int(fid) - FOREIGN_ID_BASE, FOREIGN_ID_STRIDE)
        name = next((n for n, s in self._slots.items() if s == k), None)
        return None if name is None or fid < FOREIGN_ID_BASE else (name, oid)


def _origin(doc) -> tuple[float, float, float]:
    o = doc["origin"]
    return float(o["lat"]), float(o["lon"]), float(o.get("alt", 0.0))


def _claims(doc) -> frozenset:
    """The own ids a map document says its vehicle is circumnavigating now
    (its ``orbiting`` list; anything malformed there is no claim)."""
    out = set()
    for v in doc.get("orbiting") or ():
        try:
            out.add(int(v))
        except (TypeError, ValueError):
            continue
    return frozenset(out)


def foreign_obstacles(docs: dict, origin, ids: ForeignIds, cache: dict | None = None) -> list:
    """Other vehicles' map documents -> MapObstacle objects in ENU m about ``origin``.

    Parameters
    ----------
    docs : dict
        vehicle name -> map document (docs/architecture.md, Map JSON): each
        obstacle's ``polyline`` in ENU m about the document's ``origin``.
    origin : tuple
        our map origin (lat deg, lon deg, alt m AMSL).
    ids : ForeignIds
        the id allocator (kept by the caller: ids stay stable across calls).
    cache : dict, optional
        kept by the caller: an obstacle unchanged since the last call (same
        vehicle, id, closed, n_measurements, polyline length) is not converted again.

    Returns
    -------
    list of MapObstacle
        ``ring`` (N, 2) ENU m about ``origin``; ``bound_m`` the other
        vehicle's claim (m, inf when it gave none); ``closed``, ``coverage``
        as it published them; ``fitted`` True (a polyline is a splinegon);
        ``claimed_by`` the vehicle's name when its document lists the
        obstacle's id under ``orbiting`` (it is circling it now).
    """
    out = []
    fresh = {}
    for name in sorted(docs):
        doc = docs[name]
        try:
            theirs = _origin(doc)
        except (KeyError, TypeError, ValueError):
            continue
        same = all(abs(a - b) <= SAME_ORIGIN_DEG for a, b in zip(theirs[:2], origin[:2]))
        claims = _claims(doc)
        for ob in doc.get("obstacles") or ():
            try:
                poly = np.asarray(ob.get("polyline") or (), float).reshape(-1, 2)
                oid = int(ob["id"])
            except (KeyError, TypeError, ValueError):
                continue
            if len(poly) < 3 or not np.all(np.isfinite(poly)):
                continue
            bound = ob.get("bound_m")
            bound = float(bound) if isinstance(bound, (int, float)) and math.isfinite(bound) else math.inf
            closed = bool(ob.get("closed"))
            key = (name, oid, closed, ob.get("n_measurements"), len(poly), tuple(theirs), tuple(origin))
            ring = cache.get(key) if cache is not None else None
            if ring is None:
                ring = poly if same else enu_between(poly, theirs, origin)
            fresh[key] = ring
            cov = ob.get("coverage")
            out.append(MapObstacle(id=ids(name, oid), ring=ring, closed=closed, bound_m=bound,
                                   coverage=float(cov) if isinstance(cov, (int, float)) else (1.0 if closed else 0.0),
                                   fitted=True, claimed_by=name if oid in claims else ""))
    if cache is not None:
        cache.clear()
        cache.update(fresh)
    return out
