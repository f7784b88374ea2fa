"""The planner's worker process: its start-up and its jobs.

Planning is pure CPU (service.guidance.solve); it runs in a process of its
own so that it takes the other core instead of fighting the telemetry loop
for the GIL. This module is all the worker imports: guidance and the
planner, not the service's link, bus or MAVSDK.
"""

from __future__ import annotations

import ctypes
import os
import signal
import threading
import time

from service.guidance import solve

__all__ = ["init", "warm_up", "solve_job", "PLANNER_NICE", "planner_nice", "env_nice"]

#: the planner worker's nice increment (it yields the CPU to the loop);
#: the environment variable PLANNER_NICE_ENV overrides it
PLANNER_NICE = 10
PLANNER_NICE_ENV = "SPLINEGON_PLANNER_NICE"


def env_nice(var: str, default: int) -> int:
    """A nice increment from the environment variable ``var`` (an integer,
    held to 0..19), else ``default``: a malformed value is ignored, not fatal."""
    raw = os.environ.get(var, "").strip()
    try:
        return min(19, max(0, int(raw))) if raw else int(default)
    except ValueError:
        return int(default)


def planner_nice() -> int:
    """The planner worker's nice increment: PLANNER_NICE, or $SPLINEGON_PLANNER_NICE."""
    return env_nice(PLANNER_NICE_ENV, PLANNER_NICE)


def init(parent_pid: int) -> None:
    """Planner worker start-up: die with the service, even when it is SIGKILLed
    (a pool worker otherwise lives on, orphaned, blocked on its queue)."""
    try:
        # the planner yields the CPU to the service's loop and to anything
        # else on the machine (a SITL autopilot): a plan that lands a little
        # later costs less than a mission transfer slowed five times (seen at
        # 10x on 2 cores: evasion uploads at 0.2 s wall beside a busy planner)
        os.nice(planner_nice())
    except (OSError, AttributeError):
        pass
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(0)
            time.sleep(1.0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def warm_up() -> bool:
    """A first job, sent at start: the worker has then imported guidance and
    the planner (this module's imports) before the first plan is due."""
    return True


def solve_job(request):
    """Worker-process job: one guidance planning request (service.guidance.solve)."""
    return solve(request)
