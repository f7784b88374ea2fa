"""The seeded world suite (issue 10): ``splinegon demo`` on generated worlds, scored against their truth.

    python bench/bench_worlds.py                 # seeds 0..39
    python bench/bench_worlds.py --n 12          # seeds 0..11
    python bench/bench_worlds.py --seeds 3 7 21  # those seeds
    python bench/run.py worlds [--quick]         # as one area of bench/run.py (quick: 3 worlds)

Worlds come from tests/worldgen.py, figures from tests/world_score.py. The
flights run one at a time (the machine has two cores) at the demo's default
speedup, each capped in sim time (twice the time goal, 900-2400 s) and in wall
time, so a stuck flight cannot hang the suite. Prints one row per world and
the totals against the issue's goals; writes bench/worlds_result.json (every
figure of every world) and bench/worlds_result.md (the table).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import world_score  # noqa: E402  (tests/ on the path above)
import worldgen  # noqa: E402

RESULT_JSON = ROOT / "bench" / "worlds_result.json"
RESULT_MD = ROOT / "bench" / "worlds_result.md"
COLUMNS = ("seed", "shapes", "clear m", "mapped", "closed", "err<=1", "cover", "spur/dup", "wp", "flight/budget s",
           "exc/err", "sim s", "wall s", "fails")


def code_version() -> str:
    """The commit the flights ran on, with ``+dirty`` if service/, mapping/ or sitl_stub/ had changes."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "service", "mapping", "sitl_stub"],
                               cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def fly(seed: int, work: Path, speedup=None) -> dict:
    """Generate world ``seed``, fly it, score it."""
    wpath = worldgen.write(seed, work / f"gen{seed:03d}.toml")
    out = work / f"out{seed:03d}"
    version = code_version()
    run = world_score.run_demo(wpath, out, speedup=speedup)
    run["code"] = version
    (out / "run.json").write_text(json.dumps(run) + "\n")
    return _scored(seed, wpath, out, run)


def _scored(seed: int, wpath: Path, out: Path, run: dict) -> dict:
    r = world_score.score_world(wpath, out)
    r["seed"] = seed
    r["run"] = run
    if run["timed_out"]:
        cap = run.get("max_sim_s")
        r["failures"].append(f"killed after {run['wall_s']:.0f} s wall"
                             + (f" (sim cap {cap:.0f} s not honoured)" if cap else ""))
    elif run["returncode"] != 0:
        r["failures"].append(f"demo exit status {run['returncode']}")
    return r


def row(r: dict) -> list[str]:
    obs = [o for o in r["obstacles"] if o["in_range"]]
    reach = [w for w in r["waypoints"] if w["reachable"]]
    ft = r["flight_time_s"]
    kinds = ",".join(o["kind"][:6] for o in r["obstacles"])
    return [str(r["seed"]), kinds, f"{r['min_clearance_m']:.1f}",
            f"{sum(o['mapped'] for o in obs)}/{len(obs)}", f"{sum(o['closed'] for o in obs)}/{len(obs)}",
            f"{sum(bool(o['mapped'] and o['mean_error_m'] <= 1.0) for o in obs)}/{len(obs)}",
            f"{sum(bool(o['mapped'] and o['coverage'] >= 0.99) for o in obs)}/{len(obs)}",
            f"{len(r['spurious'])}/{r['duplicates']}",
            f"{sum(w['reached'] for w in reach)}/{len(reach)}"
            + (f" (+{len(r['waypoints']) - len(reach)} unreachable)" if len(reach) < len(r["waypoints"]) else ""),
            f"{'-' if ft is None else f'{ft:.0f}'}/{r['time_budget_s']:.0f}",
            f"{len(r['exceptions'])}/{len(r.get('service_errors', []))}", f"{r['sim_time_s']:.0f}", f"{r['run']['wall_s']:.0f}",
            str(len(r["failures"]))]


