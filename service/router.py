"""``splinegon router``: the ground station's zenoh router, from a zenoh 1.x config file.

The same thing as ``zenohd -c FILE`` for the keys splinegon uses (listen
endpoints, TLS, access control), for a ground station that has splinegon
installed and no zenohd. The file is read as it is (deploy/zenoh/router.json5,
router-tls.json5); ``--zenoh-listen`` endpoints replace the file's, and the mode
is always ``router``. Without a file it listens on ``tcp/127.0.0.1:7447``,
loopback only, as ``splinegon demo`` does.

Runs until SIGINT or SIGTERM, then closes the session and exits 0.
"""

from __future__ import annotations

import signal
import sys
import threading

from service.bus import make_config, open_session

__all__ = ["main", "extend_parser", "DEFAULT_LISTEN"]

#: where the router listens with neither a config file nor --zenoh-listen
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def extend_parser(p) -> None:
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="zenoh 1.x JSON5 config file (deploy/zenoh/router.json5, router-tls.json5)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, repeatable; replaces the file's listen endpoints "
                        f"(default without a file: {DEFAULT_LISTEN})")


def main(args) -> int:
    listen = list(args.zenoh_listen or []) or ([] if args.zenoh_config else [DEFAULT_LISTEN])
    cfg = make_config(args.zenoh_config, listen=listen, mode="router")
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    session = open_session(cfg)
    try:
        where = listen or cfg.get_json("listen/endpoints")
        print(f"zenoh router {session.info.zid()} listening on {where}", file=sys.stderr, flush=True)
        stop.wait()
    finally:
        session.close()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0
