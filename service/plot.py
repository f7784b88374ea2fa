"""``splinegon plot``: draw a map.json as the paper's figures do (ENU metres).

Vertices are drawn as '*', junctions as 'o', the arcs as the densified
boundary; optional trajectory CSVs (``x``, ``y`` columns, ENU m) are drawn
as lines, one colour and legend entry per track. A fleet map
(``splinegon/fleet/map``, docs/architecture.md) names the vehicles that saw
each obstacle beside it; its tracks come from several ``--trajectory`` files
or from a directory holding ``<name>/trajectory.csv`` per vehicle, each
labelled by ``<name>`` (a file's parent directory when the file is called
``trajectory.csv``, else its stem). matplotlib is imported only here, with
the Agg backend.
"""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path

import numpy as np

from service.errors import CliError

__all__ = ["main", "plot_map", "read_trajectory_csv", "trajectory_files"]


def read_trajectory_csv(path) -> np.ndarray:
    """(M, 2) ENU x, y (m) from a CSV with a header naming ``x`` and ``y``
    (trajectory.csv and truth.csv both do). ValueError naming the problem."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not rows:
        raise ValueError(f"{path}: empty CSV")
    head = [h.strip() for h in rows[0]]
    if "x" not in head or "y" not in head:
        raise ValueError(f"{path}: header must name columns 'x' and 'y', got {','.join(head)}")
    ix, iy = head.index("x"), head.index("y")
    out = []
    for n, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        try:
            out.append((float(r[ix]), float(r[iy])))
        except (IndexError, ValueError):
            raise ValueError(f"{path}: line {n}: x, y are not numbers") from None
    return np.asarray(out, float).reshape(-1, 2)


def trajectory_files(paths) -> list[tuple[str, Path]]:
    """(label, CSV path) for each ``--trajectory`` argument: a file, or a
    directory holding ``trajectory.csv`` and/or ``<name>/trajectory.csv``
    (a fleet demo's outputs). ValueError naming a path that has none."""
    out = []
    for p in paths or []:
        p = Path(p)
        if p.is_dir():
            found = ([p / "trajectory.csv"] if (p / "trajectory.csv").is_file() else []) + \
                sorted(q for q in p.glob("*/trajectory.csv") if q.is_file())
            if not found:
                raise ValueError(f"{p}: no trajectory.csv in it or in its subdirectories")
            out += [(_label(q), q) for q in found]
        else:
            out.append((_label(p), p))
    return out


def _label(path: Path) -> str:
    path = Path(path)
    if path.name in ("trajectory.csv", "truth.csv") and path.resolve().parent.name:
        return path.resolve().parent.name
    return path.stem


def plot_map(doc: dict, ax=None, trajectory=None, truth=None):
    """Draw a map document on ``ax`` (a new figure if None); returns the axes.

    ``trajectory``: (M, 2) ENU m, drawn as a line, or a list of (label,
    (M, 2)) tracks, one colour and legend entry each; ``truth``: optional
    list of (K, 2) true boundaries (ENU m), drawn dashed for comparison. A
    fleet map's obstacles are labelled with the vehicles that saw them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mapping.mapio import splinegons_from_document

    if ax is None:
        _, ax = plt.subplots(figsize=(8, 8))
    sgs = splinegons_from_document(doc)
    for ob in doc["obstacles"]:
        sg = sgs[ob["id"]]
        ring = sg.polyline(0.25)
        ring = np.vstack([ring, ring[:1]])
        ax.plot(ring[:, 0], ring[:, 1], "-", color="tab:blue", lw=1.5)
        ax.plot(sg.vertices[:, 0], sg.vertices[:, 1], "*", color="tab:red", ms=9, ls="none")
        ax.plot(sg.junctions[:, 0], sg.junctions[:, 1], "o", mfc="none", color="k", ms=5, ls="none")
        c = sg.vertices.mean(axis=0)
        state = "closed" if ob["closed"] else "open"
        who = ob.get("vehicles")
        who = ("\n" + "+".join(map(str, who))) if isinstance(who, list) and who else ""
        ax.annotate(f"#{ob['id']} ({state}, \u00b1{ob['bound_m']:.1f} m){who}", c, ha="center", fontsize=8)
    for tb in truth or []:
        tb = np.asarray(tb, float)
        tb = np.vstack([tb, tb[:1]])
        ax.plot(tb[:, 0], tb[:, 1], "--", color="0.5", lw=1)
    if trajectory is not None and len(trajectory) and not isinstance(trajectory[0], tuple):
        tr = np.asarray(trajectory, float)
        ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:green", lw=0.8)
    elif trajectory is not None:
        colours = plt.get_cmap("tab10")
        for i, (label, tr) in enumerate(trajectory):
            tr = np.asarray(tr, float).reshape(-1, 2)
            if len(tr):
                ax.plot(tr[:, 0], tr[:, 1], "-", color=colours(i % 10), lw=0.8, label=str(label))
        if len(trajectory):
            ax.legend(loc="best", fontsize=8, title="tracks")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    fleet = doc.get("vehicles")
    fleet = f" ({', '.join(map(str, fleet))})" if isinstance(fleet, list) and fleet else ""
    ax.set_title(f"{doc['vehicle']}{fleet}  t={doc['t']:.1f} s  obstacles={len(doc['obstacles'])}"
                 "   * vertex   o junction")
    ax.grid(True, lw=0.3)
    return ax


def save_png(fig, path) -> None:
    """Save a figure atomically (temp file + rename): nothing half-written."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent or ".")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def main(args) -> int:
    """``splinegon plot MAP.json [-o FILE.png] [--trajectory CSV|DIR ...]``."""
    from mapping.mapio import read_map_json

    try:
        doc = read_map_json(args.map)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    traj = None
    paths = getattr(args, "trajectory", None) or []
    if isinstance(paths, (str, Path)):
        paths = [paths]
    if paths:
        try:
            tracks = [(label, read_trajectory_csv(p)) for label, p in trajectory_files(paths)]
        except ValueError as exc:
            raise CliError(str(exc)) from None
        # one file keeps the single-track drawing; several get a colour and a legend each
        traj = tracks[0][1] if len(tracks) == 1 and not Path(paths[0]).is_dir() else tracks
    out = Path(args.output) if args.output else Path(args.map).with_suffix(".png")
    if not out.parent.exists():
        raise CliError(f"{out}: directory {out.parent} does not exist")
    try:
        ax = plot_map(doc, trajectory=traj)
    except ValueError as exc:
        raise CliError(f"{args.map}: {exc}") from None
    import matplotlib.pyplot as plt

    try:
        save_png(ax.figure, out)
    except OSError as exc:
        raise CliError(f"{out}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(ax.figure)
    print(out)
    return 0
