"""The GPS/INS EKF against generated flights with known truth.

Why: the map's accuracy and its honest bounds rest on the navigation's. These
tests fly the issue's scenarios (turns both ways in wind, a 50 m GPS
glitch, a 30 s outage with biased IMU, ArduPilot-style IMU messages) as real
.tlog files through the real decoder and pipeline, and check accuracy
against the raw GPS and consistency of the reported covariance against the
truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from loggen import cached, turns_flight
from service.navigation.ekf import EkfConfig, GpsEkf, region_radius
from service.navigation.samples import AttitudeSample, ImuSample
from service.pipeline import Pipeline
from service.replay import read_log
from service.telemetry import TelemetryDecoder

#: the issue's figures
RMS_RATIO_MAX = 0.7          # EKF RMS / raw GPS RMS
INSIDE_MIN = 0.97            # fraction of time the truth lies inside the 99 % region
MEDIAN_RADIUS_RATIO_MAX = 3.0
NEES_FACTOR = 2.0            # mean position NEES within [2 / f, 2 f]
GLITCH_MAX_ERR_M = 5.0
OUTAGE_END_MAX_ERR_M = 15.0
RECOVER_S = 10.0
#: after recovery the error is back to the GPS-aided level (m)
RECOVERED_ERR_M = 1.5
#: ArduPilot-form RMS within this factor of the HIGHRES_IMU RMS of the same flight
FORM_RMS_FACTOR = 1.3
#: the filter settles this long after its first fix before it is scored, s
SETTLE_S = 10.0
CONSISTENCY_SEEDS = (11, 12, 13, 14)


@pytest.fixture(scope="session")
def logdir(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "loggen"


def navigate(log):
    """Replay ``log`` through decoder and pipeline (no map); trajectory and errors."""
    dec = TelemetryDecoder()
    pipe = Pipeline(origin=log.spec.origin, mapping=False)

    def sink(msg):
        s = dec.convert(msg)
        if s is not None:
            pipe.feed(s)

    read_log(log.path, sink)
    tr = pipe.trajectory_arrays
    d = np.stack([tr["x"], tr["y"]], 1) - log.truth_at(tr["t"])
    cov = np.empty((len(d), 2, 2))
    cov[:, 0, 0] = tr["sigma_x"] ** 2
    cov[:, 1, 1] = tr["sigma_y"] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = tr["cov_xy"]
    bound = np.array([region_radius(c) for c in cov])
    nees = np.einsum("ki,kij,kj->k", d, np.linalg.inv(cov), d)
    t = tr["t"] - log.spec.boot_offset
    return {"pipe": pipe, "decoder": dec, "t": t, "err": np.hypot(d[:, 0], d[:, 1]), "bound": bound, "nees": nees}


def gps_rms(log) -> float:
    ok = log.gps_flag == 0
    e = log.gps_xy[ok] - log.truth_at(log.gps_t[ok])
    return float(np.sqrt(np.mean(np.sum(e * e, 1))))


def rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def test_accuracy_beats_raw_gps_in_turns_and_wind(logdir):
    log = cached("turns_s1", turns_flight(seed=1), logdir)
    r = navigate(log)
    sel = r["t"] > SETTLE_S
    ratio = rms(r["err"][sel]) / gps_rms(log)
    assert ratio <= RMS_RATIO_MAX, f"EKF RMS / GPS RMS = {ratio:.3f}"
    st = r["pipe"].ekf.status()["sensors"]
    assert st["gps_pos"]["rejected"] == 0 and st["gps_pos"]["fused"] > 500


def test_reported_region_is_honest(logdir):
    """Pooled over several flights: errors are time-correlated, one flight is few samples."""
    err, bound, nees = [], [], []
    for seed in CONSISTENCY_SEEDS:
        r = navigate(cached(f"turns_s{seed}", turns_flight(seed=seed), logdir))
        sel = r["t"] > SETTLE_S
        err.append(r["err"][sel])
        bound.append(r["bound"][sel])
        nees.append(r["nees"][sel])
    err, bound, nees = map(np.concatenate, (err, bound, nees))
    inside = float(np.mean(err <= bound))
    radius_ratio = float(np.median(bound) / np.median(err))
    mean_nees = float(np.mean(nees))
    assert inside >= INSIDE_MIN, f"truth inside the 99 % region {inside:.3f} of the time"
    assert radius_ratio <= MEDIAN_RADIUS_RATIO_MAX, f"median radius / median error {radius_ratio:.2f}"
    assert 2.0 / NEES_FACTOR <= mean_nees <= 2.0 * NEES_FACTOR, f"mean NEES {mean_nees:.2f}"


def test_50m_glitch_for_2s_is_ridden_out(logdir):
    t0 = 60.0
    log = cached("glitch", turns_flight(seed=2, glitches=[(t0, 2.0, (50.0, 0.0))]), logdir)
    r = navigate(log)
    sel = r["t"] > SETTLE_S
    assert r["err"][sel].max() <= GLITCH_MAX_ERR_M
    pipe = r["pipe"]
    assert pipe.ekf.counters["gps_pos:rejected"] >= 9      # 2 s at 5 Hz, every glitched fix
    kinds = [(e["kind"], e["t"] - log.spec.boot_offset) for e in pipe.events]
    assert any(k == "gps_glitch" and abs(t - t0) < 0.5 for k, t in kinds)
    assert not any(k == "gps_reset" for k, _ in kinds)


def test_sustained_glitch_resets_to_gps(logdir):
    """EKF3's behaviour: a disagreement that lasts is the filter's error, not the GPS's."""
    t0, dur = 50.0, 15.0
    log = cached("long_glitch", turns_flight(seed=3, glitches=[(t0, dur, (0.0, 80.0))]), logdir)
    r = navigate(log)
    resets = [e for e in r["pipe"].events if e["kind"] == "gps_reset"]
    assert len(resets) == 2        # onto the offset GPS, and back when it ends
    assert resets[0]["jump_m"] == pytest.approx(80.0, abs=5.0)
    first = resets[0]["t"] - log.spec.boot_offset
    assert 5.0 <= first - t0 <= 6.0
    # once GPS is right again and the filter has reset, it is accurate again
    late = r["t"] > t0 + dur + 8.0
    assert r["err"][late].max() <= RECOVERED_ERR_M * 2


