"""Other vehicles' obstacles beside this vehicle's own: the fleet's not-again rule (pure).

The shell (service.peers) turns the maps other vehicles publish into
:class:`~service.guidance.types.MapObstacle` objects in this vehicle's ENU
frame, with ids of their own (``FOREIGN_ID_BASE`` and up, never negative:
negative ids are glimpses). :func:`resolve_peers` then decides what guidance
sees, in ENU metres about this vehicle's map origin:

- every foreign obstacle is avoided with its own vehicle's bound (closed) or
  as an open boundary (its unseen side guessed as for one of ours);
- an obstacle another vehicle has *closed* is not circumnavigated again: an
  own open track that overlaps it is handed to guidance as closed, with the
  foreign ring and bound, under its own id (an orbit already flown round it
  ends as if it had closed), unless the foreign bound exceeds
  ``accept_bound_m`` (worse than this vehicle's mapping would give): then
  this vehicle maps it itself;
- an own closed obstacle wins over a foreign one it overlaps (this vehicle's
  own honest bound), and a foreign open one that overlaps an own obstacle or
  a foreign closed one is left out (the fresher or the complete view stands).

Guidance is told never to orbit a foreign obstacle, nor an own track a
foreign closed one covers (``PeerView.no_orbit``).

Another vehicle circling an obstacle says so (its map's ``orbiting`` ids:
``MapObstacle.claimed_by``). An own open track on an obstacle claimed that
way is not orbited while the claim stands (``PeerView.held``): it is avoided
as open, and covered when the other closes it; a claim that goes (the other
gave up, or stopped) frees it. Two vehicles that started the same lap within
a map's latency of each other: the one with the smaller name keeps it, the
other yields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely

__all__ = ["FOREIGN_ID_BASE", "FOREIGN_ID_STRIDE", "OVERLAP_TOL_M", "OVERLAP_FRACTION", "PeerView",
           "resolve_peers", "overlaps", "is_foreign"]

#: the first id of a foreign obstacle; own map ids stay far below
FOREIGN_ID_BASE = 1_000_000
#: ids per peer vehicle (slot k holds BASE + k * STRIDE + its own id)
FOREIGN_ID_STRIDE = 100_000
#: a ring point within this (plus the other's bound) of another obstacle counts as on it, m
OVERLAP_TOL_M = 10.0
#: two obstacles are one when at least this fraction of one's ring is on the other
OVERLAP_FRACTION = 0.5


def is_foreign(oid: int) -> bool:
    """True for an id :func:`resolve_peers` gives another vehicle's obstacle."""
    return int(oid) >= FOREIGN_ID_BASE


@dataclass(frozen=True)
class PeerView:
    """What :func:`resolve_peers` hands guidance.

    ``obstacles``: own ones (some marked closed with a foreign ring) then the
    foreign ones kept; ``covered``: own id -> the foreign id whose closed ring
    stands in for it; ``no_orbit``: ids guidance must not circumnavigate;
    ``dropped``: foreign ids left out as duplicates; ``held``: own open ids
    not to be circumnavigated while another vehicle is (own id -> that
    vehicle's name).
    """

    obstacles: list
    covered: dict = field(default_factory=dict)
    no_orbit: frozenset = frozenset()
    dropped: frozenset = frozenset()
    held: dict = field(default_factory=dict)


def _bbox(ring: np.ndarray, pad: float) -> tuple:
    lo, hi = ring.min(axis=0), ring.max(axis=0)
    return (lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)


class _Shape:
    """An obstacle's ring (M, 2), its box and (built when first asked) its polygon:
    one per obstacle per :func:`resolve_peers` call, not one per pair tested."""

    __slots__ = ("ring", "box", "bound", "_poly")

    def __init__(self, o):
        self.ring = np.asarray(o.ring, float).reshape(-1, 2)
        self.box = _bbox(self.ring, 0.0) if len(self.ring) else None
        self.bound = float(o.bound_m) if math.isfinite(float(o.bound_m)) else 0.0
        self._poly = None

    def poly(self):
        if self._poly is None:
            self._poly = shapely.Polygon(self.ring).buffer(0)
        return self._poly


