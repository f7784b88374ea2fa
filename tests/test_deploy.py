"""Everything deploy/ ships is started here (issue 12, deploy/).

Why: a configuration nobody runs rots unnoticed; an operator copies these
files to a vehicle and a ground station and expects them to work as they are.

- every zenoh configuration in deploy/zenoh is loaded and opened as a real
  session: the routers listen, the vehicle peers and the ground clients connect
  and a sample crosses (the TLS ones with certificates generated per test);
  only endpoints (to 127.0.0.1, ephemeral ports) and certificate paths are
  rewritten (tests/zenoh_tls.py);
- the service configuration (splinegon.env) and the systemd unit's ExecStart
  start a real ``splinegon serve`` against ``splinegon sitl``, through a
  ``splinegon router`` started from router-tls.json5, watched by
  ``splinegon watch`` with ground-tls.json5; only the link URL, the zenoh
  config's path, the state directory (which systemd provides) and the
  executable's path are substituted;
- the unit is checked with ``systemd-analyze verify`` where it exists, and for
  restart on failure, a state directory and a non-root user everywhere.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from service.bus import Bus

from conftest import free_port, wait_listening
from zenoh_tls import DEPLOY, load, make_pki, shipped, tls_paths

REPO = DEPLOY.parent
UNIT = DEPLOY / "splinegon-serve.service"
ENV_FILE = DEPLOY / "splinegon.env"
WORLD = REPO / "tests" / "e2e_worlds" / "small_circle_bean.toml"
#: every file deploy/ ships, and the test that starts it: a new file needs a test
SHIPPED = {
    "README.md": "read by people",
    "splinegon.env": "test_serve_from_shipped_unit_and_env",
    "splinegon-serve.service": "test_serve_from_shipped_unit_and_env, test_systemd_unit_*",
    "zenoh/router.json5": "test_plain_router_vehicle_ground",
    "zenoh/vehicle.json5": "test_plain_router_vehicle_ground",
    "zenoh/ground.json5": "test_plain_router_vehicle_ground",
    "zenoh/router-tls.json5": "test_tls_router_vehicle_ground, test_serve_from_shipped_unit_and_env",
    "zenoh/vehicle-tls.json5": "test_tls_router_vehicle_ground, test_serve_from_shipped_unit_and_env",
    "zenoh/ground-tls.json5": "test_tls_router_vehicle_ground, test_serve_from_shipped_unit_and_env",
}
#: s wall for zenoh on loopback, and for the stub + service to come up and publish
WAIT_S = 10.0
SERVE_WAIT_S = 60.0


def test_every_shipped_file_has_a_test():
    files = {str(p.relative_to(DEPLOY)) for p in DEPLOY.rglob("*") if p.is_file()}
    assert files == set(SHIPPED), "deploy/ changed: start the new file in a test and list it in SHIPPED"


def _state_arrives(bus, sub, timeout=WAIT_S) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        bus.publish_state({"t": 0.0, "x": 0.0})
        if sub.try_recv() is not None:
            return True
        time.sleep(0.05)
    return False


def test_plain_router_vehicle_ground(tmp_path):
    """router.json5 listens; vehicle.json5 (the service's Bus) connects to it
    and listens itself; ground.json5 gets the vehicle's state through the
    router, and a laptop on the vehicle's listener gets it directly."""
    rep, vep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(load(shipped("router.json5", tmp_path, listen=rep)))
    bus = Bus("uav1", load(shipped("vehicle.json5", tmp_path, connect=rep, listen=vep)))
    ground = zenoh.open(load(shipped("ground.json5", tmp_path, connect=rep)))
    laptop = zenoh.open(load(shipped("ground.json5", tmp_path / "laptop", connect=vep)))
    try:
        for who in (ground, laptop):
            sub = who.declare_subscriber("splinegon/uav1/state", zenoh.handlers.RingChannel(8))
            assert _state_arrives(bus, sub)
        assert list(ground.info.routers_zid()) == [router.info.zid()]
    finally:
        for s in (laptop, ground):
            s.close()
        bus.close()
        router.close()


def test_tls_router_vehicle_ground(tmp_path):
    """router-tls.json5, vehicle-tls.json5 and ground-tls.json5 as shipped, with
    generated certificates: the vehicle's state reaches the ground over mTLS
    (tests/test_zenoh_security.py holds the denied paths)."""
    pki = make_pki(tmp_path / "pki")
    ep = f"tls/127.0.0.1:{free_port()}"
    router = zenoh.open(load(shipped("router-tls.json5", tmp_path, listen=ep, tls=tls_paths(pki, router=True))))
    bus = Bus("uav1", load(shipped("vehicle-tls.json5", tmp_path, connect=ep, tls=tls_paths(pki, "uav1"))))
    ground = zenoh.open(load(shipped("ground-tls.json5", tmp_path, connect=ep, tls=tls_paths(pki, "ground"))))
    try:
        sub = ground.declare_subscriber("splinegon/uav1/state", zenoh.handlers.RingChannel(8))
        assert _state_arrives(bus, sub)
    finally:
        ground.close()
        bus.close()
        router.close()


def test_router_missing_certificate_is_a_one_line_error(tmp_path):
    """``splinegon router`` with router-tls.json5 whose certificate files are
    not there (yet): one line naming the problem, exit 2, no listener left."""
    port = free_port()
    missing = {k: tmp_path / "absent" / f"{k}.pem" for k in tls_paths(make_pki(tmp_path / "pki"), router=True)}
    cfg = shipped("router-tls.json5", tmp_path, listen=f"tls/127.0.0.1:{port}", tls=missing)
    r = subprocess.run([sys.executable, "-m", "service", "router", "--zenoh-config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("splinegon router: error: cannot open zenoh session")


# -- the service configuration and the unit ---------------------------------------------

def read_env_file(path: Path) -> dict:
    """systemd's EnvironmentFile= for the subset splinegon.env uses: KEY=VALUE
    lines, ``#`` comments, no quotes."""
    env = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        key, sep, value = line.partition("=")
        assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"not KEY=VALUE: {line!r}"
        assert not re.search(r"[\"'\\]", value), f"{key}: quotes and escapes are not used here"
        env[key] = value.strip()
    return env


def unit_settings(path: Path) -> dict:
    """``[Section] key -> [values]`` of a unit file, continuation lines joined."""
    out, section, pending = {}, None, ""
    for raw in path.read_text().splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def exec_start(unit: dict, env: dict) -> list[str]:
    """The unit's ExecStart as systemd expands it: ``${VAR}`` inside a word,
    a bare ``$VAR`` word split at whitespace into zero or more words."""
    (cmd,) = unit["Service.ExecStart"]
    words = []
    for w in shlex.split(cmd):
        bare = re.fullmatch(r"\$(\w+)", w)
        if bare:
            words.extend(env[bare.group(1)].split())
        else:
            words.append(re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], w))
    return words


def test_systemd_unit_restart_state_user():
    u = unit_settings(UNIT)
    assert u["Service.Restart"] == ["on-failure"]
    assert u["Service.StateDirectory"] == ["splinegon"]
    (user,) = u["Service.User"]
    assert user not in ("root", "0") and "Service.DynamicUser" not in u
    assert "dialout" in u["Service.SupplementaryGroups"][0].split()
    assert u["Service.RestartPreventExitStatus"] == ["2"]  # a bad argument is not retried
    assert u["Service.EnvironmentFile"] == ["/etc/splinegon/splinegon.env"]
    words = exec_start(u, {**read_env_file(ENV_FILE), "STATE_DIRECTORY": "/var/lib/splinegon"})
    assert words[1:3] == ["serve", "--mavlink"] and "--state-dir" in words


def test_systemd_unit_verify(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed here (no systemd): the unit was not verified")
    # verify checks that ExecStart's program exists: point it at this install's splinegon
    ours = Path(sys.executable).with_name("splinegon")
    assert ours.is_file()
    text = UNIT.read_text()
    assert text.count("/opt/splinegon/.venv/bin/splinegon") == 1
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace("/opt/splinegon/.venv/bin/splinegon", str(ours)))
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on some bad settings (it ignores them with a warning): read what it says
    complaints = [x for x in r.stderr.splitlines() if UNIT.name in x]
    assert r.returncode == 0 and not complaints, r.stderr


def _lines(proc, into: list) -> threading.Thread:
    t = threading.Thread(target=lambda: into.extend(proc.stdout), daemon=True)
    t.start()
    return t


def test_serve_from_shipped_unit_and_env(tmp_path):
    """splinegon.env + the unit's ExecStart start ``splinegon serve`` against
    the stub; it reaches ``splinegon router`` (router-tls.json5) over mTLS as
    CN=uav1; ``splinegon watch`` (ground-tls.json5, CN=ground) prints its
    events; the state directory fills; the unit's KillSignal stops it with an
    exit status the unit counts as success."""
    pki = make_pki(tmp_path / "pki")
    mav, zport = free_port(), free_port()
    ep = f"tls/127.0.0.1:{zport}"
    router_cfg = shipped("router-tls.json5", tmp_path / "router", listen=ep, tls=tls_paths(pki, router=True))
    vehicle_cfg = shipped("vehicle-tls.json5", tmp_path / "vehicle", connect=ep, tls=tls_paths(pki, "uav1"))
    ground_cfg = shipped("ground-tls.json5", tmp_path / "ground", connect=ep, tls=tls_paths(pki, "ground"))
    env = read_env_file(ENV_FILE)
    vehicle = env["SPLINEGON_VEHICLE"]
    assert Path(env["SPLINEGON_ZENOH_CONFIG"]).name == vehicle_cfg.name  # the shipped choice: mTLS
    env.update(SPLINEGON_MAVLINK=f"tcp:127.0.0.1:{mav}", SPLINEGON_ZENOH_CONFIG=str(vehicle_cfg),
               STATE_DIRECTORY=str(tmp_path / "state"))
    (tmp_path / "state").mkdir()  # systemd creates StateDirectory before ExecStart
    words = exec_start(unit_settings(UNIT), env)
    assert words[0].endswith("/splinegon")
    serve_cmd = [sys.executable, "-m", "service", *words[1:]]
    penv = dict(os.environ, PYTHONPATH=str(REPO))
    procs = {}

    def spawn(name, cmd, stdout=subprocess.DEVNULL):
        # stderr to a file: a pipe nobody reads fills at 64 KiB of log, and
        # the process then blocks in a write and cannot stop on its signal
        with open(tmp_path / f"{name}.err", "w") as err:
            procs[name] = subprocess.Popen(cmd, stdout=stdout, stderr=err, text=True, env=penv)
            procs[name].err_path = tmp_path / f"{name}.err"

    try:
        spawn("router", [sys.executable, "-m", "service", "router", "--zenoh-config", str(router_cfg)])
        spawn("sitl", [sys.executable, "-m", "service", "sitl", "--world", str(WORLD),
                       "--mavlink", f"tcpin:127.0.0.1:{mav}"])
        wait_listening(zport, proc=procs["router"])
        wait_listening(mav, proc=procs["sitl"])
        spawn("watch", [sys.executable, "-m", "service", "watch", "--zenoh-config", str(ground_cfg),
                        "--vehicle", vehicle, "--duration", str(SERVE_WAIT_S)], stdout=subprocess.PIPE)
        watched: list = []
        _lines(procs["watch"], watched)
        ground = zenoh.open(load(ground_cfg))
        try:
            state = ground.declare_subscriber(f"splinegon/{vehicle}/state", zenoh.handlers.RingChannel(8))
            time.sleep(0.5)  # the watcher subscribes before the service's first event
            spawn("serve", serve_cmd)
            end = time.monotonic() + SERVE_WAIT_S
            got = None
            while got is None and time.monotonic() < end and procs["serve"].poll() is None:
                got = state.try_recv() or time.sleep(0.05)
            assert got is not None, f"no state from serve: {procs['serve'].poll()} {_stderr(procs['serve'])}"
            doc = json.loads(got.payload.to_bytes())
            assert {"lat", "lon", "x", "y", "sigma_x"} <= set(doc)
        finally:
            ground.close()
        while not any("[event]" in x for x in watched) and time.monotonic() < end:
            time.sleep(0.05)
        assert any("[event]" in x and "origin_set" in x for x in watched), watched
        while not (tmp_path / "state" / "state.json").is_file() and time.monotonic() < end:
            time.sleep(0.05)
        assert (tmp_path / "state" / "state.json").is_file()
        u = unit_settings(UNIT)
        assert u["Service.KillSignal"] == ["SIGINT"]
        procs["serve"].send_signal(signal.SIGINT)
        try:
            rc = procs["serve"].wait(timeout=float(u["Service.TimeoutStopSec"][0]))
        except subprocess.TimeoutExpired:
            procs["serve"].send_signal(signal.SIGUSR1)     # its stacks, to its stderr
            time.sleep(1.0)
            pytest.fail(f"serve did not stop within TimeoutStopSec: {procs['serve'].err_path.read_text()[-6000:]}")
        assert rc == 0 or str(rc) in u["Service.SuccessExitStatus"][0].split(), _stderr(procs["serve"])
        procs["router"].send_signal(signal.SIGTERM)
        assert procs["router"].wait(timeout=WAIT_S) == 0
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=WAIT_S)


def _stderr(proc) -> str:
    tail = proc.err_path.read_text()[-2000:]
    return tail if proc.poll() is not None else f"(running) {tail}"