def test_30s_outage_with_biased_imu(logdir):
    s0, dur = 45.0, 30.0
    spec = turns_flight(seed=4, outages=[(s0, dur)], accel_bias=(0.15, -0.12, 0.08),
                        gyro_bias=(0.004, 0.003, -0.006))
    log = cached("outage", spec, logdir)
    r = navigate(log)
    t, err, bound = r["t"], r["err"], r["bound"]
    during = (t > s0) & (t < s0 + dur)
    k_end = np.nonzero(during)[0][-1]
    assert err[k_end] <= OUTAGE_END_MAX_ERR_M, f"error at the outage's end {err[k_end]:.2f} m"
    assert np.all(err[during] <= bound[during]), "truth left the 99 % region while dead reckoning"
    assert bound[k_end] > 3 * np.median(bound[t < s0])   # the covariance grew
    kinds = [(e["kind"], e["t"] - log.spec.boot_offset) for e in r["pipe"].events]
    assert any(k == "gps_lost" and s0 < tt < s0 + 1.5 for k, tt in kinds)
    assert any(k == "gps_recovered" and s0 + dur <= tt < s0 + dur + 1.0 for k, tt in kinds)
    after = t >= s0 + dur + RECOVER_S
    assert err[after].max() <= RECOVERED_ERR_M
    assert bound[after].max() <= 2 * RECOVERED_ERR_M