def _on(a: _Shape, b: _Shape, tol_m: float, fraction: float) -> bool:
    if a.box is None or len(b.ring) < 3:
        return False
    tol = float(tol_m) + b.bound
    ax0, ay0, ax1, ay1 = a.box
    bx0, by0, bx1, by1 = b.box
    if ax1 < bx0 - tol or bx1 + tol < ax0 or ay1 < by0 - tol or by1 + tol < ay0:
        return False
    d = shapely.distance(shapely.points(a.ring), b.poly())
    return bool(np.mean(d <= tol) >= fraction)


def overlaps(a, b, tol_m: float = OVERLAP_TOL_M, fraction: float = OVERLAP_FRACTION) -> bool:
    """True when obstacle ``a`` lies on obstacle ``b``: at least ``fraction`` of
    ``a.ring`` within ``tol_m`` + ``b``'s finite bound (m) of ``b``'s polygon
    (inside counts as 0). Both rings ENU m in one frame."""
    return _on(_Shape(a), _Shape(b), tol_m, fraction)


def resolve_peers(own, foreign, accept_bound_m: float, tol_m: float = OVERLAP_TOL_M, vehicle: str = "",
                  orbiting=frozenset()) -> PeerView:
    """Own and foreign :class:`MapObstacle` lists (ENU m, this vehicle's frame)
    -> the :class:`PeerView` guidance plans against (the rules in the module
    docstring). ``accept_bound_m``: the largest foreign closed bound (m) taken
    instead of mapping the obstacle again; ``vehicle``: this vehicle's name
    and ``orbiting`` the own ids it circles now (for the claims). Glimpses
    (negative ids) pass through untouched and never cover or get covered."""
    own = list(own)
    foreign = list(foreign)
    shapes: dict = {}

    def over(a, b) -> bool:
        # every foreign obstacle is tested against every closed one: the boxes
        # and polygons are made once (34 ms a refresh at 19 peers when per pair)
        for o in (a, b):
            if id(o) not in shapes:
                shapes[id(o)] = _Shape(o)
        return _on(shapes[id(a)], shapes[id(b)], tol_m, OVERLAP_FRACTION)

    accept = float(accept_bound_m)
    trusted = [f for f in foreign if f.closed and math.isfinite(float(f.bound_m)) and float(f.bound_m) <= accept]
    out = []
    covered: dict = {}
    used: set = set()        # foreign ids standing in for an own track
    for o in own:
        if o.id < 0 or o.closed:
            out.append(o)
            continue
        f = next((f for f in trusted if over(o, f)), None)
        if f is None:
            out.append(o)
            continue
        covered[o.id] = f.id
        used.add(f.id)
        out.append(replace(o, ring=np.asarray(f.ring, float), closed=True, bound_m=float(f.bound_m),
                           coverage=1.0, fitted=True))
    dropped = set(used)
    mine = [o for o in own if o.id >= 0]
    closed_foreign = [f for f in foreign if f.closed]
    for f in foreign:
        if f.id in used:
            continue
        if any(o.closed and over(f, o) for o in mine):
            dropped.add(f.id)          # ours is closed: our own bound stands
            continue
        if not f.closed and (any(over(f, o) for o in mine)
                             or any(over(f, g) for g in closed_foreign)):
            dropped.add(f.id)          # an open duplicate of what is mapped here or closed elsewhere
            continue
        out.append(f)
    no_orbit = frozenset(covered) | frozenset(f.id for f in foreign)
    held: dict = {}
    claims = [f for f in foreign if f.claimed_by and not f.closed]
    if claims:
        mine_ids = frozenset(int(i) for i in orbiting)
        for o in own:
            if o.id < 0 or o.closed or o.id in covered:
                continue
            for f in claims:
                if o.id in mine_ids and str(vehicle) < f.claimed_by:
                    continue       # both started it: the smaller name keeps the lap
                if over(o, f) or over(f, o):
                    held[o.id] = f.claimed_by
                    break
    return PeerView(out, covered, no_orbit, frozenset(dropped), held)
