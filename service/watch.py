"""``splinegon watch``: a zenoh map subscriber in its own session.

On start it asks for the latest map with ``get`` (the service's queryable
answers it, so a late joiner sees the map at once), then prints each map
update and each event as it arrives. Samples go through ``RingChannel``
handlers: a slow terminal drops old updates, it never blocks zenoh.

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
    t = doc.get("t")
    ts = f"{t:.1f}" if isinstance(t, (int, float)) else "?"
    return f"map t={ts} s obstacles={len(obs)} closed={closed}" + (" | " + "; ".join(parts) if parts else "")


def _emit(doc: dict, as_json: bool, source: str) -> None:
    if as_json:
        print(json.dumps({"source": source, "map": doc}), flush=True)
    else:
        print(f"[{source}] {summarize(doc)}", flush=True)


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
    received = 0
    try:
        sub = session.declare_subscriber(k["map"], zenoh.handlers.RingChannel(16))
        evs = session.declare_subscriber(k["events"], zenoh.handlers.RingChannel(256))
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
                _emit(doc, args.json, "update")
                received += 1
                if args.count and received >= args.count:
                    break
            e = evs.try_recv()
            if e is not None:
                got = True
                if not args.no_events and not args.json:
                    print(f"[event] {e.payload.to_bytes().decode(errors='replace')}", flush=True)
            if not got:
                time.sleep(POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    if args.count and received < args.count:
        raise CliError(f"only {received} of {args.count} map updates within {args.duration:g} s")
    return 0