def test_link_cut_in_a_turn_is_an_outage_not_a_glitch(logdir):
    """10 s with no message at all (a cut link) in the middle of an orbit: the
    EKF must not integrate one IMU sample over the gap and then trust the
    result. It widens its covariance, takes the first fix after the cut
    (no glitch, no reset) and claims a region that holds the truth."""
    c0, dur = 30.0, 10.0
    log = cached("link_cut", turns_flight(seed=5, link_cuts=[(c0, dur)]), logdir)
    r = navigate(log)
    t, err, bound = r["t"], r["err"], r["bound"]
    kinds = [(e["kind"], e["t"] - log.spec.boot_offset) for e in r["pipe"].events]
    outages = [tt for k, tt in kinds if k == "imu_outage"]
    assert len(outages) == 1 and abs(outages[0] - (c0 + dur)) < 0.5, kinds
    assert not any(k in ("gps_glitch", "gps_reset") and tt > c0 for k, tt in kinds), kinds
    after = t >= c0 + dur
    assert np.all(err[after] <= bound[after]), "truth outside the 99 % region after the cut"
    # at the cut's end the claim is wide (no scan may be mapped on it) ...
    k = np.nonzero(after)[0][0]
    assert bound[k] > 20.0 and err[k] > 5.0
    # ... and the first fixes after it bring the filter back
    settled = t >= c0 + dur + 2.0
    assert err[settled].max() <= RECOVERED_ERR_M * 2


def test_late_gps_is_fused_at_its_own_time(logdir):
    """A receiver's 0.2 s latency: each fix arrives 20 IMU samples after its time_usec."""
    log = cached("gps_late", turns_flight(seed=1, gps_latency=0.2), logdir)
    r = navigate(log)
    sel = r["t"] > SETTLE_S
    assert rms(r["err"][sel]) / gps_rms(log) <= RMS_RATIO_MAX
    assert np.mean(r["err"][sel] <= r["bound"][sel]) >= INSIDE_MIN
    c = r["pipe"].ekf.counters
    assert c["gps_pos:rejected"] == 0 and c["gps:late"] == 0


@pytest.mark.parametrize("form", ["scaled", "ardupilot"])
def test_ardupilot_imu_forms_match_highres(logdir, form):
    base = navigate(cached("turns_s1", turns_flight(seed=1), logdir))
    log = cached(f"form_{form}", turns_flight(seed=1, imu_form=form), logdir)
    r = navigate(log)
    sel, bsel = r["t"] > SETTLE_S, base["t"] > SETTLE_S
    assert rms(r["err"][sel]) <= FORM_RMS_FACTOR * rms(base["err"][bsel])
    assert rms(r["err"][sel]) / gps_rms(log) <= RMS_RATIO_MAX
    counters = r["decoder"].counters
    if form == "ardupilot":
        # RAW_IMU drives the filter; the second IMU (SCALED_IMU2) is not mixed in
        assert counters["imu_secondary"] == counters["SCALED_IMU2"] > 0
        assert r["pipe"].stats["imu"] == counters["RAW_IMU"]
    else:
        assert r["pipe"].stats["imu"] == counters["SCALED_IMU"] > 0


# -- unit-level checks on the filter itself --------------------------------------------

def _level_turn_samples(t0, n, bank, airspeed, psi0):
    """A steady coordinated turn: body FRD specific force and rates, analytically."""
    g = 9.80665
    rate_ned = g * math.tan(bank) / airspeed
    f = np.array([0.0, 0.0, -g / math.cos(bank)])
    w = np.array([0.0, rate_ned * math.sin(bank), rate_ned * math.cos(bank)])
    for k in range(1, n + 1):
        yield ImuSample(t0 + 0.01 * k, f, w)


def test_banked_turn_dead_reckons_the_circle():
    """No GPS after the first fix: the levelled IMU alone must fly the true circle."""
    va, bank, psi0 = 18.0, math.radians(30.0), 0.0
    radius = va * va / (9.80665 * math.tan(bank))
    ekf = GpsEkf()
    ekf.attitude(AttitudeSample(0.0, bank, 0.0, psi0))
    ekf.gps(0.0, (0.0, 0.0), (va, 0.0), 0.01, 0.01)
    k = 0
    for s in _level_turn_samples(0.0, 1000, bank, va, psi0):
        ekf.imu(s)
        k += 1
        if k % 4 == 0:   # ATTITUDE at 25 Hz; yaw follows the turn (right turn: ENU yaw decreases)
            ekf.attitude(AttitudeSample(s.t, bank, 0.0, psi0 - va / radius * s.t))
    p = ekf.pose()
    ang = -va / radius * p.t
    # centre of a right turn starting east at the origin: (0, -R)
    true = np.array([radius * math.sin(-ang), -radius + radius * math.cos(ang)])
    assert math.hypot(p.x - true[0], p.y - true[1]) < 0.5
    assert abs(math.remainder(p.heading - ang, 2 * math.pi)) < 0.01


