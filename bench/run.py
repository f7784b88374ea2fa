"""Run every benchmark in bench/ and print one table.

    python bench/run.py            # all areas
    python bench/run.py --quick    # smaller sizes, for a smoke run
    python bench/run.py mapping    # only bench_mapping.py

Each bench/bench_<area>.py exposes ``run(quick=False) -> list[dict]`` with keys
area, what, value, unit, goal, note. Timings are wall-clock on a shared
machine: compare the ratios measured in one run, not absolute numbers across
runs. ``--markdown FILE`` also writes the table as Markdown (the README quotes it).
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import platform
import sys
import time
import traceback

HERE = pathlib.Path(__file__).resolve().parent


#: areas that run only when named: a fleet of 1-20 vehicles at 1x, a fleet
#: demo, the live map page in Chromium (their own commands print their tables)
ALONE = frozenset({"fleet", "fleet_demo", "watch_http"})


def _load(path: pathlib.Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e6:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("areas", nargs="*", help="areas to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    ap.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(HERE.parent))
    files = sorted(HERE.glob("bench_*.py"))
    if a.areas:
        files = [f for f in files if f.stem.removeprefix("bench_") in a.areas]
    else:
        # minutes of both cores each, or a browser: run them by name
        files = [f for f in files if f.stem.removeprefix("bench_") not in ALONE]
    rows, failed = [], []
    for f in files:
        t0 = time.perf_counter()
        try:
            mod = _load(f)
            if not hasattr(mod, "run"):
                print(f"# {f.name}: a command of its own (python bench/{f.name}), no rows here", file=sys.stderr)
                continue
            rows += mod.run(quick=a.quick)
        except Exception:  # one broken area must not hide the others
            failed.append(f.name)
            traceback.print_exc()
        print(f"# {f.name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    header = ["area", "what", "value", "unit", "goal", "note"]
    table = [[_fmt(r.get(k, "")) for k in header] for r in rows]
    try:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"splinegon benchmarks ({platform.machine()}, {platform.python_version()})")
        for h in header:
            t.add_column(h)
        for r in table:
            t.add_row(*r)
        Console().print(t)
    except ImportError:
        for r in [header] + table:
            print(" | ".join(r))
    if a.markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in table]
        pathlib.Path(a.markdown).write_text("\n".join(lines) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
