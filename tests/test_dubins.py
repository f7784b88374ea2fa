"""Dubins shortest paths must be right on every input, including the edges.

Why: the planner, the avoidance and the mission sampler all stand on
``shortest_path`` and ``path_lengths`` (docs/internal-api.md, fixed import paths). They are checked here
against two independent references on >= 10,000 random pose pairs and on
>= 10,000 pairs of each known edge-case family:

* OMPL's DubinsStateSpace (C++, test-only dependency), by length;
* a brute-force reference written here from geometry alone: circle
  centres, tangent lines between circles (outer and inner) and the
  CCC middle circle, every arc angle tried both as computed and one full
  turn less, each candidate flown in closed form (complex rotations about
  its circle centre) and kept only if it lands on the goal pose.

Every returned path is also flown piece by piece: it must start and end at
the given poses and never turn tighter than the radius.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from service.planning import DubinsPath, path_lengths, shortest_path
from service.planning.dubins import COINCIDENT_TOL, WORDS, all_words, path_words

ob = pytest.importorskip("ompl.base")

#: relative agreement of lengths with the references
REL_TOL = 1e-9
#: absolute slack (m) added to the relative tolerance for near-zero lengths
ABS_TOL = 1e-9
#: OMPL's own error where it roots a radicand that cancelled (relative)
OMPL_ROOT_TOL = 1e-6
#: a reference candidate counts as reaching the goal within this (radii, rad)
LAND_TOL = 1e-7
#: how many pose pairs per family
N_RANDOM = 10_000
N_FAMILY = 10_000
TWO_PI = 2 * math.pi


# ----------------------------------------------------------- brute force

def _fly(z, th, s, ang, r):
    """Fly an arc of ``ang`` rad (>= 0) turning ``s`` (+1 left, -1 right) from z, th."""
    c = z + s * r * 1j * np.exp(1j * th)
    return c + (z - c) * np.exp(1j * s * ang), th + s * ang


def brute_force(starts, goals, r):
    """(N,) shortest lengths over all tangent constructions that land on the goal."""
    z0 = starts[:, 0] + 1j * starts[:, 1]
    z1 = goals[:, 0] + 1j * goals[:, 1]
    t0, t1 = starts[:, 2], goals[:, 2]
    best = np.full(len(z0), np.inf)

    def consider(arcs, line_len, psi_line, turns):
        """arcs: list of (angle array) per arc; try each angle and angle - 2 pi."""
        nonlocal best
        import itertools

        variants = [(a, a - TWO_PI) for a in arcs]
        for combo in itertools.product(*variants):
            ok = np.ones(len(z0), bool)
            z, th = z0.copy(), t0.copy()
            total = np.zeros(len(z0))
            for k, ang in enumerate(combo):
                ok &= ang >= -1e-12
                ang = np.maximum(ang, 0.0)
                z, th = _fly(z, th, turns[k], ang, r)
                total += ang * r
                if k == 0 and line_len is not None:
                    z = z + line_len * np.exp(1j * th)
                    total += line_len
            dth = np.angle(np.exp(1j * (th - t1)))
            land = (np.abs(z - z1) < LAND_TOL * r) & (np.abs(dth) < LAND_TOL)
            best = np.where(ok & land, np.minimum(best, total), best)

    for s1, s2 in ((1, 1), (-1, -1), (-1, 1), (1, -1)):  # LSL RSR RSL LSR
        cs = z0 + s1 * r * 1j * np.exp(1j * t0)
        cg = z1 + s2 * r * 1j * np.exp(1j * t1)
        w = cg - cs
        dist = np.abs(w)
        omega = np.angle(w)
        if s1 == s2:
            psi = np.where(dist < 1e-12, t0, omega)
            ok = np.ones(len(z0), bool)
        else:
            ok = dist >= 2 * r * (1 - 1e-12)
            psi = omega + np.arcsin(np.clip(2 * s1 * r / np.where(ok, dist, 1.0), -1, 1))
        # tangent points: P = c - s r n(psi), n = i e^{i psi}
        p1 = cs - s1 * r * 1j * np.exp(1j * psi)
        p2 = cg - s2 * r * 1j * np.exp(1j * psi)
        line = np.real((p2 - p1) * np.exp(-1j * psi))
        a1 = np.mod(s1 * (psi - t0), TWO_PI)
        a2 = np.mod(s2 * (t1 - psi), TWO_PI)
        a1 = np.where(ok, a1, np.nan)
        consider([a1, a2], np.where(ok, np.maximum(line, 0.0), np.nan), psi, (s1, s2))

    for s in (-1, 1):  # RLR, LRL
        cs = z0 + s * r * 1j * np.exp(1j * t0)
        cg = z1 + s * r * 1j * np.exp(1j * t1)
        w = cg - cs
        dist = np.abs(w)
        ok = (dist <= 4 * r * (1 + 1e-12)) & (dist > 0)
        h = np.sqrt(np.maximum(4 * r * r - (dist / 2) ** 2, 0.0))
        for side in (-1, 1):
            u = w / np.where(dist > 0, dist, 1.0)
            cm = cs + u * dist / 2 + side * 1j * u * h
            j1 = (cs + cm) / 2
            j2 = (cm + cg) / 2
            h1 = np.angle(j1 - cs) + s * math.pi / 2
            h2 = np.angle(j2 - cm) - s * math.pi / 2
            a1 = np.mod(s * (h1 - t0), TWO_PI)
            a2 = np.mod(-s * (h2 - h1), TWO_PI)
            a3 = np.mod(s * (t1 - h2), TWO_PI)
            a1 = np.where(ok, a1, np.nan)
            consider([a1, a2, a3], None, None, (s, -s, s))
    return best


# ----------------------------------------------------------- OMPL

def ompl_lengths(starts, goals, r):
    space = ob.DubinsStateSpace(r)
    a, b = space.allocState(), space.allocState()
    out = np.empty(len(starts))
    for i, (s, g) in enumerate(zip(starts, goals)):
        a.setX(s[0]); a.setY(s[1]); a.setYaw(s[2])
        b.setX(g[0]); b.setY(g[1]); b.setYaw(g[2])
        out[i] = space.distance(a, b)
    return out


# ----------------------------------------------------------- families

RADIUS = 7.5


def _rng(seed):
    return np.random.default_rng(seed)


def _random_starts(rng, n):
    return np.column_stack([rng.uniform(-100, 100, n), rng.uniform(-100, 100, n), rng.uniform(-math.pi, math.pi, n)])


def _on_circle(starts, s, ang, r):
    z0 = starts[:, 0] + 1j * starts[:, 1]
    z, th = _fly(z0, starts[:, 2], s, ang, r)
    return np.column_stack([z.real, z.imag, th])


def family(name, n=N_FAMILY, seed=0, r=RADIUS):
    rng = _rng(seed)
    st = _random_starts(rng, n)
    z0 = st[:, 0] + 1j * st[:, 1]
    if name == "random":
        gl = _random_starts(rng, n) * np.array([0.3, 0.3, 1.0])
    elif name == "coincident":
        gl = st.copy()
    elif name == "opposite_heading":
        gl = st + np.array([0, 0, math.pi])
    elif name == "straight_ahead":
        dist = rng.uniform(0, 20 * r, n)
        gl = st + np.column_stack([dist * np.cos(st[:, 2]), dist * np.sin(st[:, 2]), np.zeros(n)])
    elif name == "on_start_circle":
        s = rng.choice([-1, 1], n)
        gl = _on_circle(st, s, rng.uniform(0, TWO_PI, n), r)
    elif name == "closer_than_2r":
        rad = rng.uniform(0, 2 * r, n)
        ang = rng.uniform(-math.pi, math.pi, n)
        gl = np.column_stack([st[:, 0] + rad * np.cos(ang), st[:, 1] + rad * np.sin(ang), rng.uniform(-math.pi, math.pi, n)])
    elif name == "headings_pi_apart":
        rad = rng.uniform(0, 8 * r, n)
        ang = rng.uniform(-math.pi, math.pi, n)
        gl = np.column_stack([st[:, 0] + rad * np.cos(ang), st[:, 1] + rad * np.sin(ang), st[:, 2] + math.pi])
    elif name == "touching_circles":
        # start circle (s) and goal circle (-s) exactly 2r apart: CSC radicand = 0
        s = rng.choice([-1, 1], n)
        cs = z0 + s * r * 1j * np.exp(1j * st[:, 2])
        cg = cs + 2 * r * np.exp(1j * rng.uniform(-math.pi, math.pi, n))
        ang = rng.uniform(-math.pi, math.pi, n)
        z1 = cg + r * np.exp(1j * ang)
        th1 = ang - (-s) * math.pi / 2  # heading on a circle turning -s
        gl = np.column_stack([z1.real, z1.imag, th1])
    elif name == "ccc_limit":
        # same-direction circles exactly 4r apart: CCC acos argument = -1
        s = rng.choice([-1, 1], n)
        cs = z0 + s * r * 1j * np.exp(1j * st[:, 2])
        cg = cs + 4 * r * np.exp(1j * rng.uniform(-math.pi, math.pi, n))
        ang = rng.uniform(-math.pi, math.pi, n)
        z1 = cg + r * np.exp(1j * ang)
        gl = np.column_stack([z1.real, z1.imag, ang + s * math.pi / 2])
    else:
        raise KeyError(name)
    return st, gl


FAMILIES = ["random", "coincident", "opposite_heading", "straight_ahead", "on_start_circle",
            "closer_than_2r", "headings_pi_apart", "touching_circles", "ccc_limit"]


def _close(a, b):
    return np.abs(a - b) <= REL_TOL * np.maximum(np.abs(a), np.abs(b)) + ABS_TOL


@pytest.mark.parametrize("name", FAMILIES)
def test_lengths_agree_with_ompl_and_brute_force(name):
    st, gl = family(name, seed=FAMILIES.index(name) + 1)
    ours = path_lengths(st, gl, RADIUS)
    ref = brute_force(st, gl, RADIUS)
    omp = ompl_lengths(st, gl, RADIUS)
    scalar = np.array([shortest_path(s, g, RADIUS).length for s, g in zip(st, gl)])
    assert np.all(np.isfinite(ref)), "the brute force found no landing candidate"
    bad = ~_close(ours, ref)
    assert not bad.any(), f"{name}: {bad.sum()} differ from brute force, e.g. {st[bad][0]} -> {gl[bad][0]}: {ours[bad][0]} vs {ref[bad][0]}"
    bad = ~_close(ours, omp)
    if name == "on_start_circle":
        # OMPL takes the root of the radicand 2 + d^2 - 2 cos(a - b) + ...,
        # which cancels to rounding noise here: its lengths run up to ~1e-7
        # relative long on about 2% of these pairs. Ours must then be the
        # exact one (the brute force above agrees to REL_TOL), never longer
        # than OMPL's, and within OMPL's root-of-rounding error.
        assert np.all(ours <= omp * (1 + REL_TOL) + ABS_TOL)
        assert np.all(np.abs(ours - omp) <= OMPL_ROOT_TOL * np.abs(omp) + ABS_TOL)
        assert bad.mean() < 0.05
    else:
        assert not bad.any(), f"{name}: {bad.sum()} differ from OMPL, e.g. {st[bad][0]} -> {gl[bad][0]}: {ours[bad][0]} vs {omp[bad][0]}"
    bad = ~_close(scalar, ours)
    assert not bad.any(), f"{name}: scalar and batch differ on {bad.sum()}"


def test_known_answers():
    st, gl = family("coincident", n=200)
    assert np.all(path_lengths(st, gl, RADIUS) == 0.0)
    st, gl = family("straight_ahead", n=2000, seed=3)
    dist = np.hypot(*(gl[:, :2] - st[:, :2]).T)
    assert np.allclose(path_lengths(st, gl, RADIUS), dist, rtol=REL_TOL, atol=ABS_TOL)
    # goal on the start circle: never longer than staying on the circle
    rng = _rng(5)
    st = _random_starts(rng, 5000)
    ang = rng.uniform(0, TWO_PI, 5000)
    s = rng.choice([-1, 1], 5000)
    gl = _on_circle(st, s, ang, RADIUS)
    # and here staying on the circle is the shortest: exactly the arc
    assert np.allclose(path_lengths(st, gl, RADIUS), ang * RADIUS, rtol=REL_TOL, atol=ABS_TOL)


def _fly_path(p: DubinsPath):
    """End pose after flying the three pieces with the test's own rotations."""
    z = p.start[0] + 1j * p.start[1]
    th = p.start[2]
    for kind, ln in zip(p.word, p.segments):
        if kind == "S":
            z = z + ln * np.exp(1j * th)
        else:
            z, th = _fly(z, th, 1 if kind == "L" else -1, ln / p.radius, p.radius)
    return z.real, z.imag, th


