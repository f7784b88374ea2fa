"""``splinegon watch --http [HOST:]PORT``: the live map page, served over aiohttp.

One asyncio loop runs the web server; one zenoh session (a client of the
routers it is told to connect to, retrying as :func:`service.bus.make_config`
sets up, so that a router restart is ridden out) subscribes to every
vehicle's ``splinegon/*/{map,state,mission,events}``, the fleet map
``splinegon/fleet/map`` among them, and to the liveliness tokens
``splinegon/*/alive``. zenoh calls back on its own threads; the callbacks
only stamp the arrival (``time.time()``) and hand the payload to
:class:`service.web.hub.Inbox`, which passes it to the loop with
``loop.call_soon_threadsafe`` and drops an older sample rather than block.

On start, and whenever a vehicle appears or its token comes back, the
latest maps are asked for with ``get`` (the service's queryable answers),
so a page opened late shows the map at once. Routes:

- ``/``            the page (``static/index.html``)
- ``/static/...``  its script and style sheet, shipped in the package
- ``/ws``          a websocket: batches of messages (a JSON array per frame),
                   and the page's ``{"op": "latlon", "id", "x", "y"}`` questions
- ``/stats``       counters as JSON (samples received, dropped, pages)
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import sys
import time
from pathlib import Path

import zenoh
from aiohttp import WSMsgType, web

from service.bus import close_session, make_config, open_session
from service.errors import CliError
from service.watch import DEFAULT_CONNECT
from service.web.hub import FLEET, KINDS, Client, Hub, Inbox, parse_key

__all__ = ["parse_http", "WebWatcher", "make_app", "run", "STATIC", "DEFAULT_HOST"]

log = logging.getLogger(__name__)

#: the page and its assets, shipped in the package (pyproject.toml package-data)
STATIC = Path(__file__).with_name("static")
DEFAULT_HOST = "127.0.0.1"
#: s to keep asking for maps by ``get`` (start, new vehicle), s per attempt
GET_TIMEOUT_S = 3.0
GET_TRY_S = 0.5
#: s between two looks at the session's routers (shown on the page)
BUS_POLL_S = 0.5
#: websocket keep-alive ping, s (a page gone without a close is noticed)
WS_HEARTBEAT_S = 10.0


def parse_http(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8080``, ``0.0.0.0:8080``, ``[::1]:8080``) -> (host, port);
    :class:`CliError` naming the problem."""
    s = str(text).strip()
    host, _, port = s.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        raise CliError(f"--http {text!r}: expected [HOST:]PORT") from None
    if not 0 <= p <= 65535:
        raise CliError(f"--http {text!r}: port out of range 0-65535")
    return host, p