def totals_lines(t: dict) -> list[tuple[str, str, str, bool]]:
    """(figure, measured, goal, met) in the issue's order."""
    n, no, nw = t["worlds"], t["obstacles_in_range"], t["reachable_waypoints"]
    g = t["goals_met"]
    return [
        ("worlds keeping the margin (never under half)",
         f"{t['keeps_margin']}/{n} ({t['above_half_margin']}/{n} above half; {t['within_10m']} within 10 m)",
         "100 %", g["keeps_margin"]),
        ("obstacles in laser range: mapped", f"{t['mapped']}/{no}", "100 %", g["mapped"]),
        ("the same: closed", f"{t['closed']}/{no}", ">= 95 %", g["closed"]),
        ("the same: mean boundary error <= 1.0 m", f"{t['mean_error_ok']}/{no}", "100 %", g["mean_error"]),
        ("the same: bound_m covers >= 99 %", f"{t['coverage_ok']}/{no}", "100 %", g["coverage"]),
        ("spurious / duplicate obstacles", f"{t['spurious']} / {t['duplicates']}", "0", g["spurious"]),
        ("reachable waypoints reached", f"{t['reached']}/{nw}", "100 %", g["waypoints"]),
        ("flights ending within 3x the route's Dubins time", f"{t['ends_in_time']}/{n}", "100 %", g["ends_in_time"]),
        ("exceptions in any log", f"{t['exceptions']} (in {t['worlds_with_exceptions']} worlds)", "0",
         g["exceptions"]),
        ("other entries in the service's error list (e.g. upload timeouts)",
         f"{t['service_errors']} (in {t['worlds_with_service_errors']} worlds)", "", True),
        ("worlds passing every check", f"{t['worlds_all_pass']}/{n}", "", t["worlds_all_pass"] == n),
    ]


def _print(rows, t) -> None:
    try:
        from rich.console import Console
        from rich.table import Table

        con = Console(width=200)
        tb = Table(title="splinegon world suite (issue 10)")
        for c in COLUMNS:
            tb.add_column(c)
        for r in rows:
            tb.add_row(*r)
        con.print(tb)
        tt = Table(title="totals")
        for c in ("figure", "measured", "goal", "met"):
            tt.add_column(c)
        for f, m, g, ok in totals_lines(t):
            tt.add_row(f, m, g, "yes" if ok else "NO")
        con.print(tt)
    except ImportError:
        for r in [list(COLUMNS)] + rows:
            print(" | ".join(r))
        for f, m, g, ok in totals_lines(t):
            print(f"{f}: {m} (goal {g}) {'met' if ok else 'NOT MET'}")