@pytest.mark.parametrize("name", FAMILIES)
def test_sampled_paths_start_and_end_at_the_poses_and_are_flyable(name):
    st, gl = family(name, n=400, seed=100 + FAMILIES.index(name))
    for s, g in zip(st, gl):
        p = shortest_path(s, g, RADIUS)
        x, y, th = _fly_path(p)
        scale = max(1.0, p.length)
        assert math.hypot(x - g[0], y - g[1]) <= 1e-9 * scale
        assert abs(math.remainder(th - g[2], TWO_PI)) <= 1e-9 * scale
        assert all(v >= 0 for v in p.segments) and p.word in WORDS
        pts = p.sample(0.7)
        assert np.array_equal(pts[0], s) and np.array_equal(pts[-1], g)
        ds = np.hypot(*np.diff(pts[:, :2], axis=0).T)
        assert np.all(ds <= 0.7 + 1e-9)
        # discrete curvature: heading change over the chord never exceeds 1/r
        dth = np.abs(np.angle(np.exp(1j * np.diff(pts[:, 2]))))
        seg_len = np.maximum(ds, 1e-300)
        # chord of an arc of angle a and radius r: 2 r sin(a/2) <= r a
        ok = (dth <= 1e-9) | (2 * RADIUS * np.sin(dth / 2) <= seg_len * (1 + 1e-7) + 1e-12)
        assert ok.all()
        for piece in p.pieces():
            assert piece.kind == "S" or piece.radius >= RADIUS


