"""The ``splinegon`` console script: argument parsing and dispatch only.

Each subcommand lives in its own module, imported lazily so that ``--help``
and ``plot`` stay fast. A module may add flags of its own through an
``extend_parser(parser)`` function; the fixed flags (docs/architecture.md, Command line) are declared here so
that nobody drops one by accident.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from service.errors import CliError

#: subcommand -> (module, one-line help)
COMMANDS = {
    "demo": ("service.demo", "run stub, zenoh router and service on one machine and map a world"),
    "sitl": ("sitl_stub.cli", "run the SITL stub (or a laser-adding proxy in front of a real SITL)"),
    "serve": ("service.app", "run the service against a live autopilot"),
    "replay": ("service.replay", "estimate and map offline over a recorded .tlog"),
    "watch": ("service.watch", "subscribe to the zenoh map and print each update"),
    "router": ("service.router", "run a zenoh router (the ground station's) from a zenoh config file"),
    "fleet": ("service.fleet", "fuse every vehicle's map into the fleet map on splinegon/fleet/map"),
    "plot": ("service.plot", "draw a map.json (and a trajectory CSV)"),
}


def _contract_args(name: str, p: argparse.ArgumentParser) -> None:
    if name == "demo":
        p.add_argument("--world", help="world TOML file (default: the bundled world)")
        p.add_argument("--speedup", type=float, default=None, help="sim time / wall time (default 10, shared among a fleet of more than 2: 20/N; on a 2-core machine the service's reaction, in sim s, grows with it)")
        p.add_argument("--out", default="./demo-out", help="output directory")
        p.add_argument("--zenoh-listen", default="tcp/127.0.0.1:7447",
                       help="endpoint of the embedded zenoh router")
    elif name == "sitl":
        p.add_argument("--world", required=True, help="world TOML file")
        p.add_argument("--mavlink", action="append", default=None, metavar="URL",
                       help="endpoint (tcpin:/udpin:/udpout:HOST:PORT), repeatable")
        p.add_argument("--speedup", type=float, default=1.0, help="sim time / wall time")
        p.add_argument("--truth", help="write the true trajectory CSV here")
        p.add_argument("--attach", metavar="URL", help="proxy in front of a real SITL autopilot at URL")
    elif name == "serve":
        p.add_argument("--mavlink", required=True, metavar="URL", help="pymavlink link URL or serial device")
        p.add_argument("--plan", help="QGroundControl .plan with the route")
        p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP")
        p.add_argument("--zenoh-listen", action="append", default=[], metavar="EP")
        p.add_argument("--zenoh-config", help="zenoh 1.x JSON5 config file")
        p.add_argument("--vehicle", default="uav1", help="vehicle name in zenoh keys")
        p.add_argument("--state-dir", help="directory for the persisted map and route progress")
    elif name == "replay":
        p.add_argument("tlog", metavar="FILE.tlog")
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--origin", metavar="LAT,LON,ALT", help="map origin (default: first good GPS fix)")
    elif name == "watch":
        p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP")
        p.add_argument("--vehicle", default="uav1")
    elif name == "plot":
        p.add_argument("map", metavar="MAP.json")
        p.add_argument("-o", "--output", default=None, help="PNG file (default: MAP.png)")
        p.add_argument("--trajectory", metavar="CSV", action="append", default=[],
                       help="trajectory CSV to draw, repeatable (one track per vehicle)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="splinegon",
        description="Map curved obstacles from the air with 2D splinegons over MAVLink.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (modname, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        _contract_args(name, p)
        mod = _load(modname)
        if mod is not None and hasattr(mod, "extend_parser"):
            mod.extend_parser(p)
        p.set_defaults(_module=modname, _parser=p)
    return parser


def _load(modname: str):
    try:
        return importlib.import_module(modname)
    except ModuleNotFoundError as exc:
        if exc.name == modname:
            return None
        raise


#: the interpreter's thread switch interval, s (CPython's default is 0.005).
#: Every MAVLink reply crosses threads here (the link's reader, MAVSDK's
#: callbacks, the asyncio loop): each crossing waits up to one interval for
#: the busy thread to let go, and a mission transfer makes tens of them
GIL_SWITCH_S = 0.0005


def main(argv: list[str] | None = None) -> int:
    sys.setswitchinterval(GIL_SWITCH_S)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    mod = _load(args._module)
    if mod is None or not hasattr(mod, "main"):
        print(f"splinegon {args.command}: not implemented yet", file=sys.stderr)
        return 2
    try:
        rc = mod.main(args)
    except (CliError, *getattr(mod, "CLI_ERRORS", ())) as exc:
        print(f"splinegon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