def markdown(results, t, note: str) -> str:
    lines = ["# World suite (issue 10)", "", note, "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row(r)) + " |" for r in results]
    lines += ["", "| figure | measured | goal | met |", "|---|---|---|---|"]
    lines += [f"| {f} | {m} | {g} | {'yes' if ok else 'no'} |" for f, m, g, ok in totals_lines(t)]
    lines += ["", "## Failures per world", ""]
    for r in results:
        if r["failures"]:
            lines.append(f"- seed {r['seed']}: " + "; ".join(r["failures"]))
    return "\n".join(lines) + "\n"


def _atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def rescore(work: Path, seeds=None) -> list[dict]:
    """Score again the flights kept in ``work`` (``--keep``), without flying them."""
    out = []
    for wpath in sorted(Path(work).glob("gen*.toml")):
        seed = int(wpath.stem[3:])
        o = Path(work) / f"out{seed:03d}"
        if (seeds and seed not in seeds) or not o.is_dir():
            continue
        if not (o / "summary.json").exists() and not (o / "run.json").exists():
            continue   # still flying
        run = {"returncode": 0, "wall_s": float("nan"), "timed_out": False, "max_sim_s": None, "code": "unknown"}
        if (o / "run.json").exists():
            run.update(json.loads((o / "run.json").read_text()))
        elif (o / "summary.json").exists():
            run["wall_s"] = json.loads((o / "summary.json").read_text()).get("wall_time_s", float("nan"))
        out.append(_scored(seed, wpath, o, run))
    return out


def _write_results(results, t, note: str) -> None:
    slim = [{k: v for k, v in r.items() if k != "service_waypoint_events"} for r in results]
    _atomic(RESULT_JSON, json.dumps(world_score.jsonable({"totals": t, "worlds": slim}), indent=1) + "\n")
    _atomic(RESULT_MD, markdown(results, t, note))


def suite(seeds, speedup=None, keep: Path | None = None, write: bool = True, verbose: bool = True) -> tuple:
    """Fly every seed; returns (results, totals). ``keep``: leave worlds and outputs there."""
    tmp = None
    if keep is None:
        tmp = tempfile.TemporaryDirectory(prefix="splinegon-worlds-")
        work = Path(tmp.name)
    else:
        work = Path(keep)
        work.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.monotonic()
    try:
        for s in seeds:
            r = fly(int(s), work, speedup)
            results.append(r)
            if verbose:
                print(" | ".join(row(r)), flush=True)
                for f in r["failures"]:
                    print(f"    {f}", flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    t = world_score.totals(results)
    if write:
        note = (f"`python bench/bench_worlds.py --seeds {' '.join(map(str, seeds))}` "
                f"(speedup {speedup or 'default'}), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
                f"{time.monotonic() - t0:.0f} s wall. Columns in laser range only; spur/dup = spurious/duplicate "
                f"map obstacles; wp = reachable waypoints reached; flight/budget = time from mission start to "
                f"the end of the flight / 3x the route's Dubins time at airspeed; exc/err = exception lines in the "
                f"logs / entries in the service's error list (e.g. upload timeouts).")
        codes = sorted({r["run"].get("code", "unknown") for r in results})
        _write_results(results, t, note + f" Code: {', '.join(codes)}.")
    return results, t


def run(quick: bool = False) -> list[dict]:
    """bench/run.py's rows: the suite's totals (quick: 3 worlds, else 40)."""
    seeds = list(range(3 if quick else 40))
    _results, t = suite(seeds, verbose=False, write=not quick)
    rows = []
    for f, m, g, ok in totals_lines(t):
        rows.append({"area": "worlds", "what": f, "value": m, "unit": "", "goal": g,
                     "note": f"{len(seeds)} generated worlds, default speedup" + ("" if ok else "; goal not met")})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="seeds 0..N-1 (default 40)")
    ap.add_argument("--seeds", type=int, nargs="+", help="these seeds instead")
    ap.add_argument("--speedup", type=float, default=None, help="demo speedup (default: the demo's)")
    ap.add_argument("--keep", metavar="DIR", help="keep worlds and demo outputs in DIR")
    ap.add_argument("--no-write", action="store_true", help="do not write bench/worlds_result.*")
    ap.add_argument("--rescore", metavar="DIR", help="score the flights kept in DIR again (no flying)")
    a = ap.parse_args(argv)
    seeds = a.seeds if a.seeds else list(range(a.n))
    if a.rescore:
        results = rescore(Path(a.rescore), set(a.seeds) if a.seeds else None)
        t = world_score.totals(results)
        if not a.no_write:
            codes = sorted({r["run"].get("code", "unknown") for r in results})
            _write_results(results, t, f"`python bench/bench_worlds.py --rescore {a.rescore}` (flights kept from "
                           f"an earlier run), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. "
                           f"Code: {', '.join(codes)}.")
        _print([row(r) for r in results], t)
        for r in results:
            for f in r["failures"]:
                print(f"seed {r['seed']}: {f}")
        return 0
    print(" | ".join(COLUMNS), flush=True)
    results, t = suite(seeds, a.speedup, Path(a.keep) if a.keep else None, write=not a.no_write)
    _print([row(r) for r in results], t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
