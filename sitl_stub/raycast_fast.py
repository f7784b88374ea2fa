"""Fast exact ray casting against the world's shapes, for the laser at high speedup.

``shapes.raycast`` tests every ray against every edge of a dense ring
(72 rays x 4096 edges per shape, ~3 ms). Here each edge is first mapped to
the rays whose angle falls inside the edge's angular span as seen from the
sensor, so only the few (edge, ray) pairs that can meet are intersected;
shapes whose bounding circle lies beyond ``max_range`` are skipped. The
intersection itself is the same exact segment/ray solve, so the result
equals ``shapes.raycast`` to rounding (tests check it).
"""

from __future__ import annotations

import math

import numpy as np

from sitl_stub.shapes import MIN_HIT, Shape

__all__ = ["FastCaster"]

TWO_PI = 2.0 * math.pi
#: |cross(d, e)| below this: the ray runs along the edge, no single hit
PARALLEL_EPS = 1e-15


class FastCaster:
    """Nearest-hit ray caster over a fixed list of shapes (ENU metres)."""

    def __init__(self, shapes: list[Shape]):
        self._analytic = [s for s in shapes if s.kind in ("circle", "ellipse")]
        self._rings = []
        for s in shapes:
            if s.kind in ("circle", "ellipse"):
                continue
            a = np.ascontiguousarray(s.boundary, float)
            b = np.roll(a, -1, axis=0)
            self._rings.append((s, a, b - a, float(np.max(np.hypot(*(b - a).T)))))

    def cast(self, origin, angles, max_range: float) -> np.ndarray:
        """(M,) nearest-hit distance (m) along rays from ENU ``origin`` at ENU ``angles`` (rad).

        ``inf`` where nothing lies within ``max_range``; occlusion between
        shapes follows from taking the nearest hit.
        """
        o = np.asarray(origin, float)
        ang = np.atleast_1d(np.asarray(angles, float))
        best = np.full(ang.shape, np.inf)
        for sh in self._analytic:
            if math.hypot(o[0] - sh.center[0], o[1] - sh.center[1]) - sh.extent > max_range:
                continue
            best = np.minimum(best, sh.raycast(o, ang, max_range))
        if not self._rings:
            return best
        # rays sorted by angle in [-pi, pi), extended by one turn each way for the wrap
        wr = np.mod(ang + math.pi, TWO_PI) - math.pi
        order = np.argsort(wr)
        rs = wr[order]
        r_ext = np.concatenate([rs - TWO_PI, rs, rs + TWO_PI])
        idx_ext = np.concatenate([order, order, order])
        for sh, a, e, emax in self._rings:
            if math.hypot(o[0] - sh.center[0], o[1] - sh.center[1]) - sh.extent > max_range:
                continue
            w_all = a - o                                # sensor -> each vertex
            d2 = w_all[:, 0] * w_all[:, 0] + w_all[:, 1] * w_all[:, 1]
            reach = max_range + emax
            keep = d2 <= reach * reach
            if not keep.any():
                continue
            # one arctan2 per vertex: edge i runs from vertex i to vertex i + 1
            ang_v = np.arctan2(w_all[:, 1], w_all[:, 0])
            w, ek = w_all[keep], e[keep]
            a0 = ang_v[keep]
            a1 = np.roll(ang_v, -1)[keep]
            span = np.mod(a1 - a0 + math.pi, TWO_PI) - math.pi
            lo = np.where(span < 0, a0 + span, a0)
            hi = lo + np.abs(span)
            i0 = np.searchsorted(r_ext, lo, side="left")
            i1 = np.searchsorted(r_ext, hi, side="right")
            n = i1 - i0
            cand = np.nonzero(n > 0)[0]
            if cand.size == 0:
                continue
            reps = n[cand]
            edge = np.repeat(cand, reps)
            # position of each pair within its edge's run of rays
            offs = np.arange(edge.size) - np.repeat(np.cumsum(reps) - reps, reps)
            ray = idx_ext[np.repeat(i0[cand], reps) + offs]
            d0 = np.cos(ang[ray])
            d1 = np.sin(ang[ray])
            ex, ey = ek[edge, 0], ek[edge, 1]
            wx, wy = w[edge, 0], w[edge, 1]
            # o + t d = a + s e  ->  t d - s e = w
            den = -d0 * ey + d1 * ex
            ok = np.abs(den) > PARALLEL_EPS
            den = np.where(ok, den, 1.0)
            t = (-wx * ey + wy * ex) / den
            s = (d0 * wy - d1 * wx) / den
            hit = ok & (s >= 0) & (s < 1) & (t > MIN_HIT) & (t <= max_range)
            if hit.any():
                np.minimum.at(best, ray[hit], t[hit])
        best[best > max_range] = np.inf
        return best
