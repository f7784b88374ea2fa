"""Real SITL autopilots for the end-to-end tests: ArduPlane and PX4 (SIH).

Each is started in its own temporary directory (both write parameters, logs
and, for ArduPlane, ``eeprom.bin`` where they run) on instance numbers whose
ports are free, and stopped by its PID. Where the binary is absent the caller
skips with the reason :func:`find_arduplane` / :func:`find_px4` gives.

ArduPlane instance N serves MAVLink 2 on TCP 5760+10N (SERIAL0), 5762+10N
(SERIAL1) and 5763+10N (SERIAL2). PX4 instance N listens on UDP 14580+N
(onboard link) and sends to 127.0.0.1:14540+N; its ground-station link
listens on 18570+N and sends to 14550 (every instance).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

#: instance numbers tried, in order (the brief keeps 0-2 for people)
INSTANCES = range(3, 10)


def find_arduplane() -> tuple[Path | None, str]:
    """(path of the ArduPlane SITL binary, "") or (None, why it is not there)."""
    cands = []
    env = os.environ.get("ARDUPLANE")
    if env:
        cands.append(Path(env))
    cands.append(SHARED / "ardupilot" / "arduplane")
    which = shutil.which("arduplane")
    if which:
        cands.append(Path(which))
    for c in cands:
        if c.is_file() and os.access(c, os.X_OK):
            return c, ""
    return None, ("no ArduPlane SITL: none of $ARDUPLANE, ../shared/ardupilot/arduplane "
                  "or arduplane on PATH (build one with ./waf plane --board sitl)")


def find_px4() -> tuple[Path | None, str]:
    """(path of run-px4, "") or (None, why it is not there)."""
    c = Path(os.environ.get("RUN_PX4", SHARED / "px4" / "run-px4"))
    if c.is_file() and os.access(c, os.X_OK):
        return c, ""
    return None, "no PX4 SITL: neither $RUN_PX4 nor ../shared/px4/run-px4"


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _lock(kind: str, n: int):
    """An exclusive claim on instance ``n`` between test processes (a lock file
    held open; released when the process exits)."""
    import fcntl

    f = open(f"/tmp/splinegon-{kind}-instance-{n}.lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    return f


class _SitlProcess:
    """A SITL autopilot process we started: stopped by SIGTERM to its PID, its
    instance lock released; a context manager around start()/stop()."""

    proc = None
    _lockf = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if getattr(self, "_log", None):
            self._log.close()
        if self._lockf is not None:
            self._lockf.close()
            self._lockf = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


class ArduPlane(_SitlProcess):
    """One ArduPlane SITL process. ``port(k)`` is SERIALk's TCP port."""

    def __init__(self, binary: Path, workdir: Path, home, speedup: float = 5.0,
                 instance: int | None = None, extra_params: dict | None = None):
        self.binary = Path(binary)
        self.workdir = Path(workdir)
        self.home = tuple(home)          # lat, lon, alt AMSL, heading deg
        self.speedup = float(speedup)
        self.instance = instance
        self.extra_params = dict(extra_params or {})
        self.proc: subprocess.Popen | None = None
        self._lockf = None
        self.log_path = self.workdir / "arduplane.log"

    def port(self, serial: int) -> int:
        return 5760 + 10 * self.instance + {0: 0, 1: 2, 2: 3}[serial]

    def _claim(self) -> None:
        for n in ([self.instance] if self.instance is not None else INSTANCES):
            lk = _lock("arduplane", n)
            if lk is None:
                continue
            base = 5760 + 10 * n
            if all(_tcp_free(base + k) for k in range(4)):
                self.instance, self._lockf = n, lk
                return
            lk.close()
        raise RuntimeError("no free ArduPlane instance number (ports 5760+10N busy for N in 3..9)")

    def start(self, timeout: float = 20.0) -> "ArduPlane":
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._claim()
        parm = self.binary.with_name("plane.parm")
        defaults = [str(parm)] if parm.is_file() else []
        if self.extra_params:
            extra = self.workdir / "extra.parm"
            extra.write_text("".join(f"{k} {v}\n" for k, v in self.extra_params.items()))
            defaults.append(str(extra))
        lat, lon, alt, hdg = self.home
        cmd = [str(self.binary), "-w", "--model", "plane", "--speedup", f"{self.speedup:g}",
               "-I", str(self.instance), "--home", f"{lat},{lon},{alt},{hdg}", "--serial0", "tcp:0"]
        if defaults:
            cmd += ["--defaults", ",".join(defaults)]
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ArduPlane exited ({self.proc.returncode}): {self.log_path.read_text()[-2000:]}")
            try:
                with socket.create_connection(("127.0.0.1", self.port(2)), 0.5):
                    return self
            except OSError:
                time.sleep(0.2)
        raise RuntimeError(f"ArduPlane did not open its ports within {timeout:.0f} s")



