"""The wind: estimated from the airspeed against the EKF, and flown through.

Seed 20 of the world suite (wind 0.41 of the airspeed) flew 25 m outside a
loiter circle downwind and to 12.7 m of an obstacle: neither the planner nor
the gate's track model knew the wind. Here: the estimator's accuracy on a
turning flight with noisy air data, its refusals, the decoder's VFR_HUD, and
the track model against the stub's own aircraft (its physics, not the model's)
flying the same mission in the same wind.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from service.guidance.track import TrackModel, air_heading, predict
from service.navigation import AirspeedSample
from service.navigation.wind import WindEstimator
from service.telemetry import TelemetryDecoder
from sitl_stub.vehicle import FixedWing, l1_line
from sitl_stub.world import VehicleParams


def _fly_turns(wind, va=18.0, seconds=120.0, rate_hz=4.0, noise_va=0.4, noise_psi=0.02, seed=1):
    """(t, airspeed, ground velocity, heading) samples of a vehicle turning
    slowly through every heading, with noisy airspeed and heading."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        psi = 0.05 * t
        vg = (va * math.cos(psi) + wind[0], va * math.sin(psi) + wind[1])
        out.append((t, va + rng.normal(0, noise_va), vg, psi + rng.normal(0, noise_psi)))
    return out


@pytest.mark.parametrize("wind", [(0.0, 0.0), (3.0, -2.0), (-1.5, 6.5)])
def test_the_estimate_converges_on_the_wind_within_half_a_metre_per_second(wind):
    est = WindEstimator()
    assert est.wind is None
    for t, va, vg, psi in _fly_turns(wind):
        est.update(t, va, vg, psi)
    w = est.wind
    assert w is not None
    assert math.hypot(w[0] - wind[0], w[1] - wind[1]) < 0.5
    assert abs(est.airspeed - 18.0) < 0.3
    assert est.counters["used"] == 480


def test_absurd_and_unusable_samples_are_refused_and_counted():
    est = WindEstimator()
    assert not est.update(1.0, 2.0, (2.0, 0.0), 0.0)              # not flying
    assert not est.update(1.0, 18.0, (-30.0, 0.0), 0.0)           # a wind of 48 m/s against 18
    assert not est.update(1.0, float("nan"), (18.0, 0.0), 0.0)
    assert not est.update(5.0, 18.0, (18.0, 0.0), 0.0, pose_t=1.0)  # the pose is 4 s old
    assert est.update(2.0, 18.0, (18.0, 0.0), 0.0)
    assert not est.update(2.0, 18.0, (18.0, 0.0), 0.0)            # not newer
    c = est.counters
    assert (c["rejected:not_flying"], c["rejected:absurd"], c["rejected:not_finite"],
            c["rejected:stale_pose"], c["rejected:late"], c["used"]) == (1, 1, 1, 1, 1, 1)
    assert est.wind is None                                        # one sample is not an estimate


def test_vfr_hud_is_an_airspeed_sample_on_the_link_clock():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = TelemetryDecoder()

    def msg(m):
        m.pack(mav)
        return m

    hud = mavlink.MAVLink_vfr_hud_message(17.5, 19.0, 90, 45, 100.0, 0.0)
    assert dec.convert(msg(hud)) is None                          # no clock yet
    dec.convert(msg(mavlink.MAVLink_attitude_message(12_000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    s = dec.convert(msg(mavlink.MAVLink_vfr_hud_message(17.5, 19.0, 90, 45, 100.0, 0.0)))
    assert isinstance(s, AirspeedSample) and s.t == pytest.approx(12.0) and s.airspeed == 17.5
    assert dec.convert(msg(mavlink.MAVLink_vfr_hud_message(900.0, 19.0, 90, 45, 100.0, 0.0))) is None
    assert dec.counters["VFR_HUD:absurd"] == 1


def test_air_heading_crabs_into_a_cross_wind():
    # course north, wind 5 m/s to the east, 18 m/s airspeed: the nose points west of north
    psi = air_heading(math.pi / 2, 18.0, 5.0, 0.0)
    gx, gy = 18.0 * math.cos(psi) + 5.0, 18.0 * math.sin(psi)
    assert abs(gx) < 1e-9 and gy > 0 and psi > math.pi / 2


def _stub_flies(waypoints, start, va, wind, max_bank_deg, seconds, accept=15.0):
    """The stub's aircraft (its bank dynamics and roll rate) flying the
    waypoints with its L1 line law: (K, 2) ENU m."""
    p = VehicleParams(start=(start[0], start[1]), heading=start[2], airspeed=va, max_bank=math.radians(max_bank_deg))
    fw = FixedWing(p, wind)
    dt, a, j, out = 0.02, (start[0], start[1]), 0, []
    for _ in range(int(seconds / dt)):
        pos = (fw.s.x, fw.s.y)
        b = waypoints[j]
        ux, uy = b[0] - a[0], b[1] - a[1]
        if j + 1 < len(waypoints) and (math.hypot(b[0] - pos[0], b[1] - pos[1]) <= accept
                                       or ux * (b[0] - pos[0]) + uy * (b[1] - pos[1]) <= 0.0):
            a, j = b, j + 1
            continue
        acc, _ = l1_line(pos, fw.velocity, a, b)
        fw.step(dt, fw.bank_for(acc))
        out.append(pos)
    return np.asarray(out)


def _deviation(track, truth) -> float:
    """The farthest (m) any truth point lies from the predicted track."""
    d = np.hypot(truth[:, None, 0] - track[None, :, 0], truth[:, None, 1] - track[None, :, 1])
    return float(d.min(axis=1).max())


def test_the_track_model_flies_a_downwind_turn_as_the_stub_does():
    # 16 m/s airspeed, 6.5 m/s tailwind, 30 deg bank (turn radius 45 m in
    # still air, 89 m over the ground downwind): north with the wind, then a
    # sharp right turn onto a leg back south-east
    va, wind, bank = 16.0, (0.0, 6.5), 30.0
    rmin = va ** 2 / (9.80665 * math.tan(math.radians(bank)))
    wps = [(0.0, 400.0), (120.0, 100.0), (120.0, -300.0)]
    start = (0.0, 0.0, math.pi / 2)
    truth = _stub_flies(wps, start, va, wind, bank, seconds=60.0)
    still = TrackModel(turn_radius=rmin, acceptance=15.0, horizon_min_m=900.0)
    windy = TrackModel(turn_radius=rmin, acceptance=15.0, horizon_min_m=900.0, wind=wind, airspeed=va)
    # the still-air prediction is told the ground speed, as it was before
    p_still, _ = predict(start, va + wind[1], wps, still)
    p_wind, _ = predict(start, va + wind[1], wps, windy)
    n = min(len(truth), 3000)
    dev_still, dev_wind = _deviation(p_still, truth[:n:10]), _deviation(p_wind, truth[:n:10])
    # the overshoot past the turn is what the wind adds: the still-air model
    # misses it by tens of metres, the wind-aware one follows the stub
    assert dev_still > 20.0
    assert dev_wind < 0.35 * dev_still
    assert dev_wind < 10.0


def test_no_wind_is_the_still_air_prediction():
    wps = [(0.0, 300.0), (200.0, 300.0)]
    a, _ = predict((0.0, 0.0, math.pi / 2), 20.0, wps, TrackModel(turn_radius=50.0))
    b, _ = predict((0.0, 0.0, math.pi / 2), 20.0, wps, TrackModel(turn_radius=50.0, wind=(0.0, 0.0), airspeed=20.0))
    assert np.allclose(a, b)
