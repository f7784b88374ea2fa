"""``splinegon watch``: a zenoh map subscriber in its own session.

On start it asks for the latest map with ``get`` (the service's queryable
answers it, so a late joiner sees the map at once), then prints each map
update and each event as it arrives. Samples go through ``RingChannel``
handlers: a slow terminal drops old updates, it never blocks zenoh.

``--vehicle '*'`` (any key expression chunk with ``*``) watches every
vehicle and the fused fleet map (``splinegon/fleet/map``): the latest map of
each by one ``get``, then every update, each line prefixed by its vehicle
(``fleet`` for the fleet map, whose line also names the vehicles fused and
who saw each obstacle).

With ``--http [HOST:]PORT`` it serves a live map of every vehicle in a
browser instead (:mod:`service.web.server`).
"""

from __future__ import annotations

import json
import sys
import time

from service.bus import keys, make_config, open_session
from service.errors import CliError

__all__ = ["main", "extend_parser", "summarize", "DEFAULT_CONNECT"]

#: where ``splinegon demo`` listens by default (docs/architecture.md, Command line)
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: s to keep asking for the latest map at start, and s per attempt
GET_TIMEOUT_S = 3.0
GET_TRY_S = 0.5
#: poll period of the ring channels, s wall
POLL_S = 0.02


def extend_parser(p) -> None:
    p.add_argument("--zenoh-config", help="zenoh 1.x JSON5 config file")
    p.add_argument("--count", type=int, default=0,
                   help="exit after this many map updates (0: run until interrupted)")
    p.add_argument("--duration", type=float, default=0.0,
                   help="exit after this many seconds (0: no limit)")
    p.add_argument("--json", action="store_true", help="print each map as one JSON line")
    p.add_argument("--no-events", action="store_true", help="do not print events")
    p.add_argument("--http", metavar="[HOST:]PORT", default=None,
                   help="serve a live map of every vehicle (splinegon/*/...) on this address "
                        "(default host 127.0.0.1) instead of printing; --vehicle and --count do not apply")


def summarize(doc: dict) -> str:
    """One line describing a map document (docs/architecture.md, Map JSON)."""
    obs = doc.get("obstacles") or []
    closed = sum(1 for o in obs if o.get("closed"))
    parts = []
    for o in obs:
        nv = len(o.get("vertices") or [])
        b = o.get("bound_m")
        bound = f"{b:.2f} m" if isinstance(b, (int, float)) else "-"
        parts.append(f"#{o.get('id')}: {nv} v, {'closed' if o.get('closed') else 'open'}, bound {bound}")
        who = o.get("vehicles")
        if isinstance(who, list) and who:
            parts[-1] += " by " + "+".join(map(str, who))
    t = doc.get("t")
    ts = f"{t:.1f}" if isinstance(t, (int, float)) else "?"
    fleet = doc.get("vehicles")
    fleet = f" vehicles={','.join(map(str, fleet))}" if isinstance(fleet, list) else ""
    return f"map t={ts} s obstacles={len(obs)} closed={closed}{fleet}" + (" | " + "; ".join(parts) if parts else "")


def _emit(doc: dict, as_json: bool, source: str, vehicle: str | None = None) -> None:
    """One map line; ``vehicle`` (the key's ``<v>``) is named only when watching many."""
    if as_json:
        line = {"source": source, "map": doc} if vehicle is None else \
            {"source": source, "vehicle": vehicle, "map": doc}
        print(json.dumps(line), flush=True)
    elif vehicle is None:
        print(f"[{source}] {summarize(doc)}", flush=True)
    else:
        print(f"[{source} {vehicle}] {summarize(doc)}", flush=True)


def _vehicle_of(key) -> str:
    parts = str(key).split("/")
    return parts[1] if len(parts) >= 3 else str(key)


def _get_all(session, key: str, want_fleet: bool = True) -> dict:
    """{vehicle: latest map} of every queryable answering ``key`` (a wildcard),
    asked again for GET_TIMEOUT_S while nothing (or no fleet map) has answered."""
    end = time.monotonic() + GET_TIMEOUT_S
    got: dict = {}
    while True:
        for reply in session.get(key, timeout=GET_TRY_S):
            if reply.ok is not None:
                try:
                    got[_vehicle_of(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    pass
        if (got and (not want_fleet or "fleet" in got)) or time.monotonic() >= end:
            return got
        time.sleep(0.1)


def _get_latest(session, key: str):
    """The latest map by ``get``, or None; retried because a session just opened
    may not yet have the routes to the service's queryable."""
    end = time.monotonic() + GET_TIMEOUT_S
    while True:
        for reply in session.get(key, timeout=GET_TRY_S):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return None
        if time.monotonic() >= end:
            return None
        time.sleep(0.1)


def main(args) -> int:
    if getattr(args, "http", None):
        from service.web.server import run
        return run(args)
    import zenoh

    connect = args.zenoh_connect or ([] if args.zenoh_config else [DEFAULT_CONNECT])
    session = open_session(make_config(args.zenoh_config, connect=connect))
    k = keys(args.vehicle)
    many = "*" in args.vehicle
    received = 0
    try:
        # many vehicles: a deeper ring, so one vehicle's burst does not push out the others'
        sub = session.declare_subscriber(k["map"], zenoh.handlers.RingChannel(256 if many else 16))
        evs = session.declare_subscriber(k["events"], zenoh.handlers.RingChannel(256))
        if many:
            latest = _get_all(session, k["map"])
            for v in sorted(latest, key=lambda v: (v == "fleet", v)):
                _emit(latest[v], args.json, "latest", v)
            if not latest and not args.json:
                print(f"no map on {k['map']} yet; waiting for updates", file=sys.stderr, flush=True)
        else:
            latest = _get_latest(session, k["map"])
            if latest is not None:
                _emit(latest, args.json, "latest")
            elif not args.json:
                print(f"no map on {k['map']} yet; waiting for updates", file=sys.stderr, flush=True)
        end = time.monotonic() + args.duration if args.duration > 0 else None
        while end is None or time.monotonic() < end:
            got = False
            s = sub.try_recv()
            if s is not None:
                got = True
                try:
                    doc = json.loads(s.payload.to_bytes())
                except ValueError:
                    print("undecodable map sample ignored", file=sys.stderr)
                    continue
                _emit(doc, args.json, "update", _vehicle_of(s.key_expr) if many else None)
                received += 1
                if args.count and received >= args.count:
                    break
            e = evs.try_recv()
            if e is not None:
                got = True
                if not args.no_events and not args.json:
                    tag = f"event {_vehicle_of(e.key_expr)}" if many else "event"
                    print(f"[{tag}] {e.payload.to_bytes().decode(errors='replace')}", flush=True)
            if not got:
                time.sleep(POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    if args.count and received < args.count:
        raise CliError(f"only {received} of {args.count} map updates within {args.duration:g} s")
    return 0
