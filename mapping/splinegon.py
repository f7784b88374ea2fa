"""The splinegon: a closed curve of circular arcs, one biarc per polygon edge.

Paper section IV-A: every polygon edge is replaced by two arcs that meet at a
junction ('o' in the paper's figures) with a common tangent, and each vertex
('*') keeps one tangent shared by the arcs on both sides. The construction is
in :mod:`mapping.biarc`; this module validates input, estimates tangents and
answers geometric queries exactly on the arcs (no polyline approximation).
Frame: ENU metres (any Cartesian frame in metres works).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mapping import biarc
from mapping.biarc import roll as _roll

__all__ = ["Splinegon", "Biarc"]

#: vertices closer than this fraction of the bounding-box diagonal are duplicates
DUPLICATE_REL = 1e-7
#: a polygon whose area is below this fraction of diag^2 is collinear (no interior)
COLLINEAR_REL = 1e-12


@dataclass(frozen=True)
class Biarc:
    """One edge of a splinegon: start vertex -> junction -> end vertex (ENU m).

    ``curvatures`` (k1, k2) are signed (1/m, positive turning left);
    ``junction_tangent`` the common tangent at the junction (rad, CCW from east).
    """

    start: tuple[float, float]
    junction: tuple[float, float]
    end: tuple[float, float]
    curvatures: tuple[float, float]
    junction_tangent: float


def as_points(name: str, a, min_rows: int = 0) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric (N, 2), got {type(a).__name__}") from exc
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)[:5].tolist()
        raise ValueError(f"{name} contain NaN or inf (rows {rows})")
    if len(arr) < min_rows:
        raise ValueError(f"{name}: need at least {min_rows} points, got {len(arr)}")
    return arr


class Splinegon:
    """A closed splinegon in ENU metres; build it with :meth:`from_vertices`.

    Attributes: ``vertices`` (N, 2) m, ``tangents`` (N,) rad CCW from east,
    ``segments`` (N biarcs, edge i from vertex i to i+1), ``length`` m,
    ``area`` m^2 (> 0). Orientation follows the vertices' order
    (``orientation`` is +1 counter-clockwise, -1 clockwise).
    """

    def __init__(self, vertices: np.ndarray, tangents: np.ndarray, edges: dict):
        self.vertices = vertices
        self.tangents = tangents
        self._e = edges
        n = len(vertices)
        vs, vf = vertices, _roll(vertices, -1)
        j = edges["junction"]
        # 2N arcs in boundary order: v_i -> J_i -> v_{i+1}
        self._p0 = np.empty((2 * n, 2))
        self._p0[0::2], self._p0[1::2] = vs, j
        self._p1 = np.empty((2 * n, 2))
        self._p1[0::2], self._p1[1::2] = j, vf
        self._a0 = np.empty(2 * n)
        self._a0[0::2], self._a0[1::2] = edges["a_start"], edges["psi"]
        self._k = edges["k"].reshape(-1)
        self._sweep = edges["sweep"].reshape(-1)
        self._s = edges["length"].reshape(-1)

    # -- construction ------------------------------------------------------
    @classmethod
    def from_vertices(cls, vertices, tangents=None) -> "Splinegon":
        """Splinegon through ``vertices`` (N, 2) ENU m, a closed polygon in
        either orientation, first point not repeated.

        ``tangents`` (N,) rad CCW from east, or None: then each is the tangent of
        the circle through the vertex and its two neighbours (points on one
        circle give back that circle to rounding error). Consecutive vertices
        closer than ``DUPLICATE_REL`` x the bounding-box diagonal are merged
        (the later one is dropped, with its tangent). Raises ValueError for
        NaN/inf, a wrong shape, fewer than 3 distinct vertices, or collinear
        vertices (no interior).
        """
        v = as_points("vertices", vertices)
        tg = None
        if tangents is not None:
            tg = np.asarray(tangents, dtype=float).reshape(-1)
            if tg.shape != (len(v),):
                raise ValueError(f"tangents must have shape ({len(v)},) to match the vertices, got {tg.shape}")
            if not np.all(np.isfinite(tg)):
                raise ValueError(f"tangents contain NaN or inf (rows {np.flatnonzero(~np.isfinite(tg))[:5].tolist()})")
        if len(v) >= 2 and np.allclose(v[0], v[-1], rtol=0, atol=0):
            v, tg = v[:-1], (None if tg is None else tg[:-1])
        if len(v) < 3:
            raise ValueError(f"vertices: need at least 3 distinct vertices, got {len(v)}")
        diag = float(np.hypot(*(v.max(0) - v.min(0))))
        if diag == 0.0:
            raise ValueError("vertices: need at least 3 distinct vertices, all coincide")
        keep = _dedupe(v, DUPLICATE_REL * diag)
        if keep.sum() < 3:
            raise ValueError(
                f"vertices: need at least 3 distinct vertices, got {int(keep.sum())} "
                f"after merging duplicates closer than {DUPLICATE_REL * diag:.3g} m")
        v = v[keep]
        tg = None if tg is None else tg[keep]
        x, y = v[:, 0], v[:, 1]
        area2 = float(np.dot(x, _roll(y, -1)) - np.dot(_roll(x, -1), y))
        if abs(area2) <= 2 * COLLINEAR_REL * diag * diag:
            raise ValueError("vertices are collinear: the polygon has no interior")
        if tg is None:
            tg = biarc.circle_tangents(v)
        else:
            tg = biarc.wrap(tg)
        edges = biarc.biarc_edges(v, _roll(v, -1), tg, _roll(tg, -1))
        return cls(v.copy(), tg, edges)

    # -- description -------------------------------------------------------
    @cached_property
    def segments(self) -> tuple[Biarc, ...]:
        """One :class:`Biarc` per edge (ENU m, 1/m, rad)."""
        e = self._e
        v = self.vertices
        vf = _roll(v, -1)
        return tuple(
            Biarc(tuple(v[i]), tuple(e["junction"][i]), tuple(vf[i]),
                  (float(e["k"][i, 0]), float(e["k"][i, 1])), float(e["psi"][i]))
            for i in range(len(v)))

    @property
    def junctions(self) -> np.ndarray:
        """(N, 2) junction points, ENU m ('o' in the paper's figures)."""
        return self._e["junction"]

    @property
    def curvatures(self) -> np.ndarray:
        """(N, 2) signed arc curvatures of each biarc, 1/m."""
        return self._e["k"]

    @property
    def tangent_fixed(self) -> np.ndarray:
        """(N,) bool: edge i's end tangents were inconsistent (eq. 8) and were pulled towards its chord."""
        return self._e["fixed"]

    @cached_property
    def signed_area(self) -> float:
        """Area (m^2), positive for counter-clockwise vertices."""
        # about the first point: the shoelace loses digits far from the origin
        x, y = self._p0[:, 0] - self._p0[0, 0], self._p0[:, 1] - self._p0[0, 1]
        chord = 0.5 * (np.dot(x, _roll(y, -1)) - np.dot(_roll(x, -1), y))
        return float(chord + biarc.arc_segment_area(self._s, self._sweep).sum())

    @property
    def area(self) -> float:
        """Enclosed area, m^2 (> 0)."""
        return abs(self.signed_area)

    @property
    def orientation(self) -> int:
        """+1 if the vertices run counter-clockwise, else -1."""
        return 1 if self.signed_area > 0 else -1

    @cached_property
    def length(self) -> float:
        """Boundary length, m (sum of the arc lengths)."""
        return float(self._s.sum())

    def __len__(self) -> int:
        return len(self.vertices)

    def __repr__(self) -> str:
        return f"Splinegon(n={len(self)}, length={self.length:.3f} m, area={self.area:.3f} m^2)"

    # -- queries -----------------------------------------------------------
    def polyline(self, max_spacing: float = 0.5) -> np.ndarray:
        """(M, 2) points on the boundary, ENU m, spaced at most ``max_spacing`` m
        along the arcs; every vertex and junction is included, first point not repeated."""
        if not (np.isfinite(max_spacing) and max_spacing > 0):
            raise ValueError(f"max_spacing must be a positive number of metres, got {max_spacing!r}")
        n = np.maximum(1, np.ceil(self._s / max_spacing - 1e-12)).astype(int)
        idx = np.repeat(np.arange(len(n)), n)
        start = np.cumsum(n) - n
        j = np.arange(n.sum()) - np.repeat(start, n)
        sigma = self._s[idx] * j / n[idx]
        return biarc.arc_points(self._p0[idx], self._a0[idx], self._k[idx], self._s[idx], sigma)

    def distance(self, points) -> np.ndarray:
        """(K,) unsigned distance (m) from ENU points (K, 2) to the boundary, exact on the arcs."""
        p = _points_arg(points)
        return biarc.arc_distance(p, self._p0, self._p1, self._a0, self._k, self._sweep)

    def contains(self, points) -> np.ndarray:
        """(K,) bool: ENU points (K, 2) inside the splinegon (winding number over the arcs)."""
        p = _points_arg(points)
        return biarc.arc_winding(p, self._p0, self._p1, self._a0, self._k, self._sweep) != 0

    def arcs(self) -> dict:
        """The 2N arcs in boundary order: p0, p1 (2N, 2), heading a0, curvature k, sweep, length s."""
        return {"p0": self._p0, "p1": self._p1, "a0": self._a0, "k": self._k,
                "sweep": self._sweep, "s": self._s}


def _points_arg(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.shape == (2,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (K, 2), got {p.shape}")
    return p


def _dedupe(v: np.ndarray, tol: float) -> np.ndarray:
    """Mask keeping a vertex unless it is within ``tol`` of the last kept one (cyclically)."""
    keep = np.ones(len(v), bool)
    last = v[0]
    for i in range(1, len(v)):
        if np.hypot(*(v[i] - last)) <= tol:
            keep[i] = False
        else:
            last = v[i]
    # the closing edge: last kept vertex vs the first
    kept = np.flatnonzero(keep)
    while len(kept) > 1 and np.hypot(*(v[kept[-1]] - v[0])) <= tol:
        keep[kept[-1]] = False
        kept = kept[:-1]
    return keep
