"""``splinegon sitl``: the SITL stub (or, with ``--attach``, the laser-adding proxy).

The fixed flags (docs/architecture.md, Command line) (--world, --mavlink, --speedup, --truth, --attach) are
declared in service/cli.py; the stub's own (duration, signing, faults) are
added by :func:`extend_parser`. Bad input ends with a one-line error and
exit status 2 (:class:`StubArgumentError`, which the ``splinegon`` dispatcher
reports as it does its own); runs until SIGINT/SIGTERM or
``--duration`` sim seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading

from sitl_stub.world import Window, WorldError, load_world

__all__ = ["extend_parser", "main", "StubArgumentError", "CLI_ERRORS"]


class StubArgumentError(ValueError):
    """A bad flag or world file: the message names the problem (exit status 2).
    The stub imports nothing of service/ but its signing-key reader, so it has its own."""


#: errors the ``splinegon`` dispatcher reports in one line with exit status 2
CLI_ERRORS = (StubArgumentError,)


def extend_parser(p: argparse.ArgumentParser) -> None:
    """Add the stub's own flags to the ``sitl`` subparser."""
    p.add_argument("--duration", type=float, default=None, metavar="SEC",
                   help="stop after this many sim seconds (default: run until interrupted)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key (64 hex digits or a passphrase); unsigned writes are refused")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the world's)")
    p.add_argument("--disarmed", action="store_true", help="start disarmed (still airborne, loitering)")
    p.add_argument("--plain-mission-requests", action="store_true",
                   help="request upload items with plain MISSION_REQUEST, as ArduPilot does (the default)")
    p.add_argument("--mission-request-int", action="store_true",
                   help="request upload items with MISSION_REQUEST_INT from clients that send MISSION_ITEM_INT")
    p.add_argument("--ardupilot-strict", action="store_true",
                   help="ArduPlane's measured behaviours: 1 Hz streams until requested, RAW_IMU/SCALED_IMU2, "
                        "GPS lag, arming refused 25 s after boot, RTL at the mission's end (default: the "
                        "world's [autopilot] ardupilot_strict, true unless set)")
    p.add_argument("--lenient", action="store_true",
                   help="not those, whatever the world says: every stream at the world's rates from the "
                        "start, no GPS lag, no arming delay, no RTL at the mission's end")
    g = p.add_argument_group("faults (override the world's [faults])")
    g.add_argument("--packet-loss", type=float, metavar="PCT", help="drop this %% of messages, each direction")
    g.add_argument("--corruption", type=float, metavar="PCT", help="corrupt this %% of messages, each direction")
    g.add_argument("--gps-glitch", metavar="START,DUR,DX,DY", help="GPS offset (ENU m) over a sim-time window")
    g.add_argument("--gps-outage", metavar="START,DUR", help="no GPS fix over a sim-time window")
    g.add_argument("--link-cut", metavar="START,DUR", help="every link silent over a sim-time window")
    g.add_argument("--reboot-at", type=float, metavar="T", help="autopilot reboots at sim time T (mission kept)")


def _floats(flag, text, n):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise StubArgumentError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise StubArgumentError(f"{flag}: expected {n} comma-separated numbers, got {text!r}")
    if vals[0] < 0 or vals[1] <= 0:
        raise StubArgumentError(f"{flag}: start must be >= 0 and duration > 0, got {text!r}")
    return vals


def _apply_fault_flags(world, args):
    f = world.faults
    kw = {}
    for name in ("packet_loss", "corruption"):
        v = getattr(args, name, None)
        if v is not None:
            if not 0 <= v <= 100:
                raise StubArgumentError(f"--{name.replace('_', '-')}: must be within 0..100, got {v!r}")
            kw[name] = v
    if getattr(args, "gps_glitch", None):
        s, d, dx, dy = _floats("--gps-glitch", args.gps_glitch, 4)
        kw["gps_glitch"] = Window(s, d, (dx, dy))
    if getattr(args, "gps_outage", None):
        s, d = _floats("--gps-outage", args.gps_outage, 2)
        kw["gps_outage"] = Window(s, d)
    if getattr(args, "link_cut", None):
        s, d = _floats("--link-cut", args.link_cut, 2)
        kw["link_cut"] = Window(s, d)
    if getattr(args, "reboot_at", None) is not None:
        if args.reboot_at < 0:
            raise StubArgumentError(f"--reboot-at: must be >= 0, got {args.reboot_at!r}")
        kw["reboot_at"] = args.reboot_at
    if not kw:
        return world
    return dataclasses.replace(world, faults=dataclasses.replace(f, **kw))


def main(args) -> int:
    """Run the stub (or the proxy) until interrupted or ``--duration``; 0 on a clean stop."""
    from sitl_stub.endpoints import parse_url
    from sitl_stub.sim import DEFAULT_ENDPOINTS, Simulator, read_signing_key

    try:
        world = load_world(args.world)
    except WorldError as exc:
        raise StubArgumentError(str(exc)) from None
    world = _apply_fault_flags(world, args)
    urls = args.mavlink or list(DEFAULT_ENDPOINTS)
    for u in urls:
        try:
            parse_url(u)
        except ValueError as exc:
            raise StubArgumentError(f"--mavlink: {exc}") from None
    if args.speedup is not None and not args.speedup > 0:
        raise StubArgumentError(f"--speedup: must be > 0, got {args.speedup!r}")
    if getattr(args, "duration", None) is not None and not args.duration > 0:
        raise StubArgumentError(f"--duration: must be > 0, got {args.duration!r}")
    key = None
    if getattr(args, "signing_key", None):
        try:
            key = read_signing_key(args.signing_key)
        except ValueError as exc:   # SigningKeyError: names the file and the problem
            raise StubArgumentError(f"--signing-key: {exc}") from None

    if args.attach:
        from sitl_stub.proxy import Proxy
        try:
            parse_url(args.attach)
        except ValueError as exc:
            raise StubArgumentError(f"--attach: {exc}") from None
        runner = Proxy(world, args.attach, endpoints=urls, truth_path=args.truth, duration=args.duration)
    else:
        runner = Simulator(world, speedup=args.speedup or 1.0, endpoints=urls, truth_path=args.truth,
                           duration=getattr(args, "duration", None), signing_key=key,
                           armed=not getattr(args, "disarmed", False), seed=getattr(args, "seed", None),
                           plain_mission_requests=not getattr(args, "mission_request_int", False),
                           ardupilot_strict=(False if getattr(args, "lenient", False)
                                             else True if getattr(args, "ardupilot_strict", False) else None))
    done = threading.Event()

    def _stop(signum, frame):
        done.set()
        runner.stop(timeout=0)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            runner.start()
        except OSError as exc:
            raise StubArgumentError(f"cannot open an endpoint or reach --attach: {exc.strerror or exc}") from None
        print(f"splinegon sitl: {world.name}: serving MAVLink on "
              + ", ".join(ep.bound_url for ep in runner.endpoints), file=sys.stderr, flush=True)
        while runner.is_running() and not done.is_set():
            done.wait(0.2)
        runner.stop()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    st = runner.stats
    print(f"splinegon sitl: stopped at sim t={st['sim_time']:.1f} s "
          f"(achieved speedup {st['achieved_speedup']:.1f}x)", file=sys.stderr)
    return 0