def test_path_words_match_scalar_words():
    st, gl = family("random", n=3000, seed=9)
    L, k, seg = path_words(st, gl, RADIUS)
    for i in range(0, 3000, 7):
        p = shortest_path(st[i], gl[i], RADIUS)
        assert _close(p.length, L[i])
        # ties may pick another word of the same length; the lengths must agree
        alt = all_words(st[i], gl[i], RADIUS)
        assert WORDS[k[i]] in alt and _close(alt[WORDS[k[i]]].length, L[i])


def test_vectorized_radius_array():
    st, gl = family("random", n=500, seed=11)
    radii = np.linspace(1.0, 30.0, 500)
    batch = path_lengths(st, gl, radii)
    single = np.array([shortest_path(s, g, r).length for s, g, r in zip(st, gl, radii)])
    assert np.allclose(batch, single, rtol=REL_TOL, atol=ABS_TOL)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "x"])
def test_bad_radius_is_a_value_error(bad):
    with pytest.raises(ValueError, match="radius"):
        shortest_path((0, 0, 0), (1, 1, 1), bad)
    if not isinstance(bad, str):
        with pytest.raises(ValueError, match="radius"):
            path_lengths([[0, 0, 0]], [[1, 1, 1]], bad)


@pytest.mark.parametrize("pose", [(0, float("nan"), 0), (0, 0), (0, 0, float("inf")), None])
def test_bad_pose_is_a_value_error(pose):
    with pytest.raises(ValueError):
        shortest_path(pose, (1, 1, 1), 5.0)
    with pytest.raises(ValueError):
        shortest_path((1, 1, 1), pose, 5.0)