def test_pose_at_interpolates_inside_the_window_only():
    ekf = GpsEkf()
    ekf.attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    ekf.gps(0.0, (0.0, 0.0), (10.0, 0.0), 1.0, 0.1)
    f, w = np.array([0.0, 0.0, -9.80665]), np.zeros(3)
    for k in range(1, 301):
        ekf.imu(ImuSample(0.01 * k, f, w))
        if k % 10 == 0:
            ekf.attitude(AttitudeSample(0.01 * k, 0.0, 0.0, 0.0))
    p = ekf.pose_at(1.234)
    assert p.x == pytest.approx(12.34, abs=1e-6) and p.y == pytest.approx(0.0, abs=1e-9)
    assert ekf.pose_at(-5.0) is None
    assert ekf.pose_at(3.0 + 10.0) is None
    assert ekf.pose_at(3.1).x == pytest.approx(31.0, abs=1e-6)   # short extrapolation
    assert ekf.pose_at(2.0).cov[0, 0] < ekf.pose_at(3.0).cov[0, 0]  # grows without GPS


def test_bad_and_out_of_order_samples_are_counted_not_fused():
    ekf = GpsEkf()
    ekf.attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    ekf.gps(0.0, (0.0, 0.0), (10.0, 0.0), 1.0, 0.1)
    f, w = np.array([0.0, 0.0, -9.80665]), np.zeros(3)
    for k in range(1, 101):
        ekf.imu(ImuSample(0.01 * k, f, w))
    ekf.imu(ImuSample(0.5, f, w))           # late
    ekf.imu(ImuSample(1.0, f, w))           # duplicate
    ekf.gps(0.9, (9.0, 0.0), (10.0, 0.0), 1.0, 0.1)
    ekf.gps(0.8, (8.0, 0.0), (10.0, 0.0), 1.0, 0.1)     # older than the last fix
    ekf.gps(0.95, (math.nan, 0.0), None, 1.0, 0.1)      # not finite
    ekf.gps(0.97, (9.7, 0.0), None, 1.0, 0.1, fix_ok=False)
    c = ekf.counters
    assert c["imu:late"] == 1 and c["imu:duplicate"] == 1
    assert c["gps:late"] == 1 and c["gps:bad"] == 1 and c["gps:no_fix"] == 1
    assert c["gps_pos:fused"] == 1
    assert ekf.state_vector()[0] == pytest.approx(10.0, abs=0.2)


def test_without_imu_it_coasts_on_gps_alone():
    """IMU lost (or never sent): the filter still follows GPS, at constant velocity."""
    ekf = GpsEkf()
    rng = np.random.default_rng(0)
    for k in range(51):
        t = 0.2 * k
        ekf.gps(t, (10.0 * t + rng.normal(0, 1.5), rng.normal(0, 1.5)), (10.0, 0.0), 1.5, 0.15)
    p = ekf.pose()
    assert p.t == pytest.approx(10.0)
    assert math.hypot(p.x - 100.0, p.y) < 3.0
    assert ekf.counters["imu:coast"] == 50 and ekf.counters["gps_pos:fused"] == 50
    assert math.hypot(p.x - 100.0, p.y) <= p.bound_m


