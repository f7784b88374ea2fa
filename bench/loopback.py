"""Loopback helpers the benchmarks share: a free port, the child environment,
waiting for a port to listen. Imported by the bench scripts as ``loopback``
(a script's own folder is first on its path)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env() -> dict:
    """This environment with the repository first on PYTHONPATH."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


def wait_listening(port: int, proc=None, timeout: float = 30.0) -> None:
    """Wait (s wall) until something accepts on 127.0.0.1:``port``; a
    ``proc`` (Popen) that exits first is an error."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"process exited ({proc.returncode}) before port {port} listened")
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")