def test_bad_batch_shapes_are_value_errors():
    with pytest.raises(ValueError, match="N, 3"):
        path_lengths(np.zeros((3, 2)), np.zeros((3, 2)), 1.0)
    with pytest.raises(ValueError, match="finite"):
        path_lengths([[0, 0, float("nan")]], [[1, 1, 1]], 1.0)


from hypothesis import example, given, settings, strategies as hs  # noqa: E402

#: examples per hypothesis run
HYPOTHESIS_EXAMPLES = int(os.environ.get("SPLINEGON_HYPOTHESIS_EXAMPLES", "400"))
_coord = hs.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False)
_angle = hs.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None)
@given(_coord, _coord, _angle, _coord, _coord, _angle, hs.floats(0.01, 1000.0))
# found by hypothesis: a goal 1.3e-6 m to the side was taken as the start
# (COINCIDENT_TOL was 1e-6 radii) and the path ended 1.8e-6 m from it
@example(0.0, 0.0, 0.0, 0.0, 1.3e-6, 0.0, 1.5)
def test_any_finite_input_lands_on_the_goal(x0, y0, t0, x1, y1, t1, r):
    # arbitrary magnitudes: the path flown in closed form reaches the goal
    # to rounding of the coordinates, and batch and scalar agree
    p = shortest_path((x0, y0, t0), (x1, y1, t1), r)
    x, y, th = p.end_pose()
    scale = max(1.0, p.length, abs(x0), abs(y0), abs(x1), abs(y1))
    assert math.hypot(x - x1, y - y1) <= 1e-9 * scale + 1e-6 * r
    assert abs(math.remainder(th - t1, TWO_PI)) <= 1e-6
    assert p.length >= math.hypot(x1 - x0, y1 - y0) - 1e-12 * scale
    b = path_lengths(np.array([[x0, y0, t0]]), np.array([[x1, y1, t1]]), r)[0]
    assert abs(b - p.length) <= 1e-9 * scale