def test_without_attitude_the_gyro_still_turns_the_heading():
    """No ATTITUDE in the log: the specific force cannot be levelled (counted, not
    used), but the yaw rate is integrated as if level."""
    ekf = GpsEkf()
    ekf.gps(0.0, (0.0, 0.0), (10.0, 0.0), 1.0, 0.1)     # heading from the course: east
    f, w = np.array([0.0, 0.0, -9.80665]), np.array([0.0, 0.0, 0.1])   # r > 0: turning right
    for k in range(1, 501):
        ekf.imu(ImuSample(0.01 * k, f, w))
    p = ekf.pose()
    assert p.heading == pytest.approx(-0.5, abs=1e-6)
    assert ekf.counters["imu:unlevelled"] == 500


def test_a_slow_imu_stream_has_no_outages():
    """A log streamed at 1 Hz (RAW_IMU over a telemetry radio) has 1 s gaps of
    its own: they are the stream's rate, not outages, and the EKF integrates them."""
    ekf = GpsEkf()
    samples = list(_level_turn_samples(0.0, 40, bank=0.0, airspeed=18.0, psi0=0.0))
    # 1 Hz, with a little jitter either way
    t = 0.0
    for k, s in enumerate(samples):
        t = float(k) + (0.03 if k % 2 else -0.03)
        if k == 0:
            ekf.gps(t, (0.0, 0.0), (18.0, 0.0), 1.0, 0.2)
        ekf.imu(ImuSample(t, s.accel_frd, s.gyro_frd))
    assert ekf.counters["imu:outage"] == 0
    # ... while a stop of ten of its intervals is one
    ekf.imu(ImuSample(t + 10.0, samples[0].accel_frd, samples[0].gyro_frd))
    assert ekf.counters["imu:outage"] == 1


def test_a_1hz_gps_is_not_lost_between_fixes():
    """ArduPilot streams GPS_RAW_INT at 1 Hz unless asked: measured before, the
    EKF said gps_lost / gps_recovered at every fix."""
    ekf = GpsEkf()
    f, w = np.array([0.0, 0.0, -9.80665]), np.zeros(3)
    ekf.attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    ekf.gps(0.0, (0.0, 0.0), (10.0, 0.0), 0.5, 0.1)
    for k in range(1, 3001):
        t = 0.01 * k
        ekf.imu(ImuSample(t, f, w))
        if k % 100 == 0:
            ekf.gps(t, (10.0 * t, 0.0), (10.0, 0.0), 0.5, 0.1)
    kinds = [e["kind"] for e in ekf.events]
    assert "gps_lost" not in kinds and not ekf.dead_reckoning
    assert ekf.counters["gps_pos:fused"] == 30


def test_a_scan_one_10hz_imu_interval_ahead_has_a_pose():
    """ArduPilot sends ATTITUDE, the laser proxy's scan, then the RAW_IMU of the
    same instant: at a 10 Hz IMU a scan falls up to 0.1 s ahead of the state."""
    ekf = GpsEkf()
    f, w = np.array([0.0, 0.0, -9.80665]), np.zeros(3)
    ekf.attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    ekf.gps(0.0, (0.0, 0.0), (10.0, 0.0), 0.5, 0.1)
    for k in range(1, 101):
        ekf.imu(ImuSample(0.1 * k, f, w))
    p = ekf.pose_at(10.0 + 0.1)
    assert p is not None and p.x == pytest.approx(101.0, abs=0.5)
    assert ekf.pose_at(10.0 + 1.0) is None


def test_a_10hz_imu_in_a_changing_turn_keeps_its_heading():
    """A yaw rate ramping within each 0.1 s interval (a roll into a turn) is
    integrated with the trapezoid: measured before on ArduPlane SITL, holding
    each sample's rate over its interval put the heading 3 deg off."""
    ekf = GpsEkf(EkfConfig(yaw_sigma=None))
    f = np.array([0.0, 0.0, -9.80665])
    ekf.gps(0.0, (0.0, 0.0), (20.0, 0.0), 0.5, 0.1)
    ekf.attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0))
    p0 = ekf.covariance()[4, 4]
    # r ramps 0 -> -0.5 rad/s over 2 s (ENU heading rate +0.5), level
    for k in range(1, 21):
        t = 0.1 * k
        ekf.attitude(AttitudeSample(t, 0.0, 0.0, 0.0))
        ekf.imu(ImuSample(t, f, np.array([0.0, 0.0, -0.25 * t])))
    # the ramp's integral is 0.5 rad; holding each sample's rate gives 0.525
    assert ekf.pose().heading == pytest.approx(0.5, abs=2e-3)
    # what a sample-and-hold may miss is in the covariance
    assert ekf.covariance()[4, 4] > p0 + 20 * (0.025 * 0.1) ** 2 / 2.0 * 0.9


