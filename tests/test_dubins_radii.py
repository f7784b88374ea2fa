"""The paper's CLC construction with different start and finish radii (Table I, eqs. 2-4).

Why: when the vehicle must leave or join a circle of another radius (an
orbit, a slower turn), the planner uses CLC paths with rho_s != rho_f. The
construction must land exactly on the goal pose, keep the tangent
continuous (the line touches both circles at T_EX and T_EN), and reduce to
the equal-radius Dubins CLC words of shortest_path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.planning.dubins import all_words
from service.planning.dubins_radii import CLC_WORDS, clc_path, shortest_clc

#: exactness of end poses and tangent points (relative to the path length)
REL_TOL = 1e-9
N = 3000


def _poses(rng, n):
    return np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(-4, 4, n)])


def test_endpoints_and_tangent_continuity_exact():
    rng = np.random.default_rng(1)
    st, gl = _poses(rng, N), _poses(rng, N)
    rs, rf = rng.uniform(2, 25, N), rng.uniform(2, 25, N)
    found = 0
    for i in range(N):
        for w in CLC_WORDS:
            p = clc_path(st[i], gl[i], rs[i], rf[i], w)
            if p is None:
                continue
            found += 1
            scale = max(1.0, p.length)
            a, line, b = p.pieces()
            end = b.end
            assert math.hypot(end[0] - gl[i, 0], end[1] - gl[i, 1]) <= REL_TOL * scale
            assert abs(math.remainder(end[2] - gl[i, 2], 2 * math.pi)) <= REL_TOL * scale
            # the arcs end where the line starts and ends: T_EX and T_EN of eq. 4
            assert math.dist(a.end[:2], p.exit_point) <= REL_TOL * scale
            assert math.dist(line.end[:2], p.entry_point) <= REL_TOL * scale
            # the line is tangent to both circles: each centre is one radius off it
            for arc, rho in ((a, rs[i]), (b, rf[i])):
                cx, cy = arc.center
                psi = line.start[2]
                off = -(cx - p.exit_point[0]) * math.sin(psi) + (cy - p.exit_point[1]) * math.cos(psi)
                assert abs(abs(off) - rho) <= REL_TOL * scale
            assert a.radius == rs[i] and b.radius == rf[i]
            pts = p.sample(1.0)
            assert np.array_equal(pts[0], st[i]) and np.array_equal(pts[-1], gl[i])
    assert found > 2 * N  # LSL and RSR almost always exist, the inner words often


def test_equal_radii_match_the_dubins_clc_words():
    rng = np.random.default_rng(2)
    st, gl = _poses(rng, N), _poses(rng, N)
    r = rng.uniform(2, 25, N)
    for i in range(N):
        ref = all_words(st[i], gl[i], r[i])
        for w in CLC_WORDS:
            p = clc_path(st[i], gl[i], r[i], r[i], w)
            if p is None:
                assert w not in ref or ref[w].segments[1] < 1e-3 * r[i]
                continue
            assert w in ref
            assert abs(p.length - ref[w].length) <= REL_TOL * max(1.0, ref[w].length)


def test_shortest_clc_is_the_minimum_and_bad_input_rejected():
    p = shortest_clc((0, 0, 0), (100, 0, 0), 10, 20)
    assert p.word in CLC_WORDS and abs(p.length - 100.0) < 1e-9
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="radius"):
            clc_path((0, 0, 0), (10, 0, 0), bad, 5.0, "LSL")
    with pytest.raises(ValueError, match="word"):
        clc_path((0, 0, 0), (10, 0, 0), 5.0, 5.0, "LRL")
