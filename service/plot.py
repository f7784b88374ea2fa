"""``splinegon plot``: draw a map.json as the paper's figures do (ENU metres).

Vertices are drawn as '*', junctions as 'o', the arcs as the densified
boundary; an optional trajectory CSV (``x``, ``y`` columns, ENU m) is drawn
as a line. matplotlib is imported only here, with the Agg backend.
"""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path

import numpy as np

from service.errors import CliError

__all__ = ["main", "plot_map", "read_trajectory_csv"]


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


def plot_map(doc: dict, ax=None, trajectory=None, truth=None):
    """Draw a map document on ``ax`` (a new figure if None); returns the axes.

    ``trajectory``: (M, 2) ENU m, drawn as a line; ``truth``: optional list of
    (K, 2) true boundaries (ENU m), drawn dashed for comparison.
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
        ax.annotate(f"#{ob['id']} ({state}, \u00b1{ob['bound_m']:.1f} m)", c, ha="center", fontsize=8)
    for tb in truth or []:
        tb = np.asarray(tb, float)
        tb = np.vstack([tb, tb[:1]])
        ax.plot(tb[:, 0], tb[:, 1], "--", color="0.5", lw=1)
    if trajectory is not None and len(trajectory):
        tr = np.asarray(trajectory, float)
        ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:green", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{doc['vehicle']}  t={doc['t']:.1f} s  obstacles={len(doc['obstacles'])}"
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
    """``splinegon plot MAP.json [-o FILE.png] [--trajectory CSV]``."""
    from mapping.mapio import read_map_json

    try:
        doc = read_map_json(args.map)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    traj = None
    if getattr(args, "trajectory", None):
        try:
            traj = read_trajectory_csv(args.trajectory)
        except ValueError as exc:
            raise CliError(str(exc)) from None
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
