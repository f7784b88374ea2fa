"""The service's zenoh side: map, state, mission and events out; the latest map on request.

Keys (docs/architecture.md, Zenoh keys), ``<v>`` the vehicle name:

- ``splinegon/<v>/map``      the whole map on every change; a queryable answers ``get``
- ``splinegon/<v>/state``    the navigation state, >= 5 Hz
- ``splinegon/<v>/mission``  the last uploaded mission
- ``splinegon/<v>/events``   ``{t, kind, ...}`` as they happen
- ``splinegon/<v>/alive``    a liveliness token while the service runs

Nothing here may stall the service's loop: every put uses
``CongestionControl.DROP`` (a slow or absent router drops a sample, it never
blocks), the queryable answers from a cached byte string inside zenoh's own
callback, and subscribers elsewhere use ``RingChannel`` handlers. zenoh's
session reconnects by itself to the ``connect`` endpoints when a router
restarts; the liveliness token and the queryable are re-announced by zenoh.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

import zenoh

from mapping.mapio import finite_json
from service.errors import CliError

__all__ = ["Bus", "make_config", "keys", "dumps", "close_session", "CONNECT_RETRY_MS"]

log = logging.getLogger(__name__)

#: reconnect schedule to the connect endpoints, ms (initial, max): a restarted
#: router is found again within about a second
CONNECT_RETRY_MS = (200, 1000)


def keys(vehicle: str) -> dict[str, str]:
    """The fixed key expressions for ``vehicle``."""
    base = f"splinegon/{vehicle}"
    return {k: f"{base}/{k}" for k in ("map", "state", "mission", "events", "alive")}


def _jsonable(o):
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if np is not None:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    if hasattr(o, "as_dict"):
        return o.as_dict()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def dumps(doc) -> bytes:
    """JSON bytes of ``doc`` (numpy arrays and scalars allowed; NaN -> null)."""
    try:
        return json.dumps(doc, default=_jsonable, allow_nan=False, separators=(",", ":")).encode()
    except ValueError:
        return json.dumps(finite_json(json.loads(json.dumps(doc, default=_jsonable))),
                          separators=(",", ":")).encode()


def make_config(config_file: str | None = None, connect: list[str] | None = None,
                listen: list[str] | None = None, mode: str | None = None,
                multicast: bool | None = None):
    """A ``zenoh.Config`` from a JSON5 file and/or endpoints.

    ``config_file`` (a standard zenoh 1.x JSON5 file) is the base; ``connect``
    and ``listen`` endpoints (``tcp/127.0.0.1:7447``) are added on top. With
    explicit endpoints and no file, multicast scouting is switched off (the
    user said where to go); ``multicast`` overrides. Raises :class:`CliError`
    naming the problem.
    """
    connect = list(connect or [])
    listen = list(listen or [])
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise CliError(f"zenoh config {config_file!r}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise CliError(f"zenoh config {config_file!r}: {_one_line(exc)}") from None
    else:
        cfg = zenoh.Config()
    try:
        if mode:
            cfg.insert_json5("mode", json.dumps(mode))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(connect))
            cfg.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": CONNECT_RETRY_MS[0], "period_max_ms": CONNECT_RETRY_MS[1],
                 "period_increase_factor": 2}))
            # a service must start even while its router is down, and keep retrying
            cfg.insert_json5("connect/exit_on_failure", "false")
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(listen))
        if multicast is None:
            multicast = None if config_file else (False if (connect or listen) else None)
        if multicast is not None:
            cfg.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    except zenoh.ZError as exc:  # a bad endpoint or config, said at the CLI
        raise CliError(f"zenoh endpoints {connect + listen}: {_one_line(exc)}") from None
    return cfg


def _one_line(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    return text[:300] or type(exc).__name__


def open_session(cfg):
    """``zenoh.open(cfg)``, with a zenoh failure turned into :class:`CliError`."""
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:  # no port, no router, said at the CLI
        raise CliError(f"cannot open zenoh session: {_one_line(exc)}") from None


class Bus:
    """Publishers, the map queryable and the liveliness token for one vehicle.

    Parameters
    ----------
    vehicle : str
        the ``<v>`` in the keys.
    config : zenoh.Config
        from :func:`make_config`.
    """

    def __init__(self, vehicle: str, config):
        self.vehicle = vehicle
        self.keys = keys(vehicle)
        self._lock = threading.Lock()
        self._latest_map: bytes | None = None
        self.published = {"map": 0, "state": 0, "mission": 0, "events": 0}
        self.queries = 0
        self.errors = 0
        self.session = open_session(config)
        enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP
        self._enc = enc
        self._pubs = {k: self.session.declare_publisher(self.keys[k], encoding=enc, congestion_control=drop)
                      for k in ("map", "state", "mission", "events")}
        # the map has to arrive whole and in order; DROP still keeps the loop free
        self._queryable = self.session.declare_queryable(self.keys["map"], self._on_query, complete=True)
        self._token = self.session.liveliness().declare_token(self.keys["alive"])

    def _on_query(self, query) -> None:
        # runs on zenoh's thread: answer from the cache, never compute here
        with self._lock:
            payload = self._latest_map
        self.queries += 1
        if payload is None:
            return
        try:
            query.reply(self.keys["map"], payload, encoding=self._enc)
        except zenoh.ZError as exc:  # a querier gone before its reply
            self.errors += 1
            log.debug("map query reply failed: %s", exc)

    def _put(self, name: str, payload: bytes) -> None:
        try:
            self._pubs[name].put(payload)
            self.published[name] += 1
        except zenoh.ZError as exc:  # a closed or broken session is counted
            self.errors += 1
            log.debug("zenoh put %s failed: %s", name, exc)

    def publish_map(self, doc) -> bytes:
        """Publish the map document (docs/architecture.md, Map JSON) and keep it for ``get``."""
        payload = doc if isinstance(doc, bytes) else dumps(doc)
        with self._lock:
            self._latest_map = payload
        self._put("map", payload)
        return payload

    def publish_state(self, state: dict) -> None:
        self._put("state", dumps(state))

    def publish_mission(self, mission: dict) -> None:
        self._put("mission", dumps(mission))

    def publish_event(self, event: dict) -> None:
        self._put("events", dumps(event))

    def close(self) -> None:
        """Undeclare everything and close the session."""
        close_session(self.session, (self._token, self._queryable, *self._pubs.values()))


def close_session(session, declared=()) -> None:
    """Undeclare each of ``declared`` (publishers, subscribers, queryables,
    tokens), then close ``session``; closing twice is fine."""
    for obj in declared:
        try:
            obj.undeclare()
        except zenoh.ZError:
            pass
    try:
        session.close()
    except zenoh.ZError:  # a session closed already
        pass