def _naive_lengths(starts, goals, r):
    """All six textbook closed forms with strict p^2 >= 0 checks and a plain mod 2 pi (the trap)."""
    dx, dy = goals[:, 0] - starts[:, 0], goals[:, 1] - starts[:, 1]
    d = np.hypot(dx, dy) / r
    phi = np.arctan2(dy, dx)
    a, b = np.mod(starts[:, 2] - phi, TWO_PI), np.mod(goals[:, 2] - phi, TWO_PI)
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    cab = ca * cb + sa * sb
    out = []
    with np.errstate(invalid="ignore"):
        p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
        th = np.arctan2(cb - ca, d + sa - sb)
        out.append(np.where(p2 >= 0, np.mod(th - a, TWO_PI) + np.sqrt(p2) + np.mod(b - th, TWO_PI), np.inf))
        p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
        th = np.arctan2(ca - cb, d - sa + sb)
        out.append(np.where(p2 >= 0, np.mod(a - th, TWO_PI) + np.sqrt(p2) + np.mod(th - b, TWO_PI), np.inf))
        p2 = d * d - 2 + 2 * cab - 2 * d * (sa + sb)  # RSL
        p = np.sqrt(p2)
        th = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2, p)
        out.append(np.where(p2 >= 0, np.mod(a - th, TWO_PI) + p + np.mod(b - th, TWO_PI), np.inf))
        p2 = d * d - 2 + 2 * cab + 2 * d * (sa + sb)  # LSR
        p = np.sqrt(p2)
        th = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2, p)
        out.append(np.where(p2 >= 0, np.mod(th - a, TWO_PI) + p + np.mod(th - b, TWO_PI), np.inf))
        for sgn, c, th in ((-1, (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8, np.arctan2(ca - cb, d - sa + sb)),
                           (1, (6 - d * d + 2 * cab - 2 * d * (sa - sb)) / 8, np.arctan2(cb - ca, d + sa - sb))):
            p = TWO_PI - np.arccos(c)
            t = np.mod(sgn * (th - a) + p / 2, TWO_PI)
            q = np.mod(sgn * (b - a) - t + p, TWO_PI)
            out.append(np.where(np.abs(c) <= 1, t + p + q, np.inf))
    return np.min(out, axis=0) * r


def test_the_on_circle_trap_is_real_and_avoided():
    # the family has teeth: a naive implementation adds a spurious loop on a
    # large share of these queries; ours matches the exact arc on all of them
    rng = _rng(21)
    st = _random_starts(rng, N_FAMILY)
    s = rng.choice([-1, 1], N_FAMILY)
    ang = rng.uniform(0, math.pi, N_FAMILY)  # up to a half turn: the arc is then the shortest path
    gl = _on_circle(st, s, ang, RADIUS)
    exact = ang * RADIUS
    naive = _naive_lengths(st, gl, RADIUS)
    loops = np.mean(naive > exact + math.pi * RADIUS)
    ours = path_lengths(st, gl, RADIUS)
    print(f"\nnaive: spurious loop on {100 * loops:.1f}% of goal-on-circle queries; ours: "
          f"max error {np.max(np.abs(ours - exact)):.2e} m")
    assert loops > 0.05
    assert np.allclose(ours, exact, rtol=REL_TOL, atol=ABS_TOL)


# ----------------------------------------------------------- near-coincident poses
#
# Goals a hair from the start: only within COINCIDENT_TOL radii (and
# radians) is the goal the start; anything farther gets a real path, which
# for a goal to the side with the same heading is a near-full loop.


def _near_family(name, n, seed, lo=-8.0, hi=-3.0, r=RADIUS):
    """Goals 10^lo .. 10^hi radii from random starts (ENU m, rad)."""
    rng = _rng(seed)
    st = _random_starts(rng, n)
    dist = 10.0 ** rng.uniform(lo, hi, n) * r
    same = rng.random(n) < 0.5
    dth = np.where(same, 0.0, rng.choice([-1, 1], n) * 10.0 ** rng.uniform(lo, hi, n))
    if name == "aside":
        # off the start heading's line by >= 0.05 rad: no short path exists
        ang = st[:, 2] + rng.choice([-1, 1], n) * rng.uniform(0.05, math.pi - 0.05, n)
    elif name == "ahead":
        ang, dth = st[:, 2], np.zeros(n)
    else:
        raise KeyError(name)
    return st, st + np.column_stack([dist * np.cos(ang), dist * np.sin(ang), dth])


def _batch_and_scalar(st, gl, r=RADIUS):
    scalar = [shortest_path(s, g, r) for s, g in zip(st, gl)]
    lengths = np.array([p.length for p in scalar])
    batch = path_lengths(st, gl, r)
    words_len, k, _ = path_words(st, gl, r)
    assert np.all(_close(batch, lengths)), "path_lengths and shortest_path differ"
    assert np.all(_close(words_len, lengths)), "path_words and shortest_path differ"
    return scalar, lengths


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("offset", [1.3e-6 / 1.5, 2 * COINCIDENT_TOL, 1e-8, 1e-7, 1e-6, 1e-4, 1e-2])
def test_goal_a_hair_to_the_side_gets_the_full_loop(offset, side):
    # offset in radii; same heading: LSL (or RSR) t = pi/2, p = offset, q = 3 pi/2
    for r, s in ((1.5, (0.0, 0.0, 0.0)), (RADIUS, (37.25, -81.5, 2.1)), (400.0, (-1e4, 3e3, -0.7))):
        n = np.array([-math.sin(s[2]), math.cos(s[2])]) * side * offset * r
        g = (s[0] + n[0], s[1] + n[1], s[2])
        p = shortest_path(s, g, r)
        x, y, th = p.end_pose()
        assert math.hypot(x - g[0], y - g[1]) <= 1e-9 * max(1.0, abs(s[0]), abs(s[1]))
        assert abs(math.remainder(th - g[2], TWO_PI)) <= 1e-9
        d = math.hypot(g[0] - s[0], g[1] - s[1])
        assert p.length == pytest.approx(TWO_PI * r + d, rel=1e-9)
        st, gl = np.array([s]), np.array([g])
        _batch_and_scalar(st, gl, r)
        assert _close(brute_force(st, gl, r)[0], p.length)


def test_near_coincident_goals_agree_with_brute_force_batch_and_scalar():
    st, gl = _near_family("aside", 3000, seed=31)
    paths, lengths = _batch_and_scalar(st, gl)
    ref = brute_force(st, gl, RADIUS)
    assert np.all(np.isfinite(ref))
    bad = ~_close(lengths, ref)
    assert not bad.any(), f"{bad.sum()} differ from brute force, e.g. {st[bad][0]} -> {gl[bad][0]}: {lengths[bad][0]} vs {ref[bad][0]}"
    assert np.all(lengths > TWO_PI * RADIUS * (1 - 1e-3))  # all loops: none is a short cut
    for p, g in zip(paths, gl):
        x, y, th = _fly_path(p)
        assert math.hypot(x - g[0], y - g[1]) <= 1e-9 * max(1.0, p.length)
        assert abs(math.remainder(th - g[2], TWO_PI)) <= 1e-9 * max(1.0, p.length)


def test_goal_straight_ahead_at_any_small_distance_is_the_straight_line():
    # no rounding draw between a straight line and a 2 pi r loop: the
    # (d, alpha, beta) form got that wrong at 3e-8 .. 1e-7 radii
    st, gl = _near_family("ahead", 3000, seed=32, lo=-8.0, hi=-2.0)
    _, lengths = _batch_and_scalar(st, gl)
    dist = np.hypot(*(gl[:, :2] - st[:, :2]).T)
    assert np.allclose(lengths, dist, rtol=REL_TOL, atol=ABS_TOL)


def test_goal_on_the_start_circle_a_tiny_arc_away_is_the_arc():
    rng = _rng(33)
    st = _random_starts(rng, 3000)
    ang = 10.0 ** rng.uniform(-8, -3, 3000)
    gl = _on_circle(st, rng.choice([-1, 1], 3000), ang, RADIUS)
    _, lengths = _batch_and_scalar(st, gl)
    assert np.allclose(lengths, ang * RADIUS, rtol=1e-6, atol=ABS_TOL)


def test_coincident_only_within_the_tolerance():
    rng = _rng(34)
    n = 2000
    st = _random_starts(rng, n)
    ang = rng.uniform(-math.pi, math.pi, n)
    for frac, loop in ((0.5, False), (2.0, True)):
        dist = frac * COINCIDENT_TOL * RADIUS
        dth = rng.uniform(-0.5, 0.5, n) * COINCIDENT_TOL
        # to the side (the worst case for the straight piece of a coincident answer)
        side = st[:, 2] + np.sign(ang) * math.pi / 2
        gl = st + np.column_stack([dist * np.cos(side), dist * np.sin(side), dth])
        paths, lengths = _batch_and_scalar(st, gl)
        if loop:
            assert np.all(lengths > TWO_PI * RADIUS * (1 - 1e-6))
        else:
            # the straight piece of the distance, as rounded into the goal
            assert np.allclose(lengths, np.hypot(*(gl[:, :2] - st[:, :2]).T), rtol=1e-9, atol=0)
        for p, g in zip(paths, gl):
            x, y, th = p.end_pose()
            assert math.hypot(x - g[0], y - g[1]) <= 2 * COINCIDENT_TOL * RADIUS + 1e-9 * max(1.0, p.length)


_tiny = hs.floats(-12.0, -2.0)  # log10 of a distance (radii) or turn (rad)


@settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None)
@given(_coord, _coord, _angle, _tiny, hs.floats(-math.pi, math.pi), hs.one_of(hs.just(None), _tiny),
       hs.booleans(), hs.floats(0.01, 1000.0))
