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


def _ignore_sigint():  # pragma: no cover - child, before exec
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_serve_stops_cleanly_on_sigint_or_sigterm_even_when_started_with_sigint_ignored(tmp_path):
    """The unit stops the service with SIGINT. Started as a shell's background
    job, a process inherits SIGINT ignored, and the service then ran on until
    killed (test_deploy, run so, timed out): now SIGINT and SIGTERM both end
    its loop, it saves its state and exits 0."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from conftest import free_port, wait_listening

    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo))
    world = repo / "tests" / "e2e_worlds" / "small_circle_bean.toml"
    port = free_port()
    sitl = subprocess.Popen([sys.executable, "-m", "service", "sitl", "--world", str(world),
                             "--mavlink", f"tcpin:127.0.0.1:{port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        wait_listening(port, proc=sitl)
        for sig in (signal.SIGINT, signal.SIGTERM):
            state = tmp_path / sig.name
            with open(tmp_path / f"{sig.name}.err", "w") as err:
                serve = subprocess.Popen(
                    [sys.executable, "-m", "service", "-v", "serve", "--mavlink", f"tcp:127.0.0.1:{port}",
                     "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--state-dir", str(state)],
                    stdout=subprocess.DEVNULL, stderr=err, env=env, preexec_fn=_ignore_sigint)
            try:
                deadline = time.monotonic() + 60.0
                while not (state / "state.json").is_file() and time.monotonic() < deadline:
                    assert serve.poll() is None, (tmp_path / f"{sig.name}.err").read_text()[-2000:]
                    time.sleep(0.1)
                assert (state / "state.json").is_file()
                saved = (state / "state.json").stat().st_mtime_ns
                time.sleep(0.3)
                serve.send_signal(sig)
                assert serve.wait(timeout=30) == 0
                log = (tmp_path / f"{sig.name}.err").read_text()
                assert f"{sig.name}: stopping" in log and "Traceback" not in log
                assert (state / "state.json").stat().st_mtime_ns > saved     # saved again at the stop
            finally:
                if serve.poll() is None:
                    serve.kill()
                    serve.wait(5)
    finally:
        sitl.kill()
        sitl.wait(5)