class WebWatcher:
    """The zenoh side: subscribers, liveliness, ``get``, and the hub they feed.

    Parameters
    ----------
    config : zenoh.Config
        from :func:`service.bus.make_config`.
    loop : asyncio.AbstractEventLoop
        the running loop (samples are handed to it).
    """

    def __init__(self, config, loop):
        self.loop = loop
        self.hub = Hub(on_vehicle=self._on_vehicle)
        self.inbox = Inbox(loop, self.hub.sample)
        self._tasks: set = set()
        self.session = open_session(config)
        self._subs = [self.session.declare_subscriber(f"splinegon/*/{kind}", self._callback(kind))
                      for kind in KINDS]
        self._alive = self.session.liveliness().declare_subscriber(
            "splinegon/*/alive", self._on_alive, history=True)
        self._spawn(self._get_maps("splinegon/*/map", until_reply=True))
        self._spawn(self._watch_bus())

    # -- zenoh's threads ----------------------------------------------------------

    def _callback(self, kind: str):
        put = self.inbox.put

        def on_sample(sample) -> None:
            put(kind, str(sample.key_expr), sample.payload.to_bytes(), time.time())
        return on_sample

    def _on_alive(self, sample) -> None:
        vk = parse_key(str(sample.key_expr))
        if vk is None:
            return
        try:
            self.loop.call_soon_threadsafe(self.hub.alive, vk[0], sample.kind == zenoh.SampleKind.PUT,
                                           time.time())
        except RuntimeError:  # the loop is closed: stopping
            pass

    # -- the loop -----------------------------------------------------------------

    def _spawn(self, coro) -> None:
        task = self.loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _on_vehicle(self, name: str) -> None:
        if name != FLEET:
            self._spawn(self._get_maps(f"splinegon/{name}/map", until_reply=True))

    async def _get_maps(self, selector: str, until_reply: bool) -> int:
        """Ask for the latest maps; retried for GET_TIMEOUT_S while nothing
        answers (a session just (re)connected may not have its routes yet)."""
        end = time.monotonic() + GET_TIMEOUT_S
        n = 0
        while True:
            n = await self.loop.run_in_executor(None, self._get_blocking, selector)
            if (n and until_reply) or time.monotonic() >= end:
                return n
            await asyncio.sleep(0.1)

    def _get_blocking(self, selector: str) -> int:
        n = 0
        try:
            for reply in self.session.get(selector, timeout=GET_TRY_S):
                ok = reply.ok
                if ok is not None:
                    self.inbox.put("map", str(ok.key_expr), ok.payload.to_bytes(), time.time(), "get")
                    n += 1
        except zenoh.ZError as exc:  # a session closing under the get
            log.debug("get %s failed: %s", selector, exc)
        return n

    async def _watch_bus(self) -> None:
        while True:
            try:
                routers = len(list(self.session.info.routers_zid()))
            except zenoh.ZError:  # closing
                return
            self.hub.bus(routers, routers > 0)
            await asyncio.sleep(BUS_POLL_S)

    def stats(self) -> dict:
        return {"received": self.inbox.received, "inbox_dropped": self.inbox.dropped,
                "taken": dict(self.hub.counts), "pages": len(self.hub.clients),
                "vehicles": sorted(self.hub.vehicles),
                "page_dropped": sum(c.dropped for c in self.hub.clients)}

    def close(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        close_session(self.session, (*self._subs, self._alive))


async def _send_loop(ws, client: Client) -> None:
    while not ws.closed:
        await client.wake.wait()
        client.wake.clear()
        batch = client.take()
        if batch:
            try:
                await ws.send_str("[" + ",".join(batch) + "]")
            except (ConnectionError, RuntimeError):  # the page went mid-send; its handler cleans up
                return


def make_app(watcher: WebWatcher) -> web.Application:
    """The aiohttp application: the page, its assets, the websocket and /stats."""
    hub = watcher.hub

    async def index(request):
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def stats(request):
        return web.json_response(watcher.stats())

    async def ws_handler(request):
        ws = web.WebSocketResponse(heartbeat=WS_HEARTBEAT_S, compress=False)
        await ws.prepare(request)
        client = Client(asyncio.Event())
        hub.attach(client)
        sender = asyncio.create_task(_send_loop(ws, client))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    q = json.loads(msg.data)
                    if q.get("op") == "latlon":
                        ll = hub.latlon(float(q["x"]), float(q["y"]))
                        client.offer("latlon", json.dumps({"type": "latlon", "id": q.get("id"),
                                                           "lat": ll and ll[0], "lon": ll and ll[1]}))
                except (ValueError, TypeError, KeyError, AttributeError):
                    continue  # a malformed question from a page is ignored
        finally:
            hub.detach(client)
            sender.cancel()
        return ws

    app = web.Application()
    app.router.add_get("/", index)
    app.router.add_get("/ws", ws_handler)
    app.router.add_get("/stats", stats)
    app.router.add_static("/static/", STATIC, append_version=False)
    return app


async def _serve(args, host: str, port: int) -> int:
    loop = asyncio.get_running_loop()
    connect = args.zenoh_connect or ([] if args.zenoh_config else [DEFAULT_CONNECT])
    watcher = WebWatcher(make_config(args.zenoh_config, connect=connect), loop)
    runner = web.AppRunner(make_app(watcher), access_log=None)
    await runner.setup()
    try:
        try:
            site = web.TCPSite(runner, host, port)
            await site.start()
        except OSError as exc:
            raise CliError(f"--http {host}:{port}: {exc.strerror or exc}") from None
        bound = runner.addresses[0][1] if runner.addresses else port
        shown = f"[{host}]" if ":" in host else host
        print(f"splinegon watch: live map on http://{shown}:{bound}/ (zenoh {', '.join(connect) or 'config'})",
              flush=True)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass
        duration = getattr(args, "duration", 0.0) or None
        try:
            await asyncio.wait_for(stop.wait(), duration)
        except asyncio.TimeoutError:
            pass
    finally:
        await runner.cleanup()
        watcher.close()
    return 0


def run(args) -> int:
    """``splinegon watch --http``: serve until interrupted (or ``--duration`` s)."""
    host, port = parse_http(args.http)
    try:
        return asyncio.run(_serve(args, host, port))
    except KeyboardInterrupt:
        return 0
    finally:
        sys.stdout.flush()