def test_near_coincident_input_lands_on_the_goal(x0, y0, t0, lg, bearing, lt, left, r):
    # goals 1e-12 .. 1e-2 radii away, headings equal or 1e-12 .. 1e-2 rad
    # apart: the end lands within the coincident miss (2 COINCIDENT_TOL r),
    # batch and scalar agree, and no path is shorter than the straight line
    # but for touching circles overlapping by RADICAND_TOL (2.5e-11 radii),
    # which at these distances cost up to ~8e-14 r
    d = 10.0 ** lg * r
    x1, y1 = x0 + d * math.cos(t0 + bearing), y0 + d * math.sin(t0 + bearing)
    t1 = t0 + (0.0 if lt is None else (1 if left else -1) * 10.0 ** lt)
    p = shortest_path((x0, y0, t0), (x1, y1, t1), r)
    x, y, th = p.end_pose()
    scale = max(1.0, p.length, abs(x0), abs(y0), abs(x1), abs(y1))
    assert math.hypot(x - x1, y - y1) <= 1e-9 * scale + 2 * COINCIDENT_TOL * r
    assert abs(math.remainder(th - t1, TWO_PI)) <= 1e-9 * scale + COINCIDENT_TOL
    assert p.length >= math.hypot(x1 - x0, y1 - y0) - 1e-12 * scale - 1e-13 * r
    b = path_lengths(np.array([[x0, y0, t0]]), np.array([[x1, y1, t1]]), r)[0]
    assert abs(b - p.length) <= 1e-9 * scale
