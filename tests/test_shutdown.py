"""A service and a fleet demo that are done end, even when a part of them does not.

Why: in one CI run of the fleet-of-three e2e, a vehicle's service whose route
was complete never exited. It had left its loop, its link was still open, and
its asyncio loop sat idle for 10 minutes, so the fleet demo waited past the
test's 180 s.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import multiprocessing as mp
import time

from service import app
from service.app import _cancel_all
from service import demo_fleet


def test_a_task_that_ignores_its_cancellation_does_not_hold_the_service():
    release = asyncio.Event()

    async def stubborn():
        try:
            await asyncio.sleep(10)
        except asyncio.CancelledError:
            await release.wait()      # takes no notice of its cancellation until released

    async def polite():
        await asyncio.sleep(10)

    async def main():
        a, b = asyncio.create_task(stubborn()), asyncio.create_task(polite())
        await asyncio.sleep(0)
        t0 = time.monotonic()
        await _cancel_all([a, b], timeout_s=0.3)
        took = time.monotonic() - t0
        assert b.cancelled() and not a.done()
        release.set()
        await a
        return took

    took = asyncio.run(main())
    assert took < 5.0


def test_a_plan_still_running_at_exit_is_cut_short_within_the_units_stop_timeout():
    """A niced orbit plan on a busy machine outlasted systemd's TimeoutStopSec
    (10 s) while the service waited for it at exit; now it gets POOL_GRACE_S,
    then its worker is terminated."""

    async def close(job_s):
        pool = cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
        pool.submit(time.sleep, 0.0).result(timeout=60)      # the worker is up
        running = pool.submit(time.sleep, job_s)
        time.sleep(0.3)
        t0 = time.monotonic()
        await app._close_pool(pool)
        took = time.monotonic() - t0
        return took, running.done(), [p.is_alive() for p in (pool._processes or {}).values()]

    assert app.POOL_GRACE_S + app.POOL_CLOSE_S < 10.0          # within TimeoutStopSec
    took, done, alive = asyncio.run(close(120.0))
    assert done and not any(alive)                           # the worker is gone, its job cut short
    assert took < 60.0                                       # not waited for (120 s)


def _sleeper():  # pragma: no cover - child
    time.sleep(60)


def test_a_vehicle_that_wrote_its_summary_and_stays_is_ended(tmp_path, monkeypatch):
    monkeypatch.setattr(demo_fleet, "SUMMARY_EXIT_S", 0.2)
    ctx = mp.get_context("spawn")
    since = time.monotonic()
    old, new = ctx.Process(target=_sleeper), ctx.Process(target=_sleeper)
    old.start()
    new.start()
    try:
        for name in ("old", "new"):
            (tmp_path / name).mkdir()
            (tmp_path / name / "summary.json").write_text("{}")
        # a summary from before this run: not a sign that vehicle is done
        import os
        os.utime(tmp_path / "old" / "summary.json", (time.time() - 3600, time.time() - 3600))
        procs, written = {"old": old, "new": new}, {}
        demo_fleet._end_the_finished(procs, tmp_path, since, written)
        assert new.is_alive()                 # given SUMMARY_EXIT_S first
        time.sleep(0.3)
        demo_fleet._end_the_finished(procs, tmp_path, since, written)
        new.join(5)
        assert not new.is_alive() and old.is_alive() and set(written) == {"new"}
    finally:
        for p in (old, new):
            if p.is_alive():
                p.terminate()
            p.join(5)
