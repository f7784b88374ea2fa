"""Shared fixtures: loopback ports and the project's paths."""

from __future__ import annotations

import socket
import time

import pytest

from service.conventions import use_mavlink2

# the tests' own pymavlink clients speak MAVLink 2, as the service does: set
# up once, here, before any test module imports mavutil
use_mavlink2()


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """An ephemeral port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_listening(port: int, timeout: float = 30.0, proc=None) -> None:
    """Return once something accepts TCP connections on 127.0.0.1:``port``
    (a router or a stub coming up); raise if ``proc`` exits first or the
    wait outlasts ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            pass
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited ({proc.returncode}) before port {port} listened")
        if time.monotonic() > end:
            raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")
        time.sleep(0.05)


@pytest.fixture
def tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


@pytest.fixture
def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


# -- how long each layer took (issue 13): printed at the end of every run --

_LAYER_S: dict[str, list] = {"fast": [0, 0.0], "e2e": [0, 0.0]}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    t0 = time.monotonic()
    yield
    layer = "e2e" if item.get_closest_marker("e2e") else "fast"
    _LAYER_S[layer][0] += 1
    _LAYER_S[layer][1] += time.monotonic() - t0


def pytest_terminal_summary(terminalreporter):
    parts = [f"{name} {n} tests {s:.0f} s" for name, (n, s) in _LAYER_S.items() if n]
    if parts:
        terminalreporter.write_line("layers (set-up, call and tear-down, wall): " + "; ".join(parts))
