"""Glimpses: a ray or two on something far from every obstacle in the map.

A narrow end seen head-on at long range is one or two 5 deg rays wide for
seconds: world suite seed 31, a peanut's tip was one ray from 118 m and three
only from 56 m. The map starts an obstacle from three returns, so it was found
at 43 m and flown to 1.7 m. Returns that few do not go into the map (beside a
known obstacle they are mostly its leading edge at grazing incidence, or the
far side of its hollow, and would make a second obstacle of it); they are kept
here instead, apart, for guidance to keep clear of until the map has the
obstacle itself. ENU metres. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Glimpse", "Glimpses"]


@dataclass
class Glimpse:
    """One glimpse: ``points`` (K, 2) ENU m, the returns of the last scan that
    saw it; seen in ``n_seen`` scans, the last of them scan ``last_scan``."""

    points: np.ndarray
    n_seen: int
    last_scan: int


class Glimpses:
    """Glimpses seen by ``confirm_scans`` scans, each more than ``isolation_m``
    m from every map track; a glimpse is the same one again within ``gate_m``
    m of its last returns, and is forgotten after ``forget_scans`` scans unseen
    or once a track comes within ``isolation_m`` of it (the map has it)."""

    def __init__(self, gate_m: float, isolation_m: float, confirm_scans: int, forget_scans: int):
        self.gate_m = float(gate_m)
        self.isolation_m = float(isolation_m)
        self.confirm_scans = int(confirm_scans)
        self.forget_scans = int(forget_scans)
        self._items: list[Glimpse] = []

    def add(self, n_scan: int, points, extents) -> None:
        """Returns ``points`` (K, 2) ENU m of one cluster of scan ``n_scan``, too
        few for the map; ``extents`` the map tracks' points (each (M, 2))."""
        cp = np.asarray(points, float).reshape(-1, 2)
        if len(cp) == 0 or _near(cp, extents, self.isolation_m):
            return
        for g in self._items:
            if _near(cp, (g.points,), self.gate_m):
                if g.last_scan != n_scan:
                    g.n_seen += 1
                g.points, g.last_scan = cp, n_scan
                return
        self._items.append(Glimpse(cp, 1, n_scan))

    def prune(self, n_scan: int, extents) -> None:
        """After scan ``n_scan``: forget the stale and those the map now holds."""
        self._items = [g for g in self._items
                       if n_scan - g.last_scan <= self.forget_scans and not _near(g.points, extents, self.isolation_m)]

    def confirmed(self) -> list[np.ndarray]:
        """The last returns (K, 2) ENU m of each glimpse seen often enough."""
        return [g.points for g in self._items if g.n_seen >= self.confirm_scans]

    def __len__(self) -> int:
        return len(self._items)


def _near(cp: np.ndarray, extents, dist: float) -> bool:
    """Whether any point of ``extents`` lies within ``dist`` m of ``cp``."""
    lo, hi = cp.min(axis=0) - dist, cp.max(axis=0) + dist
    for a in extents:
        a = np.asarray(a, float).reshape(-1, 2)
        if len(a) == 0:
            continue
        a = a[np.all((a >= lo) & (a <= hi), axis=1)]
        if len(a) and float((((a[:, None, :] - cp[None, :, :]) ** 2).sum(axis=2)).min()) <= dist * dist:
            return True
    return False