class Px4(_SitlProcess):
    """One PX4 SITL (SIH fixed wing) process on instance N.

    ``onboard_port`` (14540+N) is where PX4 sends its onboard link; a client
    binds ``udpin:127.0.0.1:<onboard_port>``.
    """

    def __init__(self, run_px4: Path, workdir: Path, home, speed: float = 5.0,
                 instance: int | None = None):
        self.run_px4 = Path(run_px4)
        self.workdir = Path(workdir)
        self.home = tuple(home)          # lat, lon, alt AMSL
        self.speed = float(speed)
        self.instance = instance
        self.proc: subprocess.Popen | None = None
        self._lockf = None
        self.log_path = self.workdir / "px4.log"

    @property
    def onboard_port(self) -> int:
        return 14540 + self.instance

    def _claim(self) -> None:
        for n in ([self.instance] if self.instance is not None else INSTANCES):
            lk = _lock("px4", n)
            if lk is None:
                continue
            if all(_udp_free(p) for p in (14540 + n, 14580 + n, 18570 + n)):
                self.instance, self._lockf = n, lk
                return
            lk.close()
        raise RuntimeError("no free PX4 instance number (UDP 14540+N/14580+N busy for N in 3..9)")

    def start(self) -> "Px4":
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._claim()
        lat, lon, alt = self.home[:3]
        env = dict(os.environ, PX4_SIM_SPEED_FACTOR=f"{self.speed:g}", PX4_HOME_LAT=str(lat),
                   PX4_HOME_LON=str(lon), PX4_HOME_ALT=str(alt))
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([str(self.run_px4), str(self.workdir / "px4"), str(self.instance)],
                                     cwd=self.workdir, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        time.sleep(0.5)
        if self.proc.poll() is not None:
            raise RuntimeError(f"PX4 exited ({self.proc.returncode}): {self.log_path.read_text()[-2000:]}")
        return self



# ----------------------------------------------------------------------------
# one end-to-end flight: autopilot + laser proxy + serve, watched independently
# ----------------------------------------------------------------------------

#: wall s the service may stay paused (not steering) before the flight counts as over
PAUSED_GIVE_UP_S = 20.0


class Flight:
    """What one flight left behind (see :func:`fly`)."""

    def __init__(self):
        self.gave_up = None      # why the flight was cut short, if it was
        self.download_error = None
        self.track = []          # (t boot s, lat, lon, rel alt m): the autopilot's GLOBAL_POSITION_INT
        self.states = []         # zenoh splinegon/<v>/state payloads
        self.events = []         # zenoh splinegon/<v>/events payloads
        self.missions = []       # zenoh splinegon/<v>/mission payloads
        self.state = None        # the last state.json
        self.held_mission = None  # the mission downloaded from the autopilot at the end (MAVSDK items)
        self.logs = {}           # name -> text
        self.wall_s = 0.0
        self.serve_rc = None


def _home_of(world):
    """(lat, lon, alt AMSL, compass heading deg) of the world's vehicle start."""
    import math

    import pymap3d

    sx, sy = world.vehicle.start
    lat, lon, _ = pymap3d.enu2geodetic(sx, sy, 0.0, *world.origin)
    return float(lat), float(lon), float(world.origin[2]), (90.0 - math.degrees(world.vehicle.heading)) % 360.0


def write_route_plan(world, path, altitude: float = 100.0) -> None:
    """The world's route as a QGroundControl .plan (what an operator would draw)."""
    import numpy as np

    from service.planning.mission import mission_items
    from service.planning.qgc_plan import write_plan

    items = mission_items(np.asarray(world.route, float), world.origin, altitude)
    write_plan(path, items, world.origin)


#: PX4 ground-station-link streams the watch turns off: ATTITUDE, ATTITUDE_QUATERNION,
#: LOCAL_POSITION_NED, SERVO_OUTPUT_RAW, VFR_HUD, ATTITUDE_TARGET,
#: POSITION_TARGET_LOCAL_NED, ALTITUDE, GPS_RAW_INT
QUIET_ON_PX4_GCS_LINK = (30, 31, 32, 36, 74, 83, 85, 141, 24)


def _watch_track(url: str, flight: Flight, stop, rate_hz: int = 10):
    """Record the autopilot's own GLOBAL_POSITION_INT from a spare port (a thread)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(url, source_system=251, source_component=190)
    try:
        hb = None
        end = time.monotonic() + 60.0
        while hb is None and time.monotonic() < end and not stop.is_set():
            conn.mav.heartbeat_send(6, 8, 0, 0, 4)   # a udpout peer (PX4) answers who speaks first
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and (hb.autopilot == 8 or hb.type == 6):
                hb = None
        if hb is None:
            return
        asked = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if now - asked > 5.0:   # again now and then: an autopilot forgets on reboot
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                if hb.autopilot == 12:
                    # PX4's ground-station link streams at up to 4 MB/s: off with what
                    # the watch does not read, so that PX4 keeps its CPU for its
                    # onboard link (the service's)
                    for mid in QUIET_ON_PX4_GCS_LINK:
                        conn.mav.command_long_send(hb.get_srcSystem(), 1, 511, 0, mid, -1, 0, 0, 0, 0, 0)
                else:
                    conn.mav.request_data_stream_send(hb.get_srcSystem(), 1, 6, rate_hz, 1)
                conn.mav.command_long_send(hb.get_srcSystem(), 1, 511, 0, 33, 1e6 / rate_hz, 0, 0, 0, 0, 0)
                asked = now
            m = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == 1:
                flight.track.append((m.time_boot_ms * 1e-3, m.lat * 1e-7, m.lon * 1e-7, m.relative_alt * 1e-3))
    finally:
        conn.close()


def _record_tlog(url: str, path: Path, stop) -> None:
    """Everything a client of ``url`` receives, as a .tlog (``splinegon replay`` reads it)."""
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(url, source_system=249, source_component=190)
    except OSError:
        return
    with open(path, "wb") as f:
        while not stop.is_set():
            m = conn.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() != "BAD_DATA":
                f.write(int(time.time() * 1e6).to_bytes(8, "big") + m.get_msgbuf())
    conn.close()


def download_mission(url: str, timeout: float = 30.0):
    """The mission the autopilot holds, through an independent MAVSDK ground station."""
    import asyncio

    async def main():
        from mavsdk.asyncio import Configuration, Mavsdk
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

        gcs = Mavsdk(Configuration.create_manual(250, 190, True))
        try:
            await gcs.add_any_connection(url)
            system = await gcs.first_autopilot(timeout_s=timeout)
            if system is None:
                raise RuntimeError(f"no autopilot on {url}")
            return await MissionRawAsync(system).download_mission()
        finally:
            gcs.destroy()

    return asyncio.run(main())


def fly(autopilot, world_path, workdir: Path, *, upstream: str, spare: str, download_url: str,
        vehicle: str = "uave2e", max_wall_s: float = 600.0, serve_args=()) -> Flight:
    """Run the laser proxy on ``upstream`` and ``serve --start`` through it until
    the route is complete (or ``max_wall_s``); watch ``spare`` meanwhile; at the
    end download the autopilot's mission from ``download_url`` (MAVSDK URL)."""
    import sys
    import threading

    from conftest import free_port
    from service.bus import make_config, open_session
    from sitl_stub.world import load_world

    world = load_world(world_path)
    workdir = Path(workdir)
    plan = workdir / "route.plan"
    write_route_plan(world, plan)
    flight = Flight()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    pp, zp = free_port(), free_port()
    zep = f"tcp/127.0.0.1:{zp}"
    state_dir = workdir / "state"
    procs = {}
    stop = threading.Event()
    watcher = threading.Thread(target=_watch_track, args=(spare, flight, stop), daemon=True)
    session = None
    t0 = time.monotonic()
    try:
        watcher.start()
        procs["proxy"] = subprocess.Popen(
            [sys.executable, "-m", "service", "sitl", "--world", str(world_path), "--attach", upstream,
             "--mavlink", f"tcpin:127.0.0.1:{pp}"],
            stdout=open(workdir / "proxy.out", "w"), stderr=open(workdir / "proxy.err", "w"), env=env)
        _wait_port(pp, 20.0, procs["proxy"])
        recorder = threading.Thread(target=_record_tlog, args=(f"tcp:127.0.0.1:{pp}", workdir / "proxy.tlog", stop),
                                    daemon=True)
        recorder.start()
        procs["serve"] = subprocess.Popen(
            [sys.executable, "-m", "service", "-v", "serve", "--mavlink", f"tcp:127.0.0.1:{pp}", "--plan", str(plan),
             "--state-dir", str(state_dir), "--vehicle", vehicle, "--zenoh-listen", zep, "--start",
             "--exit-when-done", *serve_args],
            stdout=open(workdir / "serve.out", "w"), stderr=open(workdir / "serve.err", "w"), env=env)
        time.sleep(1.0)
        session = open_session(make_config(connect=[zep]))
        subs = []
        for key, sink in (("state", flight.states), ("events", flight.events), ("mission", flight.missions)):
            subs.append(session.declare_subscriber(
                f"splinegon/{vehicle}/{key}",
                lambda s, sink=sink: sink.append(json.loads(s.payload.to_bytes()))))
        end = t0 + max_wall_s
        paused_since = None
        while time.monotonic() < end:
            if procs["serve"].poll() is not None or procs["proxy"].poll() is not None:
                break
            # the service stopped steering (the autopilot took over, e.g. RTL at
            # the end of a mission) and did not take over again: the flight is over
            mode = (flight.states[-1].get("mode") if flight.states else None)
            if mode == "paused":
                paused_since = paused_since or time.monotonic()
                if time.monotonic() - paused_since > PAUSED_GIVE_UP_S:
                    flight.gave_up = "paused"
                    break
            else:
                paused_since = None
            time.sleep(0.5)
        flight.serve_rc = procs["serve"].poll()
    finally:
        flight.wall_s = time.monotonic() - t0
        for name in ("serve", "proxy"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        stop.set()
        watcher.join(5)
        if "recorder" in locals():
            recorder.join(5)
        if session is not None:
            session.close()
        (workdir / "recorded.json").write_text(json.dumps(
            {"track": flight.track, "states": flight.states, "events": flight.events,
             "missions": flight.missions}, default=float))
        for name in ("serve", "proxy"):
            for ext in ("out", "err"):
                f = workdir / f"{name}.{ext}"
                if f.exists():
                    flight.logs[f"{name}.{ext}"] = f.read_text(errors="replace")
    try:
        flight.state = json.loads((state_dir / "state.json").read_text())
    except (OSError, ValueError):
        flight.state = None
    try:
        flight.held_mission = download_mission(download_url)
    except RuntimeError as exc:
        flight.download_error = str(exc)
    return flight


def _wait_port(port: int, timeout: float, proc) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited ({proc.returncode}) before opening port {port}")
        try:
            with socket.create_connection(("127.0.0.1", port), 0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"nothing listening on {port} within {timeout:.0f} s")


# ----------------------------------------------------------------------------
# the figures of issue 11
# ----------------------------------------------------------------------------

def track_enu(flight: Flight, world, min_height: float = 20.0):
    """(t, xy) of the autopilot's own airborne track, ENU m about the world origin."""
    import numpy as np
    import pymap3d

    tr = np.asarray(flight.track, float).reshape(-1, 4)
    tr = tr[tr[:, 3] > min_height]
    e, n, _ = pymap3d.geodetic2enu(tr[:, 1], tr[:, 2], np.full(len(tr), world.origin[2]), *world.origin)
    return tr[:, 0], np.column_stack([np.atleast_1d(e), np.atleast_1d(n)])


def clearances(world, xy) -> list[float]:
    """Per true obstacle, the track's smallest distance to it, m (negative: inside)."""
    import numpy as np

    out = []
    for shape in world.shapes:
        d = shape.distance(xy)
        d = np.where(shape.contains(xy), -d, d)
        out.append(float(np.min(d)) if len(d) else float("inf"))
    return out


def ekf_agreement(flight: Flight, max_gap_s: float = 0.5) -> dict:
    """How often the service's published position lies within its own 99 %
    bound of the autopilot's GLOBAL_POSITION_INT at the same (autopilot) time."""
    import numpy as np
    import pymap3d

    tr = np.asarray(flight.track, float).reshape(-1, 4)
    tr = tr[tr[:, 3] > 20.0]
    order = np.argsort(tr[:, 0])
    tr = tr[order]
    n_in = n = 0
    errs = []
    for st in flight.states:
        t, lat, lon, b = st.get("t"), st.get("lat"), st.get("lon"), st.get("bound_m")
        if t is None or lat is None or b is None or not len(tr):
            continue
        k = int(np.searchsorted(tr[:, 0], t))
        if k == 0 or k >= len(tr) or tr[k, 0] - tr[k - 1, 0] > max_gap_s:
            continue
        a = (t - tr[k - 1, 0]) / (tr[k, 0] - tr[k - 1, 0])
        la = tr[k - 1, 1] + a * (tr[k, 1] - tr[k - 1, 1])
        lo = tr[k - 1, 2] + a * (tr[k, 2] - tr[k - 1, 2])
        e, nn, _ = pymap3d.geodetic2enu(lat, lon, 0.0, la, lo, 0.0)
        err = float(np.hypot(e, nn))
        errs.append(err)
        n += 1
        n_in += err <= b
    errs = np.asarray(errs)
    return {"n": n, "within": n_in / n if n else 0.0,
            "median_error_m": float(np.median(errs)) if n else None,
            "p99_error_m": float(np.percentile(errs, 99)) if n else None,
            "median_bound_m": float(np.median([s["bound_m"] for s in flight.states if s.get("bound_m")]))
            if flight.states else None}


def map_figures(flight: Flight, world, margin: float = 20.0) -> dict:
    """The demo's scoring (service.demo.score) of the service's final map."""
    from mapping import ObstacleMap, map_document
    from service.demo import score

    st = flight.state
    om = ObstacleMap.from_dict(st["map"])
    doc = map_document(om.obstacles, origin=tuple(st["origin"]), vehicle="e2e", t=st["t"])
    _t, xy = track_enu(flight, world)
    return score(world, doc, xy, margin)


def mission_matches(flight: Flight, home_item: bool) -> tuple[bool, str]:
    """Whether the mission the autopilot holds is the service's last upload
    (zenoh ``mission``), within ArduPilot's storage rounding."""
    if not flight.missions:
        return False, "no mission published"
    if flight.held_mission is None:
        return False, f"no mission downloaded: {flight.download_error}"
    ours = flight.missions[-1]["items"]
    theirs = sorted(flight.held_mission or [], key=lambda i: i.seq)
    if len(ours) != len(theirs):
        return False, f"{len(theirs)} items held, {len(ours)} uploaded"
    for a, b in list(zip(ours, theirs))[1 if home_item else 0:]:
        if int(a["command"]) != int(b.command):
            return False, f"item {b.seq}: command {b.command} != {a['command']}"
        if abs(round(a["lat"] * 1e7) - b.x) > 2 or abs(round(a["lon"] * 1e7) - b.y) > 2:
            return False, f"item {b.seq}: position {b.x},{b.y} != {a['lat']},{a['lon']}"
        if abs(float(a["alt"]) - float(b.z)) > 0.05:
            return False, f"item {b.seq}: altitude {b.z} != {a['alt']}"
    return True, f"{len(theirs)} items"


def exceptions_in(logs: dict) -> list[str]:
    """Log lines that show an exception (a traceback or an ERROR record)."""
    bad = []
    for name, text in logs.items():
        for line in text.splitlines():
            if "Traceback" in line or " ERROR " in line or "Exception" in line:
                bad.append(f"{name}: {line[:200]}")
    return bad


#: the EKF agrees with the autopilot's own position within its 99 % bound this
#: often at least: the issue's goal (measured 0.992-1.0 over ArduPlane's and
#: PX4's flights since the EKF widens over IMU silences)
EKF_WITHIN_FLOOR = 0.97


def fly_until_passed(name: str, one_flight, tmp_path, retries: int, margin: float, mean_error_goal: float) -> None:
    """Fly ``one_flight(work_dir) -> (flight, figures)`` until its figures pass
    :func:`assert_service_figures`, at most ``1 + retries`` times: a real
    autopilot's flight differs run to run, so a miss is flown again, and
    printed (the closing notes count them). Each flight's figures go to
    ``<work>/figures.json``."""
    for attempt in range(1 + retries):
        work = Path(tmp_path) / f"flight{attempt}"
        work.mkdir()
        flight, figs = one_flight(work)
        (work / "figures.json").write_text(json.dumps(figs, indent=1, default=float))
        print(f"\n{name} (flight {attempt}): " + json.dumps(figs, default=float))
        try:
            assert_service_figures(flight, figs, margin, mean_error_goal)
            return
        except AssertionError as exc:
            if attempt == retries:
                raise
            print(f"\n{name}: flight {attempt} missed, flown again: {exc}")


def assert_service_figures(flight, figs: dict, margin: float, mean_error_goal: float) -> None:
    """Issue 11's goals against a real autopilot: the service ran and raised
    nothing; every true obstacle is mapped and closed, with mean boundary
    error <= ``mean_error_goal`` m and nothing spurious; the autopilot's own
    track keeps ``margin`` m from every true obstacle; the autopilot holds
    the mission uploaded last; the EKF agrees with the autopilot's own
    position."""
    assert flight.state is not None, flight.logs.get("serve.err", "")[-3000:]
    assert not figs["exceptions"], figs["exceptions"]
    for ob in figs["obstacles"]:
        assert ob["mapped_id"] is not None and ob["closed"], figs["obstacles"]
        assert ob["mean_error_m"] <= mean_error_goal, figs["obstacles"]
    assert not figs["extra_mapped_ids"], figs
    assert figs["mission_held"]["matches"], figs["mission_held"]
    assert figs["ekf"]["within"] >= EKF_WITHIN_FLOOR, figs["ekf"]
    assert min(figs["clearance_m"]) >= margin, figs["clearance_m"]
    print(f"\nguidance: route complete {figs['route_complete']}, closed "
          f"{sum(bool(o['closed']) for o in figs['obstacles'])}/{len(figs['obstacles'])}, clearance of the "
          f"autopilot's own track {figs['clearance_m']} m (margin {margin} m)")