def test_a_silent_imu_in_a_roll_in_widens_and_the_next_fixes_pass():
    """ArduPlane at 5x went silent for 0.62 s while it received a mission, on a
    roll-in that turned the vehicle 0.57 rad meanwhile. Coasting straight with
    the covariance of the last sample, the EKF failed GPS position, velocity
    and yaw at once and ran 13.5 m off. Over such a silence the covariance
    must widen: the fixes after it pass their gates and the truth stays
    inside the claimed region."""
    g, v = 9.80665, 20.0
    ekf = GpsEkf()
    dt, gap = 0.02, (10.0, 10.62)
    x = y = 0.0
    psi = 0.0
    t = 0.0
    ekf.gps(0.0, (0.0, 0.0), (v, 0.0), 0.3, 0.1)
    inside = []

    def rate(tt):   # NED yaw rate: a gentle right turn, then a roll-in to 0.8 rad/s in the silence
        return 0.15 if tt < gap[0] else min(0.8, 0.15 + 1.5 * (tt - gap[0]))

    n = 0
    while t < 14.0:
        t = round(t + dt, 6)
        r = rate(t)
        psi -= r * dt
        x += v * math.cos(psi) * dt
        y += v * math.sin(psi) * dt
        n += 1
        silent = gap[0] < t < gap[1]
        if n % 10 == 0 and not silent:
            # GPS at 5 Hz; the first after the silence comes before the IMU (as ArduPlane sends it)
            ekf.gps(t, (x, y), (v * math.cos(psi), v * math.sin(psi)), 0.3, 0.1)
        if silent:
            continue
        bank = math.atan(v * r / g)
        ekf.attitude(AttitudeSample(t, bank, 0.0, psi))
        ekf.imu(ImuSample(t, np.array([0.0, 0.0, -g / math.cos(bank)]),
                          np.array([0.0, r * math.sin(bank), r * math.cos(bank)])))
        if n % 10 == 0 and t > gap[0]:
            p = ekf.pose()
            inside.append(math.hypot(p.x - x, p.y - y) <= p.bound_m)
    kinds = [e["kind"] for e in ekf.events if e["t"] > gap[0]]
    assert not {"gps_glitch", "gps_reset", "gps_velocity_reset"} & set(kinds), kinds
    assert all(inside), [i for i, ok in enumerate(inside) if not ok]
    assert ekf.counters["imu:widened"] >= 1


def test_a_slow_tilt_error_of_the_attitude_stays_inside_the_bound(logdir):
    """ArduPlane SITL's case: a GPS far better than the accuracy it reports
    (0.07 m against h_acc 0.3 m, floored at 0.5), and ATTITUDE's pitch off by
    ~0.003 rad for seconds at a time. The levelled IMU then reads a slowly
    varying accel bias of g times the tilt; a filter that takes its bias as
    nearly constant follows the IMU away from the GPS while its bound shrinks."""
    err, bound = [], []
    for seed in (21, 22):
        spec = turns_flight(seed=seed, gps_noise=0.07, gps_vel_noise=0.05, imu_form="ardupilot", imu_rate=50.0,
                            att_rate=50.0, att_noise=0.001, att_drift=0.003, att_drift_tau=3.0)
        r = navigate(cached(f"tilt_drift_s{seed}", spec, logdir))
        sel = r["t"] > SETTLE_S
        err.append(r["err"][sel])
        bound.append(r["bound"][sel])
    err, bound = np.concatenate(err), np.concatenate(bound)
    inside = float(np.mean(err <= bound))
    assert inside >= INSIDE_MIN, f"truth inside the 99 % region {inside:.3f} of the time"
